"""`hil up`: a local router and the services as separate processes (or containers), run, stopped and
summarised. The processes come from `hil.commands.launch`; `hil.commands.supervisor` runs them."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Final

import zenoh

from hil import __version__, injection
from hil.bus import (
    DEFAULT_ROUTER,
    SIM_DELAY_S,
    BusConfig,
    add_ros_arguments,
    open_session,
    ros_from_args,
    sim_delay_from_args,
)
from hil.clock import SIM_EPOCH_NS
from hil.codec import MsgType, codec, header_stamp_ns
from hil.commands.launch import COMPOSABLE, SIM_PARTICIPANTS, Plan, compose_groups, with_view
from hil.commands.supervisor import (
    START_TIMEOUT_S,
    SUPERVISED,
    RestartPolicy,
    Run,
    ServiceDiedError,
    check_namespace_free,
    wait_alive,
    wait_for_router,
    wait_for_samples,
)
from hil.errors import ConfigError, DecodeError, HilError
from hil.keys import DEFAULT_NS, Keys
from hil.lifetime import launcher_ended
from hil.messages import stamp_ns
from hil.ports import listen_conflict
from hil.priority import check_clock, observed_priority, parse_priority, refusal
from hil.realtime import RERUN_IN_VIRTUAL_TIME
from hil.recording import metadata
from hil.runtime import stop_on_signals
from hil.security import default_identity, tls_files
from hil.settings import override, read_settings
from hil.summary import RunSummary, summarize
from services.arm_emulator.profile import PROFILES, load_profile
from services.controller.matching import MATCHING
from services.controller.names import CONTROLLERS, DEFAULT_CONTROLLER
from services.recorder.segments import join
from services.recorder.service import STANDBY, RecorderConfig, resolve_output
from services.recorder.sink import RECORDED_METADATA, KeyStats

__all__ = ["NOT_REALTIME_EXIT", "add_arguments", "run"]

NOT_REALTIME_EXIT: Final = 3
"""Exit code of a run that did not keep real time, with --require-realtime."""
LEAVE_TIMEOUT_S: Final = 60.0
"""In virtual time, how long the services have, once the clock has granted the whole run, to leave by
themselves (a recorder on a busy machine may still be writing the last rounds) before they are stopped."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="rectangle", help="rectangle, circle or FILE.csv (default %(default)s)")
    parser.add_argument(
        "--duration", type=float, default=30.0, help="seconds of trajectory to run (default %(default)s)"
    )
    parser.add_argument("--record", help="MCAP file to record into (default runs/SCENARIO-TIME.mcap)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing recording")
    parser.add_argument("--summary-json", help="JSON file for the run's summary (default: beside the recording)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the emulator's noise and the controller's search")
    parser.add_argument("--ns", default=DEFAULT_NS, help="namespace of the arm's keys (default %(default)s)")
    parser.add_argument(
        "--router",
        default=DEFAULT_ROUTER,
        metavar="ENDPOINT",
        help="endpoint of the local router the services join (default %(default)s)",
    )
    parser.add_argument(
        "--router-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="let the local router also connect to this endpoint (a bridge or a remote router), repeatable",
    )
    parser.add_argument(
        "--profile", default="default", help=f"emulator profile: {', '.join(PROFILES)} (default %(default)s)"
    )
    parser.add_argument("--config", metavar="FILE", help="TOML or YAML file overriding fields of the emulator profile")
    parser.add_argument(
        "--arm",
        choices=("emulator", "external"),
        default="emulator",
        help="serve the arm with the emulator, or leave it to an external endpoint (default %(default)s)",
    )
    parser.add_argument("--keys", default="hil", metavar="MAP", help="key map: hil, ros2 or a TOML file (default hil)")
    parser.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default=DEFAULT_CONTROLLER,
        help="controller to run (default %(default)s)",
    )
    parser.add_argument("--controller-config", metavar="FILE", help="TOML or YAML file of controller hyper-parameters")
    parser.add_argument("--lead", type=float, default=0.0, help="aim at the reference this far ahead, s (default 0)")
    parser.add_argument(
        "--replay-reference",
        metavar="REC.mcap",
        help="drive the live controller and arm with the reference recorded in REC.mcap instead of --scenario",
    )
    parser.add_argument(
        "--match",
        choices=MATCHING,
        help="pair poses with commands by acknowledgement or by the joint state settling "
        "(default: ack, or settle with --wire rmw_zenoh)",
    )
    add_ros_arguments(parser)
    parser.add_argument(
        "--command-as",
        choices=("joint_state", "array"),
        default="joint_state",
        help="the controller's commands as JointState, or (with --wire rmw_zenoh) as the Float64MultiArray a "
        "ros2_control forward_position_controller takes (default %(default)s)",
    )
    parser.add_argument(
        "--clock",
        choices=("real", "sim"),
        default="real",
        help="the wall clock, or virtual time in lockstep: as fast as the bus allows, the same run for the "
        "same seed (default %(default)s)",
    )
    parser.add_argument(
        "--sim-delay",
        type=float,
        metavar="S",
        help="with --clock sim: virtual time a sample takes between the controller and the arm, s "
        f"(default {SIM_DELAY_S:g})",
    )
    parser.add_argument(
        "--recorder-standby",
        action="store_true",
        help="run a second recorder holding the last 5 s in memory, to take over if the recorder dies",
    )
    parser.add_argument(
        "--tls",
        metavar="DIR",
        help="mutual TLS and access control with the certificates in DIR (`hil certs DIR`); "
        "--router must then be a tls/ endpoint",
    )
    parser.add_argument(
        "--view",
        type=int,
        metavar="PORT",
        help="serve the run live to Foxglove on ws://127.0.0.1:PORT (`hil view`), from before it starts",
    )
    parser.add_argument(
        "--realtime-priority",
        type=parse_priority,
        metavar="N",
        help="run every process this starts (the router, the services, the recorder) under SCHED_FIFO at "
        "priority N (1-99), memory locked (`hil SERVICE --realtime-priority`); not with --clock sim",
    )
    parser.add_argument(
        "--require-realtime",
        action="store_true",
        help=f"exit with code {NOT_REALTIME_EXIT} when the run did not keep real time (its summary says why)",
    )
    parser.add_argument(
        "--compose",
        action="append",
        default=[],
        metavar="GROUPS",
        help=f"run these services as the components of one process each, on one Zenoh session: groups of "
        f"{', '.join(COMPOSABLE)} joined with + (several groups comma-separated or the flag repeated), or "
        "`all`: every service but the router in one (default: each service a process of its own)",
    )
    injection.add_arguments(parser)


