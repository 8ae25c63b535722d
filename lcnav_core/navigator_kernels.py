"""The navigator's compiled kernel (`lcnav_core.navigator` states the method, SPEC §3).

Why compiled: one navigator step is a few hundred scalar operations per robot and obstacle;
numpy spent its fixed cost (~1 us a call) on several hundred calls whatever the batch size,
so one robot took ~400 us. `navigator_kernel` loops over the robots of the batch and, per
robot, calls one helper per SPEC step in SPEC order; each robot's result depends on its own
inputs only, so a lone robot equals the same robot inside any batch, bit for bit.

The arithmetic follows the numpy formulation it replaced operation for operation (the same
expressions in the same order, `x**3.0` as numpy's pow). Checked against it on every tick
of closed-loop runs of every family, the discrete outcomes (controller, obstacle, direction,
phase, events, filter codes) were identical and the floats within 3e-14: numpy's 2 x 2
matmul (BLAS, fused multiply-adds) and its pairwise sums round differently in the last bit.
Parameters come in one float vector (`navigator_vector`, indices below); lcnav's additions
arrive already gated by `method` (0 when method = paper).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import types

from lcnav_core.chains import parent_id
from lcnav_core.codes import (  # the codes the kernel writes (with their names there)
    ATTRACTION,
    AVOIDANCE,
    EVENT_CONTROLLER,
    EVENT_OBSTACLE,
    EVENT_REPULSIVE,
    EVENT_SETPOINT_JUMP,
    EVENT_TARGET,
    PHASE_ATTRACTIVE,
    PHASE_NONE,
    PHASE_REPULSIVE,
    REACHED,
)
from lcnav_core.grouping import apply_groups, level, point_distance, update_groups
from lcnav_core.kernels import B1, B2, B2W, B3, B3W, F1, F1W, F2, F2W, F3, F3W, I1, I2, I2W
from lcnav_core.kernels import helper as _helper
from lcnav_core.kernels import kernel as _kernel
from lcnav_core.safety_kernels import KAPPA, STUCK_V, filter_robot, filter_scratch
from lcnav_core.world_kernels import radius_towards

# Indices into the parameter vector (navigator.navigator_vector()).
(DT, R_R, V_MAX, W_MAX, K_V, K_P, MARGIN, INFLUENCE, XI, XI_REP, MU, SAFETY_P, T_MAX, EPS,
 JUMP_CENTRE, JUMP_AXIS, LCNAV, INSIDE_FIRST, SCOPE_DEEPEST, ELLIPTIC, FILTER_ON, GROUPS,
 DWELL, YIELD, MOVER_HORIZON, STALL_REVERSE, CHAINS, END_GAP, GROUP_GAP, PLAN_STATIC_SPEED,
 YIELD_CLEAR, CAR_APPROACH, GEAR_DWELL, SPEED_FULL, SPEED_FLOOR, START_FULL) = range(36)
N_PARAMS = 36

STALL_SPEED_M_S = 0.05  # slower than this while the method asks for more: held still
STALL_ASKED_M_S = 0.2  # ... and the method asks for more than this

# Rows of the kernel's outputs (navigator.navigator_step names them).
(O_V_NOM, O_W_NOM, O_V, O_W, O_G_V, O_G_W, O_HORIZON, O_LYAPUNOV, O_THETA_D, O_THETA_D_DOT,
 O_THETA_E, O_DELTA, O_V_METHOD, O_W_METHOD, O_H_MIN, O_GROWTH, O_AMP_V, O_AMP_W, O_HELD,
 O_STALLED, O_GEAR) = range(21)
N_OUT_F = 21
(O_CONTROLLER, O_AVOIDED_ID, O_AVOIDED_INDEX, O_DIRECTION, O_PHASE, O_EVENTS,
 O_FILTER_CODE) = range(7)
N_OUT_I = 7
O_STABILITY_OK, O_FILTER_OK, O_STARTED, O_UNDER_WAY = range(4)
N_OUT_B = 4

_TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------------------------
# Geometry of one point and one ellipse (lcnav_core.geometry, for scalars)
# --------------------------------------------------------------------------------------------


@_helper
def wrap_angle(angle: float) -> float:
    """Wrap to (-pi, pi] (geometry.wrap_angle: Python's float modulo is numpy's, then
    -pi -> pi)."""
    wrapped = (angle + math.pi) % _TWO_PI - math.pi
    return math.pi if wrapped == -math.pi else wrapped


@_helper
def principal(px: float, py: float, e: np.ndarray) -> tuple[float, float]:
    """The point in the ellipse e = (h, k, A, B, Omega)'s principal frame: R(-Omega)(p - c)."""
    c, s = math.cos(e[4]), math.sin(e[4])
    dx, dy = px - e[0], py - e[1]
    return c * dx + s * dy, -s * dx + c * dy


@_helper
def segment_meets(x0: float, y0: float, x1: float, y1: float, h: float, k: float, a: float,
                  b: float, om: float) -> bool:
    """Whether the closed segment [p0, p1] meets the closed ellipse (its disc): in the scaled
    principal frame the ellipse is the unit disc, met iff the segment's closest point to the
    origin has norm <= 1 (also when the segment starts inside)."""
    c, s = math.cos(om), math.sin(om)
    dx0, dy0, dx1, dy1 = x0 - h, y0 - k, x1 - h, y1 - k
    u0x, u0y = (c * dx0 + s * dy0) / a, (-s * dx0 + c * dy0) / b
    u1x, u1y = (c * dx1 + s * dy1) / a, (-s * dx1 + c * dy1) / b
    dx, dy = u1x - u0x, u1y - u0y
    dd = dx * dx + dy * dy
    t = -(u0x * dx + u0y * dy) / (dd if dd > 0.0 else 1.0)
    t = min(max(t, 0.0), 1.0)
    cx, cy = u0x + t * dx, u0y + t * dy
    return cx * cx + cy * cy <= 1.0


# --------------------------------------------------------------------------------------------
# Before SPEC step 1: the obstacles lcnav chooses from (the choice view)
# --------------------------------------------------------------------------------------------


