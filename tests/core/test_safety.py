"""The safety layer (lcnav_core.safety), the vehicle models, obstacle groups and the
navigator's hysteresis on constructed cases: each against a hand-derived bound or a whole
closed-loop run."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lcnav_core.geometry import point_ellipse_distance, point_ellipse_normal
from lcnav_core.grouping import GROUP_ID_BASE, group_obstacles
from lcnav_core.navigator import NavigatorParams, NavigatorState, Obstacles, navigator_step
from lcnav_core.safety import (
    FILTER_BRAKE,
    FILTER_ELLIPSE,
    FILTER_ESCAPE,
    FILTER_NONE,
    FILTER_SCAN,
    FilterLimits,
    safety_filter,
)
from lcnav_core.scenario import Scenario, load_scenario, scenario_from_mapping
from lcnav_core.sim import run_crowd, run_one
from lcnav_core.world import RobotParams, limit_command, speed_bounds, unicycle_step


def limits(**kw: Any) -> FilterLimits:
    base = dict(dt_s=0.05, radius_m=0.3, margin_m=0.03, gamma_1_s=4.0, w_weight=0.25,
                v_max_m_s=1.0, w_max_rad_s=2.0, curvature_max_1_m=math.inf, accel_max_m_s2=0.0,
                decel_max_m_s2=0.0, alpha_max_rad_s2=0.0, command_timeout_s=0.0,
                scan_range_m=1.0)
    base.update(kw)
    return FilterLimits(**base)  # type: ignore[arg-type]


def one(ellipse: tuple[float, ...] | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if ellipse is None:
        return np.ones((1, 1, 5)), np.zeros((1, 1), bool), np.zeros((1, 1, 2))
    return np.array([[ellipse]], dtype=float), np.ones((1, 1), bool), np.zeros((1, 1, 2))


WALL = (3.0, 0.0, 0.2, 5.0, 0.0)  # a long ellipse across the robot's way, surface at x = 2.8


def drive_at(ellipse: tuple[float, ...], lim: FilterLimits, robot: RobotParams,
             ticks: int = 200) -> tuple[float, float]:
    """Nominal full speed straight at `ellipse` through the filter and the plant; returns
    the smallest centre-to-surface distance and the final speed."""
    pose = np.array([[0.0, 0.0, 0.0]])
    prev = np.zeros((1, 2))
    e, valid, vel = one(ellipse)
    closest = math.inf
    for _ in range(ticks):
        out = safety_filter(pose, np.array([[1.0, 0.0]]), prev, e, valid, vel, lim)
        actuated = limit_command(out.command, prev, robot, lim.dt_s)
        np.testing.assert_allclose(actuated, out.command, atol=1e-12)  # within the limits
        pose, prev = unicycle_step(pose, actuated, lim.dt_s), actuated
        closest = min(closest, float(point_ellipse_distance(pose[:, :2], e[0])[0]))
    return closest, float(prev[0, 0])


def test_full_speed_at_a_wall_stops_before_it() -> None:
    lim = limits()
    closest, v_end = drive_at(WALL, lim, RobotParams())
    assert closest >= lim.radius_m + lim.margin_m - 1e-9
    assert abs(v_end) < 1e-3  # it stopped there, it did not pass


def test_braking_vehicle_stops_short_even_if_commands_stop() -> None:
    """With deceleration 1 m/s^2 and a 0.5 s command timeout, after every tick the robot
    could still stop: distance >= R_R + margin + v t_cmd + v^2 / (2 a)."""
    lim = limits(accel_max_m_s2=1.0, decel_max_m_s2=1.0, command_timeout_s=0.5)
    robot = RobotParams(accel_max_m_s2=1.0, decel_max_m_s2=1.0)
    pose, prev = np.array([[0.0, 0.0, 0.0]]), np.zeros((1, 2))
    e, valid, vel = one(WALL)
    top = 0.0
    for _ in range(300):
        out = safety_filter(pose, np.array([[1.0, 0.0]]), prev, e, valid, vel, lim)
        np.testing.assert_allclose(limit_command(out.command, prev, robot, lim.dt_s),
                                   out.command, atol=1e-12)  # the vehicle can do it
        pose, prev = unicycle_step(pose, out.command, lim.dt_s), out.command
        v = float(prev[0, 0])
        top = max(top, v)
        d = float(point_ellipse_distance(pose[:, :2], e[0])[0])
        assert d >= lim.radius_m + lim.margin_m + v * 0.5 + v * v / 2.0 - 1e-6
    assert top > 0.9  # it did drive at speed first


def test_nothing_near_changes_nothing() -> None:
    e, valid, vel = one((9.0, 0.0, 1.0, 0.5, 0.3))
    cmd = np.array([[0.8, -1.3]])
    out = safety_filter(np.array([[0.0, 0.0, 0.0]]), cmd, np.zeros((1, 2)), e, valid, vel,
                        limits())
    assert out.code[0] == FILTER_NONE
    np.testing.assert_array_equal(out.command, cmd)


def test_speed_bound_matches_the_barrier_by_hand() -> None:
    """Head-on at a circle, no braking terms: v dt k >= -gamma dt h with k = -1 gives
    v <= gamma (d - R_R - margin)."""
    lim = limits()
    d = 0.5
    e, valid, vel = one((d + 1.0, 0.0, 1.0, 1.0, 0.0))
    out = safety_filter(np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 0.0]]), np.zeros((1, 2)),
                        e, valid, vel, lim)
    assert out.code[0] == FILTER_ELLIPSE
    assert out.command[0, 0] == pytest.approx(4.0 * (d - 0.33), rel=1e-9)


def test_scan_points_guard_what_the_ellipses_miss() -> None:
    lim = limits()
    pts = np.array([[[0.5, 0.0], [0.5, 0.05]]])
    out = safety_filter(np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 0.0]]), np.zeros((1, 2)),
                        *one(None), lim, pts, np.ones((1, 2), bool))
    assert out.code[0] == FILTER_SCAN
    assert out.command[0, 0] == pytest.approx(4.0 * (0.5 - 0.33), rel=1e-9)


def test_a_mover_into_a_stopped_robot_means_brake_or_retreat() -> None:
    lim = limits()
    e = np.array([[[0.7, 0.0, 0.3, 0.3, 0.0]]])  # a circle 0.4 m away (h = 0.07)...
    vel = np.array([[[-0.5, 0.0]]])  # ... coming at 0.5 m/s
    out = safety_filter(np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0]]), np.zeros((1, 2)),
                        e, np.ones((1, 1), bool), vel, lim)
    assert out.command[0, 0] < 0.0  # backs away (the circle is dead ahead)
    assert out.code[0] in (FILTER_ELLIPSE, FILTER_BRAKE)


@settings(max_examples=200, deadline=None)
@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi),
       st.floats(-1.5, 1.5), st.floats(-3, 3), st.floats(-1, 1), st.floats(-2, 2),
       st.floats(0.2, 2.0), st.floats(0.1, 1.0), st.floats(-1.6, 1.6),
       st.sampled_from(["unicycle", "ackermann"]), st.booleans())
def test_filter_invariants(x: float, y: float, th: float, v_nom: float, w_nom: float,
                           v_prev: float, w_prev: float, a: float, bfrac: float, om: float,
                           kind: str, slew: bool) -> None:
    """Any command out of the filter is within the vehicle's limits, and where the nominal
    one is feasible and the obstacle is far it is unchanged; when the filter finds a safe
    speed the barrier's condition holds for it (checked from its definition)."""
    kappa = 1.0 / 0.9 if kind == "ackermann" else math.inf
    lim = limits(curvature_max_1_m=kappa, accel_max_m_s2=2.0 if slew else 0.0,
                 decel_max_m_s2=3.0 if slew else 0.0, alpha_max_rad_s2=8.0 if slew else 0.0,
                 command_timeout_s=0.2 if slew else 0.0)
    ellipse = np.array([[[0.0, 0.0, a, max(a * bfrac, 0.05), om]]])
    pose = np.array([[x, y, th]])
    prev = np.array([[v_prev, w_prev]])
    out = safety_filter(pose, np.array([[v_nom, w_nom]]), prev, ellipse, np.ones((1, 1), bool),
                        np.zeros((1, 1, 2)), lim)
    v, w = out.command[0]
    lo, hi = speed_bounds(prev[:, 0], lim.accel_max_m_s2, lim.decel_max_m_s2, lim.dt_s)
    assert max(lo[0], -1.0) - 1e-12 <= v <= min(hi[0], 1.0) + 1e-12
    assert abs(w) <= 2.0 + 1e-12
    if slew:
        assert abs(w - w_prev) <= 8.0 * 0.05 + 1e-9 or abs(w) <= kappa * abs(v) + 1e-12
    if kind == "ackermann":
        assert abs(w) <= kappa * abs(v) + 1e-12
    d, n = point_ellipse_normal(pose[:, :2], ellipse[0])
    if out.code[0] == FILTER_ESCAPE:
        # A car's way out of a standstill: its whole stopping path stays beyond the margin
        # (or, already within it, no closer than now).
        path = stopping_path(pose[0], v, w, lim)
        clear = point_ellipse_distance(path[:, :2], ellipse[0]) - 0.33
        assert float(clear.min()) >= min(0.0, d[0] - 0.33) - 1e-9
    elif out.code[0] != FILTER_BRAKE and d[0] > 0:
        g_dt = lim.gamma_1_s * lim.dt_s
        heading = th + 0.5 * lim.dt_s * float(np.clip(w_nom, -2.0, 2.0))
        if slew:
            heading = th + 0.5 * lim.dt_s * float(np.clip(w_nom, max(-2.0, w_prev - 0.4),
                                                          min(2.0, w_prev + 0.4)))
        k = float(n[0, 0] * math.cos(heading) + n[0, 1] * math.sin(heading))

        def b(speed: float) -> float:
            return abs(speed) * lim.command_timeout_s + (
                speed**2 / (2 * lim.decel_max_m_s2) if lim.decel_max_m_s2 else 0.0)

        h_now = d[0] - 0.33 - b(v_prev)
        h_next = d[0] + 0.05 * v * k - 0.33 - b(v)
        assert h_next >= (1 - g_dt) * h_now - 1e-9


