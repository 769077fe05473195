"""The trajectory process: publishes the reference pose x_r(t) at a fixed rate."""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

from hil.bus import BusConfig
from hil.errors import ConfigError
from hil.executor import Node
from services.trajectory.node import References, TrajectoryNode
from services.trajectory.paths import load_scenario

__all__ = ["References", "TrajectoryConfig", "add_arguments", "config_from_args", "prepare"]

NAME = "trajectory"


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


def prepare(config: TrajectoryConfig, bus: BusConfig) -> list[Node]:
    if config.duration_s and bus.clock == "sim":
        raise ConfigError("duration", "in virtual time the clock's --duration ends the run")
    path = load_scenario(config.scenario, config.period_s, config.radius_m)
    period = round(1e9 / config.rate_hz)
    return [TrajectoryNode(path, bus.keys(), period, config.path_start_ns, round(config.duration_s * 1e9))]
