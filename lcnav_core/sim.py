"""The in-process simulator: world + perception + navigator, batched over episodes.

One tick k (t = k dt) of an episode, in this order, everywhere (here, in `lcnav bench` and in
the distributed stack, whose world service calls the same `lcnav_core.world_tick`):

1. the world at t (`world_tick`, `world_reset` for k = 0): obstacle shapes moved to t, the
   outcome on the current pose: collision (the disc overlaps a true shape), reached
   (0 < d <= R_T), or timeout (t >= timeout_s); an ended episode takes no more ticks;
2. perception: `truth` (discovered surrounding ellipses) or `estimated` (the world's scan ->
   the estimator);
3. `navigator_step` -> the command;
4. `world_tick`: the metrics, the plant over dt (`limit_command`, `unicycle_step`) and the
   world at t + dt.

The world's names (`WorldModel`, `build_world`, `observe`, `OUTCOMES`, ...) are also importable
from here, where they lived first.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lcnav_core.dwa import DwaParams, dwa_step
from lcnav_core.errors import LcnavInputError
from lcnav_core.navigator import NavigatorParams, NavigatorState, Obstacles, Trace, navigator_step
from lcnav_core.perception import TrackTuple, obstacles_from_tracks
from lcnav_core.scan import Scan
from lcnav_core.scenario import Scenario
from lcnav_core.world_tick import (
    COLLISION,
    OUTCOMES,
    REACHED,
    ROBOT_ID_BASE,
    RUNNING,
    STRUCK,
    TIMEOUT,
    Observation,
    TickCommands,
    WorldModel,
    build_crowd,
    build_world,
    integrate,
    observe,
    outcome_of,
    world_reset,
    world_tick,
)

__all__ = [  # this module's own, and the world's names callers import from here
    "COLLISION", "OUTCOMES", "REACHED", "ROBOT_ID_BASE", "RUNNING", "STRUCK", "TIMEOUT",
    "TRACE_FIELDS", "EpisodeResult", "Observation", "Perceiver", "WorldModel", "build_crowd",
    "build_world", "integrate", "observe", "outcome_of", "run_crowd", "run_episodes", "run_one",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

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
    # The modes of a bench batch share a few parameter objects: each distinct one checked once.
    distinct = {id(p): p for p in per_episode}.values()
    if len(per_episode) != batch or any(
            dataclasses.replace(p, adaptive=True, safety=True) != base for p in distinct):
        raise LcnavInputError("run_episodes: one parameter set per episode, differing only in "
                              "adaptive and safety")
    adaptive = np.array([p.adaptive for p in per_episode])
    safety = np.array([p.safety for p in per_episode])
    params = base
    dt = params.dt_s
    if world.dt_s != dt:  # the navigator's tick is the world's
        world = dataclasses.replace(world, dt_s=dt)
    state = NavigatorState.initial(batch)
    alive = np.arange(batch)  # original episode index of each row still running
    outcome = np.full(batch, RUNNING, dtype=np.int64)
    final_pose = np.zeros((batch, 3))
    final_metrics: list[dict[str, Any] | None] = [None] * batch
    record_set = set(record)
    recording = np.zeros(batch, dtype=bool)  # by episode
    recording[list(record_set)] = True
    # Per recorded episode, one row of TRACE_FIELDS per tick (made lists at the end).
    rows: dict[int, list[list[Any]]] = {i: [] for i in record_set}
    estimators: dict[int, Any] = {}
    chain_cell_m = 0.0
    rngs = [np.random.default_rng([seeds[i], 1]) for i in range(batch)]
    if perception == "estimated":
        from lcnav_core import estimation

        est_params = estimator_params or estimation.EstimatorParams()
        estimators = {i: estimation.initial_state() for i in range(batch)}
        # lcnav: long tracks as chains of links, as truth perception's long shapes.
        chain_cell_m = estimation.chain_cell_for(base)
    elif perception != "truth":
        raise LcnavInputError(f"perception must be one of truth, estimated; got {perception!r}")

    def scan_rngs() -> list[np.random.Generator] | None:  # only `estimated` perception scans
        return [rngs[int(ep)] for ep in alive] if estimators else None

    def per_row() -> tuple[tuple[NDArray[np.bool_], NDArray[np.bool_]], NDArray[np.bool_],
                           list[tuple[int, int]], list[np.random.Generator] | None]:
        """What follows the rows still running: the modes' switches, the recorded rows
        (mask, and (row, episode) pairs) and the scan generators; made again only when an
        episode ends."""
        recorded = recording[alive]
        return ((adaptive[alive], safety[alive]), recorded,
                [(int(r), int(alive[r])) for r in np.nonzero(recorded)[0]], scan_rngs())

    switches, recorded, recorded_rows, generators = per_row()
    # Exact clearances only where they can lower an episode's minimum, and in the traces.
    world_state, obs = world_reset(world, generators, recorded)
    while True:
        ended = world_state.ended_now
        if np.any(ended):
            for row in np.nonzero(ended)[0]:
                ep = int(alive[row])
                outcome[ep] = world_state.outcome[row]
                final_pose[ep] = world_state.pose[row]
                final_metrics[ep] = world_state.summary(int(row), dt)
            if progress:
                progress(int(np.sum(ended)))
            keep = np.nonzero(~ended)[0]
            alive, state = alive[keep], state.take(keep)
            world, world_state, obs = world.take(keep), world_state.take(keep), obs.take(keep)
            if not alive.size:
                break
            switches, recorded, recorded_rows, generators = per_row()

        t, pose = world_state.tick * dt, world_state.pose
        scan_points = scan_valid = None
        if perception == "truth":
            seen = obs.truth_view(world)
        else:
            seen, scan_points, scan_valid = _estimated(alive, obs.scans, world, estimators,
                                                       est_params, chain_cell_m)

        if planner is None:
            command, state, trace = navigator_step(state, pose, seen, world.targets, params,
                                                   switches, scan_points, scan_valid)
        else:
            assert world_state.actuated is not None
            command, trace = dwa_step(pose, world_state.actuated, seen, world.targets,
                                      world.robot, dt, planner)
        for recorded_row, episode in recorded_rows:
            rows[episode].append(_record(recorded_row, t, pose, trace, obs.clearance_m))
        world_state, obs = world_tick(world, world_state, TickCommands.from_trace(command, trace),
                                      generators, recorded)

    traces = {ep: _trace_lists(ticks) for ep, ticks in rows.items()}
    results = []
    # asdict of one parameter set costs ~0.3 ms: once per distinct set, a copy per episode.
    as_dicts = {id(p): _params_dict(p) for p in distinct}
    for ep in range(batch):
        metrics = final_metrics[ep]
        assert metrics is not None
        results.append(EpisodeResult(
            outcome=OUTCOMES[int(outcome[ep])], metrics=metrics,
            final_pose=[float(v) for v in final_pose[ep]], seed=int(seeds[ep]),
            params=dict(as_dicts[id(per_episode[ep])]), trace=traces.get(ep)))
    return results


def _estimated(alive: IntArray, scans: Sequence[Scan | None], world: WorldModel,
               estimators: dict[int, Any], est_params: Any, chain_cell_m: float,
               ) -> tuple[Obstacles, FloatArray, NDArray[np.bool_]]:
    """`estimated` perception for every running robot: the world's scan into its estimator,
    its walls as links on a `chain_cell_m` grid (`estimation.chained_tracks`; 0: off).
    Also the scans' hits in the world frame (B, N, 2) and their mask, for the safety layer."""
    from lcnav_core import estimation  # only `estimated` perception needs it

    per_robot: list[Sequence[TrackTuple]] = []
    points = np.zeros((alive.size, world.sensor.beams, 2))
    hits = np.zeros((alive.size, world.sensor.beams), dtype=bool)
    for row, ep in enumerate(alive):
        scan = scans[row]
        assert scan is not None  # every running robot has one
        estimators[int(ep)], found = estimation.estimator_step(estimators[int(ep)], scan,
                                                               est_params)
        per_robot.append(estimation.chained_tracks(estimators[int(ep)], found, chain_cell_m))
        pts = scan.points_world()
        points[row, :len(pts)], hits[row, :len(pts)] = pts, True
    return obstacles_from_tracks(per_robot), points, hits


