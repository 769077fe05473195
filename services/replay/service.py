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
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from hil.bus import BusConfig
from hil.codec import header_stamp_ns, with_header_stamp
from hil.contents import recorded_keys
from hil.errors import ConfigError, RecordingError
from hil.executor import Context, Node, Publisher
from hil.keys import DEFAULT_NS, TOPICS, Keys
from hil.progress import ProgressBar
from hil.recording import read_summary
from hil.runtime import LISTENERS_WAIT_NS, LISTENING_POLL_NS
from services.replay.plan import RawMessage, ReplayPlan, Selected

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


def prepare(config: ReplayConfig, bus: BusConfig) -> list[Node]:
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
        if plan.replace not in (None, "trajectory"):  # the arm and the controller answer each other at once
            raise ConfigError("replace", "in virtual time a replay stands in for the trajectory only")
        if config.loop and total_s < LOOP_MIN_S:
            raise ConfigError("loop", f"in virtual time each pass must last {LOOP_MIN_S:g} s or more (rate > 0)")
    name = plan.replace or NAME  # standing in for a service, it has its name
    node = ReplayNode(
        name, config.recording, plan, selected, first_ns, total_s, loop=config.loop, progress=config.progress,
        numbered=bus.wire != "hil",
    )  # fmt: skip
    return [node]


class ReplayNode:
    """The selected messages of `recording`, each on its key at its time from the replay's start (the
    first message's): at the recording's own timing scaled by the plan's rate, or all at once at rate 0;
    again after the end with `loop`. On the hil wire each carries the number it was recorded with; on
    rmw_zenoh's (`numbered`) the replay numbers them, as rmw_zenoh's publishers do. Once it has run out it
    ends; the others go on."""

    def __init__(
        self,
        name: str,
        recording: str,
        plan: ReplayPlan,
        selected: list[str],
        first_ns: int,
        total_s: float,
        loop: bool = False,
        progress: bool = True,
        numbered: bool = False,
    ) -> None:
        self.name = self.service = name
        self.recording, self.plan, self.selected, self.first_ns = recording, plan, selected, first_ns
        self.total_s, self.loop, self.numbered = total_s, loop, numbered
        self.log = logging.getLogger(NAME)
        self._progress = ProgressBar("replay", total_s, progress)
        self._reading = threading.Event()
        """Set as the replay ends: its reader stops."""
        self._ctx: Context | None = None
        self._publishers: dict[str, Publisher] = {}
        self._schedule: Iterator[Selected] = iter(())
        self._next: Selected | None = None
        self._start_ns = 0
        self._recording_start_ns: int | None = None
        self._replay_start_ns = 0
        self._last_at = 0
        self._listened_by = 0
        self.count = self.passes = 0
        self.lateness = array.array("d")

    def start(self, ctx: Context) -> None:
        self._ctx = ctx
        self._publishers = {self.plan.rename(k): ctx.publisher(self.plan.rename(k)) for k in self.selected}
        self.log.info("replaying %s: %d keys at rate %g", self.recording, len(self._publishers), self.plan.rate)
        self._open()  # its first messages read ahead before the clock starts with them
        self._listened_by = ctx.now_ns() + LISTENERS_WAIT_NS
        ctx.at(ctx.now_ns(), self._begin)

    def _open(self) -> None:
        messages = _read_ahead(_messages(self.recording, self.selected), self._reading)
        self._schedule = self.plan.schedule(messages, self.first_ns)
        self._next = next(self._schedule, None)
        self._recording_start_ns = None

    def _begin(self) -> None:
        """Once someone listens (at most `LISTENERS_WAIT_NS`): its first messages reach those listening."""
        assert self._ctx is not None
        now = self._ctx.now_ns()
        if not any(p.matched() for p in self._publishers.values()) and now < self._listened_by:
            self._ctx.at(now + LISTENING_POLL_NS, self._begin)
            return
        self._start_ns = self._last_at = now
        self._wake()

    def _due(self, m: Selected) -> int:
        return self._start_ns + self.plan.due_ns(m.log_time_ns, self.first_ns)

    def _wake(self) -> None:
        assert self._ctx is not None
        if self._next is not None:
            self._ctx.at(self._due(self._next), self._publish)
            return
        self.passes += 1
        if self.loop and self.count:  # again, from just after the last message
            self._open()
            self._start_ns = self._last_at + 1
            self._wake()
            return
        self._ctx.finish()

    def _publish(self) -> None:
        """Every message due by now, in order."""
        assert self._ctx is not None
        now = self._ctx.now_ns()
        while (m := self._next) is not None and (at := self._due(m)) <= now:
            payload = m.payload
            if self._recording_start_ns is None:
                self._recording_start_ns, self._replay_start_ns = m.log_time_ns, at
            if self.plan.restamp and (stamp := header_stamp_ns(payload)) is not None:
                restamped = self.plan.restamped(stamp, self._recording_start_ns, self._replay_start_ns)
                payload = with_header_stamp(payload, restamped)
            publisher = self._publishers[m.key]
            publisher.put_raw(payload, at_ns=at, seq=None if self.numbered else m.sequence)
            self.lateness.append((now - at) * 1e-9)
            self._last_at, self.count = at, self.count + 1
            self._progress.show(m.due_s, f"{m.due_s:6.1f}/{self.total_s:.1f} s  {self.count} messages")
            self._next = next(self._schedule, None)
        self._wake()

    def close(self) -> int:
        self._reading.set()
        self._progress.show(
            self.total_s, f"{self.total_s:6.1f}/{self.total_s:.1f} s  {self.count} messages", final=True
        )
        late_ms = np.percentile(self.lateness, [50, 99, 100]) * 1e3 if self.lateness else np.zeros(3)
        self.log.info(
            "replayed %d messages in %d pass(es); published after their time by %.3f ms (median), %.3f ms (p99), "
            "%.3f ms (max)", self.count, max(self.passes, 1), *late_ms,
        )  # fmt: skip
        if self.plan.rate and late_ms[0] > KEPT_TIME_S * 1e3:  # at rate 0 every message is due at once
            self.log.warning(
                "did not keep the recording's timing: its messages went out %.1f ms late at the median; "
                "this machine could not publish them at rate %g (replay with --clock sim for exact timing)",
                late_ms[0], self.plan.rate,
            )  # fmt: skip
        return 0
