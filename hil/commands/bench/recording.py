"""`hil bench` stages 5 and 6: the recorder's sustained rate against the raw MCAP writer's, and replay
at rate 0."""

from __future__ import annotations

import io
import subprocess
import threading
import time
from pathlib import Path
from typing import Any, Final

import zenoh

from hil.bus import BusConfig, open_session
from hil.codec import MsgType
from hil.commands.bench.cluster import IN_FLIGHT_S, NS, BenchInterruptedError, Cluster, free_endpoint, pose_payload
from hil.edge import SeqPublisher
from hil.errors import HilError
from hil.recording import message_counts, metadata
from services.recorder.sink import CHUNK_SIZE, RECORDED_METADATA, KeyStats

__all__ = ["raw_writer_rate", "recorder_at", "replay_rate", "sustained"]


REPLAY_TIMEOUT_S: Final = 120.0


SUSTAINED: Final = 0.95
"""A load rate counts as sustained when the generator achieved this share of it."""


LOAD_KEYS: Final = 8
"""Keys the recorder's load is spread over."""


def recorder_at(c: Cluster, session: zenoh.Session, work: Path, rate: int, duration_s: float) -> dict[str, Any]:
    """(5) Pose-sized samples at `rate` on LOAD_KEYS keys into a recorder process; what it wrote back."""
    ns = f"{NS}/rec{rate}"
    out = work / f"recorder-{rate}.mcap"
    name = f"recorder-{rate}"
    c.start(name, "recorder", ns, "--out", str(out), "--force")
    c.wait_alive(session, ns, ["recorder"])
    payload = pose_payload()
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


def sustained(run: dict[str, Any]) -> bool:
    return bool(run["lost"] == 0 and run["achieved_msgs_per_s"] >= SUSTAINED * run["rate"])


def raw_writer_rate(messages: int) -> float:
    """(5) The `mcap` writer alone, with the recorder's chunk size and compression, on the same samples."""
    from mcap.writer import CompressionType, Writer

    payload = pose_payload()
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


def replay_rate(c: Cluster, recording: Path, stop: threading.Event) -> dict[str, Any]:
    """(6) `hil replay --rate 0` of a whole run's recording, counted by a subscriber on the bus.

    The replay connects to the counting session as well as to the router, so their direct link is
    there from its start: a replay at rate 0 publishes from its first millisecond, and samples in flight
    while Zenoh moves a new peer's route from the router to a direct link can be lost (1 in about 20,000
    here, twice), which is Zenoh's start-up and not the replay's rate."""
    ns = f"{NS}/replay"
    times: list[int] = []

    def count(sample: zenoh.Sample) -> None:
        times.append(time.perf_counter_ns())

    listen = free_endpoint()
    with open_session(BusConfig(ns=ns, connect=(c.endpoint,), listen=(listen,))) as session:
        _subscriber = session.declare_subscriber(f"{ns}/**", count)
        replay = c.start("replay", "replay", ns, str(recording), "--rate", "0", "--no-progress", "--connect", listen)
        return _counted(replay, recording, times, stop)


def _counted(
    replay: subprocess.Popen[bytes], recording: Path, times: list[int], stop: threading.Event
) -> dict[str, Any]:
    """Once the replay has ended and its samples have come (or stopped coming): how many, how fast."""
    deadline = time.monotonic() + REPLAY_TIMEOUT_S
    while replay.poll() is None:
        if stop.wait(0.1):
            raise BenchInterruptedError
        if time.monotonic() > deadline:
            raise HilError(f"replay at rate 0 did not finish within {REPLAY_TIMEOUT_S:.0f} s")
    expected = sum(message_counts(recording).values())
    arrived = time.monotonic() + IN_FLIGHT_S * 10  # the last samples in flight, held up on a busy machine
    while len(times) < expected and time.monotonic() < arrived:
        time.sleep(0.01)
    span_s = (times[-1] - times[0]) * 1e-9 if len(times) > 1 else float("nan")
    return {"messages": expected, "received": len(times), "msgs_per_s": len(times) / span_s}
