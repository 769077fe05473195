"""Sweeps (`hil.commands.sweep`, `hil experiment --sweep`): a profile over a grid of two of its settings, its file
checked before any run, and its heat maps."""

from __future__ import annotations

import csv
import subprocess
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest

from hil.commands.experiment import write_heat_maps
from hil.commands.sweep import load_sweep
from hil.errors import ConfigError
from hil.settings import override
from services.arm_emulator.profile import load_profile
from tests.conftest import hil_command, scaled

ROOT = Path(__file__).resolve().parents[1]
MAP = ROOT / "docs" / "sweeps" / "harsh-latency-noise.toml"


def test_the_maps_sweep_is_the_harsh_profile_over_latency_and_noise_with_the_rest_kept() -> None:
    """docs/sweeps/harsh-latency-noise.toml: 5 x 5 points, each the harsh profile with its actuation
    latency and position noise set there and every other setting (jitter, drops, calibration) kept."""
    sweep = load_sweep(MAP)
    assert [a.setting for a in sweep.axes] == ["actuation.latency_s", "sensor.noise_position_m"]
    assert sweep.axes[0].values == (0.0, 0.001, 0.002, 0.005, 0.010)
    assert sweep.axes[1].values == (0.0, 0.0001, 0.0003, 0.001, 0.002)
    points = sweep.points()
    assert len(points) == 25 and len({p.tag for p in points}) == 25
    harsh = load_profile("harsh")
    point = points[3 * 5 + 1]  # 5 ms, 0.1 mm
    assert point.label == "harsh@latency_s=0.005,noise_position_m=0.0001"
    profile = override(harsh, point.settings)
    assert (profile.actuation.latency_s, profile.sensor.noise_position_m) == (0.005, 0.0001)
    assert profile.actuation.latency_jitter_s == harsh.actuation.latency_jitter_s
    assert profile.sensor.drop_probability == harsh.sensor.drop_probability
    assert profile.calibration == harsh.calibration


def test_unquoted_dotted_settings_are_the_same_axes(tmp_path: Path) -> None:
    """In TOML, `[axes.sensor]` tables and quoted dotted keys name the same settings."""
    path = tmp_path / "nested.toml"
    path.write_text(
        'profile = "default"\n[axes.actuation]\nlatency_s = [0.001, 0.002]\n[axes.sensor]\nrate_hz = [500, 1000]\n'
    )
    assert [(a.setting, a.values) for a in load_sweep(path).axes] == [
        ("actuation.latency_s", (0.001, 0.002)),
        ("sensor.rate_hz", (500.0, 1000.0)),
    ]


GOOD_AXES = '"actuation.latency_s" = [0.0, 0.005]\n"sensor.noise_position_m" = [0.0, 0.001]\n'


