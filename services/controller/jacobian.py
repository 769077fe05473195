"""Jacobian baselines: resolved-rate control with the nominal model (`pinv`, `dls`), and `broyden`,
which estimates the Jacobian from the arm's observed motion and uses no model.

Each step moves the arm once: dtheta = J^+ (gain r) for the task residual r (closed-loop inverse
kinematics on the measured pose), plus a joint-limit pull in the null space of J.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from hil.kinematics import Kinematics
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

__all__ = ["Broyden", "BroydenParams", "ResolvedRate", "ResolvedRateParams", "damped_pinv", "resolved_rate"]

Matrix = npt.NDArray[np.float64]


def damped_pinv(J: Matrix, damping: float) -> Matrix:
    """J^T (J J^T + damping^2 I)^-1; the Moore-Penrose pseudo-inverse (through an SVD) when damping is 0."""
    if damping == 0.0:
        return np.asarray(np.linalg.pinv(J))
    return np.asarray(J.T @ np.linalg.inv(J @ J.T + damping**2 * np.eye(J.shape[0])))


def resolved_rate(
    arm: ArmSpec, theta: Vector, J: Matrix, r: Vector, gain: float, damping: float, max_step: float, limits: LimitPull
) -> Vector:
    """theta + J^+ (gain r) plus the joint-limit pull in the null space of J, within the trust region and limits."""
    J_plus = damped_pinv(J, damping)
    dtheta = J_plus @ (gain * r) + limits.step(arm, theta, J, J_plus)
    return arm.saturate(theta + trust_region(dtheta, max_step))


@dataclass(frozen=True)
class ResolvedRateParams:
    gain: float = 1.0
    """Fraction of the measured error corrected per step."""
    damping_m: float = 0.0
    """Damping of the least squares, m (0: plain pseudo-inverse)."""
    max_step_rad: float = 0.3
    """Trust region of a step, rad."""
    limits: LimitPull = field(default_factory=LimitPull)
    objective: Objective = field(default_factory=Objective)

    def __post_init__(self) -> None:
        check_range("gain", self.gain, 0.0, 2.0)
        check_range("damping_m", self.damping_m, 0.0, 10.0, "m")
        check_range("max_step_rad", self.max_step_rad, 1e-4, 3.0, "rad")


def _task_jacobian(kin: Kinematics, theta: Vector, objective: Objective) -> Matrix:
    J = kin.jacobian(theta)
    if not objective.uses_orientation:
        return J[:3]
    return np.vstack([J[:3], objective.orientation_weight_m * J[3:]])


class ResolvedRate:
    """`pinv` (damping 0) or `dls`: the nominal model's Jacobian at the current configuration."""

    def __init__(self, name: str, arm: ArmSpec, kin: Kinematics, params: ResolvedRateParams) -> None:
        self.name, self.arm, self.kin, self.params = name, arm, kin, params
        self._theta = np.zeros(arm.dof)
        self.m = Measurement(np.zeros(3))

    @property
    def theta(self) -> Vector:
        return self._theta

    def reset(self, theta: Vector, m: Measurement) -> None:
        self._theta, self.m = self.arm.saturate(np.asarray(theta, dtype=np.float64)), m

    def step(self, x_r: Vector) -> StepGenerator:
        p, theta = self.params, self._theta
        r = p.objective.residual(x_r, self.m)
        J = _task_jacobian(self.kin, theta, p.objective)
        target = resolved_rate(self.arm, theta, J, r, p.gain, p.damping_m, p.max_step_rad, p.limits)
        self.m = yield target
        self._theta = target
        r_new = p.objective.residual(x_r, self.m)
        return StepResult(
            objective=float(r_new @ r_new),
            antenna_length=math.nan,
            step_size=float(np.linalg.norm(target - theta)),
            accepted=True,
            motions=1,
        )


