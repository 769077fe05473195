"""`hil analyze`: a run's summary and figures recomputed from its recording alone, and several runs compared."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Final

import numpy as np

from hil.contents import contents, recorded_keys
from hil.errors import ConfigError, RecordingError
from hil.keys import SERVICE_ROLES, Keys
from hil.recording import Recorded, metadata, read_by_key, read_summary
from hil.summary import RunSummary, analysis_keys, summarize
from services.recorder.segments import SEGMENTS_METADATA
from services.recorder.sink import RECORDED_METADATA, KeyStats

__all__ = ["add_arguments", "report", "run", "timing_figure"]

COLUMNS: Final = (
    ("rms_error_m", "steady-state RMS (mm)", 1e3, ".3g"),
    ("max_error_m", "max error (mm)", 1e3, ".3g"),
    ("reached_time_s", "first within 10 mm (s)", 1.0, ".3g"),
    ("iteration_rate_hz", "steps/s", 1.0, ".4g"),
    ("motions_per_step", "motions/step", 1.0, ".3g"),
    ("compute_us_per_step", "compute/step (us)", 1.0, ".3g"),
    ("max_objective", "max g (m^2)", 1.0, ".3g"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", nargs="+", metavar="REC.mcap", help="recordings to analyse")
    parser.add_argument("--out", required=True, help="directory for the summaries, figures and report.md")
    parser.add_argument("--ns", default=None, help="namespace of the arm in the recordings (default: hil/iiwa14)")
    parser.add_argument(
        "--ros-namespace",
        metavar="NS",
        help="read the recordings by ROS 2 topic names under NS (e.g. /lbr for /lbr/joint_states), as "
        "`ros2 bag record` writes them (default: when a recording holds ROS 2 topics, the default names)",
    )
    parser.add_argument("--ros-remap", metavar="FILE", help="with ROS 2 topic names: remaps, one from:=to per line")
    parser.add_argument("--no-figures", action="store_true", help="summaries and the table only")


def _run_summary(path: Path, keys: Keys, recorded: Recorded) -> dict[str, Any]:
    """The same JSON as `hil up --summary-json`, from the recording and its metadata."""
    run_meta = metadata(path).get("hil_run", {})
    summary: RunSummary = summarize(path, keys, recorded)
    seed = run_meta.get("seed")
    return {
        **summary.to_json(),
        "recording": str(path),
        "scenario": run_meta.get("scenario"),
        "seed": int(seed) if seed is not None and seed.lstrip("-").isdigit() else seed,
        "restarts": service_restarts(path, keys),
        "controller": run_meta.get("controller"),
        "profile": run_meta.get("profile"),
        "clock": run_meta.get("clock"),
    }


def service_restarts(path: Path, keys: Keys) -> dict[str, int]:
    """Restarts of each service during the recording, seen as its publishers' sequence numbers starting
    again, and the recorder's as the segments joined (what `hil up` counts as it restarts them, but for
    the router, which publishes nothing)."""
    meta = metadata(path)
    recorded = meta.get(RECORDED_METADATA, {})
    restarts = {
        service: max((KeyStats.restarts_of(recorded.get(keys.of(role), "")) for role in roles), default=0)
        for service, roles in SERVICE_ROLES.items()
    }
    restarts["recorder"] = len(meta.get(SEGMENTS_METADATA, {"0": ""})) - 1  # one segment per life
    return {service: n for service, n in sorted(restarts.items()) if n}


def timing_figure(recorded: Recorded, keys: Keys, out: Path, title: str) -> None:
    """Control steps per second over the run, and the time from each command to the controller's next
    step (the wait for the pose measured after it) as a histogram."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    status_t = np.sort(np.array([m.log_time_ns for m in recorded[keys.status]], dtype=np.float64)) * 1e-9
    command_t = np.sort(np.array([m.log_time_ns for m in recorded[keys.command]], dtype=np.float64)) * 1e-9
    fig, (ax_rate, ax_wait) = plt.subplots(1, 2, figsize=(12, 4))
    fig.suptitle(title)
    if status_t.size > 1:
        t0 = status_t[0]
        edges = np.arange(0.0, status_t[-1] - t0 + 0.5, 0.5)
        counts, _ = np.histogram(status_t - t0, edges)
        ax_rate.step(edges[:-1], counts / 0.5, where="post")
    ax_rate.set(xlabel="t (s)", ylabel="control steps per second", title="step rate (0.5 s bins)")
    if command_t.size and status_t.size:
        nxt = np.searchsorted(status_t, command_t)
        ok = nxt < status_t.size
        waits = (status_t[nxt[ok]] - command_t[ok]) * 1e3
        ax_wait.hist(waits[waits < np.percentile(waits, 99.5)], bins=80)
        ax_wait.axvline(float(np.median(waits)), color="k", ls=":", label=f"median {np.median(waits):.2f} ms")
        ax_wait.legend(fontsize=8)
    ax_wait.set(xlabel="ms", ylabel="commands", title="command to the controller's next step")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)


