"""The safety layer: a barrier filter between the navigator's command and the vehicle.

The limit-cycle method (SPEC §3) chooses a heading and a speed; nothing in it checks that the
robot can still stop before what it sees. This filter keeps, for every known obstacle j
(an ellipse, or a raw scan point near the robot), the barrier

    h_j = d_j(p) - R_R - margin - b(v),     b(v) = |v| t_cmd + v^2 / (2 a_dec)

non-negative: d_j is the distance from the robot's centre to obstacle j, b(v) the distance
the robot covers if its commands stop now (the vehicle holds the last command for t_cmd,
the bridge's command timeout, then brakes at a_dec). h_j >= 0 means the robot can always
stop short of j. Per tick it enforces the discrete barrier condition

    h_j(next) >= (1 - gamma dt) h_j(now)

with the motion over the tick bounded from below by the convexity of the distance to an
ellipse, d(p + s) >= d(p) + n . s (n the outward normal at the closest point), and an
obstacle's own velocity v_j moving it by v_j dt. For a given turn rate the condition is a
concave quadratic in v, so the safe speeds form an interval per obstacle, computed exactly;
the filter applies the command closest to the nominal one,

    minimise (v - v_nom)^2 + c (w - w_nom)^2

over the intersection of those intervals with the vehicle's limits (speed and turn-rate
boxes, their slew rates, and for a car-like vehicle |w| <= |v| / R_min). For static
obstacles it only ever changes the speed (the turn rate only for the vehicle's limits), so
the method's heading, its limit cycles and its smoothness are untouched wherever nothing is
near, and the intervention is visible as one number per tick.

Movers. Stopping is no escape from an obstacle that comes to the robot, and a barrier on
the speed cannot see that turning, or driving on, takes the robot out of a crosser's way
(on the `movers` family the speed-only layer stopped robots in crossers' paths, where they
were struck). An obstacle faster than `mover_min_speed_m_s` whose velocity closes on the
robot is a mover; while one is within reach, the layer predicts the chosen command's arc
(held until it has turned M_TURN_RAD, then straight on) over `mover_horizon_s` against the
movers at constant velocity, their distance shrunk by `mover_speed_error_m_s` per second
(estimated velocities lag) and the raw scan's hits near a mover moving with it. If the arc
comes within `mover_clearance_m` of a mover (or nearer than it already is), the layer takes
the command of least cost (the cost above plus M_STEADY times the same distance from the
last command) among a grid over the vehicle's reachable (v, w) whose arc stays clear,
refined by bisection; with none clear, the one whose first contact comes last. Every such
command keeps every static barrier. When no command keeps the static barriers (an estimate
that jumped), it brakes as hard as the vehicle allows.

A car (|w| <= |v| / R_min) cannot turn in place, so a barrier that holds it at zero speed
can hold it there for good: at rest by an obstacle on its front left while the method turns
away from it at full lock, every forward arc touches the obstacle, and the braking term
counts backing away as approaching too. When a car is held below 0.02 m/s while the method
asks to move, and could not start that way from rest, the filter moves it off ("escape"):
the way the method asks if that closes in on nothing (away from what is behind), else the
other way (backing away from what is ahead), its heading turning the way the method asks, at
the highest speed (<= v_max / 2) whose whole stopping path - the tick, the command held for
t_cmd, braking along the same arc - keeps every near obstacle beyond the margin: on a path
of curvature <= kappa, n . D(s) >= a s - kappa s^2 / 2 (a = n . the direction of motion), so
the clearance bound is exact arithmetic, not the barrier's linearisation. Not done near a
moving obstacle (the barrier's rule applies there).

A unicycle can turn in place, but not out of a barrier already below zero at rest (an
estimate that jumped into the margin, as one ellipse round a short wall overhangs its end):
every speed's braking term outweighs what it opens in a tick, no command is feasible, and
the robot, seeing the same scans, would stay braked for good. On every such tick, while the
method asks to move, it takes the same escape straight on (w = 0, kappa 0 in the bound),
unless an obstacle near moves faster than `mover_min_speed_m_s` or the raw scan has a hit
within ESCAPE_SCAN_CLEAR_M of the margin: then what holds it is really there (a crosser
still estimated static; backing away from one that strikes it anyway made it the robot's
collision in 3 of 1000 estimated `movers` scenes), not an overhang into free space.

Guarantee (stated in the README): for static obstacles the filter knows, and a vehicle that
applies commands within its modelled limits, the robot's disc never comes within `margin`
of them and can always stop short of them, also when its commands stop for t_cmd. Moving
obstacles are predicted at constant velocity with no guarantee: a mover faster than the
robot can flee, or a wrong estimate, can still reach it (a contact on a stopped robot is
counted apart, `struck_while_stopped`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lcnav_core import safety_kernels as sk
from lcnav_core.safety_kernels import filter_kernel

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

# What changed the command (Trace.filter_code).
FILTER_NONE = sk.NONE  # the nominal command went through
FILTER_VEHICLE = sk.VEHICLE  # only the vehicle's limits (box, slew, curvature) changed it
FILTER_ELLIPSE = sk.ELLIPSE  # slowed for an obstacle ellipse
FILTER_SCAN = sk.SCAN  # slowed for a raw scan point the ellipses missed
FILTER_BRAKE = sk.BRAKE  # no safe speed: braking as hard as the vehicle allows
FILTER_MOVER = sk.MOVER  # steered or slowed by the movers' look-ahead
FILTER_ESCAPE = sk.ESCAPE  # held for good (a car at a standstill, a unicycle below zero): it
# moves off along a stopping path that comes no nearer anything
FILTER_NAMES = ("none", "vehicle", "ellipse", "scan", "brake", "mover", "escape")
INTERVENTIONS = (FILTER_ELLIPSE, FILTER_SCAN, FILTER_BRAKE, FILTER_MOVER, FILTER_ESCAPE)


@dataclass(frozen=True)
class FilterLimits:
    """The vehicle and filter constants (from NavigatorParams; see its field comments)."""

    dt_s: float
    radius_m: float
    margin_m: float
    gamma_1_s: float
    w_weight: float
    v_max_m_s: float
    w_max_rad_s: float
    curvature_max_1_m: float  # inf for a unicycle
    accel_max_m_s2: float  # 0: unlimited
    decel_max_m_s2: float  # 0: unlimited
    alpha_max_rad_s2: float  # 0: unlimited
    command_timeout_s: float
    scan_range_m: float
    mover_horizon_s: float = 0.0  # the movers' look-ahead (0: off)
    mover_clearance_m: float = 0.1  # the clearance the look-ahead keeps from a mover
    mover_min_speed_m_s: float = 0.1  # slower obstacles are static (hard barriers)
    mover_speed_error_m_s: float = 0.0  # how far off a mover's velocity may be

    def vector(self) -> FloatArray:
        """The constants in the kernel's order (lcnav_core.safety_kernels)."""
        return np.array([self.dt_s, self.radius_m, self.margin_m, self.gamma_1_s, self.w_weight,
                         self.v_max_m_s, self.w_max_rad_s, self.curvature_max_1_m,
                         self.accel_max_m_s2, self.decel_max_m_s2, self.alpha_max_rad_s2,
                         self.command_timeout_s, self.scan_range_m, self.mover_horizon_s,
                         self.mover_clearance_m, self.mover_min_speed_m_s,
                         self.mover_speed_error_m_s], dtype=np.float64)