@_helper
def swept(view: np.ndarray, j: int, vx: float, vy: float, horizon_s: float) -> bool:
    """A moving obstacle (speed > 1 cm/s), row j of `view` (N, 5), replaced by the ellipse
    swept by its next `horizon_s` of motion: centred half-way, the axis along the velocity
    grown by half the travel; False (the row untouched) for a static one. (Indexed by row,
    here and in the helpers below, never through a view of the row: each view costs two
    atomic reference counts, which cost more than a step's arithmetic on the row.)"""
    speed = math.hypot(vx, vy)
    if not speed > 0.01:
        return False
    half = 0.5 * speed * horizon_s
    heading = math.atan2(vy, vx)
    # The obstacle's extent along and across its heading (its support function).
    rel = heading - view[j, 4]
    along = math.hypot(view[j, 2] * math.cos(rel), view[j, 3] * math.sin(rel))
    across = math.hypot(view[j, 2] * math.sin(rel), view[j, 3] * math.cos(rel))
    a, b = along + half, across
    view[j, 0], view[j, 1] = view[j, 0] + 0.5 * vx * horizon_s, view[j, 1] + 0.5 * vy * horizon_s
    view[j, 2], view[j, 3] = max(a, b), min(a, b)
    view[j, 4] = heading if a >= b else heading + 0.5 * math.pi
    return True


@_helper
def choice_view(ellipses: np.ndarray, valid: np.ndarray, ids: np.ndarray,
                velocity: np.ndarray, root: np.ndarray, members: np.ndarray,
                group: np.ndarray, grouped: bool, px: float, py: float, tx: float, ty: float,
                was_avoiding: bool, avoided_id: int, held_s: float, avoided_ellipse: np.ndarray,
                prm: np.ndarray, view_e: np.ndarray, view_v: np.ndarray, view_i: np.ndarray,
                view_vel: np.ndarray, moving: np.ndarray) -> None:
    """The obstacles steps 1-12 choose from and circle, into the view_* rows (M + 1 slots):
    groups as one (`grouped`: the cache rows root, members, group are this tick's), movers
    as the ellipse their next mover_horizon_s sweeps, and in the last slot the avoided
    obstacle held under its id for the dwell when it has left the view (an estimate dropped
    or merged, a group formed or broken), so that the choice cannot change more than once per
    dwell."""
    m = valid.shape[0]
    for j in range(m):  # loops: numba's slice assignments cost more than these copies
        for q in range(5):
            view_e[j, q] = ellipses[j, q]
        view_v[j], view_i[j] = valid[j], ids[j]
        view_vel[j, 0], view_vel[j, 1] = velocity[j, 0], velocity[j, 1]
    if grouped:
        apply_groups(root, members, group, px, py, tx, ty, prm[INFLUENCE], view_e, view_v,
                     view_i, ids)
    for j in range(m + 1):
        moving[j] = False
    if prm[MOVER_HORIZON] > 0.0:
        for j in range(m):
            moving[j] = swept(view_e, j, view_vel[j, 0], view_vel[j, 1], prm[MOVER_HORIZON])
    view_v[m], view_i[m] = False, avoided_id
    for q in range(5):
        view_e[m, q] = avoided_ellipse[q]
    view_vel[m, 0], view_vel[m, 1] = 0.0, 0.0
    if prm[DWELL] > 0.0 and was_avoiding and avoided_id >= 0 and held_s < prm[DWELL] - 1e-9:
        present = False
        for j in range(m):
            present = present or (view_v[j] and view_i[j] == avoided_id)
        view_v[m] = not present


# --------------------------------------------------------------------------------------------
# SPEC §3 steps 1-15, one robot
# --------------------------------------------------------------------------------------------


@_helper
def influence_ellipses(view_e: np.ndarray, n: int, influence_m: float, ei: np.ndarray) -> None:
    """Step 1: the ellipses of influence, same centre and tilt, axes + R_R + Margin."""
    for j in range(n):
        ei[j, 0], ei[j, 1], ei[j, 4] = view_e[j, 0], view_e[j, 1], view_e[j, 4]
        ei[j, 2] = view_e[j, 2] + influence_m
        ei[j, 3] = view_e[j, 3] + influence_m


@_helper
def constrained_obstacles(view_e: np.ndarray, view_v: np.ndarray, ei: np.ndarray, n: int,
                          px: float, py: float, tx: float, ty: float, target_r: float,
                          d_target: float, prm: np.ndarray, constrained: np.ndarray) -> bool:
    """Step 2: obstacle j is constrained when the segment robot -> target meets EI_j.
    lcnav's target yield: a target inside an EI makes that obstacle constrain only if the
    straight path, up to where the target is reached (R_T short of it), meets the obstacle
    grown by R_R + target_yield_clear_m: the hierarchy intends attraction whenever the
    obstacle does not stand on the way. The clearance is more than the safety layer keeps,
    so that the layer never holds the robot still on a path that grazes the obstacle (it
    did so, in attraction, until the timeout). Returns whether any is constrained."""
    short = min(max(1.0 - target_r / max(d_target, 1e-12), 0.0), 1.0)
    ax, ay = px + short * (tx - px), py + short * (ty - py)
    found = False
    for j in range(n):
        c = view_v[j] and segment_meets(px, py, tx, ty, ei[j, 0], ei[j, 1], ei[j, 2],
                                        ei[j, 3], ei[j, 4])
        if c and prm[YIELD] > 0.0 and level(tx, ty, ei[j, 0], ei[j, 1], ei[j, 2], ei[j, 3],
                                            ei[j, 4]) <= 1.0:
            grow = prm[R_R] + prm[YIELD_CLEAR]
            c = segment_meets(px, py, ax, ay, view_e[j, 0], view_e[j, 1], view_e[j, 2] + grow,
                              view_e[j, 3] + grow, view_e[j, 4])
        constrained[j] = c
        found = found or c
    return found


