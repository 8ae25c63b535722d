"""Close obstacles avoided as one: groups and their surrounding ellipse (lcnav's choice).

Two obstacles whose boundaries are closer than the robot's diameter plus 2 Margin have
overlapping ellipses of influence: the method then hops between their limit cycles, and the
robot ends up wedged in a gap it cannot pass. Adouane groups such obstacles in one
surrounding ellipse (CRC 2016). `group_obstacles` finds the groups (connected components of
the "closer than `gap_m`" relation) and replaces each by the smallest-area box-aligned
ellipse around its members' boundaries; the navigator chooses and circles groups, while its
safety layer still guards every member's own ellipse.

A group whose ellipse of influence would hold the target, or whose ellipse would hold the
robot, is not formed (its members stay apart): the target must stay reachable, and a robot
standing between the members is in free space that the group would call an obstacle.
Moving obstacles are never grouped (their gaps change), nor the links of one long shape's
chain with each other (lcnav_core.chains: together they would be the long ellipse again).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lcnav_core.chains import parent_ids
from lcnav_core.geometry import ellipse_level, point_ellipse_distance

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

GROUP_ID_BASE = 1_000_000  # a group's id: GROUP_ID_BASE + the smallest member id
SAMPLES = 24  # boundary samples per member
_PAD = 1.02  # the samples' chords cut inside the boundary by < 1 % at 24 samples


def boundary_samples(ellipses: FloatArray, n: int = SAMPLES) -> FloatArray:
    """n points (..., n, 2) on each ellipse's boundary, evenly in the angle parameter."""
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    x = ellipses[..., 2, None] * np.cos(t)
    y = ellipses[..., 3, None] * np.sin(t)
    c, s = np.cos(ellipses[..., 4, None]), np.sin(ellipses[..., 4, None])
    return np.stack([ellipses[..., 0, None] + c * x - s * y,
                     ellipses[..., 1, None] + s * x + c * y], axis=-1)


def pair_gaps(ellipses: FloatArray, valid: BoolArray, gap_m: float,
              only: BoolArray | None = None) -> BoolArray:
    """(B, M, M) whether obstacles i != j are closer than gap_m (boundary to boundary),
    among the pairs `only` marks (default: all).

    Only pairs whose lower bound |ci - cj| - Ai - Aj is under gap_m are measured, by the
    distance from each one's boundary samples to the other ellipse (an overestimate of the
    gap by under 1 % of the axes)."""
    b, m = valid.shape
    close = np.zeros((b, m, m), dtype=bool)
    centres = ellipses[..., :2]
    rel = centres[:, :, None, :] - centres[:, None, :, :]
    lower = np.hypot(rel[..., 0], rel[..., 1]) - ellipses[:, :, None, 2] - ellipses[:, None, :, 2]
    upper_tri = np.triu(np.ones((m, m), dtype=bool), 1)
    cand = valid[:, :, None] & valid[:, None, :] & upper_tri & (lower < gap_m)
    if only is not None:  # (B, M, M): measure these pairs only
        cand &= only
    bi, ii, jj = np.nonzero(cand)
    if bi.size:
        ei, ej = ellipses[bi, ii], ellipses[bi, jj]
        d_ij = point_ellipse_distance(boundary_samples(ei), ej[:, None, :])
        d_ji = point_ellipse_distance(boundary_samples(ej), ei[:, None, :])
        gap = np.minimum(np.min(d_ij, axis=1), np.min(d_ji, axis=1))
        hit = gap < gap_m
        close[bi[hit], ii[hit], jj[hit]] = True
        close[bi[hit], jj[hit], ii[hit]] = True
    return close


def components(adjacent: BoolArray) -> IntArray:
    """(B, M) the smallest index of each node's connected component (label propagation)."""
    b, m, _ = adjacent.shape
    labels = np.broadcast_to(np.arange(m), (b, m)).copy()
    for _ in range(m):
        spread = np.where(adjacent, labels[:, None, :], m)
        new = np.minimum(labels, np.min(spread, axis=2))
        if np.array_equal(new, labels):
            break
        labels = new
    return np.asarray(labels, dtype=np.int64)


