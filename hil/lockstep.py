"""Virtual time across processes (`LockstepClock`): each process's executor runs its events as far as the
others allow, and the same seed gives the same run to the byte as in one process.

It is conservative time advance with lookahead, as in the Chandy-Misra-Bryant null-message algorithm and
HLA's time management: a process may run an event at time t once no sample due at t or before can still
come to it. A sample takes the bus delay (`--sim-delay`, above 0) to reach another process, so a
process that cannot publish anything before E lets the processes it feeds run to E + delay. Each
process says where it stands in a *promise* (`Promise`) whenever it cannot go on:

- when its next own event is (its timers, and the samples it holds that would make it publish);
- how many samples it has published on each key, so that the others know when they hold them all;
- what would wake it sooner (`hil.executor.Context.woken_by`): a control loop waiting for the pose
  that acknowledges command n says so, and the arm, which sees every sample it publishes, may run
  ahead until it publishes that pose; then the two take turns, one hand-over each way per probe.

From the promises of the processes that feed it, a process takes its horizon (`horizons`): it runs every
event before it, then promises again. A source with no inputs (the trajectory) runs ahead at most
`RUN_AHEAD_NS` of those it feeds; a sink (the recorder) writes what every process has gone past.

The owner of time (the process holding `hil clock`, `Coordinator`) starts it: once every participant
has joined it says when time starts and ends and which processes take part; each sends its first
promise with what it publishes and subscribes to (`Joined`), and runs once it has everyone's. At the
end each says it is done, and the owner lets them go once all are, so that no one leaves before the
others hold its last samples.
"""

from __future__ import annotations

import json
import logging
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Final

import zenoh

from hil.clock import SIM_EPOCH_NS
from hil.errors import ConfigError, HilError
from hil.executor import NEVER_NS, Wake

if TYPE_CHECKING:
    from hil.executor import Executor

__all__ = [
    "ANY",
    "NOWAKE",
    "RUN_AHEAD_NS",
    "Coordinator",
    "Joined",
    "LockstepClock",
    "Plan",
    "Promise",
    "horizons",
    "sync_key",
]

RUN_AHEAD_NS: Final = 1_000_000_000
"""How far a source with no inputs runs ahead of those it feeds (what they hold of it in memory)."""
SETTLE_S: Final = 0.3
"""Wait after the last participant joins, so the bus knows every subscription before time starts."""
RESEND_S: Final = 1.0
"""The owner's start or end, sent again while someone has not answered it."""
JOIN_TIMEOUT_S: Final = 30.0
END_TIMEOUT_S: Final = 60.0
"""How long a process that is done waits for the others to be (a recorder on a busy machine catches up)."""
POLL_S: Final = 0.0005
"""How often a process that waits for samples a promise counts looks again (they come in channels)."""
WARN_S: Final = 5.0
NOWAKE: Final = -2
"""A subscription whose samples do not make its node publish (`Promise.wakes`)."""
ANY: Final = -1
"""A subscription any sample of which may make its node publish at once."""


def sync_key(ns: str, *parts: str) -> str:
    """Where the processes of namespace `ns` keep time together: outside the arm's keys, not recorded."""
    return "/".join(("hil_sim", ns, *parts))


@dataclass(frozen=True)
class Joined:
    """What a process publishes and subscribes to, as the others need to know it."""

    label: str
    publishes: tuple[str, ...]
    waking: tuple[tuple[str, int], ...]
    """(key expression, bus delay) of each subscription whose samples run a node's code at their time."""
    looked: tuple[tuple[str, int], ...]
    """(key expression, bus delay) of those whose newest sample a node looks at when it runs."""
    observed: tuple[str, ...]
    """Key expressions written down as they come (a recorder)."""

    def to_json(self) -> dict[str, Any]:
        return {
            "label": self.label, "publishes": self.publishes, "waking": self.waking, "looked": self.looked,
            "observed": self.observed,
        }  # fmt: skip

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Joined:
        def pairs(xs: list[list[Any]]) -> tuple[tuple[str, int], ...]:
            return tuple((str(k), int(v)) for k, v in xs)

        return cls(
            str(d["label"]), tuple(map(str, d["publishes"])), pairs(d["waking"]), pairs(d["looked"]),
            tuple(map(str, d["observed"])),
        )  # fmt: skip


