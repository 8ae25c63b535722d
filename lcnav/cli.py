"""The `lcnav` command: one entry point for running, evaluating and reviewing lcnav.

    lcnav sim SCENARIO      one run in one process            -> DIR/result.json
    lcnav bench             the Monte-Carlo protocol           -> DIR/bench.json, bench.md, *.png
    lcnav up [SCENARIO]     the multi-process stack over Zenoh -> DIR/log.mcap, summary.json,
                                                                 video.mp4
    lcnav scenarios         list the shipped scenarios
    lcnav log info|recover, lcnav render, lcnav report   (review tools)
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from pathlib import Path
from typing import Any

from lcnav_core.errors import LcnavInputError

EXIT_CODES = {"reached": 0, "collision": 3, "timeout": 4, "interrupted": 130, "error": 2,
              "broken pipe": 141}


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number >= 1, got {value}")
    return value


def _m(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f} m"


def _print_result(result: dict[str, Any]) -> None:
    m = result["metrics"]
    t = m["time_to_target_s"]
    print(f"outcome: {result['outcome']}"
          + (f" in {t:.2f} s" if t is not None else f" after {m['duration_s']:.2f} s"))
    print(f"  I_v {m['I_v']:.4f}   I_w {m['I_w']:.4f}   path {m['path_length_m']:.2f} m   "
          f"min clearance {_m(m['min_clearance_m'])}")
    events = ", ".join(f"{k} {v}" for k, v in m["events"].items() if v) or "none"
    print(f"  switch events: {events};  stability violations: {m['stability_violations']}")
    print(f"  final pose: x {result['final_pose'][0]:.3f} m, y {result['final_pose'][1]:.3f} m, "
          f"theta {result['final_pose'][2]:.3f} rad")


def cmd_sim(args: argparse.Namespace) -> int:
    import dataclasses

    from lcnav_core.scenario import load_scenario
    from lcnav_core.sim import run_one

    scenario = load_scenario(args.scenario)
    result = run_one(scenario, seed=args.seed, perception=args.perception,
                     adaptive=not args.no_af, safety=not args.no_safety)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    payload = dataclasses.asdict(result)
    payload["scenario"] = scenario.name
    payload["perception"] = args.perception
    (out / "result.json").write_text(json.dumps(payload))
    _print_result(payload)
    print(f"wrote {out / 'result.json'}")
    return EXIT_CODES[result.outcome]


def cmd_bench(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from lcnav import bench

    modes = bench.parse_modes(args.modes)
    kinds = tuple(k.strip() for k in args.shapes.split(",") if k.strip())
    total = args.episodes * len(modes)
    with tqdm(total=total, unit="episode", desc="lcnav bench", disable=args.quiet) as bar:
        summary, results = bench.run_protocol(
            episodes=args.episodes, obstacles=args.obstacles, seed=args.seed, modes=modes,
            workers=args.workers, perception=args.perception, kinds=kinds,
            progress=bar.update)
    out = Path(args.out)
    written = bench.write_outputs(out, summary, results)
    print(bench.markdown_table(summary))
    print(f"{summary['episodes_per_s']:.0f} episodes/s, {summary['robot_steps_per_s']:.0f} "
          f"robot-steps/s; wrote {', '.join(str(p) for p in written)}")
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from lcnav_core.scenario import load_scenario, shipped_scenarios

    for name in shipped_scenarios():
        s = load_scenario(name)
        print(f"{name:20s} {len(s.obstacles)} obstacles, start {s.start[:2]}, "
              f"target {s.target[:2]}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lcnav", description="Reactive navigation with elliptic limit-cycle set-points "
        "(Adouane): simulate, evaluate, run the multi-process stack, review runs.",
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = sub.add_parser("sim", help="one run in one process; writes DIR/result.json",
                         description="Run one episode in one process and write DIR/result.json "
                         "(outcome, metrics, final pose, parameters and the per-tick trace).")
    sim.add_argument("scenario", help="a scenario YAML file, or a shipped name (see "
                     "'lcnav scenarios'), e.g. default")
    sim.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")
    sim.add_argument("--no-af", action="store_true", help="turn the adaptive function off")
    sim.add_argument("--no-safety", action="store_true", help="turn the safety mode off")
    sim.add_argument("--perception", choices=("truth", "estimated"), default="truth",
                     help="truth: true ellipses of discovered obstacles; estimated: the "
                     "ellipse estimator on simulated scans (default truth)")
    sim.add_argument("--out", default="runs/sim", help="output directory (default runs/sim)")
    sim.set_defaults(func=cmd_sim)

    bench = sub.add_parser("bench", help="the Monte-Carlo protocol (SPEC §4)",
                           description="Run N random scenarios under every mode (paired) and "
                           "write DIR/bench.json, bench.md, episodes.json and PNG plots.")
    bench.add_argument("--episodes", type=_positive_int, default=1000)
    bench.add_argument("--obstacles", type=_positive_int, default=10)
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--modes", default="noaf,af,af+sm",
                       help="comma-separated: noaf (no adaptive function), af, af+sm (with "
                       "safety mode); default all three")
    bench.add_argument("--workers", type=_positive_int, default=None,
                       help="worker processes (default: one per core)")
    bench.add_argument("--perception", choices=("truth", "estimated"), default="truth")
    bench.add_argument("--shapes", default="ellipse",
                       help="obstacle shapes drawn in turn: ellipse, circle, rectangle, polygon "
                       "(L-shaped wall), wall (default ellipse, as SPEC §4)")
    bench.add_argument("--out", default="runs/bench")
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    bench.set_defaults(func=cmd_bench)

    sc = sub.add_parser("scenarios", help="list the shipped scenarios")
    sc.set_defaults(func=cmd_scenarios)

    # Subcommands that live with the code they drive; each module registers its own parser.
    for module in ("lcnav.launcher", "lcnav.logtools", "lcnav.render_cmd", "lcnav.report",
                   "lcnav.bench_perception"):
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            continue
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except LcnavInputError as exc:
        print(f"lcnav: error: {exc}", file=sys.stderr)
        return EXIT_CODES["error"]
    except KeyboardInterrupt:
        print("lcnav: interrupted", file=sys.stderr)
        return EXIT_CODES["interrupted"]
    except BrokenPipeError:  # output piped into `head` and the like: nobody reads us
        # 141 = 128 + SIGPIPE, what the shell shows for a program the broken pipe ended
        # (`lcnav up` handles its own: lcnav/shutdown.py). /dev/null in place of the closed
        # pipe, so the interpreter's final flush does not fail once more.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.dup2(devnull, sys.stderr.fileno())
        return EXIT_CODES["broken pipe"]


if __name__ == "__main__":
    sys.exit(main())
