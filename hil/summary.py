"""The figures of a run, from its recording: tracking error against the emulator's true pose, step rate."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from hil.errors import MessageError
from hil.keys import Keys
from hil.messages import diagnostic_values, joint_positions, stamp_ns
from hil.realtime import Realtime, assess
from hil.recording import Recorded, RecordedMessage, message_counts, read_by_key
from hil.robot import ArmSpec, read_urdf

__all__ = [
    "CONVERGENCE_THRESHOLD_M",
    "STEADY_STATE_FROM",
    "RunSummary",
    "TrackedPath",
    "analysis_keys",
    "error_key",
    "in_place",
    "joint_samples",
    "paired_reference",
    "realtime_of",
    "stamped_positions",
    "summarize",
    "tracked_path",
    "tracking_error",
]

STEADY_STATE_FROM = 0.2
"""Steady state is the last 80% of the run."""
CONVERGENCE_THRESHOLD_M = 0.010

Vector = npt.NDArray[np.float64]


@dataclass(frozen=True)
class RunSummary:
    duration_s: float
    """From the first to the last reference sample."""
    rms_error_m: float | None
    max_error_m: float | None
    convergence_time_s: float | None
    """First time after which the true position error stays under 10 mm; None if never."""
    reached_time_s: float | None
    """First time the true position error is under 10 mm; None if never."""
    iteration_rate_hz: float
    """Controller steps per second over the run."""
    iterations: int
    recorded_messages: dict[str, int]
    error_key: str
    """Key whose poses the error was measured on."""
    max_joint_speed_ratio: float | None = None
    """Fastest joint speed between consecutive joint states, over that joint's URDF velocity limit."""
    motions_per_step: float | None = None
    """Arm motions per control step, mean over the run."""
    compute_us_per_step: float | None = None
    """Time the controller computed per step, in-process, mean over the run, us."""
    max_objective: float | None = None
    """Largest objective g (m^2) the controller reported over the steady state; the paper bounds it by 2e-3."""
    realtime: Realtime | None = None
    """Whether the run kept real time, from the services' diagnostics; None in virtual time, or for a
    recording without them."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def paired_reference(t_ref: Vector, x_ref: Vector, t: Vector, x: Vector) -> tuple[Vector, Vector, Vector]:
    """(t, x_r, x) at the times `t` within the reference's span, each x paired with the newest reference."""
    inside = (t >= t_ref[0]) & (t <= t_ref[-1])
    t, x = t[inside], x[inside]
    return t, x_ref[np.searchsorted(t_ref, t, side="right") - 1], x


def tracking_error(t_ref: Vector, x_ref: Vector, t: Vector, x: Vector) -> tuple[Vector, Vector]:
    """||x_r - x|| at the times `t` within the reference's span, pairing each with the newest reference."""
    t, x_des, x = paired_reference(t_ref, x_ref, t, x)
    return t, np.linalg.norm(x - x_des, axis=1)


def convergence_time(t: Vector, err: Vector, threshold: float = CONVERGENCE_THRESHOLD_M) -> float | None:
    """Time of the first sample after which every error stays under `threshold`."""
    above = np.flatnonzero(err >= threshold)
    if above.size == 0:
        return float(t[0]) if t.size else None
    last = above[-1]
    return float(t[last + 1]) if last + 1 < t.size else None


def in_place(messages: list[RecordedMessage]) -> tuple[npt.NDArray[np.int64], Vector] | None:
    """(header stamps in ns, values) of messages that all have one fixed layout (`read_by_key`), read
    at once from their payloads without decoding each; None for any other list."""
    layout = messages[0].layout if messages else None
    if layout is None or any(m.layout is not layout for m in messages):
        return None
    return layout.decode_many([m.data for m in messages])


def stamped_positions(messages: list[RecordedMessage]) -> tuple[Vector, Vector]:
    """(header stamps in ns, positions) of pose messages with a finite position, in stamp order."""
    read = in_place(messages)
    if read is not None:
        t, x = read[0].astype(np.float64), np.ascontiguousarray(read[1][:, :3])
    else:
        t = np.array([stamp_ns(m.msg) for m in messages], dtype=np.float64)
        x = np.array([(p.x, p.y, p.z) for p in (m.msg.pose.position for m in messages)], dtype=np.float64)
        x = x.reshape(-1, 3)
    finite = np.isfinite(x).all(axis=1)
    order = np.argsort(t[finite], kind="stable")
    return t[finite][order], x[finite][order]


def error_key(counts: dict[str, int], keys: Keys) -> str:
    """The key the tracking error is taken on, given the recording's messages per key: the emulator's
    true pose when the recording has it, else (an external arm) the measured pose."""
    return keys.truth_ee_pose if counts.get(keys.truth_ee_pose) else keys.ee_pose


def analysis_keys(path: str | Path, keys: Keys) -> list[str]:
    """Every key the summary and the figures of the recording at `path` read, so one pass serves them all."""
    return [
        keys.reference_pose,
        error_key(message_counts(path), keys),
        keys.status,
        keys.command,
        keys.robot_description,
        keys.joints,
        keys.diagnostics,
    ]


@dataclass(frozen=True)
class TrackedPath:
    """The end-effector's positions within the reference's span, each paired with the newest reference."""

    t_s: Vector
    """From the first reference sample."""
    x_des: Vector
    x: Vector
    duration_s: float
    """From the first to the last reference sample."""
    t0_ns: float
    """Stamp of the first reference sample."""

    @property
    def error(self) -> Vector:
        err: Vector = np.linalg.norm(self.x_des - self.x, axis=1)
        return err


