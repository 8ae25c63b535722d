"""Long shapes as chains of ellipses (lcnav's choice, issue "safe navigation" item 3).

One ellipse round a wall is a poor obstacle: the minimum-area ellipse round an L x t
rectangle has semi-axes L/sqrt(2) x t/sqrt(2), so it overhangs each end by 0.21 L; round a
barrier's arm it closes the opening next to it, and round an arena's side it crosses the
corners. A shape whose enclosing ellipse is longer than `aspect_min` times its width is
therefore cut, along that ellipse's major axis, into slices of at most `link_m`, and each
slice is enclosed by the minimum-area ellipse round its box in the axis frame, of semi-axes
sqrt(2) l/2 x sqrt(2) w/2 (as thick as the one ellipse: a link stretched along the wall to
cut its overhang would stand out from the faces, where a target near a wall must stay
reachable). The two end slices are `_END_M` long, so the chain overhangs the shape's ends by
(sqrt(2) - 1) 0.25 = 0.10 m only; the overlaps between links are inside the wall.

Links carry ids LINK_ID_BASE + 1000 parent_id + k, above every other id (scenario obstacles
< 1000, crowd robots 1000 + j, groups GROUP_ID_BASE + a member id), so that `parent_ids`
recovers the shape from the id alone and no message needs another field. Links of one
shape are never grouped with each other (that would rebuild the ellipse the chain avoids).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from numpy.typing import NDArray

from lcnav_core.kernels import helper as _helper

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

LINK_ID_BASE = 1_000_000_000
LINKS_PER_SHAPE_MAX = 1000
PARENT_ID_MAX = 1000  # chained shapes' ids must be below this (links' ids stay below groups')
_LINK_STRETCH = math.sqrt(2.0)  # the link's major axis over its slice's half-length
_END_M = 0.5  # the end slices' length (at most link_m / 2)


def link_id(parent_id: int, k: int) -> int:
    return LINK_ID_BASE + LINKS_PER_SHAPE_MAX * parent_id + k


def parent_ids(ids: IntArray) -> IntArray:
    """The shape each id belongs to: a link's parent, any other id itself (-1 stays -1)."""
    ids = np.asarray(ids, dtype=np.int64)
    link = (ids >= LINK_ID_BASE) & (ids < LINK_ID_BASE + LINKS_PER_SHAPE_MAX * PARENT_ID_MAX)
    return np.where(link, (ids - LINK_ID_BASE) // LINKS_PER_SHAPE_MAX, ids)


@_helper
def parent_id(obstacle_id: int) -> int:
    """`parent_ids` for one id, in compiled code (lcnav_core.navigator_kernels)."""
    if LINK_ID_BASE <= obstacle_id < LINK_ID_BASE + LINKS_PER_SHAPE_MAX * PARENT_ID_MAX:
        return (obstacle_id - LINK_ID_BASE) // LINKS_PER_SHAPE_MAX
    return obstacle_id



def _clip_strip(vertices: FloatArray, u_lo: float, u_hi: float) -> FloatArray:
    """The polygon (in the axis frame, u = column 0) cut to u_lo <= u <= u_hi
    (Sutherland-Hodgman against the strip's two sides)."""
    pts = vertices
    for bound, sign in ((u_lo, 1.0), (u_hi, -1.0)):
        if len(pts) == 0:
            break
        out = []
        for i in range(len(pts)):
            a, b = pts[i], pts[(i + 1) % len(pts)]
            fa, fb = sign * (a[0] - bound), sign * (b[0] - bound)
            if fa >= 0.0:
                out.append(a)
            if (fa >= 0.0) != (fb >= 0.0):
                out.append(a + (b - a) * (fa / (fa - fb)))
        pts = np.array(out).reshape(-1, 2)
    return pts


def chain_links(vertices: FloatArray, ellipse: FloatArray, link_m: float,
                aspect_min: float = 3.0) -> FloatArray:
    """The link ellipses (K, 5) of a polygon (V, 2) whose enclosing ellipse (5,) is
    `ellipse`; (1, 5) = the enclosing ellipse itself when the shape is not long (major axis
    under `aspect_min` times the minor, or not longer than one link) or `link_m` <= 0."""
    ellipse = np.asarray(ellipse, dtype=np.float64)
    a, b, omega = ellipse[2], ellipse[3], ellipse[4]
    c, s = math.cos(omega), math.sin(omega)
    rel = np.asarray(vertices, dtype=np.float64) - ellipse[:2]
    if c * rel[0, 0] + s * rel[0, 1] > 0.0:
        # Links numbered from the end of the first vertex, whatever the sign of the axis
        # (omega and omega + pi are the same ellipse): a moved copy of the shape (placement
        # on a vehicle's pose) numbers its links alike.
        c, s = -c, -s
    uv = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=-1)
    u_min, u_max = float(np.min(uv[:, 0])), float(np.max(uv[:, 0]))
    count = math.ceil((u_max - u_min) / link_m - 1e-9) if link_m > 0 else 1
    if link_m <= 0 or a < aspect_min * b or count < 2:
        return np.array(ellipse[None, :], dtype=np.float64)
    end = min(_END_M, 0.5 * link_m)
    inner = max(1, min(math.ceil((u_max - u_min - 2.0 * end) / link_m - 1e-9),
                       LINKS_PER_SHAPE_MAX - 2))
    edges = np.concatenate([[u_min], np.linspace(u_min + end, u_max - end, inner + 1), [u_max]])
    squeeze = math.sqrt(1.0 - 1.0 / _LINK_STRETCH**2)
    links = []
    for u0, u1 in itertools.pairwise(edges):
        piece = _clip_strip(uv, float(u0), float(u1))
        v0, v1 = float(np.min(piece[:, 1])), float(np.max(piece[:, 1]))
        uc, vc = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
        half_l, half_w = 0.5 * (u1 - u0), max(0.5 * (v1 - v0), 1e-3)
        la, lb = _LINK_STRETCH * half_l, half_w / squeeze
        x, y = ellipse[0] + c * uc - s * vc, ellipse[1] + s * uc + c * vc
        links.append((x, y, la, lb, omega) if la >= lb else (x, y, lb, la, omega + 0.5 * math.pi))
    return np.array(links, dtype=np.float64)


