"""The control loop as a component: references and the arm's samples in, commands and statuses out.

It holds no thread, no session and no clock. It reads the time from the source it is handed, takes the
newest reference, joint state and pose from `Source`s, and has its poses paired with its commands by a
matcher that whoever runs it feeds. Where the loop would wait, `resume` returns a `Wait`: run it again
once the time has come, or, for a wait on the matched pose, as soon as the matcher has it. The loop's
own course, resynchronise, take the reference, step the controller one probe at a time, is written
straight through, as a generator that yields at each of those waits.
"""

from __future__ import annotations

import functools
import logging
import time
from collections import deque
from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import Final, Protocol

import numpy as np

from hil.codec import MsgType, codec, header_stamp_ns
from hil.errors import DecodeError, MessageError
from hil.messages import FaultCode, controller_status, joint_positions, pose_layout, read_pose
from hil.realtime import Lateness
from hil.robot import ArmSpec
from services.controller.interface import Controller, Measurement, Vector
from services.controller.matching import Matcher

__all__ = ["POLL_NS", "RETRY_NS", "CommandEncoder", "ControlLoop", "LoopConfig", "Source", "Wait"]

POLL_NS: Final = 5_000_000
"""How often the loop looks again for a sample it waits for (a reference, the arm's first samples)."""
RETRY_NS: Final = 10_000_000
"""How long it waits before it tries again after a sample it could not read."""


class Source(Protocol):
    """The newest payload on one key, as the loop takes it."""

    def poll(self) -> bytes | None:
        """The newest payload received so far, or None if none has arrived."""

    def forget(self) -> None:
        """Drop what is held, so that only what arrives from now on counts."""


class Publishing(Protocol):
    seq: int

    def put_raw(self, payload: bytes, command_seq: int = -1, at_ns: int | None = None) -> None: ...

    def put(self, msg: object, command_seq: int = -1, at_ns: int | None = None) -> None: ...


class Faults(Protocol):
    count: int

    def report(self, t_ns: int, key: str, code: str, reason: str, command_seq: int = -1) -> None: ...


class CommandEncoder(Protocol):
    def encode(self, t_ns: int, values: Vector) -> bytes: ...


@dataclass(frozen=True)
class Wait:
    """Where the loop waits: until `until_ns`, or, with `on_match`, until its matcher has the pose."""

    until_ns: int
    on_match: bool = False


@dataclass(frozen=True)
class LoopConfig:
    name: str
    """The controller's name, as its statuses carry it."""
    reference_key: str
    joints_key: str
    pose_key: str
    measurement_timeout_s: float = 0.1
    retries: int = 3
    lead_s: float = 0.0
    max_rate_hz: float = 0.0


class ReferenceVelocity:
    """The reference's velocity over its last `window_s`, from the stamped samples the loop has seen."""

    def __init__(self, window_s: float = 0.02) -> None:
        self.window_ns = round(window_s * 1e9)
        self.samples: list[tuple[int, Vector]] = []

    def update(self, t_ns: int, x: Vector) -> Vector:
        if self.samples and t_ns < self.samples[-1][0] - self.window_ns:
            self.samples.clear()  # the stamps went back (a restarted or replayed source): start again
        if not self.samples or t_ns > self.samples[-1][0]:
            self.samples.append((t_ns, x))
        while len(self.samples) > 2 and self.samples[0][0] < t_ns - self.window_ns:
            self.samples.pop(0)
        (t0, x0), (t1, x1) = self.samples[0], self.samples[-1]
        return (x1 - x0) / ((t1 - t0) * 1e-9) if t1 > t0 else np.zeros(3)


Steps = Generator[Wait, None, bool]


