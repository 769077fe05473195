"""baornn-kalman: beetle-antennae search whose antennae and steps feed two Kalman filters, for an arm that
is slow to answer and a sensor that is noisy.

Model-free like Algorithm 1 (no model, pose feedback only). What it estimates, it estimates from the
arm's measured motion:

- The Jacobian, as the state of a Kalman filter (Qian and Su, 2002; recursive least squares with a
  random walk instead of forgetting, as Hosoda and Asada, 1994): every motion, antenna or step, is an
  observation of J times the motion, weighed by the sensor noise, and J drifts with the motion as the
  arm's configuration changes.
- The flange position, as the state of a second Kalman filter whose prediction is the motion commanded
  times the estimated J, with J's own uncertainty as its process noise: a noisy sensor's error is
  averaged over many steps, not chased. An innovation beyond what the filter expects widens its
  variance at once (covariance matching), so a misprediction is trusted less until the measurements
  agree again.
- The reference's motion per arm motion, so a step aims where the reference will be when the step's
  pose is measured (the moving-target term of Piepmeier et al.'s dynamic Broyden method, 2004; a Smith
  predictor's view of the latency).

An antenna is sent out only where J is uncertain: along the direction of joint space the filter knows
worst, and as long as the sensor noise requires (`snr` times the estimated noise over the sensitivity).
Every other step is one motion. Steps are the ridge least squares of J dtheta = r, joints kept inside
their limits (as `baornn-secant`'s), with Remark 2's margin in J's null space.
"""

from __future__ import annotations

from collections.abc import Generator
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
from services.controller.secant import NoiseEstimate, held_least_squares

__all__ = ["BaornnKalman", "KalmanParams"]

Matrix = npt.NDArray[np.float64]

_TYPICAL_SENSITIVITY = 0.5  # m/rad: flange displacement per radian of joint motion, before any is measured
_MOST_UNCERTAIN = 100.0 * _TYPICAL_SENSITIVITY**2  # (m/rad)^2: a bound on J's variance per direction, on average
_SURPRISE = 4.0  # innovation over its expected size (chi-squared per axis) beyond which the variances grow
_LEAD_SMOOTHING = 0.3  # weight of the newest step in the reference's motion per arm motion


@dataclass(frozen=True)
class KalmanParams:
    min_antenna_rad: float = 0.002
    max_antenna_rad: float = 0.03
    """Bounds of the antenna length, rad."""
    snr: float = 5.0
    """Antenna displacement over the estimated sensor noise."""
    noise_prior_m: float = 1e-3
    """Sensor noise assumed until measured, m; conservative, so early antennae are long."""
    tiny_step_rad: float = 0.002
    """Steps shorter than this estimate the sensor noise from their prediction residual, rad."""
    uncertain: float = 0.3
    """Send an antenna when J's worst-known direction is this uncertain, as a fraction of the sensitivity."""
    jacobian_drift: float = 1.0
    """How fast J may change with the motion (its random walk), m/rad per rad of joint motion."""
    max_step_rad: float = 0.3
    """Trust region of a step, rad."""
    ridge: float = 0.01
    """Regularisation of the step's least squares, m^2/rad^2 (damping, like DLS)."""
    lead_motions: float = 1.0
    """Arm motions ahead of the last reference the step aims at (0: none)."""
    filtered: bool = True
    """Steps start from the filtered position; False: from the raw measurement."""
    limits: LimitPull = field(default_factory=LimitPull)
    """Null-space pull away from the joint limits, on the estimated Jacobian."""
    stop_rad: float = 0.05
    """Steps keep joints this far inside their limits, redistributing the motion to the others, rad."""
    objective: Objective = field(default_factory=Objective)

    def __post_init__(self) -> None:
        check_range("min_antenna_rad", self.min_antenna_rad, 1e-5, 1.0, "rad")
        check_range("max_antenna_rad", self.max_antenna_rad, self.min_antenna_rad, 1.0, "rad")
        check_range("snr", self.snr, 0.0, 1000.0)
        check_range("noise_prior_m", self.noise_prior_m, 0.0, 0.1, "m")
        check_range("tiny_step_rad", self.tiny_step_rad, 0.0, 1.0, "rad")
        check_range("uncertain", self.uncertain, 1e-3, 10.0)
        check_range("jacobian_drift", self.jacobian_drift, 0.0, 100.0)
        check_range("max_step_rad", self.max_step_rad, 1e-4, 3.0, "rad")
        check_range("ridge", self.ridge, 0.0, 10.0)
        check_range("lead_motions", self.lead_motions, 0.0, 10.0)
        check_range("stop_rad", self.stop_rad, 0.0, 0.5, "rad")


