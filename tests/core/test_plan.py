"""The path over known walls (lcnav_core.plan), walls from the estimator's points
(chains.point_links, estimation.chained_estimates): kernels against hand-derived values,
and whole runs through a barrier's opening, a corridor and out of a U."""

from __future__ import annotations

import copy
import dataclasses
import heapq
import math
import pickle
from typing import Any

import numpy as np
import pytest

from lcnav_core.chains import parent_ids, point_links
from lcnav_core.errors import LcnavInputError
from lcnav_core.geometry import ellipse_level
from lcnav_core.navigator import NavigatorParams, NavigatorState, navigator_step
from lcnav_core.plan import (
    E_COUNT,
    E_DT,
    E_GROUP_GAP,
    E_INFLUENCE,
    E_REACH,
    E_STUCK,
    GRID_N,
    T_AIM_X,
    T_AIM_Y,
    T_ENGAGED,
    T_NEAREST,
    T_STUCK,
    W_CORE,
    W_FREE,
    W_NEAR,
    PlanCache,
    aim_points,
    cost_to_go,
    engage_rows,
    follow_aims,
    rasterise,
    update_plans,
)
from lcnav_core.scenario import Scenario, scenario_from_mapping
from lcnav_core.sim import build_world, run_one
from lcnav_core.world_tick import TickCommands, world_reset, world_tick


def test_the_cost_to_go_of_a_free_grid_is_the_octile_distance() -> None:
    n = 21
    field = np.empty((n, n))
    cost_to_go(np.ones((n, n)), 10, 4, field)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    di, dj = np.abs(i - 10), np.abs(j - 4)
    octile = np.maximum(di, dj) + (math.sqrt(2.0) - 1.0) * np.minimum(di, dj)
    assert np.allclose(field, octile, atol=1e-9)


def _dijkstra(weight: np.ndarray, gi: int, gj: int) -> np.ndarray:
    """The textbook Dijkstra (heapq), the edge cost in cost_to_go's own expression."""
    n = weight.shape[0]
    field = np.full((n, n), np.inf)
    field[gi, gj] = 0.0
    queue = [(0.0, gi, gj)]
    while queue:
        d, i, j = heapq.heappop(queue)
        if d > field[i, j]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                ni, nj = i + di, j + dj
                if (di or dj) and 0 <= ni < n and 0 <= nj < n:
                    step = math.sqrt(2.0) if di and dj else 1.0
                    nd = d + step * 0.5 * (weight[i, j] + weight[ni, nj])
                    if nd < field[ni, nj]:
                        field[ni, nj] = nd
                        heapq.heappush(queue, (nd, ni, nj))
    return field


def test_the_cost_to_go_is_dijkstra_s_bit_for_bit() -> None:
    """On rasterised obstacles (weights 1 to 1000) and on random weights, cost_to_go's
    buckets settle the cells in another order than a binary heap, to the same bits."""
    rng = np.random.default_rng(3)
    n = 48
    distance, weight = np.empty((n, n)), np.empty((n, n))
    ellipses = np.column_stack([rng.uniform(0, 7, 6), rng.uniform(0, 7, 6),
                                rng.uniform(0.2, 1.5, 6), rng.uniform(0.1, 0.6, 6),
                                rng.uniform(-3, 3, 6)])
    rasterise(ellipses, np.zeros(2), 0.15, 0.3, 0.6, distance, weight)
    field = np.empty((n, n))
    for w in (weight, rng.uniform(1.0, 9.0, (n, n)), np.round(rng.uniform(1.0, 4.0, (n, n)))):
        gi, gj = (int(x) for x in rng.integers(0, n, 2))
        cost_to_go(w, gi, gj, field)
        assert np.array_equal(field, _dijkstra(w, gi, gj))
    with pytest.raises(ValueError, match="weights must be in"):
        cost_to_go(np.full((3, 3), 0.5), 1, 1, field[:3, :3].copy())


