"""`hil up` end to end: the four services and a router as real processes, the recording read back independently."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from hil.keys import TOPICS, Keys
from hil.recording import metadata
from hil.summary import joint_speed_ratio
from tests.conftest import assert_no_process_left, free_port, hil_command, interrupt, pids_of, scaled

NS = "hil/iiwa14"


def decoded_messages(path: Path) -> dict[str, list[tuple[int, object]]]:
    """Every message of the recording, decoded by mcap-ros2-support (not the project's codec)."""
    by_topic: dict[str, list[tuple[int, object]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema is not None and schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            by_topic.setdefault(channel.topic, []).append((message.log_time, decoded))
    return by_topic


def stamp(msg: object) -> float:
    s = msg.header.stamp  # type: ignore[attr-defined]
    return float(s.sec) + float(s.nanosec) * 1e-9


def positions(items: list[tuple[int, object]]) -> tuple[np.ndarray, np.ndarray]:
    t = np.array([stamp(m) for _, m in items])
    x = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in items])  # type: ignore[attr-defined]
    order = np.argsort(t, kind="stable")
    return t[order], x[order]


NO_VELOCITY_LIMITS = Path(__file__).parent / "data" / "no_velocity_limits.toml"


def test_rectangle_is_tracked_under_10_mm_and_everything_is_recorded(tmp_path: Path) -> None:
    """The walking skeleton's acceptance run: faithful BAORNN on the paper's rectangle, 30 s, 1 ms latency,
    0.1 mm noise, in virtual time (the same run on any machine, however busy), every service composed on
    the virtual-time executor: the run `hil experiment` makes, the same to the byte as in separate
    processes (`tests/test_container.py`).

    The faithful algorithm is run without joint velocity limits, the conditions it was specified for:
    under them each probe costs real motion time and it falls behind (see docs/guides/experiment.md).
    """
    record, summary_path = tmp_path / "rectangle.mcap", tmp_path / "summary.json"
    result = subprocess.run(
        hil_command(
            "up",
            "--controller",
            "baornn",
            "--config",
            str(NO_VELOCITY_LIMITS),
            "--scenario",
            "rectangle",
            "--duration",
            "30",
            "--record",
            str(record),
            "--summary-json",
            str(summary_path),
            "--router",
            f"tcp/127.0.0.1:{free_port()}",
            "--clock",
            "sim",
            "--compose",
            "all",
        ),
        capture_output=True,
        text=True,
        timeout=scaled(300),
        stdin=subprocess.DEVNULL,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    summary = json.loads(summary_path.read_text())
    assert summary["rms_error_m"] < 0.010, summary
    assert summary["max_error_m"] >= summary["rms_error_m"]
    assert summary["iteration_rate_hz"] > 50
    assert summary["convergence_time_s"] is None or 0 <= summary["convergence_time_s"] <= 30.5
    assert summary["realtime"] is None  # virtual time: no real time to keep
    assert "RMS" in result.stdout and "LOST" not in result.stdout
    table = result.stdout[result.stdout.index("messages per key") :]
    assert "recorded" in table and "published" in table

    messages = decoded_messages(record)
    for topic in TOPICS:
        key = f"{NS}/{topic.suffix}"
        assert key in summary["recorded_messages"], key
        assert len(messages.get("/" + key, [])) == summary["recorded_messages"][key], key
    for suffix in ("reference/pose", "state/ee_pose", "state/joints", "truth/ee_pose"):
        assert summary["recorded_messages"][f"{NS}/{suffix}"] == 30_001, suffix  # 1 kHz for 30 s, both ends
    assert messages.get(f"/{NS}/faults", []) == []  # no command aged, no pose late: time waits for everyone

    # the summary's RMS, recomputed from the independently decoded messages
    t_ref, x_ref = positions(messages[f"/{NS}/reference/pose"])
    t_true, x_true = positions(messages[f"/{NS}/truth/ee_pose"])
    inside = (t_true >= t_ref[0]) & (t_true <= t_ref[-1])
    idx = np.searchsorted(t_ref, t_true[inside], side="right") - 1
    err = np.linalg.norm(x_true[inside] - x_ref[idx], axis=1)
    steady = err[t_true[inside] - t_ref[0] >= 0.2 * (t_ref[-1] - t_ref[0])]
    assert math.sqrt(np.mean(steady**2)) == pytest.approx(summary["rms_error_m"], rel=1e-3)  # stamps as float s

    # commands carry the arm's joint names; status says what each step did
    _, command = messages[f"/{NS}/command/joint_position"][0]
    assert list(command.name) == [f"iiwa_joint_{i}" for i in range(1, 8)]  # type: ignore[attr-defined]
    steps = [m for _, m in messages[f"/{NS}/controller/status"]]
    assert {s.motions for s in steps} <= {3, 4}  # type: ignore[attr-defined]
    _, description = messages[f"/{NS}/robot_description"][0]
    assert description.data.startswith("<?xml")  # type: ignore[attr-defined]
    run_info = metadata(record)["hil_run"]
    assert run_info["scenario"] == "rectangle" and run_info["seed"] == "0" and run_info["controller"] == "baornn"


@pytest.mark.parametrize("compose", [None, "emulator+controller+trajectory"], ids=["separate", "composed"])
def test_a_wall_clock_run_keeps_its_account_and_the_recorder_every_sample(tmp_path: Path, compose: str | None) -> None:
    """The same scenario on the wall clock, as separate processes and with the arm's services one
    container: each reports how it kept its rates, the loop steps, and the recorder in its own process
    gets every sample each publisher numbered. Whether a 1 kHz loop holds its rate is the machine's:
    `hil bench` measures it (stage 7), here only that it is measured."""
    from hil.recording import message_counts
    from services.recorder.sink import RECORDED_METADATA, KeyStats

    record, summary_path = tmp_path / "run.mcap", tmp_path / "summary.json"
    argv = ["up", "--duration", "4", "--profile", "default", "--record", str(record)]
    argv += ["--summary-json", str(summary_path), "--router", f"tcp/127.0.0.1:{free_port()}"]
    result = subprocess.run(
        hil_command(*argv, *(["--compose", compose] if compose else [])),
        capture_output=True, text=True, timeout=scaled(120), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    summary = json.loads(summary_path.read_text())
    realtime = summary["realtime"]
    assert realtime is not None and realtime["sensor_rate_ratio"] > 0 and realtime["reference_rate_ratio"] > 0
    assert realtime["sensor_rate_hz"] == 1000.0 and realtime["command_latency_p50_s"] is not None
    assert summary["iterations"] > 10
    recorded = metadata(record)[RECORDED_METADATA]
    counts = message_counts(record)
    published = {key: KeyStats.published_of(stats) for key, stats in recorded.items()}
    for suffix in ("state/joints", "state/ee_pose", "truth/ee_pose", "reference/pose", "command/joint_position"):
        key = f"{NS}/{suffix}"
        assert published[key] is not None and counts[key] == published[key] > 0, (key, counts[key], published[key])
    assert "LOST" not in result.stdout


def test_ctrl_c_stops_every_process_and_keeps_the_recording(tmp_path: Path) -> None:
    """Also a harsh-profile recording: its joints never beat the KUKA velocity limits."""
    waypoints = tmp_path / "line.csv"
    waypoints.write_text("t,x,y,z\n0,0.0,0.5,0.6\n5,0.2,0.5,0.6\n")
    record = tmp_path / "line.mcap"
    up = subprocess.Popen(
        hil_command(
            "up",
            "--profile",
            "harsh",
            "--scenario",
            str(waypoints),
            "--duration",
            "60",
            "--record",
            str(record),
            "--router",
            f"tcp/127.0.0.1:{free_port()}",
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        assert up.stdout is not None
        for line in up.stdout:  # wait until the run is under way
            if "steps" in line:
                break
        time.sleep(1.0)
    finally:
        sent = time.monotonic()
        interrupt(up, timeout_s=20)
    assert time.monotonic() - sent < 10
    assert_no_process_left(record)
    with open(record, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None  # finalized: summary section present
    assert summary.statistics.message_count > 1000
    speed_ratio = joint_speed_ratio(record, Keys())
    assert speed_ratio is not None and 0.5 < speed_ratio <= 1.05


def test_a_run_whose_emulator_stalls_says_it_did_not_keep_real_time(tmp_path: Path) -> None:
    """The emulator stopped for 1.5 s mid-run (SIGSTOP, as a machine too busy to run it would): the
    summary says the run did not keep real time and why, `--require-realtime` fails it, and `hil
    analyze` finds the same from the recording alone."""
    record, endpoint = tmp_path / "stalled.mcap", f"tcp/127.0.0.1:{free_port()}"
    up = subprocess.Popen(
        hil_command(
            "up", "--profile", "ideal", "--scenario", "circle", "--duration", "6", "--record", str(record),
            "--router", endpoint, "--require-realtime",
        ),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        assert up.stdout is not None
        for line in up.stdout:  # the run is under way
            if "steps" in line:
                break
        (emulator,) = pids_of("emulator", endpoint)
        os.kill(emulator, signal.SIGSTOP)
        time.sleep(1.5)
        os.kill(emulator, signal.SIGCONT)
        output = up.communicate(timeout=scaled(60))[0]
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
    assert up.returncode == 3, output
    realtime = json.loads(record.with_suffix(".json").read_text())["realtime"]
    assert realtime["kept"] is False and realtime["sensor_rate_ratio"] < 0.95, realtime
    assert realtime["why"][0].startswith("the emulator published "), realtime
    assert f"hil up: this run did not keep real time: {realtime['why'][0]}" in output
    analysed = subprocess.run(
        hil_command("analyze", str(record), "--out", str(tmp_path / "analysis"), "--no-figures"),
        capture_output=True, text=True, timeout=scaled(120), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert analysed.returncode == 0, analysed.stderr
    assert json.loads((tmp_path / "analysis" / "stalled.json").read_text())["realtime"] == realtime
    assert "did not keep real time" in analysed.stdout
