"""Virtual time inside one process: the components of a run as nodes of one executor, on one thread, time
moving from event to event as in a discrete-event simulation (`VirtualExecutor`).

When every participant of a run in virtual time is in one process, nothing needs the rounds of
`hil.simtime`: the executor holds the run's events in time order and calls each node for its own. A
sample a node publishes reaches the nodes of the process by a call, at the time it is due there (the
bus delay after it was published, or its stamp if that is later), with the bytes a remote subscriber
gets; it goes on Zenoh only while a subscriber outside the process wants its key (`Edge`).

The order of events at one instant is the order the rounds of `hil.simtime` give them, so the same seed
gives the same run to the byte in either: each event has a rank, and at one instant the lower rank
goes first (`Rank`). A node's own timers come before what is delivered to it at that instant when it
is the arm (its tick at a command's arrival runs before the command), after when it is the controller
(what is due at the time it wakes is there when it does).
"""

from __future__ import annotations

import heapq
import itertools
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Final, Protocol

import zenoh

from hil import rmw
from hil.bus import Attachment
from hil.codec import codec, header_stamp_ns

__all__ = [
    "NEVER_NS",
    "Context",
    "Delivery",
    "Edge",
    "Newest",
    "Node",
    "NodeError",
    "Publisher",
    "Rank",
    "VirtualExecutor",
    "ZenohEdge",
]

NEVER_NS: Final = 2**63 - 1
STOP_EVERY: Final = 64
"""Events between two looks at the stop request: a controller's step can take a millisecond of a slow
machine, and a stop is to be seen within a fraction of a second."""


class NodeError(Exception):
    """A node raised in one of its events (`cause`), or as it started or closed; names the node."""

    def __init__(self, name: str, cause: BaseException) -> None:
        super().__init__(f"{name}: {cause}")
        self.name, self.cause = name, cause


class Rank(IntEnum):
    """What goes first among events at one instant."""

    SOURCE = 0
    """The arm's and the trajectory's own events: what they publish at an instant is published first."""
    SEEN = 1
    """Deliveries to a node that looks at what is due when it wakes (the controller)."""
    WAKE = 2
    """The controller's own events: after what is due at that instant has been delivered to it."""
    TAKEN = 3
    """Deliveries a node takes after its own events at that instant (the arm's commands)."""


class Delivery:
    """A sample as a node receives it: its key, its bytes, and when it was published."""

    __slots__ = ("attachment", "key", "payload", "published_ns")

    def __init__(self, key: str, payload: bytes, attachment: bytes | None, published_ns: int) -> None:
        self.key, self.payload, self.attachment, self.published_ns = key, payload, attachment, published_ns


class Node(Protocol):
    """A component of the run, as the executor runs it."""

    name: str

    def start(self, ctx: Context) -> None:
        """Declare its publishers, subscriptions and first timers; the time is the run's start."""

    def close(self) -> int:
        """Once time has ended: finish (a recorder its file), and its exit code."""


class Edge(Protocol):
    """Where samples go that someone outside the process wants (Zenoh), by key."""

    def put(self, key: str, payload: bytes, attachment: bytes | None) -> None: ...


class Publisher:
    """A node's publisher of one key: numbers its samples, stamps each with its publish time (`Attachment`),
    and hands them to the executor. Its `put_raw` and `put` are `hil.runtime.SeqPublisher`'s."""

    def __init__(self, executor: VirtualExecutor, key: str, typename: str | None) -> None:
        self.key = key
        self.seq = 0
        self._codec = codec(typename) if typename is not None else None
        self._executor = executor

    def put(self, msg: object, command_seq: int = -1, at_ns: int | None = None) -> None:
        if self._codec is None:
            raise TypeError(f"the publisher of {self.key} takes raw payloads only")
        self.put_raw(self._codec.encode(msg), command_seq, at_ns)

    def put_raw(self, payload: bytes, command_seq: int = -1, at_ns: int | None = None) -> None:
        """Publish `payload`, stamped as published at `at_ns` (default: now)."""
        at = self._executor.now_ns if at_ns is None else at_ns
        self._executor.publish(self.key, payload, Attachment.pack(self.seq, command_seq, at), at)
        self.seq += 1


