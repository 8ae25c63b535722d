"""`lcnav report SRC -o DIR`: PNG plots and an `index.html` for a run or a bench.

SRC is one of:

* an MCAP log (``*.mcap``): the trace is rebuilt from the ``nav_state`` and ``pose`` topics
  (joined by tick), clearance from ``truth``; estimator accuracy from ``truth`` and
  ``obstacles`` (source "estimated") when both are present. A truncated log reports what it
  holds and says what is missing;
* a run directory: ``result.json`` (``lcnav sim``: metrics and the trace), or
  ``summary.json`` + ``log.mcap`` (``lcnav up``);
* a bench directory: ``bench.json`` (the metrics table per mode), with ``episodes.json``
  (per-episode I_v, I_w: the distributions) and ``traces.json`` (one trace per mode) when
  ``lcnav bench`` wrote them.

Each figure is a function of `lcnav.plots`; the page lists the metrics and embeds the PNGs.
"""

from __future__ import annotations

import argparse
import html
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lcnav import plots
from lcnav_core.errors import LcnavInputError
from lcnav_core.geometry import point_ellipse_distance, point_polygon_distance
from lcnav_core.navigator import CONTROLLER_NAMES, EVENT_NAMES, PHASE_NAMES
from lcnav_core.safety import FILTER_NAMES
from lcnav_core.sim import TRACE_FIELDS

__all__ = ["Report", "make_report", "register", "trace_from_log"]

_EVENT_BITS = {name: bit for bit, name in EVENT_NAMES.items()}


@dataclass
class Report:
    """What `make_report` wrote: the page, the figures, the notes shown on the page."""

    index: Path
    figures: dict[str, Path] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------
# An MCAP log -> trace, scene and estimator errors.


@dataclass
class LogData:
    trace: dict[str, list[float]]
    truth: Any  # the first Truth message (services.bus.messages.Truth) or None
    estimator: dict[str, list[float]] | None
    notes: list[str]
    robot_radius_m: float


def trace_from_log(path: str | Path, robot: str | None = None,
                   robot_radius_m: float = 0.3) -> LogData:
    """Rebuild a TRACE_FIELDS column dict from a log: one row per nav_state message, joined
    with the pose of the same tick. Columns the stack does not publish (theta_d_dot, delta_m,
    cycle axes) are NaN. Clearance is recomputed from the truth of that tick (robot disc of
    `robot_radius_m` against the true shapes)."""
    from services.render.replay import LogReport, read_log

    rep = LogReport(Path(path))
    poses: dict[int, Any] = {}
    navs: list[Any] = []
    truths: dict[int, Any] = {}
    estimated: dict[int, Any] = {}
    first_truth = None
    safety: dict[int, float] = {}
    for _robot, name, m in read_log(path, robot, ("pose", "nav_state", "truth", "obstacles",
                                                  "safety"), rep):
        if name == "safety":
            safety[m.tick] = m.h_min_m if m.h_min_m is not None else math.inf
        elif name == "pose":
            poses[m.tick] = m
        elif name == "nav_state":
            navs.append(m)
        elif name == "truth":
            truths[m.tick] = m
            first_truth = first_truth or m
        elif name == "obstacles" and m.source == "estimated":
            estimated[m.tick] = m
    notes = rep.missing()
    trace: dict[str, list[float]] = {f: [] for f in TRACE_FIELDS}
    last_truth = None
    truth_ticks = sorted(truths)
    ti = 0
    for nav in navs:
        pose = poses.get(nav.tick)
        if pose is None:
            continue
        while ti < len(truth_ticks) and truth_ticks[ti] <= nav.tick:
            last_truth = truths[truth_ticks[ti]]
            ti += 1
        row = {
            "t_s": nav.stamp_s, "x_m": pose.x_m, "y_m": pose.y_m, "theta_rad": pose.theta_rad,
            "v_nominal": nav.v_nominal_m_s, "w_nominal": nav.w_nominal_rad_s, "v": nav.v_m_s,
            "w": nav.w_rad_s, "g_v": nav.G_v, "g_w": nav.G_w, "T_s": nav.T_s, "V": nav.V,
            "theta_d": nav.theta_d_rad, "theta_d_dot": math.nan, "theta_e": nav.theta_e_rad,
            "controller": float(_index(CONTROLLER_NAMES, nav.controller)),
            "avoided_id": float(nav.avoided_id), "direction": float(nav.direction),
            "phase": float(_index(PHASE_NAMES, nav.phase)),
            "events": float(sum(_EVENT_BITS.get(e, 0) for e in nav.events)),
            "stability_ok": float(nav.stability_ok),
            "clearance_m": _clearance(pose.x_m, pose.y_m, last_truth, robot_radius_m),
            "delta_m": math.nan, "cycle_a_m": math.nan, "cycle_b_m": math.nan,
            "v_unfiltered": nav.v_unfiltered_m_s, "w_unfiltered": nav.w_unfiltered_rad_s,
            "filter_code": float(_index(FILTER_NAMES, nav.filter)),
            "h_min_m": safety.get(nav.tick, math.nan),
        }
        for k, v in row.items():
            trace[k].append(float(v))
    if navs and not trace["t_s"]:
        notes.append("nav_state and pose ticks never match: no trace could be joined")
    est = _estimator_series(truths, estimated) if truths and estimated else None
    return LogData(trace, first_truth, est, notes, robot_radius_m)


