"""Lockstep stack throughput against one process and a bare Zenoh relay; where a tick goes.

Run by hand from the repo root: ``.venv/bin/python benchmarks/bench_stack.py``.

Three rates, measured in the same invocation (so under the same machine load):

1. ``lcnav up SCENARIO --lockstep --no-video`` (world, navigator and logger as processes over
   Zenoh on loopback): ticks/s in steady state, from the logged pose receive times (first to
   last tick: no process start-up or shutdown), and end to end from summary.json
   (``ticks_per_s``: wall time of the whole `lcnav up`, start-up included);
2. ``lcnav_core.sim.run_one`` on the same scenario in this process (what `lcnav sim` runs);
3. the bare three-process Zenoh relay A -> B -> C -> A of benchmarks/bench_zenoh_relay.py (its
   relay processes, one 64-byte message in flight): the floor that per-tick message passing
   over three processes costs, with no work done.

Each figure is printed beside its floor from the same run: the stack's rate against 40 % of the
relay's (issue 15), and each service's CPU per tick against 0.3 ms.

Then a profiled lockstep run: every service runs under this file's ``--profile-as`` wrapper,
which times, inside that process, where a tick goes (``COLUMNS``: decode, the node's step and
the lcnav_core calls inside it, encode, put, the runner's own work, waiting for inputs) and the
process's CPU between its first and last tick. Figures are per tick, median over the repeats.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import yaml  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
import bench_zenoh_relay  # noqa: E402

from tests.services.zenoh_worker import free_port  # noqa: E402

# ---------------------------------------------------------------------------------------------
# The profiling wrapper (runs inside each service process).


class _Profile:
    """Time per label (main thread apart from the others) and the process's CPU between the
    first and the last call of a marker (the steady window: start-up and shutdown left out)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.total: dict[str, float] = {}  # wall time
        self.cpu: dict[str, float] = {}  # CPU time of the calling thread
        self.count: dict[str, int] = {}
        self.main = threading.main_thread()
        self.first: tuple[float, float, float] | None = None  # wall, process CPU, main CPU
        self.last: tuple[float, float, float] | None = None
        self.marks = 0

    def add(self, label: str, seconds: float, cpu_s: float) -> None:
        if threading.current_thread() is self.main:
            label = f"main:{label}"
        with self.lock:
            self.total[label] = self.total.get(label, 0.0) + seconds
            self.cpu[label] = self.cpu.get(label, 0.0) + cpu_s
            self.count[label] = self.count.get(label, 0) + 1

    def mark(self) -> None:
        now = (time.perf_counter(), time.process_time(), time.thread_time())
        if self.first is None:
            self.first = now
        self.last = now
        self.marks += 1

    def wrap(self, owner: Any, name: str, label: str, kind: str = "function",
             mark: Any = None) -> None:
        """Time ``owner.name`` under ``label``; ``mark(*args)`` true: it is a tick mark."""
        orig = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
        func = orig.__func__ if kind == "classmethod" else orig

        @functools.wraps(func)
        def timed(*a: Any, **k: Any) -> Any:
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                return func(*a, **k)
            finally:
                self.add(label, time.perf_counter() - t0, time.thread_time() - c0)
                if mark is not None and mark(*a):
                    self.mark()

        setattr(owner, name, classmethod(timed) if kind == "classmethod" else timed)


