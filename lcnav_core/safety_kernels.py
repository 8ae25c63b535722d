"""The safety layer's compiled kernel (`lcnav_core.safety` states the method).

Why compiled: the filter is a handful of scalar operations per robot and obstacle; numpy
spent its fixed cost per call on arrays of one robot and doubled the navigator's step. One
loop per robot does the same arithmetic in microseconds, and, being per robot, a robot's
result does not depend on the rest of the batch (a lone robot equals itself in a batch).
"""

from __future__ import annotations

import math

import numpy as np
from numba import types

from lcnav_core.kernels import B2, F1, F1W, F2, F2W, F3, I1W
from lcnav_core.kernels import helper as _helper
from lcnav_core.kernels import kernel as _kernel

# Indices into the constants vector (safety.FilterLimits.vector()).
(DT, RADIUS, MARGIN, GAMMA, W_WEIGHT, V_MAX, W_MAX, KAPPA, ACCEL, DECEL, ALPHA, T_CMD, RANGE,
 M_HORIZON, M_CLEAR, M_SPEED, M_ERROR) = range(17)
N_CONSTANTS = 17
NONE, VEHICLE, ELLIPSE, SCAN, BRAKE, MOVER, ESCAPE = range(7)
M_STEP_S = 0.1  # time step of the movers' look-ahead (robot <= 0.1 m, a crosser 0.05 m)
N_V, N_W, N_BISECT = 7, 9, 6  # the look-ahead's candidate grid and its refinement
POINT_OWNER_M = 0.3  # a scan hit this near a mover's ellipse belongs to the mover
M_TURN_RAD = 0.5 * math.pi  # the look-ahead's arcs turn by at most this, then go straight
M_STEADY = 0.5  # weight of the change from the last command in the look-ahead's choice


@_helper
def through_zero(speed: float, down: float, up: float) -> float:
    """See lcnav_core.world._through_zero (the same rule, for one robot)."""
    if not math.isfinite(down):
        return up
    if speed >= down:
        return down - speed
    left = min(max(1.0 - speed / down, 0.0), 1.0)
    if left <= 0.0:
        return 0.0
    return left * up if math.isfinite(up) else math.inf


@_helper
def braking(v: float, t_cmd: float, decel: float) -> float:
    """b(v) = |v| t_cmd + v^2 / (2 decel) (decel 0: no braking distance)."""
    s = abs(v)
    return s * t_cmd + (s * s / (2.0 * decel) if decel > 0.0 else 0.0)


@_helper
def closest_normal(px0: float, py0: float, e0: float, e1: float, a: float, b: float,
                   om: float) -> tuple[float, float, float]:
    """Signed distance from (px0, py0) to the ellipse (e0, e1, a, b, om) and the outward
    normal at the closest point (the evolute iteration of geometry.point_ellipse_distance)."""
    c, s = math.cos(om), math.sin(om)
    dx, dy = px0 - e0, py0 - e1
    ux, uy = c * dx + s * dy, -s * dx + c * dy
    px, py = abs(ux), abs(uy)
    c2 = a * a - b * b
    tx = ty = 0.7071067811865476
    for step in range(24):
        ex = c2 * tx**3 / a
        ey = -c2 * ty**3 / b
        rx, ry = a * tx - ex, b * ty - ey
        qx, qy = px - ex, py - ey
        ratio = math.hypot(rx, ry) / max(math.hypot(qx, qy), 1e-300)
        nx = min(max((qx * ratio + ex) / a, 0.0), 1.0)
        ny = min(max((qy * ratio + ey) / b, 0.0), 1.0)
        norm = math.hypot(nx, ny)
        if norm > 0.0:
            nx, ny = nx / norm, ny / norm
        else:
            nx, ny = tx, ty
        done = step >= 5 and abs(nx - tx) + abs(ny - ty) <= 1e-15
        tx, ty = nx, ny
        if done:
            break
    dist = math.hypot(px - a * tx, py - b * ty)
    if (px / a) ** 2 + (py / b) ** 2 < 1.0:
        dist = -dist
    gx = -tx / a if ux < 0 else tx / a
    gy = -ty / b if uy < 0 else ty / b
    gn = max(math.hypot(gx, gy), 1e-300)
    gx, gy = gx / gn, gy / gn
    return dist, c * gx - s * gy, s * gx + c * gy


