"""Benchmark families: seeded generators of scenarios that stress one thing each.

`family_scenario(family, rng)` draws one scenario of a family from a numpy Generator (pure,
deterministic by the generator's seed). Every family but `random` and `ackermann` (which are
SPEC §4's protocol unchanged, so today's figures stay comparable) keeps its true shapes inside
the arena; every family keeps the start disc and the target disc off every obstacle at t = 0
(`scenario_problems` checks both).

- `random`: SPEC §4 (`lcnav_core.scenario.random_scenario`).
- `clutter`: 25 non-overlapping ellipses in the 20 x 20 m arena.
- `narrow`: `gates` gates across the start-target segment, each two obstacles whose surfaces
  are `gap_range_m` apart with the gap's midpoint on the segment (obstacles 2k and 2k + 1 are
  gate k), plus a few random ellipses away from the gaps.
- `walls`: a barrier of 0.3 m thick rectangles across the arena between start and target
  with one opening (obstacles 0 and 1), half the time extended into a corridor by two walls
  (obstacles 2 and 3), the arena's own 0.1 m walls (so the opening is the only way through),
  plus long thin free walls that leave the opening clear.
- `movers`: circles crossing the start-target segment at 0.2-0.5 m/s, back and forth,
  timed to be at the crossing point when a robot driving the segment at
  `robot_speed_estimate_m_s` (after turning to face the target) gets there.
- `near-target`: the target 0.3-1 m from the surface of obstacle 0, every other obstacle
  at least as far from it.
- `start-near`: the start disc 0.1-0.4 m from the surface of obstacle 0 (clearance of the
  disc), every other obstacle at least as far.
- `ackermann`: the `random` scenes (same streams) with a car-like robot, r_min 0.9 m.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lcnav_core.errors import LcnavInputError
from lcnav_core.geometry import (
    disc_ellipse_overlap,
    ellipse_level,
    point_ellipse_distance,
    point_polygon_distance,
    wrap_angle,
)
from lcnav_core.navigator import NavigatorParams, influence_ellipses
from lcnav_core.scenario import (
    GeneratorParams,
    ObstacleSpec,
    Scenario,
    _boundary_samples,
    _CircleIn,
    _draw_shape,
    _EllipseIn,
    _overlaps_any,
    _RectangleIn,
    make_obstacle,
    random_scenario,
    robot_for,
)
from lcnav_core.world import Motion

FloatArray = NDArray[np.float64]

_NO_POINTS = np.zeros((0, 2))
_NO_CLEARANCE = np.zeros(0)

FAMILIES = ("random", "clutter", "narrow", "walls", "movers", "near-target", "start-near",
            "ackermann")


@dataclass(frozen=True)
class FamilyParams:
    """What each family promises (the defaults are the benchmark's)."""

    clutter_obstacles: int = 25
    gates: int = 3  # narrow: gates across the way
    gap_range_m: tuple[float, float] = (0.3, 1.2)  # narrow: surface-to-surface gap of a gate
    gate_size_range_m: tuple[float, float] = (0.4, 1.0)  # narrow: semi-axes of gate obstacles
    narrow_filler: int = 6  # narrow: random ellipses elsewhere
    opening_range_m: tuple[float, float] = (1.2, 2.5)  # walls: width of the barrier's opening
    wall_thickness_m: float = 0.3
    corridor_length_range_m: tuple[float, float] = (2.0, 4.0)
    corridor_probability: float = 0.5
    boundary_thickness_m: float = 0.1  # walls: the arena's own walls
    free_walls: int = 3  # walls: long thin rectangles elsewhere
    movers: int = 3
    mover_speed_range_m_s: tuple[float, float] = (0.2, 0.5)
    mover_radius_range_m: tuple[float, float] = (0.3, 0.6)
    mover_sweep_min_m: float = 1.5  # a crosser travels at least this far either side
    robot_speed_estimate_m_s: float = 0.9  # for timing the crossers
    near_target_range_m: tuple[float, float] = (0.3, 1.0)  # target to the nearest surface
    start_near_range_m: tuple[float, float] = (0.1, 0.4)  # start disc to the nearest surface
    near_obstacles: int = 10  # near-target / start-near: obstacles besides the near one
    ackermann_r_min_m: float = 0.9
    max_attempts: int = 10_000

    def __post_init__(self) -> None:
        for name in ("gap_range_m", "gate_size_range_m", "opening_range_m",
                     "corridor_length_range_m", "mover_speed_range_m_s", "mover_radius_range_m",
                     "near_target_range_m", "start_near_range_m"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise LcnavInputError(f"families.{name}: need 0 < low <= high, got {lo}, {hi}")
        if not self.ackermann_r_min_m > 0:
            raise LcnavInputError("families.ackermann_r_min_m must be positive")


def family_names(text: str) -> list[str]:
    """A comma list of family names, validated (`--family clutter,narrow`)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise LcnavInputError(f"--family: give at least one of {', '.join(FAMILIES)}")
    for n in names:
        if n not in FAMILIES:
            import difflib

            close = difflib.get_close_matches(n, FAMILIES, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise LcnavInputError(f"--family: unknown family '{n}'{hint}; choose from "
                                  f"{', '.join(FAMILIES)}")
    if len(set(names)) != len(names):
        raise LcnavInputError("--family: a family is named twice")
    return names


def family_navigator(family: str, navigator: NavigatorParams = NavigatorParams(),
                     params: FamilyParams = FamilyParams()) -> NavigatorParams:
    """The navigator (and so, through `robot_for`, the vehicle) a family runs with."""
    if family == "ackermann":
        return dataclasses.replace(navigator, vehicle_kind="ackermann",
                                   r_min_m=params.ackermann_r_min_m)
    return navigator


# -- geometry of the checks -----------------------------------------------------------------

def surface_distance(points: FloatArray, o: ObstacleSpec, t_s: float = 0.0) -> FloatArray:
    """Signed distance (N,) from points (N, 2) to an obstacle's true surface at time t."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    offset, _ = o.motion.offset_and_velocity(t_s)
    if o.is_polygon:
        v = np.asarray(o.vertices) + offset
        return np.asarray(point_polygon_distance(pts, v[None]), dtype=np.float64)
    e = np.asarray(o.ellipse, dtype=np.float64).copy()
    e[:2] += offset
    return point_ellipse_distance(pts, e[None])


def _extent(o: ObstacleSpec) -> tuple[float, float, float, float]:
    """Axis-aligned bounds (x_min, y_min, x_max, y_max) of the true shape at t = 0."""
    if o.is_polygon:
        v = np.asarray(o.vertices)
        return float(v[:, 0].min()), float(v[:, 1].min()), float(v[:, 0].max()), \
            float(v[:, 1].max())
    h, k, a, b, om = o.ellipse
    hx = math.sqrt((a * math.cos(om)) ** 2 + (b * math.sin(om)) ** 2)
    hy = math.sqrt((a * math.sin(om)) ** 2 + (b * math.cos(om)) ** 2)
    return h - hx, k - hy, h + hx, k + hy


def in_arena(o: ObstacleSpec, arena: Sequence[float]) -> bool:
    """The true shape lies inside the arena at t = 0."""
    x0, y0, x1, y1 = _extent(o)
    return bool(x0 >= arena[0] - 1e-9 and y0 >= arena[1] - 1e-9 and x1 <= arena[2] + 1e-9
                and y1 <= arena[3] + 1e-9)


def scenario_problems(s: Scenario, require_in_arena: bool = True) -> list[str]:
    """What makes a scenario invalid (empty: valid): the start disc or the target disc on an
    obstacle at t = 0, an obstacle outside the arena."""
    problems = []
    start = np.array([s.start[:2]])
    target = np.array([s.target[:2]])
    for o in s.obstacles:
        if surface_distance(start, o)[0] <= s.robot.radius_m:
            problems.append(f"obstacle {o.id} overlaps the start disc")
        if surface_distance(target, o)[0] <= s.target[2]:
            problems.append(f"obstacle {o.id} overlaps the target")
        if require_in_arena and not in_arena(o, s.arena):
            problems.append(f"obstacle {o.id} leaves the arena")
    return problems


def boundary_gap(o1: ObstacleSpec, o2: ObstacleSpec, samples: int = 720,
                 ) -> tuple[float, FloatArray, FloatArray]:
    """The surface-to-surface distance of two static shapes, measured: the nearest pair of
    dense boundary samples (returns the distance and the two points)."""
    def dense(o: ObstacleSpec) -> FloatArray:
        if o.is_polygon:
            v = np.asarray(o.vertices)
            t = np.linspace(0, 1, samples // len(v), endpoint=False)
            edges = np.roll(v, -1, axis=0) - v
            return np.asarray((v[:, None] + t[None, :, None] * edges[:, None]).reshape(-1, 2))
        h, k, a, b, om = o.ellipse
        t = np.linspace(0, 2 * np.pi, samples, endpoint=False)
        c, s = math.cos(om), math.sin(om)
        x, y = a * np.cos(t), b * np.sin(t)
        return np.stack([h + c * x - s * y, k + s * x + c * y], axis=-1)

    p1, p2 = dense(o1), dense(o2)
    d = np.hypot(p1[:, None, 0] - p2[None, :, 0], p1[:, None, 1] - p2[None, :, 1])
    i, j = np.unravel_index(int(np.argmin(d)), d.shape)
    return float(d[i, j]), p1[i], p2[j]


# -- generation -----------------------------------------------------------------------------

def _ends(rng: np.random.Generator, gen: GeneratorParams) -> tuple[FloatArray, FloatArray, float]:
    """Start and target in opposite corners with jitter and a random heading (SPEC §4)."""
    side, off = gen.arena_m, gen.corner_offset_m
    start = np.array([off, off]) + rng.uniform(-gen.jitter_m, gen.jitter_m, 2)
    target = np.array([side - off, side - off]) + rng.uniform(-gen.jitter_m, gen.jitter_m, 2)
    return start, target, float(rng.uniform(-math.pi, math.pi))


class _Placer:
    """Obstacles placed one by one, each refused when it overlaps a placed one, leaves the
    arena, puts `away_ei` points inside its ellipse of influence, or comes nearer than
    `clear[i]` to `clear_points[i]`."""

    def __init__(self, arena_m: float, navigator: NavigatorParams, max_attempts: int) -> None:
        self.arena = (0.0, 0.0, arena_m, arena_m)
        self.navigator = navigator
        self.max_attempts = max_attempts
        self.obstacles: list[ObstacleSpec] = []
        self.samples: list[FloatArray] = []

    def fits(self, o: ObstacleSpec, away_ei: FloatArray, clear_points: FloatArray,
             clear_m: FloatArray, check_overlap: bool = True) -> bool:
        if not in_arena(o, self.arena):
            return False
        if away_ei.size:
            ei = influence_ellipses(np.asarray(o.ellipse), self.navigator)
            if np.any(ellipse_level(away_ei, ei) <= 1.0):
                return False
            if o.is_polygon and np.any(disc_ellipse_overlap(away_ei, self.navigator.influence_m,
                                                            np.asarray(o.ellipse))):
                return False
        if clear_points.size and np.any(surface_distance(clear_points, o) < clear_m):
            return False
        return not (check_overlap and _overlaps_any(o, _boundary_samples(o), self.obstacles,
                                                    self.samples))

    def add(self, o: ObstacleSpec) -> None:
        self.obstacles.append(o)
        self.samples.append(_boundary_samples(o))

    def fill(self, count: int, draw: Callable[[int], ObstacleSpec], away_ei: FloatArray,
             clear_points: FloatArray | None = None, clear_m: FloatArray | None = None,
             what: str = "obstacles") -> None:
        points = _NO_POINTS if clear_points is None else clear_points
        clear = _NO_CLEARANCE if clear_m is None else clear_m
        target = len(self.obstacles) + count
        attempts = 0
        while len(self.obstacles) < target:
            attempts += 1
            if attempts > self.max_attempts:
                raise LcnavInputError(f"families: could not place {count} {what} in "
                                      f"{self.max_attempts} attempts; ask for fewer")
            o = draw(len(self.obstacles))
            if self.fits(o, away_ei, points, clear):
                self.add(o)


def _scenario(name: str, start: FloatArray, heading: float, target: FloatArray,
              obstacles: Sequence[ObstacleSpec], gen: GeneratorParams,
              navigator: NavigatorParams) -> Scenario:
    return Scenario(
        name=name, start=(float(start[0]), float(start[1]), float(heading)),
        target=(float(target[0]), float(target[1]), 0.2), obstacles=tuple(obstacles),
        arena=(0.0, 0.0, gen.arena_m, gen.arena_m), navigator=navigator,
        robot=robot_for(navigator))


def _clutter(rng: np.random.Generator, gen: GeneratorParams, fam: FamilyParams,
             nav: NavigatorParams, name: str) -> Scenario:
    start, target, heading = _ends(rng, gen)
    placer = _Placer(gen.arena_m, nav, fam.max_attempts)
    placer.fill(fam.clutter_obstacles, lambda oid: _draw_shape("ellipse", oid, rng, gen),
                np.stack([start, target]))
    return _scenario(name, start, heading, target, placer.obstacles, gen, nav)


def _gate_side(oid: int, centre: FloatArray, along: float, across: float,
               axis_angle: float, circle: bool) -> ObstacleSpec:
    """One obstacle of a gate, with an axis along the gate's axis (so the gate's gap is
    between the two vertices facing each other)."""
    if circle:
        return make_obstacle(oid, "circle", _CircleIn(float(centre[0]), float(centre[1]), along))
    if along >= across:
        spec = _EllipseIn(float(centre[0]), float(centre[1]), along, across, axis_angle)
    else:
        spec = _EllipseIn(float(centre[0]), float(centre[1]), across, along,
                          axis_angle + 0.5 * math.pi)
    return make_obstacle(oid, "ellipse", spec)


def _narrow(rng: np.random.Generator, gen: GeneratorParams, fam: FamilyParams,
            nav: NavigatorParams, name: str) -> Scenario:
    start, target, heading = _ends(rng, gen)
    ends = np.stack([start, target])
    way = target - start
    bearing = math.atan2(way[1], way[0])
    placer = _Placer(gen.arena_m, nav, fam.max_attempts)
    mids = []
    for k in range(fam.gates):
        for attempt in range(fam.max_attempts + 1):
            if attempt == fam.max_attempts:
                raise LcnavInputError(f"families: could not place gate {k} of {fam.gates}")
            frac = (k + 1) / (fam.gates + 1) + rng.uniform(-0.05, 0.05)
            mid = start + frac * way
            axis = bearing + 0.5 * math.pi + rng.uniform(-0.3, 0.3)
            u = np.array([math.cos(axis), math.sin(axis)])
            gap = rng.uniform(*fam.gap_range_m)
            pair: list[ObstacleSpec] = []
            for side in (1.0, -1.0):
                circle = bool(rng.random() < 0.5)
                along = rng.uniform(*fam.gate_size_range_m)
                across = along if circle else rng.uniform(*fam.gate_size_range_m)
                centre = mid + side * (0.5 * gap + along) * u
                pair.append(_gate_side(len(placer.obstacles) + len(pair), centre, along, across,
                                       axis, circle))
            if all(placer.fits(o, ends, _NO_POINTS, _NO_CLEARANCE) for o in pair):
                for o in pair:
                    placer.add(o)
                mids.append(mid)
                break
    # Filler obstacles keep 1.5 m from every gap, so each gate's gap stays what it promises.
    mid_arr = np.array(mids)
    placer.fill(fam.narrow_filler, lambda oid: _draw_shape("ellipse", oid, rng, gen), ends,
                mid_arr, np.full(len(mids), 1.5))
    return _scenario(name, start, heading, target, placer.obstacles, gen, nav)


def _rect(oid: int, x0: float, y0: float, x1: float, y1: float) -> ObstacleSpec:
    """An axis-aligned rectangle from its corners."""
    return make_obstacle(oid, "rectangle", _RectangleIn(0.5 * (x0 + x1), 0.5 * (y0 + y1),
                                                        x1 - x0, y1 - y0, 0.0))


def _walls(rng: np.random.Generator, gen: GeneratorParams, fam: FamilyParams,
           nav: NavigatorParams, name: str) -> Scenario:
    start, target, heading = _ends(rng, gen)
    side = gen.arena_m
    # Clear of the arena's own walls by a robot diameter and more.
    edge = fam.boundary_thickness_m + 0.6
    start, target = np.clip(start, edge, side - edge), np.clip(target, edge, side - edge)
    t = fam.wall_thickness_m
    width = rng.uniform(*fam.opening_range_m)
    centre = rng.uniform(0.15 * side + 0.5 * width, 0.85 * side - 0.5 * width)
    level = rng.uniform(0.35 * side, 0.65 * side)
    vertical = bool(rng.random() < 0.5)

    def rect(oid: int, a0: float, b0: float, a1: float, b1: float) -> ObstacleSpec:
        # (a, b) = (along the barrier, across it); a vertical barrier swaps them.
        return _rect(oid, b0, a0, b1, a1) if vertical else _rect(oid, a0, b0, a1, b1)

    lo, hi = centre - 0.5 * width, centre + 0.5 * width
    parts = [rect(0, 0.0, level - 0.5 * t, lo, level + 0.5 * t),
             rect(1, hi, level - 0.5 * t, side, level + 0.5 * t)]
    if rng.random() < fam.corridor_probability:
        length = rng.uniform(*fam.corridor_length_range_m)
        sign = 1.0 if rng.random() < 0.5 else -1.0
        b0, b1 = sorted((level + sign * 0.5 * t, level + sign * (0.5 * t + length)))
        parts += [rect(2, lo - t, b0, lo, b1), rect(3, hi, b0, hi + t, b1)]
    # The arena's own walls: without them the robot goes round the barrier's ends, outside
    # the arena, and the opening is no test.
    b = fam.boundary_thickness_m
    n = len(parts)
    parts += [_rect(n, 0.0, 0.0, side, b), _rect(n + 1, 0.0, side - b, side, side),
              _rect(n + 2, 0.0, b, b, side - b), _rect(n + 3, side - b, b, side, side - b)]
    placer = _Placer(side, nav, fam.max_attempts)
    for o in parts:
        placer.add(o)
    opening = np.array([[level, centre]]) if vertical else np.array([[centre, level]])
    placer.fill(fam.free_walls, lambda oid: _draw_shape("wall", oid, rng, gen),
                np.stack([start, target]), opening, np.array([2.0]), "free walls")
    return _scenario(name, start, heading, target, placer.obstacles, gen, nav)


def _ray_to_arena(p: FloatArray, u: FloatArray, side: float) -> float:
    """Distance from p inside the square [0, side]^2 to its boundary along unit u."""
    out = math.inf
    for i in range(2):
        if u[i] > 1e-12:
            out = min(out, (side - p[i]) / u[i])
        elif u[i] < -1e-12:
            out = min(out, -p[i] / u[i])
    return out


def _movers(rng: np.random.Generator, gen: GeneratorParams, fam: FamilyParams,
            nav: NavigatorParams, name: str) -> Scenario:
    start, target, heading = _ends(rng, gen)
    side = gen.arena_m
    way = target - start
    bearing = math.atan2(way[1], way[0])
    turn_s = abs(float(wrap_angle(bearing - heading))) / nav.w_max_rad_s
    placer = _Placer(side, nav, fam.max_attempts)
    ends = np.stack([start, target])
    for k in range(fam.movers):
        for attempt in range(fam.max_attempts + 1):
            if attempt == fam.max_attempts:
                raise LcnavInputError(f"families: could not time crosser {k} of {fam.movers}")
            frac = (k + 1) / (fam.movers + 1) + rng.uniform(-0.05, 0.05)
            cross = start + frac * way
            arrive_s = turn_s + frac * float(np.hypot(*way)) / fam.robot_speed_estimate_m_s
            angle = bearing + 0.5 * math.pi + rng.uniform(-0.5, 0.5)
            u = np.array([math.cos(angle), math.sin(angle)])
            speed = rng.uniform(*fam.mover_speed_range_m_s)
            radius = rng.uniform(*fam.mover_radius_range_m)
            reach = min(_ray_to_arena(cross, u, side), _ray_to_arena(cross, -u, side)) - radius
            # Back and forth over [cross - L u, cross + L u]: at the crossing point at
            # t = L/s, 3 L/s, 5 L/s, ...; take the longest sweep that fits the arena.
            n = max(0, math.ceil((speed * arrive_s / max(reach, 1e-9) - 1.0) / 2.0))
            sweep = speed * arrive_s / (2 * n + 1)
            if sweep < fam.mover_sweep_min_m or sweep > reach:
                continue
            sign = 1.0 if rng.random() < 0.5 else -1.0
            first = cross - sign * sweep * u
            motion = Motion(kind="waypoints", waypoints=(
                (0.0, 0.0), (float(2 * sign * sweep * u[0]), float(2 * sign * sweep * u[1]))),
                speed_m_s=float(speed))
            o = dataclasses.replace(
                make_obstacle(len(placer.obstacles), "circle",
                              _CircleIn(float(first[0]), float(first[1]), float(radius))),
                motion=motion)
            if placer.fits(o, ends, _NO_POINTS, _NO_CLEARANCE):
                placer.add(o)
                break
    return _scenario(name, start, heading, target, placer.obstacles, gen, nav)


def _place_near(point: FloatArray, distance_m: float, rng: np.random.Generator,
                gen: GeneratorParams, towards: FloatArray, oid: int) -> ObstacleSpec:
    """An ellipse whose surface is `distance_m` from `point`, roughly on the side of
    `towards` (so that it stays inside the arena): bisection on its centre's distance."""
    a = rng.uniform(*gen.a_range_m)
    b = rng.uniform(gen.b_min_m, a)
    tilt = rng.uniform(-math.pi / 2, math.pi / 2)
    to = towards - point
    phi = math.atan2(to[1], to[0]) + rng.uniform(-0.5 * math.pi, 0.5 * math.pi)
    u = np.array([math.cos(phi), math.sin(phi)])

    def gap(t: float) -> float:
        c = point + t * u
        return float(point_ellipse_distance(point[None], np.array([[c[0], c[1], a, b, tilt]]))[0])

    lo, hi = 0.0, a + distance_m + 1.0  # gap(lo) < 0 <= distance_m <= gap(hi)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if gap(mid) < distance_m else (lo, mid)
    c = point + 0.5 * (lo + hi) * u
    return make_obstacle(oid, "ellipse", _EllipseIn(float(c[0]), float(c[1]), a, b, tilt))


def _near(rng: np.random.Generator, gen: GeneratorParams, fam: FamilyParams,
          nav: NavigatorParams, name: str, at_target: bool) -> Scenario:
    start, target, heading = _ends(rng, gen)
    side = gen.arena_m
    near, far = (target, start) if at_target else (start, target)
    lo, hi = fam.near_target_range_m if at_target else fam.start_near_range_m
    # Surface distance from the near point's centre: the target's own, or the start disc's
    # clearance plus the robot radius.
    offset = 0.0 if at_target else nav.robot_radius_m
    placer = _Placer(side, nav, fam.max_attempts)
    centre = np.array([0.5 * side, 0.5 * side])
    for attempt in range(fam.max_attempts + 1):
        if attempt == fam.max_attempts:
            raise LcnavInputError("families: could not place the near obstacle")
        d = rng.uniform(lo, hi) + offset
        o = _place_near(near, d, rng, gen, centre, 0)
        if placer.fits(o, far[None], _NO_POINTS, _NO_CLEARANCE):
            placer.add(o)
            break
    placer.fill(fam.near_obstacles, lambda oid: _draw_shape("ellipse", oid, rng, gen),
                far[None], near[None], np.array([d]))
    return _scenario(name, start, heading, target, placer.obstacles, gen, nav)


def family_scenario(family: str, rng: np.random.Generator,
                    navigator: NavigatorParams = NavigatorParams(),
                    gen: GeneratorParams = GeneratorParams(),
                    params: FamilyParams = FamilyParams(), name: str | None = None) -> Scenario:
    """One scenario of `family` drawn from `rng` (see the module docstring). `gen` gives the
    arena, the corners and the random shapes' sizes (and, for `random` and `ackermann`, the
    obstacle count and kinds); the navigator's vehicle fields give the robot."""
    if family not in FAMILIES:
        family_names(family)  # raises with the list of families
    nav = family_navigator(family, navigator, params)
    label = name or family
    if family in ("random", "ackermann"):
        return random_scenario(rng, gen, nav, name=label)
    if family == "clutter":
        return _clutter(rng, gen, params, nav, label)
    if family == "narrow":
        return _narrow(rng, gen, params, nav, label)
    if family == "walls":
        return _walls(rng, gen, params, nav, label)
    if family == "movers":
        return _movers(rng, gen, params, nav, label)
    return _near(rng, gen, params, nav, label, at_target=family == "near-target")
