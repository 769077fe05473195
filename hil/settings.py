"""Settings files: frozen dataclasses overridden from TOML or YAML, refusing what they do not know.

Every error names the field by its dotted path (`sensor.noise_position_m`), whether the field is
unknown, of the wrong type, or out of range (ranges are checked by the dataclasses themselves).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from hil.errors import ConfigError

__all__ = ["check_range", "override", "read_settings"]

T = TypeVar("T")


def read_settings(path: str | Path) -> dict[str, Any]:
    """The table in a `.toml`, `.yaml` or `.yml` file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), f"cannot read: {exc.strerror}") from None
    if path.suffix == ".toml":
        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(str(path), f"not valid TOML ({exc})") from None
    if path.suffix in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(str(path), f"not valid YAML ({str(exc).splitlines()[0]})") from None
        if data is None:
            return {}
        if not isinstance(data, dict):
            raise ConfigError(str(path), "must hold a mapping of settings")
        return data
    raise ConfigError(str(path), "expected a .toml, .yaml or .yml file")


def override(base: T, data: Mapping[str, Any], prefix: str = "") -> T:
    """`base` with the fields named in `data` replaced; nested dataclasses are overridden field by field."""
    assert dataclasses.is_dataclass(base) and not isinstance(base, type)
    hints = typing.get_type_hints(type(base))
    names = {f.name for f in dataclasses.fields(base)}
    for key in data:
        if key not in names:
            raise ConfigError(f"{prefix}{key}", f"unknown setting; expected one of {', '.join(sorted(names))}")
    changes: dict[str, Any] = {}
    for key, value in data.items():
        current = getattr(base, key)
        path = f"{prefix}{key}"
        if dataclasses.is_dataclass(current):
            if not isinstance(value, Mapping):
                raise ConfigError(path, "must be a table of settings")
            changes[key] = override(current, value, f"{path}.")
        else:
            changes[key] = _coerce(value, hints[key], path)
    try:
        return dataclasses.replace(base, **changes)
    except ConfigError as exc:
        raise ConfigError(f"{prefix}{exc.field}", exc.problem) from None


def _coerce(value: Any, hint: Any, path: str) -> Any:
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, f"must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(path, f"must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(path, f"must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(path, f"must be a string, got {value!r}")
        return value
    if typing.get_origin(hint) is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(path, f"must be a list, got {value!r}")
        return tuple(_coerce(v, typing.get_args(hint)[0], f"{path}[{i}]") for i, v in enumerate(value))
    raise ConfigError(path, f"cannot be set from a file (type {hint})")


def check_range(name: str, value: float, low: float, high: float, unit: str = "") -> None:
    """ConfigError naming `name` unless low <= value <= high (and finite)."""
    if not (isinstance(value, int | float) and math.isfinite(value) and low <= value <= high):
        suffix = f" {unit}" if unit else ""
        raise ConfigError(name, f"must be within [{low:g}, {high:g}]{suffix}, got {value}")
