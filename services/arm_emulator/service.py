"""The arm emulator process: the iiwa 14 behind the arm-endpoint contract of `schemas/README.md`."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from hil import injection, rmw
from hil.bus import BusConfig
from hil.clock import Clock, Loop, SharedClock
from hil.codec import MsgType, codec
from hil.container import Component, Guest, Hostable
from hil.errors import ConfigError, DecodeError
from hil.injection import Deliverer, Injection
from hil.messages import (
    FaultCode,
    joint_state_layout,
    tf_message,
)
from hil.robot import ArmSpec, read_urdf
from hil.runtime import (
    FaultReporter,
    HealthReporter,
    RemoteListeners,
    SeqPublisher,
    declare_alive,
    open_clock,
    payload_of,
    wait_for_listeners,
)
from hil.simtime import PairClock, Turn
from services.arm_emulator.arm import Arm, ArmOutputs, arm_parts
from services.arm_emulator.model import Vector
from services.arm_emulator.node import ArmNode
from services.arm_emulator.profile import PROFILES, EmulatorProfile, load_profile

__all__ = ["EmulatorConfig", "add_arguments", "config_from_args", "prepare"]

NAME = "emulator"


@dataclass(frozen=True)
class EmulatorConfig:
    profile: EmulatorProfile = field(default_factory=lambda: PROFILES["default"])
    urdf: str | None = None
    """Path of the arm's nominal URDF; None for the project's iiwa 14."""
    inject_state: Injection = field(default_factory=Injection)
    """Bus faults on the joint states and poses published (the truth is left alone)."""
    inject_commands: Injection = field(default_factory=Injection)
    """Bus faults on the commands received, before they are checked."""
    state_file: str | None = None
    """Where the joint positions are kept while running, and taken from at start: a restarted emulator
    holds the arm where it was, as a real arm's absolute encoders do when its driver restarts."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", default="default", help=f"{', '.join(PROFILES)} (default %(default)s)")
    parser.add_argument("--config", metavar="FILE", help="TOML or YAML file overriding fields of the profile")
    parser.add_argument("--seed", type=int, help="seed of latency jitter, noise and drops (default: the profile's)")
    parser.add_argument("--urdf", help="nominal URDF of the arm (default: the project's iiwa 14)")
    parser.add_argument(
        "--state-file",
        metavar="FILE",
        help="keep the joint positions in FILE and start from them, so a restart holds the arm where it was",
    )
    injection.add_arguments(parser)


def config_from_args(args: argparse.Namespace) -> EmulatorConfig:
    profile = load_profile(args.profile, args.config)
    if args.seed is not None:
        profile = dataclasses.replace(profile, seed=args.seed)
    state, commands = injection.from_args(args)
    return EmulatorConfig(
        profile=profile, urdf=args.urdf, inject_state=state, inject_commands=commands, state_file=args.state_file
    )


@dataclass(frozen=True)
class _Arm:
    """The arm, open on the bus: its loops (one per clock), and what ends it."""

    poll: Loop
    """On the wall clock: the commands that came, then everything due at a time; when something next is."""
    run_virtual: Callable[[PairClock], None]
    """In virtual time, on a thread of its own: every turn until time ends."""
    hosted_turn: Callable[[Turn], Turn | None]
    """In virtual time, on the controller's thread: one turn, taken and handed back by a call."""
    close: Callable[[], int]


COMMANDS_HELD = 65_536
"""Commands a virtual-time channel holds until taken in: far more than a controller sends per turn."""


