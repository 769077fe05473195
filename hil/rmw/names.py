"""ROS 2 names on the rmw_zenoh wire: each role's topic and type, type names and hashes, data keys, and
a namespace and remapping."""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

from hil.errors import ConfigError
from hil.keys import SERVICE_ROLES, Role
from hil.msgtypes import MsgType

__all__ = [
    "ADMIN_SPACE",
    "COMMAND_ARRAY",
    "DEFAULT_COMMAND_CONTROLLER",
    "EXTRA_TOPICS",
    "OWNERS",
    "ROS_TOPICS",
    "SERVICE_SUBSCRIPTIONS",
    "TF_STATIC",
    "TRANSIENT_LOCAL",
    "WIRES",
    "RosNames",
    "data_key",
    "dds_type_name",
    "demangle",
    "mangle",
    "parse_data_key",
    "read_remap",
    "ros_type_name",
    "type_hash",
]


WIRES: Final = ("hil", "rmw_zenoh")


ADMIN_SPACE: Final = "@ros2_lv"


TF_STATIC: Final = "tf_static"


COMMAND_ARRAY: Final = "command_array"
"""Roles that exist on this wire only: the static transforms, and the joint command as a ros2_control
forward_position_controller takes it."""


DEFAULT_COMMAND_CONTROLLER: Final = "forward_position_controller"


ROS_TOPICS: Final[dict[str, tuple[str, str]]] = {
    Role.REFERENCE: ("reference_pose", MsgType.POSE_STAMPED),
    Role.COMMAND: ("joint_command", MsgType.JOINT_STATE),
    Role.JOINTS: ("joint_states", MsgType.JOINT_STATE),
    Role.EE_POSE: ("/vrpn_mocap/iiwa_ee/pose", MsgType.POSE_STAMPED),  # the motion capture's, not the arm's
    Role.TRUTH: ("emulator/true_ee_pose", MsgType.POSE_STAMPED),
    Role.STATUS: ("controller/status", MsgType.CONTROLLER_STATUS),
    Role.FAULTS: ("hil/faults", MsgType.FAULT),
    Role.DESCRIPTION: ("robot_description", MsgType.STRING),
    Role.TF: ("tf", MsgType.TF),
    Role.CLOCK: ("/clock", MsgType.CLOCK),
    Role.DIAGNOSTICS: ("/diagnostics", MsgType.DIAGNOSTICS),
}
"""Each role's ROS 2 topic (relative names resolve under `--ros-namespace`, as a node's do) and type."""


EXTRA_TOPICS: Final[dict[str, tuple[str, str]]] = {
    TF_STATIC: ("tf_static", MsgType.TF),
    COMMAND_ARRAY: (f"{DEFAULT_COMMAND_CONTROLLER}/commands", "std_msgs/msg/Float64MultiArray"),
}


TRANSIENT_LOCAL: Final = frozenset({Role.DESCRIPTION, TF_STATIC})
"""Latched as robot_state_publisher's are: a node that starts late still gets the last one."""


SERVICE_SUBSCRIPTIONS: Final[dict[str, tuple[str, ...]]] = {
    "controller": (Role.REFERENCE, Role.JOINTS, Role.EE_POSE),
    "emulator": (Role.COMMAND, COMMAND_ARRAY),
    "recorder": (*ROS_TOPICS, *EXTRA_TOPICS),
}
"""The topics each service's node subscribes to, for its `MS` tokens."""


OWNERS: Final = {role: service for service, roles in SERVICE_ROLES.items() for role in roles} | {
    TF_STATIC: "emulator",
    COMMAND_ARRAY: "controller",
}
"""The service whose node publishes each role (faults and diagnostics: the service that reports them)."""


def dds_type_name(typename: str) -> str:
    """`sensor_msgs/msg/JointState` -> `sensor_msgs::msg::dds_::JointState_`, as rmw_zenoh names types."""
    package, kind, name = typename.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def ros_type_name(dds: str) -> str | None:
    """The inverse of `dds_type_name`; None for a name not of that form."""
    parts = dds.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_") or not all(parts):
        return None
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


