"""Time for the services: stamps in nanoseconds since the Unix epoch, as ROS 2 headers carry them."""

from __future__ import annotations

import threading
import time

__all__ = ["Clock", "RealClock"]


class Clock:
    """Interface of a clock; `RealClock` is the wall clock."""

    def now_ns(self) -> int:
        raise NotImplementedError

    def sleep_until(self, t_ns: int, stop: threading.Event) -> bool:
        """Sleep until `t_ns` or until `stop` is set; True if stopped."""
        raise NotImplementedError


class RealClock(Clock):
    def now_ns(self) -> int:
        return time.time_ns()

    def sleep_until(self, t_ns: int, stop: threading.Event) -> bool:
        delay = (t_ns - time.time_ns()) * 1e-9
        if delay > 0:
            return stop.wait(delay)
        return stop.is_set()