def stopping_path(pose: np.ndarray, v: float, w: float, lim: FilterLimits,
                  step_m: float = 0.002) -> np.ndarray:
    """Poses (N, 3) along what a car travels from `pose` on command (v, w): the tick and the
    command timeout at v, then braking at decel_max along the same arc."""
    length = abs(v) * (lim.dt_s + lim.command_timeout_s) + (
        v * v / (2 * lim.decel_max_m_s2) if lim.decel_max_m_s2 else 0.0)
    s = np.arange(0.0, length + step_m, step_m)
    curvature = w / v if v else 0.0
    th = pose[2] + curvature * s * math.copysign(1.0, v)
    heading = np.where(v > 0, 1.0, -1.0)
    xs = pose[0] + np.concatenate([[0.0], np.cumsum(heading * np.cos(th[:-1]) * step_m)])
    ys = pose[1] + np.concatenate([[0.0], np.cumsum(heading * np.sin(th[:-1]) * step_m)])
    return np.stack([xs, ys, th], axis=1)


CAR = dict(curvature_max_1_m=1.0 / 0.9, w_max_rad_s=1.0 / 0.9, accel_max_m_s2=1.0,
           decel_max_m_s2=0.8, alpha_max_rad_s2=2.0944, command_timeout_s=0.5)


