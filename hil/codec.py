"""ROS 2 CDR encoding with rosbags: one typestore for the project, one cached codec per type."""

from __future__ import annotations

import functools
import struct
from typing import Any, Final

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from hil.errors import DecodeError
from schemas import msg_files

__all__ = ["Codec", "MsgType", "codec", "header_stamp_ns", "msgdef", "typestore", "with_header_stamp"]


_STAMP = struct.Struct("<iI")
_CDR_LE: Final = b"\x00\x01"


class MsgType:
    """ROS 2 names of the types that cross the bus."""

    POSE_STAMPED: Final = "geometry_msgs/msg/PoseStamped"
    JOINT_STATE: Final = "sensor_msgs/msg/JointState"
    STRING: Final = "std_msgs/msg/String"
    CONTROLLER_STATUS: Final = "hil_msgs/msg/ControllerStatus"
    FAULT: Final = "hil_msgs/msg/Fault"
    TF: Final = "tf2_msgs/msg/TFMessage"


@functools.cache
def typestore() -> Typestore:
    """ROS 2 Jazzy's standard types plus the project's `hil_msgs`."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for name, text in msg_files().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


class Codec:
    """CDR encoder and decoder for one message type."""

    def __init__(self, typename: str) -> None:
        self.typename = typename
        self._store = typestore()
        self.cls: Any = self._store.types[typename]

    def encode(self, msg: object) -> bytes:
        return bytes(self._store.serialize_cdr(msg, self.typename))

    def decode(self, data: bytes | memoryview, key: str = "") -> Any:
        """The message in `data`; DecodeError naming `key` if it is not a valid CDR payload of this type."""
        try:
            return self._store.deserialize_cdr(data, self.typename)
        except Exception as exc:  # rosbags raises struct, index, unicode and value errors alike
            raise DecodeError(key, self.typename, type(exc).__name__) from None


@functools.cache
def codec(typename: str) -> Codec:
    return Codec(typename)


@functools.cache
def msgdef(typename: str) -> str:
    """The concatenated ROS 2 definition of `typename`, as an MCAP `ros2msg` schema holds it."""
    text, _ = typestore().generate_msgdef(typename, ros_version=2)
    return text


def header_stamp_ns(payload: bytes) -> int | None:
    """Header stamp of a little-endian CDR message whose first field is a std_msgs/Header."""
    if len(payload) < 4 + _STAMP.size or payload[:2] != _CDR_LE:
        return None
    sec, nanosec = _STAMP.unpack_from(payload, 4)
    return sec * 1_000_000_000 + nanosec if nanosec < 1_000_000_000 else None


def with_header_stamp(payload: bytes, stamp_ns: int) -> bytes:
    """The message with its std_msgs/Header stamp replaced; unchanged if it has none."""
    if header_stamp_ns(payload) is None:
        return payload
    return payload[:4] + _STAMP.pack(*divmod(stamp_ns, 1_000_000_000)) + payload[4 + _STAMP.size :]
