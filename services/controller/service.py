"""The controller process: runs a controller against the arm over the bus, one probe at a time.

Each configuration a step asks for is commanded with a fresh sequence number and paired with the pose
measured after it: by the arm's acknowledgement (`--match ack`, the contract's attachment) or, for an
arm that gives none, by waiting for its joint state to settle at the target (`--match settle`).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final, Protocol

import numpy as np
import numpy.typing as npt
import zenoh

from hil import rmw
from hil.bus import Attachment, BusConfig
from hil.clock import NEVER_NS, Clock, SharedClock
from hil.codec import MsgType, codec, header_stamp_ns, typestore
from hil.container import Component
from hil.errors import ConfigError, DecodeError, MessageError
from hil.messages import (
    FaultCode,
    controller_status,
    joint_positions,
    joint_state_layout,
    pose_layout,
    read_pose,
)
from hil.realtime import Lateness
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
from services.controller.interface import Measurement, Vector
from services.controller.matching import MATCHING, AckMatcher, Matcher, SettleMatcher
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

    def wait(self, stop: threading.Event, poll_s: float = 0.005) -> bytes | None:
        """The newest payload, waiting for the first one; None if stopped first."""
        while (payload := self.poll()) is None:
            if self._clock.idle(stop, poll_s):
                return None
        return payload

    def wait_next(self, stop: threading.Event) -> bytes | None:
        """The first payload to arrive from now on (what is held may come from a publisher that is gone)."""
        self.forget()
        return self.wait(stop)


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
        self._next = max(self._next, self._sim.visible(self._key))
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


class ReferenceVelocity:
    """The reference's velocity over its last `window_s`, from the stamped samples the loop has seen."""

    def __init__(self, window_s: float = 0.02) -> None:
        self.window_ns = round(window_s * 1e9)
        self.samples: list[tuple[int, Vector]] = []

    def update(self, t_ns: int, x: Vector) -> Vector:
        if self.samples and t_ns < self.samples[-1][0] - self.window_ns:
            self.samples.clear()  # the stamps went back (a restarted or replayed source): start again
        if not self.samples or t_ns > self.samples[-1][0]:
            self.samples.append((t_ns, x))
        while len(self.samples) > 2 and self.samples[0][0] < t_ns - self.window_ns:
            self.samples.pop(0)
        (t0, x0), (t1, x1) = self.samples[0], self.samples[-1]
        return (x1 - x0) / ((t1 - t0) * 1e-9) if t1 > t0 else np.zeros(3)


def make_matcher(config: ControllerConfig, arm: ArmSpec) -> Matcher:
    if config.match == "settle":
        return SettleMatcher(arm.joint_names, config.settle_tolerance_rad)
    return AckMatcher()


class CommandEncoder(Protocol):
    def encode(self, t_ns: int, values: npt.ArrayLike) -> bytes: ...


