"""`hil graph`: the ROS 2 graph on the bus, as `ros2 node list` and `ros2 topic info -v` show it
(`hil.graph`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil.bus import add_bus_arguments, bus_config_from_args
from hil.errors import ConfigError
from hil.graph import read_graph

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--wait", type=float, default=1.0, metavar="S", help="how long to gather the tokens, s (default %(default)s)"
    )
    parser.add_argument("--json", metavar="FILE", help="also write the graph to FILE")
    add_bus_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if not 0 < args.wait <= 60:
        raise ConfigError("wait", f"must be within (0, 60] s, got {args.wait}")
    graph = read_graph(bus_config_from_args(args), args.wait)
    print("\n".join(graph.lines()))
    if args.json:
        Path(args.json).write_text(json.dumps(graph.to_json(), indent=2) + "\n")
    return 0
