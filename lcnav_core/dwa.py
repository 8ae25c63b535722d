"""A dynamic-window planner, the classic baseline (Fox, Burgard, Thrun 1997), batched over robots.

Each tick, for every robot at once:

1. **The dynamic window.** Speeds reachable in one tick from the last command under the
   vehicle's acceleration limits (`lcnav_core.world.speed_bounds`; a vehicle with none gets
   the whole box [v_min, v_max]), and turn rates within `alpha_max dt` of the last one
   (the whole [-w_max, w_max] without a limit). A car-like vehicle also keeps
   |w| <= |v| / r_min: the turn rates of each speed sample are spread over what that speed
   allows, so every sample is a command the vehicle can follow.
2. **Predicted paths.** Each (v, w) sample's path, the arc of curvature w / v (a stop turns
   in place), at `steps` points up to v_max x `horizon_s` along it (Fox's formulation: the
   path does not shrink with the speed, so slowing down does not hide an obstacle ahead);
   the obstacles (the navigator's `Obstacles` ellipses, truth or estimated) move at their
   known velocities until the robot gets to each point at the sample's speed (capped at the
   horizon).
3. **Admissible velocities.** A sample is admissible when the robot can brake to a stop on
   its path before the first predicted contact: v^2 / (2 b) + v dt <= the free path length
   (b = the vehicle's `decel_max`, or `brake_m_s2` when it states none). A stop is always
   admissible.
4. **The objective.** Among admissible samples, the least of heading_gain x |angle to the
   goal| / pi averaged along the path (0 for a path through the target disc) + free_gain x
   (1 - the free path length / (v_max horizon); 1 for a stop) (Fox's "dist": how far the
   path runs before an obstacle) + clearance_gain x (1 / min clearance on the free part,
   capped) + speed_gain x |v_pref - v| / v_max. As in
   PythonRobotics' `dynamic_window_approach` the terms are plain sums; v_pref =
   min(v_max, approach_gain x distance to the goal) instead of v_max, because a constant
   reward for speed makes the robot orbit the target (the issue measured 86 % success for
   PythonRobotics' version, most failures circling the goal), and the heading is averaged
   along the path instead of taken at its end, because with a 2 m path and w_max 2 rad/s
   the end heading of a robot facing away from the goal is as good turning either way,
   and the choice flipped every tick.

Like every DWA, it has local minima: in front of a wall wider than its 2 m look-ahead it
drives back and forth along the wall until the timeout (a test shows it, and `lcnav bench
--method dwa` counts them as timeouts).

Distances to the ellipses use a cheap lower bound of the Euclidean distance,
max((q - 1) / |grad q|, (sqrt(q) - 1) B) with q the ellipse's level (the convexity of q
makes the first a lower bound, the gap between homothetic ellipses the second; exact off the
minor vertex, d (2A + d) / (2 (A + d)) off the major one), so the approximation never misses
a contact, it only declares one early: within 0.6 m of an ellipse the bound is at least
about half the true distance, and usually within 5 % of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lcnav_core.errors import LcnavInputError
from lcnav_core.geometry import wrap_angle
from lcnav_core.navigator import ATTRACTION, REACHED, Obstacles, Trace
from lcnav_core.safety import FILTER_NONE
from lcnav_core.world import RobotParams, speed_bounds

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class DwaParams:
    """The dynamic-window planner's choices (see the module docstring)."""

    horizon_s: float = 2.0  # look-ahead: paths run v_max x this; moving obstacles this long
    steps: int = 10  # predicted points per path
    v_samples: int = 6  # speeds across the window
    w_samples: int = 13  # turn rates per speed
    heading_gain: float = 1.0  # on |angle to the goal| / pi, the mean along the arc
    clearance_gain: float = 0.05  # on 1 / (min clearance on the arc's free part), m
    free_gain: float = 1.0  # on 1 - (free arc length, up to v_max horizon) / (v_max horizon)
    speed_gain: float = 1.0  # on |v_pref - v| / v_max
    clearance_cap_m: float = 1.0  # clearances beyond this cost nothing
    margin_m: float = 0.05  # a clearance at or below this is a contact
    brake_m_s2: float = 1.0  # braking for admissibility when the vehicle states no decel
    approach_gain_1_s: float = 0.8  # v_pref = min(v_max, this x distance to the goal)
    v_min_m_s: float = 0.0  # no reversing (the classic planner drives forward)
    max_obstacles: int = 8  # the nearest obstacles per robot that enter the prediction

    def __post_init__(self) -> None:
        for name in ("horizon_s", "clearance_cap_m", "brake_m_s2", "approach_gain_1_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise LcnavInputError(f"dwa.{name} must be a positive number, got {value}")
        for name in ("heading_gain", "clearance_gain", "free_gain", "speed_gain", "margin_m",
                     "v_min_m_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise LcnavInputError(f"dwa.{name} must be >= 0, got {value}")
        for name in ("steps", "max_obstacles"):
            if getattr(self, name) < 1:
                raise LcnavInputError(f"dwa.{name} must be at least 1")
        if self.v_samples < 2 or self.w_samples < 2:
            raise LcnavInputError("dwa.v_samples and dwa.w_samples must be at least 2")


def dynamic_window(v_prev: FloatArray, w_prev: FloatArray, robot: RobotParams, dt_s: float,
                   params: DwaParams) -> tuple[FloatArray, FloatArray]:
    """The (v, w) samples (B, S) of each robot's dynamic window (step 1)."""
    v_lo, v_hi = speed_bounds(v_prev, robot.accel_max_m_s2, robot.decel_max_m_s2, dt_s)
    v_min = min(params.v_min_m_s, robot.v_max_m_s)
    v_lo = np.clip(v_lo, v_min, robot.v_max_m_s)
    v_hi = np.clip(v_hi, v_min, robot.v_max_m_s)
    frac_v = np.linspace(0.0, 1.0, params.v_samples)
    v = v_lo[:, None] + (v_hi - v_lo)[:, None] * frac_v[None, :]  # (B, nv)
    if robot.alpha_max_rad_s2 > 0:
        dw = robot.alpha_max_rad_s2 * dt_s
        w_lo = np.clip(w_prev - dw, -robot.w_max_rad_s, robot.w_max_rad_s)
        w_hi = np.clip(w_prev + dw, -robot.w_max_rad_s, robot.w_max_rad_s)
    else:
        w_lo = np.full(v_prev.shape, -robot.w_max_rad_s)
        w_hi = np.full(v_prev.shape, robot.w_max_rad_s)
    bound = np.abs(v) * robot.curvature_max_1_m if robot.kind == "ackermann" else np.full(
        v.shape, np.inf)
    lo = np.maximum(w_lo[:, None], -bound)
    hi = np.minimum(w_hi[:, None], bound)
    # The turn-rate window and the curvature bound may not meet (turning hard, slowing down):
    # the vehicle then follows the bound nearest the window, a single sample.
    empty = lo > hi
    nearest = np.clip(0.5 * (w_lo + w_hi)[:, None], -bound, bound)
    lo, hi = np.where(empty, nearest, lo), np.where(empty, nearest, hi)
    frac_w = np.linspace(0.0, 1.0, params.w_samples)
    w = lo[..., None] + (hi - lo)[..., None] * frac_w  # (B, nv, nw)
    b = v.shape[0]
    return (np.broadcast_to(v[..., None], w.shape).reshape(b, -1).copy(), w.reshape(b, -1))


def predict_paths(pose: FloatArray, v: FloatArray, w: FloatArray, robot: RobotParams,
                  params: DwaParams) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Each sample's path (Fox's curvature arcs, w / v): points (B, S, H, 2) at the path
    lengths s_h = v_max horizon (h + 1) / H (H = `steps`), headings there (B, S, H), the
    lengths (H,) and the instants (B, S, H) the robot gets there at its speed (capped at the
    horizon; for the moving obstacles). The path does not depend on the speed, so slowing
    down does not make an obstacle ahead vanish from it. A stop turns in place."""
    length = robot.v_max_m_s * params.horizon_s * np.arange(1, params.steps + 1) / params.steps
    moving = v > 0.0
    curvature = np.where(moving, w / np.where(moving, v, 1.0), 0.0)
    s = np.where(moving[..., None], length, 0.0)  # (B, S, H)
    dth = curvature[..., None] * s
    chord = s * np.sinc(dth / (2.0 * np.pi))
    theta = pose[:, None, None, 2]
    mid = theta + 0.5 * dth
    xy = np.stack([pose[:, None, None, 0] + chord * np.cos(mid),
                   pose[:, None, None, 1] + chord * np.sin(mid)], axis=-1)
    times = params.horizon_s * np.arange(1, params.steps + 1) / params.steps
    at = np.where(moving[..., None], np.minimum(length / np.where(moving, v, 1.0)[..., None],
                                                params.horizon_s), times)
    heading = np.where(moving[..., None], theta + dth, theta + w[..., None] * times)
    return xy, heading, length, at


def nearest_obstacles(pose: FloatArray, obstacles: Obstacles, k: int, reach_m: float,
                      ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """The obstacles that can matter to any arc: at most k per robot, those with the smallest
    lower bound |p - c| - A on their distance, and none whose bound exceeds `reach_m` (the
    arrays are as wide as the most crowded robot needs): ellipses (B, K, 5), velocities
    (B, K, 2), valid (B, K)."""
    e, valid = obstacles.ellipses, obstacles.valid
    rel = pose[:, None, :2] - e[..., :2]
    lower = np.where(valid, np.hypot(rel[..., 0], rel[..., 1]) - e[..., 2], np.inf)
    near = lower <= reach_m
    width = max(1, min(k, int(np.max(np.sum(near, axis=1), initial=0))))
    idx = np.argsort(lower, axis=1, kind="stable")[:, :width]
    rows = np.arange(e.shape[0])[:, None]
    return e[rows, idx], obstacles.velocity[rows, idx], near[rows, idx]


def distance_lower_bound(points: FloatArray, ellipses: FloatArray) -> FloatArray:
    """A lower bound of the distance from points (..., 2) to ellipses (..., 5) (broadcast),
    -1 for a point inside (only the sign is used there)."""
    return _lower_bound(points[..., 0], points[..., 1], ellipses[..., 0], ellipses[..., 1],
                        ellipses)


def _lower_bound(px: FloatArray, py: FloatArray, cx: FloatArray, cy: FloatArray,
                 ellipses: FloatArray) -> FloatArray:
    """`distance_lower_bound` on separate coordinate arrays, the centres (cx, cy) apart
    from the axes and tilt of `ellipses` (the planner's hot path: about half the tick)."""
    c, s = np.cos(ellipses[..., 4]), np.sin(ellipses[..., 4])
    inv_a, inv_b = 1.0 / ellipses[..., 2], 1.0 / ellipses[..., 3]
    dx, dy = px - cx, py - cy
    u = (c * inv_a) * dx + (s * inv_a) * dy  # principal coordinates over the semi-axes
    v = (c * inv_b) * dy - (s * inv_b) * dx
    q = u * u + v * v
    grad = 2.0 * np.hypot(u * inv_a, v * inv_b)
    first = (q - 1.0) / np.maximum(grad, 1e-300)
    homothetic = (np.sqrt(q) - 1.0) * ellipses[..., 3]
    return np.where(q <= 1.0, -1.0, np.maximum(first, homothetic))


@dataclass(frozen=True)
class DwaChoice:
    """What the planner weighed on one tick, per robot (B,): the chosen sample and its arc."""

    v: FloatArray
    w: FloatArray
    admissible: NDArray[np.int64]  # how many samples were admissible
    clearance_m: FloatArray  # the chosen arc's smallest predicted clearance (inf: none near)
    braking: NDArray[np.bool_]  # no sample was admissible: the hardest braking was taken


def dwa_plan(pose: FloatArray, previous: FloatArray, obstacles: Obstacles, target: FloatArray,
             robot: RobotParams, dt_s: float, params: DwaParams = DwaParams()) -> DwaChoice:
    """Steps 1-4 of the module docstring for robots at `pose` (B, 3), whose last commands
    are `previous` (B, 2), heading for `target` (B, 3)."""
    batch = pose.shape[0]
    v, w = dynamic_window(previous[:, 0], previous[:, 1], robot, dt_s, params)
    xy, heading, length, at = predict_paths(pose, v, w, robot, params)
    # An obstacle farther than the paths reach plus the clearance cap changes no cost (its
    # own motion over the horizon included).
    speed = np.hypot(obstacles.velocity[..., 0], obstacles.velocity[..., 1])
    reach_m = ((robot.v_max_m_s + float(np.max(speed, initial=0.0))) * params.horizon_s
               + robot.radius_m + params.clearance_cap_m)
    ell, vel, valid = nearest_obstacles(pose, obstacles, params.max_obstacles, reach_m)
    # Path points (B, S, H, 1) against the obstacles where they are when the robot gets
    # there (B, S, H, K).
    t = at[..., None]
    shape = ell[:, None, None]
    dist = _lower_bound(np.ascontiguousarray(xy[..., 0])[..., None],
                        np.ascontiguousarray(xy[..., 1])[..., None],
                        shape[..., 0] + vel[:, None, None, :, 0] * t,
                        shape[..., 1] + vel[:, None, None, :, 1] * t, shape)
    dist = np.where(valid[:, None, None, :], dist, np.inf)
    clearance = np.min(dist, axis=-1) - robot.radius_m  # (B, S, H)
    now = np.where(valid, distance_lower_bound(pose[:, None, :2], ell), np.inf)
    clearance_now = np.min(now, axis=-1) - robot.radius_m
    # A contact is a predicted clearance within the margin and below the current one, so a
    # robot already inside the margin may still drive away.
    contact = clearance <= np.minimum(params.margin_m, clearance_now - 1e-3)[:, None, None]
    hit = np.any(contact, axis=-1)
    first = np.argmax(contact, axis=-1)
    # Free path length: up to the last predicted point before the first contact.
    free = np.where(hit, np.where(first > 0, length[np.maximum(first - 1, 0)], 0.0), np.inf)
    brake = robot.decel_max_m_s2 if robot.decel_max_m_s2 > 0 else params.brake_m_s2
    stopping = v * v / (2.0 * brake) + np.abs(v) * dt_s
    admissible = stopping <= free + 1e-12

    goal = target[:, None, :2]
    to_goal = goal[:, :, None] - xy
    bearing = np.arctan2(to_goal[..., 1], to_goal[..., 0])
    heading_cost = np.mean(np.abs(wrap_angle(bearing - heading)), axis=-1) / np.pi
    through = np.any(np.hypot(*(xy - target[:, None, None, :2]).transpose(3, 0, 1, 2))
                     <= target[:, None, None, 2], axis=-1)
    heading_cost = np.where(through, 0.0, heading_cost)
    # Clearance over the free part of the arc (before its first contact; the contact itself
    # is what the free length measures).
    arc_clear = np.min(np.where(hit[..., None] & (np.arange(length.size) >= first[..., None]),
                                np.inf, clearance), axis=-1)
    inv = (1.0 / np.clip(arc_clear, params.margin_m + 1e-2, params.clearance_cap_m)
           - 1.0 / params.clearance_cap_m)
    # Fox's "dist": how far the path runs free; a stop makes no way, so it gets none.
    short = 1.0 - np.where(v > 0.0, np.minimum(free, length[-1]), 0.0) / length[-1]
    d_goal = np.hypot(pose[:, 0] - target[:, 0], pose[:, 1] - target[:, 1])
    v_pref = np.minimum(robot.v_max_m_s, params.approach_gain_1_s * d_goal)[:, None]
    speed_cost = np.abs(v_pref - v) / robot.v_max_m_s
    cost = (params.heading_gain * heading_cost + params.clearance_gain * inv
            + params.free_gain * short
            + params.speed_gain * speed_cost)
    cost = np.where(admissible, cost, np.inf)
    any_ok = np.any(admissible, axis=1)
    # No admissible sample (already too close): the slowest speed, turning where the arc
    # stays free longest.
    fallback = np.argmin(v * 1e3 - np.where(np.isfinite(free), free, 1e3), axis=1)
    best = np.where(any_ok, np.argmin(cost, axis=1), fallback)
    rows = np.arange(batch)
    return DwaChoice(v=v[rows, best], w=w[rows, best],
                     admissible=np.sum(admissible, axis=1).astype(np.int64),
                     clearance_m=arc_clear[rows, best], braking=~any_ok)


def dwa_step(pose: FloatArray, previous: FloatArray, obstacles: Obstacles, target: FloatArray,
             robot: RobotParams, dt_s: float, params: DwaParams = DwaParams(),
             ) -> tuple[FloatArray, Trace]:
    """One tick of the planner: the command (B, 2) and a navigator `Trace` of it (so the
    simulator records and measures it as it does the navigator: nominal = applied, no
    adaptive function, controller `attraction`, theta_e the angle to the target)."""
    choice = dwa_plan(pose, previous, obstacles, target, robot, dt_s, params)
    batch = pose.shape[0]
    d = np.hypot(target[:, 0] - pose[:, 0], target[:, 1] - pose[:, 1])
    reached = (d > 0.0) & (d <= target[:, 2])
    v = np.where(reached, 0.0, choice.v)
    w = np.where(reached, 0.0, choice.w)
    bearing = np.arctan2(target[:, 1] - pose[:, 1], target[:, 0] - pose[:, 0])
    theta_e = wrap_angle(bearing - pose[:, 2])
    zeros = np.zeros(batch)
    none = np.full(batch, -1, dtype=np.int64)
    trace = Trace(
        v_nominal=v, w_nominal=w, v=v, w=w, g_v=zeros, g_w=zeros,
        horizon_s=np.full(batch, params.horizon_s), lyapunov=0.5 * theta_e**2, theta_d=bearing,
        theta_d_dot=zeros, theta_e=theta_e,
        controller=np.where(reached, REACHED, ATTRACTION).astype(np.int64),
        avoided_id=none, avoided_index=none, direction=np.zeros(batch, dtype=np.int64),
        phase=np.zeros(batch, dtype=np.int64), cycle_axes=np.zeros((batch, 2)),
        events=np.zeros(batch, dtype=np.int64), stability_ok=np.ones(batch, dtype=bool),
        delta_m=np.full(batch, -np.inf), v_unfiltered=v, w_unfiltered=w,
        # No safety layer: nothing filtered (the samples are within the vehicle's limits).
        filter_code=np.full(batch, FILTER_NONE, dtype=np.int64), h_min_m=np.full(batch, np.inf),
        filter_stability_ok=np.ones(batch, dtype=bool))
    return np.stack([v, w], axis=-1), trace