@_helper
def safe_interval(c0: float, beta: float, decel: float) -> tuple[float, float]:
    """The v with c0 + beta v - v^2 / (2 decel) >= 0 (decel 0: linear); lo > hi if none."""
    if decel > 0.0:
        disc = beta * beta + 2.0 * c0 / decel
        if disc < 0.0:
            return math.inf, -math.inf
        root = math.sqrt(disc)
        return decel * (beta - root), decel * (beta + root)
    if beta > 0.0:
        return -c0 / beta, math.inf
    if beta < 0.0:
        return -math.inf, -c0 / beta
    return (-math.inf, math.inf) if c0 >= 0.0 else (math.inf, -math.inf)


@_helper
def turn_rate(v: float, w: float, kappa: float) -> float:
    if not math.isfinite(kappa):
        return w
    bound = kappa * abs(v)
    return min(max(w, -bound), bound)


@_helper
def best_in_half(lo: float, hi: float, v_nom: float, w_nom: float, w_ref: float, sign: float,
                 kappa: float, weight: float) -> tuple[float, float, float]:
    """The least-cost (v, w, cost) with v in [lo, hi] (one half); cost inf if empty."""
    if not lo <= hi:
        return 0.0, 0.0, math.inf
    best_v, best_w, best_c = 0.0, 0.0, math.inf
    n = 5 if math.isfinite(kappa) else 3
    for i in range(n):
        if i == 0:
            v = min(max(v_nom, lo), hi)
        elif i == 1:
            v = lo
        elif i == 2:
            v = hi
        elif i == 3:
            sigma = 1.0 if w_ref > 0 else (-1.0 if w_ref < 0 else 0.0)
            v = min(max((v_nom + weight * sigma * kappa * sign * w_nom)
                        / (1.0 + weight * kappa * kappa), lo), hi)
        else:
            v = min(max(sign * abs(w_ref) / kappa, lo), hi)
        if not math.isfinite(v):
            v = 0.0
        w = turn_rate(v, w_ref, kappa)
        cost = (v - v_nom) ** 2 + weight * (w - w_nom) ** 2
        if cost < best_c:
            best_v, best_w, best_c = v, w, cost
    return best_v, best_w, best_c


@_helper
def solve(v_lo: float, v_hi: float, lo_f: float, hi_f: float, lo_r: float, hi_r: float,
          v_nom: float, w_nom: float, w_ref: float, kappa: float,
          weight: float, lock: float) -> tuple[float, float, bool]:
    """The least-cost command over both halves (v >= 0, v <= 0) within the bounds; with
    `lock` +1 (-1), the forward (backward) half wherever it has a safe moving command."""
    vf, wf, cf = best_in_half(max(max(v_lo, 0.0), lo_f), min(v_hi, hi_f), v_nom, w_nom, w_ref,
                              1.0, kappa, weight)
    vr, wr, cr = best_in_half(max(v_lo, lo_r), min(min(v_hi, 0.0), hi_r), v_nom, w_nom, w_ref,
                              -1.0, kappa, weight)
    if lock > 0.0 and math.isfinite(cf) and vf > STUCK_V:
        return vf, wf, True
    if lock < 0.0 and math.isfinite(cr) and vr < -STUCK_V:
        return vr, wr, True
    if cf <= cr:
        return vf, wf, math.isfinite(cf)
    return vr, wr, True


