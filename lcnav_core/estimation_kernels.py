"""Compiled kernels of the ellipse estimator (`lcnav_core.estimation`), one per pipeline stage.

Why compiled: one estimator step handles ~10 tracks, ~30 hits and ~1,600 stored points, so
nearly every numpy call works on a few dozen numbers and costs its fixed overhead (~1 us), not
its arithmetic. Batched numpy needed ~500 such calls per step (0.74 ms); these loops do the
same arithmetic in one call per stage. numba (LLVM) compiles them; `fastmath` stays off, so
IEEE semantics hold, no reassociation or contraction happens, and a given machine gives
bit-identical results run after run.

Every kernel has an explicit signature: it is compiled (or loaded from numba's on-disk cache
beside this file) once when the module is imported, never in the middle of a run, and an
argument of the wrong dtype or layout is a TypeError rather than a silent recompilation. Inputs
are typed read-only, which also accepts writable arrays (the estimator's state arrays are
read-only values); the kernels that change an array in place say so.

The small dense linear algebra (a 3x3 and 5x5 solve, a 2x2 symmetric and a 3x3 real
eigenproblem) is written out: numba's `np.linalg` needs SciPy's LAPACK, and these sizes are
solved exactly enough in closed form (see `_eig3`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, cast

import numpy as np
from numba import types

from lcnav_core.kernels import B1, B1W, B2, B2W, F1, F1W, F2, F2W, F3, F3W, I1, I1W
from lcnav_core.kernels import helper as _helper
from lcnav_core.kernels import kernel as _kernel

_HALF_PI = 0.5 * math.pi
_TWO_PI = 2.0 * math.pi
_SQRT2 = math.sqrt(2.0)
#: Grid keys pack (track row, cell x, cell y) into one int64: 21 bits per cell coordinate.
_CELL_BITS = 21
_CELL_OFFSET = 1 << (_CELL_BITS - 1)
_CELL_MASK = (1 << _CELL_BITS) - 1

_f8, _i8, _b1 = types.float64, types.int64, types.boolean
_tuple = cast(Callable[..., Any], types.Tuple)


# --------------------------------------------------------------------------------------------
# Scalars and small linear algebra
# --------------------------------------------------------------------------------------------


@_helper
def wrap_half_pi(angle: float) -> float:
    """Angle modulo pi into [-pi/2, pi/2) (an ellipse's tilt, or a tilt difference)."""
    return angle - math.pi * float(np.floor((angle + _HALF_PI) / math.pi))


@_helper
def wrap_pi(angle: float) -> float:
    """Angle into [-pi, pi)."""
    return angle - _TWO_PI * float(np.floor((angle + math.pi) / _TWO_PI))


@_helper
def _normalised_radius2(h: float, k: float, a: float, b: float, om: float,
                        px: float, py: float) -> float:  # fmt: skip
    """(p - c)^T Q (p - c) of point p for the ellipse (h, k, a, b, om): 1 on the boundary."""
    c = math.cos(om)
    s = math.sin(om)
    dx = px - h
    dy = py - k
    xl = (c * dx + s * dy) / a
    yl = (c * dy - s * dx) / b
    return xl * xl + yl * yl


@_helper
def _solve_in_place(a: Any, b: Any) -> bool:
    """Solve a X = b by Gaussian elimination with partial pivoting; a (n, n) and b (n, m) are
    overwritten (b by X). False, with a and b undefined, when a is singular or not finite."""
    n = a.shape[0]
    m = b.shape[1]
    for col in range(n):
        piv = col
        big = abs(a[col, col])
        for r in range(col + 1, n):
            v = abs(a[r, col])
            if v > big:
                big = v
                piv = r
        if not big > 0.0 or not math.isfinite(big):
            return False
        if piv != col:
            for c in range(n):
                a[col, c], a[piv, c] = a[piv, c], a[col, c]
            for c in range(m):
                b[col, c], b[piv, c] = b[piv, c], b[col, c]
        for r in range(col + 1, n):
            f = a[r, col] / a[col, col]
            if f != 0.0:
                for c in range(col + 1, n):
                    a[r, c] -= f * a[col, c]
                for c in range(m):
                    b[r, c] -= f * b[col, c]
    for col in range(n - 1, -1, -1):
        for c in range(m):
            acc = b[col, c]
            for j in range(col + 1, n):
                acc -= a[col, j] * b[j, c]
            b[col, c] = acc / a[col, col]
    return True


@_helper
def _matmul(a: Any, b: Any) -> Any:
    """a @ b for small matrices (numba's @ would need SciPy's BLAS)."""
    out = np.zeros((a.shape[0], b.shape[1]))
    for i in range(a.shape[0]):
        for j in range(b.shape[1]):
            for ll in range(a.shape[1]):
                out[i, j] += a[i, ll] * b[ll, j]
    return out


@_helper
def _eigh2(a: float, b: float, c: float) -> tuple[float, float, float, float]:
    """Eigen-decomposition of the symmetric [[a, b], [b, c]]: (small eigenvalue, large
    eigenvalue, cos t, sin t) with (cos t, sin t) the large one's unit eigenvector and
    (-sin t, cos t) the small one's. The small eigenvalue is det / large when that is
    positive, which is free of the cancellation of (a + c)/2 - r for thin distributions."""
    half_tr = 0.5 * (a + c)
    r = math.hypot(0.5 * (a - c), b)
    big = half_tr + r
    small = half_tr - r
    if big > 0.0:
        det_small = (a * c - b * b) / big
        if det_small >= 0.0:
            small = det_small
    t = 0.5 * math.atan2(2.0 * b, a - c)
    return small, big, math.cos(t), math.sin(t)


@_helper
def _eigvec3(m: Any, lam: float, out: Any) -> bool:
    """A null vector of (m - lam I) for a 3x3 m: the largest cross product of two of its
    rows (each is orthogonal to both rows, hence to the row space). False if all vanish."""
    r00, r01, r02 = m[0, 0] - lam, m[0, 1], m[0, 2]
    r10, r11, r12 = m[1, 0], m[1, 1] - lam, m[1, 2]
    r20, r21, r22 = m[2, 0], m[2, 1], m[2, 2] - lam
    best = 0.0
    for pair in range(3):
        if pair == 0:
            ax, ay, az, bx, by, bz = r00, r01, r02, r10, r11, r12
        elif pair == 1:
            ax, ay, az, bx, by, bz = r00, r01, r02, r20, r21, r22
        else:
            ax, ay, az, bx, by, bz = r10, r11, r12, r20, r21, r22
        cx = ay * bz - az * by
        cy = az * bx - ax * bz
        cz = ax * by - ay * bx
        nrm = cx * cx + cy * cy + cz * cz
        if nrm > best:
            best = nrm
            out[0], out[1], out[2] = cx, cy, cz
    return best > 0.0


@_helper
def _eig3(m: Any, vals: Any, vecs: Any, real: Any) -> None:
    """Eigenvalues and eigenvectors of a real 3x3 matrix (columns of vecs, any scale).

    The characteristic cubic is solved in closed form (trigonometric for three real roots,
    Cardano's one real root otherwise, with `real` False for the complex pair) and each root is
    polished by two Newton steps; the eigenvectors are null vectors of (m - lam I) from cross
    products of its rows. Halir-Flusser's reduced matrix C1^-1 M is similar to a symmetric one,
    so its roots are real up to rounding; the one the fit needs is near 0 for a good fit, where
    the cross-product null vector is accurate to rounding.
    """
    scale = 0.0
    for i in range(3):
        for j in range(3):
            scale = max(scale, abs(m[i, j]))
    for i in range(3):
        real[i] = False
        vals[i] = 0.0
    if not (scale > 0.0 and math.isfinite(scale)):
        return
    a = m / scale
    tr = a[0, 0] + a[1, 1] + a[2, 2]
    c2 = (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0] + a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
          + a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])  # fmt: skip
    det = (a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])
           - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
           + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]))  # fmt: skip
    # lam^3 - tr lam^2 + c2 lam - det = 0; lam = t + tr/3 gives t^3 + p t + q = 0
    p = c2 - tr * tr / 3.0
    q = -2.0 * tr * tr * tr / 27.0 + tr * c2 / 3.0 - det
    disc = 4.0 * p * p * p + 27.0 * q * q  # > 0: one real root
    roots = np.empty(3)
    n_real = 3
    if p < 0.0 and disc <= 1e-12 * (4.0 * abs(p * p * p) + 27.0 * q * q):
        amp = 2.0 * math.sqrt(-p / 3.0)
        arg = (3.0 * q / (2.0 * p)) * math.sqrt(-3.0 / p)
        arg = min(1.0, max(-1.0, arg))
        phi = math.acos(arg) / 3.0
        for kk in range(3):
            roots[kk] = amp * math.cos(phi - _TWO_PI * kk / 3.0)
    else:
        sq = math.sqrt(max(q * q / 4.0 + p * p * p / 27.0, 0.0))
        roots[0] = np.cbrt(-0.5 * q + sq) + np.cbrt(-0.5 * q - sq)
        n_real = 1
    vec = np.empty(3)
    for kk in range(n_real):
        lam = roots[kk] + tr / 3.0
        for _ in range(2):
            f = ((lam - tr) * lam + c2) * lam - det
            df = (3.0 * lam - 2.0 * tr) * lam + c2
            if df != 0.0 and math.isfinite(f / df):
                lam -= f / df
        if _eigvec3(a, lam, vec):
            vals[kk] = lam * scale
            real[kk] = True
            for i in range(3):
                vecs[i, kk] = vec[i]


