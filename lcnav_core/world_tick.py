"""The world of a batch of robots and its tick: one implementation for `lcnav sim`, `lcnav bench`
(`lcnav_core.sim`) and the world service (`services/world.py`), which is what makes a lockstep
run equal the in-process one bit for bit.

A `WorldModel` is what does not change: true shapes at t = 0 and how the movers move, the
robots' starts and targets, the vehicle and sensor. A `WorldState` is what does: the tick, the
poses, the applied commands, what perception has discovered, the metrics, and each episode's
outcome. `world_reset` gives tick 0; `world_tick(world, state, commands)` takes the commands
of tick k to tick k + 1:

1. the commands and what the navigator reported with them go into the metrics;
2. the plant: the vehicle limits each command (`limit_command`) and drives the exact unicycle
   arc over dt (`integrate`);
3. the world at t = (k + 1) dt (`world_observe`): the movers' shapes at t (`WorldModel.at`;
   in a crowd every robot is a circle in the others' worlds), each robot disc's clearance,
   the outcome (collision, struck while stopped, reached, timeout; an ended episode keeps its
   outcome and its tick), the obstacles within sensor range discovered, pose and clearance
   into the metrics, and a scan of every robot still running, drawn from that robot's own
   `numpy.random.Generator`.

Perception past that (the true ellipses discovered, `Observation.truth_view`, or an estimator
fed with the scans) and the navigator belong to the caller.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lcnav_core import world_kernels as wk
from lcnav_core.chains import chain_links, link_id
from lcnav_core.errors import LcnavInputError
from lcnav_core.metrics import MetricsAccumulator
from lcnav_core.navigator import Obstacles, Trace
from lcnav_core.perception import truth_obstacles
from lcnav_core.scan import Scan
from lcnav_core.scenario import ObstacleSpec, Scenario
from lcnav_core.world import (
    Motion,
    MotionTable,
    RobotParams,
    SensorParams,
    Shapes,
    cast_rays,
    compiled_shapes,
    noisy_scan,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

OUTCOMES = ("running", "reached", "collision", "timeout", "struck_while_stopped")
RUNNING, REACHED, COLLISION, TIMEOUT, STRUCK = (wk.RUNNING, wk.REACHED, wk.COLLISION, wk.TIMEOUT,
                                              wk.STRUCK)
# STRUCK: contact while the robot stood still (its last actuated speed 0). A still disc does
# not move (turning in place leaves it where it is), so something moved into it: a mover's
# collision, counted apart from the robot's own.


@dataclass(frozen=True)
class MoverArrays:
    """`WorldModel.movers` as arrays: where each mover sits and its motion (K movers)."""

    rows: IntArray  # (K,) batch row
    truth_index: IntArray  # (K,) index into the truth arrays
    shape_index: IntArray  # (K,) index into the ellipses or the polygons
    is_ellipse: BoolArray  # (K,)
    table: MotionTable

    @staticmethod
    def of(movers: Sequence[tuple[int, int, str, int, Motion]]) -> MoverArrays:
        def column(n: int) -> IntArray:
            return np.array([m[n] for m in movers], dtype=np.int64)
        return MoverArrays(column(0), column(1), column(3),
                           np.array([m[2] == "ellipse" for m in movers], dtype=bool),
                           MotionTable.of([m[4] for m in movers]))

    def take(self, kept: IntArray, rows: IntArray) -> MoverArrays:
        """The movers `kept`, now in batch `rows`."""
        return MoverArrays(rows, self.truth_index[kept], self.shape_index[kept],
                           self.is_ellipse[kept], self.table.take(kept))


@dataclass(frozen=True)
class WorldModel:
    """The true worlds of a batch of episodes, at t = 0, and how their obstacles move."""

    shapes0: Shapes
    truth0: FloatArray  # (B, O, 5) surrounding ellipses, in scenario obstacle order
    truth_ids: IntArray  # (B, O)
    truth_valid: BoolArray
    targets: FloatArray  # (B, 3)
    starts: FloatArray  # (B, 3)
    # (row, truth index, shape kind, shape index, motion) of each moving obstacle
    movers: tuple[tuple[int, int, str, int, Motion], ...]
    robot: RobotParams
    sensor: SensorParams
    dt_s: float
    timeout_s: float
    crowd: bool = False  # the rows are robots of ONE world: each sees the others as obstacles
    mover_arrays: MoverArrays | None = None  # `movers` as arrays (derived when not given)

    @property
    def batch(self) -> int:
        return int(self.targets.shape[0])

    def __post_init__(self) -> None:
        if self.mover_arrays is None:  # derived from `movers` (take() passes its own)
            object.__setattr__(self, "mover_arrays", MoverArrays.of(self.movers))

    def at(self, t_s: float) -> tuple[Shapes, FloatArray, FloatArray]:
        """True shapes, surrounding ellipses (B, O, 5) and their velocities (B, O, 2) at t."""
        velocity = np.zeros((*self.truth0.shape[:2], 2))
        m = self.mover_arrays
        if not self.movers or m is None:
            return self.shapes0, self.truth0, velocity
        offset, vel = m.table.at(t_s)
        ellipses = self.shapes0.ellipses.copy()
        polygons = self.shapes0.polygons.copy()
        truth = self.truth0.copy()
        # Each (row, index) is one obstacle: no two movers add into the same entry.
        truth[m.rows, m.truth_index, :2] += offset
        velocity[m.rows, m.truth_index] = vel
        e, p = m.is_ellipse, ~m.is_ellipse
        ellipses[m.rows[e], m.shape_index[e], :2] += offset[e]
        polygons[m.rows[p], m.shape_index[p]] += offset[p][:, None, :]
        shapes = Shapes(ellipses, self.shapes0.ellipse_valid, self.shapes0.ellipse_ids,
                        polygons, self.shapes0.polygon_valid, self.shapes0.polygon_ids)
        return shapes, truth, velocity

    def take(self, index: IntArray) -> WorldModel:
        if self.crowd:
            raise ValueError("the robots of one world cannot be taken apart")
        remap = {int(old): new for new, old in enumerate(index)}
        kept = [n for n, mover in enumerate(self.movers) if mover[0] in remap]
        movers = tuple((remap[r], ti, k, si, m) for r, ti, k, si, m in
                       (self.movers[n] for n in kept))
        arrays = None if self.mover_arrays is None else self.mover_arrays.take(
            np.array(kept, dtype=np.int64), np.array([r for r, *_ in movers], dtype=np.int64))
        return WorldModel(self.shapes0.take(index), self.truth0[index], self.truth_ids[index],
                          self.truth_valid[index], self.targets[index], self.starts[index], movers,
                          self.robot, self.sensor, self.dt_s, self.timeout_s,
                          mover_arrays=arrays)

    def initial_discovered(self) -> BoolArray:
        """Nothing discovered yet: (B, O), or (B, O + B) in a crowd (the robots come last)."""
        b, o = self.truth_valid.shape
        return np.zeros((b, o + (b if self.crowd else 0)), dtype=bool)


ROBOT_ID_BASE = 1000  # obstacle id of robot j as the others see it: ROBOT_ID_BASE + j


def build_crowd(scenario: Scenario, starts: Sequence[Sequence[float]],
                targets: Sequence[Sequence[float]]) -> WorldModel:
    """One world holding several robots (row j = robot j), each with its own start and target;
    every robot sees the others as moving circular obstacles of radius R_R."""
    rows = [dataclasses.replace(scenario, start=tuple(st), target=tuple(tg))  # type: ignore[arg-type]
            for st, tg in zip(starts, targets, strict=True)]
    return dataclasses.replace(build_world(rows), crowd=True)


def _add_robots(world: WorldModel, shapes: Shapes, truth: FloatArray, velocity: FloatArray,
                pose: FloatArray, actuated: FloatArray) -> tuple[Shapes, FloatArray, FloatArray,
                                                                  IntArray]:
    """Append every robot as a circle to every other robot's shapes and truth."""
    b = pose.shape[0]
    r = world.robot.radius_m
    circles = np.column_stack([pose[:, 0], pose[:, 1], np.full(b, r), np.full(b, r), np.zeros(b)])
    circles = np.broadcast_to(circles, (b, b, 5))
    others = ~np.eye(b, dtype=bool)
    ids = np.broadcast_to(ROBOT_ID_BASE + np.arange(b), (b, b))
    vel = actuated[:, 0:1] * np.column_stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])])
    shapes = Shapes(np.concatenate([shapes.ellipses, circles], axis=1),
                    np.concatenate([shapes.ellipse_valid, others], axis=1),
                    np.concatenate([shapes.ellipse_ids, ids], axis=1),
                    shapes.polygons, shapes.polygon_valid, shapes.polygon_ids)
    truth = np.concatenate([truth, circles], axis=1)
    velocity = np.concatenate([velocity, np.broadcast_to(vel, (b, b, 2))], axis=1)
    truth_ids = np.concatenate([world.truth_ids, ids], axis=1)
    return shapes, truth, velocity, truth_ids


