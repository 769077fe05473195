"""`hil conformance`: checks an arm endpoint against the contract (`hil.conformance`) and prints the
table of rules; exit code 1 if a rule fails."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from hil.bus import add_bus_arguments, bus_config_from_args, open_session
from hil.conformance import ConformanceOptions, format_table, run_checks

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--match",
        choices=("ack", "settle"),
        default="ack",
        help="require acknowledgements (ack) or not (settle, e.g. a ROS 2 arm) (default %(default)s)",
    )
    parser.add_argument("--sensor-rate", type=float, help="expected state rate, Hz (default: any >= 100 Hz)")
    parser.add_argument("--tolerance", type=float, default=1e-3, help="joint position tolerance, rad")
    parser.add_argument("--skip", action="append", default=[], metavar="RULE", help="skip a rule, repeatable")
    parser.add_argument("--json", metavar="FILE", help="write the checks and their figures to FILE")
    add_bus_arguments(parser)


def run(args: argparse.Namespace) -> int:
    bus = bus_config_from_args(args)
    options = ConformanceOptions(
        match=args.match, sensor_rate_hz=args.sensor_rate, tolerance_rad=args.tolerance, skip=tuple(args.skip)
    )
    with open_session(bus) as session:
        checks = run_checks(session, bus.keys(), options)
    print(format_table(checks))
    failed = [c.rule for c in checks if c.status == "FAIL"]
    if args.json:
        Path(args.json).write_text(json.dumps([asdict(c) for c in checks], indent=2) + "\n")
    print(f"conformance: {'FAIL (' + ', '.join(failed) + ')' if failed else 'PASS'}")
    return 1 if failed else 0
