"""The trajectory process: publishes the reference pose x_r(t) at a fixed rate."""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import numpy as np
import zenoh

from hil.bus import BusConfig
from hil.clock import NEVER_NS, Clock, SharedClock
from hil.codec import MsgType
from hil.container import Component, Guest, Hostable, Simulable
from hil.errors import ConfigError
from hil.messages import pose_layout
from hil.realtime import Pacer
from hil.runtime import (
    LISTENERS_WAIT_S,
    HealthReporter,
    SeqPublisher,
    declare_alive,
    open_clock,
    wait_for_listeners,
)
from hil.simtime import LOOKAHEAD_NS, SimClock
from services.trajectory.node import TrajectoryNode
from services.trajectory.paths import load_scenario

__all__ = ["TrajectoryConfig", "add_arguments", "config_from_args", "prepare"]

NAME = "trajectory"
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
LISTENING_POLL_NS: Final = 10_000_000
"""On a shared thread: how often a trajectory with no listener yet looks again (`wait_for_listeners`)."""


@dataclass(frozen=True)
class TrajectoryConfig:
    scenario: str = "rectangle"
    """`rectangle`, `circle`, or a waypoint CSV file."""
    rate_hz: float = 1000.0
    period_s: float | None = None
    """Period of the rectangle (default 30 s) or circle (default 15 s)."""
    radius_m: float = 0.2
    path_start_ns: int | None = None
    """Wall-clock time (ns since the epoch) of the path's t = 0; None: when the publisher starts. Given,
    a restarted publisher resumes where the path is instead of at its beginning."""
    duration_s: float = 0.0
    """On the wall clock: publish for this long from the path's start, then exit (0: until stopped), so a
    deployment such as docker compose can run one experiment to its end."""

    def __post_init__(self) -> None:
        if self.path_start_ns is not None and self.path_start_ns <= 0:
            raise ConfigError("path_start", f"must be a positive time in ns since the epoch, got {self.path_start_ns}")
        if not (math.isfinite(self.duration_s) and self.duration_s >= 0):
            raise ConfigError(
                "duration", f"must be a non-negative number of seconds (0: until stopped), got {self.duration_s}"
            )
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 10_000):
            raise ConfigError("rate", f"must be within (0, 10000] Hz, got {self.rate_hz}")
        load_scenario(self.scenario, self.period_s, self.radius_m)  # refuse a bad path at start-up


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = TrajectoryConfig()
    parser.add_argument("--scenario", default=d.scenario, help="rectangle, circle or FILE.csv (default %(default)s)")
    parser.add_argument("--rate", type=float, default=d.rate_hz, help="publish rate, Hz (default %(default)s)")
    parser.add_argument("--period", type=float, help="period of the rectangle (30 s) or circle (15 s), s")
    parser.add_argument("--radius", type=float, default=d.radius_m, help="circle radius, m (default %(default)s)")
    parser.add_argument("--path-start", type=int, metavar="NS", help="wall-clock ns of the path's t = 0 (default: now)")
    parser.add_argument(
        "--duration",
        type=float,
        default=d.duration_s,
        metavar="S",
        help="publish for S seconds of the path, then exit (default 0: until stopped; wall clock only)",
    )


def config_from_args(args: argparse.Namespace) -> TrajectoryConfig:
    return TrajectoryConfig(
        scenario=args.scenario,
        rate_hz=args.rate,
        period_s=args.period,
        radius_m=args.radius,
        path_start_ns=args.path_start,
        duration_s=args.duration,
    )


