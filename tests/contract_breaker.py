"""A deliberately faulty arm endpoint for the conformance tests: instant motion, optionally without
saturating commands into the joint limits, optionally at a wrong state rate.

    python -m tests.contract_breaker --connect ENDPOINT [--ignore-limits] [--rate HZ]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pinocchio as pin
import zenoh

from hil.bus import Attachment, BusConfig, open_session
from hil.clock import RealClock
from hil.codec import MsgType, codec
from hil.errors import DecodeError, MessageError
from hil.kinematics import Kinematics
from hil.messages import FaultCode, fault, joint_positions, joint_state_layout, pose_layout, stamp_ns, string
from hil.realtime import Pacer
from hil.robot import ArmSpec, read_urdf
from hil.runtime import HealthReporter, SeqPublisher, stop_on_signals


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", required=True)
    parser.add_argument("--ignore-limits", action="store_true")
    parser.add_argument("--rate", type=float, default=1000.0)
    args = parser.parse_args()
    stop = stop_on_signals()
    urdf = read_urdf()
    arm, kin = ArmSpec.from_urdf(urdf), Kinematics(urdf)
    bus = BusConfig(connect=(args.connect,))
    keys = bus.keys()
    q, reached = np.zeros(arm.dof), -1
    inbox: list[tuple[int, bytes, bytes | None]] = []

    def on_command(sample: zenoh.Sample) -> None:  # a command's age is judged on arrival, as the emulator does
        raw = sample.attachment
        inbox.append((time.time_ns(), sample.payload.to_bytes(), raw.to_bytes() if raw else None))

    with open_session(bus) as session:
        pubs = {
            k: SeqPublisher(session, getattr(keys, k), t)
            for k, t in [("joints", MsgType.JOINT_STATE), ("ee_pose", MsgType.POSE_STAMPED), ("faults", MsgType.FAULT)]
        }
        description = codec(MsgType.STRING).encode(string(urdf))
        _sub = session.declare_subscriber(keys.command, on_command)
        _q = session.declare_queryable(
            keys.robot_description, lambda query: query.reply(keys.robot_description, description)
        )
        pose_out, joints_out = pose_layout(), joint_state_layout(arm.joint_names, with_velocity=False)
        t_next = time.time_ns()
        period = round(1e9 / args.rate)
        pacer = Pacer(period, t_next)  # it says when this machine keeps it from its rate, as the emulator does
        reporter = HealthReporter(session, keys, "breaker", RealClock(), lambda now: pacer.values(now, "sensor_"))
        while not stop.is_set():
            now = time.time_ns()
            while inbox:
                arrived, payload, attachment = inbox.pop(0)
                att = Attachment.from_bytes(attachment)
                seq = att.command_seq if att else -1
                try:
                    msg = codec(MsgType.JOINT_STATE).decode(payload)
                    target = joint_positions(msg, arm.joint_names)
                except DecodeError as exc:
                    code, reason = FaultCode.UNDECODABLE, str(exc)
                except MessageError as exc:
                    code, reason = exc.code, exc.reason
                else:
                    if abs(arrived - stamp_ns(msg)) > 50_000_000:
                        code, reason = FaultCode.STALE_COMMAND, "stale"
                    else:
                        if not args.ignore_limits:
                            if np.any(target != arm.saturate(target)):
                                code, reason = FaultCode.OUT_OF_LIMITS, "saturated"
                                pubs["faults"].put(fault(now, "breaker", keys.command, code, reason, seq))
                            target = arm.saturate(target)
                        q, reached = target, seq
                        continue
                pubs["faults"].put(fault(now, "breaker", keys.command, code, reason, seq))
            pubs["ee_pose"].put_raw(pose_out.encode(now, pin.SE3ToXYZQUAT(kin.ee_pose(q))), reached)
            pubs["joints"].put_raw(joints_out.encode(now, q), reached)
            pacer.ran(t_next, now)
            t_next += period
            if t_next < now:  # fell behind (a busy machine): skip the samples missed, as the emulator does
                t_next = now + period
            stop.wait(max(0.0, (t_next - time.time_ns()) * 1e-9))
        reporter.close()


if __name__ == "__main__":
    main()
