"""`hil bench`: the system's figures beside the limits they stand on, measured in one run on this machine.

Every figure comes from the real processes on a real Zenoh bus on loopback, each started in its own
process group and stopped at the end; only the controllers' compute time and the raw MCAP writer are
measured in-process, because that is what they are. The stages: `loop` (1-4, 8), `recording` (5, 6),
`scale` (7), `view` (9); `cluster` holds what they share.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

import numpy as np

from hil.bus import open_session
from hil.commands.bench.cluster import BenchInterruptedError, BenchOptions, cluster, stats
from hil.commands.bench.loop import (
    baornn_steps,
    bus_round_trip,
    composed_round_trip,
    compute_per_step,
    hil_round_trip,
    models_arm_share,
    models_run,
    sim_run,
)
from hil.commands.bench.recording import raw_writer_rate, recorder_at, replay_rate, sustained
from hil.commands.bench.scale import carried, running, scale_with
from hil.commands.bench.view import view_cost
from hil.errors import ConfigError
from hil.runtime import stop_on_signals
from services.arm_emulator.profile import PROFILES
from services.controller.names import CONTROLLERS, DEFAULT_CONTROLLER

__all__ = ["ROWS", "add_arguments", "measure", "run", "table"]


PAIR: Final = "controller+emulator"
"""The control loop composed: the controller and the arm nodes of one executor, the recorder and the
trajectory in processes of their own."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="a short run that proves every measurement works")
    parser.add_argument("--json", metavar="FILE", help="write the figures to FILE")
    parser.add_argument(
        "--figures", metavar="DIR", help="draw the arms' latency and the virtual-time runs as PNG files in DIR"
    )
    parser.add_argument(
        "--scale-controller",
        choices=CONTROLLERS,
        default=DEFAULT_CONTROLLER,
        help="controller of every arm in the scale runs (default %(default)s)",
    )
    parser.add_argument("--max-arms", type=int, help="most arms the scale runs try (default 6; 1 with --quick)")
    parser.add_argument("--work-dir", metavar="DIR", help="keep the recordings and logs here (default: a temp dir)")


def machine() -> dict[str, Any]:
    from importlib.metadata import version

    model = [ln.split(":", 1)[1].strip() for ln in _cpuinfo().splitlines() if ln.startswith("model name")]
    return {
        "cpus": os.cpu_count(),
        "processor": model[0] if model else platform.machine(),
        "python": platform.python_version(),
        "zenoh": version("eclipse-zenoh"),
        "system": f"{platform.system()} {platform.release()}",
    }