@dataclass(frozen=True)
class BroydenParams:
    probe_rad: float = 0.01
    """Length of the finite-difference probe per joint that starts the estimate, rad."""
    damping_m: float = 0.05
    """Damping of the least squares, m."""
    gain: float = 1.0
    min_update_rad: float = 0.005
    """Steps shorter than this do not update the estimate (their displacement is mostly noise), rad."""
    max_step_rad: float = 0.3
    """Trust region of a step, rad."""
    restart_error_m: float = 0.02
    patience: int = 50
    """Steps without a tenth less error, above restart_error_m, before the estimate is probed afresh."""
    limits: LimitPull = field(default_factory=LimitPull)
    objective: Objective = field(default_factory=Objective)

    def __post_init__(self) -> None:
        check_range("restart_error_m", self.restart_error_m, 0.0, 10.0, "m")
        check_range("patience", self.patience, 1, 100_000)
        check_range("probe_rad", self.probe_rad, 1e-5, 1.0, "rad")
        check_range("damping_m", self.damping_m, 0.0, 10.0, "m")
        check_range("gain", self.gain, 0.0, 2.0)
        check_range("min_update_rad", self.min_update_rad, 0.0, 1.0, "rad")
        check_range("max_step_rad", self.max_step_rad, 1e-4, 3.0, "rad")


class Broyden:
    """Model-free: the Jacobian from one probe per joint at start, then a rank-1 Broyden update
    `J += (dr - J dtheta) dtheta^T / |dtheta|^2` from every step's observed motion.

    A rank-1 update learns only along the directions the steps take, so an estimate started at a
    singular configuration (the home pose: joints 1, 3, 5 and 7 turn about the flange's own axis) can
    stall; when the error stays above `restart_error_m` without falling by a tenth over `patience`
    steps, the estimate is probed afresh where the arm is."""

    name = "broyden"

    def __init__(self, arm: ArmSpec, params: BroydenParams) -> None:
        self.arm, self.params = arm, params
        self._theta = np.zeros(arm.dof)
        self.m = Measurement(np.zeros(3))
        self.J: Matrix | None = None
        self.errors: list[float] = []

    @property
    def theta(self) -> Vector:
        return self._theta

    def reset(self, theta: Vector, m: Measurement) -> None:
        self._theta, self.m, self.J = self.arm.saturate(np.asarray(theta, dtype=np.float64)), m, None
        self.errors = []

    def _stalled(self, error: float) -> bool:
        p = self.params
        self.errors.append(error)
        del self.errors[: -p.patience - 1]
        return len(self.errors) > p.patience and error > p.restart_error_m and error > 0.9 * self.errors[0]

    def step(self, x_r: Vector) -> StepGenerator:
        p, arm, objective = self.params, self.arm, self.params.objective
        theta, r = self._theta, objective.residual(x_r, self.m)
        motions = 0
        if self.J is None:  # one probe per joint, from theta
            columns = []
            for i in range(arm.dof):
                probe = theta.copy()
                probe[i] += p.probe_rad if probe[i] + p.probe_rad <= arm.upper[i] else -p.probe_rad
                m = yield probe
                motions += 1
                columns.append((r - objective.residual(x_r, m)) / (probe[i] - theta[i]))
            self.J = np.array(columns).T
            m = yield theta
            motions += 1
            self.m, r = m, objective.residual(x_r, m)
        J = self.J
        target = resolved_rate(arm, theta, J, r, p.gain, p.damping_m, p.max_step_rad, p.limits)
        m = yield target
        motions += 1
        moved = target - theta
        r_new = objective.residual(x_r, m)
        if float(moved @ moved) >= p.min_update_rad**2:
            self.J = J + np.outer((r - r_new) - J @ moved, moved) / float(moved @ moved)
        if self._stalled(float(np.linalg.norm(r_new[:3]))):
            self.J, self.errors = None, []
        self._theta, self.m = target, m
        return StepResult(
            objective=float(r_new @ r_new),
            antenna_length=math.nan,
            step_size=float(np.linalg.norm(moved)),
            accepted=True,
            motions=motions,
        )
