"""Tests of the ellipse estimator (SPEC §2). Every test has an oracle: an exact ellipse, the
ground truth of a synthetic scene made with an exact ray/ellipse caster written here (a
second implementation, independent of the estimator), or an invariant."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lcnav_core import estimation as E  # noqa: N812 (short name for the module under test)
from lcnav_core.errors import LcnavInputError
from lcnav_core.perception import obstacles_from_tracks
from lcnav_core.scan import Scan

PARAMS = E.EstimatorParams()
N_BEAMS = 64
RANGE_MAX = 4.0
SIGMA = 0.01


# -- a tiny exact world: ellipses, rays, scans ------------------------------------------------


def ellipse_points(ell: tuple[float, ...], t: np.ndarray) -> np.ndarray:
    """Boundary points (len(t), 2) of ellipse (h, k, A, B, Omega) at parameters t."""
    h, k, a, b, om = ell
    c, s = math.cos(om), math.sin(om)
    x, y = a * np.cos(t), b * np.sin(t)
    return np.stack([h + c * x - s * y, k + s * x + c * y], axis=-1)


def ray_cast(origin: np.ndarray, angles: np.ndarray, ells: list[tuple[float, ...]]):
    """Exact first-hit distance (inf on a miss) and the index of the ellipse hit (-1)."""
    d = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    best = np.full(angles.shape, np.inf)
    who = np.full(angles.shape, -1)
    for i, (h, k, a, b, om) in enumerate(ells):
        c, s = math.cos(om), math.sin(om)
        ox, oy = origin[0] - h, origin[1] - k
        u0 = np.array([(c * ox + s * oy) / a, (-s * ox + c * oy) / b])
        w = np.stack([(c * d[:, 0] + s * d[:, 1]) / a, (-s * d[:, 0] + c * d[:, 1]) / b], -1)
        qa, qb, qc = (w * w).sum(1), w @ u0, u0 @ u0 - 1.0
        disc = qb * qb - qa * qc
        t = np.where(disc >= 0, (-qb - np.sqrt(np.maximum(disc, 0.0))) / qa, np.inf)
        t = np.where(t >= 0, t, np.inf)
        closer = t < best
        best[closer], who[closer] = t[closer], i
    return best, who


def make_scan(pose, ells, t=0.0, rng=None, dropout=None, n=N_BEAMS):
    """A 360-degree scan of `ells` from `pose`; `dropout` beam indices return nothing."""
    pose = np.asarray(pose, float)
    ang = -math.pi + 2.0 * math.pi * np.arange(n) / n
    r, who = ray_cast(pose[:2], ang + pose[2], list(ells))
    if rng is not None:
        r = r + rng.normal(0.0, SIGMA, n)
    hit = r < RANGE_MAX
    if dropout is not None:
        hit[np.asarray(dropout)] = False
    scan = Scan(t, pose, ang, np.where(hit, r, RANGE_MAX), hit, RANGE_MAX, SIGMA)
    return scan, who[hit]


def level(ell, pts) -> np.ndarray:
    """(p - c)^T Q (p - c), computed independently of the estimator."""
    h, k, a, b, om = ell
    c, s = math.cos(om), math.sin(om)
    dx, dy = pts[:, 0] - h, pts[:, 1] - k
    return ((c * dx + s * dy) / a) ** 2 + ((-s * dx + c * dy) / b) ** 2


def tilt_diff(a: float, b: float) -> float:
    d = (a - b) % math.pi
    return min(d, math.pi - d)


def run(scans):
    state = E.initial_state()
    out = []
    for sc in scans:
        state, tracks = E.estimator_step(state, sc, PARAMS)
        out.append(tracks)
    return state, out


# -- fit ---------------------------------------------------------------------------------------

ELLIPSES = [
    (0.0, 0.0, 1.0, 0.5, 0.3),
    (12.5, -7.25, 2.0, 0.2, -1.2),  # far from the origin and thin: conditioning
    (-3.0, 4.0, 0.7, 0.69, 1.0),  # nearly a circle
    (100.0, 250.0, 1.5, 1.0, 1.5707),
]


@pytest.mark.parametrize("ell", ELLIPSES)
def test_noise_free_ellipse_all_round_recovered_to_1e9(ell):
    t = np.sort(np.random.default_rng(0).uniform(0, 2 * math.pi, 40))
    fit, fallback = E.fit_ellipse(ellipse_points(ell, t))
    assert not fallback
    np.testing.assert_allclose(fit[:4], ell[:4], rtol=0, atol=1e-9)
    assert tilt_diff(fit[4], ell[4]) * (ell[2] - ell[3]) < 1e-9


def test_weights_do_not_bias_a_noise_free_fit():
    ell = ELLIPSES[0]
    pts = ellipse_points(ell, np.linspace(0, 2 * math.pi, 30, endpoint=False))
    var = np.linspace(1e-4, 1e-2, 30)
    fit, _ = E.fit_ellipse(pts, var)
    np.testing.assert_allclose(fit[:4], ell[:4], atol=1e-9)


@pytest.mark.parametrize("start", [0.0, 1.0, 2.5])
def test_noise_free_half_arc(start):
    """Exact points on half the boundary still determine the conic: recovered to 1e-6."""
    ell = (2.0, 1.0, 1.2, 0.6, 0.4)
    fit, fallback = E.fit_ellipse(ellipse_points(ell, np.linspace(start, start + math.pi, 25)))
    assert not fallback
    np.testing.assert_allclose(fit[:4], ell[:4], atol=1e-6)
    assert tilt_diff(fit[4], ell[4]) < 1e-6


def test_noisy_half_arc_is_close():
    ell = (2.0, 1.0, 1.2, 0.6, 0.4)
    pts = ellipse_points(ell, np.linspace(0.0, math.pi, 40))
    pts += np.random.default_rng(1).normal(0, 0.005, pts.shape)
    fit, fallback = E.fit_ellipse(pts)
    assert not fallback
    assert np.hypot(*(fit[:2] - ell[:2])) < 0.1
    np.testing.assert_allclose(fit[2:4], ell[2:4], atol=0.1)


@pytest.mark.parametrize("noise", [0.0, 0.003])
def test_wall_gives_principal_axis_box(noise):
    ang = 0.7
    s = np.linspace(-1.5, 1.5, 31)
    pts = np.stack([5 + s * math.cos(ang), -2 + s * math.sin(ang)], axis=-1)
    pts += np.random.default_rng(2).normal(0, noise, pts.shape) if noise else 0.0
    fit, fallback = E.fit_ellipse(pts)
    assert fallback
    assert fit[3] == pytest.approx(PARAMS.min_minor_axis_m, abs=1e-12)
    assert tilt_diff(fit[4], ang) < 0.01
    np.testing.assert_allclose(fit[:2], (5, -2), atol=0.01)
    assert 1.5 <= fit[2] <= 1.5 * math.sqrt(2) + 0.01
    assert np.all(level(fit, pts) <= 1 + 1e-9)


@pytest.mark.parametrize(
    "pts",
    [
        [],
        [[1.0, 2.0]],
        [[1.0, 2.0], [1.0, 2.0]],
        [[0.0, 0.0], [1.0, 0.0]],
        [[0.0, 0.0], [1.0, 0.0], [0.5, 0.4]],
        [[0.0, 0.0], [1.0, 0.0], [0.5, 0.4], [0.5, -0.3]],
        [[3.0, 3.0]] * 7,  # five or more, all the same point
    ],
)
def test_fewer_than_five_points_or_degenerate_give_a_defined_result(pts):
    fit, fallback = E.fit_ellipse(pts)
    assert fallback
    assert np.all(np.isfinite(fit))
    assert fit[2] >= fit[3] >= PARAMS.min_minor_axis_m
    p = np.asarray(pts, float).reshape(-1, 2)
    if p.shape[0]:
        # the box ellipse passes through the box corners, so every point is inside
        assert np.all(level(fit, p) <= 1 + 1e-9)


def test_nan_and_inf_never_reach_a_fit():
    ang = np.linspace(-math.pi, math.pi, 8, endpoint=False)
    for bad in (math.nan, math.inf):
        r = np.full(8, 2.0)
        r[3] = bad
        with pytest.raises(LcnavInputError, match="finite"):
            Scan(0.0, np.zeros(3), ang, r, np.ones(8, bool), 4.0, 0.01)
    with pytest.raises(LcnavInputError, match="finite"):
        E.fit_ellipse([[0.0, 0.0], [math.nan, 1.0], [1, 1], [2, 0], [1, -1]])
    # no-return beams carry range_max, never NaN, and never become points
    scan, _ = make_scan((0, 0, 0), [(2, 0, 0.5, 0.3, 0)], dropout=[0, 1, 2])
    pts, var, beams = E.scan_points(scan, PARAMS)
    assert np.all(np.isfinite(pts)) and np.all(var > 0) and np.all(scan.hit[beams])


# -- clustering -------------------------------------------------------------------------------


def segments_match_truth(scan, who):
    segs = E.cluster_points(scan, PARAMS)
    assert np.array_equal(np.sort(np.concatenate(segs)), np.arange(who.shape[0]))
    return segs, [set(who[s].tolist()) for s in segs]


def test_clustering_one_object():
    scan, who = make_scan((0, 0, 0.3), [(2.0, 0.5, 0.8, 0.4, 0.2)])
    segs, owners = segments_match_truth(scan, who)
    assert len(segs) == 1 and owners == [{0}]


def test_clustering_two_objects():
    scan, who = make_scan((0, 0, 0), [(2.0, 0.0, 0.5, 0.3, 0.0), (1.5, 1.6, 0.4, 0.4, 0.0)])
    _segs, owners = segments_match_truth(scan, who)
    assert sorted(map(sorted, owners)) == [[0], [1]]


def test_clustering_two_objects_one_behind_the_other_at_their_edge():
    # the range jump between the near and the far object splits them even though the beams
    # are adjacent
    scan, who = make_scan((0, 0, 0), [(1.5, 0.0, 0.4, 0.4, 0.0), (3.2, 0.9, 0.6, 0.6, 0.0)])
    segs, owners = segments_match_truth(scan, who)
    assert all(len(o) == 1 for o in owners) and len(segs) == 2


def test_clustering_wraps_around_beam_zero():
    # beams start at -pi: an object straight behind the robot straddles beam 0 and beam N-1
    scan, who = make_scan((0, 0, 0), [(-2.0, 0.0, 0.4, 0.6, 0.0)])
    hits = np.flatnonzero(scan.hit)
    assert 0 in hits and N_BEAMS - 1 in hits
    segs, _owners = segments_match_truth(scan, who)
    assert len(segs) == 1
    seg = segs[0]
    # sweep order runs across the wrap: ..., K-1, 0, 1, ...
    k_last = who.shape[0] - 1
    pos = int(np.flatnonzero(seg == k_last)[0])
    assert seg[pos + 1] == 0


def test_clustering_missing_beams_split_unless_bridged():
    ell = [(1.2, 0.0, 0.5, 0.8, 0.0)]
    scan, _who = make_scan((0, 0, 0), ell)
    hits = np.flatnonzero(scan.hit)
    mid = hits[len(hits) // 2]
    one, _ = make_scan((0, 0, 0), ell, dropout=[mid])
    # default: a beam with no return saw free space, so it splits ...
    assert len(E.cluster_points(one, PARAMS)) == 2
    # ... unless single dropouts are bridged; a wide gap still splits then
    bridging = E.EstimatorParams(max_missing_beams=1)
    assert len(E.cluster_points(one, bridging)) == 1
    gap = [mid - 2, mid - 1, mid, mid + 1, mid + 2]  # 6 beam steps > lambda = 30 deg
    three, _ = make_scan((0, 0, 0), ell, dropout=gap)
    assert len(E.cluster_points(three, bridging)) == 2


# -- tracks -----------------------------------------------------------------------------------


def test_two_obstacles_close_together_stay_two_tracks():
    # a 0.5 m gap (less than the robot's diameter), first seen from 1.5 m where the
    # breakpoint threshold (0.39 m) resolves it; then driven past, the gates of the two
    # tracks must not swallow each other's points
    truth = [(2.0, 1.2, 0.5, 0.35, 0.0), (3.5, 1.2, 0.5, 0.35, 0.0)]
    rng = np.random.default_rng(4)
    scans = [make_scan((1.5 + 0.1 * i, 0, 0), truth, 0.1 * i, rng)[0] for i in range(40)]
    state, out = run(scans)
    for tracks in out:
        assert [t.id for t in tracks] == [0, 1]
    # each track's points belong to one obstacle only
    for tr in out[-1]:
        pts = E.track_points(state, tr.id)
        near = [np.mean(level(t, pts) < 1.3**2) for t in truth]
        assert max(near) == 1.0 and min(near) == 0.0


def test_one_obstacle_seen_in_two_segments_stays_one_track():
    truth = [(2.0, 0.0, 0.6, 1.2, 0.0)]
    scan, _ = make_scan((0, 0, 0), truth)
    hits = np.flatnonzero(scan.hit)
    mid = hits[len(hits) // 2]
    split, _ = make_scan((0, 0, 0), truth, 0.1, dropout=[mid - 2, mid - 1, mid, mid + 1, mid + 2])
    assert len(E.cluster_points(split, PARAMS)) == 2
    _state, out = run([scan, split, make_scan((0, 0, 0), truth, 0.2)[0]])
    assert [[t.id for t in tracks] for tracks in out] == [[0], [0], [0]]


def test_a_track_split_at_first_sight_is_merged_when_its_surface_is_seen_whole():
    truth = [(2.0, 0.0, 0.6, 1.2, 0.0)]
    scan, _ = make_scan((0, 0, 0), truth)
    hits = np.flatnonzero(scan.hit)
    mid = hits[len(hits) // 2]
    split, _ = make_scan((0, 0, 0), truth, 0.0, dropout=[mid - 2, mid - 1, mid, mid + 1, mid + 2])
    state, out = run([split, make_scan((0, 0, 0), truth, 0.1)[0]])
    assert len(out[0]) == 2
    assert [t.id for t in out[1]] == [0]  # the older id survives
    assert state.next_id == 2


def test_ids_are_stable_never_reused_and_tracks_expire():
    a = (2.0, 0.0, 0.5, 0.4, 0.0)
    b = (-2.0, 1.0, 0.4, 0.4, 0.0)
    rng = np.random.default_rng(5)
    scans = [make_scan((0, 0.02 * i, 0), [a, b], 0.1 * i, rng)[0] for i in range(20)]
    # b disappears for longer than the expiry, then reappears
    scans += [make_scan((0, 0.4, 0), [a], 2.0 + 0.5 * i, rng)[0] for i in range(13)]
    scans += [make_scan((0, 0.4, 0), [a, b], 8.6 + 0.1 * i, rng)[0] for i in range(5)]
    _state, out = run(scans)
    id_a = next(t.id for t in out[0] if t.ellipse[0] > 0)
    for tracks in out:
        assert id_a in [t.id for t in tracks]
    ids_b = [t.id for t in out[0] if t.ellipse[0] < 0]
    assert ids_b and ids_b[0] not in [t.id for t in out[-1]]  # expired ...
    new_b = [t.id for t in out[-1] if t.ellipse[0] < 0]
    assert new_b and new_b[0] > max(id_a, ids_b[0])  # ... and came back with a fresh id
    assert len(out[-1]) == 2


def enclosure_scale(est, truth) -> float:
    """Smallest factor by which `est` must be scaled about its centre to hold `truth`."""
    pts = ellipse_points(truth, np.linspace(0, 2 * math.pi, 720, endpoint=False))
    return float(np.sqrt(level(est, pts).max()))


def test_driving_past_the_estimate_grows_until_it_encloses_the_truth():
    truth = (3.0, 1.5, 1.0, 0.5, 0.3)
    rng = np.random.default_rng(6)
    # drive past below it, then turn and come back above it
    poses = [(0.1 * i, 0.0, 0.0) for i in range(60)]
    poses += [(6.0 - 0.1 * i, 3.0, math.pi) for i in range(60)]
    scans = [make_scan(p, [truth], 0.1 * i, rng)[0] for i, p in enumerate(poses)]
    _state, out = run(scans)
    assert all(len(tr) == 1 and tr[0].id == 0 for tr in out)
    first, after_pass, last = out[0][0], out[59][0], out[-1][0]
    assert enclosure_scale(first.ellipse, truth) > 1.5  # first glimpse: far from enclosing
    assert enclosure_scale(after_pass.ellipse, truth) < 1.05  # one side seen: nearly
    assert enclosure_scale(last.ellipse, truth) <= 1.0  # every side seen: encloses it
    assert last.ellipse[2] * last.ellipse[3] < 1.5 * truth[2] * truth[3]  # and not bloated
    for prev, cur in itertools.pairwise(out):  # bounded shrink
        assert np.all(cur[0].ellipse[2:4] >= prev[0].ellipse[2:4] - PARAMS.shrink_step_m - 1e-12)


@pytest.mark.parametrize("vel", [(0.0, 0.3), (0.25, 0.0), (0.0, -0.4)])
def test_moving_obstacle_velocity_is_recovered(vel):
    rng = np.random.default_rng(7)
    c0 = np.array([1.8, 0.0]) - 2.0 * np.array(vel)
    scans, centres = [], []
    for i in range(40):
        c = c0 + np.array(vel) * 0.1 * i
        scans.append(make_scan((0, 0, 0), [(*c, 0.6, 0.4, 0.5)], 0.1 * i, rng)[0])
        centres.append(c)
    _state, out = run(scans)
    assert all(len(tr) == 1 for tr in out)
    v = np.mean([tr[0].velocity_m_s for tr in out[30:]], axis=0)
    # the centre measured is that of the visible side, which shifts as the aspect changes:
    # 0.15 m/s is what 64 beams give on a 0.6 m obstacle
    assert np.hypot(*(v - vel)) < 0.15
    # carving removes the vacated points: the estimate follows, it does not smear
    last = out[-1][0]
    assert np.hypot(*(last.ellipse[:2] - centres[-1])) < 0.45
    assert last.ellipse[2] < 1.0


def test_static_obstacle_seen_while_driving_is_not_moving():
    truth = (3.0, 1.5, 1.0, 0.5, 0.3)
    rng = np.random.default_rng(8)
    scans = [make_scan((0.1 * i, 0.0, 0.0), [truth], 0.1 * i, rng)[0] for i in range(60)]
    state, out = run(scans)
    assert not np.any(state.moving)
    assert np.hypot(*out[-1][0].velocity_m_s) < 0.15


def test_same_inputs_give_bit_identical_outputs():
    truth = [(2.0, 1.0, 0.8, 0.4, 0.2), (-1.5, -1.0, 0.5, 0.5, 0.0)]

    def once():
        rng = np.random.default_rng(9)
        scans = [make_scan((0.05 * i, 0.0, 0.01 * i), truth, 0.1 * i, rng)[0] for i in range(30)]
        return run(scans)

    (s1, o1), (s2, o2) = once(), once()
    for a, b in zip(o1, o2, strict=True):
        for ta, tb in zip(a, b, strict=True):
            assert ta.id == tb.id and ta.n_points == tb.n_points
            assert ta.ellipse.tobytes() == tb.ellipse.tobytes()
            assert ta.covariance.tobytes() == tb.covariance.tobytes()
            assert ta.velocity_m_s.tobytes() == tb.velocity_m_s.tobytes()
    assert s1.pt_xy.tobytes() == s2.pt_xy.tobytes()


# The robot's first second of episode 677 of the estimated protocol (`lcnav bench
# --perception estimated`), turning in place in the corner between two obstacles: from the
# corner the scan sees one continuous surface from one to the other, and merging their
# tracks made a surrounding ellipse that held the robot, which then drove into one of them.
CORNER_POSES = [
    (1.002, 2.041, -0.945), (0.978, 2.071, -0.845), (0.951, 2.098, -0.745),
    (0.927, 2.118, -0.645), (0.905, 2.133, -0.545), (0.887, 2.142, -0.445),
    (0.873, 2.148, -0.345), (0.863, 2.151, -0.245), (0.856, 2.153, -0.145),
    (0.853, 2.153, -0.045), (0.855, 2.153, 0.055), (0.861, 2.154, 0.155),
    (0.871, 2.156, 0.255), (0.885, 2.16, 0.355), (0.901, 2.167, 0.455),
    (0.919, 2.177, 0.555), (0.937, 2.189, 0.655), (0.957, 2.206, 0.755),
    (0.977, 2.227, 0.855), (0.997, 2.253, 0.955), (1.016, 2.283, 1.055),
    (1.033, 2.316, 1.155), (1.047, 2.353, 1.255),
]  # fmt: skip
CORNER_ELLIPSES = [(2.532, 2.331, 1.289, 0.805, -1.064), (1.671, 0.943, 0.783, 0.310, 0.089)]


@pytest.mark.parametrize("seed", range(10))  # without the veto, seeds 0, 5 and 6 merged
def test_no_merge_makes_an_ellipse_that_holds_the_sensor(seed):
    rng = np.random.default_rng(seed)
    state = E.initial_state()
    for i, pose in enumerate(CORNER_POSES):
        scan, _ = make_scan(pose, CORNER_ELLIPSES, 0.05 * i, rng)
        state, tracks = E.estimator_step(state, scan, PARAMS)
        for tr in tracks:
            assert level(tr.ellipse, np.array([pose[:2]]))[0] > 1.0, (i, tr.id)
    assert len(tracks) == 2


def test_state_is_immutable_and_time_must_not_go_back():
    scan, _ = make_scan((0, 0, 0), [(2.0, 0.0, 0.5, 0.4, 0.0)], t=1.0)
    state, _ = E.estimator_step(E.initial_state(), scan, PARAMS)
    with pytest.raises(ValueError):
        state.x[0, 0] = 5.0
    earlier, _ = make_scan((0, 0, 0), [(2.0, 0.0, 0.5, 0.4, 0.0)], t=0.5)
    with pytest.raises(LcnavInputError, match="time order"):
        E.estimator_step(state, earlier, PARAMS)


def test_swapped_name_of_the_predicted_ellipse_is_no_innovation():
    x = np.array([[1.0, 2.0, 0.8, 0.5, 0.3, 0.0, 0.0]])
    P = np.eye(7)[None] * 0.01
    z = np.array([[1.0, 2.0, 0.5, 0.8, 0.3 + math.pi / 2]])  # same ellipse, other name
    xn, Pn = E._update(x, P, z, PARAMS)
    np.testing.assert_allclose(xn, x, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(Pn[0]) > 0)


def test_point_store_is_bounded():
    p = E.EstimatorParams(max_points_per_track=20, thin_cell_m=0.01)
    truth = [(2.0, 0.0, 0.8, 0.8, 0.0)]
    rng = np.random.default_rng(10)
    state = E.initial_state()
    for i in range(30):
        pose = (0.5 * math.cos(0.2 * i), 0.5 * math.sin(0.2 * i), 0.0)
        state, tracks = E.estimator_step(state, make_scan(pose, truth, 0.1 * i, rng)[0], p)
        assert all(t.n_points <= 20 for t in tracks)
    assert tracks[0].n_points >= 10


# -- navigator arrays -------------------------------------------------------------------------


def test_obstacles_from_tracks_keeps_order_and_pads_to_the_longest_list():
    # The one conversion to the navigator's arrays, as lcnav sim's estimated path calls it.
    def tr(i, x):
        return E.TrackEstimate(i, np.array([x, 0, 0.5, 0.3, 0]), np.eye(5), 5, 0.0,
                               np.array([0.1 * i, -0.2]))

    rows = [[tr(7, 5.0), tr(3, 1.0)], [], [tr(9, 3.0)]]
    obs = obstacles_from_tracks([[(t.id, t.ellipse, t.velocity_m_s) for t in r] for r in rows])
    assert obs.ids.tolist() == [[7, 3], [-1, -1], [9, -1]]
    assert obs.valid.tolist() == [[True, True], [False, False], [True, False]]
    np.testing.assert_array_equal(obs.ellipses[0, 1], [1.0, 0, 0.5, 0.3, 0])
    np.testing.assert_array_equal(obs.velocity[2, 0], [0.9, -0.2])
    # padding is finite with A >= B > 0, and still velocity zero
    assert np.all(obs.ellipses[1] == 1.0) and np.all(obs.velocity[~obs.valid] == 0.0)
    empty = obstacles_from_tracks([[]])
    assert empty.ellipses.shape == (1, 1, 5) and not empty.valid.any()


def test_params_are_validated():
    with pytest.raises(LcnavInputError, match="breakpoint_lambda_rad"):
        E.EstimatorParams(breakpoint_lambda_rad=2.0)
    with pytest.raises(LcnavInputError, match="max_points_per_track"):
        E.EstimatorParams(max_points_per_track=3)
    with pytest.raises(LcnavInputError, match="gate_margin_m"):
        E.EstimatorParams(gate_margin_m=-1.0)
    with pytest.raises(LcnavInputError, match="finite"):
        E.EstimatorParams(shrink_step_m=math.nan)


# -- invariants -------------------------------------------------------------------------------

ellipse_st = st.tuples(
    st.floats(-3.5, 3.5),
    st.floats(-3.5, 3.5),
    st.floats(0.1, 1.5),
    st.floats(0.05, 1.0),
    st.floats(-math.pi, math.pi),
).map(lambda e: (e[0], e[1], max(e[2], e[3]), min(e[2], e[3]), e[4]))


@settings(max_examples=40, deadline=None)
@given(
    obstacles=st.lists(ellipse_st, min_size=0, max_size=4),
    seed=st.integers(0, 2**31),
    motion=st.tuples(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(-0.3, 0.3)),
    dropout=st.floats(0.0, 0.3),
)
def test_invariants_on_random_scenes(obstacles, seed, motion, dropout):
    rng = np.random.default_rng(seed)
    state = E.initial_state()
    seen_ids: set[int] = set()
    for i in range(4):
        pose = (motion[0] * i, motion[1] * i, motion[2] * i)
        drop = np.flatnonzero(rng.random(N_BEAMS) < dropout)
        scan, _ = make_scan(pose, obstacles, 0.1 * i, rng, dropout=drop)
        state, tracks = E.estimator_step(state, scan, PARAMS)
        ids = [t.id for t in tracks]
        assert ids == sorted(set(ids)) and all(0 <= j < state.next_id for j in ids)
        for t in tracks:
            assert np.all(np.isfinite(t.ellipse)) and np.all(np.isfinite(t.covariance))
            assert np.all(np.isfinite(t.velocity_m_s))
            assert t.ellipse[2] >= t.ellipse[3] > 0
            assert -math.pi / 2 <= t.ellipse[4] < math.pi / 2
            assert np.all(np.linalg.eigvalsh(t.covariance) > 0)
            pts = E.track_points(state, t.id)
            assert pts.shape[0] == t.n_points
            if t.last_seen_s == scan.t_s:  # surrounding: every point of the track is inside
                assert np.all(level(t.ellipse, pts) <= 1 + 1e-9)
        seen_ids |= set(ids)
    assert len(seen_ids) <= state.next_id


@settings(max_examples=60, deadline=None)
@given(pts=st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=0, max_size=30))
def test_fit_of_any_finite_points_is_a_finite_ellipse(pts):
    fit, _ = E.fit_ellipse(pts)
    assert np.all(np.isfinite(fit)) and fit[2] >= fit[3] >= PARAMS.min_minor_axis_m
    p = np.asarray(pts, float).reshape(-1, 2)
    surrounded = E.surround_ellipses(fit[None], p[None], np.ones((1, p.shape[0]), bool), 0.0)
    if p.shape[0]:
        assert np.all(level(surrounded[0], p) <= 1 + 1e-9)
