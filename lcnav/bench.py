"""`lcnav bench`: the Monte-Carlo protocol of SPEC §4, and the benchmark families.

N scenarios of each family (`lcnav_core.families`; `random` is SPEC §4's protocol), each run
under every mode (paired), batched through numpy inside each worker and spread over worker
processes. The modes come from the methods: `lcnav` and `paper` give noaf / af / af+sm with
`NavigatorParams.method` set, `dwa` the dynamic-window baseline (`lcnav_core.dwa`) on the same
scenes. Writes `bench.json`, `bench.md`, `episodes.json` and PNG plots (with several
families: one directory of those per family, and a `bench.json` holding them all).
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
from lcnav_core.dwa import DwaParams
from lcnav_core.errors import LcnavInputError
from lcnav_core.families import FAMILIES, family_navigator, family_scenario
from lcnav_core.metrics import distribution
from lcnav_core.scenario import GeneratorParams, Scenario, random_scenario
from lcnav_core.sim import EpisodeResult, run_episodes

MODES: dict[str, dict[str, bool]] = {
    "noaf": {"adaptive": False, "safety": False},
    "af": {"adaptive": True, "safety": False},
    "af+sm": {"adaptive": True, "safety": True},
}
METHODS = ("lcnav", "paper", "dwa")
DWA_MODE = "dwa"


def parse_modes(text: str) -> list[str]:
    modes = [m.strip() for m in text.split(",") if m.strip()]
    for m in modes:
        if m not in MODES:
            raise LcnavInputError(f"--modes: unknown mode '{m}' (choose from {', '.join(MODES)})")
    if not modes:
        raise LcnavInputError("--modes: give at least one mode, e.g. noaf,af,af+sm")
    return modes


def parse_methods(text: str) -> list[str]:
    methods = [m.strip() for m in text.split(",") if m.strip()]
    for m in methods:
        if m not in METHODS:
            raise LcnavInputError(
                f"--method: unknown method '{m}' (choose from {', '.join(METHODS)})")
    if not methods or len(set(methods)) != len(methods):
        raise LcnavInputError("--method: give each method once, e.g. lcnav or lcnav,dwa")
    return methods


@dataclasses.dataclass(frozen=True)
class ModeSpec:
    """How one mode of a bench runs: the navigator's switches, or the DWA planner."""

    method: str  # lcnav | paper | dwa
    changes: dict[str, Any]  # NavigatorParams fields (adaptive, safety, method)
    planner: DwaParams | None = None


def mode_specs(methods: Sequence[str], modes: Sequence[str]) -> dict[str, ModeSpec]:
    """The bench's modes by name: `noaf`, `af`, `af+sm` for `lcnav` (or for `paper` alone;
    `paper:af` ... beside `lcnav`) and `dwa`."""
    out: dict[str, ModeSpec] = {}
    for method in methods:
        if method == "dwa":
            out[DWA_MODE] = ModeSpec("dwa", {}, DwaParams())
            continue
        for m in modes:
            name = f"paper:{m}" if method == "paper" and "lcnav" in methods else m
            out[name] = ModeSpec(method, {**MODES[m], "method": method})
    return out


def family_stream(family: str) -> int:
    """The third seed word of a family's scenarios (random and ackermann share the random
    protocol's two-word streams, so ackermann runs the random scenes)."""
    return FAMILIES.index(family)


def make_scenarios(episodes: int, obstacles: int, seed: int,
                   kinds: tuple[str, ...] = ("ellipse",), family: str = "random",
                   ) -> list[Scenario]:
    """The protocol's scenarios: episode i is drawn from its own stream (seed, i), so a
    scenario does not depend on how many others are drawn."""
    return [make_scenario(i, obstacles, seed, kinds, family) for i in range(episodes)]


def make_scenario(i: int, obstacles: int, seed: int, kinds: tuple[str, ...],
                  family: str = "random") -> Scenario:
    """Episode i's scenario of a family, drawn from its own stream: (seed, i) for the random
    protocol (and the ackermann family, its car-like twin), (seed, i, k) for family k.
    `obstacles` and `kinds` apply to those two."""
    return family_episode(family, GeneratorParams(obstacles=obstacles, kinds=kinds), seed, i)


def family_episode(family: str, gen: GeneratorParams, seed: int, i: int) -> Scenario:
    """Episode i of `family` with seed `seed` and generator `gen` (`lcnav sweep` draws its
    scenes here too, so a sweep and a bench see the same ones)."""
    if family == "random":
        return random_scenario(np.random.default_rng([seed, i]), gen, name=f"random-{seed}-{i}")
    if family == "ackermann":
        rng = np.random.default_rng([seed, i])
    else:
        rng = np.random.default_rng([seed, i, family_stream(family)])
    return family_scenario(family, rng, gen=gen, name=f"{family}-{seed}-{i}")