@_helper
def penetrations(view_e: np.ndarray, view_v: np.ndarray, ei: np.ndarray, n: int, px: float,
                 py: float, d_ro: np.ndarray, delta: np.ndarray) -> None:
    """D_RO = |p - c_j| (step 4) and the penetration delta = D_OE - D_RO (step 13) of every
    obstacle of the view; delta is -inf on padding."""
    for j in range(n):
        d_ro[j] = math.hypot(px - view_e[j, 0], py - view_e[j, 1])
        delta[j] = (radius_towards(px, py, ei[j, 0], ei[j, 1], ei[j, 2], ei[j, 3], ei[j, 4])
                    - d_ro[j] if view_v[j] else -math.inf)


@_helper
def choose_obstacle(candidates: np.ndarray, d_ro: np.ndarray, view_e: np.ndarray, n: int,
                    px: float, py: float, tx: float, ty: float) -> int:
    """Step 4: the closest candidate; ties by distance from the centre to the line
    robot-target, then by target-obstacle distance (slot 0 when there is none)."""
    best1 = math.inf
    for j in range(n):
        if candidates[j]:
            best1 = min(best1, d_ro[j])
    lx, ly = tx - px, ty - py
    line_len = max(math.hypot(lx, ly), 1e-12)
    best2 = math.inf
    for j in range(n):
        if candidates[j] and d_ro[j] <= best1 * (1.0 + 1e-12):
            rx, ry = view_e[j, 0] - px, view_e[j, 1] - py
            best2 = min(best2, abs(lx * ry - ly * rx) / line_len)
    chosen, best3 = 0, math.inf
    for j in range(n):
        if candidates[j] and d_ro[j] <= best1 * (1.0 + 1e-12):
            rx, ry = view_e[j, 0] - px, view_e[j, 1] - py
            if abs(lx * ry - ly * rx) / line_len <= best2 * (1.0 + 1e-12) + 1e-15:
                d = math.hypot(view_e[j, 0] - tx, view_e[j, 1] - ty)
                if d < best3:
                    chosen, best3 = j, d
    return chosen


@_helper
def avoided_obstacle(view_v: np.ndarray, view_e: np.ndarray, view_i: np.ndarray,
                     constrained: np.ndarray, n: int, avoiding: bool, was_avoiding: bool,
                     d_ro: np.ndarray, delta: np.ndarray, px: float, py: float, tx: float,
                     ty: float, avoided_id: int, held_s: float, prm: np.ndarray,
                     candidates: np.ndarray) -> int:
    """Step 4: the slot of the obstacle to avoid, re-chosen every tick: the closest
    constrained one (ties in `choose_obstacle`). With `inside_first` (choice), when the robot
    is already inside some EIs the deepest penetration (largest delta) is avoided: the
    distance to a centre says little about a long ellipse the robot is cutting into, and
    between two obstacles whose EIs overlap the nearest centre is often the wrong one. lcnav's
    dwell: the avoided obstacle is kept for at least switch_dwell_s while it is still in the
    view, so the choice cannot chatter between neighbours (at most 1 / dwell switches a
    second); the safety layer guards the others meanwhile."""
    any_inside, deepest, deepest_delta = False, 0, -math.inf
    if prm[INSIDE_FIRST] > 0.0:
        for j in range(n):
            if constrained[j] and delta[j] > 0.0:
                any_inside = True
                if delta[j] > deepest_delta:
                    deepest, deepest_delta = j, delta[j]
    for j in range(n):
        candidates[j] = constrained[j] and (delta[j] > 0.0 or not any_inside)
    chosen = deepest if any_inside else choose_obstacle(candidates, d_ro, view_e, n, px, py,
                                                        tx, ty)
    if prm[DWELL] > 0.0 and avoiding and was_avoiding and avoided_id >= 0 and (
            held_s < prm[DWELL] - 1e-9):
        for j in range(n):
            if view_v[j] and view_i[j] == avoided_id:
                return j
    return chosen


@_helper
def decision_frame(cx: float, cy: float, tx: float, ty: float, px: float,
                   py: float) -> tuple[float, float, float, float]:
    """Step 5: the avoided obstacle's decision frame, origin at its centre, X_O toward the
    target: the X_O unit vector (ux, uy) and the robot's (x_O, y_O) in it."""
    ux, uy = tx - cx, ty - cy
    norm = max(math.hypot(ux, uy), 1e-12)
    ux, uy = ux / norm, uy / norm
    rx, ry = px - cx, py - cy
    return ux, uy, ux * rx + uy * ry, ux * ry - uy * rx


@_helper
def behind_mover(fresh: int, vx: float, vy: float, ux: float, uy: float) -> int:
    """Step 6, lcnav's mover rule: a mover is passed behind, on the side of the decision
    frame its velocity leaves (clockwise passes on the left of the line obstacle -> target,
    Y_O > 0). Only a mover crossing the way (its heading over 30 degrees off the line) has a
    "behind"; one coming head-on or going away keeps the position rule `fresh`."""
    speed = max(math.hypot(vx, vy), 1e-12)
    behind = -(ux * vy - uy * vx) / speed  # Y_O of -v
    if abs(behind) > 0.5:
        return 1 if behind >= 0.0 else -1
    return fresh


@_helper
def toward_nearer_end(view_e: np.ndarray, view_v: np.ndarray, view_i: np.ndarray, n: int,
                      chain: int, link: np.ndarray, px: float, py: float, tx: float,
                      ty: float, ux: float, uy: float, fallback: int, gap_m: float) -> int:
    """The direction that goes round the chain `chain` (whose chosen link is `link` (5,)) by
    the end of its known links with the shorter way robot -> end -> target; (ux, uy) is the
    decision frame's X axis (link centre -> target). An end within `gap_m` of another
    obstacle is closed (a wall's end at a corner is no way round); with both closed,
    `fallback`."""
    ax, ay = math.cos(link[4]), math.sin(link[4])
    reach_lo, reach_hi = math.inf, -math.inf
    for j in range(n):
        if view_v[j] and parent_id(view_i[j]) == chain:
            along = (view_e[j, 0] - link[0]) * ax + (view_e[j, 1] - link[1]) * ay
            reach_hi = max(reach_hi, along + view_e[j, 2])
            reach_lo = min(reach_lo, along - view_e[j, 2])
    best_way, best_x, best_y = math.inf, 0.0, 0.0
    for reach in (reach_lo, reach_hi):
        ex, ey = link[0] + reach * ax, link[1] + reach * ay
        way = math.hypot(ex - px, ey - py) + math.hypot(ex - tx, ey - ty)
        for j in range(n):
            if (view_v[j] and parent_id(view_i[j]) != chain
                    and point_distance(ex, ey, view_e[j]) < gap_m):
                way = math.inf
                break
        if way < best_way:
            best_way, best_x, best_y = way, ex, ey
    if best_way == math.inf:
        return fallback
    side = ux * (best_y - link[1]) - uy * (best_x - link[0])  # its Y_O
    return 1 if side >= 0.0 else -1


