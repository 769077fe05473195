"""`hil experiment`: a matrix of real runs (controller x scenario x profile x seed), each a full `hil up`
with its own router and processes over Zenoh, summarised into a CSV, a markdown table and figures.

A cell whose summary already exists in the output folder is not run again, so an interrupted matrix
resumes where it stopped. In virtual time, `--jobs N` runs N cells at a time: each gives the same
result however busy the CPUs are. With `--sweep FILE` the profiles are the points of a grid over two
settings of one profile (`hil.commands.sweep`), drawn as a heat map per controller.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import signal
import socket
import subprocess
import sys
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from hil.bus import SIM_DELAY_S, BusConfig, sim_delay_from_args
from hil.commands.sweep import Axis, Point, Sweep, load_sweep
from hil.errors import ConfigError, HilError
from hil.keys import Keys
from hil.lifetime import spawn
from hil.summary import summarize

__all__ = ["METRICS", "Cell", "add_arguments", "run"]

METRICS: Final = (
    ("rms_error_m", "steady-state RMS error (mm)", 1e3),
    ("max_error_m", "max error (mm)", 1e3),
    ("reached_time_s", "first within 10 mm (s)", 1.0),
    ("convergence_time_s", "stays within 10 mm from (s)", 1.0),
    ("motions_per_step", "motions/step", 1.0),
    ("iteration_rate_hz", "steps/s", 1.0),
    ("compute_us_per_step", "compute/step (us)", 1.0),
    ("max_joint_speed_ratio", "fastest joint / limit", 1.0),
    ("max_objective", "max g (m^2)", 1.0),
)


PAPER_FIGURES: Final = (
    ("baornn", "ideal"),
    ("baornn", "default"),
    ("baornn-secant", "default"),
    ("baornn-twin", "harsh"),
)
"""(controller, profile) runs drawn as the paper's Figs. 4 and 5, for seed 0 of each scenario."""


@dataclass(frozen=True)
class Cell:
    controller: str
    scenario: str
    profile: str
    seed: int
    point: Point | None = None
    """In a sweep (`--sweep`): the point of its grid, the profile's settings there."""

    @property
    def stem(self) -> str:
        at = f"-{self.point.tag}" if self.point is not None else ""
        return f"{self.controller}-{Path(self.scenario).stem}-{self.profile}{at}-s{self.seed}"

    @property
    def label(self) -> str:
        """The profile as the tables name it: the point of a sweep's grid, or the profile."""
        return self.point.label if self.point is not None else self.profile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from services.arm_emulator.profile import PROFILES
    from services.controller.names import CONTROLLERS

    parser.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated (default: all)")
    parser.add_argument("--scenarios", default="rectangle,circle", help="comma-separated rectangle, circle, FILE.csv")
    parser.add_argument("--profiles", help=f"comma-separated (default: all, {','.join(PROFILES)})")
    parser.add_argument(
        "--sweep",
        metavar="FILE",
        help="instead of --profiles: a profile over a grid of two of its settings (TOML or YAML, see "
        "hil.commands.sweep), drawn as a heat map per controller and scenario",
    )
    parser.add_argument("--seeds", type=int, default=3, help="seeds per cell (default %(default)s)")
    parser.add_argument(
        "--first-seed", type=int, default=0, help="the seeds are K..K+N-1, to share a matrix out (default 0)"
    )
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per run (default %(default)s)")
    parser.add_argument("--out", required=True, help="folder for recordings, summaries, results and figures")
    parser.add_argument(
        "--clock",
        choices=("real", "sim"),
        default="real",
        help="each run on the wall clock or in virtual time (faster, and the same run for the same seed)",
    )
    parser.add_argument(
        "--sim-delay",
        type=float,
        metavar="S",
        help=f"with --clock sim: virtual time a sample takes between the controller and the arm, s "
        f"(default {SIM_DELAY_S:g})",
    )
    parser.add_argument(
        "--compose",
        metavar="GROUPS",
        help="containers for each run, as `hil up --compose` takes them, or `none`: a process per service "
        "(default in virtual time, where a composed run is the same run to the byte: `all`, the whole run on "
        "one thread of one process (docs/concepts/executor.md); none on the wall clock)",
    )
    parser.add_argument(
        "--summary-only",
        action="store_true",
        help="the runs and their tables only: no figures, no in-process timing of each controller's compute",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="N",
        help="with --clock sim: runs at a time (default 1); a virtual-time run is the same however busy the CPUs",
    )