@dataclass
class _Subscription:
    key_expr: zenoh.KeyExpr
    deliver: Callable[[Delivery], None]
    node: str
    delay_ns: int = 0
    rank: Rank = Rank.SEEN
    due_at_stamp: bool = False
    """Due no earlier than its header's stamp (a reference published ahead of its time)."""
    observer: bool = False
    """Handed every sample as it is published, whenever that is (a recorder: it orders them itself)."""
    newest: Newest | None = None
    """Kept, not delivered: the newest due is taken when the node asks (`Newest.poll`)."""


class Newest:
    """The newest payload on a key that has come due, as a node asks for it (`Context.newest`): the samples
    are kept as they are published, with when each is due, and nothing runs for them until then."""

    def __init__(self, executor: VirtualExecutor) -> None:
        self._executor = executor
        self._pending: deque[tuple[int, bytes]] = deque()
        self.payload: bytes | None = None

    def _take(self, due: int, payload: bytes) -> None:
        self._pending.append((due, payload))

    def poll(self) -> bytes | None:
        """The newest payload due by now, or None if none has come (since `forget`)."""
        pending, now = self._pending, self._executor.now_ns
        while pending and pending[0][0] <= now:
            self.payload = pending.popleft()[1]
        return self.payload

    def forget(self) -> None:
        """Drop what is due by now: only what comes due later counts."""
        self.poll()
        self.payload = None


class Context:
    """What a node is handed: the time, its publishers, subscriptions and timers, and `soon`. What its
    callbacks raise stops the run, naming the node."""

    def __init__(self, executor: VirtualExecutor, name: str) -> None:
        self._executor = executor
        self.name = name

    def now_ns(self) -> int:
        return self._executor.now_ns

    def until_ns(self) -> int:
        """When time ends: the last instant that runs."""
        return self._executor.until_ns

    def publisher(self, key: str, typename: str | None = None) -> Publisher:
        return Publisher(self._executor, key, typename)

    def subscribe(
        self,
        key_expr: str,
        deliver: Callable[[Delivery], None],
        delay_ns: int = 0,
        rank: Rank = Rank.SEEN,
        due_at_stamp: bool = False,
    ) -> None:
        """`deliver` each sample on `key_expr` published by a node of this process, `delay_ns` after it was
        published (and not before its stamp, with `due_at_stamp`)."""
        self._executor.subscribe(
            _Subscription(zenoh.KeyExpr(key_expr), deliver, self.name, delay_ns, rank, due_at_stamp)
        )

    def newest(self, key_expr: str, delay_ns: int = 0, due_at_stamp: bool = False) -> Newest:
        """The newest sample on `key_expr` due by now, taken when asked for: no event for each sample."""
        held = Newest(self._executor)
        subscription = _Subscription(
            zenoh.KeyExpr(key_expr), _no_delivery, self.name, delay_ns, Rank.SEEN, due_at_stamp
        )
        subscription.newest = held
        self._executor.subscribe(subscription)
        return held

    def observe(self, key_expr: str, deliver: Callable[[Delivery], None]) -> None:
        """`deliver` every sample on `key_expr` as it is published (a recorder, which orders them itself)."""
        self._executor.subscribe(_Subscription(zenoh.KeyExpr(key_expr), deliver, self.name, observer=True))

    def on_instant_done(self, callback: Callable[[int], None]) -> None:
        """Call `callback(t)` once every event of instant t has run, before time moves on."""
        self._executor.on_instant_done(self.name, callback)

    def at(self, t_ns: int, callback: Callable[[], None], rank: Rank = Rank.SOURCE) -> None:
        """Call `callback` at `t_ns` (at once in the event order if that time has come)."""
        self._executor.schedule(max(t_ns, self._executor.now_ns), rank, self.name, callback, _NO_ARGUMENT)

    def put(self, key: str, payload: bytes) -> None:
        """Publish `payload` on `key` now, unnumbered and without an attachment (the /clock of the rounds)."""
        self._executor.publish(key, payload, None, self._executor.now_ns)

    def soon(self, publish: Callable[[], None]) -> None:
        """Run `publish` at this instant, once its events are done: what no one in the control loop reads."""
        self._executor.later.append((self.name, publish))


def _no_delivery(sample: Delivery) -> None:
    pass


_NO_ARGUMENT: Final = object()


