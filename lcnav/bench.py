"""`lcnav bench`: the Monte-Carlo protocol of SPEC §4.

N random scenarios, each run under every mode (paired), batched through numpy inside each
worker and spread over worker processes. Writes `bench.json`, `bench.md`, `episodes.json`
and PNG plots.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lcnav import distributed
from lcnav_core.errors import LcnavInputError
from lcnav_core.metrics import distribution
from lcnav_core.navigator import NavigatorParams
from lcnav_core.scenario import GeneratorParams, Scenario, random_scenario
from lcnav_core.sim import EpisodeResult, run_episodes

MODES: dict[str, dict[str, bool]] = {
    "noaf": {"adaptive": False, "safety": False},
    "af": {"adaptive": True, "safety": False},
    "af+sm": {"adaptive": True, "safety": True},
}


def parse_modes(text: str) -> list[str]:
    modes = [m.strip() for m in text.split(",") if m.strip()]
    for m in modes:
        if m not in MODES:
            raise LcnavInputError(f"--modes: unknown mode '{m}' (choose from {', '.join(MODES)})")
    if not modes:
        raise LcnavInputError("--modes: give at least one mode, e.g. noaf,af,af+sm")
    return modes


def make_scenarios(episodes: int, obstacles: int, seed: int,
                   kinds: tuple[str, ...] = ("ellipse",)) -> list[Scenario]:
    """The protocol's scenarios: episode i is drawn from its own stream (seed, i), so a
    scenario does not depend on how many others are drawn."""
    return [make_scenario(i, obstacles, seed, kinds) for i in range(episodes)]


def make_scenario(i: int, obstacles: int, seed: int, kinds: tuple[str, ...]) -> Scenario:
    """Episode i's scenario, drawn from its own stream (seed, i)."""
    gen = GeneratorParams(obstacles=obstacles, kinds=kinds)
    return random_scenario(np.random.default_rng([seed, i]), gen, name=f"random-{seed}-{i}")


def _run_chunk(args: tuple[list[tuple[str, int]], dict[str, NavigatorParams], int, int,
                           tuple[str, ...], str],
               ) -> tuple[list[tuple[str, int]], list[EpisodeResult]]:
    """One worker's share: it draws its own scenarios (so generation runs in parallel too)."""
    part, mode_params, obstacles, seed, kinds, perception = args
    drawn = {i: make_scenario(i, obstacles, seed, kinds) for i in sorted({i for _, i in part})}
    record = tuple(k for k, (_, i) in enumerate(part) if i == 0)
    return part, run_episodes([drawn[i] for _, i in part], [mode_params[m] for m, _ in part],
                              [seed * 1_000_003 + i for _, i in part], perception, record=record)


