"""The emulated arm as a component: commands in, samples out, at the times it is told. It holds no thread,
no session and no clock: whoever runs it (the emulator service on the bus, an executor in a process, a
test) hands it each command with its arrival time (`accept`) and runs it up to a time (`run_due`), which
says when it next has something to do.

What it publishes goes to the publishers it is handed (`ArmOutputs`): each takes a payload, the command
it acknowledges and the time it is published at, and numbers it. The truth and the transforms go through
`soon`: no one in the control loop reads them, so they need not hold it up.
"""

from __future__ import annotations

import functools
import json
import os
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Protocol

import numpy as np
import pinocchio as pin

from hil.bus import Attachment
from hil.codec import MsgType, codec
from hil.errors import ConfigError, DecodeError, MessageError
from hil.kinematics import Kinematics
from hil.messages import FaultCode, joint_state_layout, pose_layout, read_joint_positions, string, tf_message
from hil.realtime import Lateness, Pacer, latency_p99_s
from hil.robot import ArmSpec, read_urdf
from services.arm_emulator.model import Motion, PoseSensor, Vector, limit_step, true_kinematics
from services.arm_emulator.profile import EmulatorProfile

__all__ = [
    "LIMIT_TOLERANCE_RAD",
    "STATE_PERIOD_NS",
    "Arm",
    "ArmOutputs",
    "ArmParts",
    "Faults",
    "Publishing",
    "arm_parts",
    "hold_position",
    "streams",
]

LIMIT_TOLERANCE_RAD: Final = 1e-9
STATE_PERIOD_NS: Final = 20_000_000
"""How often the state file is rewritten: what a restart can lose of the arm's last motion."""


class Publishing(Protocol):
    """A publisher of one key: numbers each sample (`seq`), stamped as published at `at_ns`."""

    key: str
    seq: int

    def put_raw(self, payload: bytes, command_seq: int = -1, at_ns: int | None = None) -> None: ...


class Faults(Protocol):
    count: int

    def report(self, t_ns: int, key: str, code: str, reason: str, command_seq: int = -1) -> None: ...


@dataclass(frozen=True)
class ArmOutputs:
    """Where the arm's samples go."""

    joints: Publishing
    pose: Publishing
    truth: Publishing
    tf: Publishing
    description: Publishing
    faults: Faults
    soon: Callable[[Callable[[], None]], None]
    """Publish later, once the control loop is not held up by it (the truth, the transforms)."""


@dataclass(frozen=True)
class ArmParts:
    """The arm's models, built once from its nominal URDF and its profile (`arm_parts`)."""

    arm: ArmSpec
    nominal: Kinematics
    """What the description publishes, and the transforms: the nominal model."""
    truth: Kinematics
    """Where the flange truly is: the nominal model with the profile's calibration error."""
    joint_offsets: Vector
    motion: Motion
    sensor: PoseSensor
    description: bytes
    """The robot_description payload: the nominal URDF (the true model stays here)."""


def arm_parts(profile: EmulatorProfile, urdf: str | None = None, q0: Vector | None = None) -> ArmParts:
    """The models of the arm of nominal URDF `urdf` (a path; None: the project's iiwa 14) under `profile`,
    holding `q0` (default: home) until its first command. The latency jitter and the sensor's noise and
    drops each draw from a generator of their own (`streams`): what the sensor measures at a tick does not
    depend on how many commands came before it, so the same run comes out whichever order a runtime takes
    a command and a tick of about the same time in."""
    text = read_urdf(urdf)
    arm = ArmSpec.from_urdf(text)
    nominal = Kinematics(text)
    if nominal.dof != arm.dof:
        raise ConfigError("urdf", f"{arm.dof} actuated joints but {nominal.dof} configuration variables")
    profile.calibration.check_dof(arm.dof)
    truth, joint_offsets = true_kinematics(text, profile.calibration)
    jitter, noise = streams(profile.seed)
    motion = Motion(arm, np.zeros(arm.dof) if q0 is None else q0, profile.actuation, jitter)
    description = codec(MsgType.STRING).encode(string(text))
    return ArmParts(arm, nominal, truth, joint_offsets, motion, PoseSensor(profile.sensor, noise), description)


def streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """The generators of the actuation's latency jitter and of the pose sensor, from one seed."""
    jitter, noise = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(jitter), np.random.default_rng(noise)


