"""A controller against the emulated arm and a reference path in one process, in virtual time, with no bus:
the components a run is made of (`services.arm_emulator.arm.Arm`, `services.controller.loop.ControlLoop`,
the trajectory's references) as nodes of the executor (`hil.executor`) in virtual time, as `hil up --clock
sim --compose all` runs them, without its recorder and its edge to Zenoh.

It makes controllers testable in seconds, and is what a run's own models cost (`hil bench`). For the
default bus delay and the same seed, its steps and errors are those of `hil up --clock sim` for the
rectangle and the circle.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from hil.bus import SIM_DELAY_S
from hil.clock import SIM_EPOCH_NS, VirtualClock
from hil.executor import Context, Delivery, Executor, Node
from hil.keys import Keys
from hil.messages import joint_state_layout, pose_layout
from services.arm_emulator.arm import arm_parts
from services.arm_emulator.node import ArmNode
from services.arm_emulator.profile import EmulatorProfile, Publishing
from services.controller.interface import Controller
from services.controller.loop import LoopConfig
from services.controller.matching import AckMatcher
from services.controller.node import CommandOut, ControlNode
from services.trajectory.node import TrajectoryNode
from services.trajectory.paths import Path3

__all__ = ["SimulationResult", "simulate"]

Vector = npt.NDArray[np.float64]
RATE_HZ = 1000.0
"""The trajectory's rate, as `hil trajectory` publishes by default."""


@dataclass(frozen=True)
class SimulationResult:
    t: Vector
    """Sensor tick times, s from the start."""
    error: Vector
    """True position error at each tick, against the reference due then, m."""
    steps: int
    motions: int
    compute_s: Vector
    """Wall time the controller spent computing in each step, in this process, s."""

    def rms(self, from_fraction: float = 0.2) -> float:
        steady = self.error[self.t >= from_fraction * self.t[-1]]
        return float(math.sqrt(np.mean(steady**2)))


@dataclass
class _Truth:
    """The arm's true flange position at each tick, from the samples it publishes."""

    name: str = "truth"
    stamps: list[int] = field(default_factory=list)
    positions: list[Vector] = field(default_factory=list)

    def start(self, ctx: Context) -> None:
        layout = pose_layout()

        def take(sample: Delivery) -> None:
            decoded = layout.decode(sample.payload)
            assert decoded is not None
            self.stamps.append(decoded[0])
            self.positions.append(decoded[1][:3])

        ctx.observe(Keys().truth_ee_pose, take)

    def close(self) -> int:
        return 0


def simulate(
    controller: Controller,
    path: Path3,
    profile: EmulatorProfile,
    duration_s: float,
    *,
    bus_delay_s: float = SIM_DELAY_S,
    max_rate_hz: float = 0.0,
    urdf: str | None = None,
    name: str = "controller",
) -> SimulationResult:
    """`controller` (called `name` in its statuses) tracking `path` on the arm of `profile` for
    `duration_s` of virtual time, each sample taking `bus_delay_s` between the two, commanding at most
    `max_rate_hz` times a second (0: as fast as the arm answers)."""
    keys, delay = Keys(), round(bus_delay_s * 1e9)
    # the arm's transforms and description are for viewers, and none looks here: the same motion and
    # measurements without them
    profile = dataclasses.replace(profile, publishing=Publishing(tf_rate_hz=0.0, description_period_s=3600.0))
    parts = arm_parts(profile, urdf)
    command = CommandOut(keys.command, joint_state_layout(parts.arm.joint_names, with_velocity=False))
    control = ControlNode(
        LoopConfig(name, keys.reference_pose, keys.joints, keys.ee_pose, max_rate_hz=max_rate_hz),
        lambda timer: controller, parts.arm,
        AckMatcher(), keys, delay, settle=False, command=command, log=logging.getLogger("simulation"),
    )  # fmt: skip
    arm = ArmNode(parts, profile, keys, delay)
    truth = _Truth()
    nodes: list[Node] = [
        arm,
        TrajectoryNode(path, keys, round(1e9 / RATE_HZ), None),
        control,
        truth,
    ]
    Executor(VirtualClock(SIM_EPOCH_NS, SIM_EPOCH_NS + round(duration_s * 1e9))).run(nodes)
    loop = control.loop
    assert loop is not None and control.command is not None
    t_ns = np.array(truth.stamps, dtype=np.int64) - SIM_EPOCH_NS
    reference = np.array([path.position(t * 1e-9) for t in t_ns])
    error: Vector = np.linalg.norm(np.array(truth.positions) - reference, axis=1)
    t_s: Vector = t_ns.astype(np.float64) * 1e-9
    return SimulationResult(t_s, error, loop.iteration, control.command.seq, np.array(loop.step_compute))
