"""The world tick's compiled kernels (lcnav_core/world_kernels.py): hand-derived values, and
the same numbers bit for bit as the numpy forms in lcnav_core.geometry / world on random
scenes (what keeps `lcnav sim`, `lcnav bench` and the stack's results unchanged)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lcnav_core import metrics as metrics_mod
from lcnav_core import world_kernels as wk
from lcnav_core.geometry import (
    point_ellipse_distance,
    point_polygon_distance,
    ray_ellipse,
    ray_polygon,
    rectangle_vertices,
)
from lcnav_core.scenario import load_scenario
from lcnav_core.world import (
    RobotParams,
    Shapes,
    cast_rays,
    limit_command,
    signed_clearance,
    unicycle_step,
)
from lcnav_core.world_tick import build_world, integrate, observe, outcome_of


def one_row(ellipses: list[list[float]], polygons: list[np.ndarray]) -> Shapes:
    e = np.array(ellipses or [[0, 0, 1, 1, 0]], dtype=np.float64)[None]
    ev = np.array([[bool(ellipses)] * e.shape[1]])
    poly = np.array(polygons, dtype=np.float64)[None] if polygons else np.zeros((1, 0, 4, 2))
    return Shapes(e, ev, np.zeros(ev.shape, dtype=np.int64), poly,
                  np.ones(poly.shape[:2], dtype=bool), np.zeros(poly.shape[:2], dtype=np.int64))


def random_scene(seed: int, batch: int = 40) -> tuple[Shapes, np.ndarray]:
    """A batch of random worlds (ellipses from circles to 20:1, polygons with repeated last
    vertices as padding, some shapes invalid) and a pose per row, often inside a shape."""
    rng = np.random.default_rng(seed)
    m, p, v = int(rng.integers(1, 7)), int(rng.integers(0, 4)), int(rng.integers(3, 7))
    e = np.empty((batch, m, 5))
    e[..., :2] = rng.uniform(-5, 5, (batch, m, 2))
    e[..., 2] = rng.uniform(0.05, 3, (batch, m))
    e[..., 3] = e[..., 2] * np.where(rng.random((batch, m)) < 0.3, 1.0,
                                     rng.uniform(0.05, 1, (batch, m)))
    e[..., 4] = rng.uniform(-4, 4, (batch, m))
    poly = rng.uniform(-5, 5, (batch, p, 1, 2)) + rng.uniform(-2, 2, (batch, p, v, 2))
    if p and v > 3:
        poly[:, :, -1] = poly[:, :, -2]  # padding, as build_world pads short polygons
    pose = np.column_stack([rng.uniform(-6, 6, (batch, 2)), rng.uniform(-4, 4, batch)])
    pose[::4, :2] = e[::4, 0, :2] + rng.uniform(-0.5, 0.5, (len(pose[::4]), 2))
    return Shapes(e, rng.random((batch, m)) < 0.85, np.zeros((batch, m), dtype=np.int64), poly,
                  rng.random((batch, p)) < 0.8, np.zeros((batch, p), dtype=np.int64)), pose


# --- hand-derived values --------------------------------------------------------------------


def test_a_ray_hits_a_circle_at_its_near_side_and_leaves_it_from_inside() -> None:
    world = one_row([[5.0, 0.0, 1.0, 1.0, 0.0]], [])
    angles = np.array([0.0, math.pi / 2, math.pi])
    r = cast_rays(np.array([[0.0, 0.0, 0.0]]), angles, world)[0]
    assert r[0] == 4.0  # 5 - 1 straight ahead
    assert r[1] == math.inf and r[2] == math.inf  # left and behind: nothing
    inside = cast_rays(np.array([[5.0, 0.0, math.pi / 2]]), np.array([0.0]), world)[0]
    assert inside[0] == 1.0  # from the centre, out through the radius


def test_a_ray_hits_a_tilted_ellipse_and_a_square_where_drawn() -> None:
    # An ellipse A = 2, B = 1 tilted 90 degrees: its major axis along y, so a ray along +x
    # from (-5, 0) meets its minor side at x = -1, at distance 4.
    world = one_row([[0.0, 0.0, 2.0, 1.0, math.pi / 2]], [])
    r = cast_rays(np.array([[-5.0, 0.0, 0.0]]), np.array([0.0]), world)[0]
    assert math.isclose(r[0], 4.0, rel_tol=1e-12)
    square = one_row([], [rectangle_vertices(3.0, 0.0, 2.0, 2.0, 0.0)])
    r = cast_rays(np.array([[0.0, 0.0, 0.0]]), np.array([0.0, math.pi / 2]), square)[0]
    assert math.isclose(r[0], 2.0, rel_tol=1e-12) and r[1] == math.inf


def test_clearance_of_a_disc_to_a_circle_an_ellipse_and_from_inside_a_square() -> None:
    robot = RobotParams(radius_m=0.3)
    circle = one_row([[2.0, 0.0, 0.5, 0.5, 0.0]], [])
    assert math.isclose(signed_clearance(np.array([[0.0, 0.0, 0.0]]), circle, robot)[0], 1.2,
                        rel_tol=1e-12)
    # Nearest point of an axis-aligned ellipse A = 3, B = 1 seen from (0, 4): (0, 1), 3 away.
    ell = one_row([[0.0, 0.0, 3.0, 1.0, 0.0]], [])
    assert math.isclose(signed_clearance(np.array([[0.0, 4.0, 1.0]]), ell, robot)[0], 2.7,
                        rel_tol=1e-12)
    square = one_row([], [rectangle_vertices(0.0, 0.0, 2.0, 2.0, 0.0)])
    # At (0.5, 0) inside the 2 x 2 square: 0.5 from its right side, so -0.5 - 0.3.
    assert math.isclose(signed_clearance(np.array([[0.5, 0.0, 0.0]]), square, robot)[0], -0.8,
                        rel_tol=1e-12)


def test_the_plant_saturates_and_drives_the_arc() -> None:
    robot = RobotParams(v_max_m_s=1.0, w_max_rad_s=2.0)
    pose, actuated = integrate(np.array([[0.0, 0.0, 0.0]]), np.array([[3.0, 0.0]]),
                               np.zeros((1, 2)), robot, 0.5)
    assert actuated.tolist() == [[1.0, 0.0]]
    assert pose.tolist() == [[0.5, 0.0, 0.0]]
    # A quarter turn at v = 1, w = pi / 2 over 1 s: the arc of radius 2/pi ends at (r, r).
    pose, _ = integrate(np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, math.pi / 2]]),
                        np.zeros((1, 2)), RobotParams(w_max_rad_s=2.0), 1.0)
    r = 2 / math.pi
    np.testing.assert_allclose(pose[0], [r, r, math.pi / 2], atol=1e-12)


def test_the_packed_metric_columns_agree() -> None:
    names = ("I_V", "I_W", "PATH", "MIN_CLEARANCE", "LAST_V", "LAST_W", "LAST_X", "LAST_Y",
             "DV", "DW")
    for name in names:
        assert getattr(wk, f"_{name}") == getattr(metrics_mod, f"F_{name}")
    for name in ("VIOLATIONS", "TICKS", "INTERVENTIONS", "BRAKES", "FILTER_VIOLATIONS",
                 "MAX_SWITCHES", "EVENTS"):
        assert getattr(wk, f"_{name}") == getattr(metrics_mod, f"I_{name}")


# --- the compiled forms against the numpy ones, bit for bit ----------------------------------


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_clearance_equals_the_exact_nearest_distance(seed: int) -> None:
    shapes, pose = random_scene(seed)
    robot = RobotParams(radius_m=0.3)
    p = pose[:, None, :2]
    de = np.where(shapes.ellipse_valid, point_ellipse_distance(p, shapes.ellipses), np.inf)
    ref = np.min(de, axis=1)
    if shapes.polygons.shape[1]:
        dp = np.where(shapes.polygon_valid, point_polygon_distance(p, shapes.polygons), np.inf)
        ref = np.minimum(ref, np.min(dp, axis=1))
    ref = ref - robot.radius_m
    got = signed_clearance(pose, shapes, robot)
    assert np.array_equal(got, ref)
    # With a running minimum: exact where it can lower it, else a bound above it.
    below = np.random.default_rng(seed).uniform(0, 3, pose.shape[0])
    bounded = signed_clearance(pose, shapes, robot, below)
    exact = bounded == ref
    # (a bound |p - c| - A can exceed the exact distance by rounding: a few ulps)
    assert np.all(exact | ((bounded > below) & (bounded <= ref + 1e-12)))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_rays_equal_the_numpy_ray_casts(seed: int) -> None:
    shapes, pose = random_scene(seed, batch=8)
    angles = np.linspace(-math.pi, math.pi, 33)[:-1]
    a = pose[:, 2:3] + angles
    dirs = np.stack([np.cos(a), np.sin(a)], axis=-1)[:, :, None, :]
    origin = pose[:, None, None, :2]
    ref = np.min(np.where(shapes.ellipse_valid[:, None, :],
                          ray_ellipse(origin, dirs, shapes.ellipses[:, None]), np.inf), axis=2)
    if shapes.polygons.shape[1]:
        rp = ray_polygon(origin, dirs, shapes.polygons[:, None])
        ref = np.minimum(ref, np.min(np.where(shapes.polygon_valid[:, None, :], rp, np.inf),
                                     axis=2))
    assert np.array_equal(cast_rays(pose, angles, shapes), ref)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["unicycle", "limits", "ackermann"]))
def test_the_compiled_plant_equals_limit_command_then_unicycle_step(seed: int,
                                                                    kind: str) -> None:
    rng = np.random.default_rng(seed)
    robot = {"unicycle": RobotParams(),
             "limits": RobotParams(accel_max_m_s2=1.0, decel_max_m_s2=2.5,
                                   alpha_max_rad_s2=3.0),
             "ackermann": RobotParams(kind="ackermann", r_min_m=0.9, accel_max_m_s2=0.5)}[kind]
    pose = np.column_stack([rng.uniform(-5, 5, (50, 2)), rng.uniform(-4, 4, 50)])
    command = rng.uniform(-2, 2, (50, 2))
    command[::5, 1] = 0.0  # straight: the sinc at 0
    previous = rng.uniform(-1.2, 1.2, (50, 2))
    previous[::7] = 0.0
    actuated = limit_command(command, previous, robot, 0.05)
    got_pose, got_actuated = integrate(pose, command, previous, robot, 0.05)
    assert np.array_equal(got_actuated, actuated)
    assert np.array_equal(got_pose, unicycle_step(pose, actuated, 0.05))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_observe_outcome_and_discovery_equal_their_numpy_definitions(seed: int) -> None:
    rng = np.random.default_rng(seed)
    world = build_world([load_scenario("default")] * 30)
    pose = np.column_stack([rng.uniform(0, 20, (30, 2)), rng.uniform(-3, 3, 30)])
    actuated = np.column_stack([np.where(rng.random(30) < 0.3, 0.0, 0.5), np.zeros(30)])
    discovered = rng.random(world.truth_valid.shape) < 0.2
    t = float(rng.choice([1.0, world.timeout_s]))
    obs = observe(world, pose, t, discovered, actuated)
    assert np.array_equal(obs.outcome, outcome_of(pose, obs.clearance_m, world.targets, t,
                                                  world.timeout_s, actuated[:, 0] == 0.0))
    d = point_ellipse_distance(pose[:, None, :2], world.truth0)
    ref = discovered | (world.truth_valid & (d <= world.sensor.range_max_m))
    assert np.array_equal(obs.discovered, ref)
