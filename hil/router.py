"""A local Zenoh router: the rendezvous point through which the services' peer sessions find each other."""

from __future__ import annotations

import threading

from hil.bus import BusConfig, open_session
from hil.runtime import Alive, setup_logging

__all__ = ["main"]

NAME = "router"


def main(bus: BusConfig, stop: threading.Event) -> int:
    log = setup_logging(NAME)
    with open_session(bus) as session:
        log.info("routing on %s (zid %s)", ", ".join(bus.listen), session.info.zid())
        _alive = Alive(None, bus, None)  # no token of its own: it is the bus
        stop.wait()
    return 0
