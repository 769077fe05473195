"""Every controller against the emulator's own models in virtual time (no bus): what each is for, and
the options that go beyond the paper. The figures the project reports come from real runs."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pinocchio as pin
import pytest

import hil.kinematics
from hil.bus import SIM_DELAY_S
from hil.errors import ConfigError
from hil.kinematics import Kinematics, quat_xyzw
from hil.robot import ArmSpec, read_urdf
from hil.settings import override
from services.arm_emulator.profile import PROFILES, EmulatorProfile
from services.controller.interface import Measurement, Objective, joint_limit_pull
from services.controller.kalman import BaornnKalman
from services.controller.loop import ReferenceVelocity
from services.controller.registry import CONTROLLERS, MODEL_FREE, ControllerSettings, make_controller
from services.controller.secant import BaornnSecant
from services.simulation import SimulationResult, simulate
from services.trajectory.paths import circle, load_scenario, rectangle

ARM = ArmSpec.from_urdf(read_urdf())


def run(
    name: str,
    profile: EmulatorProfile,
    seconds: float = 12.0,
    settings: ControllerSettings | None = None,
    path: object = None,
    bus_delay_s: float = SIM_DELAY_S,
) -> SimulationResult:
    controller = make_controller(name, settings or ControllerSettings(), ARM, seed=1)
    return simulate(controller, path or rectangle(), profile, seconds, bus_delay_s=bus_delay_s)  # type: ignore[arg-type]


def rms_after(result: SimulationResult, t_s: float) -> float:
    steady = result.error[result.t >= t_s]
    return float(math.sqrt(np.mean(steady**2)))


def test_model_free_controllers_never_build_a_model(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_: object) -> None:
        raise AssertionError("a model-free controller built a kinematic model")

    monkeypatch.setattr(hil.kinematics.Kinematics, "__init__", refuse)
    for name in MODEL_FREE:
        make_controller(name, ControllerSettings(), ARM, seed=0)
    with pytest.raises(AssertionError):
        make_controller("pinv", ControllerSettings(), ARM, seed=0)


def test_the_faithful_algorithm_tracks_in_the_papers_conditions_and_not_under_speed_limits() -> None:
    """The paper's conditions have no bus: here a delay of 0.45 ms each way (with the default 1 ms the dead
    time of each probe costs it about 6 mm: docs/paper-reproduction.md)."""
    assert rms_after(run("baornn", PROFILES["ideal"], bus_delay_s=0.45e-3), 4.0) < 0.005
    assert rms_after(run("baornn", PROFILES["default"], seconds=6.0), 3.0) > 0.1  # each probe costs real time


@pytest.mark.parametrize(
    "name, profile, bound_m",
    [
        ("baornn-secant", "default", 0.005),
        ("baornn-secant", "harsh", 0.015),
        ("baornn-kalman", "default", 0.001),
        ("baornn-kalman", "harsh", 0.003),
        ("baornn-twin", "default", 0.001),
        ("baornn-twin", "harsh", 0.003),
        ("pinv", "default", 0.001),
        ("dls", "default", 0.001),
        ("broyden", "default", 0.005),
        ("broyden", "ideal", 0.001),  # re-probes after stalling at the singular home pose
    ],
)
def test_each_controller_tracks_the_rectangle_within_its_target(name: str, profile: str, bound_m: float) -> None:
    assert rms_after(run(name, PROFILES[profile]), 6.0) < bound_m


def test_the_secant_variant_wastes_little_motion() -> None:
    result = run("baornn-secant", PROFILES["default"])
    assert result.motions / result.steps < 1.5  # against 3.5 for Algorithm 1


def test_the_secant_variants_noise_estimate_is_the_median_of_its_latest_residuals() -> None:
    """It keeps its residuals sorted as they come (its estimate per step, no sort): the same as np.median
    of the latest 200, to the bit, duplicates and all."""
    secant = make_controller("baornn-secant", ControllerSettings(), ARM, 0)
    assert isinstance(secant, BaornnSecant)
    latest = list(secant.noise.residuals)
    rng = np.random.default_rng(1)
    for i in range(600):
        residual = 2e-7 if i % 7 == 0 else float(rng.random() * 1e-6)
        secant.noise.add(residual)
        latest = [*latest, residual][-200:]
        assert secant._noise() == math.sqrt(float(np.median(latest)) / 0.455), i


@functools.cache
def harsh(name: str, scenario: str, **kalman: float) -> float:
    """RMS error after 6 s of 12 s of `name` on the harsh profile, seed 1 (`kalman`: its settings)."""
    settings = override(ControllerSettings(), {"kalman": kalman}) if kalman else None
    return rms_after(run(name, PROFILES["harsh"], settings=settings, path=load_scenario(scenario)), 6.0)


@pytest.mark.parametrize("scenario", ["rectangle", "circle"])
def test_the_kalman_variant_holds_2_mm_in_harsh_and_beats_the_models(scenario: str) -> None:
    """The harsh profile's 1 mm noise and 5 ms latency, with no model: under 2 mm, and below pinv and dls,
    which have the nominal model (and its millimetres of calibration error) but chase each noisy sample."""
    kalman = harsh("baornn-kalman", scenario)
    assert kalman < 0.002
    assert kalman < harsh("pinv", scenario) and kalman < harsh("dls", scenario)
    assert kalman < 0.5 * harsh("baornn-secant", scenario)


def test_the_kalman_variants_filter_and_lead_are_what_hold_it() -> None:
    """Each alone taken away, the error grows: steps from the raw measurement chase the noise, and steps
    that aim at the last reference lag it by the latency."""
    kept = harsh("baornn-kalman", "circle")
    assert harsh("baornn-kalman", "circle", filtered=False) > 1.3 * kept
    assert harsh("baornn-kalman", "circle", lead_motions=0.0) > 1.3 * kept


def test_the_kalman_variant_spends_almost_no_motion_on_antennae() -> None:
    """Its Jacobian is learnt from its steps: once it tracks, it sends an antenna out only where the
    Jacobian has grown uncertain: in fewer than one step in ten, and a few in a hundred once it tracks."""
    controller = make_controller("baornn-kalman", ControllerSettings(), ARM, seed=1)
    assert isinstance(controller, BaornnKalman)
    result = simulate(controller, circle(), PROFILES["harsh"], 12.0)
    assert result.motions / result.steps < 1.1  # the approach from the home pose included
    assert rms_after(result, 6.0) < 0.002


@pytest.mark.parametrize("profile", ["ideal", "default"])
def test_the_kalman_variant_is_no_worse_than_the_secant_one_where_the_arm_is_easy(profile: str) -> None:
    errors = {name: rms_after(run(name, PROFILES[profile]), 6.0) for name in ("baornn-kalman", "baornn-secant")}
    assert errors["baornn-kalman"] <= errors["baornn-secant"]


def test_the_twin_corrects_its_calibration_bias() -> None:
    """With the harsh profile's calibration error the nominal model is millimetres off; the twin is not."""
    profile = dataclasses.replace(
        PROFILES["ideal"], calibration=PROFILES["harsh"].calibration, sensor=PROFILES["ideal"].sensor
    )
    assert rms_after(run("baornn-twin", profile, path=circle()), 4.0) < 0.0005


