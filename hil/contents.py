"""What a recording holds, whoever made it: the project's recorder or `ros2 bag record` on a real arm.

Each role's topic with its count and rate, the joint positions against the arm's limits and its joint
speeds against theirs, the measured end-effector path, and for each figure it cannot give, the topic
that would give it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from hil.errors import MessageError
from hil.keys import Keys, Role
from hil.messages import joint_positions, pose_position, stamp_ns
from hil.recording import Recorded, message_counts, metadata
from hil.rmw import ROS_TOPICS, RosNames, read_remap
from hil.robot import ArmSpec, read_urdf

__all__ = ["FIGURES", "Contents", "contents", "recorded_keys"]

FIGURES: Final = (
    ("tracking error", (Role.REFERENCE, Role.EE_POSE)),
    ("control steps", (Role.STATUS,)),
    ("joint positions and speeds", (Role.JOINTS,)),
    ("end-effector path", (Role.EE_POSE,)),
    ("joint limits from the arm's own URDF", (Role.DESCRIPTION,)),
)
"""Each figure and the roles it needs."""


def recorded_keys(path: str | Path, ns: str | None, ros_namespace: str | None, ros_remap: str | None) -> Keys:
    """The keys the recording at `path` holds its roles on: the ROS 2 topics (with `--ros-namespace` or
    `--ros-remap`, or when its recorder says it was on the rmw_zenoh wire, or when it has a role's default
    ROS 2 topic and no key of the hil wire), else the hil wire's keys under `ns`."""
    keys = Keys(ns) if ns else Keys()
    if ros_namespace or ros_remap:
        names = RosNames(namespace=ros_namespace or "/", remap=read_remap(ros_remap) if ros_remap else ())
        return _ros_keys(keys.ns, names)
    run = metadata(path).get("hil_run", {})
    if run.get("wire") == "rmw_zenoh":
        remap = tuple(tuple(rule.split(":=", 1)) for rule in run.get("ros_remap", "").split() if ":=" in rule)
        names = RosNames(int(run.get("ros_domain", "0")), run.get("ros_namespace", "/"), remap)  # type: ignore[arg-type]
        return _ros_keys(keys.ns, names)
    counts = message_counts(path)
    if not any(k.startswith(keys.ns + "/") for k in counts):
        ros = _ros_keys(keys.ns, RosNames())
        if any(ros.of(role) in counts for role in ROS_TOPICS):
            return ros
    return keys


def _ros_keys(ns: str, names: RosNames) -> Keys:
    """The keys a recording made on the rmw_zenoh wire, or by `ros2 bag record`, holds the roles on."""
    return Keys(ns, tuple(names.keys_by_role().items()), ros=names).recorded()


