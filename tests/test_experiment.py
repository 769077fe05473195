"""`hil experiment`: runs (in virtual time) into a CSV, a markdown table and figures; and the paper's figure panels."""

from __future__ import annotations

import csv
import subprocess
import time
from pathlib import Path

from hil.commands.experiment import write_tables
from hil.figures import paper_figure
from hil.keys import Keys
from hil.recording import message_counts
from services.controller.registry import CONTROLLERS
from tests.conftest import assert_no_process_left, hil_command, ignore_interrupts, interrupt, scaled
from tests.test_simtime import payloads


def test_a_one_cell_experiment_runs_the_default_controller_within_its_target(tmp_path: Path) -> None:
    out = tmp_path / "matrix"
    one_cell = hil_command(
        "experiment", "--controllers", "baornn-kalman", "--scenarios", "rectangle", "--profiles", "default",
        "--seeds", "1", "--first-seed", "1", "--duration", "30", "--out", str(out),  # the paper's 30 s
        "--clock", "sim",  # in virtual time: faster, and the same run every time
    )  # fmt: skip
    result = subprocess.run(
        one_cell,
        capture_output=True,
        text=True,
        timeout=scaled(180),
        stdin=subprocess.DEVNULL,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    rows = list(csv.DictReader(open(out / "runs.csv")))
    assert len(rows) == 1 and rows[0]["controller"] == "baornn-kalman"
    assert float(rows[0]["rms_error_m"]) < 0.005  # the variant's target in the default profile
    assert float(rows[0]["max_joint_speed_ratio"]) <= 1.05
    table = (out / "results.md").read_text()
    assert "| default | baornn-kalman |" in table and "Compute time per step" in table
    assert "composed as `--compose all`, in virtual time" in table
    assert (out / "rms-rectangle.png").stat().st_size > 10_000
    assert (out / "error-rectangle-default.png").stat().st_size > 10_000
    recording = out / "runs" / "baornn-kalman-rectangle-default-s1.mcap"
    paper_figure(recording, Keys(), tmp_path / "fig.png", "rectangle")
    assert (tmp_path / "fig.png").stat().st_size > 50_000
    # a second call finds the cell's summary and does not run it again
    again = subprocess.run(
        one_cell,
        capture_output=True,
        text=True,
        timeout=scaled(60),
        stdin=subprocess.DEVNULL,
    )
    assert again.returncode == 0 and list(csv.DictReader(open(out / "runs.csv"))) == rows


def test_every_controller_gives_the_same_run_twice_in_virtual_time_beside_any_other(tmp_path: Path) -> None:
    """Every controller, once with `--jobs 2` and once with `--jobs 3` (cells side by side on CPUs they
    share, beside other neighbours each time): the same recording to the byte. No controller's step may
    depend on how fast the machine computed it (`baornn-twin` counts iterations, not microseconds, in
    virtual time)."""

    def experiment(out: str, jobs: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            hil_command(
                "experiment", "--scenarios", "rectangle", "--profiles", "default", "--seeds", "1", "--duration",
                "2", "--clock", "sim", "--out", str(tmp_path / out), "--jobs", jobs, "--summary-only",
            ),
            capture_output=True, text=True, timeout=scaled(300), stdin=subprocess.DEVNULL,
        )  # fmt: skip

    for out, jobs in (("together", "2"), ("again", "3")):
        result = experiment(out, jobs)
        assert result.returncode == 0, result.stdout + result.stderr
    rows = list(csv.DictReader(open(tmp_path / "together" / "runs.csv")))
    assert [r["controller"] for r in rows] == list(CONTROLLERS)  # the matrix's order
    assert rows == list(csv.DictReader(open(tmp_path / "again" / "runs.csv")))
    for controller in CONTROLLERS:
        stem = f"{controller}-rectangle-default-s0"
        side_by_side = payloads(tmp_path / "together" / "runs" / f"{stem}.mcap")
        assert side_by_side == payloads(tmp_path / "again" / "runs" / f"{stem}.mcap"), controller
        assert side_by_side["/hil/iiwa14/command/joint_position"], controller  # it commanded the arm


def test_an_interrupted_matrix_stops_every_run_and_counts_none_as_finished(tmp_path: Path) -> None:
    out = tmp_path / "matrix"
    matrix = subprocess.Popen(
        hil_command(
            "experiment", "--controllers", "pinv,dls", "--scenarios", "rectangle", "--profiles", "default",
            "--seeds", "1", "--duration", "30", "--clock", "sim", "--jobs", "2", "--out", str(out),
        ),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
        preexec_fn=ignore_interrupts,  # as a shell starts a background job: Ctrl-C must stop it all the same
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while len(list(out.glob("runs/*.mcap"))) < 2:  # both runs under way, each recording
            assert matrix.poll() is None and time.monotonic() < deadline, "the runs did not start"
            time.sleep(0.2)
        time.sleep(2.0)
    finally:
        interrupt(matrix, group=False)  # the matrix alone: it passes the stop on to its runs
    assert_no_process_left(out)
    assert not list(out.glob("runs/*.json")), "an interrupted run was kept as a finished cell"
    for record in out.glob("runs/*.mcap"):  # each run stopped its recorder cleanly: the file is finalized
        assert message_counts(record)["hil/iiwa14/state/joints"] > 0


def test_tables_give_mean_spread_and_runs_that_never_converged(tmp_path: Path) -> None:
    base = {
        "controller": "c",
        "scenario": "rectangle",
        "profile": "ideal",
        "max_error_m": 0.01,
        "convergence_time_s": None,
        "motions_per_step": 1.0,
        "iteration_rate_hz": 100.0,
        "compute_us_per_step": 50.0,
        "max_joint_speed_ratio": 1.0,
        "max_objective": 1e-4,
    }
    rows = [
        {**base, "seed": s, "rms_error_m": v, "reached_time_s": r} for s, v, r in ((0, 0.001, 1.0), (1, 0.003, None))
    ]
    write_tables(rows, tmp_path, ["c"], ["rectangle"], ["ideal"])
    line = next(ln for ln in (tmp_path / "results.md").read_text().splitlines() if ln.startswith("| ideal | c |"))
    assert "2 +- 1" in line  # RMS in mm: mean 2, std 1
    assert "never" in line and "(1 never)" in line
    summary = list(csv.DictReader(open(tmp_path / "summary.csv")))
    assert float(summary[0]["rms_error_m_max"]) == 0.003
