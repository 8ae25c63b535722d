"""`lcnav bench-perception`: accuracy of the ellipse estimator against the true shapes.

Over random scenarios of each shape kind (ellipse, circle, rectangle, L-polygon, wall) and
each range-noise level, the robot drives the path it takes under `truth` perception (so every
estimator sees the same drive) while a seeded range sensor scans the true shapes; the scans go
through `lcnav_core.estimation.estimator_step`. Every track is matched to the true obstacle
most of its stored points are nearest to, and measured against that TRUE shape (not its
enclosing ellipse):

- IoU of the estimated ellipse with the true shape, both rasterised on a 2 cm grid;
- centre error: estimated centre to the true shape's area centroid (m);
- boundary enclosed: the fraction (by arc length) of the true shape's whole boundary that lies
  inside the estimate (a surrounding ellipse should approach 1 once the obstacle is seen all
  round; the navigator's safety depends on it);
- time to stable: from the track's first fit to the first time its centre and both axes then
  move less than 1 cm over the next 1 s (median over tracks that ever get there, and the
  fraction that do);
- per-scan cost (us): `estimator_step` for lcnav (clustering, association, fit, filter of all
  tracks); the fit calls alone, summed over the tracks fitted that scan, for the baselines.

Baselines, on the SAME accumulated points of each track at the same scans: OpenCV's
`cv2.fitEllipse`, `cv2.fitEllipseDirect` and `cv2.fitEllipseAMS` (raw fits: they neither
surround the points nor filter; a fit that fails or is absurd, non-finite or > 50 m, counts as
IoU 0 / enclosed 0 and in the "fail" column). "merged" is the share of lcnav samples whose
track's points come from more than one obstacle (purity < 90 %).

cv2 is a benchmark dependency: it is imported here, never by lcnav_core.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lcnav_core import estimation
from lcnav_core.geometry import (
    ellipse_level,
    point_ellipse_distance,
    point_in_polygon,
    point_polygon_distance,
)
from lcnav_core.scenario import GeneratorParams, ObstacleSpec, Scenario, random_scenario
from lcnav_core.sim import build_world, run_one
from lcnav_core.world import take_scan

FloatArray = NDArray[np.float64]

__all__ = ["METHODS", "SHAPES", "SIGMAS", "markdown_table", "register", "run_benchmark"]

SHAPES = ("ellipse", "circle", "rectangle", "polygon", "wall")
SIGMAS = (0.005, 0.01, 0.03)
METHODS = ("lcnav", "cv2.fitEllipse", "cv2.fitEllipseDirect", "cv2.fitEllipseAMS")
GRID_M = 0.02  # raster cell for IoU
STABLE_M = 0.01  # "stable": centre and axes move less than this ...
STABLE_WINDOW_S = 1.0  # ... over this long
MATCH_MAX_M = 0.25  # a stored point farther than this from every true shape matches nothing
ABSURD_M = 50.0


# -- the true shapes ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TrueShape:
    """One true obstacle: how to test containment, its boundary samples (with arc-length
    weights), its area centroid and bounding box."""

    id: int
    kind: str
    ellipse: FloatArray  # (5,) the shape itself for ellipses/circles, else the enclosing one
    vertices: FloatArray  # (V, 2), empty for ellipses
    boundary: FloatArray  # (S, 2)
    boundary_w: FloatArray  # (S,) arc-length weights, sum 1
    centroid: FloatArray  # (2,)
    bbox: tuple[float, float, float, float]  # x0, y0, x1, y1

    def inside(self, pts: FloatArray) -> NDArray[np.bool_]:
        if self.vertices.shape[0]:
            return np.asarray(point_in_polygon(pts, self.vertices[None]).reshape(pts.shape[:-1]))
        return np.asarray(ellipse_level(pts, self.ellipse) <= 1.0)

    def distance(self, pts: FloatArray) -> FloatArray:
        if self.vertices.shape[0]:
            return np.abs(point_polygon_distance(pts, self.vertices[None]).reshape(-1))
        ell = np.broadcast_to(self.ellipse, (pts.shape[0], 5))
        return np.abs(point_ellipse_distance(pts, ell))


def true_shape(o: ObstacleSpec, samples: int = 720) -> TrueShape:
    ell = np.asarray(o.ellipse, np.float64)
    if o.is_polygon:
        v = np.asarray(o.vertices, np.float64)
        edges = np.roll(v, -1, axis=0) - v
        lengths = np.hypot(edges[:, 0], edges[:, 1])
        per = np.maximum(2, np.round(samples * lengths / lengths.sum()).astype(int))
        pts, wts = [], []
        for p0, e, n, length in zip(v, edges, per, lengths, strict=True):
            s = (np.arange(n) + 0.5) / n
            pts.append(p0 + s[:, None] * e)
            wts.append(np.full(n, length / n))
        boundary = np.concatenate(pts)
        w = np.concatenate(wts)
        x, y = v[:, 0], v[:, 1]
        cross = x * np.roll(y, -1) - np.roll(x, -1) * y
        area = 0.5 * cross.sum()
        centroid = np.array([((x + np.roll(x, -1)) * cross).sum(),
                             ((y + np.roll(y, -1)) * cross).sum()]) / (6.0 * area)
        bbox = (float(x.min()), float(y.min()), float(x.max()), float(y.max()))
    else:
        h, k, a, b, om = ell
        t = np.linspace(0.0, 2.0 * math.pi, samples, endpoint=False)
        c, s = math.cos(om), math.sin(om)
        boundary = np.stack([h + c * a * np.cos(t) - s * b * np.sin(t),
                             k + s * a * np.cos(t) + c * b * np.sin(t)], axis=-1)
        # arc length element |d p / d t| = sqrt(a^2 sin^2 t + b^2 cos^2 t)
        w = np.sqrt((a * np.sin(t)) ** 2 + (b * np.cos(t)) ** 2)
        centroid = ell[:2].copy()
        bbox = _ellipse_bbox(ell)
        v = np.zeros((0, 2))
    return TrueShape(o.id, o.kind, ell, v, boundary, w / w.sum(), centroid, bbox)


def _ellipse_bbox(e: FloatArray) -> tuple[float, float, float, float]:
    h, k, a, b, om = (float(q) for q in e)
    c, s = math.cos(om), math.sin(om)
    hx = math.sqrt((a * c) ** 2 + (b * s) ** 2)
    hy = math.sqrt((a * s) ** 2 + (b * c) ** 2)
    return h - hx, k - hy, h + hx, k + hy


# -- metrics -----------------------------------------------------------------------------------


def iou(est: FloatArray, truth: TrueShape, grid_m: float = GRID_M) -> float:
    """IoU of an ellipse (5,) with a true shape, both rasterised on a grid of `grid_m`."""
    ex0, ey0, ex1, ey1 = _ellipse_bbox(est)
    tx0, ty0, tx1, ty1 = truth.bbox
    # an absurd estimate is clipped to 5 m around the truth: its IoU is ~0 either way
    x0, y0 = max(min(ex0, tx0), tx0 - 5.0), max(min(ey0, ty0), ty0 - 5.0)
    x1, y1 = min(max(ex1, tx1), tx1 + 5.0), min(max(ey1, ty1), ty1 + 5.0)
    xs = np.arange(x0 + 0.5 * grid_m, x1, grid_m)
    ys = np.arange(y0 + 0.5 * grid_m, y1, grid_m)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=-1)
    a = ellipse_level(pts, est) <= 1.0
    b = truth.inside(pts)
    union = int(np.count_nonzero(a | b))
    return float(np.count_nonzero(a & b)) / union if union else 0.0


def boundary_enclosed(est: FloatArray, truth: TrueShape) -> float:
    inside = ellipse_level(truth.boundary, est) <= 1.0
    return float(np.sum(truth.boundary_w[inside]))


def time_to_stable(series: Sequence[tuple[float, FloatArray]]) -> float | None:
    """First t_i - t_0 such that every estimate in [t_i, t_i + 1 s] is within 1 cm of the one
    at t_i in centre and both axes (the window must be covered by the series)."""
    if not series:
        return None
    t = np.array([s[0] for s in series])
    e = np.array([s[1][:4] for s in series])
    for i in range(t.shape[0]):
        j = np.searchsorted(t, t[i] + STABLE_WINDOW_S, side="right")
        if t[-1] < t[i] + STABLE_WINDOW_S:
            return None
        d = e[i:j] - e[i]
        if np.all(np.hypot(d[:, 0], d[:, 1]) < STABLE_M) and np.all(np.abs(d[:, 2:4]) < STABLE_M):
            return float(t[i] - t[0])
    return None


# -- baselines ---------------------------------------------------------------------------------


def cv2_fit(method: str, pts: FloatArray) -> FloatArray | None:
    """An OpenCV fit of points (N, 2) as (h, k, A, B, Omega), or None when it fails."""
    import cv2

    centre = pts.mean(axis=0)
    p32 = (pts - centre).astype(np.float32).reshape(-1, 1, 2)
    fn = {"cv2.fitEllipse": cv2.fitEllipse, "cv2.fitEllipseDirect": cv2.fitEllipseDirect,
          "cv2.fitEllipseAMS": cv2.fitEllipseAMS}[method]
    try:
        (cx, cy), (w, h), ang = fn(p32)
    except cv2.error:
        return None
    a, b, om = 0.5 * w, 0.5 * h, math.radians(ang)
    if not all(math.isfinite(v) for v in (cx, cy, a, b, om)) or min(a, b) <= 0 \
            or max(a, b) > ABSURD_M:
        return None
    if b > a:
        a, b, om = b, a, om + 0.5 * math.pi
    om = (om + 0.5 * math.pi) % math.pi - 0.5 * math.pi
    return np.array([centre[0] + cx, centre[1] + cy, a, b, om])


# -- one drive ---------------------------------------------------------------------------------


@dataclass
class MethodStats:
    iou: list[float] = field(default_factory=list)
    centre_err_m: list[float] = field(default_factory=list)
    enclosed: list[float] = field(default_factory=list)
    stable_s: list[float] = field(default_factory=list)
    tracks: int = 0
    fails: int = 0
    samples: int = 0
    cost_us: list[float] = field(default_factory=list)
    merged: int = 0

    def extend(self, other: MethodStats) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):
                v.extend(getattr(other, f.name))
            else:
                setattr(self, f.name, v + getattr(other, f.name))


def run_drive(sc: Scenario, sigma_m: float, seed: int, eval_every: int = 5,
              est_params: estimation.EstimatorParams | None = None) -> dict[str, MethodStats]:
    """Replay the truth-perception drive of `sc` through the estimator with a sensor of noise
    `sigma_m`; measure every `eval_every`-th scan."""
    params = est_params or estimation.EstimatorParams()
    trace = run_one(sc, seed=seed, perception="truth", record=True).trace
    assert trace is not None
    sensor = dataclasses.replace(sc.sensor, sigma_m=sigma_m)
    world = build_world([sc])
    truths = [true_shape(o) for o in sc.obstacles]
    rng = np.random.default_rng([seed, 7])
    state = estimation.initial_state()
    stats = {m: MethodStats() for m in METHODS}
    series: dict[tuple[str, int], list[tuple[float, FloatArray]]] = {}
    for k, t in enumerate(trace["t_s"]):
        shapes, _, _ = world.at(t)
        pose = np.array([trace["x_m"][k], trace["y_m"][k], trace["theta_rad"][k]])
        scan = take_scan(pose, t, shapes, sensor, rng)
        t0 = time.perf_counter_ns()
        state, tracks = estimation.estimator_step(state, scan, params)
        stats["lcnav"].cost_us.append((time.perf_counter_ns() - t0) / 1e3)
        evaluate = k % eval_every == 0
        cost = dict.fromkeys(METHODS[1:], 0.0)
        fitted = False
        for tr in tracks:
            if tr.last_seen_s != t or tr.n_points < 5:
                continue
            pts = estimation.track_points(state, tr.id)
            fits: dict[str, FloatArray | None] = {"lcnav": tr.ellipse}
            for m in METHODS[1:]:
                t1 = time.perf_counter_ns()
                fits[m] = cv2_fit(m, pts)
                cost[m] += (time.perf_counter_ns() - t1) / 1e3
            fitted = True
            for m, e in fits.items():
                if e is not None:
                    series.setdefault((m, tr.id), []).append((t, e))
            if not evaluate:
                continue
            # match: the true shape most of the track's points are nearest to
            dist = np.stack([ts.distance(pts) for ts in truths], axis=1)
            near = np.argmin(dist, axis=1)
            near = np.where(dist[np.arange(pts.shape[0]), near] <= MATCH_MAX_M, near, -1)
            labels, counts = np.unique(near[near >= 0], return_counts=True)
            if labels.shape[0] == 0:
                continue
            truth = truths[int(labels[np.argmax(counts)])]
            merged = counts.max() < 0.9 * pts.shape[0]
            for m, e in fits.items():
                st = stats[m]
                st.samples += 1
                st.merged += int(merged)
                if e is None:
                    st.fails += 1
                    st.iou.append(0.0)
                    st.enclosed.append(0.0)
                    continue
                st.iou.append(iou(e, truth))
                st.centre_err_m.append(float(np.hypot(*(e[:2] - truth.centroid))))
                st.enclosed.append(boundary_enclosed(e, truth))
        if fitted:
            for m, c in cost.items():
                stats[m].cost_us.append(c)
    for (m, _), s in series.items():
        stats[m].tracks += 1
        ts = time_to_stable(s)
        if ts is not None:
            stats[m].stable_s.append(ts)
    return stats


def run_benchmark(scenarios: int = 3, shapes: Sequence[str] = SHAPES,
                  sigmas: Sequence[float] = SIGMAS, obstacles: int = 10, seed: int = 0,
                  eval_every: int = 5, progress: Any = None) -> dict[tuple[str, float, str], Any]:
    """{(shape, sigma, method): summary} over `scenarios` random scenarios per shape."""
    out: dict[tuple[str, float, str], Any] = {}
    for shape in shapes:
        gen = GeneratorParams(obstacles=obstacles, kinds=(shape,))
        scs = [random_scenario(np.random.default_rng([seed, 101, i]), gen, name=f"{shape}-{i}")
               for i in range(scenarios)]
        for sigma in sigmas:
            acc = {m: MethodStats() for m in METHODS}
            for i, sc in enumerate(scs):
                res = run_drive(sc, sigma, seed * 1000 + i, eval_every)
                for m in METHODS:
                    acc[m].extend(res[m])
                if progress:
                    progress(f"{shape} sigma {sigma} scenario {i + 1}/{scenarios}")
            for m in METHODS:
                out[(shape, sigma, m)] = summarise(acc[m])
    return out


def summarise(st: MethodStats) -> dict[str, Any]:
    def med(v: list[float]) -> float | None:
        return float(np.median(v)) if v else None

    def mean(v: list[float]) -> float | None:
        return float(np.mean(v)) if v else None

    return {
        "samples": st.samples, "iou_mean": mean(st.iou), "iou_median": med(st.iou),
        "centre_err_median_m": med(st.centre_err_m), "enclosed_mean": mean(st.enclosed),
        "enclosed_median": med(st.enclosed),
        "stable_median_s": med(st.stable_s),
        "stable_fraction": len(st.stable_s) / st.tracks if st.tracks else None,
        "fail_fraction": st.fails / st.samples if st.samples else None,
        "merged_fraction": st.merged / st.samples if st.samples else None,
        "cost_median_us": med(st.cost_us),
    }


def _f(v: Any, fmt: str, scale: float = 1.0) -> str:
    return "-" if v is None else format(v * scale, fmt)


def markdown_table(results: dict[tuple[str, float, str], Any], note: str = "") -> str:
    lines = [
        f"lcnav bench-perception{(': ' + note) if note else ''}",
        "",
        "| shape | sigma (m) | method | samples | IoU mean | IoU median | centre err median (cm) "
        "| boundary enclosed mean | enclosed median | time to stable median (s) | stable tracks "
        "| fail | merged | cost/scan median (us) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (shape, sigma, m), r in results.items():
        lines.append(
            f"| {shape} | {sigma} | {m} | {r['samples']} | {_f(r['iou_mean'], '.3f')} | "
            f"{_f(r['iou_median'], '.3f')} | {_f(r['centre_err_median_m'], '.1f', 100)} | "
            f"{_f(r['enclosed_mean'], '.3f')} | {_f(r['enclosed_median'], '.3f')} | "
            f"{_f(r['stable_median_s'], '.2f')} | {_f(r['stable_fraction'], '.0%')} | "
            f"{_f(r['fail_fraction'], '.0%')} | "
            f"{_f(r['merged_fraction'], '.0%') if m == 'lcnav' else ''} | "
            f"{_f(r['cost_median_us'], '.0f')} |")
    return "\n".join(lines) + "\n"


def machine_note() -> str:
    return (f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
            f"numpy {np.__version__}")


# -- CLI ---------------------------------------------------------------------------------------


def _run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    shapes = tuple(s.strip() for s in args.shapes.split(",") if s.strip())
    sigmas = tuple(float(s) for s in args.sigmas.split(",") if s.strip())
    for s in shapes:
        if s not in SHAPES:
            from lcnav_core.errors import LcnavInputError

            raise LcnavInputError(
                f"--shapes: unknown shape '{s}' (choose from {', '.join(SHAPES)})")
    t0 = time.perf_counter()
    progress = None if args.quiet else (lambda msg: print(msg, flush=True))
    res = run_benchmark(args.scenarios, shapes, sigmas, args.obstacles, args.seed,
                        args.eval_every, progress)
    note = (f"{args.scenarios} scenarios x {len(shapes)} shapes x {len(sigmas)} noise levels, "
            f"{args.obstacles} obstacles, seed {args.seed}, every {args.eval_every}th scan "
            f"measured; {time.perf_counter() - t0:.0f} s on {machine_note()}")
    table = markdown_table(res, note)
    print(table)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_perception.md").write_text(table)
        (out / "bench_perception.json").write_text(json.dumps(
            [{"shape": k[0], "sigma_m": k[1], "method": k[2], **v} for k, v in res.items()],
            indent=2))
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenarios", type=int, default=3, help="random scenarios per shape (3)")
    p.add_argument("--shapes", default=",".join(SHAPES), help=f"comma list ({','.join(SHAPES)})")
    p.add_argument("--sigmas", default=",".join(str(s) for s in SIGMAS),
                   help="range noise levels, m (0.005,0.01,0.03)")
    p.add_argument("--obstacles", type=int, default=10, help="obstacles per scenario (10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-every", type=int, default=5,
                   help="measure IoU etc. every Nth scan (5 = 4 Hz at dt 0.05 s)")
    p.add_argument("--out", default=None, help="also write DIR/bench_perception.{md,json}")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines")


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add `lcnav bench-perception` to an argparse subparsers object (handler: args.func)."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "bench-perception", help="accuracy of the ellipse estimator vs the true shapes",
        description=(__doc__ or "").split("\n\n")[0])
    add_arguments(p)
    p.set_defaults(func=_run)
    return p
