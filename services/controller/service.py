"""The controller process: runs a controller against the arm over the bus, one probe at a time.

Each configuration a step asks for is commanded with a fresh sequence number and paired with the pose
measured after it: by the arm's acknowledgement (`--match ack`, the contract's attachment) or, for an
arm that gives none, by waiting for its joint state to settle at the target (`--match settle`).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

import numpy as np
import numpy.typing as npt

from hil import rmw
from hil.bus import BusConfig
from hil.codec import codec, typestore
from hil.errors import ConfigError
from hil.executor import Node
from hil.messages import joint_state_layout
from hil.robot import ArmSpec, read_urdf
from hil.settings import override, read_settings
from services.controller.interface import Controller
from services.controller.loop import LoopConfig
from services.controller.matching import MATCHING, AckMatcher, Matcher, SettleMatcher
from services.controller.node import CommandOut, ControlNode
from services.controller.registry import CONTROLLERS, DEFAULT_CONTROLLER, ControllerSettings, make_controller

__all__ = ["ControllerConfig", "add_arguments", "config_from_args", "prepare"]

NAME = "controller"


COMMAND_FORMS: Final = ("joint_state", "array")


@dataclass(frozen=True)
class ControllerConfig:
    controller: str = DEFAULT_CONTROLLER
    settings: ControllerSettings = field(default_factory=ControllerSettings)
    seed: int = 0
    urdf: str | None = None
    """URDF to read joint names and limits from (never the kinematics); None for the project's iiwa 14."""
    match: str | None = None
    """How a pose is paired with the command before it: `ack` or `settle`; None for the wire's own (`ack`
    on the hil wire, `settle` on rmw_zenoh's, which carries no acknowledgement)."""
    settle_tolerance_rad: float = 1e-3
    """With `settle`: the joint state is at the target when every joint is this close, rad."""
    measurement_timeout_s: float = 0.1
    """Wait for the pose after a command, beyond the motion time the velocity limits imply, s."""
    retries: int = 3
    """Re-sends of one command before the step is abandoned and the controller resynchronises."""
    lead_s: float = 0.0
    """Aim at the reference this far ahead, extrapolated from its measured velocity, s (latency compensation)."""
    max_rate_hz: float = 0.0
    """Start control steps at most this often, as a fixed-period interface does (KUKA FRI: 1 to 10 ms);
    0: each step starts as soon as the one before it ends."""
    command_as: str = "joint_state"
    """`joint_state` (sensor_msgs/JointState with the joint names), or on the rmw_zenoh wire `array`: a
    std_msgs/Float64MultiArray in joint order on `/forward_position_controller/commands`, as a
    ros2_control forward_position_controller takes it."""

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ConfigError("controller", f"must be one of {', '.join(CONTROLLERS)}, got {self.controller!r}")
        if not (math.isfinite(self.lead_s) and 0.0 <= self.lead_s <= 1.0):
            raise ConfigError("lead", f"must be within [0, 1] s, got {self.lead_s}")
        if not (math.isfinite(self.max_rate_hz) and 0.0 <= self.max_rate_hz <= 100_000.0):
            raise ConfigError("max_rate", f"must be within [0, 100000] Hz, got {self.max_rate_hz}")
        if self.command_as not in COMMAND_FORMS:
            raise ConfigError("command_as", f"must be one of {', '.join(COMMAND_FORMS)}, got {self.command_as!r}")
        if self.match is not None and self.match not in MATCHING:
            raise ConfigError("match", f"must be one of {', '.join(MATCHING)}, got {self.match!r}")
        for name in ("settle_tolerance_rad", "measurement_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(name, f"must be positive, got {value}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = ControllerConfig()
    parser.add_argument("--controller", choices=CONTROLLERS, default=d.controller, help="(default %(default)s)")
    parser.add_argument(
        "--controller-config",
        metavar="FILE",
        help="TOML or YAML file overriding hyper-parameters, by controller section (baornn, secant, twin, ...)",
    )
    parser.add_argument("--c1", type=float, help="baornn: antenna length per metre of error, rad/m (eq. 16)")
    parser.add_argument("--c2", type=float, help="baornn: step size over antenna length (eq. 17)")
    parser.add_argument(
        "--lead", type=float, default=d.lead_s, help="aim at the reference this far ahead, s (default %(default)s)"
    )
    parser.add_argument(
        "--max-rate",
        type=float,
        default=d.max_rate_hz,
        metavar="HZ",
        help="start steps at most this often, Hz (default 0: as fast as measurements come)",
    )
    parser.add_argument("--seed", type=int, default=d.seed, help="seed of the search directions (default %(default)s)")
    parser.add_argument("--urdf", help="URDF for joint names and limits (default: the project's iiwa 14)")
    parser.add_argument(
        "--match",
        choices=MATCHING,
        default=d.match,
        help="pair a pose with its command by acknowledgement or by the joint state settling "
        "(default: ack, or settle with --wire rmw_zenoh)",
    )
    parser.add_argument(
        "--command-as",
        choices=COMMAND_FORMS,
        default=d.command_as,
        help="send commands as JointState, or (with --wire rmw_zenoh) as the Float64MultiArray a ros2_control "
        "forward_position_controller takes (default %(default)s)",
    )
    parser.add_argument(
        "--settle-tolerance",
        type=float,
        default=d.settle_tolerance_rad,
        help="with --match settle: joint distance to the target that counts as arrived, rad (default %(default)s)",
    )
    parser.add_argument(
        "--measurement-timeout",
        type=float,
        default=d.measurement_timeout_s,
        help="wait for a pose beyond the motion time, s, before re-sending (default %(default)s)",
    )


def config_from_args(args: argparse.Namespace) -> ControllerConfig:
    settings = ControllerSettings()
    if args.controller_config:
        settings = override(settings, read_settings(args.controller_config))
    paper = {k: v for k, v in (("c1", args.c1), ("c2", args.c2)) if v is not None}
    if paper:
        settings = override(settings, {"baornn": paper})
    return ControllerConfig(
        controller=args.controller,
        settings=settings,
        lead_s=args.lead,
        max_rate_hz=args.max_rate,
        seed=args.seed,
        urdf=args.urdf,
        match=args.match,
        command_as=args.command_as,
        settle_tolerance_rad=args.settle_tolerance,
        measurement_timeout_s=args.measurement_timeout,
    )


def make_matcher(config: ControllerConfig, arm: ArmSpec) -> Matcher:
    if config.match == "settle":
        return SettleMatcher(arm.joint_names, config.settle_tolerance_rad)
    return AckMatcher()


class PositionArray:
    """A command as a ros2_control forward_position_controller takes it: the positions in joint order,
    with no stamp (the arm takes it as it comes)."""

    def __init__(self) -> None:
        self._codec = codec(rmw.EXTRA_TOPICS[rmw.COMMAND_ARRAY][1])
        self._layout = typestore().types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)

    def encode(self, t_ns: int, values: npt.ArrayLike) -> bytes:
        return self._codec.encode(self._codec.cls(layout=self._layout, data=np.asarray(values, dtype=np.float64)))