# --------------------------------------------------------------------------------------------
# Points and clustering
# --------------------------------------------------------------------------------------------


@_kernel(_tuple((I1W, F1W, F1W, F1W, F2W, F1W))(F1, F1, F1, B1, _f8, _f8))
def scan_hits(pose: Any, angles: Any, ranges: Any, hit: Any, sigma_m: float,
              angular_sigma: float) -> Any:  # fmt: skip
    """The hits of a scan: (beam indices (K,), ranges r (K,), r cos a, r sin a (K,) relative to
    the sensor, world points (K, 2), variances (K,) sigma_m^2 + (r angular_sigma)^2), with a
    the beam's world angle."""
    n = 0
    for i in range(hit.shape[0]):
        if hit[i]:
            n += 1
    beams = np.empty(n, np.int64)
    r = np.empty(n)
    rc = np.empty(n)
    rs = np.empty(n)
    pts = np.empty((n, 2))
    var = np.empty(n)
    j = 0
    for i in range(hit.shape[0]):
        if hit[i]:
            a = pose[2] + angles[i]
            beams[j] = i
            r[j] = ranges[i]
            rc[j] = ranges[i] * math.cos(a)
            rs[j] = ranges[i] * math.sin(a)
            pts[j, 0] = pose[0] + rc[j]
            pts[j, 1] = pose[1] + rs[j]
            var[j] = sigma_m**2 + (ranges[i] * angular_sigma) ** 2
            j += 1
    return beams, r, rc, rs, pts, var


@_kernel(_tuple((I1W, I1W))(F1, I1, F1, F1, F1, _b1, _f8, _f8, _f8, _i8))
def segments(angles: Any, beams: Any, r: Any, x: Any, y: Any, full_circle: bool, lam: float,
             sigma_mult: float, sigma_m: float, max_missing: int) -> Any:  # fmt: skip
    """Adaptive-breakpoint segments (see `estimation.cluster_points`) as (order (K,), bounds
    (S + 1,)): segment i is order[bounds[i]:bounds[i + 1]]. x, y: hits relative to the sensor."""
    n = beams.shape[0]
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(1, np.int64)
    n_beams = angles.shape[0]
    brk = np.empty(n, np.bool_)
    n_cut = 0
    for j in range(n):
        nx = j + 1 if j + 1 < n else 0  # pair j joins hits j and j+1 (K-1 and 0 on a circle)
        dphi = abs(wrap_pi(angles[beams[nx]] - angles[beams[j]]))
        gap = math.hypot(x[nx] - x[j], y[nx] - y[j])
        ok_angle = dphi < lam
        thresh = 0.0
        if ok_angle:
            thresh = min(r[j], r[nx]) * math.sin(dphi) / math.sin(lam - dphi)
            thresh = thresh + sigma_mult * sigma_m
        missing = (beams[nx] - beams[j] - 1) % n_beams
        b = (not ok_angle) or gap > thresh or missing > max_missing
        if j == n - 1 and (not full_circle or n == 1):
            b = True  # the last hit does not neighbour the first
        brk[j] = b
        if b:
            n_cut += 1
    if n_cut == 0:
        # a closed loop of returns (the robot is surrounded): one segment
        bounds = np.empty(2, np.int64)
        bounds[0] = 0
        bounds[1] = n
        return np.arange(n), bounds
    last_cut = n - 1
    while not brk[last_cut]:
        last_cut -= 1
    # rotate so the sweep starts right after a break: the wrap-straddling segment is whole
    start = (last_cut + 1) % n
    order = np.empty(n, np.int64)
    for i in range(n):
        order[i] = (start + i) % n
    bounds = np.empty(n_cut + 1, np.int64)
    bounds[0] = 0
    s = 1
    for i in range(n):
        if brk[order[i]]:
            bounds[s] = i + 1
            s += 1
    return order, bounds


