"""CDR messages: round trips, schemas an independent ROS 2 decoder accepts, the attachment layout."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_typestore
from zenoh import ZBytes
from zenoh.ext import Int64, z_deserialize, z_serialize

from hil.bus import Attachment
from hil.codec import FixedLayout, MsgType, codec, jazzy_typestore, msgdef, store_of, typestore
from hil.errors import DecodeError, MessageError
from hil.keys import TOPICS
from hil.messages import (
    FaultCode,
    fault,
    joint_positions,
    joint_state,
    joint_state_layout,
    pose_layout,
    pose_orientation,
    pose_position,
    pose_stamped,
    read_joint_positions,
    read_pose,
    stamp_ns,
)
from schemas import msg_files


def ros2_decoder(typename: str):  # type: ignore[no-untyped-def]
    """mcap-ros2-support's decoder for `typename`, built from the schema text the recorder writes."""
    schema = Schema(id=1, name=typename, encoding="ros2msg", data=msgdef(typename).encode())
    return DecoderFactory().decoder_for("cdr", schema)


NAMES = tuple(f"iiwa_joint_{i}" for i in range(1, 8))


def test_pose_round_trips_and_an_independent_decoder_reads_it() -> None:
    msg = pose_stamped(1_700_000_000_123_456_789, np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, 0.0, 1.0]))
    data = codec(MsgType.POSE_STAMPED).encode(msg)
    back = codec(MsgType.POSE_STAMPED).decode(data)
    assert stamp_ns(back) == 1_700_000_000_123_456_789
    np.testing.assert_array_equal(pose_position(back), [0.1, 0.2, 0.3])
    decoded = ros2_decoder(MsgType.POSE_STAMPED)(data)
    assert decoded.pose.position.z == 0.3 and decoded.header.stamp.nanosec == 123_456_789


@pytest.mark.parametrize("typename", sorted({t.typename for t in TOPICS}))
def test_every_contract_type_has_a_schema_the_ros2_decoder_accepts(typename: str) -> None:
    assert ros2_decoder(typename) is not None


def test_the_bus_types_are_rosbags_own_jazzy_types_loaded_from_their_msg_files() -> None:
    """The store every process starts with holds only the bus's types (schemas/ros2_jazzy/, written by
    scripts/ros2-msgs): each field, constant, schema text and RIHS01 hash as rosbags' Jazzy store has it."""
    small, full = typestore(), jazzy_typestore()
    empty = set(get_typestore(Stores.EMPTY).fielddefs)  # rosbags' own: builtin_interfaces' Time and Duration
    assert set(small.fielddefs) == empty | set(msg_files()) and {t.typename for t in TOPICS} <= set(small.fielddefs)
    for name in small.fielddefs:
        assert small.fielddefs[name] == full.fielddefs[name], name
        assert small.generate_msgdef(name, ros_version=2) == full.generate_msgdef(name, ros_version=2), name
        assert small.hash_rihs01(name) == full.hash_rihs01(name), name
    assert store_of(MsgType.JOINT_STATE) is small
    assert store_of("std_msgs/msg/Int64") is full and "std_msgs/msg/Int64" not in small.fielddefs
    other = codec("std_msgs/msg/Int64")  # a type of another system's recording still decodes
    assert other.decode(other.encode(full.types["std_msgs/msg/Int64"](data=-7))).data == -7


def test_fault_codes_are_the_constants_of_fault_msg() -> None:
    cls = codec(MsgType.FAULT).cls
    for name in ("UNDECODABLE", "WRONG_JOINT_COUNT", "WRONG_JOINT_NAMES", "NOT_FINITE", "MEASUREMENT_TIMEOUT"):
        assert getattr(FaultCode, name) == getattr(cls, name)
    msg = fault(5, "emulator", "hil/iiwa14/command/joint_position", FaultCode.NOT_FINITE, "NaN", 7)
    back = codec(MsgType.FAULT).decode(codec(MsgType.FAULT).encode(msg))
    assert (back.code, back.command_seq, back.source) == ("not_finite", 7, "emulator")