@_helper
def add_barrier(bounds: np.ndarray, dist: float, nx: float, ny: float, ex: float, ey: float,
                vox: float, voy: float, b_prev: float, k: np.ndarray) -> None:
    """Narrow bounds = (lo_f, hi_f, lo_r, hi_r) by one obstacle's barrier condition."""
    g_dt = k[GAMMA] * k[DT]
    kk = nx * ex + ny * ey
    c0 = (g_dt * (dist - k[RADIUS] - k[MARGIN]) + (1.0 - g_dt) * b_prev
          - k[DT] * (nx * vox + ny * voy))
    lo, hi = safe_interval(c0, k[DT] * kk - k[T_CMD], k[DECEL])
    bounds[0] = max(bounds[0], lo)
    bounds[1] = min(bounds[1], hi)
    lo, hi = safe_interval(c0, k[DT] * kk + k[T_CMD], k[DECEL])
    bounds[2] = max(bounds[2], lo)
    bounds[3] = min(bounds[3], hi)


#: A car held below this speed (m/s) while the method asks to drive on is stuck.
STUCK_V = 0.02
#: A unicycle escapes a barrier below zero only with no scan hit this near the margin (m).
ESCAPE_SCAN_CLEAR_M = 0.1


@_helper
def escape_speed(dists: np.ndarray, nx: np.ndarray, ny: np.ndarray, n: int, th: float,
                 sign: float, cap: float, kappa: float, k: np.ndarray) -> tuple[float, float]:
    """A robot's way out of a standstill on a path of curvature <= kappa (a car's bound;
    0: straight on): the highest speed u <= cap in direction ``sign``
    (+1 forward, -1 reverse) whose whole stopping path (this tick, the command held for
    t_cmd, then braking along the same arc: length L = u (dt + t_cmd) + u^2 / (2 decel))
    keeps every near obstacle clear of the robot's disc by the margin; and the least
    clearance beyond the margin along that path.

    By convexity of the distance to an ellipse (or a point), d(p + D) >= d + n . D, and on a
    path of curvature <= kappa the heading turns by <= kappa s after s metres, so
    n . D(s) >= a s - kappa s^2 / 2, with a = n . (sign e) the rate of opening straight on.
    The clearance h0 + a s - kappa s^2 / 2 stays >= 0 on s in [0, L] iff
    L <= (a + sqrt(a^2 + 2 kappa h0)) / kappa (h0 >= 0), which tends to h0 / -a (a < 0) or
    no bound (a > 0) as kappa -> 0. Unlike the barrier's braking term, which counts any
    motion as approaching, this sees that backing away from what is ahead (or driving away
    from what is behind) opens the distance."""
    c, s = sign * math.cos(th), sign * math.sin(th)
    # Beyond the scan range a point is not seen: the path stays within what is looked at.
    l_max = k[RANGE] - k[RADIUS] - k[MARGIN]
    for j in range(n):
        # Within the margin already (by a rounding or the plant's lag): no closer than now.
        h0 = max(dists[j] - k[RADIUS] - k[MARGIN], 0.0)
        a = nx[j] * c + ny[j] * s
        if h0 == 0.0 and a <= 0.0:
            return 0.0, dists[j] - k[RADIUS] - k[MARGIN]
        if kappa > 0.0:
            l_max = min(l_max, (a + math.sqrt(a * a + 2.0 * kappa * h0)) / kappa)
        elif a < 0.0:
            l_max = min(l_max, h0 / -a)
    tau = k[DT] + k[T_CMD]
    if l_max <= 0.0:
        return 0.0, 0.0
    if k[DECEL] > 0.0:
        u = min(cap, k[DECEL] * (-tau + math.sqrt(tau * tau + 2.0 * l_max / k[DECEL])))
    else:
        u = min(cap, l_max / tau)
    length = u * tau + (u * u / (2.0 * k[DECEL]) if k[DECEL] > 0.0 else 0.0)
    least = math.inf
    for j in range(n):
        a = nx[j] * c + ny[j] * s
        h0 = dists[j] - k[RADIUS] - k[MARGIN]
        least = min(least, h0 + min(0.0, a * length - 0.5 * kappa * length * length))
    return u, least


@_helper
def approaches(nx: np.ndarray, ny: np.ndarray, n: int, th: float, sign: float) -> bool:
    """Whether moving straight in direction ``sign`` closes in on any near obstacle."""
    c, s = sign * math.cos(th), sign * math.sin(th)
    for j in range(n):  # noqa: SIM110 (a compiled loop: numba takes no generator in any())
        if nx[j] * c + ny[j] * s < 0.0:
            return True
    return False

