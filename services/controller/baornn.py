"""BAORNN, Algorithm 1 of the paper (eqs. 10-17): beetle-antennae search in joint space.

Model-free and Jacobian-free: the only feedback is the measured end-effector position at each
configuration the arm is moved to. Every step moves the arm three or four times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil.errors import ConfigError
from hil.robot import ArmSpec
from services.controller.interface import StepGenerator, StepResult, Vector

__all__ = ["Baornn", "BaornnParams", "objective"]


def objective(x_r: Vector, x: Vector) -> float:
    """g = ||x_r - x||^2 (eq. 8), m^2."""
    e = x_r - x
    return float(e @ e)


@dataclass(frozen=True)
class BaornnParams:
    c1: float = 1.0
    """Antenna length per metre of position error, rad/m (eq. 16)."""
    c2: float = 3.0
    """Step size over antenna length (eq. 17); the paper suggests [1, 3]."""
    normalize_direction: bool = True
    """Draw b uniformly on the unit sphere, as BAS does, so lambda is the probe's joint-space length."""

    def __post_init__(self) -> None:
        for name in ("c1", "c2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(name, f"must be a positive number, got {value}")


class Baornn:
    """Algorithm 1. `theta` and `x` are the kept configuration theta_k and its measured position."""

    def __init__(self, arm: ArmSpec, params: BaornnParams, rng: np.random.Generator) -> None:
        self.arm = arm
        self.params = params
        self.rng = rng
        self._theta = np.zeros(arm.dof)
        self.x = np.zeros(3)

    @property
    def theta(self) -> Vector:
        return self._theta

    def reset(self, theta: Vector, x: Vector) -> None:
        self._theta = self.arm.saturate(np.asarray(theta, dtype=np.float64))
        self.x = np.asarray(x, dtype=np.float64)

    def _direction(self) -> Vector:
        b = self.rng.standard_normal(self.arm.dof)
        if self.params.normalize_direction:
            b /= np.linalg.norm(b)
        return b

    def step(self, x_r: Vector) -> StepGenerator:
        P = self.arm.saturate
        theta_k = self._theta
        g_k = objective(x_r, self.x)
        b = self._direction()
        lam = self.params.c1 * math.sqrt(g_k)  # eq. 16
        g_left = objective(x_r, (yield P(theta_k + lam * b)))  # eqs. 10-12
        g_right = objective(x_r, (yield P(theta_k - lam * b)))
        delta = self.params.c2 * lam  # eq. 17
        theta_new = P(theta_k - delta * np.sign(g_left - g_right) * b)  # eq. 13
        x_new = yield theta_new
        g_new = objective(x_r, x_new)  # eq. 14
        if g_new < g_k:  # eq. 15
            self._theta, self.x = theta_new, x_new
            motions = 3
        else:
            self.x = yield theta_k  # move back; the arm is measured there afresh
            motions = 4
        return StepResult(
            objective=objective(x_r, self.x),
            antenna_length=lam,
            step_size=delta,
            accepted=motions == 3,
            motions=motions,
            g_left=g_left,
            g_right=g_right,
            g_new=g_new,
        )
