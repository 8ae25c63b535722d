"""Figures of a run or a bench, over plain data, each written as one PNG.

Every function takes plain Python data (lists of floats, dicts) and a path, draws with
matplotlib's Agg backend (no display needed, safe in worker processes) and writes the PNG.
A ``trace`` is the column dict of ``lcnav_core.sim.TRACE_FIELDS``: one list of floats per
field, one entry per navigator tick. ``controller``, ``phase``, ``direction`` and ``events``
are stored as floats; ``events`` is the bit field of ``lcnav_core.navigator.EVENT_NAMES``.

Used by ``lcnav report`` and ``lcnav bench``; the functions return the path written so callers
can list the figures.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # before pyplot: no display in CI, workers or over ssh

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Ellipse, Polygon
from numpy.typing import NDArray

from lcnav_core.codes import CONTROLLER_NAMES, EVENT_NAMES
from lcnav_core.errors import LcnavInputError

__all__ = [
    "SceneShapes",
    "estimator_errors",
    "plot_adaptive",
    "plot_clearance",
    "plot_commands",
    "plot_distributions",
    "plot_estimator_error",
    "plot_lyapunov",
    "plot_paired",
    "plot_pareto",
    "plot_sensitivity",
    "plot_trajectory",
    "scene_shapes",
]

Trace = Mapping[str, Sequence[float]]
FloatArray = NDArray[np.float64]

# One colour per event kind, stable across figures so a reader learns them once.
EVENT_COLOURS = {
    "controller_switch": "tab:red",
    "obstacle_switch": "tab:purple",
    "phase_repulsive": "tab:orange",
    "setpoint_jump": "tab:brown",
    "target_change": "tab:pink",
}
CONTROLLER_COLOURS = ("tab:blue", "tab:orange", "tab:green")  # attraction, avoidance, reached
DPI = 110


def _column(trace: Trace, name: str, where: str = "trace") -> FloatArray:
    if name not in trace:
        raise LcnavInputError(
            f"{where} has no '{name}' column (it has: {', '.join(sorted(trace)) or 'none'}); "
            "record the run with its trace (lcnav sim keeps it in result.json)")
    return np.asarray(trace[name], dtype=np.float64)


def _save(fig: Figure, path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


def _event_ticks(trace: Trace) -> dict[str, FloatArray]:
    """Event name -> times (s) at which that switch event fired."""
    t = _column(trace, "t_s")
    bits = _column(trace, "events").astype(np.int64)
    return {name: t[(bits & bit) != 0] for bit, name in EVENT_NAMES.items()}


def _mark_events(ax: Any, trace: Trace, legend: bool = True) -> None:
    """Vertical lines at the switch events, one colour per kind (legend once per kind)."""
    for name, times in _event_ticks(trace).items():
        for i, t in enumerate(times):
            ax.axvline(t, color=EVENT_COLOURS[name], lw=0.8, ls=":", alpha=0.9,
                       label=name.replace("_", " ") if (legend and i == 0) else None)


def plot_commands(traces: Mapping[str, Trace], path: str | Path) -> Path:
    """v and w over time for one or more runs (label -> trace): nominal dashed, applied
    solid, switch events of the first run as dotted vertical lines."""
    if not traces:
        raise LcnavInputError("plot_commands needs at least one trace")
    fig, (ax_v, ax_w) = plt.subplots(2, 1, figsize=(10, 6), sharex=True, layout="constrained")
    for i, (label, trace) in enumerate(traces.items()):
        colour = f"C{i}"
        t = _column(trace, "t_s", label)
        ax_v.plot(t, _column(trace, "v", label), color=colour, lw=1.4, label=f"{label} applied")
        ax_v.plot(t, _column(trace, "v_nominal", label), color=colour, lw=0.9, ls="--",
                  alpha=0.8, label=f"{label} nominal")
        ax_w.plot(t, _column(trace, "w", label), color=colour, lw=1.4)
        ax_w.plot(t, _column(trace, "w_nominal", label), color=colour, lw=0.9, ls="--",
                  alpha=0.8)
    first = next(iter(traces.values()))
    _mark_events(ax_v, first)
    _mark_events(ax_w, first, legend=False)
    ax_v.set_ylabel("v (m/s)")
    ax_w.set_ylabel("w (rad/s)")
    ax_w.set_xlabel("time (s)")
    ax_v.set_title("Commands: applied (solid) and nominal (dashed); switch events dotted")
    ax_v.legend(fontsize=7, ncol=3, loc="lower right")
    for ax in (ax_v, ax_w):
        ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_adaptive(trace: Trace, path: str | Path) -> Path:
    """The adaptive function: G_v and G_w (top) and its settling time T (bottom, safety
    mode shortens it inside an ellipse of influence), with switch events marked."""
    t = _column(trace, "t_s")
    fig, (ax_g, ax_t) = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True, layout="constrained")
    ax_g.plot(t, _column(trace, "g_v"), label="G_v (m/s)", color="tab:blue")
    ax_g.plot(t, _column(trace, "g_w"), label="G_w (rad/s)", color="tab:red")
    ax_g.axhline(0.0, color="k", lw=0.5)
    _mark_events(ax_g, trace)
    ax_g.legend(fontsize=7, ncol=3)
    ax_g.set_ylabel("G")
    ax_g.set_title("Adaptive function G and its settling time T")
    ax_t.plot(t, _column(trace, "T_s"), color="tab:green")
    ax_t.set_ylabel("T (s)")
    ax_t.set_xlabel("time (s)")
    for ax in (ax_g, ax_t):
        ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_lyapunov(trace: Trace, path: str | Path) -> Path:
    """V = theta_e^2/2 over time; ticks where eq 17 (K_p > -G_w/theta_e) fails marked with red
    crosses, those outside event ticks (the counted violations) filled."""
    t = _column(trace, "t_s")
    v = _column(trace, "V")
    ok = _column(trace, "stability_ok") > 0.5
    events = _column(trace, "events").astype(np.int64)
    fig, ax = plt.subplots(figsize=(10, 4), layout="constrained")
    ax.plot(t, v, color="tab:blue", lw=1.2, label="V = θe²/2")
    counted = ~ok & (events == 0)
    at_event = ~ok & (events != 0)
    if np.any(counted):
        ax.scatter(t[counted], v[counted], marker="x", color="tab:red", s=18, zorder=3,
                   label=f"eq 17 violated ({int(counted.sum())} ticks, counted)")
    if np.any(at_event):
        ax.scatter(t[at_event], v[at_event], marker="o", facecolors="none",
                   edgecolors="tab:red", s=18, zorder=3,
                   label=f"eq 17 violated at an event ({int(at_event.sum())})")
    _mark_events(ax, trace)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("V (rad²)")
    ax.set_title("Lyapunov function and stability monitor")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_clearance(trace: Trace, path: str | Path) -> Path:
    """Signed clearance between the robot disc and the nearest true obstacle over time
    (negative = collision), with the minimum marked."""
    t = _column(trace, "t_s")
    c = _column(trace, "clearance_m")
    fig, ax = plt.subplots(figsize=(10, 4), layout="constrained")
    ax.plot(t, c, color="tab:blue", lw=1.2)
    ax.axhline(0.0, color="tab:red", lw=1.0, label="contact")
    if c.size:
        i = int(np.argmin(c))
        ax.scatter([t[i]], [c[i]], color="tab:red", zorder=3,
                   label=f"minimum {c[i]:.3f} m at t = {t[i]:.2f} s")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("clearance (m)")
    ax.set_title("Clearance to the nearest true obstacle")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_safety(trace: Trace, path: str | Path) -> Path:
    """The safety layer over time: the method's speed and the applied one (the gap is the
    layer's intervention, shaded where it acted for an obstacle), and its smallest barrier
    value h_min (clearance beyond margin and stopping distance; 0 = at the limit)."""
    t = _column(trace, "t_s")
    v, vu = _column(trace, "v"), _column(trace, "v_unfiltered")
    code = _column(trace, "filter_code")
    h = _column(trace, "h_min_m")
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True, layout="constrained")
    ax1.plot(t, vu, color="tab:gray", lw=1.0, label="v of the method (before the layer)")
    ax1.plot(t, v, color="tab:blue", lw=1.2, label="v applied")
    acted = np.isin(code, (2, 3, 4, 5, 6))  # lcnav_core.safety.INTERVENTIONS
    if acted.any():
        ax1.fill_between(t, vu, v, where=acted, color="tab:orange", alpha=0.4,
                         label=f"intervention ({100 * acted.mean():.1f} % of ticks)")
    ax1.set_ylabel("v (m/s)")
    ax1.set_title("Safety layer: speed before and after it")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    near = np.isfinite(h) & (np.abs(h) < 1e8)
    ax2.plot(t[near], h[near], ".", ms=2, color="tab:purple", label="h_min (nothing near: none)")
    ax2.axhline(0.0, color="tab:red", lw=1.0, label="barrier limit")
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("h_min (m)")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    return _save(fig, path)


@dataclass(frozen=True)
class SceneShapes:
    """What a top-down figure draws: true shapes, target and (if known) the arena."""

    ellipses: tuple[tuple[float, float, float, float, float], ...]  # (h, k, A, B, Omega)
    polygons: tuple[tuple[tuple[float, float], ...], ...]  # vertices, world frame (m)
    target: tuple[float, float, float] | None  # x_m, y_m, radius_m
    arena: tuple[float, float, float, float] | None  # x_min, y_min, x_max, y_max


def scene_shapes(source: Any) -> SceneShapes:
    """Normalise a scenario description to `SceneShapes`.

    Accepts a `lcnav_core.scenario.Scenario`, a scenario mapping (the YAML form, as
    `scenario_to_mapping` writes it), a `services.bus.messages.Truth` message or its JSON dict
    (``{"obstacles": [{"kind", "ellipse", "vertices"}...], "target": [x, y, r]}``).
    """
    if hasattr(source, "obstacles") and hasattr(source, "target") and not isinstance(
            source, Mapping):
        if hasattr(source, "arena"):  # a Scenario
            ells = tuple(tuple(o.ellipse) for o in source.obstacles if not o.is_polygon)
            polys = tuple(tuple(map(tuple, o.vertices)) for o in source.obstacles if o.is_polygon)
            return SceneShapes(ells, polys, tuple(source.target), tuple(source.arena))
        source = source.to_dict()  # a Truth message
    if not isinstance(source, Mapping):
        raise LcnavInputError(f"cannot draw obstacles from a {type(source).__name__}: give a "
                              "Scenario, a scenario mapping or a Truth message")
    ells_l: list[tuple[float, float, float, float, float]] = []
    polys_l: list[tuple[tuple[float, float], ...]] = []
    target: tuple[float, float, float] | None = None
    raw_target = source.get("target")
    if isinstance(raw_target, Mapping):
        target = (float(raw_target["x_m"]), float(raw_target["y_m"]),
                  float(raw_target.get("radius_m", 0.2)))
    elif raw_target is not None:
        target = tuple(float(v) for v in raw_target)  # type: ignore[assignment]
    for i, o in enumerate(source.get("obstacles", [])):
        if "kind" in o:  # Truth obstacle
            if o["kind"] in ("rectangle", "polygon") and o.get("vertices"):
                polys_l.append(tuple((float(x), float(y)) for x, y in o["vertices"]))
            else:
                ells_l.append(tuple(float(v) for v in o["ellipse"]))  # type: ignore[arg-type]
        elif "ellipse" in o:
            e = o["ellipse"]
            ells_l.append((e["x_m"], e["y_m"], e["a_m"], e["b_m"], e.get("omega_rad", 0.0)))
        elif "circle" in o:
            c = o["circle"]
            ells_l.append((c["x_m"], c["y_m"], c["radius_m"], c["radius_m"], 0.0))
        elif "polygon" in o:
            polys_l.append(tuple((float(x), float(y)) for x, y in o["polygon"]["vertices"]))
        elif "rectangle" in o:
            r = o["rectangle"]
            from lcnav_core.geometry import rectangle_vertices

            v = rectangle_vertices(r["x_m"], r["y_m"], r["length_m"], r["width_m"],
                                   r.get("angle_rad", 0.0))
            polys_l.append(tuple((float(x), float(y)) for x, y in v))
        else:
            raise LcnavInputError(f"obstacle {i} has no shape I know (ellipse, circle, "
                                  f"rectangle, polygon, or a Truth 'kind'): {dict(o)!r}")
    arena = source.get("arena")
    return SceneShapes(tuple(ells_l), tuple(polys_l), target,
                       tuple(float(v) for v in arena) if arena else None)  # type: ignore[arg-type]


def plot_trajectory(trace: Trace, scene: Any, path: str | Path,
                    estimated: Sequence[Sequence[float]] = ()) -> Path:
    """Top-down path over the true obstacles, coloured by active controller, with start,
    target and switch events. `scene` is anything `scene_shapes` accepts; `estimated`
    (optional) is a list of estimated ellipses (h, k, A, B, Omega) drawn as outlines."""
    shapes = scene_shapes(scene)
    x, y = _column(trace, "x_m"), _column(trace, "y_m")
    ctrl = _column(trace, "controller").astype(np.int64)
    fig, ax = plt.subplots(figsize=(7.5, 7.5), layout="constrained")
    for h, k, a, b, om in shapes.ellipses:
        ax.add_patch(Ellipse((h, k), 2 * a, 2 * b, angle=math.degrees(om), color="0.35"))
    for verts in shapes.polygons:
        ax.add_patch(Polygon(np.asarray(verts), closed=True, color="0.35"))
    for h, k, a, b, om in estimated:
        ax.add_patch(Ellipse((h, k), 2 * a, 2 * b, angle=math.degrees(om), fill=False,
                             ec="tab:cyan", lw=1.0))
    if shapes.target is not None:
        tx, ty, tr = shapes.target
        ax.add_patch(Circle((tx, ty), max(tr, 0.05), color="tab:green", alpha=0.6))
        ax.plot([tx], [ty], marker="*", color="tab:green", ms=14, label="target")
    # One segment per tick, coloured by the controller active on it.
    for code, name in enumerate(CONTROLLER_NAMES):
        if np.any(ctrl == code):
            # Extend each run by one point so the coloured pieces join up.
            mask = (ctrl == code) | np.roll(ctrl == code, 1)
            mask[0] = ctrl[0] == code
            xs, ys = np.where(mask, x, np.nan), np.where(mask, y, np.nan)
            ax.plot(xs, ys, color=CONTROLLER_COLOURS[code], lw=2.0, label=name)
    if x.size:
        ax.plot([x[0]], [y[0]], marker="o", color="k", ms=7, label="start")
    bits = _column(trace, "events").astype(np.int64)
    for bit, name in EVENT_NAMES.items():
        hit = (bits & bit) != 0
        if np.any(hit):
            ax.scatter(x[hit], y[hit], marker="D", s=28, color=EVENT_COLOURS[name], zorder=4,
                       label=name.replace("_", " "))
    if shapes.arena is not None:
        x0, y0, x1, y1 = shapes.arena
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
    else:
        ax.autoscale()
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Trajectory (colour = active controller)")
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def _log_axis(ax: Any, which: str = "x") -> None:
    """A log axis labelled in plain numbers at 1, 2, 5 x 10^k (matplotlib's default labels
    every minor tick as 2x10^0, 3x10^0, ... and they overlap on a short range). Call it
    after drawing: the data's range picks the labels."""
    from matplotlib import ticker

    axis = ax.xaxis if which == "x" else ax.yaxis
    (ax.set_xscale if which == "x" else ax.set_yscale)("log")
    lo, hi = ax.get_xlim() if which == "x" else ax.get_ylim()
    decades = math.log10(hi / lo) if lo > 0 and hi > lo else 1.0
    # Over many decades 1-2-5 labels run into each other: label the powers of ten only.
    subs = (1.0, 2.0, 5.0) if decades <= 2.5 else (1.0,)
    axis.set_major_locator(ticker.LogLocator(base=10, subs=subs))
    axis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(ticker.NullFormatter())


