"""What every service process shares: sequenced publishers, fault and health reports, its clock; and,
from `hil.process`, its logging, stop signals and liveliness."""

from __future__ import annotations

import logging
import threading
import time
import zlib
from collections.abc import Callable, Iterable
from typing import Any, Final, Protocol

import zenoh
import zenoh.ext

from hil import rmw
from hil.bus import Attachment, BusConfig
from hil.clock import Clock, wall_clock
from hil.codec import MsgType, codec
from hil.injection import Deliverer, Injection
from hil.keys import Keys
from hil.messages import FaultCode, diagnostics, fault
from hil.priority import granted_priority
from hil.process import DUMP_SIGNAL, Alive, set_on_signal, setup_logging, stop_on_signals
from hil.realtime import PRIORITY, START, assess
from hil.simtime import PairClock, SimClock

__all__ = [
    "DUMP_SIGNAL",
    "HEALTH_PERIOD_S",
    "Alive",
    "FaultReporter",
    "HealthReporter",
    "Matchable",
    "RemoteListeners",
    "SeqPublisher",
    "declare_alive",
    "open_clock",
    "payload_of",
    "publisher_matched",
    "set_on_signal",
    "setup_logging",
    "stop_on_signals",
    "wait_for_listeners",
]


LISTENERS_WAIT_S: Final = 1.0
"""Longest a service that publishes on its own waits, as it starts, to know of a subscriber."""


class SeqPublisher:
    """A publisher for one key and type that attaches a running sequence number to every sample.

    Congestion control is BLOCK: Zenoh's default (DROP after 1 ms of a full queue) lost bursts of
    samples on this machine whenever a process was descheduled, and the recorder must lose nothing.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        typename: str | None,
        inject: Injection | None = None,
        clock: Clock | None = None,
        node: str | None = None,
    ) -> None:
        """`typename`: the type `put` encodes; None for a publisher of raw payloads only (`put_raw`).
        `node`: on the rmw_zenoh wire, the service whose node publishes (default: the key's owner)."""
        self.key = key
        self._codec = codec(typename) if typename is not None else None
        graph = rmw.graph_of(session)
        self._gid: bytes | None = None
        """On the rmw_zenoh wire: the publisher's gid, and every sample carries rmw_zenoh's attachment."""
        self._pub: Any
        if graph is not None and graph.latched(key):  # transient local, as rmw_zenoh declares it
            self._pub = zenoh.ext.declare_advanced_publisher(
                session,
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                cache=zenoh.ext.CacheConfig(rmw.LATCHED_QOS.depth),
                publisher_detection=True,
                sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=0.5),
            )
        else:
            self._pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        if graph is not None:
            self._gid = graph.endpoint(rmw.EntityKind.PUBLISHER, node, key).gid
        self.seq = 0
        self._clock = clock if clock is not None and clock.virtual else None
        """In virtual time: the samples are counted for the clock's rounds and carry their time."""
        self._deferred_to: SimClock | None = None
        """In virtual time: the clock that puts the samples, together, before it counts them."""
        if isinstance(self._clock, SimClock):
            self._clock.track(self)
            self._deferred_to = self._clock
        self.injected: Deliverer[tuple[bytes, bytes]] | None = None
        """With `inject`, the samples go through bus faults on their way out (numbered before them)."""
        if inject is not None and inject.active:
            self.injected = Deliverer(inject, self._put, stream=zlib.crc32(key.encode()))

    def matched(self) -> bool:
        """Whether this session knows of a subscriber to the key."""
        return publisher_matched(self._pub)

    def _put(self, sample: tuple[bytes, bytes]) -> None:
        self._pub.put(sample[0], attachment=sample[1])

    def put(self, msg: object, command_seq: int = -1, at_ns: int | None = None) -> None:
        if self._codec is None:
            raise TypeError(f"the publisher of {self.key} takes raw payloads only")
        self.put_raw(self._codec.encode(msg), command_seq, at_ns)

    def put_raw(self, payload: bytes, command_seq: int = -1, at_ns: int | None = None) -> None:
        """Publish `payload`; in virtual time stamped as published at `at_ns` (default: now)."""
        at = None if self._clock is None else (self._clock.now_ns() if at_ns is None else at_ns)
        if self._gid is None:
            attachment = Attachment.pack(self.seq, command_seq, at)
        else:  # rmw_zenoh counts from 1; the source timestamp is the publish time (virtual, in virtual time)
            stamp = at if at is not None else (at_ns if at_ns is not None else time.time_ns())
            attachment = rmw.RmwAttachment(self.seq + 1, stamp, self._gid).to_bytes()
        if self._deferred_to is not None:
            self._deferred_to.defer(self._pub, payload, attachment)
        elif self.injected is None:
            self._pub.put(payload, attachment=attachment)
        else:
            self.injected.push((payload, attachment))
        self.seq += 1


