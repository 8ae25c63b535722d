"""The reactive navigator of SPEC §3 (Adouane 2013), batched over robots.

`navigator_step` is steps 1-15 as one pure function over an explicit state. Every array has
a leading batch axis `B` (one robot is a batch of one); obstacles are padded to `M` per robot
with a `valid` mask. The steps themselves are compiled (lcnav_core.navigator_kernels: one
helper per SPEC step, in SPEC order, looping over the robots), so one robot costs tens of
microseconds and a robot alone equals the same robot in any batch bit for bit. There is no
other implementation of the method: the in-process simulator, `lcnav bench` and the
navigator service all call this function.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray

from lcnav_core import codes
from lcnav_core import navigator_kernels as nk
from lcnav_core.errors import LcnavInputError
from lcnav_core.grouping import GroupCache
from lcnav_core.kernels import call
from lcnav_core.plan import (
    E_CLEAR,
    E_COUNT,
    E_DT,
    E_GROUP_GAP,
    E_INFLUENCE,
    E_LOOKAHEAD,
    E_REACH,
    E_STATIC_SPEED,
    E_STUCK,
    N_PLAN_PARAMS,
    PlanCache,
    aim_rows,
    plan_tick,
    rebuild_plans,
)
from lcnav_core.safety import FilterLimits

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

# The codes and their names (lcnav_core.codes, where the kernel takes them too).
# Controller codes (NavigatorState.controller, Trace.controller).
ATTRACTION, AVOIDANCE, REACHED = codes.ATTRACTION, codes.AVOIDANCE, codes.REACHED
CONTROLLER_NAMES = codes.CONTROLLER_NAMES
# Phase codes.
PHASE_NONE, PHASE_ATTRACTIVE, PHASE_REPULSIVE = (
    codes.PHASE_NONE, codes.PHASE_ATTRACTIVE, codes.PHASE_REPULSIVE)
PHASE_NAMES = codes.PHASE_NAMES
# Switch events (SPEC §3.12), as bits of Trace.events.
EVENT_CONTROLLER, EVENT_OBSTACLE, EVENT_REPULSIVE = (
    codes.EVENT_CONTROLLER, codes.EVENT_OBSTACLE, codes.EVENT_REPULSIVE)
EVENT_SETPOINT_JUMP, EVENT_TARGET = codes.EVENT_SETPOINT_JUMP, codes.EVENT_TARGET
EVENT_NAMES = codes.EVENT_NAMES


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
    # obstacle grown by R_R + target_yield_clear_m (attraction wins otherwise)
    target_yield_clear_m: float = 0.05  # what the straight path to a target must clear beyond
    # R_R for the avoidance to yield: more than the safety layer keeps (filter_margin_m), or the
    # layer stops the robot on a path that grazes the obstacle (0: the path may touch it)
    gear_dwell_s: float = 0.25  # a car-like robot keeps driving the way it drives (forward,
    # backward) at least this long where that way has a safe moving command (0: off): the
    # layer's cost, trading speed for turn rate, flipped it every few ticks by obstacles
    car_approach: bool = True  # a car-like robot whose target lies inside its minimum
    # turning circle drives straight away from it until it can turn onto it (eq 9 alone has
    # it flip between forward and reverse every tick there)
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
    speed_full_heading_rad: float = 0.0  # step 10's speed profile: full speed (eq 9's
    # exp(-K_v/d) alone) up to this heading error, then a raised cosine down to speed_floor
    # at pi (0 with speed_floor -1: eq 9's cos(theta_e))
    speed_floor: float = -1.0  # the profile's factor at a heading error of pi (-1 to 1)
    start_full_speed_rad: float = 0.1  # lcnav's start: full speed (eq 9 without the
    # cos(theta_e)) while turning toward the first set-point, until the heading error first
    # comes within this or the robot first avoids (0: eq 9 from the first tick; unicycles
    # only, a car starts by eq 9)
    plan_blocked_count: int = 2  # a robot that knows no chain plans too, until its target
    # changes, once its straight way to the target meets the ellipses of influence of this
    # many known static obstacles (0: never; two with a gap the robot cannot pass count as
    # one): clutter, where cycle after cycle loops
    plan_blocked_range_m: float = 4.0  # ... of its way's first this many metres (0: all)
    plan_stuck_s: float = 10.0  # ... or once it has come no nearer the target (by
    # lcnav_core.plan.PROGRESS_M) for this long with static obstacles known (0: never)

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
                     "start_full_speed_rad", "plan_stuck_s", "plan_blocked_range_m",
                     "filter_mover_horizon_s", "filter_mover_clearance_m",
                     "filter_mover_min_speed_m_s", "filter_mover_speed_error_m_s",
                     "target_yield_clear_m", "gear_dwell_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise LcnavInputError(f"navigator.{name} must be >= 0, got {value}")
        for name in ("filter_gamma_1_s", "filter_w_weight"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise LcnavInputError(f"navigator.{name} must be a positive number, got {value}")
        if not 0.0 <= self.speed_full_heading_rad <= math.pi:
            raise LcnavInputError("navigator.speed_full_heading_rad must be within [0, pi], got "
                                  f"{self.speed_full_heading_rad}")
        if not -1.0 <= self.speed_floor <= 1.0:
            raise LcnavInputError(
                f"navigator.speed_floor must be within [-1, 1], got {self.speed_floor}")
        count: Any = self.plan_blocked_count  # a float when a JSON file wrote 2.0
        if isinstance(count, float) and count.is_integer():
            object.__setattr__(self, "plan_blocked_count", int(count))
        if not (isinstance(self.plan_blocked_count, int)
                and not isinstance(self.plan_blocked_count, bool)
                and self.plan_blocked_count >= 0):
            raise LcnavInputError("navigator.plan_blocked_count must be a whole number >= 0, "
                                  f"got {self.plan_blocked_count!r}")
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
    gear_s: FloatArray  # a car: how long it has driven in its direction (+ forward, - back)
    under_way: BoolArray  # lcnav's start turn is over (start_full_speed_rad)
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
            gear_s=zeros.copy(), under_way=np.zeros(batch, dtype=bool),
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
    """T(delta) of the safety mode (eq 18): T_max outside, linear to 0 at p Margin, eps beyond
    (the navigator's own compiled rule, for any array of penetrations)."""
    delta = np.ascontiguousarray(delta_m, dtype=np.float64)
    out = np.empty(delta.size)
    nk.safety_horizon_kernel(delta.reshape(-1), navigator_vector(params), out)
    return out.reshape(delta.shape)


@functools.lru_cache(maxsize=64)
def navigator_vector(params: NavigatorParams) -> FloatArray:
    """The parameters in the kernel's order (lcnav_core.navigator_kernels), lcnav's additions
    already switched off where method = paper."""
    lcnav = params.lcnav
    vector = np.zeros(nk.N_PARAMS)
    vector[[nk.DT, nk.R_R, nk.V_MAX, nk.W_MAX, nk.K_V, nk.K_P, nk.MARGIN, nk.INFLUENCE, nk.XI,
            nk.XI_REP, nk.MU, nk.SAFETY_P, nk.T_MAX, nk.EPS, nk.JUMP_CENTRE, nk.JUMP_AXIS]] = (
        params.dt_s, params.robot_radius_m, params.v_max_m_s, params.w_max_rad_s, params.k_v_m,
        params.k_p_1_s, params.margin_m, params.influence_m, params.xi_m, params.xi_rep_m_s,
        params.mu, params.safety_p, params.t_max_s, params.eps, params.jump_centre_m,
        params.jump_axis_m)
    vector[nk.LCNAV] = lcnav
    vector[nk.INSIDE_FIRST] = params.inside_first
    vector[nk.SCOPE_DEEPEST] = params.safety_scope == "deepest"
    vector[nk.ELLIPTIC] = params.cycle_field == "elliptic"
    vector[nk.FILTER_ON] = lcnav and params.safety_filter
    vector[nk.GROUPS] = lcnav and params.group_gaps
    vector[nk.DWELL] = params.switch_dwell_s if lcnav else 0.0
    vector[nk.YIELD] = lcnav and params.target_yield
    vector[nk.MOVER_HORIZON] = params.mover_horizon_s if lcnav else 0.0
    vector[nk.STALL_REVERSE] = params.stall_reverse_s
    vector[nk.CHAINS] = lcnav and params.chain_link_m > 0
    vector[nk.END_GAP] = 2.0 * params.robot_radius_m + params.filter_margin_m
    vector[nk.GROUP_GAP] = 2.0 * params.influence_m
    vector[nk.PLAN_STATIC_SPEED] = nk.plan_static_speed(params)
    vector[nk.YIELD_CLEAR] = params.target_yield_clear_m
    vector[nk.CAR_APPROACH] = lcnav and params.car_approach
    vector[nk.GEAR_DWELL] = params.gear_dwell_s if lcnav else 0.0
    # -1: eq 9's cos(theta_e) itself (also lcnav's default 0, -1, which it equals)
    profile = params.speed_full_heading_rad > 0.0 or params.speed_floor > -1.0
    vector[nk.SPEED_FULL] = params.speed_full_heading_rad if lcnav and profile else -1.0
    vector[nk.SPEED_FLOOR] = params.speed_floor
    # A car starts by eq 9: driving off forward on its >= r_min arc sweeps more ground, and
    # ending the start in avoidance with the target abeam (eq 9's v ~ 0, which a car cannot
    # turn at) made 3 of 50 ackermann scenes rock between +-0.44 m/s for seconds.
    unicycle = params.vehicle_kind == "unicycle"
    vector[nk.START_FULL] = params.start_full_speed_rad if lcnav and unicycle else 0.0
    vector.flags.writeable = False
    return vector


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


def _group_arrays(groups: GroupCache) -> tuple[Any, ...]:
    return (groups.key, groups.key_valid, groups.key_ids, groups.root, groups.members,
            groups.ellipse, groups.close)


class _Constants:
    """The kernel's constant inputs for the last parameter set, by identity: hashing a
    NavigatorParams (50 fields) for an lru_cache costs more than one robot's whole step."""

    # (params, (navigator vector, filter vector, plan trigger vector)), replaced as one tuple
    # so that a thread never reads one parameter set's vectors under another's identity.
    last: ClassVar[tuple[NavigatorParams | None, tuple[FloatArray, FloatArray, FloatArray]]] = (
        None, (np.zeros(0), np.zeros(0), np.zeros(0)))
    fills: ClassVar[dict[tuple[int, bool, bool], tuple[Any, ...]]] = {}

    @classmethod
    def _all_for(cls, params: NavigatorParams) -> tuple[FloatArray, FloatArray, FloatArray]:
        known, vectors = cls.last
        if params is not known:
            limits = filter_limits(params).vector()
            limits.flags.writeable = False
            vectors = (navigator_vector(params), limits, _trigger_vector(params))
            cls.last = (params, vectors)
        return vectors

    @classmethod
    def vectors_for(cls, params: NavigatorParams) -> tuple[FloatArray, FloatArray]:
        """The navigator kernel's parameter and safety-layer vectors."""
        nav, limits, _ = cls._all_for(params)
        return nav, limits

    @classmethod
    def trigger_for(cls, params: NavigatorParams) -> FloatArray:
        """lcnav_core.plan.plan_tick's parameter vector."""
        return cls._all_for(params)[2]

    @classmethod
    def fill(cls, batch: int, adaptive: bool, safety: bool) -> tuple[Any, ...]:
        """Read-only per-robot modes, an empty scan and no robot planning, for a batch
        (shared, never written)."""
        key = (batch, adaptive, safety)
        arrays = cls.fills.get(key)
        if arrays is None:
            if len(cls.fills) > 64:
                cls.fills = {}
            arrays = (np.full(batch, adaptive), np.full(batch, safety), np.zeros((batch, 0, 2)),
                      np.zeros((batch, 0), dtype=bool), np.zeros(batch, dtype=bool))
            for a in arrays:
                a.flags.writeable = False
            cls.fills[key] = arrays
        return arrays


def _plan_aim(obstacles: Obstacles, state: NavigatorState, pose: FloatArray,
              target: FloatArray, params: NavigatorParams,
              ) -> tuple[FloatArray, BoolArray | None, PlanCache]:
    """lcnav's path over known static obstacles (before SPEC step 1, lcnav_core.plan): a
    robot that knows a chain's link, or whose way the known static obstacles block
    (`plan_blocked_count`, `plan_stuck_s`: lcnav_core.plan.engage_rows), aims at the point
    `plan_lookahead_m` along a shortest path over the static obstacles it knows, in place of
    the target, in steps 2-9 (the speed of step 10 still slows for the target itself).
    Returns the aim (B, 3) (the target's radius kept), which robots plan (B,) and the plan
    cache for the state; the target itself and None when no robot plans (the chains or the
    plans off, or nothing known)."""
    plan = state.plan
    if not (params.lcnav and params.plan_cell_m > 0 and params.chain_link_m > 0):
        return target, None, plan
    ids = obstacles.ids
    if not ids.size:
        return target, None, plan
    # One compiled call: which robots plan (a chain's link known, or engage_rows' trigger),
    # their ages, stale checks and aims; only the stale plans come back here to be made again.
    batch = ids.shape[0]
    planned, static = np.empty(batch, dtype=bool), np.empty(ids.shape, dtype=bool)
    stale = np.empty(batch, dtype=bool)
    trigger, age = np.empty_like(plan.trigger), np.empty(batch)
    aim = np.empty(target.shape)
    prm = _Constants.trigger_for(params)
    count = call(plan_tick, obstacles.valid, ids, obstacles.velocity, pose, target,
                 obstacles.ellipses, prm, plan.trigger, plan.age_s, plan.grid_table,
                 plan.grid_address, trigger, age, planned, static, stale, aim)
    if count < 0:
        return target, None, plan.with_state(plan.age_s, trigger)
    plan = plan.with_state(age, trigger)
    if count:
        rows = np.nonzero(stale)[0]
        plan = rebuild_plans(plan, rows, obstacles.ellipses, static, pose, target,
                             params.plan_cell_m, params.robot_radius_m, params.influence_m)
        call(aim_rows, rows, pose, target, prm, plan.grid_table, plan.grid_address,
             plan.trigger, aim)
    return aim, planned, plan


def _trigger_vector(params: NavigatorParams) -> FloatArray:
    """lcnav_core.plan.plan_tick's parameters (lcnav_core.plan.E_*)."""
    vector = np.zeros(N_PLAN_PARAMS)
    vector[[E_INFLUENCE, E_GROUP_GAP, E_COUNT, E_REACH, E_STUCK, E_DT, E_STATIC_SPEED,
            E_LOOKAHEAD, E_CLEAR]] = (
        params.influence_m, 2.0 * params.robot_radius_m + params.filter_margin_m,
        params.plan_blocked_count, params.plan_blocked_range_m, params.plan_stuck_s,
        params.dt_s, nk.plan_static_speed(params), params.plan_lookahead_m,
        params.robot_radius_m + params.plan_clear_m)
    vector.flags.writeable = False
    return vector


def _new_cache(batch: int, m: int) -> GroupCache:
    """Cache arrays the kernel fills row by row (every row, every tick)."""
    return GroupCache(np.empty((batch, m, 5)), np.empty((batch, m), bool),
                      np.empty((batch, m), np.int64), np.empty((batch, m), bool),
                      np.empty((batch, m, m), bool), np.empty((batch, m, 5)),
                      np.empty((batch, m, m), bool))


def _filled(cls: type[Any], values: dict[str, Any]) -> Any:
    """An instance of the frozen dataclass `cls` from its complete field values, without its
    generated __init__ (one object.__setattr__ per field: more than the kernel's time for one
    robot). Only for the kernel's outputs, whose types are right by construction."""
    obj = object.__new__(cls)
    obj.__dict__.update(values)
    return obj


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
    (v_m_s, w_rad_s), the new state and the trace. The steps run compiled, one robot at a
    time (lcnav_core.navigator_kernels): a robot's result does not depend on the batch.
    """
    batch, m = obstacles.valid.shape
    fill = _Constants.fill(batch, params.adaptive, params.safety)
    adaptive, safety = modes if modes is not None else fill[:2]
    if scan_points is None or scan_valid is None:
        scan_points, scan_valid = fill[2:4]
    # lcnav: with a chain known, steps 2-9 aim along a path (the target when none is made).
    aim, planned, plan = _plan_aim(obstacles, state, pose, target, params)
    groups = state.groups
    fresh = False
    if params.lcnav and params.group_gaps and m > 1:
        # The cache's rows are measured again only where the static obstacles changed.
        fresh = groups.key.shape != obstacles.ellipses.shape
        old = GroupCache.zeros(batch, m) if fresh else groups
        groups = _new_cache(batch, m)
    else:
        old = groups  # neither read nor written
    out_f = np.empty((nk.N_OUT_F, batch))
    out_i = np.empty((nk.N_OUT_I, batch), dtype=np.int64)
    out_b = np.empty((nk.N_OUT_B, batch), dtype=bool)
    avoided_ellipse, goal = np.empty((batch, 5)), np.empty((batch, 2))
    cycle_axes, command = np.empty((batch, 2)), np.empty((batch, 2))
    args = (pose, obstacles.ellipses, obstacles.valid, obstacles.ids, obstacles.velocity,
            target, aim, fill[4] if planned is None else planned, adaptive, safety,
            scan_points, scan_valid, *_Constants.vectors_for(params),
            state.controller, state.avoided_id, state.direction, state.phase, state.growth_m,
            state.avoided_ellipse, state.target, state.v_applied, state.w_applied, state.g_v,
            state.g_w, state.amp_v, state.amp_w, state.started, state.held_s, state.stalled_s,
            state.gear_s, state.under_way, fresh, *_group_arrays(old), out_f, out_i, out_b,
            avoided_ellipse, goal,
            cycle_axes, command, *_group_arrays(groups))
    call(nk.navigator_kernel, *args)
    f, i, b = list(out_f), list(out_i), list(out_b)
    new_state: NavigatorState = _filled(NavigatorState, dict(
        controller=i[nk.O_CONTROLLER], avoided_id=i[nk.O_AVOIDED_ID],
        direction=i[nk.O_DIRECTION], phase=i[nk.O_PHASE], growth_m=f[nk.O_GROWTH],
        avoided_ellipse=avoided_ellipse, target=goal, v_applied=f[nk.O_V],
        w_applied=f[nk.O_W], g_v=f[nk.O_G_V], g_w=f[nk.O_G_W], amp_v=f[nk.O_AMP_V],
        amp_w=f[nk.O_AMP_W], started=b[nk.O_STARTED], held_s=f[nk.O_HELD],
        stalled_s=f[nk.O_STALLED], gear_s=f[nk.O_GEAR], under_way=b[nk.O_UNDER_WAY],
        groups=groups, plan=plan))
    trace: Trace = _filled(Trace, dict(
        v_nominal=f[nk.O_V_NOM], w_nominal=f[nk.O_W_NOM], v=f[nk.O_V], w=f[nk.O_W],
        g_v=f[nk.O_G_V], g_w=f[nk.O_G_W], horizon_s=f[nk.O_HORIZON],
        lyapunov=f[nk.O_LYAPUNOV], theta_d=f[nk.O_THETA_D], theta_d_dot=f[nk.O_THETA_D_DOT],
        theta_e=f[nk.O_THETA_E], controller=i[nk.O_CONTROLLER],
        avoided_id=i[nk.O_AVOIDED_ID], avoided_index=i[nk.O_AVOIDED_INDEX],
        direction=i[nk.O_DIRECTION], phase=i[nk.O_PHASE], cycle_axes=cycle_axes,
        events=i[nk.O_EVENTS], stability_ok=b[nk.O_STABILITY_OK], delta_m=f[nk.O_DELTA],
        v_unfiltered=f[nk.O_V_METHOD], w_unfiltered=f[nk.O_W_METHOD],
        filter_code=i[nk.O_FILTER_CODE], h_min_m=f[nk.O_H_MIN],
        filter_stability_ok=b[nk.O_FILTER_OK]))
    return command, new_state, trace
