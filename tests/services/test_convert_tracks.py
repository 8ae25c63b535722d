"""The one conversion each way between core tracks and messages (services/bus/convert.py).

Core tracks -> ``track_msg`` -> an Obstacles message over JSON -> ``obstacles_to_core`` gives
bit for bit the arrays that ``lcnav_core.perception.obstacles_from_tracks`` (the in-process
path of `lcnav sim`) gives for the same tracks; that equality is what lets a lockstep run
reproduce `lcnav sim`.
"""

from __future__ import annotations

import numpy as np
import pytest

from lcnav_core.estimation import TrackEstimate
from lcnav_core.perception import obstacles_from_tracks
from services.bus import convert
from services.bus import messages as m


def _estimates() -> list[TrackEstimate]:
    rng = np.random.default_rng(1)
    out = []
    for i in range(3):
        a, b = sorted(rng.uniform(0.2, 2.0, 2), reverse=True)
        ell = np.array([rng.normal(), rng.normal(), a, b, rng.uniform(-3, 3)])
        cov = np.diag(rng.uniform(1e-4, 1e-2, 5)) + 1e-5
        out.append(TrackEstimate(i + 7, ell, cov, 10 + i, 1.5 + i / 3, rng.normal(size=2)))
    return out


def test_core_tracks_through_a_message_give_the_in_process_arrays() -> None:
    est = _estimates()
    tracks = [convert.track_msg(t.id, t.ellipse, t.velocity_m_s, t.n_points, t.last_seen_s,
                                t.covariance) for t in est]  # fmt: skip
    sent = m.Obstacles(stamp_s=0.5, seq=0, tick=10, source="estimated", tracks=tracks)
    back = m.Obstacles.decode(sent.encode())
    assert back == sent
    assert back.tracks[2].covariance == tuple(map(tuple, est[2].covariance.tolist()))
    assert back.tracks[1].n_points == 11 and back.tracks[1].last_seen_s == est[1].last_seen_s
    got = convert.obstacles_to_core(back)
    want = obstacles_from_tracks([[(t.id, t.ellipse, t.velocity_m_s) for t in est]])
    for name in ("ellipses", "valid", "ids", "velocity"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    assert got.ids.tolist() == [[7, 8, 9]] and got.valid.all()


def test_no_tracks_is_one_padding_row_and_a_bad_ellipse_is_refused() -> None:
    got = convert.obstacles_to_core(m.Obstacles(0.0, 0, 0, "truth", ()))
    assert got.ellipses.shape == (1, 1, 5) and got.ids.tolist() == [[-1]]
    assert not got.valid.any() and np.all(np.isfinite(got.ellipses))
    # A >= B > 0 holds where the message is built, not only where it is decoded
    with pytest.raises(m.MessageError) as info:
        convert.track_msg(1, [0.0, 0.0, 0.5, 1.0, 0.0], (0.0, 0.0))
    assert info.value.field == "ellipse" and "A >= B" in str(info.value)
    with pytest.raises(m.MessageError) as info:
        convert.track_msg(1, [0.0, np.nan, 1.0, 1.0, 0.0], (0.0, 0.0))
    assert info.value.field == "ellipse[1]" and "finite" in str(info.value)