@dataclass(frozen=True)
class FilterResult:
    """The filtered command and what the filter did, per robot (B,)."""

    command: FloatArray  # (B, 2) (v_m_s, w_rad_s)
    code: IntArray  # FILTER_*
    h_min_m: FloatArray  # smallest barrier value after the command (inf: nothing near;
    # escape: the least clearance beyond the margin along the stopping path)


def safety_filter(pose: FloatArray, command: FloatArray, previous: FloatArray,
                  ellipses: FloatArray, valid: BoolArray, velocity: FloatArray,
                  lim: FilterLimits, scan_points: FloatArray | None = None,
                  scan_valid: BoolArray | None = None) -> FilterResult:
    """Filter the nominal commands (B, 2) of robots at `pose` (B, 3).

    `previous` (B, 2) is the command applied on the last tick (the vehicle's slew starts
    from it); `ellipses` (B, M, 5) with `valid` (B, M) and `velocity` (B, M, 2) the obstacles
    known to the navigator; `scan_points` (B, K, 2) world-frame hits with `scan_valid`
    (B, K), of which those within `lim.scan_range_m` of the robot enter as point obstacles.
    An ellipse that holds the robot's centre is a wrong estimate (the robot stands in free
    space; truth perception would have ended the run as a collision) and is skipped: the raw
    scan guards the robot then. Pure and per robot: a robot's result does not depend on the
    rest of the batch.
    """
    batch = pose.shape[0]
    if scan_points is None or scan_valid is None:
        scan_points, scan_valid = np.zeros((batch, 0, 2)), np.zeros((batch, 0), dtype=bool)
    if velocity.shape != (*ellipses.shape[:2], 2):
        velocity = np.zeros((*ellipses.shape[:2], 2))
    out = np.empty((batch, 2))
    code = np.empty(batch, dtype=np.int64)
    h_min = np.empty(batch)
    f8, b1 = np.float64, np.bool_
    c = np.ascontiguousarray
    filter_kernel(c(pose, f8), c(command, f8), c(previous, f8), c(ellipses, f8), c(valid, b1),
                  c(velocity, f8), c(scan_points, f8), c(scan_valid, b1), lim.vector(), out,
                  code, h_min)
    return FilterResult(out, code, h_min)
