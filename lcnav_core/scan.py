"""A range scan as the core sees it: beams in the body frame, hits as a mask."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lcnav_core.errors import LcnavInputError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Scan:
    """One scan of the range sensor.

    `pose` is (x_m, y_m, theta_rad) in the world frame, the pose the scan was taken from;
    `angles_rad` (N,) are beam angles in the body frame (0 = straight ahead, CCW positive);
    `ranges_m` (N,) are finite ranges; `hit` (N,) is False where the beam returned nothing
    (beyond `range_max_m`, or a dropout), in which case `ranges_m` holds `range_max_m`.
    `sigma_m` is the sensor's range noise standard deviation.
    """

    t_s: float
    pose: FloatArray
    angles_rad: FloatArray
    ranges_m: FloatArray
    hit: BoolArray
    range_max_m: float
    sigma_m: float

    def __post_init__(self) -> None:
        n = self.angles_rad.shape
        if self.ranges_m.shape != n or self.hit.shape != n:
            raise LcnavInputError(
                f"scan: angles, ranges and hit must have one entry per beam, got shapes "
                f"{n}, {self.ranges_m.shape}, {self.hit.shape}"
            )
        if not (np.all(np.isfinite(self.ranges_m)) and np.all(np.isfinite(self.angles_rad))):
            raise LcnavInputError(
                "scan: ranges and angles must be finite numbers; mark a beam with no return "
                "with hit=False instead of NaN or inf"
            )
        if not np.all(np.isfinite(self.pose)) or self.pose.shape != (3,):
            raise LcnavInputError("scan: pose must be 3 finite numbers (x_m, y_m, theta_rad)")

    def points_world(self) -> FloatArray:
        """World coordinates (K, 2) of the beams that hit, in beam order."""
        x, y, th = self.pose
        a = th + self.angles_rad[self.hit]
        r = self.ranges_m[self.hit]
        return np.stack([x + r * np.cos(a), y + r * np.sin(a)], axis=-1)
