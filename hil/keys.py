"""The key expressions of one arm: the contract between the services, and where each key lives.

By default every key is under one namespace per arm (`hil/iiwa14/...`). A key map moves some of them,
so the same services run against a ROS 2 arm and pose sensor seen through zenoh-bridge-ros2dds.
`schemas/README.md` documents the contract for bridges to real robots and sensors.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Final

from hil.errors import ConfigError
from hil.msgtypes import MsgType

if TYPE_CHECKING:
    from hil.rmw import RosNames

__all__ = ["DEFAULT_NS", "KEY_MAPS", "SERVICE_ROLES", "TOPICS", "Keys", "Role", "Topic"]

DEFAULT_NS: Final = "hil/iiwa14"


class Role:
    """What a key carries, whatever its name on the bus."""

    REFERENCE: Final = "reference"
    COMMAND: Final = "command"
    JOINTS: Final = "joints"
    EE_POSE: Final = "ee_pose"
    TRUTH: Final = "truth"
    STATUS: Final = "status"
    FAULTS: Final = "faults"
    DESCRIPTION: Final = "robot_description"
    TF: Final = "tf"
    CLOCK: Final = "clock"
    DIAGNOSTICS: Final = "diagnostics"


@dataclass(frozen=True)
class Topic:
    role: str
    suffix: str
    """Key under the namespace in the default map."""
    typename: str
    publisher: str
    rate: str


TOPICS: Final = (
    Topic(Role.REFERENCE, "reference/pose", MsgType.POSE_STAMPED, "trajectory", "1 kHz (--rate)"),
    Topic(Role.COMMAND, "command/joint_position", MsgType.JOINT_STATE, "controller", "one per arm motion"),
    Topic(Role.JOINTS, "state/joints", MsgType.JOINT_STATE, "arm", "sensor rate, 1 kHz"),
    Topic(Role.EE_POSE, "state/ee_pose", MsgType.POSE_STAMPED, "arm / pose sensor", "sensor rate, 1 kHz"),
    Topic(Role.TRUTH, "truth/ee_pose", MsgType.POSE_STAMPED, "emulator only", "sensor rate, 1 kHz"),
    Topic(Role.STATUS, "controller/status", MsgType.CONTROLLER_STATUS, "controller", "one per control step"),
    Topic(Role.FAULTS, "faults", MsgType.FAULT, "any service", "on event"),
    Topic(Role.DESCRIPTION, "robot_description", MsgType.STRING, "arm", "1 Hz, and on query"),
    Topic(Role.TF, "tf", MsgType.TF, "arm", "50 Hz"),
    Topic(Role.CLOCK, "clock", MsgType.CLOCK, "clock owner (virtual time)", "each time it advances"),
    Topic(Role.DIAGNOSTICS, "diagnostics", MsgType.DIAGNOSTICS, "any service on the wall clock", "1 Hz, and at stop"),
)
_BY_ROLE: Final = {t.role: t for t in TOPICS}

SERVICE_ROLES: Final[dict[str, tuple[str, ...]]] = {
    "trajectory": (Role.REFERENCE,),
    "controller": (Role.COMMAND, Role.STATUS),
    "emulator": (Role.JOINTS, Role.EE_POSE, Role.TRUTH, Role.DESCRIPTION, Role.TF),
    "clock": (Role.CLOCK,),
}
"""The keys each service publishes (faults and diagnostics come from any service and are replayed only
without --replace)."""
assert {r for roles in SERVICE_ROLES.values() for r in roles} | {Role.FAULTS, Role.DIAGNOSTICS} == {
    t.role for t in TOPICS
}


KEY_MAPS: Final[dict[str, dict[str, str]]] = {
    "hil": {},
    # ROS 2 topics as zenoh-bridge-ros2dds exposes them (topic name without the leading slash): the
    # joint command and joint_states convention of Isaac Sim and many position-controlled arms, and a
    # vrpn_mocap rigid body for the pose sensor.
    "ros2": {
        Role.COMMAND: "joint_command",
        Role.JOINTS: "joint_states",
        Role.EE_POSE: "vrpn_mocap/iiwa_ee/pose",
        Role.DESCRIPTION: "robot_description",
        Role.TF: "tf",
    },
}


@dataclass(frozen=True)
class Keys:
    """Full key expressions of one arm: `ns/<suffix>` unless the key map moves a role elsewhere."""

    ns: str = DEFAULT_NS
    remap: tuple[tuple[str, str], ...] = field(default=())
    """(role, key) pairs that replace the namespaced default."""
    ros: RosNames | None = field(default=None, compare=False)
    """On the rmw_zenoh wire: the names the keys were made from (each key is then a topic's data key)."""

    @classmethod
    def mapped(cls, ns: str, key_map: str) -> Keys:
        """Keys under `ns` with the named map (`hil`, `ros2`) or a TOML file's `[keys]` table."""
        if key_map in KEY_MAPS:
            table = KEY_MAPS[key_map]
        else:
            table = _read_key_map(key_map)
        return cls(ns, tuple(sorted(table.items())))

    def of(self, role: str) -> str:
        for r, key in self.remap:
            if r == role:
                return key
        return f"{self.ns}/{_BY_ROLE[role].suffix}"

    @property
    def subscriptions(self) -> list[str]:
        """Key expressions that together cover every key of the arm."""
        outside = sorted({key for _, key in self.remap if not key.startswith(self.ns + "/")})
        return [f"{self.ns}/**", *outside]

    def topic_of(self, key: str) -> str:
        """The name a recording gives `key`: the key itself, or on the rmw_zenoh wire its ROS 2 topic."""
        if self.ros is not None:
            for role, k in self.remap:
                if k == key:
                    return self.ros.topic(role)
        return key

    def recorded(self) -> Keys:
        """The keys as a recording names them (its topics without the leading slash): these keys on the
        hil wire; on the rmw_zenoh wire the ROS 2 topics, as `ros2 bag record` names them."""
        if self.ros is None:
            return self
        return Keys(self.ns, tuple((role, self.ros.topic(role)[1:]) for role, _ in self.remap))

    def type_of(self, key: str) -> str | None:
        """The ROS 2 type carried on `key`, or None for a key outside the contract. Under the `hil` map a
        key of another arm below this namespace (`<ns>/<arm>/state/joints`) has its contract type too,
        so one recorder can keep several arms."""
        if self.ros is not None:  # every role of the rmw_zenoh wire, its own (tf_static, ...) included
            for role, k in self.remap:
                if k == key:
                    return self.ros.typename(role)
        for topic in TOPICS:
            if self.of(topic.role) == key:
                return topic.typename
        if not self.remap and key.startswith(self.ns + "/"):
            for topic in TOPICS:
                if key.endswith("/" + topic.suffix):
                    return topic.typename
        return None

    @property
    def reference_pose(self) -> str:
        return self.of(Role.REFERENCE)

    @property
    def command(self) -> str:
        return self.of(Role.COMMAND)

    @property
    def joints(self) -> str:
        return self.of(Role.JOINTS)

    @property
    def ee_pose(self) -> str:
        return self.of(Role.EE_POSE)

    @property
    def truth_ee_pose(self) -> str:
        return self.of(Role.TRUTH)

    @property
    def status(self) -> str:
        return self.of(Role.STATUS)

    @property
    def faults(self) -> str:
        return self.of(Role.FAULTS)

    @property
    def robot_description(self) -> str:
        return self.of(Role.DESCRIPTION)

    @property
    def tf(self) -> str:
        return self.of(Role.TF)

    @property
    def clock(self) -> str:
        return self.of(Role.CLOCK)

    @property
    def diagnostics(self) -> str:
        return self.of(Role.DIAGNOSTICS)

    def alive(self, service: str) -> str:
        """Liveliness token of a running service."""
        return f"{self.ns}/alive/{service}"


def _read_key_map(path: str) -> dict[str, str]:
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(
            "keys", f"must be {', '.join(KEY_MAPS)} or a TOML file; cannot read {path}: {exc.strerror}"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("keys", f"{path} is not valid TOML ({exc})") from None
    table = data.get("keys")
    if not isinstance(table, dict) or set(data) - {"keys"}:
        raise ConfigError("keys", f'{path} must hold exactly one [keys] table of role = "key"')
    for role, key in table.items():
        if role not in _BY_ROLE:
            raise ConfigError(f"keys.{role}", f"unknown role; expected one of {', '.join(_BY_ROLE)}")
        if not isinstance(key, str) or not key or any(c in key for c in "*$?#") or key.startswith("/"):
            raise ConfigError(f"keys.{role}", f"must be a plain key expression, got {key!r}")
    return dict(table)
