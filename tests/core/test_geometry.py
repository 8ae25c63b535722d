"""Geometry against analytic values and dense sampling (SPEC §0, §1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from matplotlib.path import Path as MplPath

from lcnav_core.geometry import (
    disc_ellipse_overlap,
    ellipse_from_conic,
    ellipse_level,
    ellipse_quadratic,
    ellipse_to_conic,
    enclosing_ellipse,
    point_ellipse_distance,
    point_polygon_distance,
    ray_ellipse,
    ray_polygon,
    rectangle_vertices,
    segment_intersects_ellipse,
    wrap_angle,
)

coord = st.floats(-10.0, 10.0)
angle = st.floats(-10.0, 10.0)


@st.composite
def ellipses(draw: st.DrawFn, min_b: float = 0.2, max_a: float = 4.0) -> np.ndarray:
    a = draw(st.floats(min_b, max_a))
    b = draw(st.floats(min_b, a))
    return np.array([draw(st.floats(-5, 5)), draw(st.floats(-5, 5)), a, b, draw(angle)])


def boundary(e: np.ndarray, n: int = 200_000) -> np.ndarray:
    """n points (n, 2) on the ellipse boundary, from its parametric form (the oracle)."""
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    c, s = math.cos(e[4]), math.sin(e[4])
    x, y = e[2] * np.cos(t), e[3] * np.sin(t)
    return np.stack([e[0] + c * x - s * y, e[1] + s * x + c * y], axis=-1)


def angle_mod_pi_diff(a: float, b: float) -> float:
    d = (a - b) % math.pi
    return min(d, math.pi - d)


# -- angles and conversions -------------------------------------------------------------


@given(st.floats(-100.0, 100.0))
def test_wrap_angle_range_and_equivalence(a: float) -> None:
    w = float(wrap_angle(a))
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


def test_wrap_angle_minus_pi_is_pi() -> None:
    assert float(wrap_angle(-math.pi)) == math.pi
    assert float(wrap_angle(3 * math.pi)) == pytest.approx(math.pi)


@settings(max_examples=200)
@given(ellipses(min_b=0.05, max_a=10.0))
def test_conic_round_trip(e: np.ndarray) -> None:
    conic = ellipse_to_conic(e)
    back = ellipse_from_conic(e[:2], conic)
    assert back[0] == e[0] and back[1] == e[1]
    assert back[2] == pytest.approx(e[2], rel=1e-9)
    assert back[3] == pytest.approx(e[3], rel=1e-9)
    # Omega is meaningful (mod pi) only for a non-circle; the quadratic form always is.
    if e[2] - e[3] > 1e-3 * e[2]:
        assert angle_mod_pi_diff(back[4], e[4]) < 1e-6
    np.testing.assert_allclose(ellipse_quadratic(back), ellipse_quadratic(e),
                               rtol=1e-9, atol=1e-12 / e[3] ** 2)


def test_conic_coefficients_match_spec_formulas() -> None:
    a_, b_, om = 2.0, 0.5, 0.7
    conic = ellipse_to_conic(np.array([1.0, 2.0, a_, b_, om]))
    expected = [math.cos(om) ** 2 / a_**2 + math.sin(om) ** 2 / b_**2,
                math.sin(om) ** 2 / a_**2 + math.cos(om) ** 2 / b_**2,
                math.sin(2 * om) * (1 / a_**2 - 1 / b_**2)]
    np.testing.assert_allclose(conic, expected, rtol=1e-12)


def test_paper_naive_inversion_is_wrong_when_c_nonzero() -> None:
    """The paper's A = 1/sqrt(a), Omega = 0.5 atan(c/(b-a)) is off for tilted ellipses;
    the corrected inversion recovers the ellipse."""
    e = np.array([0.0, 0.0, 2.0, 1.0, 0.5])
    a, b, c = ellipse_to_conic(e)
    assert abs(c) > 0.1
    naive_a = 1.0 / math.sqrt(a)
    naive_b = 1.0 / math.sqrt(b)
    naive_omega = 0.5 * math.atan(c / (b - a))
    assert abs(naive_a - 2.0) > 0.3 and abs(naive_b - 1.0) > 0.05
    assert angle_mod_pi_diff(naive_omega, 0.5) > 0.1  # sign lost: it gives -0.5
    fixed = ellipse_from_conic(e[:2], np.array([a, b, c]))
    np.testing.assert_allclose(fixed[2:4], [2.0, 1.0], rtol=1e-12)
    assert angle_mod_pi_diff(fixed[4], 0.5) < 1e-12
    # With c = 0 (axis-aligned) the naive formulas are right, and both agree.
    a0, b0, c0 = ellipse_to_conic(np.array([0.0, 0.0, 2.0, 1.0, 0.0]))
    assert c0 == 0.0
    assert 1.0 / math.sqrt(a0) == pytest.approx(2.0)
    assert 1.0 / math.sqrt(b0) == pytest.approx(1.0)


# -- segment-ellipse intersection --------------------------------------------------------


@settings(max_examples=150)
@given(ellipses(), coord, coord, coord, coord)
def test_segment_intersection_matches_dense_sampling(e: np.ndarray, x0: float, y0: float,
                                                     x1: float, y1: float) -> None:
    t = np.linspace(0.0, 1.0, 20_001)[:, None]
    p0, p1 = np.array([x0, y0]), np.array([x1, y1])
    pts = p0 + t * (p1 - p0)
    level = float(np.min(ellipse_level(pts, e)))
    assume(abs(level - 1.0) > 1e-3)  # away from tangency, sampling decides
    assert bool(segment_intersects_ellipse(p0, p1, e)) == (level < 1.0)


def test_segment_intersection_cases() -> None:
    e = np.array([5.0, 0.0, 1.0, 0.5, 0.0])
    assert segment_intersects_ellipse(np.array([0.0, 0.0]), np.array([10.0, 0.0]), e)
    # Stops short of the ellipse: the infinite line would meet it, the segment does not.
    assert not segment_intersects_ellipse(np.array([0.0, 0.0]), np.array([3.9, 0.0]), e)
    # Starts inside.
    assert segment_intersects_ellipse(np.array([5.0, 0.1]), np.array([5.0, 9.0]), e)
    # Passes just above / just below the minor semi-axis.
    assert not segment_intersects_ellipse(np.array([0.0, 0.51]), np.array([10.0, 0.51]), e)
    assert segment_intersects_ellipse(np.array([0.0, 0.49]), np.array([10.0, 0.49]), e)


# -- ray casting against dense sampling --------------------------------------------------


def first_crossing(inside_fn, origin: np.ndarray, direction: np.ndarray,
                   s_max: float = 30.0, n: int = 300_001) -> float:
    """Distance to the first change of inside/outside status along the ray (sampled)."""
    s = np.linspace(0.0, s_max, n)
    inside = inside_fn(origin + s[:, None] * direction)
    change = np.nonzero(inside != inside[0])[0]
    return float(s[change[0]]) if change.size else math.inf


STEP = 30.0 / 300_000


@settings(max_examples=80, deadline=None)
@given(ellipses(), coord, coord, st.floats(-math.pi, math.pi))
def test_ray_ellipse_matches_dense_sampling(e: np.ndarray, x: float, y: float,
                                            heading: float) -> None:
    origin = np.array([x, y])
    d = np.array([math.cos(heading), math.sin(heading)])
    assume(abs(float(ellipse_level(origin, e)) - 1.0) > 1e-3)
    expected = first_crossing(lambda p: ellipse_level(p, e) <= 1.0, origin, d)
    got = float(ray_ellipse(origin, d, e))
    if math.isinf(expected):
        # A miss, or a graze too thin for the samples: then the chord is tiny.
        if math.isfinite(got):
            far = float(ray_ellipse(origin + (got + 1e-9) * d, d, e))
            assert far < 1e-3 or math.isinf(far)
    else:
        assert got == pytest.approx(expected, abs=2 * STEP)


def test_ray_circle_analytic() -> None:
    circle = np.array([3.0, 4.0, 1.0, 1.0, 0.0])
    o = np.zeros(2)
    d = np.array([0.6, 0.8])
    assert float(ray_ellipse(o, d, circle)) == pytest.approx(4.0, abs=1e-12)
    # From the centre: exit at the radius. Pointing away: a miss.
    assert float(ray_ellipse(circle[:2], d, circle)) == pytest.approx(1.0, abs=1e-12)
    assert math.isinf(float(ray_ellipse(o, -d, circle)))


def convex_inside(vertices: np.ndarray):
    """Half-plane test for a counter-clockwise convex polygon (an independent oracle)."""
    def inside(p: np.ndarray) -> np.ndarray:
        v0, v1 = vertices, np.roll(vertices, -1, axis=0)
        e = v1 - v0
        rel = p[:, None, :] - v0[None]
        cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
        return np.all(cross >= 0.0, axis=1)
    return inside


@settings(max_examples=60, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(0.3, 4.0), st.floats(0.1, 2.0), angle,
       coord, coord, st.floats(-math.pi, math.pi))
def test_ray_rectangle_matches_dense_sampling(cx: float, cy: float, length: float, width: float,
                                              tilt: float, x: float, y: float,
                                              heading: float) -> None:
    verts = rectangle_vertices(cx, cy, length, width, tilt)
    origin = np.array([x, y])
    d = np.array([math.cos(heading), math.sin(heading)])
    assume(abs(float(point_polygon_distance(origin, verts))) > 1e-3)
    expected = first_crossing(convex_inside(verts), origin, d)
    got = float(ray_polygon(origin, d, verts))
    if math.isinf(expected):
        assert math.isinf(got) or float(ray_polygon(origin + (got + 1e-9) * d, d, verts)) < 1e-3
    else:
        assert got == pytest.approx(expected, abs=2 * STEP)


L_SHAPE = np.array([[6.0, 12.0], [8.5, 12.0], [8.5, 12.3], [6.3, 12.3], [6.3, 14.5], [6.0, 14.5]])


@settings(max_examples=60, deadline=None)
@given(st.floats(3, 11), st.floats(9, 17), st.floats(-math.pi, math.pi))
def test_ray_concave_polygon_matches_dense_sampling(x: float, y: float, heading: float) -> None:
    """An L-shaped wall, against matplotlib's point-in-polygon (a second implementation)."""
    path = MplPath(L_SHAPE)
    origin = np.array([x, y])
    d = np.array([math.cos(heading), math.sin(heading)])
    assume(abs(float(point_polygon_distance(origin, L_SHAPE))) > 1e-3)
    expected = first_crossing(lambda p: path.contains_points(p), origin, d, s_max=15.0,
                              n=150_001)
    got = float(ray_polygon(origin, d, L_SHAPE))
    if math.isinf(expected):
        # No interior crossing: either a miss, or a ray that grazes the boundary (along an
        # edge or through a vertex), which touches the wall and counts as a hit there.
        assert math.isinf(got) or abs(
            float(point_polygon_distance(origin + got * d, L_SHAPE))) < 1e-9
    else:
        assert got == pytest.approx(expected, abs=2e-4)


