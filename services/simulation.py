"""The emulator's own models run in one process, in virtual time, against a controller.

No bus and no wall clock: each command arrives `bus_delay_s` after it is sent, acts after the
profile's latency, moves at the velocity limits, and is measured at the first sensor tick at which
the arm has reached it, exactly as `hil emulator` does. It makes controllers testable in milliseconds
and is how their designs were explored; the figures the project reports come from real runs.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from hil.robot import ArmSpec, read_urdf
from services.arm_emulator.model import Motion, PoseSensor, true_kinematics
from services.arm_emulator.profile import EmulatorProfile
from services.controller.interface import Controller, Measurement
from services.trajectory.paths import Path3

__all__ = ["SimulationResult", "simulate"]

Vector = npt.NDArray[np.float64]


@dataclass(frozen=True)
class SimulationResult:
    t: Vector
    """Sensor tick times, s."""
    error: Vector
    """True position error at each tick, m."""
    steps: int
    motions: int
    compute_s: Vector
    """Wall time the controller spent computing in each step, in this process, s."""

    def rms(self, from_fraction: float = 0.2) -> float:
        steady = self.error[self.t >= from_fraction * self.t[-1]]
        return float(math.sqrt(np.mean(steady**2)))


def simulate(
    controller: Controller,
    path: Path3,
    profile: EmulatorProfile,
    duration_s: float,
    *,
    bus_delay_s: float = 0.45e-3,
    think_s: float = 1e-4,
    urdf: str | None = None,
) -> SimulationResult:
    text = read_urdf(urdf)
    arm = ArmSpec.from_urdf(text)
    rng = np.random.default_rng(profile.seed)
    motion = Motion(arm, np.zeros(arm.dof), profile.actuation, rng)
    sensor = PoseSensor(profile.sensor, rng)
    truth, offsets = true_kinematics(text, profile.calibration)
    period = profile.sensor.period_ns
    bus, think = round(bus_delay_s * 1e9), round(think_s * 1e9)
    sensor_latency = round(profile.sensor.latency_s * 1e9)
    end = round(duration_s * 1e9)
    times: list[float] = []
    errors: list[float] = []
    tick = 0

    def visit(k: int) -> Measurement | None:
        """Advance the arm to tick k, log its error, and return what the sensor measured there."""
        t_k = k * period
        motion.advance(t_k)
        oMee = truth.ee_pose(motion.position(t_k) + offsets)
        times.append(t_k * 1e-9)
        errors.append(float(np.linalg.norm(oMee.translation - path.position(t_k * 1e-9))))
        measured = sensor.measure(oMee)
        return None if measured is None else Measurement(*measured)

    first = None
    while first is None:
        first = visit(tick)
        tick += 1
    controller.reset(np.zeros(arm.dof), first)
    t = tick * period
    steps = motions = seq = 0
    compute: list[float] = []
    while t < end:
        step = controller.step(path.position(max(0, t - bus) * 1e-9))
        spent = 0.0
        try:
            started = time.perf_counter()
            theta = next(step)
            spent += time.perf_counter() - started
            while True:
                t += think
                arrival = t + bus
                motion.submit(arrival, seq, theta)
                while True:  # every tick until the one that measures the arm at its target
                    m = visit(tick)
                    t_k = tick * period
                    tick += 1
                    if t_k >= arrival and motion.reached_seq(t_k) == seq and m is not None:
                        break
                t = max(t, t_k + sensor_latency + bus)
                seq += 1
                motions += 1
                started = time.perf_counter()
                theta = step.send(m)
                spent += time.perf_counter() - started
        except StopIteration:
            spent += time.perf_counter() - started
            compute.append(spent)
            steps += 1
    return SimulationResult(np.array(times), np.array(errors), steps, motions, np.array(compute))
