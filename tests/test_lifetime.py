"""No process outlives its launcher: `hil up` and `hil experiment` killed by SIGKILL or a closed terminal
(SIGHUP) leave nothing running, a child stops within seconds of its parent's end even when its clean
stop hangs, and a port or a namespace already in use is refused before anything starts."""

from __future__ import annotations

import json
import os
import pty
import select
import signal
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest

from hil.lifetime import EXIT_GRACE_S, PARENT_ENV
from hil.recording import message_counts
from tests.conftest import (
    Processes,
    free_port,
    hil_command,
    ignore_interrupts,
    processes_with_env,
    scaled,
    wait_alive,
    wait_for_port,
)

GONE_WITHIN_S = 5.0
"""How soon every process of a killed launcher must be gone (the issue's bound; no scaling)."""


CASE = "HIL_TEST_CASE"
"""Marks the processes of one test, through every generation: each inherits its launcher's environment."""


def marked_env() -> tuple[dict[str, str], str]:
    value = uuid.uuid4().hex
    return {**os.environ, CASE: value}, value


def gone_within(value: str, timeout_s: float, but: int | None = None) -> float:
    """Seconds until no process (but pid `but`) carries the test's mark; AssertionError naming them after
    `timeout_s`."""
    started = time.monotonic()
    while (left := {p: c for p, c in processes_with_env(CASE, value).items() if p != but}) and (
        time.monotonic() - started < timeout_s
    ):
        time.sleep(0.05)
    assert not left, f"still running {timeout_s:g} s later: {left}"
    return time.monotonic() - started


def _hang_ups_stop() -> None:
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


def start_up(tmp_path: Path, env: dict[str, str]) -> tuple[subprocess.Popen[bytes], Path, int]:
    """`hil up` in its own session, writing to a terminal (a pseudo-terminal, whose master this returns),
    once the run is under way (a step reported)."""
    record = tmp_path / "run.mcap"
    master, slave = pty.openpty()
    up = subprocess.Popen(
        hil_command(
            "up", "--duration", "60", "--record", str(record), "--router", f"tcp/127.0.0.1:{free_port()}"
        ),
        stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, start_new_session=True, env=env,
        preexec_fn=_hang_ups_stop,  # as in a terminal, whatever the suite was started under (nohup, say)
    )  # fmt: skip
    os.close(slave)
    seen, deadline = b"", time.monotonic() + scaled(60.0)
    while b"steps" not in seen and time.monotonic() < deadline and up.poll() is None:
        if select.select([master], [], [], 0.2)[0]:
            seen += os.read(master, 4096)
    assert up.poll() is None and b"steps" in seen, "hil up ended before its run was under way"
    return up, record, master


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGHUP], ids=["SIGKILL", "SIGHUP"])
def test_hil_up_killed_or_hung_up_leaves_no_process_and_a_finished_recording(tmp_path: Path, sig: int) -> None:
    env, mark = marked_env()
    up, record, terminal = start_up(tmp_path, env)
    try:
        if sig == signal.SIGHUP:
            os.close(terminal)  # the terminal is gone: every write of hil up's from now on fails (EIO)
        os.kill(up.pid, sig)  # hil up alone, as a terminal's hang-up or an OOM killer's SIGKILL reaches it
        took = gone_within(mark, GONE_WITHIN_S, but=up.pid)  # hung up, it then summarises the run
        up.wait(timeout=scaled(30.0))
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
        if sig != signal.SIGHUP:
            os.close(terminal)
    print(f"{signal.Signals(sig).name}: every process gone in {took:.2f} s")
    assert up.returncode == (-signal.SIGKILL if sig == signal.SIGKILL else 130)
    assert message_counts(record)["hil/iiwa14/state/joints"] > 0  # the recorder finalised it as it stopped
    if sig == signal.SIGHUP:  # stopped as on Ctrl-C, its terminal gone: summarised all the same
        assert json.loads(record.with_suffix(".json").read_text())["recording"] == str(record)


