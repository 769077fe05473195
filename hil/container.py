"""Components: the services as parts one process can hold, on one Zenoh session, as a ROS 2 component
container holds nodes.

A component is a service module with `add_arguments(parser)`, `config_from_args(args)` and
`prepare(config, bus) -> list[Node]`: preparing checks the config and loads what the component needs (a
bad one is refused before any session is open), and gives its nodes (`hil.executor.Node`), which hold no
thread, no session and no clock. `hil SERVICE` runs a container of one; `hil container A+B+...` runs
several, each component with the flags it takes alone, prefixed with its name (`--emulator.profile
ideal`, `--replay.recording FILE` for a positional argument); the bus flags are the container's, shared
by all. Either way, one executor (`hil.executor.Executor`) runs every node of the process on one thread,
on the clock the bus flags name (`run_container`): the wall clock; virtual time in the process, when it
holds every service of the run; or virtual time with the other processes (`hil.lockstep`). The key
expressions and the bytes on the wire do not change: a sample reaches the nodes of the process by a call,
and every subscriber elsewhere by Zenoh.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import ModuleType
from typing import Final, NoReturn, Protocol, runtime_checkable

import zenoh

from hil.bus import BusConfig, open_session
from hil.clock import VirtualClock, WallClock
from hil.edge import ZenohEdge
from hil.errors import ConfigError, HilError
from hil.executor import Clock, Executor, Node, NodeError
from hil.lockstep import Coordinator, LockstepClock
from hil.runtime import Alive, HealthNode, Healthy, declare_alive

__all__ = [
    "COMPONENTS",
    "ComponentError",
    "Member",
    "TimeOwner",
    "members_of",
    "parse_members",
    "prefixed",
    "run_container",
    "split_spec",
]

COMPONENTS: Final = {
    "trajectory": "services.trajectory.service",
    "emulator": "services.arm_emulator.service",
    "controller": "services.controller.service",
    "recorder": "services.recorder.service",
    "relay": "services.relay.service",
    "replay": "services.replay.service",
    "clock": "services.clock.service",
    "view": "services.view.service",
}
"""Each component's name (its `hil` subcommand) and module."""
SEPARATOR: Final = "+"
SWITCH_INTERVAL_S: Final = 0.0002
"""The interpreter's thread switch interval on the wall clock: Zenoh's threads hand samples over in
Python, and at Python's default (5 ms) a node that computes would hold a sample of a 1 kHz loop up for
five of its periods."""


@runtime_checkable
class TimeOwner(Protocol):
    """What the node of `hil clock` says of virtual time (`services.clock`): its span, and the services
    that must join before it starts."""

    start_ns: int
    until_ns: int
    services: tuple[str, ...]


def choose_clock(members: Sequence[Member], bus: BusConfig, session: zenoh.Session) -> Clock:
    """The clock of a process holding `members`: the wall clock; virtual time in this process when it
    holds the owner of time and every service it waits for; else virtual time with the other processes."""
    if bus.clock != "sim":
        return WallClock()
    owners = [n for m in members for n in m.nodes if isinstance(n, TimeOwner)]
    held = {m.service for m in members}
    owner = owners[0] if owners else None
    if owner is not None and set(owner.services) <= held:
        return VirtualClock(owner.start_ns, owner.until_ns)
    coordinator = Coordinator(owner.services, owner.start_ns, owner.until_ns) if owner is not None else None
    label = SEPARATOR.join(m.name for m in members)
    return LockstepClock(session, bus.ns, label, held, round(bus.sim_delay_s * 1e9), coordinator)


def run_container(members: Sequence[Member], bus: BusConfig, stop: threading.Event) -> int:
    """Run the nodes of `members` on one executor, on one session, until time ends, they have all
    finished, or `stop` is set; the first non-zero code, or ComponentError naming the component whose
    node raised (the others are closed all the same, and finish what they hold: a recorder finalises its
    recording)."""
    owner = {n.name: m.name for m in members for n in m.nodes}
    with open_session(bus) as session:
        clock = choose_clock(members, bus, session)
        edge = ZenohEdge(session, gated=isinstance(clock, VirtualClock), virtual=clock.virtual)
        nodes: list[Node] = [n for m in members for n in m.nodes]
        if not clock.virtual:
            sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
            healthy = [HealthNode(n, bus.keys()) for n in nodes if isinstance(n, Healthy)]
            owner.update({h.name: owner[h.of.name] for h in healthy})
            nodes += healthy
        alive: dict[str, Alive] = {}

        def declare() -> None:  # once their subscriptions are declared: `hil up` then starts the next one
            alive.update({m.name: declare_alive(session, bus, m.service) for m in members})

        def known_as(node: str, service: str) -> None:
            member = owner[node]
            alive.pop(member, None)
            alive[member] = declare_alive(session, bus, service)

        executor = Executor(clock, edge)
        executor.on_known_as = known_as
        try:
            codes = executor.run(nodes, stop, started=declare)
        except NodeError as exc:
            if len(members) == 1 and isinstance(exc.cause, HilError):  # a service alone says it as it is
                raise exc.cause from None
            raise ComponentError(owner.get(exc.name, exc.name), exc.cause) from None
        alive.clear()  # the tokens last until the nodes have closed
    return next((code for code in codes.values() if code), 0)


