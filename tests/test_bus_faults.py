"""The loop over a faulty link: samples dropped, lost in bursts, duplicated, reordered and delayed by the
fault layer of the emulator and of a relay between the arm and the controller. The run goes on, a lost
measurement times out and its command is re-sent, and the arm is never moved back by a late command."""

from __future__ import annotations

import json
import re
import subprocess
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh

from hil.keys import Keys
from hil.recording import metadata, read_by_key
from hil.summary import tracked_path
from services.recorder.sink import RECORDED_METADATA, KeyStats
from tests.conftest import Processes, free_port, hil_command, scaled, wait_alive

STATE_FAULTS = "drop=0.1,burst=0.002,burst_length=20,duplicate=0.1,reorder=0.1,delay=0.3,delay_max_s=0.003,seed=1"
COMMAND_FAULTS = "drop=0.003,duplicate=0.05,reorder=0.05,delay=0.2,delay_max_s=0.003,seed=2"
DURATION_S = 12.0


def hil_up(tmp_path: Path, *args: str) -> tuple[dict[str, object], Path]:
    record, summary = tmp_path / "run.mcap", tmp_path / "run.json"
    result = subprocess.run(
        hil_command(
            "up", "--profile", "ideal", "--scenario", "circle", "--duration", str(DURATION_S),
            "--record", str(record), "--summary-json", str(summary), *args,
        ),
        capture_output=True, text=True, timeout=scaled(120), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(summary.read_text()), record


def injection_stats(log: str) -> dict[str, dict[str, int]]:
    """What each fault layer of a service did, from its last log lines."""
    found = re.findall(r"bus faults on (?:the )?(\S+): InjectionStats\((.*)\)", log)
    return {what: {k: int(v) for k, v in (pair.split("=") for pair in text.split(", "))} for what, text in found}


def check_the_loop_went_on(record: Path, keys: Keys, pose_key: str) -> Counter[tuple[str, str]]:
    """The controller stepped to the end and tracked; the faults recorded, by (source, code)."""
    recorded = read_by_key(record, [keys.faults, keys.status, keys.reference_pose, pose_key])
    status = recorded[keys.status]
    t_end = recorded[keys.reference_pose][-1].log_time_ns
    assert len(status) > 100 and t_end - status[-1].log_time_ns < 1e9, "the controller stopped stepping"
    tracked = tracked_path(recorded, keys.reference_pose, pose_key)
    assert tracked is not None
    last = tracked.t_s > tracked.duration_s - 2.0
    assert float(np.median(tracked.error[last])) < 0.005
    faults = Counter((m.msg.source, m.msg.code) for m in recorded[keys.faults])
    error_mm = 1e3 * float(np.median(tracked.error[last]))
    print(f"{len(status)} steps; median error in the last 2 s {error_mm:.2f} mm; faults {dict(faults)}")
    return faults


def test_the_loop_survives_the_emulators_fault_layer(tmp_path: Path) -> None:
    summary, record = hil_up(
        tmp_path,
        "--router", f"tcp/127.0.0.1:{free_port()}",
        "--inject-state", STATE_FAULTS,
        "--inject-commands", COMMAND_FAULTS,
    )  # fmt: skip
    keys = Keys()
    faults = check_the_loop_went_on(record, keys, keys.truth_ee_pose)
    # a dropped command: its pose never comes, the controller times out and re-sends
    assert faults[("controller", "measurement_timeout")] >= 1, faults
    # a duplicated or overtaken command is refused, not executed as a step back
    assert faults[("emulator", "stale_command")] >= 1, faults
    assert set(faults) <= {("controller", "measurement_timeout"), ("emulator", "stale_command")}, faults
    run = metadata(record)["hil_run"]
    assert run["inject_state"].startswith("drop=0.1,burst=0.002") and "inject_commands" in run
    # the recorder kept every sample the link delivered, and counts the ones it dropped as lost
    injected = injection_stats((tmp_path / "run-logs" / "emulator.log").read_text())["pose"]
    assert injected["dropped"] > 0 and injected["burst_dropped"] > 0 and injected["duplicated"] > 0
    delivered = injected["delivered"]  # what was still held back when the emulator stopped never went out
    assert summary["recorded_messages"][keys.ee_pose] == delivered  # type: ignore[index]
    in_flight = injected["received"] - injected["dropped"] - injected["burst_dropped"] + injected["duplicated"]
    assert 0 <= in_flight - delivered <= 10
    published = KeyStats.published_of(metadata(record)[RECORDED_METADATA][keys.ee_pose])
    assert published is not None and injected["received"] - 20 <= published <= injected["received"]
    print(f"emulator fault layer on the poses: {injected}; recorded {delivered}, all it delivered")


@pytest.mark.alone  # its tracking on the wall clock is this machine's: beside another test it missed 5 mm once
def test_the_loop_survives_a_faulty_relay_between_arm_and_controller(
    router: str, session: zenoh.Session, processes: Processes, tmp_path: Path
) -> None:
    """The arm in one namespace, the controller in another; the relay forwards both ways, acknowledgements
    kept, and damages both streams."""
    processes.start("emulator", hil_command("emulator", "--connect", router, "--ns", "hil/raw", "--profile", "ideal"))
    processes.start(
        "relay",
        hil_command(
            "relay", "--connect", router, "--upstream-ns", "hil/raw", "--forward-acks",
            "--inject-state", STATE_FAULTS, "--inject-commands", COMMAND_FAULTS,
        ),
    )  # fmt: skip
    wait_alive(session, Keys().alive("relay"))
    _, record = hil_up(
        tmp_path,
        "--arm", "external",
        "--router", f"tcp/127.0.0.1:{free_port()}",
        "--router-connect", router,
    )  # fmt: skip
    keys = Keys()
    faults = check_the_loop_went_on(record, keys, keys.ee_pose)  # the relay forwards no ground truth
    assert faults[("controller", "measurement_timeout")] >= 1, faults
    assert set(faults) <= {("controller", "measurement_timeout"), ("emulator", "stale_command")}, faults
    assert processes.stop("relay") == 0
    stats = injection_stats(processes.log("relay"))
    for key in (keys.ee_pose, Keys("hil/raw").command):
        assert all(stats[key][name] > 0 for name in ("dropped", "duplicated", "reordered", "delayed")), stats
        print(f"relay fault layer on {key}: {stats[key]}")
