"""Step 10's speed under lcnav: the start rule (full speed while turning toward the first
set-point) and the heading profile (no dip for a short heading error); eq 9 under the
printed method and with both off."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from lcnav_core.errors import LcnavInputError
from lcnav_core.navigator import NavigatorParams, NavigatorState, Obstacles, navigator_step

TARGET = np.array([[10.0, 0.0, 0.2]])
FREE = Obstacles.none(1)


def first_command(params: NavigatorParams, theta: float) -> tuple[float, float]:
    """The nominal (v, w) of the first tick at the origin facing `theta`, target 10 m east."""
    _, _, trace = navigator_step(NavigatorState.initial(1), np.array([[0.0, 0.0, theta]]),
                                 FREE, TARGET, params)
    return float(trace.v_nominal[0]), float(trace.w_nominal[0])


def eq9_speed(params: NavigatorParams, theta_e: float, d: float = 10.0) -> float:
    return params.v_max_m_s * math.exp(-params.k_v_m / d) * math.cos(theta_e)


@pytest.mark.parametrize("theta", [3.0, -2.0, 1.2])
def test_the_start_drives_at_full_speed_and_paper_keeps_eq9(theta: float) -> None:
    lcnav = NavigatorParams()
    full = lcnav.v_max_m_s * math.exp(-lcnav.k_v_m / 10.0)
    assert first_command(lcnav, theta)[0] == pytest.approx(full, abs=1e-12)
    # the printed method, and lcnav with the start rule off: eq 9's cos(theta_e) (theta_d = 0)
    # and a car, which starts by eq 9
    for params in (NavigatorParams(method="paper"), NavigatorParams(start_full_speed_rad=0.0),
                   NavigatorParams(vehicle_kind="ackermann", r_min_m=0.9)):
        assert first_command(params, theta)[0] == pytest.approx(eq9_speed(params, -theta),
                                                                abs=1e-12)
    # the turn rate is eq 9's either way
    assert first_command(lcnav, theta)[1] == pytest.approx(
        first_command(NavigatorParams(method="paper"), theta)[1], abs=1e-12)


def test_the_start_rule_ends_once_the_heading_is_within_its_angle() -> None:
    """Stepped by hand along the commanded turn (standing still): full speed until
    |theta_e| <= start_full_speed_rad, eq 9 from then on, also when the error grows again."""
    params = NavigatorParams()
    state, theta = NavigatorState.initial(1), 2.5
    seen_start = seen_eq9 = False
    for _ in range(200):
        command, state, trace = navigator_step(state, np.array([[0.0, 0.0, theta]]), FREE,
                                               TARGET, params)
        theta_e = float(trace.theta_e[0])
        d_speed = params.v_max_m_s * math.exp(-params.k_v_m / 10.0)
        if state.under_way[0]:
            assert abs(theta_e) <= params.start_full_speed_rad or seen_eq9
            assert trace.v_nominal[0] == pytest.approx(eq9_speed(params, theta_e), abs=1e-12)
            seen_eq9 = True
        else:
            assert not seen_eq9
            assert trace.v_nominal[0] == pytest.approx(d_speed, abs=1e-12)
            seen_start = True
        theta += float(command[0, 1]) * params.dt_s
    assert seen_start and seen_eq9
    # a heading error that grows again later is slowed by eq 9 (the rule is the start's only)
    _, _, trace = navigator_step(state, np.array([[0.0, 0.0, 1.0]]), FREE, TARGET, params)
    assert trace.v_nominal[0] == pytest.approx(eq9_speed(params, -1.0), abs=1e-12)


def test_the_start_rule_ends_at_the_first_avoidance() -> None:
    obstacle = Obstacles(np.array([[[1.5, 0.0, 0.5, 0.5, 0.0]]]), np.ones((1, 1), bool),
                         np.zeros((1, 1), np.int64))
    params = NavigatorParams()
    _, state, trace = navigator_step(NavigatorState.initial(1), np.array([[0.0, 0.0, 2.0]]),
                                     obstacle, TARGET, params)
    assert state.under_way[0] and trace.controller[0] == 1
    assert trace.v_nominal[0] == pytest.approx(
        eq9_speed(params, float(trace.theta_e[0]), 1.5), abs=1e-12)


def test_heading_profile_hand_values() -> None:
    """speed_full_heading_rad f = pi/2, speed_floor s = 0: factor 1 up to pi/2; at 3 pi/4 the
    raised cosine is (1 + cos(pi (pi/4) / (pi/2))) / 2 = 1/2; at pi the floor 0."""
    params = NavigatorParams(speed_full_heading_rad=math.pi / 2, speed_floor=0.0,
                             start_full_speed_rad=0.0)
    full = params.v_max_m_s * math.exp(-params.k_v_m / 10.0)
    for theta, factor in ((0.3, 1.0), (-math.pi / 2, 1.0), (3 * math.pi / 4, 0.5),
                          (math.pi, 0.0)):
        assert first_command(params, theta)[0] == pytest.approx(full * factor, abs=1e-12)
    # the printed method ignores the profile
    paper = dataclasses.replace(params, method="paper")
    assert first_command(paper, 3 * math.pi / 4)[0] == pytest.approx(
        eq9_speed(paper, -3 * math.pi / 4), abs=1e-12)


@pytest.mark.parametrize("field, value", [("speed_full_heading_rad", -0.1),
                                          ("speed_full_heading_rad", 3.2),
                                          ("speed_floor", 1.5), ("start_full_speed_rad", -1.0)])
def test_bad_speed_profile_parameters_are_refused(field: str, value: float) -> None:
    with pytest.raises(LcnavInputError, match=field):
        NavigatorParams(**{field: value})
