"""One implementation over the batch axis: a robot stepped alone gives, bit for bit, what the
same robot gives inside a batch of varied robots (other families, modes, obstacles, scans),
on every tick of a closed loop, in the command, every trace field and every state field."""

from __future__ import annotations

import dataclasses

import numpy as np

from lcnav.bench import make_scenario
from lcnav_core.navigator import NavigatorParams, NavigatorState, navigator_step
from lcnav_core.sim import build_world
from lcnav_core.world_tick import TickCommands, world_reset, world_tick

FAMILIES = ("random", "clutter", "walls", "movers", "narrow", "near-target")


def _same(a: object, b: object) -> bool:
    """Bit for bit: equal values and dtypes (nan equal to nan), through the caches' nested
    dataclasses and tuples (a plan's grid is a NamedTuple, None before the first); fields
    out of the comparison (compare=False: where a plan's arrays are in memory) skipped."""
    if dataclasses.is_dataclass(a) and dataclasses.is_dataclass(b):
        return all(_same(getattr(a, f.name), getattr(b, f.name))
                   for f in dataclasses.fields(a) if f.compare)
    if a is None or b is None:
        return a is b
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    x, y = np.asarray(a), np.asarray(b)
    return x.dtype == y.dtype and x.shape == y.shape and bool(
        np.all((x == y) | ((x != x) & (y != y))))


def _check_row(batch_out: tuple[object, ...], alone_out: tuple[object, ...], row: int,
               tick: int) -> None:
    command, state, trace = batch_out
    command_1, state_1, trace_1 = alone_out
    assert _same(np.asarray(command)[row:row + 1], command_1), f"tick {tick}: command"
    for obj, obj_1, kind in ((trace, trace_1, "trace"), (state, state_1, "state")):
        for f in dataclasses.fields(obj):  # type: ignore[arg-type]
            value, value_1 = getattr(obj, f.name), getattr(obj_1, f.name)
            # The caches (groups, plan) have a take(); the per-robot arrays a row.
            mine = value.take(np.array([row])) if hasattr(value, "take") and not isinstance(
                value, np.ndarray) else value[row:row + 1]
            assert _same(mine, value_1), f"tick {tick}: {kind}.{f.name}"


def test_a_robot_alone_equals_itself_in_a_varied_batch() -> None:
    scenarios = [make_scenario(i, 10, 3, ("ellipse",), family)
                 for i, family in enumerate(FAMILIES)]
    params = NavigatorParams()
    world = build_world(scenarios, params.chain_link_m)
    rngs = [np.random.default_rng([7, i]) for i in range(world.batch)]
    world_state, obs = world_reset(world, rngs)
    batch = world.batch
    # Paired modes differ per robot, as in `lcnav bench`.
    adaptive = np.arange(batch) % 3 != 0
    safety = np.arange(batch) % 3 == 2
    state = NavigatorState.initial(batch)
    alone = [NavigatorState.initial(1) for _ in range(batch)]
    alive = np.arange(batch)
    checked = avoiding = planning = 0
    for tick in range(600):
        keep = np.nonzero(~world_state.ended_now)[0]
        if keep.size < alive.size:
            alive, state = alive[keep], state.take(keep)
            world, world_state, obs = world.take(keep), world_state.take(keep), obs.take(keep)
            rngs = [rngs[k] for k in keep]
            alone = [alone[k] for k in keep]
            adaptive, safety = adaptive[keep], safety[keep]
        if not alive.size:
            break
        seen = obs.truth_view(world)
        points = np.zeros((alive.size, world.sensor.beams, 2))
        hits = np.zeros((alive.size, world.sensor.beams), dtype=bool)
        for row, scan in enumerate(obs.scans):
            assert scan is not None
            pts = scan.points_world()
            points[row, :len(pts)], hits[row, :len(pts)] = pts, True
        out = navigator_step(state, world_state.pose, seen, world.targets, params,
                             (adaptive, safety), points, hits)
        for row in range(alive.size):
            r = np.array([row])
            out_1 = navigator_step(alone[row], world_state.pose[r], seen.take(r),
                                   world.targets[r], params, (adaptive[r], safety[r]),
                                   points[r], hits[r])
            _check_row(out, out_1, row, tick)
            alone[row] = out_1[1]
            checked += 1
        command, state, trace = out
        avoiding += int(np.sum(trace.controller == 1))
        planning += sum(grid is not None for grid in state.plan.grids)
        world_state, obs = world_tick(world, world_state, TickCommands.from_trace(command, trace),
                                      rngs)
    # The loop exercised the method: many robot-ticks, a good share of them avoiding, and
    # the walls' robot on a plan (lcnav_core.plan).
    assert checked > 1500 and avoiding > 300 and planning > 50, (checked, avoiding, planning)