def surrounding_ellipse(points: FloatArray, weights: FloatArray) -> FloatArray:
    """(G, 5) an ellipse around the points (G, P, 2) with weight 1 (0: not part of it): axes
    along the points' principal directions, the box around them in that frame, then the
    ellipse through the box scaled down until the farthest point lies on it."""
    w = weights[..., None]
    count = np.maximum(np.sum(weights, axis=1), 1.0)[:, None]
    mean = np.sum(points * w, axis=1) / count
    d = (points - mean[:, None, :]) * w
    sxx = np.sum(d[..., 0] ** 2, axis=1)
    syy = np.sum(d[..., 1] ** 2, axis=1)
    sxy = np.sum(d[..., 0] * d[..., 1], axis=1)
    omega = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    c, s = np.cos(omega)[:, None], np.sin(omega)[:, None]
    u = c * points[..., 0] + s * points[..., 1]
    v = -s * points[..., 0] + c * points[..., 1]
    big = np.inf
    u_lo, u_hi = np.min(np.where(weights > 0, u, big), 1), np.max(np.where(weights > 0, u, -big), 1)
    v_lo, v_hi = np.min(np.where(weights > 0, v, big), 1), np.max(np.where(weights > 0, v, -big), 1)
    uc, vc = 0.5 * (u_lo + u_hi), 0.5 * (v_lo + v_hi)
    a = np.maximum(0.5 * (u_hi - u_lo), 1e-3) * math.sqrt(2.0)
    b = np.maximum(0.5 * (v_hi - v_lo), 1e-3) * math.sqrt(2.0)
    level = ((u - uc[:, None]) / a[:, None]) ** 2 + ((v - vc[:, None]) / b[:, None]) ** 2
    scale = np.sqrt(np.max(np.where(weights > 0, level, 0.0), axis=1)) * _PAD
    a, b = a * scale, b * scale
    cx, cy = c[:, 0] * uc - s[:, 0] * vc, s[:, 0] * uc + c[:, 0] * vc
    swap = b > a
    return np.stack([cx, cy, np.where(swap, b, a), np.where(swap, a, b),
                     np.where(swap, omega + 0.5 * math.pi, omega)], axis=-1)


@dataclass(frozen=True)
class GroupCache:
    """The groups of the last obstacle set a robot saw (B rows), kept in the navigator's
    state: gaps are measured again only for rows whose static obstacles changed by more than
    `tolerance_m` (truth perception: on a discovery; estimates: when they drift).

    `key` (B, M, 5) with `key_valid`, `key_ids` is the obstacle set the groups were computed
    from; `root` (B, M) marks a group's first slot, `members` (B, M, M) its members (root r
    -> slot j) and `ellipse` (B, M, 5) its surrounding ellipse (at root slots)."""

    key: FloatArray
    key_valid: BoolArray
    key_ids: IntArray
    root: BoolArray
    members: BoolArray
    ellipse: FloatArray
    close: BoolArray  # (B, M, M) the "closer than gap_m" relation between static obstacles

    @staticmethod
    def empty(batch: int) -> GroupCache:
        return GroupCache(np.zeros((batch, 0, 5)), np.zeros((batch, 0), bool),
                          np.zeros((batch, 0), np.int64), np.zeros((batch, 0), bool),
                          np.zeros((batch, 0, 0), bool), np.zeros((batch, 0, 5)),
                          np.zeros((batch, 0, 0), bool))

    @staticmethod
    def zeros(batch: int, m: int) -> GroupCache:
        """A cache for M obstacles per robot that has seen none (every row is measured)."""
        return GroupCache(np.zeros((batch, m, 5)), np.zeros((batch, m), bool),
                          np.zeros((batch, m), np.int64), np.zeros((batch, m), bool),
                          np.zeros((batch, m, m), bool), np.zeros((batch, m, 5)),
                          np.zeros((batch, m, m), bool))

    def take(self, index: IntArray) -> GroupCache:
        return GroupCache(*(getattr(self, f)[index] for f in self.__dataclass_fields__))


def _static(valid: BoolArray, velocity: FloatArray) -> BoolArray:
    return np.asarray(valid & ~(np.hypot(velocity[..., 0], velocity[..., 1]) > 1e-6), dtype=bool)


