"""Starting, supervising and stopping the processes of a run (`hil.commands.launch.Plan`): each in its own
process group, restarted as a compose file's `restart: unless-stopped` would, stopped in stages."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Final

import zenoh

from hil.commands.launch import SIM_PARTICIPANTS, Plan, container_argv, service_argv
from hil.container import SEPARATOR
from hil.errors import HilError
from hil.keys import Keys
from hil.lifetime import spawn
from hil.lockstep import sync_key
from hil.runtime import DUMP_SIGNAL
from services.recorder.segments import segment_path
from services.recorder.service import STANDBY

__all__ = [
    "SUPERVISED",
    "Child",
    "RestartPolicy",
    "Run",
    "ServiceDiedError",
    "check_namespace_free",
    "stop_together",
    "wait_alive",
    "wait_for_router",
    "wait_for_samples",
]

START_TIMEOUT_S: Final = 20.0
STOP_TIMEOUT_S: Final = 5.0
NAMESPACE_SETTLE_S: Final = 2.0
"""With --router-connect: how long the services on the other side of the link may take to be seen."""


@dataclass
class Child:
    name: str
    process: subprocess.Popen[bytes]
    log_path: Path

    def last_log_line(self, component: str | None = None) -> str:
        """The log's last line (of those `component` wrote, in a container's log)."""
        try:
            lines = [ln for ln in self.log_path.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        if component is not None:
            lines = [ln for ln in lines if f" {component} " in ln]
        return lines[-1] if lines else ""

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """SIGINT the child's process group; if it has not exited within the timeout, have it write its stacks
        to its log (`DUMP_SIGNAL`), then SIGKILL it."""
        return stop_together([self], timeout_s)[self.name]


def stop_together(children: list[Child], timeout_s: float = STOP_TIMEOUT_S) -> dict[str, int]:
    """`Child.stop` for several at once: each is sent SIGINT, and has the same `timeout_s` to exit."""
    for child in children:
        if child.process.poll() is None:
            _signal_group(child.process, signal.SIGINT)
    deadline = time.monotonic() + timeout_s
    for child in children:
        try:
            child.process.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            _signal_group(child.process, DUMP_SIGNAL)  # where it hangs, into its log
            time.sleep(0.2)
            _signal_group(child.process, signal.SIGKILL)
            child.process.wait()
    return {child.name: child.process.returncode for child in children}


def _signal_group(process: subprocess.Popen[bytes], sig: int) -> None:
    try:
        os.killpg(process.pid, sig)
    except ProcessLookupError:
        pass


class ServiceDiedError(HilError):
    def __init__(self, child: Child, why: str = "exited early") -> None:
        detail = child.last_log_line()
        super().__init__(
            f"{child.name} {why} with code {child.process.returncode}"
            + (f": {detail}" if detail else "")
            + f" (log: {child.log_path})"
        )


@dataclass(frozen=True)
class RestartPolicy:
    """`restart: unless-stopped`, as docker compose has it, with a bounded back-off and a limit."""

    services: frozenset[str] = frozenset()
    """Services started again when they die; the death of any other ends the run."""
    backoff_s: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    """Wait before the n-th restart of a service within the window (the last one repeats)."""
    limit: int = 5
    """More deaths than this within `window_s` and the service is given up on: the run stops."""
    window_s: float = 60.0
    permanent_codes: frozenset[int] = frozenset({2})
    """Exit codes no restart can mend (a bad configuration): the run stops at once."""
    immediate: frozenset[str] = frozenset()
    """Services started again at once the first time they die within the window (no back-off)."""


SUPERVISED: Final = RestartPolicy(
    services=frozenset({"router", "recorder", STANDBY, "emulator", "controller", "trajectory"}),
    immediate=frozenset({"recorder"}),  # every moment without it is a moment not recorded
)
"""`hil up`'s policy. A restarted recorder writes a new segment (`run.1.mcap`, ...), joined with the
others into the recording when the run ends; with a standby recorder, the standby takes over instead."""


class Run:
    """The processes of one `hil up` (or of a benchmark), started in order and stopped in stages: the
    services at once, then the recorder, after everything it records, and the router last."""

    def __init__(self, plan: Plan, log_dir: Path, policy: RestartPolicy = RestartPolicy()) -> None:
        self.plan = plan
        self.log_dir = log_dir
        self.policy = policy
        self.children: dict[str, Child] = {}
        self.restarts: dict[str, int] = {}
        self._argv: dict[str, list[str] | None] = {}
        self._deaths: dict[str, list[float]] = {}
        self._due: dict[str, float] = {}
        self._logs: list[IO[bytes]] = []
        self.segments = [Path(plan.record)]
        """The recorder's files, one per life."""
        self.units = {SEPARATOR.join(group): group for group in plan.compose}
        """Each container's name (its services joined with +) and its services."""
        self._unit_of = {name: unit for unit, group in self.units.items() for name in group}
        self._held: set[str] = set()
        """Children started ahead, waiting for their turn to join the bus (`prestart`)."""

    def unit_of(self, name: str) -> str:
        """The child that runs service `name`: the container that holds it, or the service's own process."""
        return self._unit_of.get(name, name)

    def members(self, unit: str) -> tuple[str, ...]:
        return self.units.get(unit, (unit,))

    def service_restarts(self) -> dict[str, int]:
        """Restarts per service: a restarted container restarted each of its services."""
        return {name: n for unit, n in self.restarts.items() for name in self.members(unit)}

    def child(self, name: str) -> Child:
        """The child that runs service `name`."""
        return self.children[self.unit_of(name)]

    def start(self, name: str, argv: list[str] | None = None) -> Child:
        """Start `hil ARGV` (the plan's command line for `name` by default, or for the container that holds
        it, if that is not running already) in its own process group, as a child that ends with this
        process (`hil.lifetime`); the log of a restarted service goes on after its earlier lives'. One
        started ahead (`prestart`) is given its turn instead."""
        unit = self.unit_of(name)
        if unit in self._held and argv is None:
            self._held.discard(unit)
            child = self.children[unit]
            with contextlib.suppress(OSError):  # one that has died already is reported by `check`
                assert child.process.stdin is not None
                child.process.stdin.write(b"\n")
                child.process.stdin.close()
            return child
        running = self.children.get(unit)
        if unit in self.units and running is not None and running.process.poll() is None:
            return running  # started with another of its components
        return self._spawn(unit, argv)

    def prestart(self, names: list[str]) -> None:
        """Start the processes of `names` now, each to load and check everything and then wait until
        `start` gives it its turn to join the bus: their start-up runs beside what comes before them, and
        each joins the bus, in order, within a fraction of a second of its turn."""
        for unit in dict.fromkeys(self.unit_of(name) for name in names):
            if unit not in self.children:
                self._spawn(unit, None, held=True)
                self._held.add(unit)

    def _spawn(self, unit: str, argv: list[str] | None, held: bool = False) -> Child:
        log_path = self.log_dir / f"{unit}.log"
        log = open(log_path, "ab" if unit in self._argv else "wb")  # a later life's log goes on
        self._logs.append(log)
        group = self.units.get(unit)
        if argv is not None:
            command = argv
        elif group is not None:
            command = container_argv(group, self.plan)
        else:
            command = service_argv(unit, self.plan)
        if held:
            command = [*command, "--start-on-input"]
        process = spawn(
            [sys.executable, "-m", "hil", *command],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE if held else subprocess.DEVNULL,
        )
        child = Child(unit, process, log_path)
        self.children[unit] = child
        self._argv[unit] = argv
        return child

    def check(self) -> None:
        """ServiceDiedError for the first child that has exited (no restarts)."""
        for child in self.children.values():
            if child.process.poll() is not None:
                raise ServiceDiedError(child)

    def supervise(self, now: float | None = None) -> list[str]:
        """Restart, after their back-off, the children that died and may restart; what happened, one line
        each. ServiceDiedError for a death that ends the run."""
        now = time.monotonic() if now is None else now
        events = []
        for name, child in list(self.children.items()):
            code = child.process.poll()
            if code is None:
                continue
            members = self.members(name)
            if not set(members) <= self.policy.services:
                raise ServiceDiedError(child)
            if code in self.policy.permanent_codes:
                raise ServiceDiedError(child, "cannot start")
            if members == ("recorder",) and self._standing_by():
                events.append(self._take_over(child, code))
                continue
            if name not in self._due:
                deaths = [t for t in self._deaths.get(name, []) if now - t < self.policy.window_s] + [now]
                self._deaths[name] = deaths
                if len(deaths) > self.policy.limit:
                    raise ServiceDiedError(child, f"died {len(deaths)} times within {self.policy.window_s:g} s, last")
                delay = self.policy.backoff_s[min(len(deaths), len(self.policy.backoff_s)) - 1]
                if self.policy.immediate & set(members) and len(deaths) == 1:
                    delay = 0.0
                self._due[name] = now + delay
                detail = child.last_log_line()
                events.append(
                    f"{name} exited with code {code}" + (f" ({detail})" if detail else "") + f"; restart in {delay:g} s"
                )
            if name in self._due and now >= self._due[name]:
                del self._due[name]
                self.restarts[name] = self.restarts.get(name, 0) + 1
                if "recorder" in members:  # a new segment: the killed one keeps every chunk it completed
                    self.segments.append(self._next_segment())
                    self.plan = dataclasses.replace(self.plan, record=str(self.segments[-1]))
                self.start(name, self._argv[name])
                events.append(f"{name} restarted ({self.restarts[name]} so far)")
        return events

    def _next_segment(self) -> Path:
        return segment_path(self.segments[0], len(self.segments) + (STANDBY in self.children))

    def start_standby(self) -> Child:
        """A second recorder that holds the last seconds in memory, to take over if the recorder dies."""
        plan = dataclasses.replace(self.plan, record=str(self._next_segment()))
        return self.start(STANDBY, [*service_argv("recorder", plan), "--standby"])

    def _standing_by(self) -> bool:
        standby = self.children.get(STANDBY)
        return standby is not None and standby.process.poll() is None

    def _take_over(self, dead: Child, code: int) -> str:
        """The standby records from what it holds on, in the next segment; a new standby is started."""
        standby = self.children.pop(STANDBY)
        _signal_group(standby.process, signal.SIGUSR1)
        self.segments.append(segment_path(self.segments[0], len(self.segments)))
        self.children["recorder"] = standby
        self.restarts["recorder"] = self.restarts.get("recorder", 0) + 1
        self.start_standby()
        detail = dead.last_log_line()
        return (
            f"recorder exited with code {code}" + (f" ({detail})" if detail else "")
            + f"; its standby took over, into {self.segments[-1].name}"
        )  # fmt: skip

    def stop(self) -> dict[str, int]:
        # in three stages, each at once: the services, then what records them, then the router they meet at
        units = list(reversed(list(self.children)))
        recording = [u for u in units if u != "router" and {"recorder", STANDBY} & set(self.members(u))]
        stages = [[u for u in units if u != "router" and u not in recording], recording, ["router"]]
        codes: dict[str, int] = {}
        for stage in stages:
            codes.update(stop_together([self.children[u] for u in stage if u in self.children]))
        for log in self._logs:
            log.close()
        return codes


