"""Real-time priority (`--realtime-priority`, `hil.priority`): granted to every process of a run and read
back from the kernel while it goes on; refused in one warning, the run going on at normal priority; a
runaway thread stopped by the kernel, the machine responsive meanwhile; bad values refused before
anything starts."""

from __future__ import annotations

import itertools
import json
import os
import resource
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from hil.lifetime import spawn
from hil.priority import EXIT_RTTIME
from tests.conftest import free_port, hil_command, pids_of, scaled

PROCESSES = ("router", "recorder", "emulator", "controller", "trajectory")
RUNAWAY = Path(__file__).parent / "runaway.py"
SCHED_FIFO = 1


def scheduling(pid: int) -> set[tuple[int, int]]:
    """(policy, real-time priority) of every thread of process `pid`, from /proc (fields 41 and 40 of stat)."""
    found = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # a thread that ended meanwhile
        found.add((int(fields[38]), int(fields[37])))  # the fields after the command's name start at 3
    return found


def test_every_process_of_a_run_runs_under_fifo_at_the_priority(tmp_path: Path) -> None:
    router, record = f"tcp/127.0.0.1:{free_port()}", tmp_path / "run.mcap"
    up = spawn(
        hil_command(
            "up", "--controller", "pinv", "--duration", "5", "--record", str(record), "--router", router,
            "--realtime-priority", "10",
        ),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    seen: dict[str, set[tuple[int, int]]] = {}
    try:
        deadline = time.monotonic() + scaled(60)
        while up.poll() is None and time.monotonic() < deadline and len(seen) < len(PROCESSES):
            for (
                name
            ) in PROCESSES:  # each, once it has joined the bus (a process started ahead waits at normal priority)
                for pid in pids_of(name, router):
                    if (threads := scheduling(pid)) == {(SCHED_FIFO, 10)}:
                        seen[name] = threads
            time.sleep(0.1)
        output = up.communicate(timeout=scaled(60))[0]
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
    assert set(seen) == set(PROCESSES), (seen, output)
    assert up.returncode == 0, output
    assert "WARNING" not in output
    realtime = json.loads(record.with_suffix(".json").read_text())["realtime"]
    assert realtime["priorities"] == dict.fromkeys(PROCESSES, 10)


@pytest.mark.skipif(shutil.which("setpriv") is None, reason="setpriv is missing: it drops the capability")
def test_a_refused_priority_is_one_warning_and_the_run_goes_on(tmp_path: Path) -> None:
    """Without CAP_SYS_NICE (dropped from the bounding set, so a root child has it no more) and with an
    RLIMIT_RTPRIO of 0, as in a container without SYS_NICE."""
    record = tmp_path / "run.mcap"
    argv = hil_command(
        "up", "--controller", "pinv", "--duration", "3", "--record", str(record),
        "--router", f"tcp/127.0.0.1:{free_port()}", "--realtime-priority", "10",
    )  # fmt: skip

    def no_rtprio() -> None:
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))

    result = subprocess.run(
        ["setpriv", "--bounding-set=-sys_nice", *argv], capture_output=True, text=True, timeout=scaled(120),
        preexec_fn=no_rtprio, start_new_session=True,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    warnings = [line for line in result.stdout.splitlines() if "WARNING" in line]
    assert warnings == [
        "hil up: WARNING: real-time priority 10 refused: no CAP_SYS_NICE and an RLIMIT_RTPRIO of 0 (ulimit -r; in a "
        "container cap_add: [SYS_NICE], or ulimits: rtprio: 10); the run goes on at normal priority"
    ], result.stdout
    realtime = json.loads(record.with_suffix(".json").read_text())["realtime"]
    assert realtime["priorities"] == dict.fromkeys(PROCESSES, 0)
    emulator_log = (tmp_path / "run-logs" / "emulator.log").read_text()
    assert emulator_log.count("real-time priority 10 refused: no CAP_SYS_NICE") == 1


def test_a_runaway_thread_is_stopped_by_the_kernel_and_the_machine_stays_responsive() -> None:
    """The runaway spins at SCHED_FIFO 1 under a 100 ms bound; this test's own timer, at normal priority,
    ticks every 5 ms meanwhile. On this 2-core machine the spinner holds one core, never both."""
    process = spawn(
        [sys.executable, str(RUNAWAY), "1", "0.1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert process.stdout is not None
        assert process.stdout.readline() == "spinning at SCHED_FIFO 1\n"
        ticks: list[float] = []
        ticking = threading.Event()

        def tick() -> None:
            while not ticking.is_set():
                ticks.append(time.monotonic())
                time.sleep(0.005)

        ticker = threading.Thread(target=tick, daemon=True)
        ticker.start()
        process.wait(timeout=scaled(10))
        ticking.set()
        ticker.join()
        stderr = process.stderr.read() if process.stderr else ""
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == EXIT_RTTIME
    assert stderr.splitlines() == [
        "ERROR: runaway: a thread ran 100 ms at real-time priority without blocking (RLIMIT_RTTIME): the kernel's "
        "SIGXCPU ended the process"
    ]
    largest_gap = max((b - a for a, b in itertools.pairwise(ticks)), default=0.0)
    assert ticks and largest_gap < 0.5, largest_gap  # never frozen past the bound and its grace


@pytest.mark.parametrize(
    ("argv", "error"),
    [
        (["emulator", "--realtime-priority", "0"], "argument --realtime-priority: must be within [1, 99]"),
        (["controller", "--realtime-priority", "100"], "argument --realtime-priority: must be within [1, 99]"),
        (["trajectory", "--realtime-priority", "high"], "expected a priority from 1 to 99, got 'high'"),
        (["router", "--realtime-priority", "-5"], "argument --realtime-priority: must be within [1, 99]"),
        (["container", "emulator+controller", "--realtime-priority", "0"], "must be within [1, 99]"),
        (["up", "--realtime-priority", "100"], "argument --realtime-priority: must be within [1, 99]"),
        (["emulator", "--clock", "sim", "--realtime-priority", "10"], "virtual time needs no priority"),
        (["up", "--clock", "sim", "--realtime-priority", "10"], "virtual time needs no priority"),
    ],
)
def test_bad_priorities_get_one_line_before_anything_starts(argv: list[str], error: str) -> None:
    env = {**os.environ, "HIL_REALTIME_PRIORITY": ""}
    result = subprocess.run(
        hil_command(*argv, "--connect-timeout", "0.1") if argv[0] not in ("up", "container") else hil_command(*argv),
        capture_output=True, text=True, timeout=scaled(60), env=env,
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith("ERROR: ") and error in result.stderr, result.stderr
    assert result.stderr.count("\n") == 1
