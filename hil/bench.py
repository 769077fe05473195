"""`hil bench`: the system's figures beside the limits they stand on, measured in one run on this machine.

Every figure comes from the real processes on a real Zenoh bus on loopback, each started in its own
process group and stopped at the end; only the controllers' compute time and the raw MCAP writer are
measured in-process, because that is what they are.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import io
import json
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import zenoh

from hil.bus import Attachment, BusConfig, open_session
from hil.clock import NEVER_NS, SharedClock
from hil.codec import MsgType, codec
from hil.container import Hostable, members_of, parse_members, prefixed
from hil.echo import ping_key, pong_key
from hil.errors import ConfigError, HilError
from hil.keys import Keys
from hil.lifetime import spawn
from hil.messages import FaultCode, diagnostic_values, joint_state_layout, pose_stamped, stamp_ns
from hil.recording import message_counts, metadata, read_by_key
from hil.robot import ArmSpec, read_urdf
from hil.runtime import SeqPublisher, stop_on_signals
from hil.up import Plan, Run, wait_alive, wait_for_router
from services.arm_emulator.profile import PROFILES
from services.controller.registry import CONTROLLERS, DEFAULT_CONTROLLER
from services.recorder.sink import CHUNK_SIZE, RECORDED_METADATA, KeyStats

__all__ = ["BenchOptions", "add_arguments", "run"]

NS: Final = "bench"
IDENTITY: Final = np.array([0.0, 0.0, 0.0, 1.0])
ROUND_TRIP_TIMEOUT_S: Final = 1.0
PAIR: Final = "controller+emulator"
"""The control loop composed: the controller and the arm on one thread (`hil.container.HOSTED_BY`), the
recorder and the trajectory in processes of their own."""
SCALE_LATENCY_P99_US: Final = 2000.0
"""Scale: an arm counts as carried while the p99 command-to-state time stays under this."""
IN_FLIGHT_S: Final = 0.5
"""Wait after the last sample before stopping its recorder: what is still on its way is not a loss."""
MIN_STEP_HZ: Final = 10.0
"""Scale: an arm whose controller commands less often than this has stalled."""
STOP_WAIT_S: Final = 30.0
REPLAY_TIMEOUT_S: Final = 120.0
SUSTAINED: Final = 0.95
"""A load rate counts as sustained when the generator achieved this share of it."""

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
            recorder_s=1.0,
            writer_messages=20_000,
            max_arms=1,
            scale_s=2.0,
            relay_s=0.5,
            sim_s=3.0,
            view_pairs=1,
            view_run_s=3.0,
        )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="a short run that proves every measurement works")
    parser.add_argument("--json", metavar="FILE", help="write the figures to FILE")
    parser.add_argument(
        "--scale-controller",
        choices=CONTROLLERS,
        default=DEFAULT_CONTROLLER,
        help="controller of every arm in the scale runs (default %(default)s)",
    )
    parser.add_argument("--max-arms", type=int, help="most arms the scale runs try (default 6; 1 with --quick)")
    parser.add_argument("--work-dir", metavar="DIR", help="keep the recordings and logs here (default: a temp dir)")


def _stats(us: Vector) -> dict[str, float]:
    return {
        "p50": float(np.median(us)),
        "p99": float(np.percentile(us, 99)),
        "mean": float(us.mean()),
        "n": int(us.size),
    }


def _free_endpoint() -> str:
    return f"tcp/127.0.0.1:{_free_port()}"


class Cluster:
    """A router on a free loopback port and the processes started on it, stopped in reverse."""

    def __init__(self, log_dir: Path, stop: threading.Event) -> None:
        self.endpoint = _free_endpoint()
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


def _pose_payload() -> bytes:
    return codec(MsgType.POSE_STAMPED).encode(pose_stamped(time.time_ns(), np.zeros(3), IDENTITY))


def round_trips(
    session: zenoh.Session,
    send: Callable[[int], None],
    answer_key: str,
    answers: Callable[[zenoh.Sample, int], bool],
    n: int,
    warmup: int = 50,
    clock: SharedClock | None = None,
) -> Vector:
    """Times (us) from just before `send(i)` to the sample on `answer_key` that `answers` it, one at a time;
    with `clock`, waited for on that thread's shared clock, the answer taken from a channel."""
    got = threading.Event()
    expected = -1

    def on_sample(sample: zenoh.Sample) -> None:
        if answers(sample, expected):
            got.set()

    if clock is None:
        subscriber: Any = session.declare_subscriber(answer_key, on_sample)
        wait: Callable[[float], bool] = got.wait
    else:
        subscriber = session.declare_subscriber(answer_key, zenoh.handlers.FifoChannel(1024))

        def drain(now: int) -> int:
            while (sample := subscriber.try_recv()) is not None:
                on_sample(sample)
            return NEVER_NS

        clock.share(drain)

        wait = functools.partial(clock.wait_for, got)

    times = []
    try:
        for i in range(warmup + n):
            got.clear()
            expected = i
            t0 = time.perf_counter_ns()
            send(i)
            if not wait(ROUND_TRIP_TIMEOUT_S):
                raise HilError(f"no answer on {answer_key} within {ROUND_TRIP_TIMEOUT_S:.0f} s")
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
    payload = _pose_payload()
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
    """(2) composed: the same round trip with the emulator a component of this process, on its session
    and on this thread (`hil.container.HOSTED_BY`), as a controller composed with it sees the arm."""

    bus = dataclasses.replace(bus, ns=f"{NS}/composed-rtt")
    (emulator,) = members_of(
        ["emulator"], parse_members(["emulator"], prefixed("emulator", ["--profile", "ideal"]))[1], bus
    )
    assert isinstance(emulator.run, Hostable)
    clock = SharedClock()
    done = threading.Event()
    failures: list[BaseException] = []
    guest = emulator.run.start(session, done, clock, failures.append)
    assert guest.poll is not None
    clock.share(guest.poll)
    try:
        rtt = _command_round_trips(session, bus.keys(), options, clock)
    finally:
        done.set()
        guest.close()
    if failures:
        raise HilError(f"the composed emulator failed: {failures[0]}")
    return rtt


