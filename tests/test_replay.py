"""`hil replay` with the real processes: a recording replayed into a fresh recorder comes back with the
same payloads and timing, faster at --rate 2, cut, filtered and renamed; `hil up --replay-reference`
drives a live controller and arm with a recorded reference; and all of it, in virtual time, to the
nanosecond."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from hil.clock import SIM_EPOCH_NS
from hil.keys import Keys
from hil.recording import read_by_key
from hil.summary import STEADY_STATE_FROM, stamped_positions, tracking_error
from tests.conftest import (
    DURATION_S,
    Processes,
    free_port,
    hil_command,
    scaled,
    up_summary,
    wait_alive,
    wait_for_port,
)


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
    """The recording replayed into a recorder; the replay's log is left in `replay.log` beside it."""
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
        capture_output=True, text=True, timeout=scaled(60), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert replay.returncode == 0, replay.stderr
    (tmp_path / "replay.log").write_text(replay.stderr)
    assert processes.stop("recorder") == 0
    return out


@pytest.mark.alone  # it measures the wall-clock timing of a replay
def test_a_replayed_recording_comes_back_identical_with_its_timing(
    pinv_run: Path, processes: Processes, tmp_path: Path
) -> None:
    """On the wall clock: every payload, in order, at its time. Each message is due at a fixed offset from
    the replay's start, so a scheduling stall of this machine makes one message late, never the rest:
    the offsets are compared by their median, and against drift (a rate or schedule gone wrong) between
    the first and the last tenth of the run, each by its earliest tenth: a message is never early, so a
    busy spell of the machine moves a tenth's median but not the messages it left on time, where a rate
    gone wrong moves them all. They are compared when the replay reports that it kept the recording's
    timing; one that could not publish at the recording's rate on this machine says so, and is taken at
    its word. The schedule's exactness is the virtual-time test below."""
    before, after = _raw(pinv_run), _raw(_replay_into_recorder(processes, tmp_path, pinv_run))
    fell_behind = [ln for ln in (tmp_path / "replay.log").read_text().splitlines() if "did not keep" in ln]
    silent = {k for k, v in before.items() if not v}
    assert set(after) == set(before) - silent
    for key, messages in after.items():
        assert [p for _, p in messages] == [p for _, p in before[key]], key  # byte-identical, same order
    if fell_behind:  # the replay's own account: this machine could not publish at the recording's rate
        pytest.skip(fell_behind[0].split(" WARNING ", 1)[-1])
    first_before, first_after = (min(t for m in r.values() for t, _ in m) for r in (before, after))
    for key in ("/hil/iiwa14/reference/pose", "/hil/iiwa14/state/joints", "/hil/iiwa14/command/joint_position"):
        offset = (np.array([t for t, _ in after[key]]) - first_after) - (
            np.array([t for t, _ in before[key]]) - first_before
        )
        offset_s = (offset - np.median(offset)) * 1e-9
        tenth = offset_s.size // 10
        assert np.median(np.abs(offset_s)) < 0.0005, key  # as a rule, within half a millisecond of its time
        drift = np.percentile(offset_s[-tenth:], 10) - np.percentile(offset_s[:tenth], 10)
        assert abs(drift) < 0.001, (key, drift)  # and no drift


def test_a_replay_in_virtual_time_keeps_every_log_time_to_the_nanosecond(
    pinv_run: Path, processes: Processes, tmp_path: Path
) -> None:
    """`hil replay --clock sim` publishes each message at its recorded time after the first grant: the
    virtual-time recorder logs exactly the original's times, however busy the machine."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    processes.start("router", hil_command("router", "--listen", endpoint))
    wait_for_port(port)
    out = tmp_path / "virtual.mcap"
    sim = ["--connect", endpoint, "--clock", "sim"]
    processes.start("recorder", hil_command("recorder", *sim, "--out", str(out)))
    processes.start("replay", hil_command("replay", *sim, str(pinv_run), "--no-progress"))
    before = _raw(pinv_run)
    duration = _span_s(before) + 0.5
    granted = subprocess.run(
        hil_command(
            "clock", *sim, "--participants", "replay", "--observers", "recorder", "--duration", f"{duration:g}"
        ),
        capture_output=True, text=True, timeout=scaled(120), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert granted.returncode == 0, granted.stderr
    for name in ("replay", "recorder"):  # time has ended: both leave by themselves
        assert processes.children[name].wait(scaled(30)) == 0, processes.log(name)
    after = _raw(out)
    first = min(t for m in before.values() for t, _ in m)
    for key, messages in before.items():
        assert [(t - SIM_EPOCH_NS, p) for t, p in after.get(key, [])] == [(t - first, p) for t, p in messages], key


@pytest.mark.alone  # it measures the wall-clock timing of a replay too (a shared machine once stretched it by 0.4 s)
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
    """In one container: the same run to the byte as in separate processes (tests/test_container.py), on
    a third less CPU."""
    return up_summary(
        record, "--controller", "pinv", "--duration", DURATION_S, "--clock", "sim", "--compose", "all", *options,
        timeout_s=180,
    )  # fmt: skip


def test_a_recorded_reference_drives_a_live_controller_to_the_same_error(tmp_path: Path) -> None:
    """In virtual time the replayed reference is the trajectory's, to the byte and the nanosecond: the
    live controller and arm, with the same seed, make the same run."""
    original = tmp_path / "original.mcap"
    recorded = _pinv_up(original)
    live = _pinv_up(tmp_path / "live.mcap", "--replay-reference", str(original))
    assert live["rms_error_m"] == recorded["rms_error_m"] and live["iterations"] == recorded["iterations"]
    before, after = _raw(original), _raw(tmp_path / "live.mcap")
    for key in ("reference/pose", "command/joint_position", "truth/ee_pose"):
        assert after[f"/hil/iiwa14/{key}"] == before[f"/hil/iiwa14/{key}"], key
    assert _median_error_m(tmp_path / "live.mcap") == _median_error_m(original)


def test_a_replay_in_virtual_time_stands_in_for_the_trajectory_only_and_loops_only_in_time(pinv_run: Path) -> None:
    """The controller and the arm hand each other the turn in virtual time: a replay cannot be either;
    and a loop that takes no time would never let time go on."""
    for options, field in ((["--replace", "controller"], "replace"), (["--loop", "--rate", "0"], "loop")):
        refused = subprocess.run(
            hil_command("replay", str(pinv_run), "--clock", "sim", "--connect", "tcp/127.0.0.1:9", *options),
            capture_output=True, text=True, timeout=scaled(30), stdin=subprocess.DEVNULL,
        )  # fmt: skip
        assert refused.returncode == 2 and refused.stderr.startswith(f"ERROR: {field}: "), refused.stderr
        assert len(refused.stderr.strip().splitlines()) == 1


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
            hil_command("replay", *argv), capture_output=True, text=True, timeout=scaled(30), stdin=subprocess.DEVNULL
        )
        assert result.returncode != 0 and result.stderr.startswith("ERROR:") and expected in result.stderr, argv
        assert len(result.stderr.strip().splitlines()) == 1
