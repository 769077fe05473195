"""`hil`: one command-line tool for the whole system and for each of its processes."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from hil import __version__
from hil.bus import add_bus_arguments, bus_config_from_args, sessions_left_open
from hil.errors import ConfigError, HilError

__all__ = ["SERVICES", "main"]

SERVICES = {
    "trajectory": "services.trajectory.service",
    "emulator": "services.arm_emulator.service",
    "controller": "services.controller.service",
    "recorder": "services.recorder.service",
    "relay": "services.relay.service",
    "replay": "services.replay.service",
    "clock": "services.clock.service",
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
    from hil import analyze, experiment, recover

    analyze.add_arguments(sub.add_parser("analyze", help="summaries, figures and a report from recordings"))
    recover.add_arguments(sub.add_parser("recover", help="every complete chunk of a broken recording, re-indexed"))
    experiment.add_arguments(sub.add_parser("experiment", help="run a matrix of real runs and tabulate them"))
    from hil import bench

    bench.add_arguments(sub.add_parser("bench", help="measure the loop, recorder, replay, scale"))
    certs = sub.add_parser("certs", help="issue a CA and a certificate per identity for mutual TLS (--tls DIR)")
    certs.add_argument("out", metavar="DIR", help="directory to write ca.pem and NAME.pem, NAME.key into")
    certs.add_argument(
        "--host",
        action="append",
        metavar="NAME_OR_IP",
        help="a name or address clients reach the router at, repeatable (default localhost and 127.0.0.1)",
    )
    certs.add_argument("--days", type=int, default=825, help="validity, days (default %(default)s)")
    certs.add_argument("--force", action="store_true", help="replace an existing CA and its certificates")
    certs.add_argument("--if-missing", action="store_true", help="do nothing, successfully, if DIR holds a CA already")
    add_bus_arguments(sub.add_parser("echo", help="send every bench ping straight back (for hil bench)"))
    add_bus_arguments(sub.add_parser("router", help="run a Zenoh router"), mode="router")
    conformance = sub.add_parser("conformance", help="check an arm endpoint against the contract")
    conformance.add_argument(
        "--match",
        choices=("ack", "settle"),
        default="ack",
        help="require acknowledgements (ack) or not (settle, e.g. a ROS 2 arm) (default %(default)s)",
    )
    conformance.add_argument("--sensor-rate", type=float, help="expected state rate, Hz (default: any >= 100 Hz)")
    conformance.add_argument("--tolerance", type=float, default=1e-3, help="joint position tolerance, rad")
    conformance.add_argument("--skip", action="append", default=[], metavar="RULE", help="skip a rule, repeatable")
    conformance.add_argument("--json", metavar="FILE", help="write the checks and their figures to FILE")
    add_bus_arguments(conformance)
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
    if args.command == "analyze":
        from hil import analyze

        return analyze.run(args)
    if args.command == "recover":
        from hil import recover

        return recover.run(args)
    if args.command == "experiment":
        from hil import experiment

        return experiment.run(args)
    if args.command == "bench":
        from hil import bench

        return bench.run(args)
    if args.command == "certs":
        from hil import security

        if not 1 <= args.days <= 36500:
            raise ConfigError("days", f"must be within [1, 36500], got {args.days}")
        hosts = args.host or ["localhost", "127.0.0.1"]
        if args.if_missing and (Path(args.out) / "ca.pem").exists():
            print(f"hil certs: {args.out} holds a CA already; nothing issued")
            return 0
        written = security.write_certificates(args.out, hosts, days=args.days, force=args.force)
        identities = len(written) // 2 - 1
        print(f"hil certs: a CA and {identities} identities in {args.out}; the router's is for {', '.join(hosts)}")
        return 0
    bus = bus_config_from_args(args)
    if args.command == "router":
        from hil import router

        return router.main(bus, stop_on_signals())
    if args.command == "echo":
        from hil import echo

        return echo.main(bus, stop_on_signals())
    if args.command == "conformance":
        from hil import conformance

        options = conformance.ConformanceOptions(
            match=args.match, sensor_rate_hz=args.sensor_rate, tolerance_rad=args.tolerance, skip=tuple(args.skip)
        )
        return conformance.main(bus, options, args.json)
    service = importlib.import_module(SERVICES[args.command])
    config = service.config_from_args(args)
    return int(service.main(config, bus, stop_on_signals()))


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        code = run(args)
    except HilError as exc:
        print(f"ERROR: {exc}", file=sys.stderr)
        code = 2 if isinstance(exc, ConfigError) else 1
    except KeyboardInterrupt:
        code = 130
    if sessions_left_open():  # its threads would keep the interpreter from exiting
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code