def _command_round_trips(
    session: zenoh.Session, keys: Keys, options: BenchOptions, clock: SharedClock | None = None
) -> Vector:
    arm = ArmSpec.from_urdf(read_urdf())
    command = SeqPublisher(session, keys.command, MsgType.JOINT_STATE)
    layout = joint_state_layout(arm.joint_names, with_velocity=False)  # as the controller sends them
    home, moved = np.zeros(arm.dof), np.full(arm.dof, 0.01)

    def send(i: int) -> None:
        command.put_raw(layout.encode(time.time_ns(), moved if i % 2 else home), command_seq=command.seq)

    def acknowledges(sample: zenoh.Sample, i: int) -> bool:
        raw = sample.attachment
        att = Attachment.from_bytes(raw.to_bytes() if raw is not None else None)
        return att is not None and att.command_seq == i

    return round_trips(session, send, keys.ee_pose, acknowledges, options.round_trips, clock=clock)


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
        "--router", _free_endpoint(), *(["--compose", compose] if compose else []),
    ]  # fmt: skip
    log_path = work / f"{stem}.log"
    code = _run_up(argv, log_path, stop)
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


def view_cost(work: Path, options: BenchOptions, stop: threading.Event) -> dict[str, Any]:
    """(9) The faithful controller's steps per second in whole runs (ideal profile: bound by the CPU, so
    that what the view costs shows; the recorder on the same machine), with `hil up --view` and a
    Foxglove client subscribed to every channel and reading, and without a view, in alternation; the
    median of each, and what the client got."""
    with_view: list[float] = []
    without: list[float] = []
    received: list[float] = []
    for i in range(options.view_pairs):
        for viewed in (False, True):
            stem = f"view-{i}-{'on' if viewed else 'off'}"
            record = work / f"{stem}.mcap"
            port = _free_port()
            argv = [
                sys.executable, "-m", "hil", "up", "--controller", "baornn", "--profile", "ideal",
                "--duration", str(options.view_run_s),
                "--record", str(record), "--force", "--router", _free_endpoint(),
                *(["--view", str(port)] if viewed else []),
            ]  # fmt: skip
            client_stop = threading.Event()
            counted: list[int] = []
            client = threading.Thread(target=_view_client, args=(port, client_stop, counted), daemon=True)
            if viewed:
                client.start()
            try:
                code = _run_up(argv, work / f"{stem}.log", stop)
            finally:
                client_stop.set()
                if viewed:
                    client.join(timeout=5)
            if code != 0:
                raise HilError(f"hil up{' --view' if viewed else ''} failed with code {code} (log: {work / stem}.log)")
            rate = json.loads(record.with_suffix(".json").read_text())["iteration_rate_hz"]
            (with_view if viewed else without).append(rate)
            if viewed:
                received.append(counted[0] / options.view_run_s if counted else 0.0)
    on, off = float(np.median(with_view)), float(np.median(without))
    return {
        "steps_per_s_with_client": with_view,
        "steps_per_s_without_view": without,
        "ratio": on / off if off else None,
        "client_messages_per_s": received,
    }


