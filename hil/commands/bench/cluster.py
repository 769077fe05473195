"""What every stage of `hil bench` shares: its options, a router with the processes started on it, and
the accounting of a process's memory and CPU."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
import zenoh

from hil.bus import BusConfig
from hil.codec import MsgType, codec
from hil.commands.launch import Plan
from hil.commands.supervisor import Run, wait_alive, wait_for_router
from hil.errors import HilError
from hil.keys import Keys
from hil.lifetime import spawn
from hil.messages import pose_stamped
from services.controller.names import DEFAULT_CONTROLLER

__all__ = [
    "BenchInterruptedError",
    "BenchOptions",
    "Cluster",
    "Vector",
    "cluster",
    "cpu_seconds",
    "free_endpoint",
    "free_port",
    "pose_payload",
    "rss_mib",
    "run_up",
    "stats",
]


NS: Final = "bench"


IDENTITY: Final = np.array([0.0, 0.0, 0.0, 1.0])


IN_FLIGHT_S: Final = 0.5
"""Wait after the last sample before stopping its recorder: what is still on its way is not a loss."""


STOP_WAIT_S: Final = 30.0


Vector = npt.NDArray[np.float64]


class BenchInterruptedError(HilError):
    def __init__(self) -> None:
        super().__init__("interrupted")


@dataclass(frozen=True)
class BenchOptions:
    """How long and how hard each figure is measured; `quick` only proves that every part works."""

    round_trips: int = 5000
    step_run_s: float = 20.0
    compute_s: float = 10.0
    """Virtual seconds of the rectangle each controller computes."""
    recorder_rates: tuple[int, ...] = (5_000, 10_000, 20_000, 40_000, 80_000, 160_000)
    recorder_s: float = 5.0
    writer_messages: int = 200_000
    max_arms: int = 6
    scale_s: float = 10.0
    scale_rate_hz: float = 1000.0
    relay_s: float = 3.0
    scale_controller: str = DEFAULT_CONTROLLER
    sim_s: float = 30.0
    """Virtual seconds of the rectangle in the virtual-time runs."""
    sim_pairs: int = 3
    """The composed run and its models alone, one after the other, this many times: the machine's speed
    drifts by tens of percent from one minute to the next, and the ratio is taken pair by pair."""
    view_pairs: int = 6
    """Runs with the live view and a client, and without, each: single wall-clock runs differ by 10%
    here, so a 5% cost needs several pairs."""
    view_run_s: float = 10.0

    @classmethod
    def quick(cls) -> BenchOptions:
        return cls(
            round_trips=300,
            step_run_s=3.0,
            compute_s=1.0,
            recorder_rates=(2_000,),
            recorder_s=0.5,
            writer_messages=20_000,
            max_arms=1,
            scale_s=1.0,
            relay_s=0.5,
            sim_s=1.0,
            sim_pairs=1,
            view_pairs=1,
            view_run_s=1.5,
        )


def stats(us: Vector) -> dict[str, float]:
    return {
        "p50": float(np.median(us)),
        "p99": float(np.percentile(us, 99)),
        "mean": float(us.mean()),
        "n": int(us.size),
    }


def free_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


class Cluster:
    """A router on a free loopback port and the processes started on it, stopped in reverse."""

    def __init__(self, log_dir: Path, stop: threading.Event) -> None:
        self.endpoint = free_endpoint()
        self.stop_event = stop
        log_dir.mkdir(parents=True, exist_ok=True)
        self.run = Run(Plan(router_listen=self.endpoint, connect=self.endpoint), log_dir)
        self.run.start("router")
        wait_for_router(self.endpoint, self.run, stop)

    def bus(self, ns: str = NS) -> BusConfig:
        return BusConfig(ns=ns, connect=(self.endpoint,))

    def start(self, name: str, command: str, ns: str, *args: str) -> subprocess.Popen[bytes]:
        return self.run.start(name, [command, "--ns", ns, "--connect", self.endpoint, *args]).process

    def wait_alive(self, session: zenoh.Session, ns: str, names: list[str]) -> None:
        wait_alive(session, Keys(ns), names, self.run, self.stop_event)

    def stop(self, name: str) -> int:
        """Stop one process before the others; it is no longer watched."""
        return self.run.children.pop(name).stop()

    def close(self) -> dict[str, int]:
        return self.run.stop()


@contextmanager
def cluster(log_dir: Path, stop: threading.Event) -> Iterator[Cluster]:
    c = Cluster(log_dir, stop)
    try:
        yield c
    finally:
        c.close()


def pose_payload() -> bytes:
    return codec(MsgType.POSE_STAMPED).encode(pose_stamped(time.time_ns(), np.zeros(3), IDENTITY))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_up(argv: list[str], log_path: Path, stop: threading.Event) -> int:
    """A whole `hil up` to its end, its output in `log_path`; its exit code. Interrupted, it is stopped
    as Ctrl-C stops it (it stops its own processes)."""
    with open(log_path, "wb") as log:
        up = spawn(argv, stdout=log, stderr=subprocess.STDOUT)
    try:
        while up.poll() is None:
            if stop.wait(0.1):
                os.killpg(up.pid, signal.SIGINT)
                up.wait(STOP_WAIT_S)
                raise BenchInterruptedError
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
            up.wait()
    return up.returncode


def rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def cpu_seconds(pid: int) -> float | None:
    """User plus system CPU time of a process so far, from /proc."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