def tracked_path(recorded: Recorded, reference_key: str, pose_key: str) -> TrackedPath | None:
    """The path of the poses on `pose_key` against the reference; None without a reference or a pose."""
    t_ref, x_ref = stamped_positions(recorded[reference_key])
    t_pose, x_pose = stamped_positions(recorded[pose_key])
    if t_ref.size < 2 or t_pose.size == 0:
        return None
    t0 = t_ref[0]
    t, x_des, x = paired_reference((t_ref - t0) * 1e-9, x_ref, (t_pose - t0) * 1e-9, x_pose)
    return TrackedPath(t, x_des, x, (t_ref[-1] - t0) * 1e-9, t0)


def summarize(path: str | Path, keys: Keys, recorded: Recorded | None = None) -> RunSummary:
    """Figures of the run recorded at `path`, its messages already read if `recorded` is given (see
    `analysis_keys`); the error is taken on `error_key`."""
    counts = message_counts(path)
    truth = error_key(counts, keys)
    if recorded is None:
        recorded = read_by_key(
            path, [keys.reference_pose, truth, keys.status, keys.robot_description, keys.joints, keys.diagnostics]
        )
    realtime = realtime_of(recorded.get(keys.diagnostics, []))
    tracked = tracked_path(recorded, keys.reference_pose, truth)
    if tracked is None:
        return RunSummary(0.0, None, None, None, None, 0.0, 0, counts, truth, realtime=realtime)
    t, err, duration = tracked.t_s, tracked.error, tracked.duration_s
    steady = err[t >= STEADY_STATE_FROM * duration]
    status = [m.msg for m in recorded[keys.status]]
    status_t = (np.array([stamp_ns(s) for s in status], dtype=np.float64) - tracked.t0_ns) * 1e-9
    during = (status_t >= 0.0) & (status_t <= duration)
    iterations = int(np.count_nonzero(during))
    motions = np.array([s.motions for s in status], dtype=np.float64)[during]
    compute = np.array([s.compute_time for s in status], dtype=np.float64)[during]
    objective = np.array([s.objective for s in status], dtype=np.float64)[
        during & (status_t >= STEADY_STATE_FROM * duration)
    ]
    return RunSummary(
        duration_s=duration,
        rms_error_m=float(math.sqrt(np.mean(steady**2))) if steady.size else None,
        max_error_m=float(steady.max()) if steady.size else None,
        convergence_time_s=convergence_time(t, err),
        reached_time_s=float(t[np.argmax(below)]) if (below := err < CONVERGENCE_THRESHOLD_M).any() else None,
        iteration_rate_hz=iterations / duration if duration > 0 else 0.0,
        iterations=iterations,
        recorded_messages=counts,
        error_key=truth,
        max_joint_speed_ratio=_joint_speed_ratio(recorded[keys.robot_description], recorded[keys.joints]),
        motions_per_step=float(motions.mean()) if motions.size else None,
        compute_us_per_step=float(compute.mean() * 1e6) if compute.size else None,
        max_objective=float(objective.max()) if objective.size else None,
        realtime=realtime,
    )


def realtime_of(diagnostics: list[RecordedMessage]) -> Realtime | None:
    """The run's real-time verdict from the diagnostics recorded (None if there are none)."""
    reports: dict[str, list[dict[str, float]]] = {}
    for m in sorted(diagnostics, key=lambda m: m.log_time_ns):
        for name, values in diagnostic_values(m.msg):
            reports.setdefault(name, []).append(values)
    return assess(reports)


def joint_speed_ratio(path: str | Path, keys: Keys) -> float | None:
    """max over joints and consecutive samples of |dq/dt| / velocity limit, from the recorded joint states.

    Limits come from the URDF recorded on robot_description (the project's iiwa 14 if none was).
    """
    recorded = read_by_key(path, [keys.robot_description, keys.joints])
    return _joint_speed_ratio(recorded[keys.robot_description], recorded[keys.joints])


def joint_samples(messages: list[RecordedMessage], joint_names: Sequence[str]) -> tuple[Vector, Vector]:
    """(header stamps in ns, positions in the arm's joint order) of the joint states that fit the arm
    (`joint_positions`), in stamp order."""
    read = in_place(messages)
    if read is not None:
        names = list(messages[0].msg.name)  # every message has the first's names and lengths
        if len(names) == len(joint_names) and sorted(names) == sorted(joint_names):
            order = [names.index(n) for n in joint_names]
            q = read[1][:, : len(names)][:, order]
            finite = np.isfinite(q).all(axis=1)
            stamps = read[0][finite]
            keep = np.argsort(stamps, kind="stable")  # by the exact stamps, as the sort below
            return stamps[keep].astype(np.float64), q[finite][keep]
    samples = []
    for m in messages:
        try:
            samples.append((stamp_ns(m.msg), joint_positions(m.msg, joint_names)))
        except MessageError:
            continue
    samples.sort(key=lambda s: s[0])
    t = np.array([s[0] for s in samples], dtype=np.float64)
    return t, np.array([s[1] for s in samples], dtype=np.float64).reshape(-1, len(joint_names))


def _joint_speed_ratio(descriptions: list[RecordedMessage], joints: list[RecordedMessage]) -> float | None:
    arm = ArmSpec.from_urdf(descriptions[0].msg.data if descriptions else read_urdf())
    t_ns, q = joint_samples(joints, arm.joint_names)
    if t_ns.size < 2:
        return None
    t = t_ns * 1e-9
    dt = np.diff(t)
    keep = dt > 0
    speeds = np.abs(np.diff(q, axis=0)[keep]) / dt[keep, None]
    return float(np.max(speeds / arm.velocity)) if speeds.size else None