def _circle_at(bearing_rad: float, clearance_m: float, radius_m: float = 0.5) -> tuple[float, ...]:
    """A circle whose surface is R_R + `clearance_m` from the origin, at `bearing_rad`."""
    d = 0.3 + clearance_m + radius_m
    return (d * math.cos(bearing_rad), d * math.sin(bearing_rad), radius_m, radius_m, 0.0)


def test_a_car_held_by_what_is_ahead_backs_away_along_a_clear_path() -> None:
    """At rest 0.031 m from a circle on its front left, the method turning away at full
    lock: every forward arc closes in, so the car backs away, steering so that its heading
    turns the way the method asks (clockwise), within |w| <= |v| / R_min."""
    lim = limits(**CAR)
    circle = _circle_at(0.8, 0.031)
    e, valid, vel = one(circle)
    pose = np.array([[0.0, 0.0, 0.0]])
    out = safety_filter(pose, np.array([[0.5, -1.1]]), np.zeros((1, 2)), e, valid, vel, lim)
    v, w = out.command[0]
    assert out.code[0] == FILTER_ESCAPE
    assert v == pytest.approx(-0.05)  # backing off from rest at ATC_ACCEL_MAX 1 m/s^2
    assert w < 0 and abs(w) <= abs(v) / 0.9 + 1e-12
    clear = point_ellipse_distance(stopping_path(pose[0], v, w, lim)[:, :2], e[0]) - 0.33
    assert float(clear.min()) >= 0.0
    assert out.h_min_m[0] >= 0.0
    # Without the escape the barrier holds it: the unicycle turns in place instead.
    uni = safety_filter(pose, np.array([[0.5, -1.1]]), np.zeros((1, 2)), e, valid, vel,
                        limits(**{**CAR, "curvature_max_1_m": math.inf, "w_max_rad_s": 2.0}))
    assert uni.code[0] != FILTER_ESCAPE and abs(uni.command[0, 0]) < 0.02


