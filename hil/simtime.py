"""Virtual time across processes: one clock owner grants time, every participant runs up to it, in lockstep.

The owner (`hil clock`) grants a time T in numbered rounds. A participant takes a grant only once it
has received every sample published in the rounds before (the grant carries the count per key, the
participants' reports their own), so what any process does in a round depends on nothing but what
was published before it: the same inputs give the same run, to the byte. It then does what is due by
T and reports how many samples it has published per key and when it next has something due. Until a
round publishes nothing, the owner grants the same T again (so a reaction at T is seen at T); then it
grants the earliest time anyone has something due. Time thus jumps from event to event, as fast as
the bus allows, and no process ever misses a step for being slow.

The controller and the arm do not wait for a round per command: within each round they hand a turn
to each other directly (`PairClock`), with a modelled bus delay between them.

`Schedule` is the owner's decision, pure; `SimClock` is a participant's side on the bus.
"""

from __future__ import annotations

import contextlib
import json
import logging
import struct
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import ClassVar, Final, Protocol

import zenoh

from hil.clock import Clock
from hil.errors import HilError

__all__ = [
    "LOOKAHEAD_NS",
    "PAIR_WINDOW_NS",
    "SIM_EPOCH_NS",
    "Grant",
    "HostedEnd",
    "PairClock",
    "Ready",
    "Schedule",
    "SimClock",
    "Turn",
    "grant_key",
    "hosting",
    "participant_key",
    "ready_key",
    "turn_key",
]

SIM_EPOCH_NS: Final = 1_000_000_000 * 1_000_000_000
"""Virtual time's start, ns since the epoch (2001-09-09): the same in every run, far from zero."""
BARRIER_WARN_S: Final = 5.0
"""A round whose samples have not all come within this much real time is reported, with what is missing."""
TURNS_HELD: Final = 64
"""Turns a pair clock's channel holds: one at a time is ever outstanding."""
MAX_DELTA_ROUNDS: Final = 10_000
"""Rounds at one instant before the owner gives up: the participants keep reacting to each other."""
PAIR_WINDOW_NS: Final = 250_000_000
"""Virtual time the controller and the arm run per round of the owner, handing the turn to each other
within it. Shorter than `LOOKAHEAD_NS`, so every reference due in a round was published in a round
before it."""
LOOKAHEAD_NS: Final = 2 * PAIR_WINDOW_NS
"""How far ahead of the time granted a source of references (the trajectory, a replay) publishes them,
each stamped and timed as when it is due, so a controller taking the newest at any time of the next
round has it."""


def _sync(ns: str) -> str:
    return f"hil_sim/{ns}"  # outside the arm's namespace: not recorded, not replayed


def grant_key(ns: str) -> str:
    return f"{_sync(ns)}/grant"


def ready_key(ns: str, name: str) -> str:
    return f"{_sync(ns)}/ready/{name}"


def turn_key(ns: str, name: str) -> str:
    """Where one end of the control loop is handed the turn by the other (`PairClock`)."""
    return f"{_sync(ns)}/turn/{name}"


def participant_key(ns: str, name: str) -> str:
    """Liveliness token of a participant, declared once it listens to grants and its inputs."""
    return f"{_sync(ns)}/participant/{name}"


@dataclass(frozen=True)
class Grant:
    """Round `round`: run up to `t_ns`, once `expected[key]` samples have come on each key listened to."""

    round: int
    t_ns: int
    expected: dict[str, int]
    end: bool = False
    """No more time: stop."""

    def encode(self) -> bytes:
        return json.dumps({"round": self.round, "t": self.t_ns, "expected": self.expected, "end": self.end}).encode()

    @classmethod
    def decode(cls, data: bytes) -> Grant:
        d = json.loads(data)
        return cls(int(d["round"]), int(d["t"]), {str(k): int(v) for k, v in d["expected"].items()}, bool(d["end"]))


@dataclass(frozen=True)
class Ready:
    """A participant done with round `round`: its samples so far per key, and when it next has work."""

    round: int
    name: str
    published: dict[str, int]
    next_ns: int | None

    def encode(self) -> bytes:
        d = {"round": self.round, "name": self.name, "published": self.published, "next": self.next_ns}
        return json.dumps(d).encode()

    @classmethod
    def decode(cls, data: bytes) -> Ready:
        d = json.loads(data)
        published = {str(k): int(v) for k, v in d["published"].items()}
        return cls(int(d["round"]), str(d["name"]), published, None if d["next"] is None else int(d["next"]))


