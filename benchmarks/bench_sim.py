"""Ticks per second of `lcnav sim` (one robot, one process) and where a tick goes.

    .venv/bin/python benchmarks/bench_sim.py [--scenario default] [--repeat 5]

A tick is one world tick (`lcnav_core.world_tick.world_tick`: the plant, the movers,
clearance and outcome, discovery, the metrics; the scan too under `estimated` perception),
perception, one navigator step and the trace recording: what `lcnav_core.sim.run_one` (the
`lcnav sim` command) runs, timed whole, `--repeat` runs, medians.

The per-part costs come from a second set of runs with the parts wrapped in timers (in
`lcnav_core.sim`'s and `lcnav_core.world_tick`'s namespaces; the wrapper costs ~0.2 us per call
and is taken off with a wrapped no-op): the world tick and, inside it, the plant (`integrate`),
the observation (`observe`: movers, clearance, outcome, discovery), the metrics
(`account_commands` and `MetricsAccumulator.observe`); perception (`Observation.truth_view` or
the estimator); the navigator step (`navigator_step`); the trace (`_record`); the rest is the
loop itself.

Each figure is printed beside its goal (issue 15: `lcnav sim` >= 5,000 ticks/s, the world's
part of a tick <= 100 us, the navigator's <= 50 us), and beside a floor measured in the same
run: the machine's cost of one small numpy call (`np.add` on two 3-element arrays), so a run on
a loaded machine shows as such. Never a test: wall-clock figures depend on the machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np

import lcnav_core.metrics as metrics_mod
import lcnav_core.sim as sim_mod
import lcnav_core.world_tick as tick_mod
from lcnav_core.scenario import load_scenario

GOAL_TICKS_PER_S = 5000.0
GOAL_WORLD_US = 100.0
GOAL_NAVIGATOR_US = 50.0
# The parts are timed in this thread's CPU time: on a shared machine the wall clock also
# counts the time the process waited for a core.
CLOCK = time.thread_time


def numpy_call_us() -> float:
    """The floor: one small numpy call, median of 7 x 20,000."""
    a, b = np.zeros(3), np.ones(3)
    runs = []
    for _ in range(7):
        t0 = CLOCK()
        for _ in range(20_000):
            np.add(a, b)
        runs.append((CLOCK() - t0) / 20_000)
    return 1e6 * statistics.median(runs)


def sim_rate(scenario: Any, perception: str) -> tuple[float, float, int]:
    """Ticks per second of wall time and of this thread's CPU time, and the ticks."""
    t0, c0 = time.perf_counter(), time.thread_time()
    r = sim_mod.run_one(scenario, perception=perception)
    wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
    return r.metrics["ticks"] / wall, r.metrics["ticks"] / cpu, int(r.metrics["ticks"])


def timed_parts(scenario: Any, perception: str) -> tuple[dict[str, float], float, int]:
    """One run_one with its parts wrapped: seconds per part, the run's wall, its ticks."""
    spent: dict[str, float] = defaultdict(float)
    patches: list[tuple[Any, str, Any]] = []

    def wrap(owner: Any, name: str, part: str) -> None:
        fn = getattr(owner, name)

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = CLOCK()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[part] += CLOCK() - t0

        patches.append((owner, name, fn))
        setattr(owner, name, timed)

    wrap(sim_mod, "world_tick", "world tick")
    wrap(sim_mod, "world_reset", "world tick")
    wrap(tick_mod, "integrate", "  plant")
    wrap(tick_mod, "observe", "  observe (movers, clearance, outcome, discovery)")
    wrap(tick_mod, "account_commands", "  metrics")
    wrap(metrics_mod.MetricsAccumulator, "observe", "  metrics")
    wrap(sim_mod.Observation, "truth_view", "perception")
    wrap(sim_mod, "_estimated", "perception")
    wrap(sim_mod, "navigator_step", "navigator step")
    wrap(sim_mod, "_record", "trace")
    try:
        t0 = CLOCK()
        r = sim_mod.run_one(scenario, perception=perception)
        wall = CLOCK() - t0
    finally:
        for owner, name, fn in reversed(patches):
            setattr(owner, name, fn)
    return dict(spent), wall, int(r.metrics["ticks"])


def wrapper_cost_s() -> float:
    """What one wrapped call adds (the timer pair and the call)."""
    def noop() -> None:
        return None

    spent = [0.0]

    def timed() -> None:
        t0 = CLOCK()
        try:
            return noop()
        finally:
            spent[0] += CLOCK() - t0

    n = 20_000
    t0 = CLOCK()
    for _ in range(n):
        timed()
    t1 = CLOCK()
    for _ in range(n):
        noop()
    t2 = CLOCK()
    return max(0.0, ((t1 - t0) - (t2 - t1)) / n)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="default")
    p.add_argument("--perception", choices=("truth", "estimated"), default="truth")
    p.add_argument("--repeat", type=int, default=5)
    args = p.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}, numpy {np.__version__}; load average "
          f"{os.getloadavg()[0]:.2f}")
    scenario = load_scenario(args.scenario)
    sim_mod.run_one(scenario, perception=args.perception)  # compile, warm the caches
    floor_us = numpy_call_us()
    rates = [sim_rate(scenario, args.perception) for _ in range(args.repeat)]
    ticks = rates[0][2]
    print(f"floor: one small numpy call {floor_us:.2f} us (a quiet machine: ~0.5-1 us)")
    for k, clock in ((0, "wall"), (1, "CPU")):
        rate = statistics.median(r[k] for r in rates)
        print(f"lcnav sim {args.scenario} ({args.perception}), {clock} time: {ticks} ticks, "
              f"median {rate:,.0f} ticks/s = {1e6 / rate:.1f} us per tick over {args.repeat} "
              f"runs (goal >= {GOAL_TICKS_PER_S:,.0f}: {rate / GOAL_TICKS_PER_S:.2f} x goal; "
              f"{1e6 / rate / floor_us:.0f} numpy calls' worth per tick)")

    parts: dict[str, list[float]] = defaultdict(list)
    walls = []
    overhead = wrapper_cost_s()
    calls: Callable[[str], int] = lambda part: 0 if part.startswith("  ") else 1  # noqa: E731
    for _ in range(args.repeat):
        spent, wall, n = timed_parts(scenario, args.perception)
        walls.append(wall / n)
        for part, s in spent.items():
            parts[part].append(s / n - calls(part) * overhead)
    tick_us = 1e6 * statistics.median(walls)
    print(f"per tick, parts timed in CPU time (medians of {args.repeat} runs; {tick_us:.1f} us "
          f"per tick with the timers):")
    known = 0.0
    goals = {"world tick": GOAL_WORLD_US, "navigator step": GOAL_NAVIGATOR_US}
    for part in ("world tick", "  plant", "  observe (movers, clearance, outcome, discovery)",
                 "  metrics", "perception", "navigator step", "trace"):
        if part not in parts:
            continue
        us = 1e6 * statistics.median(parts[part])
        if not part.startswith("  "):
            known += us
        goal = goals.get(part)
        beside = f"  (goal <= {goal:.0f} us: {us / goal:.2f} x goal)" if goal else ""
        print(f"  {part:50s} {us:8.1f} us{beside}")
    print(f"  {'rest (the loop in lcnav_core.sim)':50s} {tick_us - known:8.1f} us")


if __name__ == "__main__":
    main()
