"""The arm emulator process: the iiwa 14 behind the arm-endpoint contract of `schemas/README.md`."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil import injection, rmw
from hil.bus import BusConfig
from hil.errors import ConfigError
from hil.executor import Node
from hil.injection import Injection
from hil.robot import ArmSpec, read_urdf
from services.arm_emulator.arm import arm_parts
from services.arm_emulator.model import Vector
from services.arm_emulator.node import ArmNode, RosTopics
from services.arm_emulator.profile import PROFILES, EmulatorProfile, load_profile

__all__ = ["EmulatorConfig", "add_arguments", "config_from_args", "prepare"]

NAME = "emulator"


@dataclass(frozen=True)
class EmulatorConfig:
    profile: EmulatorProfile = field(default_factory=lambda: PROFILES["default"])
    urdf: str | None = None
    """Path of the arm's nominal URDF; None for the project's iiwa 14."""
    inject_state: Injection = field(default_factory=Injection)
    """Bus faults on the joint states and poses published (the truth is left alone)."""
    inject_commands: Injection = field(default_factory=Injection)
    """Bus faults on the commands received, before they are checked."""
    state_file: str | None = None
    """Where the joint positions are kept while running, and taken from at start: a restarted emulator
    holds the arm where it was, as a real arm's absolute encoders do when its driver restarts."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", default="default", help=f"{', '.join(PROFILES)} (default %(default)s)")
    parser.add_argument("--config", metavar="FILE", help="TOML or YAML file overriding fields of the profile")
    parser.add_argument("--seed", type=int, help="seed of latency jitter, noise and drops (default: the profile's)")
    parser.add_argument("--urdf", help="nominal URDF of the arm (default: the project's iiwa 14)")
    parser.add_argument(
        "--state-file",
        metavar="FILE",
        help="keep the joint positions in FILE and start from them, so a restart holds the arm where it was",
    )
    injection.add_arguments(parser)


def config_from_args(args: argparse.Namespace) -> EmulatorConfig:
    profile = load_profile(args.profile, args.config)
    if args.seed is not None:
        profile = dataclasses.replace(profile, seed=args.seed)
    state, commands = injection.from_args(args)
    return EmulatorConfig(
        profile=profile, urdf=args.urdf, inject_state=state, inject_commands=commands, state_file=args.state_file
    )


def read_held_position(path: Path, arm: ArmSpec, log: logging.Logger) -> Vector | None:
    """The joint positions a state file holds, saturated into the limits; None (and why, logged) if there
    are none to trust."""
    if not path.exists():
        return None
    try:
        q = np.asarray(json.loads(path.read_text())["position"], dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("state file %s unreadable (%s): starting at home", path, type(exc).__name__)
        return None
    if q.shape != (arm.dof,) or not np.all(np.isfinite(q)):
        log.warning("state file %s holds no %d finite joint positions: starting at home", path, arm.dof)
        return None
    return arm.saturate(q)


def prepare(config: EmulatorConfig, bus: BusConfig) -> list[Node]:
    log = logging.getLogger(NAME)
    profile = config.profile
    state_file = Path(config.state_file) if config.state_file else None
    held = read_held_position(state_file, ArmSpec.from_urdf(read_urdf(config.urdf)), log) if state_file else None
    if held is not None:
        log.info("holding the arm where it was: %s", np.array2string(held, precision=4))
    parts = arm_parts(profile, config.urdf, held)
    if bus.clock == "sim" and (config.inject_state.active or config.inject_commands.active):
        raise ConfigError("inject", "bus faults run on the wall clock: not with --clock sim")
    if bus.clock == "sim" and round(bus.sim_delay_s * 1e9) == 0 and parts.motion.min_latency_ns() == 0:
        raise ConfigError(
            "sim_delay", f"the {profile.name} profile has no actuation latency: with no bus delay either, "
            "a probe would take no virtual time (give --sim-delay above 0)"
        )  # fmt: skip
    ros = None
    if bus.wire == "rmw_zenoh":
        names = bus.ros_names()
        ros = RosTopics(names.key(rmw.COMMAND_ARRAY), rmw.EXTRA_TOPICS[rmw.COMMAND_ARRAY][1], names.key(rmw.TF_STATIC))
    node = ArmNode(
        parts, profile, bus.keys(), round(bus.sim_delay_s * 1e9), state_file,
        config.inject_state, config.inject_commands, ros,
    )  # fmt: skip
    return [node]
