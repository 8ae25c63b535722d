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

The groups are computed by compiled helpers, one robot at a time (`update_groups`,
`apply_groups`, called by the navigator's kernel on every tick with the cache kept in its
state, and by `group_obstacles` from nothing): a handful of obstacles per robot, where numpy
spent its fixed cost per call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import types
from numpy.typing import NDArray

from lcnav_core.chains import parent_id
from lcnav_core.kernels import B2, B2W, B3W, F1, F2, F3, F3W, I2, I2W
from lcnav_core.kernels import helper as _helper
from lcnav_core.kernels import kernel as _kernel
from lcnav_core.safety_kernels import closest_normal

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

GROUP_ID_BASE = 1_000_000  # a group's id: GROUP_ID_BASE + the smallest member id
SAMPLES = 24  # boundary samples per member
_PAD = 1.02  # the samples' chords cut inside the boundary by < 1 % at 24 samples
TOLERANCE_M = 0.01  # an obstacle moved by less is the same for the groups
_TWO_PI = 2.0 * math.pi
_SQRT2 = math.sqrt(2.0)
_INT_MAX = np.iinfo(np.int64).max


def boundary_samples(ellipses: FloatArray, n: int = SAMPLES) -> FloatArray:
    """n points (..., n, 2) on each ellipse's boundary, evenly in the angle parameter."""
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    x = ellipses[..., 2, None] * np.cos(t)
    y = ellipses[..., 3, None] * np.sin(t)
    c, s = np.cos(ellipses[..., 4, None]), np.sin(ellipses[..., 4, None])
    return np.stack([ellipses[..., 0, None] + c * x - s * y,
                     ellipses[..., 1, None] + s * x + c * y], axis=-1)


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


@_helper
def level(px: float, py: float, h: float, k: float, a: float, b: float, om: float) -> float:
    """(p - c)^T Q (p - c): < 1 inside the ellipse, 1 on it, > 1 outside."""
    c, s = math.cos(om), math.sin(om)
    dx, dy = px - h, py - k
    x, y = c * dx + s * dy, -s * dx + c * dy
    return (x / a) ** 2 + (y / b) ** 2



@_helper
def point_distance(px: float, py: float, e: np.ndarray) -> float:
    """Signed distance from p to the ellipse's boundary (negative inside)."""
    return closest_normal(px, py, e[0], e[1], e[2], e[3], e[4])[0]



@_helper
def boundary_point(e: np.ndarray, i: int) -> tuple[float, float]:
    """Sample i of SAMPLES on the ellipse's boundary, evenly in the angle parameter."""
    t = float(i) * (_TWO_PI / SAMPLES)
    x, y = e[2] * math.cos(t), e[3] * math.sin(t)
    c, s = math.cos(e[4]), math.sin(e[4])
    return e[0] + c * x - s * y, e[1] + s * x + c * y


@_helper
def pair_gap(ei: np.ndarray, ej: np.ndarray) -> float:
    """The gap between two ellipses, boundary to boundary: the least distance from each one's
    boundary samples to the other (an overestimate by under 1 % of the axes)."""
    gap = math.inf
    for n in range(SAMPLES):
        x, y = boundary_point(ei, n)
        gap = min(gap, point_distance(x, y, ej))
    for n in range(SAMPLES):
        x, y = boundary_point(ej, n)
        gap = min(gap, point_distance(x, y, ei))
    return gap


@_helper
def surrounding_ellipse(ellipses: np.ndarray, members: np.ndarray, out: np.ndarray) -> None:
    """`out` (5,): an ellipse round the boundary samples of the member ellipses: axes along
    the samples' principal directions, the box round them in that frame, then the ellipse
    through the box scaled down until the farthest sample lies on it."""
    m = ellipses.shape[0]
    count, sx, sy = 0.0, 0.0, 0.0
    for j in range(m):
        if members[j]:
            for n in range(SAMPLES):
                x, y = boundary_point(ellipses[j], n)
                sx += x
                sy += y
                count += 1.0
    count = max(count, 1.0)
    mx, my = sx / count, sy / count
    sxx, syy, sxy = 0.0, 0.0, 0.0
    for j in range(m):
        if members[j]:
            for n in range(SAMPLES):
                x, y = boundary_point(ellipses[j], n)
                dx, dy = x - mx, y - my
                sxx += dx**2
                syy += dy**2
                sxy += dx * dy
    omega = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    c, s = math.cos(omega), math.sin(omega)
    u_lo, u_hi, v_lo, v_hi = math.inf, -math.inf, math.inf, -math.inf
    for j in range(m):
        if members[j]:
            for n in range(SAMPLES):
                x, y = boundary_point(ellipses[j], n)
                u, v = c * x + s * y, -s * x + c * y
                u_lo, u_hi = min(u_lo, u), max(u_hi, u)
                v_lo, v_hi = min(v_lo, v), max(v_hi, v)
    uc, vc = 0.5 * (u_lo + u_hi), 0.5 * (v_lo + v_hi)
    a = max(0.5 * (u_hi - u_lo), 1e-3) * _SQRT2
    b = max(0.5 * (v_hi - v_lo), 1e-3) * _SQRT2
    worst = 0.0
    for j in range(m):
        if members[j]:
            for n in range(SAMPLES):
                x, y = boundary_point(ellipses[j], n)
                u, v = c * x + s * y, -s * x + c * y
                worst = max(worst, ((u - uc) / a) ** 2 + ((v - vc) / b) ** 2)
    scale = math.sqrt(worst) * _PAD
    a, b = a * scale, b * scale
    out[0], out[1] = c * uc - s * vc, s * uc + c * vc
    if b > a:
        out[2], out[3], out[4] = b, a, omega + 0.5 * math.pi
    else:
        out[2], out[3], out[4] = a, b, omega


