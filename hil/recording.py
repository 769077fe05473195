"""Reading a recording back: messages of chosen keys, decoded with the project's codec."""

from __future__ import annotations

import contextlib
import functools
import gc
import logging
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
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
            reader = make_reader(f)
            for n, (schema, channel, message) in enumerate(
                reader.iter_messages(topics=[_topic(k) for k in wanted], log_time_order=False)
            ):
                if schema is None:
                    continue
                key, data = channel.topic[1:], message.data
                layout = layouts.get(key)
                if layout is not None and layout.matches(data):  # decoded if and when it is asked for
                    recorded = RecordedMessage(
                        key, message.log_time, message.publish_time, data=data, layout=layout, typename=schema.name
                    )
                    by_key[key].append(recorded)
                else:
                    try:
                        msg = codec(schema.name).decode(data, key)
                    except DecodeError:
                        skipped[key] = skipped.get(key, 0) + 1
                    else:
                        if key not in layouts:  # the first of its key: its shape, if fixed, is the layout
                            layout = layouts[key] = _usual_layout(schema.name, msg, data)
                        else:
                            layout = None
                        recorded = RecordedMessage(
                            key, message.log_time, message.publish_time, msg, data=data, layout=layout
                        )
                        by_key[key].append(recorded)
                if n % PROGRESS_EVERY == 0:
                    bar.show(f.tell(), f"{f.tell() / 2**20:.0f}/{size / 2**20:.0f} MiB")
            bar.show(size, f"{size / 2**20:.0f} MiB", final=True)
    except (OSError, McapError) as exc:
        raise RecordingError(f"cannot read {path}: {exc}") from None
    _warn_skipped(path, skipped)
    return by_key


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
