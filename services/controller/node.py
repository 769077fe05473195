"""The controller as a node (`hil.executor`): its loop resumes at the time it waits for, or at the time
the pose it waits for is due, once every sample due by then has been handed to it."""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from hil.codec import MsgType
from hil.executor import Context, Delivery, Publisher, Wake
from hil.keys import Keys
from hil.messages import FaultCode
from hil.robot import ArmSpec
from hil.runtime import FaultReporter
from services.controller.interface import Controller
from services.controller.loop import CommandEncoder, ControlLoop, LoopConfig, Source, Wait
from services.controller.matching import Matcher

__all__ = ["SAMPLE_PRIORITY", "WAKE_PRIORITY", "ControlNode", "ControllerFactory", "Held"]

NAME = "controller"
SAMPLE_PRIORITY: Final = 1
"""The arm's samples due at an instant are handed to the controller before it wakes then: what is due at
the time it wakes is there when it does."""
WAKE_PRIORITY: Final = 2
"""The loop resumes after the samples of its instant."""

ControllerFactory = Callable[[Callable[[], float] | None], Controller]
"""The controller, given what measures its time budget (None: no budget, in virtual time)."""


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


@dataclass(frozen=True)
class CommandOut:
    """Where the commands go, and how each is encoded: a JointState on the arm's command key, or on the
    rmw_zenoh wire ros2_control's Float64MultiArray on its own key."""

    key: str
    encoder: CommandEncoder


class ControlNode:
    """The controller `make` builds, on `arm`, in a control loop of `config`, its poses matched to its
    commands by `matcher` (`settle`: the matcher watches every joint state); each sample due `delay_ns`
    after it was published."""

    name = NAME

    def __init__(
        self,
        config: LoopConfig,
        make: ControllerFactory,
        arm: ArmSpec,
        matcher: Matcher,
        keys: Keys,
        delay_ns: int,
        settle: bool,
        command: CommandOut,
        log: logging.Logger | None = None,
    ) -> None:
        self.config, self.make, self.arm, self.matcher = config, make, arm, matcher
        self.keys, self.delay_ns, self.settle, self.command_out = keys, delay_ns, settle, command
        self.log = log or logging.getLogger(NAME)
        self.loop: ControlLoop | None = None
        self.faults: FaultReporter | None = None
        self.command: Publisher | None = None
        self._ctx: Context | None = None
        self._wait: Wait | None = None
        self._generation = 0
        self._refused: deque[tuple[str, str, str]] = deque()

    def start(self, ctx: Context) -> None:
        k = self.keys
        self._ctx = ctx
        self.faults = FaultReporter(ctx.publisher(k.faults, MsgType.FAULT), NAME, self.log)
        self.command = ctx.publisher(self.command_out.key)
        # each due the bus delay after it was published (a reference not before its stamp); the newest
        # reference and joint state taken when the loop asks, the poses handed to the matcher
        reference = ctx.newest(k.reference_pose, self.delay_ns, due_at_stamp=True)
        refused = self._refuse
        joints: Source
        if self.settle:  # the matcher watches every joint state
            joints = held = Held()
            ctx.subscribe(k.joints, lambda s: self._joints(held, s), self.delay_ns, SAMPLE_PRIORITY, refused=refused)
        else:
            joints = ctx.newest(k.joints, self.delay_ns)
        pose = Held()
        ctx.subscribe(k.ee_pose, lambda s: self._pose(pose, s), self.delay_ns, SAMPLE_PRIORITY, refused=refused)
        status = ctx.publisher(k.status, MsgType.CONTROLLER_STATUS)
        self.loop = ControlLoop(
            self.config, self.make(ctx.stopwatch()), self.arm, self.matcher, (reference, joints, pose),
            self.command, self.command_out.encoder, status, self.faults, ctx.now_ns, ctx.soon, self.log,
            self._refused, ctx.stopwatch(),
        )  # fmt: skip
        faults = self.faults
        ctx.watch_types(lambda key, reason: faults.report(ctx.now_ns(), key, FaultCode.WRONG_TYPE, reason))
        self.log.info("%s on %s, matching poses by %s", self.config.name, k.ns, "settle" if self.settle else "ack")
        ctx.at(ctx.now_ns(), self._begin, WAKE_PRIORITY)

    def _refuse(self, key: str, code: str, reason: str) -> None:
        self._refused.append((key, code, reason))  # reported by the loop, at its next step

    def _joints(self, held: Held, sample: Delivery) -> None:
        held.take(sample)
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
        self._ctx.at(wait.until_ns, lambda: self._resume(generation), WAKE_PRIORITY)

    def _begin(self) -> None:
        assert self.loop is not None
        self._next(self.loop.start())

    def _resume(self, generation: int) -> None:
        if generation != self._generation or self.loop is None:
            return  # a wake-up the loop has moved since
        self._next(self.loop.resume())

    def _next(self, wait: Wait | None) -> None:
        assert self._ctx is not None
        self._wait = wait
        if wait is not None and wait.on_match and self.matcher.matched():  # it came already: on at once
            wait = self._wait = Wait(self._ctx.now_ns())
        if wait is not None:
            self._schedule(wait)
        self._ctx.woken_by(self._wakes(wait))

    def _wakes(self, wait: Wait | None) -> list[Wake] | None:
        """What can make the loop publish before its own wake-up: the pose that acknowledges its command
        (any of the arm's samples, where it watches the arm settle); nothing, where it only sleeps."""
        if wait is None or not wait.on_match:
            return []
        acknowledged = self.matcher.acknowledged
        if acknowledged is None:
            return None
        return [Wake(self.keys.ee_pose, acknowledged)]

    def health(self, now: int) -> dict[str, float]:
        return self.loop.health(now) if self.loop is not None else {}

    def close(self) -> int:
        assert self.loop is not None and self.faults is not None and self.command is not None
        self.loop.close()
        self.log.info(
            "stopping after %d steps, %d commands, %d faults", self.loop.iteration, self.command.seq, self.faults.count
        )
        return 0
