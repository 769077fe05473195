"""The controllers `hil controller --controller NAME` can run, with their settings."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hil.errors import ConfigError
from hil.kinematics import Kinematics
from hil.robot import ArmSpec, read_urdf
from services.controller.baornn import Baornn, BaornnParams
from services.controller.interface import Controller
from services.controller.jacobian import Broyden, BroydenParams, ResolvedRate, ResolvedRateParams
from services.controller.kalman import BaornnKalman, KalmanParams
from services.controller.names import CONTROLLERS, DEFAULT_CONTROLLER, MODEL_FREE
from services.controller.secant import BaornnSecant, SecantParams
from services.controller.twin import BaornnTwin, TwinParams

__all__ = ["CONTROLLERS", "DEFAULT_CONTROLLER", "MODEL_FREE", "ControllerSettings", "make_controller"]


@dataclass(frozen=True)
class ControllerSettings:
    """Hyper-parameters of every controller; a TOML or YAML file overrides any of them by section."""

    baornn: BaornnParams = field(default_factory=BaornnParams)
    secant: SecantParams = field(default_factory=SecantParams)
    kalman: KalmanParams = field(default_factory=KalmanParams)
    twin: TwinParams = field(default_factory=TwinParams)
    pinv: ResolvedRateParams = field(default_factory=ResolvedRateParams)
    dls: ResolvedRateParams = field(default_factory=lambda: ResolvedRateParams(damping_m=0.05))
    broyden: BroydenParams = field(default_factory=BroydenParams)


def make_controller(
    name: str,
    settings: ControllerSettings,
    arm: ArmSpec,
    seed: int,
    urdf: str | None = None,
    timer: Callable[[], float] | None = None,
) -> Controller:
    """Controller `name`; the model-based ones get the nominal kinematics of `urdf` (the project's if None).
    `timer` measures the time budget that bounds a step (`baornn-twin`'s), s: the clock's stopwatch
    (`hil.executor.Context.stopwatch`); with none, only iteration counts do, as in virtual time."""
    rng = np.random.default_rng(seed)
    if name == "baornn":
        return Baornn(arm, settings.baornn, rng)
    if name == "baornn-secant":
        return BaornnSecant(arm, settings.secant, rng)
    if name == "baornn-kalman":
        return BaornnKalman(arm, settings.kalman, rng)
    if name == "broyden":
        return Broyden(arm, settings.broyden)
    model = Kinematics(urdf if urdf is not None else read_urdf())
    if name == "baornn-twin":
        return BaornnTwin(arm, model, settings.twin, rng, timer=timer)
    if name in ("pinv", "dls"):
        return ResolvedRate(name, arm, model, getattr(settings, name))
    raise ConfigError("controller", f"must be one of {', '.join(CONTROLLERS)}, got {name!r}")
