"""`hil`: one command-line tool for the whole system and for each of its processes.

Each subcommand is a module of `hil.commands`, or a component (`hil.container.COMPONENTS`) run in a
container of one."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any, Final, NoReturn

from hil import __version__, priority
from hil.bus import add_bus_arguments, bus_config_from_args
from hil.container import (
    COMPONENTS,
    ComponentError,
    Member,
    members_of,
    parse_members,
    run_container,
    split_spec,
)
from hil.errors import ConfigError, HilError
from hil.lifetime import PARENT_ENV, follow_parent
from hil.ports import listen_conflict

__all__ = ["COMMANDS", "main"]


class OneLineParser(argparse.ArgumentParser):
    """Reports a bad argument as a single `ERROR:` line."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"ERROR: {self.prog}: {message}\n")


def _container_arguments(container: argparse.ArgumentParser) -> None:
    container.add_argument(
        "components",
        metavar="COMPONENT+COMPONENT...",
        help=f"the components to run on one session: {', '.join(COMPONENTS)}; each takes the flags of "
        "`hil COMPONENT`, prefixed with its name (--emulator.profile ideal; a positional argument as "
        "--replay.recording FILE); the bus flags below are shared",
    )
    add_bus_arguments(container)


def _module_arguments(module: str, bus: bool = False) -> Callable[[argparse.ArgumentParser], None]:
    """The arguments of the command that `module` runs, imported only when that command is parsed."""

    def add(parser: argparse.ArgumentParser) -> None:
        importlib.import_module(module).add_arguments(parser)
        if bus:
            add_bus_arguments(parser)

    return add


def _replay_arguments(parser: argparse.ArgumentParser) -> None:
    _module_arguments(COMPONENTS["replay"], bus=True)(parser)
    parser.add_argument(
        "--view",
        type=int,
        metavar="PORT",
        help="serve the replay live to Foxglove on ws://127.0.0.1:PORT as it goes (`hil view`)",
    )


COMMAND_MODULES: Final = {
    "up": "run the whole system locally and summarise the run",
    "analyze": "summaries, figures and a report from recordings",
    "recover": "every complete chunk of a broken recording, re-indexed",
    "experiment": "run a matrix of real runs and tabulate them",
    "bench": "measure the loop, recorder, replay, scale",
    "certs": "issue a CA and a certificate per identity for mutual TLS (--tls DIR)",
    "echo": "send every bench ping straight back (for hil bench)",
    "router": "run a Zenoh router",
    "conformance": "check an arm endpoint against the contract",
    "graph": "list the ROS 2 nodes and topics on the bus (rmw_zenoh's graph)",
}
"""The subcommands that are a module of this package (`hil.commands.NAME`, with `add_arguments(parser)`
and `run(args)`), and their help lines."""

COMMANDS: Final[dict[str, tuple[str, Callable[[argparse.ArgumentParser], None]]]] = {
    **{name: (help_line, _module_arguments(f"hil.commands.{name}")) for name, help_line in COMMAND_MODULES.items()},
    "container": ("run several components in one process, on one Zenoh session", _container_arguments),
    **{name: (f"run the {name} process", _module_arguments(module, bus=True)) for name, module in COMPONENTS.items()},
    "replay": ("run the replay process (with --view, its live view too)", _replay_arguments),
}
"""Each `hil` subcommand: its help line, and what adds its arguments."""


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of `hil`, with the arguments of `command` only (all commands' if None): a process
    started for one command does not import the modules of all the others."""
    parser = OneLineParser(
        prog="hil", description="One command-line tool for the whole system and for each of its processes."
    )
    parser.add_argument("--version", action="version", version=f"hil {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    for name, (help_line, add_arguments) in COMMANDS.items():
        subparser = sub.add_parser(name, help=help_line)
        if command is None or command == name:
            add_arguments(subparser)
            if name in COMPONENTS or name == "container":
                priority.add_arguments(subparser, os.environ.get(priority.PRIORITY_ENV))
                subparser.add_argument(
                    "--start-on-input",
                    action="store_true",
                    help="load and check everything, then join the bus only once a line comes on stdin (how "
                    "`hil up` starts its services ahead of their turn); end with 0 if stdin closes first",
                )
    return parser


def run(args: argparse.Namespace, members_args: dict[str, argparse.Namespace] | None = None) -> int:
    """Run the parsed command: a command module's `run(args)`, or the components of a container."""
    from hil.process import setup_logging, stop_on_signals

    if args.command in COMMAND_MODULES:
        module: Any = importlib.import_module(f"hil.commands.{args.command}")
        return int(module.run(args))
    bus = bus_config_from_args(args)
    priority.check_clock(args.realtime_priority, bus.clock)
    setup_logging(args.command)
    if args.command == "container":
        names = split_spec(args.components)
        members = members_of(names, members_args if members_args is not None else parse_members(names, [])[1], bus)
    else:
        members = members_of([args.command], {args.command: args}, bus)
    if args.command == "replay" and args.view is not None:  # the replay and its live view, ending together
        from services.view.service import ViewConfig
        from services.view.service import prepare as prepare_view

        taken = listen_conflict(f"tcp/127.0.0.1:{args.view}")
        if taken is not None:
            raise ConfigError("view", f"cannot serve on port {args.view}: {taken}; choose another with --view")
        replay, view = members[0], prepare_view(ViewConfig(port=args.view), bus)
        for node in view:
            node.follows = replay.nodes[0].name  # type: ignore[attr-defined]
        members = [replay, Member("view", view)]
    if args.start_on_input and not sys.stdin.readline():
        return 0  # the launcher ended, or stopped waiting for this process, before its turn
    stop = stop_on_signals()
    if args.realtime_priority is not None:  # set up: now the process and the threads it starts from here on
        priority.hold(args.realtime_priority, args.command, stop)
    return run_container(members, bus, stop)


def main(argv: Sequence[str] | None = None) -> NoReturn:
    """The `hil` command: runs it and ends the process with its exit code.

    It ends with os._exit, everything written and closed by then: Zenoh's threads do not survive the
    interpreter's finalization. One that enters Python while it runs is ended with pthread_exit, and
    that unwinding through Rust frames aborts the process ("FATAL: exception not rethrown", code -6;
    python/cpython#87135, PyO3/pyo3#6084), seen here as a container on a busy machine failing a
    finished run. Every thread the services start is a daemon, and nothing is registered with atexit.
    """
    code = _command(argv)
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed pipe, or a closed stream
            stream.flush()
    os._exit(code)


def _command(argv: Sequence[str] | None) -> int:
    follow_parent(os.environ.pop(PARENT_ENV, None))  # a child of `hil up` and the like ends with its launcher
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # inherited, as a shell starts a background job
        signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C and `hil up`'s stop still stop it
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        members_args = None
        if argv[:1] == ["container"] and len(argv) > 1 and not argv[1].startswith("-"):
            # each component's flags go to its own parser; the container's parser takes the rest
            shared, members_args = parse_members(split_spec(argv[1]), argv[2:])
            argv = argv[:2] + shared
        args = build_parser(argv[0] if argv and argv[0] in COMMANDS else None).parse_args(argv)
        code = run(args, members_args)
    except HilError as exc:
        print(f"ERROR: {exc}", file=sys.stderr)
        cause = exc.cause if isinstance(exc, ComponentError) else exc
        code = 2 if isinstance(cause, ConfigError) else 1
    except KeyboardInterrupt:
        code = 130
    return code