@pytest.mark.parametrize(
    "text, error",
    [
        ('profile = "harsh"\nseeds = 3\n[axes]\n' + GOOD_AXES, "sweep: unknown key 'seeds'"),
        ("[axes]\n" + GOOD_AXES, "sweep.profile: must name the profile the sweep starts from, got None"),
        ('profile = "rough"\n[axes]\n' + GOOD_AXES, "profile: must be one of ideal, default, harsh, got 'rough'"),
        ('profile = "harsh"\naxes = 3\n', "sweep.axes: must be a table of settings"),
        ('profile = "harsh"\n[axes]\n"actuation.latency_s" = [0.0, 0.005]\n', "sweep.axes: must name 2 settings"),
        (
            'profile = "harsh"\n[axes]\n' + GOOD_AXES + '"sensor.rate_hz" = [500.0]\n',
            "sweep.axes: must name 2 settings (a heat map's two sides), got 3",
        ),
        (
            'profile = "harsh"\n[axes]\n"actuation.latency_x" = [0.0]\n"sensor.noise_position_m" = [0.0]\n',
            "sweep.axes.actuation.latency_x: unknown setting; expected one of ",
        ),
        (
            'profile = "harsh"\n[axes]\n"actuation.latency_s" = [0.0]\n"sensor.noise_position_m" = [0.0, 0.5]\n',
            "sweep.axes.sensor.noise_position_m: must be within [0, 0.1] m, got 0.5",
        ),
        (
            'profile = "harsh"\n[axes]\n"actuation.latency_s" = [0.005, 0.001]\n"sensor.noise_position_m" = [0.0]\n',
            "sweep.axes.actuation.latency_s: its values must increase, got [0.005, 0.001]",
        ),
        (
            'profile = "harsh"\n[axes]\n"actuation.latency_s" = []\n"sensor.noise_position_m" = [0.0]\n',
            "sweep.axes.actuation.latency_s: must be a list of numbers, got []",
        ),
        (
            'profile = "harsh"\n[axes]\n"actuation.latency_s" = ["5 ms"]\n"sensor.noise_position_m" = [0.0]\n',
            "sweep.axes.actuation.latency_s: must be a list of finite numbers, got '5 ms'",
        ),
        (
            'profile = "harsh"\n[axes]\n"actuation.latency_s" = [0.001]\n"sensor.on_reach" = [1.0]\n',
            "sweep.axes.sensor.on_reach: must be true or false, got 1.0",
        ),
        (
            'profile = "default"\n[axes]\n"actuation.latency_s" = [0.0003, 0.001]\n'
            '"actuation.latency_jitter_s" = [0.0, 0.0005]\n',
            "sweep.axes.actuation.latency_jitter_s: a uniform jitter cannot exceed the latency (it would go "
            "negative) (at default@latency_s=0.0003,latency_jitter_s=0.0005)",
        ),
    ],
    ids=[
        "unknown-key", "no-profile", "unknown-profile", "axes-not-a-table", "one-axis", "three-axes",
        "unknown-setting", "out-of-range", "decreasing", "empty", "not-a-number", "not-a-number-setting",
        "settings-that-bound-each-other",
    ],
)  # fmt: skip
def test_a_bad_sweep_is_refused_in_one_line_naming_what_is_wrong(tmp_path: Path, text: str, error: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as raised:
        load_sweep(path)
    assert str(raised.value).startswith(error) and "\n" not in str(raised.value), str(raised.value)


def test_hil_experiment_refuses_a_bad_sweep_before_any_run(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('profile = "harsh"\n[axes]\n"actuation.latency_s" = [0.0]\n"sensor.noise_position_m" = [-1.0]\n')
    out = tmp_path / "out"
    result = subprocess.run(
        hil_command("experiment", "--clock", "sim", "--sweep", str(path), "--out", str(out)),
        capture_output=True, text=True, timeout=scaled(60), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 2
    assert result.stderr.splitlines() == [
        "ERROR: sweep.axes.sensor.noise_position_m: must be within [0, 0.1] m, got -1.0"
    ], result.stderr
    assert not (out / "runs").exists() or not any((out / "runs").iterdir())
    both = subprocess.run(
        hil_command("experiment", "--sweep", str(MAP), "--profiles", "harsh", "--out", str(out)),
        capture_output=True, text=True, timeout=scaled(60), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert both.returncode == 2 and both.stderr.startswith("ERROR: profiles: a sweep names its own profile")


def test_the_heat_map_is_a_png_with_a_cell_per_point(tmp_path: Path) -> None:
    """`write_heat_maps`: one PNG per controller and scenario, read back as an image, from the rows of a
    sweep's runs (the mean over seeds at each point; a point with no finished run left blank)."""
    sweep = load_sweep(MAP)
    (latency, noise) = sweep.axes
    rows = [
        {
            "controller": controller,
            "scenario": "rectangle",
            latency.setting: a,
            noise.setting: b,
            "seed": seed,
            "rms_error_m": None if (a, b, controller) == (0.01, 0.002, "pinv") else 1e-4 + a * 0.3 + b * (1 + seed),
        }
        for controller in ("pinv", "baornn")
        for a in latency.values
        for b in noise.values
        for seed in (0, 1)
    ]
    write_heat_maps(rows, sweep, tmp_path, ["pinv", "baornn"], ["rectangle"])
    for controller in ("pinv", "baornn"):
        image = plt.imread(tmp_path / f"heat-rectangle-{controller}.png")
        assert image.ndim == 3 and image.shape[0] > 300 and image.shape[1] > 400
        assert float(np.std(image[..., :3])) > 0.05  # drawn, not blank


def test_a_sweep_runs_each_point_with_its_settings(tmp_path: Path) -> None:
    """A 2 x 2 sweep of `pinv` on the circle in virtual time, 10 s each: four real runs, each with its point's settings
    (`hil up --config`): more position noise gives a larger error at either latency, and the table, the
    rows and the heat map say which point each run was."""
    path = tmp_path / "tiny.toml"
    path.write_text(
        'profile = "default"\n[axes]\n"actuation.latency_s" = [0.001, 0.003]\n'
        '"sensor.noise_position_m" = [0.0, 0.002]\n'
    )
    out = tmp_path / "out"
    result = subprocess.run(
        hil_command(
            "experiment", "--clock", "sim", "--sweep", str(path), "--controllers", "pinv", "--scenarios", "circle",
            "--seeds", "1", "--duration", "10", "--jobs", "2", "--out", str(out),
        ),
        capture_output=True, text=True, timeout=scaled(300), stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    with open(out / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    rms = {
        (float(r["actuation.latency_s"]), float(r["sensor.noise_position_m"])): float(r["rms_error_m"]) for r in rows
    }
    assert set(rms) == {(0.001, 0.0), (0.001, 0.002), (0.003, 0.0), (0.003, 0.002)}
    for latency in (0.001, 0.003):
        assert rms[(latency, 0.002)] > 2 * rms[(latency, 0.0)], rms
    assert "default@latency_s=0.003,noise_position_m=0.002" in (out / "results.md").read_text()
    assert plt.imread(out / "heat-circle-pinv.png").shape[0] > 300
