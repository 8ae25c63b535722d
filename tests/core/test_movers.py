"""Moving obstacles and the safety layer's look-ahead (lcnav_core.safety): constructed cases
run closed loop through the filter and the plant against a mover's true motion, the static
guarantee kept while the layer evades, and how a strike is counted."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from lcnav_core.families import FAMILIES, family_scenario
from lcnav_core.safety import FILTER_BRAKE, FILTER_MOVER, FILTER_NONE, FilterLimits, safety_filter
from lcnav_core.sim import COLLISION, REACHED, RUNNING, STRUCK, outcome_of, run_one
from lcnav_core.world import RobotParams, limit_command, unicycle_step


def limits(**kw: Any) -> FilterLimits:
    """The layer's constants as NavigatorParams' defaults give them (look-ahead on)."""
    base = dict(dt_s=0.05, radius_m=0.3, margin_m=0.03, gamma_1_s=4.0, w_weight=0.25,
                v_max_m_s=1.0, w_max_rad_s=2.0, curvature_max_1_m=math.inf, accel_max_m_s2=0.0,
                decel_max_m_s2=0.0, alpha_max_rad_s2=0.0, command_timeout_s=0.0,
                scan_range_m=1.0, mover_horizon_s=2.0, mover_clearance_m=0.1,
                mover_min_speed_m_s=0.1, mover_speed_error_m_s=0.1)
    base.update(kw)
    return FilterLimits(**base)  # type: ignore[arg-type]


def against_mover(centre: tuple[float, float], radius: float, velocity: tuple[float, float],
                  nominal: tuple[float, float], lim: FilterLimits, robot: RobotParams,
                  seconds: float = 12.0) -> dict[str, Any]:
    """The robot at the origin heading +x, commanded `nominal` every tick through the layer
    and the plant, and a circle moving at `velocity` from `centre` (known to the layer with
    its true velocity). Returns the smallest true clearance, whether the robot stood still
    (actuated speed 0) when it was smallest, the filter codes and the final pose."""
    pose, prev = np.zeros((1, 3)), np.zeros((1, 2))
    vel = np.array([[velocity]], dtype=float)
    closest, still, codes = math.inf, False, []
    for k in range(round(seconds / lim.dt_s)):
        t = k * lim.dt_s
        c = np.array(centre) + t * np.array(velocity)
        clearance = float(np.hypot(*(pose[0, :2] - c))) - radius - lim.radius_m
        if clearance < closest:
            closest, still = clearance, bool(prev[0, 0] == 0.0)
        if clearance <= 0.0:
            break
        ell = np.array([[[c[0], c[1], radius, radius, 0.0]]])
        out = safety_filter(pose, np.array([nominal], dtype=float), prev, ell,
                            np.ones((1, 1), bool), vel, lim)
        codes.append(int(out.code[0]))
        actuated = limit_command(out.command, prev, robot, lim.dt_s)
        np.testing.assert_allclose(actuated, out.command, atol=1e-12)  # within the limits
        pose, prev = unicycle_step(pose, actuated, lim.dt_s), actuated
    return {"closest": closest, "still": still, "codes": codes, "pose": pose[0]}


# A 0.4 m circle coming at 0.5 m/s square onto the side of a robot that stands still: no
# speed along the robot's heading changes its distance (n . e = 0), so a filter on the speed
# alone can only brake, and the mover runs into the stopped robot.
SIDE = ((0.0, -3.0), 0.4, (0.0, 0.5))


def test_a_mover_coming_at_a_stopped_robot_is_evaded() -> None:
    off = against_mover(*SIDE, nominal=(0.0, 0.0), lim=limits(mover_horizon_s=0.0),
                        robot=RobotParams())
    assert off["closest"] <= 0.0 and off["still"]  # speed only: struck where it stood
    on = against_mover(*SIDE, nominal=(0.0, 0.0), lim=limits(), robot=RobotParams())
    assert on["closest"] > 0.03  # out of the way with room to spare
    assert FILTER_MOVER in on["codes"] and FILTER_BRAKE not in on["codes"]
    # It moved along its heading (the only way a unicycle leaves the mover's line at once)
    # by at least the mover's radius plus its own.
    assert abs(on["pose"][0]) >= 0.4 + 0.3


def test_a_crosser_on_a_collision_course_is_avoided_by_the_layer() -> None:
    """Full speed along +x; a 0.4 m circle crossing at 0.5 m/s, on the spot x = 4 when the
    robot gets there (t = 4 s; robot and crosser centres meet there). The speed-only layer
    lets the crosser come to its 3 cm margin; the look-ahead keeps the clearance it seeks
    (0.1 m) and the robot goes on past the crossing."""
    crosser = ((4.0, -2.0), 0.4, (0.0, 0.5))
    off = against_mover(*crosser, nominal=(1.0, 0.0), lim=limits(mover_horizon_s=0.0),
                        robot=RobotParams())
    assert 0.0 < off["closest"] < 0.05
    on = against_mover(*crosser, nominal=(1.0, 0.0), lim=limits(), robot=RobotParams())
    assert on["closest"] >= 0.1
    assert on["pose"][0] > 6.0  # it went on past the crossing, it did not wait in it


def test_a_braking_car_like_robot_evades_within_its_limits() -> None:
    """The same stopped-robot case for a car-like robot (no turn on the spot, speed slewed
    at 1 m/s^2): every command stays within the plant's limits (asserted each tick), and it
    drives out of the mover's line."""
    lim = limits(curvature_max_1_m=1 / 0.9, accel_max_m_s2=1.0, decel_max_m_s2=1.0)
    robot = RobotParams(kind="ackermann", r_min_m=0.9, accel_max_m_s2=1.0, decel_max_m_s2=1.0)
    on = against_mover(*SIDE, nominal=(0.0, 0.0), lim=lim, robot=robot)
    assert on["closest"] > 0.0