def wait_for_router(endpoint: str, run: Run, stop: threading.Event) -> None:
    host, _, port = endpoint.split("/", 1)[1].rpartition(":")
    deadline = time.monotonic() + START_TIMEOUT_S
    while not stop.is_set():
        run.check()
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise HilError(
                    f"router did not accept connections on {endpoint} within {START_TIMEOUT_S:.0f} s"
                ) from None
            stop.wait(0.05)


def check_namespace_free(session: zenoh.Session, keys: Keys, plan: Plan) -> None:
    """HilError if services of another run are on this bus under the plan's namespace (reached through
    --router-connect, or left running by a run that was not stopped): their samples would mix with
    this run's."""
    names = ["recorder", STANDBY, "controller", "trajectory"] + (["emulator"] if plan.arm == "emulator" else [])
    ours = {keys.alive(n) for n in names} | {sync_key(plan.ns, "participant", n) for n in SIM_PARTICIPANTS}
    # through --router-connect, what is on the other side is known once the routers have linked up
    deadline = time.monotonic() + (NAMESPACE_SETTLE_S if plan.router_connect else 0.0)
    while True:
        found = set()
        for pattern in (keys.alive("*"), sync_key(plan.ns, "participant", "*")):
            found |= {str(r.ok.key_expr) for r in session.liveliness().get(pattern, timeout=1.0) if r.ok}
        taken = sorted(k.rsplit("/", 1)[1] for k in found & ours)
        if taken:
            raise HilError(
                f"another run's services are on the bus under {plan.ns} ({', '.join(taken)}); stop that run, "
                "or choose another namespace with --ns"
            )
        if found or time.monotonic() >= deadline:
            return
        time.sleep(0.1)


def wait_alive(session: zenoh.Session, keys: Keys, names: list[str], run: Run, stop: threading.Event) -> None:
    """Block until every named service has declared its liveliness token."""
    deadline = time.monotonic() + START_TIMEOUT_S
    wanted = {keys.alive(n) for n in names}
    while not stop.is_set():
        run.check()
        alive = {str(r.ok.key_expr) for r in session.liveliness().get(keys.alive("*"), timeout=0.5) if r.ok}
        if wanted <= alive:
            return
        if time.monotonic() > deadline:
            missing = sorted(n for n in names if keys.alive(n) not in alive)
            raise HilError(f"{', '.join(missing)} did not come up within {START_TIMEOUT_S:.0f} s")
        stop.wait(0.05)


def wait_for_samples(session: zenoh.Session, key: str, run: Run, stop: threading.Event) -> None:
    """Block until something publishes on `key`: how an external arm shows it is there."""
    subscriber = session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
    deadline = time.monotonic() + START_TIMEOUT_S
    while not stop.is_set() and subscriber.try_recv() is None:
        run.check()
        if time.monotonic() > deadline:
            raise HilError(f"no external arm: nothing published on {key} within {START_TIMEOUT_S:.0f} s")
        stop.wait(0.05)
