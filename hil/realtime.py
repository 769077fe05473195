"""Whether a wall-clock run kept real time: each service's account of its own schedule, and the verdict.

A service on the wall clock keeps a `Pacer` per periodic loop (ticks its schedule asked for, ticks it
ran, how late each ran) and `Lateness` figures for what it reacts to. It reports them as a
`diagnostic_msgs/DiagnosticArray` on `<ns>/diagnostics` once a second and as it stops (see
`hil.runtime.HealthNode`); the recorder keeps them with everything else. `assess` turns the last
report of each service into the run's `Realtime` verdict, from a live run or from its recording alone.

A run kept real time when

- the arm (the emulator, or any service whose report carries `sensor_due`) published at least
  `RATE_KEPT` of the states its sensor rate asks for, and the trajectory as many of its references (a
  loop late by more than a period skips a sample);
- commands took effect as configured: from a command's stamp to the first state sample acknowledging
  it, the motion time the profile models taken out, at most the configured latency plus one sensor
  period plus `LATENCY_SLACK_S` at the median, and the configured 99th percentile plus two sensor
  periods plus `LATENCY_P99_SLACK_S` at the 99th;
- the controller missed no deadline (no pose later than its measurement timeout, no control period).

In virtual time there is no real time to keep: services report nothing and the verdict is None.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Final

__all__ = [
    "LATENCY_P99_SLACK_S",
    "LATENCY_SLACK_S",
    "PRIORITY",
    "RATE_KEPT",
    "START",
    "Lateness",
    "Pacer",
    "Realtime",
    "assess",
    "latency_p99_s",
]

RATE_KEPT: Final = 0.95
"""Fraction of its scheduled samples a periodic publisher must publish to have kept its rate."""
LATENCY_SLACK_S: Final = 1e-3
"""Allowance at the median for the bus and the wake-up of the emulator's loop (a free 2-core machine
adds about 0.5 ms)."""
LATENCY_P99_SLACK_S: Final = 5e-3
"""Allowance at the 99th percentile: a stall of a few milliseconds in a hundred commands is the operating
system's (a free 2-core machine adds about 3 ms); tens of milliseconds is no longer the configured arm."""

RERUN_IN_VIRTUAL_TIME: Final = "rerun with --clock sim for results that do not depend on this machine"
START: Final = "started_ns"
"""The value every report carries: when the service started, telling one life of it from the next."""
PRIORITY: Final = "realtime_priority"
"""The value every report carries: the SCHED_FIFO priority the service's threads run at (0: normal,
`hil.priority`)."""

_BIN_BASE: Final = 1e-6
"""Smallest lateness told apart, s; anything earlier falls in the first bin."""
_BIN_RATIO: Final = 1.02
_BINS: Final = 1000
"""2% wide bins from 1 us to about 400 s."""
_LOG_RATIO: Final = math.log(_BIN_RATIO)


@dataclass
class Lateness:
    """How late events were, s: a histogram of 2%-wide logarithmic bins, so a run of any length costs
    the same memory and time per event; quantiles are exact to a bin."""

    counts: list[int] = field(default_factory=lambda: [0] * _BINS)
    n: int = 0
    max_s: float = 0.0

    def add(self, late_s: float) -> None:
        late_s = max(late_s, 0.0)
        i = 0 if late_s <= _BIN_BASE else min(_BINS - 1, 1 + int(math.log(late_s / _BIN_BASE) / _LOG_RATIO))
        self.counts[i] += 1
        self.n += 1
        self.max_s = max(self.max_s, late_s)

    def quantile(self, q: float) -> float | None:
        """The q-quantile (upper edge of its bin, at most the largest value seen); None with no events."""
        if self.n == 0:
            return None
        rank = q * self.n
        seen = 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen >= rank and c:
                return min(_BIN_BASE * _BIN_RATIO**i, self.max_s)
        return self.max_s

    def values(self, name: str) -> dict[str, float]:
        """`{name}_p50_s`, `_p99_s`, `_max_s` and `_n`, as a report carries them; none before the first event."""
        p50, p99 = self.quantile(0.5), self.quantile(0.99)
        if p50 is None or p99 is None:
            return {}
        return {f"{name}_p50_s": p50, f"{name}_p99_s": p99, f"{name}_max_s": self.max_s, f"{name}_n": float(self.n)}