def test_a_car_held_by_what_is_behind_drives_away_from_it() -> None:
    """Reversed up to a circle behind it, the method now asking to go forward slowly: the
    car drives forward (away from it), not backwards."""
    lim = limits(**CAR)
    e, valid, vel = one(_circle_at(math.pi - 0.3, 0.031))
    out = safety_filter(np.array([[0.0, 0.0, 0.0]]), np.array([[0.1, 1.1]]), np.zeros((1, 2)),
                        e, valid, vel, lim)
    v, w = out.command[0]
    assert out.code[0] == FILTER_ESCAPE and v > 0 and 0 < w <= v / 0.9 + 1e-12


def test_a_car_stuck_at_an_obstacle_turns_out_of_it_without_touching() -> None:
    """Closed loop on the car plant, the method's command held at (0.5, -1.1) as it was in
    the standstill the bridge benchmark found: forward and backward arcs in turn (a
    multi-point turn) until the circle is off the car's bow; the disc never comes within the
    margin."""
    lim = limits(**CAR)
    car = RobotParams(kind="ackermann", r_min_m=0.9, accel_max_m_s2=1.0, decel_max_m_s2=0.8,
                      alpha_max_rad_s2=2.0944, w_max_rad_s=1.0 / 0.9)
    e, valid, vel = one(_circle_at(0.8, 0.031))
    pose, prev = np.array([[0.0, 0.0, 0.0]]), np.zeros((1, 2))
    escapes, least = 0, math.inf
    for _ in range(400):
        out = safety_filter(pose, np.array([[0.5, -1.1]]), prev, e, valid, vel, lim)
        escapes += int(out.code[0] == FILTER_ESCAPE)
        actuated = limit_command(out.command, prev, car, lim.dt_s)
        np.testing.assert_allclose(actuated, out.command, atol=1e-9)  # the car can do it
        pose, prev = unicycle_step(pose, actuated, lim.dt_s), actuated
        least = min(least, float(point_ellipse_distance(pose[:, :2], e[0])[0]) - 0.3)
    bearing = math.atan2(e[0, 0, 1] - pose[0, 1], e[0, 0, 0] - pose[0, 0]) - pose[0, 2]
    assert escapes > 0
    assert least >= 0.03 - 1e-9  # never within the margin
    assert math.cos(bearing) < 0.3  # the circle is abeam or behind: the way ahead is open
    assert float(prev[0, 0]) > 0.3  # and the car drives on


