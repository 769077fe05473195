"""The recorder process: every sample under the namespace, as the raw bytes that crossed the bus, into MCAP."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import zenoh

from hil.bus import BusConfig
from hil.errors import ConfigError
from hil.executor import Node
from hil.keys import Keys
from hil.runtime import set_on_signal
from services.recorder.node import RecorderNode
from services.recorder.sink import McapSink

__all__ = ["RecorderConfig", "add_arguments", "config_from_args", "prepare", "resolve_output"]

NAME = "recorder"
STANDBY = "recorder_standby"
"""Liveliness token of a recorder standing by."""


@dataclass(frozen=True)
class RecorderConfig:
    out: str
    """Output path; `{time}` is replaced by the start time, YYYYmmdd-HHMMSS."""
    force: bool = False
    """Overwrite an existing file."""
    metadata: dict[str, str] = field(default_factory=dict)
    """Run configuration, stored as the MCAP metadata record `hil_run`."""
    filters: tuple[str, ...] = ()
    """Zenoh key expressions to record instead of every key of the arm."""
    standby: bool = False
    """Receive, but hold only the last `standby_window_s` in memory and write nothing until SIGUSR1: then
    take over from a recorder that died, from what it held on."""
    standby_window_s: float = 5.0
    summary: bool = False
    """As it stops, write the run's summary beside the recording (`FILE.json`), as `hil up` does."""

    def __post_init__(self) -> None:
        if not (0.1 <= self.standby_window_s <= 600.0):
            raise ConfigError("standby_window", f"must be within [0.1, 600] s, got {self.standby_window_s}")
        for expr in self.filters:
            try:
                zenoh.KeyExpr(expr)
            except Exception:  # zenoh raises its own error type for a malformed expression
                raise ConfigError("filter", f"{expr!r} is not a Zenoh key expression") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="MCAP file to write; {time} expands to the start time")
    parser.add_argument("--force", action="store_true", help="overwrite an existing file")
    parser.add_argument(
        "--meta", action="append", default=[], metavar="KEY=VALUE", help="run metadata to store, repeatable"
    )
    parser.add_argument(
        "--filter",
        action="append",
        default=[],
        metavar="KEYEXPR",
        help="record only keys matching this Zenoh key expression, repeatable (hil/iiwa14/state/* for the arm's state)",
    )

    parser.add_argument(
        "--standby",
        action="store_true",
        help="hold the last seconds in memory, write nothing until SIGUSR1, then record from them on",
    )
    parser.add_argument(
        "--standby-window", type=float, default=5.0, metavar="S", help="with --standby: seconds held (default 5)"
    )
    parser.add_argument(
        "--summary",
        action="store_true",
        help="as it stops, write the run's summary beside the recording (FILE.json), as `hil up` does",
    )


def config_from_args(args: argparse.Namespace) -> RecorderConfig:
    metadata: dict[str, str] = {}
    for item in args.meta:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError("meta", f"expected KEY=VALUE, got {item!r}")
        metadata[key] = value
    return RecorderConfig(
        out=args.out,
        force=args.force,
        metadata=metadata,
        filters=tuple(args.filter),
        standby=args.standby,
        standby_window_s=args.standby_window,
        summary=args.summary,
    )


def resolve_output(config: RecorderConfig) -> Path:
    """The file to write, checked before anything is recorded: refuses to overwrite without `force`."""
    path = Path(config.out.replace("{time}", time.strftime("%Y%m%d-%H%M%S")))
    if path.suffix != ".mcap":
        raise ConfigError("out", f"expected a .mcap file, got {str(path)!r}")
    if path.exists() and not config.force:
        raise ConfigError("out", f"{path} exists; pass --force to overwrite it")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError("out", f"cannot create {path.parent}: {exc.strerror}") from None
    return path


def _create(path: Path, force: bool) -> BinaryIO:
    try:
        return open(path, "wb" if force else "xb")
    except OSError as exc:
        raise ConfigError("out", f"cannot write {path}: {exc.strerror}") from None


def prepare(config: RecorderConfig, bus: BusConfig) -> list[Node]:
    log = logging.getLogger(NAME)
    path = resolve_output(config)
    keys = bus.keys()
    promoted: threading.Event | None = None
    if config.standby and bus.clock == "sim":
        raise ConfigError("standby", "a standby takes over in real time: not with --clock sim")
    if config.standby:
        promoted = threading.Event()
        set_on_signal(signal.SIGUSR1, promoted)
    subscriptions = list(config.filters) or keys.subscriptions

    def finish(sink: McapSink) -> None:
        total = sum(s.count for s in sink.stats.values())
        gaps = {k: s.gaps for k, s in sink.stats.items() if s.gaps}
        log.info(
            "wrote %d messages on %d keys to %s%s",
            total,
            len(sink.stats),
            path,
            f"; sequence gaps {gaps}" if gaps else "",
        )
        if config.summary:
            write_summary(path, keys, config.metadata)
            log.info("summary: %s", path.with_suffix(".json"))

    node = RecorderNode(
        path,
        subscriptions,
        open_sink=lambda stream: _sink(config, keys, subscriptions, stream),
        create=lambda: _create(path, config.force),
        sync=_sync,
        finish=finish,
        promoted=promoted,
        standby_window_ns=round(config.standby_window_s * 1e9),
        service=STANDBY if config.standby else NAME,
    )
    return [node]


def write_summary(path: Path, keys: Keys, metadata: dict[str, str]) -> None:
    """The run's figures from the finished recording, as JSON beside it: the same fields as `hil up`'s
    summary, with the run's metadata (scenario, seed, controller, profile) as they were given."""
    import json

    from hil.summary import summarize  # the kinematics, read only now: a recorder starts without them

    report = {**summarize(path, keys).to_json(), "recording": str(path), **metadata}
    path.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")


def _sink(config: RecorderConfig, keys: Keys, subscriptions: list[str], stream: BinaryIO) -> McapSink:
    selected = [zenoh.KeyExpr(k) for k in subscriptions]
    metadata = dict(config.metadata)
    if keys.ros is not None:  # how to read it back: the ROS 2 names its topics were made from
        metadata |= {
            "wire": "rmw_zenoh",
            "ros_domain": str(keys.ros.domain),
            "ros_namespace": keys.ros.namespace,
            "ros_remap": " ".join(f"{a}:={b}" for a, b in keys.ros.remap),
        }
    return McapSink(stream, keys, metadata, include=lambda k: any(e.intersects(k) for e in selected))


def _sync(stream: BinaryIO, synced: int) -> int:
    """On disk, if a chunk was written since `synced`, before the next one is filled; the file position."""
    if stream.tell() != synced:
        stream.flush()
        os.fsync(stream.fileno())
    return stream.tell()
