"""Smoothness indicators and outcome figures (SPEC §4) on hand-made sequences."""

from __future__ import annotations

import numpy as np
import pytest

from lcnav_core.metrics import MetricsAccumulator, distribution
from lcnav_core.navigator import EVENT_CONTROLLER, EVENT_OBSTACLE, EVENT_REPULSIVE


def test_indicators_on_a_hand_made_sequence() -> None:
    # v: 0.5, 0.7, 0.4, 0.4  ->  I_v = 0.2 + 0.3 + 0   = 0.5 (the first is not differenced)
    # w: 0.0, 1.0, -1.0, 0.5 ->  I_w = 1.0 + 2.0 + 1.5 = 4.5
    commands = [(0.5, 0.0), (0.7, 1.0), (0.4, -1.0), (0.4, 0.5)]
    events = [0, EVENT_CONTROLLER, 0, EVENT_OBSTACLE | EVENT_REPULSIVE]
    ok = [True, False, False, False]  # ticks 1-3 violate; 1 and 3 are event ticks: 1 counts
    poses = [(0, 0), (3, 4), (3, 4), (6, 8)]
    clearances = [2.0, 0.7, 1.1, 0.9]
    acc = MetricsAccumulator.zeros(1)
    for cmd, ev, good, xy, cl in zip(commands, events, ok, poses, clearances, strict=True):
        acc = acc.observe(np.array([[xy[0], xy[1], 0.0]]), np.array([cl]))
        acc = acc.command(np.array([cmd]), np.array([ev], dtype=np.int64), np.array([good]))
    m = acc.summary(0, 0.2, reached=True, collided=False)
    assert m["I_v"] == pytest.approx(0.5, abs=1e-12)
    assert m["I_w"] == pytest.approx(4.5, abs=1e-12)
    assert m["path_length_m"] == pytest.approx(10.0)
    assert m["min_clearance_m"] == 0.7
    assert m["stability_violations"] == 1
    assert m["events"] == {"controller_switch": 1, "obstacle_switch": 1, "phase_repulsive": 1,
                           "setpoint_jump": 0, "target_change": 0}
    assert m["ticks"] == 4 and m["time_to_target_s"] == 0.2 and m["collisions"] == 0
    assert acc.summary(0, 9.0, reached=False, collided=True)["time_to_target_s"] is None


def test_indicators_are_per_episode_in_a_batch() -> None:
    acc = MetricsAccumulator.zeros(2)
    seq = [((1.0, 0.0), (0.0, 0.0)), ((0.0, 2.0), (0.0, 0.0)), ((1.0, 0.0), (0.0, 0.5))]
    for a, b in seq:
        acc = acc.command(np.array([a, b]), np.zeros(2, dtype=np.int64), np.ones(2, bool))
    np.testing.assert_allclose(acc.i_v, [2.0, 0.0])
    np.testing.assert_allclose(acc.i_w, [4.0, 0.5])
    sub = acc.take(np.array([1]))
    assert sub.summary(0, 1.0, True, False)["I_w"] == 0.5


def test_distribution() -> None:
    d = distribution([1.0, None, 3.0, 2.0, 10.0])
    assert d["n"] == 4 and d["mean"] == 4.0 and d["median"] == 2.5
    assert distribution([None])["mean"] is None
