"""Algorithm 1 on a kinematic plant: no bus, no latency; the plant is the test's, not the controller's."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import pytest

from hil.errors import ConfigError
from hil.kinematics import Kinematics
from hil.robot import ArmSpec, read_urdf
from services.controller.baornn import Baornn, BaornnParams, objective
from services.controller.interface import Measurement, Objective, StepResult

URDF = read_urdf()
ARM = ArmSpec.from_urdf(URDF)
PLANT = Kinematics(URDF)


def measure(theta: np.ndarray) -> Measurement:
    return Measurement(PLANT.ee_position(theta))


def run_step(controller: Baornn, x_r: np.ndarray, commanded: list[np.ndarray]) -> StepResult:
    step = controller.step(x_r)
    theta = next(step)
    while True:
        commanded.append(theta)
        try:
            theta = step.send(measure(theta))
        except StopIteration as done:
            return done.value


def start(seed: int = 0, **params: Any) -> Baornn:
    controller = Baornn(ARM, BaornnParams(**params), np.random.default_rng(seed))
    controller.reset(np.zeros(7), measure(np.zeros(7)))
    return controller


def test_each_step_probes_both_antennae_then_moves_three_or_four_times() -> None:
    controller = start()
    x_r = np.array([-0.5, 0.5, 0.6])
    for _ in range(50):
        theta_k = controller.theta.copy()
        g_k = objective(x_r, controller.m.position)
        commanded: list[np.ndarray] = []
        result = run_step(controller, x_r, commanded)
        lam = np.sqrt(g_k)  # c1 = 1
        assert result.antenna_length == pytest.approx(lam)
        assert result.step_size == pytest.approx(3 * lam)
        assert result.motions == len(commanded) in (3, 4)
        left, right = commanded[0], commanded[1]
        # theta_L and theta_R are symmetric about theta_k unless saturated (eq. 10)
        if (
            np.all(left < ARM.upper)
            and np.all(left > ARM.lower)
            and np.all(right < ARM.upper)
            and np.all(right > ARM.lower)
        ):
            np.testing.assert_allclose((left + right) / 2, theta_k, atol=1e-12)
            assert np.linalg.norm(left - theta_k) == pytest.approx(lam)
        if result.accepted:
            np.testing.assert_array_equal(controller.theta, commanded[2])
        else:
            np.testing.assert_array_equal(commanded[3], theta_k)  # moved back (eq. 15)
            np.testing.assert_array_equal(controller.theta, theta_k)


def test_the_objective_never_increases_for_a_fixed_target() -> None:
    controller = start(seed=3)
    x_r = np.array([0.3, 0.4, 0.5])
    g = [objective(x_r, controller.m.position)]
    for _ in range(400):
        g.append(run_step(controller, x_r, []).objective)
    assert all(b <= a for a, b in itertools.pairwise(g))
    assert g[-1] < 1e-6  # within 1 mm


def test_commands_stay_within_the_joint_limits() -> None:
    controller = start(seed=5, c1=4.0)  # long antennae, so eq. 11 has to clip
    commanded: list[np.ndarray] = []
    for _ in range(100):
        run_step(controller, np.array([0.0, -0.8, 0.2]), commanded)
    stacked = np.array(commanded)
    assert np.all(stacked <= ARM.upper) and np.all(stacked >= ARM.lower)
    assert np.any(np.isclose(stacked, ARM.upper) | np.isclose(stacked, ARM.lower))


def test_tracks_the_paper_rectangle_in_pure_kinematics() -> None:
    """Calibration against the shared notes: about 1000 steps/s gives sub-millimetre RMS after convergence."""
    from services.trajectory.paths import rectangle

    path = rectangle()
    controller = start(seed=1)
    errors = []
    t, dt = 0.0, 1e-3
    while t < 30.0:
        run_step(controller, path.position(t), [])
        t += dt
        errors.append((t, np.linalg.norm(controller.m.position - path.position(t))))
    steady = np.array([e for tt, e in errors if tt > 6.0])
    assert np.sqrt(np.mean(steady**2)) < 2e-3


def test_the_same_seed_gives_the_same_steps() -> None:
    runs = []
    for _ in range(2):
        controller = start(seed=11)
        commanded: list[np.ndarray] = []
        for _ in range(20):
            run_step(controller, np.array([0.2, 0.5, 0.5]), commanded)
        runs.append(np.array(commanded))
    np.testing.assert_array_equal(runs[0], runs[1])


@pytest.mark.parametrize("field, value", [("c1", 0.0), ("c2", -1.0), ("c1", float("nan")), ("step_rule", "lucky")])
def test_bad_hyper_parameters_are_refused(field: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=field):
        BaornnParams(**{field: value})


def test_the_adaptive_step_rule_reaches_a_fixed_target_too() -> None:
    controller = start(seed=2, step_rule="adaptive")
    x_r = np.array([0.3, 0.4, 0.5])
    for _ in range(400):
        result = run_step(controller, x_r, [])
    assert result.objective < 1e-6 and controller.scale != 1.0


def test_a_joint_velocity_penalty_takes_shorter_steps() -> None:
    x_r = np.array([0.3, 0.4, 0.5])
    travel = {}
    for mu in (0.0, 1.0):
        controller = start(seed=4, objective=Objective(velocity_weight=mu))
        path = [controller.theta.copy()]
        for _ in range(150):
            run_step(controller, x_r, [])
            path.append(controller.theta.copy())
        travel[mu] = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    assert travel[1.0] < travel[0.0]