def _view_client(port: int, stop: threading.Event, counted: list[int]) -> None:
    """A Foxglove client (subprotocol foxglove.sdk.v1) subscribed to every channel, counting what comes."""
    from websockets.exceptions import ConnectionClosed, InvalidHandshake
    from websockets.sync.client import connect
    from websockets.typing import Subprotocol

    deadline = time.monotonic() + 60
    while not stop.is_set():
        try:
            ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[Subprotocol("foxglove.sdk.v1")], open_timeout=2)
        except (OSError, InvalidHandshake):
            if time.monotonic() > deadline:
                return
            stop.wait(0.2)  # the view is not up yet
            continue
        n = 0
        with ws:
            while not stop.is_set():
                try:
                    frame = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                except ConnectionClosed:  # the run is over, and its view with it
                    break
                if isinstance(frame, bytes):
                    n += 1
                elif (message := json.loads(frame)).get("op") == "advertise":  # each channel as it comes
                    subs = [{"id": c["id"], "channelId": c["id"]} for c in message["channels"]]
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        counted.append(n)
        return


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run_up(argv: list[str], log_path: Path, stop: threading.Event) -> int:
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


def compute_per_step(options: BenchOptions) -> dict[str, float]:
    """(4) Median compute time per step of every controller, in-process (see `hil.experiment`)."""
    from hil.experiment import compute_times_us

    times = compute_times_us(list(CONTROLLERS), options.compute_s)
    return {name: float(np.median(us)) for name, us in times.items()}


LOAD_KEYS: Final = 8
"""Keys the recorder's load is spread over."""


