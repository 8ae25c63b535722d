"""The reactive navigator of SPEC §3 (Adouane 2013), batched over robots.

`navigator_step` is steps 1-15 as one pure function over an explicit state. Every array has
a leading batch axis `B` (one robot is a batch of one); obstacles are padded to `M` per robot
with a `valid` mask. There is no other implementation of the method: the in-process
simulator, `lcnav bench` and the navigator service all call this function.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from lcnav_core.chains import parent_ids
from lcnav_core.errors import LcnavInputError
from lcnav_core.geometry import (
    ellipse_level,
    point_ellipse_distance,
    radius_towards,
    segment_intersects_ellipse,
    wrap_angle,
)
from lcnav_core.grouping import GroupCache, apply_groups, update_groups
from lcnav_core.limit_cycle import desired_heading_and_rate
from lcnav_core.safety import FilterLimits, safety_filter

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

# Controller codes (NavigatorState.controller, Trace.controller).
ATTRACTION, AVOIDANCE, REACHED = 0, 1, 2
CONTROLLER_NAMES = ("attraction", "avoidance", "reached")
# Phase codes.
PHASE_NONE, PHASE_ATTRACTIVE, PHASE_REPULSIVE = 0, 1, 2
PHASE_NAMES = ("none", "attractive", "repulsive")
# Switch events (SPEC §3.12), as bits of Trace.events.
EVENT_CONTROLLER = 1
EVENT_OBSTACLE = 2
EVENT_REPULSIVE = 4
EVENT_SETPOINT_JUMP = 8
EVENT_TARGET = 16
EVENT_NAMES = {
    EVENT_CONTROLLER: "controller_switch",
    EVENT_OBSTACLE: "obstacle_switch",
    EVENT_REPULSIVE: "phase_repulsive",
    EVENT_SETPOINT_JUMP: "setpoint_jump",
    EVENT_TARGET: "target_change",
}


_STALL_SPEED_M_S = 0.05  # slower than this while the method asks for more: held still


def event_names(bits: int) -> list[str]:
    """The names of the events set in an event bit field."""
    return [name for bit, name in EVENT_NAMES.items() if bits & bit]


@dataclass(frozen=True)
class NavigatorParams:
    """Parameters of the control architecture (SPEC §3; defaults are SPEC's choices)."""

    dt_s: float = 0.05  # control period
    robot_radius_m: float = 0.3  # R_R
    v_max_m_s: float = 1.0  # linear speed saturation
    w_max_rad_s: float = 2.0  # angular speed saturation
    k_v_m: float = 0.1  # K_v of eq 9: v = v_max exp(-K_v/d) cos(theta_e)
    k_p_1_s: float = 4.0  # K_p of eq 9: w = theta_d_dot + K_p theta_e
    margin_m: float = 0.3  # Margin of the ellipse of influence
    xi_m: float = 0.1  # attractive-phase limit cycle: EI axes minus xi
    xi_rep_m_s: float = 0.2  # repulsive-phase axis growth rate
    mu: float = 1.0  # limit-cycle convergence gain
    safety_p: float = 0.5  # p of eq 18: T reaches eps at delta = p * Margin
    t_max_s: float = 3.0  # T_max: adaptive-function settling time
    eps: float = 1e-3  # |G(t0 + T)| = eps
    adaptive: bool = True  # the adaptive function (AF); False: G = 0 always
    safety: bool = True  # the safety mode (eq 18); False: T = T_max always
    safety_scope: Literal["deepest", "avoided"] = "deepest"  # which obstacles set delta
    inside_first: bool = True  # step 4: inside some EIs, avoid the deepest penetration
    cycle_field: Literal["elliptic", "paper"] = "elliptic"  # limit-cycle rotation term (see
    # lcnav_core.limit_cycle: the printed eqs 7-8 are only tangent to circles)
    jump_centre_m: float = 0.15  # avoided ellipse centre moving more than this in a tick
    jump_axis_m: float = 0.15  # ... or an axis changing more than this: a set-point jump
    # -- the vehicle the navigator plans for (copied from the scenario's robot) --------------
    vehicle_kind: Literal["unicycle", "ackermann"] = "unicycle"
    r_min_m: float = 0.0  # ackermann: minimum turning radius, |w| <= |v| / r_min
    accel_max_m_s2: float = 0.0  # speeding up; 0 = unlimited
    decel_max_m_s2: float = 0.0  # braking; 0 = unlimited
    alpha_max_rad_s2: float = 0.0  # |dw/dt|; 0 = unlimited
    command_timeout_s: float = 0.0  # how long the vehicle keeps the last command when the
    # commands stop (the MAVLink bridge's --cmd-timeout): the braking margin adds v * this
    # -- lcnav's additions to the printed method (method = "paper" turns them all off) -------
    method: Literal["lcnav", "paper"] = "lcnav"
    safety_filter: bool = True  # the safety layer on (v, w) (lcnav_core.safety)
    filter_lookahead_m: float = 0.15  # l: the barrier's look-ahead point p + l (cos, sin)
    filter_margin_m: float = 0.03  # clearance the safety layer keeps beyond R_R
    filter_gamma_1_s: float = 4.0  # barrier decay rate: dh/dt >= -gamma h
    filter_w_weight: float = 0.25  # c in (v - v_nom)^2 + c (w - w_nom)^2
    filter_range_m: float = 1.0  # scan points nearer than this enter the layer
    filter_mover_horizon_s: float = 2.0  # the layer's look-ahead against moving obstacles:
    # stopping is no escape from a mover, so when the command's arc held this long meets a
    # mover's predicted positions, the nearest command (turn rate included) whose arc does
    # not is applied (0: off, movers only slow the robot like static obstacles)
    filter_mover_clearance_m: float = 0.1  # the clearance that look-ahead keeps from a mover
    filter_mover_min_speed_m_s: float = 0.1  # slower obstacles count as static (hard): the
    # estimator reads static obstacles near the robot above 0.05 m/s 29 % of the time
    filter_mover_speed_error_m_s: float = 0.1  # a mover may be this much faster than its
    # velocity says (estimates lag): its predicted distance shrinks by this x time
    group_gaps: bool = True  # obstacles closer than 2 (R_R + Margin) are avoided as one
    switch_dwell_s: float = 0.5  # the avoided obstacle is kept at least this long
    target_yield: bool = True  # a target inside an EI: avoid only if the path meets the
    # obstacle grown by R_R (attraction wins otherwise)
    mover_horizon_s: float = 2.0  # a moving obstacle is chosen and circled as the ellipse
    # swept by its next mover_horizon_s of motion, passed behind (0: as static, SPEC)
    stall_reverse_s: float = 1.0  # held still this long by the safety layer while avoiding:
    # reverse the direction of rotation (0: never)
    chain_link_m: float = 1.5  # truth perception: a long static shape is a chain of ellipses
    # of slices at most this long (lcnav_core.chains; 0: one enclosing ellipse, SPEC)

    def __post_init__(self) -> None:
        positive = ("dt_s", "robot_radius_m", "v_max_m_s", "w_max_rad_s", "k_p_1_s",
                    "margin_m", "t_max_s", "eps", "safety_p", "jump_centre_m", "jump_axis_m")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise LcnavInputError(f"navigator.{name} must be a positive number, got {value}")
        for name in ("k_v_m", "xi_m", "xi_rep_m_s", "mu"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise LcnavInputError(f"navigator.{name} must be >= 0, got {value}")
        if self.xi_m >= self.robot_radius_m + self.margin_m:
            raise LcnavInputError(
                "navigator.xi_m must be smaller than robot_radius_m + margin_m, or the "
                "attractive limit cycle could be smaller than the obstacle")
        if self.eps >= self.t_max_s:
            raise LcnavInputError("navigator.eps must be much smaller than t_max_s")
        if self.cycle_field not in ("elliptic", "paper"):
            raise LcnavInputError(
                f"navigator.cycle_field must be 'elliptic' or 'paper', got {self.cycle_field!r}")
        if self.vehicle_kind not in ("unicycle", "ackermann"):
            raise LcnavInputError("navigator.vehicle_kind must be 'unicycle' or 'ackermann', "
                                  f"got {self.vehicle_kind!r}")
        if self.vehicle_kind == "ackermann" and not self.r_min_m > 0:
            raise LcnavInputError("navigator.r_min_m must be positive for an ackermann vehicle")
        if self.method not in ("lcnav", "paper"):
            raise LcnavInputError(
                f"navigator.method must be 'lcnav' or 'paper', got {self.method!r}")
        for name in ("r_min_m", "accel_max_m_s2", "decel_max_m_s2", "alpha_max_rad_s2",
                     "command_timeout_s", "filter_lookahead_m", "filter_margin_m",
                     "filter_range_m", "switch_dwell_s", "mover_horizon_s", "chain_link_m",
                     "stall_reverse_s", "filter_mover_horizon_s", "filter_mover_clearance_m",
                     "filter_mover_min_speed_m_s", "filter_mover_speed_error_m_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise LcnavInputError(f"navigator.{name} must be >= 0, got {value}")
        for name in ("filter_gamma_1_s", "filter_w_weight"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise LcnavInputError(f"navigator.{name} must be a positive number, got {value}")
        if self.safety_scope not in ("deepest", "avoided"):
            raise LcnavInputError(
                f"navigator.safety_scope must be 'deepest' or 'avoided', got {self.safety_scope!r}")

    @property
    def lcnav(self) -> bool:
        """lcnav's additions (safety layer, groups, dwell, target yield) are in use."""
        return self.method == "lcnav"

    @property
    def influence_m(self) -> float:
        """What the ellipse of influence adds to each semi-axis: R_R + Margin."""
        return self.robot_radius_m + self.margin_m


@dataclass(frozen=True)
class NavigatorState:
    """Everything the navigator remembers between ticks, one entry per robot (B,)."""

    controller: IntArray  # controller applied on the last tick
    avoided_id: IntArray  # id of the obstacle avoided on the last tick (-1: none)
    direction: IntArray  # +1 clockwise, -1 counter-clockwise, 0 none (the direction memory)
    phase: IntArray  # PHASE_* of the last tick
    growth_m: FloatArray  # repulsive-phase growth of the limit-cycle axes so far
    avoided_ellipse: FloatArray  # (B, 5) the avoided obstacle's ellipse last tick
    target: FloatArray  # (B, 2) target position last tick
    v_applied: FloatArray  # last applied commands (m/s, rad/s)
    w_applied: FloatArray
    g_v: FloatArray  # adaptive-function terms G_v, G_w at the last tick
    g_w: FloatArray
    amp_v: FloatArray  # |A_u| of the event the current G decays from
    amp_w: FloatArray
    started: BoolArray  # False before the first tick (no previous command to continue)
    held_s: FloatArray  # how long the avoided obstacle has been the avoided one (dwell)
    stalled_s: FloatArray  # how long the safety layer has held the robot still in avoidance
    groups: GroupCache  # the groups of close obstacles, measured again only on a change

    @staticmethod
    def initial(batch: int, v0_m_s: FloatArray | float = 0.0,
                w0_rad_s: FloatArray | float = 0.0) -> NavigatorState:
        """State before the first tick; v0, w0 are the robot's current commands."""
        zeros = np.zeros(batch)
        return NavigatorState(
            controller=np.full(batch, ATTRACTION, dtype=np.int64),
            avoided_id=np.full(batch, -1, dtype=np.int64),
            direction=np.zeros(batch, dtype=np.int64),
            phase=np.zeros(batch, dtype=np.int64),
            growth_m=zeros.copy(),
            avoided_ellipse=np.zeros((batch, 5)),
            target=np.full((batch, 2), np.nan),
            v_applied=np.broadcast_to(np.asarray(v0_m_s, dtype=np.float64), (batch,)).copy(),
            w_applied=np.broadcast_to(np.asarray(w0_rad_s, dtype=np.float64), (batch,)).copy(),
            g_v=zeros.copy(), g_w=zeros.copy(), amp_v=zeros.copy(), amp_w=zeros.copy(),
            started=np.zeros(batch, dtype=bool), held_s=zeros.copy(), stalled_s=zeros.copy(),
            groups=GroupCache.empty(batch),
        )

    def take(self, index: IntArray) -> NavigatorState:
        """The state of a subset of robots (for compacting a batch)."""
        taken: dict[str, Any] = {}
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            taken[name] = value.take(index) if isinstance(value, GroupCache) else value[index]
        return NavigatorState(**taken)


@dataclass(frozen=True)
class Obstacles:
    """The obstacle ellipses a navigator sees, padded to M per robot.

    `ellipses` (B, M, 5), `valid` (B, M), `ids` (B, M) stable ids (-1 for padding),
    `velocity` (B, M, 2) m/s in the world frame (zeros when unknown).
    """

    ellipses: FloatArray
    valid: BoolArray
    ids: IntArray
    velocity: FloatArray = field(default_factory=lambda: np.zeros((0, 0, 2)))

    def __post_init__(self) -> None:
        if self.velocity.shape != (*self.ellipses.shape[:2], 2):
            object.__setattr__(self, "velocity", np.zeros((*self.ellipses.shape[:2], 2)))

    @staticmethod
    def none(batch: int) -> Obstacles:
        return Obstacles(np.ones((batch, 1, 5)), np.zeros((batch, 1), dtype=bool),
                         np.full((batch, 1), -1, dtype=np.int64))

    def take(self, index: IntArray) -> Obstacles:
        return Obstacles(self.ellipses[index], self.valid[index], self.ids[index],
                         self.velocity[index])


@dataclass(frozen=True)
class Trace:
    """What the navigator did on one tick, per robot (B,): the set-point, the nominal and
    applied commands, the adaptive function and the stability monitor."""

    v_nominal: FloatArray
    w_nominal: FloatArray
    v: FloatArray
    w: FloatArray
    g_v: FloatArray
    g_w: FloatArray
    t_s: FloatArray  # T of the adaptive function on this tick (safety mode)
    lyapunov: FloatArray  # V = theta_e^2 / 2
    theta_d: FloatArray
    theta_d_dot: FloatArray
    theta_e: FloatArray
    controller: IntArray
    avoided_id: IntArray
    avoided_index: IntArray  # index into the obstacle arrays (-1: none)
    direction: IntArray
    phase: IntArray
    cycle_axes: FloatArray  # (B, 2) the limit cycle's semi-axes (zeros when none)
    events: IntArray  # EVENT_* bits
    stability_ok: BoolArray  # K_p > -G_w / theta_e (eq 17)
    delta_m: FloatArray  # deepest penetration into an ellipse of influence
    v_unfiltered: FloatArray  # the method's command (eq 9 + G, saturated) before the
    w_unfiltered: FloatArray  # safety layer; v, w above are what was applied
    filter_code: IntArray  # lcnav_core.safety.FILTER_*: what the safety layer did
    h_min_m: FloatArray  # the safety layer's smallest barrier value (inf: nothing near)
    filter_stability_ok: BoolArray  # eq 17 with the applied w - w_nominal in place of G_w


def influence_ellipses(ellipses: FloatArray, params: NavigatorParams) -> FloatArray:
    """Ellipses of influence (SPEC §3.1): same centre and tilt, axes + R_R + Margin."""
    ei = np.array(ellipses, dtype=np.float64, copy=True)
    ei[..., 2:4] += params.influence_m
    return ei


def safety_horizon(delta_m: FloatArray, params: NavigatorParams) -> FloatArray:
    """T(delta) of the safety mode (eq 18): T_max outside, linear to 0 at p Margin, eps beyond."""
    depth = params.safety_p * params.margin_m
    t = params.t_max_s * (1.0 - np.clip(delta_m, 0.0, None) / depth)
    return np.where(delta_m > depth, params.eps, np.maximum(t, params.eps))


def _choose_obstacle(constrained: BoolArray, d_ro: FloatArray, centres: FloatArray,
                     p: FloatArray, target: FloatArray) -> IntArray:
    """Step 4: the closest constrained obstacle; ties by distance from the centre to the line
    robot-target, then by target-obstacle distance."""
    inf = np.inf
    key1 = np.where(constrained, d_ro, inf)
    best1 = np.min(key1, axis=1, keepdims=True)
    tie1 = constrained & (key1 <= best1 * (1.0 + 1e-12))
    line = target - p
    line_len = np.maximum(np.hypot(line[:, 0], line[:, 1]), 1e-12)
    rel = centres - p[:, None, :]
    line_dist = np.abs(line[:, None, 0] * rel[..., 1] - line[:, None, 1] * rel[..., 0])
    key2 = np.where(tie1, line_dist / line_len[:, None], inf)
    best2 = np.min(key2, axis=1, keepdims=True)
    tie2 = tie1 & (key2 <= best2 * (1.0 + 1e-12) + 1e-15)
    target_dist = np.hypot(centres[..., 0] - target[:, None, 0],
                           centres[..., 1] - target[:, None, 1])
    key3 = np.where(tie2, target_dist, inf)
    return np.asarray(np.argmin(key3, axis=1), dtype=np.int64)


def swept_ellipses(ellipses: FloatArray, velocity: FloatArray, horizon_s: float,
                   ) -> tuple[FloatArray, BoolArray]:
    """Moving obstacles (speed > 1 cm/s) as the ellipse swept by the next `horizon_s` of
    their motion: centred half-way, the axis along the velocity grown by half the travel;
    and which ones moved. Static ones unchanged."""
    speed = np.hypot(velocity[..., 0], velocity[..., 1])
    moving = speed > 0.01
    if not np.any(moving):
        return ellipses, moving
    half = 0.5 * speed * horizon_s
    heading = np.arctan2(velocity[..., 1], velocity[..., 0])
    # The obstacle's extent along and across its heading (its support function).
    rel = heading - ellipses[..., 4]
    along = np.hypot(ellipses[..., 2] * np.cos(rel), ellipses[..., 3] * np.sin(rel))
    across = np.hypot(ellipses[..., 2] * np.sin(rel), ellipses[..., 3] * np.cos(rel))
    a, b = along + half, across
    swept = np.stack([ellipses[..., 0] + 0.5 * velocity[..., 0] * horizon_s,
                      ellipses[..., 1] + 0.5 * velocity[..., 1] * horizon_s,
                      np.maximum(a, b), np.minimum(a, b),
                      np.where(a >= b, heading, heading + 0.5 * math.pi)], axis=-1)
    return np.where(moving[..., None], swept, ellipses), moving


def _with_held_obstacle(obstacles: Obstacles, state: NavigatorState,
                        dwell_s: float) -> Obstacles:
    """The obstacles plus, for a robot still within the dwell of its avoided obstacle when
    that obstacle has left the view (an estimate dropped or merged, a group formed or
    broken), its last ellipse under its id, so that the choice cannot change more than once
    per dwell (the safety layer guards the real obstacles meanwhile)."""
    present = np.any(obstacles.valid & (obstacles.ids == state.avoided_id[:, None]), axis=1)
    held = (state.started & (state.controller == AVOIDANCE) & (state.avoided_id >= 0)
            & (state.held_s < dwell_s - 1e-9) & ~present)
    if not np.any(held):
        return obstacles
    return Obstacles(
        np.concatenate([obstacles.ellipses, state.avoided_ellipse[:, None, :]], axis=1),
        np.concatenate([obstacles.valid, held[:, None]], axis=1),
        np.concatenate([obstacles.ids, state.avoided_id[:, None]], axis=1),
        np.concatenate([obstacles.velocity, np.zeros((held.size, 1, 2))], axis=1))


def _toward_nearer_end(obstacles: Obstacles, parents: IntArray, chain: IntArray,
                       link: FloatArray, p: FloatArray, goal: FloatArray, u: FloatArray,
                       fallback: IntArray, gap_m: float) -> IntArray:
    """The direction (B,) that goes round the chain `chain` (B,) (whose chosen link is `link`
    (B, 5)) by the end of its known links with the shorter way robot -> end -> target; `u`
    (B, 2) is the decision frame's X axis (link centre -> target). An end within `gap_m` of
    another obstacle is closed (a wall's end at a corner is no way round); with both closed,
    `fallback`."""
    member = obstacles.valid & (parents == chain[:, None])
    axis = np.stack([np.cos(link[:, 4]), np.sin(link[:, 4])], axis=-1)
    rel = obstacles.ellipses[..., :2] - link[:, None, :2]
    along = rel[..., 0] * axis[:, None, 0] + rel[..., 1] * axis[:, None, 1]
    reach_hi = np.max(np.where(member, along + obstacles.ellipses[..., 2], -np.inf), axis=1)
    reach_lo = np.min(np.where(member, along - obstacles.ellipses[..., 2], np.inf), axis=1)
    ends = link[:, None, :2] + np.stack([reach_lo, reach_hi], axis=1)[..., None] * axis[:, None]
    way = (np.hypot(*(ends - p[:, None, :]).transpose(2, 0, 1))
           + np.hypot(*(ends - goal[:, None, :]).transpose(2, 0, 1)))
    others = obstacles.valid & ~member
    for k in (0, 1):
        d = point_ellipse_distance(ends[:, k, None, :], obstacles.ellipses)
        way[:, k] = np.where(np.any(others & (d < gap_m), axis=1), np.inf, way[:, k])
    end = ends[np.arange(p.shape[0]), np.argmin(way, axis=1)]
    side = u[:, 0] * (end[:, 1] - link[:, 1]) - u[:, 1] * (end[:, 0] - link[:, 0])  # its Y_O
    toward = np.where(side >= 0.0, 1, -1).astype(np.int64)
    return np.where(np.all(np.isinf(way), axis=1), fallback, toward)


def _deepest_penetration(perceived: Obstacles, view: Obstacles, view_delta: FloatArray,
                         p: FloatArray, params: NavigatorParams) -> FloatArray:
    """max delta (B,) over the perceived obstacles, given the deltas of the choice view: only
    the slots the view changed (groups, swept movers) are measured again."""
    m = perceived.valid.shape[1]
    same = (view.valid[:, :m] == perceived.valid) & np.all(
        view.ellipses[:, :m] == perceived.ellipses, axis=2)
    delta = np.where(same & perceived.valid, view_delta[:, :m], -np.inf)
    b, j = np.nonzero(~same & perceived.valid)
    if b.size:
        e = influence_ellipses(perceived.ellipses[b, j], params)
        d = radius_towards(p[b], e) - np.hypot(*(p[b] - e[:, :2]).T)
        delta[b, j] = d
    return np.asarray(np.max(delta, axis=1), dtype=np.float64)


@functools.lru_cache(maxsize=64)
def filter_limits(params: NavigatorParams) -> FilterLimits:
    """The safety layer's constants from the navigator's parameters."""
    curvature = 1.0 / params.r_min_m if params.vehicle_kind == "ackermann" else math.inf
    return FilterLimits(
        dt_s=params.dt_s, radius_m=params.robot_radius_m, margin_m=params.filter_margin_m,
        gamma_1_s=params.filter_gamma_1_s, w_weight=params.filter_w_weight,
        v_max_m_s=params.v_max_m_s, w_max_rad_s=params.w_max_rad_s,
        curvature_max_1_m=curvature, accel_max_m_s2=params.accel_max_m_s2,
        decel_max_m_s2=params.decel_max_m_s2, alpha_max_rad_s2=params.alpha_max_rad_s2,
        command_timeout_s=params.command_timeout_s, scan_range_m=params.filter_range_m,
        mover_horizon_s=params.filter_mover_horizon_s,
        mover_clearance_m=params.filter_mover_clearance_m,
        mover_min_speed_m_s=params.filter_mover_min_speed_m_s,
        mover_speed_error_m_s=params.filter_mover_speed_error_m_s)


def navigator_step(state: NavigatorState, pose: FloatArray, obstacles: Obstacles,
                   target: FloatArray, params: NavigatorParams,
                   modes: tuple[BoolArray, BoolArray] | None = None,
                   scan_points: FloatArray | None = None, scan_valid: BoolArray | None = None,
                   ) -> tuple[FloatArray, NavigatorState, Trace]:
    """One control tick (SPEC §3 steps 1-15, then lcnav's safety layer) for a batch of robots.

    `pose` (B, 3) is (x_m, y_m, theta_rad); `target` (B, 3) is (x_m, y_m, radius_m).
    `modes`, when given, is (adaptive (B,), safety (B,)): per-robot switches that replace
    `params.adaptive` and `params.safety`, so that `lcnav bench` runs its paired modes in one
    batch. `scan_points` (B, K, 2) with `scan_valid` (B, K): the last scan's hits in the world
    frame, which the safety layer checks near the robot. Returns the applied command (B, 2) as
    (v_m_s, w_rad_s), the new state and the trace.
    """
    batch = pose.shape[0]
    rows = np.arange(batch)
    p = pose[:, :2]
    theta = pose[:, 2]
    goal = target[:, :2]
    to_goal = goal - p
    d_target = np.hypot(to_goal[:, 0], to_goal[:, 1])
    # lcnav: a target reached where the robot stands is reached (SPEC's 0 < d excludes d = 0).
    reached = ((d_target > 0.0) | params.lcnav) & (d_target <= target[:, 2])

    # lcnav: obstacles closer than 2 (R_R + Margin) are chosen and circled as one group
    # (lcnav_core.grouping); the safety mode and the safety layer still see each of them.
    perceived = obstacles
    groups = state.groups
    if params.lcnav and params.group_gaps and obstacles.ellipses.shape[1] > 1:
        groups = update_groups(groups, obstacles.ellipses, obstacles.valid, obstacles.ids,
                               obstacles.velocity, 2.0 * params.influence_m)
        grouped = apply_groups(groups, obstacles.ellipses, obstacles.valid, obstacles.ids, p,
                               goal, params.influence_m)
        if grouped[0] is not obstacles.ellipses:
            obstacles = Obstacles(*grouped, velocity=obstacles.velocity)

    moving = np.zeros(obstacles.valid.shape, dtype=bool)
    if params.lcnav and params.mover_horizon_s > 0:
        swept, moving = swept_ellipses(obstacles.ellipses, obstacles.velocity,
                                       params.mover_horizon_s)
        obstacles = dataclasses.replace(obstacles, ellipses=swept)

    if params.lcnav and params.switch_dwell_s > 0:
        obstacles = _with_held_obstacle(obstacles, state, params.switch_dwell_s)
        if moving.shape != obstacles.valid.shape:  # the held slot is circled as static
            moving = np.concatenate([moving, np.zeros_like(moving[:, :1])], axis=1)

    # Steps 1-3: ellipses of influence, constrained obstacles, action selection.
    ei = influence_ellipses(obstacles.ellipses, params)
    valid = obstacles.valid
    constrained = valid & segment_intersects_ellipse(p[:, None, :], goal[:, None, :], ei)
    target_inside = ellipse_level(goal[:, None, :], ei) <= 1.0
    if params.lcnav and params.target_yield and np.any(target_inside & constrained):
        # A target inside an EI: the method's hierarchy intends attraction whenever the
        # obstacle does not stand on the way, so such an obstacle constrains only if the
        # straight path, up to where the target is reached (R_T short of it), meets the
        # obstacle grown by the robot's radius (the safety layer keeps its margin).
        core = np.array(obstacles.ellipses, dtype=np.float64, copy=True)
        core[..., 2:4] += params.robot_radius_m
        short = np.clip(1.0 - target[:, 2] / np.maximum(d_target, 1e-12), 0.0, 1.0)
        arrive = p + short[:, None] * to_goal
        blocking = segment_intersects_ellipse(p[:, None, :], arrive[:, None, :], core)
        constrained &= ~target_inside | blocking
    avoiding = np.any(constrained, axis=1) & ~reached

    # Step 4: the obstacle to avoid, re-chosen every tick. With `inside_first` (choice), when
    # the robot is already inside some EIs the deepest penetration (largest delta) is avoided:
    # the distance to a centre says little about a long ellipse the robot is cutting into, and
    # between two obstacles whose EIs overlap the nearest centre is often the wrong one.
    centres = obstacles.ellipses[..., :2]
    rel_c = p[:, None, :] - centres
    d_ro_all = np.hypot(rel_c[..., 0], rel_c[..., 1])
    delta_all = np.where(valid, radius_towards(p[:, None, :], ei) - d_ro_all, -np.inf)
    candidates = constrained
    if params.inside_first:
        inside = constrained & (delta_all > 0.0)
        candidates = np.where(np.any(inside, axis=1, keepdims=True), inside, constrained)
    chosen = _choose_obstacle(candidates, d_ro_all, centres, p, goal)
    if params.inside_first:
        deepest = np.argmax(np.where(inside, delta_all, -np.inf), axis=1)
        chosen = np.where(np.any(inside, axis=1), deepest, chosen)
    was_avoiding = state.started & (state.controller == AVOIDANCE)
    if params.lcnav and params.switch_dwell_s > 0:
        # Hysteresis: the avoided obstacle is kept for at least switch_dwell_s while it is
        # still perceived, so the choice cannot chatter between neighbours (at most
        # 1 / dwell switches a second); the safety layer guards the others meanwhile.
        held = valid & (obstacles.ids == state.avoided_id[:, None]) & (state.avoided_id[:, None]
                                                                       >= 0)
        keep = avoiding & was_avoiding & np.any(held, axis=1) & (
            state.held_s < params.switch_dwell_s - 1e-9)
        chosen = np.where(keep, np.argmax(held, axis=1), chosen)
    chosen_ellipse = obstacles.ellipses[rows, chosen]
    chosen_ei = ei[rows, chosen]
    chosen_id = np.where(avoiding, obstacles.ids[rows, chosen], -1)
    d_ro = d_ro_all[rows, chosen]

    # Step 5: decision frame (origin at the obstacle, X_O toward the target).
    c = chosen_ellipse[:, :2]
    u = goal - c
    u = u / np.maximum(np.hypot(u[:, 0], u[:, 1]), 1e-12)[:, None]
    rp = p - c
    x_o = u[:, 0] * rp[:, 0] + u[:, 1] * rp[:, 1]
    y_o = u[:, 0] * rp[:, 1] - u[:, 1] * rp[:, 0]

    # Step 6: direction, with the anti-deadlock memory while avoidance goes on.
    fresh_direction = np.where(y_o >= 0.0, 1, -1).astype(np.int64)
    if params.lcnav and params.mover_horizon_s > 0:
        # A mover is passed behind: on the side of the decision frame its velocity leaves
        # (clockwise passes on the left of the line obstacle -> target, Y_O > 0).
        # Only a mover crossing the way (its heading over 30 degrees off the line) has a
        # "behind"; one coming head-on or going away is passed by the position rule.
        v_chosen = obstacles.velocity[rows, chosen]
        speed = np.maximum(np.hypot(v_chosen[:, 0], v_chosen[:, 1]), 1e-12)
        behind = -(u[:, 0] * v_chosen[:, 1] - u[:, 1] * v_chosen[:, 0]) / speed  # Y_O of -v
        fresh_direction = np.where(moving[rows, chosen] & (np.abs(behind) > 0.5),
                                   np.where(behind >= 0.0, 1, -1), fresh_direction)
    keep_direction = was_avoiding
    if params.lcnav and params.chain_link_m > 0:
        # A wall (a chain's link) newly avoided: toward the end of its known part that makes
        # the shorter way to the target (TangentBug's rule), not by the side the robot is on;
        # the memory is kept along the chain, and is chosen afresh on reaching another one.
        parents = parent_ids(obstacles.ids)
        chosen_parent = parents[rows, chosen]
        on_chain = avoiding & (chosen_parent != obstacles.ids[rows, chosen])
        new_chain = on_chain & ~(was_avoiding & (parent_ids(state.avoided_id) == chosen_parent))
        # ... unless the robot is still within the EI of the wall it followed (a corridor, a
        # corner): between two walls the choice alternates, and re-deciding each time loops.
        old_slot = valid & (obstacles.ids == state.avoided_id[:, None])
        new_chain &= ~(was_avoiding & np.any(old_slot & (delta_all > 0.0), axis=1))
        if np.any(new_chain):
            r = np.nonzero(new_chain)[0]
            fresh_direction = fresh_direction.copy()
            fresh_direction[r] = _toward_nearer_end(
                obstacles.take(r), parents[r], chosen_parent[r], chosen_ellipse[r], p[r],
                goal[r], u[r], np.where(was_avoiding, state.direction, fresh_direction)[r],
                2.0 * params.robot_radius_m + params.filter_margin_m)
            keep_direction = was_avoiding & ~new_chain
    direction = np.where(avoiding, np.where(keep_direction, state.direction, fresh_direction), 0)
    if params.lcnav and params.stall_reverse_s > 0:
        # A deadlock: the cycle leads into a corner the safety layer will not enter. Going
        # round the other way is the only way out a reactive method has.
        stalled = keep_direction & (state.stalled_s >= params.stall_reverse_s)
        direction = np.where(stalled, -direction, direction)

    # Step 7: phase; repulsive is kept for as long as the same obstacle is avoided.
    same_obstacle = was_avoiding & (chosen_id == state.avoided_id)
    was_repulsive = same_obstacle & (state.phase == PHASE_REPULSIVE)
    repulsive = avoiding & (was_repulsive | (x_o > 0.0))
    growth = np.where(was_repulsive, state.growth_m + params.xi_rep_m_s * params.dt_s, 0.0)
    growth = np.where(repulsive, growth, 0.0)
    phase = np.where(avoiding, np.where(repulsive, PHASE_REPULSIVE, PHASE_ATTRACTIVE), PHASE_NONE)
    cycle = chosen_ei.copy()
    cycle[:, 2:4] += (growth - params.xi_m)[:, None]
    axis_rate = np.where(repulsive, params.xi_rep_m_s, 0.0)

    # Steps 8-9: set-point heading and its analytic derivative along the last command.
    velocity = state.v_applied[:, None] * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    lc_heading, lc_rate = desired_heading_and_rate(
        p, velocity, cycle, direction.astype(np.float64), params.mu, axis_rate,
        obstacles.velocity[rows, chosen], params.cycle_field)
    d2 = np.maximum(d_target**2, 1e-12)
    att_heading = np.arctan2(to_goal[:, 1], to_goal[:, 0])
    att_rate = (to_goal[:, 1] * velocity[:, 0] - to_goal[:, 0] * velocity[:, 1]) / d2
    theta_d = np.where(avoiding, lc_heading, att_heading)
    theta_d_dot = np.where(avoiding, lc_rate, att_rate)
    theta_e = wrap_angle(theta_d - theta)

    # Step 10: nominal control law (eq 9).
    dist = np.where(avoiding, d_ro, d_target)
    v_nom = params.v_max_m_s * np.exp(-params.k_v_m / np.maximum(dist, 1e-12)) * np.cos(theta_e)
    w_nom = theta_d_dot + params.k_p_1_s * theta_e
    v_nom = np.where(reached, 0.0, v_nom)
    w_nom = np.where(reached, 0.0, w_nom)

    # Step 12: switch events.
    controller = np.where(reached, REACHED, np.where(avoiding, AVOIDANCE, ATTRACTION))
    started = state.started
    ev_controller = started & (controller != state.controller) & ~reached
    ev_obstacle = started & was_avoiding & avoiding & (chosen_id != state.avoided_id)
    ev_repulsive = same_obstacle & avoiding & repulsive & (state.phase == PHASE_ATTRACTIVE)
    jump = np.abs(chosen_ellipse - state.avoided_ellipse)
    ev_jump = same_obstacle & avoiding & (
        (np.hypot(jump[:, 0], jump[:, 1]) > params.jump_centre_m)
        | (np.max(jump[:, 2:4], axis=1) > params.jump_axis_m))
    moved = np.hypot(*(goal - state.target).T)
    ev_target = started & ~reached & (moved > 1e-9)
    events = (ev_controller * EVENT_CONTROLLER + ev_obstacle * EVENT_OBSTACLE
              + ev_repulsive * EVENT_REPULSIVE + ev_jump * EVENT_SETPOINT_JUMP
              + ev_target * EVENT_TARGET).astype(np.int64)
    event = events != 0

    # Step 13: safety mode: T from the penetration delta = D_OE - D_RO.
    if params.safety_scope == "deepest":
        delta = np.max(delta_all, axis=1)
        if perceived is not obstacles:  # the members' own ellipses, not their group's
            delta = _deepest_penetration(perceived, obstacles, delta_all, p, params)
    else:
        delta = np.where(avoiding, delta_all[rows, chosen], -np.inf)
    adaptive_on, safety_on = modes if modes is not None else (
        np.full(batch, params.adaptive), np.full(batch, params.safety))
    horizon = np.where(safety_on, safety_horizon(delta, params), params.t_max_s)

    # Step 11: adaptive function, step-wise so that a changing T stays monotone.
    def adapt(g_prev: FloatArray, amp_prev: FloatArray, applied_prev: FloatArray,
              nominal: FloatArray) -> tuple[FloatArray, FloatArray]:
        start = applied_prev - nominal
        amp_new = np.abs(start)
        ratio = params.eps / np.maximum(amp_prev, params.eps)
        decayed = g_prev * np.exp(np.log(ratio) * params.dt_s / horizon)
        # |G| reaches eps at t0 + T (kept on that tick, SPEC §3.11); below eps it is over.
        decayed = np.where(np.abs(decayed) < params.eps * (1.0 - 1e-9), 0.0, decayed)
        g = np.where(event, np.where(amp_new > params.eps, start, 0.0), decayed)
        amp = np.where(event, amp_new, amp_prev)
        return np.where(reached | ~adaptive_on, 0.0, g), amp

    g_v, amp_v = adapt(state.g_v, state.amp_v, state.v_applied, v_nom)
    g_w, amp_w = adapt(state.g_w, state.amp_w, state.w_applied, w_nom)

    # Step 15: saturate after adding G.
    v = np.clip(v_nom + g_v, -params.v_max_m_s, params.v_max_m_s)
    w = np.clip(w_nom + g_w, -params.w_max_rad_s, params.w_max_rad_s)

    # lcnav's safety layer: the closest command to (v, w) that can still stop short of
    # every known obstacle (lcnav_core.safety).
    v_method, w_method = v, w
    if params.lcnav and params.safety_filter:
        filtered = safety_filter(pose, np.stack([v, w], axis=-1),
                                 np.stack([state.v_applied, state.w_applied], axis=-1),
                                 perceived.ellipses, perceived.valid, perceived.velocity,
                                 filter_limits(params), scan_points, scan_valid)
        v, w = filtered.command[:, 0], filtered.command[:, 1]
        filter_code, h_min = filtered.code, filtered.h_min_m
    else:
        filter_code, h_min = np.zeros(batch, dtype=np.int64), np.full(batch, np.inf)

    # Step 14: stability monitor (eqs 15-17); the layer's own effect on eq 17 apart.
    lyapunov = 0.5 * theta_e**2
    stability_ok = (theta_e == 0.0) | (params.k_p_1_s * theta_e**2 + g_w * theta_e > 0.0)
    filter_stability_ok = (theta_e == 0.0) | (
        params.k_p_1_s * theta_e**2 + (w - w_nom) * theta_e > 0.0)

    new_state = NavigatorState(
        controller=controller.astype(np.int64),
        avoided_id=chosen_id.astype(np.int64),
        direction=direction.astype(np.int64),
        phase=phase.astype(np.int64),
        growth_m=growth,
        avoided_ellipse=np.where(avoiding[:, None], chosen_ellipse, 0.0),
        target=goal.copy(),
        v_applied=v, w_applied=w, g_v=g_v, g_w=g_w, amp_v=amp_v, amp_w=amp_w,
        started=np.ones(batch, dtype=bool),
        held_s=np.where(avoiding & was_avoiding & (chosen_id == state.avoided_id),
                        state.held_s + params.dt_s, 0.0),
        stalled_s=np.where(avoiding & (np.abs(v) < _STALL_SPEED_M_S) & (v_method > 0.2)
                           & (state.stalled_s < params.stall_reverse_s),
                           state.stalled_s + params.dt_s, 0.0),
        groups=groups,
    )
    trace = Trace(
        v_nominal=v_nom, w_nominal=w_nom, v=v, w=w, g_v=g_v, g_w=g_w, t_s=horizon,
        lyapunov=lyapunov, theta_d=theta_d, theta_d_dot=theta_d_dot, theta_e=theta_e,
        controller=controller.astype(np.int64), avoided_id=chosen_id.astype(np.int64),
        avoided_index=np.where(avoiding, chosen, -1).astype(np.int64),
        direction=direction.astype(np.int64), phase=phase.astype(np.int64),
        cycle_axes=np.where(avoiding[:, None], cycle[:, 2:4], 0.0), events=events,
        stability_ok=stability_ok, delta_m=delta, v_unfiltered=v_method, w_unfiltered=w_method,
        filter_code=filter_code, h_min_m=h_min, filter_stability_ok=filter_stability_ok,
    )
    return np.stack([v, w], axis=-1), new_state, trace
