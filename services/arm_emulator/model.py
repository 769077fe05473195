"""The emulated arm, free of I/O: latency, velocity-limited motion, calibration error, pose-sensor noise."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from hil.kinematics import Kinematics, quat_xyzw
from hil.robot import ArmSpec
from services.arm_emulator.profile import Actuation, Calibration, Sensor

__all__ = ["Motion", "PoseSensor", "true_kinematics"]

Vector = npt.NDArray[np.float64]


@dataclass(frozen=True)
class _Segment:
    """A straight joint-space move from q0 (at t0) to q1, all joints arriving together after `duration_ns`."""

    t0: int
    q0: Vector
    q1: Vector
    duration_ns: int
    seq: int

    def at(self, t: int) -> Vector:
        if t >= self.t0 + self.duration_ns:
            return self.q1
        s = max(0.0, (t - self.t0) / self.duration_ns)
        return self.q0 + s * (self.q1 - self.q0)

    def velocity(self, t: int) -> Vector:
        if not (self.t0 <= t < self.t0 + self.duration_ns):
            return np.zeros_like(self.q0)
        return (self.q1 - self.q0) / (self.duration_ns * 1e-9)


class Motion:
    """Joint positions that follow commands after an actuation latency, within the joint limits.

    A command takes effect `latency` after it arrives (never before an earlier one, nor before the time
    the arm has advanced to: what it has shown up to then stays as shown), is saturated into
    the position limits (eq. 11), and is reached by a straight joint-space move at the velocity limits
    (the slowest joint sets the pace), or at once when velocity limits are off. Holds the initial
    configuration until the first command takes effect.
    """

    def __init__(self, arm: ArmSpec, q0: Vector, actuation: Actuation, rng: np.random.Generator) -> None:
        self.arm = arm
        self.actuation = actuation
        self.rng = rng
        self._segment = _Segment(0, arm.saturate(np.asarray(q0, dtype=np.float64)), arm.saturate(q0), 0, -1)
        self._pending: deque[tuple[int, int, Vector]] = deque()
        self._last_due = 0
        self._advanced_ns = 0
        self._reached_before = -1
        self._reached_before_ns = 0
        self.applied = 0
        self._velocity = arm.velocity * actuation.velocity_scale

    def latency_ns(self) -> int:
        a = self.actuation
        if a.latency_jitter_s == 0.0:
            latency = a.latency_s
        elif a.latency_distribution == "uniform":
            latency = a.latency_s + self.rng.uniform(-a.latency_jitter_s, a.latency_jitter_s)
        else:
            latency = max(0.0, self.rng.normal(a.latency_s, a.latency_jitter_s))
        return round(latency * 1e9)

    def min_latency_ns(self) -> int:
        """The shortest latency `latency_ns` can give: until then, a command arriving now moves nothing."""
        a = self.actuation
        if a.latency_jitter_s == 0.0:
            return round(a.latency_s * 1e9)
        return round((a.latency_s - a.latency_jitter_s) * 1e9) if a.latency_distribution == "uniform" else 0

    @property
    def last_target(self) -> Vector:
        """Where the latest command accepted so far sends the arm."""
        return self._pending[-1][2] if self._pending else self._segment.q1

    def submit(self, t_arrival_ns: int, seq: int, q_cmd: Vector) -> None:
        # commands act in the order they came; one stamped on arrival but accepted only after the arm has
        # sampled later times (its thread stalled in between) acts from then, not in what was published
        due = max(t_arrival_ns + self.latency_ns(), self._last_due, self._advanced_ns)
        self._last_due = due
        self._pending.append((due, seq, self.arm.saturate(q_cmd)))

    def _duration_ns(self, start: Vector, target: Vector) -> int:
        if not self.actuation.velocity_limits:
            return 0
        return math.ceil(float(np.max(np.abs(target - start) / self._velocity)) * 1e9)

    def advance(self, t_ns: int) -> None:
        """Start every motion due by `t_ns`, each from where the arm was at its start time."""
        self._advanced_ns = max(self._advanced_ns, t_ns)
        while self._pending and self._pending[0][0] <= t_ns:
            due, seq, target = self._pending.popleft()
            previous = self._segment
            if due >= previous.t0 + previous.duration_ns:
                self._reached_before, self._reached_before_ns = previous.seq, previous.duration_ns
            start = previous.at(due)
            self._segment = _Segment(due, start, target, self._duration_ns(start, target), seq)
            self.applied += 1

    def reached_at(self) -> tuple[int, int]:
        """(sequence, time) of the latest command accepted and when the arm will have reached it, if no
        other command comes: what a controller waiting for it waits for."""
        segment = self._segment
        for due, seq, target in self._pending:
            start = segment.at(due)
            segment = _Segment(due, start, target, self._duration_ns(start, target), seq)
        return segment.seq, segment.t0 + segment.duration_ns

    def position(self, t_ns: int) -> Vector:
        return self._segment.at(t_ns)

    def velocity(self, t_ns: int) -> Vector:
        return self._segment.velocity(t_ns)

    def next_event_ns(self, t_ns: int) -> int | None:
        """When, after t_ns, a command next takes effect or the current motion ends (None if neither)."""
        events = [self._pending[0][0]] if self._pending else []
        end = self._segment.t0 + self._segment.duration_ns
        if end > t_ns:
            events.append(end)
        return min(events) if events else None

    def reached_seq(self, t_ns: int) -> int:
        """Sequence of the last command whose target the arm had reached at `t_ns` (-1 if none)."""
        return self.reached(t_ns)[0]

    def reached(self, t_ns: int) -> tuple[int, int]:
        """(sequence, motion time in ns) of the last command whose target the arm had reached at `t_ns`
        ((-1, 0) if none)."""
        segment = self._segment
        if t_ns >= segment.t0 + segment.duration_ns:
            return segment.seq, segment.duration_ns
        return self._reached_before, self._reached_before_ns


def limit_step(q_from: Vector, q_to: Vector, max_step: float) -> tuple[Vector, bool]:
    """q_to, or the point towards it from q_from whose largest joint step is `max_step` (0: no limit);
    and whether it was shortened."""
    step = q_to - q_from
    largest = float(np.max(np.abs(step))) if step.size else 0.0
    if max_step <= 0.0 or largest <= max_step:
        return q_to, False
    return q_from + step * (max_step / largest), True


def true_kinematics(urdf: str, calibration: Calibration) -> tuple[Kinematics, Vector]:
    """The arm as it really is: the URDF with each joint origin lengthened by its link offset.

    Also returns the joint zero offsets (rad) to add to encoder readings to get the true angles.
    """
    kin = Kinematics(urdf)
    for joint_id, offset in enumerate(calibration.link_offsets_m, start=1):
        placement = kin.model.jointPlacements[joint_id]
        length = float(np.linalg.norm(placement.translation))
        if length > 0:
            placement.translation = placement.translation * (1.0 + offset / length)
        kin.model.jointPlacements[joint_id] = placement
    kin.data = kin.model.createData()
    offsets = np.radians(np.array(calibration.joint_offsets_deg or np.zeros(kin.dof), dtype=np.float64))
    return kin, offsets


class PoseSensor:
    """A pose sensor with independent Gaussian noise on position and orientation, and lost samples."""

    def __init__(self, sensor: Sensor, rng: np.random.Generator) -> None:
        self.sigma_p = sensor.noise_position_m
        self.sigma_r = math.radians(sensor.noise_orientation_deg)
        self.drop_probability = sensor.drop_probability
        self.rng = rng

    def measure(self, oMee: pin.SE3) -> tuple[Vector, Vector] | None:
        """Noisy (position, quaternion x y z w) of the true flange pose oMee, or None if the sample is lost."""
        if self.drop_probability and self.rng.random() < self.drop_probability:
            return None
        p = oMee.translation + self.rng.normal(0.0, self.sigma_p, 3)
        R = oMee.rotation @ pin.exp3(self.rng.normal(0.0, self.sigma_r, 3))
        return p, quat_xyzw(R)