def recorder_at(c: Cluster, session: zenoh.Session, work: Path, rate: int, duration_s: float) -> dict[str, Any]:
    """(5) Pose-sized samples at `rate` on LOAD_KEYS keys into a recorder process; what it wrote back."""
    ns = f"{NS}/rec{rate}"
    out = work / f"recorder-{rate}.mcap"
    name = f"recorder-{rate}"
    c.start(name, "recorder", ns, "--out", str(out), "--force")
    c.wait_alive(session, ns, ["recorder"])
    payload = _pose_payload()
    pubs = [SeqPublisher(session, f"{ns}/load/k{k}", MsgType.POSE_STAMPED) for k in range(LOAD_KEYS)]
    batch = max(1, rate // 1000)  # one batch a millisecond
    sent = 0
    started = time.perf_counter()
    while (elapsed := time.perf_counter() - started) < duration_s:
        due = min(int(elapsed * rate) + batch, int(duration_s * rate))
        while sent < due:
            pubs[sent % LOAD_KEYS].put_raw(payload)
            sent += 1
        wait = (sent / rate) - (time.perf_counter() - started) - batch / rate
        if wait > 0:
            time.sleep(wait)
    achieved = sent / (time.perf_counter() - started)
    time.sleep(IN_FLIGHT_S)
    code = c.stop(name)
    if code != 0:
        raise HilError(f"the recorder at {rate} msgs/s exited with code {code}")
    counts = message_counts(out)
    recorded = sum(n for k, n in counts.items() if "/load/" in k)
    published = sum(
        KeyStats.published_of(v) or 0 for k, v in metadata(out).get(RECORDED_METADATA, {}).items() if "/load/" in k
    )
    return {
        "rate": rate,
        "achieved_msgs_per_s": achieved,
        "sent": sent,
        "recorded": recorded,
        "published_by_seq": published,
        "lost": sent - recorded,
    }


def _sustained(run: dict[str, Any]) -> bool:
    return bool(run["lost"] == 0 and run["achieved_msgs_per_s"] >= SUSTAINED * run["rate"])


def raw_writer_rate(messages: int) -> float:
    """(5) The `mcap` writer alone, with the recorder's chunk size and compression, on the same samples."""
    from mcap.writer import CompressionType, Writer

    payload = _pose_payload()
    writer = Writer(io.BytesIO(), chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
    writer.start(profile="ros2", library="bench")
    schema = writer.register_schema(MsgType.POSE_STAMPED, "ros2msg", b"")
    channels = [writer.register_channel(f"/k{k}", "cdr", schema) for k in range(LOAD_KEYS)]
    t0 = time.perf_counter()
    for i in range(messages):
        now = time.time_ns()
        writer.add_message(channels[i % LOAD_KEYS], log_time=now, data=payload, publish_time=now, sequence=i)
    writer.finish()  # type: ignore[no-untyped-call]
    return messages / (time.perf_counter() - t0)


def replay_rate(c: Cluster, session: zenoh.Session, recording: Path, stop: threading.Event) -> dict[str, Any]:
    """(6) `hil replay --rate 0` of a whole run's recording, counted by a subscriber on the bus."""
    ns = f"{NS}/replay"
    times: list[int] = []

    def count(sample: zenoh.Sample) -> None:
        times.append(time.perf_counter_ns())

    _subscriber = session.declare_subscriber(f"{ns}/**", count)
    replay = c.start("replay", "replay", ns, str(recording), "--rate", "0", "--no-progress")
    deadline = time.monotonic() + REPLAY_TIMEOUT_S
    while replay.poll() is None:
        if stop.wait(0.1):
            raise BenchInterruptedError
        if time.monotonic() > deadline:
            raise HilError(f"replay at rate 0 did not finish within {REPLAY_TIMEOUT_S:.0f} s")
    time.sleep(0.2)  # the last samples in flight
    _subscriber.undeclare()  # type: ignore[no-untyped-call]
    expected = sum(message_counts(recording).values())
    span_s = (times[-1] - times[0]) * 1e-9 if len(times) > 1 else float("nan")
    return {"messages": expected, "received": len(times), "msgs_per_s": len(times) / span_s}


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


def scale_with(
    arms: int, work: Path, stop: threading.Event, options: BenchOptions, composed: bool = False
) -> dict[str, Any]:
    """(7) `arms` arms, each an emulator (ideal profile, 1 kHz sensor), a controller capped at the sensor
    rate and a trajectory under its own namespace (`composed`: the three components of one container
    per arm), all recorded by one recorder. Command to state is each arm's own account (its diagnostics,
    recorded): from sending a command to holding the pose that acknowledges it, as the controller waited
    for it, over the arm's whole life; the worst arm's. Nothing else subscribes: an observer's callbacks
    would take the cores the arms run on."""
    stem = f"scale-{arms}" + ("-composed" if composed else "")
    out = work / f"{stem}.mcap"
    with cluster(work / f"{stem}-logs", stop) as c, open_session(c.bus()) as session:
        c.start("recorder", "recorder", NS, "--out", str(out), "--force")
        c.wait_alive(session, NS, ["recorder"])
        names = [f"arm{i}" for i in range(arms)]
        controller = ["--controller", options.scale_controller, "--max-rate", str(options.scale_rate_hz)]
        for arm in names:
            ns = f"{NS}/{arm}"
            if composed:
                own = ["--emulator.profile", "ideal", *prefixed("controller", controller)]
                own += ["--trajectory.scenario", "circle"]
                bus = ["--ns", ns, "--connect", c.endpoint]
                c.run.start(arm, ["container", "emulator+controller+trajectory", *bus, *own])
            else:
                c.start(f"{arm}-emulator", "emulator", ns, "--profile", "ideal")
                c.start(f"{arm}-controller", "controller", ns, *controller)
        for arm in names:
            c.wait_alive(session, f"{NS}/{arm}", ["emulator", "controller"])
        if not composed:
            for arm in names:
                c.start(f"{arm}-trajectory", "trajectory", f"{NS}/{arm}", "--scenario", "circle")
        time.sleep(1.0)  # every loop running
        window = (time.time_ns(), time.time_ns() + round(options.scale_s * 1e9))
        pids = {name: child.process.pid for name, child in c.run.children.items()}
        cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
        stop.wait(options.scale_s)
        cpu = {name: _share(cpu0[name], cpu_seconds(pid), options.scale_s) for name, pid in pids.items()}
        rss = {name: rss_mib(child.process.pid) for name, child in c.run.children.items()}
        codes = c.close()
    failed = {name: code for name, code in codes.items() if code != 0}
    recorded = metadata(out).get(RECORDED_METADATA, {})
    counts = message_counts(out)
    lost = {k: (KeyStats.published_of(v) or 0) - counts.get(k, 0) for k, v in recorded.items()}
    accounts = _arm_accounts(out, names, window)
    p99 = [a["ack_wait_p99_s"] for a in accounts.values() if a["ack_wait_p99_s"] is not None]
    p50 = [a["ack_wait_p50_s"] for a in accounts.values() if a["ack_wait_p50_s"] is not None]
    return {
        "arms": arms,
        "command_to_state_us": {"p50": max(p50) * 1e6, "p99": max(p99) * 1e6} if len(p99) == arms else None,
        "lost": sum(max(n, 0) for n in lost.values()),
        "unanswered_commands": sum(a["unanswered_commands"] for a in accounts.values()),
        "deadline_misses": int(sum(a["deadline_misses"] for a in accounts.values())),
        "recorded_messages": sum(counts.values()),
        "commands_per_s_per_arm_min": min(a["commands_per_s"] for a in accounts.values()),
        "per_arm": accounts,
        "rss_mib": rss,
        "cpu_percent": cpu,
        "failed": failed,
    }


def _arm_accounts(path: Path, names: list[str], window: tuple[int, int]) -> dict[str, dict[str, Any]]:
    """Per arm, from the recording: commands per second sent within `window` (by their stamps), and the
    controller's and the emulator's last reports of their latencies and missed deadlines."""
    keys = {arm: Keys(f"{NS}/{arm}") for arm in names}
    recorded = read_by_key(path, [k for ks in keys.values() for k in (ks.command, ks.diagnostics, ks.faults)])
    out = {}
    for arm, k in keys.items():
        sent = sum(1 for m in recorded[k.command] if window[0] <= stamp_ns(m.msg) < window[1])
        last: dict[str, dict[str, float]] = {}
        for m in sorted(recorded[k.diagnostics], key=lambda m: m.log_time_ns):
            last.update(diagnostic_values(m.msg))
        controller, emulator = last.get("controller", {}), last.get("emulator", {})
        out[arm] = {
            "commands_per_s": sent / ((window[1] - window[0]) * 1e-9),
            "ack_wait_p50_s": controller.get("ack_wait_p50_s"),
            "ack_wait_p99_s": controller.get("ack_wait_p99_s"),
            "command_latency_p99_s": emulator.get("command_latency_p99_s"),
            "deadline_misses": controller.get("deadline_misses", 0.0),
            "unanswered_commands": sum(1 for m in recorded[k.faults] if m.msg.code == FaultCode.MEASUREMENT_TIMEOUT),
        }
    return out


def _share(before: float | None, after: float | None, wall_s: float) -> float | None:
    return None if before is None or after is None else 100.0 * (after - before) / wall_s


def _running(result: dict[str, Any]) -> bool:
    """Every process stopped cleanly, the recorder lost nothing and every arm's loop kept stepping."""
    return bool(not result["failed"] and result["lost"] == 0 and result["commands_per_s_per_arm_min"] >= MIN_STEP_HZ)


def _carried(result: dict[str, Any]) -> bool:
    latency = result["command_to_state_us"]
    return bool(
        _running(result)
        and not result["unanswered_commands"]
        and latency is not None
        and latency["p99"] < SCALE_LATENCY_P99_US
    )


def machine() -> dict[str, Any]:
    from importlib.metadata import version

    model = [ln.split(":", 1)[1].strip() for ln in _cpuinfo().splitlines() if ln.startswith("model name")]
    return {
        "cpus": os.cpu_count(),
        "processor": model[0] if model else platform.machine(),
        "python": platform.python_version(),
        "zenoh": version("eclipse-zenoh"),
        "system": f"{platform.system()} {platform.release()}",
    }


def _cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def measure(options: BenchOptions, work: Path, stop: threading.Event, say: Callable[[str], None]) -> dict[str, Any]:
    def stage(title: str) -> None:
        if stop.is_set():
            raise BenchInterruptedError
        say(title)

    results: dict[str, Any] = {
        "machine": machine(),
        "quick": options.round_trips == BenchOptions.quick().round_trips,
        "options": dataclasses.asdict(options),
    }
    with cluster(work / "logs", stop) as c, open_session(c.bus()) as session:
        stage("(1) bare Zenoh round trip")
        bus, relay_us = bus_round_trip(c, session, options)
        results["bus_rtt_us"] = _stats(bus)
        results["relay_cpu_us_per_msg"] = relay_us
        stage("(2) command-to-state round trip through the emulator")
        hil = hil_round_trip(c, session, options)
        results["hil_rtt_us"] = _stats(hil)
        results["hil_to_bus_ratio"] = results["hil_rtt_us"]["p50"] / results["bus_rtt_us"]["p50"]
        stage("(2) composed: the emulator a component of this process")
        results["composed_hil_rtt_us"] = _stats(composed_round_trip(session, c.bus(), options))
        results["composed_hil_to_bus_ratio"] = results["composed_hil_rtt_us"]["p50"] / results["bus_rtt_us"]["p50"]
        stage("(5) recorder")
        rates = []
        for rate in options.recorder_rates:
            r = recorder_at(c, session, work, rate, options.recorder_s)
            rates.append(r)
            say(f"    {rate} msgs/s: achieved {r['achieved_msgs_per_s']:.0f}, lost {r['lost']}")
            if not _sustained(r):
                break
        results["recorder_runs"] = rates
        ok = [r["achieved_msgs_per_s"] for r in rates if r["lost"] == 0]
        results["recorder_max_msgs_per_s"] = max(ok) if ok else 0.0
        last = rates[-1]
        results["recorder_limited_by"] = (
            "recorder" if last["lost"] else "generator" if not _sustained(last) else "highest rate tried"
        )
    results["raw_writer_msgs_per_s"] = raw_writer_rate(options.writer_messages)
    steps = {}
    for profile in ("ideal", "default"):
        stage(f"(3) faithful BAORNN steps, {profile} profile")
        steps[profile] = baornn_steps(work, profile, options, stop)
    results["baornn_steps_per_s"] = {p: s["steps_per_s"] for p, s in steps.items()}
    composed_steps = {}
    for profile in ("ideal", "default"):
        stage(f"(3) composed: faithful BAORNN steps, {profile} profile, the controller and the arm one container")
        composed_steps[profile] = baornn_steps(work, profile, options, stop, compose=PAIR)
    results["composed_baornn_steps_per_s"] = {p: s["steps_per_s"] for p, s in composed_steps.items()}
    results["command_latency_us"] = {p: s["command_latency_us"] for p, s in steps.items()}
    results["composed_command_latency_us"] = {p: s["command_latency_us"] for p, s in composed_steps.items()}
    stage("(3) composed: faithful BAORNN steps, ideal profile, every service in one process")
    results["composed_all_baornn_steps_per_s"] = baornn_steps(work, "ideal", options, stop, compose="all")[
        "steps_per_s"
    ]
    results["composed_baornn_to_separate"] = (
        results["composed_baornn_steps_per_s"]["ideal"] / results["baornn_steps_per_s"]["ideal"]
    )
    results["baornn_motions_per_step"] = {p: s["motions_per_step"] for p, s in steps.items()}
    rtt_s = results["bus_rtt_us"]["p50"] * 1e-6
    default = PROFILES["default"]
    per_motion_default = rtt_s + default.actuation.latency_s + 0.5 / default.sensor.rate_hz
    results["baornn_step_bound_per_s"] = {"ideal": 1.0 / (3 * rtt_s), "default": 1.0 / (3 * per_motion_default)}
    results["baornn_ideal_to_bound"] = (
        results["baornn_steps_per_s"]["ideal"] / results["baornn_step_bound_per_s"]["ideal"]
    )
    stage("(4) compute per step")
    results["compute_us_per_step"] = compute_per_step(options)
    with cluster(work / "replay-logs", stop) as c, open_session(c.bus()) as session:
        stage("(6) replay at rate 0")
        replay = replay_rate(c, session, Path(steps["ideal"]["recording"]), stop)
    results["replay"] = replay
    results["replay_msgs_per_s"] = replay["msgs_per_s"]
    for composed, prefix in ((False, ""), (True, "composed_")):
        stage("(7) scale" + (", composed: a container per arm" if composed else ""))
        scale = []
        for arms in range(1, options.max_arms + 1):
            r = scale_with(arms, work, stop, options, composed)
            scale.append(r)
            latency = r["command_to_state_us"]
            say(
                f"    {arms} arms: p99 command to state {latency['p99'] if latency else float('nan'):.0f} us, "
                f"lost {r['lost']}, {r['commands_per_s_per_arm_min']:.0f} commands/s on the slowest arm"
            )
            if not _running(r) or stop.is_set():
                break
        results[f"{prefix}scale_runs"] = scale
        carried = [_carried(r) for r in scale]
        results[f"{prefix}max_arms"] = carried.index(False) if False in carried else len(carried)
        running = [_running(r) for r in scale]
        results[f"{prefix}max_arms_lossless"] = running.index(False) if False in running else len(running)
    stage("(8) virtual time: the rectangle, separate and composed")
    separate, composed_run = sim_run(work, options, None, stop), sim_run(work, options, "all", stop)
    pair = sim_run(work, options, PAIR, stop)
    results["sim_rectangle_s"] = {
        "virtual": options.sim_s,
        "up": separate["up_s"],
        "clock": separate["clock_s"],
        "composed_up": composed_run["up_s"],
        "composed_clock": composed_run["clock_s"],
        "composed_pair_up": pair["up_s"],
        "composed_pair_clock": pair["clock_s"],
    }
    stage("(9) the live view: steps/s with a Foxglove client on every channel, and without a view")
    results["view"] = view_cost(work, options, stop)
    results["view_ratio"] = results["view"]["ratio"]
    return results


def sim_run(work: Path, options: BenchOptions, compose: str | None, stop: threading.Event) -> dict[str, float]:
    """(8) `hil up --clock sim` of `options.sim_s` virtual seconds: its whole wall time, and the clock's
    (from its first grant to its last, from the clock's own log)."""
    stem = "sim" + (f"-{compose.replace('+', '-')}" if compose else "")
    record = work / f"{stem}.mcap"
    argv = [
        sys.executable, "-m", "hil", "up", "--clock", "sim", "--duration", f"{options.sim_s:g}",
        "--record", str(record), "--force", "--router", _free_endpoint(),
        *(["--compose", compose] if compose else []),
    ]  # fmt: skip
    started = time.perf_counter()
    log_path = work / f"{stem}.log"
    code = _run_up(argv, log_path, stop)
    wall_s = time.perf_counter() - started
    if code != 0:
        raise HilError(f"hil up --clock sim failed with code {code} (log: {log_path})")
    granted = re.search(r"granted [0-9.]+ s of virtual time in ([0-9.]+) s", log_path.read_text())
    return {"up_s": wall_s, "clock_s": float(granted.group(1)) if granted else float("nan")}


ROWS: Final = (
    ("bus_rtt_us", "(1) bare Zenoh round trip, p50 / p99 (us)"),
    ("relay_cpu_us_per_msg", "(1) CPU a Python process spends to receive and resend one sample (us)"),
    ("hil_rtt_us", "(2) command to state through the emulator, p50 / p99 (us)"),
    ("hil_to_bus_ratio", "(2) / (1), p50 (target <= 1.25)"),
    ("baornn_steps_per_s", "(3) faithful BAORNN steps/s, ideal / default"),
    ("baornn_step_bound_per_s", "(3) bound 1 / (3 x (round trip + latency + half a sensor period))"),
    ("baornn_ideal_to_bound", "(3) ideal over its bound (target >= 0.8)"),
    ("recorder_max_msgs_per_s", "(5) recorder, highest rate with zero loss (msgs/s)"),
    ("raw_writer_msgs_per_s", "(5) raw mcap writer, same messages (msgs/s)"),
    ("replay_msgs_per_s", "(6) replay --rate 0 (msgs/s)"),
    ("max_arms", "(7) arms at 1 kHz, zero loss, p99 < 2 ms (target >= 4)"),
    ("max_arms_lossless", "(7) arms at 1 kHz with zero loss, any latency"),
    ("composed_hil_rtt_us", "(2) composed: command to state, the emulator in this process, p50 / p99 (us)"),
    ("composed_hil_to_bus_ratio", "(2) composed over (1), p50 (target <= 0.5)"),
    ("composed_baornn_steps_per_s", "(3) composed controller+emulator: faithful BAORNN steps/s, ideal / default"),
    ("composed_all_baornn_steps_per_s", "(3) composed all: faithful BAORNN steps/s, ideal"),
    ("composed_baornn_to_separate", "(3) composed over separate, ideal (target >= 4)"),
    ("composed_command_latency_us", "(3) composed: command to acknowledgement in that run, ideal / default (us)"),
    ("composed_max_arms", "(7) composed: arms at 1 kHz, zero loss, p99 < 2 ms"),
    (
        "sim_rectangle_s",
        "(8) virtual time (s): rectangle; hil up / clock separate, composed all, composed controller+emulator",
    ),
    ("view_ratio", "(9) live view: steps/s with a Foxglove client on every channel over without (target >= 0.95)"),
)


def _value(v: Any) -> str:
    if isinstance(v, dict) and "p50" in v:
        return f"{v['p50']:.0f} / {v['p99']:.0f}"
    if isinstance(v, dict):
        return " / ".join(_value(x) for x in v.values())
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def table(results: dict[str, Any]) -> str:
    lines = ["| figure | measured |", "|---|---|"]
    lines += [f"| {label} | {_value(results.get(key))} |" for key, label in ROWS]
    compute = results.get("compute_us_per_step", {})
    lines += [f"| (4) compute per step, {name} (us, p50) | {us:.0f} |" for name, us in compute.items()]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    options = BenchOptions.quick() if args.quick else BenchOptions()
    if args.max_arms is not None:
        if args.max_arms < 1:
            raise ConfigError("max_arms", f"must be at least 1, got {args.max_arms}")
        options = dataclasses.replace(options, max_arms=args.max_arms)
    options = dataclasses.replace(options, scale_controller=args.scale_controller)
    stop = stop_on_signals()
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        work = Path(args.work_dir) if args.work_dir else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        try:
            results = measure(options, work, stop, lambda text: print(text, flush=True))
        except BenchInterruptedError:
            print("hil bench: interrupted; every process it started is stopped", file=sys.stderr)
            return 130
    print(table(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
        print(f"figures: {args.json}")
    return 130 if stop.is_set() else 0
