"""The names of the controllers, apart from their code: a launcher checks `--controller` without
loading the controllers (and Pinocchio with them)."""

from __future__ import annotations

from typing import Final

__all__ = ["CONTROLLERS", "DEFAULT_CONTROLLER", "MODEL_FREE"]

CONTROLLERS: Final = ("baornn", "baornn-secant", "baornn-kalman", "baornn-twin", "pinv", "dls", "broyden")
MODEL_FREE: Final = frozenset({"baornn", "baornn-secant", "baornn-kalman", "broyden"})
"""Controllers that use no kinematic model: joint names and limits only, and the measured pose."""
DEFAULT_CONTROLLER: Final = "baornn-kalman"
