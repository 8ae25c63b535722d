"""The estimator on walls: long shapes stay static, their points dense enough for contiguous
links, and known while the robot looks elsewhere (issue 11, estimated `walls`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lcnav_core import estimation as E  # noqa: N812 (short name for the module under test)
from lcnav_core.chains import parent_ids
from tests.core.test_estimation import make_scan

# An arena's corner as the range sensor sees it: two 0.2 m thick walls meeting at (0, 0)
# (flat ellipses: a face is a line of points, as of a rectangle), 30 m along x, 12 m along y.
WALL_X = (15.0, -0.1, 15.0, 0.1, 0.0)
WALL_Y = (-0.1, 6.0, 6.0, 0.1, 0.5 * math.pi)
WALLS = [WALL_X, WALL_Y]


def drive(path, rng, t0=0.0, state=None, dt=0.1):
    """Scans of WALLS from each pose of `path`; the state and each scan's reported tracks."""
    state = E.initial_state() if state is None else state
    outs = []
    for i, pose in enumerate(path):
        state, out = E.estimator_step(state, make_scan(pose, WALLS, t0 + dt * i, rng)[0],
                                      E.EstimatorParams())
        outs.append((state, out))
    return state, outs


def along_the_walls():
    """Up the y wall 1 m from it, round the corner, then along the x wall 1 m from it, at
    1 m/s (a robot following an arena's sides)."""
    up = [(1.0, 11.0 - 0.1 * i, -0.5 * math.pi) for i in range(100)]
    along = [(1.0 + 0.1 * i, 1.0, 0.0) for i in range(280)]
    return up + along


def test_a_long_walls_track_seen_while_driving_reports_no_motion():
    # The centre of a wall's track moves as more of the wall comes into view; reported as a
    # velocity (up to 0.5 m/s on the `walls` family, 7 m/s for a track merged over a
    # corner) it made walls movers to the navigator. A long track is never moving.
    _, outs = drive(along_the_walls(), np.random.default_rng(3))
    long_tracks = 0
    for state, out in outs:
        row = {i: r for r, i in enumerate(state.ids.tolist())}
        for tr in out:
            r = row[tr.id]
            if tr.ellipse[2] > E.EstimatorParams().moving_axis_max_m:
                long_tracks += 1
                assert np.all(tr.velocity_m_s == 0.0)
                assert not state.moving[r] and not np.isfinite(state.significant_since_s[r])
    assert long_tracks >= len(outs) // 2  # the walls' tracks are long for most of the drive


def test_a_long_walls_links_stay_contiguous():
    # 40 m of faces in one or two tracks: before thin_cell_max_m their cells coarsened to
    # 0.4-0.8 m and the oldest faces went, leaving links a point or two each with gaps a
    # plan took for openings. Now the faces' links leave no gap a robot could take.
    state, outs = drive(along_the_walls(), np.random.default_rng(4))
    assert np.all(state.cell_m <= E.EstimatorParams().thin_cell_max_m + 1e-12)
    chained = E.chained_estimates(state, outs[-1][1], E.CHAIN_CELL_M)
    links = np.array([tr.ellipse for tr in chained
                      if parent_ids(np.array([tr.id]))[0] != tr.id])
    assert len(links) >= 20
    # the faces the robot passed within 2 m of: x wall's face y = 0 for x in 1..28, y wall's
    # x = 0 for y in 1..11
    faces = np.concatenate([
        np.stack([np.linspace(1.0, 28.0, 271), np.zeros(271)], axis=-1),
        np.stack([np.zeros(101), np.linspace(1.0, 11.0, 101)], axis=-1)])
    rel = faces[:, None, :] - links[None, :, :2]
    c, s = np.cos(links[:, 4]), np.sin(links[:, 4])
    u = (c * rel[..., 0] + s * rel[..., 1]) / (links[:, 2] + 0.05)
    v = (-s * rel[..., 0] + c * rel[..., 1]) / (links[:, 3] + 0.05)
    inside = np.any(u**2 + v**2 <= 1.0, axis=1)
    # the longest stretch of face (0.1 m samples) in no link: under 0.3 m, half a robot's
    # diameter (between cells' links a gap of a point spacing remains)
    gap, longest = 0, 0
    for k in inside.tolist():
        gap = 0 if k else gap + 1
        longest = max(longest, gap)
    assert longest * 0.1 < 0.3, faces[~inside]


def test_a_wall_behind_the_robot_is_not_forgotten():
    # The robot sees the y wall, then turns its back and drives 10 s away from it, out of
    # range: the wall's track (longer than any mover) stays, so does its chain.
    rng = np.random.default_rng(5)
    seen = [(1.0, 11.0 - 0.1 * i, -0.5 * math.pi) for i in range(60)]
    state, _ = drive(seen, rng)
    wall = [i for i, x in zip(state.ids.tolist(), state.x, strict=True) if x[2] > 3.0]
    assert wall
    away = [(1.0 + 0.05 * i, 5.0, 0.0) for i in range(100)]
    walls_far = [(50.0, 50.0, 1.0, 0.5, 0.0)]  # nothing else in range either
    for i, pose in enumerate(away):
        state, out = E.estimator_step(state, make_scan(pose, walls_far, 6.0 + 0.1 * i, rng)[0],
                                      E.EstimatorParams())
    assert state.t_s - max(state.last_seen_s[np.isin(state.ids, wall)]) > 9.0
    assert set(wall) <= set(state.ids.tolist())
    chained = E.chained_estimates(state, out, E.CHAIN_CELL_M)
    assert set(wall) <= set(parent_ids(np.array([tr.id for tr in chained])).tolist())
    # a short track still expires after expiry_s
    short = E.EstimatorParams()
    assert short.expiry_s < 9.0 < short.long_expiry_s


@pytest.mark.parametrize("bad", [
    {"moving_axis_max_m": -1.0}, {"long_expiry_s": 0.0}, {"thin_cell_max_m": 0.0},
    {"max_points_long_track": 3},
])
def test_the_new_fields_are_validated(bad):
    with pytest.raises(E.LcnavInputError, match=next(iter(bad))):
        E.EstimatorParams(**bad)


def test_a_track_at_the_coarsest_cell_keeps_the_larger_cap():
    # 400 points in 400 distinct 0.2 m cells of one track: at the coarsest cell no thinning
    # and no cap below max_points_long_track; below it the cap of max_points_per_track.
    xy = np.stack([0.2 * np.arange(400) + 0.1, np.zeros(400)], axis=-1)
    rows = np.zeros(400, np.int64)
    keep, _, cell = E._thin(rows, xy, np.array([0.2]), 160, 0.2, 1500)
    assert len(keep) == 400 and cell[0] == 0.2
    keep, _, cell = E._thin(rows, xy, np.array([0.1]), 160, 0.2, 1500)
    assert len(keep) == 160 and cell[0] == 0.2
    assert keep.tolist() == list(range(240, 400))  # the newest
    keep, _, cell = E._thin(rows, xy, np.array([0.2]), 160, 0.2, 300)
    assert len(keep) == 300 and cell[0] == 0.2
