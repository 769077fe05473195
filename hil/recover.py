"""`hil recover`: every complete chunk of a recording whose writer died before finishing it, into a new,
indexed file."""

from __future__ import annotations

import argparse
from pathlib import Path

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

import hil
from hil.errors import ConfigError, RecordingError

__all__ = ["Recovered", "add_arguments", "recover", "run"]


class Recovered:
    """What a recovery kept, and why it stopped reading."""

    def __init__(self) -> None:
        self.messages = 0
        self.channels = 0
        self.stopped_by: str | None = None
        """None if the file ended cleanly (with its summary and footer)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("broken", help="a recording cut short (the recorder killed, the machine lost power)")
    parser.add_argument("fixed", help="the new recording to write")
    parser.add_argument("--force", action="store_true", help="overwrite FIXED if it exists")


def recover(broken: Path, fixed: Path, force: bool = False) -> Recovered:
    """Copy every record read sequentially from `broken`, until the first incomplete one, into `fixed`."""
    if not broken.is_file():
        raise RecordingError(f"{broken}: no such file")
    if fixed.exists() and not force:
        raise ConfigError("fixed", f"{fixed} exists; pass --force to overwrite it")
    if fixed.resolve() == broken.resolve():
        raise ConfigError("fixed", "must not be the broken file itself")
    result = Recovered()
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    with open(broken, "rb") as src, open(fixed, "wb") as dst:
        writer = Writer(dst, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library=f"baornn-hil/{hil.__version__} (recovered)")
        try:
            for record in StreamReader(src, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    channels[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schemas.get(record.schema_id, 0), record.metadata
                    )
                    result.channels += 1
                elif isinstance(record, Message) and record.channel_id in channels:
                    writer.add_message(
                        channels[record.channel_id],
                        log_time=record.log_time,
                        data=record.data,
                        publish_time=record.publish_time,
                        sequence=record.sequence,
                    )
                    result.messages += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, record.metadata)
        except Exception as exc:  # any malformed or missing byte ends the readable part
            result.stopped_by = f"{type(exc).__name__}: {exc}"[:200]
        writer.finish()  # type: ignore[no-untyped-call]
    if result.messages == 0 and result.channels == 0:
        fixed.unlink()
        raise RecordingError(f"{broken}: nothing recoverable ({result.stopped_by or 'no records'})")
    return result


def run(args: argparse.Namespace) -> int:
    result = recover(Path(args.broken), Path(args.fixed), args.force)
    how = (
        "the file was complete"
        if result.stopped_by is None
        else f"stopped at an incomplete record ({result.stopped_by})"
    )
    print(f"recovered {result.messages} messages on {result.channels} channels into {args.fixed}; {how}")
    return 0
