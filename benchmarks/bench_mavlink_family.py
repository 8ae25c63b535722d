"""The car-like (ackermann) family through the MAVLink bridge, in real time, against
`lcnav-rover-sim` with its SITL-like defaults.

Run by hand from the repo root (one scene is one `lcnav up` of ~30-60 s plus start-up)::

    .venv/bin/python benchmarks/bench_mavlink_family.py --episodes 20
    .venv/bin/python benchmarks/bench_mavlink_family.py --episodes 3 --json out.json

Scenes: episodes FIRST .. FIRST+N-1 (``--first``, ``--episodes``) of the ackermann family
(exactly the scenes `lcnav bench --family ackermann --seed S` runs, by index:
lcnav.bench.make_scenario), then the shipped `ackermann` scenario and the `default` scenario.
Each runs through the real stack: a fresh rover simulator
process (car-like, 0.9 m turning radius, WP_SPEED 5, braking ~0.8 m/s^2, EKF ready
``--ekf-delay`` s after the bridge connects), `lcnav up SCENE --vehicle mavlink:... --arm` with
real Zenoh and real MAVLink over loopback TCP, and a relay between the bridge and the vehicle
that decodes the setpoints the vehicle receives (tests/services/mavlink/bridgeruns.py).
Scenes run one after another: they are real-time runs, and parallel ones would load each
other.

Printed and written (``--json``, default runs/bench-mavlink-family/bench.json): per scene the
outcome, time to target, min clearance, collisions, path, the run's tick rate, and the
setpoints against the car's bound |yaw_rate| <= |vx| / R_min (violations, largest excess),
and the same scene's outcome in `lcnav bench`'s simulation (ideal vehicle: a scene failing
there too fails by the method, not by the bridge);
then totals (reached / collision / timeout / error, collisions, time to target and clearance
p50 / min). Each scene's run directory (mavlink.log, log.mcap, summary.json) is kept under
``--out``.
"""

from __future__ import annotations

import argparse
import json
import platform
import signal
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import yaml
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lcnav.bench import make_scenario
from lcnav_core.families import family_navigator
from lcnav_core.scenario import load_scenario, scenario_to_mapping
from lcnav_core.sim import run_episodes
from tests.services.mavlink.bridgeruns import (
    STARTUP_MARGIN_S,
    SceneRun,
    run_scene,
    start_rover_sim,
)

SHIPPED = ("ackermann", "default")


def scenes(first: int, episodes: int, seed: int,
           obstacles: int) -> list[tuple[str, Any, Any, int]]:
    """(name, Scenario, the navigator `lcnav bench` runs it with, its seed): the family's
    episodes by index, then the shipped scenarios."""
    out = [(f"ackermann-{seed}-{i}", make_scenario(i, obstacles, seed, ("ellipse",),
                                                   "ackermann"),
            family_navigator("ackermann"), seed * 1_000_003 + i)
           for i in range(first, first + episodes)]
    shipped = [load_scenario(name) for name in SHIPPED]
    return out + [(s.name, s, s.navigator, 0) for s in shipped]


def in_simulation(scenario: Any, navigator: Any, seed: int) -> dict[str, Any]:
    """The same scene in `lcnav bench`'s simulation (mode af+sm, ideal vehicle): a failure
    there is the method's, not the bridge's."""
    r = run_episodes([scenario], navigator, [seed])[0]
    return {"outcome": r.outcome, "time_to_target_s": r.metrics["time_to_target_s"],
            "min_clearance_m": r.metrics["min_clearance_m"]}


def run_one(name: str, scenario: Any, workdir: Path, ekf_delay_s: float) -> SceneRun:
    text = yaml.safe_dump(scenario_to_mapping(scenario), sort_keys=False)
    proc, port, _ = start_rover_sim(workdir, ekf_delay_s=ekf_delay_s)
    try:
        return run_scene(name, text, workdir, port,
                         scenario.timeout_s + ekf_delay_s + STARTUP_MARGIN_S)
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _f(x: float | None, fmt: str = ".2f") -> str:
    return "-" if x is None else format(x, fmt)


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| scene | outcome | time to target s | min clearance m | collisions | path m | "
             "ticks/s | setpoints | over the turn bound | max excess rad/s | in simulation |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        t = r["turns"]
        lines.append(
            f"| {r['scene']} | {r['outcome']} | "
            f"{_f(r['time_to_target_s']) if r['outcome'] == 'reached' else '-'} | "
            f"{_f(r['min_clearance_m'], '.3f')} | {_f(r['collisions'], 'd')} | "
            f"{_f(r['path_length_m'])} | {_f(r['ticks_per_s'], '.1f')} | "
            f"{t.get('setpoints', '-')} | {t.get('violations', '-')} | "
            f"{_f(t.get('max_excess_rad_s'), '.2g')} | {r['simulation']['outcome']} |")
    return "\n".join(lines)