@_helper
def _moved(ellipses: np.ndarray, key: np.ndarray, j: int) -> bool:
    """Whether obstacle j of (M, 5) differs from its cached self (key (M, 5)) by more than
    TOLERANCE_M (by row: a view of a row costs two atomic reference counts)."""
    moved = False
    for q in range(5):
        if abs(ellipses[j, q] - key[j, q]) > TOLERANCE_M:
            moved = True
    return moved


@_helper
def update_groups(ellipses: np.ndarray, valid: np.ndarray, ids: np.ndarray,
                  velocity: np.ndarray, fresh: bool, key: np.ndarray, key_valid: np.ndarray,
                  key_ids: np.ndarray, root: np.ndarray, members: np.ndarray,
                  group: np.ndarray, close: np.ndarray, new_key: np.ndarray,
                  new_key_valid: np.ndarray, new_key_ids: np.ndarray, new_root: np.ndarray,
                  new_members: np.ndarray, new_group: np.ndarray, new_close: np.ndarray,
                  static: np.ndarray, changed: np.ndarray, labels: np.ndarray,
                  gap_m: float) -> None:
    """The groups of one robot's obstacles (M,) into the new_* cache rows: the old cache rows
    copied when no static obstacle changed by more than TOLERANCE_M (`fresh`: the
    cache is empty), else measured again, only the pairs with a changed member (a discovery
    adds a slot), links of one chain never with each other."""
    m = valid.shape[0]
    redo = fresh
    for j in range(m):
        static[j] = valid[j] and not math.hypot(velocity[j, 0], velocity[j, 1]) > 1e-6
        # Whether it moved matters to the redo only for a static obstacle (the others'
        # `changed` is measured below, when redoing).
        if static[j] != key_valid[j] or ids[j] != key_ids[j] or (
                static[j] and _moved(ellipses, key, j)):
            redo = True
    if not redo:  # the rows copied (loops: cheaper than numba's slice assignment here)
        for i in range(m):
            for q in range(5):
                new_key[i, q], new_group[i, q] = key[i, q], group[i, q]
            new_key_valid[i], new_key_ids[i], new_root[i] = key_valid[i], key_ids[i], root[i]
            for j in range(m):
                new_members[i, j], new_close[i, j] = members[i, j], close[i, j]
        return
    for j in range(m):
        changed[j] = (static[j] != key_valid[j] or ids[j] != key_ids[j]
                      or _moved(ellipses, key, j))
    for i in range(m):
        for j in range(m):
            new_close[i, j] = (close[i, j] and not (changed[i] or changed[j]) and static[i]
                               and static[j])
    for i in range(m):
        for j in range(i + 1, m):
            if not (static[i] and static[j] and (changed[i] or changed[j])
                    and parent_id(ids[i]) != parent_id(ids[j])):
                continue
            lower = (math.hypot(ellipses[i, 0] - ellipses[j, 0], ellipses[i, 1] - ellipses[j, 1])
                     - ellipses[i, 2] - ellipses[j, 2])
            if lower < gap_m and pair_gap(ellipses[i], ellipses[j]) < gap_m:
                new_close[i, j] = new_close[j, i] = True
    # Connected components, each labelled by its smallest index.
    for j in range(m):
        labels[j] = j
    spreading = True
    while spreading:
        spreading = False
        for i in range(m):
            for j in range(m):
                if new_close[i, j] and labels[j] < labels[i]:
                    labels[i] = labels[j]
                    spreading = True
    for r in range(m):
        count = 0
        for j in range(m):
            new_members[r, j] = labels[j] == r and static[j]
            count += new_members[r, j]
        new_root[r] = count >= 2
        if new_root[r]:
            surrounding_ellipse(ellipses, new_members[r], new_group[r])
        else:
            new_group[r, :] = 0.0
    for j in range(m):
        for q in range(5):
            new_key[j, q] = ellipses[j, q]
        new_key_valid[j], new_key_ids[j] = static[j], ids[j]


