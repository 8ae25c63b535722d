"""Plane geometry for lcnav: angles, ellipses, polygons, rays and discs.

Ellipses are arrays `(..., 5)` with columns `(h, k, A, B, Omega)`: centre, semi-axes
`A >= B > 0`, `Omega` the angle of the major axis counter-clockwise from +x (modulo pi).
Points are arrays `(..., 2)` in the world frame. Every function broadcasts over leading axes.
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

H, K, A, B, OMEGA = range(5)


def wrap_angle(angle: FloatArray | float) -> FloatArray:
    """Wrap to (-pi, pi]."""
    a = np.asarray(angle, dtype=np.float64)
    wrapped = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return np.where(wrapped == -np.pi, np.pi, wrapped)


def to_principal(points: FloatArray, ellipses: FloatArray) -> FloatArray:
    """Points (..., 2) in each ellipse's principal frame: `R(-Omega) (p - c)`."""
    c, s = np.cos(ellipses[..., OMEGA]), np.sin(ellipses[..., OMEGA])
    dx = points[..., 0] - ellipses[..., H]
    dy = points[..., 1] - ellipses[..., K]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def from_principal(vectors: FloatArray, ellipses: FloatArray) -> FloatArray:
    """Vectors (..., 2) rotated from the principal frame back to the world: `R(Omega) v`."""
    c, s = np.cos(ellipses[..., OMEGA]), np.sin(ellipses[..., OMEGA])
    vx, vy = vectors[..., 0], vectors[..., 1]
    return np.stack([c * vx - s * vy, s * vx + c * vy], axis=-1)


def ellipse_quadratic(ellipses: FloatArray) -> FloatArray:
    """Quadratic form Q (..., 2, 2) with `(p - c)^T Q (p - c) = 1` on the ellipse."""
    c, s = np.cos(ellipses[..., OMEGA]), np.sin(ellipses[..., OMEGA])
    ia2, ib2 = 1.0 / ellipses[..., A] ** 2, 1.0 / ellipses[..., B] ** 2
    q11 = c * c * ia2 + s * s * ib2
    q22 = s * s * ia2 + c * c * ib2
    q12 = c * s * (ia2 - ib2)
    return np.stack([np.stack([q11, q12], -1), np.stack([q12, q22], -1)], -2)


def ellipse_to_conic(ellipses: FloatArray) -> FloatArray:
    """The paper's conic coefficients (a, b, c) of eq 5: `a dx^2 + b dy^2 + c dx dy = 1`."""
    q = ellipse_quadratic(ellipses)
    return np.stack([q[..., 0, 0], q[..., 1, 1], 2.0 * q[..., 0, 1]], axis=-1)


def ellipse_from_conic(centre: FloatArray, conic: FloatArray) -> FloatArray:
    """Invert `ellipse_to_conic` (SPEC §0's corrected inversion).

    The paper's `A = 1/sqrt(a)`, `Omega = 0.5 atan(c/(b-a))` hold only for c = 0; the
    eigen-decomposition of `[[a, c/2], [c/2, b]]` is exact: the smaller eigenvalue is 1/A^2,
    and `Omega = 0.5 atan2(-c, b - a)`.
    """
    a, b, c = conic[..., 0], conic[..., 1], conic[..., 2]
    mean = 0.5 * (a + b)
    radius = np.hypot(0.5 * (a - b), 0.5 * c)
    major = 1.0 / np.sqrt(mean - radius)
    minor = 1.0 / np.sqrt(mean + radius)
    omega = wrap_angle(0.5 * np.arctan2(-c, b - a))
    return np.stack([centre[..., 0], centre[..., 1], major, minor, omega], axis=-1)


def normalise_ellipse(ellipses: FloatArray) -> FloatArray:
    """Swap axes where B > A (rotating Omega by pi/2) and wrap Omega to [-pi/2, pi/2)."""
    e = np.array(ellipses, dtype=np.float64, copy=True)
    swap = e[..., B] > e[..., A]
    a, b = e[..., A].copy(), e[..., B].copy()
    e[..., A] = np.where(swap, b, a)
    e[..., B] = np.where(swap, a, b)
    omega = e[..., OMEGA] + np.where(swap, 0.5 * np.pi, 0.0)
    e[..., OMEGA] = np.mod(omega + 0.5 * np.pi, np.pi) - 0.5 * np.pi
    return e


