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

`--parts` also measures the CPU of the command's critical path piece by piece, each in a
fresh process, which a loaded machine inflates far less than the wall clock: the main
process's imports before its workers start, one worker's half of the episodes (the first
chunk of the default local pool: scenarios 0-499 x 3 modes), and the plots drawn one after
the other from the run's episodes.json and traces.json (the command draws them on two
processes); their sum with half the plots is an estimate of the wall time on an idle machine.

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
    p.add_argument("--parts", action="store_true",
                   help="also the CPU of the critical path's parts (see the module docstring)")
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
        parts = measure_parts(py, out, args.episodes) if args.parts else None
    wall = statistics.median(walls)
    print(f"lcnav bench --episodes {args.episodes} {' '.join(args.extra)} ({executor}): median "
          f"wall {wall:.2f} s over {args.repeat} runs ({', '.join(f'{w:.2f}' for w in walls)}); "
          f"goal <= {GOAL_S:.0f} s: {wall / GOAL_S:.2f} x goal; {wall / imports:.1f} x the "
          f"import floor")
    print(f"  episodes (bench.json wall_s) {statistics.median(inside):.2f} s, the rest "
          f"(imports, tables, plots) {wall - statistics.median(inside):.2f} s; CPU of the "
          f"processes {statistics.median(cpus):.2f} s")
    if parts is not None:
        imports_s, chunk_s, plots_s = parts
        print(f"  critical path by parts (CPU, fastest of 2): main process's imports "
              f"{imports_s:.2f} s + a worker's half of the episodes {chunk_s:.2f} s + the plots "
              f"{plots_s:.2f} s / 2 processes = {imports_s + chunk_s + plots_s / 2:.2f} s "
              f"(an idle machine's wall, estimated: fork, results and tables not counted)")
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

CHUNK = """
import sys, time
from lcnav import bench
episodes = int(sys.argv[1])
specs = bench.mode_specs(["lcnav"], ["noaf", "af", "af+sm"])
jobs = [(m, i) for i in range(episodes) for m in specs]
half = jobs[:-(-len(jobs) // 2)]  # run_protocol's first chunk on 2 workers
t = time.process_time()
bench._run_chunk(("random", half, specs, 10, 0, ("ellipse",), "truth"))
print(time.process_time() - t)
"""

PLOTS = """
import json, sys, tempfile, time
from pathlib import Path
from lcnav import bench, plots
from lcnav.plot_child import _warm
out = Path(sys.argv[1])
episodes = json.loads((out / "episodes.json").read_text())
traces = json.loads((out / "traces.json").read_text())
_warm()  # paid by the plotting child while the episodes run
with tempfile.TemporaryDirectory() as tmp:
    t = time.process_time()
    for name, args in bench.plot_jobs(Path(tmp), episodes, traces):
        getattr(plots, name)(*args)
    print(time.process_time() - t)
"""


def measure_parts(py: str, out: Path, episodes: int) -> tuple[float, float, float]:
    """CPU seconds of the main process's imports, one worker's chunk and the plots."""
    def cpu_of(code: str, *argv: str) -> float:
        res = subprocess.run([py, "-c", code, *argv], check=True, capture_output=True,
                             text=True)
        return float(res.stdout.split()[-1])

    imports = min(timed([py, "-c", "import lcnav.cli as c; c.build_parser('bench'); "
                         "import lcnav.bench"])[1] for _ in range(3))
    chunk = min(cpu_of(CHUNK, str(episodes)) for _ in range(2))
    plots = min(cpu_of(PLOTS, str(out)) for _ in range(2))
    return imports, chunk, plots


if __name__ == "__main__":
    main()
