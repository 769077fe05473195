"""What every controller offers the control loop, kept free of I/O.

A controller step is a generator: it yields each joint configuration it wants the arm moved to and
receives the measured end-effector position there, so the same code runs against a Zenoh arm, a
kinematic plant in a unit test, or a recording.
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

__all__ = ["Controller", "StepGenerator", "StepResult", "Vector"]

Vector = npt.NDArray[np.float64]


@dataclass(frozen=True)
class StepResult:
    """The outcome of one control step, published on `<ns>/controller/status`."""

    objective: float
    """g at the configuration kept after the step, m^2."""
    antenna_length: float
    """lambda_k, rad."""
    step_size: float
    """delta_k, rad."""
    accepted: bool
    motions: int
    """Arm motions the step commanded."""
    g_left: float = float("nan")
    g_right: float = float("nan")
    g_new: float = float("nan")


StepGenerator = Generator[Vector, Vector, StepResult]
"""Yields a joint configuration to move to (rad), receives the measured position there (m)."""


class Controller(Protocol):
    @property
    def theta(self) -> Vector:
        """The configuration the controller holds, rad."""

    def reset(self, theta: Vector, x: Vector) -> None:
        """Start from the measured configuration theta and end-effector position x."""

    def step(self, x_r: Vector) -> StepGenerator:
        """One control step towards the reference position x_r."""