@dataclass
class Contents:
    topics: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Role -> its topic, messages and rate."""
    joints: dict[str, Any] | None = None
    pose_path: dict[str, Any] | None = None
    missing: list[str] = field(default_factory=list)
    """One line per figure the recording cannot give, naming the topic it lacks."""

    def lines(self) -> list[str]:
        out = []
        for role, t in self.topics.items():
            if t["messages"]:
                rate = f", {t['rate_hz']:.1f} Hz" if t["rate_hz"] else ""
                out.append(f"  {t['topic']}: {t['messages']} messages{rate} ({role})")
        if self.joints is not None:
            j = self.joints
            out.append(
                f"  joints: {j['samples']} samples, {j['beyond_limits']} beyond the position limits, fastest "
                f"{j['max_speed_ratio']:.2f} x its velocity limit ({j['limits_from']})"
                if j["max_speed_ratio"] is not None
                else f"  joints: {j['samples']} samples, {j['beyond_limits']} beyond the position limits"
            )
            if j.get("names_note"):
                out.append(f"  joints: {j['names_note']}")
        if self.pose_path is not None:
            p = self.pose_path
            extent = " x ".join(f"{e * 1e3:.0f}" for e in p["extent_m"])
            out.append(
                f"  end-effector path: {p['length_m'] * 1e3:.0f} mm long over {p['duration_s']:.1f} s, {extent} mm"
            )
        out += [f"  {line}" for line in self.missing]
        return out

    def to_json(self) -> dict[str, Any]:
        return {"topics": self.topics, "joints": self.joints, "pose_path": self.pose_path, "missing": self.missing}


def contents(path: str | Path, keys: Keys, recorded: Recorded) -> Contents:
    """What the recording at `path` holds, from its messages on `keys` already read (`recorded`)."""
    counts = message_counts(path)
    out = Contents()
    for role in ROS_TOPICS:
        key = keys.of(role)
        times = np.sort(np.array([m.log_time_ns for m in recorded.get(key, [])], dtype=np.float64)) * 1e-9
        n = counts.get(key, 0)
        rate = (times.size - 1) / (times[-1] - times[0]) if times.size > 1 and times[-1] > times[0] else None
        out.topics[role] = {"topic": "/" + key, "messages": n, "rate_hz": rate}
    present = {role for role, t in out.topics.items() if t["messages"]}
    for figure, roles in FIGURES:
        lacking = [r for r in roles if r not in present]
        if lacking:
            what = " and ".join(f"/{keys.of(r)} ({r})" for r in lacking)
            consequence = "the project's iiwa 14 URDF stands in" if figure.startswith("joint limits") else "not given"
            out.missing.append(f"{figure}: {consequence}, the recording has no {what}")
    descriptions = recorded.get(keys.robot_description, [])
    arm = ArmSpec.from_urdf(descriptions[0].msg.data if descriptions else read_urdf())
    limits_from = "the recording's robot_description" if descriptions else "the project's iiwa 14 URDF"
    out.joints = _joints(recorded.get(keys.joints, []), arm, limits_from)
    out.pose_path = _pose_path(recorded.get(keys.ee_pose, []))
    return out


def _joints(messages: list[Any], arm: ArmSpec, limits_from: str) -> dict[str, Any] | None:
    samples, note = [], ""
    for m in messages:
        try:
            q = joint_positions(m.msg, arm.joint_names)
        except MessageError:
            if len(m.msg.position) != arm.dof:
                continue
            q = np.asarray(m.msg.position, dtype=np.float64)  # a driver's own names: taken in joint order
            note = f"names {', '.join(m.msg.name)} taken in joint order as {', '.join(arm.joint_names)}"
        samples.append((stamp_ns(m.msg), q))
    if not samples:
        return None
    samples.sort(key=lambda s: s[0])
    t = np.array([s[0] for s in samples], dtype=np.float64) * 1e-9
    q = np.array([s[1] for s in samples])
    beyond = int(np.count_nonzero(((q < arm.lower - 1e-9) | (q > arm.upper + 1e-9)).any(axis=1)))
    dt = np.diff(t)
    keep = dt > 0
    speeds = np.abs(np.diff(q, axis=0)[keep]) / dt[keep, None]
    return {
        "samples": len(samples),
        "min_rad": q.min(axis=0).tolist(),
        "max_rad": q.max(axis=0).tolist(),
        "beyond_limits": beyond,
        "max_speed_ratio": float(np.max(speeds / arm.velocity)) if speeds.size else None,
        "limits_from": limits_from,
        "names_note": note,
    }


def _pose_path(messages: list[Any]) -> dict[str, Any] | None:
    points = []
    for m in messages:
        try:
            points.append((stamp_ns(m.msg), pose_position(m.msg)))
        except MessageError:
            continue
    if len(points) < 2:
        return None
    points.sort(key=lambda p: p[0])
    x = np.array([p[1] for p in points])
    return {
        "samples": len(points),
        "length_m": float(np.linalg.norm(np.diff(x, axis=0), axis=1).sum()),
        "extent_m": (x.max(axis=0) - x.min(axis=0)).tolist(),
        "duration_s": (points[-1][0] - points[0][0]) * 1e-9,
    }
