"""A deliberately faulty arm endpoint for the conformance tests: instant motion, optionally without
saturating commands into the joint limits, optionally at a wrong state rate. A node of its own on the
executor, on the wall clock, as any arm endpoint could be.

    python -m tests.contract_breaker --connect ENDPOINT [--ignore-limits] [--rate HZ]
"""

from __future__ import annotations

import argparse

import numpy as np
import pinocchio as pin

from hil.bus import Attachment, BusConfig, open_session
from hil.clock import WallClock
from hil.codec import MsgType, codec
from hil.edge import ZenohEdge
from hil.errors import DecodeError, MessageError
from hil.executor import Context, Delivery, Executor, Publisher
from hil.keys import Keys
from hil.kinematics import Kinematics
from hil.messages import FaultCode, fault, joint_positions, joint_state_layout, pose_layout, stamp_ns, string
from hil.realtime import Pacer
from hil.robot import ArmSpec, read_urdf
from hil.runtime import HealthNode, stop_on_signals


class Breaker:
    name = "breaker"

    def __init__(self, keys: Keys, rate_hz: float, ignore_limits: bool) -> None:
        urdf = read_urdf()
        self.arm, self.kin, self.keys, self.ignore_limits = (
            ArmSpec.from_urdf(urdf),
            Kinematics(urdf),
            keys,
            ignore_limits,
        )
        self.description = codec(MsgType.STRING).encode(string(urdf))
        self.period = round(1e9 / rate_hz)
        self.q, self.reached = np.zeros(self.arm.dof), -1
        self.pose_out, self.joints_out = pose_layout(), joint_state_layout(self.arm.joint_names, with_velocity=False)

    def start(self, ctx: Context) -> None:
        self.ctx = ctx
        self.joints = ctx.publisher(self.keys.joints)
        self.pose = ctx.publisher(self.keys.ee_pose)
        self.faults: Publisher = ctx.publisher(self.keys.faults, MsgType.FAULT)
        ctx.subscribe(self.keys.command, self.on_command)
        ctx.queryable(self.keys.robot_description, lambda: self.description)
        self.t_next = ctx.now_ns()
        self.pacer = Pacer(self.period, self.t_next)  # it says when this machine keeps it from its rate
        ctx.at(self.t_next, self.tick)

    def on_command(self, sample: Delivery) -> None:  # a command's age is judged on arrival, as the emulator does
        now, arm = self.ctx.now_ns(), self.arm
        att = Attachment.from_bytes(sample.attachment)
        seq = att.command_seq if att else -1
        try:
            msg = codec(MsgType.JOINT_STATE).decode(sample.payload)
            target = joint_positions(msg, arm.joint_names)
        except DecodeError as exc:
            code, reason = FaultCode.UNDECODABLE, str(exc)
        except MessageError as exc:
            code, reason = exc.code, exc.reason
        else:
            if abs(now - stamp_ns(msg)) <= 50_000_000:
                if not self.ignore_limits and np.any(target != arm.saturate(target)):
                    self.faults.put(fault(now, "breaker", self.keys.command, FaultCode.OUT_OF_LIMITS, "saturated", seq))
                    target = arm.saturate(target)
                self.q, self.reached = target, seq
                return
            code, reason = FaultCode.STALE_COMMAND, "stale"
        self.faults.put(fault(now, "breaker", self.keys.command, code, reason, seq))

    def tick(self) -> None:
        now = self.ctx.now_ns()
        self.pose.put_raw(self.pose_out.encode(now, pin.SE3ToXYZQUAT(self.kin.ee_pose(self.q))), self.reached)
        self.joints.put_raw(self.joints_out.encode(now, self.q), self.reached)
        self.pacer.ran(self.t_next, now)
        self.t_next += self.period
        if self.t_next < now:  # fell behind (a busy machine): skip the samples missed, as the emulator does
            self.t_next = now + self.period
        self.ctx.at(self.t_next, self.tick)

    def health(self, now: int) -> dict[str, float]:
        return self.pacer.values(now, "sensor_")

    def close(self) -> int:
        return 0


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", required=True)
    parser.add_argument("--ignore-limits", action="store_true")
    parser.add_argument("--rate", type=float, default=1000.0)
    args = parser.parse_args()
    stop = stop_on_signals()
    bus = BusConfig(connect=(args.connect,))
    breaker = Breaker(bus.keys(), args.rate, args.ignore_limits)
    with open_session(bus) as session:
        Executor(WallClock(), ZenohEdge(session)).run([breaker, HealthNode(breaker, bus.keys())], stop)


if __name__ == "__main__":
    main()
