"""`hil conformance` against the emulator in every profile, against the ROS 2 relay, and against endpoints
that break the contract; and the emulator swapped out for the relay under `hil up --arm external`."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import zenoh

from hil.keys import Keys
from services.arm_emulator.profile import PROFILES
from tests.conftest import Processes, free_port, hil_command, scaled, wait_alive

NO_VELOCITY_LIMITS = Path(__file__).parent / "data" / "no_velocity_limits.toml"


def conformance(router: str, tmp_path: Path, *args: str) -> tuple[int, dict[str, dict[str, Any]], str]:
    report = tmp_path / "conformance.json"
    result = subprocess.run(
        hil_command("conformance", "--connect", router, "--sensor-rate", "1000", "--json", str(report), *args),
        capture_output=True,
        text=True,
        timeout=scaled(60),
        stdin=subprocess.DEVNULL,
    )
    checks = {c["rule"]: c for c in json.loads(report.read_text())} if report.exists() else {}
    return result.returncode, checks, result.stdout + result.stderr


def failed(checks: dict[str, dict[str, Any]]) -> set[str]:
    return {rule for rule, c in checks.items() if c["status"] == "FAIL"}


def late(checks: dict[str, dict[str, Any]]) -> set[str]:
    """The rules a machine too busy to run the arm (the emulator, or the breaker) as configured fails,
    once the arm has said so itself (rule realtime): its rate is then this machine's. Nothing, when it
    kept real time."""
    return {"realtime"} | ({"state_rates"} & failed(checks)) if "realtime" in failed(checks) else set()


@pytest.mark.alone
@pytest.mark.parametrize("name", ["ideal", "default", "harsh"])
def test_the_emulator_conforms_and_measures_as_its_profile_says(
    name: str, router: str, session: zenoh.Session, processes: Processes, tmp_path: Path
) -> None:
    processes.start("emulator", hil_command("emulator", "--connect", router, "--profile", name))
    wait_alive(session, Keys().alive("emulator"))
    # the ideal profile is the paper's kinematic simulation: motion is instant by definition
    skip = ["--skip", "velocity_limits"] if name == "ideal" else []
    code, checks, output = conformance(router, tmp_path, *skip)
    profile = PROFILES[name]
    if late(checks):
        # this machine could not run the emulator as configured, and conformance says so: the rate and
        # latency it measured are then this machine's, not the profile's, and are not compared
        assert code == 1 and failed(checks) == late(checks), output
        pytest.skip(f"the emulator did not keep real time here: {checks['realtime']['measured']}")
    assert code == 0, output
    assert checks["realtime"]["status"] == "PASS", output  # the emulator reports its timing
    noise = checks["noise"]["figures"]
    latency_ms = checks["follows_commands"]["figures"]["actuation_latency_ms"]
    offset = checks["calibration"]["figures"]["offset_m"]
    if profile.sensor.noise_position_m == 0:
        assert noise["position_m"] < 1e-9 and noise["orientation_deg"] < 1e-9
        assert latency_ms < 0.5
    else:
        assert noise["position_m"] == pytest.approx(profile.sensor.noise_position_m, rel=0.2)
        assert noise["orientation_deg"] == pytest.approx(profile.sensor.noise_orientation_deg, rel=0.2)
        # within 20%, or 0.3 ms: the bus's one-way delay subtracted from it is half a measured round trip,
        # which scheduling on this 2-core machine moves by a few tenths of a millisecond
        assert latency_ms == pytest.approx(profile.actuation.latency_s * 1e3, rel=0.2, abs=0.3)
        assert checks["velocity_limits"]["figures"]["max_speed_ratio"] <= 1.05
    if any(profile.calibration.link_offsets_m):
        assert offset > 0.002  # calibration error: nominal and true kinematics disagree by millimetres
    else:
        assert offset < 1e-4


def start_relay_in_front_of_an_emulator(processes: Processes, router: str, *emulator_args: str) -> None:
    processes.start("emulator", hil_command("emulator", "--connect", router, *emulator_args))
    processes.start("relay", hil_command("relay", "--connect", router, "--keys", "ros2"))


def test_the_ros2_relay_conforms_without_acknowledgements(
    router: str, session: zenoh.Session, processes: Processes, tmp_path: Path
) -> None:
    start_relay_in_front_of_an_emulator(processes, router, "--profile", "default")
    wait_alive(session, Keys().alive("relay"))
    code, checks, output = conformance(router, tmp_path, "--keys", "ros2", "--match", "settle")
    assert code == (1 if late(checks) else 0) and failed(checks) == late(checks), output
    assert checks["acknowledges"]["status"] == "SKIP"
    code, checks, output = conformance(router, tmp_path, "--keys", "ros2")
    assert code == 1 and failed(checks) == {"acknowledges"} | late(checks), output  # a ROS 2 arm cannot acknowledge


def test_the_emulator_on_the_ros2_wire_conforms_without_acknowledgements(
    router: str, session: zenoh.Session, processes: Processes, tmp_path: Path
) -> None:
    """What a ROS 2 driver is checked with before it stands in for the emulator: the same rules, on
    rmw_zenoh's keys and attachment."""
    processes.start("emulator", hil_command("emulator", "--connect", router, "--wire", "rmw_zenoh"))
    wait_alive(session, Keys().alive("emulator"))
    code, checks, output = conformance(router, tmp_path, "--wire", "rmw_zenoh", "--match", "settle")
    assert code == (1 if late(checks) else 0) and failed(checks) == late(checks), output
    assert checks["acknowledges"]["status"] == "SKIP"
    assert checks["bad_commands"]["status"] == "PASS"


