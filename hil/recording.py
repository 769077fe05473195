"""Reading a recording back: messages of chosen keys, decoded with the project's codec."""

from __future__ import annotations

import contextlib
import functools
import gc
import logging
import os
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import get_chunk_data_stream
from mcap.summary import Summary

from hil.codec import FixedLayout, MsgType, codec
from hil.errors import DecodeError, RecordingError
from hil.messages import joint_state_layout, pose_layout
from hil.progress import ProgressBar

__all__ = ["Recorded", "RecordedMessage", "message_counts", "metadata", "read_by_key", "read_messages", "read_summary"]

_log = logging.getLogger("hil.recording")
PROGRESS_EVERY = 4096
"""Messages between two looks at how far through the file the reader is."""


class RecordedMessage:
    """A message read back: its key, log and publish times, its payload as recorded, and `msg`, the
    message decoded. A payload of its key's usual shape (`layout`, a `FixedLayout`) is decoded only when
    `msg` is first asked for; analysis reads the values of many such messages at once instead
    (`FixedLayout.decode_many`)."""

    __slots__ = ("_msg", "_typename", "data", "key", "layout", "log_time_ns", "publish_time_ns")

    def __init__(
        self,
        key: str,
        log_time_ns: int,
        publish_time_ns: int,
        msg: Any = None,
        *,
        data: bytes = b"",
        layout: FixedLayout | None = None,
        typename: str = "",
    ) -> None:
        self.key, self.log_time_ns, self.publish_time_ns = key, log_time_ns, publish_time_ns
        self.data, self.layout = data, layout
        self._msg, self._typename = msg, typename

    @property
    def msg(self) -> Any:
        if self._msg is None:  # the layout matched: the codec cannot fail on it
            self._msg = codec(self._typename).decode(self.data, self.key)
        return self._msg

    def __repr__(self) -> str:
        return f"RecordedMessage({self.key!r}, {self.log_time_ns}, {self.publish_time_ns}, {self.msg!r})"


@functools.cache
def _pose_layout(frame_id: str) -> FixedLayout:
    return pose_layout(frame_id)


@functools.cache
def _joint_state_layout(names: tuple[str, ...], with_velocity: bool) -> FixedLayout:
    return joint_state_layout(names, with_velocity)


def _usual_layout(typename: str, msg: Any, data: bytes) -> FixedLayout | None:
    """The fixed layout of the first message of a key, if it has one: the shape the key's later
    messages most likely share."""
    layout = None
    if typename == MsgType.POSE_STAMPED:
        layout = _pose_layout(msg.header.frame_id)
    elif typename == MsgType.JOINT_STATE:
        n = len(msg.name)
        if n and len(msg.position) == n and len(msg.velocity) in (0, n) and len(msg.effort) == 0:
            layout = _joint_state_layout(tuple(msg.name), len(msg.velocity) == n)
    return layout if layout is not None and layout.matches(data) else None


Recorded = dict[str, list[RecordedMessage]]
"""Decoded messages per key, as `read_by_key` returns them."""


def _topic(key: str) -> str:
    return "/" + key


def read_messages(path: str | Path, keys: Iterable[str]) -> Iterator[RecordedMessage]:
    """Decoded messages on `keys`, in log-time order."""
    topics = [_topic(k) for k in keys]
    skipped: dict[str, int] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages(topics=topics):
                if schema is None:
                    continue
                key = channel.topic[1:]
                try:
                    msg = codec(schema.name).decode(message.data, key)
                except DecodeError:
                    skipped[key] = skipped.get(key, 0) + 1
                    continue
                yield RecordedMessage(key, message.log_time, message.publish_time, msg)
    except (OSError, McapError) as exc:
        raise RecordingError(f"cannot read {path}: {exc}") from None
    _warn_skipped(path, skipped)


def read_by_key(path: str | Path, keys: Iterable[str], progress: bool = False) -> Recorded:
    """Decoded messages on `keys`, per key in file order, in one pass over the file; with `progress`, a
    bar on a terminal follows the pass through the file."""
    wanted = list(keys)
    by_key: Recorded = {k: [] for k in wanted}
    skipped: dict[str, int] = {}
    layouts: dict[str, FixedLayout | None] = {}
    try:
        with open(path, "rb") as f, _no_cycle_collection():
            size = os.fstat(f.fileno()).st_size
            bar = ProgressBar(f"reading {Path(path).name}", size, progress)
            for n, (schema, topic, log_time, publish_time, data) in enumerate(_file_order(f, wanted)):
                if schema is None:
                    continue
                key = topic[1:]
                layout = layouts.get(key)
                if layout is not None and layout.matches(data):  # decoded if and when it is asked for
                    recorded = RecordedMessage(key, log_time, publish_time, data=data, layout=layout, typename=schema)
                    by_key[key].append(recorded)
                else:
                    try:
                        msg = codec(schema).decode(data, key)
                    except DecodeError:
                        skipped[key] = skipped.get(key, 0) + 1
                    else:
                        if key not in layouts:  # the first of its key: its shape, if fixed, is the layout
                            layout = layouts[key] = _usual_layout(schema, msg, data)
                        else:
                            layout = None
                        by_key[key].append(RecordedMessage(key, log_time, publish_time, msg, data=data, layout=layout))
                if n % PROGRESS_EVERY == 0:
                    bar.show(f.tell(), f"{f.tell() / 2**20:.0f}/{size / 2**20:.0f} MiB")
            bar.show(size, f"{size / 2**20:.0f} MiB", final=True)
    except (OSError, McapError) as exc:
        raise RecordingError(f"cannot read {path}: {exc}") from None
    _warn_skipped(path, skipped)
    return by_key


