"""The clock as a node of the virtual-time executor (`hil.executor`): it grants nothing (the executor moves
time itself), but says what the rounds of `hil.simtime` would have said: /clock at the time of each of
their grants, and, at the end, the virtual time granted, in how long, in how many rounds."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

from hil.executor import Context, Rank
from hil.simtime import PAIR_WINDOW_NS

__all__ = ["ClockNode"]

NAME = "clock"


class ClockNode:
    name = NAME

    def __init__(self, clock_key: str, start_ns: int, until_ns: int, payload: Callable[[int], bytes]) -> None:
        self.clock_key, self.start_ns, self.until_ns, self.payload = clock_key, start_ns, until_ns, payload
        self.log = logging.getLogger(NAME)
        self._ctx: Context | None = None
        self._grants = 0
        self._started = 0.0
        self._first: bytes | None = None

    def span(self) -> tuple[int, int]:
        """The virtual time it grants: from its start to its end."""
        return self.start_ns, self.until_ns

    def start(self, ctx: Context) -> None:
        self._ctx = ctx
        self._started = time.monotonic()
        self.log.info("granting virtual time for %g s, in this process", (self.until_ns - self.start_ns) * 1e-9)
        ctx.at(self.start_ns, self._grant, Rank.SOURCE)

    def _grant(self) -> None:
        assert self._ctx is not None
        now = self._ctx.now_ns()
        self._grants += 1
        if now == self.start_ns and now < self.until_ns:  # the first round's /clock comes with the second's, as
            self._first = self.payload(now)  # a recorder of the rounds takes it (in their second round)
        else:
            if self._first is not None:
                self._ctx.put(self.clock_key, self._first)
                self._first = None
            self._ctx.put(self.clock_key, self.payload(now))
        if now < self.until_ns:
            self._ctx.at(min(now + PAIR_WINDOW_NS, self.until_ns), self._grant, Rank.SOURCE)

    def close(self) -> int:
        elapsed = time.monotonic() - self._started
        virtual = (self.until_ns - self.start_ns) * 1e-9
        self.log.info(
            "granted %.3f s of virtual time in %.3f s (%.2f x real time), %d rounds",
            virtual, elapsed, virtual / elapsed if elapsed > 0 else math.inf, self._grants,
        )  # fmt: skip
        return 0