def test_padded_polygon_is_unchanged() -> None:
    """Padding a polygon by repeating its last vertex (as the world does) changes nothing."""
    tri = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])
    padded = np.vstack([tri, tri[-1:], tri[-1:]])
    o, d = np.array([-1.0, 0.5]), np.array([1.0, 0.0])
    assert float(ray_polygon(o, d, padded)) == float(ray_polygon(o, d, tri)) == 1.0
    p = np.array([[0.5, 0.5], [3.0, 3.0]])
    np.testing.assert_allclose(point_polygon_distance(p, padded), point_polygon_distance(p, tri))


# -- point-ellipse distance and discs ------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(ellipses(), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(0.0, 3.0))
def test_point_ellipse_distance_matches_dense_sampling(e: np.ndarray, ux: float, uy: float,
                                                       scale: float) -> None:
    """Points inside and outside (scale < 1 and > 1 of the boundary, roughly)."""
    p = e[:2] + scale * np.array([ux * e[2], uy * e[2]])
    samples = boundary(e)
    expected = float(np.min(np.hypot(*(samples - p).T)))
    sign = -1.0 if float(ellipse_level(p, e)) < 1.0 else 1.0
    got = float(point_ellipse_distance(p, e))
    # Sampling with spacing h overestimates by at most ~h^2 / (8 r) + h / 2 near a vertex.
    h = 2 * math.pi * e[2] / samples.shape[0]
    assert got == pytest.approx(sign * expected, abs=h)
    assert abs(got) <= expected + 1e-12