def test_a_heavy_cell_costs_its_weight() -> None:
    """Three cells in a row, the middle one weighing 5: from the left cell to the right one
    the straight way costs 0.5 (1 + 5) x 2 = 6; round it (two diagonal steps through a
    corner cell of weight 1) 2 sqrt(2) = 2.83, unless the corners weigh 1000."""
    weight = np.ones((3, 3))
    weight[1, 1] = 5.0
    field = np.empty((3, 3))
    cost_to_go(weight, 1, 0, field)
    assert math.isclose(field[1, 2], 2.0 * math.sqrt(2.0), rel_tol=1e-12)
    weight[0, :] = weight[2, :] = 1000.0  # only the straight way is cheap now
    cost_to_go(weight, 1, 0, field)
    assert math.isclose(field[1, 2], 6.0, rel_tol=1e-12)


def test_the_distance_to_a_circle_and_the_weights() -> None:
    """A circle of radius 1 at (5, 5) on a 0.1 m grid: each cell's distance is |c - centre|
    - 1 outside, over by at most half the boundary samples' spacing (half a cell) and never
    under, 0 inside; weights W_CORE within 0.3 m, 1 + W_NEAR ((0.6 - d) / 0.3)^2 to 0.6 m, 1
    beyond."""
    n = 100
    origin = np.zeros(2)
    distance, weight = np.empty((n, n)), np.empty((n, n))
    rasterise(np.array([[5.0, 5.0, 1.0, 1.0, 0.0]]), origin, 0.1, 0.3, 0.6, distance, weight)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    r = np.hypot((j + 0.5) * 0.1 - 5.0, (i + 0.5) * 0.1 - 5.0)
    near = (r > 1.0) & (r < 1.6)
    over = distance[near] - (r[near] - 1.0)
    assert np.all(over >= -1e-12) and np.all(over <= 0.25 * 0.1)
    assert np.all(distance[r < 0.999] == 0.0)
    d = distance
    assert np.all(weight[d <= 0.3] == W_CORE)
    mid = (d > 0.3) & (d < 0.6)
    assert np.allclose(weight[mid], W_FREE + W_NEAR * ((0.6 - d[mid]) / 0.3) ** 2)
    assert np.all(weight[(d >= 0.6) & np.isfinite(d)] == W_FREE)


def wall_links(x0: float, x1: float, y: float) -> np.ndarray:
    """A 0.3 m thick horizontal wall from x0 to x1 at height y as 1 m links."""
    xs = np.arange(x0 + 0.5, x1, 1.0)
    return np.array([[x, y, 0.75, 0.2, 0.0] for x in xs])


def test_the_aim_goes_round_a_wall_never_through_it() -> None:
    """A wall from x = -5 to 3 across the way from (0, -3) to (0, 3): the aim is on the
    wall's open (right) end's side, within the look-ahead's cells, and the robot sees it in a
    straight line clear of the wall by R_R; with no wall, the aim is the target itself once
    it is within the look-ahead."""
    wall = wall_links(-5.0, 3.0, 0.0)
    p, goal = np.array([[0.0, -3.0]]), np.array([[0.0, 3.0]])
    rows = np.array([0])
    cache = update_plans(PlanCache.empty(1), rows, wall[None], np.ones((1, len(wall)), bool),
                         p, goal, 0.15, 0.3, 0.6, 0.05)
    aim = aim_points(cache, rows, p, goal, 2.5, 0.4)[0]
    # Within the look-ahead's cells (2.5 m of them, a diagonal step sqrt(2) cells long).
    assert aim[0] > 0.5 and np.hypot(*(aim - p[0])) <= 2.5 * math.sqrt(2.0) + 0.2
    seg = p[0] + np.linspace(0.0, 1.0, 200)[:, None] * (aim - p[0])
    assert np.all(ellipse_level(seg[:, None, :], wall[None, :, :] + [0, 0, 0.3, 0.3, 0]) > 1.0)
    near = np.array([[0.0, 1.5]])
    free = update_plans(PlanCache.empty(1), rows, np.ones((1, 1, 5)), np.zeros((1, 1), bool),
                        near, goal, 0.15, 0.3, 0.6, 0.05)
    assert np.array_equal(aim_points(free, rows, near, goal, 2.5, 0.4)[0], goal[0])


