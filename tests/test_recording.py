"""Recordings users can trust: every message decodes with two independent readers, the transforms give
back the flange pose, `hil analyze` reproduces `hil up`'s summary from the file alone, and a recorder
killed with SIGKILL leaves every complete chunk for `hil recover`."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_typestore

from hil.recording import metadata, read_by_key
from hil.robot import EE_FRAME
from services.recorder.sink import CHUNK_SIZE, RECORDED_METADATA, KeyStats
from tests.conftest import Processes, free_port, hil_command, scaled, wait_alive, wait_for_port

TOPIC = "/hil/iiwa14/"


def test_every_message_decodes_with_two_independent_readers(pinv_run: Path) -> None:
    ros2 = DecoderFactory()
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    decoders: dict[int, object] = {}
    counts: dict[str, int] = {}
    with open(pinv_run, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and channel.message_encoding == "cdr" and schema.encoding == "ros2msg"
            if schema.id not in decoders:
                decoders[schema.id] = ros2.decoder_for("cdr", schema)
                if schema.name not in typestore.fielddefs:  # the project's own types, from the recorded text
                    from rosbags.typesys import get_types_from_msg

                    typestore.register(get_types_from_msg(schema.data.decode(), schema.name))
            a = decoders[schema.id](message.data)  # type: ignore[operator]
            b = typestore.deserialize_cdr(message.data, schema.name)
            if schema.name == "geometry_msgs/msg/PoseStamped":
                assert (a.pose.position.x, a.pose.position.z) == (b.pose.position.x, b.pose.position.z)
                assert (a.header.stamp.sec, a.header.stamp.nanosec) == (b.header.stamp.sec, b.header.stamp.nanosec)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        statistics = reader.get_summary().statistics  # type: ignore[union-attr]
    assert sum(counts.values()) == statistics.message_count
    assert all(counts.get(TOPIC + k) for k in ("reference/pose", "state/joints", "state/ee_pose", "diagnostics"))


def test_messages_read_by_key_are_those_the_mcap_reader_gives_chunked_or_not(pinv_run: Path, tmp_path: Path) -> None:
    """`read_by_key` walks a finished recording's chunks itself (`hil.recording._file_order`): every message
    on the keys asked, in file order, with its times and bytes, is the one mcap's own reader gives; and so
    for the same messages written with no chunks, which it leaves to that reader."""
    keys = ["hil/iiwa14/reference/pose", "hil/iiwa14/controller/status", "hil/iiwa14/robot_description"]
    unchunked = tmp_path / "unchunked.mcap"
    expected: dict[str, list[tuple[int, int, bytes]]] = {k: [] for k in keys}
    with open(pinv_run, "rb") as f, open(unchunked, "wb") as out:
        writer = Writer(out, use_chunking=False)
        writer.start()
        ids: dict[int, int] = {}
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.id not in ids:
                assert schema is not None
                schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schema_id)
            writer.add_message(ids[channel.id], message.log_time, message.data, message.publish_time)
            if channel.topic[1:] in expected:
                expected[channel.topic[1:]].append((message.log_time, message.publish_time, message.data))
        writer.finish()  # type: ignore[no-untyped-call]
    assert all(expected.values())
    for path in (pinv_run, unchunked):
        read = read_by_key(path, keys)
        assert {k: [(m.log_time_ns, m.publish_time_ns, m.data) for m in v] for k, v in read.items()} == expected
        assert read["hil/iiwa14/controller/status"][0].msg.motions >= 1  # decoded as its type


def test_the_recorded_transforms_give_back_the_flange_pose(pinv_run: Path) -> None:
    ros2 = DecoderFactory()
    flange: dict[int, np.ndarray] = {}
    truth: list[tuple[int, np.ndarray]] = []
    with open(pinv_run, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=[TOPIC + "tf", TOPIC + "truth/ee_pose"]):
            msg = ros2.decoder_for("cdr", schema)(message.data)  # type: ignore[arg-type]
            if channel.topic.endswith("tf"):
                (t,) = [t for t in msg.transforms if t.child_frame_id == EE_FRAME]
                stamp = t.header.stamp.sec * 10**9 + t.header.stamp.nanosec
                p = t.transform.translation
                flange[stamp] = np.array([p.x, p.y, p.z])
            else:
                stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                truth.append((stamp, np.array([msg.pose.position.x, msg.pose.position.y, msg.pose.position.z])))
    truth_at = dict(truth)
    matched = [np.linalg.norm(flange[s] - truth_at[s]) for s in flange if s in truth_at]
    assert len(matched) > 0.9 * len(flange) > 300  # the transforms are published with the state they describe
    assert max(matched) < 1e-6  # the default profile has no calibration error: nominal and true arm agree


def test_analyze_reproduces_the_summary_of_hil_up_from_the_recording_alone(pinv_run: Path, tmp_path: Path) -> None:
    result = subprocess.run(
        hil_command("analyze", str(pinv_run), "--out", str(tmp_path / "analysis")),
        capture_output=True, text=True, timeout=scaled(120), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    up = json.loads(pinv_run.with_suffix(".json").read_text())
    analysed = json.loads((tmp_path / "analysis" / "run.json").read_text())
    assert {k: analysed[k] for k in up} == up
    report = (tmp_path / "analysis" / "report.md").read_text()
    assert "| run.mcap | pinv | default |" in report and "run-paper.png" in report
    assert (tmp_path / "analysis" / "run-paper.png").stat().st_size > 50_000
    assert (tmp_path / "analysis" / "run-timing.png").stat().st_size > 10_000


def test_a_recorder_killed_mid_run_keeps_every_complete_chunk(
    router: str, session: zenoh.Session, processes: Processes, tmp_path: Path
) -> None:
    killed, clean = tmp_path / "killed.mcap", tmp_path / "clean.mcap"
    processes.start("clean", hil_command("recorder", "--connect", router, "--out", str(clean)))
    recorder = processes.start("killed", hil_command("recorder", "--connect", router, "--out", str(killed)))
    wait_alive(session, "hil/iiwa14/alive/recorder")
    seen = [0]
    _count = session.declare_subscriber(TOPIC.strip("/") + "/state/joints", lambda _: seen.__setitem__(0, seen[0] + 1))
    processes.start("emulator", hil_command("emulator", "--connect", router))
    deadline = time.monotonic() + scaled(60)
    while seen[0] < 5000 and time.monotonic() < deadline:  # several chunks' worth, however fast it comes
        time.sleep(0.05)
    assert seen[0] >= 5000, seen[0]
    os.killpg(recorder.pid, signal.SIGKILL)
    killed_at = time.time_ns()
    recorder.wait()
    time.sleep(1.0)
    processes.stop("emulator")
    assert processes.stop("clean") == 0

    for argv in (["analyze", str(killed), "--out", str(tmp_path / "a")], ["replay", str(killed)]):
        refused = subprocess.run(hil_command(*argv), capture_output=True, text=True, timeout=scaled(30))
        assert refused.returncode != 0 and refused.stderr.startswith("ERROR:") and "killed.mcap" in refused.stderr
        assert len(refused.stderr.strip().splitlines()) == 1

    fixed = tmp_path / "fixed.mcap"
    result = subprocess.run(
        hil_command("recover", str(killed), str(fixed)), capture_output=True, text=True, timeout=scaled(60)
    )
    assert result.returncode == 0, result.stderr
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # indexed again
        recovered = [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=True)]
    with open(clean, "rb") as f:
        reference = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages(log_time_order=True)]
    joints = [d for t, _, d in recovered if t == TOPIC + "state/joints"]
    everything = [d for t, _, d in reference if t == TOPIC + "state/joints"]
    position = {d: i for i, d in enumerate(everything)}
    # the two recorders start moments apart, and the emulator learns of each subscription on its own
    first = next(i for i, d in enumerate(joints) if d in position)
    assert first < 300  # 0.3 s at 1 kHz
    settled = first + 300  # and both have every sample from 0.3 s later on (before, one may still miss some)
    start = position[joints[settled]]
    survived = joints[settled:]
    assert everything[start : start + len(survived)] == survived  # what survived is exactly what was recorded
    # lost: at most the chunk in memory (256 KiB), what the clean recorder has after the last that survived
    last = max(t for _, t, _ in recovered)
    lost = sum(len(d) for _, t, d in reference if last < t <= killed_at)
    assert len(joints) > 3000 and lost <= CHUNK_SIZE, (len(joints), lost)


@pytest.mark.parametrize("content", [b"", b"not a recording at all\n", None])
def test_analyze_refuses_a_file_that_is_not_a_finished_recording(
    pinv_run: Path, tmp_path: Path, content: bytes | None
) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(pinv_run.read_bytes()[:200_000] if content is None else content)  # None: cut short
    result = subprocess.run(
        hil_command("analyze", str(path), "--out", str(tmp_path / "out")),
        capture_output=True,
        text=True,
        timeout=scaled(30),
    )
    assert result.returncode != 0 and result.stderr.startswith("ERROR:") and "bad.mcap" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_a_filtered_recorder_records_only_the_keys_it_is_given(processes: Processes, tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    processes.start("router", hil_command("router", "--listen", endpoint))
    wait_for_port(port)
    out = tmp_path / "state.mcap"
    processes.start(
        "recorder", hil_command("recorder", "--connect", endpoint, "--out", str(out), "--filter", "hil/iiwa14/state/*")
    )
    processes.start("emulator", hil_command("emulator", "--connect", endpoint))
    time.sleep(4.0)
    processes.stop("emulator")
    assert processes.stop("recorder") == 0
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = {c.topic: summary.statistics.channel_message_counts.get(i, 0) for i, c in summary.channels.items()}
    assert set(counts) == {TOPIC + "state/joints", TOPIC + "state/ee_pose"} and min(counts.values()) > 0
    recorded = metadata(out)[RECORDED_METADATA]  # what the emulator published while recording: all of it
    assert {"/" + k: KeyStats.published_of(v) for k, v in recorded.items()} == counts
    bad = subprocess.run(
        hil_command("recorder", "--out", str(tmp_path / "x.mcap"), "--filter", "a//b"),
        capture_output=True, text=True, timeout=scaled(30),
    )  # fmt: skip
    assert bad.returncode == 2 and bad.stderr.startswith("ERROR: filter:") and len(bad.stderr.splitlines()) == 1