def test_a_unicycle_inside_the_margin_of_what_is_ahead_backs_straight_out() -> None:
    """At rest 0.08 m inside the margin of a circle dead ahead (an estimate that jumped), with
    a braking distance and a command timeout: at rest every speed's barrier term is below
    zero (backing at 0.05 m/s, all that 1 m/s^2 allows in a tick, opens 2.5 mm but counts
    a 2.5 cm braking term), so no command is feasible. The method asking full speed on, the
    robot backs straight out at the tick's 0.05 m/s (w = 0), not braked for good, along a
    stopping path no closer than now."""
    lim = limits(**{**CAR, "curvature_max_1_m": math.inf, "w_max_rad_s": 2.0})
    e, valid, vel = one((0.55, 0.0, 0.3, 0.3, 0.0))
    pose = np.array([[0.0, 0.0, 0.0]])
    out = safety_filter(pose, np.array([[1.0, 0.0]]), np.zeros((1, 2)), e, valid, vel, lim)
    assert out.code[0] == FILTER_ESCAPE
    assert out.command[0, 0] == pytest.approx(-0.05) and out.command[0, 1] == 0.0
    clear = point_ellipse_distance(stopping_path(pose[0], -0.05, 0.0, lim)[:, :2], e[0])
    assert float(clear.min()) >= 0.25 - 1e-9
    # The raw scan seeing the circle there (a hit on its surface, 0.25 m off: within 0.1 m
    # of the margin) says it is real, maybe a crosser the estimator has not found moving
    # yet: the robot brakes and stays, struck while stopped rather than hit while backing.
    hit = safety_filter(pose, np.array([[1.0, 0.0]]), np.zeros((1, 2)), e, valid, vel, lim,
                        np.array([[[0.25, 0.0]]]), np.ones((1, 1), bool))
    assert hit.code[0] == FILTER_BRAKE and hit.command[0, 0] == 0.0


@pytest.mark.parametrize("vehicle", [{}, dict(accel_max_m_s2=1.0, decel_max_m_s2=0.8,
                                              alpha_max_rad_s2=2.0944,
                                              command_timeout_s=0.5)])
def test_a_unicycle_held_by_an_estimate_overhanging_a_wall_drives_out(
        vehicle: dict[str, float]) -> None:
    """Closed loop: a long thin ellipse (a wall's, overhanging its end) reaches 0.1 m into
    the margin of a robot at rest beside it, the method asking full speed along it. The
    robot drives out straight, never nearer the ellipse than it was, and past its end goes
    on at the method's speed; with vehicle limits too (braking distance, command timeout)."""
    lim = limits(**vehicle)
    robot = RobotParams(**{k: v for k, v in vehicle.items() if k != "command_timeout_s"})
    e, valid, vel = one((0.4, -1.0, 2.0, 0.2, math.pi / 2))  # its end at y = 1
    pose, prev = np.array([[0.0, 0.0, math.pi / 2]]), np.zeros((1, 2))
    start = float(point_ellipse_distance(pose[:, :2], e[0])[0])
    assert start < 0.33  # inside the margin
    escapes, nearest = 0, start
    for _ in range(200):
        out = safety_filter(pose, np.array([[1.0, 0.0]]), prev, e, valid, vel, lim)
        escapes += int(out.code[0] == FILTER_ESCAPE)
        actuated = limit_command(out.command, prev, robot, lim.dt_s)
        pose, prev = unicycle_step(pose, actuated, lim.dt_s), actuated
        nearest = min(nearest, float(point_ellipse_distance(pose[:, :2], e[0])[0]))
    assert escapes > 0
    assert nearest >= start - 1e-9
    assert pose[0, 1] > 1.0 and float(prev[0, 0]) > 0.9


# -- vehicle models -------------------------------------------------------------------------

def test_ackermann_plant_bounds_curvature_and_slews_speed() -> None:
    car = RobotParams(kind="ackermann", r_min_m=0.9, accel_max_m_s2=1.0, decel_max_m_s2=2.0)
    out = limit_command(np.array([[1.0, 2.0], [0.0, 1.0], [-0.4, -2.0]]),
                        np.array([[0.9, 0.0], [0.0, 0.0], [-0.5, 0.0]]), car, 0.05)
    np.testing.assert_allclose(out[:, 0], [0.95, 0.0, -0.4])
    np.testing.assert_allclose(out[:, 1], [0.95 / 0.9, 0.0, -0.4 / 0.9])


