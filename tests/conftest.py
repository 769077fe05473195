"""Shared fixtures: free ports, and real service processes in their own process groups, always stopped."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest
import zenoh

from hil.bus import BusConfig, open_session


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--fuzz-examples",
        type=int,
        default=40,
        help="hypothesis cases per subscriber in tests/test_fuzz.py (default %(default)s; 10000 for the long run)",
    )


@pytest.fixture
def fuzz_examples(request: pytest.FixtureRequest) -> int:
    return int(request.config.getoption("--fuzz-examples"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def hil_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "hil", *args]


class Processes:
    """Children started in new sessions (process groups) and stopped in teardown, whatever happens."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.children: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, argv: Sequence[str]) -> subprocess.Popen[bytes]:
        log = open(self.log_dir / f"{name}.log", "wb")
        process = subprocess.Popen(
            list(argv), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        log.close()
        self.children[name] = process
        return process

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")

    def stop(self, name: str, timeout_s: float = 5.0) -> int:
        process = self.children[name]
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGINT)
            try:
                process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
        return process.returncode

    def stop_all(self) -> None:
        for name in reversed(list(self.children)):
            self.stop(name)


def interrupt(process: subprocess.Popen[str], group: bool = True, timeout_s: float = 30.0) -> str:
    """SIGINT `process` (its process group, or it alone) and its output, once it has exited with 130;
    its group SIGKILLed if it has not."""
    try:
        if group:
            os.killpg(process.pid, signal.SIGINT)
        else:
            process.send_signal(signal.SIGINT)
        output = process.communicate(timeout=timeout_s)[0]
        assert process.returncode == 130, output
        return output
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)


def assert_no_process_left(mark: str | Path) -> None:
    """No process has `mark` (a path of the run) in its command line."""
    leftover = subprocess.run(["pgrep", "-f", str(mark)], capture_output=True, text=True)
    assert leftover.stdout == "", leftover.stdout


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[Processes]:
    procs = Processes(tmp_path)
    try:
        yield procs
    finally:
        procs.stop_all()


def wait_for_port(port: int, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


@pytest.fixture
def router(processes: Processes) -> str:
    """Endpoint of a fresh router on a free loopback port."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    processes.start("router", hil_command("router", "--listen", endpoint))
    wait_for_port(port)
    return endpoint


@pytest.fixture
def session(router: str) -> Iterator[zenoh.Session]:
    """The test's own peer session on the router's bus."""
    with open_session(BusConfig(connect=(router,))) as s:
        yield s


def wait_alive(session: zenoh.Session, key: str, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(r.ok for r in session.liveliness().get(key, timeout=0.5)):
            return
        time.sleep(0.05)
    raise TimeoutError(f"no liveliness token {key}")


DURATION_S = "10"
"""Seconds of the shared recording."""


@pytest.fixture(scope="session")
def pinv_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real 10 s run, recorded, with its `hil up` summary beside it: `pinv` (whose error varies least
    from run to run) on the rectangle, default profile."""
    record = tmp_path_factory.mktemp("pinv_run") / "run.mcap"
    result = subprocess.run(
        hil_command(
            "up", "--controller", "pinv", "--duration", DURATION_S, "--record", str(record),
            "--router", f"tcp/127.0.0.1:{free_port()}",
        ),
        capture_output=True, text=True, timeout=90, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    return record
