"""A ROS 2 node as rmw_zenoh makes one: the tests' stand-in for a ROS 2 driver, sensor or tool.

Written from rmw_zenoh's sources (ros2/rmw_zenoh, `rmw_zenoh_cpp/src/detail/`), not from the product's
encoders, so that the two are checked against each other:
- liveliness_utils.cpp: `TopicInfo` (the data key `<domain>/<topic, slashes stripped>/<type>/<hash>`),
  `Entity` (the token `@ros2_lv/<domain>/<zid>/<nid>/<id>/<NN|MP|MS>/<enclave>/<ns>/<name>` and, for a
  topic's endpoints, `/<topic>/<type>/<hash>/<qos>`, with `/` written `%`), `qos_to_keyexpr`, and the
  gid: XXH3-128 of the token, its low then high 64 bits copied out little-endian;
- attachment_helpers.cpp: `AttachmentData::serialize_to_zbytes`, a zenoh::ext::Serializer of int64
  sequence number, int64 source timestamp and std::array<uint8_t, 16> gid; zenoh-ext writes an int64
  as 8 little-endian bytes and a std::array as a sequence (its LEB128 length, then each uint8);
  releases before 0.2.4 (Jazzy) and 0.6.0 (Rolling) wrote a name before each field, a string as zenoh-ext
  writes one (its LEB128 length, then its bytes): `ze_serializer_serialize_str(serializer,
  "sequence_number")`, the int64, "source_timestamp", the int64, "source_gid", the 16 bytes as a buffer;
- rmw_publisher_data.cpp: sequence numbers from 1, the source timestamp the system time in ns, a
  transient-local publisher an advanced publisher with a cache of its depth and publisher detection;
- qos.cpp: the defaults a token leaves out (reliable, volatile, keep last 42).
"""

from __future__ import annotations

import itertools
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import xxhash
import zenoh
import zenoh.ext
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from schemas import msg_files

STORE = get_typestore(Stores.ROS2_JAZZY)
STORE.register({k: v for name, text in msg_files().items() for k, v in get_types_from_msg(text, name).items()})

VOLATILE_QOS = "::,10:,:,:,,"
"""rclpy's default profile (depth 10) as a token writes it."""
LATCHED_QOS = ":1:,1:,:,:,,"
"""Transient local, depth 1 (robot_state_publisher's robot_description and tf_static)."""


def dds(typename: str) -> str:
    package, kind, name = typename.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def topic_key(domain: int, topic: str, typename: str, type_hash: str | None = None) -> str:
    stripped = topic[1:] if topic.startswith("/") else topic
    return f"{domain}/{stripped}/{dds(typename)}/{type_hash or STORE.hash_rihs01(typename)}"


def gid_of(token: str) -> bytes:
    h = xxhash.xxh3_128_intdigest(token.encode())
    return struct.pack("<QQ", h & 0xFFFFFFFFFFFFFFFF, h >> 64)


def attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    return struct.pack("<qqB", seq, stamp_ns, 16) + gid


def named_attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """The attachment of rmw_zenoh 0.2.0-0.2.3 and 0.3.0-0.5.0: each field after its name."""
    return (
        b"\x0fsequence_number" + struct.pack("<q", seq)
        + b"\x10source_timestamp" + struct.pack("<q", stamp_ns)
        + b"\x0asource_gid" + bytes([len(gid)]) + gid
    )  # fmt: skip


def read_attachment(data: bytes) -> tuple[int, int, bytes]:
    assert len(data) == 33 and data[16] == 16, data.hex()
    seq, stamp = struct.unpack_from("<qq", data)
    return seq, stamp, data[17:]


@dataclass
class Received:
    key: str
    payload: bytes
    attachment: bytes | None
    at_ns: int