@_helper
def chain_direction(view_e: np.ndarray, view_v: np.ndarray, view_i: np.ndarray, n: int,
                    slot: int, avoiding: bool, was_avoiding: bool, delta: np.ndarray,
                    fresh: int, ux: float, uy: float, px: float, py: float, tx: float,
                    ty: float, avoided_id: int, direction: int,
                    prm: np.ndarray) -> tuple[int, bool]:
    """Step 6, lcnav's chain rule: a wall (a chain's link, lcnav_core.chains) newly avoided
    is gone round toward the end of its known part that makes the shorter way to the target
    (TangentBug's rule), not by the side the robot is on; the memory is kept along the chain
    and chosen afresh on reaching another one, unless the robot is still within the EI of
    the wall it followed (a corridor, a corner: between two walls the choice alternates,
    and re-deciding each time loops). Returns the fresh direction and whether the memory
    holds."""
    chosen_parent = parent_id(view_i[slot])
    new_chain = avoiding and chosen_parent != view_i[slot] and not (
        was_avoiding and parent_id(avoided_id) == chosen_parent)
    if new_chain and was_avoiding:
        for j in range(n):
            if view_v[j] and view_i[j] == avoided_id and delta[j] > 0.0:
                new_chain = False
    if not new_chain:
        return fresh, was_avoiding
    toward = toward_nearer_end(view_e, view_v, view_i, n, chosen_parent, view_e[slot], px, py,
                               tx, ty, ux, uy, direction if was_avoiding else fresh,
                               prm[END_GAP])
    return toward, False


@_helper
def choose_direction(view_e: np.ndarray, view_v: np.ndarray, view_i: np.ndarray,
                     view_vel: np.ndarray, moving: np.ndarray, n: int, slot: int,
                     avoiding: bool, was_avoiding: bool, delta: np.ndarray, ux: float,
                     uy: float, y_o: float, px: float, py: float, tx: float, ty: float,
                     avoided_id: int, direction: int, stalled_s: float,
                     prm: np.ndarray) -> int:
    """Step 6: the direction of rotation, +1 clockwise, -1 counter-clockwise, 0 when not
    avoiding. The previous direction is kept while avoidance goes on (the anti-deadlock
    memory); a fresh one is clockwise when y_O >= 0. lcnav's additions: the mover rule
    (`behind_mover`), the chain rule (`chain_direction`) and the stall reversal: held
    still by the safety layer for stall_reverse_s, the cycle leads into a corner the layer
    will not enter, and going round the other way is the only way out a reactive method has."""
    fresh = 1 if y_o >= 0.0 else -1
    if prm[MOVER_HORIZON] > 0.0 and moving[slot]:
        fresh = behind_mover(fresh, view_vel[slot, 0], view_vel[slot, 1], ux, uy)
    keep = was_avoiding
    if prm[CHAINS] > 0.0:
        fresh, keep = chain_direction(view_e, view_v, view_i, n, slot, avoiding, was_avoiding,
                                      delta, fresh, ux, uy, px, py, tx, ty, avoided_id,
                                      direction, prm)
    if not avoiding:
        return 0
    chosen = direction if keep else fresh
    if (prm[LCNAV] > 0.0 and prm[STALL_REVERSE] > 0.0 and keep
            and stalled_s >= prm[STALL_REVERSE]):
        return -chosen
    return chosen


@_helper
def cycle_phase(avoiding: bool, same_obstacle: bool, x_o: float, phase_prev: int,
                growth_prev: float, prm: np.ndarray) -> tuple[int, bool, float]:
    """Step 7: attractive while x_O <= 0 (the limit cycle's axes those of the EI minus xi);
    repulsive once x_O > 0, kept for as long as the same obstacle is avoided, with both axes
    growing at xi_rep. Returns the PHASE_* code, whether repulsive, and the growth so far."""
    was_repulsive = same_obstacle and phase_prev == PHASE_REPULSIVE
    repulsive = avoiding and (was_repulsive or x_o > 0.0)
    growth = growth_prev + prm[XI_REP] * prm[DT] if was_repulsive else 0.0
    if not repulsive:
        growth = 0.0
    if not avoiding:
        return PHASE_NONE, repulsive, growth
    return (PHASE_REPULSIVE if repulsive else PHASE_ATTRACTIVE), repulsive, growth


