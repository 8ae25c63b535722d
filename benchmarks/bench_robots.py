"""How CPU and latency grow with the number of robots in one world (issue 7, many robots).

For N = 1, 2, 5, 10 robots it runs `lcnav up crowd --robots N --realtime --no-video` (one
world, N navigators, the logger) for a fixed stretch of sim time, and reports the CPU the
whole stack used (user + system of every process, from getrusage of the waited children) as
cores busy on average, and the world's scan -> cmd_vel latency (p50/p99 over all robots), the
missed ticks and the stale stops. Run by hand:

    .venv/bin/python benchmarks/bench_robots.py [--robots 1,2,5,10] [--duration 20] [--repeat 1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent


def run_once(n: int, duration_s: float, workdir: Path) -> dict[str, float]:
    scenario = yaml.safe_load((ROOT / "lcnav_core" / "scenarios" / "crowd.yaml").read_text())
    scenario["timeout_s"] = duration_s  # a fixed stretch: robots that arrive early wait
    path = workdir / f"crowd-{n}.yaml"
    path.write_text(yaml.safe_dump(scenario))
    out = workdir / f"run-{n}"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "lcnav.cli", "up", str(path), "--robots", str(n),
                    "--realtime", "--no-video", "--quiet", "--out", str(out)],
                   check=False, stdout=subprocess.DEVNULL, cwd=ROOT)
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    summary = json.loads((out / "summary.json").read_text())
    lat = summary["latency_ms"].get("scan->cmd_vel", {})
    robots = summary.get("robots") or {"r1": {"missed_ticks": summary["missed_ticks"],
                                              "stale_stops": summary["stale_stops"]}}
    loop = summary.get("loop_s") or wall
    return {"cpu_cores": cpu / wall, "cpu_s_per_sim_s": cpu / duration_s, "loop_s": loop,
            "p50_ms": lat.get("p50_ms", float("nan")), "p99_ms": lat.get("p99_ms", float("nan")),
            "missed": sum(r["missed_ticks"] or 0 for r in robots.values() if r),
            "stale": sum(r["stale_stops"] or 0 for r in robots.values() if r)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", default="1,2,5,10")
    p.add_argument("--duration", type=float, default=20.0, help="sim seconds per run")
    p.add_argument("--repeat", type=int, default=1)
    args = p.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; real time at 20 Hz, {args.duration:g} s per run")
    print("| robots | CPU (cores busy) | CPU s per sim s | scan->cmd_vel p50 (ms) | p99 (ms) "
          "| missed ticks | stale stops |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(v) for v in args.robots.split(",")):
            runs = [run_once(n, args.duration, Path(tmp)) for _ in range(args.repeat)]
            med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
            print(f"| {n} | {med['cpu_cores']:.2f} | {med['cpu_s_per_sim_s']:.2f} | "
                  f"{med['p50_ms']:.2f} | {med['p99_ms']:.2f} | {med['missed']:.0f} | "
                  f"{med['stale']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