def build_world(scenarios: Sequence[Scenario], link_m: float | None = None) -> WorldModel:
    """Stack scenarios into one batched world. They must share robot, sensor and dt.

    `truth` perception sees each long static shape as a chain of link ellipses at most
    `link_m` long (lcnav_core.chains; default: the first scenario's navigator
    `chain_link_m`, 0 under the printed method), every other obstacle as one ellipse."""
    if not scenarios:
        raise LcnavInputError("no scenarios to run")
    first = scenarios[0]
    for s in scenarios[1:]:
        if (s.robot, s.sensor, s.navigator.dt_s, s.timeout_s) != (
                first.robot, first.sensor, first.navigator.dt_s, first.timeout_s):
            raise LcnavInputError("scenarios run in one batch must share robot, sensor, dt "
                                  "and timeout; run them in separate batches")
    if link_m is None:
        link_m = first.navigator.chain_link_m if first.navigator.lcnav else 0.0
    seen = [[_truth_ellipses(o, link_m) for o in s.obstacles] for s in scenarios]
    b = len(scenarios)
    n_obst = max(1, max(sum(len(e) for e in row) for row in seen))
    n_ell = max(1, max(sum(not o.is_polygon for o in s.obstacles) for s in scenarios))
    n_poly = max(sum(o.is_polygon for o in s.obstacles) for s in scenarios)
    n_vert = max([len(o.vertices) for s in scenarios for o in s.obstacles if o.is_polygon] or [3])
    ellipses = np.ones((b, n_ell, 5))
    ell_valid = np.zeros((b, n_ell), dtype=bool)
    ell_ids = np.full((b, n_ell), -1, dtype=np.int64)
    polygons = np.zeros((b, n_poly, n_vert, 2))
    poly_valid = np.zeros((b, n_poly), dtype=bool)
    poly_ids = np.full((b, n_poly), -1, dtype=np.int64)
    truth = np.ones((b, n_obst, 5))
    truth_ids = np.full((b, n_obst), -1, dtype=np.int64)
    truth_valid = np.zeros((b, n_obst), dtype=bool)
    movers = []
    for row, s in enumerate(scenarios):
        # A row's slots filled in one numpy assignment each (per obstacle they were most of
        # a bench chunk's set-up).
        ip = ti = 0
        row_ellipses: list[tuple[float, ...]] = []
        row_ell_ids: list[int] = []
        row_truth_ids: list[int] = []
        for o, links in zip(s.obstacles, seen[row], strict=True):
            k = len(links)
            row_truth_ids += [o.id] if k == 1 else [link_id(o.id, j) for j in range(k)]
            if o.is_polygon:
                v = np.asarray(o.vertices)
                polygons[row, ip, : len(v)] = v
                polygons[row, ip, len(v):] = v[-1]  # pad by repeating the last vertex
                poly_valid[row, ip] = True
                poly_ids[row, ip] = o.id
                kind, si = "polygon", ip
                ip += 1
            else:
                kind, si = "ellipse", len(row_ellipses)
                row_ellipses.append(o.ellipse)
                row_ell_ids.append(o.id)
            if o.motion.kind != "static":
                movers.append((row, ti, kind, si, o.motion))
            ti += k
        if ti:
            truth[row, :ti] = np.concatenate(seen[row])
            truth_ids[row, :ti] = row_truth_ids
            truth_valid[row, :ti] = True
        if row_ellipses:
            ie = len(row_ellipses)
            ellipses[row, :ie] = row_ellipses
            ell_valid[row, :ie] = True
            ell_ids[row, :ie] = row_ell_ids
    return WorldModel(
        shapes0=Shapes(ellipses, ell_valid, ell_ids, polygons, poly_valid, poly_ids),
        truth0=truth, truth_ids=truth_ids, truth_valid=truth_valid,
        targets=np.array([s.target for s in scenarios], dtype=np.float64),
        starts=np.array([s.start for s in scenarios], dtype=np.float64),
        movers=tuple(movers), robot=first.robot, sensor=first.sensor,
        dt_s=first.navigator.dt_s, timeout_s=first.timeout_s)


