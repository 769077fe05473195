"""A participant's side of virtual time (`SimClock`): it takes each grant once it holds every sample of
the rounds before, does what is due, and reports."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any, Final, Protocol

import zenoh

from hil.clock import Clock
from hil.simtime.protocol import Grant, Ready, grant_key, participant_key, ready_key

__all__ = ["SimClock"]


BARRIER_WARN_S: Final = 5.0
"""A round whose samples have not all come within this much real time is reported, with what is missing."""


class Counted(Protocol):
    """A publisher whose `seq` counts the samples it has put on `key`."""

    key: str
    seq: int


class SimClock(Clock):
    """A participant's virtual clock: `now_ns` is the time granted, waiting is waiting for grants.

    Its subscriptions note each sample with `received(key)`; its publishers are counted through
    `track`, and hand it their samples (`defer`) to put together just before it next counts them. A
    sample's time is the virtual time it carries, not when it goes out: put one by one, each woke
    Zenoh's sending thread, which on a loaded machine took the CPU from the loop (docs/performance.md
    has the figures). With `observer`, it takes grants but reports nothing (the recorder: the loop
    never waits for it).
    """

    virtual = True
    delay_ns = 0
    """Virtual time a sample takes to reach this participant (`PairClock`: from the other end)."""

    def __init__(
        self, session: zenoh.Session, ns: str, name: str, stop: threading.Event, observer: bool = False
    ) -> None:
        self.name = name
        self._stop = stop
        self._observer = observer
        self._log = logging.getLogger(name)
        self._lock = threading.Condition()
        self._grants: list[Grant] = []
        self._received: dict[str, int] = {}
        self._listens: list[zenoh.KeyExpr] = []
        self._listened_keys: dict[str, bool] = {}
        self._tracked: list[Counted] = []
        self._deferred: deque[tuple[Any, bytes, bytes]] = deque()
        """(publisher, payload, attachment) of the samples counted and not put yet, in order."""
        self._last_ready = b""
        self.grant: Grant | None = None
        """The grant being run; None before the first."""
        self._ready_pub = session.declare_publisher(
            ready_key(ns, name), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._subscriber = session.declare_subscriber(grant_key(ns), self._on_grant)
        self._session = session
        self._ns = ns
        self._token: zenoh.LivelinessToken | None = None
        self._reported = -1
        self._next_ns: int | None = None
        self._on_round: list[Callable[[], None]] = []
        self._drains: list[Callable[[], None]] = []
        self._waiting_for: dict[str, int] | None = None

    def join(self) -> None:
        """Declare this participant to the owner: call once every subscription is declared."""
        self._token = self._session.liveliness().declare_token(participant_key(self._ns, self.name))

    def listen(self, key_exprs: Iterable[str]) -> None:
        """Key expressions whose samples this participant must have before it takes a grant."""
        self._listens += [zenoh.KeyExpr(k) for k in key_exprs]
        self._listened_keys.clear()

    def track(self, publisher: Counted) -> None:
        self._tracked.append(publisher)

    def defer(self, publisher: Any, payload: bytes, attachment: bytes) -> None:
        """Put the sample with the others before they are next counted (a tracked publisher's `put`)."""
        self._deferred.append((publisher, payload, attachment))

    def flush(self) -> None:
        """Put every deferred sample, in the order they were published. Never called holding the lock, which
        Zenoh's threads take: a put that blocks must not stop the one that would unblock it."""
        deferred = self._deferred
        while deferred:
            publisher, payload, attachment = deferred.popleft()
            publisher.put(payload, attachment=attachment)

    def drained_by(self, drain: Callable[[], None]) -> None:
        """A subscription whose samples wait in a channel until `drain`, called in the participant's
        thread, takes them in (noting each with `received`): no Python runs on the bus's threads for
        them, and no lock is handed over between threads per sample."""
        self._drains.append(drain)

    def _poll_s(self) -> float:
        return 0.0005 if self._drains else 0.05  # a channel does not wake a waiter: look again soon

    def on_round(self, callback: Callable[[], None]) -> None:
        """Called in the participant's thread each time it takes a grant, before it runs the round."""
        self._on_round.append(callback)

    def visible(self, key: str) -> int:
        """Samples on `key` that this round may see: those published before it. Later ones may have come
        already, but using them would make the run depend on how fast the bus was."""
        return self.grant.expected.get(key, 0) if self.grant is not None else 0

    def received(self, key: str) -> None:
        n = self._received[key] = self._received.get(key, 0) + 1  # one subscription (one thread) per key
        waiting = self._waiting_for
        if waiting is not None and n >= waiting.get(key, n + 1):
            with self._lock:
                self._lock.notify_all()

    def _on_grant(self, sample: zenoh.Sample) -> None:
        grant = Grant.decode(sample.payload.to_bytes())
        with self._lock:
            if self.grant is not None and grant.round <= self.grant.round:
                if grant.round == self.grant.round and self._reported == grant.round:
                    self._ready_pub.put(self._last_ready)  # the owner asks again: the report was lost
                return
            if any(g.round >= grant.round for g in self._grants):
                return  # asked again before this participant got to it
            self._grants.append(grant)
            self._lock.notify_all()

    def _published(self) -> dict[str, int]:
        """Samples this participant has published so far, per key (put, once `flush` has run)."""
        published: dict[str, int] = {}
        for pub in self._tracked:
            published[pub.key] = published.get(pub.key, 0) + pub.seq
        return published

    def _send_ready(self) -> None:
        assert self.grant is not None
        self._last_ready = Ready(self.grant.round, self.name, self._published(), self._next_ns).encode()
        self._ready_pub.put(self._last_ready)

    def _listened(self, key: str) -> bool:
        if key not in self._listened_keys:
            self._listened_keys[key] = any(e.intersects(zenoh.KeyExpr(key)) for e in self._listens)
        return self._listened_keys[key]

    def _missing(self, expected: dict[str, int]) -> dict[str, int]:
        """Samples of those `expected` (per key) not here yet, on the keys listened to."""
        for drain in self._drains:
            drain()
        return {
            k: n - self._received.get(k, 0)
            for k, n in expected.items()
            if self._received.get(k, 0) < n and self._listened(k)
        }

    def step(self, next_ns: int | None) -> Grant | None:
        """Report this round done, with work next due at `next_ns` (None: only on input), and take the
        next grant once its samples are all here; None when stopped or time has ended."""
        self._report(next_ns)
        return self._take_grant()

    def _report(self, next_ns: int | None) -> None:
        self.flush()
        with self._lock:
            if self.grant is not None and not self._observer:
                self._next_ns = next_ns
                self._reported = self.grant.round
                self._send_ready()

    def _take_grant(self) -> Grant | None:
        with self._lock:
            warned = time.monotonic() + BARRIER_WARN_S
            while True:
                if self._stop.is_set():
                    break
                if self._grants:
                    self._waiting_for = self._grants[0].expected  # before the check: no wake-up is lost
                    if not self._missing(self._grants[0].expected):
                        self._waiting_for = None
                        break
                self._lock.wait(self._poll_s())
                if time.monotonic() > warned and self._grants:
                    waiting = self._grants[0]
                    self._log.warning("round %d waits for samples: %s", waiting.round, self._missing(waiting.expected))
                    warned = time.monotonic() + BARRIER_WARN_S
            if not self._stop.is_set():
                self.grant = self._grants.pop(0)
                if self.grant.end:
                    self._stop.set()
        if self._stop.is_set():
            with contextlib.suppress(zenoh.ZError):  # what was published last still goes out
                self.flush()
            return None
        for callback in self._on_round:
            callback()
        return self.grant

    # Clock

    def now_ns(self) -> int:
        if self.grant is None:
            self.step(None)
        return self.grant.t_ns if self.grant is not None else 0

    def sleep_until(self, t_ns: int, stop: threading.Event) -> bool:
        if self.grant is None:
            self.step(None)
        while self.grant is not None and self.grant.t_ns < t_ns:
            if self.step(t_ns) is None:
                return True
        return stop.is_set() or self.grant is None

    def wait_for(self, event: threading.Event, timeout_s: float) -> bool:
        return self.wait_until(event, self.now_ns() + round(timeout_s * 1e9))

    def wait_until(self, event: threading.Event, t_ns: int) -> bool:
        deadline = t_ns
        while not event.is_set():
            if self.now_ns() >= deadline or self.step(deadline) is None:
                return event.is_set()
        return True

    def idle(self, stop: threading.Event, poll_s: float) -> bool:
        return self.step(self.now_ns() + round(poll_s * 1e9)) is None or stop.is_set()