def test_a_plan_is_made_again_only_on_a_change_and_at_most_every_half_second() -> None:
    wall = wall_links(-5.0, 3.0, 0.0)[None]
    valid = np.ones(wall.shape[:2], bool)
    p, goal, rows = np.array([[0.0, -3.0]]), np.array([[0.0, 3.0]]), np.array([0])
    first = update_plans(PlanCache.empty(1), rows, wall, valid, p, goal, 0.15, 0.3, 0.6, 0.05)
    same = update_plans(first, rows, wall, valid, p, goal, 0.15, 0.3, 0.6, 0.05)
    assert same.grids[0] is first.grids[0]
    moved = wall.copy()
    moved[0, -1, 0] += 0.5  # the wall's last link grows
    soon = update_plans(first, rows, moved, valid, p, goal, 0.15, 0.3, 0.6, 0.05)
    assert soon.grids[0] is first.grids[0]  # 0.1 s after the plan: kept
    later = dataclasses.replace(first, age_s=np.array([0.5]))
    again = update_plans(later, rows, moved, valid, p, goal, 0.15, 0.3, 0.6, 0.05)
    assert again.grids[0] is not first.grids[0] and again.age_s[0] == 0.0
    target_moved = update_plans(first, rows, wall, valid, p, goal + 1.0, 0.15, 0.3, 0.6, 0.05)
    assert target_moved.grids[0] is not first.grids[0]  # at once
    cell = target_moved.grids[0]
    assert cell is not None and cell.distance.shape == (GRID_N, GRID_N)


def test_point_links_of_a_seen_face_and_a_corner() -> None:
    """A wall's seen face from x = 0 to 5 at y = 0.3 and a corridor's side from (0.1, 0.3)
    to (0.1, 2) merged into one track: links along both arms that hold every point, none
    more than 0.15 m from the points across them, the face's far end overhung by 0.05 x
    the 1 m cell at most."""
    x = np.linspace(0.0, 5.0, 200)
    face = np.stack([x, np.full_like(x, 0.3)], axis=-1)
    side = np.stack([np.full(50, 0.1), np.linspace(0.3, 2.0, 50)], axis=-1)
    pts = np.concatenate([face, side])
    links, owner, thin = point_links(pts, np.full(len(pts), 7), 1.0, 0.05)
    assert np.all(owner == 7) and thin.shape == (8,)
    assert math.isclose(thin[7], 5 / 6)  # of its cells of 3 points or more, all but the corner
    assert np.all(np.any(ellipse_level(pts[:, None, :], links[None]) <= 1.0 + 1e-9, axis=1))
    reach = np.max(links[:, 0] + links[:, 2] * np.abs(np.cos(links[:, 4])))
    assert reach - 5.0 <= 0.05 + 1e-9
    # Across: past the corner no link bulges more than 0.15 m off the face, and the corner's
    # quarter-metre cells less than 0.3 m.
    face_links = (np.abs(np.cos(links[:, 4])) > 0.9) & (links[:, 0] > 0.5)
    assert np.all(np.abs(links[face_links, 1] - 0.3) + links[face_links, 3] <= 0.15)
    corner = np.hypot(links[:, 0] - 0.1, links[:, 1] - 0.3) < 0.5
    assert np.any(corner) and np.all(links[corner, 3] < 0.3)
    assert np.any(np.abs(np.sin(links[:, 4])) > 0.9)  # links along the side too


def boxed(obstacles: list[dict[str, Any]], start: tuple[float, float, float],
          target: tuple[float, float], side: float = 12.0, timeout_s: float = 90.0,
          ) -> Scenario:
    """A side x side arena walled by 0.1 m rectangles, with `obstacles` inside."""
    t = 0.1

    def rect(x0: float, y0: float, x1: float, y1: float) -> dict[str, Any]:
        return {"rectangle": {"x_m": 0.5 * (x0 + x1), "y_m": 0.5 * (y0 + y1),
                              "length_m": x1 - x0, "width_m": y1 - y0, "angle_rad": 0.0}}

    border = [rect(0, 0, side, t), rect(0, side - t, side, side), rect(0, t, t, side - t),
              rect(side - t, t, side, side - t)]
    return scenario_from_mapping({
        "name": "walls-test", "arena": [0, 0, side, side], "timeout_s": timeout_s,
        "robot": {"x_m": start[0], "y_m": start[1], "theta_rad": start[2]},
        "target": {"x_m": target[0], "y_m": target[1], "radius_m": 0.2},
        "obstacles": [*[rect(*o["box"]) for o in obstacles], *border]}, "walls-test.yaml")