class BaornnKalman:
    name = "baornn-kalman"

    def __init__(self, arm: ArmSpec, params: KalmanParams, rng: np.random.Generator) -> None:
        self.arm, self.params, self.rng = arm, params, rng
        self._theta = np.zeros(arm.dof)
        self.reset(self._theta, Measurement(np.zeros(3)))

    @property
    def theta(self) -> Vector:
        return self._theta

    def reset(self, theta: Vector, m: Measurement) -> None:
        p, dof = self.params, self.arm.dof
        self._theta = self.arm.saturate(np.asarray(theta, dtype=np.float64))
        self.m = m
        """The latest measurement as it came."""
        self.noise = NoiseEstimate(p.noise_prior_m)
        task = 6 if p.objective.uses_orientation else 3
        self.J = np.zeros((task, dof))
        """The estimated Jacobian of the task (position, and weighted orientation), m/rad."""
        self.J_cov = _TYPICAL_SENSITIVITY**2 * np.eye(dof)
        """The covariance of each of J's rows (the same for all: one regressor, the motion), (m/rad)^2."""
        self.x = np.array(m.position, dtype=np.float64)
        """The filtered flange position, m."""
        self.x_var = self.noise.std**2
        """Its variance per axis, m^2."""
        self.x_r: Vector | None = None
        self.reference_motion = np.zeros(3)
        """The reference's motion per arm motion, m (smoothed over steps)."""
        self.motions = 1
        """Arm motions of the last step."""
        self.antenna = p.max_antenna_rad

    # The filters

    def _estimate(self, m: Measurement) -> Measurement:
        """The measured pose with the filtered position in it."""
        return Measurement(self.x, m.orientation) if self.params.filtered else m

    def _sensitivity(self) -> float:
        """Flange displacement per radian, m/rad: J's mean singular value once J is known, a typical one before."""
        s = np.linalg.svd(self.J[:3], compute_uv=False)
        return float(np.mean(s)) if s[0] > 0 else _TYPICAL_SENSITIVITY

    def _observe(self, moved: Vector, displacement: Vector, m: Measurement) -> float:
        """One motion `moved` and the task displacement measured from the filtered pose to m: both filters
        predict and correct. Returns the innovation over its expected size (chi-squared per axis)."""
        p = self.params
        noise = self.noise.std**2
        J_var = float(moved @ self.J_cov @ moved)  # the prediction's variance from J's
        predicted = self.J @ moved
        innovation = displacement - predicted
        x_prior = self.x_var + J_var
        surprise = float(innovation[:3] @ innovation[:3]) / (3.0 * (x_prior + noise))
        if surprise > _SURPRISE:  # the prediction is worse than the filters think: trust it less, now
            widen = max(1.0, min(surprise, _MOST_UNCERTAIN * moved.size / float(np.trace(self.J_cov))))
            self.J_cov *= widen  # no more uncertain than knowing nothing of J, a hundredfold
            x_prior *= widen
            J_var *= widen
        # J: observed through the motion, each row with the same gain (Kalman; RLS without forgetting)
        gain = self.J_cov @ moved / (J_var + self.x_var + noise)
        self.J += np.outer(innovation, gain)
        self.J_cov -= np.outer(gain, moved @ self.J_cov)
        self.J_cov += (p.jacobian_drift * float(np.linalg.norm(moved))) ** 2 * np.eye(moved.size)
        # the position: moved as predicted, corrected by the measurement
        k = x_prior / (x_prior + noise) if x_prior + noise > 0 else 1.0
        self.x = self.x + predicted[:3] + k * innovation[:3]
        self.x_var = (1.0 - k) * x_prior
        self.m = m
        return surprise

    def _lead(self, x_r: Vector) -> None:
        """Follow the reference's motion per arm motion, from the last step's reference to this one's."""
        if self.x_r is not None:
            self.reference_motion += _LEAD_SMOOTHING * ((x_r - self.x_r) / self.motions - self.reference_motion)
        self.x_r = x_r.copy()

    # The antennae and the steps

    def _antenna(self) -> Vector | None:
        """The antenna to send out, or None when J is known well enough in every direction."""
        p = self.params
        sensitivity = self._sensitivity()
        enough = (p.uncertain * sensitivity) ** 2
        if float(np.trace(self.J_cov)) < enough:  # no eigenvalue is larger than the sum of them all
            return None
        variances, directions = np.linalg.eigh(self.J_cov)
        if variances[-1] < enough:
            return None
        self.antenna = float(
            np.clip(p.snr * self.noise.std / max(sensitivity, 1e-3), p.min_antenna_rad, p.max_antenna_rad)
        )
        sign = 1.0 if self.rng.random() < 0.5 else -1.0
        return np.asarray(sign * self.antenna * directions[:, -1], dtype=np.float64)

    def _move(self, theta: Vector, target: Vector, aim: Vector) -> Generator[Vector, Measurement, Measurement]:
        """Move from theta to target and observe the motion; yields target, receives its pose."""
        m_before, estimate = self.m, self._estimate(self.m)
        m = yield target
        moved = target - theta
        objective = self.params.objective
        r_before = objective.residual(aim, estimate)
        displacement = r_before - objective.residual(aim, m)  # from the filtered pose to the measured one
        if 0 < float(np.linalg.norm(moved)) < self.params.tiny_step_rad:  # mostly noise: between two measurements
            self.noise.add_miss(objective.residual(aim, m_before) - objective.residual(aim, m) - self.J @ moved)
        if not self.params.filtered:
            displacement = objective.residual(aim, m_before) - objective.residual(aim, m)
        self._observe(moved, displacement, m)
        self._theta = target
        return m

    def step(self, x_r: Vector) -> StepGenerator:
        p, P, arm = self.params, self.arm.saturate, self.arm
        objective = p.objective
        self._lead(x_r)
        motions = 0
        if (antenna := self._antenna()) is not None:
            theta = self._theta
            yield from self._move(theta, P(theta + antenna), x_r)
            motions += 1
        theta = self._theta
        aim = x_r + (p.lead_motions + motions) * self.reference_motion
        r = objective.residual(aim, self._estimate(self.m))
        J = self.J
        dtheta = held_least_squares(arm, np.eye(arm.dof), J, r, theta, p.ridge + objective.velocity_weight, p.stop_rad)
        if (pull := p.limits.pull(arm, theta)) is not None:  # Remark 2's margin, in the estimated null space
            dtheta = dtheta + p.limits.along(pull, J, np.asarray(np.linalg.pinv(J), dtype=np.float64))
        target = P(theta + trust_region(dtheta, p.max_step_rad))
        m = yield from self._move(theta, target, aim)
        motions += 1
        self.motions = motions
        r_new = objective.residual(x_r, self._estimate(m))
        return StepResult(
            objective=float(r_new @ r_new) + objective.secondary(arm, target, theta),
            antenna_length=self.antenna if motions == 2 else 0.0,
            step_size=float(np.linalg.norm(target - theta)),
            accepted=True,
            motions=motions,
        )
