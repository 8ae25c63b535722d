"""Compiled kernels of the world tick (`lcnav_core.world`, `world_tick`, `metrics`,
`perception.discover`): the plant, the robot disc's clearance to the true shapes, discovery,
the lidar's ray casting and the metrics' running sums.

Why compiled: a world tick of one robot handles ~10 shapes and 64 beams, so every numpy call
worked on a handful of numbers and cost its fixed overhead (~1-5 us), not its arithmetic; the
tick made over a hundred of them. These loops do the same arithmetic in a few calls per tick
for the whole batch.

They compute the numpy reference's numbers bit for bit (tests/core/test_world_kernels.py
checks it on random scenes): the same IEEE operations in the same order, no fastmath (see
`lcnav_core.kernels`), `math.pow(x, 3.0)` where numpy's `x ** 3` calls pow (numba's `x ** 3`
multiplies, which rounds differently), and the branch numpy's `np.where` keeps. The numpy
forms stay in `lcnav_core.geometry` (the navigator's view of the same shapes).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import types

from lcnav_core.kernels import B1, B2, B2W, F1, F1W, F2, F2W, F3, I1, I1W
from lcnav_core.kernels import helper as _helper
from lcnav_core.kernels import kernel as _kernel
from lcnav_core.safety_kernels import through_zero

_f8, _i8, _b1 = types.float64, types.int64, types.boolean
F4 = types.Array(_f8, 4, "C", readonly=True)  # polygons (B, P, V, 2)
I2W = types.Array(_i8, 2, "C", readonly=False)
_TWO_PI = 2.0 * math.pi
_EPS = float(np.finfo(np.float64).eps)  # what np.sinc puts in place of 0


# --------------------------------------------------------------------------------------------
# Scalars: geometry.py's functions for one point and one shape
# --------------------------------------------------------------------------------------------


@_helper
def wrap_angle(a: float) -> float:
    """geometry.wrap_angle: into (-pi, pi]."""
    wrapped = (a + math.pi) % _TWO_PI - math.pi
    return math.pi if wrapped == -math.pi else wrapped


@_helper
def clip(x: float, lo: float, hi: float) -> float:
    """np.clip of one number."""
    return min(max(x, lo), hi)


@_helper
def radius_towards(px: float, py: float, h: float, k: float, a: float, b: float,
                   om: float) -> float:
    """geometry.radius_towards: the ellipse's centre-to-boundary distance towards (px, py)."""
    c, s = math.cos(om), math.sin(om)
    dx, dy = px - h, py - k
    ux, uy = c * dx + s * dy, -s * dx + c * dy
    r = math.hypot(ux, uy)
    if not r > 0.0:
        return b
    return 1.0 / math.sqrt((ux / r / a) ** 2 + (uy / r / b) ** 2)


@_helper
def ellipse_distance(px0: float, py0: float, h: float, k: float, a: float, b: float,
                     om: float) -> float:
    """geometry.point_ellipse_distance of one point: signed distance (negative inside) by the
    evolute iteration, with its 24 steps and 1e-15 tolerance."""
    c, s = math.cos(om), math.sin(om)
    dx, dy = px0 - h, py0 - k
    px, py = abs(c * dx + s * dy), abs(-s * dx + c * dy)
    c2 = a * a - b * b
    tx = ty = 0.7071067811865476
    for step in range(24):
        ex = c2 * math.pow(tx, 3.0) / a
        ey = -c2 * math.pow(ty, 3.0) / b
        rx, ry = a * tx - ex, b * ty - ey
        qx, qy = px - ex, py - ey
        ratio = math.hypot(rx, ry) / max(math.hypot(qx, qy), 1e-300)
        nx = clip((qx * ratio + ex) / a, 0.0, 1.0)
        ny = clip((qy * ratio + ey) / b, 0.0, 1.0)
        norm = math.hypot(nx, ny)
        if norm > 0.0:
            nx, ny = nx / norm, ny / norm
        else:
            nx, ny = tx, ty
        done = step >= 5 and not abs(nx - tx) + abs(ny - ty) > 1e-15
        tx, ty = nx, ny
        if done:
            break
    dist = math.hypot(px - a * tx, py - b * ty)
    return -dist if (px / a) ** 2 + (py / b) ** 2 < 1.0 else dist


