"""One implementation: an episode run inside a large batch (lcnav bench) gives bit for bit
the result of the same episode run alone (lcnav sim), whatever else is in the batch."""

from __future__ import annotations

import numpy as np

from lcnav.bench import make_scenarios
from lcnav_core.navigator import NavigatorParams
from lcnav_core.sim import run_episodes


def test_batched_episodes_equal_lone_episodes() -> None:
    scenarios = make_scenarios(24, 10, seed=5)
    seeds = list(range(24))
    batched = run_episodes(scenarios, NavigatorParams(), seeds)
    # Recording forces exact clearances on every tick, the unrecorded batch skips them where
    # they cannot lower the minimum: both must agree too.
    recorded = run_episodes(scenarios, NavigatorParams(), seeds, record=range(24))
    for i in range(0, 24, 3):
        alone = run_episodes([scenarios[i]], NavigatorParams(), [seeds[i]])[0]
        assert alone.outcome == batched[i].outcome
        assert alone.final_pose == batched[i].final_pose
        assert alone.metrics == batched[i].metrics
    for b, r in zip(batched, recorded, strict=True):
        assert b.metrics == r.metrics and b.final_pose == r.final_pose
    assert {r.outcome for r in batched} >= {"reached"}
    assert np.isfinite([r.metrics["I_w"] for r in batched]).all()
