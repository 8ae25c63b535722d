"""The world (SPEC §1): exact unicycle integration, saturation, collision and clearance,
ray-cast scans with seeded noise, obstacle motion, truth perception."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lcnav_core.geometry import point_ellipse_distance, rectangle_vertices
from lcnav_core.perception import discover
from lcnav_core.world import (
    Motion,
    RobotParams,
    SensorParams,
    Shapes,
    cast_rays,
    limit_command,
    moved_shapes,
    signed_clearance,
    take_scan,
    unicycle_step,
)


def shapes(ellipses: list[list[float]] | None = None,
           polygons: list[np.ndarray] | None = None) -> Shapes:
    e = np.array(ellipses or [[0, 0, 1, 1, 0]], dtype=np.float64)[None]
    ev = np.array([[bool(ellipses)] * e.shape[1]])
    poly = np.array(polygons, dtype=np.float64)[None] if polygons else np.zeros((1, 0, 3, 2))
    pv = np.ones(poly.shape[:2], dtype=bool)
    return Shapes(e, ev, np.arange(e.shape[1])[None], poly, pv,
                  100 + np.arange(poly.shape[1])[None])


@settings(max_examples=100)
@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi), st.floats(-1, 1),
       st.floats(-2, 2), st.floats(0.01, 0.5))
def test_unicycle_step_is_the_exact_arc(x: float, y: float, th: float, v: float, w: float,
                                        dt: float) -> None:
    """Against fine RK4 integration of eq 6 with the command held."""
    got = unicycle_step(np.array([[x, y, th]]), np.array([[v, w]]), dt)[0]
    n = 400
    h = dt / n
    s = np.array([x, y, th])

    def f(q: np.ndarray) -> np.ndarray:
        return np.array([v * math.cos(q[2]), v * math.sin(q[2]), w])

    for _ in range(n):
        k1 = f(s)
        k2 = f(s + 0.5 * h * k1)
        k3 = f(s + 0.5 * h * k2)
        k4 = f(s + h * k3)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(got[:2], s[:2], atol=1e-10)
    assert math.isclose(math.cos(got[2] - s[2]), 1.0, abs_tol=1e-12)
    assert -math.pi < got[2] <= math.pi


def test_unicycle_full_circle_and_continuity_at_zero_turn() -> None:
    # v = 1, w = 1 over 2 pi: back to the start.
    end = unicycle_step(np.array([[1.0, 2.0, 0.5]]), np.array([[1.0, 1.0]]), 2 * math.pi)[0]
    np.testing.assert_allclose(end, [1.0, 2.0, 0.5], atol=1e-12)
    a = unicycle_step(np.array([[0.0, 0.0, 0.3]]), np.array([[1.0, 1e-11 / 0.05]]), 0.05)
    b = unicycle_step(np.array([[0.0, 0.0, 0.3]]), np.array([[1.0, 1e-7 / 0.05]]), 0.05)
    np.testing.assert_allclose(a[0, :2], b[0, :2], atol=1e-8)


def test_limit_command_saturation_and_rate_limits() -> None:
    robot = RobotParams(v_max_m_s=1.0, w_max_rad_s=2.0)
    out = limit_command(np.array([[3.0, -5.0], [0.5, 1.0]]), np.zeros((2, 2)), robot, 0.05)
    np.testing.assert_array_equal(out, [[1.0, -2.0], [0.5, 1.0]])
    limited = RobotParams(accel_max_m_s2=2.0, alpha_max_rad_s2=10.0)
    out = limit_command(np.array([[1.0, -2.0]]), np.array([[0.5, 0.0]]), limited, 0.05)
    np.testing.assert_allclose(out, [[0.6, -0.5]])


def test_clearance_and_collision_are_exact() -> None:
    robot = RobotParams(radius_m=0.3)
    world = shapes([[0, 0, 2, 1, 0]], [rectangle_vertices(10, 0, 2, 1, 0)])
    poses = np.array([[0, 1.5, 0], [0, 1.3, 0], [0, 1.29, 0], [7.0, 0, 0], [9.5, 0, 1]], float)
    c = np.array([signed_clearance(p[None], world, robot)[0] for p in poses])
    # 0.5 above the minor vertex; touching; overlapping; 2 m left of the rectangle; inside.
    np.testing.assert_allclose(c, [0.2, 0.0, -0.01, 1.7, -0.3 - 0.5], atol=1e-12)
    assert [bool(v <= 0) for v in c[[0, 2, 3, 4]]] == [False, True, False, True]


@settings(max_examples=100)
@given(st.floats(-4, 4), st.floats(-4, 4), st.floats(0.3, 2.0), st.floats(0.2, 1.0),
       st.floats(-math.pi, math.pi))
def test_clearance_near_circles_and_ellipses_is_finite_and_exact(x: float, y: float, a: float,
                                                                 ratio: float,
                                                                 om: float) -> None:
    """The nearest-ellipse pruning never drops the nearest one (a circle, A = B, is the
    delicate case: its two bounds are equal)."""
    robot = RobotParams(radius_m=0.3)
    ells = [[1.0, 0.5, a, a, 0.0], [-2.0, 3.0, a, a * ratio, om]]
    world = shapes(ells)
    got = float(signed_clearance(np.array([[x, y, 0.0]]), world, robot)[0])
    exact = min(float(point_ellipse_distance(np.array([x, y]), np.array(e))) for e in ells)
    assert got == pytest.approx(exact - 0.3, abs=1e-9)


def test_cast_rays_analytic() -> None:
    world = shapes([[5, 0, 1, 0.5, 0]], [rectangle_vertices(0, 4, 2, 1, 0)])
    angles = np.array([0.0, math.pi / 2, math.pi, -math.pi / 2])
    r = cast_rays(np.array([[0.0, 0.0, 0.0]]), angles, world)[0]
    assert r[0] == pytest.approx(4.0)  # the ellipse's west vertex
    assert r[1] == pytest.approx(3.5)  # the rectangle's south edge
    assert math.isinf(r[2]) and math.isinf(r[3])
    # Heading rotates the beams: facing north, beam 0 hits the rectangle.
    r = cast_rays(np.array([[0.0, 0.0, math.pi / 2]]), angles, world)[0]
    assert r[0] == pytest.approx(3.5) and r[3] == pytest.approx(4.0)


def test_take_scan_noise_dropout_range_and_seed() -> None:
    world = shapes([[0, 0, 2, 2, 0]])  # the robot at the centre: every beam exits at 2 m
    sensor = SensorParams(beams=2000, sigma_m=0.05, dropout=0.2)
    pose = np.array([0.0, 0.0, 0.0])
    scan = take_scan(pose, 1.5, world, sensor, np.random.default_rng(7))
    again = take_scan(pose, 1.5, world, sensor, np.random.default_rng(7))
    np.testing.assert_array_equal(scan.ranges_m, again.ranges_m)
    np.testing.assert_array_equal(scan.hit, again.hit)
    assert scan.t_s == 1.5 and np.array_equal(scan.pose, pose)
    assert 0.15 < 1 - np.mean(scan.hit) < 0.25
    err = scan.ranges_m[scan.hit] - 2.0
    assert abs(np.mean(err)) < 0.01 and 0.04 < np.std(err) < 0.06
    np.testing.assert_array_equal(scan.ranges_m[~scan.hit], sensor.range_max_m)
    # Beyond the maximum range: no return.
    far = take_scan(pose, 0.0, shapes([[0, 0, 5, 5, 0]]), SensorParams(sigma_m=0.0),
                    np.random.default_rng(0))
    assert not np.any(far.hit)
    exact = take_scan(pose, 0.0, world, SensorParams(sigma_m=0.0), np.random.default_rng(0))
    np.testing.assert_allclose(exact.ranges_m, 2.0, atol=1e-12)


def test_motion_velocity_and_looped_waypoints() -> None:
    off, vel = Motion("velocity", (0.2, -0.1)).offset_and_velocity(10.0)
    np.testing.assert_allclose(off, [2.0, -1.0])
    np.testing.assert_allclose(vel, [0.2, -0.1])
    square = Motion("waypoints", waypoints=((0, 0), (1, 0), (1, 1), (0, 1)), speed_m_s=0.5)
    for t, expected_off, expected_vel in [(1.0, (0.5, 0), (0.5, 0)), (3.0, (1, 0.5), (0, 0.5)),
                                          (7.0, (0, 0.5), (0, -0.5)), (8.0, (0, 0), (0.5, 0))]:
        off, vel = square.offset_and_velocity(t)
        np.testing.assert_allclose(off, expected_off, atol=1e-12)
        np.testing.assert_allclose(vel, expected_vel, atol=1e-12)
    world = shapes([[0, 0, 1, 1, 0]], [rectangle_vertices(5, 5, 1, 1, 0)])
    motions = ((0, "ellipse", 0, Motion("velocity", (1.0, 0.0))),
               (0, "polygon", 0, Motion("velocity", (0.0, 2.0))))
    moved, vels = moved_shapes(world, motions, 2.0)
    np.testing.assert_allclose(moved.ellipses[0, 0, :2], [2.0, 0.0])
    np.testing.assert_allclose(moved.polygons[0, 0], world.polygons[0, 0] + [0.0, 4.0])
    np.testing.assert_allclose(vels[0], [1.0, 0.0])
    np.testing.assert_allclose(vels[100], [0.0, 2.0])
    np.testing.assert_array_equal(world.ellipses[0, 0, :2], [0.0, 0.0])  # not mutated


def test_truth_discovery_is_by_range_and_sticky() -> None:
    truth = np.array([[[5.0, 0.0, 1.0, 1.0, 0.0], [20.0, 0.0, 1.0, 1.0, 0.0]]])
    valid = np.ones((1, 2), dtype=bool)
    none = np.zeros((1, 2), dtype=bool)
    d = discover(np.array([[0.0, 0.0, 0.0]]), truth, valid, none, 4.0)
    np.testing.assert_array_equal(d, [[True, False]])  # 4 m from the boundary: just seen
    d2 = discover(np.array([[-0.01, 0.0, 0.0]]), truth, valid, none, 4.0)
    np.testing.assert_array_equal(d2, [[False, False]])
    kept = discover(np.array([[-30.0, 0.0, 0.0]]), truth, valid, d, 4.0)
    np.testing.assert_array_equal(kept, [[True, False]])