def profiled(target: str, out: Path, argv: list[str]) -> int:
    """Run ``target.main(argv)`` with where its time goes measured (see COLUMNS)."""
    import importlib

    from services import runner
    from services.bus import messages as msgs
    from services.bus import topics
    from services.bus import transport as tr

    prof = _Profile()
    prof.wrap(topics.TopicSpec, "decode", "decode")  # every subscriber decodes through it
    prof.wrap(msgs.Message, "encode", "encode")
    if hasattr(tr.Publisher, "prepare"):
        prof.wrap(tr.Publisher, "prepare", "prepare")  # sequence number + encode + size check
        prof.wrap(tr.Publisher, "put", "put")
    else:  # before the split (commit dd58829 and older): publish = seq + encode + put
        prof.wrap(tr.Publisher, "publish", "put")
    prof.wrap(runner.Inbox, "batch", "wait")  # the runner idle, waiting for inputs
    mod = importlib.import_module(target)
    node_cls = next((v for v in vars(mod).values() if isinstance(v, type)
                     and issubclass(v, runner.NodeBase) and v is not runner.NodeBase
                     and v.__module__ == target), None)
    if node_cls is not None:
        prof.wrap(node_cls, "step", "node", mark=lambda *a: True)
        if "start" in vars(node_cls):
            prof.wrap(node_cls, "start", "node")
    if target == "services.world":
        prof.wrap(mod, "world_tick", "core")
        prof.wrap(mod, "world_reset", "core")
    elif target == "services.navigator":
        prof.wrap(mod, "navigator_step", "core")
    elif target == "services.estimator":
        prof.wrap(mod.estimation, "estimator_step", "core")
    elif target == "services.logger":
        from services.record.recorder import Recorder

        prof.wrap(Recorder, "_write", "core",
                  mark=lambda _self, key, *a: key.endswith("/pose"))
    try:
        code = int(mod.main(argv) or 0)
    finally:
        window = {} if prof.first is None or prof.last is None else {
            "wall_s": prof.last[0] - prof.first[0], "cpu_s": prof.last[1] - prof.first[1],
            "cpu_main_s": prof.last[2] - prof.first[2], "marks": prof.marks}
        out.write_text(json.dumps({"total_s": prof.total, "cpu_s": prof.cpu, "count": prof.count,
                                   "window": window}))
    return code


# ---------------------------------------------------------------------------------------------
# The measurements.


