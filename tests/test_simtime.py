"""Virtual time: the clock owner's schedule (pure), and whole runs in lockstep over Zenoh: as fast as the
bus allows, and the same messages, to the byte, for the same seed."""

from __future__ import annotations

import itertools
import json
import subprocess
import time
from collections import defaultdict
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Message

from hil.bus import BusConfig, open_session
from hil.errors import HilError
from hil.simtime import SIM_EPOCH_NS, Grant, Ready, Schedule, Turn
from tests.conftest import free_port, hil_command, scaled

T0 = SIM_EPOCH_NS


def ready(round_: int, name: str, published: dict[str, int], next_ns: int | None) -> Ready:
    return Ready(round_, name, published, next_ns)


def test_time_jumps_to_the_earliest_due_and_stays_for_a_reaction_asked_for() -> None:
    s = Schedule(frozenset({"a", "b"}), T0)
    assert s.first({}) == Grant(0, T0, {})
    assert s.on_ready(ready(0, "a", {"k": 1}, None), {}) is None  # b not ready yet
    g = s.on_ready(ready(0, "b", {}, T0 + 500), {})
    assert g == Grant(1, T0 + 500, {"k": 1})  # the earliest due; what a published travels with it
    s.on_ready(ready(1, "a", {"k": 2}, T0 + 500), {})  # a published and asks to be reacted to at once
    g = s.on_ready(ready(1, "b", {}, T0 + 900), {})
    assert g == Grant(2, T0 + 500, {"k": 2})  # the same instant again
    s.on_ready(ready(2, "a", {"k": 2}, T0 + 500), {})  # asks again, but published nothing new
    g = s.on_ready(ready(2, "b", {}, T0 + 900), {})
    assert g == Grant(3, T0 + 501, {"k": 2})  # a time already granted, with nothing new: the next instant
    s.on_ready(ready(3, "a", {"k": 2}, None), {})
    g = s.on_ready(ready(3, "b", {}, None), {})
    assert g is not None and g.t_ns == T0 + 501 + s.idle_step_ns  # no one has work: time still passes


def test_reports_of_another_round_or_a_stranger_are_ignored_and_time_ends() -> None:
    s = Schedule(frozenset({"a"}), T0, until_ns=T0 + 1000)
    assert s.on_ready(ready(3, "a", {}, T0 + 10), {}) is None
    assert s.on_ready(ready(0, "z", {}, T0 + 10), {}) is None
    assert s.on_ready(ready(0, "a", {}, T0 + 10), {}) == Grant(1, T0 + 10, {})
    assert s.on_ready(ready(1, "a", {}, T0 + 5), {}) == Grant(2, T0 + 11, {})  # a time already granted: next ns
    g = s.on_ready(ready(2, "a", {}, T0 + 5000), {})
    assert g == Grant(3, T0 + 1000, {})  # past the end: the time up to it is still run
    g = s.on_ready(ready(3, "a", {}, T0 + 5000), {})
    assert g is not None and g.end and g.t_ns == T0 + 1000


def test_participants_that_keep_reacting_at_one_instant_are_stopped() -> None:
    s = Schedule(frozenset({"a"}), T0)
    with pytest.raises(HilError, match="stuck"):
        for n in range(20_000):
            s.on_ready(ready(n, "a", {"k": n + 1}, T0), {})


def test_grants_and_reports_round_trip_their_encoding() -> None:
    g = Grant(7, T0 + 3, {"hil/iiwa14/state/joints": 12}, end=True)
    assert Grant.decode(g.encode()) == g
    r = Ready(7, "emulator", {"k": 1}, None)
    assert Ready.decode(r.encode()) == r
    for published in ({"k": 3}, {}, {"hil/iiwa14/state/joints": 2**40, "hil/iiwa14/state/ee_pose": 0}):
        t = Turn(7, T0 + 5, published, until_ns=T0 + 9, on_ack=False)
        assert Turn.decode(t.encode()) == t
        assert Turn.decode(t.encode()).published == published  # twice: the second from the keys seen
    with pytest.raises(ValueError):
        Turn.decode(Turn(7, T0, {"a": 1, "b": 2}).encode()[:-3])


