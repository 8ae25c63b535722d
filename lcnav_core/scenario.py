"""Scenarios: the YAML format, its validation, the shipped examples, the random generator.

A scenario file (see `lcnav_core/scenarios/default.yaml`)::

    name: default
    arena: [0, 0, 20, 20]          # x_min, y_min, x_max, y_max (m); for drawing and the generator
    timeout_s: 120
    robot: {x_m: 1, y_m: 1, theta_rad: 0.8, radius_m: 0.3, v_max_m_s: 1.0, w_max_rad_s: 2.0}
    target: {x_m: 19, y_m: 19, radius_m: 0.2}
    sensor: {beams: 64, range_max_m: 4.0, sigma_m: 0.01}
    navigator: {k_p_1_s: 4.0}       # any NavigatorParams field
    obstacles:
      - ellipse: {x_m: 5, y_m: 5, a_m: 1.2, b_m: 0.5, omega_rad: 0.3}
      - circle: {x_m: 9, y_m: 9, radius_m: 0.6}
        motion: {velocity_m_s: [0.1, 0.0]}
      - rectangle: {x_m: 12, y_m: 14, length_m: 3, width_m: 0.4, angle_rad: 0.5}
      - polygon: {vertices: [[14, 4], [17, 4], [17, 4.4], [14.4, 4.4], [14.4, 7], [14, 7]]}
        motion: {waypoints: [[0, 0], [1, 0]], speed_m_s: 0.2}   # offsets of the shape

Every error names the file, the field and the fix; unknown keys get a "did you mean".
Numbers are read as YAML 1.2 (and JSON) read them (`1e-3` is a float), and a scenario must be
physically sensible (`validate_scenario`): sizes within the arena, speeds at most 100 m/s, at
most 4096 beams, a timeout of at most a day, the robot and the target in the arena and clear
of every obstacle.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lcnav_core import scenario_kernels as sk
from lcnav_core.config import from_mapping
from lcnav_core.errors import LcnavInputError
from lcnav_core.geometry import (
    disc_ellipse_overlap,
    ellipse_level,
    enclosing_ellipse,
    normalise_ellipse,
    point_ellipse_distance,
    point_polygon_distance,
    rectangle_vertices,
)
from lcnav_core.navigator import NavigatorParams, influence_ellipses
from lcnav_core.world import Motion, RobotParams, SensorParams

FloatArray = NDArray[np.float64]
SHAPE_KINDS = ("ellipse", "circle", "rectangle", "polygon")


@dataclass(frozen=True)
class ObstacleSpec:
    """One true obstacle. Ellipses and circles carry `ellipse` (5,); rectangles and polygons
    carry `vertices` (counter-clockwise or not) and their surrounding ellipse."""

    id: int
    kind: str
    ellipse: tuple[float, float, float, float, float]  # the shape (ellipse, circle) or its
    # minimum-area enclosing ellipse (rectangle, polygon): what `truth` perception reports
    vertices: tuple[tuple[float, float], ...] = ()
    motion: Motion = field(default_factory=Motion)

    @property
    def is_polygon(self) -> bool:
        return self.kind in ("rectangle", "polygon")


@dataclass(frozen=True)
class Scenario:
    name: str
    start: tuple[float, float, float]  # x_m, y_m, theta_rad
    target: tuple[float, float, float]  # x_m, y_m, radius_m
    obstacles: tuple[ObstacleSpec, ...]
    arena: tuple[float, float, float, float] = (0.0, 0.0, 20.0, 20.0)
    timeout_s: float = 120.0
    robot: RobotParams = field(default_factory=RobotParams)
    sensor: SensorParams = field(default_factory=SensorParams)
    navigator: NavigatorParams = field(default_factory=NavigatorParams)

    def with_navigator(self, **changes: Any) -> Scenario:
        return dataclasses.replace(self, navigator=dataclasses.replace(self.navigator, **changes))


# -- the YAML format ------------------------------------------------------------------------

@dataclass(frozen=True)
class _EllipseIn:
    x_m: float
    y_m: float
    a_m: float
    b_m: float
    omega_rad: float = 0.0


@dataclass(frozen=True)
class _CircleIn:
    x_m: float
    y_m: float
    radius_m: float


@dataclass(frozen=True)
class _RectangleIn:
    x_m: float
    y_m: float
    length_m: float
    width_m: float
    angle_rad: float = 0.0


@dataclass(frozen=True)
class _PolygonIn:
    vertices: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class _MotionIn:
    velocity_m_s: tuple[float, float] | None = None
    waypoints: tuple[tuple[float, float], ...] | None = None
    speed_m_s: float = 0.0


@dataclass(frozen=True)
class _RobotIn:
    x_m: float
    y_m: float
    theta_rad: float = 0.0
    radius_m: float = 0.3
    v_max_m_s: float = 1.0
    w_max_rad_s: float = 2.0
    accel_max_m_s2: float = 0.0
    alpha_max_rad_s2: float = 0.0
    kind: str = "unicycle"
    r_min_m: float = 0.0
    decel_max_m_s2: float = 0.0


@dataclass(frozen=True)
class _TargetIn:
    x_m: float
    y_m: float
    radius_m: float = 0.2


_TOP_KEYS = ("name", "description", "arena", "timeout_s", "robot", "target", "sensor",
             "navigator", "obstacles")
_SHAPE_IN = {"ellipse": _EllipseIn, "circle": _CircleIn, "rectangle": _RectangleIn,
             "polygon": _PolygonIn}


def _required(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, Mapping):
        raise LcnavInputError(f"{where}: expected a mapping, got {data!r}")
    missing = [f.name for f in dataclasses.fields(cls)
               if f.default is dataclasses.MISSING and f.name not in data]
    if missing:
        raise LcnavInputError(f"{where}: missing {', '.join(missing)} (add it to the file)")
    return from_mapping(cls, data, where)


def _motion(data: Any, where: str) -> Motion:
    m = _required(_MotionIn, data, where)
    if m.velocity_m_s is not None and m.waypoints is not None:
        raise LcnavInputError(f"{where}: give either velocity_m_s or waypoints, not both")
    if m.velocity_m_s is not None:
        return Motion(kind="velocity", velocity_m_s=m.velocity_m_s)
    if m.waypoints is not None:
        if len(m.waypoints) < 2 or not m.speed_m_s > 0:
            raise LcnavInputError(
                f"{where}: waypoints needs at least 2 points and a positive speed_m_s")
        return Motion(kind="waypoints", waypoints=m.waypoints, speed_m_s=m.speed_m_s)
    return Motion()


def make_obstacle(oid: int, kind: str, spec: Any, motion: Motion = Motion(),
                  where: str = "obstacle") -> ObstacleSpec:
    """An ObstacleSpec from validated shape parameters (one of the `_*In` dataclasses)."""
    if kind == "ellipse":
        if not (spec.a_m > 0 and spec.b_m > 0):
            raise LcnavInputError(f"{where}: a_m and b_m must be positive")
        e = normalise_ellipse(np.array([spec.x_m, spec.y_m, spec.a_m, spec.b_m, spec.omega_rad]))
        return ObstacleSpec(oid, kind, tuple(map(float, e)), (), motion)  # type: ignore[arg-type]
    if kind == "circle":
        if not spec.radius_m > 0:
            raise LcnavInputError(f"{where}: radius_m must be positive")
        r = spec.radius_m
        return ObstacleSpec(oid, kind, (spec.x_m, spec.y_m, r, r, 0.0), (), motion)
    if kind == "rectangle":
        if not (spec.length_m > 0 and spec.width_m > 0):
            raise LcnavInputError(f"{where}: length_m and width_m must be positive")
        with np.errstate(over="ignore", invalid="ignore"):
            verts = rectangle_vertices(spec.x_m, spec.y_m, spec.length_m, spec.width_m,
                                       spec.angle_rad)
    else:
        verts = np.asarray(spec.vertices, dtype=np.float64)
        if verts.shape[0] < 3:
            raise LcnavInputError(f"{where}: a polygon needs at least 3 vertices")
        with np.errstate(over="ignore", invalid="ignore"):
            area = 0.5 * abs(float(np.sum(verts[:, 0] * np.roll(verts[:, 1], -1)
                                          - np.roll(verts[:, 0], -1) * verts[:, 1])))
        if not area > 1e-9:  # NaN (overflow) fails too
            raise LcnavInputError(f"{where}: the polygon's vertices enclose no area")
    try:
        with np.errstate(all="ignore"):  # huge or degenerate coordinates: refused just below
            e = enclosing_ellipse(verts)
    except np.linalg.LinAlgError:
        e = np.full(5, np.nan)
    if not (np.all(np.isfinite(verts)) and np.all(np.isfinite(e)) and e[2] >= e[3] > 0):
        raise LcnavInputError(f"{where}: coordinates or sizes too large (or degenerate) for an "
                              "enclosing ellipse; use metres of a sensible magnitude")
    vt = tuple((float(x), float(y)) for x, y in verts)
    return ObstacleSpec(oid, kind, tuple(map(float, e)), vt, motion)  # type: ignore[arg-type]


def _finite_number(v: Any) -> bool:
    """A real number that converts to a finite float (not a bool, NaN, inf or a huge int)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def scenario_from_mapping(data: Any, source: str = "scenario") -> Scenario:
    """Validate a parsed YAML mapping into a Scenario (errors name `source` and the field)."""
    if not isinstance(data, Mapping):
        raise LcnavInputError(f"{source}: the file must hold a mapping of keys (name, robot, ...)")
    for key in data:
        if key not in _TOP_KEYS:
            import difflib

            close = difflib.get_close_matches(str(key), _TOP_KEYS, n=1)
            hint = (f" (did you mean '{close[0]}'?)" if close
                    else f" (known: {', '.join(_TOP_KEYS)})")
            raise LcnavInputError(f"{source}: unknown key '{key}'{hint}")
    for key in ("robot", "target"):
        if key not in data:
            raise LcnavInputError(
                f"{source}: missing '{key}' section (add {key}: {{x_m: .., y_m: ..}})")
    robot_in = _required(_RobotIn, data["robot"], f"{source}: robot")
    target_in = _required(_TargetIn, data["target"], f"{source}: target")
    if not target_in.radius_m > 0:
        raise LcnavInputError(f"{source}: target.radius_m must be positive")
    robot = from_mapping(RobotParams, {k: v for k, v in dataclasses.asdict(robot_in).items()
                                       if k not in ("x_m", "y_m", "theta_rad")}, f"{source}: robot")
    sensor = from_mapping(SensorParams, data.get("sensor"), f"{source}: sensor")
    if not isinstance(data.get("navigator") or {}, Mapping):
        raise LcnavInputError(f"{source}: navigator must be a mapping of NavigatorParams fields")
    nav_data = dict(data.get("navigator") or {})
    nav_data.setdefault("robot_radius_m", robot.radius_m)
    nav_data.setdefault("v_max_m_s", robot.v_max_m_s)
    nav_data.setdefault("w_max_rad_s", robot.w_max_rad_s)
    for key, value in vehicle_navigator_fields(robot).items():
        nav_data.setdefault(key, value)
    navigator = from_mapping(NavigatorParams, nav_data, f"{source}: navigator")
    arena = data.get("arena", (0.0, 0.0, 20.0, 20.0))
    if (not isinstance(arena, Sequence) or len(arena) != 4
            or not all(_finite_number(v) for v in arena)
            or not (arena[2] > arena[0] and arena[3] > arena[1])):
        raise LcnavInputError(
            f"{source}: arena must be [x_min, y_min, x_max, y_max] with max > min")
    timeout = data.get("timeout_s", 120.0)
    if (isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not timeout > 0
            or (isinstance(timeout, int) and not _finite_number(timeout))):
        raise LcnavInputError(f"{source}: timeout_s must be a positive number of seconds")
    raw_obstacles = data.get("obstacles") or []
    if not isinstance(raw_obstacles, Sequence) or isinstance(raw_obstacles, str):
        raise LcnavInputError(f"{source}: obstacles must be a list")
    if len(raw_obstacles) > MAX_OBSTACLES:
        raise LcnavInputError(f"{source}: obstacles has {len(raw_obstacles)} entries; at most "
                              f"{MAX_OBSTACLES} are allowed (split the scene, or merge shapes)")
    obstacles = []
    used_ids: set[int] = set()
    for i, item in enumerate(raw_obstacles):
        where = f"{source}: obstacles[{i}]"
        if not isinstance(item, Mapping):
            raise LcnavInputError(f"{where}: expected a mapping such as {{circle: {{...}}}}")
        kinds = [k for k in item if k in SHAPE_KINDS]
        extra = [k for k in item if k not in (*SHAPE_KINDS, "motion", "id")]
        if extra or len(kinds) != 1:
            raise LcnavInputError(
                f"{where}: give exactly one shape ({', '.join(SHAPE_KINDS)}) plus optional "
                f"motion and id; got keys {', '.join(map(str, item))}")
        kind = kinds[0]
        oid = item.get("id", i)
        if isinstance(oid, bool) or not isinstance(oid, int) or oid < 0 or oid in used_ids:
            raise LcnavInputError(f"{where}: id must be a unique non-negative integer")
        used_ids.add(oid)
        # Counted before the points are converted and fitted (the enclosing ellipse is
        # iterative): a list of a million vertices is refused at once, not after minutes.
        _check_point_count(item[kind], "vertices", f"{where}.{kind}")
        _check_point_count(item.get("motion"), "waypoints", f"{where}.motion")
        spec = _required(_SHAPE_IN[kind], item[kind], f"{where}.{kind}")
        motion = _motion(item["motion"], f"{where}.motion") if "motion" in item else Motion()
        obstacles.append(make_obstacle(oid, kind, spec, motion, f"{where}.{kind}"))
    return validate_scenario(Scenario(
        name=str(data.get("name", Path(source).stem)),
        start=(robot_in.x_m, robot_in.y_m, robot_in.theta_rad),
        target=(target_in.x_m, target_in.y_m, target_in.radius_m),
        obstacles=tuple(obstacles), arena=tuple(float(v) for v in arena),  # type: ignore[arg-type]
        timeout_s=float(timeout), robot=robot, sensor=sensor, navigator=navigator), source)


