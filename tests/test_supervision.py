"""`hil up` supervises its services as docker compose's `restart: unless-stopped` does: a service that
dies is started again after a bounded back-off and counted; one that cannot start, or keeps dying, ends
the run with one line naming it."""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from hil.bus import BusConfig, open_session, zenoh_config
from hil.commands.launch import Plan
from hil.commands.supervisor import RestartPolicy, Run
from hil.errors import HilError
from hil.keys import Keys
from hil.messages import joint_positions, pose_position, stamp_ns
from hil.recording import metadata, read_by_key
from hil.runtime import DUMP_SIGNAL
from hil.summary import tracked_path
from services.recorder.sink import RECORDED_METADATA, KeyStats
from services.trajectory.paths import circle
from tests.conftest import Processes, free_port, hil_command, pids_of, scaled, wait_alive, wait_for_port

UNREACHABLE = ["--connect", "tcp/127.0.0.1:9", "--connect-timeout", "0.2"]


def supervise_until_it_ends(run: Run, timeout_s: float = 30.0) -> tuple[list[str], str]:
    events: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            events += run.supervise()
        except HilError as exc:
            return events, str(exc)
        time.sleep(0.02)
    raise AssertionError(f"the run did not end: {events}")


def test_a_service_that_keeps_dying_is_restarted_then_given_up(tmp_path: Path) -> None:
    run = Run(Plan(), tmp_path, RestartPolicy(services=frozenset({"controller"}), backoff_s=(0.05, 0.1), limit=2))
    try:
        run.start("controller", ["controller", *UNREACHABLE])
        events, error = supervise_until_it_ends(run)
    finally:
        run.stop()
    assert run.restarts == {"controller": 2}
    assert [e.split(" ")[1] for e in events] == ["exited", "restarted"] * 2
    assert "restart in 0.05 s" in events[0] and "restart in 0.1 s" in events[2]
    assert error.startswith("controller died 3 times within 60 s, last with code 1: ")
    assert "cannot join the bus" in error
    assert (tmp_path / "controller.log").read_text().count("cannot join the bus") == 3  # one log, every life


def test_a_service_that_cannot_start_ends_the_run_at_once(tmp_path: Path) -> None:
    run = Run(Plan(), tmp_path, RestartPolicy(services=frozenset({"trajectory"})))
    try:
        run.start("trajectory", ["trajectory", "--scenario", str(tmp_path / "missing.csv"), *UNREACHABLE])
        events, error = supervise_until_it_ends(run)
    finally:
        run.stop()
    assert events == [] and run.restarts == {}
    assert error.startswith("trajectory cannot start with code 2: ") and "missing.csv" in error


@pytest.mark.parametrize("mode", ["peer", "client", "router"])
def test_a_session_tries_a_lost_router_again_at_least_every_half_second(mode: str) -> None:
    """Zenoh's default backs off to 4 s between tries: services would rejoin a restarted router seconds
    after it is back, and a recorder miss what was published meanwhile (docs/concepts/processes.md)."""
    bus = BusConfig(mode=mode, connect=("tcp/127.0.0.1:7447",), listen=("tcp/127.0.0.1:0",))
    retry = json.loads(zenoh_config(bus).get_json("connect/retry"))
    assert retry["period_max_ms"] <= 500 and retry["period_init_ms"] <= retry["period_max_ms"], retry


def test_a_service_started_ahead_joins_the_bus_only_at_its_turn(
    router: str, session: zenoh.Session, processes: Processes
) -> None:
    """How `hil up` starts its services beside the router (`--start-on-input`): each loads and checks
    everything, then opens its session only once a line comes on stdin; one whose launcher goes first
    ends with 0, and a bad configuration is refused before the turn."""
    argv = hil_command("trajectory", "--connect", router, "--start-on-input")
    held = processes.start("held", argv, stdin=subprocess.PIPE)
    time.sleep(1.0)
    alive = Keys().alive("trajectory")
    assert held.poll() is None and not any(r.ok for r in session.liveliness().get(alive, timeout=0.5))
    assert held.stdin is not None
    held.stdin.write(b"\n")
    held.stdin.close()
    wait_alive(session, alive)
    dropped = processes.start("dropped", [*argv, "--ns", "hil/other"], stdin=subprocess.PIPE)
    assert dropped.stdin is not None
    dropped.stdin.close()
    assert dropped.wait(scaled(30)) == 0, processes.log("dropped")
    bad = processes.start("bad", [*argv, "--scenario", "missing.csv"], stdin=subprocess.PIPE)
    assert bad.wait(scaled(30)) == 2
    assert processes.log("bad").startswith("ERROR: ") and "missing.csv" in processes.log("bad")


