"""`hil up`: a local router and the four services as separate processes, run, stopped, summarised.

`service_argv` is the one definition of each process's command line; docker-compose.yml holds the same
commands (a test checks it), so a compose deployment and a local run are the same system.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Final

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
from hil.codec import MsgType, codec, header_stamp_ns
from hil.container import SEPARATOR, prefixed
from hil.errors import ConfigError, DecodeError, HilError
from hil.keys import DEFAULT_NS, Keys
from hil.lifetime import spawn
from hil.messages import stamp_ns
from hil.ports import listen_conflict
from hil.realtime import RERUN_IN_VIRTUAL_TIME
from hil.recording import metadata
from hil.recover import join, segment_path
from hil.runtime import DUMP_SIGNAL, stop_on_signals
from hil.security import default_identity, tls_files
from hil.settings import override, read_settings
from hil.simtime import SIM_EPOCH_NS, participant_key
from hil.summary import RunSummary, summarize
from services.arm_emulator.profile import PROFILES, load_profile
from services.controller.matching import MATCHING
from services.controller.registry import CONTROLLERS, DEFAULT_CONTROLLER, ControllerSettings
from services.recorder.service import STANDBY, RecorderConfig, resolve_output
from services.recorder.sink import RECORDED_METADATA, KeyStats

__all__ = [
    "COMPOSED_COMPOSE_PLAN",
    "COMPOSE_PLAN",
    "SECURE_COMPOSE_PLAN",
    "SERVICE_ORDER",
    "Plan",
    "RestartPolicy",
    "Run",
    "add_arguments",
    "run",
    "service_argv",
    "wait_alive",
    "wait_for_router",
]

COMPOSE_HEALTH_FILE: Final = "/tmp/hil-health"
"""Where each container's process keeps its health file (`--health-file`)."""
SERVICE_ORDER: Final = ("router", "recorder", "emulator", "controller", "trajectory")
SIM_PARTICIPANTS: Final = ("trajectory", "emulator", "controller")
"""The services every round of virtual time waits for (the recorder only follows the rounds)."""
"""Start order; processes stop in reverse, the recorder after everything it records, the router last."""
NOT_REALTIME_EXIT: Final = 3
"""Exit code of a run that did not keep real time, with --require-realtime."""
START_TIMEOUT_S: Final = 20.0
STOP_TIMEOUT_S: Final = 5.0
LEAVE_TIMEOUT_S: Final = 60.0
"""In virtual time, how long the services have, once the clock has granted the whole run, to leave by
themselves (a recorder on a busy machine may still be writing the last rounds) before they are stopped."""
NAMESPACE_SETTLE_S: Final = 2.0
"""With --router-connect: how long the services on the other side of the link may take to be seen."""


