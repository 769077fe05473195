"""The trajectory as a node (`hil.executor`): one reference pose each period, stamped when it is published,
from the path's t = 0 (`path_start_ns`, or the first reference's stamp) for a duration, or until time ends."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Final

import numpy as np

from hil.codec import MsgType
from hil.executor import NEVER_NS, Context, Publisher
from hil.keys import Keys
from hil.messages import pose_layout
from hil.realtime import Pacer
from hil.runtime import LISTENERS_WAIT_NS, LISTENING_POLL_NS
from services.trajectory.paths import Path3

__all__ = ["References", "TrajectoryNode"]

NAME = "trajectory"
IDENTITY: Final = np.array([0.0, 0.0, 0.0, 1.0])


class References:
    """One reference each period from `now`, stamped when it is published, from the path's t = 0
    (`start_ns`, or the first sample's stamp) for `duration_ns` (0: until stopped); a tick missed by more
    than a period is skipped. `poll(now)` publishes what is due and says when the next one is, NEVER_NS
    once the duration is over."""

    def __init__(
        self, publish: Callable[[int, int], None], period: int, now: int, start_ns: int | None, duration_ns: int
    ) -> None:
        self._publish, self._period, self._duration_ns = publish, period, duration_ns
        self.pacer = Pacer(period, now)
        self.t_next = now
        """When the next reference is due."""
        self.start: int | None = start_ns
        """The path's t = 0: the first sample's stamp, where `hil up` resumes a restarted trajectory from
        (its --path-start), however long after `t_next` it is published."""
        self._t_end: int | None = None

    def values(self, now: int) -> dict[str, float]:
        return self.pacer.values(now, "reference_")

    def start_at(self, t_ns: int) -> int:
        """Before the first reference: publish it no earlier than `t_ns` (its schedule starts then)."""
        self.pacer.start_ns = self.t_next = t_ns
        return t_ns

    def poll(self, now: int) -> int:
        if self._t_end is not None and self.t_next > self._t_end:
            return NEVER_NS
        if now < self.t_next:
            return self.t_next
        start = self.start = now if self.start is None else self.start
        if self._t_end is None and self._duration_ns:
            self._t_end = start + self._duration_ns
        self._publish(now, start)
        self.pacer.ran(self.t_next, now)
        self.t_next += self._period
        if self.t_next < now:  # fell behind by more than a period: the samples missed are skipped
            self.t_next = now + self._period
        return self.t_next if self._t_end is None or self.t_next <= self._t_end else NEVER_NS


class TrajectoryNode:
    """`path` on `keys.reference_pose`, one reference every `period_ns`; with `duration_ns`, for that long
    from the path's start, then it ends. Its first reference waits for a listener, at most
    `LISTENERS_WAIT_NS`: the first references reach those already listening."""

    name = NAME

    def __init__(
        self, path: Path3, keys: Keys, period_ns: int, path_start_ns: int | None = None, duration_ns: int = 0
    ) -> None:
        self.path, self.keys, self.period_ns = path, keys, period_ns
        self.path_start_ns, self.duration_ns = path_start_ns, duration_ns
        self.log = logging.getLogger(NAME)
        self.layout = pose_layout()
        self._ctx: Context | None = None
        self._pub: Publisher | None = None
        self.references: References | None = None
        self._listened_by = 0

    def start(self, ctx: Context) -> None:
        self._ctx = ctx
        pub = self._pub = ctx.publisher(self.keys.reference_pose, MsgType.POSE_STAMPED)
        layout, path = self.layout, self.path

        def publish(t_ns: int, t0: int) -> None:
            position = path.position((t_ns - t0) * 1e-9)
            pub.put_raw(layout.encode(t_ns, np.concatenate((position, IDENTITY))), at_ns=t_ns)

        now = ctx.now_ns()
        self.references = References(publish, self.period_ns, now, self.path_start_ns, self.duration_ns)
        self._listened_by = now + LISTENERS_WAIT_NS
        self.log.info("publishing on %s at %.0f Hz", self.keys.reference_pose, 1e9 / self.period_ns)
        ctx.at(now, self._tick)

    def _tick(self) -> None:
        assert self._ctx is not None and self._pub is not None and self.references is not None
        now = self._ctx.now_ns()
        if self.references.pacer.done == 0 and not self._pub.matched() and now < self._listened_by:
            self._ctx.at(self.references.start_at(now + LISTENING_POLL_NS), self._tick)
            return
        wake = self.references.poll(now)
        if wake == NEVER_NS:
            self._ctx.finish()
        else:
            self._ctx.at(wake, self._tick)

    def health(self, now: int) -> dict[str, float]:
        return self.references.values(now) if self.references is not None else {}

    def close(self) -> int:
        assert self._pub is not None
        self.log.info("stopping after %d references", self._pub.seq)
        return 0
