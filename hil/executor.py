"""The one executor: the nodes of a process on one thread, on whichever clock it is given.

A node (a component: the arm, the control loop, the trajectory, the recorder, ...) is a class handed a
`Context` when it starts: through it, it declares its publishers, its subscriptions and its timers, and
reads the time. It holds no thread, no session and no clock. The executor (`Executor`) runs every
node's events in time order on the calling thread, as rclcpp's executor runs a container's nodes:

- a timer (`Context.at`) runs at its time;
- a sample a node publishes reaches the other nodes of the process by a call, with the bytes a remote
  subscriber gets, and goes on the bus (the executor's `Edge`) for the subscribers elsewhere;
- a sample from the bus is handed to the executor by Zenoh's callback, and its node's callback runs on
  the executor's thread.

What differs between clocks is the clock object (`hil.clock`): the wall clock, whose timers are due at
absolute CLOCK_MONOTONIC deadlines and whose samples are delivered as they come; virtual time in one
process, where time moves from event to event; and virtual time across processes (`hil.lockstep`), where
time moves to what the other processes allow. A node never asks which.

At one instant, events run by priority (lower first, whichever node they belong to), then a sample due
before a timer, samples in the order of when, on which key and with which number they were published,
timers in the order they were set. A node states its own priorities: so that the same seed gives the
same bytes whether the nodes share a process or not.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
from bisect import insort
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Final, Protocol

import zenoh

from hil.bus import Attachment
from hil.codec import codec, header_stamp_ns

__all__ = [
    "NEVER_NS",
    "Clock",
    "Context",
    "Delivery",
    "Edge",
    "Executor",
    "Inlet",
    "Newest",
    "Node",
    "NodeError",
    "Outlet",
    "Publisher",
    "Sample",
    "Wake",
]

NEVER_NS: Final = 2**63 - 1
STOP_EVERY: Final = 64
"""Events between two looks at the stop request when time does not wait: a controller's step can take a
millisecond of a slow machine, and a stop is to be seen within a fraction of a second."""
INBOX_HELD: Final = 65_536
"""Samples from the bus held for the executor's thread; beyond, each is counted as dropped on its key."""


class NodeError(Exception):
    """A node raised in one of its events (`cause`), or as it started or closed; names the node."""

    def __init__(self, name: str, cause: BaseException) -> None:
        super().__init__(f"{name}: {cause}")
        self.name, self.cause = name, cause


class Delivery:
    """A sample as a node receives it: its key, its bytes, when it was published (in virtual time, as its
    attachment says, or as its stamp says for one without; on the wall clock, when it came from the bus,
    or when a node of this process published it), and when it reached this process (in virtual time, the
    instant it is delivered at; on the wall clock, when Zenoh's thread handed it over, which the
    executor's thread may take in a wake-up later)."""

    __slots__ = ("arrived_ns", "attachment", "key", "payload", "published_ns")

    def __init__(
        self, key: str, payload: bytes, attachment: bytes | None, published_ns: int, arrived_ns: int | None = None
    ) -> None:
        self.key, self.payload, self.attachment, self.published_ns = key, payload, attachment, published_ns
        self.arrived_ns = published_ns if arrived_ns is None else arrived_ns


class Node(Protocol):
    """A component of the process, as the executor runs it."""

    name: str

    def start(self, ctx: Context) -> None:
        """Declare its publishers, subscriptions and first timers."""

    def close(self) -> int:
        """Once time has ended or the process stops: finish (a recorder its file); its exit code."""


@dataclass(frozen=True)
class Wake:
    """What can wake a node that waits: a sample on `key`, and if `command_seq` >= 0, only one that
    acknowledges that command or a later one (its attachment's `command_seq`)."""

    key: str
    command_seq: int = -1