def _truth_ellipses(o: ObstacleSpec, link_m: float) -> FloatArray:
    """What `truth` perception reports for one obstacle: its chain of links if it is a long
    static polygon, else its (enclosing) ellipse, as (K, 5)."""
    if o.is_polygon and o.motion.kind == "static" and link_m > 0:
        return chain_links(np.asarray(o.vertices), np.asarray(o.ellipse), link_m)
    return np.asarray(o.ellipse, dtype=np.float64)[None, :]


def outcome_of(pose: FloatArray, clearance: FloatArray, targets: FloatArray, t_s: float,
               timeout_s: float, stopped: BoolArray | None = None) -> IntArray:
    """RUNNING / REACHED / COLLISION / TIMEOUT / STRUCK for poses (B, 3) at time t.

    A target is reached at d <= R_T, d = 0 included (SPEC writes 0 < d; a robot started on
    its target has reached it). `stopped` (B,): the robot's last actuated speed was 0, so a
    contact now is STRUCK (a mover ran into it), not the robot's collision."""
    d = np.hypot(targets[:, 0] - pose[:, 0], targets[:, 1] - pose[:, 1])
    reached = d <= targets[:, 2]
    out = np.full(pose.shape[0], RUNNING, dtype=np.int64)
    out = np.where(t_s >= timeout_s - 1e-9, TIMEOUT, out)
    out = np.where(reached, REACHED, out)
    hit = COLLISION if stopped is None else np.where(stopped, STRUCK, COLLISION)
    return np.where(clearance <= 0.0, hit, out)


