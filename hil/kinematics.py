"""Forward kinematics with Pinocchio: for the emulator (the arm's truth) and model-based baselines."""

from __future__ import annotations

import functools

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from hil.errors import ConfigError
from hil.robot import EE_FRAME

__all__ = ["Kinematics", "quat_xyzw"]

Vector = npt.NDArray[np.float64]


class Kinematics:
    """A Pinocchio model of the arm and its data, with the flange frame looked up once."""

    def __init__(self, urdf: str, ee_frame: str = EE_FRAME) -> None:
        self.model = pin.buildModelFromXML(urdf)
        self.data = self.model.createData()
        if not self.model.existFrame(ee_frame):
            raise ConfigError("ee_frame", f"URDF has no frame {ee_frame!r}")
        self.ee_id = self.model.getFrameId(ee_frame)

    @property
    def dof(self) -> int:
        return int(self.model.nq)

    def ee_pose(self, q: Vector) -> pin.SE3:
        """oMee: the flange pose in the world frame at configuration q."""
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.ee_id)

    def ee_position(self, q: Vector) -> Vector:
        return np.array(self.ee_pose(q).translation)

    def jacobian(self, q: Vector) -> npt.NDArray[np.float64]:
        """6 x m flange Jacobian: linear rows then angular rows, in world-aligned axes at the flange."""
        return np.asarray(pin.computeFrameJacobian(self.model, self.data, q, self.ee_id, pin.LOCAL_WORLD_ALIGNED))

    @functools.cached_property
    def link_names(self) -> list[str]:
        """Every link of the URDF but the root (the world frame), in model order."""
        return [f.name for f in self.model.frames if f.type == pin.FrameType.BODY and f.parentFrame != 0]

    @functools.cached_property
    def _link_ids(self) -> list[int]:
        return [self.model.getFrameId(n) for n in self.link_names]

    def link_poses(self, q: Vector) -> list[pin.SE3]:
        """oMlink for every link of `link_names`."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return [self.data.oMf[i] for i in self._link_ids]


def quat_xyzw(R: npt.NDArray[np.float64]) -> Vector:
    """Unit quaternion (x, y, z, w) of a rotation matrix."""
    return np.asarray(pin.Quaternion(R).coeffs(), dtype=np.float64)  # Eigen's order is x, y, z, w