def test_a_mover_going_away_changes_nothing() -> None:
    """A mover within the look-ahead's reach but moving away from the robot keeps only its
    barrier, which it does not bind: the nominal command goes through."""
    cmd = np.array([[0.8, 0.4]])
    out = safety_filter(np.zeros((1, 3)), cmd, np.zeros((1, 2)),
                        np.array([[[-2.0, 0.0, 0.4, 0.4, 0.0]]]), np.ones((1, 1), bool),
                        np.array([[[-0.5, 0.0]]]), limits())
    assert out.code[0] == FILTER_NONE
    np.testing.assert_array_equal(out.command, cmd)


@settings(max_examples=150, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-1.0, 1.0), st.floats(-2.0, 2.0),
       st.floats(0.02, 0.9), st.floats(-math.pi, math.pi), st.floats(0.2, 1.0),
       st.floats(-math.pi, math.pi), st.floats(0.0, 1.6), st.floats(-math.pi, math.pi),
       st.floats(0.1, 0.6), st.floats(0.2, 1.0), st.floats(0.0, 1.0))
def test_evading_keeps_every_static_barrier(th: float, v_nom: float, w_nom: float,
                                            gap_static: float, a_static: float, b_axis: float,
                                            tilt: float, gap_mover: float, a_mover: float,
                                            speed: float, r_mover: float,
                                            v_prev: float) -> None:
    """Whatever the layer does for a mover, the command keeps the static obstacle's barrier:
    the layer given only the static obstacle and that command as nominal passes it
    unchanged (it changes a command only when it breaks a barrier). Braking is exempt (no
    command keeps the barriers then)."""
    lim = limits()
    # Both drawn by their distance beyond their major semi-axis, so the robot (at the
    # origin) is outside each without filtering the draws.
    d_static = b_axis + 0.3 + gap_static
    static = (d_static * math.cos(a_static), d_static * math.sin(a_static), b_axis + 0.3,
              b_axis, tilt)
    d_mover = r_mover + 0.31 + gap_mover
    mover = (d_mover * math.cos(a_mover), d_mover * math.sin(a_mover), r_mover, r_mover, 0.0)
    to_robot = math.atan2(-mover[1], -mover[0])
    ells = np.array([[static, mover]])
    vel = np.array([[[0.0, 0.0], [speed * math.cos(to_robot), speed * math.sin(to_robot)]]])
    pose = np.array([[0.0, 0.0, th]])
    prev = np.array([[v_prev, 0.0]])
    out = safety_filter(pose, np.array([[v_nom, w_nom]]), prev, ells, np.ones((1, 2), bool),
                        vel, lim)
    assume(out.code[0] != FILTER_BRAKE)
    alone = safety_filter(pose, out.command, prev, ells[:, :1], np.ones((1, 1), bool),
                          vel[:, :1], lim)
    np.testing.assert_allclose(alone.command, out.command, atol=1e-9)


def test_a_strike_on_a_stopped_robot_is_counted_apart() -> None:
    """Contact while the robot's last actuated speed is 0 is STRUCK (something moved into
    a still disc), while moving it is COLLISION; reached and running are unchanged."""
    pose = np.array([[0.0, 0.0, 0.0]] * 4)
    clearance = np.array([-0.01, -0.01, 0.5, 0.5])
    targets = np.array([[5.0, 0.0, 0.2]] * 3 + [[0.1, 0.0, 0.2]])
    stopped = np.array([True, False, True, False])
    out = outcome_of(pose, clearance, targets, 1.0, 120.0, stopped)
    assert out.tolist() == [STRUCK, COLLISION, RUNNING, REACHED]


def test_a_movers_scene_struck_before_is_now_crossed() -> None:
    """The whole loop (world, truth perception, navigator, layer) on scene 1 of the
    `movers` family (seed 0): the navigator turns to pass a crosser behind while the crosser
    comes at it; with a speed-only layer (look-ahead off) the robot stops in the crosser's
    path and is struck there, counted as `struck_while_stopped`; with the look-ahead it
    reaches its target and is never touched."""
    s = family_scenario("movers", np.random.default_rng([0, 1, FAMILIES.index("movers")]))
    off = run_one(dataclasses.replace(s, navigator=dataclasses.replace(
        s.navigator, filter_mover_horizon_s=0.0)), record=False)
    assert off.outcome == "struck_while_stopped"
    on = run_one(s, record=False)
    assert on.outcome == "reached"
    assert on.metrics["min_clearance_m"] > 0.03
