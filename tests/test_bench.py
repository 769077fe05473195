"""`hil bench --quick`: every measurement runs on the real processes and lands in the JSON; the figures
themselves come from full runs (docs/performance.md), not from this test."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from hil.commands.bench.cluster import BenchOptions
from services.controller.registry import CONTROLLERS
from tests.conftest import Processes, hil_command, scaled


@pytest.mark.alone  # its wall-clock runs are short: beside a test of two busy processes, one made no step in 3 s
def test_the_quick_bench_measures_every_figure(processes: Processes, tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    figures = tmp_path / "figures"
    bench = processes.start(
        "bench",
        hil_command("bench", "--quick", "--json", str(out), "--work-dir", str(tmp_path), "--figures", str(figures)),
    )
    assert bench.wait(scaled(180)) == 0, processes.log("bench")
    r = json.loads(out.read_text())
    for key in ("bus_rtt_us", "hil_rtt_us"):
        assert 0 < r[key]["p50"] <= r[key]["p99"] < 1e6
        assert r[key]["n"] == 300
    assert 0 < r["relay_cpu_us_per_msg"] < 1e4
    assert r["hil_to_bus_ratio"] == r["hil_rtt_us"]["p50"] / r["bus_rtt_us"]["p50"]
    assert r["hil_rtt_us"]["p50"] > r["bus_rtt_us"]["p50"]  # the emulator's round trip contains the bus's
    assert set(r["baornn_steps_per_s"]) == set(r["baornn_step_bound_per_s"]) == {"ideal", "default"}
    assert all(v > 0 for v in r["baornn_steps_per_s"].values())
    assert r["baornn_steps_per_s"]["ideal"] > r["baornn_steps_per_s"]["default"]
    assert set(r["compute_us_per_step"]) == set(CONTROLLERS)
    assert all(0 < us < 1e5 for us in r["compute_us_per_step"].values())
    (run,) = r["recorder_runs"]
    assert run["lost"] == 0 and run["recorded"] == run["sent"] == run["published_by_seq"]
    assert r["recorder_max_msgs_per_s"] == run["achieved_msgs_per_s"] > 0
    assert r["raw_writer_msgs_per_s"] > r["recorder_max_msgs_per_s"]
    assert r["replay"]["received"] == r["replay"]["messages"] > 0
    assert r["replay_msgs_per_s"] > 0
    (scale,) = r["scale_runs"]
    assert scale["lost"] == 0 and scale["failed"] == {} and set(scale["per_arm"]) == {"arm0"}
    assert 0 < scale["commands_per_s_per_arm_min"] <= 1000 * 1.05  # the controller's --max-rate holds
    assert r["max_arms"] in (0, 1)
    # composed: the same measurements with the services as components, beside the separate ones
    assert (
        0 < r["composed_hil_rtt_us"]["p50"] <= r["composed_hil_rtt_us"]["p99"] and r["composed_hil_rtt_us"]["n"] == 300
    )
    assert r["composed_hil_to_bus_ratio"] == r["composed_hil_rtt_us"]["p50"] / r["bus_rtt_us"]["p50"]
    assert set(r["composed_baornn_steps_per_s"]) == {"ideal", "default"}
    assert all(v > 0 for v in r["composed_baornn_steps_per_s"].values()) and r["composed_all_baornn_steps_per_s"] > 0
    (scale,) = r["composed_scale_runs"]
    assert scale["lost"] == 0 and scale["failed"] == {} and r["composed_max_arms"] in (0, 1)
    assert r["composed_cpu_per_arm"] == scale["cpu_percent"]["arm0"] > 0
    assert r["models_arm"]["cpu_percent"] > 0 and r["models_arm"]["commands_per_s"] > 0
    assert r["composed_cpu_to_models"] == r["composed_cpu_per_arm"] / r["models_arm"]["cpu_percent"]
    separate = r["separate_cpu_per_arm"]  # each process of the separate arm, and the recorder
    assert set(separate) == {"emulator", "controller", "trajectory", "recorder"} and all(
        v > 0 for v in separate.values()
    )
    sim = r["sim_rectangle_s"]
    assert sim["virtual"] == BenchOptions.quick().sim_s and all(
        0 < sim[f"{k}clock"] < sim[f"{k}up"] for k in ("", "composed_", "composed_pair_")
    )
    (pair,) = sim["composed_pairs"]  # the composed run and its models alone, one pair in a quick run
    assert 0 < sim["models"] == pair["models_s"] and sim["composed_up"] == pair["up_s"]
    assert r["composed_up_to_models"] == pair["up_s"] / pair["models_s"]
    assert r["composed_clock_to_models"] == pair["clock_s"] / pair["models_s"] < r["composed_up_to_models"]
    assert r["separate_up_to_models"] == sim["up"] / sim["models"]
    for name in ("bench-arms.png", "bench-virtual-time.png"):  # drawn from the same figures
        assert (figures / name).stat().st_size > 10_000, name
    view = r["view"]  # a client on every channel of the live view got messages, and the run went on
    assert len(view["steps_per_s_with_client"]) == len(view["steps_per_s_without_view"]) == 1
    assert view["ratio"] > 0 and view["client_messages_per_s"][0] > 10
    assert "| (1) bare Zenoh round trip" in processes.log("bench")


def test_an_interrupted_bench_stops_every_process_it_started(processes: Processes, tmp_path: Path) -> None:
    bench = processes.start("bench", hil_command("bench", "--quick", "--work-dir", str(tmp_path)))
    deadline = time.monotonic() + scaled(60)
    while "(3) faithful" not in processes.log("bench"):  # inside a whole `hil up` run
        assert bench.poll() is None and time.monotonic() < deadline, processes.log("bench")
        time.sleep(0.1)
    time.sleep(1.0)
    os.killpg(bench.pid, signal.SIGINT)
    assert bench.wait(scaled(15)) == 130
    assert "interrupted" in processes.log("bench")
    left = [p for p in Path("/proc").glob("[0-9]*") if str(tmp_path) in _cmdline(p)]
    assert left == []


def _cmdline(proc: Path) -> str:
    try:
        return (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""
