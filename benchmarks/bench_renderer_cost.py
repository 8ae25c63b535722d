"""What the live renderer costs the control loop: `lcnav up SCENARIO --lockstep` with the
renderer on and off, interleaved, on the same machine in one invocation.

    .venv/bin/python benchmarks/bench_renderer_cost.py [SCENARIO] [--repeats 7]

The rate is the steady lockstep tick rate (ticks/s from the logged pose receive times, first
to last tick: start-up and the renderer's catching up after the run are left out). Also
printed: the end-to-end wall time of `lcnav up`, which with the renderer on includes drawing
and encoding what is left when the run ends. Goal (issue 5): with the renderer on, the rate
stays within 10 % of the rate without it.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_stack import up


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="default")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    rates: dict[bool, list[float]] = {False: [], True: []}
    walls: dict[bool, list[float]] = {False: [], True: []}
    with tempfile.TemporaryDirectory() as d:
        for i in range(args.repeats):
            for video in (False, True):
                t0 = time.perf_counter()
                s = up(args.scenario, Path(d) / f"{i}-{video}", video=video)
                walls[video].append(time.perf_counter() - t0)
                rates[video].append(s["steady_ticks_per_s"])
                print(f"run {i} video {'on ' if video else 'off'}: "
                      f"{s['steady_ticks_per_s']:6.0f} ticks/s steady, "
                      f"{walls[video][-1]:5.1f} s wall", flush=True)
    off, on = statistics.median(rates[False]), statistics.median(rates[True])
    pairs = [b / a for a, b in zip(rates[False], rates[True], strict=True)]
    print(f"median steady rate: renderer off {off:.0f} ticks/s, on {on:.0f} ticks/s: on/off "
          f"{on / off:.3f} (median of paired ratios {statistics.median(pairs):.3f}; goal >= 0.90)")
    print(f"median wall of lcnav up: off {statistics.median(walls[False]):.1f} s, on "
          f"{statistics.median(walls[True]):.1f} s (video finished)")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}, load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
