"""`hil replay` with the real processes: a recording replayed into a fresh recorder comes back with the
same payloads and timing, faster at --rate 2, cut, filtered and renamed; `hil up --replay-reference`
drives a live controller and arm with a recorded reference."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from hil.keys import Keys
from hil.recording import read_by_key
from hil.summary import STEADY_STATE_FROM, stamped_positions, tracking_error
from tests.conftest import DURATION_S, Processes, free_port, hil_command, wait_alive, wait_for_port


def _raw(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    """(log time, payload) per key, read with mcap's own reader."""
    out: dict[str, list[tuple[int, bytes]]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((message.log_time, message.data))
    return out


def _median_error_m(path: Path) -> float:
    """Median of the true position error over the steady state, as the summary pairs it."""
    keys = Keys()
    recorded = read_by_key(path, [keys.reference_pose, keys.truth_ee_pose])
    t_ref, x_ref = stamped_positions(recorded[keys.reference_pose])
    t, x = stamped_positions(recorded[keys.truth_ee_pose])
    t_ref, t = t_ref * 1e-9, t * 1e-9
    t_err, err = tracking_error(t_ref - t_ref[0], x_ref, t - t_ref[0], x)
    return float(np.median(err[t_err >= STEADY_STATE_FROM * t_err[-1]]))


def _span_s(recording: dict[str, list[tuple[int, bytes]]]) -> float:
    times = [t for messages in recording.values() for t, _ in messages]
    return (max(times) - min(times)) * 1e-9


def _replay_into_recorder(processes: Processes, tmp_path: Path, recording: Path, *options: str) -> Path:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    processes.start("router", hil_command("router", "--listen", endpoint))
    wait_for_port(port)
    out = tmp_path / "replayed.mcap"
    ns = options[options.index("--ns") + 1] if "--ns" in options else "hil/iiwa14"
    processes.start("recorder", hil_command("recorder", "--connect", endpoint, "--ns", ns, "--out", str(out)))
    from hil.bus import BusConfig, open_session

    with open_session(BusConfig(connect=(endpoint,), ns=ns)) as session:
        wait_alive(session, f"{ns}/alive/recorder")
    replay = subprocess.run(
        hil_command("replay", str(recording), "--connect", endpoint, *options),
        capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert replay.returncode == 0, replay.stderr
    assert processes.stop("recorder") == 0
    return out


def test_a_replayed_recording_comes_back_identical_with_its_timing(
    pinv_run: Path, processes: Processes, tmp_path: Path
) -> None:
    before, after = _raw(pinv_run), _raw(_replay_into_recorder(processes, tmp_path, pinv_run))
    silent = {k for k, v in before.items() if not v}
    assert set(after) == set(before) - silent
    for key, messages in after.items():
        assert [p for _, p in messages] == [p for _, p in before[key]], key  # byte-identical, same order
    assert abs(_span_s(after) - _span_s(before)) < 0.005
    for key in ("/hil/iiwa14/reference/pose", "/hil/iiwa14/state/joints", "/hil/iiwa14/command/joint_position"):
        gaps = np.abs(np.diff([t for t, _ in after[key]]) - np.diff([t for t, _ in before[key]])) * 1e-9
        assert np.median(gaps) < 0.0005 and np.percentile(gaps, 90) < 0.001, key  # timing within 1 ms


def test_rate_2_takes_half_the_time_and_options_cut_filter_and_rename(
    pinv_run: Path, processes: Processes, tmp_path: Path
) -> None:
    before = _raw(pinv_run)
    options = ("--rate", "2", "--start", "2", "--end", "8", "--filter", "*/reference/*", "--filter", "*/state/joints")
    after = _raw(_replay_into_recorder(processes, tmp_path, pinv_run, *options, "--ns", "lab/arm2"))
    assert set(after) == {"/lab/arm2/reference/pose", "/lab/arm2/state/joints"}
    first = min(t for messages in before.values() for t, _ in messages)
    kept = [p for t, p in before["/hil/iiwa14/reference/pose"] if 2e9 <= t - first <= 8e9]
    assert [p for _, p in after["/lab/arm2/reference/pose"]] == kept
    assert _span_s(after) == pytest.approx(6.0 / 2, rel=0.05)


def _pinv_up(record: Path, *options: str) -> dict[str, object]:
    result = subprocess.run(
        hil_command(
            "up", "--controller", "pinv", "--duration", DURATION_S, "--record", str(record),
            "--router", f"tcp/127.0.0.1:{free_port()}", *options,
        ),
        capture_output=True, text=True, timeout=90, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    return dict(json.loads(record.with_suffix(".json").read_text()))


def test_a_recorded_reference_drives_a_live_controller_to_the_same_error(tmp_path: Path) -> None:
    # the original run just before the replayed one: how fast this shared 2-core machine runs the loop
    # changes from minute to minute, and the tracking error with it
    original = tmp_path / "original.mcap"
    recorded = _pinv_up(original)
    live = _pinv_up(tmp_path / "live.mcap", "--replay-reference", str(original))
    # the median: one scheduling stall of a process (tens of ms, in either run) moves a 10 s run's RMS by
    # more than the replay does
    assert _median_error_m(tmp_path / "live.mcap") == pytest.approx(_median_error_m(original), rel=0.2)
    assert float(live["rms_error_m"]) < 3 * float(recorded["rms_error_m"])  # type: ignore[arg-type]
    counts = (r["recorded_messages"]["hil/iiwa14/reference/pose"] for r in (live, recorded))  # type: ignore[index]
    assert next(counts) >= 0.95 * next(counts)


def test_bad_recordings_and_options_give_one_line_errors(tmp_path: Path) -> None:
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("not a recording\n")
    for argv, expected in (
        ([str(tmp_path / "missing.mcap")], "no such file"),
        ([str(not_mcap)], "notes.mcap"),
        ([str(not_mcap), "--rate", "-1"], "rate"),
        ([str(not_mcap), "--replace", "router"], "replace"),
    ):
        result = subprocess.run(
            hil_command("replay", *argv), capture_output=True, text=True, timeout=30, stdin=subprocess.DEVNULL
        )
        assert result.returncode != 0 and result.stderr.startswith("ERROR:") and expected in result.stderr, argv
        assert len(result.stderr.strip().splitlines()) == 1