@dataclass(frozen=True)
class Observation:
    """The world at one instant, as `observe` (and `world_observe`, which adds the scans)
    sees it."""

    shapes: Shapes
    truth: FloatArray  # (B, O, 5) surrounding ellipses at t
    truth_velocity: FloatArray  # (B, O, 2)
    clearance_m: FloatArray  # (B,)
    outcome: IntArray  # (B,) RUNNING / REACHED / COLLISION / TIMEOUT / STRUCK at this instant
    discovered: BoolArray  # (B, O) known to `truth` perception so far
    truth_ids: IntArray  # (B, O) obstacle ids (robots of a crowd: ROBOT_ID_BASE + row)
    # One scan per row (`world_observe` with generators), None for a row whose episode has
    # ended; empty when no scans were asked for.
    scans: tuple[Scan | None, ...] = ()

    def truth_view(self, world: WorldModel) -> Obstacles:
        return truth_obstacles(self.truth, self.truth_ids, self.truth_velocity, self.discovered)

    def take(self, index: IntArray) -> Observation:
        return Observation(self.shapes.take(index), self.truth[index],
                           self.truth_velocity[index], self.clearance_m[index],
                           self.outcome[index], self.discovered[index], self.truth_ids[index],
                           tuple(self.scans[int(i)] for i in index) if self.scans else ())


