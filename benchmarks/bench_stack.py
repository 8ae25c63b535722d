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

Then a profiled lockstep run: every service runs under this file's ``--profile-as`` wrapper,
which times, inside that process, message decoding (any thread, mostly Zenoh's), the service's
step (world: observe + scan + integrate; navigator: navigator_step; estimator: estimator_step;
logger: the MCAP write), conversion to/from messages, encoding, the Zenoh put, and the CPU
time; "wait" is the rest of the tick period on the main thread (waiting for the other
processes). Figures are per tick, median over the repeats.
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
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.total: dict[str, float] = {}
        self.count: dict[str, int] = {}
        self.main = threading.main_thread()

    def add(self, label: str, seconds: float) -> None:
        if threading.current_thread() is self.main:
            label = f"main:{label}"
        with self.lock:
            self.total[label] = self.total.get(label, 0.0) + seconds
            self.count[label] = self.count.get(label, 0) + 1

    def wrap(self, owner: Any, name: str, label: str, kind: str = "function") -> None:
        orig = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
        func = orig.__func__ if kind == "classmethod" else orig

        @functools.wraps(func)
        def timed(*a: Any, **k: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return func(*a, **k)
            finally:
                self.add(label, time.perf_counter() - t0)

        setattr(owner, name, classmethod(timed) if kind == "classmethod" else timed)


def profiled(target: str, out: Path, argv: list[str]) -> int:
    """Run ``target.main(argv)`` with its decode/step/convert/encode/put time measured."""
    import importlib

    from services.bus import convert
    from services.bus import messages as msgs
    from services.bus import transport as tr

    prof = _Profile()
    prof.wrap(msgs.Message, "decode", "decode", "classmethod")
    prof.wrap(msgs.Message, "encode", "encode")
    prof.wrap(tr.Publisher, "publish", "publish")  # encode + put
    mod = importlib.import_module(target)
    if hasattr(mod, "convert"):
        for name in ("truth_msg", "scan_to_msg", "track_msg", "obstacles_to_core",
                     "nav_state_msg", "scan_from_msg"):
            prof.wrap(convert, name, "convert")
    if target == "services.world":
        from lcnav_core.sim import Observation
        from services.bus import world_io

        for name in ("observe", "integrate"):
            prof.wrap(mod, name, "step")
        prof.wrap(world_io, "take_scan", "step")  # world_io publishes the tick's perception
        prof.wrap(Observation, "truth_view", "step")
    elif target == "services.navigator":
        prof.wrap(mod, "navigator_step", "step")
    elif target == "services.estimator":
        prof.wrap(mod.estimation, "estimator_step", "step")
    elif target == "services.logger":
        prof.wrap(mod.Recorder, "_write", "step")
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        code = int(mod.main(argv) or 0)
    finally:
        out.write_text(json.dumps({"total_s": prof.total, "count": prof.count,
                                   "wall_s": time.perf_counter() - t0,
                                   "cpu_s": time.process_time() - c0}))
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
        raise SystemExit(f"lcnav up failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    summary = json.loads((out / "summary.json").read_text())
    summary["steady_ticks_per_s"] = steady_rate(out / "log.mcap")
    return summary


def steady_rate(mcap: Path) -> float:
    from mcap.reader import make_reader

    with open(mcap, "rb") as fh:
        times = sorted(m.log_time for _, ch, m in make_reader(fh).iter_messages(
            topics=["lcnav/r1/pose"]))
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


LABELS = ("decode", "step", "convert", "encode", "put")


def per_tick(profile: dict[str, Any], ticks: int, period_s: float) -> dict[str, float]:
    """ms per tick of each label (all threads), main-thread busy and wait, CPU."""
    tot = profile["total_s"]

    def t(label: str, main: bool | None = None) -> float:
        keys = [k for k in tot if k.split(":")[-1] == label
                and (main is None or k.startswith("main:") == main)]
        return sum(tot[k] for k in keys)

    row = {label: 1e3 * t(label) / ticks for label in LABELS if label != "put"}
    row["put"] = 1e3 * (t("publish") - t("encode")) / ticks
    # Busy on the main thread: step + convert + publish (encode included) + decode there.
    busy = t("step", True) + t("convert", True) + t("publish", True) + t("decode", True)
    row["main_busy"] = 1e3 * busy / ticks
    row["wait"] = max(0.0, 1e3 * period_s - row["main_busy"])
    row["cpu"] = 1e3 * profile["cpu_s"] / ticks
    return row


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
    args = ap.parse_args(argv)
    print(bench_zenoh_relay.machine(), flush=True)
    stack_rates: list[float] = []
    e2e_rates: list[float] = []
    sim_rates: list[float] = []
    relay_rates: list[float] = []
    rows: dict[str, list[dict[str, float]]] = {}
    with tempfile.TemporaryDirectory(prefix="bench_stack_") as tmp:
        root = Path(tmp)
        stack_file = profiled_stack(root)
        for i in range(args.repeats):
            flags = ("--open-bus",) if args.open_bus else ()
            s = up(args.scenario, root / f"up{i}", flags=flags)
            stack_rates.append(s["steady_ticks_per_s"])
            e2e_rates.append(s["ticks_per_s"])
            sim_rates.append(sim_rate(args.scenario))
            relay_rates.append(relay_rate(args.relay_seconds))
            p = up(args.scenario, root / f"prof{i}", stack_file, flags=flags)
            ticks = p["metrics"]["ticks"]
            for f in sorted((root / f"prof{i}").glob("profile_*.json")):
                name = f.stem.removeprefix("profile_")
                rows.setdefault(name, []).append(
                    per_tick(json.loads(f.read_text()), ticks, 1.0 / p["steady_ticks_per_s"]))
            print(f"  #{i}: stack {stack_rates[-1]:.0f} ticks/s (end to end {e2e_rates[-1]:.0f}), "
                  f"sim {sim_rates[-1]:.0f} ticks/s, relay {relay_rates[-1]:.0f} round trips/s, "
                  f"profiled stack {p['steady_ticks_per_s']:.0f} ticks/s", flush=True)
    med = statistics.median
    st, sm, rl = med(stack_rates), med(sim_rates), med(relay_rates)
    print(f"\nscenario {args.scenario}, median of {args.repeats}:")
    print(f"  lcnav up --lockstep (logger on, video off): {st:7.0f} ticks/s steady "
          f"({1e3 / st:.2f} ms/tick), {med(e2e_rates):.0f} ticks/s end to end")
    print(f"  lcnav sim (one process):                    {sm:7.0f} ticks/s "
          f"({1e3 / sm:.2f} ms/tick)  -> stack is {sm / st:.1f}x slower")
    print(f"  bare 3-process Zenoh relay:                 {rl:7.0f} round trips/s "
          f"({1e3 / rl:.2f} ms per A->B->C->A)")
    print("\nwhere a lockstep tick goes (ms per tick, median; decode counts every thread; "
          "wait = tick period - main-thread busy):")
    cols = (*LABELS, "main_busy", "wait", "cpu")
    print("  " + f"{'service':10s}" + "".join(f"{c:>10s}" for c in cols))
    for name, rs in rows.items():
        print("  " + f"{name:10s}" + "".join(f"{med(r[c] for r in rs):10.3f}" for c in cols))
    print(bench_zenoh_relay.machine())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
