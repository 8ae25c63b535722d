"""The `lcnav` command: one entry point for running, evaluating and reviewing lcnav.

    lcnav sim SCENARIO      one run in one process            -> DIR/result.json
    lcnav bench             the Monte-Carlo protocol           -> DIR/bench.json, bench.md, *.png
    lcnav up [SCENARIO]     the multi-process stack over Zenoh -> DIR/log.mcap, summary.json,
                                                                 video.mp4
    lcnav sweep SPEC.yaml   parameter sweeps (grid/random)     -> DIR/sweep.parquet, .csv, *.png
    lcnav scenarios         list the shipped scenarios
    lcnav log info|recover, lcnav render, lcnav report   (review tools)
    lcnav replay LOG.mcap   a log's inputs through a node, outputs diffed with the log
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

EXIT_CODES = {"reached": 0, "collision": 3, "struck_while_stopped": 3, "timeout": 4,
              "interrupted": 130, "error": 2, "broken pipe": 141}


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
    if args.method == "dwa":
        from lcnav_core.dwa import DwaParams
        from lcnav_core.sim import run_episodes

        planner = DwaParams()
        result = run_episodes([scenario], scenario.navigator, [args.seed], args.perception,
                              record=(0,), planner=planner)[0]
    else:
        if args.method == "paper":
            scenario = scenario.with_navigator(method="paper")
        result = run_one(scenario, seed=args.seed, perception=args.perception,
                         adaptive=not args.no_af, safety=not args.no_safety)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    payload = dataclasses.asdict(result)
    payload["scenario"] = scenario.name
    payload["perception"] = args.perception
    payload["method"] = args.method
    if args.method == "dwa":
        payload["dwa"] = dataclasses.asdict(planner)
    (out / "result.json").write_text(json.dumps(payload))
    _print_result(payload)
    print(f"wrote {out / 'result.json'}")
    return EXIT_CODES[result.outcome]


def cmd_bench(args: argparse.Namespace) -> int:
    from lcnav.plot_child import PlotChild

    # First, before numba and the kernels are imported here: the plotting process imports
    # matplotlib on the other core meanwhile, and draws once the tables are written.
    plotter = PlotChild.start()
    try:
        return _bench(args, plotter)
    finally:
        if plotter is not None:
            plotter.close()  # a run that failed before its plots: the child ends with it


def _bench(args: argparse.Namespace, plotter: Any) -> int:
    from tqdm import tqdm

    from lcnav import bench
    from lcnav.plot_child import PlotError
    from lcnav_core.families import family_names

    modes = bench.parse_modes(args.modes)
    methods = bench.parse_methods(args.method)
    families = family_names(args.family)
    kinds = tuple(k.strip() for k in args.shapes.split(",") if k.strip())
    total = args.episodes * len(bench.mode_specs(methods, modes)) * len(families)
    with tqdm(total=total, unit="episode", desc="lcnav bench", disable=args.quiet) as bar:
        summary, results = bench.run_protocol(
            episodes=args.episodes, obstacles=args.obstacles, seed=args.seed, modes=modes,
            workers=args.workers, perception=args.perception, kinds=kinds,
            progress=bar.update, family=families[0] if len(families) == 1 else families,
            methods=methods, cluster=args.cluster)
    out = Path(args.out)
    try:
        written = bench.write_outputs(out, summary, results, plotter)
    except PlotError as exc:
        print(bench.markdown_table(summary))
        print(f"lcnav: error: the plots were not all written ({exc}); bench.json, bench.md, "
              f"episodes.json and traces.json are in {out}", file=sys.stderr)
        return EXIT_CODES["error"]
    print(bench.markdown_table(summary))
    figures = [summary] if "families" not in summary else list(summary["families"].values())
    episodes_s = sum(f["episodes_per_s"] * f["wall_s"] for f in figures) / summary["wall_s"]
    steps_s = sum(f["robot_steps"] for f in figures) / summary["wall_s"]
    print(f"{episodes_s:.0f} episodes/s, {steps_s:.0f} robot-steps/s; wrote "
          f"{', '.join(str(p) for p in written)}")
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from lcnav_core.scenario import load_scenario, shipped_scenarios

    for name in shipped_scenarios():
        s = load_scenario(name)
        print(f"{name:20s} {len(s.obstacles)} obstacles, start {s.start[:2]}, "
              f"target {s.target[:2]}")
    return 0


BUILTIN_COMMANDS = ("sim", "bench", "scenarios")  # defined in this module


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The `lcnav` parser; with `command` one of BUILTIN_COMMANDS (the one being run), without
    the subcommands the other modules register (not imported)."""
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
    sim.add_argument("--method", choices=("lcnav", "paper", "dwa"), default="lcnav",
                     help="lcnav: the navigator with lcnav's additions (default); paper: the "
                     "printed method (NavigatorParams.method = paper); dwa: the dynamic-window "
                     "baseline (lcnav_core.dwa) instead of the navigator (--no-af and "
                     "--no-safety do not apply)")
    sim.add_argument("--out", default="runs/sim", help="output directory (default runs/sim)")
    sim.set_defaults(func=cmd_sim)

    bench = sub.add_parser("bench", help="the Monte-Carlo protocol (SPEC §4)",
                           description="Run N scenarios of each family under every mode "
                           "(paired) and write DIR/bench.json, bench.md, episodes.json and PNG "
                           "plots (several families: DIR/<family>/ each, and DIR/bench.json "
                           "with a 'families' entry).")
    bench.add_argument("--episodes", type=_positive_int, default=1000)
    bench.add_argument("--obstacles", type=_positive_int, default=10)
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--modes", default="noaf,af,af+sm",
                       help="comma-separated: noaf (no adaptive function), af, af+sm (with "
                       "safety mode); default all three")
    bench.add_argument("--workers", type=_positive_int, default=None,
                       help="worker processes of an embedded Dask cluster on 127.0.0.1; 1 runs "
                       "in this process (default: a local pool of one process per core, no "
                       "Dask: it starts in milliseconds)")
    bench.add_argument("--cluster", default=None, metavar="tcp://HOST:PORT",
                       help="run the chunks of episodes on a running Dask scheduler instead "
                       "(`dask scheduler`, `dask worker`); results are identical")
    bench.add_argument("--perception", choices=("truth", "estimated"), default="truth")
    bench.add_argument("--shapes", default="ellipse",
                       help="obstacle shapes drawn in turn: ellipse, circle, rectangle, polygon "
                       "(L-shaped wall), wall (default ellipse, as SPEC §4)")
    bench.add_argument("--family", default="random",
                       help="comma-separated scenario families: random (SPEC §4, default), "
                       "clutter (25 obstacles), narrow (gaps of 0.3-1.2 m on the way), walls "
                       "(long thin walls, a barrier with one opening, corridors), movers "
                       "(crossers at 0.2-0.5 m/s), near-target (target 0.3-1 m from a "
                       "surface), start-near (start 0.1-0.4 m from a surface), ackermann (the "
                       "random scenes, car-like robot with r_min 0.9 m). --obstacles and "
                       "--shapes apply to random and ackermann")
    bench.add_argument("--method", default="lcnav",
                       help="comma-separated: lcnav (the navigator, modes from --modes; "
                       "default), paper (the printed method: NavigatorParams.method = paper; "
                       "modes paper:noaf... beside lcnav), dwa (the dynamic-window baseline, "
                       "mode dwa), e.g. lcnav,dwa")
    bench.add_argument("--out", default="runs/bench")
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    bench.set_defaults(func=cmd_bench)

    sc = sub.add_parser("scenarios", help="list the shipped scenarios")
    sc.set_defaults(func=cmd_scenarios)

    # Subcommands that live with the code they drive; each module registers its own parser.
    # Running one of the commands above needs none of them (their imports cost ~1 s of CPU:
    # the bus, the renderer, matplotlib), so they are left out then.
    if command in BUILTIN_COMMANDS:
        return parser
    for module in ("lcnav.launcher", "lcnav.logtools", "lcnav.render_cmd", "lcnav.report",
                   "lcnav.bench_perception", "lcnav.sweep", "lcnav.replay"):
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            continue
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else argv
    parser = build_parser(words[0] if words else None)
    args = parser.parse_args(words)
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
