"""The benchmark families: every generated scenario is valid and keeps the family's promise,
measured on the scenario itself (gaps, distances, speeds), and the draw is deterministic."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from lcnav_core.errors import LcnavInputError
from lcnav_core.families import (
    FAMILIES,
    FamilyParams,
    boundary_gap,
    family_names,
    family_scenario,
    in_arena,
    scenario_problems,
    surface_distance,
)
from lcnav_core.geometry import wrap_angle
from lcnav_core.scenario import GeneratorParams, Scenario, load_scenario, random_scenario
from lcnav_core.scenario import shapes_overlap as overlap

FAM = FamilyParams()
SEEDS = range(6)
TOL = 1e-2  # the shipped scenarios are rounded to the millimetre


def draw(family: str, seed: int) -> Scenario:
    return family_scenario(family, np.random.default_rng([seed, 77]))


def _segments_cross(p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    def side(o: np.ndarray, x: np.ndarray, y: np.ndarray) -> float:
        return float((x[0] - o[0]) * (y[1] - o[1]) - (x[1] - o[1]) * (y[0] - o[0]))
    return side(p, q, a) * side(p, q, b) <= 0 and side(a, b, p) * side(a, b, q) <= 0


# -- what each family promises, as checks on a scenario ----------------------------------------

def check_clutter(s: Scenario, tol: float = 0.0) -> None:
    assert len(s.obstacles) == FAM.clutter_obstacles
    assert all(o.kind == "ellipse" and o.motion.kind == "static" for o in s.obstacles)
    for i, o in enumerate(s.obstacles):
        for p in s.obstacles[i + 1:]:
            assert not overlap(o, p)


def check_narrow(s: Scenario, tol: float = 0.0) -> None:
    start, target = np.array(s.start[:2]), np.array(s.target[:2])
    lo, hi = FAM.gap_range_m
    for k in range(FAM.gates):
        gap, p1, p2 = boundary_gap(s.obstacles[2 * k], s.obstacles[2 * k + 1])
        # Dense sampling overestimates a gap by at most a sampling step (~1 cm).
        assert lo - tol <= gap <= hi + 0.01 + tol, (k, gap)
        # The gap is on the way: the start-target segment passes between the closest points.
        assert _segments_cross(start, target, p1, p2), k
        mid = 0.5 * (p1 + p2)
        way = (target - start) / np.hypot(*(target - start))
        off_line = abs(way[0] * (mid - start)[1] - way[1] * (mid - start)[0])
        assert off_line < 0.05 + tol
        # No other obstacle narrows it further.
        others = [o for j, o in enumerate(s.obstacles) if j not in (2 * k, 2 * k + 1)]
        assert all(surface_distance(mid[None], o)[0] >= 0.5 * gap for o in others)


def check_walls(s: Scenario, tol: float = 0.0) -> None:
    barrier = s.obstacles[:2]
    assert all(o.kind == "rectangle" for o in s.obstacles)
    v = np.vstack([np.asarray(o.vertices) for o in barrier])
    spans = v.max(axis=0) - v.min(axis=0)
    across = int(np.argmin(spans))  # the axis the barrier is thin along
    along = 1 - across
    assert spans[across] == pytest.approx(FAM.wall_thickness_m, abs=1e-6 + tol)
    level = 0.5 * (v[:, across].max() + v[:, across].min())
    # Walk the barrier's centre line: blocked from one arena edge to the other but for one
    # opening of the promised width.
    t = np.linspace(s.arena[along] + tol, s.arena[along + 2] - tol, 20001)
    pts = np.zeros((t.size, 2))
    pts[:, along], pts[:, across] = t, level
    blocked = np.min([surface_distance(pts, o) for o in barrier], axis=0) <= 0
    assert blocked[0] and blocked[-1]
    changes = np.flatnonzero(np.diff(blocked.astype(int)))
    assert len(changes) == 2  # exactly one opening
    width = t[changes[1] + 1] - t[changes[0] + 1]
    lo, hi = FAM.opening_range_m
    assert lo - 0.002 - tol <= width <= hi + 0.002 + tol
    # Start and target on opposite sides: every path crosses the barrier.
    assert (s.start[across] - level) * (s.target[across] - level) < 0
    # The arena is closed by its own walls: the opening is the only way through.
    edges = np.array([[10.0, 0.05], [10.0, 19.95], [0.05, 10.0], [19.95, 10.0]])
    for p in edges:
        assert min(surface_distance(p[None], o)[0] for o in s.obstacles) <= 0.0
    # The opening stays clear of every other wall by 2 m (the corridor walls line it).
    opening = np.zeros((1, 2))
    opening[0, along], opening[0, across] = 0.5 * (t[changes[0] + 1] + t[changes[1]]), level
    corridor = 2 if len(s.obstacles) >= 4 and _is_corridor(s, across) else 0
    for o in s.obstacles[2 + corridor:]:
        assert surface_distance(opening, o)[0] >= 2.0 - tol


def _is_corridor(s: Scenario, across: int) -> bool:
    """Obstacles 2, 3 are a corridor: thin along the barrier's axis, perpendicular to it."""
    spans = [np.ptp(np.asarray(o.vertices), axis=0) for o in s.obstacles[2:4]]
    return all(abs(sp[1 - across] - FAM.wall_thickness_m) < 1e-3 for sp in spans)


