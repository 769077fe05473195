"""Components: the services as parts one process can hold, on one Zenoh session, as a ROS 2 component
container holds nodes.

A component is a service module with `add_arguments(parser)`, `config_from_args(args)` and
`prepare(config, bus) -> Component`: preparing checks the config and loads what the component needs
(a bad one is refused before any session is open), and gives the component's `run(session, stop)`,
which is handed the open session and the stop event, opens its own side of the clock on that session,
and opens no session itself. `hil SERVICE` runs a
container of one; `hil container A+B+...` runs several on one session, each component with the flags it
takes alone, prefixed with its name (`--emulator.profile ideal`, `--replay.recording FILE` for a
positional argument); the bus flags are the container's, shared by all. The key expressions and the
bytes on the wire do not change: Zenoh delivers a put to the subscribers of its own session and to
every remote one alike.

Each component runs on a thread of its own, except the emulator beside the controller (`HOSTED_BY`):
it runs on the controller's thread, so that the control loop crosses no thread per probe. On the wall
clock its loop runs whenever the controller waits (`hil.clock.SharedClock`); in virtual time the
controller hands it the turn by a call (`hil.simtime.hosting`). Either way it publishes every sample as
it does alone.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import logging
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, Final, NoReturn, TypeVar

import zenoh

from hil.bus import BusConfig, open_session
from hil.clock import NEVER_NS, Loop, SharedClock, on_this_thread
from hil.errors import ConfigError, HilError
from hil.simtime import HostedEnd, hosting

if TYPE_CHECKING:
    from hil.executor import Node

__all__ = [
    "COMPONENTS",
    "HOSTED_BY",
    "Component",
    "ComponentError",
    "Guest",
    "Hostable",
    "Member",
    "Simulable",
    "alongside",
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
T = TypeVar("T")
Component = Callable[[zenoh.Session, threading.Event], int]
"""A prepared component: run it on an open session until it ends or the event is set; its exit code."""
HOSTED_BY: Final = {"emulator": "controller", "trajectory": "controller"}
"""A component that runs on another's thread when one container holds both. On the wall clock the arm's
loop runs whenever the controller waits (`hil.clock.SharedClock`), so a command and the pose that
answers it cross no thread, and so does the trajectory's (its references then take no interpreter lock
from the loop, 1000 times a second); in virtual time the controller hands the arm its turn by a call
(`hil.simtime.hosting`), not over the bus to another thread. A component hosts only where it can be a
guest (`Hostable`): the trajectory, on the wall clock."""
SWITCH_INTERVAL_S: Final = 0.0002
"""The interpreter's thread switch interval in a container of several: its components share one
interpreter lock, and at Python's default (5 ms) a component that computes would hold a 1 kHz loop up
for five of its periods."""


@dataclass(frozen=True)
class Guest:
    """A component started on another's thread: what ends it, and its loop, which that thread runs (on
    the wall clock), or its end of the control loop, which that thread's pair clock calls (in virtual
    time)."""

    close: Callable[[], int]
    poll: Loop | None = None
    virtual: HostedEnd | None = None


@dataclass(frozen=True)
class Hostable:
    """A prepared component that can also run as a guest on another component's thread (`HOSTED_BY`)."""

    run: Component
    start: Callable[[zenoh.Session, threading.Event, SharedClock, Callable[[BaseException], None]], Guest]
    """Open it on the session, with the shared thread's clock: from then on its loop is shared. What it
    raises later off that thread (setting itself up) it hands to the last argument."""
    node: Callable[[], Node] | None = None
    """It as a node of the virtual-time executor, where it can be one (`Simulable`)."""

    def __call__(self, session: zenoh.Session, stop: threading.Event) -> int:
        return self.run(session, stop)


@dataclass(frozen=True)
class Simulable:
    """A prepared component that can also run as a node of the virtual-time executor (`hil.executor`):
    when every participant of a run in virtual time is in one container, the container runs them so."""

    run: Component
    node: Callable[[], Node] | None
    """The node; None where this component's configuration needs the bus (the rmw_zenoh wire, say)."""

    def __call__(self, session: zenoh.Session, stop: threading.Event) -> int:
        return self.run(session, stop)


EXECUTED: Final = frozenset({"clock", "trajectory", "emulator", "controller"})
"""The components a container must hold, in virtual time, to run them on the executor: the clock and every
participant of its rounds (the recorder may join them)."""


def executor_nodes(members: Sequence[Member], bus: BusConfig) -> list[Node] | None:
    """The members as nodes of the virtual-time executor, if this container holds a whole run in virtual
    time and each of its members can be one; None otherwise (they run on threads, in the rounds)."""
    names = {m.name for m in members}
    if bus.clock != "sim" or not EXECUTED <= names:
        return None
    factories = [getattr(m.run, "node", None) for m in members]
    if any(f is None for f in factories):
        return None
    return [f() for f in factories if f is not None]


def run_executor(members: Sequence[Member], nodes: list[Node], bus: BusConfig, stop: threading.Event) -> int:
    """The nodes of a whole run on the virtual-time executor, on this thread, with the bus at its edge: a
    sample goes on Zenoh only while a subscriber outside this process wants its key."""
    from hil.executor import NodeError, VirtualExecutor, ZenohEdge
    from hil.runtime import declare_alive

    clock = next(n for n in nodes if n.name == "clock")
    span: tuple[int, int] = clock.span()  # type: ignore[attr-defined]
    with open_session(bus) as session:
        alive = [declare_alive(session, bus, m.name) for m in members if m.name != "clock"]
        executor = VirtualExecutor(*span, ZenohEdge(session))
        try:
            codes = executor.run(nodes, stop)
        except NodeError as exc:
            raise ComponentError(exc.name, exc.cause) from None
        del alive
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
    """One component of a container, configured."""

    name: str
    run: Component


