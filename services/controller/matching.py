"""Pairing a command with the pose measured after it: by acknowledgement, or by watching the arm settle.

Both matchers are fed raw samples by Zenoh callbacks and waited on by the control loop; they do no
I/O themselves, so they are tested with bytes.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Sequence
from typing import Final, Protocol

import numpy as np
import numpy.typing as npt

from hil.bus import Attachment
from hil.clock import Clock, RealClock
from hil.codec import MsgType, codec, header_stamp_ns
from hil.errors import DecodeError, MessageError
from hil.messages import joint_positions

Vector = npt.NDArray[np.float64]

__all__ = ["MATCHING", "AckMatcher", "Matcher", "SettleMatcher"]

MATCHING: Final = ("ack", "settle")
WALL: Final = RealClock()


class Matcher(Protocol):
    def expect(self, seq: int, theta: Vector, t_sent_ns: int) -> None:
        """Wait for the pose that follows command `seq` to configuration theta, sent at t_sent_ns."""

    def on_pose(self, payload: bytes, attachment: bytes | None) -> None: ...

    def on_joints(self, payload: bytes, attachment: bytes | None) -> None: ...

    @property
    def event(self) -> threading.Event:
        """Set once the matching pose has come."""

    @property
    def payload(self) -> bytes | None:
        """The matching pose, once it has come."""

    def matched(self) -> bool:
        """Whether the matching pose has come."""

    def wait(self, timeout_s: float, clock: Clock | None = None) -> bytes | None:
        """The matching pose payload, or None if it did not come within the timeout (of `clock`'s time,
        the wall clock's by default)."""


class AckMatcher:
    """The first pose sample whose attachment says it reflects the expected command."""

    def __init__(self) -> None:
        self.expected = -2  # never a command_seq: nothing matches before the first command
        self.payload: bytes | None = None
        self._event = threading.Event()

    def expect(self, seq: int, theta: Vector, t_sent_ns: int) -> None:
        self._event.clear()
        self.payload = None
        self.expected = seq

    def on_pose(self, payload: bytes, attachment: bytes | None) -> None:
        att = Attachment.from_bytes(attachment)
        if att is not None and att.command_seq == self.expected and not self._event.is_set():
            self.payload = payload
            self._event.set()

    def on_joints(self, payload: bytes, attachment: bytes | None) -> None:
        pass

    def wait(self, timeout_s: float, clock: Clock | None = None) -> bytes | None:
        return self.payload if (clock or WALL).wait_for(self._event, timeout_s) else None

    @property
    def event(self) -> threading.Event:
        return self._event

    def matched(self) -> bool:
        return self._event.is_set()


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
        self._lock = threading.Lock()
        self._event = threading.Event()
        self._poses: deque[tuple[int, bytes]] = deque(maxlen=buffer)
        self._target: Vector | None = None
        self._t_sent = 0
        self._settled_at: int | None = None
        self.payload: bytes | None = None

    def expect(self, seq: int, theta: Vector, t_sent_ns: int) -> None:
        with self._lock:
            self._event.clear()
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
        with self._lock:
            if self._target is None or self._settled_at is not None:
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
        with self._lock:
            self._poses.append((stamp, payload))
            if self._settled_at is not None and stamp >= self._settled_at:
                self._deliver(payload)

    def _deliver(self, payload: bytes) -> None:
        if not self._event.is_set():
            self.payload = payload
            self._event.set()

    def wait(self, timeout_s: float, clock: Clock | None = None) -> bytes | None:
        return self.payload if (clock or WALL).wait_for(self._event, timeout_s) else None

    @property
    def event(self) -> threading.Event:
        return self._event

    def matched(self) -> bool:
        return self._event.is_set()
