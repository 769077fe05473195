"""The live view's derived channel, free of I/O: the tracking error as the run's summary computes it,
sample by sample, and the controller's step rate.

Each end-effector position is paired with the newest reference stamped at or before it (as
`hil.summary.paired_reference` does: once a reference stamped at or after it has come, so the pairing
does not depend on which reached the view first), and the squared errors are summed from the first
reference on,
so the RMS over any window of the run is (sum_b - sum_a) / (count_b - count_a) between two messages.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from typing import Any, Final

import numpy as np
import numpy.typing as npt

__all__ = ["TRACKING_SCHEMA", "Tracking"]

Vector = npt.NDArray[np.float64]
REFERENCES_HELD: Final = 4096
"""References kept to pair poses with: seconds of a 1 kHz trajectory, more than a pose lags behind."""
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
    the reference the recording pairs it with, whichever of the two reached the view first."""

    def __init__(self) -> None:
        self._t_ref: deque[int] = deque(maxlen=REFERENCES_HELD)
        self._x_ref: deque[Vector] = deque(maxlen=REFERENCES_HELD)
        self._poses: deque[tuple[int, Vector, str]] = deque(maxlen=REFERENCES_HELD)
        self.first_ref_ns: int | None = None
        self.sum_sq = 0.0
        self.count = 0
        self.last: dict[str, Any] | None = None
        self._steps: deque[int] = deque()

    def reference(self, stamp_ns: int, x: Vector) -> dict[str, Any] | None:
        """Take a reference; the newest derived message it completes, if any."""
        if self._t_ref and stamp_ns < self._t_ref[-1]:
            return None  # out of order: the newest reference stays the newest
        if self.first_ref_ns is None:
            self.first_ref_ns = stamp_ns
        self._t_ref.append(stamp_ns)
        self._x_ref.append(x)
        return self._pair()

    def pose(self, stamp_ns: int, x: Vector, source: str) -> dict[str, Any] | None:
        """Take a pose measured at `stamp_ns`; the newest derived message it completes, if any."""
        if self.first_ref_ns is None or stamp_ns < self.first_ref_ns:
            return None
        self._poses.append((stamp_ns, x, source))
        return self._pair()

    def _pair(self) -> dict[str, Any] | None:
        done = None
        while self._poses and self._t_ref and self._poses[0][0] <= self._t_ref[-1]:
            stamp_ns, x, source = self._poses.popleft()
            i = bisect.bisect_right(self._t_ref, stamp_ns) - 1
            if i < 0:
                continue  # older than every reference kept
            done = self._paired(stamp_ns, self._x_ref[i] - x, source)
        return done

    def _paired(self, stamp_ns: int, error: Vector, source: str) -> dict[str, Any]:
        assert self.first_ref_ns is not None
        norm = float(np.linalg.norm(error))
        self.sum_sq += norm * norm
        self.count += 1
        self.last = {
            "stamp_ns": stamp_ns,
            "t_s": (stamp_ns - self.first_ref_ns) * 1e-9,
            "error_m": {"x": float(error[0]), "y": float(error[1]), "z": float(error[2])},
            "norm_m": norm,
            "rms_m": math.sqrt(self.sum_sq / self.count),
            "sum_sq_m2": self.sum_sq,
            "count": self.count,
            "steps_per_s": self.steps_per_s(stamp_ns),
            "pose": source,
        }
        return self.last

    def restart_sums(self) -> None:
        """The references kept, the errors summed again from here (another pose source)."""
        self.sum_sq, self.count, self.last = 0.0, 0, None
        self._poses.clear()

    def step(self, stamp_ns: int) -> None:
        self._steps.append(stamp_ns)

    def steps_per_s(self, now_ns: int) -> float:
        while self._steps and self._steps[0] < now_ns - RATE_WINDOW_S * 1e9:
            self._steps.popleft()
        return len(self._steps) / RATE_WINDOW_S