def update_groups(cache: GroupCache, ellipses: FloatArray, valid: BoolArray, ids: IntArray,
                  velocity: FloatArray, gap_m: float, tolerance_m: float = 0.01) -> GroupCache:
    """The groups for this tick's obstacles (B, M), recomputing only the rows that changed."""
    static = _static(valid, velocity)
    b, m = valid.shape
    if cache.key.shape != ellipses.shape:
        redo = np.ones(b, dtype=bool)
        cache = GroupCache(np.zeros_like(ellipses), np.zeros_like(valid), np.zeros_like(ids),
                           np.zeros((b, m), bool), np.zeros((b, m, m), bool),
                           np.zeros_like(ellipses), np.zeros((b, m, m), bool))
    else:
        moved = np.max(np.abs(ellipses - cache.key), axis=2) > tolerance_m
        redo = np.any((static != cache.key_valid) | (ids != cache.key_ids)
                      | (moved & static), axis=1)
    if not np.any(redo):
        return cache
    rows = np.nonzero(redo)[0]
    e, st = ellipses[rows], static[rows]
    # Only pairs with a changed member are measured again (a discovery adds a slot).
    slot = (st != cache.key_valid[rows]) | (ids[rows] != cache.key_ids[rows]) | (
        np.max(np.abs(e - cache.key[rows]), axis=2) > tolerance_m)
    changed = slot[:, :, None] | slot[:, None, :]
    parent = parent_ids(ids[rows])  # links of one chain are never grouped with each other
    close = pair_gaps(e, st, gap_m, changed & (parent[:, :, None] != parent[:, None, :]))
    close |= cache.close[rows] & ~changed & st[:, :, None] & st[:, None, :]
    labels = components(close)
    members = (labels[:, None, :] == np.arange(m)[None, :, None]) & st[:, None, :]
    root = np.sum(members, axis=2) >= 2
    group = np.zeros_like(e)
    gb, gr = np.nonzero(root)
    if gb.size:
        pts = boundary_samples(e)[gb].reshape(gb.size, -1, 2)
        weights = np.repeat(members[gb, gr].astype(np.float64), SAMPLES, axis=1)
        group[gb, gr] = surrounding_ellipse(pts, weights)
    out = GroupCache(cache.key.copy(), cache.key_valid.copy(), cache.key_ids.copy(),
                     cache.root.copy(), cache.members.copy(), cache.ellipse.copy(),
                     cache.close.copy())
    out.key[rows], out.key_valid[rows], out.key_ids[rows] = e, st, ids[rows]
    out.root[rows], out.members[rows], out.ellipse[rows] = root, members, group
    out.close[rows] = close
    return out


def apply_groups(cache: GroupCache, ellipses: FloatArray, valid: BoolArray, ids: IntArray,
                 robot_xy: FloatArray, target_xy: FloatArray, influence_m: float,
                 ) -> tuple[FloatArray, BoolArray, IntArray]:
    """The obstacles the navigator chooses among: each group (not vetoed) replaced by its
    surrounding ellipse in its first member's slot, the other members' slots invalid, id
    GROUP_ID_BASE + the smallest member id. Shapes as the inputs (B, M)."""
    rb, rr = np.nonzero(cache.root)
    if not rb.size:
        return ellipses, valid, ids
    group = cache.ellipse[rb, rr]
    grown = group.copy()
    grown[:, 2:4] += influence_m
    ok = ((ellipse_level(target_xy[rb], grown) > 1.0)
          & (ellipse_level(robot_xy[rb], group) > 1.0))
    rb, rr, group = rb[ok], rr[ok], group[ok]
    if not rb.size:
        return ellipses, valid, ids
    out_e = np.array(ellipses, dtype=np.float64, copy=True)
    out_v = np.array(valid, copy=True)
    out_i = np.array(ids, copy=True)
    gone = cache.members[rb, rr]  # (G, M)
    gi, gj = np.nonzero(gone)
    out_v[rb[gi], gj] = False
    out_e[rb, rr] = group
    out_v[rb, rr] = True
    out_i[rb, rr] = GROUP_ID_BASE + np.min(np.where(gone, ids[rb], np.iinfo(np.int64).max),
                                           axis=1)
    return out_e, out_v, out_i


def group_obstacles(ellipses: FloatArray, valid: BoolArray, ids: IntArray, velocity: FloatArray,
                    robot_xy: FloatArray, target_xy: FloatArray, gap_m: float,
                    influence_m: float) -> tuple[FloatArray, BoolArray, IntArray, FloatArray]:
    """`update_groups` from nothing, then `apply_groups`: the grouped view of one tick's
    obstacles (B, M) and their velocities."""
    cache = update_groups(GroupCache.empty(valid.shape[0]), ellipses, valid, ids, velocity, gap_m)
    e, v, i = apply_groups(cache, ellipses, valid, ids, robot_xy, target_xy, influence_m)
    return e, v, i, velocity