class FirstStamp:
    """The header stamp of the first sample on a key, kept by a callback."""

    def __init__(self) -> None:
        self.stamp_ns: int | None = None
        self._seen = threading.Event()
        self.subscriber: zenoh.Subscriber[None] | None = None

    def __call__(self, sample: zenoh.Sample) -> None:
        if self.stamp_ns is None:
            self.stamp_ns = header_stamp_ns(sample.payload.to_bytes())
            self._seen.set()
        if self.subscriber is not None:  # one is all it needs: no Python for the samples after it
            self.subscriber.undeclare()  # type: ignore[no-untyped-call]
            self.subscriber = None

    def wait(self, timeout_s: float, stop: threading.Event) -> int | None:
        deadline = time.monotonic() + timeout_s
        while not self._seen.wait(0.05):
            if stop.is_set() or time.monotonic() > deadline:
                return None
        return self.stamp_ns


class Progress:
    """The newest controller status, kept by a callback and shown once a second."""

    def __init__(self) -> None:
        self.payload: bytes | None = None
        self._codec = codec(MsgType.CONTROLLER_STATUS)
        self._tty = sys.stdout.isatty()
        self._last_print = 0.0

    def __call__(self, sample: zenoh.Sample) -> None:
        self.payload = sample.payload.to_bytes()

    def show(self, elapsed: float, duration: float, final: bool = False, virtual: bool = False) -> None:
        """`elapsed` of `duration`; with `virtual`, the virtual time reached (from the status stamps) beside
        the real `elapsed`."""
        now = time.monotonic()
        if not final and now - self._last_print < (1.0 if self._tty else 5.0):
            return
        self._last_print = now
        try:
            status = self._codec.decode(self.payload) if self.payload is not None else None
        except DecodeError:
            status = None  # not the controller's: nothing to show
        if virtual:
            reached = (stamp_ns(status) - SIM_EPOCH_NS) * 1e-9 if status is not None else 0.0
            text = f"  virtual t {reached:5.1f}/{duration:.0f} s in {elapsed:5.1f} s"
            elapsed = reached
        else:
            text = f"  t {elapsed:5.1f}/{duration:.0f} s"
        if status is not None:
            error = 1e3 * math.sqrt(status.objective) if status.objective >= 0 else math.nan
            text += f"  measured error {error:7.2f} mm  steps {status.iteration:6d}"
            if elapsed >= 1.0:
                text += f" ({status.iteration / elapsed:4.0f}/s)"
        if self._tty:
            say("\r" + text, end="\n" if final else "")
        elif not final:
            say(text)


