"""What every service's nodes share: fault reports, health reports, liveliness; and, from `hil.process`, the
process's logging, stop signals and heartbeat."""

from __future__ import annotations

import logging
import time
from typing import Any, Final, Protocol, runtime_checkable

import zenoh

from hil import rmw
from hil.bus import BusConfig
from hil.codec import MsgType, codec
from hil.executor import Context, Publisher
from hil.keys import Keys
from hil.messages import diagnostics, fault
from hil.priority import granted_priority
from hil.process import DUMP_SIGNAL, Alive, set_on_signal, setup_logging, stop_on_signals
from hil.realtime import PRIORITY, START, assess

__all__ = [
    "DUMP_SIGNAL",
    "HEALTH_PERIOD_NS",
    "LISTENERS_WAIT_NS",
    "LISTENING_POLL_NS",
    "Alive",
    "FaultReporter",
    "HealthNode",
    "Healthy",
    "declare_alive",
    "payload_of",
    "set_on_signal",
    "setup_logging",
    "stop_on_signals",
]


LISTENERS_WAIT_NS: Final = 1_000_000_000
"""Longest a node that publishes on its own waits, as it starts, to know of a subscriber: a session that
has just joined learns of the bus's subscriptions a moment later, and what it publishes before that
reaches no one (a recorder started first missed an arm's first pose so). With no one listening, it
starts once the time is up."""
LISTENING_POLL_NS: Final = 10_000_000
"""How often a node that waits for a listener looks again."""


class Publishing(Protocol):
    def put(self, msg: object, command_seq: int = -1, at_ns: int | None = None) -> None: ...


class FaultReporter:
    """Publishes every fault on `<ns>/faults` through `publisher` and logs it, at most one log line per
    code per second."""

    def __init__(self, publisher: Publishing, source: str, log: logging.Logger) -> None:
        codec(MsgType.FAULT).prepare()  # the first fault may come mid-run
        self.source = source
        self._pub = publisher
        self._log = log
        self._last_logged: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self.count = 0

    def report(self, t_ns: int, key: str, code: str, reason: str, command_seq: int = -1) -> None:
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


HEALTH_PERIOD_NS: Final = 1_000_000_000
"""How often a service on the wall clock reports whether it keeps real time."""


@runtime_checkable
class Healthy(Protocol):
    """A node that keeps an account of its real time (`hil.realtime`)."""

    name: str

    def health(self, now: int) -> dict[str, float]: ...


class HealthNode:
    """A service's real-time account on `<ns>/diagnostics`: its node's `health(now)` figures, published
    once a second from the service's start and once more as it closes. Run on the wall clock only: in
    virtual time there is no real time to keep, and a run must not depend on it."""

    def __init__(self, of: Healthy, keys: Keys, period_ns: int = HEALTH_PERIOD_NS) -> None:
        self.of, self.keys, self.period_ns = of, keys, period_ns
        self.name = f"{of.name}_health"
        self.follows = of.name
        """It ends with its node (`hil.executor.Context.finish`)."""
        self._ctx: Context | None = None
        self._pub: Publisher | None = None
        self._started_ns = 0

    def start(self, ctx: Context) -> None:
        self._ctx = ctx
        self._pub = ctx.publisher(self.keys.diagnostics, MsgType.DIAGNOSTICS, node=self.of.name)
        codec(MsgType.DIAGNOSTICS).prepare()
        self._started_ns = time.time_ns()
        ctx.at(ctx.now_ns() + self.period_ns, self._tick)

    def _tick(self) -> None:
        assert self._ctx is not None
        self.publish()
        self._ctx.at(self._ctx.now_ns() + self.period_ns, self._tick)

    def publish(self) -> None:
        assert self._ctx is not None and self._pub is not None
        now = self._ctx.now_ns()
        source = self.of.name
        values = {START: float(self._started_ns), PRIORITY: float(granted_priority()), **self.of.health(now)}
        verdict = assess({source: [values]})
        late = verdict is not None and not verdict.kept
        message = "; ".join(verdict.why) if verdict is not None and late else "keeping real time"
        self._pub.put(diagnostics(now, source, self.keys.ns, late, message, values))

    def close(self) -> int:
        self.publish()  # the final report
        return 0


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
