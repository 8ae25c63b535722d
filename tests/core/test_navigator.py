"""The navigator (SPEC §3): direction rule and memory, switch events and the adaptive
function, the safety mode, the stability monitor, theta_d_dot along a motion."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from lcnav_core.geometry import wrap_angle
from lcnav_core.limit_cycle import desired_heading_and_rate
from lcnav_core.navigator import (
    ATTRACTION,
    AVOIDANCE,
    EVENT_CONTROLLER,
    EVENT_OBSTACLE,
    EVENT_TARGET,
    PHASE_ATTRACTIVE,
    PHASE_REPULSIVE,
    REACHED,
    NavigatorParams,
    NavigatorState,
    Obstacles,
    Trace,
    navigator_step,
    safety_horizon,
)
from lcnav_core.scenario import load_scenario
from lcnav_core.sim import run_one

P = NavigatorParams()
TARGET = (10.0, 0.0, 0.2)


def obstacles(*ellipses: Sequence[float], ids: Sequence[int] | None = None) -> Obstacles:
    if not ellipses:
        return Obstacles.none(1)
    e = np.array(ellipses, dtype=np.float64)[None]
    ids_arr = np.array([list(ids) if ids is not None else list(range(len(ellipses)))])
    return Obstacles(e, np.ones(e.shape[:2], dtype=bool), ids_arr.astype(np.int64))


def step(state: NavigatorState, pose: Sequence[float], obs: Obstacles,
         target: Sequence[float] = TARGET, params: NavigatorParams = P,
         ) -> tuple[np.ndarray, NavigatorState, Trace]:
    return navigator_step(state, np.array([pose], dtype=np.float64), obs,
                          np.array([target], dtype=np.float64), params)


CIRCLE = (5.0, 0.0, 1.0, 1.0, 0.0)


# -- direction rule and memory (SPEC §3.6) -----------------------------------------------


@pytest.mark.parametrize(("y", "direction"), [(0.3, 1), (0.0, 1), (-0.3, -1)])
def test_direction_rule_on_a_fresh_avoidance(y: float, direction: int) -> None:
    _, _, tr = step(NavigatorState.initial(1), (0.0, y, 0.0), obstacles(CIRCLE))
    assert tr.controller[0] == AVOIDANCE
    assert tr.direction[0] == direction


@settings(max_examples=100)
@given(st.floats(-8, 5), st.floats(-8, 5), st.floats(0.3, 2.0), st.floats(0.2, 1.0),
       st.floats(-math.pi, math.pi), st.floats(0.0, 1.0), st.floats(-math.pi, math.pi))
def test_direction_is_clockwise_iff_robot_left_of_obstacle_target_line(
        cx: float, cy: float, a: float, ratio: float, om: float, dist: float,
        bearing: float) -> None:
    ellipse = (cx, cy, a, a * ratio, om)
    target = (9.0, 9.0, 0.2)
    # The robot within twice the EI's size of the obstacle, on any side of it.
    reach = 2.0 * (a + P.influence_m)
    x, y = cx + dist * reach * math.cos(bearing), cy + dist * reach * math.sin(bearing)
    _, _, tr = step(NavigatorState.initial(1), (x, y, 0.0), obstacles(ellipse), target)
    assume(tr.controller[0] == AVOIDANCE)
    # y_O >= 0: the robot is on the left of the directed line obstacle -> target.
    cross = (target[0] - cx) * (y - cy) - (target[1] - cy) * (x - cx)
    assume(abs(cross) > 1e-9)
    assert tr.direction[0] == (1 if cross > 0 else -1)


def test_direction_memory_kept_through_obstacle_change_and_dropped_after() -> None:
    """SPEC §3.4 and §3.6 as printed (method paper: the obstacle is re-chosen every tick;
    lcnav would hold the first one for switch_dwell_s, see test_dwell_holds_the_choice)."""
    _direction_memory(dataclasses.replace(P, method="paper"))


def test_dwell_holds_the_choice() -> None:
    """lcnav keeps the avoided obstacle for switch_dwell_s (10 ticks) before a closer one
    may take over; the switch then fires its event. (Both on the way: the plan trigger,
    off here, would plan round them instead, lcnav_core.plan.engage_rows.)"""
    cycles = dataclasses.replace(P, plan_blocked_count=0)
    state = NavigatorState.initial(1)
    _, state, tr = step(state, (0.0, 0.3, 0.0), obstacles(CIRCLE), params=cycles)
    other = (2.0, 0.5, 0.5, 0.5, 0.0)
    for k in range(1, 13):
        _, state, tr = step(state, (0.0, 0.3, 0.0), obstacles(CIRCLE, other, ids=(0, 7)),
                            params=cycles)
        if k <= 10:
            assert tr.avoided_id[0] == 0 and not tr.events[0] & EVENT_OBSTACLE, k
        else:
            assert tr.avoided_id[0] == 7 and tr.events[0] & EVENT_OBSTACLE, k
            break


def _direction_memory(params: NavigatorParams) -> None:
    def step_p(*args: Any) -> tuple[np.ndarray, NavigatorState, Trace]:
        return step(*args, params=params)

    state = NavigatorState.initial(1)
    _, state, tr = step_p(state, (0.0, 0.3, 0.0), obstacles(CIRCLE))
    assert (tr.controller[0], tr.direction[0], tr.avoided_id[0]) == (AVOIDANCE, 1, 0)
    # The robot crosses to the other side: a fresh rule would say -1; the memory keeps +1.
    _, state, tr = step_p(state, (0.0, -0.3, 0.0), obstacles(CIRCLE))
    assert tr.direction[0] == 1
    # A closer obstacle (id 7) becomes the avoided one; fresh it would be -1 too.
    other = (2.0, 0.5, 0.5, 0.5, 0.0)
    _, _, fresh = step_p(NavigatorState.initial(1), (0.0, -0.3, 0.0),
                                 obstacles(CIRCLE, other, ids=(0, 7)))
    assert (fresh.avoided_id[0], fresh.direction[0]) == (7, -1)
    _, state, tr = step_p(state, (0.0, -0.3, 0.0), obstacles(CIRCLE, other, ids=(0, 7)))
    assert tr.avoided_id[0] == 7
    assert tr.direction[0] == 1
    assert tr.events[0] & EVENT_OBSTACLE
    # Avoidance ends (nothing on the way): the memory is dropped ...
    _, state, tr = step_p(state, (0.0, -0.3, 0.0), obstacles())
    assert (tr.controller[0], tr.direction[0]) == (ATTRACTION, 0)
    assert tr.events[0] & EVENT_CONTROLLER
    # ... so the next avoidance takes the rule afresh.
    _, state, tr = step_p(state, (0.0, -0.3, 0.0), obstacles(CIRCLE))
    assert (tr.controller[0], tr.direction[0]) == (AVOIDANCE, -1)


def test_phases_attractive_then_repulsive_with_growing_axes() -> None:
    state = NavigatorState.initial(1)
    _, state, tr = step(state, (3.0, 0.5, 0.0), obstacles(CIRCLE))
    assert tr.phase[0] == PHASE_ATTRACTIVE
    ei = P.robot_radius_m + P.margin_m
    np.testing.assert_allclose(tr.cycle_axes[0], [1 + ei - P.xi_m] * 2)
    axes = []
    for x in (5.1, 5.15, 5.2):  # x_O > 0 (past the centre toward the target), still in EI
        _, state, tr = step(state, (x, 1.0, 0.0), obstacles(CIRCLE))
        assert tr.phase[0] == PHASE_REPULSIVE
        axes.append(tr.cycle_axes[0, 0])
    np.testing.assert_allclose(np.diff(axes), P.xi_rep_m_s * P.dt_s, rtol=1e-9)


def test_target_reached_stops() -> None:
    cmd, _, tr = step(NavigatorState.initial(1), (9.9, 0.0, 1.0), obstacles(CIRCLE))
    assert tr.controller[0] == REACHED
    np.testing.assert_array_equal(cmd, [[0.0, 0.0]])


# -- the adaptive function (SPEC §3.11-3.12) ----------------------------------------------


def target_jump_sequence(params: NavigatorParams, ticks: int) -> list[Trace]:
    """A robot held at the origin heading +x toward (10, 0); on tick 1 the target jumps to
    (0, 10): a target-change event; then nothing changes."""
    state = NavigatorState.initial(1)
    pose = (0.0, 0.0, 0.0)
    traces = []
    _, state, tr = step(state, pose, obstacles(), (10.0, 0.0, 0.2), params)
    traces.append(tr)
    for _ in range(ticks):
        _, state, tr = step(state, pose, obstacles(), (0.0, 10.0, 0.2), params)
        traces.append(tr)
    return traces


@pytest.mark.parametrize("t_max", [3.0, 1.0])
def test_adaptive_function_continuity_and_decay_with_constant_t(t_max: float) -> None:
    params = dataclasses.replace(P, safety=False, t_max_s=t_max)
    n = round(t_max / params.dt_s)
    traces = target_jump_sequence(params, n + 5)
    before, event = traces[0], traces[1]
    assert before.events[0] == 0 and event.events[0] == EVENT_TARGET
    for u in ("v", "w"):
        g = np.array([getattr(t, f"g_{u}")[0] for t in traces[1:]])
        applied_before = getattr(before, u)[0]
        amp = applied_before - getattr(event, f"{u}_nominal")[0]
        assert abs(amp) > 0.5
        # Continuity: the applied command does not jump at the event.
        assert getattr(event, f"{u}_nominal")[0] + g[0] == pytest.approx(applied_before,
                                                                        abs=1e-12)
        # G(t) = A exp(B (t - t0)), B = ln(eps/|A|)/T ...
        k = np.arange(n + 1)
        expected = amp * np.exp(np.log(params.eps / abs(amp)) * k * params.dt_s / t_max)
        np.testing.assert_allclose(g[: n + 1], expected, rtol=1e-9)
        # ... so |G(t0 + T)| = eps, and afterwards G = 0.
        assert abs(g[n]) == pytest.approx(params.eps, rel=1e-9)
        np.testing.assert_array_equal(g[n + 1:], 0.0)
    # The event tick is the only one: the first tick is not a switch.
    assert all(t.events[0] == 0 for t in traces[2:])


def test_no_event_no_g_and_adaptive_off_no_g() -> None:
    state = NavigatorState.initial(1, v0_m_s=0.7, w0_rad_s=1.5)
    for k in range(40):
        _, state, tr = step(state, (0.05 * k, 0.0, 0.3), obstacles())
        assert tr.events[0] == 0
        assert tr.g_v[0] == 0.0 and tr.g_w[0] == 0.0
    off = target_jump_sequence(dataclasses.replace(P, adaptive=False), 10)
    assert off[1].events[0] == EVENT_TARGET
    assert all(t.g_v[0] == 0.0 and t.g_w[0] == 0.0 for t in off)
    np.testing.assert_allclose(off[1].w, off[1].w_nominal.clip(-P.w_max_rad_s, P.w_max_rad_s))


@pytest.fixture(scope="module")
def default_runs() -> dict[str, dict[str, np.ndarray]]:
    # The limit cycles' switches: the plan engaged by the blocked way (its obstacles two on
    # the way) would leave three events in the run; only the walls' plan, as before, here.
    scenario = load_scenario("default")
    scenario = dataclasses.replace(scenario, navigator=dataclasses.replace(
        scenario.navigator, plan_blocked_count=0, plan_stuck_s=0.0))
    runs = {}
    for name, kwargs in {"af": {"safety": False}, "af+sm": {}, "noaf": {"adaptive": False}}.items():
        result = run_one(scenario, **kwargs)
        assert result.outcome == "reached"
        assert result.trace is not None
        runs[name] = {k: np.array(v) for k, v in result.trace.items()}
        runs[name]["_violations"] = np.array(result.metrics["stability_violations"])
    return runs


def test_every_switch_in_a_closed_loop_run_is_continuous(default_runs) -> None:
    for name in ("af", "af+sm"):
        tr = default_runs[name]
        events = np.nonzero(tr["events"][1:])[0] + 1
        assert events.size >= 5
        for k in events:
            for u in ("v", "w"):
                prev, nom, g = tr[u][k - 1], tr[f"{u}_nominal"][k], tr[f"g_{u}"][k]
                if abs(prev - nom) > P.eps:
                    assert nom + g == pytest.approx(prev, abs=1e-12)
                    assert tr[u][k] == pytest.approx(prev, abs=1e-12)  # |prev| is within limits
                else:
                    assert g == 0.0


def test_decay_in_a_closed_loop_run(default_runs) -> None:
    """Constant T: every event not followed by another within T ends with |G| = eps at T,
    then 0. Safety mode: |G| never grows between events."""
    tr = default_runs["af"]
    n = round(P.t_max_s / P.dt_s)
    events = np.nonzero(tr["events"])[0]
    checked = 0
    for k in events:
        later = events[events > k]
        if (later.size and later[0] <= k + n + 1) or k + n + 1 >= len(tr["events"]):
            continue
        for u in ("v", "w"):
            amp = abs(tr[u][k - 1] - tr[f"{u}_nominal"][k])
            if amp > P.eps:
                assert abs(tr[f"g_{u}"][k + n]) == pytest.approx(P.eps, rel=1e-9)
                assert tr[f"g_{u}"][k + n + 1] == 0.0
                checked += 1
    assert checked >= 2
    sm = default_runs["af+sm"]
    quiet = sm["events"][1:] == 0
    for u in ("v", "w"):
        g = np.abs(sm[f"g_{u}"])
        assert np.all(g[1:][quiet] <= g[:-1][quiet] + 1e-15)
    assert np.any(sm["T_s"] < P.t_max_s)  # the safety mode did act on this run


def test_adaptive_off_closed_loop_has_no_g(default_runs) -> None:
    tr = default_runs["noaf"]
    assert np.count_nonzero(tr["events"]) > 0
    assert np.all(tr["g_v"] == 0.0) and np.all(tr["g_w"] == 0.0)


# -- the safety mode (SPEC §3.13) ----------------------------------------------------------


def test_safety_horizon_hand_values() -> None:
    # T_max = 3 s, p = 0.5, Margin = 0.3 m: T falls linearly from 3 s at delta = 0 to 0 at
    # delta = 0.15 m (clamped at eps), eps beyond.
    delta = np.array([-1.0, -1e-9, 0.0, 0.03, 0.075, 0.12, 0.15, 0.2, 5.0])
    expected = [3.0, 3.0, 3.0, 2.4, 1.5, 0.6, P.eps, P.eps, P.eps]
    np.testing.assert_allclose(safety_horizon(delta, P), expected, rtol=1e-12, atol=1e-15)


def test_safety_horizon_in_the_navigator() -> None:
    """A robot 1.5 m from the centre of a 1 m circle: EI radius 1.6 m, delta = 0.1 m,
    T = 3 (1 - 0.1/0.15) = 1 s; with the safety mode off T = T_max."""
    circle = (0.0, 0.0, 1.0, 1.0, 0.0)
    _, _, tr = step(NavigatorState.initial(1), (-1.5, 0.0, 0.0), obstacles(circle))
    assert tr.delta_m[0] == pytest.approx(0.1, abs=1e-12)
    assert tr.horizon_s[0] == pytest.approx(1.0, abs=1e-9)
    _, _, tr = step(NavigatorState.initial(1), (-1.5, 0.0, 0.0), obstacles(circle),
                    params=dataclasses.replace(P, safety=False))
    assert tr.horizon_s[0] == P.t_max_s
    # Outside every EI: T_max.
    _, _, tr = step(NavigatorState.initial(1), (-3.0, 0.0, 0.0), obstacles(circle))
    assert tr.horizon_s[0] == P.t_max_s


def test_safety_scope_deepest_uses_any_obstacle() -> None:
    """The robot is inside two EIs: with SPEC's rule (inside_first off) it avoids obstacle 0
    (closest centre, 0.05 m deep) while it is 0.12 m deep in obstacle 1's. 'deepest' takes
    0.12 m, 'avoided' 0.05 m. With inside_first (the default) it avoids obstacle 1."""
    near = (0.0, 0.0, 0.5, 0.5, 0.0)  # EI radius 1.1 m, robot at 1.05 m
    far = (-1.05, 1.48, 1.0, 1.0, 0.0)  # EI radius 1.6 m, robot at 1.48 m
    pose = (-1.05, 0.0, 0.0)
    spec_rule = dataclasses.replace(P, inside_first=False)
    _, _, tr_deep = step(NavigatorState.initial(1), pose, obstacles(near, far), params=spec_rule)
    _, _, tr_av = step(NavigatorState.initial(1), pose, obstacles(near, far),
                       params=dataclasses.replace(spec_rule, safety_scope="avoided"))
    _, _, tr_default = step(NavigatorState.initial(1), pose, obstacles(near, far))
    assert tr_default.avoided_id[0] == 1
    assert tr_deep.avoided_id[0] == tr_av.avoided_id[0] == 0
    assert tr_deep.delta_m[0] == pytest.approx(0.12, abs=1e-9)
    assert tr_av.delta_m[0] == pytest.approx(0.05, abs=1e-9)
    assert tr_deep.horizon_s[0] == pytest.approx(3.0 * (1 - 0.12 / 0.15))  # 0.6 s
    assert tr_av.horizon_s[0] == pytest.approx(3.0 * (1 - 0.05 / 0.15))


# -- the stability monitor (SPEC §3.14) ----------------------------------------------------


def test_stability_monitor_hand_example() -> None:
    """At the target jump, theta_e = pi/2 and G_w = A_w = w(t0 - dt) - w_nominal(t0)
    = 0 - (theta_d_dot + K_p pi/2), theta_d_dot = v_prev / 10 (bearing rate of (0, 10) for
    a robot moving along +x): -G_w/theta_e = (v_prev/10 + 2 pi)/(pi/2) > K_p = 4, a
    violation (on an event tick, so not counted)."""
    before, event = target_jump_sequence(P, 1)
    assert event.theta_e[0] == pytest.approx(math.pi / 2)
    assert event.lyapunov[0] == pytest.approx(math.pi**2 / 8)
    v_prev = before.v[0]
    assert event.theta_d_dot[0] == pytest.approx(v_prev / 10.0, rel=1e-12)
    assert event.g_w[0] == pytest.approx(-(v_prev / 10.0 + 4.0 * math.pi / 2), rel=1e-12)
    assert -event.g_w[0] / event.theta_e[0] > P.k_p_1_s
    assert not event.stability_ok[0]
    assert before.stability_ok[0]  # theta_e = 0 and G_w = 0


def test_stability_monitor_on_a_run(default_runs) -> None:
    for name, tr in default_runs.items():
        np.testing.assert_allclose(tr["V"], 0.5 * tr["theta_e"] ** 2, rtol=1e-12)
        te, gw = tr["theta_e"], tr["g_w"]
        with np.errstate(divide="ignore", invalid="ignore"):
            ok = np.where(te == 0.0, True, P.k_p_1_s > -gw / te)
        np.testing.assert_array_equal(tr["stability_ok"].astype(bool), ok)
        counted = int(np.sum(~ok & (tr["events"] == 0)))
        assert counted == int(tr["_violations"])
        if name == "noaf":
            assert counted == 0  # G_w = 0: K_p > 0 always holds


# -- theta_d_dot along the navigator's own motion (SPEC §3.9) ------------------------------


@pytest.mark.parametrize(("start", "heading", "expect"), [
    ((-3.0, 0.4), 0.1, (AVOIDANCE, PHASE_ATTRACTIVE)),
    ((0.6, 1.2), 0.3, (AVOIDANCE, PHASE_REPULSIVE)),  # axes grow: the time term
    ((8.0, 1.5), 0.3, (ATTRACTION, 0)),
])
def test_theta_d_dot_is_the_derivative_of_theta_d_along_the_motion(
        start: tuple[float, float], heading: float, expect: tuple[int, int]) -> None:
    """Drive the navigator along a straight line at 0.5 m/s with a tiny dt, telling it the
    applied speed; the trace's theta_d_dot equals the central difference of its theta_d."""
    dt, speed = 1e-3, 0.5
    params = dataclasses.replace(P, dt_s=dt)
    ellipse = (0.0, 0.0, 1.5, 0.8, 0.3)
    state = NavigatorState.initial(1, v0_m_s=speed)
    u = np.array([math.cos(heading), math.sin(heading)])
    rows = []
    for k in range(40):
        p = np.array(start) + k * dt * speed * u
        _, state, tr = step(state, (p[0], p[1], heading), obstacles(ellipse), params=params)
        state = dataclasses.replace(state, v_applied=np.array([speed]))
        rows.append((tr.theta_d[0], tr.theta_d_dot[0], tr.controller[0], tr.phase[0],
                     tr.events[0], p, tr.cycle_axes[0].copy(), tr.direction[0]))
    theta_d = np.array([r[0] for r in rows])
    rate = np.array([r[1] for r in rows])
    assert all((r[2], r[3]) == expect for r in rows[1:])
    assert all(r[4] == 0 for r in rows)
    fd = wrap_angle(theta_d[3:] - theta_d[1:-2]) / (2 * dt)
    np.testing.assert_allclose(rate[2:-1], fd, rtol=1e-4, atol=1e-5)
    assert np.max(np.abs(rate)) > 0.05  # not a trivial straight bearing
    if expect[1] == PHASE_REPULSIVE:
        # The explicit time term matters: without it the rate would be off.
        _, p, axes, m = rows[10][4:]
        cycle = np.array([*ellipse[:2], *axes, ellipse[4]])
        _, frozen = desired_heading_and_rate(p, speed * u, cycle, float(m), P.mu, 0.0)
        assert abs(float(frozen) - fd[8]) > 1e-2
