"""The controller process: runs a controller against the arm over the bus, one probe at a time.

Each configuration a step asks for is commanded with a fresh sequence number, and only a pose sample
whose attachment says it reflects that command is paired with it.
"""

from __future__ import annotations

import argparse
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from hil.bus import Attachment, BusConfig, open_session
from hil.clock import Clock, RealClock
from hil.codec import MsgType, codec
from hil.errors import DecodeError, MessageError
from hil.keys import Keys
from hil.messages import FaultCode, controller_status, joint_positions, joint_state, pose_position
from hil.robot import ArmSpec, read_urdf
from hil.runtime import FaultReporter, SeqPublisher, setup_logging
from services.controller.baornn import Baornn, BaornnParams
from services.controller.interface import Controller, Vector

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
    measurement_timeout_s: float = 0.1
    """How long to wait for the pose that reflects a command before sending it again."""
    retries: int = 3
    """Re-sends of one command before the step is abandoned and the controller resynchronises."""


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
        "--measurement-timeout",
        type=float,
        default=d.measurement_timeout_s,
        help="wait for a command's pose sample before re-sending, s (default %(default)s)",
    )


def config_from_args(args: argparse.Namespace) -> ControllerConfig:
    return ControllerConfig(
        controller=args.controller,
        baornn=BaornnParams(c1=args.c1, c2=args.c2),
        seed=args.seed,
        urdf=args.urdf,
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


class CommandMatcher:
    """Pairs each command with the first pose sample that reflects it, via the samples' attachments."""

    def __init__(self) -> None:
        self.expected = -2  # never a command_seq: nothing matches before the first command
        self.payload: bytes | None = None
        self._event = threading.Event()

    def expect(self, seq: int) -> None:
        self._event.clear()
        self.payload = None
        self.expected = seq

    def __call__(self, sample: zenoh.Sample) -> None:
        raw = sample.attachment
        att = Attachment.from_bytes(raw.to_bytes() if raw is not None else None)
        if att is not None and att.command_seq == self.expected and not self._event.is_set():
            self.payload = sample.payload.to_bytes()
            self._event.set()

    def wait(self, timeout_s: float) -> bytes | None:
        return self.payload if self._event.wait(timeout_s) else None


def make_controller(config: ControllerConfig, arm: ArmSpec) -> Controller:
    rng = np.random.default_rng(config.seed)
    return Baornn(arm, config.baornn, rng)


def main(config: ControllerConfig, bus: BusConfig, stop: threading.Event, clock: Clock | None = None) -> int:
    log = setup_logging(NAME)
    clock = clock or RealClock()
    arm = ArmSpec.from_urdf(read_urdf(config.urdf))
    controller = make_controller(config, arm)
    keys = Keys(bus.ns)
    pose_codec = codec(MsgType.POSE_STAMPED)
    joints_codec = codec(MsgType.JOINT_STATE)
    matcher = CommandMatcher()

    with open_session(bus) as session:
        faults = FaultReporter(session, keys, NAME, log)
        pub_command = SeqPublisher(session, keys.command, MsgType.JOINT_STATE)
        pub_status = SeqPublisher(session, keys.status, MsgType.CONTROLLER_STATUS)
        reference, joints, pose = (Newest(session, k) for k in (keys.reference_pose, keys.joints, keys.ee_pose))
        _matching = session.declare_subscriber(keys.ee_pose, matcher)
        _token = session.liveliness().declare_token(keys.alive(NAME))

        def decode_position(payload: bytes, key: str) -> Vector | None:
            try:
                return pose_position(pose_codec.decode(payload, key))
            except DecodeError as exc:
                faults.report(clock.now_ns(), key, FaultCode.UNDECODABLE, str(exc))
            except MessageError as exc:
                faults.report(clock.now_ns(), key, exc.code, exc.reason)
            return None

        def resync() -> bool:
            """Take theta and x from the newest measurements; False if stopped first."""
            log.info("waiting for joint state and pose on %s", bus.ns)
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
                        return True
                stop.wait(0.01)

        def move_and_measure(theta: Vector) -> Vector | None:
            """Command theta and return the position measured there; None after every retry timed out."""
            for _ in range(config.retries + 1):
                seq = pub_command.seq
                matcher.expect(seq)
                pub_command.put(joint_state(clock.now_ns(), arm.joint_names, theta), command_seq=seq)
                payload = matcher.wait(config.measurement_timeout_s)
                if stop.is_set():
                    return None
                if payload is not None:
                    return decode_position(payload, keys.ee_pose)
                faults.report(
                    clock.now_ns(),
                    keys.ee_pose,
                    FaultCode.MEASUREMENT_TIMEOUT,
                    f"no pose reflecting command {seq} within {config.measurement_timeout_s} s",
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