@dataclass(frozen=True)
class Promise:
    """Where a process stands, once it cannot go on: see the module's docstring."""

    serial: int
    next_ns: int
    """Its earliest event that may publish (NEVER_NS: none), without new samples."""
    horizon_ns: int
    """Where it waits: every sample due before it from elsewhere, it has had (so any still on its way to it
    is due there or later)."""
    published: tuple[int, ...]
    """Samples published so far on each key of `Joined.publishes`."""
    received: tuple[int, ...]
    """Samples taken in so far by each subscription of `Joined.waking`."""
    wakes: tuple[int, ...]
    """Per subscription of `Joined.waking`: NOWAKE, ANY, or the command whose acknowledgement (or a later
    one's) would make it publish."""
    done: bool = False
    joined: Joined | None = None
    """What it publishes and subscribes to, in its first."""

    _HEAD: ClassVar = struct.Struct("<qqqBHH")

    def encode(self) -> bytes:
        n, m = len(self.published), len(self.received)
        head = self._HEAD.pack(self.serial, self.next_ns, self.horizon_ns, self.done, n, m)
        body = struct.pack(f"<{n}q{2 * m}q", *self.published, *self.received, *self.wakes)
        tail = json.dumps(self.joined.to_json()).encode() if self.joined is not None else b""
        return head + body + tail

    @classmethod
    def decode(cls, data: bytes) -> Promise:
        serial, next_ns, horizon, done, n, m = cls._HEAD.unpack_from(data)
        values = struct.unpack_from(f"<{n}q{2 * m}q", data, cls._HEAD.size)
        rest = data[cls._HEAD.size + 8 * (n + 2 * m) :]
        joined = Joined.from_json(json.loads(rest)) if rest else None
        return cls(serial, next_ns, horizon, values[:n], values[n : n + m], values[n + m :], bool(done), joined)


def _matches(expr: str, key: str) -> bool:
    return bool(zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(key)))


@dataclass
class Plan:
    """Who feeds whom, from everyone's `Joined`: what a process needs to take its horizon (pure)."""

    me: Joined
    peers: dict[str, Joined]
    feeders: dict[str, int] = field(init=False)
    """Peer -> the least bus delay of this process's subscriptions (waking or looked at) to its keys."""
    observed: set[str] = field(init=False)
    """Peers whose keys this process writes down as they come (a recorder)."""
    fed_by: dict[str, list[list[str]]] = field(init=False)
    """Peer -> for each of its waking subscriptions, the processes that publish keys it takes."""
    exact: dict[str, list[str | None]] = field(init=False)
    """Peer -> for each of its waking subscriptions, the one key of this process's that alone feeds it
    (its samples then counted one for one), else None."""
    consumers: set[str] = field(init=False)
    """Peers fed by this process."""
    logged: set[str] = field(init=False)
    """This process's keys whose samples it keeps an account of (`exact` for someone)."""
    waking: set[str] = field(init=False)
    """This process's keys that feed a peer's waking subscription (its horizon moves with them)."""
    watchers: dict[str, list[tuple[str, int, int]]] = field(init=False)
    """Per key of `logged`: (peer, its waking subscription, the subscription's bus delay) it feeds."""
    listened: set[str] = field(init=False)
    """Peers whose promises this process waits on: those that feed it, or that it feeds."""
    relayed: bool = field(init=False)
    """Whether a sample of a third process may wake a peer (then every horizon is taken afresh)."""

    def __post_init__(self) -> None:
        everyone = {**self.peers, self.me.label: self.me}
        subs = self.me.waking + self.me.looked
        self.feeders, self.observed, self.consumers = {}, set(), set()
        for label, peer in self.peers.items():
            for expr, delay in subs:
                if any(_matches(expr, k) for k in peer.publishes):
                    self.feeders[label] = min(self.feeders.get(label, NEVER_NS), delay)
            if any(_matches(expr, k) for expr in self.me.observed for k in peer.publishes):
                self.observed.add(label)
            if any(_matches(expr, k) for expr, _ in peer.waking + peer.looked for k in self.me.publishes):
                self.consumers.add(label)
        self.fed_by, self.exact, self.logged, self.waking = {}, {}, set(), set()
        for label, peer in self.peers.items():
            fed, exact = [], []
            for expr, _ in peer.waking:
                self.waking |= {k for k in self.me.publishes if _matches(expr, k)}
                publishers = [
                    r for r, j in everyone.items() if r != label and any(_matches(expr, k) for k in j.publishes)
                ]
                fed.append(publishers)
                mine = [k for k in self.me.publishes if _matches(expr, k)]
                key = mine[0] if publishers == [self.me.label] and len(mine) == 1 else None
                exact.append(key)
                if key is not None:
                    self.logged.add(key)
            self.fed_by[label], self.exact[label] = fed, exact
        self.watchers: dict[str, list[tuple[str, int, int]]] = {key: [] for key in self.logged}
        for label, keys in self.exact.items():
            for i, key in enumerate(keys):
                if key is not None:
                    self.watchers[key].append((label, i, self.peers[label].waking[i][1]))
        self.listened = set(self.feeders) | self.observed | self.consumers
        self.relayed = any(r != self.me.label for fed in self.fed_by.values() for rs in fed for r in rs)


