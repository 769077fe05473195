"""What the emulated arm and pose sensor do: named profiles, overridden from a TOML or YAML file."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

from hil.errors import ConfigError
from hil.settings import check_range, override, read_settings

__all__ = ["PROFILES", "Actuation", "Calibration", "EmulatorProfile", "Publishing", "Sensor", "load_profile"]

LATENCY_DISTRIBUTIONS: Final = ("uniform", "normal")


@dataclass(frozen=True)
class Actuation:
    latency_s: float = 1e-3
    """Mean time from a command's arrival to the start of the motion, s."""
    latency_jitter_s: float = 0.0
    """Half-width (uniform) or standard deviation (normal, truncated at zero) of the latency, s."""
    latency_distribution: str = "uniform"
    velocity_limits: bool = True
    """Move at most at the URDF's joint velocity limits (the KUKA figures); false teleports."""
    velocity_scale: float = 1.0
    """Fraction of the velocity limits the arm uses."""
    command_expiry_s: float = 0.05
    """A command whose stamp is older than this on arrival is not acted on (0 disables), s."""
    start_guard_s: float = 0.25
    """A command stamped this long before the arm started comes from a stale controller, s."""
    max_step_rad: float = 0.0
    """Safety limit: a command farther than this from the previous target on any joint is shortened
    to it along the same direction (fault `step_limited`), so no command makes the arm jump (0: off), rad."""

    def __post_init__(self) -> None:
        check_range("latency_s", self.latency_s, 0.0, 1.0, "s")
        check_range("latency_jitter_s", self.latency_jitter_s, 0.0, 0.5, "s")
        if self.latency_distribution not in LATENCY_DISTRIBUTIONS:
            choices = ", ".join(LATENCY_DISTRIBUTIONS)
            raise ConfigError("latency_distribution", f"must be one of {choices}, got {self.latency_distribution!r}")
        if self.latency_distribution == "uniform" and self.latency_jitter_s > self.latency_s:
            raise ConfigError("latency_jitter_s", "a uniform jitter cannot exceed the latency (it would go negative)")
        check_range("velocity_scale", self.velocity_scale, 0.01, 1.0)
        check_range("command_expiry_s", self.command_expiry_s, 0.0, 60.0, "s")
        check_range("start_guard_s", self.start_guard_s, 0.0, 60.0, "s")
        check_range("max_step_rad", self.max_step_rad, 0.0, 10.0, "rad")


@dataclass(frozen=True)
class Sensor:
    rate_hz: float = 1000.0
    """Rate of joint-state and pose samples, Hz."""
    latency_s: float = 0.0
    """A pose sample describes the arm this long before it is published, s."""
    noise_position_m: float = 1e-4
    """Standard deviation of the measured position, per axis, m."""
    noise_orientation_deg: float = 0.05
    """Standard deviation of the measured orientation, per rotation axis, deg."""
    drop_probability: float = 0.0
    """Chance that a pose sample is lost."""
    on_reach: bool = False
    """Also sample the moment the arm reaches a commanded target: the instantaneous measurement of a
    kinematic simulation, on top of the periodic samples."""

    def __post_init__(self) -> None:
        check_range("rate_hz", self.rate_hz, 1.0, 10_000.0, "Hz")
        check_range("latency_s", self.latency_s, 0.0, 1.0, "s")
        check_range("noise_position_m", self.noise_position_m, 0.0, 0.1, "m")
        check_range("noise_orientation_deg", self.noise_orientation_deg, 0.0, 30.0, "deg")
        check_range("drop_probability", self.drop_probability, 0.0, 0.5)

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)


@dataclass(frozen=True)
class Calibration:
    """How the true arm differs from the nominal URDF; it never leaves the emulator."""

    link_offsets_m: tuple[float, ...] = ()
    """Added to each joint origin's length along its own direction, m (one per joint; empty for none)."""
    joint_offsets_deg: tuple[float, ...] = ()
    """True joint angle minus the encoder's reading, deg (one per joint; empty for none)."""

    def __post_init__(self) -> None:
        for i, v in enumerate(self.link_offsets_m):
            check_range(f"link_offsets_m[{i}]", v, -0.05, 0.05, "m")
        for i, v in enumerate(self.joint_offsets_deg):
            check_range(f"joint_offsets_deg[{i}]", v, -10.0, 10.0, "deg")

    def check_dof(self, dof: int) -> None:
        for name in ("link_offsets_m", "joint_offsets_deg"):
            n = len(getattr(self, name))
            if n not in (0, dof):
                raise ConfigError(f"calibration.{name}", f"needs {dof} values (one per joint) or none, got {n}")


@dataclass(frozen=True)
class Publishing:
    tf_rate_hz: float = 50.0
    """Rate of the link transforms on the tf key, Hz (0 disables)."""
    description_period_s: float = 1.0
    """Period of the URDF on robot_description, s."""

    def __post_init__(self) -> None:
        check_range("tf_rate_hz", self.tf_rate_hz, 0.0, 1000.0, "Hz")
        check_range("description_period_s", self.description_period_s, 0.1, 3600.0, "s")


@dataclass(frozen=True)
class EmulatorProfile:
    name: str = "default"
    seed: int = 0
    actuation: Actuation = field(default_factory=Actuation)
    sensor: Sensor = field(default_factory=Sensor)
    calibration: Calibration = field(default_factory=Calibration)
    publishing: Publishing = field(default_factory=Publishing)


PROFILES: Final = {
    # The paper's conditions: kinematics and position limits only, measured the moment they change.
    "ideal": EmulatorProfile(
        name="ideal",
        actuation=Actuation(latency_s=0.0, velocity_limits=False),
        sensor=Sensor(noise_position_m=0.0, noise_orientation_deg=0.0, on_reach=True),
    ),
    # A KUKA LBR iiwa 14 on FRI at 1 kHz with an optical pose sensor of about 0.1 mm.
    "default": EmulatorProfile(name="default", actuation=Actuation(latency_s=1e-3, latency_jitter_s=2e-4)),
    # A slow, noisy link and a badly calibrated arm.
    "harsh": EmulatorProfile(
        name="harsh",
        actuation=Actuation(latency_s=5e-3, latency_jitter_s=1e-3, latency_distribution="normal"),
        sensor=Sensor(latency_s=2e-3, noise_position_m=1e-3, noise_orientation_deg=0.2, drop_probability=0.01),
        calibration=Calibration(
            link_offsets_m=(0.002, -0.003, 0.0015, -0.002, 0.0025, -0.001, 0.001),
            joint_offsets_deg=(0.2, -0.3, 0.1, 0.25, -0.15, 0.3, -0.2),
        ),
    ),
}


def load_profile(name: str = "default", path: str | Path | None = None) -> EmulatorProfile:
    """The named profile, with the fields in the TOML or YAML file at `path` overriding it."""
    if name not in PROFILES:
        raise ConfigError("profile", f"must be one of {', '.join(PROFILES)}, got {name!r}")
    profile = PROFILES[name]
    if path is None:
        return profile
    data = read_settings(path)
    if "name" in data:
        raise ConfigError("name", "is set by --profile, not by the file")
    return dataclasses.replace(override(profile, data), name=f"{name}+{Path(path).name}")
