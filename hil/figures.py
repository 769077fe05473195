"""Figures from recordings, drawn with matplotlib (no display needed)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt

from hil.keys import Keys
from hil.kinematics import Kinematics
from hil.messages import stamp_ns
from hil.recording import Recorded, read_by_key
from hil.robot import ArmSpec, read_urdf
from hil.summary import STEADY_STATE_FROM, joint_samples, tracked_path

__all__ = ["HOLDS_M", "error_figure", "error_series", "heat_map", "paper_figure"]

Vector = npt.NDArray[np.float64]

LINK_SNAPSHOTS = 12
"""Arm configurations drawn in panel (a)."""


def paper_figure(source: Path | Recorded, keys: Keys, out: Path, title: str) -> None:
    """The panels of the paper's Figs. 4 and 5 from one run (a recording, or its messages already read):
    (a) the links' motion and the path in space, (b) x, y and z against their references, (c) the joint
    angles, (d) the position error, (e) the objective g; and the error norm on a log scale."""
    recorded = _recorded(source, [keys.reference_pose, keys.truth_ee_pose, keys.joints, keys.status])
    tracked = tracked_path(recorded, keys.reference_pose, keys.truth_ee_pose)
    if tracked is None:
        raise ValueError(f"{title}: the recording has no reference or true pose to plot")
    t, x_des, x_true = tracked.t_s, tracked.x_des, tracked.x
    arm = ArmSpec.from_urdf(read_urdf())
    t_q, q = joint_samples(recorded[keys.joints], arm.joint_names)
    t_q = (t_q - tracked.t0_ns) * 1e-9
    status = sorted((stamp_ns(m.msg), m.msg.objective) for m in recorded[keys.status])
    t_g = (np.array([s[0] for s in status], dtype=np.float64) - tracked.t0_ns) * 1e-9
    g = np.array([s[1] for s in status])

    fig = plt.figure(figsize=(15, 8.5))
    fig.suptitle(title)
    ax = fig.add_subplot(2, 3, 1, projection="3d")
    kin = Kinematics(read_urdf())
    for k in np.linspace(0, len(q) - 1, LINK_SNAPSHOTS).astype(int) if q.size else []:
        oMlinks = np.array([oMlink.translation for oMlink in kin.link_poses(q[k])])
        ax.plot(*oMlinks.T, color="0.6", lw=0.7, marker=".", ms=2)
    ax.plot(*x_des.T, "k--", lw=1, label="reference")
    ax.plot(*x_true.T, lw=0.8, label="end-effector")
    ax.set(xlabel="x (m)", ylabel="y (m)", zlabel="z (m)", title="(a) link motion and path")
    ax.set_aspect("equal")
    ax.legend(loc="upper left", fontsize=8)
    ax = fig.add_subplot(2, 3, 2)
    for k, name in enumerate("xyz"):
        ax.plot(t, x_des[:, k], "k--", lw=1)
        ax.plot(t, x_true[:, k], lw=0.8, label=name)
    ax.set(xlabel="t (s)", ylabel="position (m)", title="(b) end-effector and reference (dashed)")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(2, 3, 3)
    for k in range(q.shape[1] if q.size else 0):
        ax.plot(t_q, q[:, k], lw=0.8, label=f"A{k + 1}")
    ax.set(xlabel="t (s)", ylabel="joint angle (rad)", title="(c) joint angles", xlim=(0, t[-1]))
    ax.legend(fontsize=7, ncol=2)
    ax = fig.add_subplot(2, 3, 4)
    for k, name in enumerate("xyz"):
        ax.plot(t, (x_des - x_true)[:, k] * 1e3, lw=0.8, label=f"e_{name}")
    ax.set(xlabel="t (s)", ylabel="error (mm)", title="(d) position error")
    if np.abs(x_des - x_true)[t >= STEADY_STATE_FROM * t[-1]].max(initial=0.0) < 0.05:
        ax.set_ylim(-50, 50)  # the transient from home (about 1 m) would hide the steady state
    ax.legend(fontsize=8)
    ax = fig.add_subplot(2, 3, 5)
    ax.semilogy(t_g, np.maximum(g, 1e-12), lw=0.8)
    ax.axhline(2e-3, color="r", ls=":", lw=1, label="paper's bound, 2e-3")
    ax.set(xlabel="t (s)", ylabel="g (m^2)", title="(e) objective g at the kept configuration", xlim=(0, t[-1]))
    ax.legend(fontsize=8)
    ax = fig.add_subplot(2, 3, 6)
    err = np.linalg.norm(x_des - x_true, axis=1)
    ax.semilogy(t, np.maximum(err * 1e3, 1e-3), lw=0.8)
    ax.set(xlabel="t (s)", ylabel="|error| (mm)", title="position error norm (true pose)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)


def error_series(source: Path | Recorded, keys: Keys) -> tuple[Vector, Vector] | None:
    """(t from the first reference sample, ||x_r - x|| on the true pose) of a run; None if it has neither."""
    tracked = tracked_path(
        _recorded(source, [keys.reference_pose, keys.truth_ee_pose]), keys.reference_pose, keys.truth_ee_pose
    )
    return None if tracked is None else (tracked.t_s, tracked.error)


def error_figure(series: Sequence[tuple[str, tuple[Vector, Vector] | None]], out: Path, title: str) -> None:
    """Position error norm over time, one line per labelled `error_series`."""
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for label, run in series:
        if run is not None:
            t, err = run
            ax.semilogy(t, np.maximum(err * 1e3, 1e-3), lw=0.7, label=label)
    ax.set(xlabel="t (s)", ylabel="|error| (mm), true pose", title=title)
    ax.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)


def _recorded(source: Path | Recorded, keys: list[str]) -> Recorded:
    return source if isinstance(source, dict) else read_by_key(source, keys)


HOLDS_M = 2e-3
"""The error a heat map marks with its contour: where a controller holds."""


def heat_map(
    rms_m: npt.NDArray[np.float64],
    x: tuple[str, Sequence[float], float],
    y: tuple[str, Sequence[float], float],
    out: Path,
    title: str,
) -> None:
    """`rms_m[i, j]`, the steady-state RMS error at the i-th value of `x` and the j-th of `y`, as a heat map
    (logarithmic colours, each cell written in mm; NaN where no run finished) with the `HOLDS_M` contour.
    `x` and `y` are (label, values, scale of the tick labels)."""
    from matplotlib.colors import LogNorm

    (x_label, x_values, x_scale), (y_label, y_values, y_scale) = x, y
    mm = np.asarray(rms_m, dtype=np.float64).T * 1e3  # rows: y
    finite = mm[np.isfinite(mm) & (mm > 0)]
    fig, ax = plt.subplots(figsize=(6.4, 5.0))
    norm = LogNorm(vmin=float(finite.min()), vmax=float(finite.max())) if finite.size else None
    image = ax.imshow(np.ma.masked_invalid(mm), origin="lower", cmap="viridis_r", norm=norm, aspect="auto")
    fig.colorbar(image, ax=ax, label="steady-state RMS error (mm)")
    for (j, i), value in np.ndenumerate(mm):
        text = "-" if not np.isfinite(value) else f"{value:.3g}"
        ax.text(i, j, text, ha="center", va="center", fontsize=8, color="white" if value > HOLDS_M * 1e3 else "black")
    if finite.size and finite.min() < HOLDS_M * 1e3 < finite.max():
        ax.contour(np.ma.masked_invalid(mm), levels=[HOLDS_M * 1e3], colors="red", linewidths=2)
    ax.plot([], [], color="red", lw=2, label=f"{HOLDS_M * 1e3:g} mm")
    ax.set_xticks(range(len(x_values)), [f"{v * x_scale:g}" for v in x_values])
    ax.set_yticks(range(len(y_values)), [f"{v * y_scale:g}" for v in y_values])
    ax.set(xlabel=x_label, ylabel=y_label, title=title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