def observe(world: WorldModel, pose: FloatArray, t_s: float, discovered: BoolArray,
            actuated: FloatArray | None = None,
            exact_below: FloatArray | None = None) -> Observation:
    """Shapes at t, clearance, outcome and discovery for poses (B, 3). `actuated` (B, 2) are
    the robots' current commands: in a crowd they give the robots' velocities as obstacles of
    the others, and a contact while the speed is 0 is STRUCK (see `outcome_of`). `exact_below`
    (B,): see `signed_clearance` (the clearance is exact only where it is below)."""
    shapes, truth, velocity = world.at(t_s)
    truth_ids, truth_valid = world.truth_ids, world.truth_valid
    if world.crowd:
        moving = actuated if actuated is not None else np.zeros((world.batch, 2))
        shapes, truth, velocity, truth_ids = _add_robots(world, shapes, truth, velocity, pose,
                                                         moving)
        truth_valid = np.concatenate([truth_valid, ~np.eye(world.batch, dtype=bool)], axis=1)
    # One compiled call: signed_clearance, outcome_of and discover, row by row.
    pose = np.ascontiguousarray(pose, dtype=np.float64)
    b = pose.shape[0]
    clearance = np.empty(b)
    outcome = np.empty(b, dtype=np.int64)
    found = np.empty(truth_valid.shape, dtype=np.bool_)
    below = np.full(b, np.inf) if exact_below is None else exact_below
    speed = np.full(b, np.nan) if actuated is None else np.ascontiguousarray(actuated[:, 0])
    wk.observe(pose, *compiled_shapes(shapes), np.ascontiguousarray(below, dtype=np.float64),
               world.robot.radius_m, np.ascontiguousarray(world.targets, dtype=np.float64),
               float(t_s), world.timeout_s, speed, np.ascontiguousarray(truth, dtype=np.float64),
               np.ascontiguousarray(truth_valid, dtype=np.bool_),
               np.ascontiguousarray(discovered, dtype=np.bool_), world.sensor.range_max_m,
               clearance, outcome, found)
    discovered = found
    return Observation(shapes, truth, velocity, clearance, outcome, discovered, truth_ids)


def integrate(pose: FloatArray, command: FloatArray, previous: FloatArray, robot: RobotParams,
              dt_s: float) -> tuple[FloatArray, FloatArray]:
    """The plant: the actuated command (what the vehicle does with `command`, given what it
    applied before; `world.limit_command`) and the pose after dt (`world.unicycle_step`), in
    one compiled call (`world_kernels.integrate`, the same numbers)."""
    def c(a: FloatArray) -> FloatArray:
        return np.ascontiguousarray(a, dtype=np.float64)

    b = pose.shape[0]
    new_pose, actuated = np.empty((b, 3)), np.empty((b, 2))
    wk.integrate(c(pose), c(command), c(previous), robot.v_max_m_s, robot.w_max_rad_s,
                 robot.accel_max_m_s2, robot.decel_max_m_s2, robot.alpha_max_rad_s2,
                 robot.r_min_m if robot.kind == "ackermann" else 0.0, dt_s, new_pose, actuated)
    return new_pose, actuated