def prepare(config: TrajectoryConfig, bus: BusConfig) -> Component:
    if config.duration_s and bus.clock == "sim":
        raise ConfigError("duration", "in virtual time the clock's --duration ends the run")
    log = logging.getLogger(NAME)
    path = load_scenario(config.scenario, config.period_s, config.radius_m)
    keys = bus.keys()
    period = round(1e9 / config.rate_hz)

    def open_publisher(session: zenoh.Session, clock: Clock) -> tuple[SeqPublisher, Callable[[int, int], None]]:
        pub = SeqPublisher(session, keys.reference_pose, MsgType.POSE_STAMPED, clock=clock)
        reference = pose_layout()

        def publish(t_ns: int, t0: int) -> None:
            position = path.position((t_ns - t0) * 1e-9)
            pub.put_raw(reference.encode(t_ns, np.concatenate((position, IDENTITY))), at_ns=t_ns)

        log.info("publishing %s on %s at %.0f Hz", config.scenario, keys.reference_pose, config.rate_hz)
        return pub, publish

    def run(session: zenoh.Session, stop: threading.Event) -> int:
        clock = open_clock(bus, session, NAME, stop)
        pub, publish = open_publisher(session, clock)
        _alive = declare_alive(session, bus, NAME)
        if isinstance(clock, SimClock):
            clock.join()
            t_next = clock.now_ns()
            t0 = config.path_start_ns if config.path_start_ns is not None else t_next
            while not stop.is_set():
                while t_next <= clock.now_ns() + LOOKAHEAD_NS:
                    publish(t_next, t0)
                    t_next += period
                if clock.step(t_next - period) is None:  # wake me when the last sample published is due
                    break
        else:
            wait_for_listeners([pub], stop)  # the first references reach those already listening
            references = References(publish, config, period, clock.now_ns())
            with HealthReporter(session, keys, NAME, clock, references.values):
                while not stop.is_set():
                    wake = references.poll(clock.now_ns())
                    if wake == NEVER_NS or clock.sleep_until(wake, stop):
                        break
        log.info("stopping after %d references", pub.seq)
        return 0

    def start(
        session: zenoh.Session, stop: threading.Event, shared: SharedClock, fail: Callable[[BaseException], None]
    ) -> Guest:
        """The references on the controller's thread, published whenever it waits and one is due."""
        pub, publish = open_publisher(session, shared)
        alive = declare_alive(session, bus, NAME)
        listening = time.monotonic() + LISTENERS_WAIT_S
        references = References(publish, config, period, shared.now_ns())
        reporter = HealthReporter(session, keys, NAME, shared, references.values)

        def poll(now: int) -> int:
            if stop.is_set():
                return NEVER_NS
            if references.pacer.done == 0 and not pub.matched() and time.monotonic() < listening:
                return references.start_at(now + LISTENING_POLL_NS)  # as wait_for_listeners
            return references.poll(now)

        def close() -> int:
            reporter.close()
            _held = alive  # the token lasts until then
            log.info("stopping after %d references", pub.seq)
            return 0

        return Guest(close, poll=poll)

    if bus.clock != "sim":
        return Hostable(run, start)
    path_start = config.path_start_ns
    return Simulable(run, lambda: TrajectoryNode(path, keys, period, path_start))


class References:
    """On the wall clock: one reference each period, stamped when it is published, from the path's t = 0
    (`config.path_start_ns`, or the first sample's stamp) for `config.duration_s` (0: until stopped); a
    tick missed by more than a period is skipped. As a loop (`hil.clock.Loop`): `poll(now)` publishes what
    is due and says when the next one is, NEVER_NS once the duration is over."""

    def __init__(self, publish: Callable[[int, int], None], config: TrajectoryConfig, period: int, now: int) -> None:
        self._publish, self._period = publish, period
        self._duration_ns = round(config.duration_s * 1e9)
        self.pacer = Pacer(period, now)
        self.t_next = now
        """When the next reference is due."""
        self.start: int | None = config.path_start_ns
        """The path's t = 0: the first sample's stamp, where `hil up` resumes a restarted trajectory from
        (its --path-start), however long after `t_next` it is published."""
        self._t_end: int | None = None

    def values(self, now: int) -> dict[str, float]:
        return self.pacer.values(now, "reference_")

    def start_at(self, t_ns: int) -> int:
        """Before the first reference: publish it no earlier than `t_ns` (its schedule starts then)."""
        self.pacer.start_ns = self.t_next = t_ns
        return t_ns

    def poll(self, now: int) -> int:
        if self._t_end is not None and self.t_next > self._t_end:
            return NEVER_NS
        if now < self.t_next:
            return self.t_next
        start = self.start = now if self.start is None else self.start
        if self._t_end is None and self._duration_ns:
            self._t_end = start + self._duration_ns
        self._publish(now, start)
        self.pacer.ran(self.t_next, now)
        self.t_next += self._period
        if self.t_next < now:  # fell behind by more than a period: the samples missed are skipped
            self.t_next = now + self._period
        return self.t_next if self._t_end is None or self.t_next <= self._t_end else NEVER_NS