@dataclass(frozen=True)
class Plan:
    """Everything that decides the processes' command lines."""

    scenario: str = "rectangle"
    seed: int = 0
    ns: str = DEFAULT_NS
    router_listen: str = DEFAULT_ROUTER
    connect: str = DEFAULT_ROUTER
    peer_listen: str | None = None
    """Endpoint the services' peer sessions listen on; None for an ephemeral loopback port."""
    router_connect: tuple[str, ...] = ()
    """Endpoints the local router also connects to, e.g. a bridge that serves an external arm."""
    record: str = "runs/rectangle.mcap"
    force: bool = False
    metadata: dict[str, str] = field(default_factory=dict)
    profile: str = "default"
    profile_config: str | None = None
    """TOML or YAML file overriding fields of the emulator's profile."""
    arm: str = "emulator"
    """`emulator`, or `external` when something else serves the arm-endpoint contract."""
    key_map: str = "hil"
    match: str | None = None
    """`ack` or `settle`; None for the wire's own (see the controller)."""
    controller: str = DEFAULT_CONTROLLER
    controller_config: str | None = None
    lead_s: float = 0.0
    replay: str | None = None
    """A recording whose reference stands in for the trajectory service."""
    path_start_ns: int | None = None
    """Wall-clock time of the path's t = 0, so a restarted trajectory resumes where the path is."""
    clock: str = "real"
    """`real`, or `sim`: every service in virtual time granted by `hil clock` (`hil.simtime`)."""
    duration_s: float | None = None
    """With the `sim` clock: the virtual seconds the clock grants."""
    sim_delay_s: float = SIM_DELAY_S
    """With the `sim` clock: the virtual time a sample takes between the controller and the arm."""
    emulator_state: str | None = None
    """The emulator's state file, so a restarted emulator holds the arm where it was."""
    tls: str | None = None
    """Certificates directory: every session a client of the router over mutual TLS, under its access control."""
    inject_state: str = ""
    """Bus faults on the emulator's state (`hil.injection.Injection` text); empty for none."""
    inject_commands: str = ""
    """Bus faults on the commands the emulator receives."""
    health_file: str | None = None
    """A file every process rewrites each second while it is on the bus, for a container's healthcheck."""
    trajectory_duration: str = ""
    """How long the trajectory publishes before it exits, s (empty or 0: until stopped); text, so that a
    compose file can hold a variable (`${HIL_DURATION:-0}`)."""
    recorder_summary: bool = False
    """The recorder writes the run's summary beside the recording as it stops."""
    compose: tuple[tuple[str, ...], ...] = ()
    """Groups of services each run as the components of one container (`hil container`), on one session."""
    wire: str = "hil"
    """`hil`, or `rmw_zenoh`: ROS 2's keys, attachment and graph (`hil.rmw`)."""
    ros_domain: int = 0
    ros_namespace: str = "/"
    ros_remap: str | None = None
    """On the rmw_zenoh wire: the ROS 2 domain, the nodes' namespace and a remap file."""
    command_as: str = "joint_state"
    """How the controller sends commands: JointState, or ros2_control's Float64MultiArray (`array`)."""
    view_port: int | None = None
    """With a port: the live view (`hil view`) runs beside the run, for Foxglove on ws://127.0.0.1:PORT."""


COMPOSE_PLAN: Final = Plan(
    router_listen="tcp/0.0.0.0:7447",
    connect="tcp/router:7447",
    peer_listen="tcp/0.0.0.0:0",
    record="/data/hil-{time}.mcap",
    metadata={"scenario": "rectangle", "seed": "0", "controller": DEFAULT_CONTROLLER, "profile": "default"},
    health_file=COMPOSE_HEALTH_FILE,
    trajectory_duration="${HIL_DURATION:-0}",
    recorder_summary=True,
)
"""The plan docker-compose.yml runs: services reach the router by its service name, recordings go to ./runs
with their summaries, each container's healthcheck reads its health file, and `HIL_DURATION=S` makes the
trajectory stop after S seconds (docker compose substitutes it)."""

COMPOSED_COMPOSE_PLAN: Final = dataclasses.replace(COMPOSE_PLAN, compose=(("emulator", "controller"),))
"""The plan docker-compose.composed.yml runs: the same, with the emulator and the controller the
components of one container (its service is `arm`)."""

SECURE_COMPOSE_PLAN: Final = dataclasses.replace(
    COMPOSE_PLAN, router_listen="tls/0.0.0.0:7447", connect="tls/router:7447", tls="/certs"
)
"""The plan docker-compose.secure.yml runs: the same services as clients of the router, over mutual TLS,
under its access control, with the certificates the `certs` service issues."""


def service_argv(name: str, plan: Plan) -> list[str]:
    """Arguments of `hil` that run service `name` under `plan`."""
    if name == "router":
        return _router_argv(plan)
    command, bus, own = service_parts(name, plan)
    return [command, *bus, *own]


def _router_argv(plan: Plan) -> list[str]:
    keys = ["--keys", plan.key_map] if plan.key_map != "hil" else []
    health = ["--health-file", plan.health_file] if plan.health_file else []
    argv = ["router", "--listen", plan.router_listen, *(a for e in plan.router_connect for a in ("--connect", e))]
    return argv + (["--tls", plan.tls, "--ns", plan.ns, *keys] if plan.tls else []) + health  # the keys it guards


