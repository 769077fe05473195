"""The trajectory as a node of the virtual-time executor (`hil.executor`): references published ahead of
their time, round by round, as the rounds of `hil.simtime` have it, so that a controller sees each one when
it would there."""

from __future__ import annotations

import logging

import numpy as np

from hil.codec import MsgType
from hil.executor import Context, Publisher, Rank
from hil.keys import Keys
from hil.messages import pose_layout
from hil.simtime import LOOKAHEAD_NS, PAIR_WINDOW_NS
from services.trajectory.paths import Path3

__all__ = ["TrajectoryNode"]

NAME = "trajectory"
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


class TrajectoryNode:
    """At each round's time (every `PAIR_WINDOW_NS` from the start, and the end), every reference due
    within `LOOKAHEAD_NS`, each stamped and timed as when it is due: a controller sees it the bus delay
    after its stamp."""

    name = NAME

    def __init__(self, path: Path3, keys: Keys, period_ns: int, path_start_ns: int | None) -> None:
        self.path, self.keys, self.period_ns = path, keys, period_ns
        self.path_start_ns = path_start_ns
        self.log = logging.getLogger(NAME)
        self.layout = pose_layout()
        self._ctx: Context | None = None
        self._pub: Publisher | None = None
        self._t_next = self._t0 = 0

    def start(self, ctx: Context) -> None:
        self._ctx = ctx
        self._pub = ctx.publisher(self.keys.reference_pose, MsgType.POSE_STAMPED)
        self._t_next = ctx.now_ns()
        self._t0 = self.path_start_ns if self.path_start_ns is not None else self._t_next
        self.log.info("publishing on %s, %d ns apart, in virtual time", self.keys.reference_pose, self.period_ns)
        ctx.at(ctx.now_ns(), self._round, Rank.SOURCE)

    def _round(self) -> None:
        assert self._ctx is not None and self._pub is not None
        now = self._ctx.now_ns()
        while self._t_next <= now + LOOKAHEAD_NS:
            t = self._t_next
            position = self.path.position((t - self._t0) * 1e-9)
            self._pub.put_raw(self.layout.encode(t, np.concatenate((position, IDENTITY))), at_ns=t)
            self._t_next += self.period_ns
        if now < (until := self._ctx.until_ns()):
            self._ctx.at(min(now + PAIR_WINDOW_NS, until), self._round, Rank.SOURCE)

    def close(self) -> int:
        assert self._pub is not None
        self.log.info("stopping after %d references", self._pub.seq)
        return 0
