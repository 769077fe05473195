"""Builders and readers for the messages the services exchange, in SI units."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from hil.codec import FixedLayout, MsgType, codec, typestore
from hil.errors import FaultCode, MessageError

__all__ = [
    "WORLD_FRAME",
    "FaultCode",
    "controller_status",
    "diagnostic_values",
    "diagnostics",
    "fault",
    "joint_positions",
    "joint_state",
    "joint_state_layout",
    "pose_layout",
    "pose_orientation",
    "pose_position",
    "pose_stamped",
    "read_joint_positions",
    "read_pose",
    "stamp_ns",
    "string",
    "tf_message",
]

Vector = npt.NDArray[np.float64]

WORLD_FRAME = "world"

_store_types = typestore().types
_Time = _store_types["builtin_interfaces/msg/Time"]
_Header = _store_types["std_msgs/msg/Header"]
_Point = _store_types["geometry_msgs/msg/Point"]
_Quaternion = _store_types["geometry_msgs/msg/Quaternion"]
_Pose = _store_types["geometry_msgs/msg/Pose"]
_Vector3 = _store_types["geometry_msgs/msg/Vector3"]
_Transform = _store_types["geometry_msgs/msg/Transform"]
_TransformStamped = _store_types["geometry_msgs/msg/TransformStamped"]
_DiagnosticStatus = _store_types["diagnostic_msgs/msg/DiagnosticStatus"]
_KeyValue = _store_types["diagnostic_msgs/msg/KeyValue"]
_OK, _WARN = 0, 1
"""The levels of diagnostic_msgs/DiagnosticStatus used here."""
_EMPTY = np.zeros(0, dtype=np.float64)


def _header(t_ns: int, frame_id: str = "") -> Any:
    sec, nanosec = divmod(t_ns, 1_000_000_000)
    return _Header(stamp=_Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def stamp_ns(msg: Any) -> int:
    """The header stamp of `msg` in nanoseconds."""
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def pose_stamped(t_ns: int, position: Vector, quat_xyzw: Vector, frame_id: str = WORLD_FRAME) -> Any:
    p, q = position, quat_xyzw
    return codec(MsgType.POSE_STAMPED).cls(
        header=_header(t_ns, frame_id),
        pose=_Pose(
            position=_Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=_Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        ),
    )


def pose_orientation(msg: Any) -> Vector:
    """Orientation of a PoseStamped as a unit quaternion (x, y, z, w); identity if it is not a finite rotation."""
    o = msg.pose.orientation
    return _unit_quaternion(np.array((o.x, o.y, o.z, o.w), dtype=np.float64))


def pose_position(msg: Any) -> Vector:
    """Position of a PoseStamped, m; MessageError if it is not finite."""
    p = msg.pose.position
    return _finite_position(np.array((p.x, p.y, p.z), dtype=np.float64))


def _unit_quaternion(q: Vector) -> Vector:
    n = float(np.linalg.norm(q))
    return q / n if np.isfinite(n) and n > 0 else np.array([0.0, 0.0, 0.0, 1.0])


def _finite_position(x: Vector) -> Vector:
    if not np.isfinite(x).all():
        raise MessageError(FaultCode.NOT_FINITE, "pose position must be finite (got NaN or infinity)")
    return x


def read_pose(payload: bytes, key: str, layout: FixedLayout) -> tuple[int, Vector, Vector]:
    """(stamp, position, unit quaternion x y z w) of a PoseStamped payload, as `pose_position` and
    `pose_orientation` read it: in place when it has `layout`'s shape, else through the codec
    (DecodeError naming `key` if it is not a PoseStamped)."""
    decoded = layout.decode(payload)
    if decoded is None:
        msg = codec(MsgType.POSE_STAMPED).decode(payload, key)
        return stamp_ns(msg), pose_position(msg), pose_orientation(msg)
    stamp, v = decoded
    return stamp, _finite_position(v[:3]), _unit_quaternion(v[3:])


def joint_state(t_ns: int, names: Sequence[str], position: Vector, velocity: Vector | None = None) -> Any:
    return codec(MsgType.JOINT_STATE).cls(
        header=_header(t_ns),
        name=list(names),
        position=np.asarray(position, dtype=np.float64),
        velocity=_EMPTY if velocity is None else np.asarray(velocity, dtype=np.float64),
        effort=_EMPTY,
    )


def pose_layout(frame_id: str = WORLD_FRAME) -> FixedLayout:
    """PoseStamped in `frame_id` from (x, y, z, qx, qy, qz, qw), encoded in place."""
    return FixedLayout(MsgType.POSE_STAMPED, lambda t, v: pose_stamped(t, v[:3], v[3:], frame_id), 7)


def joint_state_layout(names: Sequence[str], with_velocity: bool) -> FixedLayout:
    """JointState of `names` from the positions (then the velocities, if `with_velocity`), encoded in place."""
    m = len(names)
    if with_velocity:
        return FixedLayout(MsgType.JOINT_STATE, lambda t, v: joint_state(t, names, v[:m], v[m:]), 2 * m)
    return FixedLayout(MsgType.JOINT_STATE, lambda t, v: joint_state(t, names, v), m)


def joint_positions(msg: Any, joint_names: Sequence[str]) -> Vector:
    """Positions of a JointState in the arm's joint order; MessageError if they do not fit the arm.

    Names may be empty (positions in the arm's order) or a permutation of the arm's joint names.
    """
    position = np.asarray(msg.position, dtype=np.float64)
    names = list(msg.name)
    m = len(joint_names)
    if position.shape != (m,):
        raise MessageError(FaultCode.WRONG_JOINT_COUNT, f"expected {m} joint positions, got {position.size}")
    if names and names != list(joint_names):  # in the arm's order already: nothing to reorder
        if sorted(names) != sorted(joint_names):
            raise MessageError(
                FaultCode.WRONG_JOINT_NAMES, f"joint names {names} are not a permutation of {list(joint_names)}"
            )
        order = [names.index(n) for n in joint_names]
        position = position[order]
    return _finite_joints(position)


def _finite_joints(position: Vector) -> Vector:
    if not np.isfinite(position).all():
        raise MessageError(FaultCode.NOT_FINITE, "joint positions must be finite (got NaN or infinity)")
    return position


def read_joint_positions(
    payload: bytes, key: str, layout: FixedLayout, joint_names: Sequence[str]
) -> tuple[int, Vector]:
    """(stamp, positions in the arm's order) of a JointState payload, as `joint_positions` reads it: in
    place when it has `layout`'s shape (a `joint_state_layout` of `joint_names`), else through the codec
    (DecodeError naming `key` if it is not a JointState)."""
    decoded = layout.decode(payload)
    if decoded is None:
        msg = codec(MsgType.JOINT_STATE).decode(payload, key)
        return stamp_ns(msg), joint_positions(msg, joint_names)
    stamp, v = decoded
    return stamp, _finite_joints(v[: len(joint_names)])


def tf_message(t_ns: int, child_frames: Sequence[str], placements: Sequence[Any], frame_id: str = WORLD_FRAME) -> Any:
    """TFMessage of `frame_id` -> child transforms; `placements` are Pinocchio SE3 (oMchild)."""
    from hil.kinematics import quat_xyzw  # Pinocchio: here only, so that a process without kinematics starts without it

    header = _header(t_ns, frame_id)
    transforms = []
    for child, M in zip(child_frames, placements, strict=True):
        p = M.translation
        q = quat_xyzw(M.rotation)
        transforms.append(
            _TransformStamped(
                header=header,
                child_frame_id=child,
                transform=_Transform(
                    translation=_Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                    rotation=_Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
                ),
            )
        )
    return codec(MsgType.TF).cls(transforms=transforms)


def string(text: str) -> Any:
    return codec(MsgType.STRING).cls(data=text)


def fault(t_ns: int, source: str, key: str, code: str, reason: str, command_seq: int = -1) -> Any:
    return codec(MsgType.FAULT).cls(
        header=_header(t_ns), source=source, key=key, code=code, reason=reason, command_seq=command_seq
    )


def controller_status(
    t_ns: int, controller: str, iteration: int, result: Any, duration: float, compute_time: float = 0.0
) -> Any:
    """Status of one step; `result` is a controller's StepResult."""
    return codec(MsgType.CONTROLLER_STATUS).cls(
        header=_header(t_ns),
        controller=controller,
        iteration=iteration,
        objective=result.objective,
        antenna_length=result.antenna_length,
        step_size=result.step_size,
        accepted=result.accepted,
        motions=result.motions,
        duration=duration,
        compute_time=compute_time,
        g_left=result.g_left,
        g_right=result.g_right,
        g_new=result.g_new,
    )


def diagnostics(t_ns: int, name: str, hardware_id: str, warn: bool, message: str, values: dict[str, float]) -> Any:
    """A DiagnosticArray of one status (level WARN or OK), its figures as key/value text (`repr` of each
    float, so they read back exactly)."""
    status = _DiagnosticStatus(
        level=_WARN if warn else _OK,
        name=name,
        message=message,
        hardware_id=hardware_id,
        values=[_KeyValue(key=k, value=repr(float(v))) for k, v in values.items()],
    )
    return codec(MsgType.DIAGNOSTICS).cls(header=_header(t_ns), status=[status])


def diagnostic_values(msg: Any) -> list[tuple[str, dict[str, float]]]:
    """(name, numeric figures) of each status of a DiagnosticArray; values that are not numbers are left out."""
    out = []
    for status in msg.status:
        values = {}
        for kv in status.values:
            try:
                values[str(kv.key)] = float(kv.value)
            except ValueError:
                continue
        out.append((str(status.name), values))
    return out
