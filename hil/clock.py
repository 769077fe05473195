"""Time for the services: stamps in nanoseconds since the Unix epoch, as ROS 2 headers carry them."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator

__all__ = ["Clock", "Loop", "RealClock", "SharedClock", "on_this_thread", "wall_clock"]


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

    def wait_until(self, event: threading.Event, t_ns: int) -> bool:
        """Wait for `event` until `t_ns` at most; whether it is set."""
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

    def wait_until(self, event: threading.Event, t_ns: int) -> bool:
        return event.wait(max(0, t_ns - time.time_ns()) * 1e-9)

    def idle(self, stop: threading.Event, poll_s: float) -> bool:
        return stop.wait(poll_s)


Loop = Callable[[int], int]
"""A component's loop as a shared thread runs it: do what is due at `now_ns`; when something next is."""


class SharedClock(RealClock):
    """The wall clock of components that share one thread, as nodes share a ROS 2 executor's thread.

    One of them runs the thread (the controller, in a container that holds the arm too); the others
    lend it their loops (`share`), and whenever it waits on this clock, for a duration or for an event,
    their loops run. A command then reaches the arm, and its pose the controller, with no thread
    hand-off: a put reaches the session's own channel subscribers before it returns.
    """

    def __init__(self) -> None:
        self._loops: tuple[Loop, ...] = ()
        self._soon: list[Callable[[], None]] = []

    def soon(self, publish: Callable[[], None]) -> None:
        """Held until the thread next waits with nothing to do: the pose that answers a command is not
        held up by the samples no one in the loop reads."""
        self._soon.append(publish)

    def _publish_soon(self) -> None:
        while self._soon:
            held, self._soon = self._soon, []
            for publish in held:
                publish()

    def share(self, loop: Loop) -> None:
        """Run `loop` whenever the thread waits, after the loops shared before it."""
        self._loops += (loop,)

    def unshare(self, loop: Loop) -> None:
        self._loops = tuple(f for f in self._loops if f is not loop)

    def run_loops(self) -> int:
        """Run every loop once; the earliest time one of them is next due."""
        now = time.time_ns()
        wake = NEVER_NS
        for loop in self._loops:
            wake = min(wake, loop(now))
        return wake

    def _wait(self, event: threading.Event, deadline_ns: int) -> bool:
        self._publish_soon()  # what the last wait's loops held: the thread has done its work since
        while True:
            wake = self.run_loops()
            if event.is_set():
                return True
            self._publish_soon()
            now = time.time_ns()
            if now >= deadline_ns:
                return False
            delay = min(wake, deadline_ns) - now
            if delay > 0 and event.wait(delay * 1e-9):
                return True

    def sleep_until(self, t_ns: int, stop: threading.Event) -> bool:
        return self._wait(stop, t_ns)

    def wait_for(self, event: threading.Event, timeout_s: float) -> bool:
        return self._wait(event, time.time_ns() + round(timeout_s * 1e9))

    def wait_until(self, event: threading.Event, t_ns: int) -> bool:
        return self._wait(event, t_ns)

    def idle(self, stop: threading.Event, poll_s: float) -> bool:
        return self._wait(stop, time.time_ns() + round(poll_s * 1e9))


NEVER_NS = 2**63 - 1
_this_thread = threading.local()


def wall_clock() -> RealClock:
    """The wall clock of the calling thread: the shared one a container runs it on, or a clock of its own."""
    clock = getattr(_this_thread, "clock", None)
    return clock if clock is not None else RealClock()


@contextlib.contextmanager
def on_this_thread(clock: SharedClock) -> Iterator[SharedClock]:
    """Make `clock` the wall clock of what runs on the calling thread until the block ends."""
    previous = getattr(_this_thread, "clock", None)
    _this_thread.clock = clock
    try:
        yield clock
    finally:
        _this_thread.clock = previous