def up(scenario: str, out: Path, stack: Path | None = None, video: bool = False,
       flags: tuple[str, ...] = ()) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "lcnav.cli", "up", scenario, "--lockstep", "--out", str(out),
           "--port", str(free_port()), *([] if video else ["--no-video"]), "--quiet", *flags]
    if stack is not None:
        cmd += ["--stack", str(stack)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        logs = "".join(f"--- {f.name}:\n{f.read_text()[-2000:]}\n"
                       for f in sorted(out.glob("*.log")))
        raise SystemExit(f"lcnav up failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}\n"
                         f"{logs}")
    summary = json.loads((out / "summary.json").read_text())
    log = out / "log.mcap"
    summary["steady_ticks_per_s"] = steady_rate(log) if log.exists() else None
    return summary


def steady_rate(mcap: Path) -> float:
    """Ticks/s between the first and the last pose the logger received (read like `lcnav log
    info`, so a log the logger could not finish within its stop grace still counts)."""
    from lcnav.logtools import _records, _Scan

    scan = _Scan()
    times = []
    for m in _records(mcap, scan):
        ch = scan.channels.get(m.channel_id)
        if ch is not None and ch.topic == "lcnav/r1/pose":
            times.append(m.log_time)
    times.sort()
    return (len(times) - 1) / ((times[-1] - times[0]) / 1e9)


def sim_rate(scenario: str) -> float:
    from lcnav_core.scenario import load_scenario
    from lcnav_core.sim import run_one

    sc = load_scenario(scenario)
    t0 = time.perf_counter()
    r = run_one(sc)
    return float(r.metrics["ticks"]) / (time.perf_counter() - t0)


def relay_rate(seconds: float) -> float:
    """Round trips/s of bench_zenoh_relay's ring, its relay processes started from its file."""
    with bench_zenoh_relay.ring() as measure:
        return measure(seconds)


def loggerless_stack(directory: Path) -> Path:
    """deploy/stack.yaml without the logger (to tell the transport's share from the logger's;
    not the goal's figure, which has the logger on)."""
    from lcnav.launcher import STACK_FILE

    stack = yaml.safe_load(STACK_FILE.read_text())
    stack["services"] = [s for s in stack["services"] if s["name"] != "logger"]
    path = directory / "stack-no-logger.yaml"
    path.write_text(yaml.safe_dump(stack))
    return path


def profiled_stack(directory: Path) -> Path:
    """deploy/stack.yaml with every service run under the profiling wrapper."""
    from lcnav.launcher import STACK_FILE

    stack = yaml.safe_load(STACK_FILE.read_text())
    for s in stack["services"]:
        target = s["module"]
        s["module"] = "benchmarks.bench_stack"
        s["args"] = ["--profile-as", target, "--profile-out",
                     "{out}/profile_" + s["name"] + ".json", *s.get("args", [])]
    path = directory / "stack.yaml"
    path.write_text(yaml.safe_dump(stack))
    return path


RELAY_SHARE_FLOOR = 0.40
"""Issue 15: the lockstep stack at >= 40 % of the bare relay's round trips/s, same run."""
TICKS_FLOOR = 1000
CPU_FLOOR_MS = 0.3
"""Issue 15: no service spends more than this CPU per tick for one robot."""

COLUMNS = ("decode", "node", "core", "encode", "put", "runner", "threads", "cpu", "shell",
           "period", "wait")
"""Per tick, ms. CPU time (what a loaded machine inflates least): decode (any thread, mostly
Zenoh's), the node's step (main thread) and ``core``, the lcnav_core calls inside it
(world_tick, navigator_step, estimator_step; the logger's MCAP write), encoding, the Zenoh put
(``put``), the runner's own main-thread work (``runner``: main-thread CPU less node, prepare
and put), the CPU of every other thread (``threads``: Zenoh's, its callbacks' decoding
included; for the logger, every thread but its writer), the process's CPU (``cpu``, every
thread) and what of it is outside the core calls (``shell`` = cpu - core: the transport and
runner overhead). Wall time: the tick period as this service saw it (``period``) and the main
thread waiting for inputs (``wait``)."""


def per_tick(profile: dict[str, Any], ticks: int) -> dict[str, float]:
    """ms per tick of each column (see COLUMNS), over the profile's steady window."""
    wall, cpu, win = profile["total_s"], profile["cpu_s"], profile["window"]

    def t(table: dict[str, float], label: str, main: bool | None = None) -> float:
        return sum(v for k, v in table.items() if k.split(":")[-1] == label
                   and (main is None or k.startswith("main:") == main))

    row = {"decode": t(cpu, "decode"), "node": t(cpu, "node", True), "core": t(cpu, "core"),
           "encode": t(cpu, "encode"), "put": t(cpu, "put"),
           "wait": t(wall, "wait", True), "cpu": win.get("cpu_s", 0.0),
           "period": win.get("wall_s", 0.0)}
    row["runner"] = (win.get("cpu_main_s", 0.0) - row["node"] - t(cpu, "prepare", True)
                     - t(cpu, "put", True)
                     if row["node"] else 0.0)
    row["threads"] = row["cpu"] - win.get("cpu_main_s", 0.0)
    row["shell"] = row["cpu"] - row["core"]
    ms = 1e3 / max(ticks, 1)
    return {k: max(0.0, v) * ms for k, v in row.items()}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--profile-as" in argv:  # we are a service of a profiled stack
        i = argv.index("--profile-as")
        target = argv[i + 1]
        del argv[i:i + 2]
        j = argv.index("--profile-out")
        out = Path(argv[j + 1])
        del argv[j:j + 2]
        return profiled(target, out, argv)

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="default")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--relay-seconds", type=float, default=3.0)
    ap.add_argument("--open-bus", action="store_true",
                    help="run `lcnav up --open-bus` (peer mesh, no credentials) instead of the "
                    "default authenticated bus (router + clients)")
    ap.add_argument("--no-logger-too", action="store_true",
                    help="also run the stack without its logger (end-to-end rate; tells the "
                    "transport's share from the logger's)")
    ap.add_argument("--profile-only", action="store_true",
                    help="only the profiled runs (where a tick goes), no rates or floors")
    args = ap.parse_args(argv)
    print(bench_zenoh_relay.machine(), flush=True)
    stack_rates: list[float] = []
    e2e_rates: list[float] = []
    sim_rates: list[float] = []
    relay_rates: list[float] = []
    bare_rates: list[float] = []
    rows: dict[str, list[dict[str, float]]] = {}
    with tempfile.TemporaryDirectory(prefix="bench_stack_") as tmp:
        root = Path(tmp)
        stack_file = profiled_stack(root)
        for i in range(args.repeats):
            flags = ("--open-bus",) if args.open_bus else ()
            if not args.profile_only:
                s = up(args.scenario, root / f"up{i}", flags=flags)
                stack_rates.append(s["steady_ticks_per_s"])
                e2e_rates.append(s["ticks_per_s"])
                sim_rates.append(sim_rate(args.scenario))
                relay_rates.append(relay_rate(args.relay_seconds))
            if args.no_logger_too:
                bare_rates.append(up(args.scenario, root / f"bare{i}", loggerless_stack(root),
                                     flags=flags)["ticks_per_s"])
            p = up(args.scenario, root / f"prof{i}", stack_file, flags=flags)
            ticks = p["metrics"]["ticks"]
            for f in sorted((root / f"prof{i}").glob("profile_*.json")):
                name = f.stem.removeprefix("profile_")
                rows.setdefault(name, []).append(per_tick(json.loads(f.read_text()), ticks))
            if not args.profile_only:
                print(f"  #{i}: stack {stack_rates[-1]:.0f} ticks/s (end to end "
                      f"{e2e_rates[-1]:.0f}), sim {sim_rates[-1]:.0f} ticks/s, relay "
                      f"{relay_rates[-1]:.0f} round trips/s", end=", ")
            else:
                print(f"  #{i}:", end=" ")
            print(f"profiled stack {p['steady_ticks_per_s']:.0f} ticks/s", flush=True)
    med = statistics.median
    print(f"\nscenario {args.scenario}, median of {args.repeats}:")
    if not args.profile_only:
        print_rates(med(stack_rates), med(e2e_rates), med(sim_rates), med(relay_rates))
    if bare_rates:
        print(f"  without the logger (diagnostic):            {med(bare_rates):7.0f} ticks/s "
              "end to end")
    print_profile(rows)
    print(bench_zenoh_relay.machine())
    return 0


