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
from dataclasses import dataclass, field
from typing import Any, NamedTuple, cast

import numpy as np
from numba import types
from numba.core.extending import intrinsic
from numba.np.numpy_support import carray
from numpy.typing import NDArray

from lcnav_core.chains import parent_id
from lcnav_core.kernels import B1W, B2, B2W, F1, F1W, F2, F2W, F3, I1, I2
from lcnav_core.kernels import call as _call
from lcnav_core.kernels import helper as _helper
from lcnav_core.kernels import kernel as _kernel

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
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
    costing its length (in cells) times the mean weight of its two cells (weights in [1,
    1e6]: rasterise's). The queue is Dial's: buckets of width 1 in a ring, each a chain of
    entries (lazy deletion: a cell may be queued more than once). Every edge costing at least
    1, a bucket's cells are final in any order, and a cell's cost is the one solution of
    field[v] = min over its neighbours u of (field[u] + edge), whatever the order cells are
    settled in: bit for bit what a binary heap gave, twice as fast."""
    n = weight.shape[0]
    lo, hi = np.inf, 0.0
    for i in range(n):
        for j in range(n):
            field[i, j] = np.inf
            lo, hi = min(lo, weight[i, j]), max(hi, weight[i, j])
    if not (lo >= 1.0 and hi <= 1e6):
        raise ValueError("plan.cost_to_go: the weights must be in [1, 1e6]")
    diag = math.sqrt(2.0)
    # More buckets than an edge's cost spans (a power of two: the ring's index is a mask).
    ring = 1
    while ring < int(diag * hi) + 2:
        ring *= 2
    mask = ring - 1
    head = np.full(ring, -1, dtype=np.int64)
    capacity = 8 * n * n + 1  # each cell is queued at most once per neighbour, and the goal
    chain = np.empty(capacity, dtype=np.int64)
    cells = np.empty(capacity, dtype=np.int64)
    keys = np.empty(capacity)
    cells[0], keys[0], chain[0], head[0] = gi * n + gj, 0.0, -1, 0
    used, queued, bucket = 1, 1, 0
    field[gi, gj] = 0.0
    while queued > 0:
        entry = head[bucket & mask]
        if entry < 0:
            bucket += 1
            continue
        head[bucket & mask] = chain[entry]
        queued -= 1
        d, idx = keys[entry], cells[entry]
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
                    slot = int(nd) & mask  # a later bucket: nd >= d + 1
                    cells[used], keys[used], chain[used] = ni * n + nj, nd, head[slot]
                    head[slot] = used
                    used += 1
                    queued += 1


@_helper
def sight(distance: FloatArray, ox: float, oy: float, cell_m: float, px: float, py: float,
          tx: float, ty: float, limit: float) -> bool:
    """Whether the straight line from (px, py) to (tx, ty) keeps `limit` from the obstacles
    (cells off the grid, whose corner is (ox, oy), count as free)."""
    n = distance.shape[0]
    length = math.hypot(tx - px, ty - py)
    samples = int(length / (0.3 * cell_m)) + 1
    for m in range(1, samples + 1):
        f = m / samples
        si = int((py + f * (ty - py) - oy) / cell_m)
        sj = int((px + f * (tx - px) - ox) / cell_m)
        if si < 0 or sj < 0 or si >= n or sj >= n:
            continue
        if distance[si, sj] < limit:
            return False
    return True


@_helper
def _aim(field: FloatArray, distance: FloatArray, ox: float, oy: float, cell_m: float,
         px: float, py: float, gx: float, gy: float, steps: int,
         clear_m: float) -> tuple[float, float]:
    """aim_point's rule (the grid's corner (ox, oy), the robot at (px, py), the goal at
    (gx, gy)): the one implementation, for a robot alone and in a batch."""
    n = field.shape[0]
    # The goal in a straight line clear by clear_m: the goal itself (a cell's centre on the
    # descent jumps by a cell as the robot moves, and each jump is a jump of theta_d).
    if sight(distance, ox, oy, cell_m, px, py, gx, gy, clear_m):
        return gx, gy
    ci = min(max(int((py - oy) / cell_m), 0), n - 1)
    cj = min(max(int((px - ox) / cell_m), 0), n - 1)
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
            tx, ty = gx, gy
        else:
            tx = ox + (path_j[k] + 0.5) * cell_m
            ty = oy + (path_i[k] + 0.5) * cell_m
        if sight(distance, ox, oy, cell_m, px, py, tx, ty, min(path_w[k], clear_m)):
            return tx, ty
    if count > 1:
        return ox + (path_j[1] + 0.5) * cell_m, oy + (path_i[1] + 0.5) * cell_m
    return gx, gy


@_kernel(_pair(types.float64, 2)(F2, F2, F1, types.float64, F1, F1, types.int64, types.float64))
def aim_point(field: FloatArray, distance: FloatArray, origin: FloatArray, cell_m: float,
              p: FloatArray, goal: FloatArray, steps: int, clear_m: float) -> tuple[float, float]:
    """The point the robot at p (2,) aims at: the farthest of the first `steps` cells of the
    cost-to-go's descent from p's cell that p sees in a straight line keeping as far from
    the obstacles as the path up to it does (or clear_m), or the goal (2,) itself when p
    sees it clear by clear_m or once the descent reaches the goal's cell and p sees it."""
    return _aim(field, distance, origin[0], origin[1], cell_m, p[0], p[1], goal[0], goal[1],
                steps, clear_m)


