"""The owner of virtual time on one namespace: it starts time once every participant has joined, ends it
after `--duration`, and publishes /clock meanwhile (`hil.lockstep`; in one process, `hil.clock`)."""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

from hil.bus import BusConfig
from hil.clock import SIM_EPOCH_NS
from hil.codec import MsgType, codec
from hil.errors import ConfigError
from hil.executor import NEVER_NS, Node
from services.clock.node import ClockNode

__all__ = ["ClockConfig", "add_arguments", "config_from_args", "prepare"]

NAME = "clock"


@dataclass(frozen=True)
class ClockConfig:
    participants: tuple[str, ...] = ("trajectory", "emulator", "controller")
    observers: tuple[str, ...] = ()
    """Services that take no part in the rounds but must listen before the first (a recorder)."""
    duration_s: float | None = None
    """Virtual seconds to grant; None: until stopped."""
    start_ns: int = SIM_EPOCH_NS
    join_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        if not self.participants or any(not p or "/" in p or "*" in p for p in self.participants):
            raise ConfigError("participants", f"must be plain names, got {self.participants!r}")
        if any(not p or "/" in p or "*" in p or p in self.participants for p in self.observers):
            raise ConfigError("observers", f"must be plain names, none a participant, got {self.observers!r}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError("duration", f"must be positive, got {self.duration_s}")
        if self.start_ns <= 0:
            raise ConfigError("start", f"must be a positive time in ns since the epoch, got {self.start_ns}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = ClockConfig()
    parser.add_argument(
        "--participants",
        default=",".join(d.participants),
        help="services that take part in every round, comma-separated (default %(default)s)",
    )
    parser.add_argument(
        "--observers",
        default="",
        help="services to wait for that take no part in the rounds (a recorder), comma-separated (default none)",
    )
    parser.add_argument("--duration", type=float, help="virtual seconds to grant, then stop (default: until stopped)")
    parser.add_argument("--start", type=int, default=d.start_ns, metavar="NS", help="virtual time's start, ns")


def config_from_args(args: argparse.Namespace) -> ClockConfig:
    participants = tuple(p.strip() for p in args.participants.split(",") if p.strip())
    observers = tuple(p.strip() for p in args.observers.split(",") if p.strip())
    return ClockConfig(participants, observers, duration_s=args.duration, start_ns=args.start)


def prepare(config: ClockConfig, bus: BusConfig) -> list[Node]:
    if bus.clock != "sim":
        raise ConfigError("clock", "the clock owns virtual time: give --clock sim")
    keys = bus.keys()
    until = NEVER_NS if config.duration_s is None else config.start_ns + round(config.duration_s * 1e9)
    return [ClockNode(keys.clock, config.start_ns, until, _clock_payload, config.participants + config.observers)]


def _clock_payload(t_ns: int) -> bytes:
    c = codec(MsgType.CLOCK)
    time_type = codec("builtin_interfaces/msg/Time").cls
    sec, nanosec = divmod(t_ns, 1_000_000_000)
    return c.encode(c.cls(clock=time_type(sec=sec, nanosec=nanosec)))