def test_speed_bounds_brake_then_accelerate_through_zero() -> None:
    # From -0.05 m/s with decel 2 (0.1 per tick) and accel 1 (0.05 per tick): half the tick
    # stops the robot, the other half gains 0.025 m/s forward.
    lo, hi = speed_bounds(np.array([-0.05, 0.5]), 1.0, 2.0, 0.05)
    np.testing.assert_allclose(hi, [0.025, 0.55])
    np.testing.assert_allclose(lo, [-0.1, 0.4])


def test_robot_kind_is_validated() -> None:
    with pytest.raises(Exception, match="r_min_m"):
        RobotParams(kind="ackermann")
    with pytest.raises(Exception, match="kind"):
        RobotParams(kind="tank")


# -- closed loop -----------------------------------------------------------------------------

def scenario(obstacles: list[dict[str, Any]], start: tuple[float, float, float] = (0, 0, 0),
             target: tuple[float, float] = (12.0, 0.0), robot: dict[str, Any] | None = None,
             timeout_s: float = 60.0) -> Scenario:
    return scenario_from_mapping({
        "name": "test", "arena": [-2, -8, 16, 8], "timeout_s": timeout_s,
        "robot": {"x_m": start[0], "y_m": start[1], "theta_rad": start[2], **(robot or {})},
        "target": {"x_m": target[0], "y_m": target[1], "radius_m": 0.2},
        "obstacles": obstacles}, "test.yaml")


def test_a_crosser_on_a_collision_course_is_avoided() -> None:
    """A 0.4 m circle crossing the straight path at 0.5 m/s, timed to meet the robot near
    x = 6: the paper's method (a mover circled as if static) hits it; lcnav passes behind it
    with room to spare."""
    crosser = {"circle": {"x_m": 6.0, "y_m": -3.0, "radius_m": 0.4},
               "motion": {"velocity_m_s": [0.0, 0.5]}}
    s = scenario([crosser])
    paper = run_one(dataclasses.replace(s, navigator=dataclasses.replace(s.navigator,
                                                                         method="paper")))
    assert paper.outcome == "collision"
    result = run_one(s)
    assert result.outcome == "reached"
    assert result.metrics["min_clearance_m"] > 0.2


@pytest.mark.slow
@pytest.mark.parametrize("robots", [4, 10])
def test_the_crowd_crosses_without_contact(robots: int) -> None:
    """The antipodal crossing in one world: every robot reaches its target and none
    touches another (the movers' look-ahead steers each out of the others' way)."""
    results = run_crowd(load_scenario("crowd"), robots)
    assert [r.outcome for r in results] == ["reached"] * robots
    assert min(r.metrics["min_clearance_m"] for r in results) > 0.0


def test_two_obstacles_04_m_apart_are_avoided_as_one() -> None:
    e = np.array([[[5.0, 0.9, 0.5, 0.5, 0.0], [5.0, -0.9, 0.5, 0.5, 0.0],
                   [9.0, 4.0, 0.5, 0.5, 0.0]]])  # a 0.8 m gap, and one far away
    valid = np.ones((1, 3), bool)
    ids = np.array([[7, 3, 5]])
    ge, gv, gi, _ = group_obstacles(e, valid, ids, np.zeros((1, 3, 2)), np.array([[0.0, 0.0]]),
                                    np.array([[12.0, 0.0]]), 1.2, 0.6)
    assert gv.tolist() == [[True, False, True]]
    assert gi[0, 0] == GROUP_ID_BASE + 3 and gi[0, 2] == 5
    # The group's ellipse holds both members (their boundary samples).
    from lcnav_core.geometry import ellipse_level
    from lcnav_core.grouping import boundary_samples
    assert np.all(ellipse_level(boundary_samples(e[0, :2]), ge[0, 0]) <= 1.0)
    # Closed loop: 0.4 m apart (narrower than the 0.6 m robot), both on the way: the robot
    # goes round the pair, not into the gap.
    s = scenario([{"circle": {"x_m": 6.0, "y_m": 0.7, "radius_m": 0.5}},
                  {"circle": {"x_m": 6.0, "y_m": -0.7, "radius_m": 0.5}}], start=(0, 0.05, 0))
    result = run_one(s)
    assert result.outcome == "reached"
    trace = result.trace
    assert trace is not None
    at_pair = [abs(y) for x, y in zip(trace["x_m"], trace["y_m"], strict=True) if 5.5 < x < 6.5]
    assert min(at_pair) > 1.2 + 0.3  # outside both circles' far sides, not in the gap
    assert any(i >= GROUP_ID_BASE for i in trace["avoided_id"])


