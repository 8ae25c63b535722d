"""Cost per robot-step of a batch of episodes (`lcnav_core.sim.run_episodes`, what `lcnav bench`
runs in each worker): world tick + perception + navigator step, divided by the robot-steps.

    .venv/bin/python benchmarks/bench_episodes.py [--episodes 100] [--repeat 3] [--only movers]

Each case runs `--repeat` times; the fastest run is printed, as wall time and as this
process's CPU time (the others, and the gap between the two, measure what else the machine was
doing). Cases: the random family under truth perception (one batch of the three modes, as
`lcnav bench` pairs them), the movers family, and a few episodes of estimated perception
(scan + estimator per robot) in the random and the walls family (where the walls' tracks
become chains of links, `estimation.chained_tracks`).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time

import numpy as np

from lcnav.bench import make_scenario
from lcnav_core.navigator import NavigatorParams
from lcnav_core.scenario import Scenario
from lcnav_core.sim import run_episodes


def case(scenarios: list[Scenario], perception: str,
         repeat: int) -> tuple[float, float, int]:
    """Fastest wall and CPU seconds per robot-step over `repeat` runs, and the robot-steps of
    one run."""
    modes = [(False, False), (True, False), (True, True)]  # noaf, af, af+sm
    batch = [s for s in scenarios for _ in modes]
    params: list[NavigatorParams] = [dataclasses.replace(s.navigator, adaptive=a, safety=m)
                                     for s in scenarios for a, m in modes]
    seeds = list(range(len(batch)))
    wall = cpu = float("inf")
    steps = 0
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        results = run_episodes(batch, params, seeds, perception)
        t1, c1 = time.perf_counter(), time.process_time()
        steps = sum(int(r.metrics["ticks"]) for r in results)
        wall, cpu = min(wall, (t1 - t0) / steps), min(cpu, (c1 - c0) / steps)
    return wall, cpu, steps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=100, help="random-family scenes (x 3 modes)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--only", default="", help="run only the cases whose name contains this "
                   "(random, movers, walls, truth, estimated)")
    args = p.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}, numpy {np.__version__}")
    cases = [
        ("random, truth", [make_scenario(i, 10, 0, ("ellipse",)) for i in range(args.episodes)],
         "truth"),
        ("movers, truth", [make_scenario(i, 10, 0, ("ellipse",), "movers")
                           for i in range(max(1, args.episodes // 5))], "truth"),
        ("random, estimated", [make_scenario(i, 10, 0, ("ellipse",))
                               for i in range(max(1, args.episodes // 20))], "estimated"),
        ("walls, estimated", [make_scenario(i, 10, 0, ("ellipse",), "walls")
                              for i in range(max(1, args.episodes // 50))], "estimated"),
    ]
    for name, scenarios, perception in cases:
        if args.only not in name:
            continue
        run_episodes(scenarios[:1], scenarios[0].navigator, [0], perception)  # compile, warm
        wall, cpu, steps = case(scenarios, perception, args.repeat)
        print(f"{name:20s} {len(scenarios) * 3:5d} episodes, {steps:7d} robot-steps: "
              f"{1e6 * wall:8.1f} us wall, {1e6 * cpu:8.1f} us CPU per robot-step")


if __name__ == "__main__":
    main()