@pytest.mark.alone  # what a recorder misses at a kill, and the pauses in what it receives, are this machine's
@pytest.mark.parametrize(
    "victims, standby",
    [
        pytest.param(("controller", "trajectory", "router", "emulator"), False, id="every-service-but-the-recorder"),
        pytest.param(("recorder",), False, id="recorder"),
        pytest.param(("recorder",), True, id="recorder-with-standby"),
        pytest.param(("controller+emulator",), False, id="container-controller+emulator"),
    ],
)
def test_services_killed_mid_run_are_restarted_and_the_run_goes_on(
    tmp_path: Path, victims: tuple[str, ...], standby: bool
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    record, summary_path = tmp_path / "run.mcap", tmp_path / "run.json"
    # the kills 2 s apart from the first step on, and 14 s of the run after the last: a restart, from kill
    # to tracking again, took about 2 s on a quick machine and up to 7 s on a machine three times slower,
    # where the first step also comes later
    duration_s = 14 + 2 * len(victims)
    argv = ["up", "--profile", "ideal", "--scenario", "circle", "--duration", str(duration_s)]
    argv += ["--recorder-standby"] if standby else []
    argv += [a for v in victims if "+" in v for a in ("--compose", v)]  # a container, killed as one
    killed = {name for victim in victims for name in victim.split("+")}
    argv += ["--record", str(record), "--summary-json", str(summary_path), "--router", endpoint]
    up = subprocess.Popen(
        hil_command(*argv), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    try:
        assert up.stdout is not None
        for line in up.stdout:  # the run is under way
            if "steps" in line:
                break
        for victim in victims:
            time.sleep(2.0)
            (pid,) = [p for p in pids_of(victim, endpoint) if p not in pids_of("--standby", endpoint) and p != up.pid]
            os.kill(pid, signal.SIGKILL)
        output = up.communicate(timeout=scaled(60))[0]
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
    assert up.returncode == 0, output
    for victim in victims:
        assert f"hil up: {victim} exited with code -9" in output
        took_over = "its standby took over, into run.1.mcap" if standby else f"hil up: {victim} restarted (1 so far)"
        assert took_over in output, output
    summary = json.loads(summary_path.read_text())
    assert summary["restarts"] == dict.fromkeys(killed, 1)
    analysed = subprocess.run(
        hil_command("analyze", str(record), "--out", str(tmp_path / "analysis"), "--no-figures"),
        capture_output=True, text=True, timeout=scaled(120), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert analysed.returncode == 0, analysed.stderr
    publishing = {name: n for name, n in summary["restarts"].items() if name != "router"}  # it publishes nothing
    assert json.loads((tmp_path / "analysis" / "run.json").read_text())["restarts"] == publishing
    keys = Keys()
    counts = metadata(record)[RECORDED_METADATA]
    for victim, key in (("controller", keys.command), ("trajectory", keys.reference_pose), ("emulator", keys.joints)):
        assert ("restarts=1" in counts[key]) == (victim in killed), (victim, counts[key])
    lost = {k: n - summary["recorded_messages"].get(k, 0) for k in counts if (n := KeyStats.published_of(counts[k]))}
    print(f"killed {'+'.join(victims)}{' (standby)' if standby else ''}: lost per key {lost}")
    if "recorder" in killed:  # its two lives' files, the first cut short, joined into the recording
        assert (tmp_path / "run.0.mcap").is_file() and (tmp_path / "run.1.mcap").is_file()
        assert "recorder restarted: run.0.mcap, run.1.mcap joined into run.mcap" in output
        published = KeyStats.published_of(counts[keys.joints])
        recorded = summary["recorded_messages"][keys.joints]
        assert published is not None
        print(f"recorder killed: {published - recorded} of {published} joint states lost")
        # a standby holds the last 5 s: nothing lost; without one, the chunk in memory and the restart's
        # time, however long they were on this machine: one outage, and nothing else. In its first second
        # the new recorder may miss a few more samples, most likely while Zenoh moves its route from the
        # router to a direct link (7 once, beside a CPU-bound process); never any later
        if standby:
            assert published == recorded
        else:
            missing = _missing_runs(record, keys.joints)
            assert sum(end - first for first, end in missing) == published - recorded, missing
            back = missing[0][1]  # the first sample the restarted recorder received
            assert all(first - back < 1000 for first, _ in missing[1:]), f"lost after the restart: {missing}"
    recorded_path = read_by_key(record, [keys.reference_pose, keys.truth_ee_pose, keys.joints])
    if "emulator" in killed:  # the restarted emulator held the arm where it was, from its state file
        joints = recorded_path[keys.joints]
        t = np.array([m.log_time_ns for m in joints]) * 1e-9
        outage = int(np.argmax(np.diff(t)))  # the longest pause: a busy machine may have made others
        assert t[outage + 1] - t[outage] > 0.3, "no outage in the joint states"
        names = [f"iiwa_joint_{i}" for i in range(1, 8)]
        q = np.array([joint_positions(m.msg, names) for m in joints])
        # its first joint state is one the killed emulator published shortly before it died (the file is
        # rewritten every 20 ms; on a busy machine the last write may be older): the arm never jumped
        # to a place it had not been
        recent = np.flatnonzero(t[: outage + 1] > t[outage] - 1.0)
        gaps = np.max(np.abs(q[recent] - q[outage + 1]), axis=1)
        assert float(np.min(gaps)) < 1e-9, f"restarted {np.min(gaps):.3g} rad from where the arm was"
        held = recent[int(np.argmin(gaps))]
        jump = float(np.max(np.abs(q[outage + 1] - q[outage])))
        print(
            f"emulator killed: down {t[outage + 1] - t[outage]:.2f} s; restarted at the state of "
            f"{(t[outage] - t[held]) * 1e3:.0f} ms before its end, {jump:.2g} rad from its last"
        )
    # the restarted trajectory resumed the path where it was: every reference, before and after, is on
    # the circle where the path is at its stamp, for one start of the path (a trajectory started over
    # would move it by the seconds of its restart)
    path = circle()
    starts = []
    for m in recorded_path[keys.reference_pose]:
        x = pose_position(m.msg) - path.centre
        path_time = math.atan2(float(x @ path.v), float(x @ path.u)) / (2 * math.pi) * path.period_s
        starts.append(stamp_ns(m.msg) * 1e-9 - path_time)
    moved = [(t - starts[0] + path.period_s / 2) % path.period_s - path.period_s / 2 for t in starts]
    assert max(moved) - min(moved) < 0.001, f"the path's start moved by {max(moved) - min(moved):.3f} s"
    # and the restarted controller tracked it again: the error of the last 2 s, by its median (one stall
    # of this machine's scheduler makes a spike, not a loss of track), is back under 10 mm
    tracked = tracked_path(recorded_path, keys.reference_pose, keys.truth_ee_pose)
    assert tracked is not None and tracked.duration_s > duration_s - 2.0
    last = tracked.error[tracked.t_s > tracked.duration_s - 2.0]
    print(
        f"killed {'+'.join(victims)}: error in the last 2 s, median {1e3 * float(np.median(last)):.2f} mm, "
        f"max {1e3 * float(np.max(last)):.2f} mm"
    )
    assert float(np.median(last)) < 0.01


def _missing_runs(record: Path, key: str) -> list[tuple[int, int]]:
    """[first, end) of each run of sequence numbers missing between the first and the last recorded on `key`."""
    with open(record, "rb") as f:
        seqs = sorted({m.sequence for _, _, m in make_reader(f).iter_messages(topics=["/" + key])})
    return [(a + 1, b) for a, b in itertools.pairwise(seqs) if b > a + 1]


def test_every_service_exits_within_a_second_of_sigterm(tmp_path: Path) -> None:
    run = Run(Plan(), tmp_path)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    bus = ["--connect", endpoint]
    keys = Keys()
    try:
        run.start("router", ["router", "--listen", endpoint])
        wait_for_port(port)
        with open_session(BusConfig(connect=(endpoint,))) as session:
            steps = session.declare_subscriber(keys.status, zenoh.handlers.RingChannel(1))
            for name, argv in {
                "recorder": ["recorder", *bus, "--out", str(tmp_path / "run.mcap")],
                "emulator": ["emulator", *bus],
                "controller": ["controller", *bus],
                "trajectory": ["trajectory", *bus],
            }.items():
                run.start(name, argv)  # they start side by side, and each waits for what it needs
            for name in ("recorder", "emulator", "controller", "trajectory"):
                wait_alive(session, keys.alive(name))
            deadline = time.monotonic() + scaled(30)
            while steps.try_recv() is None:  # every loop running: the controller steps, the recorder writes
                assert time.monotonic() < deadline, "the controller made no step"
                time.sleep(0.05)
        for child in run.children.values():  # asked where it is, each writes its threads' stacks and goes on
            os.killpg(child.process.pid, DUMP_SIGNAL)
        for child in run.children.values():
            deadline = time.monotonic() + scaled(10)
            while "(most recent call first)" not in child.log_path.read_text(errors="replace"):
                assert time.monotonic() < deadline, child.name
                time.sleep(0.05)
        for name in ("trajectory", "controller", "emulator", "recorder", "router"):
            process = run.children[name].process
            assert process.poll() is None, f"{name} died: {run.children[name].last_log_line()}"
            sent = time.monotonic()
            os.killpg(process.pid, signal.SIGTERM)
            assert process.wait(5) == 0, run.children[name].last_log_line()
            took = time.monotonic() - sent
            assert took < 1.0, name
            print(f"SIGTERM: {name} exited with code 0 in {took * 1e3:.0f} ms")
    finally:
        run.stop()
    assert metadata(tmp_path / "run.mcap")[RECORDED_METADATA]  # finalized on SIGTERM


def test_a_stop_signal_arriving_while_the_stop_event_is_locked_still_stops() -> None:
    """A signal handler runs on the main thread between two bytecodes, possibly inside `Event.wait` while
    that holds the event's lock: setting the event there would deadlock the process forever."""
    script = (
        "import os, signal\n"
        "from hil.runtime import stop_on_signals\n"
        "stop = stop_on_signals()\n"
        "with stop._cond:  # what Event.wait holds between its bytecodes\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    sum(range(100_000))  # the Python handler runs in here\n"
        "print('stopped' if stop.wait(5.0) else 'not stopped')\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=scaled(10), stdin=subprocess.DEVNULL
    )
    assert result.returncode == 0 and result.stdout.strip() == "stopped", result.stdout + result.stderr
