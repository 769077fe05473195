"""`hil bench` stages 1-4 and 8: the bus's round trip, the emulator's, the faithful BAORNN's steps, the
controllers' compute, and the rectangle in virtual time; separate and composed."""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

import numpy as np
import zenoh

from hil.bus import Attachment, BusConfig
from hil.clock import WallClock
from hil.codec import MsgType
from hil.commands.bench.cluster import (
    IN_FLIGHT_S,
    NS,
    BenchOptions,
    Cluster,
    Vector,
    cpu_seconds,
    free_endpoint,
    pose_payload,
    run_up,
)
from hil.commands.echo import ping_key, pong_key
from hil.container import members_of, parse_members, prefixed
from hil.edge import SeqPublisher, ZenohEdge
from hil.errors import HilError
from hil.executor import Context, Delivery, Executor, NodeError
from hil.keys import Keys
from hil.messages import joint_state_layout
from hil.robot import ArmSpec, read_urdf
from services.controller.names import CONTROLLERS

__all__ = [
    "baornn_steps",
    "bus_round_trip",
    "composed_round_trip",
    "compute_per_step",
    "hil_round_trip",
    "models_run",
    "relay_cost",
    "round_trips",
    "sim_run",
]


ROUND_TRIP_TIMEOUT_S: Final = 1.0
ROUND_TRIP_TRIES: Final = 3
"""A round trip with no answer is tried again, this often in all: the emulator refuses a command that
came past its 50 ms expiry, as one does when the machine stalls between its stamp and its check."""


def round_trips(
    session: zenoh.Session,
    send: Callable[[int], None],
    answer_key: str,
    answers: Callable[[zenoh.Sample, int], bool],
    n: int,
    warmup: int = 50,
) -> Vector:
    """Times (us) from just before `send(i)` to the sample on `answer_key` that `answers` it, one at a time."""
    got = threading.Event()
    expected = -1

    def on_sample(sample: zenoh.Sample) -> None:
        if answers(sample, expected):
            got.set()

    subscriber: Any = session.declare_subscriber(answer_key, on_sample)
    wait: Callable[[float], bool] = got.wait

    times = []
    try:
        for i in range(warmup + n):
            got.clear()
            expected = i
            for _ in range(ROUND_TRIP_TRIES):  # one a stalled machine made stale is refused: sent again
                t0 = time.perf_counter_ns()
                send(i)
                if wait(ROUND_TRIP_TIMEOUT_S):
                    break
            else:
                raise HilError(
                    f"no answer on {answer_key} within {ROUND_TRIP_TIMEOUT_S:.0f} s, {ROUND_TRIP_TRIES} times"
                )
            if i >= warmup:
                times.append((time.perf_counter_ns() - t0) * 1e-3)
    finally:
        subscriber.undeclare()
    return np.array(times)