def _log_bins(values: FloatArray, n: int = 30) -> FloatArray:
    """Log-spaced bin edges over the positive values (the smoothness figures have heavy
    tails: a few runs at 100x the median; linear bins put nearly every run in the first)."""
    pos = values[values > 0]
    if pos.size == 0:
        return np.array([1e-3, 1.0])
    lo, hi = float(pos.min()), float(pos.max())
    if hi <= lo:
        lo, hi = lo / 1.5, hi * 1.5
    return np.geomspace(lo, hi, n + 1)


def plot_distributions(per_mode: Mapping[str, Mapping[str, Sequence[float | None]]],
                       path: str | Path, metrics: Sequence[str] = ("I_v", "I_w")) -> Path:
    """Distributions of the smoothness indicators per mode: one row per metric, a box plot
    (median, quartiles, means as diamonds) next to overlaid histograms, both on log axes
    (log-spaced bins). None entries (e.g. runs that did not reach the target) are dropped and
    the count shown; zeros cannot be drawn on a log axis and are counted in the legend."""
    if not per_mode:
        raise LcnavInputError("plot_distributions needs at least one mode")
    modes = list(per_mode)
    fig, axes = plt.subplots(len(metrics), 2, figsize=(11, 3.6 * len(metrics)),
                             layout="constrained", squeeze=False)
    for row, metric in enumerate(metrics):
        data = []
        for mode in modes:
            values = per_mode[mode].get(metric)
            if values is None:
                raise LcnavInputError(f"mode '{mode}' has no '{metric}' values")
            arr = np.array([v for v in values if v is not None], dtype=np.float64)
            data.append(arr[np.isfinite(arr)])
        ax_box, ax_hist = axes[row]
        labels = [f"{m}\n(n={d.size})" for m, d in zip(modes, data, strict=True)]
        nonempty = [d[d > 0] if np.any(d > 0) else np.array([np.nan]) for d in data]
        ax_box.boxplot(nonempty, tick_labels=labels, showmeans=True, showfliers=True,
                       meanprops={"marker": "D", "markerfacecolor": "white"},
                       flierprops={"markersize": 3, "alpha": 0.5})
        _log_axis(ax_box, "y")
        ax_box.set_ylabel(f"{metric} (log)")
        ax_box.set_title(f"{metric} per mode (box: quartiles, line: median, ◇: mean)")
        ax_box.grid(alpha=0.3, axis="y", which="both")
        every = np.concatenate([d for d in data if d.size]) if any(d.size for d in data) else \
            np.array([1.0])
        bins = _log_bins(every, min(40, max(8, every.size // 10)))
        for i, (mode, d) in enumerate(zip(modes, data, strict=True)):
            if d.size:
                zeros = int(np.sum(d <= 0))
                note = f", {zeros} at 0" if zeros else ""
                ax_hist.hist(d[d > 0], bins=bins, histtype="step", lw=1.6, color=f"C{i}",
                             label=f"{mode}: median {np.median(d):.3g}{note}")
        _log_axis(ax_hist, "x")
        ax_hist.set_xlabel(f"{metric} (log scale)")
        ax_hist.set_ylabel("runs")
        ax_hist.legend(fontsize=8)
        ax_hist.grid(alpha=0.3, which="both")
    return _save(fig, path)


def plot_paired(pairs: Mapping[str, Mapping[str, tuple[Sequence[float], Sequence[float]]]],
                path: str | Path, x_label: str = "noaf", y_label: str = "af",
                title_note: str = "") -> Path:
    """Per scenario, paired: each point is one scene, its figure without the adaptive
    function (x) against with it (y), on log axes; below the diagonal, af was smoother there.
    `pairs`: group label (e.g. a family) -> metric -> (x values, y values), one entry per
    scene where both runs reached the target."""
    if not pairs:
        raise LcnavInputError("plot_paired needs at least one group of pairs")
    metrics = list(next(iter(pairs.values())))
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.6 * len(metrics), 5.2),
                             layout="constrained", squeeze=False)
    for col, metric in enumerate(metrics):
        ax = axes[0][col]
        lo, hi = np.inf, 0.0
        for i, (group, series) in enumerate(pairs.items()):
            x = np.asarray(series[metric][0], dtype=np.float64)
            y = np.asarray(series[metric][1], dtype=np.float64)
            ok = (x > 0) & (y > 0) & np.isfinite(x) & np.isfinite(y)
            x, y = x[ok], y[ok]
            if not x.size:
                continue
            better = float(np.mean(y < x))
            ratio = float(np.median(y / x))
            ax.scatter(x, y, s=7, alpha=0.45, color=f"C{i}", lw=0,
                       label=f"{group}: n={x.size}, {y_label} smoother on {100 * better:.0f} %, "
                       f"median ratio {ratio:.2f}")
            lo, hi = min(lo, float(x.min()), float(y.min())), max(hi, float(x.max()),
                                                               float(y.max()))
        if hi > 0:
            ax.plot([lo, hi], [lo, hi], color="k", lw=0.8, ls="--", label="same (y = x)")
        _log_axis(ax, "x")
        _log_axis(ax, "y")
        ax.set_xlabel(f"{metric} with {x_label} (log)")
        ax.set_ylabel(f"{metric} with {y_label}, same scene (log)")
        ax.set_title(f"{metric}: {y_label} against {x_label}, per scenario"
                     + (f"\n({title_note})" if title_note else ""), fontsize=10)
        ax.legend(fontsize=7, loc="upper left")
        ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def pareto_front(points: Sequence[tuple[float, float]], maximise_y: bool) -> list[int]:
    """Indices of the non-dominated points, sorted by x: lower x is better, and higher y
    (maximise_y) or lower y. Of identical points only the first is kept."""
    sign = -1.0 if maximise_y else 1.0
    order = sorted(range(len(points)), key=lambda k: (points[k][0], sign * points[k][1]))
    front: list[int] = []
    best = math.inf
    for k in order:
        y = sign * points[k][1]
        if y < best:  # better than every point at a lower or equal x
            front.append(k)
            best = y
    return front


MODE_MARKERS = {"noaf": "s", "af": "o", "af+sm": "^"}


def plot_pareto(summary: Sequence[Mapping[str, Any]], path: str | Path,
                smoothness: str = "I_w_median") -> Path:
    """A sweep's trade-offs: smoothness (x, lower is smoother) against success (left, higher
    is better) and collisions (right, lower is better). A point is a setting under one mode
    on one family (colour per family, marker per mode); the line joins each family's Pareto
    front, whose points are labelled with their setting number (see sweep.md)."""
    if not summary:
        raise LcnavInputError("plot_pareto needs at least one summary row")
    families = list(dict.fromkeys(str(r["family"]) for r in summary))
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.4), layout="constrained")
    for ax, (ycol, maximise, ylabel) in zip(axes, (
            ("success_rate", True, "success rate (higher is better)"),
            ("collision_rate", False, "collision rate (lower is better)")), strict=True):
        for i, fam in enumerate(families):
            rows = [r for r in summary if r["family"] == fam and r[smoothness] is not None]
            if not rows:
                continue
            for mode in dict.fromkeys(str(r["mode"]) for r in rows):
                sel = [r for r in rows if r["mode"] == mode]
                ax.scatter([r[smoothness] for r in sel], [r[ycol] for r in sel], s=28,
                           color=f"C{i}", marker=MODE_MARKERS.get(mode, "D"), alpha=0.55,
                           label=f"{fam}, {mode}")
            pts = [(float(r[smoothness]), float(r[ycol])) for r in rows]
            front = pareto_front(pts, maximise)
            fx = [pts[k][0] for k in front]
            fy = [pts[k][1] for k in front]
            ax.step(fx, fy, where="post", color=f"C{i}", lw=1.4, alpha=0.9)
            for k in front:
                r = rows[k]
                ax.annotate(f"{r['setting']} {r['mode']}", pts[k], fontsize=7,
                            xytext=(3, 3), textcoords="offset points", color=f"C{i}")
        ax.set_xlabel(f"{smoothness.replace('_', ' ')} over reached runs (lower is smoother)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].set_title("Smoothness against success; line: Pareto front per family")
    axes[1].set_title("Smoothness against collisions; line: Pareto front per family")
    axes[1].legend(fontsize=7, ncol=2, loc="best")
    return _save(fig, path)


def plot_sensitivity(summary: Sequence[Mapping[str, Any]], parameters: Sequence[str],
                     path: str | Path,
                     metrics: Sequence[str] = ("success_rate", "collision_rate",
                                               "I_w_median")) -> Path:
    """Per swept parameter (columns) and figure (rows): the figure against the parameter's
    value, averaged over the settings of the other parameters; one line per family and mode
    (colour per family, marker per mode). Random-search settings give scattered points."""
    if not summary or not parameters:
        raise LcnavInputError("plot_sensitivity needs summary rows and at least one parameter")
    families = list(dict.fromkeys(str(r["family"]) for r in summary))
    modes = list(dict.fromkeys(str(r["mode"]) for r in summary))
    fig, axes = plt.subplots(len(metrics), len(parameters),
                             figsize=(4.6 * len(parameters), 2.9 * len(metrics)),
                             layout="constrained", squeeze=False)
    for col, param in enumerate(parameters):
        for row, metric in enumerate(metrics):
            ax = axes[row][col]
            for i, fam in enumerate(families):
                for mode in modes:
                    by_value: dict[Any, list[float]] = {}
                    for r in summary:
                        if r["family"] == fam and r["mode"] == mode and r[metric] is not None:
                            by_value.setdefault(r[param], []).append(float(r[metric]))
                    if not by_value:
                        continue
                    xs = sorted(by_value)
                    ys = [float(np.mean(by_value[x])) for x in xs]
                    ax.plot(xs, ys, color=f"C{i}", marker=MODE_MARKERS.get(mode, "D"),
                            ms=4, lw=1.0, alpha=0.8, label=f"{fam}, {mode}")
            if row == len(metrics) - 1:
                ax.set_xlabel(param)
            if col == 0:
                ax.set_ylabel(metric.replace("_", " "))
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle("Sensitivity: each figure against one parameter, averaged over the others")
    return _save(fig, path)


def _ellipse_mask(points: FloatArray, e: Sequence[float]) -> NDArray[np.bool_]:
    h, k, a, b, om = e
    c, s = math.cos(om), math.sin(om)
    dx, dy = points[:, 0] - h, points[:, 1] - k
    xs, ys = c * dx + s * dy, -s * dx + c * dy
    return (xs / a) ** 2 + (ys / b) ** 2 <= 1.0


def estimator_errors(truth: Sequence[Sequence[float]], estimated: Sequence[Sequence[float]],
                     grid: int = 96) -> list[dict[str, float]]:
    """Accuracy of each estimated ellipse against the true ellipse with the nearest centre:
    centre error (m), IoU and the fraction of the true area enclosed, both on a `grid` x `grid`
    raster of the pair's bounding box (error ~ 1/grid of the box side)."""
    out: list[dict[str, float]] = []
    if not truth:
        return out
    tr = np.asarray(truth, dtype=np.float64)
    for e in estimated:
        d = np.hypot(tr[:, 0] - e[0], tr[:, 1] - e[1])
        j = int(np.argmin(d))
        t = tr[j]
        r = max(t[2], e[2])
        lo = np.minimum(t[:2], np.asarray(e[:2])) - r
        hi = np.maximum(t[:2], np.asarray(e[:2])) + r
        gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], grid), np.linspace(lo[1], hi[1], grid))
        pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
        mt, me = _ellipse_mask(pts, t), _ellipse_mask(pts, e)
        union = int(np.sum(mt | me))
        out.append({"centre_error_m": float(d[j]),
                    "iou": float(np.sum(mt & me) / union) if union else 0.0,
                    "enclosed": float(np.sum(mt & me) / max(1, int(np.sum(mt))))})
    return out


