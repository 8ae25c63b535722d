"""`lcnav report` and `lcnav.plots` over a real recorded run."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from lcnav import plots
from lcnav.report import make_report, register, trace_from_log, trace_metrics
from lcnav_core.scenario import load_scenario
from lcnav_core.sim import run_one
from tests.services.render.runlog import run_messages, write_mcap

PNG = b"\x89PNG\r\n\x1a\n"
RUN_FIGURES = {"commands", "adaptive", "lyapunov", "clearance", "trajectory", "safety"}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    result = run_one(load_scenario("default"))
    d = tmp_path_factory.mktemp("run")
    payload = dataclasses.asdict(result)
    payload["scenario"] = "default"
    (d / "result.json").write_text(json.dumps(payload))
    return d


def _is_png(p: Path) -> bool:
    return p.is_file() and p.read_bytes()[:8] == PNG and p.stat().st_size > 5000


def test_report_of_a_run_directory(run_dir: Path, tmp_path: Path) -> None:
    rep = make_report(run_dir, tmp_path / "rep")
    assert set(rep.figures) == RUN_FIGURES
    assert all(_is_png(p) for p in rep.figures.values())
    page = rep.index.read_text()
    for name in RUN_FIGURES:
        assert f'src="{name}.png"' in page
    result = json.loads((run_dir / "result.json").read_text())
    assert f"{result['metrics']['I_w']:.4g}" in page  # the metrics table is on the page
    assert rep.notes == []


def test_report_of_a_log_matches_the_run(tmp_path: Path) -> None:
    _, result, items = run_messages()
    log = write_mcap(tmp_path / "log.mcap", items)
    rep = make_report(log, tmp_path / "rep")
    assert set(rep.figures) == RUN_FIGURES | {"estimator"}
    assert all(_is_png(p) for p in rep.figures.values())
    # The trace rebuilt from the log is the run's trace (second implementation agreeing).
    data = trace_from_log(log)
    for col in ("t_s", "x_m", "v", "w", "g_w", "V", "controller", "events"):
        np.testing.assert_allclose(data.trace[col], result.trace[col], err_msg=col)
    np.testing.assert_allclose(data.trace["clearance_m"], result.trace["clearance_m"],
                               atol=1e-6)
    m = trace_metrics(data.trace)
    # I_v, I_w of the stack's definition (applied commands, first not differenced).
    assert m["I_w"] == pytest.approx(result.metrics["I_w"], rel=1e-9)
    assert m["events"] == result.metrics["events"]
    assert m["stability_violations"] == result.metrics["stability_violations"]
    # Truth as estimate: the estimator figure's errors are zero / IoU one.
    assert data.estimator is not None
    assert max(data.estimator["centre_error_m"]) == 0.0
    assert min(data.estimator["iou"]) == pytest.approx(1.0)


def test_report_of_a_truncated_log_says_what_is_missing(tmp_path: Path) -> None:
    _, _, items = run_messages()
    log = write_mcap(tmp_path / "log.mcap", items)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[: log.stat().st_size // 2])
    rep = make_report(cut, tmp_path / "rep")
    assert "commands" in rep.figures
    assert any("ends early" in n for n in rep.notes)
    assert "ends early" in rep.index.read_text()


def test_report_of_a_bench_directory(tmp_path: Path, run_dir: Path) -> None:
    trace = json.loads((run_dir / "result.json").read_text())["trace"]
    bench = tmp_path / "bench"
    bench.mkdir()
    (bench / "bench.json").write_text(json.dumps({"modes": {
        "noaf": {"success_rate": 1.0, "I_v": {"mean": 2.0, "median": 1.9}},
        "af": {"success_rate": 0.9, "I_v": {"mean": 1.0, "median": 0.8}}}}))
    rng = np.random.default_rng(0)
    (bench / "episodes.json").write_text(json.dumps({
        mode: [{"outcome": "reached", "I_v": float(a), "I_w": float(b)}
               for a, b in rng.gamma(2.0, 1.0, (50, 2))] for mode in ("noaf", "af")}))
    (bench / "traces.json").write_text(json.dumps({"noaf": trace, "af": trace}))
    rep = make_report(bench, tmp_path / "rep")
    assert set(rep.figures) == {"distributions", "commands", "adaptive", "lyapunov",
                                "clearance"}
    assert all(_is_png(p) for p in rep.figures.values())
    assert "noaf" in rep.index.read_text() and "0.8" in rep.index.read_text()


def test_unknown_source_is_a_plain_error(tmp_path: Path) -> None:
    from lcnav_core.errors import LcnavInputError

    with pytest.raises(LcnavInputError, match="bench directory"):
        make_report(tmp_path, tmp_path / "rep")


def test_plot_functions_refuse_a_trace_without_the_column(tmp_path: Path) -> None:
    from lcnav_core.errors import LcnavInputError

    with pytest.raises(LcnavInputError, match="'g_v'"):
        plots.plot_adaptive({"t_s": [0.0]}, tmp_path / "x.png")


def test_estimator_errors_analytic() -> None:
    e = (0.0, 0.0, 2.0, 1.0, 0.3)
    assert plots.estimator_errors([e], [e])[0] == {"centre_error_m": 0.0, "iou": 1.0,
                                                   "enclosed": 1.0}
    # A concentric estimate twice as large in both axes: IoU = 1/4, all of the truth inside.
    big = (0.0, 0.0, 4.0, 2.0, 0.3)
    err = plots.estimator_errors([e], [big], grid=400)[0]
    assert err["iou"] == pytest.approx(0.25, abs=0.01)
    assert err["enclosed"] == 1.0


def test_register_adds_report_subcommand() -> None:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["report", "run", "-o", "out"])
    assert (args.src, args.out) == (Path("run"), Path("out"))
