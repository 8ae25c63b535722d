"""Placing a scenario around a real vehicle, and the navigator's parameters for that vehicle.

MAVLink mode (``lcnav up SCENARIO --vehicle mavlink:URL``): the autopilot owns the motion and
its pose is relative to its EKF origin, wherever that is. The scenario's virtual obstacles and
target are placed RELATIVE to the vehicle: the rigid transform (rotation, then translation)
that maps the scenario's start pose onto the vehicle's pose is applied to everything in the
scenario, so the vehicle sees the same world, from the same viewpoint, as a simulated robot
starting at the scenario's start would.

All poses are ENU ``(x_m, y_m, theta_rad)``; angles counter-clockwise from east.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lcnav_core.errors import LcnavInputError
from lcnav_core.geometry import normalise_ellipse, wrap_angle
from lcnav_core.navigator import NavigatorParams
from lcnav_core.scenario import ObstacleSpec, Scenario
from lcnav_core.world import Motion

FloatArray = NDArray[np.float64]



@dataclass(frozen=True)
class RigidTransform:
    """``p_world = R(rotation_rad) @ p_scenario + offset_m``.

    Attributes:
        rotation_rad: rotation from the scenario frame to the vehicle's frame, rad, (-pi, pi].
        offset_m: translation (x, y) applied after the rotation, m.
    """

    rotation_rad: float
    offset_m: tuple[float, float]

    @property
    def matrix(self) -> FloatArray:
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        return np.array([[c, -s], [s, c]])

    def points(self, xy: FloatArray | Sequence[Sequence[float]]) -> FloatArray:
        """Transform points (..., 2) (positions: rotated and translated)."""
        p = np.asarray(xy, dtype=np.float64)
        out: FloatArray = p @ self.matrix.T + np.asarray(self.offset_m)
        return out

    def vectors(self, v: FloatArray | Sequence[Sequence[float]]) -> FloatArray:
        """Transform vectors (..., 2) (velocities, displacements: rotated only)."""
        out: FloatArray = np.asarray(v, dtype=np.float64) @ self.matrix.T
        return out

    def pose(self, pose: Sequence[float]) -> tuple[float, float, float]:
        """Transform a pose (x_m, y_m, theta_rad)."""
        x, y = self.points(np.asarray(pose[:2]))
        return float(x), float(y), float(wrap_angle(pose[2] + self.rotation_rad))

    def ellipse(self, e: Sequence[float]) -> tuple[float, float, float, float, float]:
        """Transform an ellipse (h, k, A, B, Omega): centre moved, tilt turned by the
        rotation (then wrapped modulo pi as lcnav's ellipses are)."""
        h, k = self.points(np.asarray(e[:2]))
        out = normalise_ellipse(np.array([h, k, e[2], e[3], e[4] + self.rotation_rad]))
        return tuple(float(v) for v in out)  # type: ignore[return-value]


def transform_between(scenario_start: Sequence[float],
                      vehicle_pose: Sequence[float]) -> RigidTransform:
    """The rigid transform mapping the pose ``scenario_start`` exactly onto ``vehicle_pose``."""
    values = [*scenario_start[:3], *vehicle_pose[:3]]
    if len(values) != 6 or not all(math.isfinite(float(v)) for v in values):
        raise LcnavInputError(
            f"placement: poses must be finite (x_m, y_m, theta_rad); got {scenario_start!r} "
            f"and {vehicle_pose!r}")
    rot = float(wrap_angle(float(vehicle_pose[2]) - float(scenario_start[2])))
    c, s = math.cos(rot), math.sin(rot)
    xs, ys = float(scenario_start[0]), float(scenario_start[1])
    offset = (float(vehicle_pose[0]) - (c * xs - s * ys),
              float(vehicle_pose[1]) - (s * xs + c * ys))
    return RigidTransform(rot, offset)


def _motion(m: Motion, tf: RigidTransform) -> Motion:
    if m.kind == "velocity":
        vx, vy = tf.vectors(np.asarray(m.velocity_m_s))
        return dataclasses.replace(m, velocity_m_s=(float(vx), float(vy)))
    if m.kind == "waypoints":
        # Waypoints are offsets of the shape from where it starts: directions, not positions.
        w = tf.vectors(np.asarray(m.waypoints))
        return dataclasses.replace(m, waypoints=tuple((float(x), float(y)) for x, y in w))
    return m


def _obstacle(o: ObstacleSpec, tf: RigidTransform) -> ObstacleSpec:
    verts = tuple((float(x), float(y)) for x, y in tf.points(np.asarray(o.vertices))) \
        if o.vertices else ()
    return dataclasses.replace(o, ellipse=tf.ellipse(o.ellipse), vertices=verts,
                               motion=_motion(o.motion, tf))


def place_scenario(scenario: Scenario, vehicle_pose: Sequence[float]) -> Scenario:
    """The scenario moved rigidly so that its start pose is ``vehicle_pose``.

    Every obstacle (ellipse and circle centres and tilts, polygon and rectangle vertices and
    their enclosing ellipses, constant velocities and waypoint offsets) and the target are
    transformed; the target radius, shapes' sizes, robot, sensor and navigator are unchanged.
    The arena (axis-aligned, for drawing) becomes the bounding box of the turned arena.
    """
    tf = transform_between(scenario.start, vehicle_pose)
    tx, ty = tf.points(np.asarray(scenario.target[:2]))
    x0, y0, x1, y1 = scenario.arena
    corners = tf.points(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    return dataclasses.replace(
        scenario,
        start=tf.pose(scenario.start),
        target=(float(tx), float(ty), scenario.target[2]),
        obstacles=tuple(_obstacle(o, tf) for o in scenario.obstacles),
        arena=(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
    )


@dataclass(frozen=True)
class VehicleModel:
    """A vehicle's own limits as its autopilot reports them (MAVLink mode: the bridge's
    ``vehicle_limits`` message; services/convert.py builds this from it).

    Attributes:
        kind: "unicycle" (turns in place) or "ackermann" (|w| <= |v| / r_min_m).
        r_min_m: minimum turning radius, m (ackermann; 0 for a unicycle).
        v_max_m_s: the autopilot's speed ceiling, m/s.
        w_max_rad_s: its turn-rate limit, rad/s.
        lateral_accel_max_m_s2: lateral acceleration limit, m/s^2 (0: none).
        accel_max_m_s2, decel_max_m_s2: speeding up / braking, m/s^2 (0: unlimited).
        alpha_max_rad_s2: turn-rate slew, rad/s^2 (0: unlimited).
        command_timeout_s: how long the vehicle keeps the last command once commands stop, s.
    """

    kind: str
    r_min_m: float
    v_max_m_s: float
    w_max_rad_s: float
    lateral_accel_max_m_s2: float
    accel_max_m_s2: float
    decel_max_m_s2: float
    alpha_max_rad_s2: float
    command_timeout_s: float


def navigator_for_vehicle(params: NavigatorParams, vehicle: VehicleModel) -> NavigatorParams:
    """The navigator's parameters for a real vehicle: its kinematic model, turning radius,
    accelerations and command timeout replace the scenario's; ``v_max`` and ``w_max`` are
    only ever lowered. ``w_max`` is the turn rate the vehicle reaches at the navigator's top
    speed: ``min(scenario, turn-rate limit, lateral accel / v_max, v_max / r_min (ackermann))``:
    the one turn-rate bound must hold at top speed, where the lateral-acceleration limit is
    tightest. ``v_max`` stays within the autopilot's ceiling (it clamps faster speeds, which
    would make the navigator's model of its own commands wrong)."""
    v = min(params.v_max_m_s, vehicle.v_max_m_s)
    w = min(params.w_max_rad_s, vehicle.w_max_rad_s)
    if vehicle.lateral_accel_max_m_s2 > 0:
        w = min(w, vehicle.lateral_accel_max_m_s2 / v)
    ackermann = vehicle.kind == "ackermann"
    if ackermann:
        w = min(w, v / vehicle.r_min_m)
    return dataclasses.replace(
        params, v_max_m_s=v, w_max_rad_s=w,
        vehicle_kind="ackermann" if ackermann else "unicycle",
        r_min_m=vehicle.r_min_m if ackermann else 0.0,
        accel_max_m_s2=vehicle.accel_max_m_s2, decel_max_m_s2=vehicle.decel_max_m_s2,
        alpha_max_rad_s2=vehicle.alpha_max_rad_s2, command_timeout_s=vehicle.command_timeout_s)