@pytest.mark.parametrize(
    "breaker_args, broken",
    [(["--ignore-limits"], "position_limits"), (["--rate", "50"], "state_rates")],
)
def test_an_endpoint_that_breaks_the_contract_fails_naming_the_rule(
    breaker_args: list[str], broken: str, router: str, processes: Processes, tmp_path: Path
) -> None:
    processes.start("breaker", [sys.executable, "-m", "tests.contract_breaker", "--connect", router, *breaker_args])
    code, checks, output = conformance(router, tmp_path, "--skip", "velocity_limits")  # it teleports
    assert code == 1
    assert failed(checks) == {broken} | late(checks), output
    (verdict,) = [ln for ln in output.splitlines() if ln.startswith("conformance: FAIL (")]
    assert broken in verdict.removeprefix("conformance: FAIL (").rstrip(")").split(", "), verdict


def test_commands_that_come_past_the_arms_expiry_are_sent_again_and_say_the_run_was_late(
    router: str, session: zenoh.Session, processes: Processes, tmp_path: Path
) -> None:
    """An arm that refuses every command older than 0.1 ms: what a busy machine does to one whose expiry
    is 50 ms. Conformance sends each refused command again and puts it down to real time, not to the
    arm."""
    config = tmp_path / "expiry.toml"
    config.write_text("[actuation]\ncommand_expiry_s = 0.0001\n")
    processes.start(
        "emulator", hil_command("emulator", "--connect", router, "--profile", "ideal", "--config", str(config))
    )
    wait_alive(session, Keys().alive("emulator"))
    code, checks, output = conformance(router, tmp_path, "--skip", "velocity_limits")
    assert code == 1, output
    assert checks["realtime"]["status"] == "FAIL", output
    late = re.search(
        r"(\d+) commands? came past the arm's expiry \(refused, sent again\)", checks["realtime"]["measured"]
    )
    assert late is not None and int(late[1]) >= 1, output
    assert checks["stale_command"]["status"] == "PASS", output  # the one meant to be stale is told apart


def test_hil_up_tracks_the_rectangle_through_the_relay_as_an_external_arm(
    router: str, session: zenoh.Session, processes: Processes, tmp_path: Path
) -> None:
    """The arm behind its own router, as a ROS 2 bridge would be; hil up's router connects to it."""
    start_relay_in_front_of_an_emulator(processes, router, "--config", str(NO_VELOCITY_LIMITS))
    wait_alive(session, Keys().alive("relay"))
    port = free_port()
    summary_path = tmp_path / "external.json"
    result = subprocess.run(
        hil_command(
            "up",
            "--arm",
            "external",
            "--keys",
            "ros2",
            "--match",
            "settle",
            "--scenario",
            "rectangle",
            "--duration",
            "15",
            "--router",
            f"tcp/127.0.0.1:{port}",
            "--router-connect",
            router,
            "--record",
            str(tmp_path / "external.mcap"),
            "--summary-json",
            str(summary_path),
        ),
        capture_output=True,
        text=True,
        timeout=scaled(90),
        stdin=subprocess.DEVNULL,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    summary = json.loads(summary_path.read_text())
    assert summary["rms_error_m"] < 0.045, summary  # the paper's bound after convergence, g < 2e-3
    assert summary["error_key"] == "hil/iiwa14/truth/ee_pose"
    # counted against the run itself, not against this machine's speed: a command per arm motion, and
    # every pose the emulator published forwarded by the relay (the two streams start and end together)
    counts = summary["recorded_messages"]
    assert counts["joint_command"] >= summary["iterations"] > 0
    forwarded, published = counts["vrpn_mocap/iiwa_ee/pose"], counts["hil/iiwa14/state/ee_pose"]
    assert published > 0 and abs(forwarded - published) <= 0.01 * published, (forwarded, published)
    assert "LOST" not in result.stdout