def _index(names: Sequence[str], name: str) -> int:
    return names.index(name) if name in names else -1


def _clearance(x: float, y: float, truth: Any, radius: float) -> float:
    if truth is None or not truth.obstacles:
        return math.nan
    p = np.array([x, y])
    best = math.inf
    for o in truth.obstacles:
        if o.kind in ("rectangle", "polygon") and o.vertices:
            d = float(point_polygon_distance(p, np.asarray(o.vertices)))
        else:
            d = float(point_ellipse_distance(p, np.asarray(o.ellipse)))
        best = min(best, d)
    return best - radius


def _estimator_series(truths: Mapping[int, Any], estimated: Mapping[int, Any],
                      every: int = 10) -> dict[str, list[float]]:
    """Mean centre error, IoU and enclosed fraction over the tracks, every `every` ticks
    (the raster IoU costs ~1 ms per track)."""
    out: dict[str, list[float]] = {"t_s": [], "centre_error_m": [], "iou": [], "enclosed": [],
                                   "n_tracks": []}
    for tick in sorted(estimated)[::every]:
        truth = truths.get(tick) or truths[min(truths, key=lambda k: abs(k - tick))]
        est = estimated[tick]
        errs = plots.estimator_errors([o.ellipse for o in truth.obstacles],
                                      [t.ellipse for t in est.tracks])
        out["t_s"].append(est.stamp_s)
        out["n_tracks"].append(float(len(est.tracks)))
        for k in ("centre_error_m", "iou", "enclosed"):
            out[k].append(float(np.mean([e[k] for e in errs])) if errs else math.nan)
    return out


# ---------------------------------------------------------------------------------------------
# Metrics from a trace (when no result.json says them).


def trace_metrics(trace: Mapping[str, Sequence[float]]) -> dict[str, Any]:
    """I_v, I_w (sum of |u_k - u_(k-1)| over the applied commands, SPEC §4), events by kind,
    stability violations outside event ticks, minimum clearance, duration, path length."""
    v, w = np.asarray(trace["v"]), np.asarray(trace["w"])
    x, y = np.asarray(trace["x_m"]), np.asarray(trace["y_m"])
    ev = np.asarray(trace["events"]).astype(np.int64)
    ok = np.asarray(trace["stability_ok"]) > 0.5
    clearance = np.asarray(trace["clearance_m"])
    t = np.asarray(trace["t_s"])
    return {
        "I_v": float(np.sum(np.abs(np.diff(v)))), "I_w": float(np.sum(np.abs(np.diff(w)))),
        "duration_s": float(t[-1] - t[0]) if t.size else 0.0,
        "path_length_m": float(np.sum(np.hypot(np.diff(x), np.diff(y)))),
        "min_clearance_m": float(np.nanmin(clearance)) if np.any(np.isfinite(clearance))
        else None,
        "events": {name: int(np.sum((ev & bit) != 0)) for bit, name in EVENT_NAMES.items()},
        "stability_violations": int(np.sum(~ok & (ev == 0))),
        "ticks": int(t.size),
    }


# ---------------------------------------------------------------------------------------------
# The report.


