"""The controller process: runs a controller against the arm over the bus, one probe at a time.

Each configuration a step asks for is commanded with a fresh sequence number and paired with the pose
measured after it: by the arm's acknowledgement (`--match ack`, the contract's attachment) or, for an
arm that gives none, by waiting for its joint state to settle at the target (`--match settle`).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

import numpy as np
import numpy.typing as npt
import zenoh

from hil import rmw
from hil.bus import Attachment, BusConfig
from hil.clock import NEVER_NS, Clock, SharedClock
from hil.codec import MsgType, codec, header_stamp_ns, typestore
from hil.container import Component, Simulable
from hil.errors import ConfigError
from hil.messages import (
    joint_state_layout,
)
from hil.robot import ArmSpec, read_urdf
from hil.runtime import (
    FaultReporter,
    HealthReporter,
    SeqPublisher,
    declare_alive,
    open_clock,
    payload_of,
)
from hil.settings import override, read_settings
from hil.simtime import PairClock, SimClock
from services.controller.loop import CommandEncoder, ControlLoop, LoopConfig
from services.controller.matching import MATCHING, AckMatcher, Matcher, SettleMatcher
from services.controller.node import ControlNode
from services.controller.registry import CONTROLLERS, DEFAULT_CONTROLLER, ControllerSettings, make_controller

__all__ = ["ControllerConfig", "add_arguments", "config_from_args", "prepare"]

NAME = "controller"


COMMAND_FORMS: Final = ("joint_state", "array")


@dataclass(frozen=True)
class ControllerConfig:
    controller: str = DEFAULT_CONTROLLER
    settings: ControllerSettings = field(default_factory=ControllerSettings)
    seed: int = 0
    urdf: str | None = None
    """URDF to read joint names and limits from (never the kinematics); None for the project's iiwa 14."""
    match: str | None = None
    """How a pose is paired with the command before it: `ack` or `settle`; None for the wire's own (`ack`
    on the hil wire, `settle` on rmw_zenoh's, which carries no acknowledgement)."""
    settle_tolerance_rad: float = 1e-3
    """With `settle`: the joint state is at the target when every joint is this close, rad."""
    measurement_timeout_s: float = 0.1
    """Wait for the pose after a command, beyond the motion time the velocity limits imply, s."""
    retries: int = 3
    """Re-sends of one command before the step is abandoned and the controller resynchronises."""
    lead_s: float = 0.0
    """Aim at the reference this far ahead, extrapolated from its measured velocity, s (latency compensation)."""
    max_rate_hz: float = 0.0
    """Start control steps at most this often, as a fixed-period interface does (KUKA FRI: 1 to 10 ms);
    0: each step starts as soon as the one before it ends."""
    command_as: str = "joint_state"
    """`joint_state` (sensor_msgs/JointState with the joint names), or on the rmw_zenoh wire `array`: a
    std_msgs/Float64MultiArray in joint order on `/forward_position_controller/commands`, as a
    ros2_control forward_position_controller takes it."""

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ConfigError("controller", f"must be one of {', '.join(CONTROLLERS)}, got {self.controller!r}")
        if not (math.isfinite(self.lead_s) and 0.0 <= self.lead_s <= 1.0):
            raise ConfigError("lead", f"must be within [0, 1] s, got {self.lead_s}")
        if not (math.isfinite(self.max_rate_hz) and 0.0 <= self.max_rate_hz <= 100_000.0):
            raise ConfigError("max_rate", f"must be within [0, 100000] Hz, got {self.max_rate_hz}")
        if self.command_as not in COMMAND_FORMS:
            raise ConfigError("command_as", f"must be one of {', '.join(COMMAND_FORMS)}, got {self.command_as!r}")
        if self.match is not None and self.match not in MATCHING:
            raise ConfigError("match", f"must be one of {', '.join(MATCHING)}, got {self.match!r}")
        for name in ("settle_tolerance_rad", "measurement_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(name, f"must be positive, got {value}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = ControllerConfig()
    parser.add_argument("--controller", choices=CONTROLLERS, default=d.controller, help="(default %(default)s)")
    parser.add_argument(
        "--controller-config",
        metavar="FILE",
        help="TOML or YAML file overriding hyper-parameters, by controller section (baornn, secant, twin, ...)",
    )
    parser.add_argument("--c1", type=float, help="baornn: antenna length per metre of error, rad/m (eq. 16)")
    parser.add_argument("--c2", type=float, help="baornn: step size over antenna length (eq. 17)")
    parser.add_argument(
        "--lead", type=float, default=d.lead_s, help="aim at the reference this far ahead, s (default %(default)s)"
    )
    parser.add_argument(
        "--max-rate",
        type=float,
        default=d.max_rate_hz,
        metavar="HZ",
        help="start steps at most this often, Hz (default 0: as fast as measurements come)",
    )
    parser.add_argument("--seed", type=int, default=d.seed, help="seed of the search directions (default %(default)s)")
    parser.add_argument("--urdf", help="URDF for joint names and limits (default: the project's iiwa 14)")
    parser.add_argument(
        "--match",
        choices=MATCHING,
        default=d.match,
        help="pair a pose with its command by acknowledgement or by the joint state settling "
        "(default: ack, or settle with --wire rmw_zenoh)",
    )
    parser.add_argument(
        "--command-as",
        choices=COMMAND_FORMS,
        default=d.command_as,
        help="send commands as JointState, or (with --wire rmw_zenoh) as the Float64MultiArray a ros2_control "
        "forward_position_controller takes (default %(default)s)",
    )
    parser.add_argument(
        "--settle-tolerance",
        type=float,
        default=d.settle_tolerance_rad,
        help="with --match settle: joint distance to the target that counts as arrived, rad (default %(default)s)",
    )
    parser.add_argument(
        "--measurement-timeout",
        type=float,
        default=d.measurement_timeout_s,
        help="wait for a pose beyond the motion time, s, before re-sending (default %(default)s)",
    )


def config_from_args(args: argparse.Namespace) -> ControllerConfig:
    settings = ControllerSettings()
    if args.controller_config:
        settings = override(settings, read_settings(args.controller_config))
    paper = {k: v for k, v in (("c1", args.c1), ("c2", args.c2)) if v is not None}
    if paper:
        settings = override(settings, {"baornn": paper})
    return ControllerConfig(
        controller=args.controller,
        settings=settings,
        lead_s=args.lead,
        max_rate_hz=args.max_rate,
        seed=args.seed,
        urdf=args.urdf,
        match=args.match,
        command_as=args.command_as,
        settle_tolerance_rad=args.settle_tolerance,
        measurement_timeout_s=args.measurement_timeout,
    )


class Newest:
    """The newest payload on one key, as the control loop takes it: `poll` and `forget` per kind."""

    payload: bytes | None = None
    _clock: Clock

    def poll(self) -> bytes | None:
        """The newest payload received so far, or None if none has arrived."""
        raise NotImplementedError

    def forget(self) -> None:
        """Drop what is held, so that only what arrives from now on counts."""
        raise NotImplementedError


class RingNewest(Newest):
    """Held in a Zenoh ring of one: no Python runs per sample. `also` is called with each sample's
    payload and attachment (the pose matcher)."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        clock: Clock,
        also: Callable[[bytes, bytes | None], None] | None = None,
    ) -> None:
        self._clock = clock
        self._ring = session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
        self._also: object = None
        if also is None:
            return
        if not isinstance(clock, SharedClock):
            self._also = session.declare_subscriber(key, lambda s: also(*payload_of(s)))
            return
        # on a thread shared with the arm: taken from a channel whenever the thread waits, after the arm's
        # loop has run, so the pose that answers a command is matched with no thread hand-off
        channel = session.declare_subscriber(key, zenoh.handlers.FifoChannel(CHANNEL_CAPACITY))

        def drain(now: int) -> int:
            while (sample := channel.try_recv()) is not None:
                also(*payload_of(sample))
            return NEVER_NS

        self._also = channel
        clock.share(drain)

    def poll(self) -> bytes | None:
        sample = self._ring.try_recv()
        if sample is not None:
            self.payload = sample.payload.to_bytes()
        return self.payload

    def forget(self) -> None:
        self._ring.try_recv()
        self.payload = None


class VirtualNewest(Newest):
    """In virtual time: a channel keeps the samples until the clock's barrier takes them in. A sample is due
    once it has been handed over (`visible`), its stamp has come (the trajectory publishes ahead) and
    the bus delay since it was published has passed; the newest is the newest due, and `also` gets
    each sample once it is due, in order."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        clock: SimClock,
        also: Callable[[bytes, bytes | None], None] | None = None,
    ) -> None:
        self._clock = self._sim = clock
        self._key = key
        self._also_fn = also
        self._held: deque[tuple[int, int, bytes, bytes | None]] = deque(maxlen=HELD)  # index, due, sample
        self._count = self._fed = self._next = 0  # all taken in and read by the control loop's thread
        self._channel = session.declare_subscriber(key, zenoh.handlers.FifoChannel(CHANNEL_CAPACITY))
        clock.drained_by(self._drain)
        clock.on_round(self._feed)

    def _drain(self) -> None:
        while (sample := self._channel.try_recv()) is not None:
            self._on_sample(sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload, attachment = payload_of(sample)
        published = Attachment.time_of(attachment) or 0
        due = max(header_stamp_ns(payload) or 0, published + self._sim.delay_ns)
        self._held.append((self._count, due, payload, attachment))
        self._count += 1
        self._sim.received(self._key)

    def _feed(self) -> None:
        if self._also_fn is None:
            return
        now, visible = self._sim.now_ns(), self._sim.visible(self._key)
        first = self._held[0][0] if self._held else 0  # indices are consecutive
        for i in range(max(self._fed, first), min(visible, first + len(self._held))):
            _, due, payload, attachment = self._held[i - first]
            if due > now:
                break
            self._also_fn(payload, attachment)
            self._fed = i + 1

    def poll(self) -> bytes | None:
        """Samples are taken in the order they were published, up to the first one not yet due."""
        now, visible = self._sim.now_ns(), self._sim.visible(self._key)
        if self._held:
            first = self._held[0][0]
            i = max(self._next, first) - first
            while i < len(self._held):
                index, due, payload, _ = self._held[i]
                if index >= visible or due > now:
                    break
                self.payload = payload
                i += 1
            self._next = first + i
        return self.payload

    def forget(self) -> None:
        """What is due by now is dropped; what comes due later counts, whether or not it has come yet."""
        now = self._sim.now_ns()
        if self._held:
            first = self._held[0][0]
            i = max(self._next, first) - first
            while i < len(self._held) and self._held[i][1] <= now:
                i += 1
            self._next = first + i
        self.payload = None


def newest(
    session: zenoh.Session, key: str, clock: Clock, also: Callable[[bytes, bytes | None], None] | None = None
) -> Newest:
    """The newest payload on `key`, on the clock's terms."""
    if isinstance(clock, SimClock):
        return VirtualNewest(session, key, clock, also)
    return RingNewest(session, key, clock, also)


def checked(
    check: rmw.SampleCheck,
    take: Callable[[bytes, bytes | None], None],
    refused: deque[tuple[str, str, str]],
) -> Callable[[bytes, bytes | None], None]:
    """`take`, for the samples `check` finds good; (key, code, reason) of the others into `refused`."""

    def on_sample(payload: bytes, attachment: bytes | None) -> None:
        refusal = check.refusal(check.key, attachment)
        if refusal is None:
            take(payload, attachment)
        else:
            refused.append((check.key, *refusal))

    return on_sample


HELD = 4096
"""Samples a virtual-time subscription keeps: more than the trajectory publishes ahead."""
CHANNEL_CAPACITY = 65_536
"""Samples a virtual-time subscription's channel holds until taken in: far more than one round brings
(a full channel would hold up the bus's receiving thread)."""


def make_matcher(config: ControllerConfig, arm: ArmSpec) -> Matcher:
    if config.match == "settle":
        return SettleMatcher(arm.joint_names, config.settle_tolerance_rad)
    return AckMatcher()


class PositionArray:
    """A command as a ros2_control forward_position_controller takes it: the positions in joint order,
    with no stamp (the arm takes it as it comes)."""

    def __init__(self) -> None:
        self._codec = codec(rmw.EXTRA_TOPICS[rmw.COMMAND_ARRAY][1])
        self._layout = typestore().types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)

    def encode(self, t_ns: int, values: npt.ArrayLike) -> bytes:
        return self._codec.encode(self._codec.cls(layout=self._layout, data=np.asarray(values, dtype=np.float64)))