# -- physical ranges and placement ----------------------------------------------------------
# Bounds a real ground robot and its scene never come near, so that nothing absurd (a circle
# at 1e300 m, v_max 1e30 m/s, 1e8 beams, a timeout of 30 years) runs silently into NaN, a
# MemoryError or a run that never ends.

MAX_SPEED_M_S = 100.0  # every linear speed (robot, navigator, obstacle motion)
MAX_TURN_RATE_RAD_S = 100.0  # every angular speed
MAX_ACCEL = 1000.0  # m/s^2 and rad/s^2 (about 100 g)
MAX_RATE_1_S = 1000.0  # gains in 1/s (k_p_1_s, filter_gamma_1_s)
MAX_FACTOR = 1000.0  # dimensionless parameters (mu, safety_p, filter_w_weight, ...)
MAX_BEAMS = 4096
MAX_TIMEOUT_S = 86_400.0  # one day
DT_RANGE_S = (1e-3, 1.0)  # the control period
MAX_TICKS = 2_000_000  # timeout_s / dt_s: a day at the default 20 Hz fits
MAX_ARENA_SIDE_M = 10_000.0
MAX_COORDINATE_M = 1e6  # |x|, |y| of the arena's corners
MIN_SIZE_M = 1e-3  # robot and target radius, obstacle thickness
MIN_LENGTH_LIMIT_M = 100.0  # a parameter in metres (sensor range, margins) may exceed a small
# arena's diagonal up to this: a 4 m lidar in a 2 m x 2 m box is not absurd
MIN_MAGNITUDE = 1e-9  # a parameter is 0 or at least this: a denormal margin_m (5e-324) made
# 0/0 in the safety mode
MAX_OBSTACLES = 1000
MAX_POINTS = 1000  # polygon vertices, motion waypoints


