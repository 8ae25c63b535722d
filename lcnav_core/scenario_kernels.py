"""Compiled kernel of the random scenario generator's placement test (`lcnav_core.scenario`).

Why compiled: SPEC §4's generator draws ~11 shapes per scenario and tested each against the
start, the target and every placed shape with ~20 small numpy calls (~400 us a draw, 2.5 ms
a scenario: a fifth of `lcnav bench`'s episode time). This kernel makes the same test of an
ellipse-like shape against the placed ellipse-like shapes in one call.

It computes `scenario.py`'s numpy formulation bit for bit (tests/core/test_scenario_kernels.py
compares the scenarios of both on thousands of seeds): the same IEEE operations in the same
order (`geometry.to_principal`, `ellipse_level`, `_boundary_samples`), no fastmath. The
boundary samples' cos and sin of the fixed angle grid come in from numpy (`SAMPLE_COS`,
`SAMPLE_SIN`); the trigonometry of the shapes' tilts is libm's in both, as in the world's
kernels (`lcnav_core.world_kernels`).
"""

from __future__ import annotations

import math
from typing import Any

from numba import types

from lcnav_core.grouping import level
from lcnav_core.kernels import F1, F2, F2W, F3
from lcnav_core.kernels import helper as _helper
from lcnav_core.kernels import kernel as _kernel

_f8, _b1 = types.float64, types.boolean


@_helper
def _overlaps(samples: Any, e: Any, placed: Any, placed_samples: Any) -> bool:
    h, k, a, b, om = e[0], e[1], e[2], e[3], e[4]
    for p in range(placed.shape[0]):
        q = placed[p]
        for i in range(samples.shape[0]):
            if level(samples[i, 0], samples[i, 1], q[0], q[1], q[2], q[3], q[4]) <= 1.0:
                return True
    for p in range(placed.shape[0]):
        for i in range(placed_samples.shape[1]):
            if level(placed_samples[p, i, 0], placed_samples[p, i, 1], h, k, a, b,
                      om) <= 1.0:
                return True
    return False


@_kernel(_b1(F2, F1, F2, F3))
def overlaps(samples: Any, e: Any, placed: Any, placed_samples: Any) -> bool:
    """`scenario._overlaps_any`'s ellipse pairs: whether a boundary sample (S, 2) of the
    shape e (5,) is inside or on a placed ellipse (P, 5), or one of theirs (P, S', 2) inside
    or on e."""
    return _overlaps(samples, e, placed, placed_samples)


@_kernel(_b1(F1, _f8, F2, F2, F3, F1, F1, F2W))
def placement_ok(e: Any, influence_m: float, ends: Any, placed: Any, placed_samples: Any,
                 cos_t: Any, sin_t: Any, samples: Any) -> bool:
    """Whether the ellipse-like shape e (5,) may be placed among placed ellipse-like shapes
    (P, 5) with boundary samples (P, S, 2): the ellipse grown by `influence_m` (its ellipse
    of influence) contains neither end (2, 2) (start, target), and `overlaps` is false.
    Its boundary samples are written into `samples` (S, 2) (from cos_t, sin_t (S,), the
    grid's) whatever the answer."""
    h, k, a, b, om = e[0], e[1], e[2], e[3], e[4]
    c, s = math.cos(om), math.sin(om)
    for i in range(cos_t.shape[0]):  # _boundary_samples: h + c x - s y, k + s x + c y
        x, y = a * cos_t[i], b * sin_t[i]
        samples[i, 0] = h + c * x - s * y
        samples[i, 1] = k + s * x + c * y
    ai, bi = a + influence_m, b + influence_m
    for j in range(ends.shape[0]):
        if level(ends[j, 0], ends[j, 1], h, k, ai, bi, om) <= 1.0:
            return False
    return not _overlaps(samples, e, placed, placed_samples)