@_helper
def static_ok(v: float, w: float, th: float, st: np.ndarray, n_st: int,
              k: np.ndarray) -> bool:
    """Whether (v, w) keeps every static barrier (rows (c0, nx, ny) of `st`, see
    add_barrier): c0 + dt (n . e) v - b(v) >= 0, e the heading at mid-tick."""
    mid = th + 0.5 * k[DT] * w
    ex, ey = math.cos(mid), math.sin(mid)
    for i in range(n_st):
        value = st[i, 0] + k[DT] * (st[i, 1] * ex + st[i, 2] * ey) * v - braking(
            v, k[T_CMD], k[DECEL])
        if value < -1e-12:
            return False
    return True


@_helper
def mover_distance(x: float, y: float, m: np.ndarray, i: int, t: float) -> float:
    """Distance from (x, y) to mover i of `m` (rows e0, e1, a, b, om, vx, vy) at time t."""
    e0, e1 = m[i, 0] + m[i, 5] * t, m[i, 1] + m[i, 6] * t
    a: float = m[i, 2]
    if a - m[i, 3] <= 1e-9:  # a circle
        return math.hypot(x - e0, y - e1) - a
    return closest_normal(x, y, e0, e1, a, m[i, 3], m[i, 4])[0]


@_helper
def look_ahead(px: float, py: float, th: float, v: float, w: float, m: np.ndarray,
               n_m: int, thr: np.ndarray, k: np.ndarray) -> tuple[bool, float, float]:
    """The robot holding (v, w) until it has turned by M_TURN_RAD, then driving straight on,
    over the movers' horizon, against the movers moving at their velocities: (clear: never
    nearer than thr[i] to mover i, the time of the first contact within `margin` (inf:
    none), the smallest clearance over the horizon). The turn is capped because the method
    turns toward a heading and then drives: a full circle is nobody's plan."""
    n = max(1, math.ceil(k[M_HORIZON] / M_STEP_S - 1e-9))
    clear, t_hit, c_min = True, math.inf, math.inf
    t_turn = M_TURN_RAD / abs(w) if abs(w) > 1e-9 else math.inf
    for s in range(1, n + 1):
        t = s * M_STEP_S
        if abs(w) > 1e-9:
            ta = min(t, t_turn)
            x = px + v / w * (math.sin(th + w * ta) - math.sin(th))
            y = py - v / w * (math.cos(th + w * ta) - math.cos(th))
            if t > ta:
                x += v * (t - ta) * math.cos(th + w * ta)
                y += v * (t - ta) * math.sin(th + w * ta)
        else:
            x, y = px + v * t * math.cos(th), py + v * t * math.sin(th)
        for i in range(n_m):
            # A velocity known to within M_ERROR: the mover may be that much nearer per second.
            c = mover_distance(x, y, m, i, t) - k[RADIUS] - k[M_ERROR] * t
            c_min = min(c_min, c)
            if c < thr[i]:
                clear = False
            if c < k[MARGIN] and t_hit == math.inf:
                t_hit = t
    return clear, t_hit, c_min