class Clock(Protocol):
    """How time passes for an executor (`hil.clock`, `hil.lockstep`)."""

    @property
    def start_ns(self) -> int:
        """The time the nodes start at."""

    until_ns: int
    """The last instant that runs (NEVER_NS: until stopped)."""
    virtual: bool
    """Time is virtual: a sample carries the time it was published at in its attachment, and is due its
    subscription's bus delay after it. On the wall clock the bus has its own delay, and a sample is due
    as it comes."""
    arrivals: str
    """How samples from the bus come: `none` (virtual time in one process: the whole run is here),
    `handed` (the wall clock: Zenoh's thread hands each over as it comes, and wakes the executor), or
    `held` (virtual time across processes: held in channels until the clock takes them in)."""

    def open(self, stop: threading.Event) -> bool:
        """Before the nodes start: join the others, if any, and learn when time starts (`start_ns`);
        False if stopped first."""

    def begin(self, executor: Executor) -> int:
        """Once the nodes have started: the run's first instant (once the others are there, if any)."""

    def next_instant(self, executor: Executor, due_ns: int, stop: threading.Event) -> int | None:
        """Wait as this clock does, then the instant to run next (at most `due_ns`, the earliest event
        held, which the executor may lower while waiting); None once time has ended or on stop."""

    def now_ns(self, instant_ns: int) -> int:
        """The time an event run at `instant_ns` reads (the wall clock reads itself)."""

    def settled(self, instant_ns: int) -> int:
        """Once `instant_ns` has run: the time up to which every sample published has been handed to the
        observers (`Context.on_settled`)."""

    def stopwatch(self) -> Callable[[], float] | None:
        """What measures compute time against a time budget, in s; None where time is virtual and a run
        must not depend on how fast the machine is."""

    def end(self, executor: Executor) -> None:
        """Once the last instant has run (leave the others, if any)."""


class Outlet(Protocol):
    """Where one key's samples go beyond the process (`hil.edge.ZenohEdge`)."""

    def attach(self, seq: int, command_seq: int, at_ns: int) -> bytes:
        """The attachment of the publisher's sample number `seq`, published at `at_ns`, as this wire has it
        (the time is in it in virtual time, and on the rmw_zenoh wire)."""

    def wanted(self) -> bool:
        """Whether someone outside the process subscribes (or the key must always go out)."""

    def put(self, payload: bytes, attachment: bytes | None) -> None: ...

    def remote(self) -> bool:
        """Whether a sample put now reaches a subscriber outside the process."""


Sample = tuple[str, bytes, bytes | None, int, int, int, "Outlet | None"]
"""A sample as a publisher hands it to the executor: key, payload, attachment, the time it was published
at, its number and the command it acknowledges, and its outlet."""


class Inlet(Protocol):
    """Samples from the bus on one key expression, held until the executor takes them."""

    def take(self) -> tuple[str, bytes, bytes | None] | None:
        """The next sample held (key, payload, attachment), or None."""

    def close(self) -> None: ...


class Edge(Protocol):
    """The bus at the executor's edge (`hil.edge.ZenohEdge`)."""

    def outlet(self, key: str, node: str | None) -> Outlet: ...

    def listen(
        self,
        key_expr: str,
        node: str,
        handler: Callable[[str, bytes, bytes | None], None] | None,
        pattern: str | None = None,
    ) -> Inlet:
        """Samples published outside the process on `key_expr` (or the wider `pattern`, for `check`): each
        handed to `handler` on Zenoh's thread as it comes, or, with no handler, held until taken."""

    def newest(self, key_expr: str, node: str) -> Inlet:
        """The newest sample from outside the process on `key_expr`, replaced as samples come."""

    def check(self, key_expr: str) -> tuple[str, Callable[[str, bytes | None], tuple[str, str] | None]] | None:
        """On a wire that promises something of every sample (rmw_zenoh's): the pattern to subscribe to, so
        that a sample that breaks a promise is seen, and what refuses it ((code, reason) for a sample on a
        key with an attachment); None where there is nothing to check."""

    def queryable(self, key: str, reply: Callable[[], bytes | None]) -> object: ...

    def liveliness(self, key_expr: str, on_put: Callable[[str], None]) -> object:
        """Call `on_put(key)` (on Zenoh's thread) for each liveliness token on `key_expr`, those already
        there included."""

    def query(self, key: str, on_reply: Callable[[bytes | None], None], timeout_s: float) -> None:
        """Ask `key` once; `on_reply` (on Zenoh's thread) gets the first answer's payload, or None."""

    def watch_types(self, report: Callable[[str, str], None]) -> None:
        """On a wire with a graph (rmw_zenoh's): `report(key, reason)` (on Zenoh's thread) for each publisher
        on a topic this process subscribes to, with another type or hash than its subscription's."""


_NO_ARGUMENT: Final = object()


