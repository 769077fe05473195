"""baornn-secant: beetle-antennae search that remembers its antennae, so it wastes little arm motion.

Model-free like Algorithm 1 (no model, pose feedback only), but built for an arm whose every motion
costs time:

- One-sided antennae of a length decoupled from the step: a single probe along a random direction,
  orthogonal to the directions already remembered, long enough to stand out of the sensor noise
  (`snr` times the noise the controller estimates online, over the measured sensitivity).
- A memory of the last `memory` antennae as secants: each direction with the task-space displacement
  it produced per radian. A step at least as long as an antenna is remembered too, as its own secant,
  replacing the most similar direction, so no motion is wasted.
- Steps along the least-squares combination of remembered directions that cancels the error
  (ridge-regularised, within a trust region), instead of a fixed multiple of the antenna length.
- Probes only when the memory no longer spans the task space or the last step's displacement was
  badly predicted; otherwise one motion per step, never a move back.
- Joint-limit margin (Remark 2): joints near a limit are moved back inside the null space of the
  Jacobian that the memory estimates, so the redundancy keeps the arm away from its limits.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from hil.robot import ArmSpec
from hil.settings import check_range
from services.controller.interface import (
    LimitPull,
    Measurement,
    Objective,
    StepGenerator,
    StepResult,
    Vector,
    trust_region,
)

__all__ = ["BaornnSecant", "NoiseEstimate", "SecantParams", "held_least_squares"]

_CHI2_MEDIAN = 0.455  # median of a chi-squared variable with one degree of freedom
_TYPICAL_SENSITIVITY = 0.5  # m/rad: flange displacement per radian along a random direction, before any is measured
_HOLD = 10.0  # weight of a held joint's row in the step's least squares, m/rad
_RESIDUALS_HELD = 200  # tiny steps' residuals the noise is estimated from


@dataclass(frozen=True)
class SecantParams:
    memory: int = 7
    """Antennae remembered (directions with their measured displacement per radian)."""
    min_antenna_rad: float = 0.005
    max_antenna_rad: float = 0.03
    """Bounds of the antenna length, rad."""
    snr: float = 10.0
    """Antenna displacement over the estimated sensor noise."""
    noise_prior_m: float = 1e-3
    """Sensor noise assumed until measured (as 20 samples), m; conservative, so early antennae are long."""
    tiny_step_rad: float = 0.002
    """Steps shorter than this estimate the sensor noise from their prediction residual, rad."""
    max_step_rad: float = 0.3
    """Trust region of a step, rad."""
    ridge: float = 0.01
    """Regularisation of the step's least squares, m^2/rad^2 (damping, like DLS)."""
    spread: float = 0.2
    """Probe when the remembered displacements span the task space worse than this (min/max singular value)."""
    poor_prediction: float = 0.5
    """Probe when a step's displacement missed its prediction by more than this fraction."""
    limits: LimitPull = field(default_factory=LimitPull)
    """Null-space pull away from the joint limits, on the Jacobian the memory estimates."""
    stop_rad: float = 0.05
    """Steps keep joints this far inside their limits, redistributing the motion to the others, rad."""
    objective: Objective = field(default_factory=Objective)

    def __post_init__(self) -> None:
        check_range("memory", self.memory, 3, 50)
        check_range("min_antenna_rad", self.min_antenna_rad, 1e-5, 1.0, "rad")
        check_range("max_antenna_rad", self.max_antenna_rad, self.min_antenna_rad, 1.0, "rad")
        check_range("snr", self.snr, 0.0, 1000.0)
        check_range("noise_prior_m", self.noise_prior_m, 0.0, 0.1, "m")
        check_range("tiny_step_rad", self.tiny_step_rad, 0.0, 1.0, "rad")
        check_range("max_step_rad", self.max_step_rad, 1e-4, 3.0, "rad")
        check_range("ridge", self.ridge, 0.0, 10.0)
        check_range("spread", self.spread, 0.0, 1.0)
        check_range("poor_prediction", self.poor_prediction, 0.0, 100.0)
        check_range("stop_rad", self.stop_rad, 0.0, 0.5, "rad")


class NoiseEstimate:
    """Sensor noise per axis, from the prediction residuals of tiny steps: the median of the latest
    `_RESIDUALS_HELD`, kept sorted as they come (no sort per step), starting from a prior."""

    def __init__(self, prior_m: float) -> None:
        self.residuals = deque([prior_m**2 * _CHI2_MEDIAN] * 20)
        """Squared prediction residuals per axis, oldest first."""
        self._sorted = sorted(self.residuals)

    def add(self, residual: float) -> None:
        self.residuals.append(residual)
        bisect.insort(self._sorted, residual)
        if len(self.residuals) > _RESIDUALS_HELD:
            del self._sorted[bisect.bisect_left(self._sorted, self.residuals.popleft())]

    def add_miss(self, miss: Vector) -> None:
        """A tiny step's prediction residual between two measurements: two samples, three axes."""
        self.add(float(miss[:3] @ miss[:3]) / 6.0)

    @property
    def std(self) -> float:
        """m."""
        s, n = self._sorted, len(self._sorted)
        median = s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) / 2  # as np.median gives it
        return math.sqrt(median / _CHI2_MEDIAN)


