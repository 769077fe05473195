"""The arm's description: the project's URDF and what a model-free controller may know of it.

A model-free controller knows the joint names and limits (they are on the arm's data sheet),
never the kinematics. `ArmSpec` carries exactly that, parsed from the URDF without Pinocchio.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import numpy.typing as npt

from hil.errors import ConfigError

__all__ = ["DEFAULT_URDF", "EE_FRAME", "ArmSpec", "read_urdf"]

DEFAULT_URDF = "iiwa14.urdf"
"""The project's KUKA LBR iiwa 14 R820 description, shipped in `hil/robots`."""

EE_FRAME = "iiwa_link_ee"
"""The flange frame whose pose the sensor measures."""

Vector = npt.NDArray[np.float64]


def read_urdf(path: str | Path | None = None) -> str:
    """Text of the URDF at `path`, or of the project's iiwa 14 when `path` is None."""
    if path is None:
        return (resources.files("hil") / "robots" / DEFAULT_URDF).read_text(encoding="utf-8")
    try:
        return Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError("urdf", f"cannot read {path}: {exc.strerror}") from None


@dataclass(frozen=True)
class ArmSpec:
    """Joint names and limits of a serial arm, in chain order."""

    joint_names: tuple[str, ...]
    lower: Vector
    """Position limits, rad."""
    upper: Vector
    velocity: Vector
    """Velocity limits, rad/s."""

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def saturate(self, theta: Vector) -> Vector:
        """P(theta) of eq. 11: clip every joint into its position limits."""
        return np.clip(theta, self.lower, self.upper)

    @classmethod
    def from_urdf(cls, urdf: str) -> ArmSpec:
        """Revolute and prismatic joints of `urdf`, ordered from the root down the chain."""
        try:
            root = ET.fromstring(urdf)
        except ET.ParseError as exc:
            raise ConfigError("urdf", f"not valid XML ({exc})") from None
        by_parent: dict[str, ET.Element] = {}
        children: set[str] = set()
        for joint in root.iter("joint"):
            parent, child = joint.find("parent"), joint.find("child")
            if parent is None or child is None:
                raise ConfigError("urdf", f"joint {joint.get('name')!r} lacks a parent or child link")
            by_parent[parent.get("link", "")] = joint
            children.add(child.get("link", ""))
        roots = [link for link in by_parent if link not in children]
        if len(roots) != 1:
            raise ConfigError("urdf", "expected one serial chain with a single root link")
        names: list[str] = []
        limits: list[tuple[float, float, float]] = []
        link = roots[0]
        while link in by_parent:
            joint = by_parent[link]
            if joint.get("type") in ("revolute", "prismatic"):
                limit = joint.find("limit")
                if limit is None:
                    raise ConfigError("urdf", f"joint {joint.get('name')!r} has no <limit>")
                names.append(joint.get("name", ""))
                limits.append(
                    (
                        float(limit.get("lower", "nan")),
                        float(limit.get("upper", "nan")),
                        float(limit.get("velocity", "nan")),
                    )
                )
            link = joint.find("child").get("link", "")  # type: ignore[union-attr]
        table = np.array(limits, dtype=np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(table)) or np.any(table[:, 0] >= table[:, 1]):
            raise ConfigError("urdf", "every actuated joint needs finite lower < upper and a velocity limit")
        return cls(tuple(names), table[:, 0].copy(), table[:, 1].copy(), table[:, 2].copy())