def check_movers(s: Scenario, tol: float = 0.0) -> None:
    assert len(s.obstacles) == FAM.movers
    start, target = np.array(s.start[:2]), np.array(s.target[:2])
    way = target - start
    bearing = math.atan2(way[1], way[0])
    turn_s = abs(float(wrap_angle(bearing - s.start[2]))) / s.navigator.w_max_rad_s
    t = np.arange(0.0, 60.0, 0.05)
    # Where a robot driving the segment at the timing speed is.
    travelled = np.clip((t - turn_s) * FAM.robot_speed_estimate_m_s, 0.0, np.hypot(*way))
    robot = start + travelled[:, None] * way / np.hypot(*way)
    lo, hi = FAM.mover_speed_range_m_s
    for o in s.obstacles:
        assert o.kind == "circle" and o.motion.kind == "waypoints"
        centre = np.array([o.motion.offset_and_velocity(float(ti))[0] for ti in t]) + o.ellipse[:2]
        speed = np.hypot(*np.diff(centre, axis=0).T) / 0.05
        moving = speed[speed > 1e-9]
        # The looped path's turn-arounds fall between samples: the median is the speed.
        assert lo - tol <= float(np.median(moving)) <= hi + tol
        assert lo - tol <= o.motion.speed_m_s <= hi + tol
        # It really crosses the robot's way: a robot that ignored it would hit it.
        gap = np.hypot(*(centre - robot).T) - o.ellipse[2] - s.robot.radius_m
        assert np.min(gap) < 0.0
        # Its whole sweep stays in the arena.
        ends = np.asarray(o.motion.waypoints) + o.ellipse[:2]
        assert np.all(ends - o.ellipse[2] >= -tol) and np.all(ends + o.ellipse[2] <= 20 + tol)


def check_near_target(s: Scenario, tol: float = 0.0) -> None:
    d = [surface_distance(np.array([s.target[:2]]), o)[0] for o in s.obstacles]
    lo, hi = FAM.near_target_range_m
    assert lo - tol <= d[0] <= hi + tol
    assert min(d) == pytest.approx(d[0], abs=tol)


def check_start_near(s: Scenario, tol: float = 0.0) -> None:
    c = [surface_distance(np.array([s.start[:2]]), o)[0] - s.robot.radius_m for o in s.obstacles]
    lo, hi = FAM.start_near_range_m
    assert lo - tol <= c[0] <= hi + tol
    assert min(c) == pytest.approx(c[0], abs=tol)


def check_ackermann(s: Scenario, tol: float = 0.0) -> None:
    assert s.robot.kind == "ackermann" and s.robot.r_min_m == FAM.ackermann_r_min_m
    assert s.navigator.vehicle_kind == "ackermann" and s.navigator.r_min_m == s.robot.r_min_m


def check_random(s: Scenario, tol: float = 0.0) -> None:
    assert len(s.obstacles) == GeneratorParams().obstacles
    assert s.robot.kind == "unicycle"


CHECKS = {"random": check_random, "clutter": check_clutter, "narrow": check_narrow,
          "walls": check_walls, "movers": check_movers, "near-target": check_near_target,
          "start-near": check_start_near, "ackermann": check_ackermann}


@pytest.mark.parametrize("family", FAMILIES)
def test_every_family_gives_valid_scenarios_with_its_property(family: str) -> None:
    for seed in SEEDS:
        s = draw(family, seed)
        # random and ackermann are SPEC §4's protocol unchanged: its shapes may cross the
        # arena's edge (the arena only bounds the generator's centres).
        assert scenario_problems(s, require_in_arena=family not in ("random", "ackermann")) == []
        CHECKS[family](s)


@pytest.mark.parametrize("family", FAMILIES)
def test_generation_is_deterministic_by_seed(family: str) -> None:
    assert draw(family, 3) == draw(family, 3)
    assert draw(family, 3) != draw(family, 4)


def test_ackermann_runs_the_random_scenes() -> None:
    a = family_scenario("ackermann", np.random.default_rng([5, 1]))
    r = random_scenario(np.random.default_rng([5, 1]))
    assert a.obstacles == r.obstacles and a.start == r.start and a.target == r.target
    assert dataclasses.replace(a.robot, kind="unicycle", r_min_m=0.0) == r.robot


def test_walls_sometimes_have_a_corridor() -> None:
    corridors = 0
    for seed in range(12):
        s = draw("walls", seed)
        v = np.vstack([np.asarray(o.vertices) for o in s.obstacles[:2]])
        across = int(np.argmin(np.ptp(v, axis=0)))
        corridors += _is_corridor(s, across)
    assert 0 < corridors < 12


@pytest.mark.parametrize("family", [f for f in FAMILIES if f != "random"])
def test_shipped_scenario_of_each_family(family: str) -> None:
    s = load_scenario(family)
    assert s.name == family
    assert scenario_problems(s, require_in_arena=family != "ackermann") == []
    CHECKS[family](s, TOL)


def test_validity_checks_catch_bad_scenarios() -> None:
    s = load_scenario("start-near")
    o = s.obstacles[0]
    onto = dataclasses.replace(o, ellipse=(s.start[0], s.start[1], *o.ellipse[2:]))
    assert "overlaps the start disc" in " ".join(
        scenario_problems(dataclasses.replace(s, obstacles=(onto,))))
    at_target = dataclasses.replace(o, ellipse=(s.target[0] + 0.3, s.target[1], *o.ellipse[2:]))
    assert "overlaps the target" in " ".join(
        scenario_problems(dataclasses.replace(s, obstacles=(at_target,))))
    out = dataclasses.replace(o, ellipse=(-0.1, 10.0, *o.ellipse[2:]))
    assert not in_arena(out, s.arena)


def test_family_names_are_checked() -> None:
    assert family_names("clutter, narrow") == ["clutter", "narrow"]
    with pytest.raises(LcnavInputError, match="did you mean 'clutter'"):
        family_names("cluter")
    with pytest.raises(LcnavInputError, match="named twice"):
        family_names("walls,walls")
    with pytest.raises(LcnavInputError, match="at least one"):
        family_names(" , ")