def service_parts(name: str, plan: Plan) -> tuple[str, list[str], list[str]]:
    """The `hil` command that runs service `name` under `plan` (not the router), its bus flags (the
    same for every service) and its own."""
    bus = ["--ns", plan.ns, "--connect", plan.connect]
    bus += ["--health-file", plan.health_file] if plan.health_file else []
    if plan.tls:
        bus += ["--mode", "client", "--tls", plan.tls]
    elif plan.peer_listen:
        bus += ["--listen", plan.peer_listen]
    bus += ["--keys", plan.key_map] if plan.key_map != "hil" else []
    if plan.wire != "hil":
        bus += ["--wire", plan.wire, "--ros-domain", str(plan.ros_domain), "--ros-namespace", plan.ros_namespace]
        bus += ["--ros-remap", plan.ros_remap] if plan.ros_remap else []
    if plan.clock != "real":
        bus += ["--clock", plan.clock, "--sim-delay", f"{plan.sim_delay_s:g}"]
    if name == "clock":
        duration = ["--duration", f"{plan.duration_s:g}"] if plan.duration_s else []
        return "clock", bus, ["--participants", ",".join(SIM_PARTICIPANTS), "--observers", "recorder", *duration]
    if name == "recorder":
        meta = [arg for k, v in sorted(plan.metadata.items()) for arg in ("--meta", f"{k}={v}")]
        options = ["--force"] if plan.force else []
        options += ["--summary"] if plan.recorder_summary else []
        return "recorder", bus, ["--out", plan.record, *options, *meta]
    if name == "emulator":
        config = ["--config", plan.profile_config] if plan.profile_config else []
        config += ["--state-file", plan.emulator_state] if plan.emulator_state else []
        config += ["--inject-state", plan.inject_state] if plan.inject_state else []
        config += ["--inject-commands", plan.inject_commands] if plan.inject_commands else []
        return "emulator", bus, ["--profile", plan.profile, *config, "--seed", str(plan.seed)]
    if name == "controller":
        extra = ["--match", plan.match] if plan.match else []
        extra += ["--command-as", plan.command_as] if plan.command_as != "joint_state" else []
        extra += ["--controller-config", plan.controller_config] if plan.controller_config else []
        extra += ["--lead", str(plan.lead_s)] if plan.lead_s else []
        return "controller", bus, ["--controller", plan.controller, "--seed", str(plan.seed), *extra]
    if name == "view":
        assert plan.view_port is not None
        return "view", bus, ["--port", str(plan.view_port)]
    if name == "trajectory":
        if plan.replay:
            return "replay", bus, [plan.replay, "--replace", "trajectory", "--no-progress"]
        start = ["--path-start", str(plan.path_start_ns)] if plan.path_start_ns is not None else []
        start += ["--duration", plan.trajectory_duration] if plan.trajectory_duration else []
        return "trajectory", bus, ["--scenario", plan.scenario, *start]
    raise ValueError(f"unknown service {name!r}")


def container_argv(group: tuple[str, ...], plan: Plan) -> list[str]:
    """Arguments of `hil` that run the services of `group` as the components of one container, each
    with the command line it has alone (`hil.container.prefixed`)."""
    parts = [service_parts(name, plan) for name in group]
    own = [arg for command, _, args in parts for arg in prefixed(command, args)]
    return ["container", SEPARATOR.join(command for command, _, _ in parts), *parts[0][1], *own]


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


COMPOSABLE: Final = ("trajectory", "emulator", "controller", "recorder", "clock")
"""The services `hil up --compose` can put into containers (the router is a Zenoh router, not a component)."""