@dataclass(frozen=True)
class TickCommands:
    """The commands (B, 2) (v_m_s, w_rad_s) sent for one tick, and what the navigators
    reported with them for the metrics (the fields of `navigator.Trace`; None: not reported,
    so not counted, e.g. the safety layer's figures of an autopilot-driven world)."""

    command: FloatArray
    events: IntArray  # (B,) navigator.EVENT_* bits
    stability_ok: BoolArray  # (B,) eq 17 held
    filter_code: IntArray | None = None  # (B,) safety.FILTER_*
    unfiltered: FloatArray | None = None  # (B, 2) the command before the safety layer
    filter_ok: BoolArray | None = None  # (B,) eq 17 held with the applied command

    @staticmethod
    def from_trace(command: FloatArray, trace: Trace) -> TickCommands:
        """The commands a navigator (or the DWA planner) returned with its trace."""
        unfiltered = np.empty((command.shape[0], 2))  # np.stack's numbers, without its cost
        unfiltered[:, 0], unfiltered[:, 1] = trace.v_unfiltered, trace.w_unfiltered
        return TickCommands(command, trace.events, trace.stability_ok, trace.filter_code,
                            unfiltered, trace.filter_stability_ok)

    @staticmethod
    def unreported(command: FloatArray) -> TickCommands:
        """Commands with no navigator report (a stop for a missed tick): no event, nothing
        violated, the safety layer let them through."""
        b = command.shape[0]
        return TickCommands(command, np.zeros(b, dtype=np.int64), np.ones(b, dtype=bool),
                            np.zeros(b, dtype=np.int64), command, np.ones(b, dtype=bool))

    @staticmethod
    def concat(parts: Sequence[TickCommands]) -> TickCommands:
        """Rows of several TickCommands stacked (a world gathering its robots' commands)."""
        def stack(name: str) -> Any:
            values = [getattr(p, name) for p in parts]
            if all(v is None for v in values):
                return None
            if any(v is None for v in values):
                raise ValueError(f"TickCommands.concat: {name} reported for some rows only")
            return np.concatenate(values)
        return TickCommands(*(stack(f.name) for f in dataclasses.fields(TickCommands)))


@dataclass(frozen=True)
class WorldState:
    """What changes in a batch world from tick to tick (row b = robot b of the WorldModel)."""

    tick: int
    pose: FloatArray  # (B, 3) at t = tick dt
    # (B, 2) what the vehicles applied over the last tick. None: unknown (MAVLink mode, the
    # autopilot drives): no plant to step, and every contact counts as a collision.
    actuated: FloatArray | None
    discovered: BoolArray  # (B, O), (B, O + B) in a crowd: known to `truth` perception
    metrics: MetricsAccumulator
    outcome: IntArray  # (B,) RUNNING, or the outcome the episode ended with (kept after)
    ended_tick: IntArray  # (B,) the tick the episode ended on; -1 while running

    @property
    def batch(self) -> int:
        return int(self.pose.shape[0])

    @property
    def running(self) -> BoolArray:
        running: BoolArray = self.outcome == RUNNING
        return running

    @property
    def ended_now(self) -> BoolArray:
        """The rows whose episode ended on this tick."""
        now: BoolArray = self.ended_tick == self.tick
        return now

    def take(self, index: IntArray) -> WorldState:
        return WorldState(self.tick, self.pose[index],
                          None if self.actuated is None else self.actuated[index],
                          self.discovered[index], self.metrics.take(index), self.outcome[index],
                          self.ended_tick[index])

    def summary(self, row: int, dt_s: float) -> dict[str, Any]:
        """The metrics of row's ended episode (result.json's `metrics`)."""
        outcome = int(self.outcome[row])
        return self.metrics.summary(row, int(self.ended_tick[row]) * dt_s, outcome == REACHED,
                                    outcome in (COLLISION, STRUCK))


def initial_state(world: WorldModel, window_ticks: int | None = None) -> WorldState:
    """Every robot at its start, standing still, nothing discovered, before tick 0 is observed.
    `window_ticks`: the metrics' switch window (default 1 s of ticks)."""
    b = world.batch
    window = max(1, round(1.0 / world.dt_s)) if window_ticks is None else window_ticks
    return WorldState(tick=0, pose=world.starts.copy(), actuated=np.zeros((b, 2)),
                      discovered=world.initial_discovered(),
                      metrics=MetricsAccumulator.zeros(b, window),
                      outcome=np.full(b, RUNNING, dtype=np.int64),
                      ended_tick=np.full(b, -1, dtype=np.int64))


