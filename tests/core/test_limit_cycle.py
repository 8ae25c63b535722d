"""The elliptic limit-cycle field (SPEC §3.8-3.9): invariance, convergence, derivatives."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from lcnav_core.geometry import ellipse_level, to_principal, wrap_angle
from lcnav_core.limit_cycle import (
    desired_heading_and_rate,
    field,
    field_axis_rate,
    field_jacobian,
    planned_track,
)


@st.composite
def ellipses(draw: st.DrawFn) -> np.ndarray:
    a = draw(st.floats(0.3, 3.0))
    b = draw(st.floats(0.3, a))
    return np.array([draw(st.floats(-5, 5)), draw(st.floats(-5, 5)), a, b,
                     draw(st.floats(-math.pi, math.pi))])


def on_ellipse(e: np.ndarray, t: np.ndarray) -> np.ndarray:
    c, s = math.cos(e[4]), math.sin(e[4])
    x, y = e[2] * np.cos(t), e[3] * np.sin(t)
    return np.stack([e[0] + c * x - s * y, e[1] + s * x + c * y], axis=-1)


def outward_normal(p: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Gradient of the level (p-c)^T Q (p-c), in the world frame."""
    ps = to_principal(p, e)
    gs = np.stack([2 * ps[..., 0] / e[2] ** 2, 2 * ps[..., 1] / e[3] ** 2], axis=-1)
    c, s = math.cos(e[4]), math.sin(e[4])
    return np.stack([c * gs[..., 0] - s * gs[..., 1], s * gs[..., 0] + c * gs[..., 1]], -1)


@settings(max_examples=100)
@given(ellipses(), st.sampled_from([1.0, -1.0]), st.floats(0.2, 3.0))
def test_elliptic_field_is_tangent_on_the_ellipse(e: np.ndarray, m: float, mu: float) -> None:
    t = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    p = on_ellipse(e, t)
    f = field(p, e, m, mu)
    n = outward_normal(p, e)
    cos_angle = np.sum(f * n, -1) / (np.hypot(*f.T) * np.hypot(*n.T))
    assert np.max(np.abs(cos_angle)) < 1e-9
    # ... and it turns the way m says: clockwise (negative angular momentum) for m = +1.
    rel = p - e[:2]
    momentum = rel[:, 0] * f[:, 1] - rel[:, 1] * f[:, 0]
    assert np.all(np.sign(momentum) == -m)


def test_paper_form_is_not_tangent_when_a_differs_from_b() -> None:
    """Documents the deviation: the printed eqs 7-8 leave the ellipse at rate
    V' = 2 m x y (1/A^2 - 1/B^2) (principal frame) when A != B; for a circle both coincide."""
    e = np.array([1.0, -2.0, 2.0, 1.0, 0.4])
    t = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    p = on_ellipse(e, t)
    for m in (1.0, -1.0):
        f = field(p, e, m, form="paper")
        v_dot = np.sum(outward_normal(p, e) * f, -1)
        ps = to_principal(p, e)
        expected = 2 * m * ps[:, 0] * ps[:, 1] * (1 / e[2] ** 2 - 1 / e[3] ** 2)
        np.testing.assert_allclose(v_dot, expected, atol=1e-12)
        assert np.max(np.abs(v_dot)) > 0.5
    circle = np.array([1.0, -2.0, 1.5, 1.5, 0.4])
    pc = on_ellipse(circle, t)
    np.testing.assert_allclose(field(pc, circle, 1.0, form="paper"), field(pc, circle, 1.0),
                               atol=1e-12)


def integrate(p0: np.ndarray, e: np.ndarray, m: float, t_end: float = 30.0,
              h: float = 0.01) -> np.ndarray:
    """RK4 on the field itself (not the normalised one), returns the path (N, 2)."""
    p = p0.astype(float)
    out = [p]
    for _ in range(int(t_end / h)):
        k1 = field(p, e, m)
        k2 = field(p + 0.5 * h * k1, e, m)
        k3 = field(p + 0.5 * h * k2, e, m)
        k4 = field(p + h * k3, e, m)
        p = p + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(p)
    return np.array(out)