@dataclass
class Schedule:
    """The owner's decisions: the next grant once every participant is ready with the current round."""

    participants: frozenset[str]
    start_ns: int = SIM_EPOCH_NS
    until_ns: int | None = None
    idle_step_ns: int = 10_000_000
    """How far time moves when no one has anything due (so a run without events still reaches its end)."""
    round: int = 0
    t_ns: int = field(init=False)
    _ready: dict[str, Ready] = field(default_factory=dict)
    _published: dict[str, int] = field(default_factory=dict)
    _deltas: int = 0

    def __post_init__(self) -> None:
        self.t_ns = self.start_ns

    def first(self, own: dict[str, int]) -> Grant:
        return Grant(0, self.t_ns, dict(own))

    def on_ready(self, ready: Ready, own: dict[str, int]) -> Grant | None:
        """The next grant once the round is complete (`own`: the owner's samples per key); else None."""
        if ready.round != self.round or ready.name not in self.participants:
            return None
        self._ready[ready.name] = ready
        if set(self._ready) != self.participants:
            return None
        published: dict[str, int] = dict(own)
        for r in self._ready.values():
            for key, n in r.published.items():
                published[key] = published.get(key, 0) + n
        changed = published != self._published
        self._published = published
        dues = [r.next_ns for r in self._ready.values() if r.next_ns is not None]
        self._ready = {}
        self.round += 1
        previous = self.t_ns
        due = min(dues) if dues else self.t_ns + self.idle_step_ns
        if due <= self.t_ns and changed:  # asked for: someone may react to it at this same instant
            self._deltas += 1
            if self._deltas > MAX_DELTA_ROUNDS:
                raise HilError(f"virtual time is stuck at {self.t_ns} ns: {MAX_DELTA_ROUNDS} rounds without an end")
        else:  # a time already granted, with nothing new, is the next instant
            self._deltas = 0
            self.t_ns = max(self.t_ns + 1, due)
        if self.until_ns is not None and self.t_ns > self.until_ns:
            if previous < self.until_ns:  # the time up to the end is still run
                self.t_ns = self.until_ns
                return Grant(self.round, self.t_ns, published)
            return Grant(self.round, self.until_ns, published, end=True)
        return Grant(self.round, self.t_ns, published)


class Counted(Protocol):
    """A publisher whose `seq` counts the samples it has put on `key`."""

    key: str
    seq: int