@dataclass(eq=False)
class _Subscription:
    key_expr: zenoh.KeyExpr
    deliver: Callable[[Delivery], None]
    node: str
    delay_ns: int = 0
    priority: int = 0
    due_at_stamp: bool = False
    """Due no earlier than its header's stamp (a reference published ahead of its time)."""
    observer: bool = False
    """Handed every sample as it is published, whenever that is (a recorder: it orders them itself)."""
    newest: Newest | None = None
    """Kept, not delivered: the newest due is taken when the node asks (`Newest.poll`)."""
    refused: Callable[[str, str, str], None] | None = None
    """(key, code, reason) of a sample from the bus the wire's promises refuse."""
    inlet: Inlet | None = None
    check: Callable[[str, bytes | None], tuple[str, str] | None] | None = None
    taken: int = 0
    """Samples taken in from the bus."""

    @property
    def wakes(self) -> bool:
        """Whether its samples run the node's code at their own time (not when it looks, nor as they come)."""
        return self.newest is None and not self.observer


class Newest:
    """The newest payload on a key that has come due, as a node asks for it (`Context.newest`): the samples
    are kept as they are published, with when each is due, and nothing runs for them until then. From the
    bus on the wall clock, the newest sample come so far."""

    def __init__(self, executor: Executor) -> None:
        self._executor = executor
        self._pending: deque[tuple[int, int, bytes]] = deque()
        """(due, order, payload), in the order they come due."""
        self._order = itertools.count()
        self._ring: Inlet | None = None
        self.payload: bytes | None = None
        self.subscription: object = None

    def _take(self, due: int, payload: bytes) -> None:
        entry = (due, next(self._order), payload)
        if not self._pending or self._pending[-1][0] <= due:
            self._pending.append(entry)
        else:  # two publishers, one of them ahead: kept in the order they come due
            insort(self._pending, entry)

    def poll(self) -> bytes | None:
        """The newest payload due by now, or None if none has come (since `forget`)."""
        pending, now = self._pending, self._executor.now_ns
        while pending and pending[0][0] <= now:
            self.payload = pending.popleft()[2]
        if self._ring is not None and (sample := self._ring.take()) is not None:
            self.payload = sample[1]
        return self.payload

    def forget(self) -> None:
        """Drop what is due by now: only what comes due later counts."""
        self.poll()
        self.payload = None


class Publisher:
    """A node's publisher of one key: numbers its samples, attaches the wire's attachment (with the time
    it was published at, in virtual time), and hands them to the executor."""

    def __init__(self, executor: Executor, key: str, typename: str | None, outlet: Outlet | None) -> None:
        self.key = key
        self.seq = 0
        self._codec = codec(typename) if typename is not None else None
        self._executor = executor
        self._outlet = outlet
        self._attach = outlet.attach if outlet is not None else _hil_attachment
        self.route: Callable[[Sample], None] | None = None
        """Where the samples go instead of the executor, numbered (bus faults: `hil.injection.inject`)."""

    def put(self, msg: object, command_seq: int = -1, at_ns: int | None = None) -> None:
        if self._codec is None:
            raise TypeError(f"the publisher of {self.key} takes raw payloads only")
        self.put_raw(self._codec.encode(msg), command_seq, at_ns)

    def put_raw(self, payload: bytes, command_seq: int = -1, at_ns: int | None = None, seq: int | None = None) -> None:
        """Publish `payload`, stamped as published at `at_ns` (default: now), with the next number, or `seq`
        (a replay's: the number it was recorded with)."""
        executor = self._executor
        at = executor.now_ns if at_ns is None else at_ns
        n = self.seq if seq is None else seq
        attachment = self._attach(n, command_seq, at)
        if self.route is None:
            executor.publish(self.key, payload, attachment, at, n, command_seq, self._outlet)
        else:
            self.route((self.key, payload, attachment, at, n, command_seq, self._outlet))
        self.seq += 1

    def forward(self, payload: bytes, attachment: bytes | None) -> None:
        """Publish `payload` with `attachment` as they are (a relay's: another's numbers, or none), now."""
        executor = self._executor
        executor.publish(self.key, payload, attachment, executor.now_ns, -1, -1, self._outlet)

    def remote(self) -> bool:
        """Whether a sample published now reaches a subscriber in another process."""
        return self._outlet is not None and self._outlet.remote()

    def matched(self) -> bool:
        """Whether a sample published now reaches a subscriber: a node of this process, or one elsewhere."""
        return bool(self._executor.local(self.key)) or (self._outlet is not None and self._outlet.remote())


