"""A session's ROS 2 graph entities (`RosGraph`): the tokens of its node, publishers and subscriptions, and
the types other nodes publish on its topics."""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import zenoh

from hil.rmw.names import (
    ADMIN_SPACE,
    OWNERS,
    SERVICE_SUBSCRIPTIONS,
    TRANSIENT_LOCAL,
    RosNames,
    dds_type_name,
    parse_data_key,
    ros_type_name,
)
from hil.rmw.tokens import LATCHED_QOS, STREAM_QOS, Entity, EntityKind

__all__ = ["RosGraph", "close_graph", "graph_of", "open_graph"]


class RosGraph:
    """One session's part of the ROS 2 graph: a node per service, and the tokens of its endpoints. Each
    token lives as long as this object, or until its entity is undeclared."""

    def __init__(self, session: zenoh.Session, names: RosNames) -> None:
        self.session, self.names = session, names
        self.zid = str(session.zid())
        self._ids = itertools.count()
        self._lock = threading.Lock()
        self._nodes: dict[str, Entity] = {}
        self._tokens: list[Any] = []
        self._subscribed: dict[str, tuple[str, str, str]] = {}
        """Data key -> (topic, type, hash) of each subscription declared."""
        self._reports: list[Callable[[str, str], None]] = []
        self._watch: Any = None
        self._publishers: list[Entity] = []
        """Every publisher the graph has shown, once types are watched."""
        self._role_of = {key: role for role, key in names.keys_by_role().items()}

    def node(self, name: str) -> Entity:
        """The node of service `name`, declared once (`NN`), with its subscriptions (`MS`)."""
        with self._lock:
            node = self._nodes.get(name)
            if node is not None:
                return node
            nid = str(next(self._ids))
            node = Entity(self.names.domain, self.zid, nid, nid, EntityKind.NODE, self.names.namespace, name)
            self._nodes[name] = node
            self._declare(node)
        for role in SERVICE_SUBSCRIPTIONS.get(name, ()):
            self.endpoint(EntityKind.SUBSCRIPTION, name, self.names.key(role))
        return node

    def endpoint(self, kind: str, node_name: str | None, key: str) -> Entity:
        """Declare a publisher or subscription of `node_name` (default: the service that owns the key's
        role) on data key `key`; its entity, with its gid."""
        role = self._role_of.get(key)
        parsed = parse_data_key(key)
        if parsed is None:
            raise ValueError(f"{key} is not an rmw_zenoh data key")
        _, topic, typename, hash_ = parsed
        owner = node_name or OWNERS.get(role or "", "hil")
        node = self.node(owner)
        latched = role in TRANSIENT_LOCAL
        qos = LATCHED_QOS if latched else STREAM_QOS
        with self._lock:
            entity = replace(
                node, id=str(next(self._ids)), kind=kind, topic=topic,
                type=dds_type_name(typename), type_hash=hash_, qos=qos,
            )  # fmt: skip
            self._declare(entity)
            if kind == EntityKind.SUBSCRIPTION:
                self._subscribed[key] = (topic, typename, hash_)
            seen = list(self._publishers)
        if kind == EntityKind.SUBSCRIPTION:  # against the publishers already known
            self._compare(seen, [(key, (topic, typename, hash_))])
        return entity

    def watch_types(self, report: Callable[[str, str], None]) -> None:
        """Call `report(key, reason)` once for each publisher the graph shows on a topic this session's
        nodes subscribe to, with another type or hash than theirs (a node built against another distro):
        such samples never reach an exact subscription, so without this nothing would say why none come."""
        with self._lock:
            self._reports.append(report)
            if self._watch is not None:
                return
            self._watch = self.session.liveliness().declare_subscriber(
                f"{ADMIN_SPACE}/{self.names.domain}/**", self._on_token, history=True
            )

    def _on_token(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            entity = Entity.parse(str(sample.key_expr))
        except ValueError:
            return
        if entity.kind == EntityKind.PUBLISHER and entity.topic is not None:
            with self._lock:
                self._publishers.append(entity)
                subscribed = list(self._subscribed.items())
            self._compare([entity], subscribed)

    def _compare(self, publishers: list[Entity], subscribed: list[tuple[str, tuple[str, str, str]]]) -> None:
        for entity in publishers:
            theirs = (ros_type_name(entity.type or "") or entity.type, entity.type_hash)
            for key, (topic, typename, hash_) in subscribed:
                if topic == entity.topic and (typename, hash_) != theirs:
                    reason = f"{topic}: {entity.node_name} publishes {theirs[0]} {theirs[1]}"
                    reason += f", expected {typename} {hash_}"
                    for report in list(self._reports):
                        report(key, reason)

    def latched(self, key: str) -> bool:
        return self._role_of.get(key) in TRANSIENT_LOCAL

    def _declare(self, entity: Entity) -> None:
        self._tokens.append(self.session.liveliness().declare_token(entity.keyexpr))

    def close(self) -> None:
        if self._watch is not None:
            self._watch.undeclare()
            self._watch = None
        for token in self._tokens:
            try:
                token.undeclare()
            except zenoh.ZError:
                pass
        self._tokens.clear()


_graphs: dict[int, RosGraph] = {}


_graphs_lock = threading.Lock()


def open_graph(session: zenoh.Session, names: RosNames) -> RosGraph:
    graph = RosGraph(session, names)
    with _graphs_lock:
        _graphs[id(session)] = graph
    return graph


def close_graph(session: zenoh.Session) -> None:
    with _graphs_lock:
        graph = _graphs.pop(id(session), None)
    if graph is not None:
        graph.close()


def graph_of(session: zenoh.Session) -> RosGraph | None:
    """The ROS 2 graph of a session on the rmw_zenoh wire; None on the hil wire."""
    return _graphs.get(id(session))