class PositionArray:
    """A command as a ros2_control forward_position_controller takes it: the positions in joint order,
    with no stamp (the arm takes it as it comes)."""

    def __init__(self) -> None:
        self._codec = codec(rmw.EXTRA_TOPICS[rmw.COMMAND_ARRAY][1])
        self._layout = typestore().types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)

    def encode(self, t_ns: int, values: npt.ArrayLike) -> bytes:
        return self._codec.encode(self._codec.cls(layout=self._layout, data=np.asarray(values, dtype=np.float64)))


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
    velocity = ReferenceVelocity()
    keys = bus.keys()
    pose_in = pose_layout()  # as the emulator and the trajectory send them: read in place
    joints_codec = codec(MsgType.JOINT_STATE)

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

        def decode_pose(payload: bytes, key: str) -> Measurement | None:
            try:
                _, position, orientation = read_pose(payload, key, pose_in)
                return Measurement(position, orientation)
            except DecodeError as exc:
                faults.report(clock.now_ns(), key, FaultCode.UNDECODABLE, str(exc))
            except MessageError as exc:
                faults.report(clock.now_ns(), key, exc.code, exc.reason)
            return None

        commanded = np.zeros(arm.dof)
        deadline_misses = 0  # poses not there within the measurement timeout, control periods missed
        ack_wait = Lateness()  # from sending a command to having the pose that answers it
        iteration = 0

        def health(now: int) -> dict[str, float]:
            values = {"steps": float(iteration), "deadline_misses": float(deadline_misses)}
            return values | ack_wait.values("ack_wait")

        reporter = HealthReporter(session, keys, NAME, clock, health)

        def resync() -> bool:
            """Take theta and x from the newest measurements; False if stopped first."""
            nonlocal commanded
            log.info("waiting for joint state on %s and pose on %s", keys.joints, keys.ee_pose)
            while True:
                raw_joints, raw_pose = joints.wait_next(stop), pose.wait_next(stop)  # from a live arm
                if raw_joints is None or raw_pose is None:
                    return False
                try:
                    theta = joint_positions(joints_codec.decode(raw_joints, keys.joints), arm.joint_names)
                except DecodeError as exc:
                    faults.report(clock.now_ns(), keys.joints, FaultCode.UNDECODABLE, str(exc))
                except MessageError as exc:
                    faults.report(clock.now_ns(), keys.joints, exc.code, exc.reason)
                else:
                    m = decode_pose(raw_pose, keys.ee_pose)
                    if m is not None:
                        controller.reset(theta, m)
                        commanded = controller.theta.copy()
                        return True
                clock.idle(stop, 0.01)

        def move_and_measure(theta: Vector) -> Measurement | None:
            """Command theta and return the pose measured there; None after every retry timed out."""
            nonlocal commanded, deadline_misses
            motion_time = float(np.max(np.abs(theta - commanded) / arm.velocity))
            timeout = config.measurement_timeout_s + motion_time
            commanded = theta
            for _ in range(config.retries + 1):
                seq = pub_command.seq
                now = clock.now_ns()
                matcher.expect(seq, theta, now)
                pub_command.put_raw(command_out.encode(now, theta), command_seq=seq)
                payload = matcher.wait(timeout, clock)
                if stop.is_set():
                    return None
                if payload is not None:
                    ack_wait.add((clock.now_ns() - now) * 1e-9)
                    return decode_pose(payload, keys.ee_pose)
                deadline_misses += 1
                faults.report(
                    clock.now_ns(),
                    keys.ee_pose,
                    FaultCode.MEASUREMENT_TIMEOUT,
                    f"no pose after command {seq} within {timeout:.3f} s",
                    seq,
                )
            return None

        if not resync():
            reporter.close()
            return 0
        log.info("waiting for the reference on %s", keys.reference_pose)
        last_reference: bytes | None = None
        reference_pose: Measurement | None = None
        period_ns = round(1e9 / config.max_rate_hz) if config.max_rate_hz else 0
        next_step_ns = clock.now_ns()
        while not stop.is_set():
            while refused:  # from this thread, not Zenoh's
                faults.report(clock.now_ns(), *refused.popleft())
            if period_ns:
                if clock.sleep_until(next_step_ns, stop):
                    break
                next_step_ns = max(next_step_ns + period_ns, clock.now_ns())  # the next step's slot
            first = last_reference is None
            raw_reference = reference.wait(stop)
            if raw_reference is None:
                break
            if first:  # the periods start with the reference: the wait for it missed none
                next_step_ns = clock.now_ns() + period_ns
            if raw_reference is not last_reference:  # decoded (and a bad one reported) once per sample
                last_reference, reference_pose = raw_reference, decode_pose(raw_reference, keys.reference_pose)
            if reference_pose is None:
                clock.idle(stop, 0.01)
                continue
            x_r = reference_pose.position
            if config.lead_s:
                stamp = header_stamp_ns(raw_reference) or clock.now_ns()
                x_r = x_r + config.lead_s * velocity.update(stamp, x_r)
            started, started_ns = time.perf_counter(), clock.now_ns()
            compute = 0.0
            step = controller.step(x_r)
            try:
                t = time.perf_counter()
                theta = next(step)
                compute += time.perf_counter() - t
                while True:
                    m = move_and_measure(theta)
                    if m is None:
                        step.close()
                        break
                    t = time.perf_counter()
                    theta = step.send(m)
                    compute += time.perf_counter() - t
            except StopIteration as done:
                compute += time.perf_counter() - t
                iteration += 1
                duration = time.perf_counter() - started
                if clock.virtual:  # the step's time is virtual; its compute time has no place in a repeatable run
                    duration, compute = (clock.now_ns() - started_ns) * 1e-9, 0.0
                at = clock.now_ns()
                status = controller_status(at, config.controller, iteration, done.value, duration, compute)
                clock.soon(functools.partial(pub_status.put, status, -1, at))  # no one waits for it
                if period_ns and at > next_step_ns:  # the step overran into the periods after its own
                    deadline_misses += (at - next_step_ns) // period_ns + 1
                continue
            if not stop.is_set() and not resync():
                break
            next_step_ns = clock.now_ns()  # after a resynchronisation the periods start again
        reporter.close()
        log.info("stopping after %d steps, %d commands, %d faults", iteration, pub_command.seq, faults.count)
        return 0

    return run
