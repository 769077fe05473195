"""The wall clock components share one thread on (`hil.clock.SharedClock`): while one waits, the others'
loops run, in the order they were shared, and what `soon` holds waits for the thread to be idle."""

from __future__ import annotations

import threading
import time

from hil.clock import NEVER_NS, SharedClock


def test_a_wait_runs_the_shared_loops_until_one_of_them_sets_the_event() -> None:
    clock = SharedClock()
    answered = threading.Event()
    calls: list[str] = []
    due = [time.time_ns() + 20_000_000]  # the arm's next tick, 20 ms from now

    def arm(now: int) -> int:
        calls.append("arm")
        if now >= due[0]:
            answered.set()  # as a pose reaching the controller's channel would
        return due[0]

    def drain(now: int) -> int:
        calls.append("drain")
        return NEVER_NS

    clock.share(arm)
    clock.share(drain)
    started = time.monotonic()
    assert clock.wait_for(answered, 5.0)
    assert time.monotonic() - started >= 0.019  # slept until the arm was due, not spinning to the timeout
    assert calls[:2] == ["arm", "drain"] and calls.count("arm") == calls.count("drain") >= 2
    clock.unshare(arm)
    calls.clear()
    assert not clock.wait_for(threading.Event(), 0.01)  # times out; the unshared loop runs no more
    assert "arm" not in calls and "drain" in calls


def test_what_soon_holds_is_published_once_the_thread_waits_again() -> None:
    clock = SharedClock()
    published: list[int] = []
    answered = threading.Event()

    def arm(now: int) -> int:
        clock.soon(lambda: published.append(now))
        answered.set()
        return NEVER_NS

    clock.share(arm)
    assert clock.wait_for(answered, 1.0)
    assert published == []  # the answer came first: nothing held it up
    answered.clear()
    clock.unshare(arm)
    assert not clock.wait_for(answered, 0.001)
    assert len(published) == 1  # the next wait published it before anything else