def barrier(opening: tuple[float, float], corridor_m: float = 0.0) -> list[dict[str, Any]]:
    """A 0.3 m barrier across the 12 m arena at y = 6 with one opening (x from, to), lined
    by a corridor of corridor_m on the target's side."""
    lo, hi = opening
    parts = [{"box": (0.1, 5.85, lo, 6.15)}, {"box": (hi, 5.85, 11.9, 6.15)}]
    if corridor_m:
        parts += [{"box": (lo - 0.3, 6.15, lo, 6.15 + corridor_m)},
                  {"box": (hi, 6.15, hi + 0.3, 6.15 + corridor_m)}]
    return parts


def crossings(result: Any, y: float) -> np.ndarray:
    """x where the path crosses the line y."""
    xs, ys = np.asarray(result.trace["x_m"]), np.asarray(result.trace["y_m"])
    k = np.nonzero((ys[:-1] - y) * (ys[1:] - y) <= 0.0)[0]
    return xs[k]


def test_through_a_barriers_one_opening() -> None:
    """The opening (1.3 m, the robot 0.6 m) lies 7 m to the right of the straight way:
    with the path over the known walls the robot goes through it and reaches; without the
    plans (the limit cycles round the walls' links alone) it does not reach in the time."""
    s = boxed(barrier((8.7, 10.0)), start=(2.0, 2.0, 0.0), target=(2.0, 10.0))
    result = run_one(s)
    assert result.outcome == "reached"
    assert result.metrics["min_clearance_m"] > 0.0
    x = crossings(result, 6.0)
    assert len(x) and np.all((x > 8.7) & (x < 10.0))
    nav = dataclasses.replace(s.navigator, plan_cell_m=0.0)
    assert run_one(dataclasses.replace(s, navigator=nav)).outcome != "reached"


@pytest.mark.parametrize("perception", ["truth", "estimated"])
def test_a_corridor_is_traversed(perception: str) -> None:
    """A 1.6 m opening lined by a 3 m corridor, off the straight way: the robot goes through
    the corridor and reaches, with no contact, also with the estimator's walls (links round
    its points) for eyes."""
    s = boxed(barrier((6.0, 7.6), corridor_m=3.0), start=(2.0, 2.0, 0.5), target=(3.0, 10.5))
    result = run_one(s, perception=perception)
    assert result.outcome == "reached"
    assert result.metrics["min_clearance_m"] > 0.0
    x = crossings(result, 7.5)  # half-way along the corridor
    assert len(x) and np.all((x > 6.0) & (x < 7.6))


def test_out_of_a_u_without_contact() -> None:
    """The robot starts inside a U (3 m deep, 2.4 m wide) facing its closed end, the target
    beyond it: it turns out of the U and goes round, never touching it."""
    u = [{"box": (4.5, 7.0, 7.5, 7.3)},  # the closed end, between robot and target
         {"box": (4.5, 4.0, 4.8, 7.0)}, {"box": (7.2, 4.0, 7.5, 7.0)}]
    s = boxed(u, start=(6.0, 5.0, math.pi / 2), target=(6.0, 10.0))
    result = run_one(s)
    assert result.outcome == "reached"
    assert result.metrics["min_clearance_m"] > 0.0


def test_the_printed_method_and_other_shapes_make_no_plan() -> None:
    """Plans need a chain: under --method paper (walls one ellipse) or among ellipses alone
    the navigator aims at the target itself, as before."""
    s = boxed(barrier((8.7, 10.0)), start=(2.0, 2.0, 0.0), target=(2.0, 10.0), timeout_s=5.0)
    paper = dataclasses.replace(s, navigator=dataclasses.replace(s.navigator, method="paper"))
    off = dataclasses.replace(s, navigator=dataclasses.replace(s.navigator, plan_cell_m=0.0))
    a, b = run_one(paper), run_one(dataclasses.replace(
        paper, navigator=dataclasses.replace(paper.navigator, plan_cell_m=0.0)))
    assert a.trace == b.trace  # the printed method ignores the plans' fields
    assert run_one(off).trace != run_one(s).trace  # and lcnav's method uses them
    assert np.all(parent_ids(np.array([3, 7])) == [3, 7])