def read_held_position(path: Path, arm: ArmSpec, log: logging.Logger) -> Vector | None:
    """The joint positions a state file holds, saturated into the limits; None (and why, logged) if there
    are none to trust."""
    if not path.exists():
        return None
    try:
        q = np.asarray(json.loads(path.read_text())["position"], dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("state file %s unreadable (%s): starting at home", path, type(exc).__name__)
        return None
    if q.shape != (arm.dof,) or not np.all(np.isfinite(q)):
        log.warning("state file %s holds no %d finite joint positions: starting at home", path, arm.dof)
        return None
    return arm.saturate(q)


def prepare(config: EmulatorConfig, bus: BusConfig) -> Component:
    log = logging.getLogger(NAME)
    profile = config.profile
    state_file = Path(config.state_file) if config.state_file else None
    held = read_held_position(state_file, ArmSpec.from_urdf(read_urdf(config.urdf)), log) if state_file else None
    if held is not None:
        log.info("holding the arm where it was: %s", np.array2string(held, precision=4))
    parts = arm_parts(profile, config.urdf, held)
    arm, nominal, motion = parts.arm, parts.nominal, parts.motion
    if bus.clock == "sim" and (config.inject_state.active or config.inject_commands.active):
        raise ConfigError("inject", "bus faults run on the wall clock: not with --clock sim")
    if bus.clock == "sim" and round(bus.sim_delay_s * 1e9) == 0 and motion.min_latency_ns() == 0:
        raise ConfigError(
            "sim_delay", f"the {profile.name} profile has no actuation latency: with no bus delay either, "
            "a probe would take no virtual time (give --sim-delay above 0)"
        )  # fmt: skip
    keys = bus.keys()
    command_in = joint_state_layout(arm.joint_names, with_velocity=False)  # as controllers send them: read in place
    array_codec = codec(rmw.EXTRA_TOPICS[rmw.COMMAND_ARRAY][1])
    description = parts.description
    links = nominal.link_names

    inbox: deque[tuple[int, bytes, bytes | None]] = deque()

    arrived = threading.Event()  # wakes a sampling-on-reach loop as soon as a command comes

    def on_description_query(query: zenoh.Query) -> None:
        query.reply(keys.robot_description, description)

    def run(session: zenoh.Session, stop: threading.Event) -> int:
        clock = open_clock(bus, session, NAME, stop, peer="controller")
        arm = open_arm(session, stop, clock, hosted=False)
        if isinstance(clock, PairClock):
            arm.run_virtual(clock)
        else:
            while not stop.is_set():
                wake = arm.poll(clock.now_ns())
                clock.sleep_until(wake, arrived if profile.sensor.on_reach else stop)
                arrived.clear()
        return arm.close()

    def start(
        session: zenoh.Session, stop: threading.Event, shared: SharedClock, fail: Callable[[BaseException], None]
    ) -> Guest:
        """The arm on the controller's thread: on the wall clock its loop runs whenever the controller
        waits; in virtual time the controller's turn is a call. Its setup waits for the first grant of
        virtual time, which comes once the controller has joined too: it runs on a thread of its own."""
        clock = shared if bus.clock != "sim" else open_clock(bus, session, NAME, stop, peer="controller")
        if not isinstance(clock, PairClock):
            arm = open_arm(session, stop, clock, hosted=True)
            return Guest(arm.close, poll=arm.poll)
        opened: list[_Arm | BaseException] = []
        ready = threading.Event()

        def setup() -> None:
            try:
                opened.append(open_arm(session, stop, clock, hosted=True))
            except BaseException as exc:  # stops the container, and is raised again at the controller's turn
                opened.append(exc)
                fail(exc)
            finally:
                ready.set()

        threading.Thread(target=setup, name=f"{NAME}-setup", daemon=True).start()

        def opened_arm() -> _Arm:
            ready.wait()
            if isinstance(opened[0], BaseException):
                raise opened[0]
            return opened[0]

        def close() -> int:
            ready.wait()
            arm = opened[0]
            return 1 if isinstance(arm, BaseException) else arm.close()

        return Guest(close, virtual=clock.hosted(lambda turn: opened_arm().hosted_turn(turn), opened_arm))

    def open_arm(session: zenoh.Session, stop: threading.Event, clock: Clock, hosted: bool) -> _Arm:
        """The arm on the bus: its wall-clock loop, its virtual-time loop, and what ends it. `hosted`: on
        a thread it shares with the controller, which runs the loop whenever it waits."""
        sim = clock if isinstance(clock, PairClock) else None

        def receive(command: tuple[bytes, bytes | None]) -> None:
            inbox.append((clock.now_ns() if sim is None else 0, *command))  # in virtual time, the round says when
            arrived.set()
            if sim is not None:
                sim.received(keys.command)

        injected = Deliverer(config.inject_commands, receive) if config.inject_commands.active else None

        def take_in(sample: zenoh.Sample) -> None:
            """A command from the bus: through the bus faults, if any, to the inbox."""
            take(payload_of(sample))

        def take(command: tuple[bytes, bytes | None]) -> None:
            if injected is None:
                receive(command)
            else:
                injected.push(command)

        graph = rmw.graph_of(session)
        array_key = graph.names.key(rmw.COMMAND_ARRAY) if graph is not None else None

        def take_array(sample: zenoh.Sample) -> None:
            """A command as a ros2_control forward_position_controller takes it (Float64MultiArray, joint
            order), stamped on arrival: the same command from then on."""
            assert array_key is not None
            payload, attachment = payload_of(sample)
            try:
                positions = np.asarray(array_codec.decode(payload, array_key).data, dtype=np.float64)
            except DecodeError as exc:
                refused.append((array_key, FaultCode.UNDECODABLE, str(exc)))
                return
            if positions.shape != (arm.dof,):
                reason = f"expected {arm.dof} joint positions in joint order, got {positions.size}"
                refused.append((array_key, FaultCode.WRONG_JOINT_COUNT, reason))
                return
            take((command_in.encode(clock.now_ns(), positions), attachment))

        refused: deque[tuple[str, str, str]] = deque()
        """(key, code, reason) of what the callbacks refused: reported by the thread that runs the arm,
        never from Zenoh's (a put there can block it)."""

        def report_refused(now: int) -> None:
            while refused:
                faults.report(now, *refused.popleft())

        faults = FaultReporter(session, keys, NAME, log, clock)
        pub_joints = SeqPublisher(session, keys.joints, MsgType.JOINT_STATE, config.inject_state, clock)
        pub_pose = SeqPublisher(session, keys.ee_pose, MsgType.POSE_STAMPED, config.inject_state, clock)
        pub_truth = SeqPublisher(session, keys.truth_ee_pose, MsgType.POSE_STAMPED, clock=clock)
        pub_tf = SeqPublisher(session, keys.tf, MsgType.TF, clock=clock)
        pub_description = SeqPublisher(session, keys.robot_description, MsgType.STRING, clock=clock)

        def checked(check: rmw.SampleCheck, handle: Callable[[zenoh.Sample], None]) -> Callable[[zenoh.Sample], None]:
            def on_sample(sample: zenoh.Sample) -> None:
                key, attachment = str(sample.key_expr), sample.attachment
                refusal = check.refusal(key, None if attachment is None else attachment.to_bytes())
                if refusal is None:
                    handle(sample)
                else:
                    refused.append((key, *refusal))

            return on_sample

        pub_tf_static = (
            None if graph is None else SeqPublisher(session, graph.names.key(rmw.TF_STATIC), MsgType.TF, clock=clock)
        )
        inputs: list[tuple[str, Callable[[zenoh.Sample], None]]] = [(keys.command, take_in)]
        inputs += [] if array_key is None else [(array_key, take_array)]
        if graph is not None:  # every type on the topic, so that a sample of another is seen and refused
            inputs = [
                (check.pattern, checked(check, handle))
                for check, handle in ((rmw.SampleCheck(k), h) for k, h in inputs)
            ]
        subscribers: list[Any] = []
        channels: list[tuple[Any, Callable[[zenoh.Sample], None]]] = []
        for key, handle in inputs:
            if sim is None and not hosted:
                subscribers.append(session.declare_subscriber(key, handle))
            else:  # taken in from a channel, by the thread that runs the arm: at the clock's barrier, or polled
                channels.append((session.declare_subscriber(key, zenoh.handlers.FifoChannel(COMMANDS_HELD)), handle))

        def drain() -> None:
            for channel, handle in channels:
                while (sample := channel.try_recv()) is not None:
                    handle(sample)

        if sim is not None:
            sim.drained_by(drain)
        queryable = session.declare_queryable(keys.robot_description, on_description_query)
        declared = (subscribers, channels, queryable, pub_tf_static)  # kept for as long as the arm runs
        alive = declare_alive(session, bus, NAME)
        a, s, c = profile.actuation, profile.sensor, profile.calibration
        log.info(
            "profile %s: latency %.2f ms (+- %.2f %s), velocity limits %s, sensor %.0f Hz (+%.1f ms), "
            "noise %.3g mm / %.3g deg, drops %.1f%%, calibration %s, seed %d",
            profile.name,
            a.latency_s * 1e3,
            a.latency_jitter_s * 1e3,
            a.latency_distribution,
            "on" if a.velocity_limits else "off",
            s.rate_hz,
            s.latency_s * 1e3,
            s.noise_position_m * 1e3,
            s.noise_orientation_deg,
            s.drop_probability * 100,
            "off-nominal" if any(c.link_offsets_m + c.joint_offsets_deg) else "nominal",
            profile.seed,
        )
        for what, spec in (("state", config.inject_state), ("commands", config.inject_commands)):
            if spec.active:
                log.warning("injecting bus faults on the %s: %s", what, spec.describe())
        if sim is not None:
            sim.listen([keys.command])
            sim.join()
        if sim is None and not hosted:
            # the first samples reach those already listening (in lockstep, nothing is sent before the first
            # grant)
            wait_for_listeners([pub_joints, pub_pose], stop)
        elif sim is None:
            # hosted, the controller beside it listens already: the first samples wait for a listener
            # elsewhere too (a recorder, a view), in another process or, for the truth, in this one.
            # Else a restarted container's first state went to the controller alone
            elsewhere = RemoteListeners(session, [pub_joints.key, pub_pose.key])
            try:
                wait_for_listeners([elsewhere, pub_truth], stop)
            finally:
                elsewhere.close()
        started = clock.now_ns()
        if pub_tf_static is not None:  # the world -> base transform, latched
            pub_tf_static.put(tf_message(started, links[:1], nominal.link_poses(np.zeros(arm.dof))[:1]), -1, started)
        outputs = ArmOutputs(pub_joints, pub_pose, pub_truth, pub_tf, pub_description, faults, clock.soon)
        model = Arm(parts, profile, outputs, keys.command, started, state_file)
        reporter = HealthReporter(session, keys, NAME, clock, model.health)
        run_due = model.run_due

        def poll(now: int) -> int:
            """The commands that came, then everything due at `now`; when something next is."""
            drain()
            report_refused(now)
            if inbox:
                while inbox:
                    model.accept(*inbox.popleft())
                now = max(now, clock.now_ns())  # they arrived after `now` was read: it is when they act
            return run_due(now)

        # Virtual time: the controller hands over the turn with the commands it sent at the time it hands
        # over; the arm runs until the controller wakes up, or until what the controller waits for has
        # been published and has had the bus delay to reach it, and hands the turn back.
        d = sim.delay_ns if sim is not None else 0
        min_latency = motion.min_latency_ns()
        at = [started, 0]  # where the arm has run to, and the commands it has accepted

        def run_turn(sim: PairClock, turn: Turn) -> int:
            """The arm's part of the controller's turn; the time it runs to before handing back."""
            now, accepted = at
            arrival = turn.t_ns + d  # every command was sent at the turn's time
            report_refused(arrival)
            if accepted < sim.visible(keys.command):
                while (wake := run_due(now)) <= arrival:
                    now = wake
            while accepted < sim.visible(keys.command):
                _, payload, attachment = inbox.popleft()
                model.accept(arrival, payload, attachment)
                accepted += 1
            latest = model.latest_command()
            until = turn.until_ns
            while True:  # what the controller can see when it wakes up: published `d` before
                wake = run_due(now)
                if (published := model.waited_for(turn.t_ns - d, turn.on_ack, latest)) is not None:
                    until = min(until, published + d)
                if wake > until - d:
                    break
                now = wake
            at[:] = [now, accepted]
            return until

        def run_ahead(until: int) -> None:
            """Until the earliest a command sent from now on could move the arm, its state does not depend
            on what the controller does next: run it while the controller computes."""
            now = at[0]
            horizon = until + d + min_latency
            while (wake := run_due(now)) < horizon:
                now = wake
            at[0] = now

        def run_virtual(sim: PairClock) -> None:
            while (turn := sim.take_turn()) is not None:
                until = run_turn(sim, turn)
                sim.give_turn(until)  # which publishes what `soon` held: the truth and TF, read by no one in the loop
                run_ahead(until)
                sim.flush()  # what it ran ahead goes out while the controller computes

        def hosted_turn(turn: Turn) -> Turn | None:
            """The same, on the controller's thread: the turn is handed over and back by a call."""
            assert sim is not None
            if (taken := sim.take(turn)) is None:
                return None
            until = run_turn(sim, taken)
            back = sim.hand_back(until)
            run_ahead(until)
            return back

        def close() -> int:
            """Ends the arm: its last report; its declarations last until then (this closure holds them)."""
            reporter.close()
            _held = (declared, alive)
            log.info(
                "stopping after %d samples, %d commands applied, %d faults",
                pub_joints.seq,
                motion.applied,
                faults.count,
            )
            for name, deliverer in (("pose", pub_pose.injected), ("commands", injected)):
                if deliverer is not None:
                    deliverer.close()  # what it still holds is lost, and its counts are final
                    log.info("bus faults on the %s: %s", name, deliverer.injector.stats)
            return 0

        return _Arm(poll, run_virtual, hosted_turn, close)

    on_executor = (
        bus.clock == "sim" and bus.wire == "hil" and state_file is None
        and not (config.inject_state.active or config.inject_commands.active)
    )  # fmt: skip
    delay_ns = round(bus.sim_delay_s * 1e9)
    return Hostable(run, start, node=(lambda: ArmNode(parts, profile, keys, delay_ns)) if on_executor else None)