@pytest.mark.parametrize("m", [1.0, -1.0])
@pytest.mark.parametrize("start_scale", [0.2, 2.5])
def test_trajectories_converge_to_the_cycle_in_the_chosen_direction(m: float,
                                                                    start_scale: float) -> None:
    e = np.array([2.0, 1.0, 1.8, 0.7, 0.6])
    p0 = e[:2] + start_scale * np.array([0.6, 0.5])
    path = integrate(p0, e, m)
    level = ellipse_level(path, e)
    assert abs(float(level[-1]) - 1.0) < 1e-6
    # V - 1 keeps its sign and shrinks monotonically (V' = 2 mu g V), down to RK4's error.
    gap = level - 1.0
    big = np.abs(gap) > 1e-8
    assert np.all(np.sign(gap[big]) == np.sign(gap[0]))
    assert np.all(np.diff(np.abs(gap))[big[:-1]] <= 1e-12)
    rel = path - e[:2]
    angle = np.unwrap(np.arctan2(rel[:, 1], rel[:, 0]))
    # Clockwise (m = +1) means the polar angle decreases; several laps in 30 s.
    assert np.sign(angle[-1] - angle[0]) == -m
    assert abs(angle[-1] - angle[0]) > 4 * math.pi
    f = field(path[-500:], e, m)
    momentum = rel[-500:, 0] * f[:, 1] - rel[-500:, 1] * f[:, 0]
    assert np.all(np.sign(momentum) == -m)


def test_planned_track_follows_the_cycle() -> None:
    e = np.array([0.0, 0.0, 1.5, 0.8, -0.3])
    track = planned_track(np.array([3.0, 0.5]), e, 1.0, dt_s=0.05, duration_s=40.0)
    steps = np.hypot(*np.diff(track, axis=0).T)
    np.testing.assert_allclose(steps, 0.05, rtol=1e-3)
    assert abs(float(ellipse_level(track[-1], e)) - 1.0) < 1e-3


def finite_jacobian(p: np.ndarray, e: np.ndarray, m: float, mu: float, form: str,
                    h: float = 1e-6) -> np.ndarray:
    cols = []
    for j in range(2):
        dp = np.zeros(2)
        dp[j] = h
        cols.append((field(p + dp, e, m, mu, form) - field(p - dp, e, m, mu, form)) / (2 * h))
    return np.stack(cols, axis=-1)


@settings(max_examples=100)
@given(ellipses(), st.floats(-6, 6), st.floats(-6, 6), st.sampled_from([1.0, -1.0]),
       st.floats(0.2, 3.0), st.sampled_from(["elliptic", "paper"]))
def test_jacobian_matches_finite_differences(e: np.ndarray, x: float, y: float, m: float,
                                             mu: float, form: str) -> None:
    p = np.array([x, y])
    jac = field_jacobian(p, e, m, mu, form)
    fd = finite_jacobian(p, e, m, mu, form)
    np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-6 * (1 + np.max(np.abs(fd))))


@settings(max_examples=100)
@given(ellipses(), st.floats(-6, 6), st.floats(-6, 6), st.sampled_from([1.0, -1.0]),
       st.floats(0.0, 0.5), st.sampled_from(["elliptic", "paper"]))
def test_axis_rate_matches_finite_differences(e: np.ndarray, x: float, y: float, m: float,
                                              rate: float, form: str) -> None:
    p, h = np.array([x, y]), 1e-6
    grow = np.array([0, 0, rate * h, rate * h, 0])
    fd = (field(p, e + grow, m, 1.0, form) - field(p, e - grow, m, 1.0, form)) / (2 * h)
    got = field_axis_rate(p, e, rate, m, 1.0, form)
    np.testing.assert_allclose(got, fd, rtol=1e-5, atol=1e-6 * (1 + np.max(np.abs(fd))))


@settings(max_examples=150)
@given(ellipses(), st.floats(-6, 6), st.floats(-6, 6), st.floats(-math.pi, math.pi),
       st.floats(0.1, 1.0), st.sampled_from([1.0, -1.0]), st.floats(0.0, 0.3),
       st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.sampled_from(["elliptic", "paper"]))
def test_theta_d_dot_matches_finite_difference_along_a_motion(
        e: np.ndarray, x: float, y: float, heading: float, speed: float, m: float, rate: float,
        cvx: float, cvy: float, form: str) -> None:
    """theta_d(t) along p(t) = p + v t, with the ellipse's centre moving at c_v and its axes
    growing at `rate`: the analytic rate is its time derivative."""
    p = np.array([x, y])
    vel = speed * np.array([math.cos(heading), math.sin(heading)])
    cv = np.array([cvx, cvy])
    f0 = field(p, e, m, 1.0, form)
    assume(np.hypot(*f0) > 1e-2)  # away from the field's zero (the centre)

    def theta_d_at(t: float) -> float:
        et = e + np.array([cv[0] * t, cv[1] * t, rate * t, rate * t, 0.0])
        f = field(p + vel * t, et, m, 1.0, form)
        return math.atan2(f[1], f[0])

    h = 1e-6
    fd = float(wrap_angle(theta_d_at(h) - theta_d_at(-h))) / (2 * h)
    theta_d, rate_d = desired_heading_and_rate(p, vel, e, m, 1.0, rate, cv, form)
    assert float(theta_d) == pytest.approx(math.atan2(f0[1], f0[0]), abs=1e-12)
    assert float(rate_d) == pytest.approx(fd, rel=1e-4, abs=1e-5 * (1 + abs(fd)))