@_helper
def _stale(ox: float, oy: float, cell_m: float, obstacles: FloatArray, plan_gx: float,
           plan_gy: float, due: bool, ellipses: FloatArray, static: BoolArray, px: float,
           py: float, gx: float, gy: float) -> bool:
    """Whether a robot's plan (its grid's corner (ox, oy) and `cell_m`, the obstacles (K, 5)
    and the target (plan_gx, plan_gy) it was made for) must be made again: the target (gx,
    gy) moved, the robot (px, py) left the grid, or, when `due` (REPLAN_S since the plan),
    its static obstacles (`ellipses` (M, 5) where `static` (M,)) changed in number or one by
    more than _KEY_TOLERANCE_M."""
    if not (abs(plan_gx - gx) <= 1e-9 and abs(plan_gy - gy) <= 1e-9):
        return True
    for inside in ((px - ox) / cell_m, (py - oy) / cell_m):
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
# The plan's parameters (engage_rows reads the first six), in this order: engage_rows'
# (the ellipses of influence's growth, the gap under which obstacles are one, how many on
# the way engage, the way's reach, the stuck time, the tick) and plan_tick's (the speed up to
# which an obstacle is static, the look-ahead, the clearance the aim's sight line keeps).
E_INFLUENCE, E_GROUP_GAP, E_COUNT, E_REACH, E_STUCK, E_DT = range(6)
E_STATIC_SPEED, E_LOOKAHEAD, E_CLEAR = range(6, 9)
N_PLAN_PARAMS = 9


