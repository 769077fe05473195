"""The controller process: runs a controller against the arm over the bus, one probe at a time.

Each configuration a step asks for is commanded with a fresh sequence number and paired with the pose
measured after it: by the arm's acknowledgement (`--match ack`, the contract's attachment) or, for an
arm that gives none, by waiting for its joint state to settle at the target (`--match settle`).
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from hil.bus import BusConfig, open_session
from hil.clock import Clock, RealClock
from hil.codec import MsgType, codec
from hil.errors import ConfigError, DecodeError, MessageError
from hil.messages import FaultCode, controller_status, joint_positions, joint_state, pose_position
from hil.robot import ArmSpec, read_urdf
from hil.runtime import FaultReporter, SeqPublisher, payload_of, setup_logging
from services.controller.baornn import Baornn, BaornnParams
from services.controller.interface import Controller, Vector
from services.controller.matching import MATCHING, AckMatcher, Matcher, SettleMatcher

__all__ = ["ControllerConfig", "add_arguments", "config_from_args", "main"]

NAME = "controller"
CONTROLLERS = ("baornn",)


@dataclass(frozen=True)
class ControllerConfig:
    controller: str = "baornn"
    baornn: BaornnParams = field(default_factory=BaornnParams)
    seed: int = 0
    urdf: str | None = None
    """URDF to read joint names and limits from (never the kinematics); None for the project's iiwa 14."""
    match: str = "ack"
    """How a pose is paired with the command before it: `ack` or `settle`."""
    settle_tolerance_rad: float = 1e-3
    """With `settle`: the joint state is at the target when every joint is this close, rad."""
    measurement_timeout_s: float = 0.1
    """Wait for the pose after a command, beyond the motion time the velocity limits imply, s."""
    retries: int = 3
    """Re-sends of one command before the step is abandoned and the controller resynchronises."""

    def __post_init__(self) -> None:
        if self.match not in MATCHING:
            raise ConfigError("match", f"must be one of {', '.join(MATCHING)}, got {self.match!r}")
        for name in ("settle_tolerance_rad", "measurement_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(name, f"must be positive, got {value}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = ControllerConfig()
    parser.add_argument("--controller", choices=CONTROLLERS, default=d.controller, help="(default %(default)s)")
    parser.add_argument(
        "--c1", type=float, default=d.baornn.c1, help="antenna length per metre of error, rad/m (eq. 16)"
    )
    parser.add_argument("--c2", type=float, default=d.baornn.c2, help="step size over antenna length (eq. 17)")
    parser.add_argument("--seed", type=int, default=d.seed, help="seed of the search directions (default %(default)s)")
    parser.add_argument("--urdf", help="URDF for joint names and limits (default: the project's iiwa 14)")
    parser.add_argument(
        "--match",
        choices=MATCHING,
        default=d.match,
        help="pair a pose with its command by acknowledgement or by the joint state settling (default %(default)s)",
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
    return ControllerConfig(
        controller=args.controller,
        baornn=BaornnParams(c1=args.c1, c2=args.c2),
        seed=args.seed,
        urdf=args.urdf,
        match=args.match,
        settle_tolerance_rad=args.settle_tolerance,
        measurement_timeout_s=args.measurement_timeout,
    )


class Newest:
    """The newest payload on a key, held in a Zenoh ring of one: no Python runs per sample."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._subscriber = session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
        self.payload: bytes | None = None

    def poll(self) -> bytes | None:
        """The newest payload received so far, or None if none has arrived."""
        sample = self._subscriber.try_recv()
        if sample is not None:
            self.payload = sample.payload.to_bytes()
        return self.payload

    def wait(self, stop: threading.Event, poll_s: float = 0.005) -> bytes | None:
        """The newest payload, waiting for the first one; None if stopped first."""
        while (payload := self.poll()) is None:
            if stop.wait(poll_s):
                return None
        return payload


def make_controller(config: ControllerConfig, arm: ArmSpec) -> Controller:
    rng = np.random.default_rng(config.seed)
    return Baornn(arm, config.baornn, rng)


def make_matcher(config: ControllerConfig, arm: ArmSpec) -> Matcher:
    if config.match == "settle":
        return SettleMatcher(arm.joint_names, config.settle_tolerance_rad)
    return AckMatcher()


def main(config: ControllerConfig, bus: BusConfig, stop: threading.Event, clock: Clock | None = None) -> int:
    log = setup_logging(NAME)
    clock = clock or RealClock()
    arm = ArmSpec.from_urdf(read_urdf(config.urdf))
    controller = make_controller(config, arm)
    matcher = make_matcher(config, arm)
    keys = bus.keys()
    pose_codec = codec(MsgType.POSE_STAMPED)
    joints_codec = codec(MsgType.JOINT_STATE)

    def on_pose(sample: zenoh.Sample) -> None:
        matcher.on_pose(*payload_of(sample))

    def on_joints(sample: zenoh.Sample) -> None:
        matcher.on_joints(*payload_of(sample))

    with open_session(bus) as session:
        faults = FaultReporter(session, keys, NAME, log)
        pub_command = SeqPublisher(session, keys.command, MsgType.JOINT_STATE)
        pub_status = SeqPublisher(session, keys.status, MsgType.CONTROLLER_STATUS)
        reference, joints, pose = (Newest(session, k) for k in (keys.reference_pose, keys.joints, keys.ee_pose))
        _matching = [session.declare_subscriber(keys.ee_pose, on_pose)]
        if config.match == "settle":
            _matching.append(session.declare_subscriber(keys.joints, on_joints))
        _token = session.liveliness().declare_token(keys.alive(NAME))
        log.info("%s on %s, matching poses by %s", config.controller, bus.ns, config.match)

        def decode_position(payload: bytes, key: str) -> Vector | None:
            try:
                return pose_position(pose_codec.decode(payload, key))
            except DecodeError as exc:
                faults.report(clock.now_ns(), key, FaultCode.UNDECODABLE, str(exc))
            except MessageError as exc:
                faults.report(clock.now_ns(), key, exc.code, exc.reason)
            return None

        commanded = np.zeros(arm.dof)

        def resync() -> bool:
            """Take theta and x from the newest measurements; False if stopped first."""
            nonlocal commanded
            log.info("waiting for joint state on %s and pose on %s", keys.joints, keys.ee_pose)
            while True:
                raw_joints, raw_pose = joints.wait(stop), pose.wait(stop)
                if raw_joints is None or raw_pose is None:
                    return False
                try:
                    theta = joint_positions(joints_codec.decode(raw_joints, keys.joints), arm.joint_names)
                except DecodeError as exc:
                    faults.report(clock.now_ns(), keys.joints, FaultCode.UNDECODABLE, str(exc))
                except MessageError as exc:
                    faults.report(clock.now_ns(), keys.joints, exc.code, exc.reason)
                else:
                    x = decode_position(raw_pose, keys.ee_pose)
                    if x is not None:
                        controller.reset(theta, x)
                        commanded = controller.theta.copy()
                        return True
                stop.wait(0.01)

        def move_and_measure(theta: Vector) -> Vector | None:
            """Command theta and return the position measured there; None after every retry timed out."""
            nonlocal commanded
            motion_time = float(np.max(np.abs(theta - commanded) / arm.velocity))
            timeout = config.measurement_timeout_s + motion_time
            commanded = theta
            for _ in range(config.retries + 1):
                seq = pub_command.seq
                now = clock.now_ns()
                matcher.expect(seq, theta, now)
                pub_command.put(joint_state(now, arm.joint_names, theta), command_seq=seq)
                payload = matcher.wait(timeout)
                if stop.is_set():
                    return None
                if payload is not None:
                    return decode_position(payload, keys.ee_pose)
                faults.report(
                    clock.now_ns(),
                    keys.ee_pose,
                    FaultCode.MEASUREMENT_TIMEOUT,
                    f"no pose after command {seq} within {timeout:.3f} s",
                    seq,
                )
            return None

        if not resync():
            return 0
        log.info("waiting for the reference on %s", keys.reference_pose)
        iteration = 0
        while not stop.is_set():
            raw_reference = reference.wait(stop)
            if raw_reference is None:
                break
            x_r = decode_position(raw_reference, keys.reference_pose)
            if x_r is None:
                stop.wait(0.01)
                continue
            started = time.perf_counter()
            step = controller.step(x_r)
            try:
                theta = next(step)
                while True:
                    x = move_and_measure(theta)
                    if x is None:
                        step.close()
                        break
                    theta = step.send(x)
            except StopIteration as done:
                iteration += 1
                pub_status.put(
                    controller_status(
                        clock.now_ns(), config.controller, iteration, done.value, time.perf_counter() - started
                    )
                )
                continue
            if not stop.is_set() and not resync():
                break
        log.info("stopping after %d steps, %d commands, %d faults", iteration, pub_command.seq, faults.count)
    return 0