def bus_round_trip(c: Cluster, session: zenoh.Session, options: BenchOptions) -> tuple[Vector, float]:
    """(1) A pose-sized sample to `hil echo` and back: Zenoh and a Python callback, nothing else; and
    what relaying one costs the echo process in CPU."""
    c.start("echo", "echo", NS)
    c.wait_alive(session, NS, ["echo"])
    payload = pose_payload()
    pub = session.declare_publisher(ping_key(NS), congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        rtt = round_trips(session, lambda i: pub.put(payload), pong_key(NS), lambda s, i: True, options.round_trips)
        relay = relay_cost(c.run.children["echo"].process.pid, pub.put, payload, options.relay_s)
        return rtt, relay
    finally:
        pub.undeclare()  # type: ignore[no-untyped-call]
        c.stop("echo")


RELAY_RATE_HZ: Final = 3000


def relay_cost(pid: int, put: Callable[[bytes], None], payload: bytes, duration_s: float) -> float:
    """CPU time (us) the echo process spends per message it receives and sends back, at RELAY_RATE_HZ:
    the least any process of the system pays for a message, all of it in Zenoh and the kernel but for
    one Python callback."""
    before = cpu_seconds(pid)
    n = round(RELAY_RATE_HZ * duration_s)
    started = time.perf_counter()
    for i in range(n):
        put(payload)
        if (wait := started + (i + 1) / RELAY_RATE_HZ - time.perf_counter()) > 0:
            time.sleep(wait)
    time.sleep(IN_FLIGHT_S)
    after = cpu_seconds(pid)
    return float("nan") if before is None or after is None else (after - before) / n * 1e6


def hil_round_trip(c: Cluster, session: zenoh.Session, options: BenchOptions) -> Vector:
    """(2) A joint command to the emulator (ideal profile) and the pose that acknowledges it, encoding
    and decoding included: what one arm motion costs the controller beyond its arithmetic."""
    ns = f"{NS}/rtt"
    keys = Keys(ns)
    c.start("emulator-rtt", "emulator", ns, "--profile", "ideal")
    c.wait_alive(session, ns, ["emulator"])
    try:
        return _command_round_trips(session, keys, options)
    finally:
        c.stop("emulator-rtt")


def composed_round_trip(session: zenoh.Session, bus: BusConfig, options: BenchOptions) -> Vector:
    """(2) composed: the same round trip with the emulator a node of this process, beside the node that
    commands it, on one executor on the wall clock (`hil.executor`), as a controller composed with it sees
    the arm."""
    bus = dataclasses.replace(bus, ns=f"{NS}/composed-rtt")
    (emulator,) = members_of(
        ["emulator"], parse_members(["emulator"], prefixed("emulator", ["--profile", "ideal"]))[1], bus
    )
    done = threading.Event()
    pinger = _Pinger(bus.keys(), options.round_trips, done)
    try:
        Executor(WallClock(), ZenohEdge(session)).run([*emulator.nodes, pinger], done)
    except NodeError as exc:
        raise HilError(f"the composed round trip failed: {exc}") from None
    if pinger.failed:
        raise HilError(pinger.failed)
    return np.array(pinger.times)


class _Pinger:
    """A command to the arm, and the time until the pose that acknowledges it, one at a time, `n` times
    after `warmup`; then it sets `done`."""

    name = "pinger"

    def __init__(self, keys: Keys, n: int, done: threading.Event, warmup: int = 50) -> None:
        self.keys, self.n, self.done, self.warmup = keys, n, done, warmup
        arm = ArmSpec.from_urdf(read_urdf())
        self.layout = joint_state_layout(arm.joint_names, with_velocity=False)  # as the controller sends them
        self.home, self.moved = np.zeros(arm.dof), np.full(arm.dof, 0.01)
        self.times: list[float] = []
        self.failed = ""
        self._i = self._tries = 0
        self._t0 = 0

    def start(self, ctx: Context) -> None:
        self.ctx = ctx
        self.command = ctx.publisher(self.keys.command)
        self._expected = -2
        ctx.subscribe(self.keys.ee_pose, self._on_pose)  # the first pose, as the arm starts: then the first command

    def _send(self) -> None:
        i, ctx = self._i, self.ctx
        self._t0 = time.perf_counter_ns()
        self.command.put_raw(
            self.layout.encode(ctx.now_ns(), self.moved if i % 2 else self.home), command_seq=self.command.seq
        )
        self._expected = self.command.seq - 1
        sent = self._expected
        ctx.at(ctx.now_ns() + round(ROUND_TRIP_TIMEOUT_S * 1e9), lambda: self._timed_out(sent))

    def _timed_out(self, sent: int) -> None:
        if sent != self._expected:
            return
        self._tries += 1  # one a stalled machine made stale is refused: sent again
        if self._tries >= ROUND_TRIP_TRIES:
            self.failed = f"no answer on {self.keys.ee_pose} within {ROUND_TRIP_TIMEOUT_S:.0f} s, {self._tries} times"
            self.done.set()
            return
        self._send()

    def _on_pose(self, sample: Delivery) -> None:
        if self._expected == -2 and self.command.seq == 0:  # the arm has started: on with the first
            self._send()
            return
        att = Attachment.from_bytes(sample.attachment)
        if att is None or att.command_seq != self._expected:
            return
        if self._i >= self.warmup:
            self.times.append((time.perf_counter_ns() - self._t0) * 1e-3)
        self._i, self._tries, self._expected = self._i + 1, 0, -2
        if len(self.times) >= self.n:
            self.done.set()
        else:
            self._send()

    def close(self) -> int:
        return 0


def _command_round_trips(session: zenoh.Session, keys: Keys, options: BenchOptions) -> Vector:
    arm = ArmSpec.from_urdf(read_urdf())
    command = SeqPublisher(session, keys.command, MsgType.JOINT_STATE)
    layout = joint_state_layout(arm.joint_names, with_velocity=False)  # as the controller sends them
    home, moved = np.zeros(arm.dof), np.full(arm.dof, 0.01)

    def send(i: int) -> None:
        command.put_raw(layout.encode(time.time_ns(), moved if i % 2 else home), command_seq=i)

    def acknowledges(sample: zenoh.Sample, i: int) -> bool:
        raw = sample.attachment
        att = Attachment.from_bytes(raw.to_bytes() if raw is not None else None)
        return att is not None and att.command_seq == i

    return round_trips(session, send, keys.ee_pose, acknowledges, options.round_trips)


def baornn_steps(
    work: Path, profile: str, options: BenchOptions, stop: threading.Event, compose: str | None = None
) -> dict[str, Any]:
    """(3) The faithful controller in a whole `hil up` run (`compose`: its services in containers):
    steps per second and motions per step."""
    stem = f"steps-{profile}" + (f"-{compose.replace('+', '-')}" if compose else "")
    record = work / f"{stem}.mcap"
    argv = [
        sys.executable, "-m", "hil", "up", "--controller", "baornn", "--profile", profile,
        "--duration", str(options.step_run_s), "--record", str(record), "--force",
        "--router", free_endpoint(), *(["--compose", compose] if compose else []),
    ]  # fmt: skip
    log_path = work / f"{stem}.log"
    code = run_up(argv, log_path, stop)
    if code != 0:
        raise HilError(f"hil up --profile {profile} failed with code {code} (log: {log_path})")
    summary = json.loads(record.with_suffix(".json").read_text())
    realtime = summary.get("realtime") or {}
    return {
        "steps_per_s": summary["iteration_rate_hz"],
        "motions_per_step": summary["motions_per_step"],
        "command_latency_us": {  # as the emulator measured it: a command's stamp to its acknowledgement
            q: realtime[f"command_latency_{q}_s"] * 1e6 for q in ("p50", "p99") if f"command_latency_{q}_s" in realtime
        },
        "recording": str(record),
    }


def compute_per_step(options: BenchOptions) -> dict[str, float]:
    """(4) Median compute time per step of every controller, in-process (see `hil.commands.experiment`)."""
    from hil.commands.experiment import compute_times_us

    times = compute_times_us(list(CONTROLLERS), options.compute_s)
    return {name: float(np.median(us)) for name, us in times.items()}


def models_run(options: BenchOptions) -> float:
    """(8) The same run's own components in this process (`services.simulation`: the arm, the control loop
    and the trajectory on the virtual-time executor, no bus, no recorder): its wall time, s. The default
    controller, profile and seed, as `hil up --clock sim` runs them."""
    from hil.robot import ArmSpec, read_urdf
    from services.arm_emulator.profile import PROFILES
    from services.controller.names import DEFAULT_CONTROLLER
    from services.controller.registry import ControllerSettings, make_controller
    from services.simulation import simulate
    from services.trajectory.paths import rectangle

    controller = make_controller(DEFAULT_CONTROLLER, ControllerSettings(), ArmSpec.from_urdf(read_urdf()), 0)
    started = time.perf_counter()
    simulate(controller, rectangle(), PROFILES["default"], options.sim_s, name=DEFAULT_CONTROLLER)
    return time.perf_counter() - started


def sim_run(work: Path, options: BenchOptions, compose: str | None, stop: threading.Event) -> dict[str, float]:
    """(8) `hil up --clock sim` of `options.sim_s` virtual seconds: its whole wall time, and the clock's
    (from its first grant to its last, from the clock's own log)."""
    stem = "sim" + (f"-{compose.replace('+', '-')}" if compose else "")
    record = work / f"{stem}.mcap"
    argv = [
        sys.executable, "-m", "hil", "up", "--clock", "sim", "--duration", f"{options.sim_s:g}",
        "--record", str(record), "--force", "--router", free_endpoint(),
        *(["--compose", compose] if compose else []),
    ]  # fmt: skip
    started = time.perf_counter()
    log_path = work / f"{stem}.log"
    code = run_up(argv, log_path, stop)
    wall_s = time.perf_counter() - started
    if code != 0:
        raise HilError(f"hil up --clock sim failed with code {code} (log: {log_path})")
    granted = re.search(r"granted [0-9.]+ s of virtual time in ([0-9.]+) s", log_path.read_text())
    return {"up_s": wall_s, "clock_s": float(granted.group(1)) if granted else float("nan")}


MODELS_BUS_DELAY_S: Final = 0.25e-3
"""The bus delay of `models_arm_share`'s arm, each way: about half the composed arm's command-to-state
time on the wall clock, so that its controller, capped at the same rate, commands as often."""


def models_arm_share(options: BenchOptions) -> dict[str, float]:
    """(7) What one arm of the scale runs costs with no bus: its emulator (`ideal`), controller (capped at
    `scale_rate_hz`) and trajectory (circle) in this process on the virtual-time executor for `scale_s` of
    virtual time, doing the work the composed arm does in as long; the CPU they take per second of the
    arm's time, in % of a core (the floor of `composed_cpu_per_arm`), and the commands a second the
    controller sent."""
    from hil.robot import ArmSpec, read_urdf
    from services.arm_emulator.profile import PROFILES
    from services.controller.registry import ControllerSettings, make_controller
    from services.simulation import simulate
    from services.trajectory.paths import circle

    controller = make_controller(options.scale_controller, ControllerSettings(), ArmSpec.from_urdf(read_urdf()), 0)
    started = time.process_time()
    result = simulate(
        controller, circle(), PROFILES["ideal"], options.scale_s, bus_delay_s=MODELS_BUS_DELAY_S,
        max_rate_hz=options.scale_rate_hz, name=options.scale_controller,
    )  # fmt: skip
    cpu_s = time.process_time() - started
    return {"cpu_percent": 100.0 * cpu_s / options.scale_s, "commands_per_s": result.motions / options.scale_s}
