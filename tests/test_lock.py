"""The lock (requirements/, made by `./hilw lock`) satisfies pyproject.toml, and its check names the
package when it does not: a dependency added, or a range moved, without locking again."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def lock_check(tree: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(tree / "scripts" / "lock"), "--check"], capture_output=True, text=True, timeout=60
    )


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A copy of what the check reads: pyproject.toml, the lock and the script."""
    (tmp_path / "scripts").mkdir()
    shutil.copy(ROOT / "scripts" / "lock", tmp_path / "scripts" / "lock")
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    shutil.copytree(ROOT / "requirements", tmp_path / "requirements")
    return tmp_path


def test_the_lock_satisfies_pyproject() -> None:
    result = lock_check(ROOT)
    assert result.returncode == 0, result.stderr
    assert result.stdout == result.stderr == ""


def test_the_installed_versions_are_the_locked_ones() -> None:
    """The environment the suite runs in was built from the lock (hilw, .ci/run)."""
    from importlib.metadata import version

    for name in ("numpy", "eclipse-zenoh", "pin", "rosbags", "mcap", "foxglove-sdk", "pytest", "mypy"):
        locked = next(
            line.split("==")[1].split()[0]
            for line in (ROOT / "requirements" / "dev.txt").read_text().splitlines()
            if line.startswith(f"{name}==")
        )
        assert version(name) == locked, name


def added(pyproject: Path, after: str, requirement: str) -> None:
    """`requirement` added to pyproject.toml on the line after the one holding `after`."""
    line = next(line for line in pyproject.read_text().splitlines(keepends=True) if after in line)
    pyproject.write_text(pyproject.read_text().replace(line, f'{line}    "{requirement}",\n', 1))


def test_a_dependency_added_without_locking_is_named(tree: Path) -> None:
    added(tree / "pyproject.toml", '"websockets>=', "scipy>=1.11")
    result = lock_check(tree)
    assert result.returncode == 1
    assert result.stderr.splitlines() == [
        "ERROR: scipy is in pyproject.toml ('scipy>=1.11') but not in requirements/runtime.txt: run ./hilw lock"
    ]


def test_a_test_tool_added_without_locking_is_named(tree: Path) -> None:
    added(tree / "pyproject.toml", '"pytest>=', "pytest-timeout")
    result = lock_check(tree)
    assert result.returncode == 1
    assert "pytest-timeout" in result.stderr and "requirements/dev.txt" in result.stderr
    assert len(result.stderr.splitlines()) == 1


def test_a_range_moved_past_the_lock_is_named(tree: Path) -> None:
    pyproject = tree / "pyproject.toml"
    pyproject.write_text(pyproject.read_text().replace('"numpy>=2.0"', '"numpy>=99"'))
    result = lock_check(tree)
    assert result.returncode == 1
    assert result.stderr.startswith("ERROR: numpy ") and "outside pyproject.toml's 'numpy>=99'" in result.stderr


def test_the_runtime_lock_agrees_with_the_dev_lock(tree: Path) -> None:
    runtime = tree / "requirements" / "runtime.txt"
    text = runtime.read_text()
    numpy = next(line for line in text.splitlines() if line.startswith("numpy=="))
    runtime.write_text(text.replace(numpy, "numpy==2.0.0 \\"))
    result = lock_check(tree)
    assert result.returncode == 1
    assert result.stderr.startswith("ERROR: numpy is 2.0.0 in requirements/runtime.txt but ")
