"""docker-compose.yml describes exactly the processes `hil up` runs, and those commands work together."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from hil.commands.launch import (
    COMPOSE_PLAN,
    COMPOSED_COMPOSE_PLAN,
    SECURE_COMPOSE_PLAN,
    SERVICE_ORDER,
    container_argv,
    service_argv,
)
from hil.keys import Keys
from hil.recording import message_counts
from hil.summary import joint_speed_ratio
from tests.conftest import Processes, free_port, hil_command, scaled, wait_for_port

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SECURE = yaml.safe_load((ROOT / "docker-compose.secure.yml").read_text())
COMPOSED = yaml.safe_load((ROOT / "docker-compose.composed.yml").read_text())
REALTIME = yaml.safe_load((ROOT / "docker-compose.realtime.yml").read_text())


STARTED = {"condition": "service_healthy"}
STARTS_AFTER = {  # what each service waits for, healthy, as `hil up` waits for liveliness tokens
    "router": {},
    "recorder": {"router": STARTED},
    "emulator": {"router": STARTED},
    "controller": {"router": STARTED, "emulator": STARTED},
    "trajectory": {"router": STARTED, "controller": STARTED, "recorder": STARTED},
}


def test_compose_runs_the_commands_hil_up_runs() -> None:
    services = COMPOSE["services"]
    assert list(services) == list(SERVICE_ORDER)
    for name in SERVICE_ORDER:
        assert services[name]["command"] == service_argv(name, COMPOSE_PLAN), name
        # a bounded run's trajectory ends with 0 and stays down; one that dies is started again
        assert services[name]["restart"] == ("on-failure" if name == "trajectory" else "unless-stopped")
        assert services[name]["build"] == "."
        assert services[name].get("depends_on", {}) == STARTS_AFTER[name], name
        health = services[name]["healthcheck"]
        assert COMPOSE_PLAN.health_file is not None and COMPOSE_PLAN.health_file in health["test"][1], name


def test_the_composed_file_runs_the_emulator_and_controller_as_one_container() -> None:
    services = COMPOSED["services"]
    assert list(services) == ["router", "recorder", "arm", "trajectory"]
    (group,) = COMPOSED_COMPOSE_PLAN.compose
    assert services["arm"]["command"] == container_argv(group, COMPOSED_COMPOSE_PLAN)
    assert services["arm"]["depends_on"] == {"router": STARTED}
    assert services["trajectory"]["depends_on"] == {"router": STARTED, "arm": STARTED, "recorder": STARTED}
    for name in ("router", "recorder", "trajectory"):
        assert services[name]["command"] == service_argv(name, COMPOSED_COMPOSE_PLAN), name
    for name, service in services.items():  # everything else as in docker-compose.yml
        plain = COMPOSE["services"]["controller" if name == "arm" else name]
        assert {k: v for k, v in service.items() if k not in ("command", "depends_on")} == {
            k: v for k, v in plain.items() if k not in ("command", "depends_on")
        }, name


def test_the_secure_override_runs_the_secure_plan_after_issuing_certificates() -> None:
    services = SECURE["services"]
    assert list(services) == ["certs", *SERVICE_ORDER]
    issued = {"certs": {"condition": "service_completed_successfully"}}
    for name in SERVICE_ORDER:
        assert services[name]["command"] == service_argv(name, SECURE_COMPOSE_PLAN), name
        assert services[name]["depends_on"] == issued | STARTS_AFTER[name], name
        assert "certs:/certs:ro" in services[name]["volumes"]
    assert services["certs"]["command"][:2] == ["certs", SECURE_COMPOSE_PLAN.tls]
    assert "router" in services["certs"]["command"]  # the name the services dial the router by


def test_the_realtime_override_gives_every_process_its_priority_and_what_it_needs() -> None:
    """The priority by the environment (each process reads it at its entry point, `hil.priority`), with
    the capabilities a container's process needs for it, which it holds as root; the commands stay
    docker-compose.yml's."""
    services = REALTIME["services"]
    assert list(services) == list(SERVICE_ORDER)
    for name, service in services.items():
        assert service["environment"] == {"HIL_REALTIME_PRIORITY": "${HIL_REALTIME_PRIORITY:-50}"}, name
        assert set(service["cap_add"]) == {"SYS_NICE", "IPC_LOCK"} and service["user"] == "0:0"
        assert "command" not in service