class VirtualExecutor:
    """The events of a run in time order, from `start_ns` to `until_ns`; each node's at their time."""

    def __init__(self, start_ns: int, until_ns: int, edge: Edge | None = None) -> None:
        self.now_ns = start_ns
        self.until_ns = until_ns
        self.edge = edge
        self.later: list[tuple[str, Callable[[], None]]] = []
        self._queue: list[tuple[int, int, int, str, Callable[..., None], object]] = []
        self._order = itertools.count()
        self._subscriptions: list[_Subscription] = []
        self._by_key: dict[str, list[_Subscription]] = {}
        self._instant_done: list[tuple[str, Callable[[int], None]]] = []
        self._current = ""
        """The node whose code runs: what it raises is its own."""

    def subscribe(self, subscription: _Subscription) -> None:
        self._subscriptions.append(subscription)
        self._by_key.clear()

    def on_instant_done(self, node: str, callback: Callable[[int], None]) -> None:
        """Call `callback(t)` once every event at instant t has run, before time moves on."""
        self._instant_done.append((node, callback))

    def schedule(self, t_ns: int, rank: Rank, node: str, callback: Callable[..., None], argument: object) -> None:
        heapq.heappush(self._queue, (t_ns, rank, next(self._order), node, callback, argument))

    def publish(self, key: str, payload: bytes, attachment: bytes | None, at_ns: int) -> None:
        subscribers = self._by_key.get(key)
        if subscribers is None:
            k = zenoh.KeyExpr(key)
            subscribers = self._by_key[key] = [s for s in self._subscriptions if s.key_expr.intersects(k)]
        sample: Delivery | None = None
        for s in subscribers:
            due = at_ns + s.delay_ns
            if s.due_at_stamp:
                due = max(due, header_stamp_ns(payload) or 0)
            if s.newest is not None:
                s.newest._take(due, payload)
                continue
            sample = sample or Delivery(key, payload, attachment, at_ns)
            if s.observer:
                s.deliver(sample)
            else:
                heapq.heappush(
                    self._queue, (max(due, self.now_ns), s.rank, next(self._order), s.node, s.deliver, sample)
                )
        if self.edge is not None:
            self.edge.put(key, payload, attachment)

    def run(self, nodes: list[Node], stop: threading.Event | None = None) -> dict[str, int]:
        """Start the nodes, run every event up to `until_ns` (or until `stop` is set), close them; their exit
        codes. NodeError for the first node that raises."""
        try:
            for node in nodes:
                self._current = node.name
                node.start(Context(self, node.name))
            self._loop(stop)
            codes = {}
            for node in nodes:
                self._current = node.name
                codes[node.name] = node.close()
        except NodeError:
            raise
        except Exception as exc:
            raise NodeError(self._current, exc) from exc
        return codes

    def _loop(self, stop: threading.Event | None) -> None:
        queue, pop, until, none = self._queue, heapq.heappop, self.until_ns, _NO_ARGUMENT
        for n in itertools.count():
            if not queue or queue[0][0] > until or (n % STOP_EVERY == 0 and stop is not None and stop.is_set()):
                break
            t, _, _, self._current, callback, argument = pop(queue)
            if t != self.now_ns:
                self._end_instant()
                self.now_ns = t
            if argument is none:
                callback()
            else:
                callback(argument)
        self._end_instant()

    def _end_instant(self) -> None:
        while self.later:
            held, self.later = self.later, []
            for self._current, publish in held:
                publish()
        for node, done in self._instant_done:
            self._current = node
            done(self.now_ns)


class _Remote:
    """One key's publisher to sessions outside this process, and whether one of them subscribes."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.publisher: Any = session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.BLOCK, allowed_destination=zenoh.Locality.REMOTE
        )
        self.matched = False
        self._listener = self.publisher.declare_matching_listener(self._on_matching)  # kept for as long as this
        self._on_matching(self.publisher.matching_status)

    def _on_matching(self, status: Any) -> None:
        self.matched = bool(getattr(status, "matching", status))


class ZenohEdge:
    """The executor's edge: a sample goes on Zenoh, as it would from a service of its own, while a session
    outside this process subscribes to its key (Zenoh's matching status, kept by a listener)."""

    def __init__(self, session: zenoh.Session) -> None:
        if rmw.graph_of(session) is not None:
            raise ValueError("the executor's edge speaks the hil wire only")
        self._session = session
        self._remote: dict[str, _Remote] = {}

    def put(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        remote = self._remote.get(key)
        if remote is None:
            remote = self._remote[key] = _Remote(self._session, key)
        if remote.matched:
            remote.publisher.put(payload, attachment=attachment)
