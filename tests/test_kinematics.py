"""The project's URDF against the public facts: limits, home pose, and an independent DH model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.kinematics import Kinematics
from hil.robot import ArmSpec, read_urdf

URDF = read_urdf()

# Standard DH of the iiwa 14 (a = 0, no offsets): d_i and alpha_i.
DH_D = [0.36, 0.0, 0.42, 0.0, 0.4, 0.0, 0.126]
DH_ALPHA = [-math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, math.pi / 2, 0.0]


def dh_forward(q: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    for theta, d, alpha in zip(q, DH_D, DH_ALPHA, strict=True):
        ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
        T = T @ np.array([[ct, -st * ca, st * sa, 0.0], [st, ct * ca, -ct * sa, 0.0], [0.0, sa, ca, d], [0, 0, 0, 1]])
    return T


def test_joint_names_and_limits_match_the_data_sheet() -> None:
    arm = ArmSpec.from_urdf(URDF)
    assert arm.joint_names == tuple(f"iiwa_joint_{i}" for i in range(1, 8))
    np.testing.assert_allclose(np.degrees(arm.upper), [170, 120, 170, 120, 170, 120, 175], atol=1e-3)
    np.testing.assert_allclose(arm.lower, -arm.upper)
    np.testing.assert_allclose(np.degrees(arm.velocity), [85, 85, 100, 75, 130, 135, 135], atol=1e-3)


def test_home_flange_is_at_1306_mm_above_the_base() -> None:
    oMee = Kinematics(URDF).ee_pose(np.zeros(7))
    np.testing.assert_allclose(oMee.translation, [0.0, 0.0, 1.306], atol=1e-12)
    np.testing.assert_allclose(oMee.rotation, np.eye(3), atol=1e-12)


def test_forward_kinematics_matches_the_dh_table() -> None:
    kin = Kinematics(URDF)
    arm = ArmSpec.from_urdf(URDF)
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.uniform(arm.lower, arm.upper)
        np.testing.assert_allclose(kin.ee_position(q), dh_forward(q)[:3, 3], atol=1e-12)


def test_saturation_clips_each_joint_into_its_limits() -> None:
    arm = ArmSpec.from_urdf(URDF)
    theta = np.array([4.0, -4.0, 0.5, 2.5, -3.0, 0.0, 3.1])
    clipped = arm.saturate(theta)
    assert np.all(clipped <= arm.upper) and np.all(clipped >= arm.lower)
    assert clipped[2] == 0.5 and clipped[0] == arm.upper[0] and clipped[1] == arm.lower[1]


@pytest.mark.parametrize(
    "urdf, field",
    [
        ("<robot", "urdf"),
        ('<robot name="x"><joint name="j" type="revolute"><parent link="a"/></joint></robot>', "urdf"),
    ],
)
def test_a_broken_urdf_is_refused_naming_the_field(urdf: str, field: str) -> None:
    from hil.errors import ConfigError

    with pytest.raises(ConfigError) as info:
        ArmSpec.from_urdf(urdf)
    assert info.value.field == field


def test_link_poses_cover_every_link_below_the_world() -> None:
    kin = Kinematics(URDF)
    assert kin.link_names == [f"iiwa_link_{i}" for i in range(8)] + ["iiwa_link_ee"]
    heights = [M.translation[2] for M in kin.link_poses(np.zeros(7))]
    np.testing.assert_allclose(heights, [0.0, 0.1575, 0.36, 0.5645, 0.78, 0.9645, 1.18, 1.261, 1.306], atol=1e-12)