def members_of(names: Sequence[str], args: dict[str, argparse.Namespace], bus: BusConfig) -> list[Member]:
    """Each named component prepared from its parsed flags: every one is checked before any starts."""
    members = []
    for name in names:
        module = module_of(name)
        try:
            members.append(Member(name, module.prepare(module.config_from_args(args[name]), bus)))
        except HilError as exc:
            if len(names) == 1:
                raise
            raise ComponentError(name, exc) from None
    return members


def alongside(main: Member, side: Member) -> Member:
    """`main`, with `side` on a thread of its own for as long as `main` runs (a replay and its live view):
    the two end together, and a failure of either ends both, naming the component."""

    def run(session: zenoh.Session, stop: threading.Event) -> int:
        side_stop = threading.Event()
        failed: list[BaseException] = []

        def run_side() -> None:
            try:
                side.run(session, side_stop)
            except BaseException as exc:  # ends the main one too, and is raised once it has
                failed.append(exc)
                stop.set()

        thread = threading.Thread(target=run_side, name=side.name, daemon=True)
        thread.start()
        try:
            code = main.run(session, stop)
        except HilError as exc:
            raise ComponentError(main.name, exc) from None
        finally:
            side_stop.set()
            thread.join(timeout=5.0)
        if failed:
            cause = failed[0]
            raise ComponentError(side.name, cause if isinstance(cause, HilError) else HilError(repr(cause)))
        return code

    return Member(main.name, run)


def run_container(members: Sequence[Member], bus: BusConfig, stop: threading.Event) -> int:
    """Run `members` on one session until each has returned; the first non-zero code, or
    ComponentError naming the first component that raised (the others are stopped, and finish what
    they hold: a recorder finalises its recording)."""
    nodes = executor_nodes(members, bus)
    if nodes is not None:
        return run_executor(members, nodes, bus, stop)
    with open_session(bus) as session:
        if len(members) == 1:  # a service alone: on the main thread, as it always ran
            return members[0].run(session, stop)
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
        failures: list[tuple[str, BaseException]] = []
        codes: dict[str, int] = {}

        # each its own stop event, as a process of its own has: a component may end itself (its side of
        # virtual time does, at the end of time) while the others still finish their work
        stops = {m.name: threading.Event() for m in members}

        def pass_stop_on() -> None:
            stop.wait()
            for own in stops.values():
                own.set()

        threading.Thread(target=pass_stop_on, name="container-stop", daemon=True).start()

        def failed(name: str, exc: BaseException) -> None:  # whatever it is, it stops the container, named
            if not isinstance(exc, HilError):
                logging.getLogger(name).exception("failed")
            failures.append((name, exc))
            stop.set()

        def guarded(name: str, clock: SharedClock, loop: Loop) -> Loop:
            def poll(now: int) -> int:
                if stops[name].is_set():
                    return NEVER_NS
                try:
                    return loop(now)
                except BaseException as exc:
                    clock.unshare(poll)
                    failed(name, exc)
                    return NEVER_NS

            return poll

        def named(name: str, end: HostedEnd) -> HostedEnd:
            """What a guest raises on its host's thread, raised as its own."""

            def guard(call: Callable[[], T]) -> T:
                try:
                    return call()
                except BaseException as exc:
                    raise ComponentError(name, exc) from exc

            return HostedEnd(
                lambda t: guard(lambda: end.turn(t)),
                lambda: guard(end.end_round),
                lambda: guard(end.next_round),
            )

        def run(member: Member, guests: Sequence[Member]) -> None:
            started: list[tuple[str, Guest]] = []
            clock = SharedClock()
            ends: dict[str, HostedEnd] = {}
            try:
                for guest in guests:
                    assert isinstance(guest.run, Hostable)
                    opened = guest.run.start(session, stops[guest.name], clock, functools.partial(failed, guest.name))
                    started.append((guest.name, opened))
                    if opened.poll is not None:
                        clock.share(guarded(guest.name, clock, opened.poll))
                    if opened.virtual is not None:
                        ends[guest.name] = named(guest.name, opened.virtual)
                with on_this_thread(clock), hosting(ends):
                    codes[member.name] = member.run(session, stops[member.name])
                    for name, _ in started:  # the host has ended: its guests run on until they are stopped
                        clock.sleep_until(NEVER_NS, stops[name])
            except ComponentError as exc:  # a guest's, raised in its turn
                failed(exc.name, exc.cause)
            except BaseException as exc:
                failed(guests[len(started)].name if len(started) < len(guests) else member.name, exc)
            for name, opened in started:
                try:
                    codes[name] = opened.close()
                except BaseException as exc:
                    failed(name, exc)

        hosted = hosts(members)
        threads = [
            threading.Thread(target=run, args=(m, hosted.get(m.name, [])), name=m.name, daemon=True)
            for m in members
            if not any(m in guests for guests in hosted.values())
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        if failures:
            name, exc = failures[0]
            raise ComponentError(name, exc)
        return next((code for code in (codes.get(m.name, 0) for m in members) if code), 0)


def hosts(members: Sequence[Member]) -> dict[str, list[Member]]:
    """The guests each component's thread runs (`HOSTED_BY`), by host name."""
    names = {m.name for m in members}
    hosted: dict[str, list[Member]] = {}
    for member in members:
        host = HOSTED_BY.get(member.name)
        if host in names and isinstance(member.run, Hostable):
            hosted.setdefault(host, []).append(member)
    return hosted