def prepare(config: ControllerConfig, bus: BusConfig) -> list[Node]:
    log = logging.getLogger(NAME)
    if config.match is None:
        config = dataclasses.replace(config, match="settle" if bus.wire == "rmw_zenoh" else "ack")
    elif config.match == "ack" and bus.wire == "rmw_zenoh":
        raise ConfigError("match", "the rmw_zenoh wire carries no acknowledgement of commands: use --match settle")
    if config.command_as == "array" and bus.wire != "rmw_zenoh":
        raise ConfigError("command_as", "array commands are ros2_control's: give --wire rmw_zenoh")
    urdf = read_urdf(config.urdf)
    arm = ArmSpec.from_urdf(urdf)
    make_controller(config.controller, config.settings, arm, config.seed, urdf)  # a bad setting is refused now
    keys = bus.keys()
    if config.command_as == "array":
        command = CommandOut(bus.ros_names().key(rmw.COMMAND_ARRAY), PositionArray())
    else:
        command = CommandOut(keys.command, joint_state_layout(arm.joint_names, with_velocity=False))
    loop = LoopConfig(
        name=config.controller, reference_key=keys.reference_pose, joints_key=keys.joints, pose_key=keys.ee_pose,
        measurement_timeout_s=config.measurement_timeout_s, retries=config.retries, lead_s=config.lead_s,
        max_rate_hz=config.max_rate_hz,
    )  # fmt: skip

    def make(timer: Callable[[], float] | None) -> Controller:
        return make_controller(config.controller, config.settings, arm, config.seed, urdf, timer=timer)

    node = ControlNode(
        loop, make, arm, make_matcher(config, arm), keys, round(bus.sim_delay_s * 1e9), config.match == "settle",
        command, log,
    )  # fmt: skip
    return [node]