def world_observe(world: WorldModel, state: WorldState,
                  rngs: Sequence[np.random.Generator] | None = None,
                  exact_clearance: BoolArray | None = None,
                  t_s: float | None = None) -> tuple[WorldState, Observation]:
    """Step 3 of the module docstring at `state.tick` (at t = tick dt, or `t_s`).

    `rngs`: one generator per row; each running robot's scan draws its noise and dropout from
    its own (None: no scans). `exact_clearance` (B,): the rows whose clearance must be exact
    (recorded in a trace); the others get the exact value only where it can lower their
    running minimum, else a lower bound above it (the metrics and the outcome are the same
    either way, and a large batch is much cheaper). None: exact everywhere."""
    t = state.tick * world.dt_s if t_s is None else t_s
    below = (None if exact_clearance is None
             else np.where(exact_clearance, np.inf, state.metrics.min_clearance_m))
    obs = observe(world, state.pose, t, state.discovered, state.actuated, below)
    # An ended episode's figures are final: its clearance no longer counts, its outcome stays.
    floats, outcome, ended_tick = (state.metrics.floats.copy(), state.outcome.copy(),
                                   state.ended_tick.copy())
    wk.account_observation(floats, outcome, ended_tick, np.ascontiguousarray(state.pose),
                           obs.clearance_m, obs.outcome, state.tick)
    metrics = MetricsAccumulator(floats, state.metrics.ints)
    if rngs is not None:
        if len(rngs) != state.batch:
            raise ValueError(f"world_observe: {len(rngs)} generators for {state.batch} robots")
        # Every running robot's exact ranges in one compiled call, then each robot's noise
        # from its own generator.
        rows = np.nonzero(outcome == RUNNING)[0]
        angles = world.sensor.angles_rad
        exact = cast_rays(state.pose[rows], angles, obs.shapes.take(rows))
        scans: list[Scan | None] = [None] * state.batch
        for k, b in enumerate(rows.tolist()):
            scans[b] = noisy_scan(state.pose[b], t, exact[k], world.sensor, rngs[b], angles)
        obs = dataclasses.replace(obs, scans=tuple(scans))
    return WorldState(state.tick, state.pose, state.actuated, obs.discovered, metrics, outcome,
                      ended_tick), obs


def account_commands(state: WorldState, commands: TickCommands) -> WorldState:
    """Step 1: the commands of this tick into the metrics (smoothness, events, safety layer)."""
    metrics = state.metrics.command(commands.command, commands.events, commands.stability_ok,
                                    commands.filter_code, commands.unfiltered,
                                    commands.filter_ok)
    return WorldState(state.tick, state.pose, state.actuated, state.discovered, metrics,
                      state.outcome, state.ended_tick)


def world_reset(world: WorldModel, rngs: Sequence[np.random.Generator] | None = None,
                exact_clearance: BoolArray | None = None) -> tuple[WorldState, Observation]:
    """Tick 0: every robot at its start, observed (see `world_observe` for the arguments)."""
    return world_observe(world, initial_state(world), rngs, exact_clearance)


def world_tick(world: WorldModel, state: WorldState, commands: TickCommands,
               rngs: Sequence[np.random.Generator] | None = None,
               exact_clearance: BoolArray | None = None) -> tuple[WorldState, Observation]:
    """One tick k -> k + 1 for every robot: account the commands of tick k, drive the plant
    over dt, observe the world at tick k + 1 (see the module docstring and `world_observe`).
    Rows whose episode has ended still drive (a crowd's ended robot is sent a stop and stays
    an obstacle of the others); their outcome and figures stay those they ended with."""
    previous = state.actuated
    if previous is None:
        raise ValueError("world_tick drives the plant, but this state has no applied commands "
                         "(a world whose vehicle is driven outside only observes: use "
                         "world_observe)")
    metrics = account_commands(state, commands).metrics
    pose, actuated = integrate(state.pose, commands.command, previous, world.robot, world.dt_s)
    state = WorldState(state.tick + 1, pose, actuated, state.discovered, metrics, state.outcome,
                       state.ended_tick)
    return world_observe(world, state, rngs, exact_clearance)
