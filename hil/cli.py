"""`hil`: one command-line tool for the whole system and for each of its processes."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

from hil import __version__
from hil.bus import add_bus_arguments, bus_config_from_args
from hil.errors import ConfigError, HilError

__all__ = ["SERVICES", "main"]

SERVICES = {
    "trajectory": "services.trajectory.service",
    "emulator": "services.arm_emulator.service",
    "controller": "services.controller.service",
    "recorder": "services.recorder.service",
}
"""`hil` subcommand to the module of the service it runs; each has add_arguments, config_from_args, main."""


class OneLineParser(argparse.ArgumentParser):
    """Reports a bad argument as a single `ERROR:` line."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"ERROR: {self.prog}: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="hil", description=__doc__)
    parser.add_argument("--version", action="version", version=f"hil {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    from hil import up

    up.add_arguments(sub.add_parser("up", help="run the whole system locally and summarise the run"))
    add_bus_arguments(sub.add_parser("router", help="run a Zenoh router"), mode="router")
    for name, module in SERVICES.items():
        service_parser = sub.add_parser(name, help=f"run the {name} process")
        importlib.import_module(module).add_arguments(service_parser)
        add_bus_arguments(service_parser)
    return parser


def run(args: argparse.Namespace) -> int:
    from hil.runtime import stop_on_signals

    if args.command == "up":
        from hil import up

        return up.run(args)
    bus = bus_config_from_args(args)
    if args.command == "router":
        from hil import router

        return router.main(bus, stop_on_signals())
    service = importlib.import_module(SERVICES[args.command])
    config = service.config_from_args(args)
    return int(service.main(config, bus, stop_on_signals()))


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except HilError as exc:
        print(f"ERROR: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, ConfigError) else 1
    except KeyboardInterrupt:
        return 130