def publisher_matched(publisher: zenoh.Publisher) -> bool:
    """Whether the publisher's session knows of a subscriber to its key."""
    status = getattr(publisher, "matching_status", None)  # a MatchingStatus, though the stubs say bool
    return bool(getattr(status, "matching", status))


class Publishing(Protocol):
    """What a fault reporter publishes through: `SeqPublisher`, or a virtual-time executor's publisher."""

    def put(self, msg: object, command_seq: int = -1, at_ns: int | None = None) -> None: ...


class Matchable(Protocol):
    def matched(self) -> bool: ...


class RemoteListeners:
    """Whether a session other than this one subscribes to one of `keys`: publishers that send nothing,
    declared only to ask, for which this session's own subscribers do not count (`Locality.REMOTE`)."""

    def __init__(self, session: zenoh.Session, keys: Iterable[str]) -> None:
        self._pubs = [session.declare_publisher(k, allowed_destination=zenoh.Locality.REMOTE) for k in keys]

    def matched(self) -> bool:
        return any(publisher_matched(p) for p in self._pubs)

    def close(self) -> None:
        for pub in self._pubs:
            pub.undeclare()  # type: ignore[no-untyped-call]


def wait_for_listeners(
    publishers: Iterable[Matchable], stop: threading.Event, timeout_s: float = LISTENERS_WAIT_S
) -> None:
    """Until this session knows of a subscriber to one of the publishers' keys, for at most `timeout_s`.

    A session that has just joined learns of the bus's subscriptions a moment later, and the samples it
    puts before that reach no one: a recorder started first missed an arm's first pose this way. With no
    one listening, the publisher starts once the time is up.
    """
    deadline = time.monotonic() + timeout_s
    while not any(p.matched() for p in publishers) and time.monotonic() < deadline:
        if stop.wait(0.01):
            return