def ellipse_level(points: FloatArray, ellipses: FloatArray) -> FloatArray:
    """`(p - c)^T Q (p - c)`: < 1 inside, 1 on, > 1 outside."""
    ps = to_principal(points, ellipses)
    return (ps[..., 0] / ellipses[..., A]) ** 2 + (ps[..., 1] / ellipses[..., B]) ** 2


def radius_towards(points: FloatArray, ellipses: FloatArray) -> FloatArray:
    """Distance from each ellipse's centre to its boundary along the ray toward `points`.

    This is SPEC §3.13's D_OE when the ellipse is an ellipse of influence. A point at the
    centre gets the minor semi-axis (any direction would do; the smallest is the safe one).
    """
    ps = to_principal(points, ellipses)
    r = np.hypot(ps[..., 0], ps[..., 1])
    safe_r = np.where(r > 0.0, r, 1.0)
    # At the centre any unit vector keeps the expression finite; the result is replaced below.
    ux = np.where(r > 0.0, ps[..., 0] / safe_r, 1.0)
    uy = ps[..., 1] / safe_r
    boundary = 1.0 / np.sqrt((ux / ellipses[..., A]) ** 2 + (uy / ellipses[..., B]) ** 2)
    return np.where(r > 0.0, boundary, ellipses[..., B])


def segment_intersects_ellipse(p0: FloatArray, p1: FloatArray, ellipses: FloatArray) -> BoolArray:
    """True where the closed segment [p0, p1] meets the closed ellipse (its disc).

    In the ellipse's scaled principal frame the ellipse is the unit disc, and the segment
    meets it iff the segment's closest point to the origin has norm <= 1 (this also covers a
    segment that starts inside).
    """
    scale = np.stack([ellipses[..., A], ellipses[..., B]], axis=-1)
    u0 = to_principal(p0, ellipses) / scale
    u1 = to_principal(p1, ellipses) / scale
    d = u1 - u0
    dd = np.sum(d * d, axis=-1)
    t = np.clip(-np.sum(u0 * d, axis=-1) / np.where(dd > 0.0, dd, 1.0), 0.0, 1.0)
    closest = u0 + t[..., None] * d
    return np.asarray(np.sum(closest * closest, axis=-1) <= 1.0)


def point_ellipse_distance(points: FloatArray, ellipses: FloatArray,
                           iterations: int = 24, tolerance: float = 1e-15) -> FloatArray:
    """Signed Euclidean distance from points to ellipse boundaries (negative inside).

    The closest boundary point is found by the evolute iteration (each step moves the
    candidate along the ellipse by the arc that the point subtends from the local centre of
    curvature; C. Gilbert, "Distance from a point to an ellipse", 2017): no trigonometry, no
    root bracketing, robust inside and outside. It stops once no candidate moves by more than
    `tolerance` (8 steps give ~1e-13 m up to A/B = 5, 16 up to A/B = 20; at most `iterations`;
    the tests check it against dense sampling).
    """
    tx, ty, px, py, a, b = _closest_on_quadrant(points, ellipses, iterations, tolerance)
    dist = np.hypot(px - a * tx, py - b * ty)
    inside = (px / a) ** 2 + (py / b) ** 2 < 1.0
    return np.asarray(np.where(inside, -dist, dist), dtype=np.float64)


def point_ellipse_normal(points: FloatArray, ellipses: FloatArray,
                         iterations: int = 24, tolerance: float = 1e-15,
                         ) -> tuple[FloatArray, FloatArray]:
    """Signed distance (as `point_ellipse_distance`) and the unit outward normal (..., 2) of
    the ellipse at the closest boundary point: the gradient of the signed distance, inside
    and outside alike (for a convex set, d(p + s) >= d(p) + n . s outside)."""
    tx, ty, px, py, a, b = _closest_on_quadrant(points, ellipses, iterations, tolerance)
    dist = np.hypot(px - a * tx, py - b * ty)
    inside = (px / a) ** 2 + (py / b) ** 2 < 1.0
    ps = to_principal(points, ellipses)
    # Gradient of x^2/a^2 + y^2/b^2 at the closest point (a tx, b ty), back in the quadrant
    # of the point.
    gx = np.where(ps[..., 0] < 0, -tx / a, tx / a)
    gy = np.where(ps[..., 1] < 0, -ty / b, ty / b)
    norm = np.maximum(np.hypot(gx, gy), 1e-300)
    normal = from_principal(np.stack([gx / norm, gy / norm], axis=-1), ellipses)
    return np.asarray(np.where(inside, -dist, dist), dtype=np.float64), normal


