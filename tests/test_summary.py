"""The run figures from arrays: pairing with the newest reference, convergence as the issue defines it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hil.codec import MsgType, codec
from hil.keys import Keys
from hil.messages import joint_state, pose_stamped
from hil.recording import RecordedMessage, read_by_key
from hil.summary import convergence_time, joint_samples, stamped_positions, tracking_error
from services.recorder.sink import McapSink


def test_each_sample_is_compared_with_the_newest_reference() -> None:
    t_ref = np.array([0.0, 1.0, 2.0])
    x_ref = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    t = np.array([-0.5, 0.0, 0.5, 1.0, 1.9, 2.5])
    x = np.array([[9.0, 0, 0], [0.0, 0, 0], [0.0, 0, 1], [1.0, 0, 0], [1.0, 0, 0], [9.0, 0, 0]])
    t_in, err = tracking_error(t_ref, x_ref, t, x)
    np.testing.assert_array_equal(t_in, [0.0, 0.5, 1.0, 1.9])  # outside the reference's span: dropped
    np.testing.assert_allclose(err, [0.0, 1.0, 0.0, 0.0])


@pytest.mark.parametrize(
    "err, expected",
    [
        ([0.5, 0.02, 0.005, 0.004, 0.003], 2.0),
        ([0.5, 0.005, 0.02, 0.004, 0.003], 3.0),  # a later excursion resets it
        ([0.5, 0.02, 0.005, 0.004, 0.011], None),  # over the threshold at the end: never
        ([0.001, 0.002, 0.003, 0.004, 0.005], 0.0),
    ],
)
def test_convergence_is_the_first_time_after_which_the_error_stays_under_10_mm(
    err: list[float], expected: float | None
) -> None:
    assert convergence_time(np.arange(5.0), np.array(err)) == expected


def test_pose_samples_are_put_in_stamp_order_and_non_finite_ones_dropped() -> None:
    def sample(t_ns: int, x: float) -> RecordedMessage:
        return RecordedMessage("k", t_ns, t_ns, pose_stamped(t_ns, np.array([x, 0.0, 0.0]), np.array([0, 0, 0, 1.0])))

    t, x = stamped_positions([sample(3, 3.0), sample(1, 1.0), sample(2, math.nan), sample(2, 2.0)])
    np.testing.assert_array_equal(t, [1, 2, 3])
    np.testing.assert_array_equal(x[:, 0], [1.0, 2.0, 3.0])


def test_messages_of_a_keys_usual_shape_are_read_in_place_and_the_rest_decoded_as_before(tmp_path: Path) -> None:
    """What a summary reads at once from the payloads is what it reads from each message decoded: with
    another frame, other joint names, NaN, a bad payload and stamps out of order among them."""
    keys, rng = Keys(), np.random.default_rng(3)
    names = [f"iiwa_joint_{i}" for i in range(1, 8)]
    poses, joints = [], []
    for i in range(400):
        t = 1_700_000_000_000_000_000 + 1_000_000 * ((i * 7919) % 400)  # out of order
        x = np.array([math.nan, 0.0, 0.0]) if i == 50 else rng.normal(size=3)
        poses.append(pose_stamped(t, x, np.array([0, 0, 0, 1.0]), "elsewhere" if i == 100 else "world"))
        q = rng.normal(size=7)
        joints.append(joint_state(t, names[::-1] if i == 200 else names, q[::-1].copy() if i == 200 else q, q * 0.1))
    record = tmp_path / "shapes.mcap"
    with open(record, "wb") as f:
        sink = McapSink(f, keys)
        for i, (pose, joint) in enumerate(zip(poses, joints, strict=True)):
            sink.write(keys.ee_pose, i, codec(MsgType.POSE_STAMPED).encode(pose), i)
            sink.write(keys.joints, i, codec(MsgType.JOINT_STATE).encode(joint), i)
        sink.write(keys.joints, 400, b"\x00\x01\x00\x00 not a joint state", 400)
        sink.close()
    recorded = read_by_key(record, [keys.ee_pose, keys.joints])
    assert len(recorded[keys.ee_pose]) == len(recorded[keys.joints]) == 400  # the bad one left out
    layouts = {m.layout for m in recorded[keys.ee_pose]}
    assert len(layouts) == 2 and None in layouts  # the one in another frame was decoded as it came
    for m, expected in zip(recorded[keys.ee_pose] + recorded[keys.joints], poses + joints, strict=True):
        decoded = m.msg
        assert codec(type(decoded).__msgtype__).encode(decoded) == codec(type(expected).__msgtype__).encode(expected)

    def decoded_each(messages: list[RecordedMessage]) -> list[RecordedMessage]:
        return [RecordedMessage(m.key, m.log_time_ns, m.publish_time_ns, m.msg) for m in messages]

    poses_read = recorded[keys.ee_pose]
    poses_read = [m for m in poses_read if m.layout is not None]  # all of one layout: read at once
    for fast, slow in zip(stamped_positions(poses_read), stamped_positions(decoded_each(poses_read)), strict=True):
        assert fast.tobytes() == slow.tobytes()
    joints_read = [m for m in recorded[keys.joints] if m.layout is not None]
    assert len(joints_read) == 399
    for fast, slow in zip(
        joint_samples(joints_read, names), joint_samples(decoded_each(joints_read), names), strict=True
    ):
        assert fast.tobytes() == slow.tobytes() and fast.shape[0] == 399
