"""Closed-loop scenarios (world + perception + navigator, `lcnav_core.sim.run_one`) against
expected outcomes: reached, no collision, the side the direction rule says, clearance > 0."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from lcnav_core.grouping import GROUP_ID_BASE
from lcnav_core.navigator import AVOIDANCE
from lcnav_core.scenario import Scenario, scenario_from_mapping
from lcnav_core.sim import run_one


def scenario(obstacles: list[dict[str, Any]], start: tuple[float, float, float] = (0, 0, 0),
             target: tuple[float, float] = (12.0, 0.0), timeout_s: float = 60.0) -> Scenario:
    return scenario_from_mapping({
        "name": "test", "arena": [-2, -6, 14, 6], "timeout_s": timeout_s,
        "robot": {"x_m": start[0], "y_m": start[1], "theta_rad": start[2]},
        "target": {"x_m": target[0], "y_m": target[1], "radius_m": 0.2},
        "obstacles": obstacles}, "test.yaml")


def paper(s: Scenario) -> Scenario:
    """The same scenario under the printed method (NavigatorParams.method = paper)."""
    return dataclasses.replace(s, navigator=dataclasses.replace(s.navigator, method="paper"))


def run(s: Scenario, **kwargs: Any) -> tuple[Any, dict[str, np.ndarray]]:
    result = run_one(s, **kwargs)
    assert result.trace is not None
    return result, {k: np.array(v) for k, v in result.trace.items()}


def assert_safe_arrival(result: Any, trace: dict[str, np.ndarray], s: Scenario) -> None:
    assert result.outcome == "reached"
    assert result.metrics["collisions"] == 0
    if s.obstacles:
        assert result.metrics["min_clearance_m"] > 0.0
    else:  # nothing to be near: no clearance rather than a non-JSON inf
        assert result.metrics["min_clearance_m"] is None
    assert np.min(trace["clearance_m"]) > 0.0
    d = np.hypot(result.final_pose[0] - s.target[0], result.final_pose[1] - s.target[1])
    assert 0.0 < d <= s.target[2]


@pytest.mark.parametrize(("obstacle_y", "direction"), [(-0.3, 1), (0.3, -1)])
def test_obstacle_ahead_is_passed_on_the_rule_side(obstacle_y: float, direction: int) -> None:
    """A circle just off the straight line: the robot is left of the line obstacle->target
    when the obstacle is below it (clockwise: it passes above), and right when above."""
    s = scenario([{"circle": {"x_m": 6.0, "y_m": obstacle_y, "radius_m": 1.0}}])
    result, tr = run(s)
    assert_safe_arrival(result, tr, s)
    avoiding = tr["controller"] == AVOIDANCE
    assert np.any(avoiding)
    assert set(tr["direction"][avoiding]) == {direction}
    # Where the robot passes the obstacle's centre, it is on the side the rule says.
    k = int(np.argmin(np.abs(tr["x_m"] - 6.0)))
    assert np.sign(tr["y_m"][k] - obstacle_y) == direction
    assert abs(tr["y_m"][k] - obstacle_y) > 1.0 + s.robot.radius_m


def test_overlapping_obstacles() -> None:
    s = scenario([
        {"ellipse": {"x_m": 6.0, "y_m": 0.5, "a_m": 1.2, "b_m": 0.6, "omega_rad": 0.5}},
        {"ellipse": {"x_m": 6.5, "y_m": -0.6, "a_m": 1.2, "b_m": 0.6, "omega_rad": -0.5}},
    ])
    # The printed method switches between the two (SPEC §3.4: re-chosen every tick) ...
    result, tr = run(paper(s))
    assert_safe_arrival(result, tr, s)
    avoided = set(tr["avoided_id"][tr["controller"] == AVOIDANCE].astype(int))
    assert avoided == {0, 1}
    assert result.metrics["events"]["obstacle_switch"] >= 1
    # ... lcnav avoids them as one group (their gap is under 2 (R_R + Margin)) once both
    # are in sight.
    result, tr = run(s)
    assert_safe_arrival(result, tr, s)
    avoided = tr["avoided_id"][tr["controller"] == AVOIDANCE].astype(int)
    assert avoided[-1] == GROUP_ID_BASE + 0 and set(avoided) <= {0, 1, GROUP_ID_BASE}
    assert result.metrics["events"]["obstacle_switch"] <= 1


def test_u_shaped_trap_is_solved_by_the_direction_memory() -> None:
    """Three thin ellipses form a U open toward the robot, the target behind its bottom.
    The robot meets the bottom first (y_O = 0: clockwise), slides up into the top arm, and
    the avoided obstacle changes. A fresh choice for the arm would be counter-clockwise
    (back into the bottom, a dead-lock); the memory keeps clockwise, which leads the robot
    out of the U's mouth, around the arm and on to the target."""
    s = scenario([
        {"ellipse": {"x_m": 7.0, "y_m": 0.0, "a_m": 1.8, "b_m": 0.3, "omega_rad": 1.5708}},
        {"ellipse": {"x_m": 5.5, "y_m": 1.8, "a_m": 1.5, "b_m": 0.3, "omega_rad": 0.0}},
        {"ellipse": {"x_m": 5.5, "y_m": -1.8, "a_m": 1.5, "b_m": 0.3, "omega_rad": 0.0}},
    ])
    # lcnav sees the U as one group and goes round it without entering.
    result, tr = run(s)
    assert_safe_arrival(result, tr, s)
    assert not np.any((tr["x_m"] > 4.5) & (tr["x_m"] < 6.5) & (np.abs(tr["y_m"]) < 1.0))
    # The printed method enters the U; the memory gets it out.
    result, tr = run(paper(s))
    assert_safe_arrival(result, tr, s)
    avoiding = tr["controller"] == AVOIDANCE
    ids = tr["avoided_id"][avoiding].astype(int)
    assert ids[0] == 0 and 1 in ids  # bottom first, then the top arm
    assert set(tr["direction"][avoiding]) == {1}  # one direction throughout (the memory)
    # At the obstacle change, the fresh rule would have said counter-clockwise.
    k = int(np.nonzero(avoiding & (tr["avoided_id"] == 1))[0][0])
    c, t = np.array([5.5, 1.8]), np.array(s.target[:2])
    p = np.array([tr["x_m"][k], tr["y_m"][k]])
    rel_t, rel_p = t - c, p - c
    assert rel_t[0] * rel_p[1] - rel_t[1] * rel_p[0] < 0  # y_O < 0: fresh would be -1
    # It left through the mouth (x < 4, the arms' west ends) and went round above the U.
    inside = np.nonzero((tr["x_m"] > 4.5) & (np.abs(tr["y_m"]) < 1.0))[0]
    after = slice(int(inside[0]), None)
    assert np.min(tr["x_m"][after]) < 4.0
    assert np.max(tr["y_m"]) > 1.8 + 0.3 + s.robot.radius_m


