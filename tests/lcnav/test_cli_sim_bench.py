"""`lcnav sim` and `lcnav bench` end to end: exit codes, the fields of result.json and
bench.json, and their figures recomputed from the per-tick trace / per-episode results."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from lcnav.cli import main
from lcnav_core.navigator import NavigatorParams

TRACE_FIELDS = ("x_m", "y_m", "theta_rad", "v_nominal", "w_nominal", "v", "w", "g_v", "g_w",
                "T_s", "V", "theta_d", "theta_e", "controller", "avoided_id", "direction",
                "phase")
METRIC_FIELDS = ("I_v", "I_w", "time_to_target_s", "path_length_m", "min_clearance_m",
                 "collisions", "events", "stability_violations")


@pytest.fixture(scope="module")
def sim_result(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, dict]:
    out = tmp_path_factory.mktemp("sim")
    code = main(["sim", "default", "--out", str(out)])
    return code, json.loads((out / "result.json").read_text())


def test_sim_writes_result_json(sim_result: tuple[int, dict]) -> None:
    code, r = sim_result
    assert r["outcome"] == "reached" and code == 0
    for key in ("outcome", "metrics", "final_pose", "seed", "params", "trace"):
        assert key in r
    for key in METRIC_FIELDS:
        assert key in r["metrics"]
    assert r["seed"] == 0
    assert r["params"] == dataclasses.asdict(NavigatorParams())  # the method's defaults
    trace = {k: np.array(v, dtype=float) for k, v in r["trace"].items()}
    n = r["metrics"]["ticks"]
    for key in TRACE_FIELDS:
        assert len(trace[key]) == n, key
    assert np.all(np.isfinite(np.stack([trace[k] for k in TRACE_FIELDS])))


def test_sim_metrics_agree_with_the_trace(sim_result: tuple[int, dict]) -> None:
    _, r = sim_result
    m, tr = r["metrics"], {k: np.array(v, dtype=float) for k, v in r["trace"].items()}
    assert m["I_v"] == pytest.approx(np.sum(np.abs(np.diff(tr["v"]))), rel=1e-12)
    assert m["I_w"] == pytest.approx(np.sum(np.abs(np.diff(tr["w"]))), rel=1e-12)
    dt = r["params"]["dt_s"]
    assert m["time_to_target_s"] == pytest.approx(m["ticks"] * dt)
    xy = np.stack([tr["x_m"], tr["y_m"]], -1)
    path = np.sum(np.hypot(*np.diff(np.vstack([xy, r["final_pose"][:2]]), axis=0).T))
    assert m["path_length_m"] == pytest.approx(path, rel=1e-9)
    assert m["min_clearance_m"] == pytest.approx(np.min(tr["clearance_m"]))
    assert m["min_clearance_m"] > 0 and m["collisions"] == 0
    assert sum(m["events"].values()) >= int(np.count_nonzero(tr["events"]))
    np.testing.assert_allclose(tr["V"], 0.5 * tr["theta_e"] ** 2)
    target = (18.5, 18.5, 0.2)  # lcnav_core/scenarios/default.yaml
    assert np.hypot(r["final_pose"][0] - target[0], r["final_pose"][1] - target[1]) <= 0.2


def test_sim_no_af_and_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "default", "--no-af", "--out", str(tmp_path / "noaf")]) == 0
    r = json.loads((tmp_path / "noaf" / "result.json").read_text())
    assert r["params"]["adaptive"] is False
    assert not np.any(r["trace"]["g_v"]) and not np.any(r["trace"]["g_w"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("robot: {x_m: 0, y_m: 0}\ntarget: {x_m: 5, y_m: 0}\nobstacles: "
                   "[{ellipse: {x_m: 2, y_m: 0, a_m: -1, b_m: 0.5}}]\n", encoding="utf-8")
    assert main(["sim", str(bad), "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "obstacles[0].ellipse" in err and "a_m" in err
    assert not (tmp_path / "bad" / "result.json").exists()


@pytest.fixture(scope="module")
def bench_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench")
    assert main(["bench", "--episodes", "6", "--workers", "1", "--out", str(out),
                 "--quiet"]) == 0
    return out


def test_bench_writes_bench_json(bench_out: Path) -> None:
    b = json.loads((bench_out / "bench.json").read_text())
    assert set(b["modes"]) == {"noaf", "af", "af+sm"}
    for m in b["modes"].values():
        assert m["episodes"] == 6
        for key in ("success_rate", "collision_rate"):
            assert 0.0 <= m[key] <= 1.0
        for key in ("I_v", "I_w", "time_to_target_s"):
            assert {"mean", "median"} <= set(m[key])
    for key in ("I_v", "I_w"):
        assert {"ratio_of_means", "median_paired"} <= set(b["gains"][key])
    assert b["wall_s"] > 0


def test_bench_figures_agree_with_the_episodes(bench_out: Path) -> None:
    b = json.loads((bench_out / "bench.json").read_text())
    eps = json.loads((bench_out / "episodes.json").read_text())
    for mode, rows in eps.items():
        m = b["modes"][mode]
        reached = [e for e in rows if e["outcome"] == "reached"]
        assert m["success_rate"] == pytest.approx(len(reached) / len(rows))
        assert m["collision_rate"] == pytest.approx(
            sum(e["outcome"] == "collision" for e in rows) / len(rows))
        if reached:
            assert m["I_v"]["mean"] == pytest.approx(np.mean([e["I_v"] for e in reached]))
            assert m["I_w"]["median"] == pytest.approx(np.median([e["I_w"] for e in reached]))
    # The paired gain of AF over no AF (bench.json's "gains" is mode "af").
    pairs = [(a, o) for a, o in zip(eps["noaf"], eps["af"], strict=True)
             if a["outcome"] == o["outcome"] == "reached" and a["I_w"] > 0]
    assert pairs
    base = np.array([a["I_w"] for a, _ in pairs])
    af = np.array([o["I_w"] for _, o in pairs])
    assert b["gains"]["I_w"]["ratio_of_means"] == pytest.approx(1 - af.mean() / base.mean())
    assert b["gains"]["I_w"]["median_paired"] == pytest.approx(np.median(1 - af / base))
    # Paired: the same scenarios under every mode (same seeds, in the same order).
    assert [e["seed"] for e in eps["noaf"]] == [e["seed"] for e in eps["af"]]


def test_bench_writes_markdown_and_plots(bench_out: Path) -> None:
    md = (bench_out / "bench.md").read_text()
    for mode in ("noaf", "af", "af+sm"):
        assert f"| {mode} |" in md
    if importlib.util.find_spec("lcnav.plots") is None:
        pytest.skip("lcnav/plots.py (another engineer's) is not there yet: no plots to check")
    for name in ("distributions.png", "commands.png", "adaptive.png", "lyapunov.png"):
        data = (bench_out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