@_helper
def evade(px: float, py: float, th: float, v_nom: float, w_nom: float, v_prev: float,
          w_prev: float, v_lo: float, v_hi: float, w_lo: float, w_hi: float, st: np.ndarray,
          n_st: int, m: np.ndarray, n_m: int, thr: np.ndarray,
          k: np.ndarray) -> tuple[float, float, bool]:
    """The movers' look-ahead: among a grid over the vehicle's reachable (v, w) (and the
    last command) that keeps every static barrier, the command whose arc stays clear of the
    movers' predicted positions at the least cost (v - v_nom)^2 + c (w - w_nom)^2 plus
    M_STEADY times the same distance from the last command (so that the choice does not
    jump between grid points from tick to tick), refined by bisection toward the cost's
    unconstrained minimum. With none clear, the static-safe command whose first contact
    comes last (then the one keeping most clearance). found False: no command keeps the
    static barriers."""
    kappa, weight = k[KAPPA], k[W_WEIGHT]
    best_v, best_w, best_c = 0.0, 0.0, math.inf
    fb_v, fb_w, fb_t, fb_m = 0.0, 0.0, -math.inf, -math.inf
    found = False
    for a in range(N_V * N_W + 1):
        if a == N_V * N_W:
            v, w = v_prev, w_prev  # within the slew limits by construction
        else:
            v = v_lo + (v_hi - v_lo) * (a // N_W) / (N_V - 1)
            if a // N_W == N_V // 2 and v_lo <= 0.0 <= v_hi:
                v = 0.0  # turning on the spot is among the candidates
            w = turn_rate(v, w_lo + (w_hi - w_lo) * (a % N_W) / (N_W - 1), kappa)
        if not (v_lo <= v <= v_hi and w_lo <= w <= w_hi):
            continue
        if not static_ok(v, w, th, st, n_st, k):
            continue
        found = True
        cost = ((v - v_nom) ** 2 + weight * (w - w_nom) ** 2
                + M_STEADY * ((v - v_prev) ** 2 + weight * (w - w_prev) ** 2))
        if cost >= best_c:
            continue  # a clear one is known and this one costs more
        clear, t_hit, c_min = look_ahead(px, py, th, v, w, m, n_m, thr, k)
        if clear:
            best_v, best_w, best_c = v, w, cost
        elif best_c == math.inf and (t_hit > fb_t or (t_hit == fb_t and c_min > fb_m)):
            fb_v, fb_w, fb_t, fb_m = v, w, t_hit, c_min
    if not found:
        return 0.0, 0.0, False
    if best_c == math.inf:
        return fb_v, fb_w, True
    # Bisection on the segment from the cost's minimum within the box to the best grid
    # point: the cost is convex, so nearer that minimum is cheaper.
    v_ref = min(max((v_nom + M_STEADY * v_prev) / (1.0 + M_STEADY), v_lo), v_hi)
    w_ref = min(max((w_nom + M_STEADY * w_prev) / (1.0 + M_STEADY), w_lo), w_hi)
    lo, hi = 0.0, 1.0
    for _ in range(N_BISECT):
        s = 0.5 * (lo + hi)
        v = v_ref + s * (best_v - v_ref)
        w = turn_rate(v, w_ref + s * (best_w - w_ref), kappa)
        if (static_ok(v, w, th, st, n_st, k)
                and look_ahead(px, py, th, v, w, m, n_m, thr, k)[0]):
            hi = s
        else:
            lo = s
    v = v_ref + hi * (best_v - v_ref)
    return v, turn_rate(v, w_ref + hi * (best_w - w_ref), kappa), True


@_helper
def filter_robot(px: float, py: float, th: float, v_nom: float, w_nom: float, v_prev: float,
                 w_prev: float, ellipses: np.ndarray, valid: np.ndarray, velocity: np.ndarray,
                 points: np.ndarray, point_valid: np.ndarray, k: np.ndarray, ell: np.ndarray,
                 both: np.ndarray, st: np.ndarray, mv: np.ndarray, thr: np.ndarray,
                 near_d: np.ndarray, near_x: np.ndarray, near_y: np.ndarray,
                 lock: float) -> tuple[float, float, int, float]:
    """The safety layer for one robot at (px, py, th) with the method's command (v_nom, w_nom)
    and the last applied one (v_prev, w_prev), against its obstacles (M, 5) and scan points
    (K, 2): the applied (v, w), the FILTER_* code and the smallest barrier value after the
    command. `ell`, `both` (4,), `st` (M + K, 3), `mv` (M + K, 7), `thr`, `near_*` (M + K,)
    are scratch space (see filter_scratch). `lock` +1 (-1) keeps a car driving forward
    (backward) where that half of the speeds has a safe moving command (the navigator's
    gear dwell; the escape from a standstill may take either way); 0 chooses freely."""
    dt = k[DT]
    up = k[ACCEL] * dt if k[ACCEL] > 0 else math.inf
    down = k[DECEL] * dt if k[DECEL] > 0 else math.inf
    reach_b = braking(k[V_MAX], k[T_CMD], k[DECEL])
    g_dt = k[GAMMA] * dt
    # The longest an escape's stopping path takes (s): a slow obstacle's travel meanwhile is
    # taken off its clearance.
    esc_s = dt + k[T_CMD] + (0.5 * k[V_MAX] / k[DECEL] if k[DECEL] > 0.0 else 0.0)
    code = NONE
    v_hi = v_prev + up if v_prev >= 0 else through_zero(-v_prev, down, up)
    v_lo = v_prev - up if v_prev <= 0 else -through_zero(v_prev, down, up)
    v_lo = min(max(v_lo, -k[V_MAX]), k[V_MAX])
    v_hi = min(max(v_hi, -k[V_MAX]), k[V_MAX])
    w_lo, w_hi = -k[W_MAX], k[W_MAX]
    if k[ALPHA] > 0:
        w_lo = max(w_lo, w_prev - k[ALPHA] * dt)
        w_hi = min(w_hi, w_prev + k[ALPHA] * dt)
    w_ref = min(max(w_nom, w_lo), w_hi)
    mid = th + 0.5 * dt * w_ref
    ex, ey = math.cos(mid), math.sin(mid)
    b_prev = braking(v_prev, k[T_CMD], k[DECEL])
    ell[0], ell[1], ell[2], ell[3] = -math.inf, math.inf, -math.inf, math.inf
    d_min = math.inf
    n_st = n_mv = 0
    n_near, any_moving, any_fast, scan_min = 0, False, False, math.inf
    for j in range(ellipses.shape[0]):
        if not valid[j]:
            continue
        e0, e1, a, b, om = (ellipses[j, 0], ellipses[j, 1], ellipses[j, 2],
                            ellipses[j, 3], ellipses[j, 4])
        vox, voy = velocity[j, 0], velocity[j, 1]
        speed = math.hypot(vox, voy)
        lower = math.hypot(px - e0, py - e1) - a - k[RADIUS] - k[MARGIN]
        reach = (dt * (k[V_MAX] + speed) + reach_b) / (k[GAMMA] * dt)
        m_reach = (k[V_MAX] + speed) * k[M_HORIZON] + k[M_CLEAR]
        moving = speed > k[M_SPEED] and k[M_HORIZON] > 0.0 and lower <= m_reach
        if lower > reach and not moving:
            continue
        dist, nx, ny = closest_normal(px, py, e0, e1, a, b, om)
        if dist < 0.0:
            continue  # holds the robot's centre: a wrong estimate, the scan guards
        # A mover closing on the robot enters the look-ahead (stopping is no escape from
        # it); one moving away keeps its barrier (with its velocity) like a static one.
        moving = moving and nx * vox + ny * voy > 0.0
        if moving:
            mv[n_mv, 0], mv[n_mv, 1], mv[n_mv, 2], mv[n_mv, 3] = e0, e1, a, b
            mv[n_mv, 4], mv[n_mv, 5], mv[n_mv, 6] = om, vox, voy
            # Already nearer than the clearance sought: do not come nearer still.
            thr[n_mv] = min(k[M_CLEAR], dist - k[RADIUS] - 0.005)
            n_mv += 1
        if lower > reach:
            continue
        d_min = min(d_min, dist)
        near_d[n_near], near_x[n_near], near_y[n_near] = dist - speed * esc_s, nx, ny
        n_near += 1
        any_moving = any_moving or moving
        any_fast = any_fast or speed > k[M_SPEED]
        add_barrier(ell, dist, nx, ny, ex, ey, vox, voy, b_prev, k)
        if not moving:
            st[n_st, 0] = (g_dt * (dist - k[RADIUS] - k[MARGIN]) + (1.0 - g_dt) * b_prev
                           - dt * (nx * vox + ny * voy))
            st[n_st, 1], st[n_st, 2] = nx, ny
            n_st += 1
    both[0], both[1], both[2], both[3] = ell[0], ell[1], ell[2], ell[3]
    n_el = n_mv
    for j in range(points.shape[0]):
        if not point_valid[j]:
            continue
        dx, dy = px - points[j, 0], py - points[j, 1]
        dist = math.hypot(dx, dy)
        if dist > k[RANGE] or dist <= 0.0:
            continue
        d_min = min(d_min, dist)
        scan_min = min(scan_min, dist)
        near_d[n_near], near_x[n_near], near_y[n_near] = dist, dx / dist, dy / dist
        n_near += 1
        add_barrier(both, dist, dx / dist, dy / dist, ex, ey, 0.0, 0.0, b_prev, k)
        owner = -1  # a hit on (or just off) a mover's ellipse is the mover's, and moves
        for i in range(n_el):
            if closest_normal(points[j, 0], points[j, 1], mv[i, 0], mv[i, 1],
                              mv[i, 2], mv[i, 3], mv[i, 4])[0] <= POINT_OWNER_M:
                owner = i
                break
        if owner >= 0:
            mv[n_mv, 0], mv[n_mv, 1], mv[n_mv, 2], mv[n_mv, 3] = (
                points[j, 0], points[j, 1], 0.0, 0.0)
            mv[n_mv, 4], mv[n_mv, 5], mv[n_mv, 6] = 0.0, mv[owner, 5], mv[owner, 6]
            thr[n_mv] = min(k[M_CLEAR], dist - k[RADIUS] - 0.005)
            n_mv += 1
            continue
        st[n_st, 0] = g_dt * (dist - k[RADIUS] - k[MARGIN]) + (1.0 - g_dt) * b_prev
        st[n_st, 1], st[n_st, 2] = dx / dist, dy / dist
        n_st += 1
    kappa, weight = k[KAPPA], k[W_WEIGHT]
    inf = math.inf
    v_veh, w_veh, _ = solve(v_lo, v_hi, -inf, inf, -inf, inf, v_nom, w_nom, w_ref, kappa,
                            weight, lock)
    v, w, feasible = solve(v_lo, v_hi, both[0], both[1], both[2], both[3], v_nom, w_nom,
                           w_ref, kappa, weight, lock)
    evaded = False
    if n_mv > 0 and not (feasible and look_ahead(px, py, th, v, w, mv, n_mv, thr, k)[0]):
        # Stopping is no escape from an obstacle that comes to the robot: the command
        # nearest the method's whose arc stays clear of the movers' predicted positions,
        # steering included, within the static barriers.
        v_e, w_e, found = evade(px, py, th, v_nom, w_nom, v_prev, w_prev, v_lo, v_hi,
                                w_lo, w_hi, st, n_st, mv, n_mv, thr, k)
        if found:
            v, w, feasible, evaded = v_e, w_e, True, True
    if not feasible:
        v = min(max(0.0, v_lo), v_hi)  # no safe speed: brake as hard as possible
        w = turn_rate(v, w_ref, kappa)
        code = BRAKE
    elif evaded:
        code = MOVER if (v != v_veh or w != w_veh) else NONE
    elif v != v_veh or w != w_veh:
        v_ell, _, _ = solve(v_lo, v_hi, ell[0], ell[1], ell[2], ell[3], v_nom, w_nom,
                            w_ref, kappa, weight, lock)
        code = ELLIPSE if v_ell != v_veh else SCAN
    elif v_veh != v_nom or w_veh != w_nom:
        code = VEHICLE
    else:
        code = NONE
    h_r = d_min - k[RADIUS] - k[MARGIN] - braking(v, k[T_CMD], k[DECEL])
    car = math.isfinite(kappa)
    if (abs(v_nom) > STUCK_V
            and (abs(v) <= STUCK_V if car else code == BRAKE and not any_fast
                 and scan_min > k[RADIUS] + k[MARGIN] + ESCAPE_SCAN_CLEAR_M)
            and n_near > 0 and not any_moving and not evaded):
        # A car held at a standstill cannot turn in place. Unless it could start the way
        # the method asks from rest (the barrier with nothing to brake), it moves off
        # along a stopping path that stays clear: that way if it can (away from what is
        # behind), else the other way (backing away from what is ahead), its heading
        # turning the way the method asks. A unicycle held by a barrier below zero (no
        # command feasible) moves off straight, on every such tick (from rest only, it would
        # inch), unless something near moves or the scan sees what holds it
        # (lcnav_core.safety's docstring says why).
        go = 1.0 if v_nom > 0 else -1.0
        rest = np.empty(4)
        rest[0], rest[1], rest[2], rest[3] = -math.inf, math.inf, -math.inf, math.inf
        for j in range(n_near):
            add_barrier(rest, near_d[j], near_x[j], near_y[j], ex, ey, 0.0, 0.0, 0.0, k)
        # The fastest start from rest the barrier allows the way the method asks (0 if none:
        # below zero at rest, only speeds beyond the vehicle's would keep it).
        if go > 0:
            lo_s, hi_s = max(rest[0], 0.0), min(rest[1], k[V_MAX])
        else:
            lo_s, hi_s = max(-rest[3], 0.0), min(-rest[2], k[V_MAX])
        start = hi_s if lo_s <= hi_s else 0.0
        if start < 2.0 * k[ACCEL] * dt + STUCK_V:
            side = 1.0 if w_ref > 0 else -1.0
            for sign in (go, -go):
                if car and sign == go and approaches(near_x, near_y, n_near, th, go):
                    # Inching on towards what holds it would gain nothing (a unicycle's
                    # straight path is bounded by escape_speed: whatever holds it, within
                    # the margin, allows no speed towards it; the rest, only their gaps).
                    continue
                cap = min(abs(v_nom), 0.5 * k[V_MAX]) if sign == go else 0.5 * k[V_MAX]
                u, least = escape_speed(near_d, near_x, near_y, n_near, th, sign, cap,
                                        kappa if car else 0.0, k)
                v_esc = min(max(sign * u, v_lo), v_hi)
                w_esc = side * kappa * abs(v_esc) if car else 0.0
                if u > STUCK_V and v_esc * sign > 0.0 and w_lo <= w_esc <= w_hi:
                    v, w, h_r = v_esc, w_esc, least
                    code = ESCAPE
                    break
    return v, w, code, h_r



@_helper
def filter_scratch(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                    np.ndarray, np.ndarray, np.ndarray]:
    """filter_robot's scratch space for n = M + K obstacles and points, allocated once per
    batch: ell, both, st (static barriers c0, nx, ny), mv (movers within reach), thr,
    near_d, near_x, near_y (what a car's escape must keep clear of)."""
    return (np.empty(4), np.empty(4), np.empty((n, 3)), np.empty((n, 7)), np.empty(n),
            np.empty(n), np.empty(n), np.empty(n))


@_kernel(types.void(F2, F2, F2, F3, B2, F3, F3, B2, F1, F2W, I1W, F1W))
def filter_kernel(pose: np.ndarray, command: np.ndarray, previous: np.ndarray,
                  ellipses: np.ndarray, valid: np.ndarray, velocity: np.ndarray,
                  points: np.ndarray, point_valid: np.ndarray, k: np.ndarray,
                  out: np.ndarray, code: np.ndarray, h_min: np.ndarray) -> None:
    """The safety layer for every robot: writes the command (B, 2), the FILTER_* code and the
    smallest barrier value after the command."""
    ell, both, st, mv, thr, near_d, near_x, near_y = filter_scratch(
        ellipses.shape[1] + points.shape[1])
    for r in range(pose.shape[0]):
        v, w, c, h = filter_robot(pose[r, 0], pose[r, 1], pose[r, 2], command[r, 0],
                                  command[r, 1], previous[r, 0], previous[r, 1], ellipses[r],
                                  valid[r], velocity[r], points[r], point_valid[r], k, ell,
                                  both, st, mv, thr, near_d, near_x, near_y, 0.0)
        out[r, 0], out[r, 1] = v, w
        code[r] = c
        h_min[r] = h
