"""The emulator as a node (`hil.executor`): the arm's events at their times, each command taken at its
arrival, after the arm's own events of that instant; its description answered on the bus."""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import numpy as np

from hil import injection
from hil.codec import MsgType, codec
from hil.errors import DecodeError
from hil.executor import Context, Delivery, Publisher
from hil.injection import Deliverer, Injection
from hil.keys import Keys
from hil.messages import FaultCode, joint_state_layout, tf_message
from hil.runtime import LISTENERS_WAIT_NS, LISTENING_POLL_NS, FaultReporter
from services.arm_emulator.arm import Arm, ArmOutputs, ArmParts
from services.arm_emulator.profile import EmulatorProfile

__all__ = ["COMMAND_PRIORITY", "TICK_PRIORITY", "ArmNode", "RosTopics"]

NAME = "emulator"
TICK_PRIORITY: Final = 0
"""The arm's own events first at an instant: what it publishes then is published before anything else."""
COMMAND_PRIORITY: Final = 3
"""A command due at an instant is taken after the arm's own events and after the controller has run at
that instant: its tick at a command's arrival runs before the command."""


@dataclass(frozen=True)
class RosTopics:
    """On the rmw_zenoh wire, the arm's two extra topics' keys (and their type)."""

    command_array: str
    """Commands as a ros2_control forward_position_controller takes them (Float64MultiArray)."""
    array_type: str
    tf_static: str


