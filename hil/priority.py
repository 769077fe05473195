"""Real-time scheduling for a process, as ros2_control's controller manager takes it: every thread under
SCHED_FIFO at the priority asked for (threads started later inherit it), memory locked, and the garbage
collector's heap frozen once the process is set up (`freeze_heap`).

With the kernel's real-time throttling off (`/proc/sys/kernel/sched_rt_runtime_us` at 1000000, as on
these machines), a FIFO thread that spins would have its core to itself for as long as it spins, the
user's shell included. So each thread is bounded by RLIMIT_RTTIME. A thread that runs `RTTIME_S` of CPU
time without blocking gets the kernel's SIGXCPU, and the process ends with one line naming the cause
(`EXIT_RTTIME`); supervision restarts it as it restarts any crash. One that cannot even end itself
`RTTIME_GRACE_S` later is killed by the kernel.

From its stop request on a process runs at normal priority (`to_normal`): what it does then, a recorder
finishing its file say, is not real time, and must not be cut short by the bound.

Where the OS refuses, `grant` says what is missing in one warning, and the process runs on at normal
priority: no CAP_SYS_NICE and an RLIMIT_RTPRIO below the priority (`ulimit -r`; a container without
`cap_add: [SYS_NICE]` or `ulimits: rtprio`), or a cgroup that grants real-time threads no runtime.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import logging
import os
import resource
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Final

__all__ = [
    "EXIT_RTTIME",
    "PRIORITY_ENV",
    "RTTIME_S",
    "Granted",
    "add_arguments",
    "check_clock",
    "freeze_heap",
    "grant",
    "granted_priority",
    "hold",
    "observed_priority",
    "parse_priority",
    "refusal",
    "to_normal",
]

PRIORITY_ENV: Final = "HIL_REALTIME_PRIORITY"
"""The priority every process takes when its command line gives none (a compose file sets it)."""
RTTIME_S: Final = 0.5
"""Most CPU time a real-time thread may take without blocking: a service's thread blocks every period."""
RTTIME_GRACE_S: Final = 0.5
"""After the soft limit, the hard one: the kernel's SIGKILL, for a process that could not end itself."""
EXIT_RTTIME: Final = 128 + signal.SIGXCPU
"""The exit code of a process ended by the bound, as a shell reports a death by SIGXCPU."""
CAP_SYS_NICE: Final = 23
MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
"""mlockall's flags (sys/mman.h). On fault: each page is locked as it is first touched, so that the
address space a Python process reserves and never uses is not made resident."""
_log = logging.getLogger("realtime")
_granted = 0


def parse_priority(text: str) -> int:
    """An argparse type: a SCHED_FIFO priority, 1 to 99."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a priority from 1 to 99, got {text!r}") from None
    if not 1 <= value <= 99:
        raise argparse.ArgumentTypeError(f"must be within [1, 99] (SCHED_FIFO's priorities), got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser, default: str | None) -> None:
    """`--realtime-priority N`; `default` is the environment's `PRIORITY_ENV`, read at the entry point."""
    parser.add_argument(
        "--realtime-priority",
        type=parse_priority,
        default=default or None,
        metavar="N",
        help="run every thread of this process under SCHED_FIFO at priority N (1-99), its memory locked, each "
        f"thread bounded by {RTTIME_S:g} s of CPU without blocking (RLIMIT_RTTIME); where the OS refuses, one "
        f"warning and normal priority. Not with --clock sim (default ${PRIORITY_ENV}, else normal priority)",
    )


@dataclass(frozen=True)
class Granted:
    """What the OS granted a process: the FIFO priority its threads run at (0: normal) and whether its
    memory is locked, and what is missing for the rest."""

    priority: int
    locked: bool
    missing: tuple[str, ...] = ()

    def warning(self, asked: int) -> str | None:
        """One line saying what the OS refused, or None if it granted everything."""
        if not self.missing:
            return None
        if self.priority:
            return f"real-time priority {asked} granted, but {'; '.join(self.missing)}"
        return f"real-time priority {asked} refused: {'; '.join(self.missing)}; running at normal priority"