def _check_point_count(section: Any, key: str, where: str) -> None:
    if isinstance(section, Mapping):
        points = section.get(key)
        if isinstance(points, Sequence) and len(points) > MAX_POINTS:
            raise LcnavInputError(f"{where}.{key}: {len(points)} points; at most {MAX_POINTS} "
                                  "are allowed (simplify the shape or the path)")


def _unit_limit(name: str, length_m: float) -> tuple[float, str]:
    """The largest sensible |value| of a parameter, from the unit its name carries."""
    if name.endswith(("_m_s2", "_rad_s2")):
        return MAX_ACCEL, "an acceleration"
    if name.endswith("_m_s"):
        return MAX_SPEED_M_S, "a speed in m/s"
    if name.endswith("_rad_s"):
        return MAX_TURN_RATE_RAD_S, "a turn rate in rad/s"
    if name.endswith("_1_s"):
        return MAX_RATE_1_S, "a rate in 1/s"
    if name.endswith("_s"):
        return MAX_TIMEOUT_S, "a duration in seconds (at most a day)"
    if name.endswith("_m"):
        return length_m, "a length in metres within the arena's diagonal (or 100 m)"
    if name.endswith("_rad"):
        return 2 * math.pi, "an angle in radians"
    return MAX_FACTOR, "a factor"


