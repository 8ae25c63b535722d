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

from lcnav_core import world_kernels as wk
from lcnav_core.navigator import EVENT_NAMES, EVENT_OBSTACLE
from lcnav_core.safety import FILTER_BRAKE, INTERVENTIONS

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
_EVENT_BITS = tuple(EVENT_NAMES)
_BITS = np.array(_EVENT_BITS, dtype=np.int64)
_INTERVENTIONS = np.array(INTERVENTIONS, dtype=np.int64)
# Columns of the packed arrays (`world_kernels` uses the same numbers).
F_I_V, F_I_W, F_PATH, F_MIN_CLEARANCE, F_LAST_V, F_LAST_W, F_LAST_X, F_LAST_Y, F_DV, F_DW = (
    range(10))
N_FLOATS = 10
I_VIOLATIONS, I_TICKS, I_INTERVENTIONS, I_BRAKES, I_FILTER_VIOLATIONS, I_MAX_SWITCHES = range(6)
I_EVENTS = 6  # then one column per event kind, then the switch ring's `window` columns
I_RING = I_EVENTS + len(_EVENT_BITS)


@dataclass(frozen=True)
class MetricsAccumulator:
    """Running sums for a batch (B,) of episodes, packed in two arrays so that a tick copies
    two arrays and makes one compiled call (`world_kernels`); the figures are views of them
    by name.

    Floats (B, 10): I_v, I_w, path length, minimum clearance, the last command (v, w), the last
    position (x, y; NaN before the first observation), and the sums of |dv|, |dw| the safety
    layer applied. Ints (B, 6 + event kinds + window): stability violations, ticks, the ticks
    the safety layer changed the command for an obstacle (`interventions`), of them those it
    braked with no safe speed (`brakes`), eq 17 broken by the layer while the method's held
    (`filter_violations`), the most obstacle switches seen in any `window` ticks (the
    chattering figure, window = 1 s of ticks), each event kind's count, and the obstacle
    switches of the last `window` ticks (a ring, newest first).

    A new tick gives a new accumulator: the arrays of an earlier one never change.
    """

    floats: FloatArray
    ints: IntArray

    @staticmethod
    def zeros(batch: int, window_ticks: int = 20) -> MetricsAccumulator:
        floats = np.zeros((batch, N_FLOATS))
        floats[:, F_MIN_CLEARANCE] = np.inf
        floats[:, F_LAST_V:F_LAST_Y + 1] = np.nan
        return MetricsAccumulator(floats,
                                  np.zeros((batch, I_RING + max(1, window_ticks)), np.int64))

    def take(self, index: IntArray) -> MetricsAccumulator:
        return MetricsAccumulator(self.floats[index], self.ints[index])

    i_v = property(lambda self: self.floats[:, F_I_V])
    i_w = property(lambda self: self.floats[:, F_I_W])
    path_m = property(lambda self: self.floats[:, F_PATH])
    min_clearance_m = property(lambda self: self.floats[:, F_MIN_CLEARANCE])
    last_command = property(lambda self: self.floats[:, F_LAST_V:F_LAST_W + 1])  # (B, 2)
    last_xy = property(lambda self: self.floats[:, F_LAST_X:F_LAST_Y + 1])  # (B, 2)
    filter_dv = property(lambda self: self.floats[:, F_DV])
    filter_dw = property(lambda self: self.floats[:, F_DW])
    violations = property(lambda self: self.ints[:, I_VIOLATIONS])
    ticks = property(lambda self: self.ints[:, I_TICKS])
    interventions = property(lambda self: self.ints[:, I_INTERVENTIONS])
    brakes = property(lambda self: self.ints[:, I_BRAKES])
    filter_violations = property(lambda self: self.ints[:, I_FILTER_VIOLATIONS])
    max_switches_window = property(lambda self: self.ints[:, I_MAX_SWITCHES])
    events = property(lambda self: self.ints[:, I_EVENTS:I_RING])  # (B, event kinds)
    switch_ring = property(lambda self: self.ints[:, I_RING:])  # (B, window)

    def observe(self, pose: FloatArray, clearance: FloatArray) -> MetricsAccumulator:
        """Account for the pose at the start of a tick."""
        floats = self.floats.copy()
        wk.metrics_observe(floats, np.ascontiguousarray(pose, dtype=np.float64),
                           np.ascontiguousarray(clearance, dtype=np.float64))
        return MetricsAccumulator(floats, self.ints)

    def command(self, command: FloatArray, events: IntArray, stability_ok: NDArray[np.bool_],
                filter_code: IntArray | None = None, unfiltered: FloatArray | None = None,
                filter_ok: NDArray[np.bool_] | None = None) -> MetricsAccumulator:
        """Account for the command (B, 2) applied on a tick, its switch-event bits and its
        stability-monitor verdict (navigator.Trace.events, .stability_ok); optionally what
        the safety layer did (Trace.filter_code, the command before it (B, 2), and
        Trace.filter_stability_ok): each of these three is counted only when given."""
        floats, ints = self.floats.copy(), self.ints.copy()
        b = command.shape[0]
        wk.metrics_command(
            floats, ints, np.ascontiguousarray(command, dtype=np.float64),
            np.ascontiguousarray(events, dtype=np.int64),
            np.ascontiguousarray(stability_ok, dtype=np.bool_),
            np.ascontiguousarray(np.zeros(b) if filter_code is None else filter_code,
                                 dtype=np.int64),
            np.ascontiguousarray(command if unfiltered is None else unfiltered,
                                 dtype=np.float64),
            np.ascontiguousarray(np.ones(b) if filter_ok is None else filter_ok, dtype=np.bool_),
            filter_code is not None, unfiltered is not None, filter_ok is not None,
            _INTERVENTIONS, FILTER_BRAKE, _BITS, EVENT_OBSTACLE)
        return MetricsAccumulator(floats, ints)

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
            "interventions": int(self.interventions[row]),
            "intervention_fraction": (float(self.interventions[row] / self.ticks[row])
                                      if self.ticks[row] else 0.0),
            "filter_brakes": int(self.brakes[row]),
            "filter_dv_sum": float(self.filter_dv[row]),
            "filter_dw_sum": float(self.filter_dw[row]),
            "filter_stability_violations": int(self.filter_violations[row]),
            "max_obstacle_switches_1s": int(self.max_switches_window[row]),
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
