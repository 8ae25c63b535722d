"""Smoothness indicators and outcome figures (SPEC §4), accumulated tick by tick.

`I_v = sum_k |v_k - v_(k-1)|` and `I_w = sum_k |w_k - w_(k-1)|` over the commands the
navigator applied (eqs 19, 20 on sampled commands). The first command is not differenced
against the robot's rest state (choice: the start is the same in every mode and is not a
switch of the method).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lcnav_core.navigator import EVENT_NAMES

FloatArray = NDArray[np.float64]
_EVENT_BITS = tuple(EVENT_NAMES)


@dataclass(frozen=True)
class MetricsAccumulator:
    """Running sums for a batch (B,) of episodes."""

    i_v: FloatArray
    i_w: FloatArray
    path_m: FloatArray
    min_clearance_m: FloatArray
    events: NDArray[np.int64]  # (B, number of event kinds)
    violations: NDArray[np.int64]
    ticks: NDArray[np.int64]
    last_command: FloatArray  # (B, 2)
    last_xy: FloatArray  # (B, 2); NaN before the first observation

    @staticmethod
    def zeros(batch: int) -> MetricsAccumulator:
        z = np.zeros(batch)
        return MetricsAccumulator(z, z.copy(), z.copy(), np.full(batch, np.inf),
                                  np.zeros((batch, len(_EVENT_BITS)), dtype=np.int64),
                                  np.zeros(batch, dtype=np.int64), np.zeros(batch, dtype=np.int64),
                                  np.full((batch, 2), np.nan), np.full((batch, 2), np.nan))

    def take(self, index: NDArray[np.int64]) -> MetricsAccumulator:
        return MetricsAccumulator(*(getattr(self, f)[index] for f in self.__dataclass_fields__))

    def observe(self, pose: FloatArray, clearance: FloatArray) -> MetricsAccumulator:
        """Account for the pose at the start of a tick."""
        xy = pose[:, :2]
        step = np.hypot(*(xy - self.last_xy).T)
        path = self.path_m + np.where(np.isnan(step), 0.0, step)
        return MetricsAccumulator(self.i_v, self.i_w, path,
                                  np.minimum(self.min_clearance_m, clearance), self.events,
                                  self.violations, self.ticks, self.last_command, xy.copy())

    def command(self, command: FloatArray, events: NDArray[np.int64],
                stability_ok: NDArray[np.bool_]) -> MetricsAccumulator:
        """Account for the command (B, 2) applied on a tick, its switch-event bits and its
        stability-monitor verdict (navigator.Trace.events, .stability_ok)."""
        diff = np.abs(command - self.last_command)
        diff = np.where(np.isnan(diff), 0.0, diff)
        bits = np.array(_EVENT_BITS, dtype=np.int64)
        fired = (events[:, None] & bits[None, :]) != 0
        violation = ~stability_ok & (events == 0)
        return MetricsAccumulator(self.i_v + diff[:, 0], self.i_w + diff[:, 1], self.path_m,
                                  self.min_clearance_m, self.events + fired,
                                  self.violations + violation, self.ticks + 1, command.copy(),
                                  self.last_xy)

    def summary(self, row: int, t_s: float, reached: bool, collided: bool) -> dict[str, Any]:
        """The `metrics` object of result.json for one episode."""
        return {
            "I_v": float(self.i_v[row]),
            "I_w": float(self.i_w[row]),
            "time_to_target_s": float(t_s) if reached else None,
            "path_length_m": float(self.path_m[row]),
            # None when nothing was ever in range (inf is not JSON)
            "min_clearance_m": (float(self.min_clearance_m[row])
                                if np.isfinite(self.min_clearance_m[row]) else None),
            "collisions": int(collided),
            "events": {EVENT_NAMES[b]: int(self.events[row, i]) for i, b in enumerate(_EVENT_BITS)},
            "stability_violations": int(self.violations[row]),
            "ticks": int(self.ticks[row]),
            "duration_s": float(t_s),
        }


def distribution(values: list[float]) -> dict[str, float | None]:
    """Mean, median and spread of a list of figures (None entries dropped)."""
    arr = np.array([v for v in values if v is not None], dtype=np.float64)
    if arr.size == 0:
        return {"mean": None, "median": None, "p10": None, "p90": None, "n": 0}
    return {"mean": float(np.mean(arr)), "median": float(np.median(arr)),
            "p10": float(np.percentile(arr, 10)), "p90": float(np.percentile(arr, 90)),
            "n": int(arr.size)}