def test_a_target_03_m_from_a_wall_is_reached() -> None:
    wall = {"rectangle": {"x_m": 6.0, "y_m": 0.0, "length_m": 0.4, "width_m": 6.0,
                          "angle_rad": 0.0}}
    s = scenario([wall], start=(0.0, 0.5, 0.0), target=(5.5, 0.5))  # 0.3 m from its face
    paper = run_one(dataclasses.replace(s, navigator=dataclasses.replace(s.navigator,
                                                                         method="paper")))
    assert paper.outcome != "reached"
    result = run_one(s)
    assert result.outcome == "reached"
    assert result.metrics["min_clearance_m"] > 0.0


@pytest.mark.parametrize("y_m", [1.305, 1.325])
def test_a_target_past_a_grazed_obstacle_is_reached(y_m: float) -> None:
    # The straight path runs 0.005-0.025 m outside the circle grown by R_R (1.3 m): less than
    # the 0.03 m the layer keeps. With the yield's bare R_R the robot stayed in attraction and
    # the layer held it still there until the timeout; with target_yield_clear_m it avoids.
    circle = {"circle": {"x_m": 5.0, "y_m": 0.0, "radius_m": 1.0}}
    s = scenario([circle], start=(0.0, y_m, 0.0), target=(5.6, y_m))
    bare = run_one(dataclasses.replace(s, navigator=dataclasses.replace(
        s.navigator, target_yield_clear_m=0.0, plan_stuck_s=0.0)))  # (the plan would end it)
    assert bare.outcome == "timeout" and bare.metrics["min_clearance_m"] == pytest.approx(
        0.03, abs=0.005)
    result = run_one(s)
    assert result.outcome == "reached" and result.metrics["interventions"] == 0
    assert result.metrics["min_clearance_m"] > 0.1


def test_a_target_at_the_start_is_reached_at_tick_0() -> None:
    s = scenario([], start=(3.0, 0.0, 0.0), target=(3.0, 0.0))
    result = run_one(s)
    assert result.outcome == "reached" and result.metrics["ticks"] == 0


def test_a_car_never_commands_a_turn_tighter_than_its_radius() -> None:
    s = load_scenario("default")
    car = dataclasses.replace(
        s, robot=RobotParams(kind="ackermann", r_min_m=0.9, accel_max_m_s2=1.0,
                             decel_max_m_s2=1.0),
        navigator=dataclasses.replace(s.navigator, vehicle_kind="ackermann", r_min_m=0.9,
                                      accel_max_m_s2=1.0, decel_max_m_s2=1.0))
    result = run_one(car)
    tr = result.trace
    assert tr is not None
    v, w = np.array(tr["v"]), np.array(tr["w"])
    assert np.all(np.abs(w) <= np.abs(v) / 0.9 + 1e-12)
    assert result.outcome != "collision" and min(tr["clearance_m"]) > 0.0


@pytest.mark.parametrize("offset", [(0.0, 0.5), (0.3, 0.6), (0.2, -0.5), (-0.3, 0.5)])
def test_a_car_reaches_a_target_inside_its_turning_circle(offset: tuple[float, float]) -> None:
    # The target 0.5-0.67 m to the side: inside the 0.9 m turning circle on its side (0.3-0.4
    # m from its centre, < 0.9 - R_T). Eq 9 asks for a turn in place; without the approach
    # the vehicle's limits flipped forward/reverse every tick and it never got there.
    s = scenario([], start=(3.0, 0.0, 0.0), target=(3.0 + offset[0], offset[1]),
                 robot={"kind": "ackermann", "r_min_m": 0.9}, timeout_s=60.0)
    bare = run_one(dataclasses.replace(
        s, navigator=dataclasses.replace(s.navigator, car_approach=False, gear_dwell_s=0.0)))
    assert bare.outcome == "timeout" and bare.trace is not None
    assert np.count_nonzero(np.diff(np.sign(bare.trace["v"]))) > 500
    result = run_one(s)
    assert result.outcome == "reached" and result.trace is not None
    v, w = np.array(result.trace["v"]), np.array(result.trace["w"])
    assert np.all(np.abs(w) <= np.abs(v) / 0.9 + 1e-12)
    if offset[0] >= 0.0:  # ahead: back straight out of the circle, then one arc onto it
        assert np.count_nonzero(np.diff(np.sign(v))) == 1 and result.metrics["ticks"] < 60


