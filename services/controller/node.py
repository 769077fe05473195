"""The controller as a node of the virtual-time executor (`hil.executor`): its loop resumes at the time it
waits for, or at the time the pose it waits for is due, once every sample due by then has been handed
to it, as the rounds of `hil.simtime` hand them."""

from __future__ import annotations

import logging

from hil.codec import MsgType
from hil.executor import Context, Delivery, Rank
from hil.keys import Keys
from hil.messages import joint_state_layout
from hil.robot import ArmSpec
from hil.runtime import FaultReporter
from services.controller.interface import Controller
from services.controller.loop import ControlLoop, LoopConfig, Source, Wait
from services.controller.matching import Matcher

__all__ = ["ControlNode", "Held"]

NAME = "controller"


class Held:
    """The newest payload delivered on one key (`services.controller.loop.Source`)."""

    def __init__(self) -> None:
        self.payload: bytes | None = None

    def take(self, sample: Delivery) -> None:
        self.payload = sample.payload

    def poll(self) -> bytes | None:
        return self.payload

    def forget(self) -> None:
        self.payload = None


class ControlNode:
    """`controller` on `arm` in a control loop of `config` (`config.virtual`), its poses matched to its
    commands by `matcher`; each sample due `delay_ns` after it was published."""

    name = NAME

    def __init__(
        self,
        config: LoopConfig,
        controller: Controller,
        arm: ArmSpec,
        matcher: Matcher,
        keys: Keys,
        delay_ns: int,
        settle: bool,
        log: logging.Logger | None = None,
    ) -> None:
        self.config, self.controller, self.arm = config, controller, arm
        self.matcher, self.keys, self.delay_ns, self.settle = matcher, keys, delay_ns, settle
        self.log = log or logging.getLogger(NAME)
        self.loop: ControlLoop | None = None
        self.faults: FaultReporter | None = None
        self._ctx: Context | None = None
        self._wait: Wait | None = None
        self._generation = 0

    def start(self, ctx: Context) -> None:
        k = self.keys
        self._ctx = ctx
        self.faults = FaultReporter.over(ctx.publisher(k.faults, MsgType.FAULT), NAME, self.log)
        self.command = ctx.publisher(k.command)
        # each due the bus delay after it was published (a reference not before its stamp), as in the rounds;
        # the newest reference and joint state taken when the loop asks, the poses handed to the matcher
        reference = ctx.newest(k.reference_pose, self.delay_ns, due_at_stamp=True)
        joints: Source
        if self.settle:  # the matcher watches every joint state
            joints = held = Held()
            ctx.subscribe(k.joints, lambda s: self._joints(held, s), self.delay_ns, Rank.SEEN)
        else:
            joints = ctx.newest(k.joints, self.delay_ns)
        pose = Held()
        ctx.subscribe(k.ee_pose, lambda s: self._pose(pose, s), self.delay_ns, Rank.SEEN)
        status = ctx.publisher(k.status, MsgType.CONTROLLER_STATUS)
        command_out = joint_state_layout(self.arm.joint_names, with_velocity=False)
        self.loop = ControlLoop(
            self.config, self.controller, self.arm, self.matcher, (reference, joints, pose), self.command,
            command_out, status, self.faults, ctx.now_ns, ctx.soon, self.log,
        )  # fmt: skip
        ctx.at(ctx.now_ns(), self._begin, Rank.WAKE)

    def _joints(self, held: Held, sample: Delivery) -> None:
        held.take(sample)
        if self.settle:
            self.matcher.on_joints(sample.payload, sample.attachment)
            self._matched()

    def _pose(self, held: Held, sample: Delivery) -> None:
        held.take(sample)
        self.matcher.on_pose(sample.payload, sample.attachment)
        self._matched()

    def _matched(self) -> None:
        """The pose the loop waits for has come: it resumes at this instant, after what else is due now."""
        wait = self._wait
        if wait is not None and wait.on_match and self.matcher.matched():
            assert self._ctx is not None
            self._wait = Wait(self._ctx.now_ns())  # resumed once, whichever of its wake-ups comes first
            self._schedule(self._wait)

    def _schedule(self, wait: Wait) -> None:
        assert self._ctx is not None
        self._generation += 1
        generation = self._generation
        self._ctx.at(wait.until_ns, lambda: self._resume(generation), Rank.WAKE)

    def _begin(self) -> None:
        assert self.loop is not None
        self._next(self.loop.start())

    def _resume(self, generation: int) -> None:
        if generation != self._generation or self.loop is None:
            return  # a wake-up the loop has moved since
        self._next(self.loop.resume())

    def _next(self, wait: Wait | None) -> None:
        self._wait = wait
        if wait is not None and wait.on_match and self.matcher.matched():  # it came already: on at once
            assert self._ctx is not None
            wait = self._wait = Wait(self._ctx.now_ns())
        if wait is not None:
            self._schedule(wait)

    def close(self) -> int:
        assert self.loop is not None and self.faults is not None
        self.loop.close()
        self.log.info(
            "stopping after %d steps, %d commands, %d faults", self.loop.iteration, self.command.seq, self.faults.count
        )
        return 0
