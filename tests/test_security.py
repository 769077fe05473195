"""The secure deployment on loopback: mutual TLS with the certificates `hil certs` issues, and the router's
access control by identity. A client without a certificate of the deployment's CA cannot join; an
identity other than the controller's cannot get a command to the arm, nor one other than the arm's
publish its state; and the whole loop runs under those rules."""

from __future__ import annotations

import json
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from hil.bus import BusConfig, open_session
from hil.codec import MsgType, codec
from hil.errors import BusError, ConfigError
from hil.keys import Keys
from hil.messages import joint_positions, joint_state
from hil.recording import read_by_key
from hil.robot import ArmSpec, read_urdf
from hil.security import access_control
from hil.summary import tracked_path
from tests.conftest import Processes, free_port, hil_command, scaled, wait_for_port

ARM = ArmSpec.from_urdf(read_urdf(None))
KEYS = Keys()


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    result = subprocess.run(hil_command("certs", str(out)), capture_output=True, text=True, timeout=scaled(60))
    assert result.returncode == 0, result.stderr
    return out


def client(endpoint: str, certs: Path, identity: str) -> BusConfig:
    return BusConfig(mode="client", connect=(endpoint,), tls=str(certs), identity=identity, connect_timeout_s=2.0)


@pytest.fixture
def secure_arm(certs: Path, processes: Processes) -> Iterator[str]:
    """A router with mutual TLS and access control, and an ideal emulator as its client."""
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    processes.start("router", hil_command("router", "--listen", endpoint, "--tls", str(certs)))
    wait_for_port(port)
    tls = ["--connect", endpoint, "--mode", "client", "--tls", str(certs)]
    processes.start("emulator", hil_command("emulator", *tls, "--profile", "ideal"))
    yield endpoint


class Joints:
    """The newest joint positions the arm publishes."""

    def __init__(self) -> None:
        self.q: np.ndarray | None = None
        self.count = 0
        self.arrived = threading.Event()

    def __call__(self, sample: zenoh.Sample) -> None:
        self.q = joint_positions(codec(MsgType.JOINT_STATE).decode(sample.payload.to_bytes()), ARM.joint_names)
        self.count += 1
        self.arrived.set()


def command_from(endpoint: str, certs: Path, identity: str, q: np.ndarray) -> None:
    with open_session(client(endpoint, certs, identity)) as session:
        publisher = session.declare_publisher(KEYS.command)
        time.sleep(0.3)  # the router tells the publisher where the subscribers are
        for _ in range(5):
            publisher.put(codec(MsgType.JOINT_STATE).encode(joint_state(time.time_ns(), ARM.joint_names, q)))
            time.sleep(0.02)
        time.sleep(0.3)


