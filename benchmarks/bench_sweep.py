"""Scaling of `lcnav sweep` / `lcnav bench` on Dask: episode runs per second in this process
and on an embedded LocalCluster of 1 and 2 workers, the per-task overhead, and from them
the expected time of a 100,000-episode sweep on 100 workers.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_sweep.py [--scenarios 96] [--chunk 12]
        [--tasks 300] [--repeats 3]

An "episode run" is one scenario under one mode (the unit of the sweep's table). The workload
is the sweep's own task (`lcnav.sweep.run_chunk`): random scenarios with 10 ellipses, truth
perception, the three modes of each scenario in one batch, `--chunk` scenarios per task. Run
by hand, never in the tests; the machine is noted, and a shared machine is noisy (medians of
`--repeats`).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import time
from collections.abc import Callable, Iterator
from typing import Any

from lcnav import distributed
from lcnav.sweep import MODE_NAMES, Chunk, run_chunk
from lcnav_core.navigator import NavigatorParams
from lcnav_core.scenario import GeneratorParams


def _noop(x: int) -> int:
    return x


def chunks(scenarios: int, size: int) -> list[Chunk]:
    return [Chunk(f"bench{first:06d}", "random", GeneratorParams(obstacles=10), 0,
                  tuple(range(first, min(first + size, scenarios))), MODE_NAMES,
                  NavigatorParams(), None, "truth") for first in range(0, scenarios, size)]


@contextlib.contextmanager
def engine_for(workers: int) -> Iterator[distributed.Engine]:
    """0: in this process; N >= 1: an embedded LocalCluster of N worker processes (as
    `lcnav sweep --workers N` opens for N > 1)."""
    if workers == 0:
        with distributed.open_engine(1) as engine:
            yield engine
        return
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as local, \
            Client(local, set_as_default=False) as client:
        yield distributed.Engine(workers=workers, cluster=local.scheduler_address,
                                 client=client, _local=local)


def timed(workers: int, fn: Callable[[Any], Any], tasks: list[Any], repeats: int,
          ) -> tuple[float, float]:
    """(median wall of running the tasks, start-up of the engine)."""
    t0 = time.perf_counter()
    with engine_for(workers) as engine:
        startup = time.perf_counter() - t0
        # One untimed task per worker first: imports and first calls are not the rate.
        list(engine.run(fn, tasks[:max(1, engine.workers)]))
        walls = []
        for _ in range(repeats):
            t = time.perf_counter()
            for _ in engine.run(fn, tasks):
                pass
            walls.append(time.perf_counter() - t)
    return statistics.median(walls), startup


LABELS = {0: "in process", 1: "LocalCluster, 1 worker", 2: "LocalCluster, 2 workers"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", type=int, default=96)
    ap.add_argument("--chunk", type=int, default=12)
    ap.add_argument("--tasks", type=int, default=300, help="trivial tasks for the overhead")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    tasks = chunks(args.scenarios, args.chunk)
    runs = args.scenarios * len(MODE_NAMES)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; workload {args.scenarios} scenarios x 3 modes = "
          f"{runs} episode runs in {len(tasks)} tasks of {args.chunk} scenarios; medians of "
          f"{args.repeats}")
    rates = {}
    for workers in (0, 1, 2):
        wall, startup = timed(workers, run_chunk, tasks, args.repeats)
        rates[workers] = runs / wall
        print(f"{LABELS[workers]:24s} {runs / wall:7.1f} episode runs/s (wall {wall:.2f} s, "
              f"engine start-up {startup:.2f} s)")
    print(f"speed-up 2 workers / 1 worker: {rates[2] / rates[1]:.2f}")
    overhead = {}
    for workers in (1, 2):
        wall, _ = timed(workers, _noop, list(range(args.tasks)), args.repeats)
        overhead[workers] = wall / args.tasks
        print(f"per-task overhead, {LABELS[workers]}: {1e3 * overhead[workers]:.2f} ms "
              f"({args.tasks} trivial tasks submitted at once)")
    # 100,000 episode runs on 100 workers, each as fast as the one worker here, in tasks of
    # --chunk scenarios x 3 modes; the task overhead measured on one worker is paid per task
    # by the worker that runs it.
    n, w = 100_000, 100
    per_worker = rates[1]
    n_tasks = -(-n // (args.chunk * len(MODE_NAMES)))
    compute = n / (w * per_worker)
    task_cost = n_tasks * overhead[1] / w
    print(f"expected: 100,000 episode runs on 100 workers at {per_worker:.1f} runs/s each, in "
          f"{n_tasks} tasks: {compute:.0f} s of compute + {task_cost:.2f} s of task overhead "
          f"per worker = {(compute + task_cost) / 60:.1f} min (plus start-up and the slowest "
          f"last task)")


if __name__ == "__main__":
    main()