class SimClock(Clock):
    """A participant's virtual clock: `now_ns` is the time granted, waiting is waiting for grants.

    Its subscriptions note each sample with `received(key)`; its publishers are counted through
    `track`. With `observer`, it takes grants but reports nothing (the recorder: the loop never waits
    for it).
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
                    self._send_ready()  # the owner asks again: the report was lost
                return
            if any(g.round >= grant.round for g in self._grants):
                return  # asked again before this participant got to it
            self._grants.append(grant)
            self._lock.notify_all()

    def _published(self) -> dict[str, int]:
        """Samples this participant has published so far, per key."""
        published: dict[str, int] = {}
        for pub in self._tracked:
            published[pub.key] = published.get(pub.key, 0) + pub.seq
        return published

    def _send_ready(self) -> None:
        assert self.grant is not None
        self._ready_pub.put(Ready(self.grant.round, self.name, self._published(), self._next_ns).encode())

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
                    return None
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
            self.grant = self._grants.pop(0)
            if self.grant.end:
                self._stop.set()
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
        deadline = self.now_ns() + round(timeout_s * 1e9)
        while not event.is_set():
            if self.now_ns() >= deadline or self.step(deadline) is None:
                return event.is_set()
        return True

    def idle(self, stop: threading.Event, poll_s: float) -> bool:
        return self.step(self.now_ns() + round(poll_s * 1e9)) is None or stop.is_set()


@dataclass(frozen=True)
class Turn:
    """The control loop's turn, handed from one end to the other within round `round`: the sender has
    run up to `t_ns` and published `published` samples per key by then. From the controller, also
    how far the arm may run (`until_ns`, when the controller wakes up anyway) and whether it waits for
    an acknowledgement (else for any state sample)."""

    round: int
    t_ns: int
    published: dict[str, int]
    until_ns: int = 0
    on_ack: bool = True

    # Binary, not JSON like the owner's rounds: two turns cross per probe, thousands a second.
    # round, t_ns, until_ns, on_ack, number of keys; then one int64 count per key; then the keys, NUL-separated.
    _HEADER: ClassVar = struct.Struct("<qqq?H")
    _keys_seen: ClassVar[dict[bytes, tuple[str, ...]]] = {}  # a sender's keys are the same every turn
    _KEY_SETS_HELD: ClassVar = 64

    def encode(self) -> bytes:
        n = len(self.published)
        head = self._HEADER.pack(self.round, self.t_ns, self.until_ns, self.on_ack, n)
        return head + struct.pack(f"<{n}q", *self.published.values()) + "\0".join(self.published).encode()

    @classmethod
    def decode(cls, data: bytes) -> Turn:
        round_, t_ns, until_ns, on_ack, n = cls._HEADER.unpack_from(data)
        counts = struct.unpack_from(f"<{n}q", data, cls._HEADER.size)
        names = data[cls._HEADER.size + 8 * n :]
        keys = cls._keys_seen.get(names)
        if keys is None:
            keys = tuple(names.decode().split("\0")) if n else ()
            if len(keys) != n:
                raise ValueError(f"a turn names {len(keys)} keys for {n} counts")
            if len(cls._keys_seen) >= cls._KEY_SETS_HELD:
                cls._keys_seen.clear()
            cls._keys_seen[names] = keys
        return cls(round_, t_ns, dict(zip(keys, counts, strict=True)), until_ns, on_ack)


class PairClock(SimClock):
    """Virtual time for the two ends of the control loop: the controller (the Clock methods) and the
    arm (`take_turn`, `give_turn`).

    A probe is a command and the pose that answers it; a round through the owner for each would cost
    two more trips over the bus. So within each round of the owner (`PAIR_WINDOW_NS` of virtual time)
    the two hand a turn to each other directly: only one of them runs at a time, and it hands over
    with the count of samples it has published, so the other sees exactly those, however fast the bus
    is. The controller runs until it waits (for a pose, a reference, a period); the arm then runs up
    to the controller's wake-up, or until what the controller waits for has been published and had
    `delay_ns` to reach it, and hands back. A sample is seen `delay_ns` after it was published, so
    neither end can see anything the other publishes later: the run is the same to the byte. The
    owner's rounds keep the trajectory and the recorder in step.
    """

    def __init__(
        self, session: zenoh.Session, ns: str, name: str, peer: str, stop: threading.Event, delay_ns: int = 0
    ) -> None:
        super().__init__(session, ns, name, stop)
        self.local_ns = 0
        """Where this end has run to (within the round granted)."""
        self.delay_ns = delay_ns
        self.acknowledged = True
        """The controller's waits end with the arm's acknowledgement (False: with any state sample)."""
        self._seen: dict[str, int] = {}
        self._turn_pub = session.declare_publisher(
            turn_key(ns, peer), congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )  # sent at once, not held for a batch: the other end waits for it
        # The thread that waits for a turn takes it from the channel itself: no callback to hand it over.
        self._turn_sub = session.declare_subscriber(turn_key(ns, name), zenoh.handlers.FifoChannel(TURNS_HELD))
        self._own_key = turn_key(ns, name)
        self._soon: list[Callable[[], None]] = []
        self._peer = getattr(_hosted, "ends", {}).get(peer)
        """The other end, when this thread runs it too (`hosting`): a hand-over is then a call."""
        threading.Thread(target=self._wake_when_stopped, name=f"{name}-stop", daemon=True).start()

    def _wake_when_stopped(self) -> None:
        """A wait for a turn blocks in the channel: once stopped, an empty sample ends it."""
        self._stop.wait()
        with contextlib.suppress(zenoh.ZError):  # the session is closed already: no one waits
            self._session.put(self._own_key, b"")

    def _begin(self) -> Grant | None:
        if self.grant is None and self.step(None) is not None:
            assert self.grant is not None
            self.local_ns = self.grant.t_ns
        return self.grant

    def soon(self, publish: Callable[[], None]) -> None:
        self._soon.append(publish)

    def _publish_soon(self) -> None:
        """What `soon` holds: after a hand-over, while the other end works, or before a round ends."""
        for publish in self._soon:
            publish()
        self._soon.clear()

    def _end_round(self) -> bool:
        """Report the round done once this end has run all of it; False when time has ended. A hosted
        other end has run all of it too, and takes the next grant with this one."""
        assert self.grant is not None
        if self._peer is not None:
            self._peer.end_round()
        self._publish_soon()  # every sample of a round is published within it
        ended = self.step(self.grant.t_ns + PAIR_WINDOW_NS) is None
        if self._peer is not None:
            self._peer.next_round()
        return not ended

    def hosted(self, turn: Callable[[Turn], Turn | None], ready: Callable[[], object]) -> HostedEnd:
        """The arm's end as the controller's thread runs it: `turn` for each turn; `ready` waits until
        the arm is set up (it has taken the first grant)."""

        def end_round() -> None:
            ready()
            if self._begin() is not None:
                assert self.grant is not None
                self._publish_soon()
                self._report(self.grant.t_ns + PAIR_WINDOW_NS)

        def next_round() -> None:
            ready()
            self._take_grant()

        return HostedEnd(turn, end_round, next_round)

    def _turn(self, until_ns: int = 0) -> Turn:
        """The turn this end hands over, having run to `local_ns`: what it has published by then."""
        assert self.grant is not None
        return Turn(self.grant.round, self.local_ns, self._published(), until_ns, self.acknowledged)

    def _hand_over(self, until_ns: int = 0) -> None:
        self._turn_pub.put(self._turn(until_ns).encode())
        self._publish_soon()

    def _take_over(self) -> Turn | None:
        """The other end's turn, once every sample it counts has come; None when stopped."""
        if self._stop.is_set():
            return None
        payload = self._turn_sub.recv().payload.to_bytes()
        if not payload:
            return None
        return self.take(Turn.decode(payload))

    def take(self, turn: Turn) -> Turn | None:
        """Take `turn` from the other end, once every sample it counts has come; None when stopped."""
        if self._begin() is None:
            return None
        with self._lock:
            while self._missing(turn.published):  # they came before it on the same link: rarely waits
                if self._stop.is_set():
                    return None
                self._waiting_for = turn.published
                self._lock.wait(self._poll_s())
            self._waiting_for = None
        self.local_ns = turn.t_ns
        self._seen.update(turn.published)
        for callback in self._on_round:
            callback()
        return turn

    def visible(self, key: str) -> int:
        return max(super().visible(key), self._seen.get(key, 0))

    # The controller's side

    def _run_until(self, deadline_ns: int, event: threading.Event | None) -> bool:
        """Let the arm run until `event` is set or `deadline_ns`; True if stopped or time has ended."""
        if self._begin() is None:
            return True
        while event is None or not event.is_set():
            if self.local_ns >= deadline_ns:
                return False
            assert self.grant is not None
            if self.local_ns >= self.grant.t_ns:
                if not self._end_round():
                    return True
                continue
            until = min(deadline_ns, self.grant.t_ns)
            if self._peer is None:
                self._hand_over(until)
                if self._take_over() is None:
                    return True
                continue
            turn = self._turn(until)
            self._publish_soon()
            back = self._peer.turn(turn)  # the arm runs its turn on this thread
            if back is None or self.take(back) is None:
                return True
        return False

    def now_ns(self) -> int:
        self._begin()
        return self.local_ns

    def sleep_until(self, t_ns: int, stop: threading.Event) -> bool:
        return self._run_until(t_ns, None) or stop.is_set()

    def wait_for(self, event: threading.Event, timeout_s: float) -> bool:
        self._run_until(self.now_ns() + round(timeout_s * 1e9), event)
        return event.is_set()

    def idle(self, stop: threading.Event, poll_s: float) -> bool:
        return self._run_until(self.now_ns() + round(poll_s * 1e9), None) or stop.is_set()

    # The arm's side

    def take_turn(self) -> Turn | None:
        """The controller's turn: the commands it counts are here; run up to its `until_ns` at most,
        then `give_turn`. None when time has ended or on stop."""
        if self._begin() is None:
            return None
        assert self.grant is not None
        while self.local_ns >= self.grant.t_ns:
            if not self._end_round():
                return None
        return self._take_over()

    def give_turn(self, t_ns: int) -> None:
        """Hand the turn back, having run up to `t_ns`."""
        self.local_ns = t_ns
        self._hand_over()

    def hand_back(self, t_ns: int) -> Turn:
        """Hosted: the turn to hand back, having run up to `t_ns` (what `give_turn` sends)."""
        self.local_ns = t_ns
        turn = self._turn()
        self._publish_soon()
        return turn


@dataclass(frozen=True)
class HostedEnd:
    """The arm's end of the control loop, run on the controller's thread (`PairClock.hosted`)."""

    turn: Callable[[Turn], Turn | None]
    """Take the controller's turn, run, and give the one it hands back; None when stopped."""
    end_round: Callable[[], None]
    """Report the round done: the controller has run all of it, so the arm has too."""
    next_round: Callable[[], None]
    """Take the next grant, once the controller has taken it."""


_hosted = threading.local()


@contextlib.contextmanager
def hosting(ends: dict[str, HostedEnd]) -> Iterator[None]:
    """Within the block, a pair clock opened on this thread whose peer is in `ends` calls it directly."""
    previous = getattr(_hosted, "ends", {})
    _hosted.ends = {**previous, **ends}
    try:
        yield
    finally:
        _hosted.ends = previous