@dataclass
class Pacer:
    """A loop meant to run every `period_ns` from `start_ns`: how many of its ticks it ran, how late."""

    period_ns: int
    start_ns: int
    done: int = 0
    late: Lateness = field(default_factory=Lateness)

    def ran(self, due_ns: int, now_ns: int) -> None:
        """A tick due at `due_ns` ran at `now_ns`."""
        self.done += 1
        self.late.add((now_ns - due_ns) * 1e-9)

    def due(self, now_ns: int) -> int:
        """Ticks the schedule asked for by `now_ns`, the first one at the start."""
        return max(0, (now_ns - self.start_ns) // self.period_ns + 1)

    def values(self, now_ns: int, prefix: str = "") -> dict[str, float]:
        """The figures a report carries: rate, ticks due and run, lateness (p50, p99, max)."""
        return {
            f"{prefix}rate_hz": 1e9 / self.period_ns,
            f"{prefix}due": float(self.due(now_ns)),
            f"{prefix}done": float(self.done),
            **self.late.values(f"{prefix}late"),
        }


def latency_p99_s(latency_s: float, jitter_s: float, distribution: str) -> float:
    """The 99th percentile of a configured actuation latency: mean and half-width (uniform) or standard
    deviation (normal)."""
    if distribution == "uniform":
        return latency_s + 0.98 * jitter_s
    return latency_s + 2.326 * jitter_s


@dataclass(frozen=True)
class Realtime:
    """A run's account of real time, from the last report of each service (None where none reported)."""

    kept: bool
    why: tuple[str, ...]
    """One phrase per way the run fell behind; empty when it kept real time."""
    sensor_rate_ratio: float | None
    """States the emulator published over those its sensor rate asks for."""
    sensor_rate_hz: float | None
    """The configured sensor rate."""
    reference_rate_ratio: float | None
    """References the trajectory published over those its rate asks for."""
    command_latency_p50_s: float | None
    """From a command's stamp to the first state sample acknowledging it, less the modelled motion."""
    command_latency_p99_s: float | None
    actuation_latency_s: float | None
    """The configured actuation latency (mean)."""
    actuation_latency_p99_s: float | None
    emulator_late_p99_s: float | None
    """How late the emulator's sensor ticks ran, 99th percentile."""
    trajectory_late_p99_s: float | None
    deadline_misses: int | None
    """Poses the controller waited for beyond its measurement timeout, and control periods it missed."""
    priorities: dict[str, int] = field(default_factory=dict)
    """The SCHED_FIFO priority each process ran at (0: normal), by service: from each service's last
    report; `hil up` adds the processes it started that do not report (the router, the recorder)."""

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["why"] = list(self.why)
        return d

    def line(self, advice: str = RERUN_IN_VIRTUAL_TIME) -> str:
        """What to tell a user whose run did not keep real time."""
        why = "; ".join(self.why)
        return f"this run did not keep real time: {why}: the emulated arm is not the configured arm; {advice}"


def _lives(reports: list[dict[str, float]], name: str) -> list[float]:
    """The value `name` of the last report of each life of a service (reports are cumulative and carry
    `START`, the time the service started, telling one life from the next)."""
    last_of_life: dict[float, float] = {}
    for r in reports:
        if name in r:
            last_of_life[r.get(START, 0.0)] = r[name]
    return list(last_of_life.values())


def _total(reports: list[dict[str, float]], name: str) -> float:
    return sum(_lives(reports, name))


def _largest(reports: list[dict[str, float]], name: str) -> float | None:
    return max(_lives(reports, name), default=None)


def _last(reports: list[dict[str, float]], name: str) -> float | None:
    lives = _lives(reports, name)
    return lives[-1] if lives else None


def _kept_rate(reports: list[dict[str, float]], prefix: str, phrase: str, why: list[str]) -> float | None:
    """Ticks run over ticks due of a `Pacer` reported under `prefix`, over every life; `phrase` (with
    "N of M" in its braces) added to `why` below `RATE_KEPT`. None without a tick due."""
    due, done, rate = (
        _total(reports, f"{prefix}due"),
        _total(reports, f"{prefix}done"),
        _last(reports, f"{prefix}rate_hz"),
    )
    if not due > 0:
        return None
    ratio = done / due
    if ratio < RATE_KEPT and rate is not None:
        why.append(phrase.format(f"{ratio * rate:.0f} of {rate:.0f}"))
    return ratio


def assess(reports: dict[str, list[dict[str, float]]]) -> Realtime | None:
    """The verdict from each service's reports in the order they were published (service name to the
    values of each report); None when no service reported (a run in virtual time)."""
    if not any(reports.values()):
        return None
    # the arm is whichever service reports its sensor's schedule: the emulator, or another arm's driver
    arm = next((n for n, rs in reports.items() if any("sensor_due" in r for r in rs)), "emulator")
    emulator, trajectory, controller = (reports.get(n, []) for n in (arm, "trajectory", "controller"))
    why: list[str] = []

    sensor_ratio = _kept_rate(emulator, "sensor_", f"the {arm} published {{}} states/s", why)
    sensor_hz = _last(emulator, "sensor_rate_hz")
    reference_ratio = _kept_rate(trajectory, "reference_", "the trajectory published {} references/s", why)

    p50, p99 = _last(emulator, "command_latency_p50_s"), _largest(emulator, "command_latency_p99_s")
    configured, configured_p99 = _last(emulator, "actuation_latency_s"), _last(emulator, "actuation_latency_p99_s")
    if sensor_hz:
        period = 1.0 / sensor_hz
        for name, measured, latency, allowed in (
            ("median", p50, configured, None if configured is None else configured + period + LATENCY_SLACK_S),
            (
                "p99",
                p99,
                configured_p99,
                None if configured_p99 is None else configured_p99 + 2 * period + LATENCY_P99_SLACK_S,
            ),
        ):
            if measured is not None and latency is not None and allowed is not None and measured > allowed:
                why.append(
                    f"commands took effect {measured * 1e3:.1f} ms after they were sent ({name}, motion aside), "
                    f"against {latency * 1e3:.1f} ms configured and {allowed * 1e3:.1f} ms allowed"
                )

    misses = None
    if controller:
        misses = round(_total(controller, "deadline_misses"))
        if misses:
            why.append(f"the controller missed {misses} deadline{'s' if misses != 1 else ''}")

    return Realtime(
        kept=not why,
        why=tuple(why),
        sensor_rate_ratio=sensor_ratio,
        sensor_rate_hz=sensor_hz,
        reference_rate_ratio=reference_ratio,
        command_latency_p50_s=p50,
        command_latency_p99_s=p99,
        actuation_latency_s=configured,
        actuation_latency_p99_s=configured_p99,
        emulator_late_p99_s=_largest(emulator, "sensor_late_p99_s"),
        trajectory_late_p99_s=_largest(trajectory, "reference_late_p99_s"),
        deadline_misses=misses,
        priorities={
            name: round(priority) for name, rs in reports.items() if (priority := _last(rs, PRIORITY)) is not None
        },
    )