def print_rates(st: float, e2e: float, sm: float, rl: float) -> None:
    print(f"  lcnav up --lockstep (logger on, video off): {st:7.0f} ticks/s steady "
          f"({1e3 / st:.2f} ms/tick), {e2e:.0f} ticks/s end to end")
    print(f"  lcnav sim (one process):                    {sm:7.0f} ticks/s "
          f"({1e3 / sm:.2f} ms/tick)  -> stack is {sm / st:.1f}x slower")
    print(f"  bare 3-process Zenoh relay:                 {rl:7.0f} round trips/s "
          f"({1e3 / rl:.2f} ms per A->B->C->A)")
    print(f"  stack / relay: {100 * st / rl:.0f} %  (floor {100 * RELAY_SHARE_FLOOR:.0f} % = "
          f"{RELAY_SHARE_FLOOR * rl:.0f} ticks/s; goal also >= {TICKS_FLOOR} ticks/s)")


def print_profile(rows: dict[str, list[dict[str, float]]]) -> None:
    med = statistics.median
    print("\nwhere a lockstep tick goes (ms per tick, median of the profiled runs; columns: "
          "see COLUMNS in this file):")
    cols = COLUMNS
    print("  " + f"{'service':10s}" + "".join(f"{c:>10s}" for c in cols))
    for name, rs in rows.items():
        print("  " + f"{name:10s}" + "".join(f"{med(r[c] for r in rs):10.3f}" for c in cols))
    print(f"  CPU per tick against the floor of {CPU_FLOOR_MS} ms per service: " + ", ".join(
        f"{name} {med(r['cpu'] for r in rs):.3f} ms "
        f"(outside the core {med(r['shell'] for r in rs):.3f})"
        for name, rs in rows.items()))


if __name__ == "__main__":
    raise SystemExit(main())