@_kernel(B1W(F1, F1, F1, _f8, F2, _f8))
def carved(pose: Any, angles: Any, ranges: Any, range_max: float, pts: Any,
           margin: float) -> Any:  # fmt: skip
    """Which points (N, 2) the scan shows to be free space (see `estimation.carved_points`)."""
    n_beams = angles.shape[0]
    n = pts.shape[0]
    out = np.zeros(n, np.bool_)
    if n_beams < 2 or n == 0:
        return out
    order = np.argsort(angles, kind="mergesort")
    sorted_ang = angles[order]
    steps = np.sort(sorted_ang[1:] - sorted_ang[:-1])
    mid = steps.shape[0] // 2
    step = steps[mid] if steps.shape[0] % 2 else (steps[mid - 1] + steps[mid]) / 2
    for i in range(n):
        dx = pts[i, 0] - pose[0]
        dy = pts[i, 1] - pose[1]
        rp = math.hypot(dx, dy)
        bearing = wrap_pi(math.atan2(dy, dx) - pose[2])
        # searchsorted(sorted_ang, bearing), started from the uniform-spacing guess: the
        # two walks make it exact for any spacing, and short for the usual uniform beams
        guess = (bearing - sorted_ang[0]) / step if step > 0.0 else 0.0
        j = 0 if not guess > 0.0 else (n_beams if guess >= n_beams else math.ceil(guess))
        while j > 0 and sorted_ang[j - 1] >= bearing:
            j -= 1
        while j < n_beams and sorted_ang[j] < bearing:
            j += 1
        lo = order[(j - 1) % n_beams]
        hi = order[j % n_beams]
        # the bracketing pair must be neighbours (not the two ends of a partial field of view)
        span = abs(wrap_pi(angles[hi] - angles[lo]))
        reach = rp + margin
        out[i] = (span <= 1.5 * step and reach < range_max and ranges[lo] > reach
                  and ranges[hi] > reach)  # fmt: skip
    return out


# --------------------------------------------------------------------------------------------
# Association and the point store
# --------------------------------------------------------------------------------------------


@_kernel(_tuple((I1W, _i8, F2W, B2W, I1W))(F2, I1, I1, F2, F3, _f8, _f8, _f8, _f8))
def associate(pts: Any, order: Any, bounds: Any, x: Any, P: Any, gate_margin: float,
              gate_sigma_mult: float, gate_sigma_max: float,
              min_fraction: float) -> Any:  # fmt: skip
    """Gate the scan's points (K, 2) against the T tracks and match whole segments.

    Returns (row (K,) per point: the matched track, or T + i for the i-th unmatched segment;
    the number of unmatched segments; rho2 (K, T) normalised radii^2 in the gates; matched
    (S, T) which tracks each segment matches; n_match (S,)). A segment matching several
    tracks has its points on its first match here; `estimation._associate` splits it."""
    n_pts = pts.shape[0]
    n_t = x.shape[0]
    n_seg = bounds.shape[0] - 1
    rho2 = np.empty((n_pts, n_t))
    for t in range(n_t):
        sigma = min(math.sqrt(P[t, 0, 0] + P[t, 1, 1]), gate_sigma_max)
        grow = gate_margin + gate_sigma_mult * sigma
        for i in range(n_pts):
            rho2[i, t] = _normalised_radius2(x[t, 0], x[t, 1], x[t, 2] + grow, x[t, 3] + grow,
                                             x[t, 4], pts[i, 0], pts[i, 1])  # fmt: skip
    row = np.empty(n_pts, np.int64)
    matched = np.zeros((max(n_seg, 0), n_t), np.bool_)
    n_match = np.zeros(max(n_seg, 0), np.int64)
    n_new = 0
    for s in range(n_seg):
        lo, hi = bounds[s], bounds[s + 1]
        need = max(math.ceil(min_fraction * (hi - lo)), 1.0)
        first = -1
        for t in range(n_t):
            count = 0
            for i in range(lo, hi):
                if rho2[order[i], t] <= 1.0:
                    count += 1
            if count >= need:
                matched[s, t] = True
                n_match[s] += 1
                if first < 0:
                    first = t
        if first < 0:
            first = n_t + n_new
            n_new += 1
        for i in range(lo, hi):
            row[order[i]] = first
    return row, n_new, rho2, matched, n_match


@_helper
def _thin(rows: Any, xy: Any, cell: Any, cap: int, cell_max: float, cap_long: int) -> Any:
    """See `thin`."""
    n_rows = cell.shape[0]
    n = rows.shape[0]
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), cell.copy()
    key = np.empty(n, np.int64)
    for i in range(n):
        c = cell[rows[i]]
        cx = np.int64(math.floor(xy[i, 0] / c)) + _CELL_OFFSET
        cy = np.int64(math.floor(xy[i, 1] / c)) + _CELL_OFFSET
        key[i] = ((rows[i] << (2 * _CELL_BITS)) | ((cx & _CELL_MASK) << _CELL_BITS)
                  | (cy & _CELL_MASK))  # fmt: skip
    # the newest (largest index) point of each key, found on a sort of the keys
    perm = np.argsort(key)
    survives = np.zeros(n, np.bool_)
    i = 0
    while i < n:
        newest = perm[i]
        j = i + 1
        while j < n and key[perm[j]] == key[perm[i]]:
            newest = max(newest, perm[j])
            j += 1
        survives[newest] = True
        i = j
    # grouped by row, oldest first: a counting sort by row of the survivors in index order
    counts = np.zeros(n_rows, np.int64)
    for i in range(n):
        if survives[i]:
            counts[rows[i]] += 1
    slot = np.cumsum(counts) - counts
    keep = np.empty(slot[-1] + counts[-1], np.int64)
    for i in range(n):
        if survives[i]:
            keep[slot[rows[i]]] = i
            slot[rows[i]] += 1
    n_keep = keep.shape[0]
    new_cell = cell.copy()
    row_cap = np.empty(n_rows, np.int64)
    over = False
    for r in range(n_rows):
        coarse = cell[r] >= cell_max  # a long shape's cell: no coarser, the larger cap
        row_cap[r] = cap_long if coarse else cap
        if counts[r] > row_cap[r]:
            if not coarse:
                new_cell[r] = min(2.0 * cell[r], cell_max)
            over = True
    if over:
        # keep the newest `row_cap` of each row
        sel = np.empty(n_keep, np.bool_)
        start = 0
        for r in range(n_rows):
            for i in range(counts[r]):
                sel[start + i] = counts[r] - 1 - i < row_cap[r]
            start += counts[r]
        keep = keep[sel]
    kept_rows = np.empty(keep.shape[0], np.int64)
    for i in range(keep.shape[0]):
        kept_rows[i] = rows[keep[i]]
    return keep, kept_rows, new_cell


@_kernel(_tuple((I1W, I1W, F1W))(I1, F2, F1, _i8, _f8, _i8))
def thin(rows: Any, xy: Any, cell: Any, cap: int, cell_max: float, cap_long: int) -> Any:
    """The points to keep of a track store (see `estimation._thin`): (indices into the input,
    grouped by row, oldest first; their rows; the per-row cells, doubled where still over)."""
    return _thin(rows, xy, cell, cap, cell_max, cap_long)


