"""Pairing poses with commands, fed with bytes: acknowledgements, and settling for arms without them."""

from __future__ import annotations

import numpy as np

from hil.bus import Attachment
from hil.codec import MsgType, codec
from hil.messages import joint_state, pose_stamped
from services.controller.matching import AckMatcher, SettleMatcher

NAMES = tuple(f"iiwa_joint_{i}" for i in range(1, 8))
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def pose(t_ns: int, x: float) -> bytes:
    return codec(MsgType.POSE_STAMPED).encode(pose_stamped(t_ns, np.array([x, 0.0, 0.0]), IDENTITY))


def joints(t_ns: int, q: float) -> bytes:
    return codec(MsgType.JOINT_STATE).encode(joint_state(t_ns, NAMES, np.full(7, q)))


def ack(command_seq: int) -> bytes:
    return Attachment(0, command_seq).to_bytes()


def answer(m: AckMatcher | SettleMatcher) -> bytes | None:
    """The pose the loop would take now: the matching one, if it has come."""
    return m.payload if m.matched() else None


def test_ack_takes_the_first_pose_that_reflects_the_command() -> None:
    m = AckMatcher()
    m.expect(4, np.zeros(7), 0)
    m.on_pose(pose(1, 0.1), ack(3))  # reflects the previous command
    m.on_pose(pose(2, 0.2), None)  # no acknowledgement at all
    assert answer(m) is None
    m.on_pose(pose(3, 0.3), ack(4))
    m.on_pose(pose(4, 0.4), ack(4))
    assert answer(m) == pose(3, 0.3)


def test_settle_waits_for_the_joint_state_and_takes_the_first_pose_stamped_after_it() -> None:
    m = SettleMatcher(NAMES, tolerance_rad=1e-3)
    target = np.full(7, 0.5)
    m.expect(0, target, t_sent_ns=100)
    m.on_pose(pose(90, 0.0), None)
    m.on_joints(joints(95, 0.5), None)  # at the target, but stamped before the command was sent
    m.on_joints(joints(110, 0.3), None)  # still moving
    m.on_pose(pose(120, 0.2), None)
    assert answer(m) is None
    m.on_pose(pose(130, 0.5), None)  # arrives before the joint state that proves the arm settled
    m.on_joints(joints(130, 0.5 + 5e-4), None)
    assert answer(m) == pose(130, 0.5)


def test_settle_with_a_pose_that_comes_after_the_joint_state() -> None:
    m = SettleMatcher(NAMES)
    m.expect(0, np.zeros(7), t_sent_ns=10)
    m.on_joints(joints(20, 0.0), None)
    assert answer(m) is None
    m.on_pose(pose(19, 0.1), None)  # stamped before the arm settled
    m.on_pose(pose(21, 0.2), None)
    assert answer(m) == pose(21, 0.2)
    m.expect(1, np.ones(7), t_sent_ns=30)
    assert answer(m) is None  # a new command starts afresh
