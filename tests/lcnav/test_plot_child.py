"""lcnav.plot_child: the plotting process `lcnav bench` forks before its heavy imports draws
every file, in the jobs' order; a plot that fails, or a child that died, is reported with
its cause; and `lcnav bench` then says so and exits with an error, its tables written. Also:
running a built-in command imports none of the other commands' modules."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from lcnav.cli import main
from lcnav.plot_child import PlotChild, PlotError

PNG = b"\x89PNG\r\n\x1a\n"


def trace(n: int = 40) -> dict[str, list[Any]]:
    """A short trace of every column a run records (result.json's), a gentle turn."""
    from lcnav_core.sim import TRACE_FIELDS

    columns: dict[str, list[Any]] = {name: [0.0] * n for name in TRACE_FIELDS}
    columns.update(t_s=[0.05 * k for k in range(n)], v=[0.5] * n, w=[0.1] * n,
                   T_s=[3.0] * n, V=[0.01 / (1 + k) for k in range(n)],
                   stability_ok=[True] * n)
    return columns


def started() -> PlotChild:
    child = PlotChild.start()
    if child is None:
        pytest.skip("this platform does not fork")
    return child


def test_the_child_draws_every_job_in_order(tmp_path: Path) -> None:
    child = started()
    per_mode = {"noaf": {"I_v": [1.0, 2.0, 3.0], "I_w": [2.0, 3.0, 4.0]},
                "af": {"I_v": [0.5, 1.0, 2.0], "I_w": [1.0, 2.0, 3.0]}}
    jobs = [("plot_distributions", (per_mode, tmp_path / "distributions.png")),
            ("plot_lyapunov", (trace(), tmp_path / "lyapunov.png")),
            ("plot_adaptive", (trace(), tmp_path / "adaptive.png"))]
    paths = child.draw(jobs)
    assert paths == [tmp_path / "distributions.png", tmp_path / "lyapunov.png",
                     tmp_path / "adaptive.png"]
    for p in paths:
        assert p.read_bytes()[:8] == PNG
    child.close()  # after drawing: nothing left to do, returns at once


def test_a_failed_plot_is_reported_with_its_cause(tmp_path: Path) -> None:
    child = started()
    with pytest.raises(PlotError, match="plot_distributions: LcnavInputError: "
                       "plot_distributions needs at least one mode") as exc:
        child.draw([("plot_distributions", ({}, tmp_path / "d.png"))], parallel=False)
    assert "Traceback" in exc.value.details
    with pytest.raises(RuntimeError, match="one batch"):
        child.draw([])


def test_a_dead_child_is_reported(tmp_path: Path) -> None:
    child = started()
    os.kill(child.pid, signal.SIGKILL)
    with pytest.raises(PlotError, match=r"died \(exit code -9\) before drawing plot_lyapunov"):
        child.draw([("plot_lyapunov", (trace(), tmp_path / "l.png"))])


def test_closing_without_drawing_ends_the_child() -> None:
    child = started()
    child.close()
    with pytest.raises(ProcessLookupError):
        os.kill(child.pid, 0)  # reaped: no such process any more


def test_bench_reports_a_failed_plot_after_writing_its_tables(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    import lcnav.plots

    def broken(*_: Any) -> None:
        raise ValueError("no ink")

    # Patched before the child forks: the child inherits it.
    monkeypatch.setattr(lcnav.plots, "plot_lyapunov", broken)
    out = tmp_path / "bench"
    code = main(["bench", "--episodes", "2", "--workers", "1", "--quiet", "--out", str(out)])
    assert code == 2
    err = capsys.readouterr().err
    assert "plots were not all written (plot_lyapunov: ValueError: no ink" in err
    for name in ("bench.json", "bench.md", "episodes.json", "traces.json"):
        assert (out / name).stat().st_size > 0, name
    assert json.loads((out / "bench.json").read_text())["episodes"] == 2
    assert (out / "distributions.png").read_bytes()[:8] == PNG  # the others were drawn


def test_a_builtin_command_imports_no_other_command() -> None:
    code = ("import sys; from lcnav.cli import build_parser; p = build_parser('bench'); "
            "print(sorted(m for m in ('lcnav.launcher', 'lcnav.sweep', 'lcnav.report', "
            "'matplotlib', 'services') if m in sys.modules)); "
            "build_parser(); print('lcnav.launcher' in sys.modules)")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, check=True, timeout=120).stdout.split("\n")
    assert out[0] == "[]"
    assert out[1] == "True"  # `lcnav --help` and the other commands still have them all


def test_bench_help_and_other_commands_still_parse(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--help"])
    assert exc.value.code == 0 and "--episodes" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--help"])  # registered by lcnav.sweep
    assert exc.value.code == 0 and "sweep" in capsys.readouterr().out
