"""The graph's liveliness tokens as rmw_zenoh writes them (liveliness_utils.cpp, qos.cpp): QoS, entities
and their gids."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Final

import xxhash

from hil.rmw.names import ADMIN_SPACE, demangle, mangle

__all__ = ["GID_SIZE", "LATCHED_QOS", "STREAM_QOS", "Entity", "EntityKind", "Qos", "entities"]


GID_SIZE: Final = 16
"""RMW_GID_STORAGE_SIZE."""


class EntityKind:
    """The entity field of a liveliness token."""

    NODE: Final = "NN"
    PUBLISHER: Final = "MP"
    SUBSCRIPTION: Final = "MS"
    SERVICE: Final = "SS"
    CLIENT: Final = "SC"
    ALL: Final = ("NN", "MP", "MS", "SS", "SC")


# rmw's QoS enums (rmw/types.h) and rmw_zenoh's defaults (qos.cpp), which a token leaves empty.
RELIABLE, BEST_EFFORT = 1, 2


TRANSIENT_LOCAL_DURABILITY, VOLATILE = 1, 2


KEEP_LAST, KEEP_ALL = 1, 2


AUTOMATIC = 1


INFINITE: Final = (9223372036, 854775807)
"""RMW_DURATION_INFINITE as (s, ns)."""


@dataclass(frozen=True)
class Qos:
    """A QoS profile as a liveliness token carries it."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 42
    deadline: tuple[int, int] = INFINITE
    lifespan: tuple[int, int] = INFINITE
    liveliness: int = AUTOMATIC
    lease: tuple[int, int] = INFINITE

    def to_keyexpr(self) -> str:
        d = _DEFAULT_QOS

        def f(value: object, default: object) -> str:
            return "" if value == default else str(value)

        return ":".join(
            (
                f(self.reliability, d.reliability),
                f(self.durability, d.durability),
                f"{f(self.history, d.history)},{f(self.depth, d.depth)}",
                f"{f(self.deadline[0], d.deadline[0])},{f(self.deadline[1], d.deadline[1])}",
                f"{f(self.lifespan[0], d.lifespan[0])},{f(self.lifespan[1], d.lifespan[1])}",
                f"{f(self.liveliness, d.liveliness)},{f(self.lease[0], d.lease[0])},{f(self.lease[1], d.lease[1])}",
            )
        )

    @classmethod
    def from_keyexpr(cls, text: str) -> Qos:
        """The profile of a token's QoS field; ValueError if it is not one."""
        parts = text.split(":")
        if len(parts) < 6:
            raise ValueError(f"QoS {text!r} has {len(parts)} of 6 fields")
        history, deadline, lifespan, liveliness = (p.split(",") for p in parts[2:6])
        if len(history) < 2 or len(deadline) < 2 or len(lifespan) < 2 or len(liveliness) < 3:
            raise ValueError(f"QoS {text!r} has a field with too few parts")
        d = _DEFAULT_QOS

        def n(value: str, default: int) -> int:
            if not value:
                return default
            if not value.isdigit():
                raise ValueError(f"QoS {text!r}: {value!r} is not a number")
            return int(value)

        return cls(
            n(parts[0], d.reliability),
            n(parts[1], d.durability),
            n(history[0], d.history),
            n(history[1], d.depth),
            (n(deadline[0], d.deadline[0]), n(deadline[1], d.deadline[1])),
            (n(lifespan[0], d.lifespan[0]), n(lifespan[1], d.lifespan[1])),
            n(liveliness[0], d.liveliness),
            (n(liveliness[1], d.lease[0]), n(liveliness[2], d.lease[1])),
        )

    def describe(self) -> str:
        reliability = {RELIABLE: "reliable", BEST_EFFORT: "best_effort"}.get(self.reliability, str(self.reliability))
        durability = {TRANSIENT_LOCAL_DURABILITY: "transient_local", VOLATILE: "volatile"}.get(
            self.durability, str(self.durability)
        )
        history = f"keep_last {self.depth}" if self.history == KEEP_LAST else "keep_all"
        return f"{reliability}, {durability}, {history}"


_DEFAULT_QOS: Final = Qos()


STREAM_QOS: Final = Qos(depth=10)


LATCHED_QOS: Final = Qos(durability=TRANSIENT_LOCAL_DURABILITY, depth=1)


@dataclass(frozen=True)
class Entity:
    """One liveliness token of rmw_zenoh's graph: a node, or a node's publisher or subscription."""

    domain: int
    zid: str
    nid: str
    id: str
    kind: str
    namespace: str
    node: str
    enclave: str = "/"
    topic: str | None = None
    type: str | None = None
    """The DDS type name (`std_msgs::msg::dds_::String_`)."""
    type_hash: str | None = None
    qos: Qos | None = None

    @property
    def keyexpr(self) -> str:
        parts = [ADMIN_SPACE, str(self.domain), self.zid, self.nid, self.id, self.kind]
        parts += [mangle(self.enclave), mangle(self.namespace), mangle(self.node)]
        if self.topic is not None:
            assert self.type is not None and self.type_hash is not None and self.qos is not None
            parts += [mangle(self.topic), mangle(self.type), mangle(self.type_hash), self.qos.to_keyexpr()]
        return "/".join(parts)

    @property
    def gid(self) -> bytes:
        """The entity's 16-byte gid: XXH3-128 of its token, low then high 64 bits, little-endian."""
        h = xxhash.xxh3_128_intdigest(self.keyexpr.encode())
        return (h & (2**64 - 1)).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")

    @property
    def node_name(self) -> str:
        """The node's fully qualified name (`/ns/name`)."""
        return self.namespace.rstrip("/") + "/" + self.node

    @classmethod
    def parse(cls, keyexpr: str) -> Entity:
        """The entity of a token; ValueError naming what is wrong (as rmw_zenoh's graph cache refuses it)."""
        parts = keyexpr.split("/")
        if len(parts) < 9:
            raise ValueError(f"token has {len(parts)} of at least 9 parts")
        if not all(parts):
            raise ValueError("token has an empty part")
        if parts[0] != ADMIN_SPACE:
            raise ValueError(f"token is not under {ADMIN_SPACE}")
        if parts[5] not in EntityKind.ALL:
            raise ValueError(f"unknown entity {parts[5]!r}")
        if not parts[1].isdigit():
            raise ValueError(f"domain {parts[1]!r} is not a number")
        entity = cls(
            int(parts[1]),
            parts[2],
            parts[3],
            parts[4],
            parts[5],
            demangle(parts[7]),
            demangle(parts[8]),
            demangle(parts[6]),
        )
        if entity.kind == EntityKind.NODE:
            return entity
        if len(parts) < 13:
            raise ValueError(f"{entity.kind} token without topic, type, hash and QoS")
        return replace(
            entity,
            topic=demangle(parts[9]),
            type=demangle(parts[10]),
            type_hash=demangle(parts[11]),
            qos=Qos.from_keyexpr(parts[12]),
        )


def entities(keyexprs: Iterable[str]) -> tuple[list[Entity], list[tuple[str, str]]]:
    """The entities of tokens, and (token, reason) for each that is not one."""
    good: list[Entity] = []
    bad: list[tuple[str, str]] = []
    for key in keyexprs:
        try:
            good.append(Entity.parse(key))
        except ValueError as exc:
            bad.append((key, str(exc)))
    return good, bad
