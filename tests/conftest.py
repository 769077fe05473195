"""Shared fixtures: free ports, and real service processes in their own process groups, always stopped.

Every process the suite starts, directly or through `hil up` and the like, carries `SESSION_MARK` in its
environment and follows its launcher (`hil.lifetime`): when the session ends, none may be left, even
after a failed or timed-out test.

Waits that end on an event have generous timeouts, all multiplied by `HIL_TEST_TIMEOUT_SCALE` (default
1) for a machine slower than two free cores; no quality threshold depends on it.

Under pytest-xdist (`./hilw test` runs one worker per CPU) the tests share the machine, as they would share
a slower one, except those marked `alone`: they measure how well this machine keeps real time, and run
first, one after another on one worker, with no other test beside them (`machine_share`).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Generator, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
import zenoh

from hil.bus import BusConfig, open_session
from hil.lifetime import PARENT_ENV, spawn

TIMEOUT_SCALE = float(os.environ.get("HIL_TEST_TIMEOUT_SCALE", "1"))
SESSION_MARK = "HIL_TEST_SESSION"
os.environ[SESSION_MARK] = uuid.uuid4().hex  # inherited by every process started from here on
os.environ[PARENT_ENV] = str(os.getpid())  # and the suite's own children end with it
SHARE_DIR_ENV = "HIL_TEST_SHARE_DIR"
"""Where the workers of one pytest-xdist run keep the locks by which they share the machine."""


def pytest_configure(config: pytest.Config) -> None:
    if not hasattr(config, "workerinput"):  # the run's controller: its workers inherit the directory
        os.environ[SHARE_DIR_ENV] = tempfile.mkdtemp(prefix="hil-tests-")


def pytest_unconfigure(config: pytest.Config) -> None:
    if not hasattr(config, "workerinput"):
        shutil.rmtree(os.environ.pop(SHARE_DIR_ENV, ""), ignore_errors=True)


@contextlib.contextmanager
def machine_share(locks: Path, alone: bool) -> Iterator[None]:
    """Hold the machine shared with the other workers' tests, or to oneself. A test that waits to be
    alone closes the turnstile first, so that the tests started after it wait, and it is not starved."""
    with open(locks / "turnstile", "a") as turnstile, open(locks / "machine", "a") as machine:
        fcntl.flock(turnstile, fcntl.LOCK_EX)
        if not alone:
            fcntl.flock(turnstile, fcntl.LOCK_UN)
        fcntl.flock(machine, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        fcntl.flock(turnstile, fcntl.LOCK_UN)
        yield


def _alone(item: pytest.Item | None) -> bool:
    return item is not None and item.get_closest_marker("alone") is not None


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The tests marked `alone` first, one after another: a worker runs them in a row while the others
    wait once, rather than the others emptying the machine for each."""
    items.sort(key=lambda item: not _alone(item))  # stable: each file's order is kept


_held_alone: contextlib.ExitStack | None = None
"""The machine, held to this worker from one `alone` test to the next that follows it at once."""


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Generator[None, object, object]:
    """Each test's setup, call and teardown (and so the session fixtures it sets up) under its share."""
    global _held_alone
    locks = os.environ.get(SHARE_DIR_ENV)
    if locks is None or not hasattr(item.config, "workerinput"):
        return (yield)
    if _held_alone is None:
        share = contextlib.ExitStack()
        share.enter_context(machine_share(Path(locks), alone=_alone(item)))
    else:
        share, _held_alone = _held_alone, None
    try:
        return (yield)
    finally:
        if _alone(item) and _alone(nextitem):
            _held_alone = share
        else:
            share.close()


def scaled(seconds: float) -> float:
    """A timeout for a wait that ends on an event, grown by HIL_TEST_TIMEOUT_SCALE."""
    return seconds * TIMEOUT_SCALE