@_helper
def apply_groups(root: np.ndarray, members: np.ndarray, group: np.ndarray, px: float,
                 py: float, tx: float, ty: float, influence_m: float, view_e: np.ndarray,
                 view_v: np.ndarray, view_i: np.ndarray, ids: np.ndarray) -> None:
    """Each group in the view replaced by its surrounding ellipse in its first member's slot,
    the other members' slots invalid, id GROUP_ID_BASE + the smallest member id; not formed
    when its ellipse of influence would hold the target or its ellipse the robot."""
    for r in range(root.shape[0]):
        if not root[r]:
            continue
        g = group[r]
        if not (level(tx, ty, g[0], g[1], g[2] + influence_m, g[3] + influence_m, g[4]) > 1.0
                and level(px, py, g[0], g[1], g[2], g[3], g[4]) > 1.0):
            continue
        smallest = _INT_MAX
        for j in range(members.shape[1]):
            if members[r, j]:
                view_v[j] = False
                smallest = min(smallest, ids[j])
        view_e[r, :] = g
        view_v[r] = True
        view_i[r] = GROUP_ID_BASE + smallest


@_kernel(types.void(F3, B2, I2, F3, F2, F2, F1, F3W, B2W, I2W, B2W, B3W, F3W, B3W))
def group_kernel(ellipses: np.ndarray, valid: np.ndarray, ids: np.ndarray,
                 velocity: np.ndarray, robot_xy: np.ndarray, target_xy: np.ndarray,
                 gaps: np.ndarray, out_e: np.ndarray, out_v: np.ndarray, out_i: np.ndarray,
                 root: np.ndarray, members: np.ndarray, group: np.ndarray,
                 close: np.ndarray) -> None:
    """`group_obstacles` for every robot: the groups from nothing, then the grouped view.
    `gaps` is (gap_m, influence_m)."""
    batch, m = valid.shape
    key, key_valid, key_ids = np.zeros((m, 5)), np.zeros(m, np.bool_), np.zeros(m, np.int64)
    no_root, no_members = np.zeros(m, np.bool_), np.zeros((m, m), np.bool_)
    new_key, new_key_valid = np.empty((m, 5)), np.empty(m, np.bool_)
    new_key_ids = np.empty(m, np.int64)
    static, changed, labels = np.empty(m, np.bool_), np.empty(m, np.bool_), np.empty(m, np.int64)
    for r in range(batch):
        update_groups(ellipses[r], valid[r], ids[r], velocity[r], True, key, key_valid,
                      key_ids, no_root, no_members, key, no_members, new_key, new_key_valid,
                      new_key_ids, root[r], members[r], group[r], close[r], static, changed,
                      labels, gaps[0])
        out_e[r], out_v[r], out_i[r] = ellipses[r], valid[r], ids[r]
        apply_groups(root[r], members[r], group[r], robot_xy[r, 0], robot_xy[r, 1],
                     target_xy[r, 0], target_xy[r, 1], gaps[1], out_e[r], out_v[r], out_i[r],
                     ids[r])


def group_obstacles(ellipses: FloatArray, valid: BoolArray, ids: IntArray, velocity: FloatArray,
                    robot_xy: FloatArray, target_xy: FloatArray, gap_m: float,
                    influence_m: float) -> tuple[FloatArray, BoolArray, IntArray, FloatArray]:
    """The grouped view of one tick's obstacles (B, M) and their velocities, from no cache:
    what the navigator chooses among on a robot's first tick."""
    b, m = valid.shape
    out = (np.empty((b, m, 5)), np.empty((b, m), bool), np.empty((b, m), np.int64))
    cache = (np.empty((b, m), bool), np.empty((b, m, m), bool), np.empty((b, m, 5)),
             np.empty((b, m, m), bool))
    c = np.ascontiguousarray
    group_kernel(c(ellipses, np.float64), c(valid, bool), c(ids, np.int64),
                 c(velocity, np.float64), c(robot_xy, np.float64), c(target_xy, np.float64),
                 np.array([gap_m, influence_m]), *out, *cache)
    return out[0], out[1], out[2], velocity
