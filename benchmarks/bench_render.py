"""Offline rendering rate: `lcnav render` of a recorded run at 800x800, 20 fps of sim time,
MCAP reading, decoding, drawing and H.264 encoding included, as a multiple of real time.

    /work/main/.venv/bin/python benchmarks/bench_render.py [--repeat 5]

The log is the default scenario (28.7 s of sim time) written as the logger would (clock, pose,
truth, obstacles, nav_state, cmd_vel per tick; no scans). Goal: >= 20x real time.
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lcnav.render_cmd import render_log
from tests.services.render.runlog import run_messages, write_mcap


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--size", type=int, default=800)
    p.add_argument("--fps", type=float, default=20.0)
    p.add_argument("--follow", action="store_true")
    args = p.parse_args()
    _, result, items = run_messages()
    assert result.trace is not None
    sim_s = result.trace["t_s"][-1]
    with tempfile.TemporaryDirectory() as d:
        log = write_mcap(Path(d) / "run.mcap", items)
        ratios = []
        for i in range(args.repeat):
            t0 = time.perf_counter()
            res = render_log(log, Path(d) / f"v{i}.mp4", fps=args.fps, size=args.size,
                             follow=args.follow, progress=False)
            wall = time.perf_counter() - t0
            ratios.append(sim_s / wall)
            print(f"run {i}: {res.frames} frames, {wall:.2f} s wall, {sim_s / wall:.1f}x real "
                  f"time, {res.frames / wall:.0f} frames/s")
    print(f"median {statistics.median(ratios):.1f}x real time over {args.repeat} runs "
          f"({args.size}x{args.size}, {args.fps:g} fps of sim time, sim {sim_s:.1f} s); "
          f"machine: {platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, load {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