@dataclass
class Subscription:
    typename: str
    samples: list[Received] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    handle: Any = None

    def __call__(self, sample: zenoh.Sample) -> None:
        att = sample.attachment
        received = Received(
            str(sample.key_expr), sample.payload.to_bytes(), att.to_bytes() if att else None, time.time_ns()
        )
        with self.lock:
            self.samples.append(received)

    def messages(self) -> list[Any]:
        with self.lock:
            return [STORE.deserialize_cdr(r.payload, self.typename) for r in self.samples]

    def wait(self, count: int = 1, timeout_s: float = 10.0) -> list[Received]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.samples) >= count:
                    return list(self.samples)
            time.sleep(0.02)
        raise AssertionError(f"{len(self.samples)} of {count} samples of {self.typename} came")


class Publisher:
    def __init__(self, node: Ros2Node, topic: str, typename: str, qos: str, type_hash: str | None) -> None:
        self.typename = typename
        self.key = topic_key(node.domain, topic, typename, type_hash)
        self.token = node.token("MP", topic, typename, qos, type_hash)
        self.gid = gid_of(self.token)
        self.seq = 1
        if qos == LATCHED_QOS:
            self._pub: Any = zenoh.ext.declare_advanced_publisher(
                node.session,
                self.key,
                cache=zenoh.ext.CacheConfig(1),
                publisher_detection=True,  # reliable + transient local: sample miss detection, heartbeat 500 ms
                sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=0.5),
            )
        else:
            self._pub = node.session.declare_publisher(self.key)
        self._token = node.session.liveliness().declare_token(self.token)

    def publish(self, msg: Any) -> None:
        self.publish_raw(bytes(STORE.serialize_cdr(msg, self.typename)))

    def publish_raw(self, payload: bytes, attach: bytes | str | None = "auto") -> None:
        if attach == "auto":
            attach = attachment(self.seq, time.time_ns(), self.gid)
            self.seq += 1
        assert not isinstance(attach, str)
        if attach is None:
            self._pub.put(payload)
        else:
            self._pub.put(payload, attachment=attach)


class Ros2Node:
    """One node of a ROS 2 process on rmw_zenoh: its NN token, and its publishers and subscriptions."""

    def __init__(self, session: zenoh.Session, name: str, namespace: str = "/", domain: int = 0) -> None:
        self.session, self.name, self.namespace, self.domain = session, name, namespace, domain
        self._ids = itertools.count()
        self.nid = str(next(self._ids))
        self._id = self.nid
        self._tokens = [session.liveliness().declare_token(self._prefix("NN"))]
        self.subscriptions: list[Subscription] = []

    def _prefix(self, kind: str) -> str:
        zid = str(self.session.zid())
        ns = self.namespace.replace("/", "%")
        return f"@ros2_lv/{self.domain}/{zid}/{self.nid}/{self._id}/{kind}/%/{ns}/{self.name}"

    def token(self, kind: str, topic: str, typename: str, qos: str, type_hash: str | None = None) -> str:
        self._id = str(next(self._ids))
        hash_ = type_hash or STORE.hash_rihs01(typename)
        return f"{self._prefix(kind)}/{topic.replace('/', '%')}/{dds(typename)}/{hash_}/{qos}"

    def publisher(self, topic: str, typename: str, qos: str = VOLATILE_QOS, type_hash: str | None = None) -> Publisher:
        return Publisher(self, topic, typename, qos, type_hash)

    def subscribe(self, topic: str, typename: str, qos: str = VOLATILE_QOS) -> Subscription:
        sub = Subscription(typename)
        key = topic_key(self.domain, topic, typename)
        if qos == LATCHED_QOS:  # late joiners get the history of the publishers' caches
            history = zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1)
            sub.handle = zenoh.ext.declare_advanced_subscriber(self.session, key, sub, history=history)
        else:
            sub.handle = self.session.declare_subscriber(key, sub)
        self._tokens.append(self.session.liveliness().declare_token(self.token("MS", topic, typename, qos)))
        self.subscriptions.append(sub)
        return sub

    def close(self) -> None:
        for token in self._tokens:
            token.undeclare()
        self._tokens.clear()
