"""The dynamic-window baseline on constructed cases, through the simulator's loop."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from lcnav_core.dwa import DwaParams, distance_lower_bound, dwa_plan, dynamic_window
from lcnav_core.errors import LcnavInputError
from lcnav_core.geometry import point_ellipse_distance
from lcnav_core.navigator import NavigatorParams, Obstacles
from lcnav_core.scenario import Scenario, _CircleIn, _RectangleIn, make_obstacle
from lcnav_core.sim import run_episodes
from lcnav_core.world import RobotParams

DT = 0.05


UNICYCLE = RobotParams()
DEFAULT = DwaParams()


def scenario(obstacles: tuple = (), start: tuple = (1.0, 10.0, 0.0), target: tuple = (
        15.0, 10.0, 0.2), robot: RobotParams = UNICYCLE, timeout_s: float = 60.0,
             ) -> Scenario:
    nav = NavigatorParams(vehicle_kind=robot.kind, r_min_m=robot.r_min_m,  # type: ignore[arg-type]
                          accel_max_m_s2=robot.accel_max_m_s2,
                          decel_max_m_s2=robot.decel_max_m_s2,
                          alpha_max_rad_s2=robot.alpha_max_rad_s2)
    return Scenario("dwa-case", start, target, tuple(obstacles), timeout_s=timeout_s,
                    robot=robot, navigator=nav)


def run(s: Scenario, params: DwaParams = DEFAULT) -> dict:
    r = run_episodes([s], s.navigator, [0], record=(0,), planner=params)[0]
    return {"outcome": r.outcome, "metrics": r.metrics,
            "trace": {k: np.asarray(v, dtype=float) for k, v in r.trace.items()}}


def test_open_field_reaches_the_target() -> None:
    r = run(scenario(start=(1.0, 10.0, math.pi)))  # facing away from the target
    assert r["outcome"] == "reached"
    # Straight there after the turn: the path is at most a few metres over the 14 m.
    assert r["metrics"]["path_length_m"] < 14.0 + 3.0
    assert r["metrics"]["I_v"] > 0 and r["metrics"]["stability_violations"] == 0


def test_a_wall_straight_ahead_is_not_hit() -> None:
    short = make_obstacle(0, "rectangle", _RectangleIn(6.0, 10.0, 0.3, 2.0, 0.0))  # across
    r = run(scenario([short]))
    assert r["outcome"] == "reached"  # round its end
    assert np.min(r["trace"]["clearance_m"]) > 0.0
    # Wider than the 2 m look-ahead, seen as one ellipse (4.2 m semi-axis, SPEC's truth
    # perception): the planner's local minimum (it drives along the wall and back), but it
    # never touches it. Seen as a chain of links (lcnav's default) it goes round the end.
    wide = make_obstacle(0, "rectangle", _RectangleIn(6.0, 10.0, 0.3, 6.0, 0.0))
    one_ellipse = scenario([wide], timeout_s=30.0).with_navigator(chain_link_m=0.0)
    r = run(one_ellipse)
    assert r["outcome"] == "timeout"
    assert np.min(r["trace"]["clearance_m"]) > 0.0
    assert r["metrics"]["path_length_m"] > 10.0
    r = run(scenario([wide], timeout_s=30.0))
    assert r["outcome"] == "reached"
    assert np.min(r["trace"]["clearance_m"]) > 0.0


def test_braking_vehicle_stops_before_a_wall_it_cannot_pass() -> None:
    # A wall across a corridor-like arena: no way round within the timeout, an accelerating
    # and braking vehicle at up to 1 m/s: it must stop short, never touch.
    robot = RobotParams(accel_max_m_s2=0.5, decel_max_m_s2=1.0, alpha_max_rad_s2=2.0)
    wall = make_obstacle(0, "rectangle", _RectangleIn(6.0, 10.0, 0.4, 40.0, 0.0))
    r = run(scenario([wall], robot=robot, timeout_s=30.0))
    assert r["outcome"] == "timeout"
    assert np.min(r["trace"]["clearance_m"]) > 0.0
    assert np.max(r["trace"]["v"]) > 0.5  # it did drive


def test_ackermann_never_asks_more_than_its_curvature() -> None:
    robot = RobotParams(kind="ackermann", r_min_m=0.9)
    rock = make_obstacle(0, "circle", _CircleIn(6.0, 10.2, 0.8))
    r = run(scenario([rock], robot=robot, start=(1.0, 10.0, 2.0)))
    v, w = r["trace"]["v"], r["trace"]["w"]
    assert np.all(np.abs(w) <= np.abs(v) / 0.9 + 1e-12)
    assert np.max(np.abs(w)) > 0.5  # it did turn
    assert r["outcome"] == "reached"


def test_commands_stay_in_the_acceleration_window() -> None:
    robot = RobotParams(accel_max_m_s2=0.4, decel_max_m_s2=0.8, alpha_max_rad_s2=1.5)
    rock = make_obstacle(0, "circle", _CircleIn(6.0, 10.3, 0.7))
    r = run(scenario([rock], robot=robot))
    v, w = r["trace"]["v"], r["trace"]["w"]
    dv = np.diff(np.concatenate([[0.0], v]))
    grow = np.abs(np.concatenate([[0.0], v]))[1:] > np.abs(np.concatenate([[0.0], v]))[:-1]
    assert np.all(np.where(grow, np.abs(dv) <= 0.4 * DT + 1e-12, np.abs(dv) <= 0.8 * DT + 1e-12))
    assert np.all(np.abs(np.diff(np.concatenate([[0.0], w]))) <= 1.5 * DT + 1e-12)
    assert r["outcome"] == "reached"


def test_window_samples_respect_every_limit() -> None:
    rng = np.random.default_rng(3)
    robot = RobotParams(kind="ackermann", r_min_m=0.9, accel_max_m_s2=0.5, decel_max_m_s2=1.5,
                        alpha_max_rad_s2=2.0)
    v_prev = rng.uniform(0.0, 1.0, 200)
    w_prev = rng.uniform(-1.0, 1.0, 200) * v_prev / 0.9
    v, w = dynamic_window(v_prev, w_prev, robot, DT, DwaParams())
    assert np.all(v <= v_prev[:, None] + 0.5 * DT + 1e-12)
    assert np.all(v >= v_prev[:, None] - 1.5 * DT - 1e-12) and np.all(v >= 0.0)
    assert np.all(np.abs(w) <= np.abs(v) / 0.9 + 1e-12)
    assert np.all(np.abs(w) <= robot.w_max_rad_s)
    # Without limits the window is the whole velocity box.
    v, w = dynamic_window(np.array([0.7]), np.array([0.3]), RobotParams(), DT, DwaParams())
    assert v.min() == 0.0 and v.max() == 1.0 and w.min() == -2.0 and w.max() == 2.0


def test_distance_lower_bound_is_a_lower_bound() -> None:
    rng = np.random.default_rng(0)
    e = np.column_stack([rng.uniform(-1, 1, 500), rng.uniform(-1, 1, 500),
                         rng.uniform(0.5, 3.0, 500), rng.uniform(0.15, 0.5, 500),
                         rng.uniform(-3, 3, 500)])
    p = rng.uniform(-5, 5, (500, 2))
    exact = point_ellipse_distance(p, e)
    lb = distance_lower_bound(p, e)
    assert np.all(lb <= exact + 1e-12)
    assert np.all((lb <= 0) == (exact <= 0))
    # 0.4 m off the flank it is exact (the homothetic bound); 0.4 m off the tip the gradient
    # bound gives d (2A + d) / (2 (A + d)) = 0.4 x 4.4 / 4.8.
    ell = np.array([[0.0, 0.0, 2.0, 0.5, 0.0]] * 2)
    assert distance_lower_bound(np.array([[2.4, 0.0], [0.0, 0.9]]), ell) == pytest.approx(
        [0.4 * 4.4 / 4.8, 0.4])


def test_batch_equals_each_robot_alone() -> None:
    rng = np.random.default_rng(1)
    b = 4
    ellipses = np.column_stack([rng.uniform(2, 8, (b * 3)), rng.uniform(2, 8, b * 3),
                                rng.uniform(0.4, 1.0, b * 3), np.full(b * 3, 0.3),
                                rng.uniform(-1, 1, b * 3)]).reshape(b, 3, 5)
    valid = rng.random((b, 3)) < 0.8
    obs = Obstacles(ellipses, valid, np.tile(np.arange(3), (b, 1)))
    pose = np.column_stack([rng.uniform(0, 3, b), rng.uniform(0, 3, b), rng.uniform(-3, 3, b)])
    target = np.tile([9.0, 9.0, 0.2], (b, 1))
    prev = np.column_stack([rng.uniform(0, 1, b), rng.uniform(-1, 1, b)])
    together = dwa_plan(pose, prev, obs, target, RobotParams(), DT)
    for i in range(b):
        one = Obstacles(ellipses[i:i + 1], valid[i:i + 1], obs.ids[i:i + 1])
        alone = dwa_plan(pose[i:i + 1], prev[i:i + 1], one, target[i:i + 1], RobotParams(), DT)
        assert (alone.v[0], alone.w[0]) == (together.v[i], together.w[i])


def test_moving_obstacle_is_predicted() -> None:
    # A circle that will be where the robot is heading in 1 s: a planner that ignored its
    # velocity would drive straight on at full speed.
    obs = Obstacles(np.array([[[2.0, -1.0, 0.4, 0.4, 0.0]]]), np.ones((1, 1), bool),
                    np.zeros((1, 1), dtype=np.int64), np.array([[[0.0, 1.0]]]))
    pose = np.array([[0.0, 0.0, 0.0]])
    target = np.array([[10.0, 0.0, 0.2]])
    static = dataclasses.replace(obs, velocity=np.zeros((1, 1, 2)))
    straight = dwa_plan(pose, np.array([[1.0, 0.0]]), static, target, RobotParams(), DT)
    dodging = dwa_plan(pose, np.array([[1.0, 0.0]]), obs, target, RobotParams(), DT)
    assert straight.v[0] == 1.0 and straight.w[0] == 0.0
    assert (dodging.v[0], dodging.w[0]) != (1.0, 0.0)


def test_params_are_validated() -> None:
    with pytest.raises(LcnavInputError, match=r"dwa\.horizon_s"):
        DwaParams(horizon_s=0.0)
    with pytest.raises(LcnavInputError, match="v_samples"):
        DwaParams(v_samples=1)