def say(text: str, end: str = "\n") -> None:
    """Print `text` at once; once standard output is gone (a terminal hung up: EIO; a closed pipe), the
    rest goes nowhere, and the run still stops, finalises and summarises as it would."""
    try:
        print(text, end=end, flush=True)
    except OSError:
        sys.stdout = open(os.devnull, "w")  # for the rest of the process, and the flush at its exit


def _published(record: Path, keys: Keys) -> dict[str, int]:
    """Messages published per key while recording, as the recorder counted them from sequence numbers;
    not for the keys every service publishes on, whose numbers are each publisher's own."""
    counts = metadata(record).get(RECORDED_METADATA, {})
    shared = {keys.faults, keys.diagnostics}
    return {k: n for k, text in counts.items() if k not in shared and (n := KeyStats.published_of(text)) is not None}


def _format(summary: RunSummary, record: Path, keys: Keys) -> str:
    def mm(v: float | None) -> str:
        return "n/a" if v is None else f"{v * 1e3:.2f} mm"

    def s(v: float | None) -> str:
        return "never" if v is None else f"{v:.2f} s"

    lines = [
        f"recording: {record}",
        f"tracking error (true pose, last 80% of {summary.duration_s:.1f} s): "
        f"RMS {mm(summary.rms_error_m)}, max {mm(summary.max_error_m)}",
        f"error first under 10 mm at {s(summary.reached_time_s)}, stays under from {s(summary.convergence_time_s)}",
        f"controller: {summary.iterations} steps, {summary.iteration_rate_hz:.1f} steps/s"
        + (f", {summary.motions_per_step:.2f} motions/step" if summary.motions_per_step is not None else "")
        + (f", {summary.compute_us_per_step:.0f} us compute/step" if summary.compute_us_per_step is not None else ""),
        "largest objective g over the last 80%: "
        + ("n/a" if summary.max_objective is None else f"{summary.max_objective:.3g} m^2 (the paper's bound: 2e-3)"),
        "fastest joint: "
        + (
            "n/a"
            if summary.max_joint_speed_ratio is None
            else f"{summary.max_joint_speed_ratio:.2f} x its velocity limit"
        ),
    ]
    published = _published(record, keys)
    width = max((len(k) for k in summary.recorded_messages), default=0)
    lines.append(f"  {'messages per key':<{width}}  {'recorded':>8}  {'published':>9}")
    lines += [
        f"  {k:<{width}}  {n:8d}  {published.get(k, '-'):>9}" + ("  LOST" if published.get(k, n) > n else "")
        for k, n in sorted(summary.recorded_messages.items())
    ]
    return "\n".join(lines)


def _arm_side(plan: Plan) -> list[str]:
    """The services `_run_real` starts, in its order."""
    return [*(["emulator"] if plan.arm == "emulator" else []), "controller", "trajectory"]