@_helper
def polygon_distance(px: float, py: float, v: Any) -> float:
    """geometry.point_polygon_distance of one point to one closed polygon v (V, 2): signed,
    negative inside (the even-odd rule)."""
    n = v.shape[0]
    best = math.inf
    inside = False
    for i in range(n):
        j = i + 1 if i + 1 < n else 0
        x0, y0 = v[i, 0], v[i, 1]
        ex, ey = v[j, 0] - x0, v[j, 1] - y0
        rx, ry = px - x0, py - y0
        ee = ex * ex + ey * ey
        t = clip((rx * ex + ry * ey) / (ee if ee > 0 else 1.0), 0.0, 1.0)
        d = math.hypot(rx - t * ex, ry - t * ey)
        best = min(best, d)
        qy = y0 + ey
        if (y0 > py) != (qy > py):
            x_at = x0 + (py - y0) * ex / (ey if ey != 0.0 else 1.0)
            if px < x_at:
                inside = not inside
    return -best if inside else best


@_helper
def ray_ellipse(ox: float, oy: float, dx: float, dy: float, h: float, k: float, a: float,
                b: float, om: float) -> float:
    """geometry.ray_ellipse: distance along the unit ray to the first crossing, inf if none."""
    c, s = math.cos(om), math.sin(om)
    rx, ry = ox - h, oy - k
    u0x, u0y = (c * rx + s * ry) / a, (-s * rx + c * ry) / b
    wx, wy = (c * dx + s * dy) / a, (-s * dx + c * dy) / b
    qa = wx * wx + wy * wy
    qb = u0x * wx + u0y * wy
    qc = (u0x * u0x + u0y * u0y) - 1.0
    disc = qb * qb - qa * qc
    if not disc >= 0.0:
        return math.inf
    root = math.sqrt(disc)
    near = (-qb - root) / qa
    if near >= 0.0:
        return near
    far = (-qb + root) / qa
    return far if far >= 0.0 else math.inf


@_helper
def ray_polygon(ox: float, oy: float, dx: float, dy: float, v: Any) -> float:
    """geometry.ray_polygon: distance along the unit ray to the nearest edge, inf if none."""
    n = v.shape[0]
    best = math.inf
    for i in range(n):
        j = i + 1 if i + 1 < n else 0
        ex, ey = v[j, 0] - v[i, 0], v[j, 1] - v[i, 1]
        denom = dx * ey - dy * ex
        if not abs(denom) > 1e-15:
            continue
        rx, ry = v[i, 0] - ox, v[i, 1] - oy
        s = (rx * ey - ry * ex) / denom
        u = (rx * dy - ry * dx) / denom
        if s >= 0.0 and u >= 0.0 and u <= 1.0:
            best = min(best, s)
    return best


# --------------------------------------------------------------------------------------------
# One robot (row) of a batch
# --------------------------------------------------------------------------------------------


@_helper
def clearance_row(px: float, py: float, ellipses: Any, ellipse_valid: Any, polygons: Any,
                  polygon_valid: Any, exact_below: float, radius: float) -> float:
    """world.signed_clearance of one robot disc (centre (px, py), `radius`) among one row's
    shapes: ellipses (M, 5), polygons (P, V, 2) and their masks. (The ellipses are read by
    row and column, never through a view of a row: a view costs two atomic reference
    counts, more than this loop's arithmetic on it.)"""
    lowest = math.inf
    for j in range(ellipses.shape[0]):
        if ellipse_valid[j]:
            lowest = min(lowest, math.hypot(px - ellipses[j, 0], py - ellipses[j, 1])
                         - ellipses[j, 2])
    dist = math.inf
    if lowest > exact_below + radius:
        dist = lowest
    else:
        # The upper bounds only where the exact distances are wanted (most ticks a robot is
        # farther from everything than its closest approach so far: none are).
        bound = math.inf
        for j in range(ellipses.shape[0]):
            if ellipse_valid[j]:
                h, k, a, b = ellipses[j, 0], ellipses[j, 1], ellipses[j, 2], ellipses[j, 3]
                r = math.hypot(px - h, py - k)
                # Its upper bound is at least r minus the larger semi-axis (to rounding far
                # below the 1e-9 margin): one above the smallest so far cannot lower it.
                longest = max(a, b)
                if r - longest > bound + 1e-9 * (1.0 + longest):
                    continue
                upper = r - radius_towards(px, py, h, k, a, b, ellipses[j, 4])
                if upper >= 0.0:  # inside: no cheap upper bound
                    bound = min(bound, upper)
        # The slack keeps a circle (lower == upper up to rounding) a candidate of itself.
        slack = bound + 1e-9 * (1.0 + abs(bound))
        for j in range(ellipses.shape[0]):
            if not ellipse_valid[j]:
                continue
            h, k, a = ellipses[j, 0], ellipses[j, 1], ellipses[j, 2]
            if math.hypot(px - h, py - k) - a <= slack:
                dist = min(dist, ellipse_distance(px, py, h, k, a, ellipses[j, 3],
                                                  ellipses[j, 4]))
    for j in range(polygons.shape[0]):
        if polygon_valid[j]:
            dist = min(dist, polygon_distance(px, py, polygons[j]))
    return dist - radius


