"""The replay process: republishes a recording on Zenoh with its original timing, or faster, slower,
in a loop, cut, filtered, under another namespace, or only one service's messages (`--replace`) so
that the rest of the system runs live against them."""

from __future__ import annotations

import argparse
import array
import dataclasses
import logging
import queue
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader

from hil.bus import Attachment, BusConfig
from hil.codec import header_stamp_ns, with_header_stamp
from hil.container import Component
from hil.contents import recorded_keys
from hil.errors import ConfigError, RecordingError
from hil.keys import DEFAULT_NS, TOPICS, Keys
from hil.progress import ProgressBar
from hil.recording import read_summary
from hil.runtime import Alive, SeqPublisher, open_clock, publisher_matched, wait_for_listeners
from hil.simtime import LOOKAHEAD_NS, SimClock
from services.replay.plan import RawMessage, ReplayPlan

__all__ = ["ReplayConfig", "add_arguments", "config_from_args", "prepare", "recorded_namespace"]

NAME = "replay"
READ_AHEAD = 200_000
"""Messages decoded ahead of their time (tens of MB at most); the clock starts once this many, or all, are
ready, so a selection that fits is not decoded while it is replayed, beside live services."""
LOOP_MIN_S = 0.001
"""Shortest pass of a loop in virtual time: each pass starts after the one before, in time, not at once."""
SWITCH_INTERVAL_S = 0.0002
"""The interpreter's thread switch interval: the reader must not hold up a due message by more than this."""
KEPT_TIME_S = 0.0005
"""On the wall clock, a replay whose messages went out later than this after their time, at the median,
did not keep the recording's timing: this machine could not publish them at the rate asked for."""


@dataclass(frozen=True)
class ReplayConfig:
    recording: str
    plan: ReplayPlan
    loop: bool = False
    progress: bool = True
    ros_namespace: str | None = None
    ros_remap: str | None = None
    """How the recording names its ROS 2 topics, if it does (see `hil.contents.recorded_keys`)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", help="MCAP file to replay")
    parser.add_argument(
        "--rate", type=float, default=1.0, help="speed over the original timing; 0: as fast as possible"
    )
    parser.add_argument("--loop", action="store_true", help="start again at the end, until stopped")
    parser.add_argument("--start", type=float, default=0.0, help="seconds from the beginning to start at")
    parser.add_argument("--end", type=float, help="seconds from the beginning to stop at")
    parser.add_argument(
        "--filter",
        action="append",
        default=[],
        metavar="GLOB",
        help="only keys matching this pattern, repeatable",
    )
    parser.add_argument(
        "--replace", help="replay only this service's messages (trajectory, controller, emulator) and stand in for it"
    )
    parser.add_argument(
        "--restamp",
        action="store_true",
        help="move header stamps into the replay's time (implied by --replace, for live services)",
    )
    parser.add_argument(
        "--from-ros-namespace",
        metavar="NS",
        help="the recording names its topics as ROS 2 does, under NS (a `ros2 bag record` of a real arm: "
        "/lbr for /lbr/joint_states); default: as its recorder says, or the default ROS 2 names",
    )
    parser.add_argument(
        "--from-ros-remap", metavar="FILE", help="the recording's ROS 2 topic remaps, from:=to per line"
    )
    parser.add_argument("--no-progress", action="store_true", help="do not print progress")


def config_from_args(args: argparse.Namespace) -> ReplayConfig:
    plan = ReplayPlan(
        rate=args.rate,
        start_s=args.start,
        end_s=args.end,
        key_globs=tuple(args.filter),
        replace=args.replace,
        restamp=args.restamp or args.replace is not None,
    )
    return ReplayConfig(
        args.recording,
        plan,
        loop=args.loop,
        progress=not args.no_progress,
        ros_namespace=args.from_ros_namespace,
        ros_remap=args.from_ros_remap,
    )


def _span(path: str) -> tuple[list[str], int, int]:
    """Recorded keys and the first and last log times, from the summary."""
    summary = read_summary(path)
    stats = summary.statistics
    assert stats is not None
    if stats.message_count == 0:
        raise RecordingError(f"{path} holds no messages")
    return [c.topic[1:] for c in summary.channels.values()], stats.message_start_time, stats.message_end_time


def _messages(path: str, keys: list[str]) -> Iterator[RawMessage]:
    try:
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(
                topics=["/" + k for k in keys], log_time_order=True
            ):
                yield RawMessage(channel.topic[1:], message.log_time, message.sequence, message.data)
    except (OSError, McapError) as exc:
        raise RecordingError(f"cannot read {path}: {exc}") from None


def _read_ahead(messages: Iterator[RawMessage], stop: threading.Event) -> Iterator[RawMessage]:
    """The messages, decoded by a thread that keeps up to READ_AHEAD of them ready: decompressing a
    chunk takes tens of milliseconds, which would otherwise stall the messages due meanwhile."""
    ready: queue.Queue[RawMessage | BaseException | None] = queue.Queue(READ_AHEAD)

    def read() -> None:
        try:
            for m in messages:
                while not stop.is_set():
                    try:
                        ready.put(m, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            ready.put(None)
        except BaseException as exc:  # handed to the publishing thread, which reports it
            ready.put(exc)

    reader = threading.Thread(target=read, name="replay-reader", daemon=True)
    reader.start()
    while not ready.full() and reader.is_alive() and not stop.wait(0.01):
        pass

    def drain() -> Iterator[RawMessage]:
        while not stop.is_set():
            try:
                item = ready.get(timeout=0.1)
            except queue.Empty:
                continue
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    return drain()


def recorded_namespace(keys: list[str]) -> str:
    """The namespace the recording's contract keys live under (the default if none is found)."""
    for key in keys:
        for topic in TOPICS:
            if key.endswith("/" + topic.suffix):
                return key[: -len(topic.suffix) - 1]
    return DEFAULT_NS


