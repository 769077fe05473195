"""The reference paths against eqs. 20-21 and the project's reading of them, and their publication on the
wall clock."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.errors import ConfigError
from hil.executor import NEVER_NS
from services.trajectory.node import References
from services.trajectory.paths import RECTANGLE_CORNERS, Polyline, circle, load_scenario, rectangle
from services.trajectory.service import TrajectoryConfig

A, B, C, D = RECTANGLE_CORNERS
MS = 1_000_000


def test_rectangle_passes_its_corners_at_constant_speed() -> None:
    path = rectangle()
    # perimeter 2.6 m in 30 s: corners b, c, d at 1.0, 1.3 and 2.3 m along it
    for t, corner in [(0.0, A), (30 * 1.0 / 2.6, B), (15.0, C), (30 * 2.3 / 2.6, D), (30.0, A)]:
        np.testing.assert_allclose(path.position(t), corner, atol=1e-12)
    ts = np.linspace(0, 30, 3001)
    speeds = np.linalg.norm(np.diff([path.position(t) for t in ts], axis=0), axis=1) / np.diff(ts)
    at_speed = np.isclose(speeds, 2.6 / 30, rtol=1e-9)
    assert np.count_nonzero(~at_speed) <= 3  # only the chords that cut the three inner corners
    assert np.all(speeds <= 2.6 / 30 * (1 + 1e-9))


def test_rectangle_stays_in_the_plane_y_05_and_repeats() -> None:
    path = rectangle()
    for t in np.linspace(0, 60, 97):
        p = path.position(t)
        assert p[1] == pytest.approx(0.5)
        assert -0.5 - 1e-12 <= p[0] <= 0.5 + 1e-12 and 0.3 - 1e-12 <= p[2] <= 0.6 + 1e-12
        np.testing.assert_allclose(path.position(t + 30.0), p, atol=1e-12)


def test_circle_is_eq_21_in_the_xz_plane() -> None:
    path = circle(radius=0.2, period_s=15.0)
    np.testing.assert_allclose(path.position(0.0), [0.2, 0.5, 0.5], atol=1e-12)
    np.testing.assert_allclose(path.position(15.0 / 4), [0.0, 0.5, 0.7], atol=1e-12)
    for t in np.linspace(0, 15, 31):
        p = path.position(t)
        assert np.linalg.norm(p - [0.0, 0.5, 0.5]) == pytest.approx(0.2)
        assert p[1] == pytest.approx(0.5)


def test_waypoint_csv_interpolates_linearly_and_holds_the_end(tmp_path: Path) -> None:
    f = tmp_path / "path.csv"
    f.write_text("t,x,y,z\n0,0,0.5,0.5\n2,0.2,0.5,0.5\n4,0.2,0.5,0.7\n")
    path = load_scenario(str(f))
    np.testing.assert_allclose(path.position(1.0), [0.1, 0.5, 0.5])
    np.testing.assert_allclose(path.position(3.0), [0.2, 0.5, 0.6])
    np.testing.assert_allclose(path.position(10.0), [0.2, 0.5, 0.7])


@pytest.mark.parametrize("periodic", [False, True])
def test_a_polyline_is_np_interp_per_axis_to_the_bit(periodic: bool) -> None:
    """Recordings stay the same to the byte: each position is the float64 np.interp gives, before,
    between, on and after the waypoints."""
    rng = np.random.default_rng(7)
    path = Polyline(np.array([0.0, 1.5, 2.25, 7.0]), rng.normal(size=(4, 3)), periodic=periodic)
    ts = np.concatenate([rng.uniform(-5.0, 20.0, 3000), path.times, np.arange(-0.5, 8.0, 0.001)])
    ts = ts if periodic else np.concatenate([ts, [np.inf, np.nan]])
    for t in ts:
        tp = path.times[0] + (t - path.times[0]) % (path.times[-1] - path.times[0]) if periodic else t
        expected = np.array([np.interp(tp, path.times, path.points[:, k]) for k in range(3)])
        assert path.position(float(t)).tobytes() == expected.tobytes(), t


@pytest.mark.parametrize(
    "text, where",
    [("0,0,0\n", ":1"), ("0,0,0,0\n0,1,1,1\n", ":2"), ("0,a,0,0\n", ":1"), ("0,nan,0,0\n", ":1"), ("", "path")],
)
def test_a_bad_waypoint_file_is_refused_with_its_line(tmp_path: Path, text: str, where: str) -> None:
    f = tmp_path / "path.csv"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        Polyline.from_csv(f)
    assert where in str(info.value)


def test_an_unknown_scenario_is_refused() -> None:
    with pytest.raises(ConfigError, match="scenario"):
        load_scenario("triangle")


def polled(config: TrajectoryConfig, start_ns: int, times_ns: list[int]) -> tuple[References, list[tuple[int, int]]]:
    """The references of `config`, one a millisecond from `start_ns`, polled at `times_ns`: (stamp, path
    start) of each one published; asserts each poll names the next time one is due."""
    out: list[tuple[int, int]] = []
    duration_ns = round(config.duration_s * 1e9)
    references = References(lambda t, t0: out.append((t, t0)), MS, start_ns, config.path_start_ns, duration_ns)
    for now in times_ns:
        wake = references.poll(now)
        assert wake == NEVER_NS or wake > now
    return references, out


def test_the_references_come_one_a_period_and_skip_what_was_missed() -> None:
    """As the trajectory's node publishes them (`References.poll`, at each of its timers): the first at
    once, each next a period later, none before it is due, and after a stall of more than a period the
    ones missed are skipped, not published in a burst."""
    references, sent = polled(TrajectoryConfig(), 0, [0, MS // 2, MS, 2 * MS, 7 * MS + 10, 7 * MS + 20, 8 * MS + 10])
    assert sent == [(0, 0), (MS, 0), (2 * MS, 0), (7 * MS + 10, 0), (8 * MS + 10, 0)]
    assert references.pacer.done == 5 and references.pacer.due(8 * MS + 10) == 9


def test_the_references_start_on_the_given_path_start_and_end_after_the_duration() -> None:
    """A restarted trajectory resumes where the path is (`path_start_ns`), and one with a duration stops
    once it is over: its loop says NEVER_NS, and polled again publishes nothing more."""
    late = TrajectoryConfig(path_start_ns=5 * MS, duration_s=0.0035)
    _, sent = polled(late, 9 * MS, [9 * MS + k * MS for k in range(6)])
    assert sent == [(9 * MS, 5 * MS)]  # one, on the path's clock: its 3.5 ms had ended by then
    references, sent = polled(TrajectoryConfig(duration_s=0.0025), 0, [k * MS for k in range(6)])
    assert [t for t, _ in sent] == [0, MS, 2 * MS]
    assert references.poll(9 * MS) == NEVER_NS