def engage(p: tuple[float, float], goal: tuple[float, float], circles: list[tuple[float, ...]],
           cache: PlanCache, count: int = 2, reach_m: float = 0.0, stuck_s: float = 0.0,
           dt_s: float = 0.5) -> tuple[bool, PlanCache]:
    """One robot through engage_rows (influence 0.6 m, gaps under 0.63 m one): whether it
    plans, and the cache with the trigger's next state."""
    ellipses = np.array([[[x, y, r, r, 0.0] for x, y, r in circles] or [[0, 0, 1, 1, 0]]], float)
    static = np.array([[True] * len(circles) or [False]])
    planned = np.zeros(1, bool)
    prm = np.zeros(6)
    prm[[E_INFLUENCE, E_GROUP_GAP, E_COUNT, E_REACH, E_STUCK, E_DT]] = (
        0.6, 0.63, count, reach_m, stuck_s, dt_s)
    trigger = np.empty_like(cache.trigger)
    engage_rows(np.array([[*p, 0.0]], float), np.array([[*goal, 0.2]], float), ellipses,
                static, prm, cache.trigger, trigger, planned)
    return bool(planned[0]), dataclasses.replace(cache, trigger=trigger)


def test_a_way_blocked_by_two_known_obstacles_engages_the_plan_until_the_target_moves() -> None:
    """The way from (0, 0) to (10, 0) and circles of radius 0.2 (ellipses of influence 0.8):
    one at (5, 0.7) meets it (0.7 < 0.8), one at (7, 1) does not (1 > 0.8), one at (3, -0.5)
    does. Two meet it (with a gap between them): the robot plans, and keeps
    planning with nothing in the way until its target moves. With a 4 m reach only (3, -0.5)
    is within the way's first 4 m ((5, 0.7) is 1.22 m from (4, 0))."""
    empty = PlanCache.empty(1)
    one = [(5.0, 0.7, 0.2), (7.0, 1.0, 0.2)]
    two = [*one, (3.0, -0.5, 0.2)]
    assert not engage((0, 0), (10, 0), one, empty)[0]
    on, cache = engage((0, 0), (10, 0), two, empty)
    assert on and cache.trigger[0, T_ENGAGED] == 1.0
    assert engage((0, 0), (10, 0), [(20.0, 20.0, 0.2)], cache)[0]  # latched
    assert not engage((0, 0), (10, 1), [(20.0, 20.0, 0.2)], cache)[0]  # a new target
    assert not engage((0, 0), (10, 0), two, empty, reach_m=4.0)[0]
    assert engage((0, 0), (10, 0), two, empty, count=3)[0] is False
    assert engage((0, 0), (10, 0), two, empty, count=0)[0] is False
    # Two circles 0.5 m apart surface to surface (a gap the robot cannot pass) are one.
    pair = [(5.0, 0.45, 0.2), (5.0, -0.45, 0.2)]
    assert not engage((0, 0), (10, 0), pair, empty)[0]
    assert engage((0, 0), (10, 0), [(5.0, 0.55, 0.2), (5.0, -0.55, 0.2)], empty)[0]


def test_no_progress_for_the_stuck_time_engages_the_plan() -> None:
    """A robot that stays 10 m from its target with a known obstacle off its way: 0.5 s
    ticks, stuck after 1 s (its first tick sets the nearest distance); without a known
    static obstacle there is nothing to plan round, and it never engages."""
    far = [(0.0, 5.0, 0.2)]
    cache = PlanCache.empty(1)
    for tick in range(3):
        on, cache = engage((0, 0), (10, 0), far, cache, stuck_s=1.0)
        assert on == (tick == 2), tick
    assert cache.trigger[0, T_STUCK] == 1.0 and cache.trigger[0, T_NEAREST] == 10.0
    cache = PlanCache.empty(1)
    for _ in range(4):
        on, cache = engage((0, 0), (10, 0), [], cache, stuck_s=1.0)
        assert not on
    # Coming 0.5 m nearer is progress: the clock starts again.
    cache = PlanCache.empty(1)
    for x in (0.0, 0.3, 0.6, 0.9):
        on, cache = engage((x, 0), (10, 0), far, cache, stuck_s=1.0)
    assert not on and cache.trigger[0, T_STUCK] == 0.5
    assert cache.trigger[0, T_NEAREST] == pytest.approx(9.4)