def _replay_virtual(
    config: ReplayConfig,
    plan: ReplayPlan,
    selected: list[str],
    first_ns: int,
    session: zenoh.Session,
    bus: BusConfig,
    sim: SimClock,
    stop: threading.Event,
    log: logging.Logger,
) -> int:
    """In virtual time: each message published at its due time from the first grant on, `LOOKAHEAD_NS`
    ahead of the time granted as the trajectory does, so the rest of the system sees the recording as
    it was recorded, to the nanosecond. Once it has run out (and does not loop), time goes on without it."""
    publishers = {plan.rename(k): SeqPublisher(session, plan.rename(k), None, clock=sim) for k in selected}
    _alive = Alive(session, bus, Keys(bus.ns).alive(plan.replace or NAME))  # as on the wall clock
    sim.join()
    log.info("replaying %s in virtual time: %d keys at rate %g", config.recording, len(publishers), plan.rate)
    start = sim.now_ns()
    count, passes, exhausted = 0, 0, False
    recording_start_ns = replay_start_ns = None
    schedule = plan.schedule(_read_ahead(_messages(config.recording, selected), stop), first_ns)
    m = next(schedule, None)
    last_at = start
    while not stop.is_set():
        while m is not None and (at := start + plan.due_ns(m.log_time_ns, first_ns)) <= sim.now_ns() + LOOKAHEAD_NS:
            payload = m.payload
            if recording_start_ns is None:
                recording_start_ns, replay_start_ns = m.log_time_ns, at
            if plan.restamp and (stamp := header_stamp_ns(payload)) is not None:
                assert replay_start_ns is not None
                payload = with_header_stamp(payload, plan.restamped(stamp, recording_start_ns, replay_start_ns))
            publishers[m.key].put_raw(payload, at_ns=at)
            last_at, count = at, count + 1
            m = next(schedule, None)
        if m is None and not exhausted:
            passes += 1
            if config.loop and count:  # again, from just after the last message
                schedule = plan.schedule(_read_ahead(_messages(config.recording, selected), stop), first_ns)
                m, start, recording_start_ns = next(schedule, None), last_at + 1, None
                continue
            exhausted = True
            log.info("replayed %d messages in virtual time; time goes on without more", count)
        wake = None if m is None else max(last_at, start + plan.due_ns(m.log_time_ns, first_ns) - LOOKAHEAD_NS)
        if sim.step(wake) is None:
            break
    log.info("replayed %d messages in %d pass(es)", count, max(passes, 1))
    return 0


class _Recorded:
    """On the hil wire: a sample goes out with the sequence number it was recorded with."""

    def __init__(self, publisher: zenoh.Publisher) -> None:
        self._publisher = publisher

    def put(self, payload: bytes, sequence: int) -> None:
        self._publisher.put(payload, attachment=Attachment(sequence).to_bytes())

    def matched(self) -> bool:
        return publisher_matched(self._publisher)


class _Numbered:
    """On the rmw_zenoh wire: the replay's own numbers, in rmw_zenoh's attachment."""

    def __init__(self, publisher: SeqPublisher) -> None:
        self._publisher = publisher

    def put(self, payload: bytes, sequence: int) -> None:
        self._publisher.put_raw(payload)

    def matched(self) -> bool:
        return self._publisher.matched()


