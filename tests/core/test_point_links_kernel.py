"""The compiled links round tracks' points (`estimation_kernels.point_links`, behind
`chains.point_links`, and `wall_candidates`, behind `estimation.chained_estimates`) against
the numpy formulation they replace: the same arrays bit for bit (issue 15: estimated
episodes cheaper with identical results), and the simulator's tuples (`chained_tracks`)
against `chained_estimates`."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lcnav_core import chains
from lcnav_core import estimation as E  # noqa: N812 (short name for the module under test)
from lcnav_core.perception import obstacles_from_tracks
from tests.core.test_estimation_walls import along_the_walls, drive


def numpy_point_links(pts, own, cell_m, half_width_min_m, straight_m=0.1, thin_m=0.05):
    """`chains.point_links` as numpy wrote it before it was compiled (the reference)."""
    pts = np.asarray(pts, dtype=np.float64)
    own = np.asarray(own, dtype=np.int64)
    cells = np.floor(pts / cell_m).astype(np.int64)
    order = np.lexsort((cells[:, 1], cells[:, 0], own))
    cells, pts, own = cells[order], pts[order], own[order]
    new = np.ones(len(pts), dtype=bool)
    new[1:] = np.any(cells[1:] != cells[:-1], axis=1) | (own[1:] != own[:-1])
    start = np.flatnonzero(new)
    group = np.cumsum(new) - 1
    count = np.diff(np.append(start, len(pts))).astype(np.float64)
    mean = np.stack([np.bincount(group, pts[:, k]) for k in (0, 1)], axis=-1) / count[:, None]
    rel = pts - mean[group]
    sxx = np.bincount(group, rel[:, 0] ** 2)
    syy = np.bincount(group, rel[:, 1] ** 2)
    sxy = np.bincount(group, rel[:, 0] * rel[:, 1])
    omega = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    c, s = np.cos(omega)[group], np.sin(omega)[group]
    u, v = c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]
    u_lo, u_hi = np.minimum.reduceat(u, start), np.maximum.reduceat(u, start)
    v_lo, v_hi = np.minimum.reduceat(v, start), np.maximum.reduceat(v, start)
    half_l = np.maximum(0.5 * (u_hi - u_lo), half_width_min_m)
    half_w = np.maximum(0.5 * (v_hi - v_lo), half_width_min_m)
    uc, vc = 0.5 * (u_lo + u_hi), 0.5 * (v_lo + v_hi)
    cw, sw = np.cos(omega), np.sin(omega)
    centre = mean + np.stack([cw * uc - sw * vc, sw * uc + cw * vc], axis=-1)
    la = 1.1 * half_l
    lb = half_w / math.sqrt(1.0 - 1.0 / 1.1**2)
    links = np.stack([centre[:, 0], centre[:, 1], np.maximum(la, lb), np.minimum(la, lb),
                      np.where(la >= lb, omega, omega + 0.5 * math.pi)], axis=-1)
    owner = own[start]
    thickness = 0.5 * (v_hi - v_lo)
    size = int(own.max()) + 1 if len(own) else 0
    counted = count >= 3
    thin = (np.bincount(owner, counted & (thickness <= thin_m), size)
            / np.maximum(np.bincount(owner, counted, size), 1.0))
    bent = (thickness > straight_m) & (count >= 3)
    if cell_m < 0.5 or not np.any(bent):
        return links, owner, thin
    take = bent[group]
    sub, sub_owner, _ = numpy_point_links(pts[take], own[take], 0.5 * cell_m, half_width_min_m,
                                          straight_m, thin_m)
    links = np.concatenate([links[~bent], sub])
    owner = np.concatenate([owner[~bent], sub_owner])
    order = np.argsort(owner, kind="stable")
    return links[order], owner[order], thin


def shape_points(rng, kind, n):
    """Points as the estimator stores them: a wall's face, an L (two faces merged over a
    corner: bent cells, cut twice), an arc, or scattered points (some on cell edges)."""
    if kind == 0:
        t, th = rng.uniform(0.0, rng.uniform(0.1, 12.0), n), rng.uniform(-math.pi, math.pi)
        p = np.stack([t * math.cos(th), t * math.sin(th)], -1) + rng.normal(0.0, 0.01, (n, 2))
    elif kind == 1:
        t, arm = rng.uniform(0.0, 6.0, n), rng.random(n) < 0.5
        p = np.where(arm[:, None], np.stack([t, 0 * t], -1), np.stack([0 * t, t], -1))
        p = p + rng.normal(0.0, 0.01, (n, 2))
    elif kind == 2:
        a, r = rng.uniform(0.0, 3.0, n), rng.uniform(0.2, 1.5)
        p = np.stack([r * np.cos(a), r * np.sin(a)], -1)
    else:
        p = np.round(rng.uniform(-3.0, 3.0, (n, 2)) * 4.0) / 4.0
    return p + rng.uniform(-20.0, 20.0, 2)


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), cell_m=st.sampled_from([1.0, 0.5, 2.0, 0.3]),
       shuffle=st.booleans())
def test_compiled_point_links_are_the_numpy_ones_bit_for_bit(seed, cell_m, shuffle):
    rng = np.random.default_rng(seed)
    owners = rng.choice(12, size=int(rng.integers(1, 5)), replace=False)
    parts = [shape_points(rng, int(rng.integers(0, 4)), int(rng.integers(1, 300)))
             for _ in owners]
    pts = np.concatenate(parts)
    own = np.concatenate([np.full(len(p), o) for p, o in zip(parts, owners, strict=True)])
    if shuffle:  # the input order decides the order of the sums inside a cell
        perm = rng.permutation(len(pts))
        pts, own = pts[perm], own[perm]
    got = chains.point_links(pts, own, cell_m, 0.05)
    want = numpy_point_links(pts, own, cell_m, 0.05)
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype and g.shape == w.shape
        assert g.tobytes() == w.tobytes()


def test_point_links_of_nothing_and_bad_owners():
    links, owner, thin = chains.point_links(np.zeros((0, 2)), np.zeros(0, np.int64), 1.0, 0.05)
    assert links.shape == (0, 5) and owner.shape == (0,) and thin.shape == (0,)
    for bad in (np.array([-1, 0]), np.array([0])):
        try:
            chains.point_links(np.zeros((2, 2)), bad, 1.0, 0.05)
        except ValueError as e:
            assert "owners" in str(e)
        else:
            raise AssertionError(f"owners {bad} accepted")


def test_chained_tracks_are_chained_estimates_as_tuples():
    # A robot along an arena's corner: its walls become tens of links. The simulator's
    # tuples carry the same ids, ellipses and velocities in the same order as the
    # TrackEstimates the estimator service publishes, and give the navigator the same arrays.
    _, outs = drive(along_the_walls()[::3], np.random.default_rng(4))
    n_links = 0
    for state, out in outs[::4]:
        est = E.chained_estimates(state, out, E.CHAIN_CELL_M)
        tup = E.chained_tracks(state, out, E.CHAIN_CELL_M)
        assert [i for i, _, _ in tup] == [tr.id for tr in est]
        for (_, ell, vel), tr in zip(tup, est, strict=True):
            assert ell.tobytes() == tr.ellipse.tobytes()
            assert vel.tobytes() == tr.velocity_m_s.tobytes()
        n_links += sum(1 for tr in est if tr.id >= chains.LINK_ID_BASE)
        a = obstacles_from_tracks([tup, []])
        b = obstacles_from_tracks([[(tr.id, tr.ellipse.tolist(), list(tr.velocity_m_s))
                                    for tr in est], []])
        for field in ("ellipses", "valid", "ids", "velocity"):
            assert getattr(a, field).tobytes() == getattr(b, field).tobytes()
    assert n_links >= 20  # the walls were chained
    assert E.chained_tracks(outs[-1][0], outs[-1][1], 0.0) == [
        (tr.id, tr.ellipse, tr.velocity_m_s) for tr in outs[-1][1]]


def test_obstacles_from_tracks_pads_and_fills_rows():
    obs = obstacles_from_tracks([[(3, [1.0, 2.0, 0.5, 0.25, 0.1], [0.2, -0.1])], []])
    assert obs.ids.tolist() == [[3], [-1]] and obs.valid.tolist() == [[True], [False]]
    assert obs.ellipses.tolist() == [[[1.0, 2.0, 0.5, 0.25, 0.1]], [[1.0] * 5]]
    assert obs.velocity.tolist() == [[[0.2, -0.1]], [[0.0, 0.0]]]