def test_the_aim_lags_by_a_quarter_second() -> None:
    """In free space the path's aim is the goal in sight. A robot that starts planning aims
    at it at once; one that planned last tick moves its aim a tick's share (dt / 0.25 s =
    0.2) of the way from the last aim; the aim is remembered for the next tick."""
    p, goal = np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([[2.0, 1.0], [5.0, 5.0]])
    rows = np.array([0])
    free = update_plans(PlanCache.empty(2), rows, np.ones((2, 1, 5)), np.zeros((2, 1), bool),
                        p, goal, 0.15, 0.3, 0.6, 0.05)
    aims = follow_aims(free, rows, p, goal, 2.5, 0.4, 0.05)
    assert np.array_equal(aims, goal)
    assert np.array_equal(free.trigger[0, [T_AIM_X, T_AIM_Y]], goal[0])
    assert np.isnan(free.trigger[1, [T_AIM_X, T_AIM_Y]]).all()
    free.trigger[0, [T_AIM_X, T_AIM_Y]] = 1.0, 0.0
    aims = follow_aims(free, rows, p, goal, 2.5, 0.4, 0.05)
    assert np.allclose(aims[0], [1.2, 0.2]) and np.array_equal(aims[1], goal[1])
    assert np.array_equal(free.trigger[0, [T_AIM_X, T_AIM_Y]], aims[0])


# Scene 6 of the clutter family (seed 0), rounded: (x, y, a, b, omega) of 25 ellipses.
CLUTTER_LOOP = [
    (8.91, 7.26, 0.6, 0.5, -1.36), (6.44, 11.17, 0.96, 0.8, -1.24),
    (6.24, 15.35, 1.21, 0.79, 0.12), (1.23, 18.22, 1.25, 1.04, 0.41),
    (3.14, 14.69, 1.03, 0.56, 0.95), (5.75, 3.42, 0.9, 0.24, -0.12),
    (3.9, 17.26, 0.46, 0.33, 0.56), (6.87, 12.79, 0.94, 0.64, -0.33),
    (1.52, 7.37, 0.86, 0.69, -0.82), (7.09, 7.44, 1.42, 0.93, 1.09),
    (14.03, 2.13, 0.41, 0.3, 1.52), (4.06, 4.11, 0.73, 0.42, -0.69),
    (2.64, 9.71, 1.24, 0.56, -0.53), (19.31, 6.56, 0.81, 0.43, -1.52),
    (4.69, 8.18, 0.99, 0.49, -0.15), (3.46, 1.62, 0.62, 0.53, 0.26),
    (15.67, 18.22, 0.57, 0.4, -1.53), (18.07, 17.75, 1.01, 0.42, -0.25),
    (9.15, 5.3, 1.12, 0.91, -0.48), (17.25, 5.72, 1.45, 1.43, 1.55),
    (4.53, 6.25, 0.76, 0.24, -1.25), (14.9, 6.48, 1.19, 0.66, 0.35),
    (16.38, 15.6, 1.35, 1.3, 0.28), (0.71, 9.01, 0.7, 0.45, 0.64),
    (10.32, 9.87, 1.08, 0.61, -1.45),
]


