"""Per-scan cost of `estimator_step`: 64 beams, 10 tracked obstacles, warm tracks.

Run by hand: `python benchmarks/bench_estimator.py [--repeats N]`. Prints the median (and
p90) wall time of one `estimator_step` call in microseconds, with the machine noted. The
scene: ten ellipses all round the robot within the 4 m range, the robot creeping forward so
every scan brings new points; the tracks are warmed for 100 scans before timing so the
point stores are full.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time

import numba
import numpy as np

from lcnav_core import estimation as est
from lcnav_core.scan import Scan

N_BEAMS = 64
RANGE_MAX_M = 4.0
SIGMA_M = 0.01


def ray_cast(origin: np.ndarray, angles: np.ndarray, ells: np.ndarray) -> np.ndarray:
    """Exact first-hit distance of rays from `origin` against ellipses (M, 5); inf on a miss."""
    d = np.stack([np.cos(angles), np.sin(angles)], axis=-1)[:, None, :]
    c, s = np.cos(ells[:, 4]), np.sin(ells[:, 4])
    ox, oy = origin[0] - ells[:, 0], origin[1] - ells[:, 1]
    u0 = np.stack([(c * ox + s * oy) / ells[:, 2], (-s * ox + c * oy) / ells[:, 3]], -1)
    w = np.stack(
        [
            (c * d[..., 0] + s * d[..., 1]) / ells[:, 2],
            (-s * d[..., 0] + c * d[..., 1]) / ells[:, 3],
        ],
        -1,
    )
    qa = (w * w).sum(-1)
    qb = (w * u0).sum(-1)
    qc = (u0 * u0).sum(-1) - 1.0
    disc = qb * qb - qa * qc
    t = np.where(disc >= 0, (-qb - np.sqrt(np.maximum(disc, 0.0))) / qa, np.inf)
    return np.where(t >= 0, t, np.inf).min(axis=1)


def scene() -> np.ndarray:
    """Ten ellipses on a ring of radius ~2.6 m about the origin."""
    rng = np.random.default_rng(0)
    bearings = np.linspace(0, 2 * math.pi, 10, endpoint=False)
    r = 2.6 + rng.uniform(-0.3, 0.3, 10)
    a = rng.uniform(0.3, 0.6, 10)
    b = a * rng.uniform(0.5, 1.0, 10)
    return np.stack(
        [r * np.cos(bearings), r * np.sin(bearings), a, b, rng.uniform(-1.5, 1.5, 10)], -1
    )


def scans(n: int) -> list[Scan]:
    rng = np.random.default_rng(1)
    ells = scene()
    ang = -math.pi + 2 * math.pi * np.arange(N_BEAMS) / N_BEAMS
    out = []
    for i in range(n):
        # creep along a small circle so the beams fall on new spots every scan
        pose = np.array([0.3 * math.cos(0.05 * i), 0.3 * math.sin(0.05 * i), 0.02 * i])
        r = ray_cast(pose[:2], ang + pose[2], ells) + rng.normal(0, SIGMA_M, N_BEAMS)
        hit = r < RANGE_MAX_M
        out.append(
            Scan(0.1 * i, pose, ang, np.where(hit, r, RANGE_MAX_M), hit, RANGE_MAX_M, SIGMA_M)
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--warmup", type=int, default=100, help="scans before timing")
    parser.add_argument("--repeats", type=int, default=400, help="timed scans")
    args = parser.parse_args()
    params = est.EstimatorParams()
    all_scans = scans(args.warmup + args.repeats)
    state = est.initial_state()
    for sc in all_scans[: args.warmup]:
        state, tracks = est.estimator_step(state, sc, params)
    times = []
    n_tracks = []
    n_points = []
    for sc in all_scans[args.warmup :]:
        t0 = time.perf_counter_ns()
        state, tracks = est.estimator_step(state, sc, params)
        times.append((time.perf_counter_ns() - t0) / 1e3)
        n_tracks.append(len(tracks))
        n_points.append(state.pt_xy.shape[0])
    t = np.asarray(times)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}"
    )
    print(
        f"estimator_step, {N_BEAMS} beams, tracks {min(n_tracks)}..{max(n_tracks)}, "
        f"stored points median {int(np.median(n_points))}, hits/scan "
        f"{int(np.median([s.hit.sum() for s in all_scans]))}"
    )
    print(
        f"  median {np.median(t):.0f} us, p10 {np.percentile(t, 10):.0f} us, "
        f"p90 {np.percentile(t, 90):.0f} us over {len(t)} scans (goal < 250 us)"
    )


if __name__ == "__main__":
    main()
