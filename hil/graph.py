"""The ROS 2 graph on the bus, read from rmw_zenoh's liveliness tokens, as `ros2 node list`,
`ros2 topic list -t` and `ros2 topic info -v` show it: the services on the rmw_zenoh wire and any
ROS 2 node alike."""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import zenoh

from hil.bus import BusConfig, open_session
from hil.rmw import ADMIN_SPACE, Entity, EntityKind, entities, ros_type_name

__all__ = ["Graph", "read_graph"]


@dataclass
class Graph:
    """Nodes, and each topic's types and endpoints, of one domain."""

    nodes: list[Entity] = field(default_factory=list)
    publishers: dict[str, list[Entity]] = field(default_factory=lambda: defaultdict(list))
    subscribers: dict[str, list[Entity]] = field(default_factory=lambda: defaultdict(list))
    invalid: list[tuple[str, str]] = field(default_factory=list)

    @classmethod
    def of(cls, tokens: list[str]) -> Graph:
        good, bad = entities(tokens)
        graph = cls(invalid=bad)
        for e in sorted(good, key=lambda e: (e.node_name, e.topic or "", e.kind)):
            if e.kind == EntityKind.NODE:
                graph.nodes.append(e)
            elif e.kind == EntityKind.PUBLISHER and e.topic is not None:
                graph.publishers[e.topic].append(e)
            elif e.kind == EntityKind.SUBSCRIPTION and e.topic is not None:
                graph.subscribers[e.topic].append(e)
        return graph

    @property
    def topics(self) -> list[str]:
        return sorted(set(self.publishers) | set(self.subscribers))

    def types(self, topic: str) -> list[tuple[str, str]]:
        """(ROS type name, hash) pairs the endpoints of `topic` declare: more than one is a mismatch."""
        found = {(_type(e), e.type_hash or "") for e in self.publishers[topic] + self.subscribers[topic]}
        return sorted(found)

    def lines(self) -> list[str]:
        out = [f"nodes ({len(self.nodes)}):"]
        out += [f"  {n.node_name}" for n in self.nodes]
        out.append(f"topics ({len(self.topics)}):")
        for topic in self.topics:
            types = self.types(topic)
            out.append(f"  {topic} [{', '.join(t for t, _ in types)}]")
            for typename, hash_ in types:
                out.append(f"    type {typename} {hash_}")
            for what, ends in (("publishers", self.publishers[topic]), ("subscribers", self.subscribers[topic])):
                qos = ", ".join(f"{e.node_name} ({e.qos.describe() if e.qos else '?'})" for e in ends)
                out.append(f"    {what} ({len(ends)}): {qos}" if ends else f"    {what} (0)")
            if len(types) > 1:
                out.append(f"    WARNING: {len(types)} types on one topic: its endpoints will not exchange samples")
        for token, reason in self.invalid:
            out.append(f"not a valid token ({reason}): {token}")
        return out

    def to_json(self) -> dict[str, Any]:
        def endpoint(e: Entity) -> dict[str, Any]:
            return {"node": e.node_name, "gid": e.gid.hex(), "qos": e.qos.describe() if e.qos else None}

        return {
            "nodes": [n.node_name for n in self.nodes],
            "topics": {
                t: {
                    "types": [{"type": n, "hash": h} for n, h in self.types(t)],
                    "publishers": [endpoint(e) for e in self.publishers[t]],
                    "subscribers": [endpoint(e) for e in self.subscribers[t]],
                }
                for t in self.topics
            },
            "invalid": [{"token": k, "reason": r} for k, r in self.invalid],
        }


def _type(e: Entity) -> str:
    return ros_type_name(e.type or "") or (e.type or "")


def read_graph(bus: BusConfig, wait_s: float) -> Graph:
    """The graph of `bus.ros_domain` as the tokens on the bus say it is."""
    tokens: dict[str, bool] = {}

    def on_token(sample: zenoh.Sample) -> None:
        tokens[str(sample.key_expr)] = sample.kind == zenoh.SampleKind.PUT

    with open_session(bus) as session:
        # the tokens known now and those learnt while the session finds its way around the bus
        _subscriber = session.liveliness().declare_subscriber(
            f"{ADMIN_SPACE}/{bus.ros_domain}/**", on_token, history=True
        )
        time.sleep(wait_s)
        alive = [key for key, put in list(tokens.items()) if put]
    return Graph.of(alive)