@_helper
def _engage(r: int, pose: FloatArray, target: FloatArray, ellipses: FloatArray,
            static: BoolArray, prm: FloatArray, trigger: FloatArray, new_trigger: FloatArray,
            planned: BoolArray, hit: IntArray) -> bool:
    """engage_rows for robot r (`hit` (>= prm[E_COUNT]) its scratch): whether it plans."""
    influence_m, group_gap_m, reach_m, stuck_limit_s = (
        prm[E_INFLUENCE], prm[E_GROUP_GAP], prm[E_REACH], prm[E_STUCK])
    count = int(prm[E_COUNT])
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
    return bool(planned[r])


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
    T_STUCK the time since). Whether any robot plans. (The navigator runs this inside
    plan_tick.)"""
    hit = np.empty(max(int(prm[E_COUNT]), 1), dtype=np.int64)
    anyone = False
    for r in range(pose.shape[0]):
        on = _engage(r, pose, target, ellipses, static, prm, trigger, new_trigger, planned, hit)
        anyone = anyone or on
    return anyone


# Where the compiled code finds each robot's grid: the numbers of PlanCache.grid_table
# (B, N_GRID) and the addresses of its arrays in PlanCache.grid_address (B, N_ADDRESS; 0: no
# plan yet). Addresses, because the grids are separate arrays (a new plan replaces one
# robot's alone): numba's typed list of them costs ~23 us a call to pass, and stacking the
# planning robots' grids would copy 400 kB per robot and tick.
G_ORIGIN_X, G_ORIGIN_Y, G_CELL, G_GOAL_X, G_GOAL_Y, G_COUNT = range(6)
N_GRID = 6
A_DISTANCE, A_FIELD, A_OBSTACLES = range(3)
N_ADDRESS = 3


def _pointer_typing(typingctx: Any, address: Any) -> Any:
    """The float64 pointer at an integer address (compiled code only: `_pointer`)."""
    signature = _cpointer(types.float64)(types.int64)

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        return builder.inttoptr(args[0], context.get_value_type(sig.return_type))

    return signature, codegen


_cpointer = cast(Callable[..., Any], types.CPointer)
_pointer = cast(Callable[[int], Any], intrinsic(_pointer_typing))


@_helper
def _square(address: int) -> FloatArray:
    """The C-contiguous float64 (GRID_N, GRID_N) array at `address` (a grid's distance or
    cost-to-go)."""
    square: FloatArray = carray(_pointer(address), (GRID_N, GRID_N))
    return square


@_helper
def _obstacles(address: int, count: int) -> FloatArray:
    """The C-contiguous float64 (count, 5) array at `address` (a grid's obstacles)."""
    obstacles: FloatArray = carray(_pointer(address), (count, 5))
    return obstacles


@_helper
def _stale_row(r: int, age_s: float, ellipses: FloatArray, static: BoolArray, px: float,
               py: float, gx: float, gy: float, table: FloatArray, address: IntArray) -> bool:
    """Whether robot r's plan must be made again (none yet, or `_stale`), its age being
    age_s."""
    if address[r, A_DISTANCE] == 0:
        return True
    obstacles = _obstacles(address[r, A_OBSTACLES], int(table[r, G_COUNT]))
    return _stale(table[r, G_ORIGIN_X], table[r, G_ORIGIN_Y], table[r, G_CELL], obstacles,
                  table[r, G_GOAL_X], table[r, G_GOAL_Y], age_s >= REPLAN_S - 1e-9,
                  ellipses[r], static[r], px, py, gx, gy)


@_helper
def _follow(r: int, px: float, py: float, gx: float, gy: float, prm: FloatArray,
            table: FloatArray, address: IntArray, trigger: FloatArray, aim: FloatArray) -> None:
    """Robot r's aim into aim[r, :2]: aim_point on its grid, after a first-order lag of
    AIM_TAU_S from the aim of its last tick (trigger's T_AIM_X, T_AIM_Y, NaN: it did not
    plan, and then aims at once), which it replaces in `trigger`."""
    cell = table[r, G_CELL]
    steps = max(1, math.ceil(prm[E_LOOKAHEAD] / cell))
    x, y = _aim(_square(address[r, A_FIELD]), _square(address[r, A_DISTANCE]),
                table[r, G_ORIGIN_X], table[r, G_ORIGIN_Y], cell, px, py, gx, gy, steps,
                prm[E_CLEAR])
    bx, by = trigger[r, T_AIM_X], trigger[r, T_AIM_Y]
    if bx == bx:  # planned last tick (not NaN)
        gain = min(1.0, prm[E_DT] / AIM_TAU_S)
        x, y = bx + gain * (x - bx), by + gain * (y - by)
    aim[r, 0], aim[r, 1] = x, y
    trigger[r, T_AIM_X], trigger[r, T_AIM_Y] = x, y


@_kernel(types.int64(B2, I2, F3, F2, F2, F3, F1, F2, F1, F2, I2, F2W, F1W, B1W, B2W, B1W, F2W))
def plan_tick(valid: BoolArray, ids: IntArray, velocity: FloatArray, pose: FloatArray,
              target: FloatArray, ellipses: FloatArray, prm: FloatArray, trigger: FloatArray,
              age_s: FloatArray, table: FloatArray, address: IntArray, new_trigger: FloatArray,
              new_age_s: FloatArray, planned: BoolArray, static: BoolArray, stale: BoolArray,
              aim: FloatArray) -> int:
    """One tick of the plans for a batch (B robots, M obstacles), one compiled call (the
    navigator's, before its kernel): which robots plan into `planned` (B,) (those that know
    a chain's link among the `valid` obstacles' `ids` (B, M), and those engage_rows engages),
    their static obstacles (speed from `velocity` (B, M, 2) at most prm[E_STATIC_SPEED]) into
    `static` (B, M), the trigger's next state into `new_trigger`, the plans' ages (only the
    planning robots age: a robot's plan must not depend on its batch) into `new_age_s`, and
    `aim` (B, >= 2): the target (B, >= 2) where the robot does not plan, else `_follow`'s
    aim on its grid (`table`, `address`: PlanCache's). A planning robot whose plan is stale
    (`_stale_row`: none yet, target moved, off its grid, obstacles changed and REPLAN_S
    since) is marked in `stale` (B,) and left for the caller to plan again (rebuild_plans)
    and aim (aim_rows). The number of stale robots, or -1 when no robot plans."""
    hit = np.empty(max(int(prm[E_COUNT]), 1), dtype=np.int64)
    anyone = False
    count = 0
    for r in range(valid.shape[0]):
        links = False
        for j in range(valid.shape[1]):
            static[r, j] = valid[r, j] and math.hypot(velocity[r, j, 0],
                                                      velocity[r, j, 1]) <= prm[E_STATIC_SPEED]
            if valid[r, j] and parent_id(ids[r, j]) != ids[r, j]:
                links = True
        planned[r] = links
        on = _engage(r, pose, target, ellipses, static, prm, trigger, new_trigger, planned, hit)
        anyone = anyone or on
        for q in range(target.shape[1]):
            aim[r, q] = target[r, q]
        new_age_s[r] = age_s[r]
        stale[r] = False
        if not on:
            continue
        new_age_s[r] = age_s[r] + prm[E_DT]
        px, py, gx, gy = pose[r, 0], pose[r, 1], target[r, 0], target[r, 1]
        if _stale_row(r, new_age_s[r], ellipses, static, px, py, gx, gy, table, address):
            stale[r] = True
            count += 1
            continue
        _follow(r, px, py, gx, gy, prm, table, address, new_trigger, aim)
    return count if anyone else -1


@_kernel(types.void(I1, F2, F2, F1, F2, I2, F2W, F2W))
def aim_rows(rows: IntArray, pose: FloatArray, target: FloatArray, prm: FloatArray,
             table: FloatArray, address: IntArray, trigger: FloatArray, aim: FloatArray) -> None:
    """`_follow` for each robot of `rows` that has a plan, from `pose` (B, >= 2) to `target`
    (B, >= 2), into `aim` (B, >= 2) and `trigger`."""
    for r in rows:
        if address[r, A_DISTANCE] != 0:
            _follow(r, pose[r, 0], pose[r, 1], target[r, 0], target[r, 1], prm, table,
                    address, trigger, aim)


@_kernel(types.void(I1, F1, types.float64, F3, B2, F2, F2, F2, I2, F1W, B1W))
def age_rows(rows: IntArray, age_s: FloatArray, dt_s: float, ellipses: FloatArray,
             static: BoolArray, p: FloatArray, goal: FloatArray, table: FloatArray,
             address: IntArray, new_age_s: FloatArray, stale: BoolArray) -> None:
    """update_plans' compiled part: the ages one tick (dt_s) later (only `rows` age) into
    `new_age_s`, and which of `rows` must plan again (`_stale_row`) into `stale` (B,)."""
    for r in range(age_s.shape[0]):
        new_age_s[r] = age_s[r]
        stale[r] = False
    for r in rows:
        new_age_s[r] = age_s[r] + dt_s
        stale[r] = _stale_row(r, new_age_s[r], ellipses, static, p[r, 0], p[r, 1], goal[r, 0],
                              goal[r, 1], table, address)


class Grid(NamedTuple):
    """One robot's plan: the grid's corner `origin` (2,) and `cell_m`, the distance from
    each cell to the obstacles and the cost-to-go (N, N), and the static obstacles (K, 5) and
    the target (2,) it was made for (all C-contiguous float64: the compiled code reads them
    where they are)."""

    origin: FloatArray
    cell_m: float
    distance: FloatArray
    field: FloatArray
    obstacles: FloatArray
    goal: FloatArray


def _grid_row(grid: Grid) -> tuple[list[float], list[int]]:
    """A grid's row of PlanCache.grid_table and of grid_address (its arrays' addresses: each
    checked to be what the compiled code reads there)."""
    square, obstacles = (GRID_N, GRID_N), grid.obstacles
    for name, array, shape in (("distance", grid.distance, square), ("field", grid.field, square),
                               ("obstacles", obstacles, (obstacles.shape[0], 5))):
        if not (array.dtype == np.float64 and array.flags.c_contiguous and array.shape == shape):
            raise ValueError(f"plan.Grid.{name} must be a C-contiguous float64 array of shape "
                             f"{shape}, got {array.dtype} {array.shape}: make grids with "
                             "update_plans")
    return ([float(grid.origin[0]), float(grid.origin[1]), grid.cell_m, float(grid.goal[0]),
             float(grid.goal[1]), float(obstacles.shape[0])],
            [grid.distance.ctypes.data, grid.field.ctypes.data, obstacles.ctypes.data])


@dataclass(frozen=True)
class PlanCache:
    """Per robot (B rows): the time since its plan was made (`age_s` (B,)) and the plan
    (`grids`, None before the first). Rows are kept as a tuple so that a new plan replaces
    one row without copying the rest, and each row's key is its own obstacles (a batch's
    padding changes with the other robots' obstacle counts; a robot's plan must not).

    The compiled code (plan_tick, aim_rows) reads each grid where its arrays are:
    `grid_table` (B, N_GRID) holds each grid's numbers and `grid_address` (B, N_ADDRESS) the
    addresses of its arrays, both derived from `grids` (never passed in: __post_init__,
    take and the pickle and copy protocols make them again from the grids this cache
    holds, which keeps those arrays alive as long as the addresses are read). A cache's
    arrays are never written once another tick's cache holds them: every tick makes its
    own trigger and ages, and a new plan copies the table and addresses before it changes
    its rows; the grids' arrays are written only while the plan is made.

    `shared` maps what a grid is made from (its static obstacles, corner, cell, target and
    clearances: every input of rasterise and cost_to_go) to a grid some robot of the batch
    holds, so that robots that plan the same (the paired modes of a bench scene, from the
    same place on the same discoveries) make it once and read one copy: the same numbers,
    as they are the same inputs. Shared by the caches of one batch (take, with_state);
    rebuild_plans keeps only the grids still held."""

    age_s: FloatArray
    grids: tuple[Grid | None, ...]
    trigger: FloatArray  # (B, N_TRIGGER) engage_rows' state (T_* columns): engaged, the
    # target it is for, the nearest it came, the time since, and the aim of the last tick
    # (NaN: it did not plan)
    grid_table: FloatArray = field(init=False, repr=False)
    grid_address: IntArray = field(init=False, repr=False, compare=False)
    shared: dict[bytes, Grid] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        table, address = np.zeros((len(self.grids), N_GRID)), np.zeros(
            (len(self.grids), N_ADDRESS), dtype=np.int64)
        for r, grid in enumerate(self.grids):
            if grid is not None:
                table[r], address[r] = _grid_row(grid)
        object.__setattr__(self, "grid_table", table)
        object.__setattr__(self, "grid_address", address)
        object.__setattr__(self, "shared", {})

    def __reduce__(self) -> tuple[Any, ...]:
        # A copy or an unpickled cache holds other arrays: its addresses are made again.
        return PlanCache, (self.age_s, self.grids, self.trigger)

    @staticmethod
    def _of(age_s: FloatArray, grids: tuple[Grid | None, ...], trigger: FloatArray,
            table: FloatArray, address: IntArray, shared: dict[bytes, Grid]) -> PlanCache:
        """A cache without __init__ (no pass over the grids): only with the table and
        addresses of these very grids (a cache's own, or ones rebuild_plans updated)."""
        cache = object.__new__(PlanCache)
        cache.__dict__.update(age_s=age_s, grids=grids, trigger=trigger, grid_table=table,
                              grid_address=address, shared=shared)
        return cache

    @staticmethod
    def empty(batch: int) -> PlanCache:
        trigger = np.zeros((batch, N_TRIGGER))
        trigger[:, [T_GOAL_X, T_GOAL_Y, T_AIM_X, T_AIM_Y]] = np.nan
        return PlanCache._of(np.zeros(batch), (None,) * batch, trigger,
                             np.zeros((batch, N_GRID)), np.zeros((batch, N_ADDRESS), np.int64),
                             {})

    def with_state(self, age_s: FloatArray, trigger: FloatArray) -> PlanCache:
        """This cache's plans with another tick's ages and trigger."""
        return PlanCache._of(age_s, self.grids, trigger, self.grid_table, self.grid_address,
                             self.shared)

    def take(self, index: NDArray[np.int64]) -> PlanCache:
        grids = self.grids
        taken = tuple([grids[i] for i in np.asarray(index).tolist()])
        return PlanCache._of(self.age_s[index], taken, self.trigger[index],
                             self.grid_table[index], self.grid_address[index], self.shared)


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


def rebuild_plans(cache: PlanCache, rows: NDArray[np.int64], ellipses: FloatArray,
                  static: BoolArray, p: FloatArray, goal: FloatArray, cell_m: float,
                  core_m: float, soft_m: float) -> PlanCache:
    """The cache with the plans of `rows` made again (age 0) for their static obstacles
    (`ellipses` (B, M, 5) where `static` (B, M)), from p (B, >= 2) to goal (B, >= 2): the
    grid round them (_grid_for), its distances and weights (rasterise) and the cost-to-go
    from the goal (cost_to_go); or the grid another robot holds that was made from the same
    inputs (PlanCache.shared)."""
    age, grids = cache.age_s.copy(), list(cache.grids)
    table, address = cache.grid_table.copy(), cache.grid_address.copy()
    shared = cache.shared
    for r in np.asarray(rows).tolist():
        obstacles = np.ascontiguousarray(ellipses[r][static[r]], dtype=np.float64)
        here = np.array(p[r, :2], dtype=np.float64)
        there = np.array(goal[r, :2], dtype=np.float64)
        origin, cell = _grid_for(obstacles, here, there, cell_m, soft_m)
        # Every input of the grid, bit for bit (fixed-length numbers, then the obstacles).
        key = (np.array([cell, core_m, soft_m, origin[0], origin[1], there[0], there[1]])
               .tobytes() + obstacles.tobytes())
        grid = shared.get(key)
        if grid is None:
            distance, weight = np.empty((GRID_N, GRID_N)), np.empty((GRID_N, GRID_N))
            rasterise(obstacles, origin, cell, core_m, soft_m, distance, weight)
            field_ = np.empty((GRID_N, GRID_N))
            gi = min(max(int((there[1] - origin[1]) / cell), 0), GRID_N - 1)
            gj = min(max(int((there[0] - origin[0]) / cell), 0), GRID_N - 1)
            cost_to_go(weight, gi, gj, field_)
            grid = Grid(origin, cell, distance, field_, obstacles, there)
            shared[key] = grid
        grids[r] = grid
        table[r], address[r] = _grid_row(grid)
        age[r] = 0.0
    # Only the grids a robot still holds stay shared (the memory of one grid per robot).
    held = {id(g) for g in grids if g is not None}
    for key in [k for k, g in shared.items() if id(g) not in held]:
        del shared[key]
    return PlanCache._of(age, tuple(grids), cache.trigger, table, address, shared)


def update_plans(cache: PlanCache, rows: NDArray[np.int64], ellipses: FloatArray,
                 static: BoolArray, p: FloatArray, goal: FloatArray, cell_m: float,
                 core_m: float, soft_m: float, dt_s: float) -> PlanCache:
    """The cache one tick (dt_s) later, with the plans of `rows` made again where there is
    none, the target moved or the robot left its grid, and, at most every REPLAN_S, where
    their static obstacles (`ellipses` (B, M, 5) where `static` (B, M)) changed (in number,
    or one by more than _KEY_TOLERANCE_M). (The navigator does this inside plan_tick.)"""
    batch = cache.age_s.shape[0]
    age, stale = np.empty(batch), np.empty(batch, dtype=bool)
    rows = np.asarray(rows, dtype=np.int64)
    _call(age_rows, rows, cache.age_s, dt_s, ellipses, static, p, goal, cache.grid_table,
          cache.grid_address, age, stale)
    return rebuild_plans(cache.with_state(age, cache.trigger), np.nonzero(stale)[0], ellipses,
                         static, p, goal, cell_m, core_m, soft_m)


def aim_points(cache: PlanCache, rows: NDArray[np.int64], p: FloatArray, goal: FloatArray,
               lookahead_m: float, clear_m: float) -> FloatArray:
    """The aim point (B, 2) of each robot of `rows` (others: their goal), without the lag."""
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
    view): theta_d would jump with it, and w by K_p times that. (The navigator does this
    inside plan_tick.)"""
    out = np.array(goal, dtype=np.float64, copy=True)
    prm = np.zeros(N_PLAN_PARAMS)
    prm[[E_LOOKAHEAD, E_CLEAR, E_DT]] = lookahead_m, clear_m, dt_s
    _call(aim_rows, np.asarray(rows, dtype=np.int64), p, goal, prm, cache.grid_table,
          cache.grid_address, cache.trigger, out)
    return out