def sim_run(tmp_path: Path, name: str, seed: int, duration_s: float, *args: str) -> tuple[dict[str, object], Path]:
    record, summary = tmp_path / f"{name}.mcap", tmp_path / f"{name}.json"
    result = subprocess.run(
        hil_command(
            "up", "--clock", "sim", "--seed", str(seed), "--duration", f"{duration_s:g}", "--record", str(record),
            "--summary-json", str(summary), "--router", f"tcp/127.0.0.1:{free_port()}", *args,
        ),
        capture_output=True, text=True, timeout=scaled(300), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    print(result.stdout.splitlines()[-1] if result.stdout else "")
    return json.loads(summary.read_text()), record


def messages(record: Path) -> dict[str, list[Message]]:
    by_topic: dict[str, list[Message]] = defaultdict(list)
    with open(record, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            by_topic[channel.topic].append(message)
    return dict(by_topic)


def payloads(record: Path) -> dict[str, list[bytes]]:
    return {topic: [m.data for m in recorded] for topic, recorded in messages(record).items()}


def sequences(record: Path) -> dict[str, list[int]]:
    """The publishers' sequence numbers recorded, per topic (0 throughout for a publisher that counts none)."""
    return {topic: [m.sequence for m in recorded] for topic, recorded in messages(record).items()}


def command_gaps_ms(record: Path) -> list[float]:
    """Virtual time between consecutive commands, from their log times (when they were published)."""
    with open(record, "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages(topics=["/hil/iiwa14/command/joint_position"])]
    return [(b - a) * 1e-6 for a, b in itertools.pairwise(times)]


def test_two_runs_with_one_seed_give_the_same_messages_and_another_seed_does_not(tmp_path: Path) -> None:
    a, rec_a = sim_run(tmp_path, "a", 7, 4.0)
    b, rec_b = sim_run(tmp_path, "b", 7, 4.0)
    c, rec_c = sim_run(tmp_path, "c", 8, 4.0)
    pa, pb, pc = payloads(rec_a), payloads(rec_b), payloads(rec_c)
    assert pa.keys() == pb.keys()
    for topic in pa:
        assert pa[topic] == pb[topic], f"{topic}: {len(pa[topic])} and {len(pb[topic])} messages, not the same"
    assert {k: v for k, v in a.items() if k not in ("recording",)} == {
        k: v for k, v in b.items() if k not in ("recording",)
    }
    assert sum(len(v) for v in pa.values()) > 10_000
    counted = {topic: seqs for topic, seqs in sequences(rec_a).items() if max(seqs) > 0}
    assert {"/hil/iiwa14/state/joints", "/hil/iiwa14/command/joint_position"} <= counted.keys()
    for topic, seqs in counted.items():  # from each publisher's first sample on: the recorder starts with the rest
        assert sorted(seqs) == list(range(len(seqs))), f"{topic}: samples missing"
    assert pa["/hil/iiwa14/state/ee_pose"] != pc["/hil/iiwa14/state/ee_pose"]  # another seed, other noise
    assert c["rms_error_m"] != a["rms_error_m"]
    # a virtual-time recording analyses like any other: the same summary from the file alone
    analysed = subprocess.run(
        hil_command("analyze", str(rec_a), "--out", str(tmp_path / "analysis"), "--no-figures"),
        capture_output=True, text=True, timeout=scaled(120), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert analysed.returncode == 0, analysed.stderr
    report = json.loads((tmp_path / "analysis" / "a.json").read_text())
    assert report["rms_error_m"] == a["rms_error_m"] and report["recorded_messages"] == a["recorded_messages"]


def test_the_bus_delay_separates_a_command_from_the_next_by_two_trips_and_the_latency(tmp_path: Path) -> None:
    """A command reaches the arm `--sim-delay` after it is sent, moves it no sooner than the latency
    (default profile: 1 ms, jitter 0.2 ms) after that, and its pose takes the delay again to come back:
    no command follows another sooner than 2 d + 0.8 ms."""
    fast, rec_fast = sim_run(tmp_path, "fast", 1, 3.0, "--sim-delay", "0")
    slow, rec_slow = sim_run(tmp_path, "slow", 1, 3.0, "--sim-delay", "0.004")
    gaps_fast, gaps_slow = command_gaps_ms(rec_fast), command_gaps_ms(rec_slow)
    assert min(gaps_fast) >= 0.8 and min(gaps_slow) >= 8.8
    assert sorted(gaps_fast)[len(gaps_fast) // 2] < 8.8  # without the delay, probes come faster than that
    assert len(gaps_fast) > len(gaps_slow) > 30
    assert fast["recorded_messages"]["hil/iiwa14/faults"] == slow["recorded_messages"]["hil/iiwa14/faults"] == 0


def test_a_bus_delay_is_refused_without_virtual_time_and_none_for_an_arm_without_latency(tmp_path: Path) -> None:
    for argv in (
        ["up", "--sim-delay", "0.002", "--duration", "1"],  # on the wall clock the bus has its own delay
        ["up", "--clock", "sim", "--sim-delay", "0.5", "--duration", "1"],
        ["controller", "--sim-delay", "0.002"],
    ):
        refused = subprocess.run(hil_command(*argv), capture_output=True, text=True, timeout=scaled(30))
        assert refused.returncode == 2 and refused.stderr.startswith("ERROR: sim_delay"), refused.stderr
        assert len(refused.stderr.strip().splitlines()) == 1
    # no delay and an arm that moves at once (ideal): a probe would take no time, so the arm refuses
    run = subprocess.run(
        hil_command(
            "up", "--clock", "sim", "--profile", "ideal", "--sim-delay", "0", "--duration", "1",
            "--record", str(tmp_path / "r.mcap"), "--router", f"tcp/127.0.0.1:{free_port()}",
        ),
        capture_output=True, text=True, timeout=scaled(60), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert run.returncode == 1 and "sim_delay" in run.stderr and "no actuation latency" in run.stderr, run.stderr


def test_in_virtual_time_sessions_keep_the_routers_route_and_on_the_wall_clock_link_directly(
    router: str,
) -> None:
    """A route that changes mid-run (the router brokering between two peers until it learns of their
    direct link) can lose the samples in flight, and a lost sample stalls virtual time: there every
    session stays on the router's route, where on the wall clock peers link directly."""

    def direct_links(clock: str) -> list[int]:
        with (
            open_session(BusConfig(connect=(router,), clock=clock)) as a,
            open_session(BusConfig(connect=(router,), clock=clock)) as b,
        ):
            received: list[object] = []
            _sub = b.declare_subscriber("test/route", lambda s: received.append(s))
            deadline = time.monotonic() + scaled(10)
            while time.monotonic() < deadline and not received:
                a.put("test/route", b"x")
                time.sleep(0.05)
            assert received, "no sample crossed the bus"
            # as long as a direct link takes here to come up on the wall clock, or 1 s in virtual time
            linked = time.monotonic() + (scaled(10) if clock == "real" else 1.0)
            while time.monotonic() < linked and not list(a.info.peers_zid()):
                time.sleep(0.05)
            return [len(list(s.info.peers_zid())) for s in (a, b)]

    assert direct_links("real") == [1, 1]
    assert direct_links("sim") == [0, 0]
