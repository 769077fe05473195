"""The clock as a node (`hil.executor`): /clock, as ROS 2 nodes on simulated time read it, every
`CLOCK_PERIOD_NS` of virtual time from its start to its end; and, at the end, how much virtual time
passed in how long."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Final

from hil.executor import Context, Publisher

__all__ = ["CLOCK_PERIOD_NS", "ClockNode"]

NAME = "clock"
CLOCK_PERIOD_NS: Final = 250_000_000
"""Virtual time between two /clock samples."""


class ClockNode:
    name = NAME

    def __init__(
        self,
        clock_key: str,
        start_ns: int,
        until_ns: int,
        payload: Callable[[int], bytes],
        services: tuple[str, ...] = (),
    ) -> None:
        self.clock_key, self.start_ns, self.until_ns, self.payload = clock_key, start_ns, until_ns, payload
        self.services = services
        """Those that must join before time starts (`hil.container.TimeOwner`)."""
        self.log = logging.getLogger(NAME)
        self._ctx: Context | None = None
        self._pub: Publisher | None = None
        self._started = 0.0

    def start(self, ctx: Context) -> None:
        self._ctx = ctx
        self._pub = ctx.publisher(self.clock_key)
        self._started = time.monotonic()
        self.log.info("virtual time for %g s", (self.until_ns - self.start_ns) * 1e-9)
        ctx.at(self.start_ns, self._tick)

    def _tick(self) -> None:
        assert self._ctx is not None and self._pub is not None
        now = self._ctx.now_ns()
        self._pub.put_raw(self.payload(now))
        if now < self.until_ns:
            self._ctx.at(min(now + CLOCK_PERIOD_NS, self.until_ns), self._tick)

    def close(self) -> int:
        elapsed = time.monotonic() - self._started
        virtual = (self.until_ns - self.start_ns) * 1e-9
        self.log.info(
            "granted %.3f s of virtual time in %.3f s (%.2f x real time)",
            virtual, elapsed, virtual / elapsed if elapsed > 0 else math.inf,
        )  # fmt: skip
        return 0
