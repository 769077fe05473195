"""The executor's clocks (`hil.executor.Clock`): the wall clock, and virtual time in one process. Virtual
time across processes is `hil.lockstep`'s. Times are nanoseconds since the Unix epoch, as ROS 2 headers
carry them.

`WallClock` is what a real arm and a sensor bridge run on: a timer is due at an absolute CLOCK_MONOTONIC
deadline (the epoch's time of day taken once, at the clock's start, so that a change of the system time
moves no deadline and no stamp goes back), and the executor sleeps until the earliest one or until a
sample from the bus wakes it, as a real-time loop sleeps to its next period. `VirtualClock` is a
discrete-event simulation: time jumps to the earliest event, and the whole run is in the process.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Final

from hil.executor import NEVER_NS, STOP_EVERY

if TYPE_CHECKING:
    from hil.executor import Executor

__all__ = ["LONGEST_SLEEP_S", "OBSERVED_S", "SIM_EPOCH_NS", "VirtualClock", "WallClock"]

SIM_EPOCH_NS: Final = 1_000_000_000 * 1_000_000_000
"""Virtual time's start, ns since the epoch (2001-09-09): the same in every run, far from zero."""
LONGEST_SLEEP_S: Final = 0.5
"""Longest the wall clock sleeps between two looks, with nothing due: a stop wakes it sooner."""
OBSERVED_S: Final = 0.005
"""On the wall clock, how often samples for the observers (a recorder) are taken in and settled, when
nothing else wakes the executor: they do not wake it one by one, and what a kill -9 loses is what it
holds."""


class WallClock:
    """The wall clock: events at their CLOCK_MONOTONIC deadlines, samples from the bus as they come."""

    virtual = False
    arrivals = "handed"

    def __init__(self, until_ns: int = NEVER_NS) -> None:
        self._offset = time.time_ns() - time.monotonic_ns()
        self.until_ns = until_ns

    @property
    def start_ns(self) -> int:
        return self.now_ns(0)

    def now_ns(self, instant_ns: int = 0) -> int:
        return time.monotonic_ns() + self._offset

    def open(self, stop: threading.Event) -> bool:
        return True

    def begin(self, executor: Executor) -> int:
        return self.now_ns()

    def settled(self, instant_ns: int) -> int:
        return instant_ns

    def next_instant(self, executor: Executor, due_ns: int, stop: threading.Event) -> int | None:
        wake = executor.wake
        longest = OBSERVED_S if executor.observes() else LONGEST_SLEEP_S
        while True:
            taken = executor.take_in()
            if stop.is_set():
                return None
            now = self.now_ns()
            if taken:
                executor.settle(now)
            due = executor.next_due()
            if due <= now:
                return now
            executor.idle = True  # from here on a sample that comes wakes the thread
            if not executor.holds_input():
                wake.wait(min((due - now) * 1e-9, longest))
            wake.clear()
            executor.idle = False

    def stopwatch(self) -> Callable[[], float] | None:
        return time.perf_counter

    def end(self, executor: Executor) -> None:
        pass


class VirtualClock:
    """Virtual time in one process, from `start_ns` to `until_ns`: time jumps to the earliest event."""

    virtual = True
    arrivals = "none"

    def __init__(self, start_ns: int = SIM_EPOCH_NS, until_ns: int = NEVER_NS) -> None:
        self.start_ns, self.until_ns = start_ns, until_ns
        self._looks = 0

    def now_ns(self, instant_ns: int) -> int:
        return instant_ns

    def open(self, stop: threading.Event) -> bool:
        return True

    def begin(self, executor: Executor) -> int:
        return self.start_ns

    def settled(self, instant_ns: int) -> int:
        return instant_ns

    def next_instant(self, executor: Executor, due_ns: int, stop: threading.Event) -> int | None:
        self._looks += 1
        if due_ns == NEVER_NS or (self._looks % STOP_EVERY == 0 and stop.is_set()):
            return None
        return due_ns

    def stopwatch(self) -> Callable[[], float] | None:
        return None

    def end(self, executor: Executor) -> None:
        pass