@_kernel(_tuple((I1W, F2W, F1W, F1W, F1W, I1W))(I1, F2, F1, F1, I1, F2, F1, _f8, F1, _i8, _f8,
                                                 _i8))
def accumulate(pt_rows: Any, pt_xy: Any, pt_var: Any, pt_t: Any, new_rows: Any, new_xy: Any,
               new_var: Any, t: float, cell: Any, cap: int, cell_max: float,
               cap_long: int) -> Any:  # fmt: skip
    """The point store after a scan: the stored points (rows, xy, variances, times), then the
    scan's new ones (time t), thinned (`_thin`). Returns (rows, xy, var, t of the kept points,
    grouped by row, oldest first; the per-row cells; the per-row point counts)."""
    n_old = pt_rows.shape[0]
    n = n_old + new_rows.shape[0]
    rows = np.empty(n, np.int64)
    xy = np.empty((n, 2))
    rows[:n_old] = pt_rows
    rows[n_old:] = new_rows
    xy[:n_old] = pt_xy
    xy[n_old:] = new_xy
    keep, kept_rows, new_cell = _thin(rows, xy, cell, cap, cell_max, cap_long)
    m = keep.shape[0]
    out_xy = np.empty((m, 2))
    out_var = np.empty(m)
    out_t = np.empty(m)
    counts = np.zeros(cell.shape[0], np.int64)
    for j in range(m):
        i = keep[j]
        out_xy[j, 0] = xy[i, 0]
        out_xy[j, 1] = xy[i, 1]
        out_var[j] = pt_var[i] if i < n_old else new_var[i - n_old]
        out_t[j] = pt_t[i] if i < n_old else t
        counts[kept_rows[j]] += 1
    return kept_rows, out_xy, out_var, out_t, new_cell, counts


# --------------------------------------------------------------------------------------------
# Fit and surround
# --------------------------------------------------------------------------------------------


@_helper
def _conic_to_ellipse(conic: Any, out: Any) -> bool:
    """General conic a x^2 + b xy + c y^2 + d x + e y + f = 0 (6,) -> ellipse (h, k, A, B,
    Omega) in out; False (out undefined) unless it is a real, non-degenerate ellipse.

    SPEC §0's corrected inversion: the centred form is scaled to the paper's
    a'(x-h)^2 + b'(y-k)^2 + c'(x-h)(y-k) = 1, Omega = 0.5 atan2(-c', b' - a'), and the
    semi-axes come from the eigenvalues of [[a', c'/2], [c'/2, b']] (the small one as
    det/large, free of cancellation for thin ellipses)."""
    a, b, c, d, e, f = conic[0], conic[1], conic[2], conic[3], conic[4], conic[5]
    det = 4.0 * a * c - b * b
    if not det > 1e-12 * (a * a + b * b + c * c):
        return False
    h = (b * e - 2.0 * c * d) / det
    k = (b * d - 2.0 * a * e) / det
    g = -(a * h * h + b * h * k + c * k * k + d * h + e * k + f)
    if not abs(g) > 1e-300:
        return False
    qa, qb, qc = a / g, c / g, b / g  # paper's a', b' (y^2), c' (cross term)
    l_big = 0.5 * (qa + qb + math.hypot(qa - qb, qc))
    if not l_big > 0.0:
        return False
    l_small = (qa * qb - 0.25 * qc * qc) / l_big
    if not (l_small > 0.0 and math.isfinite(h) and math.isfinite(k)
            and math.isfinite(l_small) and math.isfinite(l_big)):  # fmt: skip
        return False
    out[0] = h
    out[1] = k
    out[2] = 1.0 / math.sqrt(l_small)
    out[3] = 1.0 / math.sqrt(l_big)
    out[4] = wrap_half_pi(0.5 * math.atan2(-qc, qb - qa))
    return True