def _check_ranges(params: Any, section: str, source: str, diagonal_m: float) -> None:
    """Every number of a parameter dataclass finite and within the bound of its unit."""
    length_m = max(diagonal_m, MIN_LENGTH_LIMIT_M)
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        limit, what = ((MAX_BEAMS, "a number of beams") if f.name == "beams"
                       else _unit_limit(f.name, length_m))
        # abs() of an int is exact (math.isfinite(10**400) would overflow)
        if not ((isinstance(value, int) or math.isfinite(value)) and abs(value) <= limit):
            raise LcnavInputError(
                f"{source}: {section}.{f.name} is {_show(value)}; it is {what}, so at most "
                f"{limit:g} (give a value in [0, {limit:g}])")
        if 0 < abs(value) < MIN_MAGNITUDE:
            raise LcnavInputError(
                f"{source}: {section}.{f.name} is {_show(value)}, below any physical precision; "
                f"give 0 or a value of at least {MIN_MAGNITUDE:g}")


def _show(value: float) -> str:
    """A number for a message: an integer of hundreds of digits cannot even be printed."""
    if isinstance(value, int):
        return str(value) if value.bit_length() <= 64 else "a huge integer"
    return f"{value:g}"


def _obstacle_distance(o: ObstacleSpec, point: FloatArray) -> float:
    """Signed distance from a point to the true shape of an obstacle (negative inside)."""
    if o.is_polygon:
        return float(point_polygon_distance(point, np.asarray(o.vertices)))
    return float(point_ellipse_distance(point, np.asarray(o.ellipse)))


def _inside_shape(o: ObstacleSpec, point: FloatArray) -> bool:
    """On or inside the true shape (the ellipse level is exact where the distance iterates)."""
    if o.is_polygon:
        return _obstacle_distance(o, point) <= 0.0
    return bool(ellipse_level(point, np.asarray(o.ellipse)) <= 1.0)


def validate_scenario(s: Scenario, source: str = "scenario") -> Scenario:
    """`s` if it is physically sensible, else `LcnavInputError` naming `source`, the field
    and the fix. The rules (README "Scenarios"): every number finite; the arena at most
    10 km a side; the robot's, the target's and the obstacles' sizes between 1 mm and the
    arena's diagonal, other lengths (sensor range, margins) at most the diagonal or 100 m;
    speeds <= 100 m/s, turn rates <= 100 rad/s, accelerations <= 1000; at most 4096 beams;
    0 < timeout_s <= 86400 and at most 2e6 ticks; dt_s in [0.001, 1] s; the robot's and the
    target's centres in the arena; the robot disc clear of every obstacle (not touching) and
    the target's centre outside every obstacle; every obstacle reaching into the arena."""
    x0, y0, x1, y1 = s.arena
    if not all(math.isfinite(v) and abs(v) <= MAX_COORDINATE_M for v in s.arena):
        raise LcnavInputError(f"{source}: arena {list(s.arena)} is beyond +-{MAX_COORDINATE_M:g}"
                              " m; give the arena in local metres")
    if not (0 < x1 - x0 <= MAX_ARENA_SIDE_M and 0 < y1 - y0 <= MAX_ARENA_SIDE_M):
        raise LcnavInputError(f"{source}: arena {list(s.arena)} must have sides of at most "
                              f"{MAX_ARENA_SIDE_M:g} m with max > min")
    diagonal = math.hypot(x1 - x0, y1 - y0)
    if not (math.isfinite(s.timeout_s) and 0 < s.timeout_s <= MAX_TIMEOUT_S):
        raise LcnavInputError(f"{source}: timeout_s is {s.timeout_s:g}; give a positive number "
                              f"of seconds, at most {MAX_TIMEOUT_S:g} (a day)")
    _check_ranges(s.robot, "robot", source, diagonal)
    _check_ranges(s.sensor, "sensor", source, diagonal)
    _check_ranges(s.navigator, "navigator", source, diagonal)
    dt = s.navigator.dt_s
    if not DT_RANGE_S[0] <= dt <= DT_RANGE_S[1]:
        raise LcnavInputError(f"{source}: navigator.dt_s is {dt:g}; the control period must be "
                              f"in [{DT_RANGE_S[0]:g}, {DT_RANGE_S[1]:g}] s")
    if s.timeout_s / dt > MAX_TICKS:
        raise LcnavInputError(
            f"{source}: timeout_s / navigator.dt_s is {s.timeout_s / dt:.3g} ticks; at most "
            f"{MAX_TICKS:g} (shorten timeout_s or lengthen dt_s)")
    for name, value in (("robot.radius_m", s.robot.radius_m), ("target.radius_m", s.target[2])):
        if not MIN_SIZE_M <= value <= diagonal:
            raise LcnavInputError(f"{source}: {name} is {value:g}; give a radius in "
                                  f"[{MIN_SIZE_M:g}, {diagonal:.4g}] m (the arena's diagonal)")
    for name, (x, y) in (("robot", s.start[:2]), ("target", s.target[:2])):
        if not (math.isfinite(x) and math.isfinite(y) and x0 <= x <= x1 and y0 <= y <= y1):
            raise LcnavInputError(
                f"{source}: {name} (x_m, y_m) = ({x:g}, {y:g}) is outside the arena "
                f"{list(s.arena)}; move the {name} inside or enlarge the arena")
    if not all(math.isfinite(v) for v in s.start):
        raise LcnavInputError(f"{source}: robot.theta_rad must be a finite angle in radians")
    start, target = np.asarray(s.start[:2]), np.asarray(s.target[:2])
    for i, o in enumerate(s.obstacles):
        where = f"{source}: obstacles[{i}].{o.kind}"
        h, k, a, b, _ = o.ellipse
        if not (math.isfinite(h) and math.isfinite(k) and b >= 0.5 * MIN_SIZE_M
                and a <= diagonal):
            raise LcnavInputError(
                f"{where}: its ellipse's semi-axes are {a:.4g} x {b:.4g} m; an obstacle must be "
                f"at least {MIN_SIZE_M:g} m thick and at most the arena's diagonal "
                f"({diagonal:.4g} m) long")
        gap = math.hypot(max(x0 - h, 0.0, h - x1), max(y0 - k, 0.0, k - y1))
        if gap > a:
            raise LcnavInputError(
                f"{where}: centred at ({h:.6g}, {k:.6g}), it lies outside the arena "
                f"{list(s.arena)}; move it into the arena or enlarge the arena")
        _check_motion(o.motion, f"{source}: obstacles[{i}].motion", diagonal)
        clearance = _obstacle_distance(o, start) - s.robot.radius_m
        if not clearance > 0.0:
            raise LcnavInputError(
                f"{source}: robot at ({s.start[0]:g}, {s.start[1]:g}) with radius_m "
                f"{s.robot.radius_m:g} overlaps or touches obstacles[{i}] ({o.kind}, clearance "
                f"{clearance:.3g} m); move the robot or the obstacle apart")
        if _inside_shape(o, target):
            raise LcnavInputError(
                f"{source}: target at ({s.target[0]:g}, {s.target[1]:g}) is inside "
                f"obstacles[{i}] ({o.kind}) and could never be reached; move the target out")
    return s


