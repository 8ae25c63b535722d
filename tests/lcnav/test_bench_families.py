"""`lcnav bench --family` and `--method`, `lcnav sim --method` and the shipped family scenarios,
end to end through the command line: the files they write and the fields in them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lcnav.cli import main
from lcnav_core.families import FAMILIES

MODE_FIELDS = ("episodes", "success_rate", "collision_rate", "timeout_rate", "I_v", "I_w",
               "time_to_target_s", "path_length_m", "min_clearance_m", "events",
               "collided_episodes", "timed_out_episodes")


def _check_modes(b: dict, modes: set[str], episodes: int) -> None:
    assert set(b["modes"]) == modes
    for m in b["modes"].values():
        for key in MODE_FIELDS:
            assert key in m
        assert m["episodes"] == episodes
        # struck_while_stopped: a mover ran into the robot after it had stopped.
        assert m["success_rate"] + m["collision_rate"] + m["timeout_rate"] + m.get(
            "struck_while_stopped_rate", 0.0) == pytest.approx(1.0)


# lcnav/plots.py's legends warn on long traces (clutter's) and on a mode that reached nothing
# (a plot with no data); those warnings are the plots' own, not this test's.
@pytest.mark.filterwarnings("ignore:Creating legend with loc=.best. can be slow")
@pytest.mark.filterwarnings("ignore:No artists with labels found to put in legend")
@pytest.mark.parametrize("family", FAMILIES)
def test_bench_runs_every_family(family: str, tmp_path: Path) -> None:
    assert main(["bench", "--family", family, "--episodes", "3", "--modes", "noaf,af+sm",
                 "--workers", "1", "--quiet", "--out", str(tmp_path)]) == 0
    b = json.loads((tmp_path / "bench.json").read_text())
    assert b["family"] == family and "families" not in b
    _check_modes(b, {"noaf", "af+sm"}, 3)
    assert {"gains", "gains_by_mode", "wall_s", "perception", "machine"} <= set(b)
    eps = json.loads((tmp_path / "episodes.json").read_text())
    assert [e["outcome"] for e in eps["af+sm"]].count("reached") == round(
        3 * b["modes"]["af+sm"]["success_rate"])
    assert f"family {family}" in (tmp_path / "bench.md").read_text()


@pytest.mark.filterwarnings("ignore:Creating legend with loc=.best. can be slow")
def test_bench_several_families_with_dwa(tmp_path: Path) -> None:
    assert main(["bench", "--family", "clutter,movers", "--method", "lcnav,dwa", "--episodes",
                 "3", "--modes", "af+sm", "--workers", "2", "--quiet",
                 "--out", str(tmp_path)]) == 0
    b = json.loads((tmp_path / "bench.json").read_text())
    assert b["family"] == "clutter,movers" and set(b["families"]) == {"clutter", "movers"}
    assert b["methods"] == ["lcnav", "dwa"]
    for fam, fb in b["families"].items():
        assert fb["family"] == fam
        _check_modes(fb, {"af+sm", "dwa"}, 3)
        assert fb["mode_methods"] == {"af+sm": "lcnav", "dwa": "dwa"}
        assert "dwa" not in fb.get("gains_by_mode", {})  # gains are the adaptive function's
        # Each family's own directory is a complete single-family bench.
        own = json.loads((tmp_path / fam / "bench.json").read_text())
        assert own["modes"] == fb["modes"]
        eps = json.loads((tmp_path / fam / "episodes.json").read_text())
        # DWA ran the same scenes (same seeds, in order) and its figures are its episodes'.
        assert [e["seed"] for e in eps["dwa"]] == [e["seed"] for e in eps["af+sm"]]
        reached = [e for e in eps["dwa"] if e["outcome"] == "reached"]
        if reached:
            assert fb["modes"]["dwa"]["I_w"]["mean"] == pytest.approx(
                np.mean([e["I_w"] for e in reached]))
        # The paired comparison: the scenes both reached, and who alone reached the others.
        mine, dwa = ([e["outcome"] == "reached" for e in eps[m]] for m in ("af+sm", "dwa"))
        both = [i for i in range(3) if mine[i] and dwa[i]]
        versus = fb["versus_dwa"]["af+sm"]
        assert (versus["both_reached"], versus["only_mode_reached"],
                versus["only_dwa_reached"]) == (
            len(both), sum(a and not b for a, b in zip(mine, dwa, strict=True)),
            sum(b and not a for a, b in zip(mine, dwa, strict=True)))
        if both:
            assert versus["time_to_target_s"]["dwa"] == pytest.approx(
                np.mean([eps["dwa"][i]["time_to_target_s"] for i in both]))
    md = (tmp_path / "bench.md").read_text()
    assert "| clutter | dwa |" in md and "| movers | af+sm |" in md


def test_bench_method_paper_and_bad_names(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                          ) -> None:
    assert main(["bench", "--family", "random", "--method", "lcnav,paper", "--episodes", "2",
                 "--modes", "af+sm", "--workers", "1", "--quiet", "--out", str(tmp_path)]) == 0
    b = json.loads((tmp_path / "bench.json").read_text())
    assert b["mode_methods"] == {"af+sm": "lcnav", "paper:af+sm": "paper"}
    assert main(["bench", "--family", "cluter", "--episodes", "1", "--quiet",
                 "--out", str(tmp_path / "x")]) == 2
    assert "did you mean 'clutter'" in capsys.readouterr().err
    assert main(["bench", "--method", "dwaa", "--episodes", "1", "--quiet",
                 "--out", str(tmp_path / "y")]) == 2
    assert "unknown method 'dwaa'" in capsys.readouterr().err


@pytest.mark.parametrize("family", [f for f in FAMILIES if f != "random"])
def test_sim_runs_each_shipped_family_scenario(family: str, tmp_path: Path) -> None:
    code = main(["sim", family, "--out", str(tmp_path)])
    r = json.loads((tmp_path / "result.json").read_text())
    assert r["scenario"] == family and r["method"] == "lcnav"
    assert code == {"reached": 0, "collision": 3, "struck_while_stopped": 3, "timeout": 4}[
        r["outcome"]]
    if family == "ackermann":
        assert r["params"]["vehicle_kind"] == "ackermann" and r["params"]["r_min_m"] == 0.9


def test_sim_method_dwa_and_paper(tmp_path: Path) -> None:
    code = main(["sim", "ackermann", "--method", "dwa", "--out", str(tmp_path / "dwa")])
    r = json.loads((tmp_path / "dwa" / "result.json").read_text())
    assert r["method"] == "dwa" and "horizon_s" in r["dwa"]
    assert code == {"reached": 0, "collision": 3, "struck_while_stopped": 3, "timeout": 4}[
        r["outcome"]]
    v, w = np.array(r["trace"]["v"]), np.array(r["trace"]["w"])
    assert len(v) == r["metrics"]["ticks"]
    assert np.all(np.abs(w) <= np.abs(v) / 0.9 + 1e-12)  # the car-like bound, every tick
    assert r["metrics"]["I_w"] == pytest.approx(np.sum(np.abs(np.diff(w))), rel=1e-12)
    main(["sim", "default", "--method", "paper", "--out", str(tmp_path / "paper")])
    r = json.loads((tmp_path / "paper" / "result.json").read_text())
    assert r["method"] == "paper" and r["params"]["method"] == "paper"
