"""The emulated arm without a bus: latency and its jitter, velocity-limited motion, calibration, noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.kinematics import Kinematics
from hil.robot import ArmSpec, read_urdf
from services.arm_emulator.model import Motion, PoseSensor, limit_step, true_kinematics
from services.arm_emulator.profile import Actuation, Calibration, Sensor

URDF = read_urdf()
ARM = ArmSpec.from_urdf(URDF)
MS = 1_000_000
TELEPORT = Actuation(latency_s=1e-3, velocity_limits=False)


def motion(actuation: Actuation = TELEPORT, seed: int = 0) -> Motion:
    return Motion(ARM, np.zeros(7), actuation, np.random.default_rng(seed))


def test_a_command_takes_effect_after_the_latency_and_not_before() -> None:
    m = motion()
    m.submit(10 * MS, seq=5, q_cmd=np.full(7, 0.1))
    m.advance(11 * MS - 1)
    assert m.reached_seq(11 * MS - 1) == -1 and np.all(m.position(11 * MS - 1) == 0.0)  # holds home
    m.advance(11 * MS)
    assert m.reached_seq(11 * MS) == 5
    np.testing.assert_array_equal(m.position(11 * MS), np.full(7, 0.1))


def test_a_command_accepted_late_moves_the_arm_from_then_not_in_what_it_already_showed() -> None:
    """A command stamped on arrival, but taken in only after the arm's thread (stalled) has sampled
    later times: the arm moves from the latest time it advanced to, within its velocity limits."""
    m = motion(Actuation(latency_s=1e-3, velocity_limits=True))
    m.advance(20 * MS)
    shown = m.position(20 * MS)
    m.submit(5 * MS, seq=0, q_cmd=np.full(7, 0.01))  # due at 6 ms, already past
    m.advance(20 * MS)
    np.testing.assert_array_equal(m.position(20 * MS), shown)
    later = m.position(21 * MS)
    assert np.all(np.abs(later - shown) <= ARM.velocity * 1e-3 * (1 + 1e-9)) and np.any(later != shown)


def test_commands_apply_in_order_and_are_saturated() -> None:
    m = motion(Actuation(latency_s=0.0, velocity_limits=False))
    m.submit(0, 1, np.full(7, 10.0))
    m.submit(1, 2, np.full(7, -10.0))
    m.advance(0)
    np.testing.assert_array_equal(m.position(0), ARM.upper)
    m.advance(1)
    np.testing.assert_array_equal(m.position(1), ARM.lower)
    assert (m.reached_seq(1), m.applied) == (2, 2)


def test_motion_is_velocity_limited_and_joints_arrive_together() -> None:
    m = motion(Actuation(latency_s=0.0))
    target = np.array([0.5, -0.5, 0.5, -0.5, 0.5, -0.5, 0.5])
    m.submit(0, 0, target)
    m.advance(0)
    duration = float(np.max(np.abs(target) / ARM.velocity))  # joint 4 (75 deg/s) sets the pace
    assert duration == pytest.approx(0.5 / ARM.velocity[3])
    ts = np.linspace(0, duration * 1.2, 500)
    qs = np.array([m.position(round(t * 1e9)) for t in ts])
    speeds = np.abs(np.diff(qs, axis=0)) / np.diff(ts)[:, None]
    assert np.all(speeds <= ARM.velocity * (1 + 1e-6))
    assert m.reached_seq(round(duration * 0.99e9)) == -1
    assert m.reached_seq(round(duration * 1e9) + 1) == 0
    np.testing.assert_allclose(m.position(round(duration * 0.5e9)), target / 2, atol=1e-6)  # a straight line
    np.testing.assert_allclose(m.velocity(round(duration * 0.5e9)), target / duration, rtol=1e-6)


def test_a_new_command_starts_from_where_the_arm_is() -> None:
    m = motion(Actuation(latency_s=0.0))
    m.submit(0, 0, np.full(7, 0.6))
    m.advance(0)
    halfway = m.position(100 * MS)
    m.submit(100 * MS, 1, np.zeros(7))
    m.advance(100 * MS)
    np.testing.assert_array_equal(m.position(100 * MS), halfway)
    assert m.reached_seq(100 * MS + 1) == -1  # command 0 was never reached


def test_the_motion_says_when_the_latest_command_will_have_been_reached() -> None:
    m = motion(Actuation(latency_s=1e-3))
    assert m.reached_at() == (-1, 0)
    m.submit(0, 0, np.full(7, 0.1))
    m.submit(MS, 1, np.full(7, 0.3))
    seq, t = m.reached_at()
    m.advance(t)
    assert seq == 1 and m.reached_seq(t) == 1 and m.reached_seq(t - 1) != 1  # exactly then, not before


@pytest.mark.parametrize("distribution", ["uniform", "normal"])
def test_latency_jitter_has_the_configured_spread_and_keeps_order(distribution: str) -> None:
    actuation = Actuation(
        latency_s=5e-3, latency_jitter_s=1e-3, latency_distribution=distribution, velocity_limits=False
    )
    m = motion(actuation, seed=3)
    samples = np.array([m.latency_ns() for _ in range(20000)]) * 1e-9
    assert samples.mean() == pytest.approx(5e-3, rel=0.02)
    expected_std = 1e-3 / math.sqrt(3) if distribution == "uniform" else 1e-3
    assert samples.std() == pytest.approx(expected_std, rel=0.05)
    for i in range(200):
        m.submit(i * 100_000, i, np.full(7, 0.001 * i))  # 0.1 ms apart: jitter would reorder them
    last = -1
    for t in range(0, 40 * MS, 50_000):
        m.advance(t)
        assert m.reached_seq(t) >= last
        last = m.reached_seq(t)
    assert last == 199


def test_calibration_error_moves_the_true_flange_by_millimetres() -> None:
    nominal = Kinematics(URDF)
    exact, zero = true_kinematics(URDF, Calibration())
    q = np.array([0.3, -0.4, 0.2, 1.1, -0.5, 0.6, 0.1])
    np.testing.assert_allclose(exact.ee_position(q + zero), nominal.ee_position(q), atol=1e-15)
    off, offsets = true_kinematics(
        URDF, Calibration(link_offsets_m=(0.002,) * 7, joint_offsets_deg=(0.2, -0.3, 0.1, 0.25, -0.15, 0.3, -0.2))
    )
    np.testing.assert_allclose(np.degrees(offsets), [0.2, -0.3, 0.1, 0.25, -0.15, 0.3, -0.2])
    home_gap = off.ee_position(np.zeros(7)) - nominal.ee_position(np.zeros(7))
    np.testing.assert_allclose(home_gap, [0, 0, 7 * 0.002], atol=1e-12)  # every origin is on the z axis at home
    gap = np.linalg.norm(off.ee_position(q + offsets) - nominal.ee_position(q))
    assert 0.003 < gap < 0.05


def test_sensor_noise_has_the_configured_spread_drops_and_is_seeded() -> None:
    sensor = Sensor(noise_position_m=1e-4, noise_orientation_deg=0.05, drop_probability=0.01)
    oMee = Kinematics(URDF).ee_pose(np.zeros(7))
    a = [PoseSensor(sensor, np.random.default_rng(7)).measure(oMee) for _ in range(2)]
    assert a[0] is not None and a[1] is not None
    np.testing.assert_array_equal(a[0][0], a[1][0])
    ps = PoseSensor(sensor, np.random.default_rng(8))
    samples = [ps.measure(oMee) for _ in range(20000)]
    kept = [s for s in samples if s is not None]
    assert 1 - len(kept) / len(samples) == pytest.approx(0.01, abs=0.003)
    p = np.array([s[0] for s in kept])
    assert np.std(p - oMee.translation, axis=0) == pytest.approx([1e-4] * 3, rel=0.05)
    q = kept[0][1]
    assert np.linalg.norm(q) == pytest.approx(1.0)


def test_no_noise_measures_the_truth() -> None:
    oMee = Kinematics(URDF).ee_pose(np.full(7, 0.2))
    measured = PoseSensor(Sensor(noise_position_m=0.0, noise_orientation_deg=0.0), np.random.default_rng()).measure(
        oMee
    )
    assert measured is not None
    np.testing.assert_array_equal(measured[0], oMee.translation)


def test_a_step_is_cut_along_its_direction_to_the_limit() -> None:
    q0 = np.zeros(3)
    q, limited = limit_step(q0, np.array([0.4, -0.2, 0.0]), 0.1)
    np.testing.assert_allclose(q, [0.1, -0.05, 0.0])
    assert limited
    q, limited = limit_step(q0, np.array([0.05, 0.0, 0.0]), 0.1)
    np.testing.assert_array_equal(q, [0.05, 0.0, 0.0])
    assert not limited
    assert limit_step(q0, np.array([4.0, 0.0, 0.0]), 0.0) == (pytest.approx([4.0, 0.0, 0.0]), False)  # 0: off
