"""Repairing recordings: every complete chunk of a recording whose writer died before finishing it, into a new,
indexed file; and `join`, the segments of a recorder restarted during a run, into one recording."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import BinaryIO

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

import hil
from hil.errors import ConfigError, RecordingError
from services.recorder.sink import RECORDED_METADATA, KeyStats

__all__ = ["SEGMENTS_METADATA", "Recovered", "join", "recover", "segment_path"]

Admit = Callable[[str, Message], bool]
"""Whether a message read (on its topic) is copied."""
SEGMENTS_METADATA = "hil_segments"
"""Metadata record of a joined recording: its segment files, in order."""


def segment_path(record: Path, n: int) -> Path:
    """Where the recorder's n-th life writes (n = 0: the recording itself)."""
    return record if n == 0 else record.with_name(f"{record.stem}.{n}{record.suffix}")


class Recovered:
    """What a recovery kept, and why it stopped reading."""

    def __init__(self) -> None:
        self.messages = 0
        self.channels = 0
        self.stopped_by: str | None = None
        """None if the file ended cleanly (with its summary and footer)."""
        self.metadata_seen: set[str] = set()
        self.duplicates = 0
        """Messages left out of a join as already in the segment before."""
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[str, int] = {}

    def schema(self, writer: Writer, record: Schema) -> int:
        """The writer's id of a schema, registered once across the files copied."""
        key = (record.name, record.encoding, record.data)
        if key not in self._schemas:
            self._schemas[key] = writer.register_schema(record.name, record.encoding, record.data)
        return self._schemas[key]

    def channel(self, writer: Writer, record: Channel, schema_id: int) -> int:
        """The writer's id of a channel, one per topic across the files copied."""
        if record.topic not in self._channels:
            self._channels[record.topic] = writer.register_channel(
                record.topic, record.message_encoding, schema_id, record.metadata
            )
            self.channels += 1
        return self._channels[record.topic]


def _copy(src: BinaryIO, writer: Writer, result: Recovered, admit: Admit | None = None) -> None:
    """Every record read sequentially from `src` until the first incomplete one, into `writer`. With
    `admit`, only the messages it admits, and metadata records only the first time they are seen."""
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    topics: dict[int, str] = {}
    try:
        for record in StreamReader(src, validate_crcs=True).records:
            if isinstance(record, Schema):
                schemas[record.id] = result.schema(writer, record)
            elif isinstance(record, Channel):
                channels[record.id] = result.channel(writer, record, schemas.get(record.schema_id, 0))
                topics[record.id] = record.topic
            elif isinstance(record, Message) and record.channel_id in channels:
                if admit is not None and not admit(topics[record.channel_id], record):
                    continue
                writer.add_message(
                    channels[record.channel_id],
                    log_time=record.log_time,
                    data=record.data,
                    publish_time=record.publish_time,
                    sequence=record.sequence,
                )
                result.messages += 1
            elif isinstance(record, Metadata):
                if admit is None or record.name not in result.metadata_seen:
                    writer.add_metadata(record.name, record.metadata)
                    result.metadata_seen.add(record.name)
    except Exception as exc:  # any malformed or missing byte ends the readable part
        result.stopped_by = f"{type(exc).__name__}: {exc}"[:200]


def _writer(dst: BinaryIO, how: str) -> Writer:
    writer = Writer(dst, compression=CompressionType.ZSTD)
    writer.start(profile="ros2", library=f"baornn-hil/{hil.__version__} ({how})")
    return writer


def recover(broken: Path, fixed: Path, force: bool = False) -> Recovered:
    """Copy every record read sequentially from `broken`, until the first incomplete one, into `fixed`."""
    if not broken.is_file():
        raise RecordingError(f"{broken}: no such file")
    if fixed.exists() and not force:
        raise ConfigError("fixed", f"{fixed} exists; pass --force to overwrite it")
    if fixed.resolve() == broken.resolve():
        raise ConfigError("fixed", "must not be the broken file itself")
    result = Recovered()
    with open(broken, "rb") as src, open(fixed, "wb") as dst:
        writer = _writer(dst, "recovered")
        _copy(src, writer, result)
        writer.finish()  # type: ignore[no-untyped-call]
    if result.messages == 0 and result.channels == 0:
        fixed.unlink()
        raise RecordingError(f"{broken}: nothing recoverable ({result.stopped_by or 'no records'})")
    return result


OVERLAP_NS = 10_000_000_000
"""How far back from its end a segment is compared with the next: more than a standby recorder holds."""


def join(segments: Sequence[Path], out: Path) -> Recovered:
    """One recording from the files a restarted recorder wrote in turn (each read to its last complete
    record): the first's run metadata, every message once (a standby that took over starts with what it
    held, which the segment before may have written), and the per-key counts taken anew from the
    publishers' sequence numbers, so what was published while no recorder ran counts as lost."""
    result = Recovered()
    stats: dict[str, KeyStats] = {}
    unnumbered: dict[str, bool] = {}
    earlier: set[tuple[str, int, int]] = set()  # the end of the segment before
    earlier_end = latest = -1  # the log times the segment before and this one reached
    recent: deque[tuple[int, tuple[str, int, int]]] = deque()

    def admit(topic: str, message: Message) -> bool:
        nonlocal latest
        identity = (topic, message.sequence, hash(message.data))
        if identity in earlier:
            result.duplicates += 1
            return False
        recent.append((message.log_time, identity))
        while recent[0][0] < message.log_time - OVERLAP_NS:
            recent.popleft()
        latest = max(latest, message.log_time)
        key = topic[1:]
        counted = stats.setdefault(key, KeyStats())
        if message.log_time <= earlier_end:  # held by a standby from before it took over: one the recorder missed
            counted.add_missed(message.sequence)
        else:
            counted.add(message.sequence)
        unnumbered[key] = unnumbered.get(key, True) and message.sequence == 0
        return True

    result.metadata_seen.add(RECORDED_METADATA)  # written below, from every segment's messages
    with open(out, "xb") as dst:
        writer = _writer(dst, "joined")
        for segment in segments:
            latest = -1
            with open(segment, "rb") as src:
                _copy(src, writer, result, admit)
            earlier = {identity for _, identity in recent}
            earlier_end = latest
            recent.clear()
        recorded = {
            key: (s.encode() if not (unnumbered[key] and s.count > 1) else f"recorded={s.count} published=?")
            for key, s in sorted(stats.items())
        }
        writer.add_metadata(RECORDED_METADATA, recorded)
        writer.add_metadata(SEGMENTS_METADATA, {str(i): p.name for i, p in enumerate(segments)})
        writer.finish()  # type: ignore[no-untyped-call]
    return result