class ComponentError(HilError):
    """A component of a container failed; names it, with its own one-line error."""

    def __init__(self, name: str, cause: BaseException) -> None:
        self.name = name
        self.cause = cause
        text = str(cause) if isinstance(cause, HilError) else f"{type(cause).__name__}: {cause}"
        super().__init__(f"component {name}: {text}")


def split_spec(spec: str, field: str = "container") -> tuple[str, ...]:
    """The component names of `A+B+...`; ConfigError, listing the valid names, for an unknown one or
    one named twice."""
    names = tuple(spec.split(SEPARATOR))
    valid = ", ".join(COMPONENTS)
    for name in names:
        if name not in COMPONENTS:
            what = "an empty name" if not name else f"unknown component {name!r}"
            raise ConfigError(field, f"{what} in {spec!r}; the components are {valid} (joined with {SEPARATOR})")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(field, f"{', '.join(twice)} named twice in {spec!r}")
    return names


def module_of(name: str) -> ModuleType:
    return importlib.import_module(COMPONENTS[name])


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise ConfigError(self.prog, message)


@functools.cache
def _parser(name: str) -> tuple[_Parser, tuple[str, ...]]:
    """Component `name`'s own parser, built once, and the names of its positional arguments."""
    parser = _Parser(prog=name, add_help=False)
    module_of(name).add_arguments(parser)
    return parser, tuple(a.dest for a in parser._actions if not a.option_strings)


def prefixed(name: str, argv: Sequence[str]) -> list[str]:
    """A component's own command line (as `hil NAME` takes it) as a container's flags for it:
    `--flag` becomes `--NAME.flag`, a positional argument `--NAME.DEST VALUE`."""
    parser, positional = _parser(name)
    takes_value = {o for a in parser._actions if a.nargs != 0 for o in a.option_strings}
    out: list[str] = []
    taken = 0
    wants_value = False  # the flag just written waits for its value
    for token in argv:
        if token.startswith("--"):
            out.append(f"--{name}.{token[2:]}")
            wants_value = "=" not in token and token in takes_value
        elif wants_value:
            out.append(token)
            wants_value = False
        else:
            out += [f"--{name}.{positional[taken]}", token]
            taken += 1
    return out


def parse_members(names: Sequence[str], argv: Sequence[str]) -> tuple[list[str], dict[str, argparse.Namespace]]:
    """Split a container's flags: those prefixed `--NAME.` parsed by component NAME's own parser (so a
    bad one is refused as `hil NAME` refuses it), the rest returned for the container's bus flags."""
    own: dict[str, list[str]] = {n: [] for n in names}
    shared: list[str] = []
    current = shared
    for token in argv:
        if not token.startswith("--"):
            (current if not token.startswith("-") or _is_number(token) else shared).append(token)
            continue
        prefix, dot, flag = token[2:].partition(".")
        if not dot or "=" in prefix:
            current = shared
            shared.append(token)
        elif prefix in own:
            current = own[prefix]
            current.append("--" + flag)
        else:
            what = "a component not in this container" if prefix in COMPONENTS else "not a component"
            raise ConfigError("container", f"{token}: {prefix!r} is {what} ({SEPARATOR.join(names)})")
    parsed = {}
    for name in names:
        parser, positional = _parser(name)
        tokens: list[str] = []
        flags = iter(own[name])
        for token in flags:  # `--DEST VALUE` of a positional argument: the value alone, in its place
            dest, eq, value = token[2:].partition("=")
            tokens.append((value if eq else next(flags, "")) if dest in positional else token)
        parsed[name] = parser.parse_args(tokens)
    return shared, parsed


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


@dataclass(frozen=True)
class Member:
    """One component of a container, configured: its nodes, and the service it runs as (a replay standing
    in for the trajectory is the trajectory to the others)."""

    name: str
    nodes: list[Node] = field(default_factory=list)
    service: str = ""

    def __post_init__(self) -> None:
        if not self.service:
            object.__setattr__(self, "service", self.name)


def members_of(names: Sequence[str], args: dict[str, argparse.Namespace], bus: BusConfig) -> list[Member]:
    """Each named component prepared from its parsed flags: every one is checked before any starts."""
    members = []
    for name in names:
        module = module_of(name)
        try:
            nodes = module.prepare(module.config_from_args(args[name]), bus)
        except HilError as exc:
            if len(names) == 1:
                raise
            raise ComponentError(name, exc) from None
        service = getattr(nodes[0], "service", name) if nodes else name
        members.append(Member(name, list(nodes), service))
    return members
