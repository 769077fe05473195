"""The live view's derived channel, free of I/O: the tracking error as the run's summary computes it,
sample by sample, and the controller's step rate.

Each end-effector position is paired with the newest reference stamped at or before it (as
`hil.summary.paired_reference` does: once a reference stamped at or after it has come, so the pairing
does not depend on which reached the view first), and the squared errors are summed from the first
reference on,
so the RMS over any window of the run is (sum_b - sum_a) / (count_b - count_a) between two messages.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Final

import numpy as np
import numpy.typing as npt

__all__ = ["TRACKING_SCHEMA", "Tracking"]

Vector = npt.NDArray[np.float64]
RATE_WINDOW_S: Final = 1.0

TRACKING_SCHEMA: Final = {
    "type": "object",
    "title": "hil.Tracking",
    "properties": {
        "stamp_ns": {"type": "integer", "description": "header stamp of the pose, ns"},
        "t_s": {"type": "number", "description": "from the first reference, s"},
        "error_m": {
            "type": "object",
            "description": "reference minus end-effector position, m",
            "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
        },
        "norm_m": {"type": "number", "description": "|reference - position|, m"},
        "rms_m": {"type": "number", "description": "RMS of the error since the first reference, m"},
        "sum_sq_m2": {"type": "number", "description": "sum of the squared errors since the first reference"},
        "count": {"type": "integer", "description": "poses paired since the first reference"},
        "steps_per_s": {"type": "number", "description": "controller steps over the last second"},
        "pose": {"type": "string", "description": "the key the positions come from"},
    },
}


class Tracking:
    """Poses are held until a reference stamped at or after them has come, so that each is paired with
    the reference the recording pairs it with, whichever of the two reached the view first. Samples are
    taken in batches, as arrays."""

    def __init__(self) -> None:
        self._t_ref = np.zeros(0, dtype=np.int64)
        self._x_ref = np.zeros((0, 3))
        self._t_pose = np.zeros(0, dtype=np.int64)
        self._x_pose = np.zeros((0, 3))
        self.first_ref_ns: int | None = None
        self.sum_sq = 0.0
        self.count = 0
        self.last: dict[str, Any] | None = None
        self._steps: deque[int] = deque()

    def add(
        self, t_ref: npt.ArrayLike, x_ref: Vector, t_pose: npt.ArrayLike, x_pose: Vector, source: str
    ) -> dict[str, Any] | None:
        """Take references and poses (stamps in ns, positions (n, 3)), each in stamp order; the derived
        message of the newest pose they complete, if any."""
        t_ref, t_pose = np.asarray(t_ref, dtype=np.int64), np.asarray(t_pose, dtype=np.int64)
        if t_ref.size:
            newer = t_ref > (self._t_ref[-1] if self._t_ref.size else np.iinfo(np.int64).min)
            self._t_ref = np.concatenate([self._t_ref, t_ref[newer]])  # out of order: the newest stays newest
            self._x_ref = np.concatenate([self._x_ref, np.asarray(x_ref).reshape(-1, 3)[newer]])
            if self.first_ref_ns is None and self._t_ref.size:
                self.first_ref_ns = int(self._t_ref[0])
        if self.first_ref_ns is None:
            return None
        if t_pose.size:
            after = t_pose >= self.first_ref_ns
            self._t_pose = np.concatenate([self._t_pose, t_pose[after]])
            self._x_pose = np.concatenate([self._x_pose, np.asarray(x_pose).reshape(-1, 3)[after]])
        ready = int(np.searchsorted(self._t_pose, self._t_ref[-1], side="right"))
        if ready == 0:
            return None
        t, x = self._t_pose[:ready], self._x_pose[:ready]
        self._t_pose, self._x_pose = self._t_pose[ready:], self._x_pose[ready:]
        i = np.searchsorted(self._t_ref, t, side="right") - 1
        keep = i >= 0  # older than every reference kept: not paired
        t, x, i = t[keep], x[keep], i[keep]
        if not t.size:
            return None
        error = self._x_ref[i] - x
        norms = np.linalg.norm(error, axis=1)
        self.sum_sq += float(np.sum(norms**2))
        self.count += int(t.size)
        self._t_ref, self._x_ref = self._t_ref[i[-1] :], self._x_ref[i[-1] :]  # no later pose needs those before
        stamp = int(t[-1])
        self.last = {
            "stamp_ns": stamp,
            "t_s": (stamp - self.first_ref_ns) * 1e-9,
            "error_m": {"x": float(error[-1, 0]), "y": float(error[-1, 1]), "z": float(error[-1, 2])},
            "norm_m": float(norms[-1]),
            "rms_m": math.sqrt(self.sum_sq / self.count),
            "sum_sq_m2": self.sum_sq,
            "count": self.count,
            "steps_per_s": self.steps_per_s(stamp),
            "pose": source,
        }
        return self.last

    def restart_sums(self) -> None:
        """The references kept, the errors summed again from here (another pose source)."""
        self.sum_sq, self.count, self.last = 0.0, 0, None
        self._t_pose, self._x_pose = np.zeros(0, dtype=np.int64), np.zeros((0, 3))

    def step(self, stamp_ns: int) -> None:
        self._steps.append(stamp_ns)

    def steps_per_s(self, now_ns: int) -> float:
        while self._steps and self._steps[0] < now_ns - RATE_WINDOW_S * 1e9:
            self._steps.popleft()
        return len(self._steps) / RATE_WINDOW_S