def _run_figures(out: Path, trace: Mapping[str, Sequence[float]], scene: Any,
                 estimator: Mapping[str, Sequence[float]] | None, rep: Report) -> None:
    if not trace.get("t_s"):
        rep.notes.append("the trace is empty: no time-series figures")
        return
    rep.figures["commands"] = plots.plot_commands({"run": trace}, out / "commands.png")
    rep.figures["adaptive"] = plots.plot_adaptive(trace, out / "adaptive.png")
    rep.figures["lyapunov"] = plots.plot_lyapunov(trace, out / "lyapunov.png")
    if "filter_code" in trace and len(trace["filter_code"]) == len(trace["t_s"]):
        rep.figures["safety"] = plots.plot_safety(trace, out / "safety.png")
    if np.any(np.isfinite(np.asarray(trace["clearance_m"], dtype=float))):
        rep.figures["clearance"] = plots.plot_clearance(trace, out / "clearance.png")
    else:
        rep.notes.append("no clearance figure: the source has no true obstacles")
    if scene is not None:
        rep.figures["trajectory"] = plots.plot_trajectory(trace, scene, out / "trajectory.png")
    else:
        rep.notes.append("no trajectory figure: the obstacles of the run are unknown")
    if estimator is not None and estimator.get("t_s"):
        rep.figures["estimator"] = plots.plot_estimator_error(estimator, out / "estimator.png")


def _scene_for(result: Mapping[str, Any], notes: list[str]) -> Any:
    name = result.get("scenario")
    if isinstance(name, Mapping):
        return name
    if isinstance(name, str):
        from lcnav_core.scenario import load_scenario

        try:
            return load_scenario(name)
        except LcnavInputError as exc:
            notes.append(f"scenario {name!r} not found ({exc}); trajectory drawn without it")
    return None


def make_report(src: str | Path, out: str | Path) -> Report:
    """Write the figures and `out/index.html` for `src` (see the module docstring)."""
    src, out = Path(src), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rep = Report(out / "index.html")
    title = src.name
    tables: list[str] = []
    if src.is_file() and src.suffix == ".mcap":
        _from_log(src, out, rep, tables)
    elif src.is_dir() and (src / "bench.json").is_file():
        _from_bench(src, out, rep, tables)
    elif src.is_dir() and (src / "result.json").is_file():
        result = _load_json(src / "result.json")
        trace = result.get("trace")
        metrics = result.get("metrics") or {}
        head = {"outcome": result.get("outcome"), "seed": result.get("seed"),
                "scenario": result.get("scenario") if isinstance(result.get("scenario"), str)
                else None, "perception": result.get("perception")}
        tables.append(_table("Run", {**{k: v for k, v in head.items() if v is not None},
                                     **metrics}))
        if not trace:
            rep.notes.append("result.json has no trace (run recorded without one): "
                             "metrics only")
        else:
            _run_figures(out, trace, _scene_for(result, rep.notes), None, rep)
    elif src.is_dir() and (src / "log.mcap").is_file():
        if (src / "summary.json").is_file():
            tables.append(_table("Run summary", _load_json(src / "summary.json")))
        else:
            rep.notes.append("summary.json is missing: metrics recomputed from the log")
        _from_log(src / "log.mcap", out, rep, tables)
    else:
        raise LcnavInputError(
            f"{src}: not something I can report on. Give an .mcap log, a run directory "
            "(result.json, or summary.json + log.mcap) or a bench directory (bench.json)")
    _write_html(rep, title, tables)
    return rep


