"""`hil bench --figures DIR`: the two figures docs/performance.md shows, drawn from the bench's own figures
(its JSON): the worst arm's p99 command-to-state time against the number of arms, separate and composed;
and a run in virtual time beside its models alone."""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["draw"]


def draw(results: dict[str, Any], out: Path) -> list[Path]:
    """The figures of `results` (what `hil bench` measured) as PNG files in `out`; the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for prefix, label in (("", "separate processes"), ("composed_", "a container per arm")):
        runs = [r for r in results.get(f"{prefix}scale_runs", []) if r.get("command_to_state_us")]
        if runs:
            ax.plot(
                [r["arms"] for r in runs], [r["command_to_state_us"]["p99"] * 1e-3 for r in runs], "o-", label=label
            )
    ax.axhline(2.0, color="grey", linestyle="--", linewidth=1, label="target: 2 ms")
    ax.set_xlabel("arms at 1 kHz")
    ax.set_ylabel("worst arm's p99 command to state (ms)")
    ax.set_title("Arms on this machine")
    ax.legend()
    fig.tight_layout()
    written.append(out / "bench-arms.png")
    fig.savefig(written[-1], dpi=120)
    plt.close(fig)

    sim = results.get("sim_rectangle_s", {})
    bars = [
        ("models alone", sim.get("models")),
        ("all composed: clock", sim.get("composed_clock")),
        ("all composed: hil up", sim.get("composed_up")),
        ("controller+emulator: clock", sim.get("composed_pair_clock")),
        ("controller+emulator: hil up", sim.get("composed_pair_up")),
        ("separate: clock", sim.get("clock")),
        ("separate: hil up", sim.get("up")),
    ]
    bars = [(name, value) for name, value in bars if value is not None]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.barh([name for name, _ in bars], [value for _, value in bars], color="tab:blue")
    if sim.get("virtual"):
        ax.axvline(sim["virtual"], color="grey", linestyle="--", linewidth=1, label="the run's virtual time")
        ax.legend(loc="lower right", framealpha=0.95)
    ax.set_xlabel("wall time (s)")
    ax.set_title(f"The rectangle, {sim.get('virtual', 0):g} s of virtual time")
    fig.tight_layout()
    written.append(out / "bench-virtual-time.png")
    fig.savefig(written[-1], dpi=120)
    plt.close(fig)
    return written