def test_an_orientation_weight_holds_the_flange_orientation_too() -> None:
    """A 6-D objective: position plus weighted orientation error, here with pinv on the nominal model."""
    kin = Kinematics(read_urdf())
    target = np.array([0.3, 0.4, 0.6])

    def pose(theta: np.ndarray) -> Measurement:
        oMee = kin.ee_pose(theta)
        return Measurement(oMee.translation.copy(), quat_xyzw(oMee.rotation))

    errors = {}
    for weight in (0.0, 0.2):
        settings = override(ControllerSettings(), {"pinv": {"objective": {"orientation_weight_m": weight}}})
        controller = make_controller("pinv", settings, ARM, seed=0)
        controller.reset(np.zeros(7), pose(np.zeros(7)))
        for _ in range(100):
            step = controller.step(target)
            with pytest.raises(StopIteration):
                step.send(pose(next(step)))
        oMee = kin.ee_pose(controller.theta)
        errors[weight] = (np.linalg.norm(oMee.translation - target), np.linalg.norm(pin.log3(oMee.rotation)))
    assert errors[0.2][0] < 1e-4 and errors[0.0][0] < 1e-4  # both reach the position
    assert errors[0.2][1] < 0.01 < errors[0.0][1]  # only the weighted one keeps the home orientation


def test_the_joint_limit_pull_points_back_inside() -> None:
    theta = ARM.upper - 0.1
    theta[0] = ARM.lower[0] + 0.05
    theta[3] = 0.0
    pull = joint_limit_pull(ARM, theta, 0.35)
    assert pull[0] > 0 and pull[1] < 0 and pull[3] == 0.0
    assert pull[1] == pytest.approx(-0.25)


def test_reference_velocity_is_estimated_from_stamped_samples() -> None:
    estimate = ReferenceVelocity(window_s=0.02)
    v = np.zeros(3)
    for k in range(50):
        v = estimate.update(k * 1_000_000, np.array([0.1 * k * 1e-3, 0.0, 0.0]))
    np.testing.assert_allclose(v, [0.1, 0.0, 0.0], atol=1e-9)


def test_every_controller_is_registered_and_settings_name_their_fields() -> None:
    assert set(CONTROLLERS) >= {"baornn", "baornn-secant", "baornn-kalman", "baornn-twin", "pinv", "dls", "broyden"}
    with pytest.raises(ConfigError) as info:
        override(ControllerSettings(), {"secant": {"memmory": 3}})
    assert info.value.field == "secant.memmory"
    with pytest.raises(ConfigError) as info:
        override(ControllerSettings(), {"kalman": {"uncertain": 0.0}})
    assert info.value.field == "kalman.uncertain"
    with pytest.raises(ConfigError) as info:
        override(ControllerSettings(), {"twin": {"iterations": 0}})
    assert info.value.field == "twin.iterations"
    with pytest.raises(ConfigError):
        Objective(velocity_weight=-1.0)