def _cell(value: Any, scale: float, fmt: str) -> str:
    return "n/a" if value is None else format(value * scale, fmt)


def report(summaries: list[dict[str, Any]], figures: dict[str, list[str]], out: Path) -> Path:
    """report.md: one row per recording, then each recording's figures."""
    lines = [
        "# Analysis",
        "",
        "| recording | controller | profile | real time | " + " | ".join(label for _, label, _, _ in COLUMNS) + " |",
        "|---|---|---|---|" + "---|" * len(COLUMNS),
    ]
    for s in summaries:
        cells = [_cell(s.get(metric), scale, fmt) for metric, _, scale, fmt in COLUMNS]
        name = Path(s["recording"]).name
        realtime = s.get("realtime")
        if realtime is None:
            kept = "virtual time" if s.get("clock") == "sim" else "not reported"
        else:
            kept = "kept" if realtime["kept"] else "**not kept**"
        lines.append(
            f"| {name} | {s.get('controller') or ''} | {s.get('profile') or ''} | {kept} | " + " | ".join(cells) + " |"
        )
    for s in summaries:
        held = s.get("contents", {}).get("lines")
        if held:
            lines += ["", f"## {Path(s['recording']).name}: what it holds", "", *(f"- {line}" for line in held)]
    for name, pngs in figures.items():
        lines += ["", f"## {name}", "", *(f"![{png}]({png})" for png in pngs)]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def run(args: argparse.Namespace) -> int:
    paths = [Path(r) for r in args.recordings]
    for path in paths:  # every file is checked before anything is written
        if not path.is_file():
            raise RecordingError(f"{path}: no such file")
        read_summary(path)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError("out", f"{out} is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    if not args.no_figures:
        from hil.figures import error_figure, error_series, paper_figure
    summaries, figures, errors = [], {}, []
    stems = [p.stem if [q.stem for q in paths].count(p.stem) == 1 else f"{p.parent.name}-{p.stem}" for p in paths]
    for i, (path, stem) in enumerate(zip(paths, stems, strict=True), start=1):
        print(f"[{i}/{len(paths)}] {path}", flush=True)
        keys = recorded_keys(path, args.ns, args.ros_namespace, args.ros_remap)
        recorded = read_by_key(path, dict.fromkeys([*analysis_keys(path, keys), keys.ee_pose]), progress=True)
        summary = _run_summary(path, keys, recorded)
        held = contents(path, keys, recorded)
        summary["contents"] = held.to_json() | {"lines": [line.strip() for line in held.lines()]}
        print("\n".join(held.lines()), flush=True)
        (out / f"{stem}.json").write_text(json.dumps(summary, indent=2) + "\n")
        realtime = summary.get("realtime")
        if realtime is not None and not realtime["kept"]:
            print(f"  this run did not keep real time: {'; '.join(realtime['why'])}", flush=True)
        summaries.append(summary)
        if not args.no_figures and summary["rms_error_m"] is not None:
            paper_figure(recorded, keys, out / f"{stem}-paper.png", f"{stem}: {summary.get('controller') or ''}")
            timing_figure(recorded, keys, out / f"{stem}-timing.png", f"{stem}: timing")
            figures[stem] = [f"{stem}-paper.png", f"{stem}-timing.png"]
            errors.append((stem, error_series(recorded, keys)))
    if len(errors) > 1:
        error_figure(errors, out / "error.png", "position error, true pose")
        figures["compared"] = ["error.png"]
    path = report(summaries, figures, out)
    print(f"report: {path}")
    return 0
