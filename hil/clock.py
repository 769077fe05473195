"""Time for the services: stamps in nanoseconds since the Unix epoch, as ROS 2 headers carry them."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

__all__ = ["Clock", "RealClock"]


class Clock:
    """Interface of a clock; `RealClock` is the wall clock, `hil.simtime.SimClock` virtual time."""

    virtual = False
    """Time is granted, not measured: durations are virtual and compute time is not reported."""

    def now_ns(self) -> int:
        raise NotImplementedError

    def sleep_until(self, t_ns: int, stop: threading.Event) -> bool:
        """Sleep until `t_ns` or until `stop` is set; True if stopped."""
        raise NotImplementedError

    def wait_for(self, event: threading.Event, timeout_s: float) -> bool:
        """Wait for `event` at most `timeout_s` of this clock's time; whether it is set."""
        raise NotImplementedError

    def idle(self, stop: threading.Event, poll_s: float) -> bool:
        """Let time pass while waiting for input (`poll_s` of it); True if stopped."""
        raise NotImplementedError

    def soon(self, publish: Callable[[], None]) -> None:
        """Run `publish`, which no one in the control loop waits for, once it holds no one up: at once
        here; in lockstep, once the turn is handed to the other end (`hil.simtime.PairClock`)."""
        publish()


class RealClock(Clock):
    def now_ns(self) -> int:
        return time.time_ns()

    def sleep_until(self, t_ns: int, stop: threading.Event) -> bool:
        delay = (t_ns - time.time_ns()) * 1e-9
        if delay > 0:
            return stop.wait(delay)
        return stop.is_set()

    def wait_for(self, event: threading.Event, timeout_s: float) -> bool:
        return event.wait(timeout_s)

    def idle(self, stop: threading.Event, poll_s: float) -> bool:
        return stop.wait(poll_s)
