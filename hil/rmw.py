"""rmw_zenoh's wire protocol: what ROS 2's Zenoh middleware puts on the bus, so ROS 2 nodes and the
services share one bus with no bridge.

Read from rmw_zenoh's sources (`rmw_zenoh_cpp/src/detail/`):
- a topic's data key is `<domain>/<topic without its leading slash>/<DDS type name>/<type hash>`
  (`TopicInfo`, liveliness_utils.cpp), the hash RIHS01 of the message definition (REP-2011);
- every sample carries an attachment of (sequence number, source timestamp in ns since the epoch,
  16-byte publisher gid) in zenoh-ext's serialization (attachment_helpers.cpp); sequence numbers
  count from 1 per publisher;
- the graph is a set of liveliness tokens, one per node (`NN`), publisher (`MP`) and subscription
  (`MS`), under `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node>`,
  then `/<topic>/<type>/<hash>/<qos>` for a topic's endpoints; a `/` inside a field is written `%`
  and the QoS is colon-separated with the defaults left empty (liveliness_utils.cpp, qos.cpp);
- an entity's gid is XXH3-128 of its token, low 64 bits then high 64 bits, little-endian;
- a transient-local publisher is an advanced publisher with a cache of its depth and publisher
  detection, found by advanced subscribers that query late publishers' history
  (rmw_publisher_data.cpp).
"""

from __future__ import annotations

import functools
import itertools
import re
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final

import xxhash
import zenoh
from zenoh.ext import Int64, z_deserialize, z_serialize

from hil.codec import MsgType, typestore
from hil.errors import ConfigError, FaultCode
from hil.keys import SERVICE_ROLES, Role

__all__ = [
    "ADMIN_SPACE",
    "COMMAND_ARRAY",
    "DEFAULT_COMMAND_CONTROLLER",
    "EXTRA_TOPICS",
    "ROS_TOPICS",
    "SERVICE_SUBSCRIPTIONS",
    "TF_STATIC",
    "TRANSIENT_LOCAL",
    "WIRES",
    "Entity",
    "EntityKind",
    "Qos",
    "RmwAttachment",
    "RosGraph",
    "RosNames",
    "SampleCheck",
    "dds_type_name",
    "graph_of",
    "read_remap",
    "ros_type_name",
    "type_hash",
]

WIRES: Final = ("hil", "rmw_zenoh")
ADMIN_SPACE: Final = "@ros2_lv"
GID_SIZE: Final = 16
"""RMW_GID_STORAGE_SIZE."""

TF_STATIC: Final = "tf_static"
COMMAND_ARRAY: Final = "command_array"
"""Roles that exist on this wire only: the static transforms, and the joint command as a ros2_control
forward_position_controller takes it."""
DEFAULT_COMMAND_CONTROLLER: Final = "forward_position_controller"

ROS_TOPICS: Final[dict[str, tuple[str, str]]] = {
    Role.REFERENCE: ("reference_pose", MsgType.POSE_STAMPED),
    Role.COMMAND: ("joint_command", MsgType.JOINT_STATE),
    Role.JOINTS: ("joint_states", MsgType.JOINT_STATE),
    Role.EE_POSE: ("/vrpn_mocap/iiwa_ee/pose", MsgType.POSE_STAMPED),  # the motion capture's, not the arm's
    Role.TRUTH: ("emulator/true_ee_pose", MsgType.POSE_STAMPED),
    Role.STATUS: ("controller/status", MsgType.CONTROLLER_STATUS),
    Role.FAULTS: ("hil/faults", MsgType.FAULT),
    Role.DESCRIPTION: ("robot_description", MsgType.STRING),
    Role.TF: ("tf", MsgType.TF),
    Role.CLOCK: ("/clock", MsgType.CLOCK),
    Role.DIAGNOSTICS: ("/diagnostics", MsgType.DIAGNOSTICS),
}
"""Each role's ROS 2 topic (relative names resolve under `--ros-namespace`, as a node's do) and type."""
EXTRA_TOPICS: Final[dict[str, tuple[str, str]]] = {
    TF_STATIC: ("tf_static", MsgType.TF),
    COMMAND_ARRAY: (f"{DEFAULT_COMMAND_CONTROLLER}/commands", "std_msgs/msg/Float64MultiArray"),
}
TRANSIENT_LOCAL: Final = frozenset({Role.DESCRIPTION, TF_STATIC})
"""Latched as robot_state_publisher's are: a node that starts late still gets the last one."""

