"""What every controller offers the control loop, kept free of I/O.

A controller step is a generator: it yields each joint configuration it wants the arm moved to and
receives the pose measured there, so the same code runs against a Zenoh arm, a kinematic plant in a
unit test, or a recording.
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from hil.errors import ConfigError
from hil.robot import ArmSpec

__all__ = [
    "Controller",
    "LimitPull",
    "Measurement",
    "Objective",
    "StepGenerator",
    "StepResult",
    "Vector",
    "joint_limit_pull",
    "trust_region",
]

Vector = npt.NDArray[np.float64]
IDENTITY_XYZW = (0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Measurement:
    """A measured end-effector pose: position (m) and orientation as a unit quaternion (x, y, z, w)."""

    position: Vector
    orientation: Vector = field(default_factory=lambda: np.array(IDENTITY_XYZW))

    @property
    def rotation(self) -> npt.NDArray[np.float64]:
        x, y, z, w = self.orientation
        return np.asarray(pin.Quaternion(w, x, y, z).normalized().toRotationMatrix())


@dataclass(frozen=True)
class StepResult:
    """The outcome of one control step, published on `<ns>/controller/status`."""

    objective: float
    """g at the configuration kept after the step, m^2 (plus any orientation and secondary terms)."""
    antenna_length: float
    """lambda_k, rad (NaN for controllers without antennae)."""
    step_size: float
    """delta_k, rad: the joint-space length of the step taken."""
    accepted: bool
    motions: int
    """Arm motions the step commanded."""
    g_left: float = float("nan")
    g_right: float = float("nan")
    g_new: float = float("nan")


StepGenerator = Generator[Vector, Measurement, StepResult]
"""Yields a joint configuration to move to (rad), receives the pose measured there."""


@dataclass(frozen=True)
class Objective:
    """g of eq. 8, with the options Remark 2 suggests; the defaults are the paper's position-only g.

    g = ||x_r - x||^2 + w_R^2 ||log(R_r^T R)||^2 + mu ||theta - theta_k||^2 + nu sum_i b(theta_i),
    where b is zero inside the joint range less `limit_margin_rad` and grows quadratically beyond it.
    """

    orientation_weight_m: float = 0.0
    """w_R: metres of position error that one radian of orientation error weighs as (0: position only)."""
    target_orientation: tuple[float, float, float, float] = IDENTITY_XYZW
    """R_r, the flange orientation aimed at (quaternion x, y, z, w), when orientation counts."""
    velocity_weight: float = 0.0
    """mu: m^2 per rad^2 of motion from the current configuration (joint-velocity penalty)."""
    limit_weight: float = 0.0
    """nu: m^2 per rad^2 of intrusion into the joint-limit margin."""
    limit_margin_rad: float = math.radians(5.0)

    def __post_init__(self) -> None:
        for name in ("orientation_weight_m", "velocity_weight", "limit_weight", "limit_margin_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(name, f"must be a non-negative number, got {value}")

    @property
    def uses_orientation(self) -> bool:
        return self.orientation_weight_m > 0

    def residual(self, x_r: Vector, m: Measurement) -> Vector:
        """The task error: x_r - x (3), and w_R log(R^T R_r) (3 more) when orientation counts."""
        e = x_r - m.position
        if not self.uses_orientation:
            return e
        x, y, z, w = self.target_orientation
        R_r = pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()
        e_R = m.rotation @ pin.log3(m.rotation.T @ R_r)  # world-frame rotation error
        return np.concatenate([e, self.orientation_weight_m * e_R])

    def secondary(self, arm: ArmSpec, theta: Vector, theta_k: Vector) -> float:
        g = 0.0
        if self.velocity_weight:
            d = theta - theta_k
            g += self.velocity_weight * float(d @ d)
        if self.limit_weight:
            low = arm.lower + self.limit_margin_rad
            high = arm.upper - self.limit_margin_rad
            intrusion = np.maximum(low - theta, 0.0) + np.maximum(theta - high, 0.0)
            g += self.limit_weight * float(intrusion @ intrusion)
        return g

    def __call__(self, x_r: Vector, m: Measurement, arm: ArmSpec, theta: Vector, theta_k: Vector) -> float:
        r = self.residual(x_r, m)
        return float(r @ r) + self.secondary(arm, theta, theta_k)


class Controller(Protocol):
    name: str

    @property
    def theta(self) -> Vector:
        """The configuration the controller holds, rad."""

    def reset(self, theta: Vector, m: Measurement) -> None:
        """Start from the measured configuration theta and end-effector pose m."""

    def step(self, x_r: Vector) -> StepGenerator:
        """One control step towards the reference position x_r."""


@dataclass(frozen=True)
class LimitPull:
    """Remark 2's joint-limit margin for controllers with a Jacobian (estimated or modelled): joints within
    `margin_rad` of a limit are moved back, in the null space of the task, by `gain` per radian of intrusion."""

    margin_rad: float = 0.35
    gain: float = 0.05
    """Per step; 0 disables."""

    def __post_init__(self) -> None:
        for name, high in (("margin_rad", 1.5), ("gain", 1.0)):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= high):
                raise ConfigError(name, f"must be within [0, {high}], got {value}")

    def pull(self, arm: ArmSpec, theta: Vector) -> Vector | None:
        """The pull out of the margins (`joint_limit_pull`); None when it is off or no joint is in a margin,
        so that a caller need not build the Jacobian `along` takes."""
        if self.gain == 0:
            return None
        pull = joint_limit_pull(arm, theta, self.margin_rad)
        return pull if pull.any() else None

    def along(self, pull: Vector, J: npt.NDArray[np.float64], J_plus: npt.NDArray[np.float64]) -> Vector:
        """`pull`, in the null space of the task (I - J^+ J), times the gain."""
        null = np.eye(pull.size) - J_plus @ J
        return np.asarray(self.gain * (null @ pull), dtype=np.float64)

    def step(self, arm: ArmSpec, theta: Vector, J: npt.NDArray[np.float64], J_plus: npt.NDArray[np.float64]) -> Vector:
        """The null-space motion (I - J^+ J) gain pull."""
        if self.gain == 0:
            return np.zeros(arm.dof)
        return self.along(joint_limit_pull(arm, theta, self.margin_rad), J, J_plus)


def joint_limit_pull(arm: ArmSpec, theta: Vector, margin_rad: float) -> Vector:
    """Per joint, how far it has intruded into the margin by its nearer limit, signed back to the middle."""
    margin = np.minimum(theta - arm.lower, arm.upper - theta)
    centre = (arm.lower + arm.upper) / 2
    return np.asarray(-np.sign(theta - centre) * np.maximum(margin_rad - margin, 0.0), dtype=np.float64)


def trust_region(dtheta: Vector, max_step_rad: float) -> Vector:
    """dtheta shortened to at most max_step_rad (joint-space norm)."""
    length = float(np.linalg.norm(dtheta))
    return dtheta * (max_step_rad / length) if length > max_step_rad else dtheta