def _check_motion(m: Motion, where: str, diagonal_m: float) -> None:
    speed = (math.hypot(*m.velocity_m_s) if m.kind == "velocity"
             else m.speed_m_s if m.kind == "waypoints" else 0.0)
    if not (math.isfinite(speed) and speed <= MAX_SPEED_M_S):
        field_name = "velocity_m_s" if m.kind == "velocity" else "speed_m_s"
        raise LcnavInputError(f"{where}.{field_name}: speed {speed:g} m/s; at most "
                              f"{MAX_SPEED_M_S:g} m/s")
    for j, (dx, dy) in enumerate(m.waypoints):
        if not (math.isfinite(dx) and math.isfinite(dy) and math.hypot(dx, dy) <= diagonal_m):
            raise LcnavInputError(
                f"{where}.waypoints[{j}]: offset ({dx:g}, {dy:g}) m is farther than the arena's "
                f"diagonal {diagonal_m:.4g} m; give offsets of the shape within the arena")


def vehicle_navigator_fields(robot: RobotParams) -> dict[str, Any]:
    """The NavigatorParams fields that describe the vehicle, from the scenario's robot: the
    navigator plans within the limits the plant applies."""
    return {"vehicle_kind": robot.kind, "r_min_m": robot.r_min_m,
            "accel_max_m_s2": robot.accel_max_m_s2, "decel_max_m_s2": robot.decel_max_m_s2,
            "alpha_max_rad_s2": robot.alpha_max_rad_s2}


