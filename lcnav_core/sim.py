"""The in-process simulator: world + perception + navigator, batched over episodes.

One tick k (t = k dt) of an episode, in this order, everywhere (here, in `lcnav bench` and in
the distributed stack, whose world service calls these same functions):

1. the world at t: obstacle shapes moved to t (`WorldModel.at`);
2. outcome check on the current pose: collision (the disc overlaps a true shape), reached
   (0 < d <= R_T), or timeout (t >= timeout_s); an ended episode takes no more ticks;
3. perception: `truth` (discovered surrounding ellipses) or `estimated` (a scan -> estimator);
4. `navigator_step` -> the applied command;
5. the world integrates the command over dt (`limit_command`, `unicycle_step`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lcnav_core.chains import chain_links, link_id
from lcnav_core.dwa import DwaParams, dwa_step
from lcnav_core.errors import LcnavInputError
from lcnav_core.metrics import MetricsAccumulator
from lcnav_core.navigator import NavigatorParams, NavigatorState, Obstacles, Trace, navigator_step
from lcnav_core.perception import TrackTuple, discover, obstacles_from_tracks, truth_obstacles
from lcnav_core.scenario import ObstacleSpec, Scenario
from lcnav_core.world import (
    Motion,
    RobotParams,
    SensorParams,
    Shapes,
    limit_command,
    signed_clearance,
    take_scan,
    unicycle_step,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

OUTCOMES = ("running", "reached", "collision", "timeout", "struck_while_stopped")
RUNNING, REACHED, COLLISION, TIMEOUT, STRUCK = range(5)
# STRUCK: contact while the robot stood still (its last actuated speed 0). A still disc does
# not move (turning in place leaves it where it is), so something moved into it: a mover's
# collision, counted apart from the robot's own.


@dataclass(frozen=True)
class WorldModel:
    """The true worlds of a batch of episodes, at t = 0, and how their obstacles move."""

    shapes0: Shapes
    truth0: FloatArray  # (B, O, 5) surrounding ellipses, in scenario obstacle order
    truth_ids: IntArray  # (B, O)
    truth_valid: NDArray[np.bool_]
    targets: FloatArray  # (B, 3)
    starts: FloatArray  # (B, 3)
    # (row, truth index, shape kind, shape index, motion) of each moving obstacle
    movers: tuple[tuple[int, int, str, int, Motion], ...]
    robot: RobotParams
    sensor: SensorParams
    dt_s: float
    timeout_s: float
    crowd: bool = False  # the rows are robots of ONE world: each sees the others as obstacles

    @property
    def batch(self) -> int:
        return int(self.targets.shape[0])

    def at(self, t_s: float) -> tuple[Shapes, FloatArray, FloatArray]:
        """True shapes, surrounding ellipses (B, O, 5) and their velocities (B, O, 2) at t."""
        velocity = np.zeros((*self.truth0.shape[:2], 2))
        if not self.movers:
            return self.shapes0, self.truth0, velocity
        ellipses = self.shapes0.ellipses.copy()
        polygons = self.shapes0.polygons.copy()
        truth = self.truth0.copy()
        for row, ti, kind, si, motion in self.movers:
            offset, vel = motion.offset_and_velocity(t_s)
            truth[row, ti, :2] += offset
            velocity[row, ti] = vel
            if kind == "ellipse":
                ellipses[row, si, :2] += offset
            else:
                polygons[row, si] += offset
        shapes = Shapes(ellipses, self.shapes0.ellipse_valid, self.shapes0.ellipse_ids,
                        polygons, self.shapes0.polygon_valid, self.shapes0.polygon_ids)
        return shapes, truth, velocity

    def take(self, index: IntArray) -> WorldModel:
        remap = {int(old): new for new, old in enumerate(index)}
        movers = tuple((remap[r], ti, k, si, m) for r, ti, k, si, m in self.movers if r in remap)
        if self.crowd:
            raise ValueError("the robots of one world cannot be taken apart")
        return WorldModel(self.shapes0.take(index), self.truth0[index], self.truth_ids[index],
                          self.truth_valid[index], self.targets[index], self.starts[index], movers,
                          self.robot, self.sensor, self.dt_s, self.timeout_s)

    def initial_discovered(self) -> NDArray[np.bool_]:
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
        ie = ip = ti = 0
        for o, links in zip(s.obstacles, seen[row], strict=True):
            k = len(links)
            truth[row, ti:ti + k] = links
            truth_ids[row, ti:ti + k] = [o.id] if k == 1 else [link_id(o.id, j) for j in range(k)]
            truth_valid[row, ti:ti + k] = True
            if o.is_polygon:
                v = np.asarray(o.vertices)
                polygons[row, ip, : len(v)] = v
                polygons[row, ip, len(v):] = v[-1]  # pad by repeating the last vertex
                poly_valid[row, ip] = True
                poly_ids[row, ip] = o.id
                kind, si = "polygon", ip
                ip += 1
            else:
                ellipses[row, ie] = o.ellipse
                ell_valid[row, ie] = True
                ell_ids[row, ie] = o.id
                kind, si = "ellipse", ie
                ie += 1
            if o.motion.kind != "static":
                movers.append((row, ti, kind, si, o.motion))
            ti += k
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
               timeout_s: float, stopped: NDArray[np.bool_] | None = None) -> IntArray:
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
    """The world at the start of a tick: steps 1-2 of the module docstring, plus discovery."""

    shapes: Shapes
    truth: FloatArray  # (B, O, 5) surrounding ellipses at t
    truth_velocity: FloatArray  # (B, O, 2)
    clearance_m: FloatArray  # (B,)
    outcome: IntArray  # (B,) RUNNING / REACHED / COLLISION / TIMEOUT
    discovered: NDArray[np.bool_]  # (B, O) known to `truth` perception so far
    truth_ids: IntArray  # (B, O) obstacle ids (robots of a crowd: ROBOT_ID_BASE + row)

    def truth_view(self, world: WorldModel) -> Obstacles:
        return truth_obstacles(self.truth, self.truth_ids, self.truth_velocity, self.discovered)

    def take(self, index: IntArray) -> Observation:
        return Observation(self.shapes.take(index), self.truth[index],
                           self.truth_velocity[index], self.clearance_m[index],
                           self.outcome[index], self.discovered[index], self.truth_ids[index])


def observe(world: WorldModel, pose: FloatArray, t_s: float, discovered: NDArray[np.bool_],
            actuated: FloatArray | None = None,
            exact_below: FloatArray | None = None) -> Observation:
    """Steps 1-2 and discovery. `actuated` (B, 2) are the robots' current commands: in a
    crowd they give the robots' velocities as obstacles of the others, and a contact while
    the speed is 0 is STRUCK (see `outcome_of`). `exact_below` (B,):
    see `signed_clearance` (the clearance is exact only where it is below)."""
    shapes, truth, velocity = world.at(t_s)
    truth_ids, truth_valid = world.truth_ids, world.truth_valid
    if world.crowd:
        moving = actuated if actuated is not None else np.zeros((world.batch, 2))
        shapes, truth, velocity, truth_ids = _add_robots(world, shapes, truth, velocity, pose,
                                                         moving)
        truth_valid = np.concatenate([truth_valid, ~np.eye(world.batch, dtype=bool)], axis=1)
    clearance = signed_clearance(pose, shapes, world.robot, exact_below)
    stopped = None if actuated is None else actuated[:, 0] == 0.0
    outcome = outcome_of(pose, clearance, world.targets, t_s, world.timeout_s, stopped)
    discovered = discover(pose, truth, truth_valid, discovered, world.sensor.range_max_m)
    return Observation(shapes, truth, velocity, clearance, outcome, discovered, truth_ids)


def integrate(pose: FloatArray, command: FloatArray, previous: FloatArray, robot: RobotParams,
              dt_s: float) -> tuple[FloatArray, FloatArray]:
    """World step 5: the actuated command and the pose after dt."""
    actuated = limit_command(command, previous, robot, dt_s)
    return unicycle_step(pose, actuated, dt_s), actuated


TRACE_FIELDS = ("t_s", "x_m", "y_m", "theta_rad", "v_nominal", "w_nominal", "v", "w", "g_v", "g_w",
                "T_s", "V", "theta_d", "theta_d_dot", "theta_e", "controller", "avoided_id",
                "direction", "phase", "events", "stability_ok", "clearance_m", "delta_m",
                "cycle_a_m", "cycle_b_m", "v_unfiltered", "w_unfiltered", "filter_code",
                "h_min_m")


@dataclass
class EpisodeResult:
    """What one episode did (`result.json`)."""

    outcome: str
    metrics: dict[str, Any]
    final_pose: list[float]
    seed: int
    params: dict[str, Any]
    trace: dict[str, list[float]] | None = None
    obstacles_seen: list[dict[str, Any]] = field(default_factory=list)


Perceiver = Callable[[int, float, FloatArray, FloatArray, FloatArray], Obstacles]


def run_episodes(scenarios: Sequence[Scenario], params: NavigatorParams | Sequence[NavigatorParams],
                 seeds: Sequence[int], perception: str = "truth", record: Sequence[int] = (),
                 progress: Callable[[int], None] | None = None,
                 estimator_params: Any = None,
                 planner: DwaParams | None = None) -> list[EpisodeResult]:
    """Run a batch of episodes to their outcomes.

    `params` is one navigator parameter set, or one per episode differing at most in
    `adaptive` and `safety` (the modes `lcnav bench` pairs, run in one batch). `record` lists
    the episodes whose per-tick trace is kept. `progress(n)` is called with the number of
    episodes that ended on each tick. Finished episodes are dropped from the batch, so the
    cost follows the episodes still running. With `planner`, the dynamic-window baseline
    (`lcnav_core.dwa`) drives instead of the navigator, through the same world, perception,
    metrics and outcome checks.
    """
    per_episode = ([params] * len(scenarios) if isinstance(params, NavigatorParams)
                   else list(params))
    base = dataclasses.replace(per_episode[0], adaptive=True, safety=True)
    world = build_world(scenarios, base.chain_link_m if base.lcnav else 0.0)
    batch = world.batch
    if len(per_episode) != batch or any(
            dataclasses.replace(p, adaptive=True, safety=True) != base for p in per_episode):
        raise LcnavInputError("run_episodes: one parameter set per episode, differing only in "
                              "adaptive and safety")
    adaptive = np.array([p.adaptive for p in per_episode])
    safety = np.array([p.safety for p in per_episode])
    params = base
    dt = params.dt_s
    pose = world.starts.copy()
    actuated = np.zeros((batch, 2))
    state = NavigatorState.initial(batch)
    discovered = world.initial_discovered()
    acc = MetricsAccumulator.zeros(batch, max(1, round(1.0 / params.dt_s)))
    alive = np.arange(batch)  # original episode index of each row still running
    outcome = np.full(batch, RUNNING, dtype=np.int64)
    final_pose = np.zeros((batch, 3))
    final_metrics: list[dict[str, Any] | None] = [None] * batch
    record_set = set(record)
    traces: dict[int, dict[str, list[float]]] = {
        i: {f: [] for f in TRACE_FIELDS} for i in record_set}
    estimators: dict[int, Any] = {}
    rngs = {i: np.random.default_rng([seeds[i], 1]) for i in range(batch)}
    if perception == "estimated":
        from lcnav_core import estimation

        est_params = estimator_params or estimation.EstimatorParams()
        estimators = {i: estimation.initial_state() for i in range(batch)}
    elif perception != "truth":
        raise LcnavInputError(f"perception must be one of truth, estimated; got {perception!r}")

    tick = 0
    while alive.size:
        t = tick * dt
        # Exact clearances only where they can lower an episode's minimum (and in the traces).
        exact_below = np.where(np.isin(alive, list(record_set)), np.inf, acc.min_clearance_m)
        obs = observe(world, pose, t, discovered, actuated=actuated, exact_below=exact_below)
        shapes, clearance = obs.shapes, obs.clearance_m
        out_now, discovered = obs.outcome, obs.discovered
        ended = out_now != RUNNING
        acc = acc.observe(pose, clearance)
        if np.any(ended):
            for row in np.nonzero(ended)[0]:
                ep = int(alive[row])
                outcome[ep] = out_now[row]
                final_pose[ep] = pose[row]
                final_metrics[ep] = acc.summary(int(row), t, int(out_now[row]) == REACHED,
                                                   int(out_now[row]) in (COLLISION, STRUCK))
            if progress:
                progress(int(np.sum(ended)))
            keep = np.nonzero(~ended)[0]
            alive, pose, actuated, state, acc = (alive[keep], pose[keep], actuated[keep],
                                                 state.take(keep), acc.take(keep))
            world = world.take(keep)
            obs = obs.take(keep)
            shapes, clearance, discovered = obs.shapes, obs.clearance_m, obs.discovered
            if not alive.size:
                break

        scan_points = scan_valid = None
        if perception == "truth":
            seen = obs.truth_view(world)
        else:
            seen, scan_points, scan_valid = _estimated(alive, pose, t, shapes, world, estimators,
                                                       rngs, est_params)

        if planner is None:
            command, state, trace = navigator_step(state, pose, seen, world.targets, params,
                                                   (adaptive[alive], safety[alive]),
                                                   scan_points, scan_valid)
        else:
            command, trace = dwa_step(pose, actuated, seen, world.targets, world.robot, dt,
                                      planner)
        acc = acc.command_trace(command, trace)
        for row in np.nonzero(np.isin(alive, list(record_set)))[0] if record_set else ():
            _record(traces[int(alive[row])], int(row), t, pose, trace, clearance)
        pose, actuated = integrate(pose, command, actuated, world.robot, dt)
        tick += 1

    results = []
    for ep in range(batch):
        metrics = final_metrics[ep]
        assert metrics is not None
        results.append(EpisodeResult(
            outcome=OUTCOMES[int(outcome[ep])], metrics=metrics,
            final_pose=[float(v) for v in final_pose[ep]], seed=int(seeds[ep]),
            params=_params_dict(per_episode[ep]), trace=traces.get(ep)))
    return results


def _estimated(alive: IntArray, pose: FloatArray, t: float, shapes: Shapes, world: WorldModel,
               estimators: dict[int, Any], rngs: dict[int, np.random.Generator],
               est_params: Any) -> tuple[Obstacles, FloatArray, NDArray[np.bool_]]:
    """`estimated` perception for every running robot: a simulated scan into its estimator.
    Also the scans' hits in the world frame (B, N, 2) and their mask, for the safety layer."""
    from lcnav_core import estimation  # only `estimated` perception needs it

    per_robot: list[list[TrackTuple]] = []
    points = np.zeros((alive.size, world.sensor.beams, 2))
    hits = np.zeros((alive.size, world.sensor.beams), dtype=bool)
    for row, ep in enumerate(alive):
        scan = take_scan(pose[row], t, shapes.take(np.array([row])), world.sensor, rngs[int(ep)])
        estimators[int(ep)], found = estimation.estimator_step(estimators[int(ep)], scan,
                                                               est_params)
        per_robot.append([(tr.id, tr.ellipse, tr.velocity_m_s) for tr in found])
        pts = scan.points_world()
        points[row, :len(pts)], hits[row, :len(pts)] = pts, True
    return obstacles_from_tracks(per_robot), points, hits


