"""ROS 2 CDR encoding with rosbags: one typestore for the project, one cached codec per type."""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from hil.errors import DecodeError
from hil.msgtypes import MsgType
from schemas import msg_files

__all__ = [
    "Codec",
    "FixedLayout",
    "MsgType",
    "codec",
    "header_stamp_ns",
    "jazzy_typestore",
    "msgdef",
    "store_of",
    "typestore",
    "with_header_stamp",
]


_STAMP = struct.Struct("<iI")
_CDR_LE: Final = b"\x00\x01"


@functools.cache
def typestore() -> Typestore:
    """The types the bus carries, from their `.msg` files (`schemas`): the ROS 2 Jazzy standard ones
    the services send and the project's `hil_msgs`. Loading rosbags' whole Jazzy store instead would
    cost every process about 0.2 s of CPU at start; `store_of` falls back to it for any other type."""
    store = get_typestore(Stores.EMPTY)
    store.register(_project_types())
    return store


@functools.cache
def jazzy_typestore() -> Typestore:
    """Every ROS 2 Jazzy type rosbags knows, plus the project's `hil_msgs`: for recordings of other systems."""
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register({name: spec for name, spec in _project_types().items() if name.startswith("hil_msgs/")})
    return store


def store_of(typename: str) -> Typestore:
    """The store to encode, decode or describe `typename` with: `typestore()` if it holds the type."""
    store = typestore()
    return store if typename in store.fielddefs else jazzy_typestore()


def _project_types() -> dict[str, Any]:
    types: dict[str, Any] = {}
    for name, text in msg_files().items():
        types.update(get_types_from_msg(text, name))
    return types


class Codec:
    """CDR encoder and decoder for one message type."""

    def __init__(self, typename: str) -> None:
        self.typename = typename
        self._store = store_of(typename)
        self.cls: Any = self._store.types[typename]

    def prepare(self) -> Codec:
        """Build the type's (de)serializers now. rosbags generates them at the type's first message, about
        5 to 10 ms of Python holding the interpreter lock: for a type first sent mid-run (a fault, a
        health report) that would stall every thread of the process at that moment, an arm's included."""
        self._store.get_msgdef(self.typename)
        return self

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
    text, _ = store_of(typename).generate_msgdef(typename, ros_version=2)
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


_SENTINEL_BASE: Final = -1.0123456789012345e-300
"""Float64 values no real message field holds, to find where each field lands in an encoded message."""


class FixedLayout:
    """A CDR encoder for messages of one type whose shape never changes (the same joint names, frame and
    array lengths), only their header stamp and `size` float64 fields.

    rosbags encodes a prototype once, with a distinct marker in each field; each message is then a copy
    of it with the stamp and the values written in place: what a control loop at 1 kHz needs instead of
    building and serialising message objects per sample. `encode` gives the same bytes as rosbags.
    """

    def __init__(self, typename: str, build: Callable[[int, npt.NDArray[np.float64]], Any], size: int) -> None:
        self.typename, self.size = typename, size
        markers = _SENTINEL_BASE * (1.0 + np.arange(size) / 1024)
        payload = codec(typename).encode(build(0, markers))
        offsets = [payload.find(struct.pack("<d", m)) for m in markers]
        if any(o < 0 or payload.count(struct.pack("<d", m)) != 1 for o, m in zip(offsets, markers, strict=True)):
            raise ValueError(f"{typename}: every value must be a float64 field of its own")
        if header_stamp_ns(payload) is None:
            raise ValueError(f"{typename}: expected a message that starts with a std_msgs/Header")
        self._prototype = payload
        self._runs: list[tuple[int, int, int]] = []  # (byte offset, first value, count) of contiguous fields
        for i, offset in enumerate(offsets):
            last = self._runs[-1] if self._runs else None
            if last is not None and offset == last[0] + 8 * last[2] and i == last[1] + last[2]:
                self._runs[-1] = (last[0], last[1], last[2] + 1)
            else:
                self._runs.append((offset, i, 1))
        # The bytes that are the same in every message of this shape: all but the stamp and the values.
        variable = sorted([(4, 4 + _STAMP.size)] + [(o, o + 8 * n) for o, _, n in self._runs])
        edges = [0, *(e for span in variable for e in span), len(payload)]
        self._fixed = [(a, b, payload[a:b]) for a, b in zip(edges[::2], edges[1::2], strict=True) if b > a]
        self._single = self._runs[0] if len(self._runs) == 1 else None

    def encode(self, t_ns: int, values: npt.ArrayLike) -> bytes:
        v = np.asarray(values, dtype="<f8")
        if v.shape != (self.size,):
            raise ValueError(f"{self.typename}: expected {self.size} values, got shape {v.shape}")
        buf = bytearray(self._prototype)
        _STAMP.pack_into(buf, 4, *divmod(t_ns, 1_000_000_000))
        for offset, first, count in self._runs:
            buf[offset : offset + 8 * count] = v[first : first + count].tobytes()
        return bytes(buf)

    def decode_many(self, payloads: list[bytes]) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]] | None:
        """(stamps, values of shape (n, size)) of messages all of exactly this shape, read at once; None
        if any is not (`decode` then tells which)."""
        n = len(payloads)
        if any(len(p) != len(self._prototype) for p in payloads):
            return None
        rows = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(n, len(self._prototype))
        for a, b, fixed in self._fixed:
            if not (rows[:, a:b] == np.frombuffer(fixed, dtype=np.uint8)).all():
                return None
        sec = rows[:, 4:8].copy().view("<i4")[:, 0].astype(np.int64)
        nanosec = rows[:, 8:12].copy().view("<u4")[:, 0].astype(np.int64)
        if (nanosec >= 1_000_000_000).any():
            return None
        values = np.empty((n, self.size))
        for offset, first, count in self._runs:
            values[:, first : first + count] = rows[:, offset : offset + 8 * count].copy().view("<f8")
        return sec * 1_000_000_000 + nanosec, values

    def matches(self, payload: bytes) -> bool:
        """Whether `payload` has exactly this shape, and so a valid stamp and `decode` reads it in place."""
        return (
            len(payload) == len(self._prototype)
            and all(payload[a:b] == fixed for a, b, fixed in self._fixed)
            and _STAMP.unpack_from(payload, 4)[1] < 1_000_000_000
        )

    def decode(self, payload: bytes) -> tuple[int, npt.NDArray[np.float64]] | None:
        """(stamp, values) of a message of exactly this shape, read in place; None for any other
        payload (other names, frame or lengths, a stamp out of range), which the codec must then decode."""
        if not self.matches(payload):
            return None
        sec, nanosec = _STAMP.unpack_from(payload, 4)
        if self._single is not None:
            values = np.frombuffer(payload, "<f8", self.size, self._single[0]).astype(np.float64)
        else:
            values = np.empty(self.size)
            for offset, first, count in self._runs:
                values[first : first + count] = np.frombuffer(payload, "<f8", count, offset)
        return sec * 1_000_000_000 + nanosec, values