def plot_estimator_error(series: Mapping[str, Sequence[float]], path: str | Path) -> Path:
    """Estimator accuracy over time: ``series`` has ``t_s`` and any of ``centre_error_m``
    (mean over tracks), ``iou`` and ``enclosed`` (mean fraction of the true area inside the
    estimate), and ``n_tracks``. Built by `lcnav.report` from the truth and obstacles topics."""
    t = np.asarray(series["t_s"], dtype=np.float64)
    fig, (ax_e, ax_q) = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True, layout="constrained")
    if "centre_error_m" in series:
        ax_e.plot(t, series["centre_error_m"], color="tab:red", label="centre error (m)")
    if "n_tracks" in series:
        ax_n = ax_e.twinx()
        ax_n.step(t, series["n_tracks"], where="post", color="0.5", lw=0.8)
        ax_n.set_ylabel("tracks", color="0.5")
    ax_e.set_ylabel("m")
    ax_e.legend(fontsize=8, loc="upper left")
    ax_e.set_title("Ellipse estimator against the truth (mean over tracks)")
    for name, colour in (("iou", "tab:blue"), ("enclosed", "tab:green")):
        if name in series:
            ax_q.plot(t, series[name], color=colour, label=name)
    ax_q.set_ylim(0.0, 1.05)
    ax_q.set_xlabel("time (s)")
    ax_q.legend(fontsize=8)
    for ax in (ax_e, ax_q):
        ax.grid(alpha=0.3)
    return _save(fig, path)