@dataclass
class ArmNode:
    """The arm of `parts` under `profile` on the keys of `keys`; each command due `delay_ns` after it was
    published. With `state_file`, the joint positions are kept there; with injections, bus faults on the
    state it publishes and on the commands it receives."""

    parts: ArmParts
    profile: EmulatorProfile
    keys: Keys
    delay_ns: int
    state_file: Path | None = None
    inject_state: Injection = field(default_factory=Injection)
    inject_commands: Injection = field(default_factory=Injection)
    ros: RosTopics | None = None
    name: str = NAME

    def __post_init__(self) -> None:
        self.log = logging.getLogger(NAME)
        self.arm: Arm | None = None
        self.faults: FaultReporter | None = None
        self._ctx: Context | None = None
        self._last = 0
        """When the arm last ran its events."""
        self._due = -1
        """When its next events are: the one timer of its own that counts."""
        self._held: list[tuple[int, bytes, bytes | None]] = []
        """Commands that came before the arm started: taken at their arrival once it has."""
        self._deliverers: list[tuple[str, Deliverer[object]]] = []
        self._listened_by = 0

    def start(self, ctx: Context) -> None:
        k, arm = self.keys, self.parts.arm
        self._ctx = ctx
        self.faults = FaultReporter(ctx.publisher(k.faults, MsgType.FAULT), NAME, self.log)
        self.joints, self.pose = ctx.publisher(k.joints), ctx.publisher(k.ee_pose)
        self.truth = ctx.publisher(k.truth_ee_pose)
        self.outputs = ArmOutputs(
            joints=self.joints,
            pose=self.pose,
            truth=self.truth,
            tf=ctx.publisher(k.tf),
            description=ctx.publisher(k.robot_description),
            faults=self.faults,
            soon=ctx.soon,
        )
        if self.inject_state.active:
            for what, pub in (("pose", self.pose), ("joints", self.joints)):
                self._deliverers.append((what, injection.inject(pub, self.inject_state, ctx)))  # type: ignore[arg-type]
        take = self._take
        if self.inject_commands.active:
            faulty: Deliverer[tuple[bytes, bytes | None]] = Deliverer(
                self.inject_commands, lambda c: self._take_now(*c), ctx
            )
            self._deliverers.append(("commands", faulty))  # type: ignore[arg-type]
            take = lambda sample: faulty.push((sample.payload, sample.attachment))  # noqa: E731
        ctx.subscribe(k.command, take, self.delay_ns, COMMAND_PRIORITY, refused=self._refused)
        self._tf_static: Publisher | None = None
        if self.ros is not None:
            self._array = codec(self.ros.array_type)
            self._command_in = joint_state_layout(arm.joint_names, with_velocity=False)
            array_take = self._take_array
            ctx.subscribe(self.ros.command_array, array_take, self.delay_ns, COMMAND_PRIORITY, refused=self._refused)
            self._tf_static = ctx.publisher(self.ros.tf_static, MsgType.TF)
        description = self.parts.description
        ctx.queryable(k.robot_description, lambda: description)
        a, s, c = self.profile.actuation, self.profile.sensor, self.profile.calibration
        self.log.info(
            "profile %s: latency %.2f ms (+- %.2f %s), velocity limits %s, sensor %.0f Hz (+%.1f ms), "
            "noise %.3g mm / %.3g deg, drops %.1f%%, calibration %s, seed %d",
            self.profile.name, a.latency_s * 1e3, a.latency_jitter_s * 1e3, a.latency_distribution,
            "on" if a.velocity_limits else "off", s.rate_hz, s.latency_s * 1e3, s.noise_position_m * 1e3,
            s.noise_orientation_deg, s.drop_probability * 100,
            "off-nominal" if any(c.link_offsets_m + c.joint_offsets_deg) else "nominal", self.profile.seed,
        )  # fmt: skip
        for what, spec in (("state", self.inject_state), ("commands", self.inject_commands)):
            if spec.active:
                self.log.warning("injecting bus faults on the %s: %s", what, spec.describe())
        self._listened_by = ctx.now_ns() + LISTENERS_WAIT_NS
        ctx.at(ctx.now_ns(), self._begin, TICK_PRIORITY)

    def _begin(self) -> None:
        """Once someone listens (a controller, a recorder, a view; at most `LISTENERS_WAIT_NS`): the arm
        starts, so that its first samples reach those already listening."""
        assert self._ctx is not None and self.faults is not None
        ctx, now = self._ctx, self._ctx.now_ns()
        listened = self.joints.remote() or self.pose.remote() or self.truth.matched()
        if not listened and now < self._listened_by:
            ctx.at(now + LISTENING_POLL_NS, self._begin, TICK_PRIORITY)
            return
        if self._tf_static is not None:  # the world -> base transform, latched
            nominal = self.parts.nominal
            self._tf_static.put(
                tf_message(now, nominal.link_names[:1], nominal.link_poses(np.zeros(self.parts.arm.dof))[:1]), -1, now
            )
        self.arm = Arm(self.parts, self.profile, self.outputs, self.keys.command, now, self.state_file)
        self._last = now
        for command in self._held:
            self.arm.accept(*command)
        self._held.clear()
        self._set(now)

    def _set(self, wake: int) -> None:
        assert self._ctx is not None
        if wake != self._due:
            self._due = wake
            self._ctx.at(wake, functools.partial(self._run, wake), TICK_PRIORITY)

    def _run(self, due: int) -> None:
        assert self._ctx is not None and self.arm is not None
        if due != self._due:
            return  # a timer the arm has moved since
        now = self._last = self._ctx.now_ns()
        self._set(self.arm.run_due(now))

    def _take(self, sample: Delivery) -> None:
        # it arrived when it reached the process, not a wake-up of this thread later; and not before the
        # arm's last events, which have run
        self._take_now(sample.payload, sample.attachment, max(sample.arrived_ns, self._last))

    def _take_now(self, payload: bytes, attachment: bytes | None, arrived_ns: int | None = None) -> None:
        assert self._ctx is not None
        now = self._ctx.now_ns() if arrived_ns is None else arrived_ns
        if self.arm is None:
            self._held.append((now, payload, attachment))
            return
        self.arm.accept(now, payload, attachment)
        self._set(self.arm.run_due(self._last))  # when it next has something to do, this command taken in

    def _take_array(self, sample: Delivery) -> None:
        """A command as a ros2_control forward_position_controller sends it (Float64MultiArray, joint
        order), stamped on arrival: the same command from then on."""
        assert self._ctx is not None and self.faults is not None and self.ros is not None
        key, dof = self.ros.command_array, self.parts.arm.dof
        try:
            positions = np.asarray(self._array.decode(sample.payload, key).data, dtype=np.float64)
        except DecodeError as exc:
            self.faults.report(self._ctx.now_ns(), key, FaultCode.UNDECODABLE, str(exc))
            return
        if positions.shape != (dof,):
            reason = f"expected {dof} joint positions in joint order, got {positions.size}"
            self.faults.report(self._ctx.now_ns(), key, FaultCode.WRONG_JOINT_COUNT, reason)
            return
        self._take_now(self._command_in.encode(self._ctx.now_ns(), positions), sample.attachment)

    def _refused(self, key: str, code: str, reason: str) -> None:
        assert self._ctx is not None and self.faults is not None
        self.faults.report(self._ctx.now_ns(), key, code, reason)

    def health(self, now: int) -> dict[str, float]:
        return self.arm.health(now) if self.arm is not None else {}

    def close(self) -> int:
        assert self.faults is not None
        self.log.info(
            "stopping after %d samples, %d commands applied, %d faults",
            self.joints.seq, self.parts.motion.applied, self.faults.count,
        )  # fmt: skip
        for what, deliverer in self._deliverers:
            deliverer.close()  # what it still holds is lost, and its counts are final
            self.log.info("bus faults on the %s: %s", what, deliverer.injector.stats)
        return 0
