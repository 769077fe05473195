"""The processes of a run: the plan that decides them and each one's `hil` command line.

`service_argv` is the one definition of each process's command line; docker-compose.yml holds the same
commands (a test checks it), so a compose deployment and a local run are the same system.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Final

from hil.bus import (
    DEFAULT_ROUTER,
    SIM_DELAY_S,
)
from hil.container import SEPARATOR, prefixed
from hil.errors import ConfigError
from hil.keys import DEFAULT_NS
from services.controller.names import DEFAULT_CONTROLLER

__all__ = [
    "COMPOSABLE",
    "COMPOSED_COMPOSE_PLAN",
    "COMPOSE_PLAN",
    "SECURE_COMPOSE_PLAN",
    "SERVICE_ORDER",
    "SIM_PARTICIPANTS",
    "Plan",
    "compose_groups",
    "container_argv",
    "service_argv",
    "service_parts",
    "with_view",
]

COMPOSE_HEALTH_FILE: Final = "/tmp/hil-health"
"""Where each container's process keeps its health file (`--health-file`)."""
SERVICE_ORDER: Final = ("router", "recorder", "emulator", "controller", "trajectory")
"""Start order; processes stop in reverse, the recorder after everything it records, the router last."""
SIM_PARTICIPANTS: Final = ("trajectory", "emulator", "controller")
"""The services every round of virtual time waits for (the recorder only follows the rounds)."""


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
    """`real`, or `sim`: every service in virtual time owned by `hil clock` (`hil.lockstep`)."""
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
    realtime_priority: int | None = None
    """Every process under SCHED_FIFO at this priority (`hil.priority`); None for normal priority."""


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
    argv += ["--tls", plan.tls, "--ns", plan.ns, *keys] if plan.tls else []  # the keys it guards
    return argv + health + _priority(plan)


def _priority(plan: Plan) -> list[str]:
    return ["--realtime-priority", str(plan.realtime_priority)] if plan.realtime_priority is not None else []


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
    bus += _priority(plan)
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