def _run_real(
    args: argparse.Namespace,
    plan: Plan,
    processes: Run,
    progress: Progress,
    session: zenoh.Session,
    keys: Keys,
    first_reference: FirstStamp,
    stop: threading.Event,
    observed: dict[str, int],
) -> bool:
    """Start the arm's side, the controller and the trajectory in order, each once the one before is
    up, and supervise them for the run's duration; whether the run was interrupted. With a real-time
    priority, `observed` is given the priority each service's process runs at, read from the kernel a
    second into the run."""
    if args.recorder_standby:
        processes.start_standby()
        wait_alive(session, keys, [STANDBY], processes, stop)
    if plan.arm == "emulator":
        processes.start("emulator")
        wait_alive(session, keys, ["emulator"], processes, stop)
    else:
        wait_for_samples(session, keys.joints, processes, stop)
    processes.start("controller")
    wait_alive(session, keys, ["controller"], processes, stop)
    processes.start("trajectory")
    wait_alive(session, keys, ["trajectory"], processes, stop)
    if plan.replay is None and first_reference.wait(START_TIMEOUT_S, stop) is not None:
        # the path's t = 0: a restarted trajectory resumes from there, not from the beginning
        processes.plan = dataclasses.replace(processes.plan, path_start_ns=first_reference.stamp_ns)
    started = time.monotonic()
    while not stop.is_set() and (elapsed := time.monotonic() - started) < args.duration:
        if plan.realtime_priority is not None and not observed and elapsed >= 1.0:
            for unit, child in processes.children.items():
                if (seen := observed_priority(child.process.pid)) is not None:
                    observed.update(dict.fromkeys(processes.members(unit), seen))
        for event in processes.supervise():
            say(f"hil up: {event}")
        progress.show(elapsed, args.duration)
        stop.wait(0.1)
    progress.show(min(time.monotonic() - started, args.duration), args.duration, final=True)
    return stop.is_set()


def _run_virtual(processes: Run, progress: Progress, duration_s: float, stop: threading.Event) -> int:
    """Start the clock and wait for it to grant the whole run; its exit code."""
    clock = processes.start("clock")
    started = time.monotonic()
    while clock.process.poll() is None and not stop.is_set():
        for child in processes.children.values():  # participants leave with 0 once time has ended
            if child.process.poll() not in (None, 0):
                raise ServiceDiedError(child)
        progress.show(time.monotonic() - started, duration_s, virtual=True)
        with contextlib.suppress(subprocess.TimeoutExpired):  # back as soon as time has ended
            clock.process.wait(0.1)
    progress.show(time.monotonic() - started, duration_s, final=True, virtual=True)
    if clock.process.poll() is None:
        return 130
    code = clock.process.returncode
    if code != 0:
        raise ServiceDiedError(clock)
    detail = clock.last_log_line("clock")
    say(f"hil up: {detail.split(' INFO ', 1)[-1]}" if detail else "hil up: virtual time granted")
    # Time has ended: the participants and the recorder leave by themselves, the recorder once it has every
    # sample of the last round. Stopped now, a recorder behind a busy machine would lose that round's tail.
    deadline = time.monotonic() + LEAVE_TIMEOUT_S
    for name in ("recorder", *SIM_PARTICIPANTS):
        child = processes.child(name)
        while child.process.poll() is None and time.monotonic() < deadline and not stop.is_set():
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.process.wait(0.05)
        if child.process.poll() not in (None, 0):
            raise ServiceDiedError(child)
    return 130 if stop.is_set() else 0