def test_a_client_without_the_deployments_certificate_cannot_join(secure_arm: str, certs: Path, tmp_path: Path) -> None:
    endpoint = secure_arm
    plain = subprocess.run(
        hil_command("controller", "--connect", endpoint, "--mode", "client", "--connect-timeout", "1"),
        capture_output=True, text=True, timeout=scaled(30), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert plain.returncode == 1 and plain.stderr.startswith("ERROR: cannot join the bus"), plain.stderr
    assert len(plain.stderr.strip().splitlines()) == 1
    rogue = tmp_path / "rogue"  # a CA of its own, with a "controller" of its own
    assert subprocess.run(hil_command("certs", str(rogue)), capture_output=True, timeout=scaled(60)).returncode == 0
    with pytest.raises(BusError, match="cannot join the bus"):
        with open_session(client(endpoint, rogue, "controller")):
            pass
    with pytest.raises(ConfigError, match="tls/ or quic/"):
        BusConfig(mode="client", connect=("tcp/127.0.0.1:7447",), tls=str(certs), identity="controller")
    with pytest.raises(ConfigError, match="--mode client"):
        BusConfig(connect=(endpoint,), tls=str(certs), identity="controller")
    with open_session(client(endpoint, certs, "monitor")):  # and one with it can
        pass


def test_only_the_controllers_identity_commands_the_arm_and_only_the_arms_publishes_state(
    secure_arm: str, certs: Path
) -> None:
    endpoint = secure_arm
    with open_session(client(endpoint, certs, "monitor")) as monitor:
        joints = Joints()
        _joints = monitor.declare_subscriber(KEYS.joints, joints)
        assert joints.arrived.wait(10.0), "the monitor hears no joint state"
        home = joints.q
        assert home is not None
        for identity in ("recorder", "trajectory", "monitor"):
            command_from(endpoint, certs, identity, np.clip(home + 0.2, ARM.lower, ARM.upper))
            assert joints.q is not None and np.allclose(joints.q, home), f"{identity} moved the arm"
        target = np.clip(home - 0.1, ARM.lower, ARM.upper)
        command_from(endpoint, certs, "controller", target)
        assert joints.q is not None and np.allclose(joints.q, target, atol=1e-6), "the controller cannot command"
        # state from anyone but the arm does not reach those listening to it
        before = joints.count
        with open_session(client(endpoint, certs, "controller")) as forger:
            publisher = forger.declare_publisher(KEYS.joints)
            time.sleep(0.3)
            fake = codec(MsgType.JOINT_STATE).encode(joint_state(time.time_ns(), ARM.joint_names, home + 0.3))
            for _ in range(20):
                publisher.put(fake)
            time.sleep(0.2)
        assert joints.count > before and np.allclose(joints.q, target, atol=1e-6), "a forged joint state got through"


def test_the_loop_runs_under_mutual_tls_and_access_control(certs: Path, tmp_path: Path) -> None:
    summary = tmp_path / "secure.json"
    result = subprocess.run(
        hil_command(
            "up", "--tls", str(certs), "--router", f"tls/127.0.0.1:{free_port()}", "--profile", "ideal",
            "--scenario", "circle", "--duration", "6", "--record", str(tmp_path / "secure.mcap"),
            "--summary-json", str(summary),
        ),
        capture_output=True, text=True, timeout=scaled(90), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(summary.read_text())
    counts = report["recorded_messages"]
    for key in (KEYS.command, KEYS.joints, KEYS.ee_pose, KEYS.truth_ee_pose, KEYS.tf, KEYS.reference_pose, KEYS.status):
        assert counts.get(key, 0) > 0, (key, counts)  # every identity's part of the contract got through
    assert "LOST" not in result.stdout  # and all of it
    # and the controller tracked the circle with it: the error of the last 2 s, by its median (a stall of
    # this machine's scheduler makes a spike, not a loss of track), under 10 mm
    recorded = read_by_key(tmp_path / "secure.mcap", [KEYS.reference_pose, KEYS.truth_ee_pose])
    tracked = tracked_path(recorded, KEYS.reference_pose, KEYS.truth_ee_pose)
    assert tracked is not None and tracked.duration_s > 5.0
    assert float(np.median(tracked.error[tracked.t_s > tracked.duration_s - 2.0])) < 0.01, report


def test_the_access_control_gives_each_identity_only_its_part() -> None:
    acl = access_control(KEYS)
    rules = {r["id"]: r for r in acl["rules"]}
    by_group = {p["id"]: [rules[i] for i in p["rules"]] for p in acl["policies"]}

    def puts(group: str) -> set[str]:
        return {
            k for r in by_group[group] if r["flows"] == ["ingress"] and "put" in r["messages"] for k in r["key_exprs"]
        }

    assert acl["default_permission"] == "deny"
    assert puts("controller") == {KEYS.command, KEYS.status, KEYS.faults, KEYS.diagnostics}
    assert KEYS.diagnostics in puts("arm") and KEYS.diagnostics in puts("trajectory")
    assert KEYS.command not in puts("arm") and KEYS.joints in puts("arm")
    assert puts("listener") == set()
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects == {
        "controller": ["controller"],
        "arm": ["emulator", "bridge"],
        "trajectory": ["trajectory"],
        "listener": ["recorder", "monitor"],
    }