def _cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def measure(options: BenchOptions, work: Path, stop: threading.Event, say: Callable[[str], None]) -> dict[str, Any]:
    def stage(title: str) -> None:
        if stop.is_set():
            raise BenchInterruptedError
        say(title)

    results: dict[str, Any] = {
        "machine": machine(),
        "quick": options.round_trips == BenchOptions.quick().round_trips,
        "options": dataclasses.asdict(options),
    }
    with cluster(work / "logs", stop) as c, open_session(c.bus()) as session:
        stage("(1) bare Zenoh round trip")
        bus, relay_us = bus_round_trip(c, session, options)
        results["bus_rtt_us"] = stats(bus)
        results["relay_cpu_us_per_msg"] = relay_us
        stage("(2) command-to-state round trip through the emulator")
        hil = hil_round_trip(c, session, options)
        results["hil_rtt_us"] = stats(hil)
        results["hil_to_bus_ratio"] = results["hil_rtt_us"]["p50"] / results["bus_rtt_us"]["p50"]
        stage("(2) composed: the emulator a component of this process")
        results["composed_hil_rtt_us"] = stats(composed_round_trip(session, c.bus(), options))
        results["composed_hil_to_bus_ratio"] = results["composed_hil_rtt_us"]["p50"] / results["bus_rtt_us"]["p50"]
        stage("(5) recorder")
        rates = []
        for rate in options.recorder_rates:
            r = recorder_at(c, session, work, rate, options.recorder_s)
            rates.append(r)
            say(f"    {rate} msgs/s: achieved {r['achieved_msgs_per_s']:.0f}, lost {r['lost']}")
            if not sustained(r):
                break
        results["recorder_runs"] = rates
        ok = [r["achieved_msgs_per_s"] for r in rates if r["lost"] == 0]
        results["recorder_max_msgs_per_s"] = max(ok) if ok else 0.0
        last = rates[-1]
        results["recorder_limited_by"] = (
            "recorder" if last["lost"] else "generator" if not sustained(last) else "highest rate tried"
        )
    results["raw_writer_msgs_per_s"] = raw_writer_rate(options.writer_messages)
    steps = {}
    for profile in ("ideal", "default"):
        stage(f"(3) faithful BAORNN steps, {profile} profile")
        steps[profile] = baornn_steps(work, profile, options, stop)
    results["baornn_steps_per_s"] = {p: s["steps_per_s"] for p, s in steps.items()}
    composed_steps = {}
    for profile in ("ideal", "default"):
        stage(f"(3) composed: faithful BAORNN steps, {profile} profile, the controller and the arm one container")
        composed_steps[profile] = baornn_steps(work, profile, options, stop, compose=PAIR)
    results["composed_baornn_steps_per_s"] = {p: s["steps_per_s"] for p, s in composed_steps.items()}
    results["command_latency_us"] = {p: s["command_latency_us"] for p, s in steps.items()}
    results["composed_command_latency_us"] = {p: s["command_latency_us"] for p, s in composed_steps.items()}
    stage("(3) composed: faithful BAORNN steps, ideal profile, every service in one process")
    results["composed_all_baornn_steps_per_s"] = baornn_steps(work, "ideal", options, stop, compose="all")[
        "steps_per_s"
    ]
    results["composed_baornn_to_separate"] = (
        results["composed_baornn_steps_per_s"]["ideal"] / results["baornn_steps_per_s"]["ideal"]
    )
    results["baornn_motions_per_step"] = {p: s["motions_per_step"] for p, s in steps.items()}
    rtt_s = results["bus_rtt_us"]["p50"] * 1e-6
    default = PROFILES["default"]
    per_motion_default = rtt_s + default.actuation.latency_s + 0.5 / default.sensor.rate_hz
    results["baornn_step_bound_per_s"] = {"ideal": 1.0 / (3 * rtt_s), "default": 1.0 / (3 * per_motion_default)}
    results["baornn_ideal_to_bound"] = (
        results["baornn_steps_per_s"]["ideal"] / results["baornn_step_bound_per_s"]["ideal"]
    )
    stage("(4) compute per step")
    results["compute_us_per_step"] = compute_per_step(options)
    with cluster(work / "replay-logs", stop) as c:
        stage("(6) replay at rate 0")
        replay = replay_rate(c, Path(steps["ideal"]["recording"]), stop)
    results["replay"] = replay
    results["replay_msgs_per_s"] = replay["msgs_per_s"]
    for composed, prefix in ((False, ""), (True, "composed_")):
        stage("(7) scale" + (", composed: a container per arm" if composed else ""))
        scale = []
        for arms in range(1, options.max_arms + 1):
            r = scale_with(arms, work, stop, options, composed)
            scale.append(r)
            latency = r["command_to_state_us"]
            say(
                f"    {arms} arms: p99 command to state {latency['p99'] if latency else float('nan'):.0f} us, "
                f"lost {r['lost']}, {r['commands_per_s_per_arm_min']:.0f} commands/s on the slowest arm"
            )
            if not running(r) or stop.is_set():
                break
        results[f"{prefix}scale_runs"] = scale
        carries = [carried(r) for r in scale]
        results[f"{prefix}max_arms"] = carries.index(False) if False in carries else len(carries)
        lossless = [running(r) for r in scale]
        results[f"{prefix}max_arms_lossless"] = lossless.index(False) if False in lossless else len(lossless)
    results["composed_cpu_per_arm"] = results["composed_scale_runs"][0]["cpu_percent"].get("arm0")
    one = results["scale_runs"][0]["cpu_percent"]
    results["separate_cpu_per_arm"] = {
        part: one.get(f"arm0-{part}") for part in ("emulator", "controller", "trajectory")
    } | {"recorder": one.get("recorder")}
    stage("(7) one arm's components alone, with no bus")
    results["models_arm"] = models_arm_share(options)
    if results["composed_cpu_per_arm"] is not None:
        results["composed_cpu_to_models"] = results["composed_cpu_per_arm"] / results["models_arm"]["cpu_percent"]
    stage("(8) virtual time: the rectangle, separate and composed")
    separate, pair = sim_run(work, options, None, stop), sim_run(work, options, PAIR, stop)
    pairs = []  # the composed run beside its models alone, in turn: the ratio is taken within each pair
    for _ in range(options.sim_pairs):
        composed_run = sim_run(work, options, "all", stop)
        pairs.append({**composed_run, "models_s": models_run(options)})
    results["sim_rectangle_s"] = {
        "virtual": options.sim_s,
        "up": separate["up_s"],
        "clock": separate["clock_s"],
        "composed_up": float(np.median([p["up_s"] for p in pairs])),
        "models": float(np.median([p["models_s"] for p in pairs])),
        "composed_clock": float(np.median([p["clock_s"] for p in pairs])),
        "composed_pair_up": pair["up_s"],
        "composed_pair_clock": pair["clock_s"],
        "composed_pairs": pairs,
    }
    results["composed_up_to_models"] = float(np.median([p["up_s"] / p["models_s"] for p in pairs]))
    results["separate_up_to_models"] = separate["up_s"] / results["sim_rectangle_s"]["models"]
    results["composed_clock_to_models"] = float(np.median([p["clock_s"] / p["models_s"] for p in pairs]))
    stage("(9) the live view: steps/s with a Foxglove client on every channel, and without a view")
    results["view"] = view_cost(work, options, stop)
    results["view_ratio"] = results["view"]["ratio"]
    return results