SERVICE_SUBSCRIPTIONS: Final[dict[str, tuple[str, ...]]] = {
    "controller": (Role.REFERENCE, Role.JOINTS, Role.EE_POSE),
    "emulator": (Role.COMMAND, COMMAND_ARRAY),
    "recorder": (*ROS_TOPICS, *EXTRA_TOPICS),
}
"""The topics each service's node subscribes to, for its `MS` tokens."""
_OWNERS: Final = {role: service for service, roles in SERVICE_ROLES.items() for role in roles} | {
    TF_STATIC: "emulator",
    COMMAND_ARRAY: "controller",
}
"""The service whose node publishes each role (faults and diagnostics: the service that reports them)."""


class EntityKind:
    """The entity field of a liveliness token."""

    NODE: Final = "NN"
    PUBLISHER: Final = "MP"
    SUBSCRIPTION: Final = "MS"
    SERVICE: Final = "SS"
    CLIENT: Final = "SC"
    ALL: Final = ("NN", "MP", "MS", "SS", "SC")


def dds_type_name(typename: str) -> str:
    """`sensor_msgs/msg/JointState` -> `sensor_msgs::msg::dds_::JointState_`, as rmw_zenoh names types."""
    package, kind, name = typename.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def ros_type_name(dds: str) -> str | None:
    """The inverse of `dds_type_name`; None for a name not of that form."""
    parts = dds.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_") or not all(parts):
        return None
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


@functools.cache
def type_hash(typename: str) -> str:
    """RIHS01 hash of `typename`'s ROS 2 Jazzy definition (rosbags computes it)."""
    return str(typestore().hash_rihs01(typename))


def mangle(name: str) -> str:
    return name.replace("/", "%")


def demangle(name: str) -> str:
    return name.replace("%", "/")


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


def data_key(domain: int, topic: str, typename: str) -> str:
    """The key expression of `topic`'s samples of `typename`."""
    return f"{domain}/{_strip_slashes(topic)}/{dds_type_name(typename)}/{type_hash(typename)}"


def _strip_slashes(name: str) -> str:
    """As rmw_zenoh's `strip_slashes`: one leading and one trailing slash off."""
    start = 1 if name.startswith("/") else 0
    end = len(name) - 1 if name.endswith("/") and len(name) > 1 else len(name)
    return name[start:end]


def parse_data_key(key: str) -> tuple[int, str, str, str] | None:
    """(domain, topic with its leading slash, ROS type name, hash) of a data key; None for another key."""
    parts = key.split("/")
    if len(parts) < 4 or not parts[0].isdigit() or not parts[-1].startswith("RIHS01_"):
        return None
    typename = ros_type_name(parts[-2])
    if typename is None:
        return None
    return int(parts[0]), "/" + "/".join(parts[1:-2]), typename, parts[-1]


@dataclass(frozen=True, slots=True)
class RmwAttachment:
    """The attachment of every rmw_zenoh sample: (int64 sequence number, int64 source timestamp ns,
    16-byte gid) in zenoh-ext's serialization, the gid as a sequence of 16 uint8 (33 bytes in all)."""

    sequence_number: int
    source_timestamp: int
    source_gid: bytes

    def to_bytes(self) -> bytes:
        return bytes(
            z_serialize((Int64(self.sequence_number), Int64(self.source_timestamp), self.source_gid)).to_bytes()
        )

    @classmethod
    def from_bytes(cls, data: bytes | None) -> RmwAttachment | None:
        """The attachment in `data`; None if there is none or it is not of this layout."""
        if data is None or len(data) != 33:
            return None
        try:
            seq, stamp, gid = z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(data))
        except (zenoh.ext.ZDeserializeError, ValueError, TypeError):
            return None
        if len(gid) != GID_SIZE:
            return None
        return cls(int(seq), int(stamp), bytes(gid))