MAX_JOBS: Final = 16


class _Runs:
    """The `hil up` processes running, so that an interrupted matrix stops them all; and the router ports
    handed out, so that runs started together never share one."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._ports: set[int] = set()
        self.live: set[subprocess.Popen[str]] = set()
        self.interrupted = False

    def free_port(self) -> int:
        with self._lock:
            while True:
                with socket.socket() as s:
                    s.bind(("127.0.0.1", 0))
                    port = int(s.getsockname()[1])
                if port not in self._ports:
                    self._ports.add(port)
                    return port

    def run(self, argv: list[str]) -> tuple[int, str]:
        """Exit code and stderr of `argv`, a child that `interrupt` reaches and that ends with the matrix
        (`hil.lifetime`): started by this worker thread, which waits for it."""
        with spawn(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, new_group=False, text=True) as process:
            with self._lock:
                self.live.add(process)
                if self.interrupted:  # started as the matrix was interrupted
                    process.send_signal(signal.SIGINT)
            try:
                _, stderr = process.communicate()
            finally:
                with self._lock:
                    self.live.discard(process)
        return process.returncode, stderr

    def interrupt(self) -> None:
        """SIGINT every run still going: each `hil up` stops its services and keeps its recording."""
        with self._lock:
            self.interrupted = True
            for process in self.live:
                process.send_signal(signal.SIGINT)


def _run_cell(
    cell: Cell, duration: float, runs: Path, clock: str, sim_delay_s: float, compose: str, children: _Runs
) -> dict[str, Any]:
    summary = runs / f"{cell.stem}.json"
    record = runs / f"{cell.stem}.mcap"
    if summary.exists():  # a finished cell; one summarised by an older version is summarised again
        report = dict(json.loads(summary.read_text()))
        if record.exists() and any(metric not in report for metric, _, _ in METRICS):
            report.update(summarize(record, Keys()).to_json())
            summary.write_text(json.dumps(report, indent=2) + "\n")
        return report
    argv = [
        sys.executable,
        "-m",
        "hil",
        "up",
        "--controller",
        cell.controller,
        "--scenario",
        cell.scenario,
        "--profile",
        cell.profile,
        "--seed",
        str(cell.seed),
        "--duration",
        str(duration),
        "--record",
        str(record),
        "--force",
        "--summary-json",
        str(summary),
        "--clock",
        clock,
        *(["--sim-delay", f"{sim_delay_s:g}"] if clock == "sim" else []),
        *(["--compose", compose] if compose != "none" else []),
        *(["--config", str(runs.parent / "sweep" / f"{cell.point.tag}.yaml")] if cell.point is not None else []),
    ]
    for _attempt in range(2):  # a run that fails is tried once more, on another port, then reported
        if children.interrupted:
            raise HilError(f"run {cell.stem} interrupted")
        code, stderr = children.run([*argv, "--router", f"tcp/127.0.0.1:{children.free_port()}"])
        if code == 0 and summary.exists():
            return dict(json.loads(summary.read_text()))
        summary.unlink(missing_ok=True)  # an interrupted run summarises what it did: not a finished cell
        if children.interrupted:
            raise HilError(f"run {cell.stem} interrupted")
        last = (stderr.strip().splitlines() or ["no output"])[-1]
        print(f"  {cell.stem} failed: {last}", flush=True)
    raise HilError(f"run {cell.stem} failed twice: {last}")


def _outcome(future: Future[dict[str, Any]]) -> dict[str, Any] | HilError:
    try:
        return future.result()
    except HilError as exc:
        return exc


def _stats(values: list[float | None]) -> tuple[float, float, float, int]:
    """(mean, std, max, count) of the values that exist."""
    present = [v for v in values if v is not None and math.isfinite(v)]
    if not present:
        return math.nan, math.nan, math.nan, 0
    a = np.array(present)
    return float(a.mean()), float(a.std()), float(a.max()), len(present)


def _cell_text(values: list[float | None], scale: float, digits: int = 3) -> str:
    mean, std, _, n = _stats(values)
    if n == 0:
        return "never" if values else "n/a"
    text = f"{mean * scale:.{digits}g}"
    if n > 1:
        text += f" +- {std * scale:.2g}"
    if n < len(values):
        text += f" ({len(values) - n} never)"
    return text


def run(args: argparse.Namespace) -> int:
    controllers = [c for c in args.controllers.split(",") if c]
    scenarios = [s for s in args.scenarios.split(",") if s]
    sweep = None
    if args.sweep is not None:
        if args.profiles is not None:
            raise ConfigError("profiles", "a sweep names its own profile: give --sweep or --profiles, not both")
        sweep = load_sweep(args.sweep)
    from services.arm_emulator.profile import PROFILES, load_profile

    profiles = [sweep.profile] if sweep else [p for p in (args.profiles or ",".join(PROFILES)).split(",") if p]
    if args.seeds < 1:
        raise ConfigError("seeds", f"must be at least 1, got {args.seeds}")
    if args.first_seed < 0:
        raise ConfigError("first_seed", f"must not be negative, got {args.first_seed}")
    sim_delay = sim_delay_from_args(args)
    BusConfig(clock=args.clock, sim_delay_s=sim_delay)  # refuses a delay out of range before any run
    if not 1 <= args.jobs <= MAX_JOBS:
        raise ConfigError("jobs", f"must be within [1, {MAX_JOBS}], got {args.jobs}")
    if args.jobs > 1 and args.clock != "sim":
        raise ConfigError(
            "jobs", "runs share the CPUs only in virtual time (--clock sim): on the wall clock each would "
            "slow the others' loops and change their results"
        )  # fmt: skip
    from hil.commands.launch import compose_groups
    from services.controller.names import CONTROLLERS
    from services.trajectory.paths import load_scenario

    compose = args.compose or ("all" if args.clock == "sim" else "none")
    if compose != "none":
        compose_groups([compose], args.clock == "sim", "emulator")  # a bad one is refused before any run

    for c in controllers:
        if c not in CONTROLLERS:
            raise ConfigError("controllers", f"unknown controller {c!r}; known: {', '.join(CONTROLLERS)}")
    for p in profiles:
        load_profile(p)
    for s in scenarios:
        load_scenario(s)
    out = Path(args.out)
    runs = out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    points: list[Point | None] = list(sweep.points()) if sweep else [None]
    if sweep is not None:
        write_points(sweep, out / "sweep")
    cells = [
        Cell(c, s, p, seed, point)
        for s in scenarios
        for p in profiles
        for point in points
        for c in controllers
        for seed in range(args.first_seed, args.first_seed + args.seeds)
    ]
    children = _Runs()

    def run_cell(i: int, cell: Cell) -> dict[str, Any]:
        print(f"[{i}/{len(cells)}] {cell.stem}", flush=True)
        return _run_cell(cell, args.duration, runs, args.clock, sim_delay, compose, children)

    rows, failures = [], []
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(run_cell, i, cell) for i, cell in enumerate(cells, start=1)]
        try:
            outcomes = [_outcome(future) for future in futures]  # in the matrix's order, whatever order they end in
        except KeyboardInterrupt:
            for future in futures:
                future.cancel()
            children.interrupt()
            raise
    for cell, summary in zip(cells, outcomes, strict=True):
        if isinstance(summary, HilError):
            failures.append(str(summary))
            continue
        at = zip(sweep.axes, cell.point.values, strict=True) if sweep and cell.point else ()
        rows.append(
            {
                "controller": cell.controller,
                "scenario": cell.scenario,
                "profile": cell.label,
                **{axis.setting: value for axis, value in at},
                "seed": cell.seed,
                **{m: summary.get(m) for m, _, _ in METRICS},
            }
        )
    if not rows:
        raise HilError("every run failed: " + "; ".join(failures))
    with open(out / "runs.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    labels = [p.label for p in points if p is not None] if sweep else profiles
    write_tables(rows, out, controllers, scenarios, labels, runs_as(args.clock, compose))
    if sweep is not None:
        write_heat_maps(rows, sweep, out, controllers, scenarios)
    elif not args.summary_only:
        write_figures(rows, out, runs, controllers, scenarios, profiles, args.first_seed)
        with open(out / "results.md", "a") as f:
            f.write("\n" + "\n".join(compute_table(controllers)) + "\n")
    if failures:
        (out / "failures.txt").write_text("\n".join(failures) + "\n")
        print(f"{len(failures)} run(s) failed: {out / 'failures.txt'}")
    print(f"results: {out / 'results.md'}, {out / 'runs.csv'}, {out / 'summary.csv'}")
    return 1 if failures else 0


def runs_as(clock: str, compose: str) -> str:
    """How each run was made, as results.md says it."""
    where = "each service a process of its own" if compose == "none" else f"composed as `--compose {compose}`"
    when = "in virtual time" if clock == "sim" else "on the wall clock"
    return f"a whole `hil up`, {where}, {when}"


def write_tables(
    rows: list[dict[str, Any]],
    out: Path,
    controllers: list[str],
    scenarios: list[str],
    profiles: list[str],
    how: str = runs_as("real", "none"),
) -> None:
    """summary.csv (mean, std, max per cell and metric) and results.md (one table per scenario); `how`
    says how each run was made."""
    summary_rows = []
    lines = [f"Mean +- standard deviation over {len({r['seed'] for r in rows})} seed(s); each run {how}.", ""]
    for scenario in scenarios:
        lines += [
            f"## {scenario}",
            "",
            "| profile | controller | " + " | ".join(label for _, label, _ in METRICS) + " |",
            "|---|---|" + "---|" * len(METRICS),
        ]
        for profile in profiles:
            for controller in controllers:
                cell = [
                    r for r in rows if (r["controller"], r["scenario"], r["profile"]) == (controller, scenario, profile)
                ]
                if not cell:
                    continue
                texts = []
                entry: dict[str, Any] = {"controller": controller, "scenario": scenario, "profile": profile}
                for metric, _, scale in METRICS:
                    values = [r[metric] for r in cell]
                    mean, std, worst, _ = _stats(values)
                    entry.update({f"{metric}_mean": mean, f"{metric}_std": std, f"{metric}_max": worst})
                    texts.append(_cell_text(values, scale))
                summary_rows.append(entry)
                lines.append(f"| {profile} | {controller} | " + " | ".join(texts) + " |")
        lines.append("")
    (out / "results.md").write_text("\n".join(lines))
    with open(out / "summary.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(summary_rows[0]))
        writer.writeheader()
        writer.writerows(summary_rows)


def compute_times_us(controllers: list[str], duration_s: float = 10.0) -> dict[str, npt.NDArray[np.float64]]:
    """Compute time per step (us) of each controller alone in this process: the emulator's models in
    virtual time (`services.simulation`), the ideal profile, the rectangle, steps after the
    first 20%."""
    from hil.robot import ArmSpec, read_urdf
    from services.arm_emulator.profile import PROFILES
    from services.controller.registry import ControllerSettings, make_controller
    from services.simulation import simulate
    from services.trajectory.paths import rectangle

    arm = ArmSpec.from_urdf(read_urdf())
    times = {}
    for name in controllers:
        result = simulate(
            make_controller(name, ControllerSettings(), arm, 0), rectangle(), PROFILES["ideal"], duration_s
        )
        times[name] = result.compute_s[len(result.compute_s) // 5 :] * 1e6
    return times


def compute_table(controllers: list[str], duration_s: float = 10.0) -> list[str]:
    """The markdown table of `compute_times_us`."""
    lines = [
        "## Compute time per step, in-process",
        "",
        f"Each controller alone, against the emulator's models in virtual time (ideal profile, rectangle, "
        f"{duration_s:g} s, steps after the first 20%); no bus, so no waiting and no contention.",
        "",
        "| controller | p50 (us) | mean (us) | p99 (us) |",
        "|---|---|---|---|",
    ]
    for name, us in compute_times_us(controllers, duration_s).items():
        lines.append(f"| {name} | {np.median(us):.1f} | {us.mean():.1f} | {np.percentile(us, 99):.1f} |")
    return lines


def write_figures(
    rows: list[dict[str, Any]],
    out: Path,
    runs: Path,
    controllers: list[str],
    scenarios: list[str],
    profiles: list[str],
    seed: int = 0,
) -> None:
    """rms-SCENARIO.png (RMS per controller and profile) and error-SCENARIO-PROFILE.png (`seed`, the first
    seed, over time)."""
    import matplotlib.pyplot as plt

    from hil.figures import error_figure, error_series, paper_figure

    for scenario in scenarios:
        name = Path(scenario).stem
        fig, ax = plt.subplots(figsize=(10, 4.5))
        width = 0.8 / max(len(profiles), 1)
        for j, profile in enumerate(profiles):
            means, errs = [], []
            for controller in controllers:
                values = [
                    r["rms_error_m"]
                    for r in rows
                    if (r["controller"], r["scenario"], r["profile"]) == (controller, scenario, profile)
                ]
                mean, std, _, _ = _stats(values)
                means.append(mean * 1e3)
                errs.append(std * 1e3)
            ax.bar(np.arange(len(controllers)) + j * width, means, width, yerr=errs, label=profile)
        ax.set_yscale("log")
        ax.set_xticks(np.arange(len(controllers)) + width * (len(profiles) - 1) / 2, controllers)
        ax.set(ylabel="steady-state RMS error (mm)", title=f"{name}: steady-state RMS error, mean over seeds")
        ax.axhline(45, color="r", ls=":", lw=1, label="paper's bound (45 mm)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / f"rms-{name}.png", dpi=90)
        plt.close(fig)
        for controller, profile in PAPER_FIGURES:
            recording = runs / f"{Cell(controller, scenario, profile, seed).stem}.mcap"
            if recording.exists():
                paper_figure(
                    recording,
                    Keys(),
                    out / f"paper-{name}-{controller}-{profile}.png",
                    f"{name}: {controller}, {profile} profile, seed {seed}",
                )
        for profile in profiles:
            recordings = [(c, runs / f"{Cell(c, scenario, profile, seed).stem}.mcap") for c in controllers]
            recordings = [(c, p) for c, p in recordings if p.exists()]
            if recordings:
                error_figure(
                    [(c, error_series(p, Keys())) for c, p in recordings],
                    out / f"error-{name}-{profile}.png",
                    f"{name}, {profile} profile, seed {seed}",
                )


def write_points(sweep: Sweep, folder: Path) -> None:
    """Each point's settings as a profile file `hil up --config` takes: FOLDER/TAG.yaml."""
    import yaml

    folder.mkdir(parents=True, exist_ok=True)
    for point in sweep.points():
        (folder / f"{point.tag}.yaml").write_text(yaml.safe_dump(point.settings, sort_keys=True))