def test_a_process_started_under_nohup_outlives_its_terminal(router: str, processes: Processes) -> None:
    """SIGHUP stops a service as SIGTERM does, unless it was started ignoring it."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    ignoring = processes.start("nohup", ["nohup", *hil_command("router", "--listen", endpoint)])
    wait_for_port(port)
    os.killpg(ignoring.pid, signal.SIGHUP)
    time.sleep(0.5)
    assert ignoring.poll() is None, processes.log("nohup")
    wait_for_port(port)
    assert processes.stop("nohup") == 0


def test_a_run_started_as_a_background_job_still_stops_its_services(tmp_path: Path) -> None:
    """A shell starts a background job (`cmd &` in a script) ignoring SIGINT, and its children inherit
    that; SIGINT is what `hil up` stops its services with, so a service takes it whatever it inherited."""
    up = subprocess.run(
        hil_command(
            "up", "--clock", "sim", "--duration", "2", "--record", str(tmp_path / "run.mcap"),
            "--router", f"tcp/127.0.0.1:{free_port()}",
        ),
        capture_output=True, text=True, timeout=scaled(120.0), preexec_fn=ignore_interrupts,
    )  # fmt: skip
    assert up.returncode == 0, up.stdout + up.stderr


def test_a_killed_experiment_leaves_no_run_behind(tmp_path: Path) -> None:
    out = tmp_path / "matrix"
    env, mark = marked_env()
    matrix = subprocess.Popen(
        hil_command(
            "experiment", "--controllers", "pinv", "--scenarios", "rectangle", "--profiles", "default",
            "--seeds", "2", "--duration", "30", "--clock", "sim", "--jobs", "2", "--out", str(out),
        ),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, env=env,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + scaled(60.0)
        while len(list(out.glob("runs/*.mcap"))) < 2:
            assert matrix.poll() is None and time.monotonic() < deadline, "the runs did not start"
            time.sleep(0.1)
        os.kill(matrix.pid, signal.SIGKILL)
        took = gone_within(mark, GONE_WITHIN_S)  # its runs' routers included
        print(f"SIGKILL of the matrix: every run's processes gone in {took:.2f} s")
        # an interrupted run's summary would make a resumed matrix take the cell for a finished one
        assert not list(out.glob("runs/*.json")), "an interrupted run left a summary behind"
        assert len(list(out.glob("runs/*.mcap"))) == 2, "an interrupted run's recording was not kept"
    finally:
        if matrix.poll() is None:
            os.killpg(matrix.pid, signal.SIGKILL)
        matrix.wait()


HANGING_CHILD = textwrap.dedent(
    """
    import signal, sys, time
    from hil.lifetime import follow_parent
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a clean stop that never comes
    follow_parent(sys.argv[1])
    print("following", flush=True)
    time.sleep(60)
    """
)


def test_a_child_whose_stop_hangs_still_ends_soon_after_its_parent() -> None:
    """The parent is an intermediate process that starts the child and exits at once; the child ignores
    SIGTERM, so only the watcher's last resort ends it."""
    env, mark = marked_env()
    launcher = (
        "import os, subprocess, sys\n"
        f"child = subprocess.Popen([sys.executable, '-c', {HANGING_CHILD!r}, str(os.getpid())],"
        " stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)\n"
        "print(child.stdout.readline().strip(), flush=True)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", launcher], capture_output=True, text=True, timeout=scaled(30.0),
        stdin=subprocess.DEVNULL, env=env,
    )  # fmt: skip
    assert result.stdout.strip() == "following", result.stderr
    took = gone_within(mark, EXIT_GRACE_S + 2.0)
    assert took > EXIT_GRACE_S - 1.0  # SIGTERM did nothing: the grace was waited out
    print(f"the child exited {took:.2f} s after its parent")


def test_a_child_whose_launcher_is_already_gone_does_not_start() -> None:
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    result = subprocess.run(
        hil_command("router", "--listen", f"tcp/127.0.0.1:{free_port()}"),
        capture_output=True, text=True, timeout=scaled(30.0), stdin=subprocess.DEVNULL,
        env={**os.environ, PARENT_ENV: dead.stdout.strip()},
    )  # fmt: skip
    assert result.returncode == 1 and "has ended; not starting" in result.stderr, result.stderr


def test_a_port_in_use_is_refused_naming_its_holder_before_anything_starts(
    tmp_path: Path, router: str, processes: Processes
) -> None:
    result = subprocess.run(
        hil_command("up", "--duration", "5", "--record", str(tmp_path / "r.mcap"), "--router", router),
        capture_output=True, text=True, timeout=scaled(30.0), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 2, result.stdout + result.stderr
    (line,) = result.stderr.strip().splitlines()
    port = router.rsplit(":", 1)[1]
    assert line.startswith(f"ERROR: router: cannot listen on {router}: port {port} is in use by pid ")
    assert f"hil router --listen {router}" in line and "--router" in line.split("; ")[-1]
    assert not (tmp_path / "r.mcap").exists() and not (tmp_path / "r-logs").exists()


def test_another_runs_services_on_the_namespace_are_refused(tmp_path: Path, router: str, processes: Processes) -> None:
    """A run reached through --router-connect whose emulator is already up under the namespace."""
    processes.start("emulator", hil_command("emulator", "--connect", router))
    from hil.bus import BusConfig, open_session

    with open_session(BusConfig(connect=(router,))) as session:
        wait_alive(session, "hil/iiwa14/alive/emulator")
    port = free_port()
    result = subprocess.run(
        hil_command(
            "up", "--duration", "5", "--record", str(tmp_path / "r.mcap"), "--router", f"tcp/127.0.0.1:{port}",
            "--router-connect", router,
        ),
        capture_output=True, text=True, timeout=scaled(60.0), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 1, result.stdout + result.stderr
    assert result.stderr.strip().splitlines()[-1] == (
        "ERROR: another run's services are on the bus under hil/iiwa14 (emulator); stop that run, or choose "
        "another namespace with --ns"
    )
    wait_for_port(int(router.rsplit(":", 1)[1]))  # the other run is untouched
    assert processes.children["emulator"].poll() is None