def test_long_thin_tilted_ellipse() -> None:
    s = scenario([{"ellipse": {"x_m": 6.0, "y_m": 0.2, "a_m": 3.0, "b_m": 0.15,
                               "omega_rad": 1.2}}])
    result, tr = run(s)
    assert_safe_arrival(result, tr, s)
    assert np.any(tr["controller"] == AVOIDANCE)
    # It went round an end of the ellipse: |y| beyond the end's reach at some point.
    assert np.max(np.abs(tr["y_m"] - 0.2)) > 3.0 * np.sin(1.2) - 0.5


def test_obstacle_behind_is_ignored() -> None:
    """The segment robot-target never meets the EI of an obstacle behind the robot: pure
    attraction, no switch event, and the path is the straight line."""
    s = scenario([{"circle": {"x_m": -1.5, "y_m": 0.0, "radius_m": 0.8}}])
    result, tr = run(s)
    assert_safe_arrival(result, tr, s)
    assert np.all(tr["controller"] == 0)
    assert np.all(tr["events"] == 0)
    assert all(v == 0 for v in result.metrics["events"].values())
    np.testing.assert_allclose(tr["y_m"], 0.0, atol=1e-12)
    assert result.metrics["path_length_m"] == pytest.approx(12.0 - 0.2, abs=0.05)


def test_moving_obstacle_head_on() -> None:
    """A circle coming toward the robot at 0.3 m/s just off the line is avoided.

    (A circle crossing the path from the side at 0.4 m/s, moving the same way as the robot's
    chosen detour, is hit by a few millimetres: the direction rule of SPEC §3.6 looks at
    positions only, not at the obstacle's velocity. That is the method, not a bug, so it is
    not asserted here.)"""
    s = scenario([{"circle": {"x_m": 10.0, "y_m": 0.3, "radius_m": 0.6},
                   "motion": {"velocity_m_s": [-0.3, 0.0]}}])
    for method in (paper(s), s):
        result, tr = run(method)
        assert_safe_arrival(result, tr, s)
        assert np.count_nonzero(tr["controller"] == AVOIDANCE) > 20
        # The printed rule (robot below the line obstacle -> target) and lcnav's "pass
        # behind a mover" (its velocity, -x, leaves the same side) agree here.
        assert set(tr["direction"][tr["controller"] == AVOIDANCE]) == {-1}


def test_empty_world_is_a_straight_run() -> None:
    """No obstacle: attraction only, and the trace's clearance is not a (sentinel) collision."""
    s = scenario([], start=(0.0, 0.0, 0.0))
    result, tr = run(s)
    assert_safe_arrival(result, tr, s)
    assert np.all(tr["controller"] == 0) and np.all(tr["events"] == 0)
    np.testing.assert_allclose(tr["y_m"], 0.0, atol=1e-12)


@pytest.mark.parametrize("perception", ["truth", "estimated"])
def test_one_seed_one_trace(perception: str) -> None:
    s = scenario([{"circle": {"x_m": 6.0, "y_m": -0.3, "radius_m": 1.0}}])
    a, ta = run(s, seed=11, perception=perception)
    b, tb = run(s, seed=11, perception=perception)
    assert a.outcome == b.outcome == "reached"
    assert ta.keys() == tb.keys()
    for key in ta:
        np.testing.assert_array_equal(ta[key], tb[key], err_msg=key)
    assert a.metrics == b.metrics
    assert a.final_pose == b.final_pose
