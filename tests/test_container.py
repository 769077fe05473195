"""Components composed into containers (`hil container`, `hil up --compose`): the same bus seen from
outside, to the byte, and a container supervised and failing as one process does."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest

from hil.bus import BusConfig
from hil.clock import VirtualClock, WallClock
from hil.commands.cli import build_parser
from hil.commands.launch import Plan, service_parts
from hil.container import choose_clock, members_of, parse_members, prefixed
from hil.lockstep import LockstepClock
from hil.recording import message_counts
from tests.conftest import Processes, assert_no_process_left, free_port, hil_command, scaled, wait_for_port
from tests.test_simtime import messages


@pytest.mark.parametrize(
    "plan",
    [Plan(), Plan(replay="/data/run.mcap", profile_config="/p.toml", lead_s=0.01, match="settle", duration_s=5.0)],
    ids=["default", "replay"],
)
def test_a_components_flags_in_a_container_are_the_flags_it_takes_alone(plan: Plan) -> None:
    """For every service `hil up` runs, its own flags prefixed (`hil.container.prefixed`) and parsed
    back by the container give the very arguments `hil SERVICE` parses from them."""
    for service in ("trajectory", "emulator", "controller", "recorder", "clock"):
        command, bus, own = service_parts(service, plan)
        alone = vars(build_parser(command).parse_args([command, *bus, *own]))
        shared, parsed = parse_members([command], prefixed(command, own))
        assert shared == []
        assert {k: v for k, v in alone.items() if k in vars(parsed[command])} == vars(parsed[command]), service


def recorded(record: Path) -> dict[str, list[tuple[int, int, int, bytes]]]:
    """Every message of a recording, per topic: log time, publish time, sequence number and payload."""
    return {k: [(m.log_time, m.publish_time, m.sequence, m.data) for m in v] for k, v in messages(record).items()}


def up_in_virtual_time(record: Path, *extra: str) -> None:
    argv = ["up", "--clock", "sim", "--duration", "3", "--seed", "3", "--scenario", "circle", "--profile", "default"]
    result = subprocess.run(
        hil_command(*argv, "--record", str(record), "--router", f"tcp/127.0.0.1:{free_port()}", *extra),
        capture_output=True, text=True, timeout=scaled(120), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.parametrize("wire", ["hil", "rmw_zenoh"])
def test_composed_and_separate_runs_in_virtual_time_are_the_same_to_the_byte(tmp_path: Path, wire: str) -> None:
    """Every service in one container; and the controller and the arm alone in one (what `hil experiment`
    composes for one run at a time), the recorder receiving their traffic from another process: both
    record what the separate processes publish, every key, every byte, every log time and sequence
    number, on either wire."""
    up_in_virtual_time(tmp_path / "separate.mcap", "--wire", wire)
    up_in_virtual_time(tmp_path / "all.mcap", "--compose", "all", "--wire", wire)
    up_in_virtual_time(tmp_path / "apart.mcap", "--compose", "controller+emulator", "--wire", wire)
    separate = recorded(tmp_path / "separate.mcap")
    assert sum(len(v) for v in separate.values()) > 10_000
    assert recorded(tmp_path / "all.mcap") == separate
    assert recorded(tmp_path / "apart.mcap") == separate
    logs = {p.name for p in (tmp_path / "all-logs").iterdir()}
    assert logs == {"router.log", "trajectory+emulator+controller+recorder+clock.log"}  # one process, one log


@pytest.mark.parametrize(
    "argv, error",
    [
        (["container", "emulator+arm"], "unknown component 'arm' in 'emulator+arm'; the components are trajectory, "),
        (["container", "emulator+controller+emulator"], "emulator named twice in 'emulator+controller+emulator'"),
        (["container", "emulator+"], "an empty name in 'emulator+'"),
        (["container", "emulator+controller", "--recorder.out", "x.mcap"], "'recorder' is a component not in"),
        (["container", "emulator+controller", "--emulator.profile", "soft"], "component emulator: profile: must be"),
        (["container", "emulator+controller", "--emulator.bogus", "1"], "emulator: unrecognized arguments: --bogus"),
        (["up", "--compose", "controller+arm"], "'arm' in 'controller+arm' is not a service; the services are "),
        (["up", "--compose", "controller+emulator,emulator+recorder"], "emulator in two groups"),
        (["up", "--compose", "controller", "--compose", "all"], "controller in two groups"),
        (["up", "--compose", "controller+controller"], "controller named twice"),
        (["up", "--compose", "controller+clock"], "'clock' in 'controller+clock' is not a service of this run"),
        (["up", "--arm", "external", "--compose", "emulator"], "'emulator' in 'emulator' is not a service of this"),
        (["up", "--recorder-standby", "--compose", "all"], "a standby stands in for a recorder of its own"),
    ],
)
def test_a_bad_composition_is_one_error_line_and_starts_nothing(tmp_path: Path, argv: list[str], error: str) -> None:
    port = free_port()
    where = ["--record", str(tmp_path / "run.mcap"), "--router", f"tcp/127.0.0.1:{port}"] if argv[0] == "up" else []
    result = subprocess.run(
        hil_command(*argv, *where), capture_output=True, text=True, timeout=scaled(60), cwd=tmp_path
    )
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ERROR: ") and error in lines[0], result.stderr
    assert not list(tmp_path.iterdir())  # no recording, no logs
    assert_no_process_left(str(port))


def test_a_container_runs_its_nodes_on_the_clock_its_place_in_the_run_calls_for() -> None:
    """One executor, whatever the clock: the wall clock; virtual time in the process when it holds the
    owner of time and every service it waits for; else virtual time with the other processes, in which
    this one is named by its components."""
    names = ("trajectory", "emulator", "controller", "recorder", "clock")

    def clock_of(clock: str, held: tuple[str, ...]) -> object:
        _, parsed = parse_members(
            held, prefixed("recorder", ["--out", "/tmp/never.mcap"]) if "recorder" in held else []
        )
        return choose_clock(members_of(held, parsed, BusConfig(clock=clock)), BusConfig(clock=clock), None)  # type: ignore[arg-type]

    assert isinstance(clock_of("real", names[:3]), WallClock)
    assert isinstance(clock_of("sim", names), VirtualClock)
    apart = clock_of("sim", ("emulator", "controller"))
    assert isinstance(apart, LockstepClock) and apart.label == "emulator+controller" and apart.coordinator is None
    owner = clock_of("sim", ("trajectory", "clock"))
    assert isinstance(owner, LockstepClock) and owner.coordinator is not None
    assert set(owner.coordinator.services) == {"trajectory", "emulator", "controller"}  # the default participants


@pytest.mark.parametrize(
    "spec", ["emulator+recorder", "controller+emulator+recorder", "trajectory+controller+emulator+recorder"]
)
def test_a_component_that_fails_stops_its_container_named_and_the_recorder_finalises(
    tmp_path: Path, processes: Processes, spec: str
) -> None:
    """The emulator loses its state file's folder mid-run: the container stops with one line naming it,
    and the recorder beside it closes a recording that holds what it received. All of them are nodes of
    one executor, on one thread: what the emulator raises there is still its own."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    processes.start("router", hil_command("router", "--listen", endpoint))
    wait_for_port(port)
    state = tmp_path / "state" / "arm.json"
    state.parent.mkdir()
    record = tmp_path / "run.mcap"
    container = processes.start(
        "container",
        hil_command(
            "container", spec, "--connect", endpoint,
            "--emulator.state-file", str(state), "--recorder.out", str(record),
        ),
    )  # fmt: skip
    deadline = time.monotonic() + scaled(30.0)
    while not state.exists() and time.monotonic() < deadline and container.poll() is None:
        time.sleep(0.05)
    assert state.exists(), processes.log("container")
    time.sleep(0.5)  # a few hundred states recorded
    while state.parent.exists() and time.monotonic() < deadline:  # it may write its next state meanwhile
        shutil.rmtree(state.parent, ignore_errors=True)
    assert not state.parent.exists()
    assert container.wait(scaled(30)) == 1, processes.log("container")
    errors = [ln for ln in processes.log("container").splitlines() if ln.startswith("ERROR")]
    assert len(errors) == 1 and errors[0].startswith("ERROR: component emulator: FileNotFoundError: "), errors
    assert message_counts(record)["hil/iiwa14/state/joints"] > 100  # finalised: its summary and index read back
