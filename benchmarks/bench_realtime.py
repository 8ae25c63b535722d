"""Real-time stack: scan -> command latency per hop at 50 and 200 Hz, missed ticks over a long run.

Run by hand from the repo root::

    .venv/bin/python benchmarks/bench_realtime.py                   # everything (~8 min)
    .venv/bin/python benchmarks/bench_realtime.py --duration 0      # latency runs only
    .venv/bin/python benchmarks/bench_realtime.py --rates           # the long run only

Each run is a real `lcnav up SCENARIO --realtime --no-video` (world, navigator and logger as
processes over Zenoh on loopback, an OS-chosen rendezvous port) on a generated corridor whose
target is kilometres away, so the robot drives past obstacles until the timeout ends the run.
The scenario's dt is 1 / rate, so sim time is wall time at every rate. Figures come from the
run's summary.json: latency per hop (p50/p99 of the last 2000 samples of each hop, as
transport's counters keep them), ticks, missed ticks (the world more than one period behind
its wall-clock grid) and stale stops (a tick without a command fresher than cmd_vel's stale
timeout). Latency runs are repeated and the medians quoted.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.services.zenoh_worker import free_port  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
from bench_zenoh_relay import machine  # noqa: E402

HOPS = ("scan->cmd_vel", "pose->navigator", "obstacles->navigator", "cmd_vel->world",
        "nav_state->world")


def corridor(rate_hz: float, duration_s: float) -> str:
    """A scenario YAML: a 1 m/s robot heading for a target 5 km east past an obstacle every
    12 m (enough for the whole run), ending on timeout after duration_s."""
    obstacles = []
    for i in range(int(duration_s * 1.0 / 12.0) + 3):
        x = 8.0 + 12.0 * i
        if i % 3 == 0:
            obstacles.append(f"  - ellipse: {{x_m: {x}, y_m: 10.3, a_m: 1.2, b_m: 0.5, "
                             f"omega_rad: {0.4 if i % 2 else -0.4}}}")
        elif i % 3 == 1:
            obstacles.append(f"  - circle: {{x_m: {x}, y_m: 9.6, radius_m: 0.7}}")
        else:
            obstacles.append(f"  - rectangle: {{x_m: {x}, y_m: 10.0, length_m: 1.6, "
                             f"width_m: 0.4, angle_rad: 1.2}}")
    return "\n".join([
        "name: corridor",
        "arena: [0, 0, 5010, 20]",  # the target must lie inside the arena
        f"timeout_s: {duration_s}",
        "robot: {x_m: 1.0, y_m: 10.0, theta_rad: 0.0, radius_m: 0.3, v_max_m_s: 1.0, "
        "w_max_rad_s: 2.0}",
        "target: {x_m: 5000.0, y_m: 10.0, radius_m: 0.2}",
        "sensor: {beams: 64, range_max_m: 4.0, sigma_m: 0.01}",
        f"navigator: {{dt_s: {1.0 / rate_hz}}}",
        "obstacles:",
        *obstacles,
        "",
    ])


def run_once(rate_hz: float, duration_s: float, work: Path) -> dict[str, Any]:
    work.mkdir(parents=True, exist_ok=True)
    scenario = work / "corridor.yaml"
    scenario.write_text(corridor(rate_hz, duration_s))
    out = work / "run"
    cmd = [sys.executable, "-m", "lcnav.cli", "up", str(scenario), "--realtime",
           "--rate", str(rate_hz), "--out", str(out), "--port", str(free_port()),
           "--no-video", "--quiet"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True,
                          timeout=duration_s * 3 + 120)
    summary_path = out / "summary.json"
    if not summary_path.exists():
        raise SystemExit(f"no summary.json (exit {proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    s = json.loads(summary_path.read_text())
    s["exit_code"] = proc.returncode
    return s


def describe(s: dict[str, Any]) -> str:
    lat = s["latency_ms"]
    hops = "  ".join(f"{h} {lat[h]['p50_ms']:.2f}/{lat[h]['p99_ms']:.2f}" for h in HOPS if h in lat)
    return (f"outcome {s['outcome']}, ticks {s['metrics']['ticks']}, missed {s['missed_ticks']}, "
            f"stale stops {s['stale_stops']}, wall {s['wall_s']:.1f} s; p50/p99 ms: {hops}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", type=float, nargs="*", default=[50.0, 200.0],
                    help="tick rates (Hz) of the latency runs (none: skip them)")
    ap.add_argument("--seconds", type=float, default=20.0, help="length of a latency run (s)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--duration", type=float, default=300.0,
                    help="length (s) of the long missed-ticks run at --long-rate (0: skip)")
    ap.add_argument("--long-rate", type=float, default=50.0)
    ap.add_argument("--keep", type=Path, default=None, help="keep the run dirs here")
    args = ap.parse_args()
    print(machine(), flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_realtime_") as tmp:
        root = args.keep or Path(tmp)
        for rate in args.rates:
            runs = []
            for i in range(args.repeats):
                s = run_once(rate, args.seconds, root / f"r{rate:g}_{i}")
                print(f"  {rate:g} Hz #{i}: {describe(s)}", flush=True)
                runs.append(s)
            print(f"{rate:g} Hz, {args.seconds:g} s runs, median of {args.repeats}:")
            for hop in HOPS:
                got = [r["latency_ms"][hop] for r in runs if hop in r["latency_ms"]]
                if got:
                    p50 = statistics.median(g["p50_ms"] for g in got)
                    p99 = statistics.median(g["p99_ms"] for g in got)
                    print(f"  {hop:22s} p50 {p50:7.2f} ms   p99 {p99:7.2f} ms")
            ticks = statistics.median(r["metrics"]["ticks"] for r in runs)
            missed = statistics.median(r["missed_ticks"] for r in runs)
            stale = statistics.median(r["stale_stops"] for r in runs)
            print(f"  ticks {ticks:g} (expected {rate * args.seconds:g}), missed {missed:g}, "
                  f"stale stops {stale:g}", flush=True)
        if args.duration > 0:
            s = run_once(args.long_rate, args.duration, root / "long")
            print(f"long run, {args.long_rate:g} Hz for {args.duration:g} s: {describe(s)}")
            n = s["metrics"]["ticks"]
            print(f"  missed ticks {s['missed_ticks']} of {n} "
                  f"({100.0 * s['missed_ticks'] / max(n, 1):.3f} %), stale stops "
                  f"{s['stale_stops']}, exit code {s['exit_code']}")
        print(machine())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
