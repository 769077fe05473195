"""Reference paths x_r(t) for the end-effector, free of I/O.

The paper's rectangle (eq. 20) and circle (eq. 21) leave some values out; the readings chosen here are
documented in docs/paper-reproduction.md ("How this project reads the paper").
"""

from __future__ import annotations

import bisect
import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt

from hil.errors import ConfigError

__all__ = ["SCENARIOS", "Circle", "Path3", "Polyline", "circle", "load_scenario", "rectangle"]

Vector = npt.NDArray[np.float64]

RECTANGLE_CORNERS = np.array([[-0.5, 0.5, 0.6], [0.5, 0.5, 0.6], [0.5, 0.5, 0.3], [-0.5, 0.5, 0.3]], dtype=np.float64)
"""a, b, c, d of eq. 20, m: the x-z plane at y = 0.5."""
RECTANGLE_PERIOD_S = 30.0


class Path3(Protocol):
    def position(self, t: float) -> Vector:
        """x_r(t), m, for t seconds after the path starts."""


@dataclass(frozen=True)
class Polyline:
    """Piecewise-linear path through waypoints at given times; `periodic` repeats it, else it holds the end."""

    times: Vector
    points: Vector
    periodic: bool = False
    _knots: list[float] = field(init=False, repr=False, compare=False)
    _slopes: Vector = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.points.ndim != 2 or self.points.shape[1] != 3 or len(self.times) != len(self.points):
            raise ConfigError("waypoints", "need one (x, y, z) point per time")
        if len(self.times) < 1 or not np.all(np.isfinite(self.times)) or not np.all(np.isfinite(self.points)):
            raise ConfigError("waypoints", "need at least one waypoint, all values finite")
        if np.any(np.diff(self.times) <= 0):
            raise ConfigError("waypoints", "times must increase strictly")
        if self.periodic and self.times[-1] <= self.times[0]:
            raise ConfigError("waypoints", "a periodic path needs a positive duration")
        # np.interp's segments, found and evaluated once per sample instead of once per axis: the same
        # float64 operations (slope, then slope * (t - t_j) + x_j), so the same bits, 4x faster
        object.__setattr__(self, "_knots", self.times.tolist())
        object.__setattr__(self, "_slopes", np.diff(self.points, axis=0) / np.diff(self.times)[:, None])

    def position(self, t: float) -> Vector:
        times = self.times
        if self.periodic:
            t = times[0] + (t - times[0]) % (times[-1] - times[0])
        if not math.isfinite(t):
            return np.array([np.interp(t, times, self.points[:, k]) for k in range(3)])
        j = bisect.bisect_right(self._knots, t) - 1
        # rows as [j, :]: numpy's stubs type a row so taken, where [j] alone is Any
        if j < 0:
            return self.points[0, :].copy()
        if j >= len(self._knots) - 1 or t == self._knots[j]:
            return self.points[j, :].copy()
        return self._slopes[j, :] * (t - self._knots[j]) + self.points[j, :]

    @classmethod
    def from_csv(cls, path: str | Path) -> Polyline:
        """Waypoints from a CSV file of `t,x,y,z` rows (s, m), with or without that header line."""
        rows: list[list[float]] = []
        try:
            with open(path, newline="", encoding="utf-8") as f:
                for lineno, row in enumerate(csv.reader(f), start=1):
                    if not row or (lineno == 1 and [c.strip() for c in row] == ["t", "x", "y", "z"]):
                        continue
                    if len(row) != 4:
                        raise ConfigError(f"{path}:{lineno}", f"expected 4 columns t,x,y,z, got {len(row)}")
                    try:
                        values = [float(c) for c in row]
                    except ValueError:
                        raise ConfigError(f"{path}:{lineno}", f"not numbers: {','.join(row)}") from None
                    if not all(math.isfinite(v) for v in values):
                        raise ConfigError(f"{path}:{lineno}", "values must be finite")
                    if rows and values[0] <= rows[-1][0]:
                        raise ConfigError(f"{path}:{lineno}", "times must increase strictly")
                    rows.append(values)
        except OSError as exc:
            raise ConfigError("scenario", f"cannot read {path}: {exc.strerror}") from None
        if not rows:
            raise ConfigError(str(path), "no waypoints")
        table = np.array(rows, dtype=np.float64)
        return cls(times=table[:, 0], points=table[:, 1:])


def rectangle(period_s: float = RECTANGLE_PERIOD_S) -> Polyline:
    """Eq. 20: a -> b -> c -> d -> a at constant speed along the perimeter, repeated every period."""
    if not (math.isfinite(period_s) and period_s > 0):
        raise ConfigError("period", f"must be positive, got {period_s}")
    points = np.vstack([RECTANGLE_CORNERS, RECTANGLE_CORNERS[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    return Polyline(times=arc / arc[-1] * period_s, points=points, periodic=True)


@dataclass(frozen=True)
class Circle:
    """Eq. 21: x_r(t) = centre + r cos(2 pi t / T) u + r sin(2 pi t / T) v."""

    centre: Vector
    u: Vector
    v: Vector
    radius: float = 0.2
    period_s: float = 15.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise ConfigError("radius", f"must be positive, got {self.radius}")
        if not (math.isfinite(self.period_s) and self.period_s > 0):
            raise ConfigError("period", f"must be positive, got {self.period_s}")

    def position(self, t: float) -> Vector:
        phase = 2.0 * math.pi * t / self.period_s
        return self.centre + self.radius * (math.cos(phase) * self.u + math.sin(phase) * self.v)


def circle(radius: float = 0.2, period_s: float = 15.0) -> Circle:
    """The paper's circle in the x-z plane at y = 0.5, centred at (0, 0.5, 0.5)."""
    return Circle(
        centre=np.array([0.0, 0.5, 0.5]),
        u=np.array([1.0, 0.0, 0.0]),
        v=np.array([0.0, 0.0, 1.0]),
        radius=radius,
        period_s=period_s,
    )


SCENARIOS = ("rectangle", "circle")


def load_scenario(name: str, period_s: float | None = None, radius: float = 0.2) -> Path3:
    """`rectangle`, `circle`, or the path of a waypoint CSV file."""
    if name == "rectangle":
        return rectangle(period_s or RECTANGLE_PERIOD_S)
    if name == "circle":
        return circle(radius=radius, period_s=period_s or 15.0)
    if name.endswith(".csv"):
        return Polyline.from_csv(name)
    raise ConfigError("scenario", f"must be rectangle, circle or a .csv waypoint file, got {name!r}")
