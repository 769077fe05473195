"""Pairing a command with the pose measured after it: by acknowledgement, or by watching the arm settle.

Both matchers are fed the raw samples the controller's node receives, and asked by the control loop
whether the pose it waits for has come; they do no I/O themselves, so they are tested with bytes.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Final, Protocol

import numpy as np
import numpy.typing as npt

from hil.bus import Attachment
from hil.codec import MsgType, codec, header_stamp_ns
from hil.errors import DecodeError, MessageError
from hil.messages import joint_positions

Vector = npt.NDArray[np.float64]

__all__ = ["MATCHING", "AckMatcher", "Matcher", "SettleMatcher"]

MATCHING: Final = ("ack", "settle")


class Matcher(Protocol):
    def expect(self, seq: int, theta: Vector, t_sent_ns: int) -> None:
        """Wait for the pose that follows command `seq` to configuration theta, sent at t_sent_ns."""

    def on_pose(self, payload: bytes, attachment: bytes | None) -> None: ...

    def on_joints(self, payload: bytes, attachment: bytes | None) -> None: ...

    @property
    def payload(self) -> bytes | None:
        """The matching pose, once it has come."""

    def matched(self) -> bool:
        """Whether the matching pose has come."""

    @property
    def acknowledged(self) -> int | None:
        """The command whose acknowledgement is the matching pose (its sequence number); None where the
        pose is matched otherwise (by the joint state settling)."""


class AckMatcher:
    """The first pose sample whose attachment says it reflects the expected command."""

    def __init__(self) -> None:
        self.expected = -2  # never a command_seq: nothing matches before the first command
        self.payload: bytes | None = None
        self._matched = False

    def expect(self, seq: int, theta: Vector, t_sent_ns: int) -> None:
        self._matched = False
        self.payload = None
        self.expected = seq

    def on_pose(self, payload: bytes, attachment: bytes | None) -> None:
        att = Attachment.from_bytes(attachment)
        if att is not None and att.command_seq == self.expected and not self._matched:
            self.payload = payload
            self._matched = True

    def on_joints(self, payload: bytes, attachment: bytes | None) -> None:
        pass

    def matched(self) -> bool:
        return self._matched

    @property
    def acknowledged(self) -> int | None:
        return self.expected


class SettleMatcher:
    """For endpoints that do not acknowledge commands (a ROS 2 arm through zenoh-bridge-ros2dds).

    Waits for a joint state, stamped after the command was sent, within `tolerance_rad` of the target
    on every joint, then takes the first pose sample stamped at or after that joint state. Pose samples
    are buffered, so a pose that arrives before the joint state that proves the arm settled still counts.
    Stamps of the arm and of the controller must come from synchronised clocks.
    """

    def __init__(self, joint_names: Sequence[str], tolerance_rad: float = 1e-3, buffer: int = 256) -> None:
        self.joint_names = tuple(joint_names)
        self.tolerance = tolerance_rad
        self._codec = codec(MsgType.JOINT_STATE)
        self._matched = False
        self._poses: deque[tuple[int, bytes]] = deque(maxlen=buffer)
        self._target: Vector | None = None
        self._t_sent = 0
        self._settled_at: int | None = None
        self.payload: bytes | None = None

    def expect(self, seq: int, theta: Vector, t_sent_ns: int) -> None:
        self._matched = False
        self.payload = None
        self._target = np.asarray(theta, dtype=np.float64)
        self._t_sent = t_sent_ns
        self._settled_at = None

    def on_joints(self, payload: bytes, attachment: bytes | None) -> None:
        if self._target is None or self._settled_at is not None:
            return
        stamp = header_stamp_ns(payload)
        if stamp is None or stamp < self._t_sent:
            return
        try:
            q = joint_positions(self._codec.decode(payload), self.joint_names)
        except (DecodeError, MessageError):
            return
        if float(np.max(np.abs(q - self._target))) <= self.tolerance:
            self._settled_at = stamp
            for t, pose in self._poses:
                if t >= stamp:
                    self._deliver(pose)
                    break

    def on_pose(self, payload: bytes, attachment: bytes | None) -> None:
        stamp = header_stamp_ns(payload)
        if stamp is None:
            return
        self._poses.append((stamp, payload))
        if self._settled_at is not None and stamp >= self._settled_at:
            self._deliver(payload)

    def _deliver(self, payload: bytes) -> None:
        if not self._matched:
            self.payload = payload
            self._matched = True

    def matched(self) -> bool:
        return self._matched

    @property
    def acknowledged(self) -> int | None:
        return None