def hold_position(path: Path, q: Vector) -> None:
    """Write the positions atomically: a reader sees the old file or the new one, never half of one."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"position": [float(v) for v in q]}))
    os.replace(tmp, path)


class Arm:
    """The iiwa 14 behind the arm-endpoint contract, as events.

    `accept` checks a command and submits it to the motion model at its arrival time (a fault for each
    that is refused, saturated or cut); `run_due(now)` runs the sensor's ticks, the delayed poses, the
    transforms and the description due by `now`, and returns when something next is (with a sensor
    that samples on reach, also when the motion next reaches a target)."""

    def __init__(
        self,
        parts: ArmParts,
        profile: EmulatorProfile,
        outputs: ArmOutputs,
        command_key: str,
        started_ns: int,
        state_file: Path | None = None,
    ) -> None:
        arm, nominal = parts.arm, parts.nominal
        self.arm, self.nominal, self.truth, self.joint_offsets = arm, nominal, parts.truth, parts.joint_offsets
        self.profile, self.motion, self.sensor, self.out = profile, parts.motion, parts.sensor, outputs
        self.command_key, self.description, self.state_file = command_key, parts.description, state_file
        a, s, p = profile.actuation, profile.sensor, profile.publishing
        self.command_in = joint_state_layout(arm.joint_names, with_velocity=False)  # as controllers send them
        self.pose_out = pose_layout()  # the state is encoded in place: the same bytes, no object per sample
        self.joints_out = joint_state_layout(arm.joint_names, with_velocity=True)
        self.links = nominal.link_names
        self.tf_codec = codec(MsgType.TF)
        self.expiry_ns = round(a.command_expiry_s * 1e9)
        self.sensor_latency_ns = round(s.latency_s * 1e9)
        self.period = s.period_ns
        self.tf_period = round(1e9 / p.tf_rate_hz) if p.tf_rate_hz else 0
        self.description_period = round(p.description_period_s * 1e9)
        self.on_reach = s.on_reach
        self.started_ns = started_ns
        self.t_tick = self.t_tf = self.t_description = self.t_state = started_ns
        self.pacer = Pacer(self.period, started_ns)  # the sensor's schedule, kept or not
        self.command_latency = Lateness()  # from a command's stamp to its first acknowledgement, motion aside
        self.sent: dict[int, int] = {}  # stamps of the commands accepted and not yet acknowledged, by sequence
        self.actuation_p99 = latency_p99_s(a.latency_s, a.latency_jitter_s, a.latency_distribution)
        self.oldest_allowed = started_ns - round(a.start_guard_s * 1e9)
        self.newest_stamp = self.oldest_allowed
        self.poses: deque[tuple[int, bytes, int]] = deque()  # (publish at, payload, reached) of delayed poses
        self.last_sampled_seq = -1
        self.acked = (-1, 0)
        """The newest command a pose has acknowledged, and when that pose was published."""
        self.state_times: deque[int] = deque(maxlen=1024)
        """When the latest joint states were published."""
        self.previous_tick: Vector | None = None
        """The joint positions the last tick published."""

    # Events

    def accept(self, t_arrival: int, payload: bytes, attachment: bytes | None) -> None:
        """A command that arrived at `t_arrival`: checked, then moving the arm after its latency."""
        faults, key, arm = self.out.faults, self.command_key, self.arm
        att = Attachment.from_bytes(attachment)
        seq = -1 if att is None else (att.command_seq if att.gid is None else att.seq)  # rmw_zenoh: its own
        try:
            stamp, q_cmd = read_joint_positions(payload, key, self.command_in, arm.joint_names)
        except DecodeError as exc:
            faults.report(t_arrival, key, FaultCode.UNDECODABLE, str(exc), seq)
            return
        except MessageError as exc:
            faults.report(t_arrival, key, exc.code, exc.reason, seq)
            return
        if stamp < self.oldest_allowed:
            faults.report(
                t_arrival, key, FaultCode.STALE_COMMAND, "stamped before the arm started: a stale controller", seq
            )
            return
        if self.expiry_ns and abs(t_arrival - stamp) > self.expiry_ns:
            faults.report(
                t_arrival,
                key,
                FaultCode.STALE_COMMAND,
                f"stamp is {(t_arrival - stamp) * 1e-6:.1f} ms off the arm's clock "
                f"(expiry {self.expiry_ns * 1e-6:.0f} ms)",
                seq,
            )
            return
        if stamp <= self.newest_stamp:  # a link that duplicates or reorders must not move the arm back
            faults.report(
                t_arrival,
                key,
                FaultCode.STALE_COMMAND,
                f"stamped {(self.newest_stamp - stamp) * 1e-6:.3f} ms before the newest command: "
                + ("a duplicate" if stamp == self.newest_stamp else "out of order"),
                seq,
            )
            return
        self.newest_stamp = stamp
        outside = (q_cmd > arm.upper + LIMIT_TOLERANCE_RAD) | (q_cmd < arm.lower - LIMIT_TOLERANCE_RAD)
        if outside.any():
            joints = ", ".join(arm.joint_names[i] for i in np.flatnonzero(outside))
            faults.report(t_arrival, key, FaultCode.OUT_OF_LIMITS, f"saturated into the position limits: {joints}", seq)
        a = self.profile.actuation
        previous, requested = self.motion.last_target, arm.saturate(q_cmd)
        q_cmd, limited = limit_step(previous, requested, a.max_step_rad)
        if limited:
            largest = float(np.max(np.abs(requested - previous)))
            faults.report(
                t_arrival,
                key,
                FaultCode.STEP_LIMITED,
                f"a step of {largest:.3g} rad was cut to the {a.max_step_rad:g} rad limit",
                seq,
            )
        self.motion.submit(t_arrival, seq, q_cmd)
        if seq >= 0:
            self.sent[seq] = stamp

    def run_due(self, now: int) -> int:
        """Everything due at `now`; the next time something is."""
        motion = self.motion
        motion.advance(now)
        if now >= self.t_tick:
            self._sample(now)
            self.pacer.ran(self.t_tick, now)
            q = motion.position(now)
            if self.state_file is not None and now >= self.t_state and self.previous_tick is not None:
                # where it was: the state of the tick before, whose sample has left; this tick's may
                # still be in the bus's queue when a kill -9 comes, and then no one ever received it
                hold_position(self.state_file, self.previous_tick)
                self.t_state = now + STATE_PERIOD_NS
            self.previous_tick = q
            if self.tf_period and now >= self.t_tf:
                self.out.soon(functools.partial(self._publish_tf, now, q))
                self.t_tf = max(self.t_tf + self.tf_period, now)
            if now >= self.t_description:
                self.out.description.put_raw(self.description, -1, now)
                self.t_description = now + self.description_period
            self.t_tick += self.period
            if self.t_tick < now:  # fell behind by more than a period: skip the missed samples
                self.t_tick = now + self.period
        elif self.on_reach and motion.reached_seq(now) != self.last_sampled_seq:
            self._sample(now)
        self._publish_poses(now)
        wake = min(self.t_tick, self.poses[0][0]) if self.poses else self.t_tick
        if self.on_reach:
            event = motion.next_event_ns(now)
            wake = min(wake, event) if event is not None else wake
        return wake

    # What the events do

    def _sample(self, now: int) -> None:
        motion = self.motion
        q = motion.position(now)
        reached, motion_ns = motion.reached(now)
        if reached != self.last_sampled_seq and reached in self.sent:  # its first acknowledgement
            self.command_latency.add((now - self.sent[reached] - motion_ns) * 1e-9)
            for seq in [s for s in self.sent if s <= reached]:
                del self.sent[seq]
        self.last_sampled_seq = reached
        oMee = self.truth.ee_pose(q + self.joint_offsets)
        measured = self.sensor.measure(oMee)
        if measured is not None:
            pose = self.pose_out.encode(now, np.concatenate(measured))
            self.poses.append((now + self.sensor_latency_ns, pose, reached))
        self._publish_poses(now)
        joints = self.joints_out.encode(now, np.concatenate((q, motion.velocity(now))))
        self.out.joints.put_raw(joints, reached, now)
        self.state_times.append(now)
        self.out.soon(functools.partial(self._publish_truth, now, oMee, reached))  # no one in the loop reads it

    def _publish_truth(self, now: int, oMee: pin.SE3, reached: int) -> None:
        self.out.truth.put_raw(self.pose_out.encode(now, pin.SE3ToXYZQUAT(oMee)), reached, now)

    def _publish_poses(self, now: int) -> None:
        """The measured poses whose sensor latency has passed by `now`."""
        while self.poses and self.poses[0][0] <= now:
            due, payload, reached = self.poses.popleft()
            self.out.pose.put_raw(payload, reached, due)
            if reached != self.acked[0]:
                self.acked = (reached, due)

    def _publish_tf(self, now: int, q: Vector) -> None:
        self.out.tf.put_raw(self.tf_codec.encode(tf_message(now, self.links, self.nominal.link_poses(q))), -1, now)

    # What the loop asks of it

    def latest_command(self) -> int:
        """The newest command the motion has taken in (it may not have reached it yet)."""
        return self.motion.reached_at()[0]

    def waited_for(self, seen_ns: int, on_ack: bool, latest: int) -> int | None:
        """When the first sample a controller that has seen everything published up to `seen_ns` waits
        for was published after that, if one was: the pose acknowledging command `latest` (`on_ack`), or
        else any joint state."""
        if on_ack:
            reached, at = self.acked
            return at if latest >= 0 and reached == latest and at > seen_ns else None
        unseen = None
        for t in reversed(self.state_times):  # from the newest: only the few not seen yet are looked at
            if t <= seen_ns:
                break
            unseen = t
        return unseen

    def health(self, now: int) -> dict[str, float]:
        a = self.profile.actuation
        return {
            **self.pacer.values(now, "sensor_"),
            "actuation_latency_s": a.latency_s,
            "actuation_latency_p99_s": self.actuation_p99,
            **self.command_latency.values("command_latency"),
            "commands": float(self.motion.applied),
        }
