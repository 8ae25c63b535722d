"""Cost of one navigator step (SPEC §3 steps 1-15) for one robot and per robot in a batch.

    .venv/bin/python benchmarks/bench_navigator.py [--repeat 5]

The state is taken from the middle of the default scenario's run (avoidance active), so the
step does the whole limit-cycle computation, and, the scene having a wall, lcnav's plan over
known walls (lcnav_core.plan; "lcnav-noplan" is the step without it). Medians of repeated
timings of this process's CPU time (less sensitive than the wall clock to other jobs on a
shared machine, though not immune), for the printed method (`paper`) and for lcnav's
(safety layer, groups, movers, dwell, plan), with their ratio. Each figure is printed beside
its goal (issue 15): one robot <= 50 us per step, and a batch no slower per robot than the
numpy formulation the compiled kernel replaced (BEFORE_US_PER_ROBOT, measured on this
machine before the change, when lcnav had no plan). Ratios, never asserts.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import time

import numpy as np

from lcnav_core.navigator import NavigatorState, navigator_step
from lcnav_core.scenario import load_scenario
from lcnav_core.sim import build_world, observe, run_one

GOAL_ONE_ROBOT_US = 50.0  # issue 15: one navigator step for one robot
# CPU us per robot of the numpy formulation (main at 3fb8070, before the compiled kernel) in
# this bench's state, on x86_64 AMD EPYC, 2 cores, Python 3.11.7, numpy 2.4.6, 2026-12-17,
# timed interleaved with the kernel in one process (medians of 7, load average 6-8 from
# other jobs: the kernel then took 27.7 / 56.2 us for one robot, 2.16 / 3.76 us per robot in
# a batch of 1000). Quiet, the issue measured 396 us (wall) for one robot and 2.45 us per
# robot in a batch of 1000, the printed method.
BEFORE_US_PER_ROBOT = {
    ("paper", 1): 876.0, ("lcnav", 1): 1494.0, ("paper", 1000): 6.15, ("lcnav", 1000): 7.99,
}


VARIANTS = {"paper": {"method": "paper"}, "lcnav": {}, "lcnav-noplan": {"plan_cell_m": 0.0}}


def timed(fn, n: int) -> float:  # type: ignore[no-untyped-def]
    fn()
    t0 = time.process_time()
    for _ in range(n):
        fn()
    return (time.process_time() - t0) / n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=5)
    args = p.parse_args()
    scenario = load_scenario("default")
    trace = run_one(scenario).trace
    assert trace is not None
    k = next(i for i, c in enumerate(trace["controller"]) if c == 1) + 40
    pose1 = np.array([[trace["x_m"][k], trace["y_m"][k], trace["theta_rad"][k]]])
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}, numpy {np.__version__}, load average "
          f"{os.getloadavg()[0]:.1f}")
    for batch in (1, 100, 1000):
        world = build_world([scenario] * batch)
        pose = np.repeat(pose1, batch, axis=0)
        # Every truth slot discovered: a long shape is a chain of several (lcnav_core.chains).
        obs = observe(world, pose, trace["t_s"][k], np.ones_like(world.truth_valid))
        view = obs.truth_view(world)
        state = NavigatorState.initial(batch, v0_m_s=trace["v"][k - 1])
        n = max(20, 2000 // batch)
        medians = {}
        for method, change in VARIANTS.items():
            params = dataclasses.replace(scenario.navigator, **change)
            # One tick first: lcnav's groups are cached in the state between ticks, as in a run.
            warm = navigator_step(state, pose, view, world.targets, params)[1]
            warm = dataclasses.replace(warm, **{f: getattr(state, f) for f in (
                "controller", "avoided_id", "direction", "phase", "growth_m", "avoided_ellipse",
                "target", "v_applied", "w_applied", "g_v", "g_w", "amp_v", "amp_w", "started",
                "held_s")})

            def step(state=warm, pose=pose, view=view, targets=world.targets,  # type: ignore[no-untyped-def]
                     params=params):
                return navigator_step(state, pose, view, targets, params)

            medians[method] = statistics.median(timed(step, n) for _ in range(args.repeat))
        for method, med in medians.items():
            per_robot_us = 1e6 * med / batch
            line = (f"batch {batch:5d} {method:12s}: {1e6 * med:9.1f} CPU us per step, "
                    f"{per_robot_us:7.2f} us per robot, {batch / med:10.0f} robot-steps/s")
            if batch == 1:
                goal = GOAL_ONE_ROBOT_US
                line += f"; goal {goal:.0f} us: {per_robot_us / goal:.2f}x of it"
            before = BEFORE_US_PER_ROBOT.get((method.removesuffix("-noplan"), batch))
            if before:
                line += f"; before (numpy) {before:.2f} us: {per_robot_us / before:.2f}x of it"
            print(line)
        print(f"batch {batch:5d} lcnav / paper: {medians['lcnav'] / medians['paper']:.2f}, "
              f"without the plan {medians['lcnav-noplan'] / medians['paper']:.2f}")


if __name__ == "__main__":
    main()