def test_a_clutter_loop_is_broken_by_the_plan() -> None:
    """25 ellipses, no wall: with the limit cycles alone (no plan trigger) the robot loops
    round the obstacles for the whole 60 s (34.7 m driven, 23.7 m from start to target);
    engaged by the progress monitor alone (after 10 s without coming 0.5 m nearer) it
    reaches; engaged by the blocked way (two known obstacles on it) it reaches sooner, on a
    shorter path than the looping run drove, with no contact. The printed method never
    plans."""
    names = ("x_m", "y_m", "a_m", "b_m", "omega_rad")
    s = scenario_from_mapping({
        "name": "clutter-loop", "arena": [0, 0, 20, 20], "timeout_s": 60.0,
        "robot": {"x_m": 2.18, "y_m": 1.87, "theta_rad": 1.45},
        "target": {"x_m": 18.85, "y_m": 19.24, "radius_m": 0.2},
        "obstacles": [{"ellipse": dict(zip(names, o, strict=True))} for o in CLUTTER_LOOP]},
        "clutter-loop.yaml")
    assert s.navigator.plan_blocked_count == NavigatorParams().plan_blocked_count == 2

    def run(**fields: Any) -> Any:
        nav = dataclasses.replace(s.navigator, **fields)
        return run_one(dataclasses.replace(s, navigator=nav), record=False)

    looping = run(plan_blocked_count=0, plan_stuck_s=0.0)
    assert looping.outcome == "timeout"
    monitored = run(plan_blocked_count=0)
    assert monitored.outcome == "reached"
    planned = run()
    assert planned.outcome == "reached" and planned.metrics["min_clearance_m"] > 0.0
    assert planned.metrics["time_to_target_s"] < monitored.metrics["time_to_target_s"]
    assert planned.metrics["path_length_m"] < looping.metrics["path_length_m"]
    paper = run(method="paper")
    assert paper.outcome != "reached"


def test_the_trigger_s_count_is_a_whole_number() -> None:
    assert NavigatorParams(plan_blocked_count=3.0).plan_blocked_count == 3  # JSON's 3.0
    for bad in (2.5, -1, True):
        with pytest.raises(LcnavInputError, match="plan_blocked_count must be a whole number"):
            NavigatorParams(plan_blocked_count=bad)  # type: ignore[arg-type]


def _arrays(cache: PlanCache, addresses: bool = True) -> list[np.ndarray]:
    """Copies of every array a plan cache holds (its grids' too; where they are in memory
    unless `addresses` is False)."""
    out = [cache.age_s.copy(), cache.trigger.copy(), cache.grid_table.copy()]
    out += [cache.grid_address.copy()] if addresses else []
    for grid in cache.grids:
        if grid is not None:
            out += [np.array(a, copy=True) for a in grid if isinstance(a, np.ndarray)]
    return out


