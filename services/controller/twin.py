"""baornn-twin: the paper's future work. The antennae are evaluated on a digital twin (the nominal URDF),
several search steps run per control period, only the chosen configuration is commanded, and the
measured pose corrects the twin's bias every period, so calibration error does not become tracking error.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hil.kinematics import Kinematics
from hil.robot import ArmSpec
from hil.settings import check_range
from services.controller.interface import Measurement, Objective, StepGenerator, StepResult, Vector, trust_region

__all__ = ["BaornnTwin", "TwinParams"]


@dataclass(frozen=True)
class TwinParams:
    c1: float = 1.0
    """Antenna length per metre of (twin) error, rad/m (eq. 16)."""
    c2: float = 3.0
    """Step size over antenna length (eq. 17)."""
    iterations: int = 40
    """Most Algorithm 1 steps on the twin per control period."""
    time_budget_s: float = 0.001
    """Search on the twin stops after this much time in a period, s (on the wall clock only: in virtual
    time the search is bounded by `iterations` alone, so that a run does not depend on the machine)."""
    tolerance_m: float = 1e-5
    """Search on the twin stops once its error is this small, m."""
    bias_smoothing: float = 0.2
    """Weight of the newest measured bias (measured pose minus the twin's) in its running estimate."""
    max_step_rad: float = 0.3
    """Trust region of the commanded move, rad."""
    objective: Objective = field(default_factory=Objective)

    def __post_init__(self) -> None:
        check_range("c1", self.c1, 1e-6, 1e3, "rad/m")
        check_range("c2", self.c2, 1e-6, 1e3)
        check_range("iterations", self.iterations, 1, 100_000)
        check_range("time_budget_s", self.time_budget_s, 0.0, 1.0, "s")
        check_range("tolerance_m", self.tolerance_m, 0.0, 1.0, "m")
        check_range("bias_smoothing", self.bias_smoothing, 1e-3, 1.0)
        check_range("max_step_rad", self.max_step_rad, 1e-4, 3.0, "rad")


class BaornnTwin:
    name = "baornn-twin"

    def __init__(
        self,
        arm: ArmSpec,
        twin: Kinematics,
        params: TwinParams,
        rng: np.random.Generator,
        timer: Callable[[], float] | None = time.perf_counter,
    ) -> None:
        """`timer` measures the time budget; None: no time budget, `params.iterations` alone (virtual time)."""
        self.arm, self.twin, self.params, self.rng = arm, twin, params, rng
        self.timer = timer
        self._theta = np.zeros(arm.dof)
        self.m = Measurement(np.zeros(3))
        self.bias = np.zeros(3)
        self.searched = 0

    @property
    def theta(self) -> Vector:
        return self._theta

    def reset(self, theta: Vector, m: Measurement) -> None:
        self._theta = self.arm.saturate(np.asarray(theta, dtype=np.float64))
        self.m = m
        self.bias = m.position - self.twin.ee_position(self._theta)

    def _search(self, target: Vector, theta: Vector) -> tuple[Vector, float]:
        """Algorithm 1 on the twin from theta towards target; returns the configuration and its g."""
        p, P = self.params, self.arm.saturate
        kin = self.twin

        def g(q: Vector) -> float:
            e = target - kin.ee_position(q)
            return float(e @ e) + p.objective.secondary(self.arm, q, self._theta)

        g_k = g(theta)
        timer = self.timer
        deadline = timer() + p.time_budget_s if timer is not None else math.inf
        self.searched = 0
        while self.searched < p.iterations and g_k > p.tolerance_m**2 and (timer is None or timer() < deadline):
            b = self.rng.standard_normal(self.arm.dof)
            b /= np.linalg.norm(b)
            lam = p.c1 * math.sqrt(g_k)
            g_left, g_right = g(P(theta + lam * b)), g(P(theta - lam * b))
            candidate = P(theta - p.c2 * lam * np.sign(g_left - g_right) * b)
            g_new = g(candidate)
            if g_new < g_k:
                theta, g_k = candidate, g_new
            self.searched += 1
        return theta, g_k

    def step(self, x_r: Vector) -> StepGenerator:
        p = self.params
        theta = self._theta
        measured_bias = self.m.position - self.twin.ee_position(theta)
        self.bias += p.bias_smoothing * (measured_bias - self.bias)
        chosen, _ = self._search(x_r - self.bias, theta)
        target = self.arm.saturate(theta + trust_region(chosen - theta, p.max_step_rad))
        self.m = yield target
        self._theta = target
        e = x_r - self.m.position
        return StepResult(
            objective=float(e @ e),
            antenna_length=math.nan,
            step_size=float(np.linalg.norm(target - theta)),
            accepted=True,
            motions=1,
        )
