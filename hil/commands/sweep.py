"""A sweep: the emulator's profile over a grid of two of its settings, every other setting kept, as
`hil experiment --sweep FILE` runs it (one run per point, controller and seed) and draws it (a heat map
per controller).

A sweep file (TOML or YAML) names the profile and the two axes, each a setting of the profile by its
dotted path and the values it takes, increasing::

    profile = "harsh"

    [axes]
    "actuation.latency_s" = [0.0, 0.001, 0.002, 0.005, 0.010]
    "sensor.noise_position_m" = [0.0, 0.0001, 0.0003, 0.001, 0.002]

Every point is checked as the emulator checks a profile before any run: a setting it does not have, or
a value out of its range, is refused in one line naming it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from hil.errors import ConfigError
from hil.settings import override, read_settings

__all__ = ["AXES", "Axis", "Point", "Sweep", "load_sweep"]

AXES: Final = 2
"""Settings a sweep varies: the two sides of its heat maps."""
KEYS: Final = ("profile", "axes")
"""What a sweep file holds."""
FIELD: Final = "sweep"


@dataclass(frozen=True)
class Axis:
    setting: str
    """The profile's setting, by its dotted path (`sensor.noise_position_m`)."""
    values: tuple[float, ...]

    @property
    def name(self) -> str:
        """The setting's own name, its last part (`noise_position_m`)."""
        return self.setting.rpartition(".")[2]


@dataclass(frozen=True)
class Point:
    """One point of the grid: the value of each axis, in the axes' order."""

    values: tuple[float, ...]
    label: str
    """`profile@name=value,name=value`: the point as a table's row names it."""
    tag: str
    """The point in a file name: `name=value` pairs joined by `-`."""
    settings: dict[str, Any]
    """The profile's settings at this point, nested as a profile file holds them (`hil up --config`)."""


@dataclass(frozen=True)
class Sweep:
    profile: str
    axes: tuple[Axis, ...]

    def points(self) -> list[Point]:
        """Every point of the grid, the first axis's values outermost."""
        first, second = self.axes
        return [self.point((a, b)) for a in first.values for b in second.values]

    def point(self, values: tuple[float, ...]) -> Point:
        pairs = [f"{axis.name}={value:g}" for axis, value in zip(self.axes, values, strict=True)]
        settings: dict[str, Any] = {}
        for axis, value in zip(self.axes, values, strict=True):
            _set(settings, axis.setting, value)
        return Point(values, f"{self.profile}@{','.join(pairs)}", "-".join(pairs), settings)


def _set(table: dict[str, Any], setting: str, value: float) -> None:
    *tables, name = setting.split(".")
    for part in tables:
        table = table.setdefault(part, {})
    table[name] = value


def _flat(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """The axes table with nested tables (TOML's unquoted dotted keys) as dotted paths."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, Mapping):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _values(setting: str, raw: Any) -> tuple[float, ...]:
    where = f"{FIELD}.axes.{setting}"
    if not isinstance(raw, list) or not raw:
        raise ConfigError(where, f"must be a list of numbers, got {raw!r}")
    for v in raw:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(where, f"must be a list of finite numbers, got {v!r}")
    values = tuple(float(v) for v in raw)
    if any(b <= a for a, b in itertools.pairwise(values)):
        raise ConfigError(where, f"its values must increase, got {list(values)}")
    return values


def load_sweep(path: str | Path) -> Sweep:
    """The sweep in `path`; ConfigError, naming what is wrong, for anything a run would not take."""
    from services.arm_emulator.profile import load_profile

    data = read_settings(path)
    unknown = sorted(set(data) - set(KEYS))
    if unknown:
        raise ConfigError(FIELD, f"unknown key {unknown[0]!r} in {path}; a sweep has {' and '.join(KEYS)}")
    if not isinstance(data.get("profile"), str):
        raise ConfigError(
            f"{FIELD}.profile", f"must name the profile the sweep starts from, got {data.get('profile')!r}"
        )
    base = load_profile(data["profile"])
    table = data.get("axes")
    if not isinstance(table, Mapping):
        raise ConfigError(f"{FIELD}.axes", "must be a table of settings, each with its list of values")
    raw = _flat(table)
    if len(raw) != AXES:
        raise ConfigError(f"{FIELD}.axes", f"must name {AXES} settings (a heat map's two sides), got {len(raw)}")
    axes = tuple(Axis(setting, _values(setting, values)) for setting, values in raw.items())
    sweep = Sweep(data["profile"], axes)
    for axis in axes:
        for value in axis.values:
            settings: dict[str, Any] = {}
            _set(settings, axis.setting, value)
            if "name" in settings or "seed" in settings:
                raise ConfigError(f"{FIELD}.axes.{axis.setting}", "is not a setting a sweep can vary")
            try:
                override(base, settings)
            except ConfigError as exc:
                raise ConfigError(f"{FIELD}.axes.{exc.field}", exc.problem) from None
    for point in sweep.points():  # settings that bound each other (a jitter and its latency), together
        try:
            override(base, point.settings)
        except ConfigError as exc:
            raise ConfigError(f"{FIELD}.axes.{exc.field}", f"{exc.problem} (at {point.label})") from None
    return sweep