@_helper
def limit_cycle(px: float, py: float, vx: float, vy: float, h: float, k: float, a: float,
                b: float, om: float, m: float, mu: float, axis_rate: float, elliptic: bool,
                ) -> tuple[float, float]:
    """Steps 8-9 under avoidance: theta_d = the heading of the limit cycle's field (eqs 7, 8,
    12; lcnav_core.limit_cycle states the "elliptic" and "paper" forms) at p, and its
    analytic time derivative along the relative velocity (vx, vy) (the robot's, minus the
    obstacle's own), with the explicit term while the axes grow at `axis_rate`."""
    kx, ky = (a / b, b / a) if elliptic else (1.0, 1.0)
    c, s = math.cos(om), math.sin(om)
    dx, dy = px - h, py - k
    x, y = c * dx + s * dy, -s * dx + c * dy
    g = 1.0 - (x / a) ** 2 - (y / b) ** 2
    fsx, fsy = m * kx * y + mu * x * g, -m * ky * x + mu * y * g
    fx, fy = c * fsx - s * fsy, s * fsx + c * fsy
    # The Jacobian in the principal frame, rotated to the world's: R js R^T.
    gx, gy = -2.0 * x / a**2, -2.0 * y / b**2
    j00, j01 = mu * (g + x * gx), m * kx + mu * x * gy
    j10, j11 = -m * ky + mu * y * gx, mu * (g + y * gy)
    r00, r01 = c * j00 + -s * j10, c * j01 + -s * j11  # R js
    r10, r11 = s * j00 + c * j10, s * j01 + c * j11
    w00, w01 = r00 * c + r01 * -s, r00 * s + r01 * c  # (R js) R^T
    w10, w11 = r10 * c + r11 * -s, r10 * s + r11 * c
    # d f / d t while both axes grow (limit_cycle.field_axis_rate).
    dg_dt = (2.0 * x**2 / a**3.0 + 2.0 * y**2 / b**3.0) * axis_rate
    dfx, dfy = mu * x * dg_dt, mu * y * dg_dt
    if elliptic:
        dfx = dfx + m * y * axis_rate * (b - a) / b**2
        dfy = dfy - m * x * axis_rate * (a - b) / a**2
    tx, ty = c * dfx - s * dfy, s * dfx + c * dfy
    df_x = w00 * vx + w01 * vy + tx
    df_y = w10 * vx + w11 * vy + ty
    n2 = fx**2 + fy**2
    rate = (fx * df_y - fy * df_x) / n2 if n2 > 0.0 else 0.0
    return math.atan2(fy, fx), rate


@_helper
def heading_factor(theta_e: float, starting: bool, prm: np.ndarray) -> float:
    """Step 10's slowing for the heading error: eq 9's cos(theta_e) under the printed method
    (SPEED_FULL < 0). lcnav's speed profile (speed_full_heading_rad = f, speed_floor = s):
    1 up to |theta_e| = f, then a raised cosine down to s at |theta_e| = pi,
    s + (1 - s) (1 + cos(pi (|theta_e| - f) / (pi - f))) / 2 (f = 0, s = -1 is cos(theta_e)),
    so that the short heading errors of a set-point switch do not dip the speed. lcnav's
    start (`starting`): 1 while the robot turns toward its first set-point."""
    if starting:
        return 1.0
    full = float(prm[SPEED_FULL])
    if full < 0.0:
        return math.cos(theta_e)
    err = abs(theta_e)
    if err <= full:
        return 1.0
    floor = float(prm[SPEED_FLOOR])
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * (err - full)
                                                          / (math.pi - full)))


@_helper
def nominal_command(theta_e: float, theta_d_dot: float, dist: float, reached: bool,
                    starting: bool, prm: np.ndarray) -> tuple[float, float]:
    """Step 10 (eq 9): v = v_max exp(-K_v/d) cos(theta_e), w = theta_d_dot + K_p theta_e, with
    d the target distance under attraction and D_RO under avoidance; 0 once the target is
    reached. lcnav's speed profile replaces cos(theta_e) (`heading_factor`)."""
    if reached:
        return 0.0, 0.0
    factor = heading_factor(theta_e, starting, prm)
    v = prm[V_MAX] * math.exp(-prm[K_V] / max(dist, 1e-12)) * factor
    return v, theta_d_dot + prm[K_P] * theta_e


#: Leaving the turning circle: the target must be this much beyond its edge (m) before a car
#: that backed or drove straight away from it turns onto it again (hysteresis).
CAR_EXIT_M = 0.1


@_helper
def car_approach(px: float, py: float, theta: float, tx: float, ty: float, target_r: float,
                 theta_e: float, dist: float, v_prev: float, w_prev: float, kappa: float,
                 v_nom: float, w_nom: float, prm: np.ndarray) -> tuple[float, float]:
    """lcnav's car-like approach to a target under attraction (after step 10). A target inside
    the minimum turning circle on its side (centre R_min to that side of the robot, the target
    nearer to it than R_min - R_T) is on no path the car can turn onto: eq 9 asks for a turn in
    place at about zero speed, and the vehicle's limits then picked forward or reverse by
    that speed's sign, which flipped every tick (+-0.45 m/s for tens of seconds). The car drives
    straight away from it instead, backwards when the target is ahead, forwards when it is
    behind, until the target is CAR_EXIT_M beyond the circle's edge (the hysteresis: while the
    last command was this straight move); eq 9 then turns it onto the target. Returns the
    command (v, w): eq 9's where the target is within reach."""
    r_min = 1.0 / kappa
    side = 1.0 if theta_e >= 0.0 else -1.0
    cx, cy = px - side * r_min * math.sin(theta), py + side * r_min * math.cos(theta)
    gap = r_min - target_r - math.hypot(tx - cx, ty - cy)  # > 0: inside, out of reach
    away = -1.0 if math.cos(theta_e) >= 0.0 else 1.0
    going = w_prev == 0.0 and v_prev * away > 0.0  # the last tick was this straight move
    if gap > 0.0 or (going and gap > -CAR_EXIT_M):
        speed = 0.5 * prm[V_MAX] * math.exp(-prm[K_V] / max(dist, 1e-12))
        return away * speed, 0.0
    return v_nom, w_nom


@_helper
def gear_time(gear_s: float, v: float, dt: float) -> float:
    """How long the robot has driven its way after a tick at speed v (+ forward, - backward),
    counted from its last change of way; a standstill (|v| <= STUCK_V) changes nothing."""
    if v > STUCK_V:
        return gear_s + dt if gear_s > 0.0 else dt
    if v < -STUCK_V:
        return gear_s - dt if gear_s < 0.0 else -dt
    return gear_s