def _hil_attachment(seq: int, command_seq: int, at_ns: int) -> bytes:
    """With no bus (a process of nodes alone, in virtual time): the hil wire's, with its time."""
    return Attachment.pack(seq, command_seq, at_ns)


class Context:
    """What a node is handed: the time, its publishers, subscriptions and timers, and `soon`. What its
    callbacks raise stops the process, naming the node."""

    def __init__(self, executor: Executor, name: str) -> None:
        self._executor = executor
        self.name = name
        self.log = logging.getLogger(name)

    def now_ns(self) -> int:
        return self._executor.now_ns

    def until_ns(self) -> int:
        """When time ends: the last instant that runs (NEVER_NS: until the process is stopped)."""
        return self._executor.clock.until_ns

    def stopwatch(self) -> Callable[[], float] | None:
        """The clock's measure of compute time against a time budget, s; None in virtual time, where a
        run must not depend on the machine's speed."""
        return self._executor.clock.stopwatch()

    def publisher(self, key: str, typename: str | None = None, node: str | None = None) -> Publisher:
        """A publisher of `key` (`typename`: the type `put` encodes; None for raw payloads only); `node`: the
        service it publishes for, on the rmw_zenoh wire (default: this node's)."""
        return self._executor.publisher(key, typename, node or self.name)

    def subscribe(
        self,
        key_expr: str,
        deliver: Callable[[Delivery], None],
        delay_ns: int = 0,
        priority: int = 0,
        due_at_stamp: bool = False,
        refused: Callable[[str, str, str], None] | None = None,
    ) -> object:
        """`deliver` each sample on `key_expr`, at `priority` among the events of its instant. In virtual
        time it is due `delay_ns` after it was published (and not before its stamp, with `due_at_stamp`).
        `refused` is told of a sample from the bus the wire's promises refuse (rmw_zenoh's type, attachment
        and order), which is not delivered."""
        subscription = _Subscription(
            zenoh.KeyExpr(key_expr), deliver, self.name, delay_ns, priority, due_at_stamp, refused=refused
        )
        self._executor.subscribe(subscription)
        return subscription

    def newest(self, key_expr: str, delay_ns: int = 0, due_at_stamp: bool = False) -> Newest:
        """The newest sample on `key_expr` due by now, taken when asked for: no event for each sample."""
        held = Newest(self._executor)
        subscription = _Subscription(
            zenoh.KeyExpr(key_expr), _no_delivery, self.name, delay_ns, due_at_stamp=due_at_stamp
        )
        subscription.newest = held
        held.subscription = subscription
        self._executor.subscribe(subscription)
        return held

    def observe(self, key_expr: str, deliver: Callable[[Delivery], None]) -> object:
        """`deliver` every sample on `key_expr` as it is published, or as it comes from the bus (a
        recorder, which orders them itself; `on_settled` says when it holds all of a time)."""
        subscription = _Subscription(zenoh.KeyExpr(key_expr), deliver, self.name, observer=True)
        self._executor.subscribe(subscription)
        return subscription

    def drop(self, subscription: object) -> None:
        """Undo a subscription (what `subscribe` or `observe` returned, or a `Newest`)."""
        if isinstance(subscription, Newest):
            subscription = subscription.subscription
        assert isinstance(subscription, _Subscription)
        self._executor.drop(subscription)

    def liveliness(self, key_expr: str, on_put: Callable[[str], None]) -> None:
        """Call `on_put(key)`, on the executor's thread, for each liveliness token on `key_expr` (those
        already there too): services as they come on the bus. Only on the wall clock: in virtual time a
        run must not depend on when the bus says so."""
        executor = self._executor
        if executor.edge is not None and executor.clock.arrivals == "handed":
            name = self.name
            executor.declared(executor.edge.liveliness(key_expr, lambda k: executor.post(name, lambda: on_put(k))))

    def query(self, key: str, on_reply: Callable[[bytes | None], None], timeout_s: float = 1.0) -> None:
        """Ask `key` on the bus once: `on_reply` gets the first answer's payload, or None, on the executor's
        thread. Only on the wall clock (in virtual time it is told None at once)."""
        executor = self._executor
        if executor.edge is None or executor.clock.arrivals != "handed":
            on_reply(None)
            return
        name = self.name
        executor.edge.query(key, lambda payload: executor.post(name, lambda: on_reply(payload)), timeout_s)

    def on_settled(self, callback: Callable[[int], None]) -> None:
        """Call `callback(t)` once every sample published for time t or before has been handed to the
        observers (`observe`), before time moves on."""
        self._executor.on_settled(self.name, callback)

    def at(self, t_ns: int, callback: Callable[[], None], priority: int = 0) -> None:
        """Call `callback` at `t_ns` (at once in the event order if that time has come)."""
        self._executor.schedule(t_ns, priority, self.name, callback)

    def soon(self, publish: Callable[[], None]) -> None:
        """Run `publish` at this instant, once its events are done: what no one in the control loop reads."""
        self._executor.later.append((self.name, publish))

    def woken_by(self, wakes: Iterable[Wake] | None) -> None:
        """Say which samples, of those it subscribes to, make this node publish before its own timers'
        times, until it says otherwise: `wakes` (a control loop waiting for its pose), or None for any
        (the default). In virtual time across processes, those that would wake it may run ahead until
        they publish such a sample."""
        self._executor.woken_by(self.name, None if wakes is None else tuple(wakes))

    def queryable(self, key: str, reply: Callable[[], bytes | None]) -> None:
        """Answer a query on `key` from the bus with `reply()`, if it has an answer (on Zenoh's thread: it must
        not block)."""
        self._executor.queryable(key, reply)

    def watch_types(self, report: Callable[[str, str], None]) -> None:
        """On the rmw_zenoh wire, on the wall clock: `report(key, reason)` on the executor's thread for each
        publisher the graph shows on a topic the process subscribes to, with another type or hash (its
        samples never arrive; this says why)."""
        executor, name = self._executor, self.name
        if executor.edge is not None and executor.clock.arrivals == "handed":
            executor.edge.watch_types(lambda key, reason: executor.post(name, lambda: report(key, reason)))

    def release(
        self,
        key: str,
        payload: bytes,
        attachment: bytes | None,
        at_ns: int,
        seq: int,
        command_seq: int,
        outlet: Outlet | None,
    ) -> None:
        """Publish a sample a publisher numbered earlier and routed elsewhere (`Publisher.route`)."""
        self._executor.publish(key, payload, attachment, at_ns, seq, command_seq, outlet)

    def known_as(self, service: str) -> None:
        """From now on, this node's process is known on the bus as running `service` (its liveliness token),
        no longer as what it ran before (a standby recorder, once it takes over)."""
        if self._executor.on_known_as is not None:
            self._executor.on_known_as(self.name, service)

    def finish(self) -> None:
        """End this node: it is closed at once, its timers and subscriptions dropped; the others go on."""
        self._executor.finish(self.name)