@_helper
def _fit_one(xy: Any, w: Any, min_minor: float, thickness: float, ratio: float,
             max_extent: float, out: Any) -> bool:  # fmt: skip
    """`estimation.fit_ellipses` for one point set xy (n, 2) with weights w (n,) (0: ignore
    the point; at least one > 0). Writes the ellipse into out (5,); True when the box
    fallback was used."""
    n_pts = xy.shape[0]
    wsum = 0.0
    mx = 0.0
    my = 0.0
    n = 0
    for i in range(n_pts):
        if w[i] > 0.0:
            n += 1
            wsum += w[i]
            mx += w[i] * xy[i, 0]
            my += w[i] * xy[i, 1]
    mx /= wsum
    my /= wsum
    r2sum = 0.0
    for i in range(n_pts):
        if w[i] > 0.0:
            qx = xy[i, 0] - mx
            qy = xy[i, 1] - my
            r2sum += w[i] * (qx * qx + qy * qy)
    rms = math.sqrt(r2sum / wsum)
    tiny = rms <= 1e-12
    s = 1.0 if tiny else rms

    # weighted scatter of the design [x^2, xy, y^2, x, y, 1] of the normalised points u
    scatter = np.zeros((6, 6))
    d = np.empty(6)
    radius2 = 0.0
    for i in range(n_pts):
        if w[i] > 0.0:
            ux = (xy[i, 0] - mx) / s
            uy = (xy[i, 1] - my) / s
            radius2 = max(radius2, ux * ux + uy * uy)
            d[0], d[1], d[2], d[3], d[4], d[5] = ux * ux, ux * uy, uy * uy, ux, uy, 1.0
            for j in range(6):
                wd = w[i] * d[j]
                for kk in range(j, 6):
                    scatter[j, kk] += wd * d[kk]
    for j in range(6):
        for kk in range(j):
            scatter[j, kk] = scatter[kk, j]

    # principal axes: the collinearity test and the fallback box
    small, big, ca, sa = _eigh2(scatter[3, 3] / wsum, scatter[3, 4] / wsum, scatter[4, 4] / wsum)
    minor_std = math.sqrt(max(small, 0.0)) * rms
    major_std = math.sqrt(max(big, 0.0)) * rms
    ok = not (tiny or n < 5 or minor_std < thickness or minor_std < ratio * major_std)
    tmat = np.empty((3, 3))
    vecs = np.zeros((3, 3))
    best = -1

    if ok:
        # Halir-Flusser: eliminate the linear part, T = -S3^-1 S2^T, M = S1 + S2 T, then the
        # eigenvector of C1^-1 M with 4ac - b^2 > 0
        s3 = scatter[3:, 3:].copy()
        for j in range(3):
            for kk in range(3):
                tmat[j, kk] = scatter[kk, 3 + j]  # S2^T
        ok = _solve_in_place(s3, tmat)
    if ok:
        for j in range(3):
            for kk in range(3):
                tmat[j, kk] = -tmat[j, kk]
        m = scatter[:3, :3] + _matmul(scatter[:3, 3:], tmat)
        mc = np.empty((3, 3))
        for kk in range(3):  # C1^-1 M: rows (2, 1, 0) scaled by (1/2, -1, 1/2)
            mc[0, kk] = 0.5 * m[2, kk]
            mc[1, kk] = -m[1, kk]
            mc[2, kk] = 0.5 * m[0, kk]
        vals = np.empty(3)
        real = np.empty(3, np.bool_)
        _eig3(mc, vals, vecs, real)
        best_cond = -np.inf
        for kk in range(3):
            if real[kk]:
                v0, v1, v2 = vecs[0, kk], vecs[1, kk], vecs[2, kk]
                cond = (4.0 * v0 * v2 - v1 * v1) / (v0 * v0 + v1 * v1 + v2 * v2)
                if cond > best_cond:
                    best_cond = cond
                    best = kk
        ok = best >= 0 and best_cond > 0.0
    if ok:
        conic = np.empty(6)
        for j in range(3):
            conic[j] = vecs[j, best]
        for j in range(3):
            conic[3 + j] = (tmat[j, 0] * conic[0] + tmat[j, 1] * conic[1]
                            + tmat[j, 2] * conic[2])  # fmt: skip
        ell_u = np.empty(5)
        ok = _conic_to_ellipse(conic, ell_u)
        if ok:
            # reject conics that extrapolate far beyond the points (too little curvature)
            lim = max_extent * max(math.sqrt(radius2), 1e-12)
            ok = ell_u[2] <= lim and math.hypot(ell_u[0], ell_u[1]) <= lim
        if ok:
            out[0] = mx + s * ell_u[0]
            out[1] = my + s * ell_u[1]
            out[2] = s * ell_u[2]
            out[3] = s * ell_u[3]
            out[4] = ell_u[4]
    if not ok:
        # the principal-axis box of the points, as the ellipse through its corners
        hi_u, lo_u, hi_v, lo_v = -np.inf, np.inf, -np.inf, np.inf
        for i in range(n_pts):
            if w[i] > 0.0:
                ux = (xy[i, 0] - mx) / s
                uy = (xy[i, 1] - my) / s
                pu = ca * ux + sa * uy  # along the major axis
                pv = -sa * ux + ca * uy  # along the minor axis
                hi_u, lo_u = max(hi_u, pu), min(lo_u, pu)
                hi_v, lo_v = max(hi_v, pv), min(lo_v, pv)
        cu, cv = 0.5 * (hi_u + lo_u), 0.5 * (hi_v + lo_v)
        ex, ey = 0.5 * (hi_u - lo_u) * rms, 0.5 * (hi_v - lo_v) * rms
        out[0] = mx + s * (cu * ca - cv * sa)
        out[1] = my + s * (cu * sa + cv * ca)
        b_box = max(_SQRT2 * ey, min_minor)
        # the ellipse of semi-minor b_box through the box corners (ey <= b_box / sqrt 2)
        out[2] = max(ex / math.sqrt(1.0 - (ey / b_box) ** 2), b_box)
        out[3] = b_box
        out[4] = wrap_half_pi(math.atan2(sa, ca))
    out[3] = max(out[3], min_minor)
    out[2] = max(out[2], out[3])
    return not ok


@_helper
def _min_scale_to_contain(ell: Any, xy: Any) -> float:
    """The factor both axes of ell need so that it holds every point xy (n, 2) (>= 1)."""
    rho2 = 1.0
    for i in range(xy.shape[0]):
        rho2 = max(rho2, _normalised_radius2(ell[0], ell[1], ell[2], ell[3], ell[4],
                                             xy[i, 0], xy[i, 1]))  # fmt: skip
    return math.sqrt(rho2)


@_kernel(_tuple((F2W, B1W))(F3, F2, _f8, _f8, _f8, _f8))
def fit_ellipses(pts: Any, weights: Any, min_minor: float, thickness: float, ratio: float,
                 max_extent: float) -> Any:  # fmt: skip
    """`estimation.fit_ellipses`, row by row: (ellipses (T, 5), fallback (T,))."""
    n_t = pts.shape[0]
    out = np.empty((n_t, 5))
    fallback = np.empty(n_t, np.bool_)
    for t in range(n_t):
        fallback[t] = _fit_one(pts[t], weights[t], min_minor, thickness, ratio, max_extent,
                               out[t])  # fmt: skip
    return out, fallback


@_kernel(F1W(F2, F3, B2))
def min_scale_to_contain(ell: Any, pts: Any, mask: Any) -> Any:
    """Per row, the axis factor (>= 1) that makes ell (T, 5) hold its masked points (T, P, 2)."""
    out = np.empty(ell.shape[0])
    for t in range(ell.shape[0]):
        out[t] = _min_scale_to_contain(ell[t], pts[t][mask[t]])
    return out


# --------------------------------------------------------------------------------------------
# Filter
# --------------------------------------------------------------------------------------------


@_kernel(_tuple((F1W, B1W))(F2, F3, F1, _f8, _f8, _f8, _f8, _f8))
def classify_motion(x: Any, P: Any, since: Any, t: float, speed_min: float, chi2_min: float,
                    confirm_s: float, axis_max: float) -> Any:  # fmt: skip
    """Which tracks move: major semi-axis at most `axis_max`, speed above `speed_min` and
    v^T P_v^-1 v above `chi2_min`, without a break for `confirm_s`. Returns (since when each
    velocity has been significant (inf: not now), moving)."""
    n = x.shape[0]
    since_out = np.empty(n)
    moving = np.empty(n, np.bool_)
    for r in range(n):
        if x[r, 2] > axis_max:  # a long shape's centre velocity is not observed (see caller)
            since_out[r] = np.inf
            moving[r] = False
            continue
        vx, vy = x[r, 5], x[r, 6]
        pxx, pxy, pyy = P[r, 5, 5], P[r, 5, 6], P[r, 6, 6]
        det = pxx * pyy - pxy**2
        chi = (vx**2 * pyy - 2 * vx * vy * pxy + vy**2 * pxx) / max(det, 1e-300)
        significant = math.hypot(vx, vy) > speed_min and chi > chi2_min
        since_out[r] = min(since[r], t) if significant else np.inf
        moving[r] = (t - since_out[r]) >= confirm_s
    return since_out, moving


