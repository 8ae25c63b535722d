"""Placing a scenario around a vehicle: the rigid transform, and the rover's navigator limits.

Oracles: the start maps exactly onto the vehicle pose; what the robot sees from its start
(noise-free scan, clearance, discovery, moving obstacles at later times, the target in its body
frame) is the same before and after placement; a shape's boundary maps onto the placed
shape's boundary; limits against hand-computed values.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lcnav_core.errors import LcnavInputError
from lcnav_core.geometry import ellipse_level, wrap_angle
from lcnav_core.navigator import NavigatorParams
from lcnav_core.placement import (
    VehicleModel,
    navigator_for_vehicle,
    place_scenario,
    transform_between,
)
from lcnav_core.scenario import load_scenario, scenario_from_mapping, scenario_to_mapping
from lcnav_core.sim import build_world, observe
from lcnav_core.world import SensorParams, signed_clearance, take_scan

MOVING = scenario_from_mapping({
    "name": "moving", "robot": {"x_m": 1.0, "y_m": 2.0, "theta_rad": 0.4},
    "target": {"x_m": 9.0, "y_m": 8.0, "radius_m": 0.3},
    "sensor": {"beams": 90, "range_max_m": 6.0, "sigma_m": 0.0},
    "obstacles": [
        {"ellipse": {"x_m": 4.0, "y_m": 4.0, "a_m": 1.5, "b_m": 0.5, "omega_rad": 0.7}},
        {"circle": {"x_m": 3.0, "y_m": 1.0, "radius_m": 0.6},
         "motion": {"velocity_m_s": [0.2, 0.1]}},
        {"rectangle": {"x_m": 6.0, "y_m": 5.5, "length_m": 3.0, "width_m": 0.4,
                       "angle_rad": -0.5}},
        {"polygon": {"vertices": [[6, 1], [8, 1], [8, 1.3], [6.3, 1.3], [6.3, 3], [6, 3]]},
         "motion": {"waypoints": [[0, 0], [1, 0], [1, 1]], "speed_m_s": 0.3}},
    ],
})

poses = st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-math.pi, math.pi))


def _body(xy: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Points (N, 2) in the body frame of ``pose``."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = np.asarray(xy, dtype=np.float64) - np.asarray(pose[:2])
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


@settings(max_examples=40, deadline=None)
@given(start=poses, vehicle=poses)
def test_the_start_pose_maps_onto_the_vehicle_pose(start, vehicle) -> None:  # type: ignore[no-untyped-def]
    tf = transform_between(start, vehicle)
    x, y, th = tf.pose(start)
    assert x == pytest.approx(vehicle[0], abs=1e-9)
    assert y == pytest.approx(vehicle[1], abs=1e-9)
    assert float(wrap_angle(th - vehicle[2])) == pytest.approx(0.0, abs=1e-12)
    # Rigid: distances between points are kept.
    p = np.array([[0.0, 0.0], [3.0, -4.0], [start[0], start[1]]])
    q = tf.points(p)
    assert np.linalg.norm(q[1] - q[0]) == pytest.approx(5.0, abs=1e-9)


def test_identity_when_the_vehicle_is_at_the_start() -> None:
    placed = place_scenario(MOVING, MOVING.start)
    assert placed.target == pytest.approx(MOVING.target)
    for a, b in zip(placed.obstacles, MOVING.obstacles, strict=True):
        assert np.allclose(a.ellipse, b.ellipse, atol=1e-12)
        assert np.allclose(np.asarray(a.vertices or [[0, 0]]), np.asarray(b.vertices or [[0, 0]]))
        assert a.motion == b.motion


@settings(max_examples=15, deadline=None)
@given(vehicle=poses)
def test_the_vehicle_sees_what_the_simulated_robot_would(vehicle) -> None:  # type: ignore[no-untyped-def]
    placed = place_scenario(MOVING, vehicle)
    w0, w1 = build_world([MOVING]), build_world([placed])
    sensor = SensorParams(beams=90, range_max_m=6.0, sigma_m=0.0)
    p0 = np.array([MOVING.start])
    p1 = np.array([placed.start])
    assert placed.start[:2] == pytest.approx(vehicle[:2], abs=1e-9)
    assert float(wrap_angle(placed.start[2] - vehicle[2])) == pytest.approx(0.0, abs=1e-12)
    for t in (0.0, 3.7, 12.0):  # moving obstacles stay where the robot expects them
        s0, _, v0 = w0.at(t)
        s1, _, v1 = w1.at(t)
        scan0 = take_scan(p0[0], t, s0, sensor, np.random.default_rng(0))
        scan1 = take_scan(p1[0], t, s1, sensor, np.random.default_rng(0))
        np.testing.assert_allclose(scan1.ranges_m, scan0.ranges_m, atol=1e-7)
        assert np.array_equal(scan1.hit, scan0.hit)
        assert signed_clearance(p1, s1, placed.robot)[0] == pytest.approx(
            signed_clearance(p0, s0, MOVING.robot)[0], abs=1e-7)
        # Velocities are turned with the world: the same in the robot's body frame.
        rot = vehicle[2] - MOVING.start[2]
        c, s = math.cos(rot), math.sin(rot)
        np.testing.assert_allclose(v1[0], v0[0] @ np.array([[c, s], [-s, c]]), atol=1e-12)
    o0 = observe(w0, p0, 0.0, np.zeros(w0.truth_valid.shape, dtype=bool))
    o1 = observe(w1, p1, 0.0, np.zeros(w1.truth_valid.shape, dtype=bool))
    assert np.array_equal(o0.discovered, o1.discovered)
    # The target is where it was, seen from the robot.
    np.testing.assert_allclose(_body(np.array(placed.target[:2]), placed.start),
                               _body(np.array(MOVING.target[:2]), MOVING.start), atol=1e-9)
    assert placed.target[2] == MOVING.target[2]


def test_shapes_map_boundary_to_boundary_and_tilt_turns() -> None:
    vehicle = (10.0, -3.0, MOVING.start[2] + math.pi / 2)
    placed = place_scenario(MOVING, vehicle)
    tf = transform_between(MOVING.start, vehicle)
    for o, p in zip(MOVING.obstacles, placed.obstacles, strict=True):
        h, k, a, b, om = o.ellipse
        t = np.linspace(0, 2 * math.pi, 32, endpoint=False)
        c, s = math.cos(om), math.sin(om)
        boundary = np.stack([h + c * a * np.cos(t) - s * b * np.sin(t),
                             k + s * a * np.cos(t) + c * b * np.sin(t)], axis=-1)
        np.testing.assert_allclose(ellipse_level(tf.points(boundary), np.asarray(p.ellipse)),
                                   1.0, atol=1e-9)
        assert p.ellipse[2:4] == pytest.approx(o.ellipse[2:4])  # sizes are kept
        if o.vertices:
            np.testing.assert_allclose(np.asarray(p.vertices), tf.points(np.asarray(o.vertices)))
    # A quarter turn: the tilted ellipse's tilt moves by pi/2 (modulo pi).
    d = float(wrap_angle(2 * (placed.obstacles[0].ellipse[4] - MOVING.obstacles[0].ellipse[4])))
    assert d == pytest.approx(float(wrap_angle(2 * math.pi / 2)), abs=1e-12)
    assert placed.obstacles[1].motion.velocity_m_s == pytest.approx((-0.1, 0.2))


def test_the_placed_scenario_round_trips_through_yaml_form() -> None:
    placed = place_scenario(load_scenario("default"), (-7.0, 12.0, 2.5))
    again = scenario_from_mapping(scenario_to_mapping(placed), "placed")
    for a, b in zip(again.obstacles, placed.obstacles, strict=True):
        assert np.allclose(a.ellipse[:2], b.ellipse[:2], atol=1e-6)
    assert again.target == pytest.approx(placed.target)
    x0, y0, x1, y1 = placed.arena
    assert x0 <= -7.0 <= x1 and y0 <= 12.0 <= y1


def test_navigator_for_vehicle_lowers_limits_and_takes_the_vehicle_model() -> None:
    """w_max is what the vehicle turns at the navigator's top speed; nothing is raised."""
    car = VehicleModel(kind="ackermann", r_min_m=0.9, v_max_m_s=5.0,
                       w_max_rad_s=math.radians(120), lateral_accel_max_m_s2=0.6 * 9.80665,
                       accel_max_m_s2=1.0, decel_max_m_s2=0.8, alpha_max_rad_s2=2.0,
                       command_timeout_s=0.5)
    nav = navigator_for_vehicle(NavigatorParams(v_max_m_s=1.0, w_max_rad_s=2.0), car)
    assert (nav.v_max_m_s, nav.w_max_rad_s) == (1.0, pytest.approx(1.0 / 0.9))  # v / R binds
    assert (nav.vehicle_kind, nav.r_min_m, nav.decel_max_m_s2, nav.command_timeout_s) == (
        "ackermann", 0.9, 0.8, 0.5)
    skid = dataclasses.replace(car, kind="unicycle", r_min_m=0.0, v_max_m_s=2.0)
    nav = navigator_for_vehicle(NavigatorParams(v_max_m_s=3.0, w_max_rad_s=5.0), skid)
    assert (nav.v_max_m_s, nav.w_max_rad_s) == (2.0, pytest.approx(math.radians(120)))
    fast = dataclasses.replace(skid, v_max_m_s=4.0)
    nav = navigator_for_vehicle(NavigatorParams(v_max_m_s=4.0, w_max_rad_s=5.0), fast)
    assert nav.w_max_rad_s == pytest.approx(0.6 * 9.80665 / 4.0)  # lateral accel at top speed
    assert (nav.vehicle_kind, nav.r_min_m) == ("unicycle", 0.0)
    with pytest.raises(LcnavInputError, match="finite"):
        transform_between((0.0, 0.0, 0.0), (math.nan, 0.0, 0.0))