def _equal(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return len(a) == len(b) and all(
        x.shape == y.shape and bool(np.all((x == y) | ((x != x) & (y != y))))
        for x, y in zip(a, b, strict=True))


def test_a_step_leaves_the_state_it_was_given_as_it_was() -> None:
    """Through the barrier's scene, plans made and made again: stepping a state twice gives
    the same result, and the state stepped from (its plan's ages, trigger, table, addresses
    and grids) is unchanged after both steps; the plans were made again on the way."""
    s = boxed(barrier((8.7, 10.0)), start=(2.0, 2.0, 0.0), target=(2.0, 10.0))
    params = s.navigator
    world = build_world([s], params.chain_link_m)
    rngs = [np.random.default_rng(0)]
    world_state, obs = world_reset(world, rngs)
    state = NavigatorState.initial(1)
    made = set()
    for _ in range(300):
        if world_state.ended_now[0]:
            break
        seen = obs.truth_view(world)
        before = _arrays(state.plan)
        command, new, trace = navigator_step(state, world_state.pose, seen, world.targets,
                                             params)
        again = navigator_step(state, world_state.pose, seen, world.targets, params)
        assert np.array_equal(command, again[0])
        assert _equal(_arrays(new.plan, False), _arrays(again[1].plan, False))
        assert _equal(before, _arrays(state.plan))
        state = new
        made |= {id(g) for g in state.plan.grids if g is not None}
        world_state, obs = world_tick(world, world_state,
                                      TickCommands.from_trace(command, trace), rngs)
    assert len(made) >= 2, made


def test_a_copied_or_unpickled_cache_reads_its_own_grids() -> None:
    """The compiled code reads a grid where its arrays are: a copy, a deep copy and an
    unpickled cache hold the addresses of their own arrays (never the original's), and aim
    as the original does after it is gone."""
    wall = wall_links(-5.0, 3.0, 0.0)
    p, goal = np.array([[0.0, -3.0]]), np.array([[0.0, 3.0]])
    rows = np.array([0])
    cache = update_plans(PlanCache.empty(1), rows, wall[None], np.ones((1, len(wall)), bool),
                         p, goal, 0.15, 0.3, 0.6, 0.05)
    grid = cache.grids[0]
    assert grid is not None
    assert cache.grid_address[0].tolist() == [
        grid.distance.ctypes.data, grid.field.ctypes.data, grid.obstacles.ctypes.data]
    assert cache.grid_table[0].tolist() == [*grid.origin, grid.cell_m, *grid.goal, len(wall)]
    aim = follow_aims(cache, rows, p, goal, 2.5, 0.4, 0.05)
    assert aim[0, 0] > 0.5  # round the wall's open end (the test above)
    copies = [copy.copy(cache), copy.deepcopy(cache), pickle.loads(pickle.dumps(cache))]
    for other in copies[1:]:
        held = other.grids[0]
        assert held is not None and held.distance is not grid.distance
        assert other.grid_address[0, 0] == held.distance.ctypes.data
    del cache, grid
    for other in copies:
        other.trigger[0, [T_AIM_X, T_AIM_Y]] = np.nan  # aim at once, as the first time
        assert np.array_equal(follow_aims(other, rows, p, goal, 2.5, 0.4, 0.05), aim)


def test_a_grid_the_compiled_code_cannot_read_is_refused() -> None:
    wall = wall_links(-5.0, 3.0, 0.0)
    grid = update_plans(PlanCache.empty(1), np.array([0]), wall[None],
                        np.ones((1, len(wall)), bool), np.array([[0.0, -3.0]]),
                        np.array([[0.0, 3.0]]), 0.15, 0.3, 0.6, 0.05).grids[0]
    assert grid is not None
    strided = grid._replace(field=np.asfortranarray(grid.field))
    with pytest.raises(ValueError, match=r"Grid\.field must be a C-contiguous float64"):
        PlanCache(np.zeros(1), (strided,), PlanCache.empty(1).trigger)


def test_robots_that_plan_from_the_same_inputs_share_one_grid_equal_to_a_lone_robot_s() -> None:
    """Rows 0 and 2 see the same wall from the same place to the same target: one grid made
    once (PlanCache.shared), equal bit for bit to the grid a robot alone makes; row 1 stands
    elsewhere, outside the wall's box (another grid corner), and gets its own. Once no row
    holds a grid it is no longer shared."""
    wall = wall_links(-5.0, 3.0, 0.0)
    ellipses = np.broadcast_to(wall, (3, *wall.shape)).copy()
    static = np.ones((3, len(wall)), bool)
    p = np.array([[0.0, -3.0], [9.0, -3.0], [0.0, -3.0]])
    goal = np.array([[0.0, 3.0]] * 3)
    rows = np.array([0, 1, 2])
    cache = update_plans(PlanCache.empty(3), rows, ellipses, static, p, goal, 0.15, 0.3, 0.6,
                         0.05)
    first, other, third = cache.grids
    assert first is third and first is not other and other is not None
    assert len(cache.shared) == 2
    for r in (0, 1):
        alone = update_plans(PlanCache.empty(1), np.array([0]), ellipses[r:r + 1],
                             static[r:r + 1], p[r:r + 1], goal[r:r + 1], 0.15, 0.3, 0.6,
                             0.05)
        assert _equal(_arrays(alone, False)[3:], _arrays(cache.take(np.array([r])), False)[3:])
    moved = ellipses.copy()
    moved[1, :, 0] += 1.0  # row 1's wall moves: its plan is made again, the old one dropped
    later = update_plans(cache.with_state(np.full(3, 0.5), cache.trigger), np.array([1]),
                         moved, static, p, goal, 0.15, 0.3, 0.6, 0.05)
    assert later.grids[1] is not other and later.grids[0] is first
    assert {id(g) for g in later.shared.values()} == {id(first), id(later.grids[1])}
