"""The recorder process: every sample under the namespace, as the raw bytes that crossed the bus, into MCAP."""

from __future__ import annotations

import argparse
import bisect
import logging
import os
import signal
import sys
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from operator import itemgetter
from pathlib import Path
from typing import BinaryIO

import zenoh

from hil.bus import Attachment, BusConfig
from hil.container import Component, Simulable
from hil.errors import ConfigError
from hil.keys import Keys
from hil.runtime import declare_alive, open_clock, payload_of, set_on_signal
from hil.simtime import SimClock
from services.recorder.node import RecorderNode
from services.recorder.sink import McapSink

__all__ = ["RecorderConfig", "add_arguments", "config_from_args", "prepare", "resolve_output"]

BY_TIME_KEY_SEQ = itemgetter(0, 1, 2)
BY_TIME = itemgetter(0)
"""Orders of the (time, key, number, payload) samples a virtual-time recorder holds."""
NAME = "recorder"
STANDBY = "recorder_standby"
"""Liveliness token of a recorder standing by."""
DRAIN_PERIOD_S = 0.005
"""How often received samples are written; each is stamped with its log time on receipt."""
SWITCH_INTERVAL_S = 0.0005
"""The interpreter's thread switch interval: Zenoh's threads wait at most this long for the writing thread
to let a sample's callback run, so the recorder never holds the router up for long."""
SAMPLES_HELD = 1 << 20
"""Samples a virtual-time subscription's channel holds until the barrier takes them in: a round's worth
of every key at the rates the arm publishes, many times over (a full channel holds up the publisher)."""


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


def prepare(config: RecorderConfig, bus: BusConfig) -> Component:
    log = logging.getLogger(NAME)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    path = resolve_output(config)
    keys = bus.keys()
    promoted = threading.Event()
    if config.standby and bus.clock == "sim":
        raise ConfigError("standby", "a standby takes over in real time: not with --clock sim")
    if config.standby:
        set_on_signal(signal.SIGUSR1, promoted)

    def run(session: zenoh.Session, stop: threading.Event) -> int:
        clock = open_clock(bus, session, NAME, stop, observer=True)
        sim = clock if isinstance(clock, SimClock) else None
        subscriptions = list(config.filters) or keys.subscriptions
        inbox: deque[tuple[int, str, bytes, bytes | None]] = deque()
        by_key: dict[str, deque[tuple[int, str, bytes, bytes | None]]] = defaultdict(deque)

        def receive(sample: zenoh.Sample) -> None:
            # Zenoh's thread: stamp the receipt and hand the bytes over, nothing more
            inbox.append((clock.now_ns(), str(sample.key_expr), *payload_of(sample)))

        if sim is None:
            _subscribers = [session.declare_subscriber(k, receive) for k in subscriptions]
        else:  # held in channels until the clock's barrier takes them in, on the recorder's thread: no
            # Python runs on the bus's threads per sample (in a container it would wait for the others')
            channels = [session.declare_subscriber(k, zenoh.handlers.FifoChannel(SAMPLES_HELD)) for k in subscriptions]

            def drain() -> None:
                for channel in channels:
                    while (sample := channel.try_recv()) is not None:
                        key = str(sample.key_expr)  # the log time comes with the sample
                        by_key[key].append((0, key, *payload_of(sample)))
                        sim.received(key)

            sim.drained_by(drain)
        if config.standby:
            standby = session.liveliness().declare_token(keys.alive(STANDBY))
            log.info("standing by, holding the last %.1f s, to record into %s", config.standby_window_s, path)
            window_ns = round(config.standby_window_s * 1e9)
            while not promoted.wait(DRAIN_PERIOD_S):
                if stop.is_set():
                    return 0
                while inbox and inbox[0][0] < clock.now_ns() - window_ns:
                    inbox.popleft()
            standby.undeclare()  # type: ignore[no-untyped-call]
            held_s = (clock.now_ns() - inbox[0][0]) * 1e-9 if inbox else 0.0
            log.info("taking over, from the %d samples of the last %.1f s", len(inbox), held_s)
        with _create(path, config.force) as stream:
            if sim is None:
                sink = record(config, path, bus, session, subscriptions, inbox, stream, stop, log)
            else:
                sim.listen(subscriptions)
                sink = record_virtual(config, path, bus, session, subscriptions, by_key, sim, stream, stop, log)
        finish(sink)
        return 0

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

    def node() -> RecorderNode:
        subscriptions = list(config.filters) or keys.subscriptions
        return RecorderNode(
            path,
            subscriptions,
            open_sink=lambda stream: _sink(config, keys, subscriptions, stream),
            create=lambda: _create(path, config.force),
            sync=_sync,
            finish=finish,
        )

    return Simulable(run, node if bus.clock == "sim" and bus.wire == "hil" else None)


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