@pytest.mark.parametrize("data", [b"", b"\x00\x01\x00\x00", b"\xff" * 7, b"\x00\x01\x00\x00" + b"\xff" * 64])
def test_garbage_is_a_decode_error_naming_the_key(data: bytes) -> None:
    with pytest.raises(DecodeError, match="hil/x"):
        codec(MsgType.JOINT_STATE).decode(data, "hil/x")


def test_joint_positions_reorders_by_name_and_refuses_what_does_not_fit() -> None:
    q = np.arange(7, dtype=float)
    shuffled = joint_state(0, NAMES[::-1], q[::-1])
    np.testing.assert_array_equal(joint_positions(shuffled, NAMES), q)
    np.testing.assert_array_equal(joint_positions(joint_state(0, [], q), NAMES), q)
    cases = [
        (joint_state(0, [], q[:6]), FaultCode.WRONG_JOINT_COUNT),
        (joint_state(0, ["a"] * 7, q), FaultCode.WRONG_JOINT_NAMES),
        (joint_state(0, [], np.r_[q[:6], np.nan]), FaultCode.NOT_FINITE),
        (joint_state(0, [], np.r_[q[:6], np.inf]), FaultCode.NOT_FINITE),
    ]
    for msg, code in cases:
        with pytest.raises(MessageError) as info:
            joint_positions(msg, NAMES)
        assert info.value.code == code


def test_attachment_is_the_zenoh_ext_serialization_of_two_int64() -> None:
    att = Attachment(seq=41, command_seq=-1)
    assert att.to_bytes() == z_serialize((Int64(41), Int64(-1))).to_bytes()
    assert z_deserialize(tuple[Int64, Int64], ZBytes(att.to_bytes())) == (41, -1)
    assert Attachment.from_bytes(att.to_bytes()) == att
    assert Attachment.from_bytes(b"short") is None and Attachment.from_bytes(None) is None
    timed = Attachment(seq=41, command_seq=3, time_ns=10**18 + 5)  # in virtual time: when it was published
    assert timed.to_bytes() == z_serialize((Int64(41), Int64(3), Int64(10**18 + 5))).to_bytes()
    assert Attachment.from_bytes(timed.to_bytes()) == timed


@pytest.mark.parametrize("kind", ["pose", "joint_state", "joint_command"])
def test_a_fixed_layout_encodes_the_same_bytes_as_the_codec(kind: str) -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        t_ns = int(rng.integers(0, 2**31 - 1)) * 1_000_000_000 + int(rng.integers(0, 1_000_000_000))
        v = rng.normal(size=14)
        v[rng.integers(0, 14)] = rng.choice([np.nan, np.inf, -np.inf, 0.0, -0.0])
        if kind == "pose":
            layout, values = pose_layout(), v[:7]
            expected = codec(MsgType.POSE_STAMPED).encode(pose_stamped(t_ns, v[:3], v[3:7]))
        elif kind == "joint_state":
            layout, values = joint_state_layout(NAMES, with_velocity=True), v
            expected = codec(MsgType.JOINT_STATE).encode(joint_state(t_ns, NAMES, v[:7], v[7:]))
        else:
            layout, values = joint_state_layout(NAMES, with_velocity=False), v[:7]
            expected = codec(MsgType.JOINT_STATE).encode(joint_state(t_ns, NAMES, v[:7]))
        assert layout.encode(t_ns, values) == expected
    with pytest.raises(ValueError, match="expected"):
        layout.encode(0, np.zeros(3))


def test_a_fixed_layout_refuses_a_message_whose_fields_it_cannot_place() -> None:
    with pytest.raises(ValueError, match="float64 field of its own"):
        FixedLayout(MsgType.POSE_STAMPED, lambda t, v: pose_stamped(t, np.zeros(3), np.array([0, 0, 0, 1.0])), 7)