def _closest_on_quadrant(points: FloatArray, ellipses: FloatArray, iterations: int,
                         tolerance: float) -> tuple[FloatArray, ...]:
    """The evolute iteration of `point_ellipse_distance` in the first quadrant of the
    principal frame: (tx, ty) with the closest point (a tx, b ty), and |px|, |py|, a, b."""
    ps = to_principal(points, ellipses)
    px, py = np.abs(ps[..., 0]), np.abs(ps[..., 1])
    a, b = ellipses[..., A], ellipses[..., B]
    c2 = a * a - b * b
    tx = np.full(np.broadcast_shapes(px.shape, a.shape), 0.7071067811865476)
    ty = tx.copy()
    active = np.ones(tx.shape, dtype=bool)
    for step in range(iterations):
        ex = c2 * tx**3 / a  # centre of curvature at the candidate point
        ey = -c2 * ty**3 / b
        rx, ry = a * tx - ex, b * ty - ey
        qx, qy = px - ex, py - ey
        ratio = np.hypot(rx, ry) / np.maximum(np.hypot(qx, qy), 1e-300)
        nx = np.clip((qx * ratio + ex) / a, 0.0, 1.0)
        ny = np.clip((qy * ratio + ey) / b, 0.0, 1.0)
        norm = np.hypot(nx, ny)
        moved = norm > 0.0  # zero only for the centre of a circle: any point is closest
        safe = np.where(moved, norm, 1.0)
        nx, ny = np.where(moved, nx / safe, tx), np.where(moved, ny / safe, ty)
        # Each point stops on its own convergence, so its result does not depend on what else
        # is in the batch (a lone robot and the same robot in `lcnav bench` agree bit for bit).
        nx, ny = np.where(active, nx, tx), np.where(active, ny, ty)
        if step >= 5:
            active = active & (np.abs(nx - tx) + np.abs(ny - ty) > tolerance)
        tx, ty = nx, ny
        if not np.any(active):
            break
    return tx, ty, px, py, a, b


def ray_ellipse(origins: FloatArray, directions: FloatArray, ellipses: FloatArray) -> FloatArray:
    """Distance along unit rays to the first boundary crossing at s >= 0 (inf if none).

    `origins`, `directions` (..., 2) broadcast against `ellipses` (..., 5). A ray starting
    inside an ellipse returns the exit distance.
    """
    scale = np.stack([ellipses[..., A], ellipses[..., B]], axis=-1)
    u0 = to_principal(origins, ellipses) / scale
    c, s = np.cos(ellipses[..., OMEGA]), np.sin(ellipses[..., OMEGA])
    dx, dy = directions[..., 0], directions[..., 1]
    w = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1) / scale
    qa = np.sum(w * w, axis=-1)
    qb = np.sum(u0 * w, axis=-1)
    qc = np.sum(u0 * u0, axis=-1) - 1.0
    disc = qb * qb - qa * qc
    root = np.sqrt(np.maximum(disc, 0.0))
    near = (-qb - root) / qa
    far = (-qb + root) / qa
    hit_near = (disc >= 0.0) & (near >= 0.0)
    hit_far = (disc >= 0.0) & (far >= 0.0)
    return np.where(hit_near, near, np.where(hit_far, far, np.inf))