def held_least_squares(
    arm: ArmSpec, B: npt.NDArray[np.float64], D: npt.NDArray[np.float64], r: Vector, theta: Vector, ridge: float,
    stop_rad: float,
) -> Vector:  # fmt: skip
    """dtheta = B c with c the ridge least squares of D c = r; joints that would leave the range (less
    `stop_rad`) are held at its edge by heavily weighted rows, so the other joints make up for them."""
    low, high = arm.lower + stop_rad, arm.upper - stop_rad
    A = D.T @ D + ridge * np.eye(D.shape[1])
    rhs = D.T @ r
    held = np.zeros(arm.dof, dtype=bool)
    dtheta = B @ np.linalg.solve(A, rhs)
    for _ in range(3):
        out = ((theta + dtheta > high) | (theta + dtheta < low)) & ~held
        if not out.any():
            break
        held |= out
        edge = np.clip(theta + dtheta, low, high) - theta
        rows = B[held]
        dtheta = B @ np.linalg.solve(A + _HOLD**2 * rows.T @ rows, rhs + _HOLD**2 * rows.T @ edge[held])
    return np.asarray(dtheta, dtype=np.float64)


class BaornnSecant:
    name = "baornn-secant"

    def __init__(self, arm: ArmSpec, params: SecantParams, rng: np.random.Generator) -> None:
        self.arm, self.params, self.rng = arm, params, rng
        self._theta = np.zeros(arm.dof)
        self.m = Measurement(np.zeros(3))
        self.reset(self._theta, self.m)

    @property
    def theta(self) -> Vector:
        return self._theta

    def reset(self, theta: Vector, m: Measurement) -> None:
        p = self.params
        self._theta = self.arm.saturate(np.asarray(theta, dtype=np.float64))
        self.m = m
        self.directions: list[Vector] = []
        self.images: list[Vector] = []
        self.probe_next = True
        self.noise = NoiseEstimate(p.noise_prior_m)
        self.antenna = p.min_antenna_rad

    def _remember(self, direction: Vector, image: Vector) -> None:
        if len(self.directions) >= self.params.memory:
            similar = int(np.argmax([abs(float(d @ direction)) for d in self.directions]))
            del self.directions[similar], self.images[similar]
        self.directions.append(direction)
        self.images.append(image)

    def _spans_task(self, dim: int) -> bool:
        if len(self.images) < dim:
            return False
        s = np.linalg.svd(np.array(self.images).T, compute_uv=False)
        return bool(s[dim - 1] > self.params.spread * s[0])

    def _antenna_length(self) -> float:
        p = self.params
        noise = self._noise()
        sensitivity = (
            float(np.median([np.linalg.norm(d) for d in self.images])) if self.images else _TYPICAL_SENSITIVITY
        )
        return float(np.clip(p.snr * noise / max(sensitivity, 1e-3), p.min_antenna_rad, p.max_antenna_rad))

    def _noise(self) -> float:
        return self.noise.std

    def _new_direction(self) -> Vector:
        b = self.rng.standard_normal(self.arm.dof)
        if self.directions:  # orthogonal to what is remembered: new information
            B = np.array(self.directions).T
            b = b - B @ np.linalg.lstsq(B, b, rcond=None)[0]
        return b / np.linalg.norm(b)

    def _solve(self, B: npt.NDArray[np.float64], D: npt.NDArray[np.float64], r: Vector, theta: Vector) -> Vector:
        p = self.params
        return held_least_squares(self.arm, B, D, r, theta, p.ridge + p.objective.velocity_weight, p.stop_rad)

    def step(self, x_r: Vector) -> StepGenerator:
        p, P, arm = self.params, self.arm.saturate, self.arm
        objective = p.objective
        theta, r = self._theta, objective.residual(x_r, self.m)
        motions = 0
        if self.probe_next or not self._spans_task(r.size):
            self.antenna = self._antenna_length()
            probe = P(theta + self.antenna * self._new_direction())
            m = yield probe
            motions += 1
            moved = probe - theta
            length = float(np.linalg.norm(moved))
            r_probe = objective.residual(x_r, m)
            if length > 0:
                self._remember(moved / length, (r - r_probe) / length)
            theta, r, self._theta, self.m = probe, r_probe, probe, m
        B, D = np.array(self.directions).T, np.array(self.images).T
        dtheta = self._solve(B, D, r, theta)
        if (pull := p.limits.pull(arm, theta)) is not None:  # Remark 2's margin, in the estimated null space
            J = D @ np.linalg.pinv(B)
            dtheta = dtheta + p.limits.along(pull, J, np.linalg.pinv(J))
        target = P(theta + trust_region(dtheta, p.max_step_rad))
        m = yield target
        motions += 1
        moved = target - theta
        length = float(np.linalg.norm(moved))
        r_new = objective.residual(x_r, m)
        actual = r - r_new
        predicted = D @ np.linalg.lstsq(B, moved, rcond=None)[0] if length > 0 else np.zeros_like(r)
        miss = actual - predicted
        if 0 < length < p.tiny_step_rad:  # the residual is mostly noise: two samples, three axes
            self.noise.add_miss(miss)
        # probe again when the step went elsewhere than predicted by more than noise explains
        missed_by = float(np.linalg.norm(miss))
        self.probe_next = (
            missed_by > p.poor_prediction * float(np.linalg.norm(actual)) and missed_by > 4.0 * self._noise()
        )
        if length >= self.antenna:  # a step as long as an antenna is an antenna of its own
            self._remember(moved / length, actual / length)
        self._theta, self.m = target, m
        return StepResult(
            objective=float(r_new @ r_new) + objective.secondary(arm, target, theta),
            antenna_length=self.antenna if motions == 2 else 0.0,
            step_size=length,
            accepted=True,
            motions=motions,
        )
