"""What the navigator sees: `truth` perception (true surrounding ellipses of the obstacles
discovered within sensor range) and the shared conversion of track lists to arrays.

`estimated` perception (the estimator fed with simulated scans) lives in
`lcnav_core.estimation`; both end in the same `Obstacles` arrays.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from lcnav_core.geometry import point_ellipse_distance, radius_towards
from lcnav_core.navigator import Obstacles

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
PERCEPTIONS = ("truth", "estimated")


def discover(pose: FloatArray, truth: FloatArray, truth_valid: BoolArray, discovered: BoolArray,
             range_max_m: float) -> BoolArray:
    """Obstacles (B, O) discovered so far: once the robot (pose (B, 3)) has come within sensor
    range of an obstacle's surrounding ellipse, it stays known (choice: occlusion is ignored
    by `truth` perception; `estimated` perception sees only what the beams hit)."""
    rel = pose[:, None, :2] - truth[..., :2]
    r = np.hypot(rel[..., 0], rel[..., 1])
    lower = r - truth[..., 2]  # |p - c| - A <= distance <= |p - c| - D_OE (outside)
    upper = r - radius_towards(pose[:, None, :2], truth)
    open_ = truth_valid & ~discovered
    out = discovered | (open_ & (upper <= range_max_m))
    # Only the few whose bounds straddle the range need the exact distance.
    b, o = np.nonzero(open_ & (lower <= range_max_m) & (upper > range_max_m))
    if b.size:
        d = point_ellipse_distance(pose[b, :2], truth[b, o])
        out[b, o] = d <= range_max_m
    return out


def truth_obstacles(truth: FloatArray, ids: NDArray[np.int64], velocity: FloatArray,
                    discovered: BoolArray) -> Obstacles:
    """The navigator's view under `truth` perception: every discovered surrounding ellipse."""
    return Obstacles(ellipses=truth, valid=discovered, ids=ids, velocity=velocity)


def obstacles_from_tracks(tracks: Sequence[tuple[int, Sequence[float], Sequence[float]]],
                          ) -> Obstacles:
    """A batch-of-one `Obstacles` from (id, ellipse (5,), velocity (2,)) tuples, in order.

    This is the one conversion used by the in-process estimator path and by the navigator
    service decoding an `obstacles` message, so both hand the navigator identical arrays.
    """
    m = max(len(tracks), 1)
    ellipses = np.ones((1, m, 5))
    valid = np.zeros((1, m), dtype=bool)
    ids = np.full((1, m), -1, dtype=np.int64)
    vel = np.zeros((1, m, 2))
    for i, (oid, ellipse, v) in enumerate(tracks):
        ellipses[0, i] = ellipse
        valid[0, i] = True
        ids[0, i] = oid
        vel[0, i] = v
    return Obstacles(ellipses=ellipses, valid=valid, ids=ids, velocity=vel)