def test_the_priority_comes_from_the_environment_where_the_command_line_gives_none() -> None:
    env = {**os.environ, "HIL_REALTIME_PRIORITY": "50"}
    result = subprocess.run(
        hil_command("emulator", "--clock", "sim"), capture_output=True, text=True, timeout=scaled(60), env=env
    )
    assert result.returncode == 2 and "realtime-priority: virtual time needs no priority" in result.stderr
    env["HIL_REALTIME_PRIORITY"] = "high"
    result = subprocess.run(hil_command("router"), capture_output=True, text=True, timeout=scaled(60), env=env)
    assert result.returncode == 2 and "expected a priority from 1 to 99, got 'high'" in result.stderr


def test_the_dockerfile_runs_hil_as_a_user_on_a_slim_base() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert 'ENTRYPOINT ["hil"]' in text and "ARG BASE=python:3.11-slim" in text and "FROM ${BASE}" in text
    assert "libgomp1" in text and "--no-install-recommends" in text  # what pinocchio links, nothing more
    assert "\nUSER hil\n" in text


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose not installed")
def test_compose_file_is_valid() -> None:
    subprocess.run(["docker-compose", "-f", str(ROOT / "docker-compose.yml"), "config", "-q"], check=True)
    files = ["-f", str(ROOT / "docker-compose.yml"), "-f", str(ROOT / "docker-compose.secure.yml")]
    subprocess.run(["docker-compose", *files, "config", "-q"], check=True)
    subprocess.run(["docker-compose", "-f", str(ROOT / "docker-compose.composed.yml"), "config", "-q"], check=True)
    files = ["-f", str(ROOT / "docker-compose.yml"), "-f", str(ROOT / "docker-compose.realtime.yml")]
    subprocess.run(["docker-compose", *files, "config", "-q"], check=True)


def run_compose_commands(processes: Processes, tmp_path: Path, compose: dict[str, Any], scheme: str) -> None:
    """Every service's command, with the router's host name mapped to loopback, for 6 s; each stops cleanly."""
    port = free_port()

    def localise(arg: str, name: str = "") -> str:
        return (
            arg.replace(f"{scheme}/router:7447", f"{scheme}/127.0.0.1:{port}")
            .replace(f"{scheme}/0.0.0.0:7447", f"{scheme}/127.0.0.1:{port}")
            .replace("tcp/0.0.0.0:0", "tcp/127.0.0.1:0")
            .replace("/data/", f"{tmp_path}/")
            .replace("/certs", f"{tmp_path}/certs")
            .replace("/tmp/hil-health", f"{tmp_path}/{name}-health")
            .replace("${HIL_DURATION:-0}", "0")  # as docker compose substitutes it, unset
        )

    services = compose["services"]
    if "certs" in services:
        certs = subprocess.run(hil_command(*map(localise, services["certs"]["command"])), timeout=scaled(60))
        assert certs.returncode == 0
    names = [name for name in services if name != "certs"]  # in the order they start
    for name in names:
        processes.start(name, hil_command(*(localise(a, name) for a in services[name]["command"])))
        if name == "router":
            wait_for_port(port)
    time.sleep(6.0)
    for name in names:  # each healthy, as its container's healthcheck reads it
        age = time.time() - (tmp_path / f"{name}-health").stat().st_mtime
        assert age < 3.0, (name, age)
    for name in reversed(names):
        assert processes.stop(name) == 0, processes.log(name)
    [recording] = tmp_path.glob("hil-*.mcap")
    assert json.loads(recording.with_suffix(".json").read_text())["recording"] == str(recording)  # --summary
    counts = message_counts(recording)
    speed_ratio = joint_speed_ratio(recording, Keys())  # the default profile: KUKA velocity limits
    assert speed_ratio is not None and speed_ratio <= 1.05
    for suffix in (
        "reference/pose",
        "command/joint_position",
        "state/joints",
        "state/ee_pose",
        "truth/ee_pose",
        "controller/status",
        "robot_description",
    ):
        assert counts[f"hil/iiwa14/{suffix}"] > 0, suffix


def test_compose_commands_talk_to_each_other_as_local_processes(processes: Processes, tmp_path: Path) -> None:
    run_compose_commands(processes, tmp_path, COMPOSE, "tcp")


def test_composed_compose_commands_talk_to_each_other_as_local_processes(processes: Processes, tmp_path: Path) -> None:
    run_compose_commands(processes, tmp_path, COMPOSED, "tcp")


def test_secure_compose_commands_talk_to_each_other_as_local_processes(processes: Processes, tmp_path: Path) -> None:
    run_compose_commands(processes, tmp_path, SECURE, "tls")