def _record(trace: dict[str, list[float]], row: int, t: float, pose: FloatArray, tr: Trace,
            clearance: FloatArray) -> None:
    values = {
        "t_s": t, "x_m": pose[row, 0], "y_m": pose[row, 1], "theta_rad": pose[row, 2],
        "v_nominal": tr.v_nominal[row], "w_nominal": tr.w_nominal[row], "v": tr.v[row],
        "w": tr.w[row], "g_v": tr.g_v[row], "g_w": tr.g_w[row], "T_s": tr.horizon_s[row],
        "V": tr.lyapunov[row], "theta_d": tr.theta_d[row], "theta_d_dot": tr.theta_d_dot[row],
        "theta_e": tr.theta_e[row], "controller": tr.controller[row],
        "avoided_id": tr.avoided_id[row], "direction": tr.direction[row], "phase": tr.phase[row],
        "events": tr.events[row], "stability_ok": tr.stability_ok[row],
        "clearance_m": clearance[row], "delta_m": tr.delta_m[row],
        "cycle_a_m": tr.cycle_axes[row, 0], "cycle_b_m": tr.cycle_axes[row, 1],
        "v_unfiltered": tr.v_unfiltered[row], "w_unfiltered": tr.w_unfiltered[row],
        "filter_code": tr.filter_code[row], "h_min_m": tr.h_min_m[row],
    }
    for key, value in values.items():
        v = float(value) if not isinstance(value, (bool, np.bool_)) else bool(value)
        # JSON has no inf: keep the sign (no obstacle is clearance +inf, not a collision).
        trace[key].append(v if not (isinstance(v, float) and math.isinf(v))
                          else math.copysign(1e9, v))