@functools.cache
def type_hash(typename: str) -> str:
    """RIHS01 hash of `typename`'s ROS 2 Jazzy definition (rosbags computes it)."""
    from hil.codec import store_of  # rosbags and numpy only where a type is hashed, not in every process

    return str(store_of(typename).hash_rihs01(typename))


def mangle(name: str) -> str:
    return name.replace("/", "%")


def demangle(name: str) -> str:
    return name.replace("%", "/")


def data_key(domain: int, topic: str, typename: str) -> str:
    """The key expression of `topic`'s samples of `typename`."""
    return f"{domain}/{_strip_slashes(topic)}/{dds_type_name(typename)}/{type_hash(typename)}"


def _strip_slashes(name: str) -> str:
    """As rmw_zenoh's `strip_slashes`: one leading and one trailing slash off."""
    start = 1 if name.startswith("/") else 0
    end = len(name) - 1 if name.endswith("/") and len(name) > 1 else len(name)
    return name[start:end]


def parse_data_key(key: str) -> tuple[int, str, str, str] | None:
    """(domain, topic with its leading slash, ROS type name, hash) of a data key; None for another key."""
    parts = key.split("/")
    if len(parts) < 4 or not parts[0].isdigit() or not parts[-1].startswith("RIHS01_"):
        return None
    typename = ros_type_name(parts[-2])
    if typename is None:
        return None
    return int(parts[0]), "/" + "/".join(parts[1:-2]), typename, parts[-1]


@dataclass(frozen=True)
class RosNames:
    """Where each role lives on the rmw_zenoh wire: the domain, the nodes' namespace and the remaps."""

    domain: int = 0
    namespace: str = "/"
    remap: tuple[tuple[str, str], ...] = field(default=())
    """(from, to) topic names, as `ros2 run ... --ros-args -r from:=to` takes them."""

    def __post_init__(self) -> None:
        if not 0 <= self.domain <= 232:
            raise ConfigError("ros_domain", f"must be within [0, 232] (ROS_DOMAIN_ID), got {self.domain}")
        if not _valid_name(self.namespace) or not self.namespace.startswith("/"):
            raise ConfigError("ros_namespace", f"must be an absolute ROS 2 namespace like /lbr, got {self.namespace!r}")

    def resolve(self, name: str) -> str:
        """A relative name under the namespace, as a node resolves it."""
        if name.startswith("/"):
            return name
        return self.namespace.rstrip("/") + "/" + name

    def topic(self, role: str) -> str:
        """The ROS 2 topic of `role`, remapped."""
        relative = (ROS_TOPICS | EXTRA_TOPICS)[role][0]
        resolved = self.resolve(relative)
        for source, target in self.remap:
            if self.resolve(source) == resolved:
                return self.resolve(target)
        return resolved

    def typename(self, role: str) -> str:
        return (ROS_TOPICS | EXTRA_TOPICS)[role][1]

    def key(self, role: str) -> str:
        return data_key(self.domain, self.topic(role), self.typename(role))

    def keys_by_role(self) -> dict[str, str]:
        """Every role's data key, those of this wire only (`EXTRA_TOPICS`) included."""
        return {role: self.key(role) for role in (*ROS_TOPICS, *EXTRA_TOPICS)}


_NAME_TOKEN: Final = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _valid_name(name: str) -> bool:
    """A ROS 2 topic or namespace name: `/`-separated tokens of letters, digits and underscores, none
    starting with a digit (`/` alone is the root namespace)."""
    if name == "/":
        return True
    return all(_NAME_TOKEN.fullmatch(part) for part in name.removeprefix("/").split("/"))


def read_remap(path: str) -> tuple[tuple[str, str], ...]:
    """`from:=to` per line (blank lines and `#` comments allowed); ConfigError naming the line."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError("ros_remap", f"cannot read {path}: {exc.strerror}") from None
    rules: list[tuple[str, str]] = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        source, sep, target = line.partition(":=")
        source, target = source.strip(), target.strip()
        if not sep or not _valid_name(source) or not _valid_name(target):
            raise ConfigError("ros_remap", f"{path}:{number}: expected from:=to with ROS 2 topic names, got {line!r}")
        rules.append((source, target))
    return tuple(rules)
