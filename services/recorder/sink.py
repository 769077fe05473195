"""Writing bus samples into MCAP, free of Zenoh: one channel per key with its ROS 2 schema, raw CDR bytes."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO, Final

from mcap.writer import CompressionType, Writer

import hil
from hil.channels import MESSAGE_ENCODING, SCHEMA_ENCODING, channel_spec
from hil.codec import header_stamp_ns, store_of
from hil.keys import TOPICS, Keys

__all__ = ["RECORDED_METADATA", "KeyStats", "McapSink"]

PROFILE: Final = "ros2"
RECORDED_METADATA: Final = "hil_recorded"
"""Metadata record of messages recorded and published per key."""
CHUNK_SIZE: Final = 256 * 1024
"""Bytes of messages a chunk holds before it is compressed and written: what a crash can lose, about
a quarter of a second of one arm at full rate."""


def _has_header(typename: str) -> bool:
    """Whether the type's first field is a std_msgs/Header, so its stamp opens the CDR payload."""
    _, fields = store_of(typename).fielddefs[typename]
    return bool(fields) and fields[0][1][1] == "std_msgs/msg/Header"


RESTART_SEQ = 1000
"""A sequence number below this, after higher ones, is a restarted publisher (its first second at 1 kHz)."""
REORDER_WINDOW = 100
"""A number at most this far behind the highest one is a duplicate or a late sample, not a restart."""


def _fields(encoded: str) -> dict[str, str]:
    return dict(item.split("=", 1) for item in encoded.split() if "=" in item)


@dataclass
class KeyStats:
    """Messages recorded on one key and the gaps in its publisher's sequence numbers.

    A number seen late (a link that reorders or delays) fills its gap; one seen again (a link that
    duplicates) is recorded but not counted as published. A small number well behind the highest one
    is a restarted publisher: its numbers start a new run, added to the earlier ones.
    """

    count: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    gaps: int = 0
    restarts: int = 0
    _earlier: int = 0
    """Samples published by the publisher's earlier lives, before its last restart."""
    _missing: set[int] = field(default_factory=set, repr=False)
    """Numbers of the gaps within `REORDER_WINDOW` of the highest one, that a late sample may fill."""

    @property
    def published(self) -> int | None:
        """Samples the publisher sent while recording, from its sequence numbers."""
        if self.first_seq is None or self.last_seq is None:
            return None
        return self._earlier + self.last_seq - self.first_seq + 1

    def encode(self) -> str:
        text = f"recorded={self.count} published={self.published if self.published is not None else '?'}"
        return text + (f" restarts={self.restarts}" if self.restarts else "")

    @staticmethod
    def published_of(encoded: str) -> int | None:
        """`published` back from `encode`'s text."""
        value = _fields(encoded).get("published", "?")
        return int(value) if value.isdigit() else None

    @staticmethod
    def restarts_of(encoded: str) -> int:
        """`restarts` back from `encode`'s text."""
        value = _fields(encoded).get("restarts", "0")
        return int(value) if value.isdigit() else 0

    def add_missed(self, seq: int) -> None:
        """A sample of the publisher's present life that another recorder kept and this count missed
        (a standby's, joined after the recorder it took over from): it fills its gap, or moves the first
        number back, never starts a new life."""
        if self.first_seq is None or self.last_seq is None or seq > self.last_seq:
            self.add(seq)
            return
        self.count += 1
        if seq in self._missing:
            self._missing.discard(seq)
            self.gaps -= 1
        elif seq < self.first_seq:
            self.gaps += self.first_seq - seq - 1  # the numbers between it and the first seen are lost
            self.first_seq = seq

    def add(self, seq: int | None) -> None:
        self.count += 1
        if seq is None:
            return
        last = self.last_seq
        if self.first_seq is not None and last is not None and seq <= last:
            if seq in self._missing:  # late, not lost
                self._missing.discard(seq)
                self.gaps -= 1
                return
            if last - seq <= REORDER_WINDOW or seq >= RESTART_SEQ:
                return  # a duplicate, or later than any gap still tracked
            # numbers start again: a new life, whose first samples (before this recorder was known to it)
            # count as published and missed
            self.restarts += 1
            self._earlier += last - self.first_seq + 1
            self.first_seq, self.last_seq, last = 0, -1, -1
            self._missing.clear()
        if last is not None and seq > last + 1:
            self.gaps += seq - last - 1
            self._missing.update(range(max(last + 1, seq - REORDER_WINDOW), seq))
            self._missing = {n for n in self._missing if n >= seq - REORDER_WINDOW}
        if self.first_seq is None:
            self.first_seq = seq
        self.last_seq = seq if last is None else max(seq, last)


@dataclass
class McapSink:
    """An MCAP writer for the samples of one arm's keys; `close` writes the summary and indexes."""

    stream: IO[bytes]
    keys: Keys
    metadata: dict[str, str] = field(default_factory=dict)
    stats: dict[str, KeyStats] = field(default_factory=dict)
    include: Callable[[str], bool] = lambda key: True
    """Whether a key is recorded (the recorder's filters)."""

    def __post_init__(self) -> None:
        self._writer = Writer(self.stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=f"baornn-hil/{hil.__version__}")
        self._writer.add_metadata("hil_run", {"project_version": hil.__version__, **self.metadata})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, bool, KeyStats]] = {}
        """Bus key -> (channel id, whether its payload opens with a header, its counts)."""
        for topic in TOPICS:  # every key of the contract recorded has its channel, even one that stays silent
            if self.include(self.keys.of(topic.role)):
                self._channel(self.keys.of(topic.role))

    def _channel(self, key: str) -> tuple[int, bool, KeyStats]:
        spec = channel_spec(self.keys, key)  # on the rmw_zenoh wire, the ROS 2 topic rather than its data key
        typename = spec.typename
        if typename is None:
            schema_id, stamped = 0, False  # outside the contract: kept, but without a schema
        else:
            if typename not in self._schemas:
                self._schemas[typename] = self._writer.register_schema(typename, SCHEMA_ENCODING, spec.schema)
            schema_id, stamped = self._schemas[typename], _has_header(typename)
        stats = self.stats[spec.topic[1:]] = KeyStats()  # counted by the name the recording gives the key
        channel = (self._writer.register_channel(spec.topic, MESSAGE_ENCODING, schema_id), stamped, stats)
        self._channels[key] = channel
        return channel

    def write(self, key: str, log_time_ns: int, payload: bytes, seq: int | None) -> None:
        channel_id, stamped, stats = self._channels.get(key) or self._channel(key)
        publish_time = (header_stamp_ns(payload) if stamped else None) or log_time_ns
        self._writer.add_message(
            channel_id, log_time=log_time_ns, data=payload, publish_time=publish_time, sequence=max(seq or 0, 0)
        )
        stats.add(seq)

    def close(self) -> None:
        """The per-key counts as the metadata record `hil_recorded`, then the summary and indexes."""
        self._writer.add_metadata(RECORDED_METADATA, {k: s.encode() for k, s in sorted(self.stats.items()) if s.count})
        self._writer.finish()  # type: ignore[no-untyped-call]