def test_point_ellipse_distance_analytic() -> None:
    e = np.array([1.0, 2.0, 3.0, 1.0, 0.0])
    pts = np.array([[5.0, 2.0], [1.0, 4.0], [1.0, 2.0], [1.5, 2.0]])
    d = point_ellipse_distance(pts, e)
    # Outside on both axes; the centre is B from the boundary; on the major axis inside
    # near the centre the closest point is off-axis, still at distance < B.
    np.testing.assert_allclose(d[:3], [1.0, 1.0, -1.0], atol=1e-12)
    assert -1.0 < d[3] < 0.0


@settings(max_examples=60, deadline=None)
@given(ellipses(), coord, coord, st.floats(0.05, 1.0))
def test_disc_collision_matches_sampling(e: np.ndarray, x: float, y: float, r: float) -> None:
    p = np.array([x, y])
    samples = boundary(e, 50_000)
    gap = float(np.min(np.hypot(*(samples - p).T)))
    inside = float(ellipse_level(p, e)) <= 1.0
    assume(inside or abs(gap - r) > 2e-3)
    assert bool(disc_ellipse_overlap(p, r, e)) == (inside or gap <= r)


# -- enclosing ellipse ------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(0.5, 4.0), st.floats(0.1, 1.0),
       st.floats(-math.pi, math.pi))
def test_enclosing_ellipse_of_rectangle(cx: float, cy: float, length: float, ratio: float,
                                        tilt: float) -> None:
    width = ratio * length
    e = enclosing_ellipse(rectangle_vertices(cx, cy, length, width, tilt))
    np.testing.assert_allclose(e[:2], [cx, cy], atol=1e-6)
    assert e[2] == pytest.approx(length / math.sqrt(2), rel=1e-5)
    assert e[3] == pytest.approx(width / math.sqrt(2), rel=1e-5)
    if ratio < 0.95:
        assert angle_mod_pi_diff(e[4], tilt) < 1e-4
    # Every corner is inside (on) the ellipse.
    assert np.all(ellipse_level(rectangle_vertices(cx, cy, length, width, tilt), e)
                  <= 1.0 + 1e-9)
