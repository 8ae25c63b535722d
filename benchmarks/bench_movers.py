"""Cost of the safety layer's movers' look-ahead: one call of the layer for one robot.

    .venv/bin/python benchmarks/bench_movers.py [--repeat 7] [--calls 2000]

Three cases with one obstacle 1.9 m ahead and to the right of a robot driving at full speed:
static (the barrier only), a mover going away (its barrier only) and a mover closing on a
collision course (the look-ahead searches its candidate grid). Medians of repeated timings.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np

from lcnav_core.navigator import NavigatorParams, filter_limits
from lcnav_core.safety import FILTER_NAMES, safety_filter


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=7)
    p.add_argument("--calls", type=int, default=2000)
    args = p.parse_args()
    lim = filter_limits(NavigatorParams())
    pose, cmd, prev = np.zeros((1, 3)), np.array([[1.0, 0.0]]), np.array([[1.0, 0.0]])
    ellipse, valid = np.array([[[2.0, -1.0, 0.4, 0.4, 0.0]]]), np.ones((1, 1), bool)
    cases = {"static": (0.0, 0.0), "mover going away": (0.0, -0.5),
             "mover closing": (0.0, 0.5)}
    print(f"{platform.machine()}, Python {platform.python_version()}")
    for name, velocity in cases.items():
        vel = np.array([[velocity]])
        out = safety_filter(pose, cmd, prev, ellipse, valid, vel, lim)  # compiled already
        runs = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            for _ in range(args.calls):
                safety_filter(pose, cmd, prev, ellipse, valid, vel, lim)
            runs.append((time.perf_counter() - t0) / args.calls)
        print(f"{name:18s} {1e6 * statistics.median(runs):7.1f} us per call "
              f"(filter: {FILTER_NAMES[int(out.code[0])]})")


if __name__ == "__main__":
    main()