def _no_delivery(sample: Delivery) -> None:
    pass


@dataclass
class _NodeState:
    node: Node
    ctx: Context
    wakes: tuple[Wake, ...] | None = None
    """What wakes the node (`Context.woken_by`); None: any sample it subscribes to."""
    started: bool = False
    finished: bool = False
    code: int = 0


@dataclass
class Dropped:
    """Samples from the bus the executor could not hold, per key."""

    counts: dict[str, int] = field(default_factory=dict)

    def add(self, key: str) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1


class Executor:
    """The events of a process's nodes in time order, on its clock, with the bus at its edge."""

    def __init__(self, clock: Clock, edge: Edge | None = None, log: logging.Logger | None = None) -> None:
        self.clock = clock
        self.edge = edge
        self.log = log or logging.getLogger("executor")
        self.now_ns = 0
        self.later: list[tuple[str, Callable[[], None]]] = []
        self.published: dict[str, int] = {}
        """Samples published per key by this process's nodes (what the other processes count on)."""
        self.received: dict[str, int] = {}
        """Samples taken in from the bus per key."""
        self.dropped = Dropped()
        self.on_publish: Callable[[str, int, int, int], None] | None = None
        """Called with (key, its number among the process's samples on it, published at, command
        acknowledged) of every sample published (the lockstep clock's account)."""
        self._publishing: dict[str, None] = {}
        self.on_known_as: Callable[[str, str], None] | None = None
        """Called with (node, service) when a node is known on the bus as another service (`Context.known_as`)."""
        self._queue: list[tuple[Any, ...]] = []
        self._order = itertools.count()
        self._subscriptions: list[_Subscription] = []
        self._by_key: dict[str, list[_Subscription]] = {}
        self._settled: list[tuple[str, Callable[[int], None]]] = []
        self._nodes: dict[str, _NodeState] = {}
        self._inbox: deque[tuple[_Subscription, str, bytes, bytes | None, int]] = deque()
        """Samples handed over by Zenoh's threads: (subscription, key, payload, attachment, when it came)."""
        self._posted: deque[tuple[str, Callable[[], None]]] = deque()
        self._inlets: list[_Subscription] = []
        """Subscriptions whose samples from the bus wait in their inlet until taken."""
        self._declared: list[object] = []
        self.wake = threading.Event()
        """Set when a sample that runs a node's code comes from the bus, or on stop: a waiting clock looks."""
        self.idle = False
        """The executor's thread waits: a sample that comes wakes it (`wake`)."""
        self._current = ""
        """The node whose code runs: what it raises is its own."""
        self._started = False

    # What the nodes declare

    def publisher(self, key: str, typename: str | None, node: str) -> Publisher:
        self._publishing[key] = None
        outlet = self.edge.outlet(key, node) if self.edge is not None else None
        return Publisher(self, key, typename, outlet)

    def subscribe(self, subscription: _Subscription) -> None:
        self._subscriptions.append(subscription)
        self._by_key.clear()
        arrivals = self.clock.arrivals
        if self.edge is None or arrivals == "none":
            return
        expr = str(subscription.key_expr)
        checked = self.edge.check(expr) if subscription.refused is not None else None
        pattern = None
        if checked is not None:
            pattern, subscription.check = checked
        if arrivals == "held":
            subscription.inlet = self.edge.listen(expr, subscription.node, None, pattern)
            self._inlets.append(subscription)
        elif subscription.newest is not None:  # no Python runs for a sample no one looks at
            subscription.inlet = self.edge.newest(expr, subscription.node)
            subscription.newest._ring = subscription.inlet
        else:
            handler = self._handler(subscription)
            subscription.inlet = self.edge.listen(expr, subscription.node, handler, pattern)

    def _handler(self, subscription: _Subscription) -> Callable[[str, bytes, bytes | None], None]:
        """On Zenoh's thread: hand the sample over, nothing more (and wake the executor, for one that runs
        a node's code)."""
        inbox, dropped, wakes, wake, clock = self._inbox, self.dropped, subscription.wakes, self.wake, self.clock

        def hand_over(key: str, payload: bytes, attachment: bytes | None) -> None:
            if len(inbox) >= INBOX_HELD:
                dropped.add(key)
                return
            inbox.append((subscription, key, payload, attachment, clock.now_ns(0)))
            if wakes and self.idle:
                wake.set()

        return hand_over

    def queryable(self, key: str, reply: Callable[[], bytes | None]) -> None:
        if self.edge is not None:
            self._declared.append(self.edge.queryable(key, reply))

    def declared(self, entity: object) -> None:
        """Keep a declaration on the bus for as long as the executor runs."""
        self._declared.append(entity)

    def drop(self, subscription: _Subscription) -> None:
        if subscription.inlet is not None:
            subscription.inlet.close()
            subscription.inlet = None
        self._subscriptions = [s for s in self._subscriptions if s is not subscription]
        self._inlets = [s for s in self._inlets if s is not subscription]
        self._by_key.clear()

    def post(self, node: str, callback: Callable[[], None]) -> None:
        """From any thread: run `callback` as `node`'s, on the executor's thread, as soon as it can."""
        self._posted.append((node, callback))
        self.wake.set()

    def on_settled(self, node: str, callback: Callable[[int], None]) -> None:
        self._settled.append((node, callback))

    def schedule(self, t_ns: int, priority: int, node: str, callback: Callable[[], None]) -> None:
        t = max(t_ns, self.now_ns)
        heapq.heappush(self._queue, (t, priority, 1, next(self._order), node, callback, _NO_ARGUMENT))

    def woken_by(self, node: str, wakes: tuple[Wake, ...] | None) -> None:
        self._nodes[node].wakes = wakes

    def finish(self, node: str) -> None:
        state = self._nodes[node]
        if state.finished:
            return
        state.finished = True
        for s in self._subscriptions:
            if s.node == node and s.inlet is not None:
                s.inlet.close()
        self._subscriptions = [s for s in self._subscriptions if s.node != node]
        self._inlets = [s for s in self._inlets if s.node != node]
        self._settled = [(n, c) for n, c in self._settled if n != node]
        self._by_key.clear()
        self._queue = [e for e in self._queue if e[4] != node]
        heapq.heapify(self._queue)
        previous, self._current = self._current, node
        state.code = state.node.close()
        self._current = previous
        for name, other in self._nodes.items():  # those that end with it (a replay's view)
            if getattr(other.node, "follows", None) == node:
                self.finish(name)

    # What the clocks ask

    def local(self, key: str) -> list[_Subscription]:
        """The subscriptions of this process that take samples on `key`."""
        found = self._by_key.get(key)
        if found is None:
            k = zenoh.KeyExpr(key)
            found = self._by_key[key] = [s for s in self._subscriptions if s.key_expr.intersects(k)]
        return found

    def observes(self) -> bool:
        """Whether a node observes samples from the bus (`Context.observe`: a recorder)."""
        return any(s.observer for s in self._subscriptions)

    def holds_input(self) -> bool:
        """Whether samples from the bus, or calls from other threads, wait to be taken in."""
        return bool(self._inbox) or bool(self._posted)

    def next_due(self) -> int:
        """When the earliest event held is due (NEVER_NS: none)."""
        return self._queue[0][0] if self._queue else NEVER_NS

    def subscriptions(self) -> list[_Subscription]:
        return list(self._subscriptions)

    def publishing(self) -> tuple[str, ...]:
        """The keys this process's nodes publish on, in the order they declared them."""
        return tuple(self._publishing)

    def events(self) -> list[tuple[Any, ...]]:
        """The events held, in no order: a timer is (t, priority, 1, order, node, callback, _), a sample
        (t, priority, 0, published at, key, number, order, node, deliver, `Delivery`)."""
        return self._queue

    def wakes(self) -> dict[str, tuple[Wake, ...] | None]:
        """What wakes each node still running (`Context.woken_by`), by name."""
        return {name: state.wakes for name, state in self._nodes.items() if not state.finished}

    def running(self) -> bool:
        """Whether a node is still running."""
        return any(not state.finished for state in self._nodes.values())

    def take_in(self) -> int:
        """Hand every sample from the bus held so far to its subscription; how many."""
        n = 0
        posted = self._posted
        while posted:
            node, callback = posted.popleft()
            self.schedule(self.now_ns, 0, node, callback)
        inbox = self._inbox
        while inbox:
            subscription, key, payload, attachment, came = inbox.popleft()
            self._arrive(subscription, key, payload, attachment, came)
            n += 1
        for subscription in self._inlets:
            inlet = subscription.inlet
            assert inlet is not None
            while (sample := inlet.take()) is not None:
                self._arrive(subscription, *sample, self.now_ns)
                n += 1
        return n

    def _arrive(self, s: _Subscription, key: str, payload: bytes, attachment: bytes | None, came: int) -> None:
        self.received[key] = self.received.get(key, 0) + 1
        s.taken += 1
        if s.check is not None and (refusal := s.check(key, attachment)) is not None:
            if s.refused is not None:
                refused, code, reason = s.refused, *refusal
                self.schedule(self.now_ns, s.priority, s.node, lambda: refused(key, code, reason))
            return
        if self.clock.virtual:  # the time it was published at, in its attachment (a /clock has none: its stamp)
            at = Attachment.time_of(attachment)
            published = at if at is not None else (header_stamp_ns(payload) or came)
        else:
            published = came
        self._deliver(s, key, payload, attachment, published, _seq_of(attachment))

    def settle(self, t_ns: int) -> None:
        """Every sample published for `t_ns` or before has been handed to the observers."""
        for node, settled in self._settled:
            self._current = node
            settled(t_ns)

    # Publishing

    def publish(
        self,
        key: str,
        payload: bytes,
        attachment: bytes | None,
        at_ns: int,
        seq: int,
        command_seq: int,
        outlet: Outlet | None,
    ) -> None:
        for s in self.local(key):
            self._deliver(s, key, payload, attachment, at_ns, seq)
        n = self.published.get(key, 0)
        self.published[key] = n + 1
        if self.on_publish is not None:
            self.on_publish(key, n, at_ns, command_seq)
        if outlet is not None and outlet.wanted():
            outlet.put(payload, attachment)

    def _deliver(
        self, s: _Subscription, key: str, payload: bytes, attachment: bytes | None, at_ns: int, seq: int
    ) -> None:
        if s.observer:
            s.deliver(Delivery(key, payload, attachment, at_ns))
            return
        if self.clock.virtual:
            due = at_ns + s.delay_ns
            if s.due_at_stamp:
                due = max(due, header_stamp_ns(payload) or 0)
            due = arrived = max(due, self.now_ns)
        else:
            due, arrived = self.now_ns, at_ns
        if s.newest is not None:
            s.newest._take(due, payload)
            return
        sample = Delivery(key, payload, attachment, at_ns, arrived)
        heapq.heappush(self._queue, (due, s.priority, 0, at_ns, key, seq, next(self._order), s.node, s.deliver, sample))

    # Running

    def run(
        self, nodes: list[Node], stop: threading.Event | None = None, started: Callable[[], None] | None = None
    ) -> dict[str, int]:
        """Start the nodes (then call `started`), run their events until time ends (or `stop` is set, or
        every node has finished), close them; their exit codes. NodeError for the first node that raises;
        the others are closed all the same (a recorder beside it still finishes its file)."""
        stop = stop or threading.Event()
        threading.Thread(target=self._wake_on, args=(stop,), name="executor-stop", daemon=True).start()
        if not self.clock.open(stop):
            return {}
        failure: NodeError | None = None
        try:
            self.now_ns = self.clock.start_ns
            for node in nodes:
                self._current = node.name
                ctx = Context(self, node.name)
                state = self._nodes[node.name] = _NodeState(node, ctx)
                node.start(ctx)
                state.started = True
            self._current = ""
            if started is not None:
                started()
            self.now_ns = self.clock.begin(self)
            self._loop(stop)
            self.clock.end(self)
            if self.clock.arrivals == "handed":  # what came as the process stopped is still taken
                self.take_in()
                self.settle(self.clock.now_ns(0))
        except NodeError as exc:
            failure = exc
        except Exception as exc:
            failure = NodeError(self._current or "executor", exc)
            failure.__cause__ = exc
        finally:
            closing = self._close_all()
            for declared in self._declared:
                undeclare = getattr(declared, "undeclare", None)
                if undeclare is not None:
                    undeclare()
            for s in self._subscriptions:
                if s.inlet is not None:
                    s.inlet.close()
        if failure is not None or closing is not None:
            raise failure or closing  # type: ignore[misc]
        return {name: state.code for name, state in self._nodes.items()}

    def _close_all(self) -> NodeError | None:
        """Close every node that started and has not finished; the first failure, if one raises."""
        failed: NodeError | None = None
        for name, state in self._nodes.items():
            if state.started and not state.finished:
                state.finished = True
                self._current = name
                try:
                    state.code = state.node.close()
                except Exception as exc:
                    failed = failed or NodeError(name, exc)
        return failed

    def _wake_on(self, stop: threading.Event) -> None:
        stop.wait()
        self.wake.set()

    def _loop(self, stop: threading.Event) -> None:
        clock, queue, pop, none = self.clock, self._queue, heapq.heappop, _NO_ARGUMENT
        until = clock.until_ns
        while self.running():
            instant = clock.next_instant(self, self.next_due(), stop)
            if instant is None or instant > until:
                break
            n = 0
            while queue and queue[0][0] <= instant:
                entry = pop(queue)
                self.now_ns = clock.now_ns(instant)
                self._current = entry[-3]
                callback, argument = entry[-2], entry[-1]
                if argument is none:
                    callback()
                else:
                    callback(argument)
                n += 1
                if n % STOP_EVERY == 0 and stop.is_set():
                    return
                queue = self._queue  # a node that finished rebuilt it
            self._end_instant(instant)
            if stop.is_set():
                break

    def _end_instant(self, instant: int) -> None:
        while self.later:
            held, self.later = self.later, []
            for self._current, publish in held:
                publish()
        self.settle(self.clock.settled(instant))


def _seq_of(attachment: bytes | None) -> int:
    att = Attachment.from_bytes(attachment)
    return att.seq if att is not None else -1