def run(args: argparse.Namespace) -> int:
    if not (args.duration > 0):
        raise ConfigError("duration", f"must be positive, got {args.duration}")
    from services.trajectory.service import TrajectoryConfig

    TrajectoryConfig(scenario=args.scenario)  # refuse a bad scenario before starting anything
    stem = Path(args.scenario).stem
    record = resolve_output(RecorderConfig(out=args.record or f"runs/{stem}-{{time}}.mcap", force=args.force))
    summary_json = Path(args.summary_json) if args.summary_json else record.with_suffix(".json")
    if summary_json.is_dir():
        raise ConfigError("summary-json", f"{summary_json} is a directory")
    if args.arm == "emulator":
        load_profile(args.profile, args.config)  # refuse a bad profile before starting anything
    if args.controller_config:
        from services.controller.registry import ControllerSettings  # the controllers, only to check these

        override(ControllerSettings(), read_settings(args.controller_config))  # and bad hyper-parameters
    inject_state, inject_commands = injection.from_args(args)  # and bad fault specifications
    check_clock(args.realtime_priority, args.clock)
    if args.require_realtime and (inject_state.active or inject_commands.active):
        raise ConfigError("require-realtime", "bus faults injected on purpose make a run late: not with --inject-*")
    if args.replay_reference and not Path(args.replay_reference).is_file():
        raise ConfigError("replay-reference", f"{args.replay_reference}: no such file")
    metadata = {
        "scenario": f"replay:{args.replay_reference}" if args.replay_reference else args.scenario,
        "seed": str(args.seed),
        "controller": args.controller,
        "duration_s": str(args.duration),
        "arm": args.arm,
        "clock": args.clock,
        "hil_version": __version__,
    }
    if args.arm == "emulator":
        metadata["profile"] = args.profile + (f"+{Path(args.config).name}" if args.config else "")
    for name, spec in (("inject_state", inject_state), ("inject_commands", inject_commands)):
        if spec.active:
            metadata[name] = spec.describe()
    plan = Plan(
        scenario=args.scenario,
        seed=args.seed,
        ns=args.ns,
        router_listen=args.router,
        connect=args.router,
        router_connect=tuple(args.router_connect),
        record=str(record),
        force=args.force,
        metadata=metadata,
        profile=args.profile,
        profile_config=str(Path(args.config).resolve()) if args.config else None,
        arm=args.arm,
        key_map=args.keys,
        match=args.match,
        controller=args.controller,
        controller_config=str(Path(args.controller_config).resolve()) if args.controller_config else None,
        lead_s=args.lead,
        replay=str(Path(args.replay_reference).resolve()) if args.replay_reference else None,
        inject_state=args.inject_state,
        inject_commands=args.inject_commands,
        tls=str(Path(args.tls).resolve()) if args.tls else None,
        clock=args.clock,
        duration_s=args.duration,
        sim_delay_s=sim_delay_from_args(args),
        compose=compose_groups(args.compose, args.clock == "sim", args.arm),
        wire=args.wire,
        ros_domain=args.ros_domain,
        ros_namespace=args.ros_namespace,
        ros_remap=str(Path(args.ros_remap).resolve()) if args.ros_remap else None,
        command_as=args.command_as,
        view_port=args.view,
        realtime_priority=args.realtime_priority,
    )
    if plan.view_port is not None and not args.recorder_standby and plan.tls is None:
        plan = dataclasses.replace(plan, compose=with_view(plan.compose))
    virtual = plan.clock == "sim"
    composed = {name for group in plan.compose if len(group) > 1 for name in group}
    whole = any(set(group) >= set(COMPOSABLE) for group in plan.compose)
    if virtual and plan.sim_delay_s == 0 and not whole:
        raise ConfigError(
            "sim_delay", "virtual time across processes needs a bus delay above 0: a sample must take time to "
            "reach another process (compose the whole run, --compose all, for none)"
        )  # fmt: skip
    if args.recorder_standby and "recorder" in composed:
        raise ConfigError("compose", "a standby stands in for a recorder of its own: compose the others only")
    if plan.tls and composed:
        raise ConfigError("compose", "a container presents one identity, and mutual TLS grants each service its own")
    if virtual and (args.recorder_standby or inject_state.active or inject_commands.active or plan.arm != "emulator"):
        raise ConfigError(
            "clock", "virtual time runs the emulator and the trajectory (or a replayed reference), without a "
            "standby recorder or bus faults"
        )  # fmt: skip
    bus = BusConfig(  # validates namespace, key map, certificates and the virtual bus delay
        ns=plan.ns,
        connect=(plan.connect,),
        key_map=plan.key_map,
        mode="client" if plan.tls else "peer",
        tls=plan.tls,
        identity=default_identity("up"),
        sim_delay_s=plan.sim_delay_s,
        **ros_from_args(args),  # type: ignore[arg-type]
    )
    if plan.tls is not None:
        for service in ("router", "controller", "emulator", "trajectory", "recorder"):
            tls_files(plan.tls, service)
    if plan.view_port is not None and (taken := listen_conflict(f"tcp/127.0.0.1:{plan.view_port}")) is not None:
        raise ConfigError("view", f"cannot serve on port {plan.view_port}: {taken}; choose another with --view")
    conflict = listen_conflict(plan.router_listen)  # before anything starts: another run's router, say
    if conflict is not None:
        raise ConfigError(
            "router", f"cannot listen on {plan.router_listen}: {conflict}; stop it, or choose another endpoint "
            "with --router (e.g. tcp/127.0.0.1:7448)"
        )  # fmt: skip
    log_dir = record.with_name(record.stem + "-logs")
    log_dir.mkdir(parents=True, exist_ok=True)
    if plan.arm == "emulator" and not virtual:  # where a restarted emulator finds the arm; none from before
        state = log_dir / "emulator-state.json"
        state.unlink(missing_ok=True)
        plan = dataclasses.replace(plan, emulator_state=str(state))
    stop = stop_on_signals()
    keys = bus.keys()
    processes = Run(plan, log_dir, RestartPolicy() if virtual else SUPERVISED)  # no restarts in lockstep
    say(f"hil up: {args.scenario} for {args.duration:g} s, seed {args.seed}, logs in {log_dir}")
    if plan.realtime_priority is not None and (why := refusal(plan.realtime_priority)) is not None:
        say(
            f"hil up: WARNING: real-time priority {plan.realtime_priority} refused: {why}; the run goes on at "
            "normal priority"
        )
    interrupted = False
    observed: dict[str, int] = {}
    try:
        processes.start("router")
        # the rest load beside it, and each joins the bus at its turn below
        processes.prestart(["recorder", *((*SIM_PARTICIPANTS, "clock") if virtual else _arm_side(plan))])
        wait_for_router(plan.router_listen, processes, stop)
        with open_session(bus) as session:
            check_namespace_free(session, keys, plan)
            first_reference = FirstStamp()  # before any container that may hold the trajectory starts
            first_reference.subscriber = session.declare_subscriber(keys.reference_pose, first_reference)
            processes.start("recorder")
            if not virtual:
                wait_alive(session, keys, ["recorder"], processes, stop)
            if plan.view_port is not None:  # before the arm, so that it shows the whole run
                processes.start("view")
                wait_alive(session, keys, ["view"], processes, stop)
                say(f"hil up: live view for Foxglove on ws://127.0.0.1:{plan.view_port} (docs/foxglove-layout.json)")
            progress = Progress()
            _status = session.declare_subscriber(keys.status, progress)
            if virtual:  # no one publishes before the clock's first grant, and the clock waits for everyone
                for name in SIM_PARTICIPANTS:
                    processes.start(name)
                code = _run_virtual(processes, progress, args.duration, stop)
                interrupted = stop.is_set() and code != 0
            else:
                interrupted = _run_real(args, plan, processes, progress, session, keys, first_reference, stop, observed)
    finally:
        codes = processes.stop()
    failed = {name: code for name, code in codes.items() if code not in (0, -signal.SIGINT)}
    if failed and not interrupted:
        raise HilError(f"processes did not stop cleanly: {failed} (logs in {log_dir})")
    if interrupted and launcher_ended():  # its summary would pass for a finished run's, and no one reads it
        say(f"hil up: the process that started this run has ended; {record} kept, not summarised")
        return 130
    joined_line = ""
    if len(processes.segments) > 1:
        parts = [record.rename(record.with_name(f"{record.stem}.0{record.suffix}")), *processes.segments[1:]]
        joined = join(parts, record)
        names = ", ".join(p.name for p in parts)
        joined_line = f"recorder restarted: {names} joined into {record.name} ({joined.messages} messages)"
    summary = summarize(record, keys.recorded())
    report = {
        **summary.to_json(),
        "recording": str(record),
        "scenario": args.scenario,
        "seed": args.seed,
        "restarts": processes.service_restarts(),
    }
    if report["realtime"] is not None and observed:  # those that do not report it: the router, the recorder
        report["realtime"]["priorities"] = {**observed, **report["realtime"]["priorities"]}
    summary_json.write_text(json.dumps(report, indent=2) + "\n")  # before anything is printed: see `say`
    if joined_line:
        say(joined_line)
    say(_format(summary, record, keys.recorded()))
    if processes.restarts:
        say("restarts: " + ", ".join(f"{name} {n}" for name, n in sorted(processes.restarts.items())))
    say(f"summary: {summary_json}")
    if summary.realtime is not None and not summary.realtime.kept:
        injected = inject_state.active or inject_commands.active
        advice = "as the bus faults injected make it" if injected else RERUN_IN_VIRTUAL_TIME
        say("hil up: " + summary.realtime.line(advice))
        if args.require_realtime and not interrupted:
            return NOT_REALTIME_EXIT
    return 130 if interrupted else 0