Log = dict[str, deque[tuple[int, int, int]]]
"""Per key this process keeps an account of: (index, published at, command acknowledged) of its samples."""


def horizons(
    plan: Plan, promises: dict[str, Promise], log: Log, until_ns: int, mine: dict[str, int] | None = None
) -> tuple[int, int]:
    """(events, settled): this process may run every event before the first, and has every sample
    published before the second (for its recorder). From each peer's newest promise: the earliest it may
    publish (E), then what reaches this process from it, the bus delay later. `mine`: this process's
    samples published so far, per key."""
    return combine(plan, earliest(plan, promises, log, mine or {}), until_ns)


def earliest(plan: Plan, promises: dict[str, Promise], log: Log, mine: dict[str, int]) -> dict[str, int]:
    """Per peer, the earliest it may publish anything not yet counted in its promise: its own next event,
    or the earliest a sample that wakes it reaches it (of this process's, as `log` has them; of another's
    still on its way, once the peer waits where it does; of another's yet to come, once that one may
    publish)."""
    everyone = {**plan.peers, plan.me.label: plan.me}
    earliest: dict[str, int] = {}
    me = plan.me.label
    for label, peer in plan.peers.items():
        p = promises.get(label)
        if p is None:
            earliest[label] = 0  # not heard of yet: it may publish anything, at any time
            continue
        if p.done:
            earliest[label] = NEVER_NS
            continue
        e = p.next_ns
        for i, (expr, delay) in enumerate(peer.waking):
            wake = p.wakes[i]
            if wake == NOWAKE:
                continue
            key = plan.exact[label][i]
            if key is not None:  # fed by this process alone: its own account says which would wake it
                for index, at, acked in log.get(key, ()):  # those it had not taken in when it promised
                    if index >= p.received[i] and (wake == ANY or acked >= wake):
                        e = min(e, at + delay)
                        break
                continue
            sent = 0  # samples published to it, as far as this process knows
            for r in plan.fed_by[label][i]:
                keys = [k for k in everyone[r].publishes if _matches(expr, k)]
                if r == me:
                    sent += sum(mine.get(k, 0) for k in keys)
                elif (q := promises.get(r)) is not None:
                    sent += sum(n for k, n in zip(everyone[r].publishes, q.published, strict=True) if k in keys)
            if sent > p.received[i]:  # some still on their way: due where it waits, or later
                e = min(e, p.horizon_ns)
        earliest[label] = e
    for _ in range(len(earliest)):  # what a third process may yet publish may wake a peer sooner
        changed = False
        for label, peer in plan.peers.items():
            p = promises.get(label)
            if p is None or p.done:
                continue
            for i, (_, delay) in enumerate(peer.waking):
                if p.wakes[i] == NOWAKE:
                    continue
                for r in plan.fed_by[label][i]:
                    if r != me and r in earliest and earliest[r] != NEVER_NS and earliest[r] + delay < earliest[label]:
                        earliest[label] = earliest[r] + delay
                        changed = True
        if not changed:
            break
    return earliest


