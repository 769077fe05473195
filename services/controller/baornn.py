"""BAORNN, Algorithm 1 of the paper (eqs. 10-17): beetle-antennae search in joint space.

Model-free and Jacobian-free: the only feedback is the measured end-effector pose at each
configuration the arm is moved to. Every step moves the arm three or four times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from hil.errors import ConfigError
from hil.robot import ArmSpec
from services.controller.interface import Measurement, Objective, StepGenerator, StepResult, Vector

__all__ = ["STEP_RULES", "Baornn", "BaornnParams", "objective"]

STEP_RULES: Final = ("paper", "adaptive")


def objective(x_r: Vector, x: Vector) -> float:
    """g = ||x_r - x||^2 (eq. 8), m^2."""
    e = x_r - x
    return float(e @ e)


@dataclass(frozen=True)
class BaornnParams:
    c1: float = 1.0
    """Antenna length per metre of error, rad/m: lambda_k = c1 sqrt(g_k) (eq. 16)."""
    c2: float = 3.0
    """Step size over antenna length: delta_k = c2 lambda_k (eq. 17); the paper suggests [1, 3]."""
    normalize_direction: bool = True
    """Draw b uniformly on the unit sphere, as BAS does, so lambda is the probe's joint-space length."""
    step_rule: str = "paper"
    """`paper`: eqs. 16-17 as they stand. `adaptive`: both scaled by s_k, which grows by `grow` after an
    accepted step and shrinks by `shrink` after a rejected one (a 1/5th-success-style rule)."""
    grow: float = 1.5
    shrink: float = 0.5
    objective: Objective = field(default_factory=Objective)

    def __post_init__(self) -> None:
        for name in ("c1", "c2", "grow", "shrink"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(name, f"must be a positive number, got {value}")
        if self.step_rule not in STEP_RULES:
            raise ConfigError("step_rule", f"must be one of {', '.join(STEP_RULES)}, got {self.step_rule!r}")


class Baornn:
    """Algorithm 1. `theta` and `m` are the kept configuration theta_k and the pose measured there."""

    name = "baornn"

    def __init__(self, arm: ArmSpec, params: BaornnParams, rng: np.random.Generator) -> None:
        self.arm = arm
        self.params = params
        self.rng = rng
        self._theta = np.zeros(arm.dof)
        self.m = Measurement(np.zeros(3))
        self.scale = 1.0

    @property
    def theta(self) -> Vector:
        return self._theta

    def reset(self, theta: Vector, m: Measurement) -> None:
        self._theta = self.arm.saturate(np.asarray(theta, dtype=np.float64))
        self.m = m
        self.scale = 1.0

    def _direction(self) -> Vector:
        b = self.rng.standard_normal(self.arm.dof)
        if self.params.normalize_direction:
            b /= np.linalg.norm(b)
        return b

    def step(self, x_r: Vector) -> StepGenerator:
        P, p = self.arm.saturate, self.params
        theta_k = self._theta

        def g(m: Measurement, theta: Vector) -> float:
            return p.objective(x_r, m, self.arm, theta, theta_k)

        g_k = g(self.m, theta_k)
        b = self._direction()
        lam = self.scale * p.c1 * math.sqrt(g_k)  # eq. 16
        theta_left, theta_right = P(theta_k + lam * b), P(theta_k - lam * b)  # eqs. 10-11
        g_left = g((yield theta_left), theta_left)  # eq. 12
        g_right = g((yield theta_right), theta_right)
        delta = p.c2 * lam  # eq. 17
        theta_new = P(theta_k - delta * np.sign(g_left - g_right) * b)  # eq. 13
        m_new = yield theta_new
        g_new = g(m_new, theta_new)  # eq. 14
        accepted = g_new < g_k  # eq. 15
        if accepted:
            self._theta, self.m = theta_new, m_new
        else:
            self.m = yield theta_k  # move back; the arm is measured there afresh
        if p.step_rule == "adaptive":
            self.scale = min(self.scale * p.grow, 10.0) if accepted else max(self.scale * p.shrink, 1e-3)
        return StepResult(
            objective=g(self.m, self._theta),
            antenna_length=lam,
            step_size=delta,
            accepted=accepted,
            motions=3 if accepted else 4,
            g_left=g_left,
            g_right=g_right,
            g_new=g_new,
        )
