"""The project's static checks run with the tests: ruff over the tree, mypy --strict on the
core (pyproject.toml configures both)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)


def test_ruff_is_clean() -> None:
    proc = _run("ruff", "check", ".")
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_core_is_strictly_typed() -> None:
    proc = _run("mypy", "lcnav_core")
    assert proc.returncode == 0, proc.stdout + proc.stderr
