"""The arm emulator process: the iiwa 14 behind the arm-endpoint contract of `schemas/README.md`."""

from __future__ import annotations

import argparse
import math
import threading
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import zenoh

from hil.bus import Attachment, BusConfig, open_session
from hil.clock import Clock, RealClock
from hil.codec import MsgType, codec
from hil.errors import DecodeError, MessageError
from hil.keys import Keys
from hil.kinematics import Kinematics
from hil.messages import FaultCode, joint_positions, joint_state, pose_stamped, string
from hil.robot import ArmSpec, read_urdf
from hil.runtime import FaultReporter, SeqPublisher, payload_of, setup_logging
from services.arm_emulator.model import Actuator, EmulatorParams, PoseSensor, quat_xyzw

__all__ = ["EmulatorConfig", "add_arguments", "config_from_args", "main"]

NAME = "emulator"
DESCRIPTION_PERIOD_NS = 1_000_000_000


@dataclass(frozen=True)
class EmulatorConfig:
    params: EmulatorParams = field(default_factory=EmulatorParams)
    urdf: str | None = None
    """Path of the arm's URDF; None for the project's iiwa 14."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = EmulatorParams()
    parser.add_argument("--urdf", help="URDF of the arm (default: the project's iiwa 14)")
    parser.add_argument("--latency", type=float, default=d.latency_s, help="actuation latency, s (default %(default)s)")
    parser.add_argument(
        "--sensor-rate", type=float, default=d.sensor_rate_hz, help="sensor rate, Hz (default %(default)s)"
    )
    parser.add_argument(
        "--noise-position", type=float, default=d.noise_position_m, help="position noise std, m (default %(default)s)"
    )
    parser.add_argument(
        "--noise-orientation",
        type=float,
        default=math.degrees(d.noise_orientation_rad),
        help="orientation noise std, deg (default %(default)s)",
    )
    parser.add_argument("--seed", type=int, default=d.seed, help="noise seed (default %(default)s)")


def config_from_args(args: argparse.Namespace) -> EmulatorConfig:
    params = EmulatorParams(
        latency_s=args.latency,
        sensor_rate_hz=args.sensor_rate,
        noise_position_m=args.noise_position,
        noise_orientation_rad=math.radians(args.noise_orientation),
        seed=args.seed,
    )
    return EmulatorConfig(params=params, urdf=args.urdf)


def main(config: EmulatorConfig, bus: BusConfig, stop: threading.Event, clock: Clock | None = None) -> int:
    log = setup_logging(NAME)
    clock = clock or RealClock()
    params = config.params
    urdf = read_urdf(config.urdf)
    arm = ArmSpec.from_urdf(urdf)
    kin = Kinematics(urdf)
    if kin.dof != arm.dof:
        log.error("URDF has %d actuated joints but %d configuration variables", arm.dof, kin.dof)
        return 1
    rng = np.random.default_rng(params.seed)
    actuator = Actuator(arm, np.zeros(arm.dof), params.latency_s)
    sensor = PoseSensor(params, rng)
    keys = Keys(bus.ns)
    command_codec = codec(MsgType.JOINT_STATE)
    description = codec(MsgType.STRING).encode(string(urdf))

    inbox: deque[tuple[int, bytes, bytes | None]] = deque()

    def on_command(sample: zenoh.Sample) -> None:
        inbox.append((clock.now_ns(), *payload_of(sample)))

    def on_description_query(query: zenoh.Query) -> None:
        query.reply(keys.robot_description, description)

    with open_session(bus) as session:
        faults = FaultReporter(session, keys, NAME, log)
        pub_joints = SeqPublisher(session, keys.joints, MsgType.JOINT_STATE)
        pub_pose = SeqPublisher(session, keys.ee_pose, MsgType.POSE_STAMPED)
        pub_truth = SeqPublisher(session, keys.truth_ee_pose, MsgType.POSE_STAMPED)
        pub_description = SeqPublisher(session, keys.robot_description, MsgType.STRING)
        _subscriber = session.declare_subscriber(keys.command, on_command)
        _queryable = session.declare_queryable(keys.robot_description, on_description_query)
        _token = session.liveliness().declare_token(keys.alive(NAME))
        log.info(
            "emulating %d-joint arm on %s: latency %.2f ms, sensor %.0f Hz, noise %.3g mm / %.3g deg, seed %d",
            arm.dof,
            bus.ns,
            params.latency_s * 1e3,
            params.sensor_rate_hz,
            params.noise_position_m * 1e3,
            math.degrees(params.noise_orientation_rad),
            params.seed,
        )
        period = params.sensor_period_ns
        t_tick = clock.now_ns()
        t_description = t_tick
        while not stop.is_set():
            now = clock.now_ns()
            while inbox:
                t_arrival, payload, attachment = inbox.popleft()
                att = Attachment.from_bytes(attachment)
                seq = att.command_seq if att is not None else -1
                try:
                    q_cmd = joint_positions(command_codec.decode(payload, keys.command), arm.joint_names)
                except DecodeError as exc:
                    faults.report(now, keys.command, FaultCode.UNDECODABLE, str(exc), seq)
                    continue
                except MessageError as exc:
                    faults.report(now, keys.command, exc.code, exc.reason, seq)
                    continue
                actuator.submit(t_arrival, seq, q_cmd)
            actuator.advance(now)
            oMee = kin.ee_pose(actuator.q)
            p_meas, q_meas = sensor.measure(oMee)
            reflected = actuator.applied_seq
            pub_pose.put(pose_stamped(now, p_meas, q_meas), reflected)
            pub_joints.put(joint_state(now, arm.joint_names, actuator.q), reflected)
            pub_truth.put(pose_stamped(now, oMee.translation, quat_xyzw(oMee.rotation)), reflected)
            if now >= t_description:
                pub_description.put_raw(description)
                t_description = now + DESCRIPTION_PERIOD_NS
            t_tick += period
            if t_tick < now:  # fell behind by more than a period: skip the missed samples
                t_tick = now + period
            clock.sleep_until(t_tick, stop)
        log.info(
            "stopping after %d samples, %d commands applied, %d faults", pub_pose.seq, actuator.applied, faults.count
        )
    return 0