@_helper
def switch_events(started: bool, controller: int, controller_prev: int, reached: bool,
                  avoiding: bool, was_avoiding: bool, same_obstacle: bool, repulsive: bool,
                  phase_prev: int, avoided_id: int, avoided_id_prev: int, e: np.ndarray,
                  e_prev: np.ndarray, tx: float, ty: float, target_prev: np.ndarray,
                  prm: np.ndarray) -> int:
    """Step 12: the switch events of this tick as EVENT_* bits: the controller changes, the
    avoided obstacle changes, the phase turns repulsive, the avoided ellipse jumps (centre
    by more than jump_centre_m or an axis by more than jump_axis_m), the target moves. None
    on the first tick, which has no previous command to continue."""
    events = 0
    if started and controller != controller_prev and not reached:
        events += EVENT_CONTROLLER
    if started and was_avoiding and avoiding and avoided_id != avoided_id_prev:
        events += EVENT_OBSTACLE
    if same_obstacle and avoiding and repulsive and phase_prev == PHASE_ATTRACTIVE:
        events += EVENT_REPULSIVE
    if same_obstacle and avoiding and (
            math.hypot(abs(e[0] - e_prev[0]), abs(e[1] - e_prev[1])) > prm[JUMP_CENTRE]
            or max(abs(e[2] - e_prev[2]), abs(e[3] - e_prev[3])) > prm[JUMP_AXIS]):
        events += EVENT_SETPOINT_JUMP
    if started and not reached and math.hypot(tx - target_prev[0],
                                              ty - target_prev[1]) > 1e-9:
        events += EVENT_TARGET
    return events


@_helper
def safety_horizon(delta_m: float, prm: np.ndarray) -> float:
    """T(delta) of the safety mode (eq 18): T_max outside, linear to 0 at p Margin, eps beyond."""
    depth, eps = prm[SAFETY_P] * prm[MARGIN], prm[EPS]
    if delta_m > depth:
        return float(eps)
    return float(max(prm[T_MAX] * (1.0 - max(delta_m, 0.0) / depth), eps))


@_helper
def deepest_penetration(ellipses: np.ndarray, valid: np.ndarray, r: int, px: float, py: float,
                        influence_m: float) -> float:
    """Step 13, scope "deepest" (choice): the largest delta over robot r's perceived
    obstacles (ellipses (B, M, 5) where valid (B, M); the members' own ellipses, not their
    group's or their swept ones); -inf with none."""
    deepest = -math.inf
    for j in range(valid.shape[1]):
        if valid[r, j]:
            h, k = ellipses[r, j, 0], ellipses[r, j, 1]
            d = (radius_towards(px, py, h, k, ellipses[r, j, 2] + influence_m,
                                ellipses[r, j, 3] + influence_m, ellipses[r, j, 4])
                 - math.hypot(px - h, py - k))
            deepest = max(deepest, d)
    return deepest


@_helper
def adaptive_term(g_prev: float, amp_prev: float, applied_prev: float, nominal: float,
                  event: bool, horizon_s: float, off: bool,
                  prm: np.ndarray) -> tuple[float, float]:
    """Step 11 for one command u: G_u and the |A_u| it decays from. At an event
    G_u = A_u = u_applied(t0 - dt) - u_nominal(t0) (0 when |A_u| <= eps); otherwise the last
    G_u decays step-wise, G_k = G_{k-1} exp(ln(eps/|A_u|) dt / T_k), so that a changing T
    stays monotone, and is over once below eps. `off`: G_u = 0 (reached, AF off)."""
    eps = prm[EPS]
    start = applied_prev - nominal
    amp_new = abs(start)
    ratio = eps / max(amp_prev, eps)
    decayed = g_prev * math.exp(math.log(ratio) * prm[DT] / horizon_s)
    # |G| reaches eps at t0 + T (kept on that tick, SPEC §3.11); below eps it is over.
    if abs(decayed) < eps * (1.0 - 1e-9):
        decayed = 0.0
    if event:
        g, amp = (start if amp_new > eps else 0.0), amp_new
    else:
        g, amp = decayed, amp_prev
    return (0.0 if off else g), amp


@_helper
def stability_monitor(theta_e: float, w_offset: float, k_p: float) -> bool:
    """Step 14 (eqs 15-17): whether K_p > -w_offset / theta_e holds (theta_e = 0 holds)."""
    return theta_e == 0.0 or k_p * theta_e**2 + w_offset * theta_e > 0.0


# --------------------------------------------------------------------------------------------
# The batch
# --------------------------------------------------------------------------------------------


def plan_static_speed(params: Any) -> float:
    """The speed (m/s) up to which a planning robot counts an obstacle as static: as the
    safety layer does, filter_mover_min_speed_m_s (an estimate of a static obstacle reads up
    to that; 1 cm/s at least)."""
    return max(0.01, float(params.filter_mover_min_speed_m_s))


@_kernel(types.void(F1, F1, F1W))
def safety_horizon_kernel(delta_m: np.ndarray, prm: np.ndarray, out: np.ndarray) -> None:
    """`safety_horizon` of each penetration (navigator.safety_horizon)."""
    for j in range(delta_m.shape[0]):
        out[j] = safety_horizon(delta_m[j], prm)


NAVIGATOR_SIGNATURE = types.void(
    F2, F3, B2, I2, F3, F2, F2, B1, B1, B1, F3, B2, F1, F1,  # inputs, parameters
    I1, I1, I1, I1, F1, F2, F2, F1, F1, F1, F1, F1, F1, B1, F1, F1, F1, B1,  # the state
    types.boolean, F3, B2, I2, B2, B3, F3, B3,  # the group cache
    F2W, I2W, B2W, F2W, F2W, F2W, F2W,  # outputs
    F3W, B2W, I2W, B2W, B3W, F3W, B3W)  # the new group cache


