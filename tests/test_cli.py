"""Bad arguments and unreachable endpoints: one ERROR line, a non-zero exit, no traceback."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from tests.conftest import free_port, hil_command


def run_hil(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(hil_command(*args), capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def assert_one_error_line(result: subprocess.CompletedProcess[str], *fragments: str) -> None:
    assert result.returncode != 0
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("ERROR:")]
    assert len(errors) == 1, result.stderr
    assert "Traceback" not in result.stderr
    for fragment in fragments:
        assert fragment in errors[0], errors[0]


@pytest.mark.parametrize(
    "args, fragments",
    [
        (["bogus"], ["invalid choice"]),
        (["up", "--duration", "soon"], ["--duration"]),
        (["up", "--duration", "-1"], ["duration"]),
        (["up", "--scenario", "triangle"], ["scenario"]),
        (["emulator", "--profile", "gentle"], ["profile"]),
        (["up", "--profile", "gentle"], ["profile"]),
        (["up", "--require-realtime", "--inject-state", "drop=0.1"], ["require-realtime", "inject"]),
        (["controller", "--match", "guess"], ["--match"]),
        (["emulator", "--keys", "missing.toml"], ["keys"]),
        (["conformance", "--skip", "everything"], ["skip"]),
        (["controller", "--c1", "0"], ["c1"]),
        (["trajectory", "--rate", "nan"], ["rate"]),
        (["trajectory", "--connect", "bogus"], ["endpoint"]),
        (["recorder", "--out", "run.txt"], ["out", ".mcap"]),
        (["recorder", "--out", "x.mcap", "--meta", "novalue"], ["meta"]),
        (["controller", "--ns", "hil/*"], ["ns"]),
        (["emulator", "--inject-state", "drop=2"], ["inject_state.drop"]),
        (["relay", "--inject-commands", "lose=0.1"], ["inject_commands"]),
        (["up", "--inject-state", "delay_max_s=-1"], ["inject_state.delay_max_s"]),
        (["controller", "--tls", "/nonexistent", "--mode", "client", "--connect", "tls/127.0.0.1:7447"], ["ca.pem"]),
        (["controller", "--tls", "/nonexistent", "--mode", "client"], ["endpoint", "tls/"]),
        (["controller", "--tls", "/nonexistent"], ["mode", "client"]),
        (["up", "--tls", "/nonexistent", "--router", "tls/127.0.0.1:7447"], ["tls"]),
        (["certs", "/tmp/x", "--days", "0"], ["days"]),
        (["recorder", "--out", "x.mcap", "--standby", "--standby-window", "0"], ["standby_window"]),
        (["up", "--clock", "sim", "--recorder-standby"], ["clock"]),
        (["clock", "--participants", ",", "--duration", "1"], ["participants"]),
        (["clock", "--participants", "a,b", "--observers", "b"], ["observers"]),
        (["emulator", "--clock", "sundial"], ["--clock"]),
        (["experiment", "--out", "matrix", "--jobs", "2"], ["jobs", "--clock sim"]),
        (["experiment", "--out", "matrix", "--clock", "sim", "--jobs", "0"], ["jobs"]),
    ],
)
def test_bad_arguments_give_one_error_line(args: list[str], fragments: list[str]) -> None:
    result = run_hil(*args)
    assert result.returncode == 2
    assert_one_error_line(result, *fragments)


def test_a_bad_profile_file_names_the_field(tmp_path: Path) -> None:
    path = tmp_path / "lab.toml"
    path.write_text("[sensor]\nrate_hz = -5\n")
    result = run_hil("emulator", "--config", str(path))
    assert result.returncode == 2
    assert_one_error_line(result, "sensor.rate_hz")


def test_a_bad_waypoint_file_names_its_line(tmp_path: Path) -> None:
    path = tmp_path / "path.csv"
    path.write_text("t,x,y,z\n0,0,0.5,0.5\n0,0,0.5,0.6\n")
    assert_one_error_line(run_hil("trajectory", "--scenario", str(path)), "path.csv:3", "increase")


def test_an_unreachable_router_gives_one_error_line() -> None:
    result = run_hil("emulator", "--connect", f"tcp/127.0.0.1:{free_port()}", "--connect-timeout", "0.5")
    assert result.returncode == 1
    assert_one_error_line(result, "cannot join the bus", "Unable to connect")


def test_the_recorder_refuses_to_overwrite(tmp_path: Path) -> None:
    existing = tmp_path / "keep.mcap"
    existing.write_bytes(b"precious")
    result = run_hil("recorder", "--out", str(existing), "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert_one_error_line(result, "exists", "--force")
    assert existing.read_bytes() == b"precious"