class ControlLoop:
    """One controller against one arm, one probe at a time.

    Each configuration a step asks for is commanded with a fresh sequence number (`command`) and paired
    with the pose measured after it by `matcher`; a pose that does not come within the measurement
    timeout, beyond the motion time the velocity limits imply, is asked for again, and after `retries`
    the loop resynchronises from the arm's newest joint state and pose. A step's status goes out through
    `soon` (no one waits for it), with its duration and compute time as `stopwatch` measures them; with
    none (virtual time), its duration in the clock's time and no compute time, which has no place in a
    repeatable run. `refused` holds what the arm's samples broke of the wire, reported from the loop."""

    def __init__(
        self,
        config: LoopConfig,
        controller: Controller,
        arm: ArmSpec,
        matcher: Matcher,
        sources: tuple[Source, Source, Source],
        command: Publishing,
        command_out: CommandEncoder,
        status: Publishing,
        faults: Faults,
        now: Callable[[], int],
        soon: Callable[[Callable[[], None]], None],
        log: logging.Logger,
        refused: deque[tuple[str, str, str]] | None = None,
        stopwatch: Callable[[], float] | None = None,
    ) -> None:
        self.config, self.controller, self.arm, self.matcher = config, controller, arm, matcher
        self.reference, self.joints, self.pose = sources
        self.command, self.command_out, self.status, self.faults = command, command_out, status, faults
        self.now, self.soon, self.log, self.stopwatch = now, soon, log, stopwatch
        self.refused: deque[tuple[str, str, str]] = refused if refused is not None else deque()
        self.pose_in = pose_layout()  # as the emulator and the trajectory send them: read in place
        self.joints_codec = codec(MsgType.JOINT_STATE)
        self.velocity = ReferenceVelocity()
        self.commanded = np.zeros(arm.dof)
        self.deadline_misses = 0
        """Poses not there within the measurement timeout, and control periods missed."""
        self.ack_wait = Lateness()
        """From sending a command to having the pose that answers it."""
        self.iteration = 0
        self.step_compute: list[float] = []
        """Wall time each step spent computing, s, whatever the clock (what `hil bench` reports)."""
        self._steps: Steps | None = None

    def health(self, now: int) -> dict[str, float]:
        values = {"steps": float(self.iteration), "deadline_misses": float(self.deadline_misses)}
        return values | self.ack_wait.values("ack_wait")

    def start(self) -> Wait | None:
        """Run the loop up to its first wait; None if it has ended."""
        self._steps = self._run()
        return self.resume()

    def resume(self) -> Wait | None:
        """Run the loop on from its wait, up to the next; None if it has ended."""
        assert self._steps is not None
        try:
            return next(self._steps)
        except StopIteration:
            return None

    def close(self) -> None:
        if self._steps is not None:
            self._steps.close()

    # The loop's course, with a yield where it waits

    def _sleep_until(self, t_ns: int) -> Generator[Wait, None, None]:
        yield Wait(t_ns)

    def _wait(self, source: Source) -> Generator[Wait, None, bytes]:
        """The newest payload of `source`, looking again every `POLL_NS` until the first one comes."""
        while (payload := source.poll()) is None:
            yield Wait(self.now() + POLL_NS)
        return payload

    def _wait_next(self, source: Source) -> Generator[Wait, None, bytes]:
        """The first payload to arrive from now on (what is held may come from a publisher that is gone)."""
        source.forget()
        return (yield from self._wait(source))

    def _decode_pose(self, payload: bytes, key: str) -> Measurement | None:
        try:
            _, position, orientation = read_pose(payload, key, self.pose_in)
            return Measurement(position, orientation)
        except DecodeError as exc:
            self.faults.report(self.now(), key, FaultCode.UNDECODABLE, str(exc))
        except MessageError as exc:
            self.faults.report(self.now(), key, exc.code, exc.reason)
        return None

    def _resync(self) -> Generator[Wait, None, None]:
        """Take theta and x from the newest measurements."""
        c = self.config
        self.log.info("waiting for joint state on %s and pose on %s", c.joints_key, c.pose_key)
        while True:
            raw_joints = yield from self._wait_next(self.joints)  # from a live arm
            raw_pose = yield from self._wait_next(self.pose)
            try:
                theta = joint_positions(self.joints_codec.decode(raw_joints, c.joints_key), self.arm.joint_names)
            except DecodeError as exc:
                self.faults.report(self.now(), c.joints_key, FaultCode.UNDECODABLE, str(exc))
            except MessageError as exc:
                self.faults.report(self.now(), c.joints_key, exc.code, exc.reason)
            else:
                m = self._decode_pose(raw_pose, c.pose_key)
                if m is not None:
                    self.controller.reset(theta, m)
                    self.commanded = self.controller.theta.copy()
                    return
            yield Wait(self.now() + RETRY_NS)

    def _move_and_measure(self, theta: Vector) -> Generator[Wait, None, Measurement | None]:
        """Command theta and return the pose measured there; None after every retry timed out."""
        c = self.config
        motion_time = float(np.max(np.abs(theta - self.commanded) / self.arm.velocity))
        timeout = c.measurement_timeout_s + motion_time
        self.commanded = theta
        for _ in range(c.retries + 1):
            seq = self.command.seq
            now = self.now()
            self.matcher.expect(seq, theta, now)
            self.command.put_raw(self.command_out.encode(now, theta), command_seq=seq)
            yield Wait(self.now() + round(timeout * 1e9), on_match=True)
            payload = self.matcher.payload if self.matcher.matched() else None
            if payload is not None:
                self.ack_wait.add((self.now() - now) * 1e-9)
                return self._decode_pose(payload, c.pose_key)
            self.deadline_misses += 1
            reason = f"no pose after command {seq} within {timeout:.3f} s"
            self.faults.report(self.now(), c.pose_key, FaultCode.MEASUREMENT_TIMEOUT, reason, seq)
        return None

    def _run(self) -> Steps:
        c = self.config
        yield from self._resync()
        self.log.info("waiting for the reference on %s", c.reference_key)
        last_reference: bytes | None = None
        reference_pose: Measurement | None = None
        period_ns = round(1e9 / c.max_rate_hz) if c.max_rate_hz else 0
        next_step_ns = self.now()
        while True:
            while self.refused:
                self.faults.report(self.now(), *self.refused.popleft())
            if period_ns:
                yield from self._sleep_until(next_step_ns)
                next_step_ns = max(next_step_ns + period_ns, self.now())  # the next step's slot
            first = last_reference is None
            raw_reference = yield from self._wait(self.reference)
            if first:  # the periods start with the reference: the wait for it missed none
                next_step_ns = self.now() + period_ns
            if raw_reference is not last_reference:  # decoded (and a bad one reported) once per sample
                last_reference, reference_pose = raw_reference, self._decode_pose(raw_reference, c.reference_key)
            if reference_pose is None:
                yield Wait(self.now() + RETRY_NS)
                continue
            x_r = reference_pose.position
            if c.lead_s:
                stamp = header_stamp_ns(raw_reference) or self.now()
                x_r = x_r + c.lead_s * self.velocity.update(stamp, x_r)
            if (yield from self._step(x_r, next_step_ns, period_ns)):
                continue
            yield from self._resync()
            next_step_ns = self.now()  # after a resynchronisation the periods start again

    def _step(self, x_r: Vector, next_step_ns: int, period_ns: int) -> Generator[Wait, None, bool]:
        """One step of the controller towards x_r, probe by probe; False if it was abandoned."""
        started, started_ns = time.perf_counter(), self.now()
        compute = 0.0
        step = self.controller.step(x_r)
        try:
            t = time.perf_counter()
            theta = next(step)
            compute += time.perf_counter() - t
            while True:
                m = yield from self._move_and_measure(theta)
                if m is None:
                    step.close()
                    return False
                t = time.perf_counter()
                theta = step.send(m)
                compute += time.perf_counter() - t
        except StopIteration as done:
            compute += time.perf_counter() - t
            self.iteration += 1
            self.step_compute.append(compute)
            duration = time.perf_counter() - started
            if self.stopwatch is None:  # the step's time is virtual; its compute time has no place in a repeatable run
                duration, compute = (self.now() - started_ns) * 1e-9, 0.0
            at = self.now()
            status = controller_status(at, self.config.name, self.iteration, done.value, duration, compute)
            self.soon(functools.partial(self.status.put, status, -1, at))  # no one waits for it
            if period_ns and at > next_step_ns:  # the step overran into the periods after its own
                self.deadline_misses += (at - next_step_ns) // period_ns + 1
            return True
