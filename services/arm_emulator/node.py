"""The emulator as a node of the virtual-time executor (`hil.executor`): the arm's events at their times,
each command taken at its arrival, after the arm's own events of that instant, as the rounds of
`hil.simtime` take them."""

from __future__ import annotations

import logging

from hil.codec import MsgType
from hil.executor import Context, Delivery, Rank
from hil.keys import Keys
from hil.runtime import FaultReporter
from services.arm_emulator.arm import Arm, ArmOutputs, ArmParts
from services.arm_emulator.profile import EmulatorProfile

__all__ = ["ArmNode"]

NAME = "emulator"


class ArmNode:
    name = NAME

    def __init__(self, parts: ArmParts, profile: EmulatorProfile, keys: Keys, delay_ns: int) -> None:
        self.parts, self.profile, self.keys, self.delay_ns = parts, profile, keys, delay_ns
        self.log = logging.getLogger(NAME)
        self.arm: Arm | None = None
        self.faults: FaultReporter | None = None
        self._ctx: Context | None = None
        self._last = 0
        """When the arm last ran its events."""
        self._due = -1
        """When its next events are: the one timer of its own that counts."""

    def start(self, ctx: Context) -> None:
        k = self.keys
        self._ctx = ctx
        self.faults = FaultReporter.over(ctx.publisher(k.faults, MsgType.FAULT), NAME, self.log)
        outputs = ArmOutputs(
            joints=ctx.publisher(k.joints),
            pose=ctx.publisher(k.ee_pose),
            truth=ctx.publisher(k.truth_ee_pose),
            tf=ctx.publisher(k.tf),
            description=ctx.publisher(k.robot_description),
            faults=self.faults,
            soon=ctx.soon,
        )
        self.arm = Arm(self.parts, self.profile, outputs, k.command, ctx.now_ns())
        ctx.subscribe(k.command, self._command, delay_ns=self.delay_ns, rank=Rank.TAKEN)
        self._last = ctx.now_ns()
        self._set(ctx.now_ns())

    def _set(self, wake: int) -> None:
        assert self._ctx is not None
        if wake != self._due:
            self._due = wake
            self._ctx.at(wake, self._run, Rank.SOURCE)

    def _run(self) -> None:
        assert self._ctx is not None and self.arm is not None
        now = self._ctx.now_ns()
        if now != self._due:
            return  # a timer the arm has moved since
        self._last = now
        self._set(self.arm.run_due(now))

    def _command(self, sample: Delivery) -> None:
        assert self._ctx is not None and self.arm is not None
        self.arm.accept(self._ctx.now_ns(), sample.payload, sample.attachment)
        self._set(self.arm.run_due(self._last))  # when it next has something to do, this command taken in

    def close(self) -> int:
        assert self.arm is not None and self.faults is not None
        self.log.info(
            "stopping after %d samples, %d commands applied, %d faults",
            self.arm.out.joints.seq,
            self.arm.motion.applied,
            self.faults.count,
        )
        return 0