_UNITS: Final = {"_s": ("ms", 1e3), "_m": ("mm", 1e3), "_deg": ("deg", 1.0), "_hz": ("Hz", 1.0)}
"""How an axis's setting is shown, by the unit its name ends in."""


def _axis_ticks(axis: Axis) -> tuple[str, list[float], float]:
    words = axis.setting.replace(".", " ").replace("_", " ")
    for suffix, (unit, scale) in _UNITS.items():
        if axis.setting.endswith(suffix):
            return f"{words.rpartition(' ')[0]} ({unit})", list(axis.values), scale
    return words, list(axis.values), 1.0


def write_heat_maps(
    rows: list[dict[str, Any]], sweep: Sweep, out: Path, controllers: list[str], scenarios: list[str]
) -> None:
    """heat-SCENARIO-CONTROLLER.png: the mean steady-state RMS error over the seeds at each point of the
    sweep's grid, with the contour where it is 2 mm."""
    from hil.figures import heat_map

    first, second = sweep.axes
    for scenario in scenarios:
        for controller in controllers:
            grid = np.full((len(first.values), len(second.values)), np.nan)
            for (i, a), (j, b) in itertools.product(enumerate(first.values), enumerate(second.values)):
                values = [
                    r["rms_error_m"]
                    for r in rows
                    if (r["controller"], r["scenario"], r[first.setting], r[second.setting])
                    == (controller, scenario, a, b)
                ]
                grid[i, j] = _stats(values)[0]
            name = Path(scenario).stem
            heat_map(
                grid, _axis_ticks(first), _axis_ticks(second), out / f"heat-{name}-{controller}.png",
                f"{controller} on the {name}: the {sweep.profile} profile, the rest of it kept",
            )  # fmt: skip
