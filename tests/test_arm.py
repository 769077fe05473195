"""The emulator as a component (`services.arm_emulator.arm.Arm`), on its events, without a bus: commands in
at the times they arrive, samples out at the times they are due, faults for what it refuses."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import pytest

from hil.bus import Attachment
from hil.keys import Keys
from hil.messages import joint_state_layout, pose_layout
from services.arm_emulator.arm import Arm, ArmOutputs, arm_parts
from services.arm_emulator.profile import PROFILES, Actuation, EmulatorProfile, Sensor

MS = 1_000_000
START = 10**18
KEYS = Keys()
NAMES = [f"iiwa_joint_{i}" for i in range(1, 8)]
COMMAND = joint_state_layout(NAMES, with_velocity=False)
JOINTS = joint_state_layout(NAMES, with_velocity=True)
POSE = pose_layout()


@dataclass
class Published:
    """A publisher as the arm sees one: what it was given, in order."""

    key: str
    seq: int = 0
    samples: list[tuple[int, int, bytes]] = field(default_factory=list)
    """(published at, command acknowledged, payload)"""

    def put_raw(self, payload: bytes, command_seq: int = -1, at_ns: int | None = None) -> None:
        assert at_ns is not None
        self.samples.append((at_ns, command_seq, payload))
        self.seq += 1


@dataclass
class Refused:
    count: int = 0
    faults: list[tuple[int, str, str, int]] = field(default_factory=list)

    def report(self, t_ns: int, key: str, code: str, reason: str, command_seq: int = -1) -> None:
        self.count += 1
        self.faults.append((t_ns, code, reason, command_seq))


@dataclass
class Rig:
    arm: Arm
    joints: Published
    pose: Published
    truth: Published
    faults: Refused
    later: list[object]

    def command(self, t_ns: int, seq: int, q: list[float] | np.ndarray, stamp_ns: int | None = None) -> None:
        payload = COMMAND.encode(t_ns if stamp_ns is None else stamp_ns, np.asarray(q, dtype=np.float64))
        self.arm.accept(t_ns, payload, Attachment(seq, seq).to_bytes())

    def run(self, until_ns: int) -> None:
        """Every event up to `until_ns`, in order, as the service's loop runs them."""
        now = START
        while (wake := self.arm.run_due(now)) <= until_ns:
            now = wake


def rig(profile: EmulatorProfile) -> Rig:
    outs = {name: Published(name) for name in ("joints", "pose", "truth", "tf", "description")}
    faults, later = Refused(), []

    def soon(publish: object) -> None:
        later.append(publish)
        publish()  # type: ignore[operator]

    outputs = ArmOutputs(outs["joints"], outs["pose"], outs["truth"], outs["tf"], outs["description"], faults, soon)
    arm = Arm(arm_parts(profile), profile, outputs, KEYS.command, START)
    return Rig(arm, outs["joints"], outs["pose"], outs["truth"], faults, later)


FIXED = dataclasses.replace(
    PROFILES["default"],
    actuation=Actuation(latency_s=1e-3, velocity_limits=False),
    sensor=Sensor(latency_s=2e-3, noise_position_m=0.0, noise_orientation_deg=0.0),
)
"""1 ms of actuation latency, no jitter, no noise, 2 ms of sensor latency: every figure exact."""


def test_the_sensor_ticks_at_its_rate_and_a_pose_comes_its_latency_after_its_tick() -> None:
    r = rig(FIXED)
    r.run(START + 10 * MS)
    assert [t for t, _, _ in r.joints.samples] == [START + k * MS for k in range(11)]
    assert [t for t, _, _ in r.pose.samples] == [START + k * MS for k in range(2, 11)]  # 2 ms late
    stamps = [POSE.decode(p)[0] for _, _, p in r.pose.samples]  # type: ignore[index]
    assert stamps == [START + k * MS for k in range(9)]  # each stamped with its tick
    assert len(r.truth.samples) == 11 and r.arm.run_due(START + 10 * MS) == START + 11 * MS