def _edges(vertices: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Start points and edge vectors (..., V, 2) of closed polygons (..., V, 2)."""
    return vertices, np.roll(vertices, -1, axis=-2) - vertices


def ray_polygon(origins: FloatArray, directions: FloatArray, vertices: FloatArray) -> FloatArray:
    """Distance along unit rays to the first edge of closed polygons (inf on a miss).

    `origins`, `directions` (..., 2) broadcast against `vertices` (..., V, 2). Polygons with
    fewer vertices may be padded by repeating their last vertex (zero-length edges are inert).
    """
    p, edge = _edges(vertices)
    o = origins[..., None, :]
    d = directions[..., None, :]
    denom = d[..., 0] * edge[..., 1] - d[..., 1] * edge[..., 0]
    rel = p - o
    ok = np.abs(denom) > 1e-15
    safe = np.where(ok, denom, 1.0)
    s = (rel[..., 0] * edge[..., 1] - rel[..., 1] * edge[..., 0]) / safe
    u = (rel[..., 0] * d[..., 1] - rel[..., 1] * d[..., 0]) / safe
    valid = ok & (s >= 0.0) & (u >= 0.0) & (u <= 1.0)
    return np.asarray(np.min(np.where(valid, s, np.inf), axis=-1), dtype=np.float64)


def point_in_polygon(points: FloatArray, vertices: FloatArray) -> BoolArray:
    """Even-odd rule: True where points (..., 2) lie inside polygons (..., V, 2)."""
    p, edge = _edges(vertices)
    q = p + edge
    x, y = points[..., None, 0], points[..., None, 1]
    crosses = (p[..., 1] > y) != (q[..., 1] > y)
    dy = np.where(edge[..., 1] != 0.0, edge[..., 1], 1.0)
    x_at = p[..., 0] + (y - p[..., 1]) * edge[..., 0] / dy
    return np.asarray(np.sum(crosses & (x < x_at), axis=-1) % 2 == 1)


def point_polygon_distance(points: FloatArray, vertices: FloatArray) -> FloatArray:
    """Signed distance from points (..., 2) to polygon boundaries (..., V, 2), negative inside."""
    p, edge = _edges(vertices)
    rel = points[..., None, :] - p
    ee = np.sum(edge * edge, axis=-1)
    t = np.clip(np.sum(rel * edge, axis=-1) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
    diff = rel - t[..., None] * edge
    dist = np.min(np.hypot(diff[..., 0], diff[..., 1]), axis=-1)
    return np.asarray(np.where(point_in_polygon(points, vertices), -dist, dist),
                      dtype=np.float64)


def rectangle_vertices(cx: float, cy: float, length: float, width: float,
                       angle: float) -> FloatArray:
    """Corners (4, 2), counter-clockwise, of a rectangle centred at (cx, cy), its `length`
    side along `angle`."""
    c, s = np.cos(angle), np.sin(angle)
    hl, hw = 0.5 * length, 0.5 * width
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return np.stack([cx + c * local[:, 0] - s * local[:, 1],
                     cy + s * local[:, 0] + c * local[:, 1]], axis=-1)


def enclosing_ellipse(points: FloatArray, tolerance: float = 1e-3,
                      max_iterations: int = 100_000) -> FloatArray:
    """Minimum-area ellipse (5,) enclosing points (N, 2) (Khachiyan's algorithm).

    Used for the `truth` perception of polygons: the smallest "surrounding ellipse". For a
    rectangle L x W it gives semi-axes L/sqrt(2), W/sqrt(2). Stops when the largest lifted
    Mahalanobis value is within `tolerance` of its optimum 3 (the duality gap), so the area is
    within a factor (1 + tolerance) of the minimum (Khachiyan converges linearly: 1e-3 takes
    ~40 ms for an L-shaped wall, 1e-5 over a second); the result is then scaled so that every
    point is inside. Remembered per set of points (the same scenario is loaded by every
    service of a stack and by many tests: its L-shaped wall is the cost of a load).
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    ellipse: FloatArray = _enclosing_ellipse(pts.tobytes(), pts.shape[0], tolerance,
                                             max_iterations).copy()
    return ellipse


@functools.lru_cache(maxsize=512)
def _enclosing_ellipse(raw: bytes, n: int, tolerance: float,
                       max_iterations: int) -> FloatArray:
    pts = np.frombuffer(raw, dtype=np.float64).reshape(n, 2)
    lifted = np.vstack([pts.T, np.ones(n)])  # (3, N)
    u = np.full(n, 1.0 / n)
    for _ in range(max_iterations):
        x = lifted @ (u[:, None] * lifted.T)
        m = np.einsum("ij,ji->i", lifted.T, np.linalg.solve(x, lifted))
        j = int(np.argmax(m))
        if m[j] <= 3.0 * (1.0 + tolerance):
            break
        step = (m[j] - 3.0) / (3.0 * (m[j] - 1.0))
        u = (1.0 - step) * u
        u[j] += step
    centre = pts.T @ u
    cov = (pts - centre).T @ (u[:, None] * (pts - centre))
    q = np.linalg.inv(cov) / 2.0
    # Scale so every point is inside (the iteration stops a hair short of the optimum).
    level = np.einsum("ni,ij,nj->n", pts - centre, q, pts - centre)
    q = q / max(float(np.max(level)), 1e-300)
    conic = np.array([q[0, 0], q[1, 1], 2.0 * q[0, 1]])
    return normalise_ellipse(ellipse_from_conic(centre, conic))


def disc_ellipse_overlap(centres: FloatArray, radius: float | FloatArray,
                         ellipses: FloatArray) -> BoolArray:
    """True where a disc of `radius` at `centres` overlaps (touches) the ellipse."""
    return point_ellipse_distance(centres, ellipses) <= radius