def robot_for(navigator: NavigatorParams) -> RobotParams:
    """The robot (plant) matching a navigator's vehicle fields (for generated scenarios)."""
    return RobotParams(radius_m=navigator.robot_radius_m, v_max_m_s=navigator.v_max_m_s,
                       w_max_rad_s=navigator.w_max_rad_s, kind=navigator.vehicle_kind,
                       r_min_m=navigator.r_min_m, accel_max_m_s2=navigator.accel_max_m_s2,
                       decel_max_m_s2=navigator.decel_max_m_s2,
                       alpha_max_rad_s2=navigator.alpha_max_rad_s2)


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped in `lcnav_core/scenarios/`."""
    folder = resources.files("lcnav_core") / "scenarios"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


MAX_FILE_BYTES = 16 * 1024 * 1024


@functools.cache
def _yaml12_loader() -> Any:
    """PyYAML's safe loader with the YAML 1.2 core schema's scalars, as JSON reads them too.

    PyYAML implements YAML 1.1, where `1e-3` and `1e300` are strings (a float needs a dot and
    a signed exponent), `010` is octal, `1:30` is 90 and `yes` is true. Here numbers are
    `[-+]?[0-9]+`, `0o17`, `0x1F` and `[-+]?(.5|1|1.5)([eE][-+]?[0-9]+)?`, `.inf`, `.nan`;
    booleans only true/false; null ~, null or nothing. Anything else stays a string (and the
    field that wanted a number says so)."""
    import re

    import yaml

    class Yaml12Loader(yaml.SafeLoader):
        pass

    Yaml12Loader.yaml_implicit_resolvers = {
        k: [(tag, rx) for tag, rx in v if tag == "tag:yaml.org,2002:merge"]
        for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
    resolvers = (  # in order: an int is tried before a float (both patterns match "1")
        ("bool", r"true|True|TRUE|false|False|FALSE", "tTfF"),
        ("int", r"[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+", "-+0123456789"),
        ("float", r"[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
                  r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN)", "-+0123456789."),
        ("null", r"~|null|Null|NULL|", ["~", "n", "N", ""]),
    )
    for tag, pattern, first in resolvers:
        Yaml12Loader.add_implicit_resolver(f"tag:yaml.org,2002:{tag}",
                                           re.compile(f"^(?:{pattern})$"), list(first))

    def scalar(kind: str, convert: Any) -> Any:
        def construct(loader: Any, node: Any) -> Any:
            text = str(loader.construct_scalar(node))
            try:
                return convert(text)
            except (ValueError, OverflowError) as exc:  # an explicit !!int "x", 5000 digits
                raise yaml.constructor.ConstructorError(
                    None, None, f"{text[:40]!r} is not {kind} ({exc})", node.start_mark) from None
        return construct

    def to_int(text: str) -> int:
        base = {"0o": 8, "0x": 16}.get(text[:2].lower(), 10)
        return int(text[2:] if base != 10 else text, base)

    def to_float(text: str) -> float:
        low = text.lower()
        if low.lstrip("+-") == ".inf":
            return -math.inf if low.startswith("-") else math.inf
        return math.nan if low == ".nan" else float(text)

    def to_bool(text: str) -> bool:
        if text.lower() not in ("true", "false"):
            raise ValueError("only true or false")
        return text.lower() == "true"

    Yaml12Loader.add_constructor("tag:yaml.org,2002:int", scalar("an integer", to_int))
    Yaml12Loader.add_constructor("tag:yaml.org,2002:float", scalar("a number", to_float))
    Yaml12Loader.add_constructor("tag:yaml.org,2002:bool", scalar("a boolean", to_bool))

    def no_timestamp(text: str) -> None:  # not in YAML 1.2's core schema, nor in a scenario
        raise ValueError("a scenario holds no dates")

    Yaml12Loader.add_constructor("tag:yaml.org,2002:timestamp", scalar("a value", no_timestamp))
    return Yaml12Loader


def parse_scenario_text(text: str, source: str) -> Any:
    """The mapping in a scenario file's text (YAML 1.2 or JSON); errors name `source`."""
    import yaml

    try:
        return yaml.load(text, Loader=_yaml12_loader())  # a SafeLoader subclass: no objects
    except yaml.YAMLError as exc:
        raise LcnavInputError(f"{source}: not valid YAML ({exc})") from exc
    except RecursionError:
        raise LcnavInputError(f"{source}: YAML nested too deeply to read") from None


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A scenario from a YAML (or JSON) file, or by the name of a shipped one (`default`)."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml", ".json") or path.exists():
        if not path.is_file():
            raise LcnavInputError(f"scenario file {path} does not exist (check the path, or give "
                                  f"a shipped name: {', '.join(shipped_scenarios())})")
        if path.stat().st_size > MAX_FILE_BYTES:
            raise LcnavInputError(f"{path}: {path.stat().st_size} bytes; a scenario file is at "
                                  f"most {MAX_FILE_BYTES} bytes (is this the right file?)")
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            raise LcnavInputError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}); "
                                  "save the scenario as UTF-8 YAML") from None
        source = str(path)
    else:
        resource = resources.files("lcnav_core") / "scenarios" / f"{name_or_path}.yaml"
        if not resource.is_file():
            raise LcnavInputError(f"no scenario named '{name_or_path}': give a YAML file or one of "
                                  f"{', '.join(shipped_scenarios())}")
        text = resource.read_text(encoding="utf-8")
        source = f"{name_or_path}.yaml"
    return scenario_from_mapping(parse_scenario_text(text, source), source)


def scenario_to_mapping(s: Scenario) -> dict[str, Any]:
    """The YAML-ready mapping of a scenario (inverse of `scenario_from_mapping`)."""
    def shape(o: ObstacleSpec) -> dict[str, Any]:
        h, k, a, b, om = o.ellipse
        if o.kind == "ellipse":
            body: dict[str, Any] = {"ellipse": {"x_m": h, "y_m": k, "a_m": a, "b_m": b,
                                                "omega_rad": om}}
        elif o.kind == "circle":
            body = {"circle": {"x_m": h, "y_m": k, "radius_m": a}}
        else:
            body = {"polygon": {"vertices": [list(v) for v in o.vertices]}}
        body["id"] = o.id
        if o.motion.kind == "velocity":
            body["motion"] = {"velocity_m_s": list(o.motion.velocity_m_s)}
        elif o.motion.kind == "waypoints":
            body["motion"] = {"waypoints": [list(w) for w in o.motion.waypoints],
                              "speed_m_s": o.motion.speed_m_s}
        return body

    robot = dataclasses.asdict(s.robot)
    robot.update(x_m=s.start[0], y_m=s.start[1], theta_rad=s.start[2])
    return {
        "name": s.name, "arena": list(s.arena), "timeout_s": s.timeout_s, "robot": robot,
        "target": {"x_m": s.target[0], "y_m": s.target[1], "radius_m": s.target[2]},
        "sensor": dataclasses.asdict(s.sensor), "navigator": dataclasses.asdict(s.navigator),
        "obstacles": [shape(o) for o in s.obstacles],
    }