@_helper
def discover_row(px: float, py: float, truth: Any, truth_valid: Any, discovered: Any,
                 range_max_m: float, out: Any) -> None:
    """perception.discover of one robot: out (O,) = discovered, or within range now."""
    for j in range(truth.shape[0]):
        if discovered[j] or not truth_valid[j]:
            out[j] = discovered[j]
            continue
        h, k, a, b, om = truth[j, 0], truth[j, 1], truth[j, 2], truth[j, 3], truth[j, 4]
        r = math.hypot(px - h, py - k)
        # Far beyond the range whatever the direction (the centre-to-boundary distance is at
        # most the larger semi-axis, to rounding far below the 1e-9 margin): out of range,
        # as the bounds below would find, without their trigonometry.
        longest = max(a, b)
        if r - longest > range_max_m + 1e-9 * (1.0 + longest):
            out[j] = False
            continue
        upper = r - radius_towards(px, py, h, k, a, b, om)
        if upper <= range_max_m:
            out[j] = True
        elif r - a <= range_max_m:
            out[j] = ellipse_distance(px, py, h, k, a, b, om) <= range_max_m
        else:
            out[j] = False


# The outcomes (world_tick.OUTCOMES, which takes them from here).
RUNNING, REACHED, COLLISION, TIMEOUT, STRUCK = 0, 1, 2, 3, 4


@_helper
def outcome_row(px: float, py: float, clearance: float, tx: float, ty: float, tr: float,
                t_s: float, timeout_s: float, stopped: bool) -> int:
    """world_tick.outcome_of of one robot."""
    if clearance <= 0.0:
        return STRUCK if stopped else COLLISION
    if math.hypot(tx - px, ty - py) <= tr:
        return REACHED
    return TIMEOUT if t_s >= timeout_s - 1e-9 else RUNNING


# metrics.MetricsAccumulator's packed columns (metrics.py names them; a test checks both agree)
_I_V, _I_W, _PATH, _MIN_CLEARANCE, _LAST_V, _LAST_W, _LAST_X, _LAST_Y, _DV, _DW = range(10)
_VIOLATIONS, _TICKS, _INTERVENTIONS, _BRAKES, _FILTER_VIOLATIONS, _MAX_SWITCHES = range(6)
_EVENTS = 6


@_helper
def _observe_row(f: Any, x: float, y: float, clearance: float) -> None:
    step = math.hypot(x - f[_LAST_X], y - f[_LAST_Y])
    if not math.isnan(step):  # NaN before the first observation
        f[_PATH] = f[_PATH] + step
    low = f[_MIN_CLEARANCE]
    f[_MIN_CLEARANCE] = clearance if clearance < low or math.isnan(clearance) else low
    f[_LAST_X], f[_LAST_Y] = x, y


# --------------------------------------------------------------------------------------------
# Batch kernels (outputs written into the caller's arrays: returning a new array from a
# kernel costs more than the call)
# --------------------------------------------------------------------------------------------


@_kernel(types.void(F2, F3, B2, F4, B2, F1, _f8, F1W))
def signed_clearance(pose: Any, ellipses: Any, ellipse_valid: Any, polygons: Any,
                     polygon_valid: Any, exact_below: Any, radius: float, out: Any) -> None:
    """world.signed_clearance: out (B,) the distance from each robot disc (centres pose[:, :2])
    to the nearest true shape. Exact distances only for the ellipses that can be nearest
    (lower bound |p - c| - A within the smallest upper bound |p - c| - D_OE); a row whose
    every lower bound exceeds `exact_below` (B,) + radius (inf: none does) gets the smallest
    lower bound instead."""
    for i in range(pose.shape[0]):
        out[i] = clearance_row(pose[i, 0], pose[i, 1], ellipses[i], ellipse_valid[i],
                               polygons[i], polygon_valid[i], exact_below[i], radius)


