"""Virtual time across processes: the lockstep protocol's horizons (pure), and whole runs over Zenoh: as
fast as the bus allows, and the same messages, to the byte, for the same seed."""

from __future__ import annotations

import itertools
import json
import subprocess
import time
from collections import defaultdict, deque
from collections.abc import Iterable
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Message

from hil.bus import BusConfig, open_session
from hil.clock import SIM_EPOCH_NS
from hil.executor import NEVER_NS
from hil.lockstep import ANY, NOWAKE, Joined, Log, Plan, Promise, horizons
from tests.conftest import free_port, hil_command, scaled

T0 = SIM_EPOCH_NS
D = 1_000_000
"""The bus delay."""
POSE, COMMAND, REFERENCE = "a/state/ee_pose", "a/command", "a/reference"
ARM = Joined("arm", (POSE, "a/truth"), ((COMMAND, D),), (), ())
CONTROLLER = Joined("controller", (COMMAND,), ((POSE, D),), ((REFERENCE, D),), ())
TRAJECTORY = Joined("trajectory", (REFERENCE,), (), (), ())
RECORDER = Joined("recorder", (), (), (), ("a/**",))


def promise(
    next_ns: int, horizon_ns: int, published: Iterable[int], received: Iterable[int], wakes: Iterable[int]
) -> Promise:
    return Promise(1, next_ns, horizon_ns, tuple(published), tuple(received), tuple(wakes))


def test_the_plan_says_who_feeds_whom_and_whose_samples_are_counted_one_for_one() -> None:
    plan = Plan(ARM, {"controller": CONTROLLER, "trajectory": TRAJECTORY, "recorder": RECORDER})
    assert plan.feeders == {"controller": D} and plan.consumers == {"controller"}
    assert plan.exact == {"controller": [POSE], "trajectory": [], "recorder": []} and plan.logged == {POSE}
    assert not plan.relayed
    controller = Plan(CONTROLLER, {"arm": ARM, "trajectory": TRAJECTORY, "recorder": RECORDER})
    assert controller.feeders == {"arm": D, "trajectory": D} and controller.consumers == {"arm"}
    recorder = Plan(RECORDER, {"arm": ARM, "controller": CONTROLLER, "trajectory": TRAJECTORY})
    assert recorder.feeders == {} and recorder.observed == {"arm", "controller", "trajectory"}


def test_an_arm_runs_ahead_until_it_publishes_what_the_controller_waits_for() -> None:
    """The controller waits for the acknowledgement of command 7, up to its timeout: the arm may run until
    that timeout plus the delay; once it has published the pose that acknowledges 7, only until that pose
    has reached the controller and the controller's answer could reach it."""
    plan = Plan(ARM, {"controller": CONTROLLER})
    timeout = T0 + 100 * D
    waiting = {"controller": promise(timeout, T0 + 3 * D, [8], [5], [7])}  # it had 5 poses, waits for 7's
    log: Log = {POSE: deque([(5, T0 + 4 * D, 6), (6, T0 + 5 * D, 6)])}  # two it has not taken in, for 6
    assert horizons(plan, waiting, log, NEVER_NS)[0] == timeout + D
    log[POSE].append((7, T0 + 6 * D, 7))
    assert horizons(plan, waiting, log, NEVER_NS)[0] == T0 + 6 * D + 2 * D
    taken = {"controller": promise(timeout, T0 + 7 * D, [9], [8], [8])}  # it has them all, waits for 8's
    assert horizons(plan, taken, log, NEVER_NS)[0] == timeout + D
    anything = {"controller": promise(timeout, T0 + 3 * D, [8], [5], [ANY])}  # it reacts to any pose
    assert horizons(plan, anything, log, NEVER_NS)[0] == T0 + 4 * D + 2 * D
    asleep = {"controller": promise(T0 + 50 * D, T0 + 3 * D, [8], [5], [NOWAKE])}  # nothing wakes it
    assert horizons(plan, asleep, log, NEVER_NS)[0] == T0 + 51 * D


def test_a_process_runs_to_what_its_feeders_allow_and_the_end_and_a_sink_settles_what_all_passed() -> None:
    controller = Plan(CONTROLLER, {"arm": ARM, "trajectory": TRAJECTORY})
    promises = {
        "arm": promise(T0 + 10 * D, T0 + 9 * D, [100, 100], [7], [ANY]),
        "trajectory": promise(T0 + 400 * D, NEVER_NS, [400], [], []),
    }
    assert horizons(controller, promises, {}, NEVER_NS) == (T0 + 11 * D, T0 + 11 * D)
    assert horizons(controller, promises, {}, T0 + 5 * D) == (T0 + 5 * D + 1, T0 + 5 * D + 1)  # time ends at 5 ms
    unheard = {"arm": promises["arm"]}  # no word from the trajectory yet: it may publish anything, now
    assert horizons(controller, unheard, {}, NEVER_NS)[0] < T0
    recorder = Plan(RECORDER, {"arm": ARM, "controller": CONTROLLER, "trajectory": TRAJECTORY})
    promises["controller"] = promise(T0 + 30 * D, T0 + 11 * D, [7], [100], [7])
    assert horizons(recorder, promises, {}, NEVER_NS)[1] == T0 + 10 * D  # the arm may still publish at 10 ms
    done = {
        label: Promise(2, NEVER_NS, NEVER_NS, p.published, p.received, p.wakes, done=True)
        for label, p in promises.items()
    }
    assert horizons(recorder, done, {}, T0 + 30 * D)[1] == T0 + 30 * D + 1


def test_promises_round_trip_their_encoding() -> None:
    for p in (
        Promise(3, T0 + 5, T0 + 2, (1, 2**40), (7,), (ANY,)),
        Promise(4, NEVER_NS, NEVER_NS, (), (), (), done=True),
        Promise(1, T0, T0, (0, 0), (0,), (NOWAKE,), joined=CONTROLLER),
    ):
        assert Promise.decode(p.encode()) == p
    with pytest.raises(Exception):  # noqa: B017 -- struct's or json's, either way refused
        Promise.decode(Promise(3, T0, T0, (1, 2), (3,), (4,)).encode()[:-3])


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
    # composed: that every arrangement gives the same bytes is tests/test_container.py's
    a, rec_a = sim_run(tmp_path, "a", 7, 4.0, "--compose", "all")
    b, rec_b = sim_run(tmp_path, "b", 7, 4.0, "--compose", "all")
    c, rec_c = sim_run(tmp_path, "c", 8, 4.0, "--compose", "all")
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
    fast, rec_fast = sim_run(tmp_path, "fast", 1, 3.0, "--sim-delay", "0", "--compose", "all")
    slow, rec_slow = sim_run(tmp_path, "slow", 1, 3.0, "--sim-delay", "0.004", "--compose", "all")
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
    # across processes, none at all: a sample must take time to reach another process
    separate = ("up", "--clock", "sim", "--sim-delay", "0", "--duration", "1", "--record", str(tmp_path / "s.mcap"))
    refused = subprocess.run(hil_command(*separate), capture_output=True, text=True, timeout=scaled(30))
    assert refused.returncode == 2 and refused.stderr.startswith("ERROR: sim_delay: virtual time across processes")
    assert not (tmp_path / "s.mcap").exists()
    # no delay and an arm that moves at once (ideal): a probe would take no time, so the arm refuses
    run = subprocess.run(
        hil_command(
            "up", "--clock", "sim", "--profile", "ideal", "--sim-delay", "0", "--duration", "1", "--compose", "all",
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