def _load_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise LcnavInputError(f"{path}: cannot be read as JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise LcnavInputError(f"{path}: expected a JSON object at the top level")
    return data


def _from_log(path: Path, out: Path, rep: Report, tables: list[str]) -> None:
    data = trace_from_log(path)
    rep.notes += data.notes
    if data.trace["t_s"]:
        tables.append(_table("Metrics (recomputed from the log)", trace_metrics(data.trace)))
    _run_figures(out, data.trace, data.truth, data.estimator, rep)


def _from_bench(src: Path, out: Path, rep: Report, tables: list[str]) -> None:
    bench = _load_json(src / "bench.json")
    modes = bench.get("modes") or {}
    head = {k: bench[k] for k in ("episodes", "obstacles", "perception", "seed", "machine",
                                  "wall_s") if k in bench}
    if head:
        tables.append(_table("Bench", head))
    rows = {}
    for mode, m in modes.items():
        rows[mode] = {
            "success": m.get("success_rate"), "collision": m.get("collision_rate"),
            "timeout": m.get("timeout_rate"),
            "I_v mean": (m.get("I_v") or {}).get("mean"),
            "I_v median": (m.get("I_v") or {}).get("median"),
            "I_w mean": (m.get("I_w") or {}).get("mean"),
            "I_w median": (m.get("I_w") or {}).get("median"),
            "stability violations mean": (m.get("stability_violations") or {}).get("mean"),
        }
    if rows:
        tables.append(_grid("Per mode", rows))
    gains = bench.get("gains_by_mode") or {}
    if gains:
        tables.append(_grid("Smoothness gain over noaf (1 - I(mode)/I(noaf))", {
            mode: {f"{k} {kind}": g[k][kind] for k in ("I_v", "I_w")
                   for kind in ("ratio_of_means", "median_paired")} for mode, g in gains.items()}))
    if (src / "episodes.json").is_file():
        episodes = json.loads((src / "episodes.json").read_text(encoding="utf-8"))
        per_mode = {mode: {k: [e[k] for e in eps if e.get("outcome") == "reached"]
                           for k in ("I_v", "I_w")} for mode, eps in episodes.items()}
        rep.figures["distributions"] = plots.plot_distributions(per_mode,
                                                                out / "distributions.png")
    else:
        rep.notes.append("episodes.json is missing: no per-mode distributions")
    if (src / "traces.json").is_file():
        traces = json.loads((src / "traces.json").read_text(encoding="utf-8"))
        traces = {m: t for m, t in traces.items() if t}
        if traces:
            rep.figures["commands"] = plots.plot_commands(traces, out / "commands.png")
            first = traces.get("af+sm") or next(iter(traces.values()))
            rep.figures["adaptive"] = plots.plot_adaptive(first, out / "adaptive.png")
            rep.figures["lyapunov"] = plots.plot_lyapunov(first, out / "lyapunov.png")
            rep.figures["clearance"] = plots.plot_clearance(first, out / "clearance.png")
    else:
        rep.notes.append("traces.json is missing: no time-series figures")


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.4g}"
    if isinstance(v, Mapping):
        return ", ".join(f"{html.escape(str(k))}: {_cell(x)}" for k, x in v.items()) or "-"
    if v is None:
        return "-"
    return html.escape(str(v))


def _table(caption: str, rows: Mapping[str, Any]) -> str:
    body = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{_cell(v)}</td></tr>"
                   for k, v in rows.items())
    return f"<h2>{html.escape(caption)}</h2><table>{body}</table>"


def _grid(caption: str, rows: Mapping[str, Mapping[str, Any]]) -> str:
    cols = list(dict.fromkeys(c for r in rows.values() for c in r))
    head = "".join(f"<th>{html.escape(c)}</th>" for c in ["", *cols])
    body = "".join("<tr><th>" + html.escape(str(name)) + "</th>"
                   + "".join(f"<td>{_cell(r.get(c))}</td>" for c in cols) + "</tr>"
                   for name, r in rows.items())
    return f"<h2>{html.escape(caption)}</h2><table><tr>{head}</tr>{body}</table>"


def _write_html(rep: Report, title: str, tables: list[str]) -> None:
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in rep.notes)
    figs = "".join(f'<figure><img src="{p.name}" alt="{html.escape(k)}"><figcaption>'
                   f"{html.escape(k)}</figcaption></figure>" for k, p in rep.figures.items())
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>lcnav report: {html.escape(title)}</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:2em auto}}
table{{border-collapse:collapse;margin-bottom:1em}}td,th{{border:1px solid #ccc;
padding:3px 8px;text-align:left}}img{{max-width:100%}}figure{{margin:1em 0}}
.notes{{background:#fff4e0;padding:.5em 1em}}</style></head><body>
<h1>lcnav report: {html.escape(title)}</h1>
{('<div class="notes"><b>Notes</b><ul>' + notes + '</ul></div>') if notes else ''}
{''.join(tables)}
<h2>Figures</h2>{figs or '<p>none</p>'}
</body></html>
"""
    rep.index.write_text(page, encoding="utf-8")


def _run(args: argparse.Namespace) -> int:
    rep = make_report(args.src, args.out)
    print(f"wrote {rep.index} with {len(rep.figures)} figure(s): {', '.join(rep.figures)}")
    for n in rep.notes:
        print(f"note: {n}", file=sys.stderr)
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add `lcnav report` to an argparse subparsers object; the handler is `args.func`."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "report", help="PNG plots and an index.html for a run, a log or a bench",
        description="Write PNG plots and DIR/index.html (metrics table + plots) for an MCAP "
        "log, a run directory (result.json, or summary.json + log.mcap) or a bench directory "
        "(bench.json, episodes.json, traces.json).")
    p.add_argument("src", type=Path, help="an .mcap log, a run directory or a bench directory")
    p.add_argument("-o", "--out", type=Path, required=True, help="output directory")
    p.set_defaults(func=_run)
    return p
