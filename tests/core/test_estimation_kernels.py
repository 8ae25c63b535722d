"""Tests of the estimator's compiled kernels against second implementations written here in
plain numpy: LAPACK (numpy.linalg) for the small linear algebra, the textbook Kalman
equations for the filter, a dictionary for the point thinning."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lcnav_core import estimation as E  # noqa: N812 (short names for the modules under test)
from lcnav_core import estimation_kernels as K  # noqa: N812
from lcnav_core.scan import Scan

PARAMS = E.EstimatorParams()
seeds = st.integers(0, 2**32 - 1)


def hf_like_matrix(rng: np.random.Generator) -> np.ndarray:
    """C1^-1 X with X symmetric positive definite: the kind of matrix Halir-Flusser's
    reduced eigenproblem gives (real eigenvalues, not symmetric)."""
    g = rng.normal(size=(3, 3))
    x = g @ g.T + 1e-3 * np.eye(3)
    c1_inv = np.array([[0.0, 0.0, 0.5], [0.0, -1.0, 0.0], [0.5, 0.0, 0.0]])
    return c1_inv @ x


@settings(max_examples=200, deadline=None)
@given(seeds)
def test_eig3_matches_lapack_on_halir_flusser_matrices(seed):
    m = hf_like_matrix(np.random.default_rng(seed))
    vals, vecs, real = np.empty(3), np.zeros((3, 3)), np.empty(3, bool)
    K._eig3(m, vals, vecs, real)
    ref = np.linalg.eigvals(m)
    assert np.all(np.abs(ref.imag) < 1e-9 * np.abs(ref).max())
    scale = np.abs(m).max()
    found = np.sort(vals[real])
    assert found.shape == (3,)
    np.testing.assert_allclose(found, np.sort(ref.real), atol=1e-9 * scale)
    for k in range(3):  # each column is an eigenvector of its value
        v = vecs[:, k]
        assert np.linalg.norm(m @ v - vals[k] * v) <= 1e-8 * scale * np.linalg.norm(v)


def test_eig3_complex_pair_is_flagged_and_the_real_root_found():
    c, s = math.cos(0.7), math.sin(0.7)
    m = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 2.0]])  # a rotation (complex pair) + 2
    vals, vecs, real = np.empty(3), np.zeros((3, 3)), np.empty(3, bool)
    K._eig3(m, vals, vecs, real)
    assert real.sum() == 1
    assert vals[real][0] == pytest.approx(2.0, abs=1e-12)
    v = vecs[:, np.flatnonzero(real)[0]]
    np.testing.assert_allclose(np.abs(v) / np.linalg.norm(v), [0, 0, 1], atol=1e-12)


def test_eig3_of_zero_or_nan_finds_nothing():
    for m in (np.zeros((3, 3)), np.full((3, 3), np.nan)):
        vals, vecs, real = np.empty(3), np.zeros((3, 3)), np.empty(3, bool)
        K._eig3(m, vals, vecs, real)
        assert not real.any()


@settings(max_examples=100, deadline=None)
@given(seeds, st.sampled_from([3, 5, 7]))
def test_solve_matches_lapack(seed, n):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, n)) + n * np.eye(n)
    b = rng.normal(size=(n, 4))
    a2, x = a.copy(), b.copy()
    assert K._solve_in_place(a2, x)
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-10, atol=1e-12)


def test_solve_refuses_a_singular_matrix():
    a = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]])
    assert not K._solve_in_place(a, np.ones((3, 1)))


@settings(max_examples=200, deadline=None)
@given(seeds)
def test_eigh2_matches_lapack(seed):
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(2, 2)) * rng.uniform(1e-3, 10.0, size=2)
    a = g @ g.T
    small, big, c, s = K._eigh2(a[0, 0], a[0, 1], a[1, 1])
    ref = np.linalg.eigvalsh(a)
    np.testing.assert_allclose([small, big], ref, rtol=1e-9, atol=1e-15 * ref[1])
    np.testing.assert_allclose(a @ [c, s], big * np.array([c, s]), atol=1e-12 * big)


def reference_kf_update(x, P, z, rvar):
    """The textbook Kalman update with H = [I5 0], innovation y = z - H x (Omega wrapped)."""
    H = np.hstack([np.eye(5), np.zeros((5, 2))])
    R = np.diag(rvar)
    y = z - H @ x
    y[4] = (y[4] + math.pi / 2) % math.pi - math.pi / 2
    S = H @ P @ H.T + R
    gain = P @ H.T @ np.linalg.inv(S)
    return x + gain @ y, (np.eye(7) - gain @ H) @ P


@settings(max_examples=100, deadline=None)
@given(seeds)
def test_kf_update_is_the_textbook_kalman_update(seed):
    rng = np.random.default_rng(seed)
    x = np.array([1.0, -2.0, 0.9, 0.4, 0.2, 0.1, -0.1])
    g = rng.normal(size=(7, 7)) * 0.05
    P = g @ g.T + 1e-3 * np.eye(7)
    # a measurement close to the prediction in its given name (A clearly above B)
    z = x[:5] + rng.normal(size=5) * np.array([0.02, 0.02, 0.01, 0.01, 0.02])
    xn, Pn = E._update(x[None], P[None], z[None], PARAMS)
    ecc = max(1 - z[3] / z[2], 0.05)
    rvar = np.array([PARAMS.meas_center_sigma_m**2] * 2 + [PARAMS.meas_axis_sigma_m**2] * 2
                    + [(PARAMS.meas_omega_sigma_rad / ecc) ** 2])
    x_ref, P_ref = reference_kf_update(x, P, z, rvar)
    np.testing.assert_allclose(xn[0], x_ref, atol=1e-12)
    # Joseph form and the short form agree for the optimal gain
    np.testing.assert_allclose(Pn[0], P_ref, atol=1e-12)
    np.testing.assert_array_equal(Pn[0], Pn[0].T)


def test_predict_is_f_p_ft_plus_q():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 7))
    g = rng.normal(size=(4, 7, 7))
    P = g @ np.swapaxes(g, 1, 2)
    dt = 0.1
    xn, Pn = E._predict(x, P, dt, PARAMS)
    F = np.eye(7)
    F[0, 5] = F[1, 6] = dt
    qa = PARAMS.proc_accel_m2_s3
    Q = np.zeros((7, 7))
    Q[0, 0] = Q[1, 1] = PARAMS.proc_center_m2_s * dt + qa * dt**3 / 3
    Q[0, 5] = Q[5, 0] = Q[1, 6] = Q[6, 1] = qa * dt**2 / 2
    Q[5, 5] = Q[6, 6] = qa * dt
    Q[2, 2] = Q[3, 3] = PARAMS.proc_axis_m2_s * dt
    Q[4, 4] = PARAMS.proc_omega_rad2_s * dt
    np.testing.assert_allclose(xn, x @ F.T, atol=1e-14)
    np.testing.assert_allclose(Pn, F @ P @ F.T + Q, atol=1e-13)
    x0, P0 = E._predict(x, P, 0.0, PARAMS)
    np.testing.assert_array_equal(x0, x)
    np.testing.assert_array_equal(P0, P)


def reference_thin(rows, xy, cell, cap):
    """Newest point per (row, cell), then the newest `cap` per row, grouped by row in age
    order; cells of rows still over the cap doubled."""
    newest = {}
    for i, (r, (px, py)) in enumerate(zip(rows.tolist(), xy.tolist(), strict=True)):
        newest[(r, math.floor(px / cell[r]), math.floor(py / cell[r]))] = i
    kept = sorted(newest.values(), key=lambda i: (rows[i], i))
    by_row = {}
    for i in kept:
        by_row.setdefault(int(rows[i]), []).append(i)
    out_cell = cell.copy()
    keep = []
    for r in sorted(by_row):
        if len(by_row[r]) > cap:
            out_cell[r] *= 2
        keep += by_row[r][-cap:]
    return np.array(keep, np.int64), out_cell


@settings(max_examples=100, deadline=None)
@given(seeds, st.integers(1, 6), st.integers(0, 300), st.integers(5, 40))
def test_thin_matches_a_dictionary(seed, n_rows, n, cap):
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, n_rows, n).astype(np.int64)
    xy = rng.uniform(-3, 3, (n, 2))
    cell = rng.uniform(0.05, 0.5, n_rows)
    keep, kept_rows, new_cell = E._thin(rows, xy, cell, cap)
    ref_keep, ref_cell = reference_thin(rows, xy, cell, cap)
    np.testing.assert_array_equal(keep, ref_keep)
    np.testing.assert_array_equal(kept_rows, rows[ref_keep])
    np.testing.assert_array_equal(new_cell, ref_cell)


def test_kernels_refuse_arrays_of_the_wrong_type_instead_of_recompiling():
    with pytest.raises(TypeError):
        K.thin(np.zeros(3, np.int32), np.zeros((3, 2)), np.ones(1), 5)
    assert len(K.thin.signatures) == 1


def test_a_hand_built_scan_of_other_dtypes_gives_the_same_step():
    ang32 = np.linspace(-math.pi, math.pi, 64, endpoint=False).astype(np.float32)
    ranges32 = np.where(np.abs(ang32) < 0.4, 2.0, 4.0).astype(np.float32)
    hit = ranges32 < 4.0
    f64 = Scan(0.0, np.zeros(3), ang32.astype(np.float64), ranges32.astype(np.float64), hit,
               4.0, 0.01)
    # integer pose, float32 beams, a strided mask: what a caller may well hand in
    mixed = Scan(0.0, np.zeros(3, np.int64), ang32, ranges32, np.repeat(hit, 2)[::2], 4.0, 0.01)
    a = E.estimator_step(E.initial_state(), f64, PARAMS)[1]
    b = E.estimator_step(E.initial_state(), mixed, PARAMS)[1]
    assert len(a) == len(b) == 1
    np.testing.assert_array_equal(a[0].ellipse, b[0].ellipse)


def wrap_pi(a):
    return a - 2 * math.pi * np.floor((a + math.pi) / (2 * math.pi))


def reference_carved(scan, pts, margin):
    """The carving rule with numpy's searchsorted and median (see `carved_points`)."""
    ang, n = scan.angles_rad, scan.angles_rad.shape[0]
    dx, dy = pts[:, 0] - scan.pose[0], pts[:, 1] - scan.pose[1]
    reach = np.hypot(dx, dy) + margin
    bearing = wrap_pi(np.arctan2(dy, dx) - scan.pose[2])
    order = np.argsort(ang, kind="stable")
    step = np.median(np.diff(ang[order]))
    j = np.searchsorted(ang[order], bearing)
    lo, hi = order[(j - 1) % n], order[j % n]
    span = np.abs(wrap_pi(ang[hi] - ang[lo]))
    r = scan.ranges_m
    return (span <= 1.5 * step) & (reach < scan.range_max_m) & (r[lo] > reach) & (r[hi] > reach)


@settings(max_examples=200, deadline=None)
@given(seeds, st.integers(2, 40), st.booleans(), st.booleans())
def test_carving_matches_the_rule_for_any_beam_layout(seed, n, uniform, shuffled):
    rng = np.random.default_rng(seed)
    if uniform:  # a full circle or a partial field of view, evenly spaced
        ang = np.linspace(-rng.uniform(0.5, math.pi), rng.uniform(0.5, math.pi), n,
                          endpoint=False)
    else:
        ang = np.sort(rng.uniform(-math.pi, math.pi, n))
    if shuffled:
        ang = rng.permutation(ang)
    ranges = rng.uniform(0.2, 4.0, n)
    scan = Scan(0.0, rng.uniform(-1, 1, 3), ang, ranges, ranges < 3.5, 4.0, 0.01)
    pts = rng.uniform(-4, 4, (50, 2))
    np.testing.assert_array_equal(E.carved_points(scan, pts, PARAMS),
                                  reference_carved(scan, pts, PARAMS.carve_margin_m))