def crowd_placement(s: Scenario, n: int) -> tuple[list[tuple[float, float, float]],
                                                   list[tuple[float, float, float]]]:
    """Starts and targets of n robots sharing one world: the scenario's own for n = 1, else on
    a circle of radius 0.4 x the arena's smaller side around its centre, each robot heading
    for the antipodal point (the classic crossing test: every path meets in the middle)."""
    if n == 1:
        return [s.start], [s.target]
    x0, y0, x1, y1 = s.arena
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    radius = 0.4 * min(x1 - x0, y1 - y0)
    starts, targets = [], []
    for j in range(n):
        phi = math.pi / 4 + 2 * math.pi * j / n + math.pi
        sx, sy = cx + radius * math.cos(phi), cy + radius * math.sin(phi)
        starts.append((sx, sy, math.atan2(cy - sy, cx - sx)))
        targets.append((2 * cx - sx, 2 * cy - sy, s.target[2]))
    return starts, targets


# -- the random generator of SPEC §4 -------------------------------------------------------

@dataclass(frozen=True)
class GeneratorParams:
    """Random scenarios (SPEC §4 defaults)."""

    arena_m: float = 20.0  # square arena side
    obstacles: int = 10
    a_range_m: tuple[float, float] = (0.4, 1.5)
    b_min_m: float = 0.2
    corner_offset_m: float = 1.5  # start/target this far in from their corners
    jitter_m: float = 1.0  # uniform jitter of start and target in each axis
    kinds: tuple[str, ...] = ("ellipse",)  # shapes drawn in turn: ellipse, circle, rectangle,
    # polygon (an L-shaped wall), wall (a long thin rectangle)
    max_attempts: int = 10_000

    def __post_init__(self) -> None:
        for kind in self.kinds:
            if kind not in (*SHAPE_KINDS, "wall"):
                raise LcnavInputError(f"generator.kinds: unknown shape '{kind}'")
        if not 0 < self.b_min_m <= self.a_range_m[0] <= self.a_range_m[1]:
            raise LcnavInputError("generator: need 0 < b_min_m <= a_range_m[0] <= a_range_m[1]")


SAMPLES = 48  # boundary samples of an ellipse-like shape in the overlap test
# cos and sin of their angle grid, computed once (the same numbers every call computed)
SAMPLE_COS = np.cos(np.linspace(0, 2 * np.pi, SAMPLES, endpoint=False))
SAMPLE_SIN = np.sin(np.linspace(0, 2 * np.pi, SAMPLES, endpoint=False))


def _boundary_samples(o: ObstacleSpec, n: int = SAMPLES) -> FloatArray:
    if o.is_polygon:
        v = np.asarray(o.vertices)
        t = np.linspace(0, 1, 8, endpoint=False)
        edges = np.roll(v, -1, axis=0) - v
        return np.asarray((v[:, None, :] + t[None, :, None] * edges[:, None, :]).reshape(-1, 2),
                          dtype=np.float64)
    h, k, a, b, om = o.ellipse
    if n == SAMPLES:
        cos_t, sin_t = SAMPLE_COS, SAMPLE_SIN
    else:
        t = np.linspace(0, 2 * np.pi, n, endpoint=False)
        cos_t, sin_t = np.cos(t), np.sin(t)
    c, s = math.cos(om), math.sin(om)
    x, y = a * cos_t, b * sin_t
    return np.stack([h + c * x - s * y, k + s * x + c * y], axis=-1)


def _inside(points: FloatArray, o: ObstacleSpec) -> bool:
    if o.is_polygon:
        return bool(np.any(point_polygon_distance(points, np.asarray(o.vertices)) <= 0))
    return bool(np.any(ellipse_level(points, np.asarray(o.ellipse)) <= 1.0))


def shapes_overlap(o1: ObstacleSpec, o2: ObstacleSpec) -> bool:
    """Conservative overlap test on dense boundary samples (for scenario generation)."""
    return _inside(_boundary_samples(o1), o2) or _inside(_boundary_samples(o2), o1)


def _overlaps_any(o: ObstacleSpec, mine: FloatArray, placed: list[ObstacleSpec],
                  placed_samples: list[FloatArray]) -> bool:
    """`shapes_overlap(o, p)` for any placed p: the ellipse pairs in one numpy call (the
    generator's hot path), polygons one by one."""
    ell = [i for i, p in enumerate(placed) if not p.is_polygon]
    if ell and not o.is_polygon:
        others = np.array([placed[i].ellipse for i in ell])
        theirs = np.stack([placed_samples[i] for i in ell])
        if sk.overlaps(mine, np.asarray(o.ellipse, dtype=np.float64), others, theirs):
            return True
        rest = [i for i, p in enumerate(placed) if p.is_polygon]
    else:
        rest = list(range(len(placed)))
    return any(_inside(mine, placed[i]) or _inside(placed_samples[i], o) for i in rest)


def _ellipse_numbers(rng: np.random.Generator, gen: GeneratorParams,
                     ) -> tuple[float, float, float, float, float]:
    """The draws of one random ellipse: centre, semi-axes, tilt (x_m, y_m, a_m, b_m,
    omega_rad), before normalising."""
    x, y = rng.uniform(0, gen.arena_m, size=2)
    a = rng.uniform(*gen.a_range_m)
    tilt = rng.uniform(-math.pi / 2, math.pi / 2)
    return x, y, a, rng.uniform(gen.b_min_m, a), tilt


