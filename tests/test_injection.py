"""The bus-fault model, and what the controller's pose matching makes of a stream it has damaged."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.bus import Attachment
from hil.clock import SIM_EPOCH_NS as START
from hil.clock import VirtualClock
from hil.errors import ConfigError
from hil.executor import Context, Executor
from hil.injection import Deliverer, Injection, Injector
from services.controller.matching import AckMatcher


def run(spec: Injection, n: int, period_ns: int = 1_000_000) -> list[int]:
    """Push 0..n-1 at one per period and return what comes out, in order."""
    injector: Injector[int] = Injector(spec)
    out: list[int] = []
    for i in range(n):
        injector.push(i * period_ns, i)
        out += injector.pop_due(i * period_ns)
    out += injector.pop_due(n * period_ns + 10**10)
    return out


def test_no_faults_is_the_identity() -> None:
    assert run(Injection(), 100) == list(range(100))
    injector: Injector[int] = Injector(Injection(delay=1.0))
    for i in range(10):
        injector.push(0, i)
    assert injector.stats.delivered == 0 and len(injector.pop_due(10**10)) == injector.stats.delivered == 10
    assert not Injection().active


def test_each_fault_does_what_it_says_at_about_its_rate() -> None:
    n = 20_000
    dropped = run(Injection(drop=0.1), n)
    assert 0.08 * n < n - len(dropped) < 0.12 * n and dropped == sorted(set(dropped))
    duplicated = run(Injection(duplicate=0.1), n)
    assert 0.08 * n < len(duplicated) - n < 0.12 * n and sorted(set(duplicated)) == list(range(n))
    reordered = run(Injection(reorder=0.1), n)
    assert sorted(reordered) == list(range(n))
    swaps = sum(a > b for a, b in itertools.pairwise(reordered))
    assert 0.07 * n < swaps < 0.11 * n  # a held sample goes out right after the next one
    delayed = run(Injection(delay=1.0, delay_max_s=0.005), n)
    assert sorted(delayed) == list(range(n)) and delayed != list(range(n))


def test_bursts_lose_runs_of_consecutive_samples() -> None:
    n = 20_000
    kept = set(run(Injection(burst=0.01, burst_length=20), n))
    lost_runs, length = [], 0
    for i in range(n):
        if i in kept:
            if length:
                lost_runs.append(length)
            length = 0
        else:
            length += 1
    assert 50 < len(lost_runs) < 200
    assert all(length >= 20 for length in lost_runs)


def test_the_same_seed_does_the_same_and_another_seed_does_not() -> None:
    spec = Injection(drop=0.1, duplicate=0.1, reorder=0.1, delay=0.2, seed=3)
    assert run(spec, 2000) == run(spec, 2000)
    assert run(spec, 2000) != run(Injection(drop=0.1, duplicate=0.1, reorder=0.1, delay=0.2, seed=4), 2000)


def test_a_held_sample_leaves_when_no_other_comes() -> None:
    injector: Injector[str] = Injector(Injection(reorder=1.0, delay_max_s=0.002))
    injector.push(0, "only")
    assert injector.pop_due(1_000_000) == []
    assert injector.next_due_ns() == 2_000_000
    assert injector.pop_due(2_000_000) == ["only"]


def test_specs_parse_and_bad_ones_name_their_field() -> None:
    spec = Injection.parse("drop=0.05, duplicate=0.02,burst=0.001,burst_length=5,seed=9")
    assert (spec.drop, spec.duplicate, spec.burst, spec.burst_length, spec.seed) == (0.05, 0.02, 0.001, 5, 9)
    assert Injection.parse("") == Injection()
    assert spec.describe() == "drop=0.05,burst=0.001,burst_length=5,duplicate=0.02,seed=9"
    for text, field in (
        ("drop=2", "inject_state.drop"),
        ("lose=0.1", "inject_state"),
        ("delay=x", "inject_state.delay"),
        ("burst_length=0", "inject_state.burst_length"),
    ):
        with pytest.raises(ConfigError) as err:
            Injection.parse(text, "inject_state")
        assert err.value.field == field and "\n" not in str(err.value)


def test_the_deliverer_hands_delayed_samples_on_at_their_time_by_the_executors_timers() -> None:
    got: list[tuple[int, int]] = []

    class Pusher:
        name = "pusher"

        def start(self, ctx: Context) -> None:
            self.ctx = ctx
            self.deliverer = Deliverer(Injection(delay=1.0, delay_max_s=0.01), self.sink, ctx)
            for i in range(50):
                ctx.at(START + i * 100_000, lambda i=i: self.deliverer.push(i))

        def sink(self, i: int) -> None:
            got.append((self.ctx.now_ns(), i))

        def close(self) -> int:
            return 0

    Executor(VirtualClock(START, START + 10**9)).run([Pusher()])
    assert sorted(i for _, i in got) == list(range(50))
    assert [t for t, _ in got] == sorted(t for t, _ in got)  # each at its time, in time order
    assert any(t > START + i * 100_000 for t, i in got)  # some held back, none before they were pushed
    assert all(START + i * 100_000 <= t <= START + i * 100_000 + 10_000_000 for t, i in got)


# The property the controller's safety rests on: whatever the link does to the pose stream, a probe is
# answered only by a pose that acknowledges its own command, and a probe whose poses were all lost is
# answered by nothing (a timeout), never by another command's pose.


@settings(max_examples=200, deadline=None)
@given(
    drop=st.floats(0, 0.5),
    duplicate=st.floats(0, 0.5),
    reorder=st.floats(0, 0.5),
    delay=st.floats(0, 1),
    burst=st.floats(0, 0.05),
    seed=st.integers(0, 2**31),
    samples_per_command=st.integers(1, 5),
)
def test_ack_matching_never_pairs_a_probe_with_another_commands_pose(
    drop: float, duplicate: float, reorder: float, delay: float, burst: float, seed: int, samples_per_command: int
) -> None:
    spec = Injection(drop=drop, duplicate=duplicate, reorder=reorder, delay=delay, burst=burst, seed=seed)
    injector: Injector[tuple[bytes, bytes]] = Injector(spec)
    matcher = AckMatcher()
    t, sample_seq, period = 0, 0, 1_000_000
    for command in range(60):
        matcher.expect(command, None, t)  # type: ignore[arg-type]  # ack matching ignores the target
        # the arm still reports the previous command for a sample, then this one
        for reached in [command - 1] + [command] * samples_per_command:
            payload = f"pose of command {reached}".encode()
            injector.push(t, (payload, Attachment(sample_seq, reached).to_bytes()))
            sample_seq += 1
            t += period
            for pose in injector.pop_due(t):
                matcher.on_pose(*pose)
        t += 10 * period  # the measurement timeout: everything delayed has arrived by now
        for pose in injector.pop_due(t):
            matcher.on_pose(*pose)
        answer = matcher.payload if matcher.matched() else None
        assert answer in (None, f"pose of command {command}".encode())


def test_ack_matching_waits_for_its_own_pose_and_takes_the_first() -> None:
    matcher = AckMatcher()
    matcher.expect(4, None, 0)  # type: ignore[arg-type]
    matcher.on_pose(b"old", Attachment(10, 3).to_bytes())
    matcher.on_pose(b"no ack", None)
    assert not matcher.matched() and matcher.payload is None
    matcher.on_pose(b"mine", Attachment(11, 4).to_bytes())
    matcher.on_pose(b"duplicate", Attachment(11, 4).to_bytes())
    assert matcher.matched() and matcher.payload == b"mine"