_POINT_STRETCH = 1.1  # a point link's major axis over its box's half-length: the link
# overhangs the box's ends by a tenth (a wall's end stays where it is seen) and is
# 1 / sqrt(1 - 1/1.1^2) = 2.4 times as thick as the box (which a seen face has not got)
_POINT_SQUEEZE = math.sqrt(1.0 - 1.0 / _POINT_STRETCH**2)  # that box's half-width over lb
POINT_STRAIGHT_M = 0.1  # point_links' default straight_m


def point_links(points: FloatArray, owners: IntArray, cell_m: float,
                half_width_min_m: float, straight_m: float = POINT_STRAIGHT_M,
                thin_m: float = 0.05) -> tuple[FloatArray, IntArray, FloatArray]:
    """The link ellipses (K, 5) round tracks' points (N, 2) (`owners` (N,) the track of each
    point), and each link's owner (K,): each track's points binned on a world-fixed grid of
    `cell_m` squares (so a cell's link changes only where its own points do), and each
    cell's points enclosed by the ellipse round their box in their own principal frame (at
    least `half_width_min_m` half-thick). A wall's face seen by the range sensor is a line of
    points; an L (a wall and a corridor's side merged into one track) becomes links along
    both arms, and a wall's end overhangs by 0.05 cell at most. A cell whose points are not
    straight (their box more than `straight_m` half-thick: a corner) is cut again into
    cells of half the size, down to a quarter metre. Also returns, per track id up to the
    largest, the fraction of its `cell_m` cells (of 3 points or more) whose points lie
    within `thin_m` of their axis: near 1 for a wall's face (with a corner or two; counted by
    cells, as the points crowd near the sensor), low for a round obstacle's arc (a 0.5 m
    circle's 1 m arc bows by 0.27 m). Links are ordered by (owner, column,
    row)."""
    from lcnav_core import estimation_kernels  # compiled with the estimator's kernels

    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    own = np.ascontiguousarray(owners, dtype=np.int64).reshape(-1)
    if own.shape[0] != pts.shape[0] or (own.shape[0] and own.min() < 0):
        raise ValueError(f"point_links: owners must be one track id >= 0 per point, got "
                         f"{own.shape[0]} owners for {pts.shape[0]} points")
    out: tuple[FloatArray, IntArray, FloatArray] = estimation_kernels.point_links(
        pts, own, float(cell_m), float(half_width_min_m), float(straight_m), float(thin_m),
        _POINT_STRETCH, _POINT_SQUEEZE)
    return out