def _run_chunk(args: tuple[str, list[tuple[str, int]], dict[str, ModeSpec], int, int,
                           tuple[str, ...], str],
               ) -> tuple[str, list[tuple[str, int]], list[EpisodeResult]]:
    """One worker's share of one family: it draws its own scenarios (so generation runs in
    parallel too). Modes of one method share a batch; DWA runs in a batch of its own."""
    family, part, specs, obstacles, seed, kinds, perception = args
    drawn = {i: make_scenario(i, obstacles, seed, kinds, family)
             for i in sorted({i for _, i in part})}
    base = family_navigator(family)
    out: list[EpisodeResult | None] = [None] * len(part)
    for method in dict.fromkeys(specs[m].method for m, _ in part):
        rows = [k for k, (m, _) in enumerate(part) if specs[m].method == method]
        jobs = [part[k] for k in rows]
        planner = specs[jobs[0][0]].planner
        # One parameter object per mode (replace() validates: ~0.1 ms each).
        by_mode = {m: dataclasses.replace(base, **specs[m].changes) for m in dict.fromkeys(
            m for m, _ in jobs)}
        params = [by_mode[m] for m, _ in jobs]
        record = tuple(k for k, (_, i) in enumerate(jobs) if i == 0)
        res = run_episodes([drawn[i] for _, i in jobs], params,
                           [seed * 1_000_003 + i for _, i in jobs], perception, record=record,
                           planner=planner)
        for k, r in zip(rows, res, strict=True):
            out[k] = r
    return family, part, [r for r in out if r is not None]