def _capabilities() -> int:
    """This process's effective capabilities, as a bit set."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("CapEff:"):
            return int(line.split()[1], 16)
    return 0


def refusal(priority: int) -> str | None:
    """Why the OS would refuse this process SCHED_FIFO at `priority`, as far as its capabilities and
    limits tell; None where they allow it (a cgroup may still refuse: `grant` says so)."""
    if _capabilities() & (1 << CAP_SYS_NICE):
        return None
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    if soft == resource.RLIM_INFINITY or soft >= priority:
        return None
    return (
        f"no CAP_SYS_NICE and an RLIMIT_RTPRIO of {soft} (ulimit -r; in a container cap_add: [SYS_NICE], "
        f"or ulimits: rtprio: {priority})"
    )


def _tasks() -> list[int]:
    return [int(tid) for tid in os.listdir("/proc/self/task")]


def _set_all(policy: int, priority: int) -> None:
    for tid in _tasks():
        try:
            os.sched_setscheduler(tid, policy, os.sched_param(priority))
        except ProcessLookupError:
            pass  # a thread that ended meanwhile


def _lock_memory() -> str | None:
    """mlockall on fault, current and future pages; why not, or None."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
        return None
    err = ctypes.get_errno()
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    limit = "unlimited" if soft == resource.RLIM_INFINITY else f"{soft // 1024} KiB"
    return (
        f"memory not locked ({os.strerror(err)}: no CAP_IPC_LOCK and an RLIMIT_MEMLOCK of {limit}; ulimit -l, "
        "in a container ulimits: memlock: -1)"
    )


def grant(priority: int, name: str, rttime_s: float = RTTIME_S) -> Granted:
    """Every thread of this process under SCHED_FIFO at `priority`, bounded by RLIMIT_RTTIME, and its
    memory locked; from the main thread, before the process opens its session (Zenoh's threads then
    inherit it). A runaway thread ends the process with one line naming `name`. One warning line
    when the OS refuses any of it."""
    global _granted
    from hil.process import set_on_signal

    missing: list[str] = []
    soft = round(rttime_s * 1e6)
    _, hard = resource.getrlimit(resource.RLIMIT_RTTIME)
    wanted = soft + round(RTTIME_GRACE_S * 1e6)
    resource.setrlimit(resource.RLIMIT_RTTIME, (soft, wanted if hard == resource.RLIM_INFINITY else min(hard, wanted)))
    set_on_signal(signal.SIGXCPU, lambda: _runaway(name, rttime_s))
    try:
        _set_all(os.SCHED_FIFO, priority)
        _granted = priority
    except PermissionError:
        missing.append(
            refusal(priority)
            or "the kernel refused it although this process has CAP_SYS_NICE: its cgroup grants real-time "
            "threads no runtime (cgroup v1's cpu.rt_runtime_us; docker run --cpu-rt-runtime)"
        )
    locked = _lock_memory()
    if locked is not None:
        missing.append(locked)
    granted = Granted(_granted, locked is None, tuple(missing))
    warning = granted.warning(priority)
    if warning is not None:
        _log.warning(warning)
    return granted


def _runaway(name: str, rttime_s: float) -> None:
    print(
        f"ERROR: {name}: a thread ran {rttime_s * 1e3:.0f} ms at real-time priority without blocking "
        f"(RLIMIT_RTTIME): the kernel's SIGXCPU ended the process",
        file=sys.stderr,
        flush=True,
    )
    os._exit(EXIT_RTTIME)


def to_normal() -> None:
    """Every thread back to normal priority (SCHED_OTHER), for what a process does once it is asked to
    stop; its reports still give the priority it ran at."""
    if _granted:
        _set_all(os.SCHED_OTHER, 0)


def granted_priority() -> int:
    """The SCHED_FIFO priority this process's threads were granted; 0 for normal priority."""
    return _granted


def freeze_heap() -> None:
    """Everything the process has made so far kept out of the collector's passes: what it collects
    from here on is what the loop makes, a short pass, not the whole heap of a loaded model."""
    gc.collect()
    gc.freeze()


def observed_priority(pid: int) -> int | None:
    """The SCHED_FIFO or SCHED_RR priority process `pid` runs at, read from the kernel (0: normal
    priority); None if it is gone."""
    try:
        policy = os.sched_getscheduler(pid)
        param = os.sched_getparam(pid)
    except (ProcessLookupError, PermissionError):
        return None
    return param.sched_priority if policy in (os.SCHED_FIFO, os.SCHED_RR) else 0


def check_clock(priority: int | None, clock: str) -> None:
    """ConfigError for a priority asked of a process in virtual time: it keeps no real time."""
    if priority is not None and clock == "sim":
        from hil.errors import ConfigError

        raise ConfigError("realtime-priority", "virtual time needs no priority: not with --clock sim")


def hold(priority: int, name: str, stop: threading.Event) -> Granted:
    """`grant` for a process about to join the bus, its heap frozen, back at normal priority from `stop` on."""
    granted = grant(priority, name)
    freeze_heap()

    def back_to_normal() -> None:
        stop.wait()
        to_normal()

    threading.Thread(target=back_to_normal, name="realtime-stop", daemon=True).start()
    return granted