def _record(row: int, t: float, pose: FloatArray, tr: Trace,
            clearance: FloatArray) -> list[Any]:
    """One tick of a recorded episode: its values of TRACE_FIELDS, in that order."""
    return [t, pose[row, 0], pose[row, 1], pose[row, 2], tr.v_nominal[row], tr.w_nominal[row],
            tr.v[row], tr.w[row], tr.g_v[row], tr.g_w[row], tr.horizon_s[row], tr.lyapunov[row],
            tr.theta_d[row], tr.theta_d_dot[row], tr.theta_e[row], tr.controller[row],
            tr.avoided_id[row], tr.direction[row], tr.phase[row], tr.events[row],
            tr.stability_ok[row], clearance[row], tr.delta_m[row], tr.cycle_axes[row, 0],
            tr.cycle_axes[row, 1], tr.v_unfiltered[row], tr.w_unfiltered[row],
            tr.filter_code[row], tr.h_min_m[row]]


def _trace_lists(ticks: list[list[Any]]) -> dict[str, list[float]]:
    """A recorded episode's ticks as result.json's trace: a list per field, floats (exact
    conversions of the recorded numbers), booleans for boolean fields, and +-inf as +-1e9
    (JSON has no inf; the sign kept: no obstacle is clearance +inf, not a collision)."""
    out: dict[str, list[float]] = {}
    for k, name in enumerate(TRACE_FIELDS):
        column = [tick[k] for tick in ticks]
        if column and isinstance(column[0], (bool, np.bool_)):
            out[name] = [bool(v) for v in column]
            continue
        values = np.array(column, dtype=np.float64)
        out[name] = np.where(np.isinf(values), np.copysign(1e9, values), values).tolist()
    return out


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
    if world.dt_s != dt:
        world = dataclasses.replace(world, dt_s=dt)
    state = NavigatorState.initial(n)
    metrics: list[dict[str, Any] | None] = [None] * n
    final = np.zeros((n, 3))
    world_state, obs = world_reset(world)
    while True:
        for j in np.nonzero(world_state.ended_now)[0]:
            final[j] = world_state.pose[j]
            metrics[j] = world_state.summary(int(j), dt)
        running = world_state.running
        if not np.any(running):
            break
        command, state, trace = navigator_step(state, world_state.pose, obs.truth_view(world),
                                               world.targets, params)
        command = np.where(running[:, None], command, 0.0)
        world_state, obs = world_tick(world, world_state, TickCommands.from_trace(command, trace))
    return [EpisodeResult(outcome=OUTCOMES[int(world_state.outcome[j])], metrics=metrics[j] or {},
                          final_pose=[float(v) for v in final[j]], seed=seed,
                          params=_params_dict(params)) for j in range(n)]


def run_one(scenario: Scenario, seed: int = 0, perception: str = "truth",
            adaptive: bool = True, safety: bool = True, record: bool = True) -> EpisodeResult:
    """`lcnav sim`: one episode in one process, with its trace."""
    params = dataclasses.replace(scenario.navigator, adaptive=adaptive, safety=safety)
    return run_episodes([scenario], params, [seed], perception, record=(0,) if record else ())[0]