def compose_groups(specs: list[str], virtual: bool, arm: str) -> tuple[tuple[str, ...], ...]:
    """The containers `--compose` names; ConfigError, listing the valid names, for an unknown name, one
    named twice or in two groups, or a service this run does not have."""
    present = [n for n in COMPOSABLE if (n != "clock" or virtual) and (n != "emulator" or arm == "emulator")]
    groups: list[tuple[str, ...]] = []
    for spec in (g for text in specs for g in text.split(",")):
        group = tuple(present) if spec == "all" else tuple(spec.split(SEPARATOR))
        for name in group:
            if name not in present:
                why = "not a service" if name not in COMPOSABLE else "not a service of this run"
                what = repr(name) if name else "an empty name"
                raise ConfigError(
                    "compose", f"{what} in {spec!r} is {why}; the services are {', '.join(present)} (joined with "
                    f"{SEPARATOR}, groups comma-separated), or all"
                )  # fmt: skip
        twice = sorted({n for n in group if group.count(n) > 1})
        if twice:
            raise ConfigError("compose", f"{', '.join(twice)} named twice in {spec!r}")
        overlap = sorted({n for g in groups for n in g} & set(group))
        if overlap:
            raise ConfigError("compose", f"{', '.join(overlap)} in two groups: a service runs in one process")
        groups.append(group)
    return tuple(groups)


def with_view(groups: tuple[tuple[str, ...], ...]) -> tuple[tuple[str, ...], ...]:
    """The containers with the live view beside the recorder: its session receives every sample already,
    so the view costs the publishers no sample more."""
    for i, group in enumerate(groups):
        if "recorder" in group:
            return (*groups[:i], (*group, "view"), *groups[i + 1 :])
    return (*groups, ("recorder", "view"))


