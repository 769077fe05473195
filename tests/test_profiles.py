"""Emulator profiles: the three named ones, and overrides from TOML or YAML that name any bad field."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.errors import ConfigError
from services.arm_emulator.profile import PROFILES, load_profile


def test_the_named_profiles_say_what_the_contract_says() -> None:
    ideal, default, harsh = PROFILES["ideal"], PROFILES["default"], PROFILES["harsh"]
    assert ideal.actuation.latency_s == 0 and not ideal.actuation.velocity_limits
    assert ideal.sensor.noise_position_m == 0 and not any(ideal.calibration.link_offsets_m)
    assert default.actuation.velocity_limits and default.actuation.latency_s == 1e-3
    assert default.actuation.latency_jitter_s == 2e-4 and default.sensor.rate_hz == 1000
    assert (default.sensor.noise_position_m, default.sensor.noise_orientation_deg) == (1e-4, 0.05)
    assert harsh.actuation.latency_s == 5e-3 and harsh.actuation.latency_jitter_s > 0
    assert harsh.sensor.noise_position_m == 1e-3 and harsh.sensor.drop_probability == 0.01
    assert max(abs(v) for v in harsh.calibration.link_offsets_m) >= 0.002
    assert max(abs(v) for v in harsh.calibration.joint_offsets_deg) >= 0.1


def test_a_toml_file_overrides_fields_of_a_profile(tmp_path: Path) -> None:
    f = tmp_path / "lab.toml"
    f.write_text("seed = 4\n[sensor]\nrate_hz = 500\nnoise_position_m = 2e-4\n[actuation]\nvelocity_limits = false\n")
    profile = load_profile("harsh", f)
    assert profile.seed == 4 and profile.sensor.rate_hz == 500 and profile.sensor.noise_position_m == 2e-4
    assert not profile.actuation.velocity_limits
    assert profile.actuation.latency_s == 5e-3  # untouched fields keep the profile's values
    assert profile.name == "harsh+lab.toml"


def test_a_yaml_file_works_the_same(tmp_path: Path) -> None:
    f = tmp_path / "lab.yaml"
    f.write_text("calibration:\n  joint_offsets_deg: [0.1, 0, 0, 0, 0, 0, -0.1]\n")
    assert load_profile("default", f).calibration.joint_offsets_deg == (0.1, 0, 0, 0, 0, 0, -0.1)


@pytest.mark.parametrize(
    "text, field",
    [
        ("[sensor]\nnoise_positon_m = 1e-4\n", "sensor.noise_positon_m"),
        ("[sensor]\nnoise_position_m = -1e-4\n", "sensor.noise_position_m"),
        ("[sensor]\nrate_hz = 'fast'\n", "sensor.rate_hz"),
        ("[actuation]\nlatency_distribution = 'cauchy'\n", "actuation.latency_distribution"),
        ("[actuation]\nvelocity_limits = 1\n", "actuation.velocity_limits"),
        ("[calibration]\nlink_offsets_m = [0.5]\n", "calibration.link_offsets_m[0]"),
        ("sensor = 3\n", "sensor"),
        ("colour = 'orange'\n", "colour"),
        ("name = 'mine'\n", "name"),
    ],
)
def test_bad_settings_are_refused_naming_the_field(tmp_path: Path, text: str, field: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_profile("default", f)
    assert info.value.field == field


def test_unknown_profiles_and_unreadable_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="profile"):
        load_profile("gentle")
    with pytest.raises(ConfigError, match="cannot read"):
        load_profile("default", tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[sensor\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_profile("default", bad)
