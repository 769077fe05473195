"""Reading a recording back: messages of chosen keys, decoded with the project's codec."""

from __future__ import annotations

import contextlib
import gc
import logging
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.summary import Summary

from hil.codec import codec
from hil.errors import DecodeError, RecordingError
from hil.progress import ProgressBar

__all__ = ["Recorded", "RecordedMessage", "message_counts", "metadata", "read_by_key", "read_messages", "read_summary"]

_log = logging.getLogger("hil.recording")
PROGRESS_EVERY = 4096
"""Messages between two looks at how far through the file the reader is."""


@dataclass(frozen=True)
class RecordedMessage:
    key: str
    log_time_ns: int
    publish_time_ns: int
    msg: Any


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
                key = channel.topic[1:]
                try:
                    msg = codec(schema.name).decode(message.data, key)
                except DecodeError:
                    skipped[key] = skipped.get(key, 0) + 1
                else:
                    by_key[key].append(RecordedMessage(key, message.log_time, message.publish_time, msg))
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