def totals(rows: list[dict[str, Any]]) -> dict[str, Any]:
    def count(outcome: str) -> int:
        return sum(r["outcome"] == outcome for r in rows)

    reached = [r for r in rows if r["outcome"] == "reached"]
    ttt = [r["time_to_target_s"] for r in reached]
    clear = [r["min_clearance_m"] for r in rows if r["min_clearance_m"] is not None]
    return {
        "scenes": len(rows), "reached": count("reached"), "collision": count("collision"),
        "timeout": count("timeout"),
        "error": sum(r["outcome"].startswith("error") for r in rows),
        "collisions": sum(r["collisions"] or 0 for r in rows),
        "turn_bound_violations": sum(r["turns"].get("violations", 0) for r in rows),
        "setpoints": sum(r["turns"].get("setpoints", 0) for r in rows),
        "reached_in_simulation": sum(r["simulation"]["outcome"] == "reached" for r in rows),
        "time_to_target_s": ({"p50": statistics.median(ttt), "min": min(ttt), "max": max(ttt)}
                             if ttt else None),
        "min_clearance_m": ({"p50": statistics.median(clear), "min": min(clear)}
                            if clear else None),
    }


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="bench_mavlink_family.py",
        description=__doc__.split("\n\n")[0] + " Scenes: the family's first N episodes "
        "(those of `lcnav bench --family ackermann`), then the shipped ackermann and default "
        "scenarios.", formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=20,
                    help="how many of the family's episodes (FIRST .. FIRST+N-1), default 20")
    ap.add_argument("--first", type=int, default=0,
                    help="index of the first episode (to continue a run: --first 20), default 0")
    ap.add_argument("--seed", type=int, default=0,
                    help="the family's seed, as `lcnav bench --seed` (default 0)")
    ap.add_argument("--obstacles", type=int, default=10,
                    help="obstacles per family scene, as `lcnav bench --obstacles` (default 10)")
    ap.add_argument("--no-shipped", action="store_true",
                    help="only the family's episodes (not the shipped ackermann and default)")
    ap.add_argument("--ekf-delay", type=float, default=2.0,
                    help="the rover simulator's EKF delay, s (its default 2; SITL ~40)")
    ap.add_argument("--out", type=Path, default=Path("runs/bench-mavlink-family"),
                    help="directory for each scene's run (kept) and bench.json")
    ap.add_argument("--json", type=Path, default=None,
                    help="where to write the results (default OUT/bench.json)")
    args = ap.parse_args(argv)
    # SIGTERM (and SIGINT, which a shell's background job ignores) end the benchmark through
    # the same cleanup as Ctrl-C: the scene's stack and rover simulator are stopped.
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGINT, _interrupt)
    if args.episodes < 0 or args.first < 0:
        ap.error("--episodes and --first must be >= 0")
    todo = scenes(args.first, args.episodes, args.seed, args.obstacles)
    if args.no_shipped:
        todo = todo[:args.episodes]
    args.out.mkdir(parents=True, exist_ok=True)
    json_path = args.json or args.out / "bench.json"
    rows: list[dict[str, Any]] = []
    t0 = time.time()
    with tqdm(todo, unit="scene", desc="ackermann via MAVLink") as bar:
        for name, scenario, navigator, sim_seed in bar:
            bar.set_postfix_str(name)
            sim = in_simulation(scenario, navigator, sim_seed)
            r = run_one(name, scenario, args.out / name, args.ekf_delay).row()
            r["simulation"] = sim
            rows.append(r)
            tqdm.write(f"{name}: {r['outcome']}, time to target "
                       f"{_f(r['time_to_target_s'])} s, min clearance "
                       f"{_f(r['min_clearance_m'], '.3f')} m, collisions "
                       f"{_f(r['collisions'], 'd')}, turn-bound violations "
                       f"{r['turns'].get('violations', '-')} (in simulation: "
                       f"{sim['outcome']})")
            # Written after every scene: an interrupted benchmark keeps what it measured.
            result = {"benchmark": "bench_mavlink_family", "seed": args.seed,
                      "first": args.first, "episodes": args.episodes, "obstacles": args.obstacles,
                      "ekf_delay_s": args.ekf_delay, "machine": platform.node(),
                      "started": t0, "wall_s": time.time() - t0, "totals": totals(rows),
                      "scenes": rows}
            json_path.write_text(json.dumps(result, indent=1))
    print(table(rows))
    print(json.dumps(totals(rows), indent=1))
    print(f"wrote {json_path}")
    bad = totals(rows)
    return 0 if bad["reached"] == bad["scenes"] and bad["turn_bound_violations"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
