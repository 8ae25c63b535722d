"""The world tick (lcnav_core.world_tick) against hand-derived numbers: the plant, a mover's
position, the tick a collision is reported on, the outcome kept after it, and the scans'
seeded noise (each robot draws from its own generator only)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lcnav_core.scenario import Scenario, scenario_from_mapping
from lcnav_core.world import Motion, MotionTable, take_scan
from lcnav_core.world_tick import (
    COLLISION,
    REACHED,
    ROBOT_ID_BASE,
    RUNNING,
    STRUCK,
    TickCommands,
    WorldState,
    build_crowd,
    build_world,
    world_observe,
    world_reset,
    world_tick,
)

DT = 0.05  # the default navigator tick


def scene(obstacles: list[dict[str, Any]], start: tuple[float, float, float] = (0.0, 0.0, 0.0),
          target: tuple[float, float] = (12.0, 6.0), robot: dict[str, Any] | None = None,
          sensor: dict[str, Any] | None = None) -> Scenario:
    return scenario_from_mapping({
        "name": "tick", "arena": [-4, -8, 16, 8], "timeout_s": 60.0,
        "robot": {"x_m": start[0], "y_m": start[1], "theta_rad": start[2], **(robot or {})},
        "target": {"x_m": target[0], "y_m": target[1], "radius_m": 0.2},
        "sensor": sensor or {"beams": 64, "range_max_m": 4.0, "sigma_m": 0.0},
        "obstacles": obstacles}, "test.yaml")


def drive(command: tuple[float, float], batch: int = 1) -> TickCommands:
    return TickCommands.unreported(np.tile(np.array([command], dtype=np.float64), (batch, 1)))


def run(world: Any, state: WorldState, command: tuple[float, float], ticks: int,
        **kw: Any) -> list[WorldState]:
    """`ticks` world ticks under one constant command; the states after each."""
    states = []
    for _ in range(ticks):
        state, _ = world_tick(world, state, drive(command, state.batch), **kw)
        states.append(state)
    return states


# A circle of radius 1 centred 5.02 m ahead: its surface is at x = 4.02, so the 0.3 m disc
# touches it at x = 3.72. Driving 1 m/s x 0.05 s per tick, x_k = 0.05 k: clearance
# 3.72 - 0.05 k is +0.02 m at tick 74 and -0.03 m at tick 75 (no rounding can blur that).
WALL = {"circle": {"x_m": 5.02, "y_m": 0.0, "radius_m": 1.0}}


def test_a_robot_driving_at_an_obstacle_collides_on_the_tick_its_disc_reaches_it() -> None:
    world = build_world([scene([WALL])])
    state, obs = world_reset(world)
    assert state.tick == 0 and state.outcome[0] == RUNNING
    assert obs.clearance_m[0] == pytest.approx(3.72, abs=1e-12)
    states = run(world, state, (1.0, 0.0), 76)
    at = {s.tick: s for s in states}
    assert at[74].pose[0, 0] == pytest.approx(3.70, abs=1e-12)
    assert at[74].outcome[0] == RUNNING and at[74].ended_tick[0] == -1
    assert at[75].outcome[0] == COLLISION  # moving (v = 1): the robot's own collision
    assert at[75].ended_tick[0] == 75 and at[75].ended_now[0]
    assert at[75].metrics.min_clearance_m[0] == pytest.approx(-0.03, abs=1e-12)
    # Kept after: one more tick (still in contact) neither re-ends nor changes it.
    assert at[76].outcome[0] == COLLISION and not at[76].ended_now[0]
    summary = at[75].summary(0, DT)
    assert summary["collisions"] == 1 and summary["duration_s"] == pytest.approx(75 * DT)
    assert summary["path_length_m"] == pytest.approx(3.75, abs=1e-12)
    assert summary["ticks"] == 75  # one command per tick before the contact
    assert summary["I_v"] == 0.0  # a constant command is no switch


def test_the_outcome_and_figures_of_an_ended_episode_are_kept() -> None:
    world = build_world([scene([WALL])])
    state, _ = world_reset(world)
    hit = run(world, state, (1.0, 0.0), 75)[-1]
    assert hit.outcome[0] == COLLISION
    # Driving deeper does not lower its minimum clearance (an ended episode's figures are
    # final); backing out of contact does not undo the collision or its tick.
    deeper = run(world, hit, (1.0, 0.0), 3)[-1]
    assert deeper.pose[0, 0] == pytest.approx(3.90, abs=1e-12)
    assert deeper.metrics.min_clearance_m[0] == hit.metrics.min_clearance_m[0]
    after = run(world, deeper, (-1.0, 0.0), 10)[-1]
    assert after.outcome[0] == COLLISION and after.ended_tick[0] == 75
    assert after.summary(0, DT)["duration_s"] == hit.summary(0, DT)["duration_s"]


def test_the_plant_limits_the_command_and_integrates_the_exact_arc() -> None:
    """accel_max 0.5 m/s^2: v_k = 0.025 k; after 4 ticks x = 0.05 (0.025 + 0.05 + 0.075 + 0.1).
    Then a turn at w = 1 rad/s from v = 0.1: the exact arc of radius v / w."""
    world = build_world([scene([WALL], robot={"accel_max_m_s2": 0.5})])
    state, _ = world_reset(world)
    states = run(world, state, (1.0, 0.0), 4)
    assert [s.actuated[0, 0] for s in states] == pytest.approx([0.025, 0.05, 0.075, 0.1])
    assert states[-1].pose[0, 0] == pytest.approx(0.05 * 0.25, abs=1e-15)
    turned = run(world, states[-1], (0.1, 1.0), 1)[0]
    r, dth = 0.1 / 1.0, 1.0 * DT
    assert turned.pose[0] == pytest.approx(
        [0.0125 + r * math.sin(dth), r * (1 - math.cos(dth)), dth], abs=1e-15)


def test_a_mover_is_where_its_motion_puts_it_at_the_tick() -> None:
    """A circle at (2, 3) moving at (0.5, -0.25) m/s: at tick 40 (t = 2 s) its centre is at
    (3, 2.5); a square loop of 1 m/s through offsets (0,0) (2,0) (2,2) (0,2) puts a circle
    started at (6, -4) 1 m up its second side at t = 3 s: (8, -3)."""
    world = build_world([scene([
        {"circle": {"x_m": 2.0, "y_m": 3.0, "radius_m": 0.4},
         "motion": {"velocity_m_s": [0.5, -0.25]}},
        {"circle": {"x_m": 6.0, "y_m": -4.0, "radius_m": 0.4},
         "motion": {"waypoints": [[0, 0], [2, 0], [2, 2], [0, 2]], "speed_m_s": 1.0}},
    ])])
    state, _ = world_reset(world)
    obs_at = {}
    for _ in range(60):
        state, obs = world_tick(world, state, drive((0.0, 0.0)))
        obs_at[state.tick] = obs
    obs = obs_at[40]
    assert obs.truth[0, 0, :3] == pytest.approx([3.0, 2.5, 0.4], abs=1e-12)
    assert obs.shapes.ellipses[0, 0, :2] == pytest.approx([3.0, 2.5], abs=1e-12)
    assert obs.truth_velocity[0, 0] == pytest.approx([0.5, -0.25])
    obs = obs_at[60]
    assert obs.truth[0, 1, :2] == pytest.approx([8.0, -3.0], abs=1e-12)
    assert obs.truth_velocity[0, 1] == pytest.approx([0.0, 1.0])


def test_a_mover_running_into_a_standing_robot_is_struck_not_its_collision() -> None:
    """A 0.5 m circle from x = 3.01 at -0.8 m/s: clearance 3.01 - 0.8 t - 0.5 - 0.3 is
    +0.01 m at tick 55 (t = 2.75 s) and -0.03 m at tick 56."""
    world = build_world([scene([{"circle": {"x_m": 3.01, "y_m": 0.0, "radius_m": 0.5},
                                 "motion": {"velocity_m_s": [-0.8, 0.0]}}])])
    state, _ = world_reset(world)
    states = {s.tick: s for s in run(world, state, (0.0, 0.0), 56)}
    assert states[55].outcome[0] == RUNNING
    assert states[56].outcome[0] == STRUCK and states[56].ended_tick[0] == 56


def test_a_robot_on_its_target_has_reached_it_at_tick_zero() -> None:
    state, _ = world_reset(build_world([scene([WALL], start=(12.0, 6.0, 0.0))]))
    assert state.outcome[0] == REACHED and state.ended_now[0]


def test_two_robots_of_a_crowd_see_each_other_and_collide_on_the_hand_derived_tick() -> None:
    """Head on from x = 0 and x = 3.02, each at 1 m/s: the gap 3.02 - 0.1 k between the centres
    reaches 2 R_R = 0.6 m between tick 24 (0.62) and tick 25 (0.52)."""
    s = scene([{"circle": {"x_m": 5.0, "y_m": 6.0, "radius_m": 0.5}}])
    world = build_crowd(s, [(0.0, 0.0, 0.0), (3.02, 0.0, math.pi)], [(12, 6, 0.2), (-3, 6, 0.2)])
    state, obs = world_reset(world)
    assert obs.truth_ids[0, -2:].tolist() == [ROBOT_ID_BASE, ROBOT_ID_BASE + 1]
    assert obs.truth[0, -1, :3] == pytest.approx([3.02, 0.0, 0.3])  # robot 1 in robot 0's world
    states = {s.tick: s for s in run(world, state, (1.0, 0.0), 25)}
    assert states[24].running.all()
    assert states[24].metrics.min_clearance_m == pytest.approx([0.02, 0.02], abs=1e-12)
    assert (states[25].outcome == COLLISION).all() and states[25].ended_now.all()


# -- scans --------------------------------------------------------------------------------

NOISY = {"beams": 64, "range_max_m": 6.0, "sigma_m": 0.05, "dropout": 0.1}


def test_a_noise_free_scan_measures_the_distance_to_the_surface_ahead() -> None:
    """Beam 32 of 64 on a full circle points straight ahead: at tick k the surface of WALL is
    4.02 - 0.05 k away."""
    world = build_world([scene([WALL], sensor={"beams": 64, "range_max_m": 6.0,
                                               "sigma_m": 0.0})])
    rng = [np.random.default_rng(0)]
    state, obs = world_reset(world, rng)
    for _ in range(10):
        state, obs = world_tick(world, state, drive((1.0, 0.0)), rng)
    scan = obs.scans[0]
    assert scan is not None and scan.t_s == pytest.approx(10 * DT)
    assert scan.angles_rad[32] == pytest.approx(0.0, abs=1e-15)
    assert scan.hit[32] and scan.ranges_m[32] == pytest.approx(3.52, abs=1e-12)
    assert not scan.hit[0]  # straight behind: nothing within 6 m


def _scans(seeds: list[int], ticks: int, rows: int = 1) -> list[list[Any]]:
    """Row 0's ranges and hits on every tick of a robot driving at WALL, for a batch of `rows`
    copies whose scans draw from generators seeded `seeds`."""
    world = build_world([scene([WALL], sensor=NOISY)] * rows)
    rngs = [np.random.default_rng([s, 1]) for s in seeds]
    state, obs = world_reset(world, rngs)
    out = []
    for _ in range(ticks):
        scan = obs.scans[0]
        assert scan is not None
        out.append([scan.ranges_m.tolist(), scan.hit.tolist()])
        state, obs = world_tick(world, state, drive((1.0, 0.0), rows), rngs)
    return out


def test_scans_are_determined_by_their_robots_generator_alone() -> None:
    alone = _scans([7], 20)
    assert _scans([7], 20) == alone  # same seed, same noise and dropouts
    assert _scans([8], 20) != alone
    # In a batch, row 0 draws only from its own generator: the others change nothing.
    assert _scans([7, 8, 9], 20, rows=3) == alone
    # The world's scan is `take_scan` from the robot's pose with that generator's stream.
    world = build_world([scene([WALL], sensor=NOISY)])
    state, obs = world_reset(world, [np.random.default_rng([7, 1])])
    again = take_scan(state.pose[0], 0.0, world.shapes0, world.sensor,
                      np.random.default_rng([7, 1]))
    scan = obs.scans[0]
    assert scan is not None
    assert scan.ranges_m.tolist() == again.ranges_m.tolist() == alone[0][0]


def test_an_ended_robot_gets_no_scan_and_does_not_draw() -> None:
    world = build_world([scene([WALL], sensor=NOISY)] * 2)
    rngs = [np.random.default_rng(1), np.random.default_rng(2)]
    state, obs = world_reset(world, rngs)
    for _ in range(75):  # row 0 drives into WALL (tick 75); row 1 stands still
        state, obs = world_tick(world, state, TickCommands.unreported(
            np.array([[1.0, 0.0], [0.0, 0.0]])), rngs)
    assert state.outcome.tolist() == [COLLISION, RUNNING]
    assert obs.scans[0] is None and obs.scans[1] is not None
    before = rngs[0].bit_generator.state
    state, obs = world_tick(world, state, drive((0.0, 0.0), 2), rngs)
    assert rngs[0].bit_generator.state == before


def test_world_observe_checks_its_generators_and_world_tick_needs_a_plant() -> None:
    world = build_world([scene([WALL])] * 2)
    state, _ = world_reset(world)
    with pytest.raises(ValueError, match="1 generators for 2 robots"):
        world_observe(world, state, [np.random.default_rng(0)])
    observed_only = dataclasses.replace(state, actuated=None)
    with pytest.raises(ValueError, match="use world_observe"):
        world_tick(world, observed_only, drive((0.0, 0.0), 2))
    # Without applied commands (an autopilot drives) a contact is a collision, never STRUCK.
    inside = dataclasses.replace(observed_only, pose=np.array([[4.5, 0.0, 0.0]] * 2))
    assert world_observe(world, inside)[0].outcome.tolist() == [COLLISION, COLLISION]


def test_tick_commands_concat_stacks_rows_and_refuses_half_reports() -> None:
    a = TickCommands.unreported(np.array([[1.0, 0.5]]))
    b = TickCommands(np.array([[0.2, 0.0]]), np.array([3]), np.array([False]))
    with pytest.raises(ValueError, match="filter_code reported for some rows only"):
        TickCommands.concat([a, b])
    both = TickCommands.concat([a, a])
    assert both.command.tolist() == [[1.0, 0.5], [1.0, 0.5]]
    assert both.unfiltered is not None and both.unfiltered.tolist() == both.command.tolist()


# -- movers as arrays ---------------------------------------------------------------------

points = st.tuples(st.floats(-20, 20), st.floats(-20, 20))
motions = st.one_of(
    st.builds(lambda v: Motion("velocity", v), points),
    st.builds(lambda w, s: Motion("waypoints", waypoints=tuple(w), speed_m_s=s),
              st.lists(points, min_size=2, max_size=24), st.floats(0.05, 3.0)))


@settings(max_examples=200, deadline=None)
@given(st.lists(motions, min_size=1, max_size=6), st.floats(0.0, 500.0))
def test_the_motion_table_gives_each_motions_own_numbers_bit_for_bit(
        ms: list[Motion], t_s: float) -> None:
    """All movers at once (WorldModel.at) must move them exactly as one by one: the batch
    equals `lcnav sim` only if not one bit differs (24 waypoints: numpy sums 8 or more
    values pairwise, unlike a cumulative sum)."""
    offset, velocity = MotionTable.of(ms).at(t_s)
    for j, m in enumerate(ms):
        want_offset, want_velocity = m.offset_and_velocity(t_s)
        assert offset[j].tolist() == want_offset.tolist()
        assert velocity[j].tolist() == want_velocity.tolist()


def test_a_taken_world_moves_its_remaining_movers_as_before() -> None:
    """Rows dropped from a batch (ended episodes) leave the others' movers where they were."""
    crossers = [scene([{"circle": {"x_m": 3.0 + j, "y_m": 2.0, "radius_m": 0.3},
                        "motion": {"waypoints": [[0, 0], [1, 0], [1, 1]], "speed_m_s": 0.1 * j}}])
                for j in range(1, 4)]
    world = build_world(crossers)
    taken = world.take(np.array([2, 0]))
    for t in (0.0, 3.3, 17.05):
        _, truth, velocity = world.at(t)
        _, truth_taken, velocity_taken = taken.at(t)
        assert truth_taken.tolist() == truth[[2, 0]].tolist()
        assert velocity_taken.tolist() == velocity[[2, 0]].tolist()