def drive(loop: ControlLoop, clock: Clock, matcher: Matcher, stop: threading.Event) -> None:
    """Run `loop` on `clock` until it ends or `stop` is set: each of its waits a wait of the clock's, for
    the matcher's pose on a wait for it."""
    wait = loop.start()
    while wait is not None and not stop.is_set():
        if wait.on_match:
            clock.wait_until(matcher.event, wait.until_ns)
        elif clock.sleep_until(wait.until_ns, stop):
            break
        if stop.is_set():
            break
        wait = loop.resume()
    loop.close()


def prepare(config: ControllerConfig, bus: BusConfig) -> Component:
    log = logging.getLogger(NAME)
    if config.match is None:
        config = dataclasses.replace(config, match="settle" if bus.wire == "rmw_zenoh" else "ack")
    elif config.match == "ack" and bus.wire == "rmw_zenoh":
        raise ConfigError("match", "the rmw_zenoh wire carries no acknowledgement of commands: use --match settle")
    if config.command_as == "array" and bus.wire != "rmw_zenoh":
        raise ConfigError("command_as", "array commands are ros2_control's: give --wire rmw_zenoh")
    urdf = read_urdf(config.urdf)
    arm = ArmSpec.from_urdf(urdf)
    virtual = bus.clock == "sim"
    controller = make_controller(config.controller, config.settings, arm, config.seed, urdf, virtual=virtual)
    matcher = make_matcher(config, arm)
    keys = bus.keys()

    def run(session: zenoh.Session, stop: threading.Event) -> int:
        clock = open_clock(bus, session, NAME, stop, peer="emulator")
        if isinstance(clock, PairClock):
            clock.acknowledged = config.match == "ack"
        faults = FaultReporter(session, keys, NAME, log, clock)
        faults.watch_types(session, clock)
        if config.command_as == "array":
            array_key = bus.ros_names().key(rmw.COMMAND_ARRAY)
            pub_command = SeqPublisher(session, array_key, None, clock=clock, node=NAME)
            command_out: CommandEncoder = PositionArray()
        else:
            pub_command = SeqPublisher(session, keys.command, MsgType.JOINT_STATE, clock=clock)
            command_out = joint_state_layout(arm.joint_names, with_velocity=False)
        pub_status = SeqPublisher(session, keys.status, MsgType.CONTROLLER_STATUS, clock=clock)
        reference = newest(session, keys.reference_pose, clock)
        on_joints: Callable[[bytes, bytes | None], None] | None = (
            matcher.on_joints if config.match == "settle" else None
        )
        on_pose: Callable[[bytes, bytes | None], None] = matcher.on_pose
        refused: deque[tuple[str, str, str]] = deque()
        if rmw.graph_of(session) is not None:  # the arm's samples as rmw_zenoh promises them, or a fault
            on_joints = on_joints and checked(rmw.SampleCheck(keys.joints), on_joints, refused)
            on_pose = checked(rmw.SampleCheck(keys.ee_pose), on_pose, refused)
        joints = newest(session, keys.joints, clock, on_joints)
        pose = newest(session, keys.ee_pose, clock, on_pose)
        _alive = declare_alive(session, bus, NAME)
        if isinstance(clock, SimClock):
            clock.listen([keys.reference_pose, keys.joints, keys.ee_pose])
            clock.join()
        log.info(
            "%s on %s, matching poses by %s, lead %.1f ms", config.controller, bus.ns, config.match, config.lead_s * 1e3
        )
        loop = ControlLoop(
            LoopConfig(
                name=config.controller, reference_key=keys.reference_pose, joints_key=keys.joints,
                pose_key=keys.ee_pose, measurement_timeout_s=config.measurement_timeout_s, retries=config.retries,
                lead_s=config.lead_s, max_rate_hz=config.max_rate_hz, virtual=clock.virtual,
            ),
            controller, arm, matcher, (reference, joints, pose), pub_command, command_out, pub_status, faults,
            clock.now_ns, clock.soon, log, refused,
        )  # fmt: skip
        reporter = HealthReporter(session, keys, NAME, clock, loop.health)
        drive(loop, clock, matcher, stop)
        reporter.close()
        log.info("stopping after %d steps, %d commands, %d faults", loop.iteration, pub_command.seq, faults.count)
        return 0

    on_executor = bus.wire == "hil" and config.command_as == "joint_state"
    delay_ns = round(bus.sim_delay_s * 1e9)
    settle = config.match == "settle"
    loop_config = LoopConfig(
        name=config.controller, reference_key=keys.reference_pose, joints_key=keys.joints, pose_key=keys.ee_pose,
        measurement_timeout_s=config.measurement_timeout_s, retries=config.retries, lead_s=config.lead_s,
        max_rate_hz=config.max_rate_hz, virtual=True,
    )  # fmt: skip

    def node() -> ControlNode:
        """The loop as a node of the virtual-time executor runs it."""
        return ControlNode(loop_config, controller, arm, matcher, keys, delay_ns, settle, log)

    return Simulable(run, node if virtual and on_executor else None)
