"""The reactive navigator of SPEC §3 (Adouane 2013), batched over robots.

`navigator_step` is steps 1-15 as one pure function over an explicit state, calling one pure
helper per SPEC step (or tightly coupled pair) in SPEC order. Every array has
a leading batch axis `B` (one robot is a batch of one); obstacles are padded to `M` per robot
with a `valid` mask. There is no other implementation of the method: the in-process
simulator, `lcnav bench` and the navigator service all call this function.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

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
from lcnav_core.plan import PlanCache, aim_points, update_plans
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
    plan_cell_m: float = 0.15  # a robot that knows a chain aims along a shortest path over
    # the known static obstacles on a grid of cells at least this wide (lcnav_core.plan;
    # 0: off, the limit cycles go round walls too)
    plan_lookahead_m: float = 2.5  # the aim point's distance along that path, at most
    plan_clear_m: float = 0.1  # the path keeps this beyond R_R from obstacles where it can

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
                     "stall_reverse_s", "plan_cell_m", "plan_lookahead_m", "plan_clear_m",
                     "filter_mover_horizon_s", "filter_mover_clearance_m",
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
    plan: PlanCache  # the path over known walls, made again only on a change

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
            groups=GroupCache.empty(batch), plan=PlanCache.empty(batch),
        )

    def take(self, index: IntArray) -> NavigatorState:
        """The state of a subset of robots (for compacting a batch)."""
        taken: dict[str, Any] = {}
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            taken[name] = (value.take(index) if isinstance(value, GroupCache | PlanCache)
                           else value[index])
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
    horizon_s: FloatArray  # T of the adaptive function on this tick (safety mode)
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


def _slow(velocity: FloatArray, params: NavigatorParams) -> BoolArray:
    """Obstacles (velocity (B, M, 2)) a planning robot counts as static: as the safety
    layer does, slower than filter_mover_min_speed_m_s (an estimate of a static obstacle
    reads up to that; 1 cm/s at least)."""
    speed = np.hypot(velocity[..., 0], velocity[..., 1])
    return np.asarray(speed <= max(0.01, params.filter_mover_min_speed_m_s), dtype=bool)


def _plan_aim(obstacles: Obstacles, state: NavigatorState, p: FloatArray, target: FloatArray,
              params: NavigatorParams) -> tuple[FloatArray, BoolArray, PlanCache]:
    """lcnav's path over known walls (before SPEC step 1, lcnav_core.plan): a robot that
    knows a chain's link aims at the point `plan_lookahead_m` along a shortest path over the
    static obstacles it knows, in place of the target, in steps 2-9 (the speed of step 10
    still slows for the target itself). Returns the aim (B, 3) (the target's radius kept),
    which robots plan (B,) and the plan cache for the state; the target itself and no
    planning robot when the chains or the plans are off."""
    plan = state.plan
    planned = np.zeros(p.shape[0], dtype=bool)
    if not (params.lcnav and params.plan_cell_m > 0 and params.chain_link_m > 0):
        return target, planned, plan
    ids = obstacles.ids
    planned = np.any(obstacles.valid & (parent_ids(ids) != ids), axis=1)
    if not np.any(planned):
        return target, planned, plan
    rows = np.nonzero(planned)[0]
    static = obstacles.valid & _slow(obstacles.velocity, params)
    radius = params.robot_radius_m
    plan = update_plans(plan, rows, obstacles.ellipses, static, p, target[:, :2],
                        params.plan_cell_m, radius, params.influence_m, params.dt_s)
    aim = np.array(target, dtype=np.float64, copy=True)
    aim[:, :2] = aim_points(plan, rows, p, target[:, :2], params.plan_lookahead_m,
                            radius + params.plan_clear_m)
    return aim, planned, plan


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


class _Avoided(NamedTuple):
    """Step 4's choice, per robot: the `slot` index into the choice view and that obstacle's
    ellipse (B, 5), ellipse of influence (B, 5), id (-1 when not avoiding), D_RO and
    velocity (B, 2)."""

    slot: IntArray
    ellipse: FloatArray
    ei: FloatArray
    id: IntArray
    d_ro: FloatArray
    velocity: FloatArray


class _Cycle(NamedTuple):
    """Step 7's outcome: PHASE_* codes, repulsive (B,), the repulsive growth so far, the limit
    cycle's ellipse (B, 5) and its axes' growth rate (m/s)."""

    phase: IntArray
    repulsive: BoolArray
    growth_m: FloatArray
    ellipse: FloatArray
    axis_rate_m_s: FloatArray


def _choice_view(obstacles: Obstacles, state: NavigatorState, p: FloatArray, goal: FloatArray,
                 params: NavigatorParams) -> tuple[Obstacles, BoolArray, GroupCache]:
    """The obstacles steps 1-12 choose from and circle (before SPEC step 1; lcnav's additions
    only, the perceived obstacles themselves under method = paper): groups of obstacles
    closer than 2 (R_R + Margin) as one (lcnav_core.grouping), movers as the ellipse their
    next mover_horizon_s sweeps, and the avoided obstacle held under its id for the dwell.
    Returns the view, which of its slots move (B, M'), and the group cache for the state.
    The safety mode and the safety layer still see each perceived obstacle."""
    groups = state.groups
    view = obstacles
    if params.lcnav and params.group_gaps and obstacles.ellipses.shape[1] > 1:
        groups = update_groups(groups, obstacles.ellipses, obstacles.valid, obstacles.ids,
                               obstacles.velocity, 2.0 * params.influence_m)
        grouped = apply_groups(groups, obstacles.ellipses, obstacles.valid, obstacles.ids, p,
                               goal, params.influence_m)
        if grouped[0] is not obstacles.ellipses:
            view = Obstacles(*grouped, velocity=obstacles.velocity)
    moving = np.zeros(view.valid.shape, dtype=bool)
    if params.lcnav and params.mover_horizon_s > 0:
        swept, moving = swept_ellipses(view.ellipses, view.velocity, params.mover_horizon_s)
        view = dataclasses.replace(view, ellipses=swept)
    if params.lcnav and params.switch_dwell_s > 0:
        view = _with_held_obstacle(view, state, params.switch_dwell_s)
        if moving.shape != view.valid.shape:  # the held slot is circled as static
            moving = np.concatenate([moving, np.zeros_like(moving[:, :1])], axis=1)
    return view, moving, groups


def _constrained_obstacles(view: Obstacles, ei: FloatArray, p: FloatArray, target: FloatArray,
                           to_goal: FloatArray, d_target: FloatArray,
                           params: NavigatorParams) -> BoolArray:
    """Step 2: obstacle i (B, M) is constrained when the segment robot -> target meets EI_i.
    lcnav's target yield: a target inside an EI makes that obstacle constrain only if the
    straight path, up to where the target is reached (R_T short of it), meets the obstacle
    grown by R_R: the hierarchy intends attraction whenever the obstacle does not stand on
    the way (the safety layer keeps the margin)."""
    goal = target[:, :2]
    constrained = view.valid & segment_intersects_ellipse(p[:, None, :], goal[:, None, :], ei)
    if params.lcnav and params.target_yield:
        target_inside = ellipse_level(goal[:, None, :], ei) <= 1.0
        if np.any(target_inside & constrained):
            core = np.array(view.ellipses, dtype=np.float64, copy=True)
            core[..., 2:4] += params.robot_radius_m
            short = np.clip(1.0 - target[:, 2] / np.maximum(d_target, 1e-12), 0.0, 1.0)
            arrive = p + short[:, None] * to_goal
            blocking = segment_intersects_ellipse(p[:, None, :], arrive[:, None, :], core)
            constrained &= ~target_inside | blocking
    return constrained


def _select_action(constrained: BoolArray, reached: BoolArray) -> tuple[BoolArray, IntArray]:
    """Step 3 (Algorithm 1): avoidance (B,) while any obstacle is constrained and the target
    is not reached, else attraction; and the controller code (ATTRACTION, AVOIDANCE, REACHED)."""
    avoiding = np.any(constrained, axis=1) & ~reached
    controller = np.where(reached, REACHED, np.where(avoiding, AVOIDANCE, ATTRACTION))
    return avoiding, controller


def _penetrations(view: Obstacles, ei: FloatArray, p: FloatArray,
                  ) -> tuple[FloatArray, FloatArray]:
    """D_RO = |p - c_i| (step 4) and the penetration delta = D_OE - D_RO (step 13) of every
    obstacle of the view (B, M); delta is -inf on padding."""
    rel_c = p[:, None, :] - view.ellipses[..., :2]
    d_ro_all = np.hypot(rel_c[..., 0], rel_c[..., 1])
    delta_all = np.where(view.valid, radius_towards(p[:, None, :], ei) - d_ro_all, -np.inf)
    return d_ro_all, delta_all


def _avoided_obstacle(view: Obstacles, ei: FloatArray, constrained: BoolArray,
                      avoiding: BoolArray, was_avoiding: BoolArray, d_ro_all: FloatArray,
                      delta_all: FloatArray, p: FloatArray, goal: FloatArray,
                      state: NavigatorState, params: NavigatorParams) -> _Avoided:
    """Step 4: the obstacle to avoid, re-chosen every tick: the closest constrained one
    (ties in `_choose_obstacle`). With `inside_first` (choice), when the robot is already
    inside some EIs the deepest penetration (largest delta) is avoided: the distance to a
    centre says little about a long ellipse the robot is cutting into, and between two
    obstacles whose EIs overlap the nearest centre is often the wrong one. lcnav's dwell:
    the avoided obstacle is kept for at least switch_dwell_s while it is still perceived,
    so the choice cannot chatter between neighbours (at most 1 / dwell switches a second);
    the safety layer guards the others meanwhile."""
    candidates = constrained
    if params.inside_first:
        inside = constrained & (delta_all > 0.0)
        candidates = np.where(np.any(inside, axis=1, keepdims=True), inside, constrained)
    chosen = _choose_obstacle(candidates, d_ro_all, view.ellipses[..., :2], p, goal)
    if params.inside_first:
        deepest = np.argmax(np.where(inside, delta_all, -np.inf), axis=1)
        chosen = np.where(np.any(inside, axis=1), deepest, chosen)
    if params.lcnav and params.switch_dwell_s > 0:
        held = view.valid & (view.ids == state.avoided_id[:, None]) & (
            state.avoided_id[:, None] >= 0)
        keep = avoiding & was_avoiding & np.any(held, axis=1) & (
            state.held_s < params.switch_dwell_s - 1e-9)
        chosen = np.where(keep, np.argmax(held, axis=1), chosen)
    rows = np.arange(chosen.size)
    return _Avoided(slot=chosen, ellipse=view.ellipses[rows, chosen], ei=ei[rows, chosen],
                    id=np.where(avoiding, view.ids[rows, chosen], -1),
                    d_ro=d_ro_all[rows, chosen], velocity=view.velocity[rows, chosen])


def _decision_frame(centre: FloatArray, goal: FloatArray, p: FloatArray,
                    ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Step 5: the avoided obstacle's decision frame, origin at its centre (B, 2), X_O toward
    the target: the X_O unit vector (B, 2) and the robot's (x_O, y_O) in it."""
    u = goal - centre
    u = u / np.maximum(np.hypot(u[:, 0], u[:, 1]), 1e-12)[:, None]
    rp = p - centre
    x_o = u[:, 0] * rp[:, 0] + u[:, 1] * rp[:, 1]
    y_o = u[:, 0] * rp[:, 1] - u[:, 1] * rp[:, 0]
    return u, x_o, y_o


def _behind_mover(fresh: IntArray, moving: BoolArray, velocity: FloatArray,
                  u: FloatArray) -> IntArray:
    """Step 6, lcnav's mover rule: a mover is passed behind, on the side of the decision
    frame its velocity (B, 2) leaves (clockwise passes on the left of the line obstacle ->
    target, Y_O > 0). Only a mover crossing the way (its heading over 30 degrees off the
    line) has a "behind"; one coming head-on or going away keeps the position rule `fresh`."""
    speed = np.maximum(np.hypot(velocity[:, 0], velocity[:, 1]), 1e-12)
    behind = -(u[:, 0] * velocity[:, 1] - u[:, 1] * velocity[:, 0]) / speed  # Y_O of -v
    return np.asarray(np.where(moving & (np.abs(behind) > 0.5),
                               np.where(behind >= 0.0, 1, -1), fresh), dtype=np.int64)


def _chain_direction(view: Obstacles, avoided: _Avoided, avoiding: BoolArray,
                     was_avoiding: BoolArray, delta_all: FloatArray, fresh: IntArray,
                     u: FloatArray, p: FloatArray, goal: FloatArray, state: NavigatorState,
                     params: NavigatorParams) -> tuple[IntArray, BoolArray]:
    """Step 6, lcnav's chain rule: a wall (a chain's link, lcnav_core.chains) newly avoided
    is gone round toward the end of its known part that makes the shorter way to the target
    (TangentBug's rule), not by the side the robot is on; the memory is kept along the chain
    and chosen afresh on reaching another one, unless the robot is still within the EI of
    the wall it followed (a corridor, a corner: between two walls the choice alternates,
    and re-deciding each time loops). Returns the fresh directions and where the memory
    holds."""
    rows = np.arange(avoided.slot.size)
    parents = parent_ids(view.ids)
    chosen_parent = parents[rows, avoided.slot]
    on_chain = avoiding & (chosen_parent != view.ids[rows, avoided.slot])
    new_chain = on_chain & ~(was_avoiding & (parent_ids(state.avoided_id) == chosen_parent))
    old_slot = view.valid & (view.ids == state.avoided_id[:, None])
    new_chain &= ~(was_avoiding & np.any(old_slot & (delta_all > 0.0), axis=1))
    if not np.any(new_chain):
        return fresh, was_avoiding
    r = np.nonzero(new_chain)[0]
    toward = fresh.copy()
    toward[r] = _toward_nearer_end(
        view.take(r), parents[r], chosen_parent[r], avoided.ellipse[r], p[r], goal[r], u[r],
        np.where(was_avoiding, state.direction, fresh)[r],
        2.0 * params.robot_radius_m + params.filter_margin_m)
    return toward, was_avoiding & ~new_chain


def _direction(view: Obstacles, moving: BoolArray, avoided: _Avoided, avoiding: BoolArray,
               was_avoiding: BoolArray, delta_all: FloatArray, u: FloatArray, y_o: FloatArray,
               p: FloatArray, goal: FloatArray, state: NavigatorState,
               params: NavigatorParams) -> IntArray:
    """Step 6: the direction of rotation (B,), +1 clockwise, -1 counter-clockwise, 0 when not
    avoiding. The previous direction is kept while avoidance goes on (the anti-deadlock
    memory); a fresh one is clockwise when y_O >= 0. lcnav's additions: the mover rule
    (`_behind_mover`), the chain rule (`_chain_direction`) and the stall reversal: held
    still by the safety layer for stall_reverse_s, the cycle leads into a corner the layer
    will not enter, and going round the other way is the only way out a reactive method has."""
    fresh = np.where(y_o >= 0.0, 1, -1).astype(np.int64)
    if params.lcnav and params.mover_horizon_s > 0:
        fresh = _behind_mover(fresh, moving[np.arange(y_o.size), avoided.slot],
                              avoided.velocity, u)
    keep = was_avoiding
    if params.lcnav and params.chain_link_m > 0:
        fresh, keep = _chain_direction(view, avoided, avoiding, was_avoiding, delta_all, fresh,
                                       u, p, goal, state, params)
    direction = np.where(avoiding, np.where(keep, state.direction, fresh), 0)
    if params.lcnav and params.stall_reverse_s > 0:
        stalled = keep & (state.stalled_s >= params.stall_reverse_s)
        direction = np.where(stalled, -direction, direction)
    return np.asarray(direction, dtype=np.int64)


def _phase(avoiding: BoolArray, same_obstacle: BoolArray, x_o: FloatArray, ei: FloatArray,
           state: NavigatorState, params: NavigatorParams) -> _Cycle:
    """Step 7: attractive while x_O <= 0, with the limit cycle's axes those of the EI (B, 5)
    minus xi; repulsive once x_O > 0, kept for as long as the same obstacle is avoided,
    with both axes growing at xi_rep."""
    was_repulsive = same_obstacle & (state.phase == PHASE_REPULSIVE)
    repulsive = avoiding & (was_repulsive | (x_o > 0.0))
    growth = np.where(was_repulsive, state.growth_m + params.xi_rep_m_s * params.dt_s, 0.0)
    growth = np.where(repulsive, growth, 0.0)
    phase = np.where(avoiding, np.where(repulsive, PHASE_REPULSIVE, PHASE_ATTRACTIVE), PHASE_NONE)
    cycle = ei.copy()
    cycle[:, 2:4] += (growth - params.xi_m)[:, None]
    return _Cycle(phase=phase, repulsive=repulsive, growth_m=growth, ellipse=cycle,
                  axis_rate_m_s=np.where(repulsive, params.xi_rep_m_s, 0.0))


def _set_point(p: FloatArray, theta: FloatArray, v_applied: FloatArray, to_goal: FloatArray,
               d_target: FloatArray, avoiding: BoolArray, cycle: _Cycle, direction: IntArray,
               obstacle_velocity: FloatArray, params: NavigatorParams,
               ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Steps 8-9: the desired heading theta_d (the limit cycle's field, eqs 7, 8, 12, under
    avoidance; the target's bearing, eq 11, under attraction), its analytic time derivative
    along the last applied command, and theta_e = wrap(theta_d - theta) (eq 10)."""
    velocity = v_applied[:, None] * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    lc_heading, lc_rate = desired_heading_and_rate(
        p, velocity, cycle.ellipse, direction.astype(np.float64), params.mu,
        cycle.axis_rate_m_s, obstacle_velocity, params.cycle_field)
    d2 = np.maximum(d_target**2, 1e-12)
    att_heading = np.arctan2(to_goal[:, 1], to_goal[:, 0])
    att_rate = (to_goal[:, 1] * velocity[:, 0] - to_goal[:, 0] * velocity[:, 1]) / d2
    theta_d = np.where(avoiding, lc_heading, att_heading)
    theta_d_dot = np.where(avoiding, lc_rate, att_rate)
    return theta_d, theta_d_dot, wrap_angle(theta_d - theta)


def _nominal_command(theta_e: FloatArray, theta_d_dot: FloatArray, dist: FloatArray,
                     reached: BoolArray, params: NavigatorParams,
                     ) -> tuple[FloatArray, FloatArray]:
    """Step 10 (eq 9): v = v_max exp(-K_v/d) cos(theta_e), w = theta_d_dot + K_p theta_e, with
    `dist` (B,) the target distance under attraction and D_RO under avoidance; 0 once the
    target is reached."""
    v_nom = params.v_max_m_s * np.exp(-params.k_v_m / np.maximum(dist, 1e-12)) * np.cos(theta_e)
    w_nom = theta_d_dot + params.k_p_1_s * theta_e
    return np.where(reached, 0.0, v_nom), np.where(reached, 0.0, w_nom)


def _switch_events(controller: IntArray, reached: BoolArray, avoiding: BoolArray,
                   was_avoiding: BoolArray, same_obstacle: BoolArray, repulsive: BoolArray,
                   avoided: _Avoided, goal: FloatArray, state: NavigatorState,
                   params: NavigatorParams) -> IntArray:
    """Step 12: the switch events of this tick as EVENT_* bits (B,): the controller changes,
    the avoided obstacle changes, the phase turns repulsive, the avoided ellipse jumps
    (centre by more than jump_centre_m or an axis by more than jump_axis_m), the target
    moves. None on the first tick, which has no previous command to continue."""
    started = state.started
    ev_controller = started & (controller != state.controller) & ~reached
    ev_obstacle = started & was_avoiding & avoiding & (avoided.id != state.avoided_id)
    ev_repulsive = same_obstacle & avoiding & repulsive & (state.phase == PHASE_ATTRACTIVE)
    jump = np.abs(avoided.ellipse - state.avoided_ellipse)
    ev_jump = same_obstacle & avoiding & (
        (np.hypot(jump[:, 0], jump[:, 1]) > params.jump_centre_m)
        | (np.max(jump[:, 2:4], axis=1) > params.jump_axis_m))
    moved = np.hypot(*(goal - state.target).T)
    ev_target = started & ~reached & (moved > 1e-9)
    events: IntArray = (ev_controller * EVENT_CONTROLLER + ev_obstacle * EVENT_OBSTACLE
                        + ev_repulsive * EVENT_REPULSIVE + ev_jump * EVENT_SETPOINT_JUMP
                        + ev_target * EVENT_TARGET).astype(np.int64)
    return events


def _safety_mode(perceived: Obstacles, view: Obstacles, delta_all: FloatArray,
                 avoiding: BoolArray, chosen: IntArray, p: FloatArray, safety_on: BoolArray,
                 params: NavigatorParams) -> tuple[FloatArray, FloatArray]:
    """Step 13 (eq 18): the penetration delta (B,) and the adaptive function's T (T_max where
    the safety mode is off). safety_scope "deepest" (choice): the deepest penetration over
    the perceived obstacles (the members' own ellipses, not their group's or their swept
    ones); "avoided" (the paper): the avoided obstacle's, -inf when not avoiding."""
    if params.safety_scope == "deepest":
        if perceived is not view:
            delta = _deepest_penetration(perceived, view, delta_all, p, params)
        else:
            delta = np.max(delta_all, axis=1)
    else:
        delta = np.where(avoiding, delta_all[np.arange(chosen.size), chosen], -np.inf)
    return delta, np.where(safety_on, safety_horizon(delta, params), params.t_max_s)


def _adaptive_term(g_prev: FloatArray, amp_prev: FloatArray, applied_prev: FloatArray,
                   nominal: FloatArray, event: BoolArray, horizon_s: FloatArray,
                   off: BoolArray, params: NavigatorParams) -> tuple[FloatArray, FloatArray]:
    """Step 11 for one command u (B,): G_u and the |A_u| it decays from. At an event
    G_u = A_u = u_applied(t0 - dt) - u_nominal(t0) (0 when |A_u| <= eps); otherwise the last
    G_u decays step-wise, G_k = G_{k-1} exp(ln(eps/|A_u|) dt / T_k), so that a changing T
    stays monotone, and is over once below eps. `off` (B,): G_u = 0 (reached, AF off)."""
    start = applied_prev - nominal
    amp_new = np.abs(start)
    ratio = params.eps / np.maximum(amp_prev, params.eps)
    decayed = g_prev * np.exp(np.log(ratio) * params.dt_s / horizon_s)
    # |G| reaches eps at t0 + T (kept on that tick, SPEC §3.11); below eps it is over.
    decayed = np.where(np.abs(decayed) < params.eps * (1.0 - 1e-9), 0.0, decayed)
    g = np.where(event, np.where(amp_new > params.eps, start, 0.0), decayed)
    amp = np.where(event, amp_new, amp_prev)
    return np.where(off, 0.0, g), amp


def _saturate(v: FloatArray, w: FloatArray, params: NavigatorParams,
              ) -> tuple[FloatArray, FloatArray]:
    """Step 15: the commands (with G added) clipped to +-v_max, +-w_max."""
    return (np.clip(v, -params.v_max_m_s, params.v_max_m_s),
            np.clip(w, -params.w_max_rad_s, params.w_max_rad_s))


def _safety_layer(pose: FloatArray, v: FloatArray, w: FloatArray, state: NavigatorState,
                  perceived: Obstacles, scan_points: FloatArray | None,
                  scan_valid: BoolArray | None, params: NavigatorParams,
                  ) -> tuple[FloatArray, FloatArray, IntArray, FloatArray]:
    """lcnav's safety layer after step 15: the closest command to (v, w) that can still stop
    short of every perceived obstacle and scan hit (lcnav_core.safety). Returns the applied
    (v, w), the FILTER_* code and the smallest barrier value; (v, w) unchanged, code 0 and
    h = inf when the layer is off (method = paper, or safety_filter False)."""
    if not (params.lcnav and params.safety_filter):
        return v, w, np.zeros(v.size, dtype=np.int64), np.full(v.size, np.inf)
    filtered = safety_filter(pose, np.stack([v, w], axis=-1),
                             np.stack([state.v_applied, state.w_applied], axis=-1),
                             perceived.ellipses, perceived.valid, perceived.velocity,
                             filter_limits(params), scan_points, scan_valid)
    return filtered.command[:, 0], filtered.command[:, 1], filtered.code, filtered.h_min_m


def _stability_monitor(theta_e: FloatArray, g_w: FloatArray, w_offset: FloatArray,
                       params: NavigatorParams) -> tuple[FloatArray, BoolArray, BoolArray]:
    """Step 14 (eqs 15-17): V = theta_e^2 / 2 and whether K_p > -G_w / theta_e holds; and
    lcnav's same check with `w_offset`, the applied w minus the nominal one (G_w and the
    safety layer's change together), in place of G_w."""
    stability_ok = (theta_e == 0.0) | (params.k_p_1_s * theta_e**2 + g_w * theta_e > 0.0)
    filter_ok = (theta_e == 0.0) | (params.k_p_1_s * theta_e**2 + w_offset * theta_e > 0.0)
    return 0.5 * theta_e**2, stability_ok, filter_ok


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
    p, theta, goal = pose[:, :2], pose[:, 2], target[:, :2]
    to_goal = goal - p
    d_target = np.hypot(to_goal[:, 0], to_goal[:, 1])
    # lcnav: a target reached where the robot stands is reached (SPEC's 0 < d excludes d = 0).
    reached = ((d_target > 0.0) | params.lcnav) & (d_target <= target[:, 2])
    was_avoiding = state.started & (state.controller == AVOIDANCE)
    adaptive_on, safety_on = modes if modes is not None else (
        np.full(batch, params.adaptive), np.full(batch, params.safety))

    # Steps 1-12 choose from and circle lcnav's view of the obstacles (groups, swept movers,
    # the held one); step 13 and the safety layer see the perceived `obstacles` themselves.
    view, moving, groups = _choice_view(obstacles, state, p, goal, params)
    # lcnav: with a chain known, steps 2-9 aim along a path (the target when none is made).
    aim, planned, plan = _plan_aim(obstacles, state, p, target, params)
    aim_p, to_aim, d_aim = goal, to_goal, d_target
    if aim is not target:
        aim_p = aim[:, :2]
        to_aim = aim_p - p
        d_aim = np.hypot(to_aim[:, 0], to_aim[:, 1])
    ei = influence_ellipses(view.ellipses, params)  # step 1
    constrained = _constrained_obstacles(view, ei, p, aim, to_aim, d_aim, params)  # 2
    if np.any(planned):  # the path goes round the static obstacles; the cycles, movers
        constrained &= ~(planned[:, None] & _slow(view.velocity, params))
    avoiding, controller = _select_action(constrained, reached)  # 3
    d_ro_all, delta_all = _penetrations(view, ei, p)  # for steps 4, 6 (chains) and 13
    avoided = _avoided_obstacle(view, ei, constrained, avoiding, was_avoiding, d_ro_all,
                                delta_all, p, aim_p, state, params)  # 4
    u, x_o, y_o = _decision_frame(avoided.ellipse[:, :2], aim_p, p)  # 5
    direction = _direction(view, moving, avoided, avoiding, was_avoiding, delta_all, u, y_o,
                           p, aim_p, state, params)  # 6
    same_obstacle = was_avoiding & (avoided.id == state.avoided_id)
    cycle = _phase(avoiding, same_obstacle, x_o, avoided.ei, state, params)  # 7
    theta_d, theta_d_dot, theta_e = _set_point(p, theta, state.v_applied, to_aim, d_aim,
                                               avoiding, cycle, direction, avoided.velocity,
                                               params)  # 8-9
    v_nom, w_nom = _nominal_command(theta_e, theta_d_dot,
                                    np.where(avoiding, avoided.d_ro, d_target), reached,
                                    params)  # 10
    # Steps 12 and 13 before 11: the adaptive function starts at the events and decays at T.
    events = _switch_events(controller, reached, avoiding, was_avoiding, same_obstacle,
                            cycle.repulsive, avoided, goal, state, params)  # 12
    delta, horizon = _safety_mode(obstacles, view, delta_all, avoiding, avoided.slot, p,
                                  safety_on, params)  # 13
    event, off = events != 0, reached | ~adaptive_on
    g_v, amp_v = _adaptive_term(state.g_v, state.amp_v, state.v_applied, v_nom, event, horizon,
                                off, params)  # 11
    g_w, amp_w = _adaptive_term(state.g_w, state.amp_w, state.w_applied, w_nom, event, horizon,
                                off, params)
    v_method, w_method = _saturate(v_nom + g_v, w_nom + g_w, params)  # 15
    v, w, filter_code, h_min = _safety_layer(pose, v_method, w_method, state, obstacles,
                                             scan_points, scan_valid, params)
    # Step 14 last: lcnav's half of the monitor judges the command the layer applied.
    lyapunov, stability_ok, filter_stability_ok = _stability_monitor(theta_e, g_w, w - w_nom,
                                                                     params)

    new_state = NavigatorState(
        controller=controller.astype(np.int64), avoided_id=avoided.id.astype(np.int64),
        direction=direction.astype(np.int64), phase=cycle.phase.astype(np.int64),
        growth_m=cycle.growth_m,
        avoided_ellipse=np.where(avoiding[:, None], avoided.ellipse, 0.0),
        target=goal.copy(), v_applied=v, w_applied=w, g_v=g_v, g_w=g_w, amp_v=amp_v,
        amp_w=amp_w, started=np.ones(batch, dtype=bool),
        # lcnav's counters: how long the avoided obstacle has been kept (dwell, step 4) and
        # the safety layer has held the robot still against the method (stall, step 6).
        held_s=np.where(avoiding & same_obstacle, state.held_s + params.dt_s, 0.0),
        stalled_s=np.where(avoiding & (np.abs(v) < _STALL_SPEED_M_S) & (v_method > 0.2)
                           & (state.stalled_s < params.stall_reverse_s),
                           state.stalled_s + params.dt_s, 0.0),
        groups=groups, plan=plan,
    )
    trace = Trace(
        v_nominal=v_nom, w_nominal=w_nom, v=v, w=w, g_v=g_v, g_w=g_w, horizon_s=horizon,
        lyapunov=lyapunov, theta_d=theta_d, theta_d_dot=theta_d_dot, theta_e=theta_e,
        controller=controller.astype(np.int64), avoided_id=avoided.id.astype(np.int64),
        avoided_index=np.where(avoiding, avoided.slot, -1).astype(np.int64),
        direction=direction.astype(np.int64), phase=cycle.phase.astype(np.int64),
        cycle_axes=np.where(avoiding[:, None], cycle.ellipse[:, 2:4], 0.0), events=events,
        stability_ok=stability_ok, delta_m=delta, v_unfiltered=v_method, w_unfiltered=w_method,
        filter_code=filter_code, h_min_m=h_min, filter_stability_ok=filter_stability_ok,
    )
    return np.stack([v, w], axis=-1), new_state, trace
