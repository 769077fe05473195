"""`hil bench` stage 7: how many arms this machine carries at 1 kHz, separate and composed."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any, Final

from hil.bus import open_session
from hil.commands.bench.cluster import NS, BenchOptions, cluster, cpu_seconds, rss_mib
from hil.container import prefixed
from hil.keys import Keys
from hil.messages import FaultCode, diagnostic_values, stamp_ns
from hil.recording import message_counts, metadata, read_by_key
from services.recorder.sink import RECORDED_METADATA, KeyStats

__all__ = ["SCALE_LATENCY_P99_US", "carried", "running", "scale_with"]


SCALE_LATENCY_P99_US: Final = 2000.0
"""Scale: an arm counts as carried while the p99 command-to-state time stays under this."""


MIN_STEP_HZ: Final = 10.0
"""Scale: an arm whose controller commands less often than this has stalled."""


def scale_with(
    arms: int, work: Path, stop: threading.Event, options: BenchOptions, composed: bool = False
) -> dict[str, Any]:
    """(7) `arms` arms, each an emulator (ideal profile, 1 kHz sensor), a controller capped at the sensor
    rate and a trajectory under its own namespace (`composed`: the three components of one container
    per arm), all recorded by one recorder. Command to state is each arm's own account (its diagnostics,
    recorded): from sending a command to holding the pose that acknowledges it, as the controller waited
    for it, over the arm's whole life; the worst arm's. Nothing else subscribes: an observer's callbacks
    would take the cores the arms run on."""
    stem = f"scale-{arms}" + ("-composed" if composed else "")
    out = work / f"{stem}.mcap"
    with cluster(work / f"{stem}-logs", stop) as c, open_session(c.bus()) as session:
        c.start("recorder", "recorder", NS, "--out", str(out), "--force")
        c.wait_alive(session, NS, ["recorder"])
        names = [f"arm{i}" for i in range(arms)]
        controller = ["--controller", options.scale_controller, "--max-rate", str(options.scale_rate_hz)]
        for arm in names:
            ns = f"{NS}/{arm}"
            if composed:
                own = ["--emulator.profile", "ideal", *prefixed("controller", controller)]
                own += ["--trajectory.scenario", "circle"]
                bus = ["--ns", ns, "--connect", c.endpoint]
                c.run.start(arm, ["container", "emulator+controller+trajectory", *bus, *own])
            else:
                c.start(f"{arm}-emulator", "emulator", ns, "--profile", "ideal")
                c.start(f"{arm}-controller", "controller", ns, *controller)
        for arm in names:
            c.wait_alive(session, f"{NS}/{arm}", ["emulator", "controller"])
        if not composed:
            for arm in names:
                c.start(f"{arm}-trajectory", "trajectory", f"{NS}/{arm}", "--scenario", "circle")
        for arm in names:  # a trajectory still starting when the window opens would leave its arm idle in it
            c.wait_alive(session, f"{NS}/{arm}", ["trajectory"])
        time.sleep(1.0)  # every loop running
        window = (time.time_ns(), time.time_ns() + round(options.scale_s * 1e9))
        pids = {name: child.process.pid for name, child in c.run.children.items()}
        cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
        stop.wait(options.scale_s)
        cpu = {name: _share(cpu0[name], cpu_seconds(pid), options.scale_s) for name, pid in pids.items()}
        rss = {name: rss_mib(child.process.pid) for name, child in c.run.children.items()}
        codes = c.close()
    failed = {name: code for name, code in codes.items() if code != 0}
    recorded = metadata(out).get(RECORDED_METADATA, {})
    counts = message_counts(out)
    lost = {k: (KeyStats.published_of(v) or 0) - counts.get(k, 0) for k, v in recorded.items()}
    accounts = _arm_accounts(out, names, window)
    p99 = [a["ack_wait_p99_s"] for a in accounts.values() if a["ack_wait_p99_s"] is not None]
    p50 = [a["ack_wait_p50_s"] for a in accounts.values() if a["ack_wait_p50_s"] is not None]
    return {
        "arms": arms,
        "command_to_state_us": {"p50": max(p50) * 1e6, "p99": max(p99) * 1e6} if len(p99) == arms else None,
        "lost": sum(max(n, 0) for n in lost.values()),
        "unanswered_commands": sum(a["unanswered_commands"] for a in accounts.values()),
        "deadline_misses": int(sum(a["deadline_misses"] for a in accounts.values())),
        "recorded_messages": sum(counts.values()),
        "commands_per_s_per_arm_min": min(a["commands_per_s"] for a in accounts.values()),
        "per_arm": accounts,
        "rss_mib": rss,
        "cpu_percent": cpu,
        "failed": failed,
    }


def _arm_accounts(path: Path, names: list[str], window: tuple[int, int]) -> dict[str, dict[str, Any]]:
    """Per arm, from the recording: commands per second sent within `window` (by their stamps), and the
    controller's and the emulator's last reports of their latencies and missed deadlines."""
    keys = {arm: Keys(f"{NS}/{arm}") for arm in names}
    recorded = read_by_key(path, [k for ks in keys.values() for k in (ks.command, ks.diagnostics, ks.faults)])
    out = {}
    for arm, k in keys.items():
        sent = sum(1 for m in recorded[k.command] if window[0] <= stamp_ns(m.msg) < window[1])
        last: dict[str, dict[str, float]] = {}
        for m in sorted(recorded[k.diagnostics], key=lambda m: m.log_time_ns):
            last.update(diagnostic_values(m.msg))
        controller, emulator = last.get("controller", {}), last.get("emulator", {})
        out[arm] = {
            "commands_per_s": sent / ((window[1] - window[0]) * 1e-9),
            "ack_wait_p50_s": controller.get("ack_wait_p50_s"),
            "ack_wait_p99_s": controller.get("ack_wait_p99_s"),
            "command_latency_p99_s": emulator.get("command_latency_p99_s"),
            "deadline_misses": controller.get("deadline_misses", 0.0),
            "unanswered_commands": sum(1 for m in recorded[k.faults] if m.msg.code == FaultCode.MEASUREMENT_TIMEOUT),
        }
    return out


def _share(before: float | None, after: float | None, wall_s: float) -> float | None:
    return None if before is None or after is None else 100.0 * (after - before) / wall_s


def running(result: dict[str, Any]) -> bool:
    """Every process stopped cleanly, the recorder lost nothing and every arm's loop kept stepping."""
    return bool(not result["failed"] and result["lost"] == 0 and result["commands_per_s_per_arm_min"] >= MIN_STEP_HZ)


def carried(result: dict[str, Any]) -> bool:
    latency = result["command_to_state_us"]
    return bool(
        running(result)
        and not result["unanswered_commands"]
        and latency is not None
        and latency["p99"] < SCALE_LATENCY_P99_US
    )
