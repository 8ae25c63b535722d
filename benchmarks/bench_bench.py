"""Wall time of `lcnav bench` end to end (a fresh process: imports, episodes, outputs, plots).

    .venv/bin/python benchmarks/bench_bench.py [--repeat 3] [--episodes 1000]
        [--estimated-episodes 0] [-- EXTRA lcnav bench ARGS]

Runs `python -m lcnav.cli bench --quiet` `--repeat` times (default protocol: 1000 scenarios x
3 modes, truth perception, the default engine) and prints the median wall time beside its
goal (issue 15: <= 6 s) and beside floors measured in the same run: a bare Python start-up,
and the start-up plus the imports the command needs (lcnav.cli, lcnav.bench, lcnav.plots and
matplotlib; and the main process's alone, lcnav.cli and lcnav.bench: matplotlib and
lcnav.plots load in the plotting child meanwhile). The time inside the protocol
(`bench.json`'s `wall_s`: the episodes on the workers) is printed apart from the rest
(imports, tables, plots).

`--estimated-episodes N` also runs `--perception estimated --workers 2` on N scenarios once
and scales the time of its episodes to the default 1000 (goal: <= 120 s on 2 workers). The child
processes' CPU time is printed too: on a shared machine the wall clock also counts the time
spent waiting for a core. Never a test: wall-clock figures depend on the machine.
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

GOAL_S = 6.0
GOAL_ESTIMATED_S = 120.0


def timed(cmd: list[str]) -> tuple[float, float]:
    """Wall and CPU (user + system, of the child and its children) seconds of a command."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--estimated-episodes", type=int, default=0)
    p.add_argument("extra", nargs="*", help="more `lcnav bench` arguments (after --)")
    args = p.parse_args()
    py = sys.executable
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; load average {os.getloadavg()[0]:.2f}")
    bare = statistics.median(timed([py, "-c", "pass"])[0] for _ in range(3))
    imports = statistics.median(timed([py, "-c", "import lcnav.cli, lcnav.bench, lcnav.plots"])[0]
                                for _ in range(3))
    # What the command's main process imports before its workers start (matplotlib loads in
    # the plotting child meanwhile, lcnav.plot_child).
    parent = statistics.median(timed([py, "-c", "import lcnav.cli, lcnav.bench"])[0]
                               for _ in range(3))
    print(f"floors: python start-up {bare:.2f} s; start-up + the command's imports "
          f"{imports:.2f} s (of which the main process's before its workers start "
          f"{parent:.2f} s)")
    walls, cpus, inside = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench"
        cmd = [py, "-m", "lcnav.cli", "bench", "--quiet", "--episodes", str(args.episodes),
               "--out", str(out), *args.extra]
        for _ in range(args.repeat):
            wall, cpu = timed(cmd)
            walls.append(wall)
            cpus.append(cpu)
            inside.append(float(json.loads((out / "bench.json").read_text())["wall_s"]))
        executor = json.loads((out / "bench.json").read_text()).get("executor")
    wall = statistics.median(walls)
    print(f"lcnav bench --episodes {args.episodes} {' '.join(args.extra)} ({executor}): median "
          f"wall {wall:.2f} s over {args.repeat} runs ({', '.join(f'{w:.2f}' for w in walls)}); "
          f"goal <= {GOAL_S:.0f} s: {wall / GOAL_S:.2f} x goal; {wall / imports:.1f} x the "
          f"import floor")
    print(f"  episodes (bench.json wall_s) {statistics.median(inside):.2f} s, the rest "
          f"(imports, tables, plots) {wall - statistics.median(inside):.2f} s; CPU of the "
          f"processes {statistics.median(cpus):.2f} s")
    if args.estimated_episodes:
        with tempfile.TemporaryDirectory() as tmp:
            n = args.estimated_episodes
            out = Path(tmp) / "est"
            wall, cpu = timed([py, "-m", "lcnav.cli", "bench", "--quiet", "--perception",
                               "estimated", "--workers", "2", "--episodes", str(n), "--out",
                               str(out)])
            episodes_s = float(json.loads((out / "bench.json").read_text())["wall_s"])
        # The episodes scale with the scenarios; the start-up, tables and plots do not.
        scaled = episodes_s * 1000 / n + (wall - episodes_s)
        print(f"lcnav bench --perception estimated --workers 2 --episodes {n}: wall {wall:.1f} s "
              f"(episodes {episodes_s:.1f} s, CPU {cpu:.1f} s); scaled to 1000 scenarios "
              f"{scaled:.0f} s; goal <= {GOAL_ESTIMATED_S:.0f} s: "
              f"{scaled / GOAL_ESTIMATED_S:.2f} x goal")

if __name__ == "__main__":
    main()