def run_protocol(episodes: int = 1000, obstacles: int = 10, seed: int = 0,
                 modes: Sequence[str] = ("noaf", "af", "af+sm"), workers: int | None = None,
                 perception: str = "truth", kinds: tuple[str, ...] = ("ellipse",),
                 chunk: int | None = None, progress: Any = None, cluster: str | None = None,
                 ) -> tuple[dict[str, Any], dict[str, list[EpisodeResult]]]:
    """Run the protocol; returns (the bench.json mapping, per-mode episode results).

    `workers`: in this process (1), or an embedded Dask cluster of that many worker
    processes (default one per core); `cluster`: the address of a running Dask scheduler
    (lcnav.distributed). The results do not depend on either, nor on `chunk`.
    """
    t0 = time.perf_counter()
    # The modes are paired on the same scenarios and differ only in two switches, so they run
    # in one batch: fewer, larger numpy calls, and one slow tail per chunk instead of one per
    # mode and chunk (a timed-out episode runs 2400 ticks with a nearly empty batch). Jobs
    # are ordered by scenario so that each worker draws only the scenarios it runs.
    jobs = [(mode, i) for i in range(episodes) for mode in modes]
    base = NavigatorParams()
    mode_params = {mode: dataclasses.replace(base, **MODES[mode]) for mode in modes}
    results: dict[str, list[EpisodeResult | None]] = {m: [None] * episodes for m in modes}

    def collect(part: list[tuple[str, int]], res: list[EpisodeResult]) -> None:
        for (mode, i), r in zip(part, res, strict=True):
            results[mode][i] = r
        if progress:
            progress(len(res))

    prepare = distributed.warm_kernels if perception == "estimated" else None
    with distributed.open_engine(workers, cluster, prepare) as engine:
        # Big chunks amortise numpy's per-call cost; estimated perception is a per-robot loop,
        # so small chunks there only buy a smoother progress bar.
        size = chunk or (max(1, -(-len(jobs) // engine.workers)) if perception == "truth"
                         else 75)
        tasks = [(jobs[first:first + size], mode_params, obstacles, seed, tuple(kinds),
                  perception) for first in range(0, len(jobs), size)]
        for _, (part, res) in engine.run(_run_chunk, tasks):
            collect(part, res)
        workers, where = engine.workers, engine.where
    wall = time.perf_counter() - t0
    complete = {m: [r for r in rs if r is not None] for m, rs in results.items()}
    summary = summarise(complete, wall)
    summary.update(episodes=episodes, obstacles=obstacles, seed=seed, perception=perception,
                   kinds=list(kinds), workers=workers, executor=where, machine=machine_note())
    return summary, complete


def machine_note() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _gain(base: list[EpisodeResult], other: list[EpisodeResult], key: str) -> dict[str, Any]:
    """1 - I(other)/I(base) over the scenarios both runs reached (paired)."""
    pairs = [(b.metrics[key], o.metrics[key]) for b, o in zip(base, other, strict=True)
             if b.outcome == "reached" and o.outcome == "reached" and b.metrics[key] > 0]
    if not pairs:
        return {"ratio_of_means": None, "median_paired": None, "pairs": 0}
    arr = np.array(pairs)
    return {"ratio_of_means": float(1.0 - arr[:, 1].mean() / arr[:, 0].mean()),
            "median_paired": float(np.median(1.0 - arr[:, 1] / arr[:, 0])), "pairs": len(pairs)}


def summarise(results: dict[str, list[EpisodeResult]], wall_s: float) -> dict[str, Any]:
    """The bench.json mapping from per-mode episode results."""
    modes: dict[str, Any] = {}
    for mode, rs in results.items():
        n = len(rs)
        outcomes = [r.outcome for r in rs]
        events: dict[str, int] = {}
        for r in rs:
            for k, v in r.metrics["events"].items():
                events[k] = events.get(k, 0) + v
        modes[mode] = {
            "episodes": n,
            "success_rate": outcomes.count("reached") / n,
            "collision_rate": outcomes.count("collision") / n,
            "timeout_rate": outcomes.count("timeout") / n,
            "I_v": distribution([r.metrics["I_v"] for r in rs if r.outcome == "reached"]),
            "I_w": distribution([r.metrics["I_w"] for r in rs if r.outcome == "reached"]),
            "time_to_target_s": distribution([r.metrics["time_to_target_s"] for r in rs]),
            "path_length_m": distribution([r.metrics["path_length_m"] for r in rs
                                           if r.outcome == "reached"]),
            "min_clearance_m": distribution([r.metrics["min_clearance_m"] for r in rs]),
            "stability_violations": distribution([r.metrics["stability_violations"] for r in rs]),
            "events": events,
            # A mover running into a robot that had stopped: counted apart, not a collision.
            "struck_while_stopped_rate": outcomes.count("struck_while_stopped") / n,
            # The safety layer: the fraction of ticks it changed the command for an obstacle.
            "intervention_fraction": distribution([r.metrics.get("intervention_fraction", 0.0)
                                                   for r in rs]),
            "ticks_with_intervention": sum(r.metrics.get("interventions", 0) for r in rs)
            / max(1, sum(r.metrics["ticks"] for r in rs)),
            "filter_stability_violations": sum(r.metrics.get("filter_stability_violations", 0)
                                               for r in rs),
            "max_obstacle_switches_1s": max((r.metrics.get("max_obstacle_switches_1s", 0)
                                             for r in rs), default=0),
            "collided_episodes": [i for i, r in enumerate(rs) if r.outcome == "collision"][:50],
            "timed_out_episodes": [i for i, r in enumerate(rs) if r.outcome == "timeout"][:50],
        }
    out: dict[str, Any] = {"modes": modes, "wall_s": wall_s}
    if "noaf" in results:
        gains = {m: {k: _gain(results["noaf"], results[m], k) for k in ("I_v", "I_w")}
                 for m in results if m != "noaf"}
        out["gains_by_mode"] = gains
        if "af" in gains:
            out["gains"] = gains["af"]
        elif gains:
            out["gains"] = next(iter(gains.values()))
    total = sum(r.metrics["ticks"] for rs in results.values() for r in rs)
    out["robot_steps"] = total
    out["episodes_per_s"] = sum(len(rs) for rs in results.values()) / wall_s if wall_s else None
    out["robot_steps_per_s"] = total / wall_s if wall_s else None
    return out


def _fmt(v: Any, pct: bool = False) -> str:
    if v is None:
        return "-"
    return f"{100 * v:.1f} %" if pct else f"{v:.3f}"


def markdown_table(summary: dict[str, Any]) -> str:
    lines = [
        f"lcnav bench: {summary.get('episodes')} scenarios x {len(summary['modes'])} modes, "
        f"{summary.get('obstacles')} obstacles, perception {summary.get('perception')}, "
        f"seed {summary.get('seed')}; wall {summary['wall_s']:.2f} s on {summary.get('machine')}",
        "",
        "| mode | success | collision | timeout | I_v mean | I_v median | I_w mean | I_w median "
        "| time to target mean (s) | min clearance median (m) | ticks with intervention "
        "| max obstacle switches in 1 s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for mode, m in summary["modes"].items():
        lines.append(
            f"| {mode} | {_fmt(m['success_rate'], True)} | {_fmt(m['collision_rate'], True)} | "
            f"{_fmt(m['timeout_rate'], True)} | {_fmt(m['I_v']['mean'])} | "
            f"{_fmt(m['I_v']['median'])} | {_fmt(m['I_w']['mean'])} | {_fmt(m['I_w']['median'])} | "
            f"{_fmt(m['time_to_target_s']['mean'])} | {_fmt(m['min_clearance_m']['median'])} | "
            f"{_fmt(m.get('ticks_with_intervention'), True)} | "
            f"{m.get('max_obstacle_switches_1s', '-')} |")
    for mode, g in summary.get("gains_by_mode", {}).items():
        lines.append("")
        lines.append(
            f"Smoothness gain of {mode} over noaf (1 - I({mode})/I(noaf), {g['I_v']['pairs']} "
            f"paired scenarios reached by both): I_v ratio of means "
            f"{_fmt(g['I_v']['ratio_of_means'], True)}, "
            f"median paired {_fmt(g['I_v']['median_paired'], True)}; I_w ratio of means "
            f"{_fmt(g['I_w']['ratio_of_means'], True)}, median paired "
            f"{_fmt(g['I_w']['median_paired'], True)}")
    return "\n".join(lines) + "\n"


def write_outputs(out_dir: Path, summary: dict[str, Any],
                  results: dict[str, list[EpisodeResult]]) -> list[Path]:
    """bench.json, bench.md, episodes.json, traces.json and the PNG plots."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    (out_dir / "bench.json").write_text(json.dumps(summary, indent=2))
    (out_dir / "bench.md").write_text(markdown_table(summary))
    episodes = {mode: [{"outcome": r.outcome, "seed": r.seed, **{k: r.metrics[k] for k in (
        "I_v", "I_w", "time_to_target_s", "path_length_m", "min_clearance_m",
        "stability_violations", "ticks")}} for r in rs] for mode, rs in results.items()}
    (out_dir / "episodes.json").write_text(json.dumps(episodes))
    traces = {mode: rs[0].trace for mode, rs in results.items() if rs and rs[0].trace}
    (out_dir / "traces.json").write_text(json.dumps(traces))
    written += [out_dir / n for n in ("bench.json", "bench.md", "episodes.json", "traces.json")]
    written += plot_bench(out_dir, episodes, traces)
    return written


def plot_bench(out_dir: Path, episodes: dict[str, list[dict[str, Any]]],
               traces: dict[str, Any]) -> list[Path]:
    """The protocol's plots: I distributions per mode (log axes); af against noaf on each
    scenario (paired.png); v, w for scenario 0 with and without the adaptive function; G and
    T under safety mode; V over time."""
    from lcnav import plots

    paths = []
    per_mode = {mode: {k: [e[k] for e in eps if e["outcome"] == "reached"] for k in ("I_v", "I_w")}
                for mode, eps in episodes.items()}
    p = out_dir / "distributions.png"
    plots.plot_distributions(per_mode, p)
    paths.append(p)
    if "noaf" in episodes and "af" in episodes:
        both = [(b, a) for b, a in zip(episodes["noaf"], episodes["af"], strict=True)
                if b["outcome"] == a["outcome"] == "reached"]
        if both:
            p = out_dir / "paired.png"
            series = {k: ([b[k] for b, _ in both], [a[k] for _, a in both])
                      for k in ("I_v", "I_w")}
            plots.plot_paired({"scenarios": series}, p)
            paths.append(p)
    if traces:
        p = out_dir / "commands.png"
        plots.plot_commands({m: t for m, t in traces.items() if m in ("noaf", "af")} or traces, p)
        paths.append(p)
        sm = traces.get("af+sm") or next(iter(traces.values()))
        p = out_dir / "adaptive.png"
        plots.plot_adaptive(sm, p)
        paths.append(p)
        p = out_dir / "lyapunov.png"
        plots.plot_lyapunov(sm, p)
        paths.append(p)
    return paths
