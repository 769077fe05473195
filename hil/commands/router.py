"""`hil router`: a local Zenoh router, the rendezvous point through which the services' peer sessions find
each other."""

from __future__ import annotations

import argparse
import os
import threading
from typing import Final

from hil import priority
from hil.bus import BusConfig, add_bus_arguments, bus_config_from_args, open_session
from hil.process import Alive, setup_logging, stop_on_signals

__all__ = ["NAME", "add_arguments", "main", "run"]

NAME: Final = "router"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser, mode="router")
    priority.add_arguments(parser, os.environ.get(priority.PRIORITY_ENV))


def run(args: argparse.Namespace) -> int:
    bus = bus_config_from_args(args)
    priority.check_clock(args.realtime_priority, bus.clock)
    return main(bus, stop_on_signals(), args.realtime_priority)


def main(bus: BusConfig, stop: threading.Event, realtime_priority: int | None = None) -> int:
    log = setup_logging(NAME)
    if realtime_priority is not None:
        priority.hold(realtime_priority, NAME, stop)
    with open_session(bus) as session:
        log.info("routing on %s (zid %s)", ", ".join(bus.listen), session.info.zid())
        _alive = Alive(None, bus, None)  # no token of its own: it is the bus
        stop.wait()
    return 0
