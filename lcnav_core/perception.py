"""What the navigator sees: `truth` perception (true surrounding ellipses of the obstacles
discovered within sensor range) and the shared conversion of track lists to arrays.

`estimated` perception (the estimator fed with simulated scans) lives in
`lcnav_core.estimation`; both end in the same `Obstacles` arrays.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from lcnav_core import world_kernels as wk
from lcnav_core.navigator import Obstacles

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
PERCEPTIONS = ("truth", "estimated")


def discover(pose: FloatArray, truth: FloatArray, truth_valid: BoolArray, discovered: BoolArray,
             range_max_m: float) -> BoolArray:
    """Obstacles (B, O) discovered so far: once the robot (pose (B, 3)) has come within sensor
    range of an obstacle's surrounding ellipse, it stays known (choice: occlusion is ignored
    by `truth` perception; `estimated` perception sees only what the beams hit). The exact
    distance is computed only for the obstacles whose cheap bounds |p - c| - A <= d <=
    |p - c| - D_OE straddle the range (compiled: `world_kernels.discover`)."""
    out = np.empty(np.shape(discovered), dtype=np.bool_)
    wk.discover(np.ascontiguousarray(pose, dtype=np.float64),
                np.ascontiguousarray(truth, dtype=np.float64),
                np.ascontiguousarray(truth_valid, dtype=np.bool_),
                np.ascontiguousarray(discovered, dtype=np.bool_), float(range_max_m), out)
    return out


def truth_obstacles(truth: FloatArray, ids: NDArray[np.int64], velocity: FloatArray,
                    discovered: BoolArray) -> Obstacles:
    """The navigator's view under `truth` perception: every discovered surrounding ellipse."""
    return Obstacles(ellipses=truth, valid=discovered, ids=ids, velocity=velocity)


Vector = Sequence[float] | FloatArray
TrackTuple = tuple[int, Vector, Vector]
"""(id, ellipse (5,), velocity (2,) m/s): what the navigator needs of a track, whether it
comes from `estimation.TrackEstimate` (in process) or a `services.bus.messages.Track` (over the
bus)."""


def obstacles_from_tracks(per_robot: Sequence[Sequence[TrackTuple]]) -> Obstacles:
    """`Obstacles` (B = len(per_robot)) from each robot's (id, ellipse, velocity) tracks, in
    order, padded to the longest list (at least one row): padding rows are valid False, id -1,
    ellipse (1, 1, 1, 1, 1) (finite, so batched maths on them stays finite), velocity 0.

    This is the one conversion from tracks to the navigator's arrays: the in-process
    estimator path and the navigator service decoding an `obstacles` message
    (`services.bus.convert.obstacles_to_core`) both call it, so both hand the navigator
    identical arrays.
    """
    b = len(per_robot)
    m = max([1, *(len(tracks) for tracks in per_robot)])
    ellipses = np.ones((b, m, 5))
    valid = np.zeros((b, m), dtype=bool)
    ids = np.full((b, m), -1, dtype=np.int64)
    vel = np.zeros((b, m, 2))
    for row, tracks in enumerate(per_robot):
        n = len(tracks)
        if n:  # one assignment per field and robot (walls' links make tens of tracks)
            oid, ellipse, v = zip(*tracks, strict=True)
            ellipses[row, :n] = ellipse
            valid[row, :n] = True
            ids[row, :n] = oid
            vel[row, :n] = v
    return Obstacles(ellipses=ellipses, valid=valid, ids=ids, velocity=vel)