def prepare(config: ReplayConfig, bus: BusConfig) -> Component:
    log = logging.getLogger(NAME)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    if not Path(config.recording).is_file():
        raise RecordingError(f"{config.recording}: no such file")
    recorded, first_ns, last_ns = _span(config.recording)
    from_ns = recorded_namespace(recorded)
    plan = dataclasses.replace(
        config.plan, from_ns=from_ns, to_ns=bus.ns if bus.ns != from_ns else None, keys=Keys(from_ns)
    )
    named = recorded_keys(config.recording, from_ns, config.ros_namespace, config.ros_remap)
    if named.remap or bus.wire != "hil":  # from ROS 2 names or onto them: role by role
        onto = bus.keys()
        roles = tuple((named.of(t.role), onto.of(t.role)) for t in TOPICS if named.of(t.role) in recorded)
        plan = dataclasses.replace(plan, keys=named, roles=roles)
    end_s = (last_ns - first_ns) * 1e-9 if plan.end_s is None else min(plan.end_s, (last_ns - first_ns) * 1e-9)
    total_s = (end_s - plan.start_s) / plan.rate if plan.rate else 0.0
    selected = [k for k in recorded if plan.wanted(k)]
    if not selected:
        raise RecordingError(f"{config.recording}: no recorded key is selected (keys: {', '.join(sorted(recorded))})")
    if bus.clock == "sim":
        if plan.replace not in (None, "trajectory"):  # those two hand each other the turn (PairClock)
            raise ConfigError("replace", "in virtual time a replay stands in for the trajectory only")
        if config.loop and total_s < LOOP_MIN_S:
            raise ConfigError("loop", f"in virtual time each pass must last {LOOP_MIN_S:g} s or more (rate > 0)")
    name = plan.replace or NAME  # standing in for a service, it has its name

    def run(session: zenoh.Session, stop: threading.Event) -> int:
        clock = open_clock(bus, session, name, stop)
        if isinstance(clock, SimClock):
            return _replay_virtual(config, plan, selected, first_ns, session, bus, clock, stop, log)
        if bus.wire == "rmw_zenoh":  # a publisher of the replaying node, numbering from 1 as rmw_zenoh does
            sequenced = {plan.rename(k): SeqPublisher(session, plan.rename(k), None, node=name) for k in selected}
            publishers: dict[str, _Numbered | _Recorded] = {k: _Numbered(p) for k, p in sequenced.items()}
        else:
            publishers = {
                plan.rename(k): _Recorded(
                    session.declare_publisher(plan.rename(k), congestion_control=zenoh.CongestionControl.BLOCK)
                )
                for k in selected
            }
        messages = _read_ahead(_messages(config.recording, selected), stop)
        _alive = Alive(session, bus, Keys(bus.ns).alive(name))  # once ready
        log.info("replaying %s: %d keys at rate %g", config.recording, len(publishers), plan.rate)
        wait_for_listeners(publishers.values(), stop)  # its first messages reach those already listening
        progress = ProgressBar("replay", total_s, config.progress)
        count, lateness = 0, array.array("d")
        while True:
            started: float | None = None
            for m in plan.schedule(messages, first_ns):
                if started is None:  # the clock starts with the first message ready
                    started = time.monotonic() - m.due_s
                    recording_start_ns, replay_start_ns = m.log_time_ns, clock.now_ns()
                if (wait := started + m.due_s - time.monotonic()) > 0 and stop.wait(wait):
                    break
                payload = m.payload
                if plan.restamp and (stamp := header_stamp_ns(payload)) is not None:
                    payload = with_header_stamp(payload, plan.restamped(stamp, recording_start_ns, replay_start_ns))
                publishers[m.key].put(payload, m.sequence)
                lateness.append(time.monotonic() - started - m.due_s)
                count += 1
                progress.show(m.due_s, f"{m.due_s:6.1f}/{total_s:.1f} s  {count} messages")
            if stop.is_set() or not config.loop:
                break
            messages = _read_ahead(_messages(config.recording, selected), stop)
        progress.show(total_s, f"{total_s:6.1f}/{total_s:.1f} s  {count} messages", final=True)
        late_ms = np.percentile(lateness, [50, 99, 100]) * 1e3 if lateness else np.zeros(3)
        log.info(
            "replayed %d messages; published after their time by %.3f ms (median), %.3f ms (p99), %.3f ms (max)",
            count,
            *late_ms,
        )
        if plan.rate and late_ms[0] > KEPT_TIME_S * 1e3:  # at rate 0 every message is due at once
            log.warning(
                "did not keep the recording's timing: its messages went out %.1f ms late at the median; "
                "this machine could not publish them at rate %g (replay with --clock sim for exact timing)",
                late_ms[0],
                plan.rate,
            )
        return 0

    return run
