"""The executor's edge to Zenoh (`ZenohEdge`): where a process's samples go out and the bus's come in, on
either wire.

On the hil wire every sample carries the project's attachment (`hil.bus.Attachment`); on the rmw_zenoh
wire rmw_zenoh's, with the publisher's gid, and each publisher and subscription is an entity of the
ROS 2 graph (`hil.rmw`). A sample goes out to the sessions of other processes only: the nodes of this one
have it from the executor, by a call. With `gated`, it goes out only while someone outside subscribes to
its key (virtual time in one process, where nothing else waits for it): Zenoh's matching status, kept by
a listener. Samples come in from other sessions only, handed to a callback on Zenoh's thread or held in
a channel, as the executor's clock takes them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Final

import zenoh
import zenoh.ext

from hil import rmw
from hil.bus import Attachment

__all__ = ["CHANNEL_HELD", "SeqPublisher", "ZenohEdge"]

CHANNEL_HELD: Final = 1 << 20
"""Samples a held subscription's channel keeps until the executor takes them in: far more than the
processes of a run in virtual time publish ahead of each other (a full channel would hold up the
session's receiving thread)."""
BLOCK: Final = zenoh.CongestionControl.BLOCK
"""Every sample is waited for, never dropped by Zenoh (its default drops after 1 ms of a full queue, and
lost bursts here whenever a process was descheduled): the recorder must lose nothing."""


class _Outlet:
    """One key's publisher to the sessions of other processes."""

    def __init__(
        self, publisher: Any, attach: Callable[[int, int, int], bytes], gated: bool, always: bool = False
    ) -> None:
        self._publisher = publisher
        self._always = always
        self.attach = attach
        self.matched = not gated
        self._gated = gated
        self._listener: Any = None
        if gated:
            self._listener = publisher.declare_matching_listener(self._on_matching)  # kept for as long as this
            self._on_matching(publisher.matching_status)

    def _on_matching(self, status: Any) -> None:
        self.matched = bool(getattr(status, "matching", status))  # a MatchingStatus, though the stubs say bool

    def wanted(self) -> bool:
        return self.matched

    def put(self, payload: bytes, attachment: bytes | None) -> None:
        self._publisher.put(payload, attachment=attachment)

    def remote(self) -> bool:
        """Whether a session elsewhere subscribes to the key (in virtual time across processes, always:
        every subscription of the run was declared before its time started)."""
        if self._always:
            return True
        status = getattr(self._publisher, "matching_status", None)
        return bool(getattr(status, "matching", status))


class _Callback:
    """A subscription whose samples Zenoh's thread hands to a callback as they come."""

    def __init__(self, subscriber: Any) -> None:
        self._subscriber = subscriber

    def take(self) -> tuple[str, bytes, bytes | None] | None:
        return None

    def close(self) -> None:
        self._subscriber.undeclare()


class _Channel:
    """A subscription whose samples wait in a channel until taken (the newest alone, for a ring)."""

    def __init__(self, subscriber: Any) -> None:
        self._subscriber = subscriber

    def take(self) -> tuple[str, bytes, bytes | None] | None:
        sample = self._subscriber.try_recv()
        if sample is None:
            return None
        attachment = sample.attachment
        return str(sample.key_expr), sample.payload.to_bytes(), attachment.to_bytes() if attachment else None

    def close(self) -> None:
        self._subscriber.undeclare()


class ZenohEdge:
    """The bus at an executor's edge, on one open session. `gated`: a sample goes out only while a session
    elsewhere subscribes to its key."""

    def __init__(self, session: zenoh.Session, gated: bool = False, virtual: bool = False) -> None:
        self.session = session
        self.gated = gated
        self.graph = rmw.graph_of(session)
        self._virtual = virtual
        self._lockstep = virtual and not gated
        self.outlets: dict[str, _Outlet] = {}

    def outlet(self, key: str, node: str | None) -> _Outlet:
        """`node`: on the rmw_zenoh wire, the ROS 2 node that publishes (default: the key's owner)."""
        graph = self.graph
        publisher: Any
        if graph is None:
            publisher = self.session.declare_publisher(
                key, congestion_control=BLOCK, allowed_destination=zenoh.Locality.REMOTE
            )
            stamped = self._virtual

            def attach_hil(seq: int, command_seq: int, at_ns: int) -> bytes:
                return Attachment.pack(seq, command_seq, at_ns if stamped else None)

            outlet = _Outlet(publisher, attach_hil, self.gated, self._lockstep)
        else:
            gid = graph.endpoint(rmw.EntityKind.PUBLISHER, node, key).gid
            latched = graph.latched(key)
            if latched:  # transient local, as rmw_zenoh declares it: a late subscriber gets the cache
                publisher = zenoh.ext.declare_advanced_publisher(
                    self.session,
                    key,
                    congestion_control=BLOCK,
                    allowed_destination=zenoh.Locality.REMOTE,
                    cache=zenoh.ext.CacheConfig(rmw.LATCHED_QOS.depth),
                    publisher_detection=True,
                    sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=0.5),
                )
            else:
                publisher = self.session.declare_publisher(
                    key, congestion_control=BLOCK, allowed_destination=zenoh.Locality.REMOTE
                )

            def attach(seq: int, command_seq: int, at_ns: int) -> bytes:
                # rmw_zenoh counts from 1; its source timestamp is the publish time (virtual, in virtual time)
                return rmw.RmwAttachment(seq + 1, at_ns, gid).to_bytes()

            outlet = _Outlet(publisher, attach, self.gated and not latched, self._lockstep)
        self.outlets.setdefault(key, outlet)
        return outlet

    def listen(
        self,
        key_expr: str,
        node: str,
        handler: Callable[[str, bytes, bytes | None], None] | None,
        pattern: str | None = None,
    ) -> _Callback | _Channel:
        expr = pattern or key_expr
        if handler is None:
            return _Channel(
                self.session.declare_subscriber(
                    expr, zenoh.handlers.FifoChannel(CHANNEL_HELD), allowed_origin=zenoh.Locality.REMOTE
                )
            )

        def on_sample(sample: zenoh.Sample) -> None:
            attachment = sample.attachment
            handler(str(sample.key_expr), sample.payload.to_bytes(), attachment.to_bytes() if attachment else None)

        return _Callback(self.session.declare_subscriber(expr, on_sample, allowed_origin=zenoh.Locality.REMOTE))

    def newest(self, key_expr: str, node: str) -> _Channel:
        return _Channel(
            self.session.declare_subscriber(
                key_expr, zenoh.handlers.RingChannel(1), allowed_origin=zenoh.Locality.REMOTE
            )
        )

    def check(self, key_expr: str) -> tuple[str, Callable[[str, bytes | None], tuple[str, str] | None]] | None:
        """On the rmw_zenoh wire, for a topic's data key: every type on the topic to subscribe to, so that a
        sample of another is seen and refused, and what refuses those that break the wire's promises."""
        if self.graph is None or rmw.parse_data_key(key_expr) is None:
            return None
        check = rmw.SampleCheck(key_expr)
        return check.pattern, check.refusal

    def queryable(self, key: str, reply: Callable[[], bytes | None]) -> object:
        def on_query(query: zenoh.Query) -> None:
            answer = reply()
            if answer is not None:
                query.reply(key, answer)

        return self.session.declare_queryable(key, on_query)

    def liveliness(self, key_expr: str, on_put: Callable[[str], None]) -> object:
        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                on_put(str(sample.key_expr))

        return self.session.liveliness().declare_subscriber(key_expr, on_token, history=True)

    def query(self, key: str, on_reply: Callable[[bytes | None], None], timeout_s: float) -> None:
        answered = [False]

        def on_answer(reply: zenoh.Reply) -> None:
            if not answered[0] and reply.ok is not None:
                answered[0] = True
                on_reply(reply.ok.payload.to_bytes())

        def on_done() -> None:
            if not answered[0]:
                on_reply(None)

        self.session.get(key, zenoh.handlers.Callback(on_answer, on_done), timeout=timeout_s)

    def watch_types(self, report: Callable[[str, str], None]) -> None:
        if self.graph is not None:
            self.graph.watch_types(report)

    def remote(self, key: str) -> bool:
        """Whether a session elsewhere subscribes to `key` (of a publisher declared here)."""
        outlet = self.outlets.get(key)
        return outlet is not None and outlet.remote()


class SeqPublisher:
    """A publisher of one key on an open session for what is not a node (`hil conformance`, the bench's
    load, tests): it numbers its samples and attaches the wire's attachment, on the wall clock."""

    def __init__(self, session: zenoh.Session, key: str, typename: str | None, node: str | None = None) -> None:
        from hil.codec import codec

        self.key = key
        self.seq = 0
        self._codec = codec(typename) if typename is not None else None
        self._outlet = ZenohEdge(session).outlet(key, node)

    def put(self, msg: object, command_seq: int = -1, at_ns: int | None = None) -> None:
        if self._codec is None:
            raise TypeError(f"the publisher of {self.key} takes raw payloads only")
        self.put_raw(self._codec.encode(msg), command_seq, at_ns)

    def put_raw(self, payload: bytes, command_seq: int = -1, at_ns: int | None = None) -> None:
        import time

        self._outlet.put(
            payload, self._outlet.attach(self.seq, command_seq, time.time_ns() if at_ns is None else at_ns)
        )
        self.seq += 1

    def matched(self) -> bool:
        """Whether a session elsewhere subscribes to the key."""
        return self._outlet.remote()
