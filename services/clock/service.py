"""The clock owner: grants virtual time to the participants of one namespace, round by round (`hil.simtime`)."""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from dataclasses import dataclass

import zenoh

from hil.bus import BusConfig
from hil.codec import MsgType, codec
from hil.container import Component, Simulable
from hil.errors import ConfigError, HilError
from hil.runtime import SeqPublisher
from hil.simtime import SIM_EPOCH_NS, Grant, Ready, Schedule, grant_key, participant_key, ready_key
from services.clock.node import ClockNode

__all__ = ["ClockConfig", "add_arguments", "config_from_args", "prepare"]

NAME = "clock"
RESEND_S = 1.0
"""A round that no one answers within this much real time is granted again (a sample lost at start-up)."""
LEAVE_S = 0.3
"""Once time has ended, how long the clock waits at most for everyone to leave before it closes its session:
the last grant's time to reach them. Participants in the clock's own container keep their tokens until
it ends, and are waited for this long."""
SETTLE_S = 0.3
"""Wait after the last participant joins, so the bus knows every subscription before the first sample."""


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


@dataclass
class _Granted:
    """The owner's last grant, when it went out, and the /clock samples published so far."""

    grant: Grant | None = None
    sent_at: float = 0.0
    clock_samples: int = 0
    clock_time: int = -1


def prepare(config: ClockConfig, bus: BusConfig) -> Component:
    log = logging.getLogger(NAME)
    keys = bus.keys()
    until = None if config.duration_s is None else config.start_ns + round(config.duration_s * 1e9)
    schedule = Schedule(frozenset(config.participants), config.start_ns, until)
    lock = threading.Lock()
    ended = threading.Event()
    last = _Granted()

    def run(session: zenoh.Session, stop: threading.Event) -> int:
        block = zenoh.CongestionControl.BLOCK
        pub_grant = session.declare_publisher(grant_key(bus.ns), congestion_control=block)
        if bus.wire == "rmw_zenoh":  # a ROS 2 publisher, whose samples say the virtual time they are for
            ros_clock = SeqPublisher(session, keys.clock, None, node=NAME)

            def put_clock(payload: bytes, t_ns: int) -> None:
                ros_clock.put_raw(payload, at_ns=t_ns)
        else:
            pub_clock = session.declare_publisher(keys.clock, congestion_control=block)

            def put_clock(payload: bytes, t_ns: int) -> None:
                pub_clock.put(payload)

        def send(grant: Grant) -> None:
            if grant.t_ns != last.clock_time and not grant.end:  # /clock, as ROS 2 has it, once per instant
                put_clock(_clock_payload(*divmod(grant.t_ns, 1_000_000_000)), grant.t_ns)
                last.clock_samples += 1
                last.clock_time = grant.t_ns
            last.grant = Grant(grant.round, grant.t_ns, {**grant.expected, keys.clock: last.clock_samples}, grant.end)
            last.sent_at = time.monotonic()
            pub_grant.put(last.grant.encode())
            if grant.end:
                ended.set()

        def on_ready(sample: zenoh.Sample) -> None:
            try:
                ready = Ready.decode(sample.payload.to_bytes())
            except (ValueError, KeyError, TypeError):
                log.warning("ignored a malformed report on %s", sample.key_expr)
                return
            with lock:
                if ended.is_set():
                    return
                try:
                    grant = schedule.on_ready(ready, {keys.clock: last.clock_samples})
                except HilError as exc:
                    log.error("%s", exc)
                    stop.set()
                    return
                if grant is not None:
                    send(grant)

        _ready = session.declare_subscriber(ready_key(bus.ns, "*"), on_ready)
        log.info("waiting for %s on %s", ", ".join(config.participants + config.observers), bus.ns)
        _wait_for_participants(session, bus.ns, config, stop)
        if stop.wait(SETTLE_S):
            return 0
        started = time.monotonic()
        with lock:
            send(schedule.first({keys.clock: last.clock_samples}))
        log.info("granting virtual time%s", f" for {config.duration_s:g} s" if until else "")
        while not stop.is_set() and not ended.wait(0.1):
            with lock:  # a round no one answers is asked again (a sample lost while the bus settled)
                if last.grant is not None and time.monotonic() - last.sent_at > RESEND_S:
                    pub_grant.put(last.grant.encode())
                    last.sent_at = time.monotonic()
        elapsed = time.monotonic() - started
        reached = min(schedule.t_ns, until) if until is not None else schedule.t_ns
        virtual = (reached - config.start_ns) * 1e-9
        log.info(
            "granted %.3f s of virtual time in %.3f s (%.2f x real time), %d rounds",
            virtual, elapsed, virtual / elapsed if elapsed > 0 else math.inf, schedule.round,
        )  # fmt: skip
        _wait_for_everyone_to_leave(session, bus.ns, config, stop)  # the last grant reached them all
        return 0

    def node() -> ClockNode:
        assert until is not None
        return ClockNode(keys.clock, config.start_ns, until, lambda t: _clock_payload(*divmod(t, 1_000_000_000)))

    return Simulable(run, node if until is not None and bus.wire == "hil" else None)


def _wait_for_participants(session: zenoh.Session, ns: str, config: ClockConfig, stop: threading.Event) -> None:
    """Until every participant's and observer's token is on the bus; HilError naming those missing after the timeout."""
    deadline = time.monotonic() + config.join_timeout_s
    names = config.participants + config.observers
    wanted = {participant_key(ns, p) for p in names}
    while not stop.is_set():
        replies = session.liveliness().get(participant_key(ns, "*"), timeout=0.5)
        joined = {str(r.ok.key_expr) for r in replies if r.ok}
        if wanted <= joined:
            return
        if time.monotonic() > deadline:
            missing = sorted(p for p in names if participant_key(ns, p) not in joined)
            raise HilError(f"participants did not join within {config.join_timeout_s:.0f} s: {', '.join(missing)}")
        stop.wait(0.05)


def _wait_for_everyone_to_leave(session: zenoh.Session, ns: str, config: ClockConfig, stop: threading.Event) -> None:
    """Until no participant's or observer's token is left on the bus, at most `LEAVE_S`: each leaves
    once it has the last grant, so the session may then close without losing it."""
    deadline = time.monotonic() + LEAVE_S
    wanted = {participant_key(ns, p) for p in config.participants + config.observers}
    while not stop.is_set() and (left := deadline - time.monotonic()) > 0:
        replies = session.liveliness().get(participant_key(ns, "*"), timeout=left)  # within the bound too
        if not wanted & {str(r.ok.key_expr) for r in replies if r.ok}:
            return
        stop.wait(0.02)


def _clock_payload(sec: int, nanosec: int) -> bytes:
    c = codec(MsgType.CLOCK)
    time_type = codec("builtin_interfaces/msg/Time").cls
    return c.encode(c.cls(clock=time_type(sec=sec, nanosec=nanosec)))
