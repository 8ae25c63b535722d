"""`lcnav replay`: a lockstep log of the default scenario, replayed through the navigator node,
gives back the recorded nav_state, safety and cmd_vel bit for bit; a changed navigator gives a
diff report naming the first differing tick, field and values.

Oracles: the recorded messages themselves (lockstep outputs depend on the inputs only), and,
for the diff, a core step patched to change one known tick's command by a known amount.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import services.navigator
from lcnav.replay import read_log, replay
from tests.services.zenoh_worker import REPO
from tests.stack.stackrun import running, small_scenario

pytestmark = pytest.mark.stack


@pytest.fixture(scope="module")
def lockstep_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "default"
    with running("default", out, "--lockstep", "--seed", "0") as run:
        assert run.wait() == 0, run.text()
    return out / "log.mcap"


@pytest.fixture(scope="module")
def estimated_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("replay")
    scenario = small_scenario(d)
    with running(scenario, d / "small", "--lockstep", "--seed", "3", "--perception",
                 "estimated") as run:
        assert run.wait() == 0, run.text()
    return d / "small" / "log.mcap", scenario


def test_replay_of_a_lockstep_log_matches_bit_for_bit(lockstep_log: Path) -> None:
    report = replay(lockstep_log, "navigator")
    by_topic = {t.topic: t for t in report.topics}
    assert report.mode == "lockstep" and set(by_topic) == {"nav_state", "safety", "cmd_vel"}
    ticks = [m.tick for t, _, m in read_log(lockstep_log, "r1") if t == "pose"]
    for t in by_topic.values():
        assert t.recorded == t.replayed == len(ticks) > 100, t
        assert t.first is None and t.differing == 0, t
    assert report.same


def test_a_patched_core_step_is_reported_at_its_tick_and_field(
        lockstep_log: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = services.navigator.navigator_step
    calls = [0]

    def patched(*args: Any, **kwargs: Any) -> Any:
        command, state, trace = real(*args, **kwargs)
        if calls[0] == 30:  # tick 30: one call per tick in lockstep
            command = command + np.array([[1e-3, 0.0]])
        calls[0] += 1
        return command, state, trace

    monkeypatch.setattr(services.navigator, "navigator_step", patched)
    report = replay(lockstep_log, "navigator")
    by_topic = {t.topic: t for t in report.topics}
    assert by_topic["nav_state"].same, "the trace was not changed, only the command sent"
    cmd = by_topic["cmd_vel"]
    assert cmd.differing == 1 and cmd.first is not None
    assert (cmd.first.index, cmd.first.tick, cmd.first.field) == (30, 30, "v_m_s")
    assert cmd.first.replayed == cmd.first.recorded + 1e-3
    assert by_topic["safety"].differing == 1 and by_topic["safety"].first.tick == 30  # type: ignore[union-attr]
    assert not report.same


def test_changed_navigator_params_give_a_diff_report_and_exit_code_1(lockstep_log: Path) -> None:
    recorded = {m.tick: m for t, _, m in read_log(lockstep_log, "r1") if t == "cmd_vel"}
    report = replay(lockstep_log, "navigator", changes={"v_max_m_s": 0.7})
    cmd = {t.topic: t for t in report.topics}["cmd_vel"]
    assert cmd.first is not None and cmd.first.field == "v_m_s"
    assert cmd.first.recorded == recorded[cmd.first.tick].v_m_s
    assert cmd.first.replayed <= 0.7 < cmd.first.recorded, "the slower navigator departs"
    proc = subprocess.run([sys.executable, "-m", "lcnav.cli", "replay", str(lockstep_log),
                           "--node", "navigator", "--set", "v_max_m_s=0.7"],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1, proc.stderr
    assert (f"first difference: message {cmd.first.index} (tick {cmd.first.tick}), field "
            f"v_m_s: recorded {cmd.first.recorded!r}, replayed {cmd.first.replayed!r}"
            in proc.stdout), proc.stdout
    assert proc.stdout.rstrip().endswith("outputs differ")


def test_estimated_perception_replays_bit_for_bit_through_estimator_and_navigator(
        estimated_log: tuple[Path, Path]) -> None:
    """The estimator's tracks from the logged scans, and the navigator with the scan points
    guarding it, both as recorded; the scenario file must be given (not a shipped one)."""
    log, scenario = estimated_log
    with pytest.raises(ValueError, match="give its file with --scenario"):
        replay(log, "estimator")
    est = replay(log, "estimator", scenario=str(scenario))
    (obstacles,) = est.topics
    assert obstacles.topic == "obstacles" and obstacles.recorded > 50 and est.same, obstacles
    nav = replay(log, "navigator", scenario=str(scenario))
    assert nav.same, nav