def _params_dict(params: NavigatorParams) -> dict[str, Any]:
    return dataclasses.asdict(params)


def run_crowd(scenario: Scenario, robots: int, seed: int = 0,
              params: NavigatorParams | None = None) -> list[EpisodeResult]:
    """Several robots in ONE world (the crowd test of `lcnav up crowd --robots N`, in one
    process, truth perception): starts and targets from `crowd_placement`, each robot sees
    the others as moving circles. A robot whose episode ended stops where it is and stays an
    obstacle of the others. One EpisodeResult per robot."""
    from lcnav_core.scenario import crowd_placement

    params = params or scenario.navigator
    starts, targets = crowd_placement(scenario, robots)
    world = build_crowd(scenario, starts, targets)
    n, dt = world.batch, params.dt_s
    pose, actuated = world.starts.copy(), np.zeros((n, 2))
    state = NavigatorState.initial(n)
    discovered = world.initial_discovered()
    acc = MetricsAccumulator.zeros(n, max(1, round(1.0 / dt)))
    outcome = np.full(n, RUNNING, dtype=np.int64)
    metrics: list[dict[str, Any] | None] = [None] * n
    final = np.zeros((n, 3))
    tick = 0
    while np.any(outcome == RUNNING):
        t = tick * dt
        obs = observe(world, pose, t, discovered, actuated)
        discovered = obs.discovered
        running = outcome == RUNNING
        acc = acc.observe(pose, np.where(running, obs.clearance_m, np.inf))
        for j in np.nonzero(running & (obs.outcome != RUNNING))[0]:
            outcome[j] = obs.outcome[j]
            final[j] = pose[j]
            metrics[j] = acc.summary(int(j), t, int(outcome[j]) == REACHED,
                                     int(outcome[j]) in (COLLISION, STRUCK))
        running = outcome == RUNNING
        command, state, trace = navigator_step(state, pose, obs.truth_view(world),
                                               world.targets, params)
        command = np.where(running[:, None], command, 0.0)
        acc = acc.command_trace(command, trace)
        pose, actuated = integrate(pose, command, actuated, world.robot, dt)
        tick += 1
    return [EpisodeResult(outcome=OUTCOMES[int(outcome[j])], metrics=metrics[j] or {},
                          final_pose=[float(v) for v in final[j]], seed=seed,
                          params=_params_dict(params)) for j in range(n)]


def run_one(scenario: Scenario, seed: int = 0, perception: str = "truth",
            adaptive: bool = True, safety: bool = True, record: bool = True) -> EpisodeResult:
    """`lcnav sim`: one episode in one process, with its trace."""
    params = dataclasses.replace(scenario.navigator, adaptive=adaptive, safety=safety)
    return run_episodes([scenario], params, [seed], perception, record=(0,) if record else ())[0]