_Read = tuple[str | None, str, int, int, bytes]
"""A message as `_file_order` reads it: its schema's name (None without one), topic, log and publish times
and payload."""
_MESSAGE_HEAD = struct.Struct("<HIQQ")
"""A Message record's fields before its payload: channel id, sequence, log time, publish time."""
_RECORD_HEAD = struct.Struct("<BQ")
"""Every record's opcode and length."""


def _file_order(f: BinaryIO, keys: list[str]) -> Iterator[_Read]:
    """The messages on `keys`, in file order. A finished recording's chunks are found from its summary and
    their records walked in place, the messages of other keys skipped by their channel id alone: the
    mcap reader builds every record of a chunk as an object, and that was most of a summary's time. A
    file without chunk indexes is read by the mcap reader."""
    topics = {_topic(k) for k in keys}
    reader = make_reader(f)
    summary = reader.get_summary()
    if summary is None or not summary.chunk_indexes:
        f.seek(0)
        for schema, channel, message in reader.iter_messages(topics=list(topics), log_time_order=False):
            yield (schema.name if schema else None, channel.topic, message.log_time, message.publish_time, message.data)
        return
    wanted = {
        cid: (summary.schemas[c.schema_id].name if c.schema_id else None, c.topic)
        for cid, c in summary.channels.items()
        if c.topic in topics
    }
    message_head, record_head, opcode = _MESSAGE_HEAD, _RECORD_HEAD, Opcode.MESSAGE
    for index in sorted(summary.chunk_indexes, key=lambda i: i.chunk_start_offset):
        offsets = index.message_index_offsets
        if offsets and not wanted.keys() & offsets.keys():
            continue  # none of its messages is on a key asked for (as the mcap reader, without indexes: read)
        f.seek(index.chunk_start_offset + record_head.size)
        chunk = Chunk.read(ReadDataStream(f))
        stream, size = get_chunk_data_stream(chunk)
        records = stream.read(size)
        at = 0
        while at < size:
            op, length = record_head.unpack_from(records, at)
            at += record_head.size
            if op == opcode:
                cid, _, log_time, publish_time = message_head.unpack_from(records, at)
                if (read := wanted.get(cid)) is not None:
                    yield (*read, log_time, publish_time, records[at + message_head.size : at + length])
            at += length


@contextlib.contextmanager
def _no_cycle_collection() -> Iterator[None]:
    """Decoded messages form no reference cycles, yet Python's cycle collector would go through the
    hundred thousand of a recording again and again while they are read, and after (a third of the
    time of a summary). So it pauses during the read, and what was read is then left out of its
    future passes (`gc.freeze`); each message is still freed as soon as it is no longer used."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if enabled:
            gc.enable()


def _warn_skipped(path: str | Path, skipped: dict[str, int]) -> None:
    """Undecodable messages (hostile or broken publishers, recorded as they came) are left out of analysis."""
    for key, n in sorted(skipped.items()):
        _log.warning("%s: left out %d messages on %s that do not decode as its type", path, n, key)


def read_summary(path: str | Path) -> Summary:
    """The summary section of a finished recording; an unfinished or foreign file is refused in one line."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc.strerror}") from None
    except (McapError, EOFError, ValueError) as exc:
        raise RecordingError(
            f"{path} is not a finished MCAP recording ({type(exc).__name__}); "
            "`hil recover` reads what a cut-short one holds"
        ) from None
    if summary is None or summary.statistics is None:
        raise RecordingError(f"{path} has no summary section (was the recorder stopped cleanly?); try `hil recover`")
    return summary


def message_counts(path: str | Path) -> dict[str, int]:
    """Messages per key, from the recording's statistics."""
    summary = read_summary(path)
    assert summary.statistics is not None
    counts = summary.statistics.channel_message_counts
    return {channel.topic[1:]: counts.get(cid, 0) for cid, channel in summary.channels.items()}


def metadata(path: str | Path) -> dict[str, dict[str, str]]:
    try:
        with open(path, "rb") as f:
            return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    except (OSError, McapError) as exc:
        raise RecordingError(f"cannot read {path}: {exc}") from None
