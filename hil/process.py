"""What every process does, from its entry point on: its logging, its stop signals and stack dumps,
and its liveliness token and heartbeat. Light on purpose: `hil router` needs nothing more."""

from __future__ import annotations

import faulthandler
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Final

import zenoh

if TYPE_CHECKING:
    from hil.bus import BusConfig

__all__ = [
    "DUMP_SIGNAL",
    "HEARTBEAT_PERIOD_S",
    "STOP_SIGNALS",
    "Alive",
    "set_on_signal",
    "setup_logging",
    "stop_on_signals",
]


DUMP_SIGNAL = signal.SIGUSR2
"""Makes a service write the Python stack of each of its threads to its log, even while it is blocked
in Zenoh; `hil up` sends it to a service that does not stop in time, before killing it."""

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""Ctrl-C, a stop request, and a closed terminal or dropped SSH session: each stops a process cleanly."""
_on_signal: dict[int, threading.Event | Callable[[], None]] = {}


def setup_logging(process: str, level: int = logging.INFO) -> logging.Logger:
    """The process's logging, once, at its entry point: each line names the component (or library
    module) that wrote it, so the components of one container share one log and stay apart in it."""
    logging.basicConfig(
        level=level,
        stream=sys.stderr,
        format="%(asctime)s.%(msecs)03d %(name)s %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
    )
    zenoh.init_log_from_env_or("error")
    faulthandler.register(DUMP_SIGNAL, all_threads=True)
    return logging.getLogger(process)


def set_on_signal(signum: int, event: threading.Event | Callable[[], None]) -> None:
    """Have signal `signum` set `event` (or call it, from the thread that watches for signals); from the
    main thread.

    The event is set by a thread that the signal wakes through the wakeup fd, never by the handler: a
    Python handler runs on the main thread between two bytecodes, possibly inside `Event.wait` while it
    holds the event's lock, and `Event.set` there deadlocks (about one stop in a hundred did, for a loop
    sleeping in 1 ms waits). The fd is written even while the main thread is blocked in Zenoh.
    """
    if not _on_signal:
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
        threading.Thread(target=_watch_signals, args=(read_fd,), name="signals", daemon=True).start()
    _on_signal[signum] = event
    signal.signal(signum, _wake_only)


def _wake_only(_signum: int, _frame: object) -> None:
    """The Python handler: nothing to do, the wakeup fd has carried the signal to `_watch_signals`."""


def _watch_signals(read_fd: int) -> None:
    while True:
        for signum in os.read(read_fd, 64):
            event = _on_signal.get(signum)
            if isinstance(event, threading.Event):
                event.set()
            elif event is not None:
                event()


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT, SIGTERM or SIGHUP, so loops end and sessions close in an orderly way.

    SIGHUP stays ignored in a process started ignoring it (`nohup hil up` outlives its terminal). SIGINT
    is always taken, even where it was inherited ignored (a shell starts background jobs so): it is the
    signal `hil up` stops its services with.
    """
    stop = threading.Event()
    for signum in STOP_SIGNALS:
        if signum != signal.SIGHUP or signal.getsignal(signum) is not signal.SIG_IGN:
            set_on_signal(signum, stop)
    return stop


HEARTBEAT_PERIOD_S: Final = 1.0
"""How often a process with a health file rewrites it."""


class Alive:
    """A service on the bus: its liveliness token (`<ns>/alive/<name>`), and with `bus.health_file` a
    file rewritten every second for as long as the process runs, so a container's healthcheck can tell
    a service that is up from one that is starting or hung (the file's age), without a process of its
    own joining the bus. Keep a reference: the token lives as long as this object."""

    def __init__(self, session: zenoh.Session | None, bus: BusConfig, token_key: str | None) -> None:
        self._token = session.liveliness().declare_token(token_key) if session and token_key else None
        if bus.health_file is not None:
            path = bus.health_file
            _beat(path)  # healthy from the moment the token is declared
            threading.Thread(target=_heartbeat, args=(path,), name="heartbeat", daemon=True).start()


def _beat(path: str) -> None:
    with open(path, "w") as f:
        f.write(f"{os.getpid()} {time.time():.3f}\n")


def _heartbeat(path: str) -> None:
    while True:
        time.sleep(HEARTBEAT_PERIOD_S)
        try:
            _beat(path)
        except OSError:
            pass  # the healthcheck sees the file age, and says so