@_kernel(types.void(F2, F3, B2, B2, _f8, B2W))
def discover(pose: Any, truth: Any, truth_valid: Any, discovered: Any, range_max_m: float,
             out: Any) -> None:
    """perception.discover: out (B, O) discovered, or within `range_max_m` of the surrounding
    ellipse now (exact distance only where the cheap bounds straddle the range)."""
    for i in range(pose.shape[0]):
        discover_row(pose[i, 0], pose[i, 1], truth[i], truth_valid[i], discovered[i],
                     range_max_m, out[i])


@_kernel(types.void(F2, F3, B2, F4, B2, F1, _f8, F2, _f8, _f8, F1, F3, B2, B2, _f8,
                    F1W, I1W, B2W))
def observe(pose: Any, ellipses: Any, ellipse_valid: Any, polygons: Any, polygon_valid: Any,
            exact_below: Any, radius: float, targets: Any, t_s: float, timeout_s: float,
            speed: Any, truth: Any, truth_valid: Any, discovered: Any, range_max_m: float,
            clearance: Any, outcome: Any, discovered_out: Any) -> None:
    """world_tick.observe past the movers, per robot: clearance, outcome (`speed` (B,) the
    actuated speeds, 0 = stopped; NaN when unknown: every contact a collision), discovery."""
    for i in range(pose.shape[0]):
        px, py = pose[i, 0], pose[i, 1]
        c = clearance_row(px, py, ellipses[i], ellipse_valid[i], polygons[i],
                          polygon_valid[i], exact_below[i], radius)
        clearance[i] = c
        outcome[i] = outcome_row(px, py, c, targets[i, 0], targets[i, 1], targets[i, 2], t_s,
                                 timeout_s, speed[i] == 0.0)
        discover_row(px, py, truth[i], truth_valid[i], discovered[i], range_max_m,
                     discovered_out[i])


@_kernel(types.void(F2W, I1W, I1W, F2, F1, I1, _i8))
def account_observation(floats: Any, outcome: Any, ended_tick: Any, pose: Any,
                        clearance: Any, observed: Any, tick: int) -> None:
    """world_tick.world_observe's bookkeeping, in place on copies of the state's arrays: a
    running episode's clearance into the metrics (`metrics_observe`) and its outcome
    `observed` now, with the tick it ended on; an ended one keeps its figures and outcome
    (its path still grows: the robot is still driven)."""
    for i in range(pose.shape[0]):
        running = outcome[i] == RUNNING
        _observe_row(floats[i], pose[i, 0], pose[i, 1], clearance[i] if running else math.inf)
        if running:
            outcome[i] = observed[i]
            if observed[i] != RUNNING:
                ended_tick[i] = tick


@_kernel(types.void(F2, F1, F3, B2, F4, B2, F2W))
def cast_rays(pose: Any, angles: Any, ellipses: Any, ellipse_valid: Any, polygons: Any,
              polygon_valid: Any, out: Any) -> None:
    """world.cast_rays: out (B, N) the exact ranges along body-frame beam angles to the nearest
    shape (inf where a beam meets nothing)."""
    for i in range(pose.shape[0]):
        ox, oy = pose[i, 0], pose[i, 1]
        for k in range(angles.shape[0]):
            a = pose[i, 2] + angles[k]
            dx, dy = math.cos(a), math.sin(a)
            best = math.inf
            for j in range(ellipses.shape[1]):
                if ellipse_valid[i, j]:
                    e = ellipses[i, j]
                    best = min(best, ray_ellipse(ox, oy, dx, dy, e[0], e[1], e[2], e[3], e[4]))
            for j in range(polygons.shape[1]):
                if polygon_valid[i, j]:
                    best = min(best, ray_polygon(ox, oy, dx, dy, polygons[i, j]))
            out[i, k] = best


