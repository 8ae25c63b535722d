"""Smoothness indicators and outcome figures (SPEC §4), accumulated tick by tick.

`I_v = sum_k |v_k - v_(k-1)|` and `I_w = sum_k |w_k - w_(k-1)|` over the commands the
navigator applied (eqs 19, 20 on sampled commands). The first command is not differenced
against the robot's rest state (choice: the start is the same in every mode and is not a
switch of the method).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lcnav_core import world_kernels as wk
from lcnav_core.navigator import EVENT_NAMES, EVENT_OBSTACLE
from lcnav_core.safety import FILTER_BRAKE, INTERVENTIONS

FloatArray = NDArray[np.float64]
_EVENT_BITS = tuple(EVENT_NAMES)
_BITS = np.array(_EVENT_BITS, dtype=np.int64)
_INTERVENTIONS = np.array(INTERVENTIONS, dtype=np.int64)
# The fields a command changes, in `world_kernels.metrics_command`'s argument order.
_COMMANDED = ("i_v", "i_w", "events", "violations", "ticks", "last_command", "switch_ring",
              "max_switches_window", "interventions", "brakes", "filter_dv", "filter_dw",
              "filter_violations")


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
    # The safety layer (lcnav_core.safety): ticks it changed the command for an obstacle, of
    # them the ticks it braked with no safe speed, and the sums of |dv|, |dw| it applied.
    interventions: NDArray[np.int64]
    brakes: NDArray[np.int64]
    filter_dv: FloatArray
    filter_dw: FloatArray
    filter_violations: NDArray[np.int64]  # eq 17 broken by the layer (the method's held)
    # Obstacle switches in the last `window` ticks (a ring, one column per tick) and the most
    # seen in any such window: the chattering figure (window = 1 s of ticks).
    switch_ring: NDArray[np.int64]  # (B, window)
    max_switches_window: NDArray[np.int64]

    @staticmethod
    def zeros(batch: int, window_ticks: int = 20) -> MetricsAccumulator:
        z = np.zeros(batch)
        zi = np.zeros(batch, dtype=np.int64)
        return MetricsAccumulator(z, z.copy(), z.copy(), np.full(batch, np.inf),
                                  np.zeros((batch, len(_EVENT_BITS)), dtype=np.int64),
                                  zi.copy(), zi.copy(),
                                  np.full((batch, 2), np.nan), np.full((batch, 2), np.nan),
                                  zi.copy(), zi.copy(), z.copy(), z.copy(), zi.copy(),
                                  np.zeros((batch, max(1, window_ticks)), dtype=np.int64),
                                  zi.copy())

    def take(self, index: NDArray[np.int64]) -> MetricsAccumulator:
        return MetricsAccumulator(*(getattr(self, f)[index] for f in self.__dataclass_fields__))

    def observe(self, pose: FloatArray, clearance: FloatArray) -> MetricsAccumulator:
        """Account for the pose at the start of a tick (compiled: `world_kernels`)."""
        path, low, last = self.path_m.copy(), self.min_clearance_m.copy(), self.last_xy.copy()
        wk.metrics_observe(path, low, last, np.ascontiguousarray(pose, dtype=np.float64),
                           np.ascontiguousarray(clearance, dtype=np.float64))
        return _replace(self, path_m=path, min_clearance_m=low, last_xy=last)

    def command(self, command: FloatArray, events: NDArray[np.int64],
                stability_ok: NDArray[np.bool_], filter_code: NDArray[np.int64] | None = None,
                unfiltered: FloatArray | None = None,
                filter_ok: NDArray[np.bool_] | None = None) -> MetricsAccumulator:
        """Account for the command (B, 2) applied on a tick, its switch-event bits and its
        stability-monitor verdict (navigator.Trace.events, .stability_ok); optionally what
        the safety layer did (Trace.filter_code, the command before it (B, 2), and
        Trace.filter_stability_ok). Compiled (`world_kernels.metrics_command`)."""
        new = {name: getattr(self, name).copy() for name in _COMMANDED}
        b = command.shape[0]
        full = filter_code is not None and unfiltered is not None and filter_ok is not None
        wk.metrics_command(
            *new.values(), np.ascontiguousarray(command, dtype=np.float64),
            np.ascontiguousarray(events, dtype=np.int64),
            np.ascontiguousarray(stability_ok, dtype=np.bool_),
            np.ascontiguousarray(filter_code if full else np.zeros(b), dtype=np.int64),
            np.ascontiguousarray(unfiltered if full else np.zeros((b, 2)), dtype=np.float64),
            np.ascontiguousarray(filter_ok if full else np.ones(b), dtype=np.bool_),
            _INTERVENTIONS, full, FILTER_BRAKE, _BITS, EVENT_OBSTACLE)
        if not full:  # the safety layer's report in part: count what was given
            if filter_code is not None:
                new["interventions"] = self.interventions + np.isin(filter_code, INTERVENTIONS)
                new["brakes"] = self.brakes + (filter_code == FILTER_BRAKE)
            if unfiltered is not None:
                change = np.abs(command - unfiltered)
                new["filter_dv"] = self.filter_dv + change[:, 0]
                new["filter_dw"] = self.filter_dw + change[:, 1]
            if filter_ok is not None:
                new["filter_violations"] = self.filter_violations + (
                    stability_ok & ~filter_ok & (events == 0))
        return _replace(self, **new)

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


def _replace(acc: MetricsAccumulator, **changes: Any) -> MetricsAccumulator:
    """dataclasses.replace without its per-call field introspection (once per tick)."""
    fields = {name: getattr(acc, name) for name in _FIELDS}
    fields.update(changes)
    return MetricsAccumulator(**fields)


_FIELDS = tuple(f.name for f in dataclasses.fields(MetricsAccumulator))


def distribution(values: list[float]) -> dict[str, float | None]:
    """Mean, median and spread of a list of figures (None entries dropped)."""
    arr = np.array([v for v in values if v is not None], dtype=np.float64)
    if arr.size == 0:
        return {"mean": None, "median": None, "p10": None, "p90": None, "n": 0}
    return {"mean": float(np.mean(arr)), "median": float(np.median(arr)),
            "p10": float(np.percentile(arr, 10)), "p90": float(np.percentile(arr, 90)),
            "n": int(arr.size)}