@_kernel(NAVIGATOR_SIGNATURE)
def navigator_kernel(pose: np.ndarray, ellipses: np.ndarray, valid: np.ndarray,
                     ids: np.ndarray, velocity: np.ndarray, target: np.ndarray,
                     aim: np.ndarray, planned: np.ndarray,
                     adaptive: np.ndarray, safety: np.ndarray, scan: np.ndarray,
                     scan_valid: np.ndarray, prm: np.ndarray, lim: np.ndarray,
                     s_controller: np.ndarray, s_avoided_id: np.ndarray,
                     s_direction: np.ndarray, s_phase: np.ndarray, s_growth: np.ndarray,
                     s_avoided_e: np.ndarray, s_target: np.ndarray, s_v: np.ndarray,
                     s_w: np.ndarray, s_g_v: np.ndarray, s_g_w: np.ndarray,
                     s_amp_v: np.ndarray, s_amp_w: np.ndarray, s_started: np.ndarray,
                     s_held: np.ndarray, s_stalled: np.ndarray, s_gear: np.ndarray,
                     s_under_way: np.ndarray,
                     fresh: bool,
                     key: np.ndarray, key_valid: np.ndarray, key_ids: np.ndarray,
                     root: np.ndarray, members: np.ndarray, group: np.ndarray,
                     close: np.ndarray, out_f: np.ndarray, out_i: np.ndarray,
                     out_b: np.ndarray, out_avoided_e: np.ndarray, out_target: np.ndarray,
                     out_axes: np.ndarray, out_command: np.ndarray, new_key: np.ndarray,
                     new_key_valid: np.ndarray, new_key_ids: np.ndarray,
                     new_root: np.ndarray, new_members: np.ndarray, new_group: np.ndarray,
                     new_close: np.ndarray) -> None:
    """One control tick (SPEC §3 steps 1-15, then lcnav's safety layer) for every robot of
    the batch; `navigator.navigator_step` names the arrays. Steps 2-9 head for `aim`
    (lcnav_core.plan's point on a path round known walls where `planned`, else the target
    itself); the speed (step 10), the events and the state keep the target. The group cache
    is read from key..close and written to new_key..new_close (untouched when grouping is
    off)."""
    batch, m = valid.shape
    n = m + 1  # the view: the perceived slots and the held one
    view_e, view_v = np.empty((n, 5)), np.zeros(n, dtype=np.bool_)
    view_i, view_vel = np.empty(n, dtype=np.int64), np.empty((n, 2))
    moving, constrained = np.zeros(n, dtype=np.bool_), np.zeros(n, dtype=np.bool_)
    candidates = np.zeros(n, dtype=np.bool_)
    ei, d_ro, delta = np.empty((n, 5)), np.empty(n), np.empty(n)
    static, changed = np.zeros(m, dtype=np.bool_), np.zeros(m, dtype=np.bool_)
    labels = np.empty(m, dtype=np.int64)
    cycle = np.empty(5)
    ell, both, st, mv, thr, near_d, near_x, near_y = filter_scratch(m + scan.shape[1])
    grouped = prm[GROUPS] > 0.0 and m > 1
    for r in range(batch):
        px, py, theta = pose[r, 0], pose[r, 1], pose[r, 2]
        tx, ty, target_r = target[r, 0], target[r, 1], target[r, 2]
        d_target = math.hypot(tx - px, ty - py)
        ax, ay = aim[r, 0], aim[r, 1]
        d_aim = math.hypot(ax - px, ay - py)
        # lcnav: a target reached where the robot stands is reached (SPEC's 0 < d excludes 0).
        reached = (d_target > 0.0 or prm[LCNAV] > 0.0) and d_target <= target_r
        started = s_started[r]
        was_avoiding = started and s_controller[r] == AVOIDANCE
        avoided_prev = s_avoided_id[r]

        # Steps 1-12 choose from and circle lcnav's view of the obstacles (groups, swept
        # movers, the held one); step 13 and the safety layer see the perceived ones. The
        # robot's rows are viewed once (each view costs two atomic reference counts).
        e_r, valid_r, ids_r, velocity_r = ellipses[r], valid[r], ids[r], velocity[r]
        root_r, members_r, group_r = new_root[r], new_members[r], new_group[r]
        if grouped:
            update_groups(e_r, valid_r, ids_r, velocity_r, fresh, key[r], key_valid[r],
                          key_ids[r], root[r], members[r], group[r], close[r], new_key[r],
                          new_key_valid[r], new_key_ids[r], root_r, members_r, group_r,
                          new_close[r], static, changed, labels, prm[GROUP_GAP])
        choice_view(e_r, valid_r, ids_r, velocity_r, root_r, members_r, group_r, grouped, px,
                    py, tx, ty, was_avoiding, avoided_prev, s_held[r], s_avoided_e[r], prm,
                    view_e, view_v, view_i, view_vel, moving)
        influence_ellipses(view_e, n, prm[INFLUENCE], ei)  # step 1
        any_constrained = constrained_obstacles(view_e, view_v, ei, n, px, py, ax, ay,
                                                target_r, d_aim, prm, constrained)  # 2
        if planned[r]:  # the path goes round the static obstacles; the cycles round movers
            any_constrained = False
            for j in range(n):
                constrained[j] = constrained[j] and math.hypot(
                    view_vel[j, 0], view_vel[j, 1]) > prm[PLAN_STATIC_SPEED]
                any_constrained = any_constrained or constrained[j]
        avoiding = any_constrained and not reached  # step 3
        controller = REACHED if reached else (AVOIDANCE if avoiding else ATTRACTION)
        penetrations(view_e, view_v, ei, n, px, py, d_ro, delta)  # for steps 4, 6, 13
        slot = avoided_obstacle(view_v, view_e, view_i, constrained, n, avoiding, was_avoiding,
                                d_ro, delta, px, py, ax, ay, avoided_prev, s_held[r], prm,
                                candidates)  # 4
        avoided_id = view_i[slot] if avoiding else -1
        ux, uy, x_o, y_o = decision_frame(view_e[slot, 0], view_e[slot, 1], ax, ay, px,
                                          py)  # 5
        direction = choose_direction(view_e, view_v, view_i, view_vel, moving, n, slot,
                                     avoiding, was_avoiding, delta, ux, uy, y_o, px, py, ax,
                                     ay, avoided_prev, s_direction[r], s_stalled[r], prm)  # 6
        same_obstacle = was_avoiding and avoided_id == avoided_prev
        phase, repulsive, growth = cycle_phase(avoiding, same_obstacle, x_o, s_phase[r],
                                               s_growth[r], prm)  # 7
        for q in range(5):
            cycle[q] = ei[slot, q]
        cycle[2] += growth - prm[XI]
        cycle[3] += growth - prm[XI]
        # Steps 8-9: theta_d, its analytic rate along the last applied command, theta_e.
        vx, vy = s_v[r] * math.cos(theta), s_v[r] * math.sin(theta)
        if avoiding:
            theta_d, theta_d_dot = limit_cycle(
                px, py, vx - view_vel[slot, 0], vy - view_vel[slot, 1], cycle[0], cycle[1],
                cycle[2], cycle[3], cycle[4], float(direction), prm[MU],
                prm[XI_REP] if repulsive else 0.0, prm[ELLIPTIC] > 0.0)
        else:
            theta_d = math.atan2(ay - py, ax - px)
            theta_d_dot = ((ay - py) * vx - (ax - px) * vy) / max(d_aim**2, 1e-12)
        theta_e = wrap_angle(theta_d - theta)
        # Steps 12 and 13 before 11 (12 before 10 too, for lcnav's start): the adaptive
        # function starts at the events, decays at T.
        events = switch_events(started, controller, s_controller[r], reached, avoiding,
                               was_avoiding, same_obstacle, repulsive, s_phase[r], avoided_id,
                               avoided_prev, view_e[slot], s_avoided_e[r], tx, ty,
                               s_target[r], prm)  # 12
        # lcnav's start: full speed while turning toward the first set-point, over once the
        # heading error first comes within start_full_speed_rad, or at the first avoidance
        # or event. Eq 9 would start a robot facing away backwards and pass through 0 as it
        # turns: I_v counts that 1 - cos(theta_e(0)) (the first command's step is not).
        under_way = (prm[START_FULL] <= 0.0 or (started and s_under_way[r]) or avoiding
                     or events != 0 or abs(theta_e) <= prm[START_FULL])
        v_nom, w_nom = nominal_command(theta_e, theta_d_dot,
                                       d_ro[slot] if avoiding else d_target, reached,
                                       not under_way, prm)  # 10
        if prm[CAR_APPROACH] > 0.0 and controller == ATTRACTION and math.isfinite(lim[KAPPA]):
            v_nom, w_nom = car_approach(px, py, theta, ax, ay, target_r, theta_e, d_target,
                                           s_v[r], s_w[r], lim[KAPPA], v_nom, w_nom, prm)
        if prm[SCOPE_DEEPEST] > 0.0:  # 13
            delta_m = deepest_penetration(ellipses, valid, r, px, py, prm[INFLUENCE])
        else:
            delta_m = delta[slot] if avoiding else -math.inf
        horizon = safety_horizon(delta_m, prm) if safety[r] else prm[T_MAX]
        off = reached or not adaptive[r]
        g_v, amp_v = adaptive_term(s_g_v[r], s_amp_v[r], s_v[r], v_nom, events != 0, horizon,
                                   off, prm)  # 11
        g_w, amp_w = adaptive_term(s_g_w[r], s_amp_w[r], s_w[r], w_nom, events != 0, horizon,
                                   off, prm)
        v_method = min(max(v_nom + g_v, -prm[V_MAX]), prm[V_MAX])  # 15
        w_method = min(max(w_nom + g_w, -prm[W_MAX]), prm[W_MAX])
        if prm[FILTER_ON] > 0.0:  # lcnav's safety layer (lcnav_core.safety)
            # lcnav's gear dwell: a car that changed its way keeps it for gear_dwell_s.
            gear = s_gear[r]
            lock = (math.copysign(1.0, gear) if 0.0 < abs(gear) < prm[GEAR_DWELL]
                    and math.isfinite(lim[KAPPA]) else 0.0)
            v, w, filter_code, h_min = filter_robot(
                px, py, theta, v_method, w_method, s_v[r], s_w[r], e_r, valid_r,
                velocity_r, scan[r], scan_valid[r], lim, ell, both, st, mv, thr, near_d,
                near_x, near_y, lock)
        else:
            v, w, filter_code, h_min = v_method, w_method, 0, math.inf
        # Step 14 last: lcnav's half of the monitor judges the command the layer applied.
        out_b[O_STABILITY_OK, r] = stability_monitor(theta_e, g_w, prm[K_P])
        out_b[O_FILTER_OK, r] = stability_monitor(theta_e, w - w_nom, prm[K_P])
        out_b[O_STARTED, r] = True
        out_b[O_UNDER_WAY, r] = under_way

        f = out_f[:, r]
        f[O_V_NOM], f[O_W_NOM], f[O_V], f[O_W] = v_nom, w_nom, v, w
        f[O_G_V], f[O_G_W], f[O_HORIZON], f[O_LYAPUNOV] = g_v, g_w, horizon, 0.5 * theta_e**2
        f[O_THETA_D], f[O_THETA_D_DOT], f[O_THETA_E] = theta_d, theta_d_dot, theta_e
        f[O_DELTA], f[O_V_METHOD], f[O_W_METHOD], f[O_H_MIN] = delta_m, v_method, w_method, h_min
        f[O_GROWTH], f[O_AMP_V], f[O_AMP_W] = growth, amp_v, amp_w
        # lcnav's counters: how long the avoided obstacle has been kept (dwell, step 4) and
        # the safety layer has held the robot still against the method (stall, step 6).
        f[O_HELD] = s_held[r] + prm[DT] if avoiding and same_obstacle else 0.0
        f[O_GEAR] = gear_time(s_gear[r], v, prm[DT])
        f[O_STALLED] = (s_stalled[r] + prm[DT] if avoiding and abs(v) < STALL_SPEED_M_S
                        and v_method > STALL_ASKED_M_S and s_stalled[r] < prm[STALL_REVERSE]
                        else 0.0)
        i = out_i[:, r]
        i[O_CONTROLLER], i[O_AVOIDED_ID], i[O_DIRECTION] = controller, avoided_id, direction
        i[O_AVOIDED_INDEX] = slot if avoiding else -1
        i[O_PHASE], i[O_EVENTS], i[O_FILTER_CODE] = phase, events, filter_code
        if avoiding:
            for q in range(5):
                out_avoided_e[r, q] = view_e[slot, q]
            out_axes[r, 0], out_axes[r, 1] = cycle[2], cycle[3]
        else:
            for q in range(5):
                out_avoided_e[r, q] = 0.0
            out_axes[r, 0], out_axes[r, 1] = 0.0, 0.0
        out_target[r, 0], out_target[r, 1] = tx, ty
        out_command[r, 0], out_command[r, 1] = v, w