@_kernel(types.void(F2, F2, F2, _f8, _f8, _f8, _f8, _f8, _f8, _f8, F2W, F2W))
def integrate(pose: Any, command: Any, previous: Any, v_max: float, w_max: float,
              accel: float, decel: float, alpha: float, r_min: float, dt: float,
              new_pose: Any, actuated: Any) -> None:
    """world_tick.integrate: new_pose (B, 3) after dt and the actuated commands (B, 2) for
    poses (B, 3) and commands (B, 2): `limit_command` (box, speed slew, turn-rate slew when
    alpha > 0, the car-like bound |w| <= |v| / r_min when r_min > 0), then `unicycle_step`
    (the exact arc)."""
    up = accel * dt if accel > 0 else math.inf
    down = decel * dt if decel > 0 else math.inf
    for i in range(pose.shape[0]):
        v = clip(command[i, 0], -v_max, v_max)
        w = clip(command[i, 1], -w_max, w_max)
        vp = previous[i, 0]
        hi = vp + up if vp >= 0 else through_zero(-vp, down, up)
        lo = vp - up if vp <= 0 else -through_zero(vp, down, up)
        v = clip(v, lo, hi)
        if alpha > 0:
            dw = alpha * dt
            w = clip(w, previous[i, 1] - dw, previous[i, 1] + dw)
        if r_min > 0:
            bound = abs(v) / r_min
            w = clip(w, -bound, bound)
        actuated[i, 0], actuated[i, 1] = v, w
        th = pose[i, 2]
        dth = w * dt
        x = math.pi * (dth / (2.0 * math.pi))  # np.sinc(dth / 2 pi), 0 replaced by eps
        y = x if x != 0.0 else _EPS
        chord = v * dt * (math.sin(y) / y)
        mid = th + 0.5 * dth
        new_pose[i, 0] = pose[i, 0] + chord * math.cos(mid)
        new_pose[i, 1] = pose[i, 1] + chord * math.sin(mid)
        new_pose[i, 2] = wrap_angle(th + dth)


@_kernel(types.void(F2W, F2, F1))
def metrics_observe(floats: Any, pose: Any, clearance: Any) -> None:
    """MetricsAccumulator.observe, in place on a copy of its floats."""
    for i in range(pose.shape[0]):
        _observe_row(floats[i], pose[i, 0], pose[i, 1], clearance[i])


@_kernel(types.void(F2W, I2W, F2, I1, B1, I1, F2, B1, _b1, _b1, _b1, I1, _i8, I1, _i8))
def metrics_command(floats: Any, ints: Any, command: Any, bits: Any, stability_ok: Any,
                    filter_code: Any, unfiltered: Any, filter_ok: Any, has_code: bool,
                    has_unfiltered: bool, has_ok: bool, intervention_codes: Any,
                    brake_code: int, event_bits: Any, obstacle_bit: int) -> None:
    """MetricsAccumulator.command, in place on copies of its arrays. The safety layer's
    figures count only what was reported (`has_code`, `has_unfiltered`, `has_ok`)."""
    ring = _EVENTS + event_bits.shape[0]
    window = ints.shape[1] - ring
    for i in range(command.shape[0]):
        f, n = floats[i], ints[i]
        for c in range(2):
            d = abs(command[i, c] - f[_LAST_V + c])
            if math.isnan(d):  # no command before the first
                d = 0.0
            f[_I_V + c] = f[_I_V + c] + d
            f[_LAST_V + c] = command[i, c]
        ev = bits[i]
        for k in range(event_bits.shape[0]):
            if ev & event_bits[k]:
                n[_EVENTS + k] += 1
        if not stability_ok[i] and ev == 0:
            n[_VIOLATIONS] += 1
        n[_TICKS] += 1
        total = 0
        for k in range(window - 1, 0, -1):
            n[ring + k] = n[ring + k - 1]
            total += n[ring + k]
        n[ring] = 1 if ev & obstacle_bit else 0
        total += n[ring]
        n[_MAX_SWITCHES] = max(n[_MAX_SWITCHES], total)
        if has_code:
            code = filter_code[i]
            for k in range(intervention_codes.shape[0]):
                if code == intervention_codes[k]:
                    n[_INTERVENTIONS] += 1
                    break
            if code == brake_code:
                n[_BRAKES] += 1
        if has_unfiltered:
            f[_DV] = f[_DV] + abs(command[i, 0] - unfiltered[i, 0])
            f[_DW] = f[_DW] + abs(command[i, 1] - unfiltered[i, 1])
        if has_ok and stability_ok[i] and not filter_ok[i] and ev == 0:
            n[_FILTER_VIOLATIONS] += 1