def combine(plan: Plan, earliest: dict[str, int], until_ns: int) -> tuple[int, int]:
    """(events, settled) of `horizons`, from each peer's `earliest`."""
    events = min(
        (earliest[q] + delay for q, delay in plan.feeders.items() if earliest[q] != NEVER_NS), default=NEVER_NS
    )
    settled = min((earliest[q] for q in plan.observed), default=NEVER_NS)
    end = until_ns + 1 if until_ns != NEVER_NS else NEVER_NS
    return min(events, end), min(settled, events, end)


def _wakes(executor: Executor, joined: Joined, nodes: list[str]) -> tuple[int, ...]:
    """Per waking subscription (of node `nodes[i]`): what its node says wakes it (`Context.woken_by`)."""
    said = executor.wakes()
    out = []
    for (expr, _), node in zip(joined.waking, nodes, strict=True):
        wakes = said.get(node, ())
        if wakes is None:
            out.append(ANY)
            continue
        matching = [w.command_seq for w in wakes if _matches(expr, w.key)]
        out.append(NOWAKE if not matching else (ANY if min(matching) < 0 else min(matching)))
    return tuple(out)


def _publishing(executor: Executor) -> int:
    """The earliest event held that may make a node publish: a timer, or a sample that wakes its node."""
    said = executor.wakes()
    best = NEVER_NS
    for entry in executor.events():
        t = entry[0]
        if t >= best:
            continue
        if entry[2] == 1:  # a timer
            best = t
            continue
        node, sample = entry[-3], entry[-1]
        wakes = said.get(node, ())
        if wakes is None or any(_wakes_on(w, sample.key, sample.attachment) for w in wakes):
            best = t
    return best


def _wakes_on(wake: Wake, key: str, attachment: bytes | None) -> bool:
    from hil.bus import Attachment

    if not _matches(wake.key, key):
        return False
    if wake.command_seq < 0:
        return True
    att = Attachment.from_bytes(attachment)
    return att is not None and att.command_seq >= wake.command_seq


@dataclass(frozen=True)
class Coordinator:
    """The owner of time (`hil clock`): who must join before it starts, and its span."""

    services: tuple[str, ...]
    """Every service that takes part, or only writes down (a recorder), by name."""
    start_ns: int = SIM_EPOCH_NS
    until_ns: int = NEVER_NS