class FaultReporter:
    """Publishes every fault on `<ns>/faults` and logs it, at most one log line per code per second."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, source: str, log: logging.Logger, clock: Clock | None = None
    ) -> None:
        if clock is None or not clock.virtual:  # the first fault may come mid-run, on the arm's thread
            codec(MsgType.FAULT).prepare()
        self._start(SeqPublisher(session, keys.faults, MsgType.FAULT, clock=clock, node=source), source, log)

    @classmethod
    def over(cls, publisher: Publishing, source: str, log: logging.Logger) -> FaultReporter:
        """One that publishes through `publisher` (a node's of the virtual-time executor, `hil.executor`)."""
        reporter = cls.__new__(cls)
        reporter._start(publisher, source, log)
        return reporter

    def _start(self, publisher: Publishing, source: str, log: logging.Logger) -> None:
        self.source = source
        self._pub = publisher
        self._log = log
        self._last_logged: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()
        self.count = 0

    def watch_types(self, session: zenoh.Session, clock: Clock) -> None:
        """On the rmw_zenoh wire, on the wall clock: a fault for each publisher the graph shows on a topic
        this session subscribes to, with another type or hash (its samples never arrive; this says why).
        Reported from a thread of its own, not Zenoh's."""
        graph = rmw.graph_of(session)
        if graph is None or clock.virtual:
            return

        def report(key: str, reason: str) -> None:
            args = (clock.now_ns(), key, FaultCode.WRONG_TYPE, reason)
            threading.Thread(target=self.report, args=args, name="type-fault", daemon=True).start()

        graph.watch_types(report)

    def report(self, t_ns: int, key: str, code: str, reason: str, command_seq: int = -1) -> None:
        with self._lock:  # also from the threads that watch the bus (`watch_types`)
            self.count += 1
            self._pub.put(fault(t_ns, self.source, key, code, reason, command_seq), at_ns=t_ns)
        now = time.monotonic()
        if now - self._last_logged.get(code, -1.0) >= 1.0:
            more = self._suppressed.pop(code, 0)
            suffix = f" (+{more} more since last report)" if more else ""
            self._log.warning("fault %s on %s: %s%s", code, key, reason, suffix)
            self._last_logged[code] = now
        else:
            self._suppressed[code] = self._suppressed.get(code, 0) + 1


HEALTH_PERIOD_S: Final = 1.0
"""How often a service on the wall clock reports whether it keeps real time."""


class HealthReporter:
    """A service's real-time account on `<ns>/diagnostics`: `values(now_ns)` (its figures, see
    `hil.realtime`), published once a second from a thread of its own and once more as it closes. In
    virtual time it publishes nothing: there is no real time to keep, and a run must not depend on it.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        source: str,
        clock: Clock,
        values: Callable[[int], dict[str, float]],
        period_s: float = HEALTH_PERIOD_S,
    ) -> None:
        self.source, self._values, self._period_s = source, values, period_s
        self._ns = keys.ns
        self._started_ns = time.time_ns()
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self._pub: SeqPublisher | None = None
        self._thread: threading.Thread | None = None
        if not clock.virtual:
            codec(MsgType.DIAGNOSTICS).prepare()  # its first report comes a second into the run
            self._pub = SeqPublisher(session, keys.diagnostics, MsgType.DIAGNOSTICS, node=source)
            self._thread = threading.Thread(target=self._run, name=f"{source}-health", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while not self._closed.wait(self._period_s):
            self.publish()

    def publish(self) -> None:
        if self._pub is None:
            return
        now = time.time_ns()
        values = {START: float(self._started_ns), PRIORITY: float(granted_priority()), **self._values(now)}
        verdict = assess({self.source: [values]})
        late = verdict is not None and not verdict.kept
        message = "; ".join(verdict.why) if verdict is not None and late else "keeping real time"
        with self._lock:  # the last report, as it closes, may race the thread's
            if self._pub is not None:
                self._pub.put(diagnostics(now, self.source, self._ns, late, message, values))

    def close(self) -> None:
        """The final report; nothing is published after it."""
        if self._thread is not None and not self._closed.is_set():
            self._closed.set()
            self._thread.join(timeout=1.0)
            self.publish()
            with self._lock:
                self._pub = None

    def __enter__(self) -> HealthReporter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def declare_alive(session: zenoh.Session, bus: BusConfig, name: str) -> Alive:
    """Declare service `name` on the bus (its liveliness token; on the rmw_zenoh wire its ROS 2 node
    too) and start its heartbeat, if any."""
    graph = rmw.graph_of(session)
    if graph is not None:
        graph.node(name)
    return Alive(session, bus, bus.keys().alive(name))


def payload_of(sample: Any) -> tuple[bytes, bytes | None]:
    """Raw payload and attachment bytes of a Zenoh sample."""
    attachment = sample.attachment
    return sample.payload.to_bytes(), (attachment.to_bytes() if attachment is not None else None)


def open_clock(
    bus: BusConfig,
    session: zenoh.Session,
    name: str,
    stop: threading.Event,
    observer: bool = False,
    peer: str | None = None,
) -> Clock:
    """The clock `bus.clock` names: the wall clock, or this process's side of the virtual one (with
    `peer`: one end of the control loop, handing the turn to the other end; see `PairClock`)."""
    if bus.clock == "sim":
        if peer is not None:
            return PairClock(session, bus.ns, name, peer, stop, round(bus.sim_delay_s * 1e9))
        return SimClock(session, bus.ns, name, stop, observer)
    return wall_clock()