@_kernel(_tuple((F2W, F3W))(F2, F3, _f8, _f8, _f8, _f8, _f8))
def predict(x: Any, P: Any, dt: float, proc_center: float, proc_accel: float, proc_axis: float,
            proc_omega: float) -> Any:  # fmt: skip
    """Constant-velocity centre, random-walk shape, over dt seconds: x' = F x,
    P' = F P F^T + Q with the white-acceleration Q of the centre."""
    n_t = x.shape[0]
    xn = x.copy()
    Pn = P.copy()
    if dt == 0.0:
        return xn, Pn
    qa = proc_accel
    qc = proc_center * dt + qa * dt**3 / 3.0
    qx = qa * dt**2 / 2.0
    qv = qa * dt
    qs = proc_axis * dt
    for t in range(n_t):
        xn[t, 0] = x[t, 0] + dt * x[t, 5]
        xn[t, 1] = x[t, 1] + dt * x[t, 6]
        # F P F^T: F adds dt times row/column 5 to 0 and 6 to 1
        for j in range(7):
            Pn[t, 0, j] += dt * P[t, 5, j]
            Pn[t, 1, j] += dt * P[t, 6, j]
        for i in range(7):
            Pn[t, i, 0] += dt * Pn[t, i, 5]
            Pn[t, i, 1] += dt * Pn[t, i, 6]
        Pn[t, 0, 0] += qc
        Pn[t, 1, 1] += qc
        Pn[t, 0, 5] += qx
        Pn[t, 5, 0] += qx
        Pn[t, 1, 6] += qx
        Pn[t, 6, 1] += qx
        Pn[t, 2, 2] += qs
        Pn[t, 3, 3] += qs
        Pn[t, 4, 4] += proc_omega * dt
        Pn[t, 5, 5] += qv
        Pn[t, 6, 6] += qv
    return xn, Pn


@_helper
def _meas_var(z: Any, extra: float, c_sigma: float, ax_sigma: float, om_sigma: float,
              out: Any) -> None:  # fmt: skip
    """Diagonal measurement variances (5,) of a measured ellipse z (see
    the filter notes in `estimation`)."""
    ecc = max(1.0 - z[3] / z[2], 0.05)
    out[0] = out[1] = c_sigma**2 + extra
    out[2] = out[3] = ax_sigma**2
    out[4] = (om_sigma / ecc) ** 2


@_helper
def _kf_update(x: Any, P: Any, z: Any, extra: float, c_sigma: float, ax_sigma: float,
               om_sigma: float) -> bool:  # fmt: skip
    """In place: Kalman update of one track x (7,), P (7, 7) with a measured ellipse z (5,)
    (see `estimation._update`). False, leaving x and P as they were, if S is singular."""
    rvar = np.empty(5)
    _meas_var(z, extra, c_sigma, ax_sigma, om_sigma, rvar)
    S = P[:5, :5].copy()
    for i in range(5):
        S[i, i] += rvar[i]
    # right-hand sides: the innovation in both names of z, and P H^T transposed (P[:5, :])
    rhs = np.empty((5, 9))
    for i in range(5):
        rhs[i, 0] = z[i] - x[i]
    rhs[2, 1], rhs[3, 1] = z[3] - x[2], z[2] - x[3]
    rhs[0, 1], rhs[1, 1] = z[0] - x[0], z[1] - x[1]
    rhs[4, 1] = wrap_half_pi(z[4] + _HALF_PI - x[4])
    rhs[4, 0] = wrap_half_pi(rhs[4, 0])
    y_given = rhs[:, 0].copy()
    y_swapped = rhs[:, 1].copy()
    for i in range(5):
        for j in range(7):
            rhs[i, 2 + j] = P[i, j]
    if not _solve_in_place(S, rhs):
        return False
    m_given = 0.0
    m_swapped = 0.0
    for i in range(5):
        m_given += y_given[i] * rhs[i, 0]
        m_swapped += y_swapped[i] * rhs[i, 1]
    # the swapped name only when strictly closer (a non-finite distance counts as inf)
    y = y_swapped if m_swapped < (m_given if m_given < np.inf else np.inf) else y_given
    K = np.empty((7, 5))  # P H^T S^-1
    for i in range(7):
        for j in range(5):
            K[i, j] = rhs[j, 2 + i]
    for i in range(7):
        acc = 0.0
        for j in range(5):
            acc += K[i, j] * y[j]
        x[i] += acc
    # Joseph form: (I - K H) P (I - K H)^T + K R K^T, then symmetrised
    ikh = np.eye(7)
    for i in range(7):
        for j in range(5):
            ikh[i, j] -= K[i, j]
    Pn = _matmul(_matmul(ikh, P), ikh.T)
    for i in range(7):
        for j in range(7):
            for ll in range(5):
                Pn[i, j] += K[i, ll] * rvar[ll] * K[j, ll]
    for i in range(7):
        for j in range(7):
            P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
    # the same ellipse, named with A >= B and Omega in [-pi/2, pi/2)
    if x[3] > x[2]:
        x[2], x[3] = x[3], x[2]
        x[4] += _HALF_PI
        for j in range(7):
            P[2, j], P[3, j] = P[3, j], P[2, j]
        for i in range(7):
            P[i, 2], P[i, 3] = P[i, 3], P[i, 2]
    x[4] = wrap_half_pi(x[4])
    return True


@_kernel(_i8(F2W, F3W, F2, F1, _f8, _f8, _f8))
def kf_update(x: Any, P: Any, z: Any, extra: Any, c_sigma: float, ax_sigma: float,
              om_sigma: float) -> int:  # fmt: skip
    """In place: `_kf_update` of every row; returns the number of rows left unchanged
    because their innovation covariance was singular."""
    failed = 0
    for t in range(x.shape[0]):
        if not _kf_update(x[t], P[t], z[t], extra[t], c_sigma, ax_sigma, om_sigma):
            failed += 1
    return failed


@_kernel(_i8(F2W, F3W, I1, B1, F2, F1, I1, I1, _f8, _f8, _f8, _f8, _f8, _f8, _f8, _f8, _f8,
             _f8, _f8))  # fmt: skip