@dataclass
class Child:
    name: str
    process: subprocess.Popen[bytes]
    log_path: Path

    def last_log_line(self, component: str | None = None) -> str:
        """The log's last line (of those `component` wrote, in a container's log)."""
        try:
            lines = [ln for ln in self.log_path.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        if component is not None:
            lines = [ln for ln in lines if f" {component} " in ln]
        return lines[-1] if lines else ""

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """SIGINT the child's process group; if it has not exited within the timeout, have it write its stacks
        to its log (`DUMP_SIGNAL`), then SIGKILL it."""
        return stop_together([self], timeout_s)[self.name]


def stop_together(children: list[Child], timeout_s: float = STOP_TIMEOUT_S) -> dict[str, int]:
    """`Child.stop` for several at once: each is sent SIGINT, and has the same `timeout_s` to exit."""
    for child in children:
        if child.process.poll() is None:
            _signal_group(child.process, signal.SIGINT)
    deadline = time.monotonic() + timeout_s
    for child in children:
        try:
            child.process.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            _signal_group(child.process, DUMP_SIGNAL)  # where it hangs, into its log
            time.sleep(0.2)
            _signal_group(child.process, signal.SIGKILL)
            child.process.wait()
    return {child.name: child.process.returncode for child in children}


def _signal_group(process: subprocess.Popen[bytes], sig: int) -> None:
    try:
        os.killpg(process.pid, sig)
    except ProcessLookupError:
        pass


class ServiceDiedError(HilError):
    def __init__(self, child: Child, why: str = "exited early") -> None:
        detail = child.last_log_line()
        super().__init__(
            f"{child.name} {why} with code {child.process.returncode}"
            + (f": {detail}" if detail else "")
            + f" (log: {child.log_path})"
        )


@dataclass(frozen=True)
class RestartPolicy:
    """`restart: unless-stopped`, as docker compose has it, with a bounded back-off and a limit."""

    services: frozenset[str] = frozenset()
    """Services started again when they die; the death of any other ends the run."""
    backoff_s: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    """Wait before the n-th restart of a service within the window (the last one repeats)."""
    limit: int = 5
    """More deaths than this within `window_s` and the service is given up on: the run stops."""
    window_s: float = 60.0
    permanent_codes: frozenset[int] = frozenset({2})
    """Exit codes no restart can mend (a bad configuration): the run stops at once."""
    immediate: frozenset[str] = frozenset()
    """Services started again at once the first time they die within the window (no back-off)."""


SUPERVISED: Final = RestartPolicy(
    services=frozenset({"router", "recorder", STANDBY, "emulator", "controller", "trajectory"}),
    immediate=frozenset({"recorder"}),  # every moment without it is a moment not recorded
)
"""`hil up`'s policy. A restarted recorder writes a new segment (`run.1.mcap`, ...), joined with the
others into the recording when the run ends; with a standby recorder, the standby takes over instead."""


class Run:
    """The processes of one `hil up` (or of a benchmark), started in order and stopped in stages: the
    services at once, then the recorder, after everything it records, and the router last."""

    def __init__(self, plan: Plan, log_dir: Path, policy: RestartPolicy = RestartPolicy()) -> None:
        self.plan = plan
        self.log_dir = log_dir
        self.policy = policy
        self.children: dict[str, Child] = {}
        self.restarts: dict[str, int] = {}
        self._argv: dict[str, list[str] | None] = {}
        self._deaths: dict[str, list[float]] = {}
        self._due: dict[str, float] = {}
        self._logs: list[IO[bytes]] = []
        self.segments = [Path(plan.record)]
        """The recorder's files, one per life."""
        self.units = {SEPARATOR.join(group): group for group in plan.compose}
        """Each container's name (its services joined with +) and its services."""
        self._unit_of = {name: unit for unit, group in self.units.items() for name in group}

    def unit_of(self, name: str) -> str:
        """The child that runs service `name`: the container that holds it, or the service's own process."""
        return self._unit_of.get(name, name)

    def members(self, unit: str) -> tuple[str, ...]:
        return self.units.get(unit, (unit,))

    def service_restarts(self) -> dict[str, int]:
        """Restarts per service: a restarted container restarted each of its services."""
        return {name: n for unit, n in self.restarts.items() for name in self.members(unit)}

    def child(self, name: str) -> Child:
        """The child that runs service `name`."""
        return self.children[self.unit_of(name)]

    def start(self, name: str, argv: list[str] | None = None) -> Child:
        """Start `hil ARGV` (the plan's command line for `name` by default, or for the container that holds
        it, if that is not running already) in its own process group, as a child that ends with this
        process (`hil.lifetime`); the log of a restarted service goes on after its earlier lives'."""
        unit = self.unit_of(name)
        running = self.children.get(unit)
        if unit in self.units and running is not None and running.process.poll() is None:
            return running  # started with another of its components
        log_path = self.log_dir / f"{unit}.log"
        log = open(log_path, "ab" if unit in self._argv else "wb")  # a later life's log goes on
        self._logs.append(log)
        group = self.units.get(unit)
        if argv is not None:
            command = argv
        elif group is not None:
            command = container_argv(group, self.plan)
        else:
            command = service_argv(unit, self.plan)
        process = spawn([sys.executable, "-m", "hil", *command], stdout=log, stderr=subprocess.STDOUT)
        child = Child(unit, process, log_path)
        self.children[unit] = child
        self._argv[unit] = argv
        return child

    def check(self) -> None:
        """ServiceDiedError for the first child that has exited (no restarts)."""
        for child in self.children.values():
            if child.process.poll() is not None:
                raise ServiceDiedError(child)

    def supervise(self, now: float | None = None) -> list[str]:
        """Restart, after their back-off, the children that died and may restart; what happened, one line
        each. ServiceDiedError for a death that ends the run."""
        now = time.monotonic() if now is None else now
        events = []
        for name, child in list(self.children.items()):
            code = child.process.poll()
            if code is None:
                continue
            members = self.members(name)
            if not set(members) <= self.policy.services:
                raise ServiceDiedError(child)
            if code in self.policy.permanent_codes:
                raise ServiceDiedError(child, "cannot start")
            if members == ("recorder",) and self._standing_by():
                events.append(self._take_over(child, code))
                continue
            if name not in self._due:
                deaths = [t for t in self._deaths.get(name, []) if now - t < self.policy.window_s] + [now]
                self._deaths[name] = deaths
                if len(deaths) > self.policy.limit:
                    raise ServiceDiedError(child, f"died {len(deaths)} times within {self.policy.window_s:g} s, last")
                delay = self.policy.backoff_s[min(len(deaths), len(self.policy.backoff_s)) - 1]
                if self.policy.immediate & set(members) and len(deaths) == 1:
                    delay = 0.0
                self._due[name] = now + delay
                detail = child.last_log_line()
                events.append(
                    f"{name} exited with code {code}" + (f" ({detail})" if detail else "") + f"; restart in {delay:g} s"
                )
            if name in self._due and now >= self._due[name]:
                del self._due[name]
                self.restarts[name] = self.restarts.get(name, 0) + 1
                if "recorder" in members:  # a new segment: the killed one keeps every chunk it completed
                    self.segments.append(self._next_segment())
                    self.plan = dataclasses.replace(self.plan, record=str(self.segments[-1]))
                self.start(name, self._argv[name])
                events.append(f"{name} restarted ({self.restarts[name]} so far)")
        return events

    def _next_segment(self) -> Path:
        return segment_path(self.segments[0], len(self.segments) + (STANDBY in self.children))

    def start_standby(self) -> Child:
        """A second recorder that holds the last seconds in memory, to take over if the recorder dies."""
        plan = dataclasses.replace(self.plan, record=str(self._next_segment()))
        return self.start(STANDBY, [*service_argv("recorder", plan), "--standby"])

    def _standing_by(self) -> bool:
        standby = self.children.get(STANDBY)
        return standby is not None and standby.process.poll() is None

    def _take_over(self, dead: Child, code: int) -> str:
        """The standby records from what it holds on, in the next segment; a new standby is started."""
        standby = self.children.pop(STANDBY)
        _signal_group(standby.process, signal.SIGUSR1)
        self.segments.append(segment_path(self.segments[0], len(self.segments)))
        self.children["recorder"] = standby
        self.restarts["recorder"] = self.restarts.get("recorder", 0) + 1
        self.start_standby()
        detail = dead.last_log_line()
        return (
            f"recorder exited with code {code}" + (f" ({detail})" if detail else "")
            + f"; its standby took over, into {self.segments[-1].name}"
        )  # fmt: skip

    def stop(self) -> dict[str, int]:
        # in three stages, each at once: the services, then what records them, then the router they meet at
        units = list(reversed(list(self.children)))
        recording = [u for u in units if u != "router" and {"recorder", STANDBY} & set(self.members(u))]
        stages = [[u for u in units if u != "router" and u not in recording], recording, ["router"]]
        codes: dict[str, int] = {}
        for stage in stages:
            codes.update(stop_together([self.children[u] for u in stage if u in self.children]))
        for log in self._logs:
            log.close()
        return codes


def wait_for_router(endpoint: str, run: Run, stop: threading.Event) -> None:
    host, _, port = endpoint.split("/", 1)[1].rpartition(":")
    deadline = time.monotonic() + START_TIMEOUT_S
    while not stop.is_set():
        run.check()
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise HilError(
                    f"router did not accept connections on {endpoint} within {START_TIMEOUT_S:.0f} s"
                ) from None
            stop.wait(0.05)


def _check_namespace_free(session: zenoh.Session, keys: Keys, plan: Plan) -> None:
    """HilError if services of another run are on this bus under the plan's namespace (reached through
    --router-connect, or left running by a run that was not stopped): their samples would mix with
    this run's."""
    names = ["recorder", STANDBY, "controller", "trajectory"] + (["emulator"] if plan.arm == "emulator" else [])
    ours = {keys.alive(n) for n in names} | {participant_key(plan.ns, n) for n in SIM_PARTICIPANTS}
    # through --router-connect, what is on the other side is known once the routers have linked up
    deadline = time.monotonic() + (NAMESPACE_SETTLE_S if plan.router_connect else 0.0)
    while True:
        found = set()
        for pattern in (keys.alive("*"), participant_key(plan.ns, "*")):
            found |= {str(r.ok.key_expr) for r in session.liveliness().get(pattern, timeout=1.0) if r.ok}
        taken = sorted(k.rsplit("/", 1)[1] for k in found & ours)
        if taken:
            raise HilError(
                f"another run's services are on the bus under {plan.ns} ({', '.join(taken)}); stop that run, "
                "or choose another namespace with --ns"
            )
        if found or time.monotonic() >= deadline:
            return
        time.sleep(0.1)


def wait_alive(session: zenoh.Session, keys: Keys, names: list[str], run: Run, stop: threading.Event) -> None:
    """Block until every named service has declared its liveliness token."""
    deadline = time.monotonic() + START_TIMEOUT_S
    wanted = {keys.alive(n) for n in names}
    while not stop.is_set():
        run.check()
        alive = {str(r.ok.key_expr) for r in session.liveliness().get(keys.alive("*"), timeout=0.5) if r.ok}
        if wanted <= alive:
            return
        if time.monotonic() > deadline:
            missing = sorted(n for n in names if keys.alive(n) not in alive)
            raise HilError(f"{', '.join(missing)} did not come up within {START_TIMEOUT_S:.0f} s")
        stop.wait(0.05)


def _wait_for_samples(session: zenoh.Session, key: str, run: Run, stop: threading.Event) -> None:
    """Block until something publishes on `key`: how an external arm shows it is there."""
    subscriber = session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
    deadline = time.monotonic() + START_TIMEOUT_S
    while not stop.is_set() and subscriber.try_recv() is None:
        run.check()
        if time.monotonic() > deadline:
            raise HilError(f"no external arm: nothing published on {key} within {START_TIMEOUT_S:.0f} s")
        stop.wait(0.05)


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


def _run_real(
    args: argparse.Namespace,
    plan: Plan,
    processes: Run,
    progress: Progress,
    session: zenoh.Session,
    keys: Keys,
    first_reference: FirstStamp,
    stop: threading.Event,
) -> bool:
    """Start the arm's side, the controller and the trajectory in order, each once the one before is
    up, and supervise them for the run's duration; whether the run was interrupted."""
    if args.recorder_standby:
        processes.start_standby()
        wait_alive(session, keys, [STANDBY], processes, stop)
    if plan.arm == "emulator":
        processes.start("emulator")
        wait_alive(session, keys, ["emulator"], processes, stop)
    else:
        _wait_for_samples(session, keys.joints, processes, stop)
    processes.start("controller")
    wait_alive(session, keys, ["controller"], processes, stop)
    processes.start("trajectory")
    wait_alive(session, keys, ["trajectory"], processes, stop)
    if plan.replay is None and first_reference.wait(START_TIMEOUT_S, stop) is not None:
        # the path's t = 0: a restarted trajectory resumes from there, not from the beginning
        processes.plan = dataclasses.replace(processes.plan, path_start_ns=first_reference.stamp_ns)
    started = time.monotonic()
    while not stop.is_set() and (elapsed := time.monotonic() - started) < args.duration:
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
        stop.wait(0.1)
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
        while child.process.poll() is None and time.monotonic() < deadline and not stop.wait(0.05):
            pass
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
        override(ControllerSettings(), read_settings(args.controller_config))  # and bad hyper-parameters
    inject_state, inject_commands = injection.from_args(args)  # and bad fault specifications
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
    )
    if plan.view_port is not None and not args.recorder_standby and plan.tls is None:
        plan = dataclasses.replace(plan, compose=with_view(plan.compose))
    virtual = plan.clock == "sim"
    composed = {name for group in plan.compose if len(group) > 1 for name in group}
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
    interrupted = False
    try:
        processes.start("router")
        wait_for_router(plan.router_listen, processes, stop)
        with open_session(bus) as session:
            _check_namespace_free(session, keys, plan)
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
                interrupted = _run_real(args, plan, processes, progress, session, keys, first_reference, stop)
    finally:
        codes = processes.stop()
    failed = {name: code for name, code in codes.items() if code not in (0, -signal.SIGINT)}
    if failed and not interrupted:
        raise HilError(f"processes did not stop cleanly: {failed} (logs in {log_dir})")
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