def processes_with_env(name: str, value: str) -> dict[int, str]:
    """Processes alive (zombies aside) with `name=value` in their environment: pid to command line."""
    mark = f"{name}={value}".encode()
    found = {}
    for proc in Path("/proc").glob("[0-9]*"):
        pid = int(proc.name)
        if pid == os.getpid():
            continue
        try:
            if mark not in (proc / "environ").read_bytes().split(b"\0"):
                continue
            if (proc / "stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                continue
            found[pid] = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
    return found


def _marked_processes() -> dict[int, str]:
    """Processes started by this session, still alive."""
    return processes_with_env(SESSION_MARK, os.environ[SESSION_MARK])


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """No process started by the suite may outlive it: those still running shortly after the last test
    are listed, killed, and fail the run."""
    if not Path("/proc/self/environ").exists():
        return
    deadline = time.monotonic() + scaled(10.0)  # children of a test's last run may still be stopping
    while (left := _marked_processes()) and time.monotonic() < deadline:
        time.sleep(0.2)
    if not left:
        return
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    listing = "; ".join(f"{pid}: {cmd[:160]}" for pid, cmd in sorted(left.items()))
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    reporter.ensure_newline()
    reporter.write_line(
        f"ERROR: {len(left)} process(es) started by the suite outlived it (killed now): {listing}", red=True
    )
    session.exitstatus = pytest.ExitCode.TESTS_FAILED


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

    def start(self, name: str, argv: Sequence[str], stdin: int = subprocess.DEVNULL) -> subprocess.Popen[bytes]:
        with open(self.log_dir / f"{name}.log", "wb") as log:
            process = spawn(argv, stdout=log, stderr=subprocess.STDOUT, stdin=stdin)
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
        output = process.communicate(timeout=scaled(timeout_s))[0]
        assert process.returncode == 130, output
        return output
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)


def ignore_interrupts() -> None:
    """For `preexec_fn`: the child starts ignoring SIGINT, as a shell starts a background job (`cmd &`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def assert_no_process_left(mark: str | Path) -> None:
    """No process has `mark` (a path of the run) in its command line."""
    leftover = subprocess.run(["pgrep", "-f", str(mark)], capture_output=True, text=True)
    assert leftover.stdout == "", leftover.stdout


def pids_of(service: str, endpoint: str) -> list[int]:
    """Processes with both `service` and `endpoint` among their arguments."""
    pids = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if service.encode() in argv and endpoint.encode() in argv:
            pids.append(int(proc.name))
    return pids


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[Processes]:
    procs = Processes(tmp_path)
    try:
        yield procs
    finally:
        procs.stop_all()


def wait_for_port(port: int, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + scaled(timeout_s)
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
    deadline = time.monotonic() + scaled(timeout_s)
    while time.monotonic() < deadline:
        if any(r.ok for r in session.liveliness().get(key, timeout=0.5)):
            return
        time.sleep(0.05)
    raise TimeoutError(f"no liveliness token {key}")


def up_summary(record: Path, *args: str, timeout_s: float = 120.0) -> dict[str, Any]:
    """`hil up ARGS --record RECORD` on a router of its own, to its end; its summary."""
    result = subprocess.run(
        hil_command("up", *args, "--record", str(record), "--router", f"tcp/127.0.0.1:{free_port()}"),
        capture_output=True, text=True, timeout=scaled(timeout_s), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    return dict(json.loads(record.with_suffix(".json").read_text()))


DURATION_S = "10"
"""Seconds of the shared recording."""


@pytest.fixture(scope="session")
def pinv_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real 10 s run, recorded, with its `hil up` summary beside it: `pinv` (whose error varies least
    from run to run) on the rectangle, default profile. Made once for all the workers of a run: the
    first to need it makes it, the others wait for it and read the same files."""
    shared = os.environ.get(SHARE_DIR_ENV)
    if shared is None:  # a run without this suite's configuration: a recording of its own
        return _record_pinv_run(tmp_path_factory.mktemp("pinv_run"))
    folder = Path(shared) / "pinv_run"
    with open(Path(shared) / "pinv_run.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (folder / "done").exists():  # none yet, or a worker's attempt that failed
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            _record_pinv_run(folder)
            (folder / "done").touch()
    return folder / "run.mcap"


def _record_pinv_run(folder: Path) -> Path:
    record = folder / "run.mcap"
    result = subprocess.run(
        hil_command(
            "up", "--controller", "pinv", "--duration", DURATION_S, "--record", str(record),
            "--router", f"tcp/127.0.0.1:{free_port()}",
        ),
        capture_output=True, text=True, timeout=scaled(90), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    return record
