"""`hil echo`: sends every sample on `<ns>/ping` straight back on `<ns>/pong`.

The other end of `hil bench`'s bare round trip: nothing but Zenoh and the Python callback between the
two puts, so it is the floor every process of the system stands on.
"""

from __future__ import annotations

import argparse
import threading
from typing import Final

import zenoh

from hil.bus import BusConfig, add_bus_arguments, bus_config_from_args, open_session
from hil.process import setup_logging, stop_on_signals

__all__ = ["NAME", "add_arguments", "main", "ping_key", "pong_key", "run"]

NAME: Final = "echo"


def ping_key(ns: str) -> str:
    return f"{ns}/ping"


def pong_key(ns: str) -> str:
    return f"{ns}/pong"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser)


def run(args: argparse.Namespace) -> int:
    return main(bus_config_from_args(args), stop_on_signals())


def main(bus: BusConfig, stop: threading.Event) -> int:
    log = setup_logging(NAME)
    with open_session(bus) as session:
        pong = session.declare_publisher(pong_key(bus.ns), congestion_control=zenoh.CongestionControl.BLOCK)

        def echo(sample: zenoh.Sample) -> None:
            pong.put(sample.payload)

        _subscriber = session.declare_subscriber(ping_key(bus.ns), echo)
        _token = session.liveliness().declare_token(bus.keys().alive(NAME))
        log.info("echoing %s to %s", ping_key(bus.ns), pong_key(bus.ns))
        stop.wait()
    return 0
