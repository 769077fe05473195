"""Real-time health, pure: lateness quantiles, a loop's schedule kept or not, the run's verdict from the
services' reports; and the report's message round trip."""

from __future__ import annotations

import numpy as np
import pytest

from hil.codec import MsgType, codec
from hil.messages import diagnostic_values, diagnostics
from hil.realtime import LATENCY_P99_SLACK_S, RATE_KEPT, START, Lateness, Pacer, assess, latency_p99_s

MS = 1e-3


def test_lateness_quantiles_are_exact_to_a_two_percent_bin() -> None:
    late = Lateness()
    assert late.quantile(0.5) is None and late.values("x") == {}
    samples = np.random.default_rng(0).lognormal(np.log(2e-4), 1.0, 20_000)
    for v in samples:
        late.add(float(v))
    for q in (0.5, 0.9, 0.99):
        got = late.quantile(q)
        assert got is not None
        assert got == pytest.approx(float(np.quantile(samples, q)), rel=0.021)
    assert late.max_s == float(samples.max()) and late.n == samples.size
    assert late.quantile(1.0) == late.max_s
    early = Lateness()
    early.add(-0.5)  # ahead of time counts as on time
    assert early.quantile(0.5) == 0.0


def test_a_pacer_counts_the_ticks_its_schedule_asked_for() -> None:
    pacer = Pacer(period_ns=1_000_000, start_ns=10_000_000)
    assert pacer.due(9_000_000) == 0 and pacer.due(10_000_000) == 1 and pacer.due(10_999_999) == 1
    for k in range(0, 100, 2):  # every other tick, each 0.1 ms late
        due = 10_000_000 + k * 1_000_000
        pacer.ran(due, due + 100_000)
    values = pacer.values(10_000_000 + 99 * 1_000_000, "sensor_")
    assert values["sensor_due"] == 100 and values["sensor_done"] == 50 and values["sensor_rate_hz"] == 1000
    assert values["sensor_late_p50_s"] == pytest.approx(1e-4, rel=0.021)


def emulator(due: float, done: float, p99: float = 1.5 * MS, started: float = 1.0) -> dict[str, float]:
    return {
        START: started,
        "sensor_rate_hz": 1000.0,
        "sensor_due": due,
        "sensor_done": done,
        "sensor_late_p99_s": 0.2 * MS,
        "actuation_latency_s": 1 * MS,
        "actuation_latency_p99_s": latency_p99_s(1 * MS, 0.2 * MS, "uniform"),
        "command_latency_p50_s": 1.2 * MS,
        "command_latency_p99_s": p99,
    }


def trajectory(due: float, done: float) -> dict[str, float]:
    return {START: 2.0, "reference_rate_hz": 1000.0, "reference_due": due, "reference_done": done}


def controller(misses: float, started: float = 3.0) -> dict[str, float]:
    return {START: started, "steps": 100.0, "deadline_misses": misses}


def test_a_run_that_kept_its_rates_latency_and_deadlines_kept_real_time() -> None:
    verdict = assess(
        {"emulator": [emulator(500, 499), emulator(1000, 999)], "trajectory": [trajectory(990, 990)],
         "controller": [controller(0)]}
    )  # fmt: skip
    assert verdict is not None and verdict.kept and verdict.why == ()
    assert verdict.sensor_rate_ratio == pytest.approx(0.999) and verdict.reference_rate_ratio == 1.0
    assert verdict.command_latency_p99_s == 1.5 * MS and verdict.deadline_misses == 0
    assert verdict.to_json()["kept"] is True


def test_each_way_of_falling_behind_is_named() -> None:
    allowed = latency_p99_s(1 * MS, 0.2 * MS, "uniform") + 2 * MS + LATENCY_P99_SLACK_S
    cases = {
        "the emulator published 786 of 1000 states/s": {"emulator": [emulator(1000, 786)]},
        "the trajectory published 900 of 1000 references/s": {"trajectory": [trajectory(1000, 900)]},
        "commands took effect 9.9 ms after they were sent (p99": {"emulator": [emulator(1000, 1000, p99=9.9 * MS)]},
        "commands took effect 3.3 ms after they were sent (median": {
            "emulator": [emulator(1000, 1000) | {"command_latency_p50_s": 3.3 * MS}]
        },
        "the controller missed 2 deadlines": {"controller": [controller(2)]},
    }
    for phrase, reports in cases.items():
        verdict = assess(reports)
        assert verdict is not None and not verdict.kept
        (why,) = verdict.why
        assert why.startswith(phrase), why
        assert "rerun with --clock sim" in verdict.line()
    at_bound = assess({"emulator": [emulator(1000, RATE_KEPT * 1000, p99=allowed)]})
    assert at_bound is not None and at_bound.kept  # the bounds themselves still count as kept


def test_reports_of_a_restarted_service_add_up_over_its_lives() -> None:
    lives = [emulator(1000, 1000, started=1.0), emulator(2000, 2000, started=1.0), emulator(500, 100, started=9.0)]
    verdict = assess({"emulator": lives, "controller": [controller(1, 3.0), controller(2, 8.0)]})
    assert verdict is not None
    assert verdict.sensor_rate_ratio == pytest.approx(2100 / 2500)
    assert verdict.deadline_misses == 3


def test_no_reports_is_no_verdict() -> None:
    assert assess({}) is None and assess({"emulator": []}) is None


def test_a_report_reads_back_exactly_from_its_message() -> None:
    values = emulator(12345, 12000) | {"command_latency_n": 3.0, "tiny": 1.234567890123e-7}
    encoded = codec(MsgType.DIAGNOSTICS).encode(diagnostics(5, "emulator", "hil/iiwa14", True, "behind", values))
    msg = codec(MsgType.DIAGNOSTICS).decode(encoded)
    assert diagnostic_values(msg) == [("emulator", values)]
    assert msg.status[0].level == 1 and msg.status[0].message == "behind" and msg.status[0].hardware_id == "hil/iiwa14"