ROWS: Final = (
    ("bus_rtt_us", "(1) bare Zenoh round trip, p50 / p99 (us)"),
    ("relay_cpu_us_per_msg", "(1) CPU a Python process spends to receive and resend one sample (us)"),
    ("hil_rtt_us", "(2) command to state through the emulator, p50 / p99 (us)"),
    ("hil_to_bus_ratio", "(2) / (1), p50 (target <= 1.25)"),
    ("baornn_steps_per_s", "(3) faithful BAORNN steps/s, ideal / default"),
    ("baornn_step_bound_per_s", "(3) bound 1 / (3 x (round trip + latency + half a sensor period))"),
    ("baornn_ideal_to_bound", "(3) ideal over its bound (target >= 0.8)"),
    ("recorder_max_msgs_per_s", "(5) recorder, highest rate with zero loss (msgs/s)"),
    ("raw_writer_msgs_per_s", "(5) raw mcap writer, same messages (msgs/s)"),
    ("replay_msgs_per_s", "(6) replay --rate 0 (msgs/s)"),
    ("max_arms", "(7) separate: arms at 1 kHz, zero loss, p99 < 2 ms (target >= 1)"),
    ("max_arms_lossless", "(7) arms at 1 kHz with zero loss, any latency"),
    ("composed_hil_rtt_us", "(2) composed: command to state, the emulator in this process, p50 / p99 (us)"),
    ("composed_hil_to_bus_ratio", "(2) composed over (1), p50 (target <= 0.5)"),
    ("composed_baornn_steps_per_s", "(3) composed controller+emulator: faithful BAORNN steps/s, ideal / default"),
    ("composed_all_baornn_steps_per_s", "(3) composed all: faithful BAORNN steps/s, ideal"),
    ("composed_baornn_to_separate", "(3) composed over separate, ideal (target >= 4)"),
    ("composed_command_latency_us", "(3) composed: command to acknowledgement in that run, ideal / default (us)"),
    ("composed_max_arms", "(7) composed: arms at 1 kHz, zero loss, p99 < 2 ms (target >= 3)"),
    ("composed_cpu_per_arm", "(7) composed: one arm's container, % of a core"),
    ("models_arm", "(7) the same arm's components with no bus: % of a core, commands/s"),
    ("composed_cpu_to_models", "(7) composed: one arm's container over its components alone (target <= 1.5)"),
    ("separate_cpu_per_arm", "(7) separate, one arm: % of a core of emulator / controller / trajectory / recorder"),
    (
        "sim_rectangle_s",
        "(8) virtual time (s): rectangle; hil up / clock separate; composed all: hil up, its models alone, its "
        "clock; composed controller+emulator",
    ),
    (
        "composed_up_to_models",
        "(8) composed all: the whole hil up over its models alone, pairs' median (target <= 1.5)",
    ),
    ("separate_up_to_models", "(8) separate: the whole hil up over the models alone (target <= 2.5)"),
    ("composed_clock_to_models", "(8) composed all: the clock's time over the models alone, pairs' median"),
    ("view_ratio", "(9) live view: steps/s with a Foxglove client on every channel over without (target >= 0.95)"),
)


def _value(v: Any) -> str:
    if isinstance(v, dict) and "p50" in v:
        return f"{v['p50']:.0f} / {v['p99']:.0f}"
    if isinstance(v, dict):
        return " / ".join(_value(x) for x in v.values())
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def table(results: dict[str, Any]) -> str:
    lines = ["| figure | measured |", "|---|---|"]
    lines += [f"| {label} | {_value(results.get(key))} |" for key, label in ROWS]
    compute = results.get("compute_us_per_step", {})
    lines += [f"| (4) compute per step, {name} (us, p50) | {us:.0f} |" for name, us in compute.items()]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    options = BenchOptions.quick() if args.quick else BenchOptions()
    if args.max_arms is not None:
        if args.max_arms < 1:
            raise ConfigError("max_arms", f"must be at least 1, got {args.max_arms}")
        options = dataclasses.replace(options, max_arms=args.max_arms)
    options = dataclasses.replace(options, scale_controller=args.scale_controller)
    stop = stop_on_signals()
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        work = Path(args.work_dir) if args.work_dir else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        try:
            results = measure(options, work, stop, lambda text: print(text, flush=True))
        except BenchInterruptedError:
            print("hil bench: interrupted; every process it started is stopped", file=sys.stderr)
            return 130
    print(table(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
        print(f"figures: {args.json}")
    if args.figures:
        from hil.commands.bench.figures import draw

        for path in draw(results, Path(args.figures)):
            print(f"figure: {path}")
    return 130 if stop.is_set() else 0