def test_a_command_moves_the_arm_after_its_latency_and_its_pose_acknowledges_it() -> None:
    r = rig(FIXED)
    r.run(START + 5 * MS)
    target = np.full(7, 0.2)
    r.command(START + 5 * MS + 300_000, seq=0, q=target)  # acts at 6.3 ms: the 7 ms tick shows it
    r.run(START + 12 * MS)
    by_time = {t: (seq, JOINTS.decode(p)[1][:7]) for t, seq, p in r.joints.samples}  # type: ignore[index]
    assert by_time[START + 6 * MS][0] == -1 and np.all(by_time[START + 6 * MS][1] == 0.0)
    assert by_time[START + 7 * MS][0] == 0
    np.testing.assert_allclose(by_time[START + 7 * MS][1], target)
    acknowledging = [t for t, seq, _ in r.pose.samples if seq == 0]
    assert acknowledging[0] == START + 9 * MS  # the 7 ms tick's pose, 2 ms later
    assert r.arm.waited_for(START + 8 * MS, True, r.arm.latest_command()) == START + 9 * MS
    assert r.arm.waited_for(START + 9 * MS, True, 0) is None  # seen already
    assert r.arm.health(START + 12 * MS)["command_latency_n"] == 1.0
    assert not r.faults.faults


def test_what_it_refuses_is_a_fault_and_moves_nothing() -> None:
    r = rig(FIXED)
    r.run(START + 2 * MS)
    r.command(START + 2 * MS, 0, np.full(7, 0.1), stamp_ns=START - 10**9)  # stamped before the arm started
    r.command(START + 2 * MS, 1, np.full(7, 0.1), stamp_ns=START + 2 * MS - 60 * MS)  # past the 50 ms expiry
    r.command(START + 2 * MS, 2, np.full(7, 0.1))
    r.command(START + 2 * MS, 3, np.full(7, 0.1))  # the same stamp again: a duplicate
    r.arm.accept(START + 2 * MS, b"\x00\x01garbage", Attachment(4, 4).to_bytes())
    codes = [(code, seq) for _, code, _, seq in r.faults.faults]
    assert codes == [("stale_command", 0), ("stale_command", 1), ("stale_command", 3), ("undecodable", 4)]
    assert "a duplicate" in r.faults.faults[2][2]
    r.run(START + 5 * MS)
    assert (r.arm.motion.applied, r.arm.latest_command()) == (1, 2)  # only the good one moved it


def test_a_command_outside_the_limits_is_saturated_and_said_so() -> None:
    r = rig(FIXED)
    r.command(START, 0, np.full(7, 10.0))
    r.run(START + 5 * MS)
    ((_, code, reason, seq),) = r.faults.faults
    assert (code, seq) == ("out_of_limits", 0) and "iiwa_joint_1" in reason
    np.testing.assert_allclose(JOINTS.decode(r.joints.samples[-1][2])[1][:7], r.arm.arm.upper)  # type: ignore[index]


def test_a_sensor_that_samples_on_reach_measures_the_moment_the_target_is_reached() -> None:
    r = rig(PROFILES["ideal"])
    r.run(START + 3 * MS)
    r.command(START + 3 * MS + 400_000, 0, np.full(7, 0.3))  # no latency, no velocity limit: reached at once
    r.run(START + 3 * MS + 400_000)
    assert r.pose.samples[-1][:2] == (START + 3 * MS + 400_000, 0)  # between two ticks, acknowledged


@pytest.mark.parametrize("late_by", [3 * MS + 1, 10 * MS])
def test_a_loop_late_by_more_than_a_period_skips_the_ticks_it_missed(late_by: int) -> None:
    r = rig(FIXED)
    r.arm.run_due(START)
    wake = r.arm.run_due(START + late_by)
    assert wake == START + late_by + MS
    assert [t for t, _, _ in r.joints.samples] == [START, START + late_by]
    assert r.arm.health(START + late_by)["sensor_done"] == 2.0