def fit_and_filter(x: Any, P: Any, upd: Any, is_new: Any, xy: Any, var: Any, starts: Any,
                   counts: Any, min_minor: float, thickness: float, ratio: float,
                   max_extent: float, surround_margin: float, shrink_step: float,
                   c_sigma: float, ax_sigma: float, om_sigma: float, growth_gain: float,
                   init_v_sigma: float) -> int:  # fmt: skip
    """In place on x (T, 7), P (T, 7, 7): steps 6-7 of the pipeline for the rows `upd`
    (`is_new` per entry: initialise instead of update) whose points are
    xy[starts[r]:starts[r] + counts[r]] with variances var.

    Per row: fit (weights 1/var, scaled to max 1), surround every point with a margin; a new
    row takes that ellipse with zero velocity; an old one bounds its shrink against the
    prediction, is updated, and the posterior is projected back onto "surrounds all points,
    shrinks at most one step". Returns the number of rows whose update was skipped (singular
    innovation covariance, which a positive measurement noise rules out)."""
    failed = 0
    z = np.empty(5)
    rvar = np.empty(5)
    for j in range(upd.shape[0]):
        r = upd[j]
        lo = starts[r]
        pts = xy[lo:lo + counts[r]]
        w = np.empty(pts.shape[0])
        wmax = 0.0
        for i in range(pts.shape[0]):
            w[i] = 1.0 / var[lo + i]
            wmax = max(wmax, w[i])
        for i in range(pts.shape[0]):
            w[i] /= wmax  # conditioning only; the fit is scale-free in w
        _fit_one(pts, w, min_minor, thickness, ratio, max_extent, z)
        sc = _min_scale_to_contain(z, pts)
        z[2] = z[2] * sc + surround_margin
        z[3] = z[3] * sc + surround_margin
        if is_new[j]:
            for i in range(5):
                x[r, i] = z[i]
            x[r, 5] = x[r, 6] = 0.0
            _meas_var(z, 0.0, c_sigma, ax_sigma, om_sigma, rvar)
            P[r] = 0.0
            for i in range(5):
                P[r, i, i] = rvar[i]
            P[r, 5, 5] = P[r, 6, 6] = init_v_sigma**2
            continue
        # bounded shrink against the prediction (axes compared by size: A >= B in both)
        floor_a = x[r, 2] - shrink_step
        floor_b = x[r, 3] - shrink_step
        growth = max(z[2] - x[r, 2], 0.0) + max(z[3] - x[r, 3], 0.0)
        z[2] = max(z[2], floor_a)
        z[3] = max(z[3], floor_b)
        if not _kf_update(x[r], P[r], z, (growth_gain * growth) ** 2, c_sigma, ax_sigma,
                          om_sigma):  # fmt: skip
            failed += 1
            continue
        # projection: the posterior must still surround every point and not shrink more than
        # a step (the filter alone would lag behind a growing estimate)
        x[r, 2] = max(x[r, 2], floor_a)
        x[r, 3] = max(x[r, 3], floor_b)
        sc = _min_scale_to_contain(x[r, :5], pts)
        if sc > 1.0:
            x[r, 2] = x[r, 2] * sc + surround_margin
            x[r, 3] = x[r, 3] * sc + surround_margin
    return failed


# --------------------------------------------------------------------------------------------
# Links round a wall's points (`lcnav_core.chains.point_links`)
# --------------------------------------------------------------------------------------------


@_helper
def _lexsort3(a: Any, b: Any, c: Any) -> Any:
    """np.lexsort((c, b, a)) of three int64 arrays: the stable order by (a, b, c). One
    counting sort on the packed key (a, b, c) when its range is small (a wall's cells: tens
    to hundreds of keys), else one stable sort of that key, else (a range beyond int64)
    three stable sorts, minor key first."""
    n = a.shape[0]
    if n == 0:
        return np.zeros(0, np.int64)
    lo_a, hi_a, lo_b, hi_b, lo_c, hi_c = a[0], a[0], b[0], b[0], c[0], c[0]
    for i in range(n):
        lo_a, hi_a = min(lo_a, a[i]), max(hi_a, a[i])
        lo_b, hi_b = min(lo_b, b[i]), max(hi_b, b[i])
        lo_c, hi_c = min(lo_c, c[i]), max(hi_c, c[i])
    span_a = float(hi_a - lo_a) + 1.0
    span_b = float(hi_b - lo_b) + 1.0
    span_c = float(hi_c - lo_c) + 1.0
    if span_a * span_b * span_c >= 2.0**62:
        order = np.argsort(c, kind="mergesort")
        order = order[np.argsort(b[order], kind="mergesort")]
        return order[np.argsort(a[order], kind="mergesort")]
    nb, nc = hi_b - lo_b + 1, hi_c - lo_c + 1
    key = np.empty(n, np.int64)
    for i in range(n):
        key[i] = ((a[i] - lo_a) * nb + (b[i] - lo_b)) * nc + (c[i] - lo_c)
    n_keys = (hi_a - lo_a + 1) * nb * nc
    if n_keys > 4 * n + 4096:
        return np.argsort(key, kind="mergesort")
    slot = np.zeros(n_keys + 1, np.int64)  # counting sort: stable, in input order per key
    for i in range(n):
        slot[key[i] + 1] += 1
    for k in range(n_keys):
        slot[k + 1] += slot[k]
    order = np.empty(n, np.int64)
    for i in range(n):
        order[slot[key[i]]] = i
        slot[key[i]] += 1
    return order


