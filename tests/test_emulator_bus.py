"""The real emulator process over a real Zenoh session: commands, latency pairing, bad input, description."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from hil.bus import Attachment
from hil.codec import MsgType, codec
from hil.edge import SeqPublisher
from hil.keys import Keys
from hil.kinematics import Kinematics
from hil.messages import FaultCode, joint_state, pose_position
from hil.recording import message_counts, metadata
from hil.robot import read_urdf
from services.recorder.sink import RECORDED_METADATA, KeyStats
from tests.conftest import Processes, hil_command, scaled, wait_alive

KEYS = Keys()
NAMES = [f"iiwa_joint_{i}" for i in range(1, 8)]


class Collector:
    """Decoded samples of one key with their attachments."""

    def __init__(self, typename: str) -> None:
        self.codec = codec(typename)
        self.items: list[tuple[Any, Attachment | None]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        raw = sample.attachment
        item = (self.codec.decode(sample.payload.to_bytes()), Attachment.from_bytes(raw.to_bytes() if raw else None))
        with self.lock:
            self.items.append(item)

    def wait_for(self, predicate: Callable[[Any, Attachment | None], bool], timeout_s: float = 3.0) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                for msg, att in self.items:
                    if predicate(msg, att):
                        return msg
            time.sleep(0.01)
        raise AssertionError("expected sample did not arrive")


def test_emulator_follows_valid_commands_and_refuses_bad_ones(
    router: str, session: zenoh.Session, processes: Processes, tmp_path: Path
) -> None:
    faults, joints = Collector(MsgType.FAULT), Collector(MsgType.JOINT_STATE)
    subs = [session.declare_subscriber(KEYS.faults, faults), session.declare_subscriber(KEYS.joints, joints)]
    config = tmp_path / "slow.toml"
    config.write_text("[actuation]\nlatency_s = 0.002\nvelocity_limits = false\n")
    processes.start("emulator", hil_command("emulator", "--connect", router, "--config", str(config)))
    wait_alive(session, KEYS.alive("emulator"))
    pub = SeqPublisher(session, KEYS.command, MsgType.JOINT_STATE)
    time.sleep(0.3)  # let the emulator's subscription reach this session

    home = joints.wait_for(lambda m, a: a is not None and a.command_seq == -1)
    np.testing.assert_array_equal(home.position, np.zeros(7))  # holds home until the first command

    target = np.linspace(0.1, 0.7, 7)
    sent_at = time.monotonic()
    pub.put(joint_state(time.time_ns(), NAMES, target), command_seq=0)
    moved = joints.wait_for(lambda m, a: a is not None and a.command_seq == 0)
    assert time.monotonic() - sent_at >= 0.002  # not before the actuation latency
    np.testing.assert_array_equal(moved.position, target)

    bad: list[tuple[bytes | Any, str]] = [
        (joint_state(0, NAMES[:6], target[:6]), FaultCode.WRONG_JOINT_COUNT),
        (joint_state(0, [], np.r_[target[:6], np.nan]), FaultCode.NOT_FINITE),
        (joint_state(0, [], np.r_[target[:6], np.inf]), FaultCode.NOT_FINITE),
        (joint_state(0, ["elbow"] * 7, target), FaultCode.WRONG_JOINT_NAMES),
        (b"\x00\x01\x00\x00garbage", FaultCode.UNDECODABLE),
        (joint_state(time.time_ns() - 10**9, NAMES, target), FaultCode.STALE_COMMAND),
    ]
    for seq, (msg, code) in enumerate(bad, start=1):
        if isinstance(msg, bytes):
            pub.put_raw(msg, command_seq=seq)
        else:
            pub.put(msg, command_seq=seq)
        fault = faults.wait_for(lambda m, a, s=seq: m.command_seq == s)
        assert fault.code == code and fault.source == "emulator" and fault.key == KEYS.command
        assert fault.reason
    time.sleep(0.1)
    with faults.lock:
        assert sorted(f.command_seq for f, _ in faults.items) == list(range(1, len(bad) + 1))  # one each

    # still running, still publishing, still holding the last valid configuration
    with joints.lock:
        n_before = len(joints.items)
    time.sleep(0.5)
    with joints.lock:
        since = [att.seq for _, att in joints.items[n_before:] if att is not None]
        latest = joints.items[-1]
    # still publishing, every sample it numbered arriving: its own count, not a rate this machine keeps
    assert len(since) > 1 and since == list(range(since[0], since[0] + len(since))), since[:10]
    np.testing.assert_array_equal(latest[0].position, target)
    assert latest[1] is not None and latest[1].command_seq == 0

    # out of limits: saturated, acted on, and reported
    beyond = target.copy()
    beyond[1] = 5.0
    seq = len(bad) + 1
    pub.put(joint_state(time.time_ns(), NAMES, beyond), command_seq=seq)
    saturated = joints.wait_for(lambda m, a, s=seq: a is not None and a.command_seq == s)
    assert saturated.position[1] == pytest.approx(np.radians(120), abs=1e-5)
    fault = faults.wait_for(lambda m, a, s=seq: m.command_seq == s)
    assert fault.code == FaultCode.OUT_OF_LIMITS and "iiwa_joint_2" in fault.reason
    assert processes.children["emulator"].poll() is None
    del subs


def test_pose_samples_say_which_command_they_reflect(router: str, session: zenoh.Session, processes: Processes) -> None:
    poses = Collector(MsgType.POSE_STAMPED)
    _sub = session.declare_subscriber(KEYS.ee_pose, poses)
    processes.start("emulator", hil_command("emulator", "--connect", router, "--profile", "ideal"))
    wait_alive(session, KEYS.alive("emulator"))
    pub = SeqPublisher(session, KEYS.command, MsgType.JOINT_STATE)
    time.sleep(0.3)
    for seq, value in enumerate([0.3, -0.3, 0.6]):
        pub.put(joint_state(time.time_ns(), NAMES, np.full(7, value)), command_seq=seq)
        first = poses.wait_for(lambda m, a, s=seq: a is not None and a.command_seq == s)
        expected = Kinematics(read_urdf()).ee_position(np.full(7, value))
        np.testing.assert_allclose(pose_position(first), expected, atol=1e-12)


def test_robot_description_answers_queries(router: str, session: zenoh.Session, processes: Processes) -> None:
    processes.start("emulator", hil_command("emulator", "--connect", router))
    wait_alive(session, KEYS.alive("emulator"))
    replies = [r.ok for r in session.get(KEYS.robot_description, timeout=2.0) if r.ok]
    assert replies
    text = codec(MsgType.STRING).decode(replies[0].payload.to_bytes()).data
    assert text == read_urdf()


def test_the_recorder_finalizes_its_file_on_sigterm(
    router: str, session: zenoh.Session, processes: Processes, tmp_path: Path
) -> None:
    out = tmp_path / "sigterm.mcap"
    processes.start("emulator", hil_command("emulator", "--connect", router))
    recorder = processes.start("recorder", hil_command("recorder", "--connect", router, "--out", str(out)))
    wait_alive(session, KEYS.alive("recorder"))
    wait_alive(session, KEYS.alive("emulator"))
    time.sleep(1.5)
    started = time.monotonic()
    os.killpg(recorder.pid, signal.SIGTERM)
    assert recorder.wait(scaled(5)) == 0
    assert time.monotonic() - started < 2.0
    counts = message_counts(out)  # needs the summary section that finish() writes
    recorded = metadata(out)[RECORDED_METADATA]  # and the counts it writes as it closes
    for key in (KEYS.ee_pose, KEYS.joints):  # every sample published while it recorded, and some
        assert counts[key] > 0 and KeyStats.published_of(recorded[key]) == counts[key], recorded[key]


def test_a_step_beyond_the_safety_limit_is_cut_to_it_never_jumped(
    router: str, session: zenoh.Session, processes: Processes, tmp_path: Path
) -> None:
    faults, joints = Collector(MsgType.FAULT), Collector(MsgType.JOINT_STATE)
    subs = [session.declare_subscriber(KEYS.faults, faults), session.declare_subscriber(KEYS.joints, joints)]
    config = tmp_path / "limited.toml"
    config.write_text(
        "[actuation]\nlatency_s = 0.0\nlatency_jitter_s = 0.0\nvelocity_limits = false\nmax_step_rad = 0.1\n"
    )
    processes.start("emulator", hil_command("emulator", "--connect", router, "--config", str(config)))
    wait_alive(session, KEYS.alive("emulator"))
    pub = SeqPublisher(session, KEYS.command, MsgType.JOINT_STATE)
    time.sleep(0.3)
    small = np.full(7, 0.05)
    pub.put(joint_state(time.time_ns(), NAMES, small), command_seq=0)  # within the limit: as commanded
    np.testing.assert_allclose(joints.wait_for(lambda m, a: a is not None and a.command_seq == 0).position, small)
    far = small + np.r_[1.0, 0.5, 0, 0, 0, 0, 0]
    pub.put(joint_state(time.time_ns(), NAMES, far), command_seq=1)
    cut = joints.wait_for(lambda m, a: a is not None and a.command_seq == 1).position
    np.testing.assert_allclose(cut, small + np.r_[0.1, 0.05, 0, 0, 0, 0, 0])  # same direction, largest step 0.1
    fault = faults.wait_for(lambda m, a: m.command_seq == 1)
    assert fault.code == FaultCode.STEP_LIMITED and "1 rad" in fault.reason
    with joints.lock:
        steps = np.diff(np.array([m.position for m, _ in joints.items]), axis=0)
    assert np.abs(steps).max() <= 0.1 + 1e-12  # no sample ever jumped further
    del subs


def test_the_emulator_waits_for_a_listener_before_its_first_sample(
    router: str, session: zenoh.Session, processes: Processes
) -> None:
    processes.start("emulator", hil_command("emulator", "--connect", router, "--profile", "ideal"))
    wait_alive(session, KEYS.alive("emulator"))
    time.sleep(0.3)  # a subscriber that comes later, but within the emulator's wait for one
    joints = Collector(MsgType.JOINT_STATE)
    _sub = session.declare_subscriber(KEYS.joints, joints)
    joints.wait_for(lambda m, a: True)
    first = joints.items[0][1]
    assert first is not None and first.seq == 0  # nothing was published to no one


def test_a_trajectory_with_a_duration_publishes_its_path_for_that_long_and_exits(
    router: str, session: zenoh.Session, processes: Processes, tmp_path: Path
) -> None:
    """How a compose deployment runs one experiment to its end (`HIL_DURATION`), and how its container
    says it is up (`--health-file`)."""
    references = Collector(MsgType.POSE_STAMPED)
    _sub = session.declare_subscriber(KEYS.reference_pose, references)
    health = tmp_path / "health"
    trajectory = processes.start(
        "trajectory", hil_command("trajectory", "--connect", router, "--duration", "0.5", "--health-file", str(health))
    )
    assert trajectory.wait(scaled(30)) == 0, processes.log("trajectory")
    assert health.read_text().split()[0] == str(trajectory.pid)
    with references.lock:
        seqs = [a.seq for _, a in references.items if a is not None]
    assert seqs == list(range(len(seqs))) and len(seqs) > 1  # from the first sample on, none missing
    assert len(seqs) <= 501  # and none due after the path's 0.5 s at 1 kHz (a busy machine skips some)
    refused = subprocess.run(
        hil_command("trajectory", "--duration", "1", "--clock", "sim", "--connect", router),
        capture_output=True, text=True, timeout=scaled(30), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert refused.returncode == 2 and refused.stderr.startswith("ERROR: duration: "), refused.stderr