def test_a_fixed_layout_reads_back_what_it_encodes_and_only_messages_of_its_shape() -> None:
    rng = np.random.default_rng(2)
    pose, joints = pose_layout(), joint_state_layout(NAMES, with_velocity=True)
    for layout in (pose, joints):
        for _ in range(200):
            t_ns = int(rng.integers(0, 2**31 - 1)) * 1_000_000_000 + int(rng.integers(0, 1_000_000_000))
            v = rng.normal(size=layout.size)
            v[rng.integers(0, layout.size)] = rng.choice([np.nan, np.inf, -np.inf, -0.0])
            decoded = layout.decode(layout.encode(t_ns, v))
            assert decoded is not None
            assert decoded[0] == t_ns
            assert decoded[1].tobytes() == v.tobytes()  # bit for bit: NaN and -0.0 too
    other_shapes = [
        codec(MsgType.POSE_STAMPED).encode(pose_stamped(0, np.zeros(3), np.array([0, 0, 0, 1.0]), "base")),
        codec(MsgType.JOINT_STATE).encode(joint_state(0, NAMES[::-1], np.zeros(7), np.zeros(7))),
        codec(MsgType.JOINT_STATE).encode(joint_state(0, (), np.zeros(7), np.zeros(7))),
        codec(MsgType.JOINT_STATE).encode(joint_state(0, NAMES, np.zeros(7))),
    ]
    assert pose.decode(other_shapes[0]) is None
    assert all(joints.decode(data) is None for data in other_shapes[1:])
    good = pose.encode(5, np.zeros(7))
    assert pose.decode(good[:-1]) is None
    assert pose.decode(good[:8] + b"\xff\xff\xff\xff" + good[12:]) is None  # nanoseconds out of range
    assert pose.decode(joints.encode(5, np.zeros(14))) is None


def _outcome(read: Callable[..., tuple[object, ...]], *args: object) -> object:
    """What a reader gives: its values as bytes, or the kind of error and its fault code."""
    try:
        return [x if isinstance(x, int) else np.asarray(x).tobytes() for x in read(*args)]
    except DecodeError:
        return "DecodeError"
    except MessageError as exc:
        return exc.code


def _pose_by_codec(data: bytes) -> tuple[object, ...]:
    msg = codec(MsgType.POSE_STAMPED).decode(data, "k")
    return stamp_ns(msg), pose_position(msg), pose_orientation(msg)


def _joints_by_codec(data: bytes) -> tuple[object, ...]:
    msg = codec(MsgType.JOINT_STATE).decode(data, "k")
    return stamp_ns(msg), joint_positions(msg, NAMES)


def test_reading_in_place_gives_what_the_codec_path_gives() -> None:
    rng = np.random.default_rng(3)
    pose, command = pose_layout(), joint_state_layout(NAMES, with_velocity=False)
    for i in range(300):
        v = rng.normal(size=7) * rng.choice([1.0, 1e-320, 0.0])  # tiny and zero quaternions too
        if i % 5 == 0:
            v[rng.integers(0, 7)] = rng.choice([np.nan, np.inf])
        t_ns = int(rng.integers(0, 2**40))
        data = codec(MsgType.POSE_STAMPED).encode(pose_stamped(t_ns, v[:3], v[3:], "world" if i % 3 else "base"))
        assert _outcome(read_pose, data, "k", pose) == _outcome(_pose_by_codec, data)
        names = [NAMES, NAMES[::-1], (), NAMES[:6]][i % 4]
        data = codec(MsgType.JOINT_STATE).encode(joint_state(t_ns, names, v[: len(names) or 7]))
        assert _outcome(read_joint_positions, data, "k", command, NAMES) == _outcome(_joints_by_codec, data)
    assert _outcome(read_pose, b"\x00\x01\x00\x00garbage", "k", pose) == "DecodeError"