def record_virtual(
    config: RecorderConfig,
    path: Path,
    bus: BusConfig,
    session: zenoh.Session,
    subscriptions: list[str],
    by_key: dict[str, deque[tuple[int, str, bytes, bytes | None]]],
    clock: SimClock,
    stream: BinaryIO,
    stop: threading.Event,
    log: logging.Logger,
) -> McapSink:
    """In virtual time: at each round, what was published before it for times up to it, in the order of
    the times it was published at (then key, then number), so the file is the same from run to run and
    in log-time order. The loop never waits for the recorder; it catches up from what it holds."""
    sink = _sink(config, bus.keys(), subscriptions, stream)
    _alive = declare_alive(session, bus, NAME)
    clock.join()  # the clock owner waits for it before the first grant
    log.info("recording %s into %s, in virtual time", ", ".join(subscriptions), path)
    written: dict[str, int] = defaultdict(int)
    synced = stream.tell()

    pending: list[tuple[int, str, int, bytes]] = []  # published for a time still to come

    def take(expected: dict[str, int] | None, round_ns: int, until_ns: int) -> None:
        """The samples `expected` (all held: None) by the round at `round_ns`, each timed as published (the
        round's time if it does not say); and of what is held, write what was published for `until_ns` or
        before."""
        nonlocal synced, pending
        batch = pending
        for key, queue in list(by_key.items()):
            n = len(queue) if expected is None else expected.get(key, 0) - written[key]
            for _ in range(max(0, min(n, len(queue)))):
                _, _, payload, raw = queue.popleft()
                att = Attachment.from_bytes(raw)
                at = att.time_ns if att is not None and att.time_ns is not None else round_ns
                batch.append((at, key, att.seq if att else -1, payload))
                written[key] += 1
        batch.sort(key=BY_TIME_KEY_SEQ)
        due = bisect.bisect_right(batch, until_ns, key=BY_TIME)
        for at, key, seq, payload in batch[:due]:
            sink.write(key, at, payload, seq if seq >= 0 else None)
        pending = batch[due:]
        synced = _sync(stream, synced)

    try:
        before = clock.now_ns()  # every later round publishes only for times after the one before it
        while (grant := clock.step(None)) is not None:
            take(grant.expected, grant.t_ns, before)
            before = grant.t_ns
        if clock.grant is not None:
            end = clock.grant.t_ns
            take(clock.grant.expected, end, end)  # the last round's
            take(None, end, end)  # and anything from outside the rounds
            if pending:  # the trajectory publishes ahead: what it published for after the end never came
                log.info("left out %d samples published for after the end of virtual time", len(pending))
    finally:
        sink.close()
    return sink


def record(
    config: RecorderConfig,
    path: Path,
    bus: BusConfig,
    session: zenoh.Session,
    subscriptions: list[str],
    inbox: deque[tuple[int, str, bytes, bytes | None]],
    stream: BinaryIO,
    stop: threading.Event,
    log: logging.Logger,
) -> McapSink:
    """Write what arrives in `inbox` until stopped; each chunk is on disk before the next one is filled."""
    sink = _sink(config, bus.keys(), subscriptions, stream)
    _alive = declare_alive(session, bus, NAME)
    log.info("recording %s into %s", ", ".join(subscriptions), path)
    synced = stream.tell()

    def drain() -> None:
        nonlocal synced
        while inbox:
            log_time, key, payload, raw = inbox.popleft()
            att = Attachment.from_bytes(raw)
            sink.write(key, log_time, payload, att.seq if att else None)
        synced = _sync(stream, synced)

    try:
        while not stop.wait(DRAIN_PERIOD_S):
            drain()
        drain()
    finally:
        sink.close()
    return sink
