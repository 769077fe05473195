"""The emulated arm without a bus: latency, saturation and sensor noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.errors import ConfigError
from hil.kinematics import Kinematics
from hil.robot import ArmSpec, read_urdf
from services.arm_emulator.model import Actuator, EmulatorParams, PoseSensor

ARM = ArmSpec.from_urdf(read_urdf())
MS = 1_000_000


def test_a_command_takes_effect_after_the_latency_and_not_before() -> None:
    actuator = Actuator(ARM, np.zeros(7), latency_s=1e-3)
    actuator.submit(10 * MS, seq=5, q_cmd=np.full(7, 0.1))
    actuator.advance(10 * MS + MS - 1)
    assert actuator.applied_seq == -1 and np.all(actuator.q == 0.0)  # holds home until the first command
    actuator.advance(11 * MS)
    assert actuator.applied_seq == 5
    np.testing.assert_array_equal(actuator.q, np.full(7, 0.1))


def test_commands_apply_in_order_and_are_saturated() -> None:
    actuator = Actuator(ARM, np.zeros(7), latency_s=0.0)
    actuator.submit(0, 1, np.full(7, 10.0))
    actuator.submit(1, 2, np.full(7, -10.0))
    actuator.advance(0)
    np.testing.assert_array_equal(actuator.q, ARM.upper)
    actuator.advance(1)
    np.testing.assert_array_equal(actuator.q, ARM.lower)
    assert (actuator.applied_seq, actuator.applied) == (2, 2)


def test_sensor_noise_has_the_configured_spread_and_is_seeded() -> None:
    params = EmulatorParams(noise_position_m=1e-4, noise_orientation_rad=math.radians(0.05))
    oMee = Kinematics(read_urdf()).ee_pose(np.zeros(7))
    samples = [PoseSensor(params, np.random.default_rng(7)).measure(oMee) for _ in range(2)]
    np.testing.assert_array_equal(samples[0][0], samples[1][0])
    sensor = PoseSensor(params, np.random.default_rng(8))
    p = np.array([sensor.measure(oMee)[0] for _ in range(4000)])
    assert np.std(p - oMee.translation, axis=0) == pytest.approx([1e-4] * 3, rel=0.1)
    q = sensor.measure(oMee)[1]
    assert np.linalg.norm(q) == pytest.approx(1.0)
    assert 2 * math.acos(min(1.0, abs(q[3]))) < math.radians(0.5)


def test_no_noise_measures_the_truth() -> None:
    oMee = Kinematics(read_urdf()).ee_pose(np.full(7, 0.2))
    p, _ = PoseSensor(EmulatorParams(noise_position_m=0.0, noise_orientation_rad=0.0), np.random.default_rng()).measure(
        oMee
    )
    np.testing.assert_array_equal(p, oMee.translation)


@pytest.mark.parametrize(
    "field, kwargs",
    [
        ("latency", {"latency_s": -1e-3}),
        ("sensor_rate", {"sensor_rate_hz": 0.0}),
        ("noise_position", {"noise_position_m": float("nan")}),
        ("noise_orientation", {"noise_orientation_rad": 2.0}),
    ],
)
def test_out_of_range_settings_are_refused_naming_the_field(field: str, kwargs: dict[str, float]) -> None:
    with pytest.raises(ConfigError) as info:
        EmulatorParams(**kwargs)
    assert info.value.field == field