@_helper
def _point_links(points: Any, owners: Any, cell_m: float, half_width_min: float,
                 straight_m: float, thin_m: float, stretch: float, squeeze: float) -> Any:
    """`chains.point_links` (see there; `stretch` its _POINT_STRETCH, `squeeze` the minor
    axis factor sqrt(1 - 1 / stretch^2)): (links (K, 5), their owners (K,), the thin
    fraction per owner up to the largest).

    The same arithmetic in the same order as the numpy formulation it replaces, so the
    results are bit-identical: sums run over each cell's points in their (stable) sort
    order, starting from 0.0, as np.bincount's do. The recursion into bent cells is a loop
    over levels: the links of every level, appended level by level, then stably sorted by
    owner, are the recursion's order (a stable sort by owner of the unbent links followed by
    the sub-level's owner-sorted links)."""
    size = 0
    for i in range(owners.shape[0]):
        size = max(size, owners[i] + 1)
    n_all = points.shape[0]
    links = np.empty((n_all, 5))  # every point ends in one link's cell: K <= N
    link_owner = np.empty(n_all, np.int64)
    n_links = 0
    thin = np.zeros(size)
    pts = points.copy()
    own = owners.copy()
    cell = cell_m
    top = True
    top_only = True
    while True:
        n = pts.shape[0]
        cx = np.empty(n, np.int64)
        cy = np.empty(n, np.int64)
        for i in range(n):
            cx[i] = np.int64(math.floor(pts[i, 0] / cell))
            cy[i] = np.int64(math.floor(pts[i, 1] / cell))
        order = _lexsort3(own, cx, cy)
        sp = np.empty((n, 2))
        so = np.empty(n, np.int64)
        group = np.empty(n, np.int64)
        g = -1
        for j in range(n):
            i = order[j]
            sp[j, 0] = pts[i, 0]
            sp[j, 1] = pts[i, 1]
            so[j] = own[i]
            if (j == 0 or cx[i] != cx[order[j - 1]] or cy[i] != cy[order[j - 1]]
                    or own[i] != own[order[j - 1]]):
                g += 1
            group[j] = g
        n_groups = g + 1
        count = np.zeros(n_groups)
        mx = np.zeros(n_groups)
        my = np.zeros(n_groups)
        for j in range(n):
            count[group[j]] += 1.0
            mx[group[j]] += sp[j, 0]
            my[group[j]] += sp[j, 1]
        for g in range(n_groups):
            mx[g] = mx[g] / count[g]
            my[g] = my[g] / count[g]
        sxx = np.zeros(n_groups)
        syy = np.zeros(n_groups)
        sxy = np.zeros(n_groups)
        rel = np.empty((n, 2))  # each point from its cell's mean, for the moments and the extents
        for j in range(n):
            g = group[j]
            rx = sp[j, 0] - mx[g]
            ry = sp[j, 1] - my[g]
            rel[j, 0] = rx
            rel[j, 1] = ry
            sxx[g] += rx * rx
            syy[g] += ry * ry
            sxy[g] += rx * ry
        omega = np.empty(n_groups)
        cw = np.empty(n_groups)
        sw = np.empty(n_groups)
        for g in range(n_groups):
            omega[g] = 0.5 * math.atan2(2.0 * sxy[g], sxx[g] - syy[g])  # principal axis
            cw[g] = math.cos(omega[g])
            sw[g] = math.sin(omega[g])
        u_lo = np.empty(n_groups)
        u_hi = np.empty(n_groups)
        v_lo = np.empty(n_groups)
        v_hi = np.empty(n_groups)
        for j in range(n):
            g = group[j]
            u = cw[g] * rel[j, 0] + sw[g] * rel[j, 1]
            v = -sw[g] * rel[j, 0] + cw[g] * rel[j, 1]
            if j == 0 or group[j - 1] != g:
                u_lo[g] = u_hi[g] = u
                v_lo[g] = v_hi[g] = v
            else:
                u_lo[g] = min(u_lo[g], u)
                u_hi[g] = max(u_hi[g], u)
                v_lo[g] = min(v_lo[g], v)
                v_hi[g] = max(v_hi[g], v)
        bent = np.zeros(n_groups, np.bool_)
        for g in range(n_groups):
            thickness = 0.5 * (v_hi[g] - v_lo[g])
            bent[g] = thickness > straight_m and count[g] >= 3.0
        if top:
            counted = np.zeros(size)
            for j in range(n):
                if j == 0 or group[j - 1] != group[j]:
                    g = group[j]
                    if count[g] >= 3.0:
                        counted[so[j]] += 1.0
                        if 0.5 * (v_hi[g] - v_lo[g]) <= thin_m:
                            thin[so[j]] += 1.0
            for k in range(size):
                thin[k] = thin[k] / max(counted[k], 1.0)
            top = False
        last = cell < 0.5 or not bent.any()
        for j in range(n):
            g = group[j]
            if (j > 0 and group[j - 1] == g) or (bent[g] and not last):
                continue
            half_l = max(0.5 * (u_hi[g] - u_lo[g]), half_width_min)
            half_w = max(0.5 * (v_hi[g] - v_lo[g]), half_width_min)
            uc = 0.5 * (u_lo[g] + u_hi[g])
            vc = 0.5 * (v_lo[g] + v_hi[g])
            la = stretch * half_l
            lb = half_w / squeeze
            links[n_links, 0] = mx[g] + (cw[g] * uc - sw[g] * vc)
            links[n_links, 1] = my[g] + (sw[g] * uc + cw[g] * vc)
            links[n_links, 2] = max(la, lb)
            links[n_links, 3] = min(la, lb)
            links[n_links, 4] = omega[g] if la >= lb else omega[g] + _HALF_PI
            link_owner[n_links] = so[j]
            n_links += 1
        if last:
            break
        top_only = False
        take = np.empty(n, np.bool_)
        for j in range(n):
            take[j] = bent[group[j]]
        pts = sp[take]
        own = so[take]
        cell = 0.5 * cell
    if top_only:  # one level: its links are in (owner, column, row) order already
        return links[:n_links].copy(), link_owner[:n_links].copy(), thin
    order = np.argsort(link_owner[:n_links], kind="mergesort")
    return links[order], link_owner[order], thin


@_kernel(_tuple((F2W, I1W, F1W))(F2, I1, _f8, _f8, _f8, _f8, _f8, _f8))
def point_links(points: Any, owners: Any, cell_m: float, half_width_min: float,
                straight_m: float, thin_m: float, stretch: float, squeeze: float) -> Any:
    """`_point_links` (`chains.point_links`)."""
    return _point_links(points, owners, cell_m, half_width_min, straight_m, thin_m, stretch,
                        squeeze)


@_kernel(_tuple((F1W, F1W, F1W, F2W, I1W))(F2, I1, I1, F2, _f8, _f8, _f8, _f8, _f8, _f8))
def wall_candidates(pt_xy: Any, pt_id: Any, ids: Any, ellipses: Any, cell_m: float,
                    half_width_min: float, straight_m: float, thin_m: float, stretch: float,
                    squeeze: float) -> Any:
    """What `estimation.wall_links` measures of its candidate tracks `ids` (C,),
    sorted, with ellipses (C, 5): per candidate (the thin fraction of its cells, the extent of
    its points along its ellipse's axis, the median of their normalised radius
    (p - c)^T Q (p - c)), and the links (K, 5) round the candidates' points with their owners
    (K,), sorted by owner (`_point_links` of the stored points whose id is a candidate's, in
    store order). A candidate must own points."""
    n_cand = ids.shape[0]
    take = np.zeros(pt_id.shape[0], np.bool_)
    n_pts = np.zeros(n_cand, np.int64)
    for i in range(pt_id.shape[0]):
        j = np.searchsorted(ids, pt_id[i])
        if j < n_cand and ids[j] == pt_id[i]:
            take[i] = True
            n_pts[j] += 1
    pts = pt_xy[take]
    own = pt_id[take]
    links, owner, thin_of = _point_links(pts, own, cell_m, half_width_min, straight_m, thin_m,
                                         stretch, squeeze)
    thin = np.empty(n_cand)
    extent = np.empty(n_cand)
    level = np.empty(n_cand)
    for j in range(n_cand):
        h, k = ellipses[j, 0], ellipses[j, 1]
        a, b, om = ellipses[j, 2], ellipses[j, 3], ellipses[j, 4]
        c = math.cos(om)
        s = math.sin(om)
        r2 = np.empty(n_pts[j])
        m = 0
        u_lo = math.inf
        u_hi = -math.inf
        for i in range(own.shape[0]):
            if own[i] != ids[j]:
                continue
            rx = pts[i, 0] - h
            ry = pts[i, 1] - k
            u = rx * c + ry * s
            v = -rx * s + ry * c
            u_lo = min(u_lo, u)
            u_hi = max(u_hi, u)
            ua = u / a
            vb = v / b
            r2[m] = ua * ua + vb * vb
            m += 1
        if m == 0:  # no points: nothing measured (chained_estimates never asks)
            thin[j] = extent[j] = level[j] = math.nan
            continue
        r2 = np.sort(r2)
        half = m // 2
        level[j] = r2[half] if m % 2 else (r2[half - 1] + r2[half]) / 2.0  # np.median's
        extent[j] = u_hi - u_lo
        thin[j] = thin_of[ids[j]]
    return thin, extent, level, links, owner
