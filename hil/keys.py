"""The key expressions of one arm's namespace: the contract between the services.

`schemas/README.md` documents the same table for bridges to real robots and sensors.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from hil.codec import MsgType

__all__ = ["DEFAULT_NS", "TOPICS", "Keys", "Topic", "type_of"]

DEFAULT_NS: Final = "hil/iiwa14"


@dataclass(frozen=True)
class Topic:
    suffix: str
    typename: str
    publisher: str
    rate: str


TOPICS: Final = (
    Topic("reference/pose", MsgType.POSE_STAMPED, "trajectory", "1 kHz (--rate)"),
    Topic("command/joint_position", MsgType.JOINT_STATE, "controller", "one per arm motion"),
    Topic("state/joints", MsgType.JOINT_STATE, "arm_emulator", "sensor rate, 1 kHz"),
    Topic("state/ee_pose", MsgType.POSE_STAMPED, "arm_emulator", "sensor rate, 1 kHz"),
    Topic("truth/ee_pose", MsgType.POSE_STAMPED, "arm_emulator", "sensor rate, 1 kHz"),
    Topic("controller/status", MsgType.CONTROLLER_STATUS, "controller", "one per control step"),
    Topic("faults", MsgType.FAULT, "any service", "on event"),
    Topic("robot_description", MsgType.STRING, "arm_emulator", "1 Hz, and on query"),
)

_TYPE_BY_SUFFIX: Final = {t.suffix: t.typename for t in TOPICS}


@dataclass(frozen=True)
class Keys:
    """Full key expressions under namespace `ns`."""

    ns: str = DEFAULT_NS

    def key(self, suffix: str) -> str:
        return f"{self.ns}/{suffix}"

    @property
    def all(self) -> str:
        return f"{self.ns}/**"

    @property
    def reference_pose(self) -> str:
        return self.key("reference/pose")

    @property
    def command(self) -> str:
        return self.key("command/joint_position")

    @property
    def joints(self) -> str:
        return self.key("state/joints")

    @property
    def ee_pose(self) -> str:
        return self.key("state/ee_pose")

    @property
    def truth_ee_pose(self) -> str:
        return self.key("truth/ee_pose")

    @property
    def status(self) -> str:
        return self.key("controller/status")

    @property
    def faults(self) -> str:
        return self.key("faults")

    @property
    def robot_description(self) -> str:
        return self.key("robot_description")

    def alive(self, service: str) -> str:
        """Liveliness token of a running service."""
        return self.key(f"alive/{service}")


def type_of(ns: str, key: str) -> str | None:
    """The ROS 2 type carried on `key`, or None for a key outside the contract."""
    prefix = f"{ns}/"
    if not key.startswith(prefix):
        return None
    return _TYPE_BY_SUFFIX.get(key[len(prefix) :])