def _normalised(x: float, y: float, a: float, b: float, om: float) -> list[float]:
    """geometry.normalise_ellipse of one ellipse, in scalars (the same operations: a swap
    where b > a, Omega into [-pi/2, pi/2) by the floor modulo numpy's np.mod also is)."""
    swap = b > a
    omega = om + (0.5 * math.pi if swap else 0.0)
    return [x, y, b if swap else a, a if swap else b,
            (omega + 0.5 * math.pi) % math.pi - 0.5 * math.pi]


def _draw_shape(kind: str, oid: int, rng: np.random.Generator,
                gen: GeneratorParams) -> ObstacleSpec:
    if kind == "ellipse":
        return make_obstacle(oid, kind, _EllipseIn(*_ellipse_numbers(rng, gen)))
    x, y = rng.uniform(0, gen.arena_m, size=2)
    a = rng.uniform(*gen.a_range_m)
    tilt = rng.uniform(-math.pi / 2, math.pi / 2)
    if kind == "circle":
        return make_obstacle(oid, kind, _CircleIn(x, y, a))
    if kind == "rectangle":
        return make_obstacle(oid, kind, _RectangleIn(x, y, 2 * a, 2 * rng.uniform(gen.b_min_m, a),
                                                     tilt))
    if kind == "wall":
        return make_obstacle(oid, "rectangle", _RectangleIn(x, y, rng.uniform(3.0, 6.0), 0.3, tilt))
    # An L-shaped wall: two 0.3 m thick arms of 1.5-3 m.
    l1, l2, t = rng.uniform(1.5, 3.0), rng.uniform(1.5, 3.0), 0.3
    local = np.array([[0, 0], [l1, 0], [l1, t], [t, t], [t, l2], [0, l2]])
    c, s = math.cos(tilt), math.sin(tilt)
    verts = np.stack([x + c * local[:, 0] - s * local[:, 1],
                      y + s * local[:, 0] + c * local[:, 1]], -1)
    return make_obstacle(oid, "polygon", _PolygonIn(tuple(map(tuple, verts))))


def random_scenario(rng: np.random.Generator, gen: GeneratorParams = GeneratorParams(),
                    navigator: NavigatorParams = NavigatorParams(), name: str = "random",
                    ) -> Scenario:
    """SPEC §4's random scenario: start and target in opposite corners with jitter, a random
    start heading, `gen.obstacles` shapes that do not overlap each other and whose ellipse of
    influence (of the surrounding ellipse) contains neither the start nor the target."""
    side = gen.arena_m
    off = gen.corner_offset_m
    start_xy = np.array([off, off]) + rng.uniform(-gen.jitter_m, gen.jitter_m, 2)
    target_xy = np.array([side - off, side - off]) + rng.uniform(-gen.jitter_m, gen.jitter_m, 2)
    heading = rng.uniform(-math.pi, math.pi)
    ends = np.stack([start_xy, target_xy])
    obstacles: list[ObstacleSpec] = []
    samples: list[FloatArray] = []  # boundary samples of each placed obstacle
    # The ellipse-like shapes placed, as arrays for the compiled test (scenario_kernels),
    # and which placed shapes are polygons (tested by the numpy path).
    ell_e, ell_s = np.empty((gen.obstacles, 5)), np.empty((gen.obstacles, SAMPLES, 2))
    n_ell = 0
    polygons: list[int] = []  # indices of the placed polygons
    influence = float(navigator.influence_m)
    attempts = 0
    while len(obstacles) < gen.obstacles:
        attempts += 1
        if attempts > gen.max_attempts:
            raise LcnavInputError(
                f"generator: could not place {gen.obstacles} obstacles in {gen.max_attempts} "
                "attempts; use fewer or smaller obstacles, or a larger arena")
        oid = len(obstacles)
        kind = gen.kinds[oid % len(gen.kinds)]
        if kind == "ellipse":  # the hot path: the ObstacleSpec only once placed
            e, o = np.array(_normalised(*_ellipse_numbers(rng, gen))), None
        else:
            o = _draw_shape(kind, oid, rng, gen)
            e = np.asarray(o.ellipse, dtype=np.float64)
        if o is None or not o.is_polygon:
            mine = np.empty((SAMPLES, 2))
            if not sk.placement_ok(e, influence, ends, ell_e[:n_ell], ell_s[:n_ell],
                                   SAMPLE_COS, SAMPLE_SIN, mine):
                continue
            if o is None:  # make_obstacle's, without its numpy normalisation again
                o = ObstacleSpec(oid, kind, tuple(map(float, e)))  # type: ignore[arg-type]
            if any(_inside(mine, obstacles[i]) or _inside(samples[i], o) for i in polygons):
                continue
            ell_e[n_ell], ell_s[n_ell] = e, mine
            n_ell += 1
        else:
            ei = influence_ellipses(e, navigator)
            if np.any(ellipse_level(ends, ei) <= 1.0):
                continue
            if np.any(disc_ellipse_overlap(ends, navigator.influence_m, e)):
                continue
            mine = _boundary_samples(o)
            if _overlaps_any(o, mine, obstacles, samples):
                continue
            polygons.append(oid)
        obstacles.append(o)
        samples.append(mine)
    return Scenario(
        name=name, start=(float(start_xy[0]), float(start_xy[1]), float(heading)),
        target=(float(target_xy[0]), float(target_xy[1]), 0.2), obstacles=tuple(obstacles),
        arena=(0.0, 0.0, side, side), navigator=navigator,
        robot=robot_for(navigator))