def test_a_car_turning_by_a_wall_keeps_its_way_for_the_gear_dwell() -> None:
    # 0.5 m from a wall ahead, the target 4 m to the left: the car backs and fills. Without
    # the dwell the layer's cost (trading speed for turn rate) changed its way again one
    # tick after its first change; with it that comes a dwell (5 ticks) later at the
    # soonest, later ones sooner only where the way it keeps has no safe moving command or
    # the escape acts.
    wall = {"rectangle": {"x_m": 4.0, "y_m": 0.0, "length_m": 0.4, "width_m": 6.0,
                          "angle_rad": 0.0}}
    s = scenario([wall], start=(3.0, 0.0, 0.0), target=(3.0, 4.0),
                 robot={"kind": "ackermann", "r_min_m": 0.9})
    free = run_one(dataclasses.replace(
        s, navigator=dataclasses.replace(s.navigator, gear_dwell_s=0.0)))
    result = run_one(s)
    assert free.trace is not None and result.trace is not None
    assert result.outcome == "reached" and result.metrics["min_clearance_m"] > 0.05

    def changes(v: list[float]) -> np.ndarray:
        moving = np.array([x for x in v if abs(x) > 0.02])
        return np.nonzero(np.diff(np.sign(moving)))[0]

    held, loose = changes(result.trace["v"]), changes(free.trace["v"])
    assert len(held) < len(loose) and result.metrics["I_v"] < free.metrics["I_v"]
    assert np.diff(held)[0] >= 5 and np.diff(loose)[0] == 1


def test_noaf_in_clutter_does_not_chatter() -> None:
    from lcnav_core.scenario import GeneratorParams, random_scenario

    params = NavigatorParams(adaptive=False, safety=False)
    for seed in range(3):
        s = random_scenario(np.random.default_rng([7, seed]), GeneratorParams(obstacles=25),
                            params)
        result = run_one(s, adaptive=False, safety=False)
        assert result.metrics["max_obstacle_switches_1s"] <= 2
        assert result.outcome != "collision"


def test_the_paper_method_is_unchanged_by_the_layer_s_code() -> None:
    """method = paper reproduces the printed method: no filter, no groups, no dwell (the
    default scenario's run is that of the navigator before the safety layer existed)."""
    s = load_scenario("default")
    paper = dataclasses.replace(s, navigator=dataclasses.replace(s.navigator, method="paper"))
    result = run_one(paper)
    tr = result.trace
    assert tr is not None
    assert tr["v"] == tr["v_unfiltered"] and set(tr["filter_code"]) == {0}
    assert result.outcome == "reached"
    assert result.metrics["time_to_target_s"] == pytest.approx(28.75)


def test_navigator_filter_reports_what_it_did() -> None:
    params = NavigatorParams()
    obs = Obstacles(np.array([[[1.0, 0.0, 0.5, 0.5, 0.0]]]), np.ones((1, 1), bool),
                    np.array([[0]]))
    # Inside the EI, heading straight in at speed: the method would go on at 1 m/s.
    state = dataclasses.replace(NavigatorState.initial(1, v0_m_s=1.0), started=np.ones(1, bool))
    cmd, _, tr = navigator_step(state, np.array([[0.1, 0.0, 0.0]]), obs,
                                np.array([[12.0, 0.0, 0.2]]), params)
    assert tr.filter_code[0] == FILTER_ELLIPSE
    assert cmd[0, 0] < tr.v_unfiltered[0]
    assert tr.h_min_m[0] == pytest.approx(0.4 - 0.33 - 0.0, abs=1e-9) or tr.h_min_m[0] > 0.0
