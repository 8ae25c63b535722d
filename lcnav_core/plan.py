"""A path over the known static obstacles, for walls (lcnav's addition, not the paper's).

A reactive method cannot find a barrier's opening: the limit cycle of the wall's nearest
link leads along it either way, the opening is often beyond the sensor's range when the
way is chosen, and in a corridor or a pocket between two walls the robot is inside both
walls' ellipses of influence, where one link's cycle leads it into the other (on the
`walls` family, 39 % reached with the chains alone, the rest looping or going the wrong
way). So when the robot knows a chain (a long shape, `lcnav_core.chains`), the navigator
aims at a point on a shortest path over what it knows instead of at the target itself:

- A square grid of `GRID_N` x `GRID_N` cells (at least `cell_m`) round the robot, the
  target and the known static obstacles, each cell weighted by how near its centre is to
  an obstacle: inside the obstacle grown by R_R (contact) `W_CORE`, by R_R + `clear_m`
  `W_HARD`, by R_R + Margin (the ellipse of influence) `W_SOFT`, else 1. Unknown space is
  free (an optimistic plan explores: a wall seen later is planned round then). Weights, not
  walls: every cell stays connected, so a robot or target inside a zone still has a way.
- Dijkstra from the target's cell over the 8-connected grid (an edge costs its length
  times the mean weight of its cells): the cost-to-go of every cell, computed again only
  when the known obstacles change (truth perception: on a discovery) or the target moves.
- Each tick, the path descends the cost-to-go from the robot's cell for `lookahead_m`, and
  the aim is its farthest point the robot sees in a straight line through cells no heavier
  than the path's own (pure pursuit): the target itself once it is on the path and in sight.

The same path serves a robot that knows no chain once its way is blocked
(`engage_rows`: two known static obstacles on the way's first metres, or no progress toward
the target for a while), where limit cycle after limit cycle loops in clutter; it then plans
until its target changes. The aim follows the path's point with a short lag (`follow_aims`).

The navigator then attracts to that aim point; the limit cycles stay for moving obstacles,
and the safety layer guards every obstacle as before.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, cast

import numpy as np
from numba import types
from numpy.typing import NDArray

from lcnav_core.kernels import B1, B1W, B2, F1, F2, F2W, F3
from lcnav_core.kernels import helper as _helper
from lcnav_core.kernels import kernel as _kernel

FloatArray = NDArray[np.float64]
_pair = cast(Callable[..., Any], types.UniTuple)
BoolArray = NDArray[np.bool_]

GRID_N = 160  # cells per side (the cell grows when the known world is wider than N cells)
W_FREE, W_NEAR, W_CORE = 1.0, 30.0, 1000.0
_BORDER_M = 2.0  # free space kept round the known world (room to go round a wall's end)
_KEY_TOLERANCE_M = 0.02  # obstacles that moved less than this keep the plan
PROGRESS_M = 0.5  # the progress monitor: coming this much nearer the target is progress
AIM_TAU_S = 0.25  # the aim point's lag (follow_aims)
REPLAN_S = 0.5  # a plan is made again for changed obstacles at most this often (a wall seen
# meanwhile is the safety layer's; 0.5 s is 0.5 m at full speed, an eighth of the range)


@_kernel(types.void(F2, F1, types.float64, types.float64, types.float64, F2W, F2W))
def rasterise(ellipses: FloatArray, origin: FloatArray, cell_m: float, core_m: float,
              soft_m: float, distance: FloatArray, weight: FloatArray) -> None:
    """distance (N, N) (row = y, column = x; cell (i, j) centred at origin + (j + 0.5,
    i + 0.5) cell) from each cell's centre to the nearest of the ellipses (K, 5), and the
    cell's weight: W_CORE within core_m (contact), rising as the square from 1 + W_NEAR to 1
    between core_m and soft_m, 1 beyond (so a path keeps to the middle of a gap). The
    distance to an ellipse is measured to points of its boundary at most half a cell apart
    (the ellipse grown on both axes, as the ellipse of influence is, is not its offset:
    round a thin link's end it is too thin), 0 inside it."""
    n = weight.shape[0]
    dist = np.full((n, n), np.inf)
    reach = int(soft_m / cell_m) + 2
    for k in range(ellipses.shape[0]):
        h, kk, a, b, om = ellipses[k]
        c, s = math.cos(om), math.sin(om)
        # Inside: distance 0.
        i0 = max(int((kk - a - origin[1]) / cell_m), 0)
        i1 = min(int((kk + a - origin[1]) / cell_m) + 1, n - 1)
        j0 = max(int((h - a - origin[0]) / cell_m), 0)
        j1 = min(int((h + a - origin[0]) / cell_m) + 1, n - 1)
        for i in range(i0, i1 + 1):
            y = origin[1] + (i + 0.5) * cell_m - kk
            for j in range(j0, j1 + 1):
                x = origin[0] + (j + 0.5) * cell_m - h
                u, v = c * x + s * y, -s * x + c * y
                if (u / a) ** 2 + (v / b) ** 2 <= 1.0:
                    dist[i, j] = 0.0
        # Near the boundary: the nearest boundary sample.
        perimeter = math.pi * (3.0 * (a + b) - math.sqrt((3.0 * a + b) * (a + 3.0 * b)))
        count = max(int(perimeter / (0.5 * cell_m)) + 1, 8)
        for m in range(count):
            t = 2.0 * math.pi * m / count
            bx = h + a * math.cos(t) * c - b * math.sin(t) * s
            by = kk + a * math.cos(t) * s + b * math.sin(t) * c
            ci = int((by - origin[1]) / cell_m)
            cj = int((bx - origin[0]) / cell_m)
            for i in range(max(ci - reach, 0), min(ci + reach, n - 1) + 1):
                y = origin[1] + (i + 0.5) * cell_m - by
                for j in range(max(cj - reach, 0), min(cj + reach, n - 1) + 1):
                    x = origin[0] + (j + 0.5) * cell_m - bx
                    d = math.sqrt(x * x + y * y)
                    if d < dist[i, j]:
                        dist[i, j] = d
    for i in range(n):
        for j in range(n):
            d = dist[i, j]
            distance[i, j] = d
            if d <= core_m:
                weight[i, j] = W_CORE
            elif d < soft_m:
                weight[i, j] = W_FREE + W_NEAR * ((soft_m - d) / (soft_m - core_m)) ** 2
            else:
                weight[i, j] = W_FREE


@_kernel(types.void(F2, types.int64, types.int64, F2W))
def cost_to_go(weight: FloatArray, gi: int, gj: int, field: FloatArray) -> None:
    """field (N, N): Dijkstra's cost from cell (gi, gj) over the 8-connected grid, an edge
    costing its length (in cells) times the mean weight of its two cells. The queue is a
    binary heap in flat arrays (lazy deletion: a cell may be queued more than once)."""
    n = weight.shape[0]
    for i in range(n):
        for j in range(n):
            field[i, j] = np.inf
    capacity = 8 * n * n + 1
    keys = np.empty(capacity)
    cells = np.empty(capacity, dtype=np.int64)
    size = 1
    keys[0], cells[0] = 0.0, gi * n + gj
    field[gi, gj] = 0.0
    diag = math.sqrt(2.0)
    while size > 0:
        d, idx = keys[0], cells[0]
        size -= 1
        if size > 0:  # the last entry sifts down from the root
            key, cell = keys[size], cells[size]
            pos = 0
            while True:
                child = 2 * pos + 1
                if child >= size:
                    break
                if child + 1 < size and keys[child + 1] < keys[child]:
                    child += 1
                if keys[child] >= key:
                    break
                keys[pos], cells[pos] = keys[child], cells[child]
                pos = child
            keys[pos], cells[pos] = key, cell
        i, j = idx // n, idx % n
        if d > field[i, j]:
            continue
        for di in range(-1, 2):
            for dj in range(-1, 2):
                if di == 0 and dj == 0:
                    continue
                ni, nj = i + di, j + dj
                if ni < 0 or nj < 0 or ni >= n or nj >= n:
                    continue
                step = diag if di != 0 and dj != 0 else 1.0
                nd = d + step * 0.5 * (weight[i, j] + weight[ni, nj])
                if nd < field[ni, nj]:
                    field[ni, nj] = nd
                    pos = size  # sift up
                    size += 1
                    while pos > 0:
                        parent = (pos - 1) // 2
                        if keys[parent] <= nd:
                            break
                        keys[pos], cells[pos] = keys[parent], cells[parent]
                        pos = parent
                    keys[pos], cells[pos] = nd, ni * n + nj


@_helper
def sight(distance: FloatArray, origin: FloatArray, cell_m: float, px: float, py: float,
          tx: float, ty: float, limit: float) -> bool:
    """Whether the straight line from (px, py) to (tx, ty) keeps `limit` from the obstacles
    (cells off the grid count as free)."""
    n = distance.shape[0]
    length = math.hypot(tx - px, ty - py)
    samples = int(length / (0.3 * cell_m)) + 1
    for m in range(1, samples + 1):
        f = m / samples
        si = int((py + f * (ty - py) - origin[1]) / cell_m)
        sj = int((px + f * (tx - px) - origin[0]) / cell_m)
        if si < 0 or sj < 0 or si >= n or sj >= n:
            continue
        if distance[si, sj] < limit:
            return False
    return True


@_kernel(_pair(types.float64, 2)(F2, F2, F1, types.float64, F1, F1, types.int64, types.float64))
def aim_point(field: FloatArray, distance: FloatArray, origin: FloatArray, cell_m: float,
              p: FloatArray, goal: FloatArray, steps: int, clear_m: float) -> tuple[float, float]:
    """The point the robot at p (2,) aims at: the farthest of the first `steps` cells of the
    cost-to-go's descent from p's cell that p sees in a straight line keeping as far from
    the obstacles as the path up to it does (or clear_m), or the goal (2,) itself when p
    sees it clear by clear_m or once the descent reaches the goal's cell and p sees it."""
    n = field.shape[0]
    # The goal in a straight line clear by clear_m: the goal itself (a cell's centre on the
    # descent jumps by a cell as the robot moves, and each jump is a jump of theta_d).
    if sight(distance, origin, cell_m, p[0], p[1], goal[0], goal[1], clear_m):
        return goal[0], goal[1]
    ci = min(max(int((p[1] - origin[1]) / cell_m), 0), n - 1)
    cj = min(max(int((p[0] - origin[0]) / cell_m), 0), n - 1)
    path_i = np.empty(steps + 1, dtype=np.int64)
    path_j = np.empty(steps + 1, dtype=np.int64)
    path_w = np.empty(steps + 1)
    path_i[0], path_j[0], path_w[0] = ci, cj, distance[ci, cj]
    count = 1
    at_goal = field[ci, cj] == 0.0
    while count <= steps and not at_goal:
        bi, bj, best = -1, -1, field[ci, cj]
        for di in range(-1, 2):
            for dj in range(-1, 2):
                ni, nj = ci + di, cj + dj
                if (di == 0 and dj == 0) or ni < 0 or nj < 0 or ni >= n or nj >= n:
                    continue
                if field[ni, nj] < best:
                    bi, bj, best = ni, nj, field[ni, nj]
        if bi < 0:
            break
        ci, cj = bi, bj
        path_i[count], path_j[count] = ci, cj
        path_w[count] = min(path_w[count - 1], distance[ci, cj])
        count += 1
        at_goal = best == 0.0
    for k in range(count - 1, 0, -1):
        if k == count - 1 and at_goal:
            tx, ty = goal[0], goal[1]
        else:
            tx = origin[0] + (path_j[k] + 0.5) * cell_m
            ty = origin[1] + (path_i[k] + 0.5) * cell_m
        if sight(distance, origin, cell_m, p[0], p[1], tx, ty, min(path_w[k], clear_m)):
            return tx, ty
    if count > 1:
        return (origin[0] + (path_j[1] + 0.5) * cell_m, origin[1] + (path_i[1] + 0.5) * cell_m)
    return goal[0], goal[1]


@_kernel(types.boolean(F1, types.float64, F2, F1, types.boolean, F2, B1, types.float64,
                        types.float64, types.float64, types.float64))
def plan_stale(origin: FloatArray, cell_m: float, obstacles: FloatArray, plan_goal: FloatArray,
               due: bool, ellipses: FloatArray, static: BoolArray, px: float, py: float,
               gx: float, gy: float) -> bool:
    """Whether a robot's plan (its grid's `origin` and `cell_m`, the obstacles (K, 5) and the
    target it was made for) must be made again: the target (gx, gy) moved, the robot (px,
    py) left the grid, or, when `due` (REPLAN_S since the plan), its static obstacles
    (`ellipses` (M, 5) where `static` (M,)) changed in number or one by more than
    _KEY_TOLERANCE_M. One compiled call per robot and tick: the numpy checks cost more than
    the whole navigator step."""
    if not (abs(plan_goal[0] - gx) <= 1e-9 and abs(plan_goal[1] - gy) <= 1e-9):
        return True
    for inside in ((px - origin[0]) / cell_m, (py - origin[1]) / cell_m):
        if inside < 1.0 or inside > GRID_N - 1.0:
            return True
    if not due:
        return False
    k = 0
    for j in range(static.shape[0]):
        if not static[j]:
            continue
        if k >= obstacles.shape[0]:
            return True
        for q in range(5):
            if not abs(obstacles[k, q] - ellipses[j, q]) <= _KEY_TOLERANCE_M:
                return True
        k += 1
    return bool(k != obstacles.shape[0])


# Columns of PlanCache.trigger (engage_rows' state per robot).
T_ENGAGED, T_GOAL_X, T_GOAL_Y, T_NEAREST, T_STUCK, T_AIM_X, T_AIM_Y = range(7)
N_TRIGGER = 7
# engage_rows' parameters, in this order.
E_INFLUENCE, E_GROUP_GAP, E_COUNT, E_REACH, E_STUCK, E_DT = range(6)


@_kernel(types.boolean(F2, F2, F3, B2, F1, F2, F2W, B1W))
def engage_rows(pose: FloatArray, target: FloatArray, ellipses: FloatArray,
                static: BoolArray, prm: FloatArray, trigger: FloatArray,
                new_trigger: FloatArray, planned: BoolArray) -> bool:
    """The robots (B,) that plan although they know no wall, added into `planned`, and the
    trigger's state (`trigger` (B, N_TRIGGER), T_* columns) one tick (prm[E_DT]) later into
    `new_trigger` (the aim columns kept where the robot plans, NaN elsewhere). A robot with
    static obstacles (`ellipses` (B, M, 5) where `static` (B, M)) engages, and then plans
    until its target (`target` (B, >= 2)) changes, when the first prm[E_REACH] (0: all) of
    its straight way from `pose` (B, >= 2) to the target meets the ellipses of influence
    (axes + prm[E_INFLUENCE]) of at least prm[E_COUNT] of them (0: never; obstacles nearer
    each other than prm[E_GROUP_GAP] count as one), or when it has not come PROGRESS_M
    nearer the target for prm[E_STUCK] s (0: never; T_NEAREST is the nearest it has been,
    T_STUCK the time since). One compiled call with few arguments: a call's cost grows with
    them. Whether any robot plans."""
    influence_m, group_gap_m, reach_m, stuck_limit_s = (
        prm[E_INFLUENCE], prm[E_GROUP_GAP], prm[E_REACH], prm[E_STUCK])
    count = int(prm[E_COUNT])
    hit = np.empty(max(count, 1), dtype=np.int64)
    anyone = False
    for r in range(pose.shape[0]):
        px, py, gx, gy = pose[r, 0], pose[r, 1], target[r, 0], target[r, 1]
        old = trigger[r]
        same = abs(old[T_GOAL_X] - gx) <= 1e-9 and abs(old[T_GOAL_Y] - gy) <= 1e-9
        d = math.hypot(gx - px, gy - py)
        if same:
            best, stuck, on = old[T_NEAREST], old[T_STUCK], old[T_ENGAGED] > 0.0
        else:
            best, stuck, on = math.inf, 0.0, False
        if d < best - PROGRESS_M:
            best, stuck = d, 0.0
        else:
            stuck += prm[E_DT]
        known = False
        hits = 0
        # The way's first reach_m: the obstacles that block it now, not at the far end.
        f = 1.0 if reach_m <= 0.0 or d <= reach_m else reach_m / d
        ex, ey = px + f * (gx - px), py + f * (gy - py)
        for j in range(static.shape[1]):
            if not static[r, j]:
                continue
            known = True
            if on or count <= 0 or hits >= count:
                continue
            h, k, a, b, om = ellipses[r, j]
            a, b = a + influence_m, b + influence_m
            c, s = math.cos(om), math.sin(om)
            # The segment in the frame where the ellipse of influence is the unit circle.
            x0, y0 = (c * (px - h) + s * (py - k)) / a, (-s * (px - h) + c * (py - k)) / b
            x1, y1 = (c * (ex - h) + s * (ey - k)) / a, (-s * (ex - h) + c * (ey - k)) / b
            dx, dy = x1 - x0, y1 - y0
            length2 = dx * dx + dy * dy
            t = 0.0 if length2 <= 0.0 else min(max(-(x0 * dx + y0 * dy) / length2, 0.0), 1.0)
            if (x0 + t * dx) ** 2 + (y0 + t * dy) ** 2 > 1.0:
                continue
            # Obstacles nearer each other than group_gap_m are one (the navigator's groups,
            # one limit cycle): their surfaces' distance, at most that of the enclosing discs.
            alone = True
            for q in range(hits):
                o = hit[q]
                gap = (math.hypot(h - ellipses[r, o, 0], k - ellipses[r, o, 1])
                       - max(ellipses[r, j, 2], ellipses[r, j, 3])
                       - max(ellipses[r, o, 2], ellipses[r, o, 3]))
                alone = alone and gap >= group_gap_m
            if alone:
                hit[hits] = j
                hits += 1
        if known and not on:
            on = (count > 0 and hits >= count) or (stuck_limit_s > 0.0 and stuck >= stuck_limit_s)
        new = new_trigger[r]
        new[T_ENGAGED] = 1.0 if on else 0.0
        new[T_GOAL_X], new[T_GOAL_Y], new[T_NEAREST], new[T_STUCK] = gx, gy, best, stuck
        planned[r] = planned[r] or on
        # A robot that does not plan on this tick forgets its last aim.
        new[T_AIM_X], new[T_AIM_Y] = ((old[T_AIM_X], old[T_AIM_Y]) if planned[r]
                                      else (math.nan, math.nan))
        anyone = anyone or planned[r]
    return anyone


class Grid(NamedTuple):
    """One robot's plan: the grid's corner `origin` (2,) and `cell_m`, the distance from
    each cell to the obstacles and the cost-to-go (N, N), and the static obstacles (K, 5) and
    the target (2,) it was made for."""

    origin: FloatArray
    cell_m: float
    distance: FloatArray
    field: FloatArray
    obstacles: FloatArray
    goal: FloatArray


@dataclass(frozen=True)
class PlanCache:
    """Per robot (B rows): the time since its plan was made (`age_s` (B,)) and the plan
    (`grids`, None before the first). Rows are kept as a tuple so that a new plan replaces
    one row without copying the rest, and each row's key is its own obstacles (a batch's
    padding changes with the other robots' obstacle counts; a robot's plan must not)."""

    age_s: FloatArray
    grids: tuple[Grid | None, ...]
    trigger: FloatArray  # (B, N_TRIGGER) engage_rows' state (T_* columns): engaged, the
    # target it is for, the nearest it came, the time since, and the aim of the last tick
    # (NaN: it did not plan)

    @staticmethod
    def empty(batch: int) -> PlanCache:
        trigger = np.zeros((batch, N_TRIGGER))
        trigger[:, [T_GOAL_X, T_GOAL_Y, T_AIM_X, T_AIM_Y]] = np.nan
        return PlanCache(np.zeros(batch), (None,) * batch, trigger)

    def take(self, index: NDArray[np.int64]) -> PlanCache:
        return PlanCache(self.age_s[index], tuple(self.grids[i] for i in np.asarray(index)),
                         self.trigger[index])


def _grid_for(static: FloatArray, p: FloatArray, goal: FloatArray, cell_m: float,
              reach_m: float) -> tuple[FloatArray, float]:
    """The grid's origin and cell: a square round p, goal and the obstacles (K, 5) grown by
    reach_m, with _BORDER_M of free space round them."""
    lo = np.minimum(p, goal)
    hi = np.maximum(p, goal)
    if static.shape[0]:
        lo = np.minimum(lo, np.min(static[:, :2] - static[:, 2:3] - reach_m, axis=0))
        hi = np.maximum(hi, np.max(static[:, :2] + static[:, 2:3] + reach_m, axis=0))
    lo, hi = lo - _BORDER_M, hi + _BORDER_M
    cell = max(cell_m, float(np.max(hi - lo)) / GRID_N)
    centre = 0.5 * (lo + hi)
    return centre - 0.5 * GRID_N * cell, cell


def update_plans(cache: PlanCache, rows: NDArray[np.int64], ellipses: FloatArray,
                 static: BoolArray, p: FloatArray, goal: FloatArray, cell_m: float,
                 core_m: float, soft_m: float, dt_s: float) -> PlanCache:
    """The cache one tick (dt_s) later, with the plans of `rows` made again where there is
    none, the target moved or the robot left its grid, and, at most every REPLAN_S, where
    their static obstacles (`ellipses` (B, M, 5) where `static` (B, M)) changed (in number,
    or one by more than _KEY_TOLERANCE_M)."""
    # Only the planning rows age: a robot's plan must not depend on what else is in its batch.
    age = cache.age_s.copy()
    age[rows] += dt_s
    grids = list(cache.grids)
    ellipses = np.ascontiguousarray(ellipses, dtype=np.float64)
    static = np.ascontiguousarray(static, dtype=bool)
    for r in rows:
        grid = grids[r]
        if grid is not None and not plan_stale(
                grid.origin, grid.cell_m, grid.obstacles, grid.goal,
                bool(age[r] >= REPLAN_S - 1e-9), ellipses[r], static[r], float(p[r, 0]),
                float(p[r, 1]), float(goal[r, 0]), float(goal[r, 1])):
            continue
        obstacles = np.ascontiguousarray(ellipses[r][static[r]], dtype=np.float64)
        origin, cell = _grid_for(obstacles, p[r], goal[r], cell_m, soft_m)
        distance, weight = np.empty((GRID_N, GRID_N)), np.empty((GRID_N, GRID_N))
        rasterise(obstacles, origin, cell, core_m, soft_m, distance, weight)
        field = np.empty((GRID_N, GRID_N))
        gi = min(max(int((goal[r, 1] - origin[1]) / cell), 0), GRID_N - 1)
        gj = min(max(int((goal[r, 0] - origin[0]) / cell), 0), GRID_N - 1)
        cost_to_go(weight, gi, gj, field)
        grids[r] = Grid(origin, cell, distance, field, obstacles, goal[r].copy())
        age[r] = 0.0
    return PlanCache(age, tuple(grids), cache.trigger)


def aim_points(cache: PlanCache, rows: NDArray[np.int64], p: FloatArray, goal: FloatArray,
               lookahead_m: float, clear_m: float) -> FloatArray:
    """The aim point (B, 2) of each robot of `rows` (others: their goal)."""
    out = np.array(goal, dtype=np.float64, copy=True)
    # Contiguous once, so that each row is a view rather than a copy per robot.
    p, goal = np.ascontiguousarray(p, dtype=np.float64), np.ascontiguousarray(goal, np.float64)
    for r in rows:
        grid = cache.grids[r]
        if grid is None:
            continue
        steps = max(1, math.ceil(lookahead_m / grid.cell_m))
        out[r] = aim_point(grid.field, grid.distance, grid.origin, grid.cell_m, p[r],
                           goal[r], steps, clear_m)
    return out


def follow_aims(cache: PlanCache, rows: NDArray[np.int64], p: FloatArray, goal: FloatArray,
                lookahead_m: float, clear_m: float, dt_s: float) -> FloatArray:
    """The aim points (B, 2) of `rows` (others: their goal) as aim_points gives them, after a
    first-order lag of AIM_TAU_S (a robot that starts planning aims at once), remembered in
    the cache's trigger (T_AIM_X, T_AIM_Y: written in place, the cache being this tick's
    own). The path's aim still jumps where the point it sees changes (a corner comes into
    view): theta_d would jump with it, and w by K_p times that."""
    out = np.array(goal, dtype=np.float64, copy=True)
    p, goal = np.ascontiguousarray(p, dtype=np.float64), np.ascontiguousarray(goal, np.float64)
    gain = min(1.0, dt_s / AIM_TAU_S)
    memory = cache.trigger
    for r in rows:
        grid = cache.grids[r]
        if grid is None:
            continue
        steps = max(1, math.ceil(lookahead_m / grid.cell_m))
        x, y = aim_point(grid.field, grid.distance, grid.origin, grid.cell_m, p[r], goal[r],
                         steps, clear_m)
        bx, by = memory[r, T_AIM_X], memory[r, T_AIM_Y]
        if bx == bx:  # planned last tick (not NaN)
            x, y = bx + gain * (x - bx), by + gain * (y - by)
        out[r, 0], out[r, 1] = x, y
        memory[r, T_AIM_X], memory[r, T_AIM_Y] = x, y
    return out