def run_protocol(episodes: int = 1000, obstacles: int = 10, seed: int = 0,
                 modes: Sequence[str] = ("noaf", "af", "af+sm"), workers: int | None = None,
                 perception: str = "truth", kinds: tuple[str, ...] = ("ellipse",),
                 chunk: int | None = None, progress: Any = None, cluster: str | None = None,
                 family: str | Sequence[str] = "random", methods: Sequence[str] = ("lcnav",),
                 ) -> tuple[dict[str, Any], dict[str, list[EpisodeResult]]]:
    """Run the protocol on one family, or on several (`family` a list); returns (the
    bench.json mapping, per-mode episode results), the results keyed `family/mode` for
    several families.

    `workers`: in this process (1), or an embedded Dask cluster of that many worker
    processes; by default (neither `workers` nor `cluster`) a local pool of one forked
    process per core, which starts in milliseconds where a Dask cluster takes seconds;
    `cluster`: the address of a running Dask scheduler (lcnav.distributed). The results do
    not depend on any of these, nor on `chunk`.
    """
    t0 = time.perf_counter()
    families = [family] if isinstance(family, str) else list(family)
    specs = mode_specs(methods, modes)
    # The modes are paired on the same scenarios and differ only in two switches, so they run
    # in one batch: fewer, larger numpy calls, and one slow tail per chunk instead of one per
    # mode and chunk (a timed-out episode runs 2400 ticks with a nearly empty batch). Jobs
    # are ordered by scenario so that each worker draws only the scenarios it runs.
    jobs = [(mode, i) for i in range(episodes) for mode in specs]
    results: dict[str, dict[str, list[EpisodeResult | None]]] = {
        fam: {m: [None] * episodes for m in specs} for fam in families}
    walls = dict.fromkeys(families, 0.0)

    def collect(fam: str, part: list[tuple[str, int]], res: list[EpisodeResult],
                wall: float) -> None:
        for (mode, i), r in zip(part, res, strict=True):
            results[fam][mode][i] = r
        walls[fam] = max(walls[fam], wall)
        if progress:
            progress(len(res))

    prepare = distributed.warm_kernels if perception == "estimated" else None
    pool = workers is None and cluster is None
    with distributed.open_engine(workers, cluster, prepare, pool=pool) as engine:
        # Big chunks amortise numpy's per-call cost; estimated perception is a per-robot loop,
        # so small chunks there only buy a smoother progress bar.
        size = chunk or (max(1, -(-len(jobs) // engine.workers)) if perception == "truth"
                         else 75)
        tasks = [(fam, jobs[first:first + size], specs, obstacles, seed, tuple(kinds),
                  perception) for fam in families for first in range(0, len(jobs), size)]
        for _, (fam, part, res) in engine.run(_run_chunk, tasks):
            collect(fam, part, res, time.perf_counter() - t0)
        workers, where = engine.workers, engine.where
    wall = time.perf_counter() - t0
    common = dict(episodes=episodes, obstacles=obstacles, seed=seed, perception=perception,
                  kinds=list(kinds), workers=workers, executor=where, machine=machine_note(),
                  methods=list(methods))
    per_family: dict[str, dict[str, Any]] = {}
    complete: dict[str, dict[str, list[EpisodeResult]]] = {}
    for fam in families:
        complete[fam] = {m: [r for r in rs if r is not None] for m, rs in results[fam].items()}
        # With several families in one run, a family's wall time is when its last chunk
        # came back.
        summary = summarise(complete[fam], walls[fam] if len(families) > 1 else wall)
        summary.update(common, family=fam,
                       mode_methods={m: spec.method for m, spec in specs.items()})
        per_family[fam] = summary
    if len(families) == 1:
        return per_family[families[0]], complete[families[0]]
    combined: dict[str, Any] = {"family": ",".join(families), "families": per_family,
                                "wall_s": wall, **common}
    flat = {f"{fam}/{m}": rs for fam, by_mode in complete.items() for m, rs in by_mode.items()}
    return combined, flat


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


def _versus(mine: list[EpisodeResult], dwa: list[EpisodeResult]) -> dict[str, Any]:
    """A mode against the DWA baseline on the same scenes: how many each alone reached, and
    the means of time to target, I_v and I_w over the scenes both reached (the per-method
    means weigh each method's own successes: a method that fails the hard scenes looks
    faster there)."""
    both = [(a.metrics, b.metrics) for a, b in zip(mine, dwa, strict=True)
            if a.outcome == "reached" and b.outcome == "reached"]
    out: dict[str, Any] = {
        "both_reached": len(both),
        "only_mode_reached": sum(a.outcome == "reached" and b.outcome != "reached"
                                 for a, b in zip(mine, dwa, strict=True)),
        "only_dwa_reached": sum(b.outcome == "reached" and a.outcome != "reached"
                                for a, b in zip(mine, dwa, strict=True)),
    }
    for key in ("time_to_target_s", "I_v", "I_w"):
        out[key] = ({"mode": float(np.mean([a[key] for a, _ in both])),
                     "dwa": float(np.mean([b[key] for _, b in both]))} if both else None)
    return out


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
        # Gains measure the adaptive function: the DWA baseline has none.
        gains = {m: {k: _gain(results["noaf"], results[m], k) for k in ("I_v", "I_w")}
                 for m in results if m not in ("noaf", DWA_MODE)}
        out["gains_by_mode"] = gains
        if "af" in gains:
            out["gains"] = gains["af"]
        elif gains:
            out["gains"] = next(iter(gains.values()))
    if DWA_MODE in results:
        out["versus_dwa"] = {m: _versus(results[m], results[DWA_MODE])
                             for m in results if m != DWA_MODE}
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
    if "families" in summary:
        return families_table(summary) + "".join(
            "\n" + markdown_table(s) for s in summary["families"].values())
    lines = [
        f"lcnav bench, family {summary.get('family', 'random')}: {summary.get('episodes')} "
        f"scenarios x {len(summary['modes'])} modes, " + (
            f"{summary.get('obstacles')} obstacles, "
            if summary.get("family", "random") in ("random", "ackermann") else "")
        + f"perception {summary.get('perception')}, "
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
    for mode, c in summary.get("versus_dwa", {}).items():
        if c["both_reached"]:
            lines.append("")
            lines.append(
                f"{mode} against dwa on the {c['both_reached']} scenarios both reached "
                f"({c['only_mode_reached']} only {mode}, {c['only_dwa_reached']} only dwa): "
                + "; ".join(f"{k} {_fmt(c[k]['mode'])} against {_fmt(c[k]['dwa'])}"
                            for k in ("time_to_target_s", "I_v", "I_w")))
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


def families_table(summary: dict[str, Any]) -> str:
    """One line per family and mode: the comparison across families."""
    lines = [
        f"lcnav bench, families {summary['family']}: {summary.get('episodes')} scenarios each, "
        f"perception {summary.get('perception')}, seed {summary.get('seed')}; wall "
        f"{summary['wall_s']:.2f} s on {summary.get('machine')}",
        "",
        "| family | mode | success | collision | timeout | I_v mean | I_w mean "
        "| time to target mean (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for fam, fs in summary["families"].items():
        for mode, m in fs["modes"].items():
            lines.append(
                f"| {fam} | {mode} | {_fmt(m['success_rate'], True)} | "
                f"{_fmt(m['collision_rate'], True)} | {_fmt(m['timeout_rate'], True)} | "
                f"{_fmt(m['I_v']['mean'])} | {_fmt(m['I_w']['mean'])} | "
                f"{_fmt(m['time_to_target_s']['mean'])} |")
    return "\n".join(lines) + "\n"


def write_outputs(out_dir: Path, summary: dict[str, Any],
                  results: dict[str, list[EpisodeResult]], plotter: Any = None) -> list[Path]:
    """bench.json, bench.md, episodes.json, traces.json and the PNG plots; with several
    families, those of each family in DIR/<family>/ and the combined bench.json, bench.md.
    Every table is written before the first plot is drawn. `plotter`: a
    `lcnav.plot_child.PlotChild` to draw the plots in (started before the heavy imports);
    None draws them here, in forked processes. A plot that fails raises
    `lcnav.plot_child.PlotError` (the tables are written by then)."""
    from lcnav.plot_child import draw_jobs

    jobs: list[tuple[str, tuple[Any, ...]]] = []
    written = _write_tables(out_dir, summary, results, jobs)
    written += plotter.draw(jobs) if plotter is not None else draw_jobs(jobs)
    return written


def _write_tables(out_dir: Path, summary: dict[str, Any],
                  results: dict[str, list[EpisodeResult]],
                  jobs: list[tuple[str, tuple[Any, ...]]]) -> list[Path]:
    """write_outputs' files but the plots, whose jobs are appended to `jobs`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    if "families" in summary:
        for fam, fs in summary["families"].items():
            mine = {k.split("/", 1)[1]: rs for k, rs in results.items()
                    if k.split("/", 1)[0] == fam}
            written += _write_tables(out_dir / fam, fs, mine, jobs)
        (out_dir / "bench.json").write_text(json.dumps(summary, indent=2))
        (out_dir / "bench.md").write_text(markdown_table(summary))
        return [out_dir / "bench.json", out_dir / "bench.md", *written]
    (out_dir / "bench.json").write_text(json.dumps(summary, indent=2))
    (out_dir / "bench.md").write_text(markdown_table(summary))
    episodes = {mode: [{"outcome": r.outcome, "seed": r.seed, **{k: r.metrics[k] for k in (
        "I_v", "I_w", "time_to_target_s", "path_length_m", "min_clearance_m",
        "stability_violations", "ticks")}} for r in rs] for mode, rs in results.items()}
    (out_dir / "episodes.json").write_text(json.dumps(episodes))
    traces = {mode: rs[0].trace for mode, rs in results.items() if rs and rs[0].trace}
    (out_dir / "traces.json").write_text(json.dumps(traces))
    written += [out_dir / n for n in ("bench.json", "bench.md", "episodes.json", "traces.json")]
    jobs += plot_jobs(out_dir, episodes, traces)
    return written


def plot_bench(out_dir: Path, episodes: dict[str, list[dict[str, Any]]],
               traces: dict[str, Any], parallel: bool = True) -> list[Path]:
    """The protocol's plots: I distributions per mode (log axes); af against noaf on each
    scenario (paired.png); v, w for scenario 0 with and without the adaptive function; G and
    T under safety mode; V over time. `parallel`: drawn by forked processes, one per core
    (matplotlib's layout and text are most of a bench's time after its episodes)."""
    from lcnav.plot_child import draw_jobs

    return draw_jobs(plot_jobs(out_dir, episodes, traces), parallel)


def plot_jobs(out_dir: Path, episodes: dict[str, list[dict[str, Any]]],
              traces: dict[str, Any]) -> list[tuple[str, tuple[Any, ...]]]:
    """`plot_bench`'s plots as (function name in lcnav.plots, arguments) jobs: what a
    plotting process that never imported this module can draw."""
    jobs: list[tuple[str, tuple[Any, ...]]] = []
    per_mode = {mode: {k: [e[k] for e in eps if e["outcome"] == "reached"] for k in ("I_v", "I_w")}
                for mode, eps in episodes.items()}
    jobs.append(("plot_distributions", (per_mode, out_dir / "distributions.png")))
    if "noaf" in episodes and "af" in episodes:
        both = [(b, a) for b, a in zip(episodes["noaf"], episodes["af"], strict=True)
                if b["outcome"] == a["outcome"] == "reached"]
        if both:
            series = {k: ([b[k] for b, _ in both], [a[k] for _, a in both])
                      for k in ("I_v", "I_w")}
            jobs.append(("plot_paired", ({"scenarios": series}, out_dir / "paired.png")))
    if traces:
        jobs.append(("plot_commands", (
            {m: t for m, t in traces.items() if m in ("noaf", "af")} or traces,
            out_dir / "commands.png")))
        sm = traces.get("af+sm") or next(iter(traces.values()))
        jobs.append(("plot_adaptive", (sm, out_dir / "adaptive.png")))
        jobs.append(("plot_lyapunov", (sm, out_dir / "lyapunov.png")))
    return jobs
