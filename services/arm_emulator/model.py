"""The emulated arm, free of I/O: command validation, actuation latency, saturation, pose-sensor noise."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from hil.errors import ConfigError
from hil.robot import ArmSpec

__all__ = ["Actuator", "EmulatorParams", "PoseSensor", "quat_xyzw"]

Vector = npt.NDArray[np.float64]


@dataclass(frozen=True)
class EmulatorParams:
    latency_s: float = 1e-3
    """Actuation latency: a command takes effect this long after it arrives, s."""
    sensor_rate_hz: float = 1000.0
    """Rate of joint-state and pose samples, Hz."""
    noise_position_m: float = 1e-4
    """Standard deviation of the measured position, per axis, m."""
    noise_orientation_rad: float = math.radians(0.05)
    """Standard deviation of the measured orientation, per rotation axis, rad."""
    seed: int = 0

    def __post_init__(self) -> None:
        checks = {
            "latency": (self.latency_s, 0.0 <= self.latency_s <= 1.0, "within [0, 1] s"),
            "sensor_rate": (self.sensor_rate_hz, 0.0 < self.sensor_rate_hz <= 10_000.0, "within (0, 10000] Hz"),
            "noise_position": (self.noise_position_m, 0.0 <= self.noise_position_m <= 0.1, "within [0, 0.1] m"),
            "noise_orientation": (
                self.noise_orientation_rad,
                0.0 <= self.noise_orientation_rad <= 0.5,
                "within [0, 0.5] rad",
            ),
        }
        for name, (value, ok, bounds) in checks.items():
            if not (math.isfinite(value) and ok):
                raise ConfigError(name, f"must be {bounds}, got {value}")

    @property
    def sensor_period_ns(self) -> int:
        return round(1e9 / self.sensor_rate_hz)


class Actuator:
    """Joint positions that follow commands after a fixed latency, saturated into the limits (eq. 11).

    Holds the initial configuration until the first command takes effect.
    """

    def __init__(self, arm: ArmSpec, q0: Vector, latency_s: float) -> None:
        self.arm = arm
        self.q = arm.saturate(np.asarray(q0, dtype=np.float64))
        self.applied_seq = -1
        self.applied = 0
        self._latency_ns = round(latency_s * 1e9)
        self._pending: deque[tuple[int, int, Vector]] = deque()

    def submit(self, t_arrival_ns: int, seq: int, q_cmd: Vector) -> None:
        self._pending.append((t_arrival_ns + self._latency_ns, seq, self.arm.saturate(q_cmd)))

    def advance(self, t_ns: int) -> None:
        """Apply every command due by `t_ns`, in arrival order."""
        while self._pending and self._pending[0][0] <= t_ns:
            _, self.applied_seq, self.q = self._pending.popleft()
            self.applied += 1


class PoseSensor:
    """A pose sensor with independent Gaussian noise on position and on orientation."""

    def __init__(self, params: EmulatorParams, rng: np.random.Generator) -> None:
        self.sigma_p = params.noise_position_m
        self.sigma_r = params.noise_orientation_rad
        self.rng = rng

    def measure(self, oMee: pin.SE3) -> tuple[Vector, Vector]:
        """Noisy (position, quaternion x y z w) of the true flange pose oMee."""
        p = oMee.translation + self.rng.normal(0.0, self.sigma_p, 3)
        R = oMee.rotation @ pin.exp3(self.rng.normal(0.0, self.sigma_r, 3))
        return p, quat_xyzw(R)


def quat_xyzw(R: npt.NDArray[np.float64]) -> Vector:
    return np.asarray(pin.Quaternion(R).coeffs(), dtype=np.float64)  # Eigen's order is x, y, z, w