class SampleCheck:
    """What rmw_zenoh's wire promises of every sample on one topic: its type name and hash, its attachment,
    and sequence numbers that only go up per publisher. `refusal` says which promise a sample breaks."""

    def __init__(self, key: str) -> None:
        self.key = key
        parsed = parse_data_key(key)
        assert parsed is not None, key
        self.topic, self.typename, self.hash = parsed[1:]
        self.pattern = f"{key.rsplit('/', 2)[0]}/*/*"
        """Every type and hash on the topic: subscribed to, so that a sample of another is seen and refused."""
        self._last: dict[bytes, int] = {}

    def refusal(self, key: str, attachment: bytes | None) -> tuple[str, str] | None:
        """(code, one-line reason) if the sample on `key` with `attachment` is to be refused; None if it is good."""
        if key != self.key:
            parsed = parse_data_key(key)
            theirs = f"{parsed[2]} {parsed[3]}" if parsed else key.rsplit("/", 2)[-2]
            return FaultCode.WRONG_TYPE, f"{self.topic}: got {theirs}, expected {self.typename} {self.hash}"
        att = RmwAttachment.from_bytes(attachment)
        if att is None:
            what = "none" if attachment is None else f"{len(attachment)} bytes"
            return FaultCode.BAD_ATTACHMENT, f"{self.topic}: expected rmw_zenoh's 33-byte attachment, got {what}"
        last = self._last.get(att.source_gid)
        self._last[att.source_gid] = att.sequence_number if last is None else max(last, att.sequence_number)
        if last is not None and att.sequence_number <= last:
            gid = att.source_gid.hex()
            return (
                FaultCode.SEQUENCE_BACKWARDS,
                f"{self.topic}: publisher {gid} sent {att.sequence_number} after {last}",
            )
        return None


@dataclass(frozen=True)
class RosNames:
    """Where each role lives on the rmw_zenoh wire: the domain, the nodes' namespace and the remaps."""

    domain: int = 0
    namespace: str = "/"
    remap: tuple[tuple[str, str], ...] = field(default=())
    """(from, to) topic names, as `ros2 run ... --ros-args -r from:=to` takes them."""

    def __post_init__(self) -> None:
        if not 0 <= self.domain <= 232:
            raise ConfigError("ros_domain", f"must be within [0, 232] (ROS_DOMAIN_ID), got {self.domain}")
        if not _valid_name(self.namespace) or not self.namespace.startswith("/"):
            raise ConfigError("ros_namespace", f"must be an absolute ROS 2 namespace like /lbr, got {self.namespace!r}")

    def resolve(self, name: str) -> str:
        """A relative name under the namespace, as a node resolves it."""
        if name.startswith("/"):
            return name
        return self.namespace.rstrip("/") + "/" + name

    def topic(self, role: str) -> str:
        """The ROS 2 topic of `role`, remapped."""
        relative = (ROS_TOPICS | EXTRA_TOPICS)[role][0]
        resolved = self.resolve(relative)
        for source, target in self.remap:
            if self.resolve(source) == resolved:
                return self.resolve(target)
        return resolved

    def typename(self, role: str) -> str:
        return (ROS_TOPICS | EXTRA_TOPICS)[role][1]

    def key(self, role: str) -> str:
        return data_key(self.domain, self.topic(role), self.typename(role))

    def keys_by_role(self) -> dict[str, str]:
        """Every role's data key, those of this wire only (`EXTRA_TOPICS`) included."""
        return {role: self.key(role) for role in (*ROS_TOPICS, *EXTRA_TOPICS)}


_NAME_TOKEN: Final = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _valid_name(name: str) -> bool:
    """A ROS 2 topic or namespace name: `/`-separated tokens of letters, digits and underscores, none
    starting with a digit (`/` alone is the root namespace)."""
    if name == "/":
        return True
    return all(_NAME_TOKEN.fullmatch(part) for part in name.removeprefix("/").split("/"))


def read_remap(path: str) -> tuple[tuple[str, str], ...]:
    """`from:=to` per line (blank lines and `#` comments allowed); ConfigError naming the line."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError("ros_remap", f"cannot read {path}: {exc.strerror}") from None
    rules: list[tuple[str, str]] = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        source, sep, target = line.partition(":=")
        source, target = source.strip(), target.strip()
        if not sep or not _valid_name(source) or not _valid_name(target):
            raise ConfigError("ros_remap", f"{path}:{number}: expected from:=to with ROS 2 topic names, got {line!r}")
        rules.append((source, target))
    return tuple(rules)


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
        owner = node_name or _OWNERS.get(role or "", "hil")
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