class LockstepClock:
    """Virtual time for one process of a run whose processes share it (see the module's docstring):
    `label` names the process, `services` the services it holds (as the owner expects them)."""

    virtual = True
    arrivals = "held"

    def __init__(
        self,
        session: zenoh.Session,
        ns: str,
        label: str,
        services: Iterable[str],
        delay_ns: int,
        coordinator: Coordinator | None = None,
    ) -> None:
        if delay_ns <= 0:
            raise ConfigError(
                "sim_delay", "virtual time across processes needs a bus delay above 0: a sample must take time "
                "to reach another process (compose the whole run, --compose all, for none)"
            )  # fmt: skip
        self.session, self.ns, self.label, self.delay_ns = session, ns, label, delay_ns
        self.services = tuple(services)
        self.coordinator = coordinator
        self.start_ns = coordinator.start_ns if coordinator else SIM_EPOCH_NS
        self.until_ns = coordinator.until_ns if coordinator else NEVER_NS
        self.log = logging.getLogger("lockstep")
        self._changed = threading.Event()
        """Set when a promise comes that this process waits on, or time's start or end."""
        self._lock = threading.Lock()
        self._incoming: dict[str, Promise] = {}
        """The newest promise of each process, as it came (on Zenoh's thread)."""
        self._joins: dict[str, Joined] = {}
        self._labels: tuple[str, ...] = ()
        self._started = threading.Event()
        self._ended = threading.Event()
        self._start: dict[str, Any] | None = None
        self._declared: list[Any] = []
        self._serial = 0
        self._sent: tuple[object, ...] | None = None
        self._usable: dict[str, Promise] = {}
        """The newest promise of each peer whose samples have all come."""
        self._plan: Plan | None = None
        self._joined: Joined | None = None
        self._waking: list[Any] = []
        """This process's waking subscriptions, in `Joined.waking`'s order."""
        self._log: Log = {}
        self._settled = -1
        self._settle_by = NEVER_NS
        """Before this, every sample published elsewhere for this process's recorder has come."""
        self._cap: int | None = None
        self._earliest: dict[str, int] = {}
        self._published: dict[str, int] = {}
        self._events = 0
        """Before this, every event of this process may run (`horizons`), as far as it knows now."""
        self._complete = True
        self._started_at = 0.0
        self._waits, self._waited_s = 0, 0.0
        """How often, and how long in all, this process waited for the others (its log's last line)."""

    # The bus

    def _declare(self) -> None:
        s, ns = self.session, self.ns
        self._declared.append(s.declare_subscriber(sync_key(ns, "promise", "*"), self._on_promise))
        self._declared.append(s.declare_subscriber(sync_key(ns, "start"), self._on_start))
        self._declared.append(s.declare_subscriber(sync_key(ns, "end"), self._on_end))
        self._promise_pub = s.declare_publisher(
            sync_key(ns, "promise", self.label), congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )  # sent at once, not held for a batch: the others wait for it
        tokens = [sync_key(ns, "participant", name) for name in self.services] + [sync_key(ns, "process", self.label)]
        self._declared += [s.liveliness().declare_token(t) for t in tokens]

    def _on_start(self, sample: zenoh.Sample) -> None:
        if not self._started.is_set():
            self._start = json.loads(sample.payload.to_bytes())
            self._started.set()
            self._changed.set()

    def _on_end(self, sample: zenoh.Sample) -> None:
        self._ended.set()
        self._changed.set()

    def _on_promise(self, sample: zenoh.Sample) -> None:
        label = str(sample.key_expr).rsplit("/", 1)[-1]
        if label == self.label:
            return
        try:
            promise = Promise.decode(sample.payload.to_bytes())
        except (struct.error, ValueError, KeyError, TypeError):
            self.log.warning("ignored a malformed promise on %s", sample.key_expr)
            return
        with self._lock:
            if promise.joined is not None:
                self._joins[label] = promise.joined
            held = self._incoming.get(label)
            if held is None or promise.serial > held.serial:
                self._incoming[label] = promise
        plan = self._plan
        if plan is None or label in plan.listened or self.coordinator is not None:
            self._changed.set()

    # The executor's clock

    def now_ns(self, instant_ns: int) -> int:
        return instant_ns

    def stopwatch(self) -> Callable[[], float] | None:
        return None

    def open(self, stop: threading.Event) -> bool:
        """Join the run, and wait for time's start and span from its owner; False if stopped first."""
        self._declare()
        if self.coordinator is not None and not self._coordinate_start(stop):
            return False
        while not self._started.wait(0.05):
            if stop.is_set():
                return False
        assert self._start is not None
        self.start_ns, self.until_ns = int(self._start["start"]), int(self._start["until"])
        self._labels = tuple(self._start["processes"])
        return True

    def begin(self, executor: Executor) -> int:
        """The first promise, with what this process publishes and subscribes to; time starts once every
        process has sent its own."""
        waking, looked, observed = [], [], []
        for s in executor.subscriptions():
            if s.observer:
                observed.append(str(s.key_expr))
            elif s.wakes:
                waking.append((str(s.key_expr), s.delay_ns))
                self._waking.append(s)
            else:
                looked.append((str(s.key_expr), s.delay_ns))
        self._joined = Joined(self.label, executor.publishing(), tuple(waking), tuple(looked), tuple(observed))
        executor.on_publish = self._account
        self._published = executor.published
        self._started_at = time.monotonic()
        self._promise(executor, self.start_ns, first=True)
        others = [label for label in self._labels if label != self.label]
        deadline = time.monotonic() + JOIN_TIMEOUT_S
        while True:
            with self._lock:
                missing = [label for label in others if label not in self._joins]
            if not missing:
                break
            if time.monotonic() > deadline:
                raise HilError(f"virtual time: no word within {JOIN_TIMEOUT_S:.0f} s from {', '.join(missing)}")
            self._changed.wait(0.05)
            self._changed.clear()
        with self._lock:
            peers = {label: self._joins[label] for label in others}
        self._plan = Plan(self._joined, peers)
        self._log = {key: deque() for key in self._plan.logged}
        self._changed.set()  # the promises that came so far are taken up at once
        return self.start_ns

    def _account(self, key: str, index: int, at_ns: int, command_seq: int) -> None:
        """A sample this process published: if it may wake a peer, that peer may publish sooner."""
        plan = self._plan
        assert plan is not None
        log = self._log.get(key)
        if log is None:
            if key in plan.waking:  # it feeds a peer with others: taken afresh
                self._recompute()
            return
        log.append((index, at_ns, command_seq))
        if plan.relayed:
            self._recompute()
            return
        for label, i, delay in plan.watchers[key]:
            p = self._usable.get(label)
            if p is None or p.done or (wake := p.wakes[i]) == NOWAKE or index < p.received[i]:
                continue
            if (wake == ANY or command_seq >= wake) and at_ns + delay < self._earliest[label]:
                self._earliest[label] = at_ns + delay
                self._events, self._settle_by = combine(plan, self._earliest, self.until_ns)

    def _recompute(self) -> None:
        plan = self._plan
        assert plan is not None
        self._earliest = earliest(plan, self._usable, self._log, self._published)
        self._events, self._settle_by = combine(plan, self._earliest, self.until_ns)

    def next_instant(self, executor: Executor, due_ns: int, stop: threading.Event) -> int | None:
        assert self._plan is not None
        warned = time.monotonic() + WARN_S
        while True:
            executor.take_in()
            if stop.is_set():
                return None
            if self._changed.is_set() or not self._complete:  # a promise came: take it up
                self._changed.clear()
                self._complete = self._refresh(executor)
                self._recompute()
            horizon = min(self._events, self._run_ahead_cap())
            due = executor.next_due()
            if due < horizon and due <= self.until_ns:
                return due
            if due > self.until_ns and self._events > self.until_ns and self._settle_by > self.until_ns:
                self._settle(executor, self.until_ns)
                return None
            self._settle(executor, min(self._settle_by, due) - 1)
            self._promise(executor, horizon)
            self._trim()
            t0 = time.perf_counter()
            woke = self._changed.wait(POLL_S if not self._complete else RESEND_S)
            self._waited_s += time.perf_counter() - t0
            self._waits += 1
            if not woke and time.monotonic() > warned:
                self.log.warning("%s waits at %d ns on %s", self.label, horizon, self._waiting_for())
                warned = time.monotonic() + WARN_S

    def settled(self, instant_ns: int) -> int:
        return min(instant_ns, self._settle_by - 1)

    def _settle(self, executor: Executor, t_ns: int) -> None:
        if t_ns > self._settled:
            self._settled = t_ns
            executor.settle(t_ns)

    def _refresh(self, executor: Executor) -> bool:
        """Take up the newest promises whose samples have all come; whether none waits for its samples."""
        plan = self._plan
        assert plan is not None
        with self._lock:
            incoming = {label: p for label, p in self._incoming.items() if label in plan.peers}
        expected: dict[str, int] = {}
        for label, promise in incoming.items():
            for key, n in zip(plan.peers[label].publishes, promise.published, strict=True):
                expected[key] = expected.get(key, 0) + n
        received = executor.received
        if any(received.get(k, 0) < n for k, n in expected.items() if executor.local(k)):
            return False
        self._usable.update(incoming)
        return True

    def _waiting_for(self) -> str:
        assert self._plan is not None
        unheard = [label for label in self._plan.feeders if label not in self._usable]
        return ", ".join(unheard or self._plan.feeders) or "no one"

    def _run_ahead_cap(self) -> int:
        """A process no one feeds runs at most `RUN_AHEAD_NS` ahead of those it feeds, in steps of half of
        it (so that it promises twice a lead, not at every step of theirs)."""
        plan = self._plan
        assert plan is not None
        if plan.feeders or not plan.consumers:
            return NEVER_NS
        promised = [self._usable.get(label) for label in plan.consumers]
        if all(p is not None and p.done for p in promised):
            return NEVER_NS
        behind = min(p.horizon_ns if p is not None else self.start_ns for p in promised if p is None or not p.done)
        cap = behind + RUN_AHEAD_NS
        if self._cap is None or cap >= self._cap + RUN_AHEAD_NS // 2:
            self._cap = cap
        return self._cap

    def _promise(self, executor: Executor, horizon_ns: int, first: bool = False, done: bool = False) -> None:
        joined = self._joined
        assert joined is not None
        nodes = [s.node for s in self._waking]
        state = (
            NEVER_NS if done else _publishing(executor),
            NEVER_NS if done else horizon_ns,
            tuple(executor.published.get(k, 0) for k in joined.publishes),
            tuple(s.taken for s in self._waking),
            _wakes(executor, joined, nodes),
            done,
        )
        if state == self._sent and not first:
            return
        self._sent = state
        self._serial += 1
        next_ns, horizon, published, received, wakes, _ = state
        promise = Promise(self._serial, next_ns, horizon, published, received, wakes, done, joined if first else None)
        self._promise_pub.put(promise.encode())

    def _trim(self) -> None:
        """Forget the samples every peer they feed has taken in."""
        plan = self._plan
        assert plan is not None
        for key, entries in self._log.items():
            taken = [
                p.received[i]
                for label, p in self._usable.items()
                for i, k in enumerate(plan.exact.get(label, ()))
                if k == key
            ]
            low = min(taken) if taken else 0
            while entries and entries[0][0] < low:
                entries.popleft()

    def end(self, executor: Executor) -> None:
        """Done: say so, and leave once the owner has heard it from everyone."""
        if self._joined is not None:
            self._promise(executor, NEVER_NS, done=True)
            if self.coordinator is not None:
                self._coordinate_end()
            deadline = time.monotonic() + END_TIMEOUT_S
            while not self._ended.wait(0.05) and time.monotonic() < deadline:
                pass
        self.log.info(
            "%s: done after %d promises and %d samples taken in; waited for the others %d times, %.3f s",
            self.label,
            self._serial,
            sum(executor.received.values()),
            self._waits,
            self._waited_s,
        )
        for declared in self._declared:
            try:
                declared.undeclare()
            except zenoh.ZError:
                pass
        self._declared.clear()

    # The owner's part

    def _coordinate_start(self, stop: threading.Event) -> bool:
        assert self.coordinator is not None
        services = self.coordinator.services
        deadline = time.monotonic() + JOIN_TIMEOUT_S
        wanted = {sync_key(self.ns, "participant", name) for name in services}
        while True:
            if stop.is_set():
                return False
            joined = self._tokens("participant")
            if wanted <= joined:
                break
            if time.monotonic() > deadline:
                missing = sorted(n for n in services if sync_key(self.ns, "participant", n) not in joined)
                raise HilError(f"participants did not join within {JOIN_TIMEOUT_S:.0f} s: {', '.join(missing)}")
            stop.wait(0.05)
        if stop.wait(SETTLE_S):
            return False
        prefix = sync_key(self.ns, "process", "")
        labels = sorted(k[len(prefix) :] for k in self._tokens("process"))
        start = {"start": self.coordinator.start_ns, "until": self.coordinator.until_ns, "processes": labels}
        payload = json.dumps(start).encode()
        self.session.put(sync_key(self.ns, "start"), payload)
        threading.Thread(
            target=self._resend_start, args=(labels, payload, stop), name="lockstep-start", daemon=True
        ).start()
        self.log.info("virtual time starts with %s", ", ".join(labels))
        return True

    def _resend_start(self, labels: list[str], payload: bytes, stop: threading.Event) -> None:
        """Start again while a process has not been heard of (a sample lost as the bus settled)."""
        while not stop.wait(RESEND_S):
            with self._lock:
                heard = set(self._joins) | {self.label}
            if heard >= set(labels):
                return
            self.session.put(sync_key(self.ns, "start"), payload)

    def _tokens(self, kind: str) -> set[str]:
        replies = self.session.liveliness().get(sync_key(self.ns, kind, "*"), timeout=0.5)
        return {str(r.ok.key_expr) for r in replies if r.ok}

    def _coordinate_end(self) -> None:
        """Once every process is done, let them go (again, while one is still here)."""
        others = [label for label in self._labels if label != self.label]
        deadline = time.monotonic() + END_TIMEOUT_S
        pending = others
        while time.monotonic() < deadline:
            with self._lock:
                pending = [label for label in others if not (label in self._incoming and self._incoming[label].done)]
            if not pending:
                break
            self._changed.wait(0.05)
            self._changed.clear()
        if pending:
            self.log.warning("virtual time ended without word from %s", ", ".join(pending))
        self.session.put(sync_key(self.ns, "end"), b"")
        self._ended.set()
