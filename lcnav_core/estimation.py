"""Ellipse estimation (SPEC §2): range scans -> tracked "surrounding ellipses" of obstacles.

Pipeline of one `estimator_step` (all in the WORLD frame, SI units):

1. predict every track's filter to the scan time (constant-velocity centre), shift the stored
   points of moving tracks by their velocity and age their old points out; drop tracks unseen
   for longer than `expiry_s` (`long_expiry_s` for a long track);
2. turn the scan's hits into world points with a range-dependent variance (`scan_points`);
3. split them into segments with the adaptive breakpoint rule, 360-degree wrap handled
   (`cluster_points`);
4. associate segments to tracks by gating against each track's ellipse inflated by a margin;
   a segment touching two tracks is split between them point by point, and merges them only
   when its points bridge them without a jump;
5. accumulate the points per track (grid thinning, newest point per cell, bounded count);
6. fit an ellipse to each updated track's points (Halir-Flusser weighted least squares, or the
   principal-axis box fallback, `fit_ellipses`), enlarge it to surround every point
   (`surround_ellipses`), and keep its axes from shrinking by more than `shrink_step_m`;
7. filter it (a Kalman filter on (h, k, A, B, Omega, vx, vy) whose measurement is the
   surrounding ellipse; Omega innovations are wrapped modulo pi and the axis-swapped
   representation of the measurement is used when it is closer), then project the posterior
   back onto "surrounds all points, shrinks at most one step" (estimate projection, the
   "heuristic" the sources mention).

Everything is a pure function of (state, scan, params): no clock, no RNG, no I/O; same inputs
give bit-identical outputs (no set or dict iteration order is involved).

Ellipse arrays are `(h, k, A, B, Omega)` with A >= B > 0 and Omega in [-pi/2, pi/2) (modulo
pi, see ARCHITECTURE.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lcnav_core import estimation_kernels as kernels
from lcnav_core.errors import LcnavInputError
from lcnav_core.scan import Scan

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_HALF_PI = 0.5 * math.pi
#: Filter state per track: h, k, A, B, Omega, vx, vy.
N_STATE = 7


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EstimatorParams:
    """Parameters of the ellipse estimator (SPEC §2). Defaults suit the default sensor
    (64 beams over 360 deg, 4 m range, sigma 0.01 m) and a robot of radius 0.3 m.

    Points
        angular_sigma_rad: beam pointing standard deviation (rad). A point at range r gets the
            isotropic variance `sigma_m^2 + (r * angular_sigma_rad)^2` (m^2): it grows with
            range, and its inverse weights the fit.
    Clustering (adaptive breakpoint, Borges & Aldon)
        breakpoint_lambda_rad: smallest beam/surface incidence angle still taken as one
            surface (rad). Two consecutive hits at beam separation dphi split when their gap
            exceeds `r sin(dphi)/sin(lambda - dphi) + breakpoint_sigma_mult * sigma_m`, and
            always when dphi >= lambda (so missing beams split once their span reaches lambda).
            30 deg: with only 64 beams a smaller lambda would put two obstacles up to ~1.3 m
            apart (at 2 m range) into one segment; over-splitting is repaired by association,
            under-splitting is not.
        breakpoint_sigma_mult: multiplier of the range noise sigma in that threshold (-).
        max_missing_beams: hits separated by more beams with no return than this always
            split (-). 0: a beam that saw nothing saw free space between two obstacles;
            1 bridges single dropouts of a sensor that drops beams, at the price of merging
            obstacles a single beam passes between.
    Association
        gate_margin_m: a track's gate is its ellipse with both axes grown by this (m) ...
        gate_sigma_mult: ... plus this many standard deviations of its centre estimate (-),
        gate_sigma_max_m: ... that standard deviation capped at this (m). An unseen track's
            centre variance grows without bound under the constant-velocity prediction (about
            3 m of 3-sigma after 3 s unseen with the defaults); uncapped, its gate swallowed
            the next obstacle the robot met, whose points then merged into one giant ellipse
            that held the robot inside its ellipse of influence (the main cause of collisions
            under `estimated` perception, see benchmarks/bench_perception.py).
        gate_min_fraction: a segment matches a track when at least this fraction of its points
            (and at least one) lie inside the track's gate (-).
        bridge_gap_ratio: a segment split between two matched tracks merges them only when
            the gap where its assignment changes is at most this times the neighbouring point
            spacings, i.e. the points continue smoothly from one track to the other (-).
    Point store
        thin_cell_m: grid cell (m) for thinning a track's points: one point (the newest) per
            cell. The cell of a track doubles whenever its points exceed the cap, so the kept
            points stay spread over the whole seen boundary.
        max_points_per_track: hard cap on a track's stored points (-); beyond it (after the
            coarsening) the oldest go.
        thin_cell_max_m: ... but the cell grows no coarser than this (m), and a track at it
            keeps up to `max_points_long_track` points (-; at least `max_points_per_track`)
            instead. A wall's track (a barrier and the arena's sides merged into one track
            over their corners, 40 m or more of faces) otherwise coarsened to 0.8 m cells
            and dropped its oldest faces: its links
            (`chained_estimates`) were then a point or two each, with gaps between them
            that the plan over walls took for openings (a robot stopped for good in a
            corner it took for a way through). 0.2 m keeps a face's links contiguous and
            the gaps between links under a robot's diameter.
        carve_margin_m: free-space carving (m): a stored point is dropped when the beams on
            both sides of it reach more than this beyond it (`carved_points`). That is the
            evidence that removes a moving obstacle's old points; the margin covers noise
            and surfaces seen at a grazing angle.
    Fit
        min_minor_axis_m: smallest semi-axis of any fit (m); the wall fallback's thickness.
        collinear_thickness_m: points whose standard deviation across their principal axis
            is below this (m) are a wall: principal-axis box fallback instead of a conic.
        collinear_ratio: ... likewise when that deviation is below this fraction of the one
            along the principal axis (-).
        fit_max_extent_ratio: a conic fit whose major semi-axis or centre offset exceeds this
            times the points' radius about their centroid is rejected as extrapolation from
            too little curvature, and the box is used (-).
    Surrounding
        surround_margin_m: added to both axes after the enlargement that puts every point
            inside (m); covers the points' own noise (about 2 sigma).
        shrink_step_m: an axis never shrinks by more than this per update (m).
    Filter (units of the process noises are per second of elapsed time)
        meas_center_sigma_m, meas_axis_sigma_m, meas_omega_sigma_rad: measurement noise of
            the surrounding ellipse (m, m, rad). The Omega one is divided by
            max(1 - B/A, 0.05): the tilt of a near circle is not observed.
        meas_growth_gain: while the surrounding ellipse grows by g (sum of the axes' growth
            this update, m), its centre measurement gets the extra variance (gain g)^2: more
            of a static obstacle coming into view moves its centre, which is not velocity (-).
        proc_center_m2_s: random-walk intensity of the centre (m^2/s).
        proc_accel_m2_s3: white-acceleration intensity of the centre velocity (m^2/s^3).
        proc_axis_m2_s: random-walk intensity of the axes (m^2/s).
        proc_omega_rad2_s: random-walk intensity of Omega (rad^2/s).
        init_velocity_sigma_m_s: prior standard deviation of a new track's velocity (m/s).
    Lifecycle and motion
        expiry_s: a track unseen for longer than this is dropped (s); its id is never reused.
        long_expiry_s: ... except a track longer than `moving_axis_max_m` (major semi-axis),
            kept this long (s): such a track is never moving (below), and a wall does not go
            away when the robot looks elsewhere. Forgotten after 5 s, the walls behind the
            robot were free space again to the plan over walls, which then led the robot
            back to look at them (on `walls`, a robot went round its half of the arena twice
            and timed out in front of a corridor it had already seen).
        moving_speed_min_m_s: a track is "moving" when its speed exceeds this (m/s) ...
        moving_chi2: ... and v^T P_v^-1 v exceeds this (chi-square, 2 dof; 9.21 = 99 %) ...
        moving_confirm_s: ... without a break for at least this long (s): a static obstacle
            coming into view drifts for a moment, a moving one keeps going.
        moving_axis_max_m: a track whose major semi-axis exceeds this (m) is static: the
            centre of a long shape seen in part moves as more of it comes into view, and
            along its axis its motion is not observed at all (a wall's track whose fit jumps
            over a corner read up to 7 m/s and became a mover). 3 m (a 6 m long ellipse) is
            above every mover's track seen: the `movers` family's circles of at most 0.6 m
            are smeared along their way into tracks of up to 2.1 m semi-axis (with 1.5 m
            here, such a crosser's velocity was reported as 0 and it struck the robot).
        moving_point_max_age_s: a moving track keeps only points younger than this (s); its
            points are shifted by its velocity every step, so old ones do not smear the fit.
    """

    angular_sigma_rad: float = 0.003
    breakpoint_lambda_rad: float = math.radians(30.0)
    breakpoint_sigma_mult: float = 3.0
    max_missing_beams: int = 0
    gate_margin_m: float = 0.2
    gate_sigma_mult: float = 3.0
    gate_sigma_max_m: float = 0.2
    gate_min_fraction: float = 0.3
    bridge_gap_ratio: float = 1.5
    thin_cell_m: float = 0.05
    carve_margin_m: float = 0.15
    max_points_per_track: int = 160
    thin_cell_max_m: float = 0.2
    max_points_long_track: int = 1500
    min_minor_axis_m: float = 0.05
    collinear_thickness_m: float = 0.02
    collinear_ratio: float = 0.05
    fit_max_extent_ratio: float = 3.0
    surround_margin_m: float = 0.02
    shrink_step_m: float = 0.02
    meas_center_sigma_m: float = 0.05
    meas_axis_sigma_m: float = 0.05
    meas_omega_sigma_rad: float = 0.1
    meas_growth_gain: float = 1.0
    proc_center_m2_s: float = 1e-3
    proc_accel_m2_s3: float = 0.1
    proc_axis_m2_s: float = 1e-3
    proc_omega_rad2_s: float = 1e-2
    init_velocity_sigma_m_s: float = 0.5
    expiry_s: float = 5.0
    long_expiry_s: float = 60.0
    moving_speed_min_m_s: float = 0.15
    moving_chi2: float = 9.21
    moving_point_max_age_s: float = 1.0
    moving_confirm_s: float = 1.0
    moving_axis_max_m: float = 3.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise LcnavInputError(f"estimator.{f.name}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise LcnavInputError(f"estimator.{f.name}: must be finite, got {value!r}")
        positive = (
            "breakpoint_lambda_rad",
            "thin_cell_m",
            "thin_cell_max_m",
            "min_minor_axis_m",
            "fit_max_extent_ratio",
            "meas_center_sigma_m",
            "meas_axis_sigma_m",
            "meas_omega_sigma_rad",
            "init_velocity_sigma_m_s",
            "expiry_s",
            "long_expiry_s",
            "moving_point_max_age_s",
            "bridge_gap_ratio",
        )
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise LcnavInputError(f"estimator.{name}: must be > 0, got {getattr(self, name)}")
        non_negative = (
            "angular_sigma_rad",
            "breakpoint_sigma_mult",
            "gate_margin_m",
            "gate_sigma_mult",
            "gate_sigma_max_m",
            "collinear_thickness_m",
            "carve_margin_m",
            "collinear_ratio",
            "surround_margin_m",
            "shrink_step_m",
            "proc_center_m2_s",
            "meas_growth_gain",
            "proc_accel_m2_s3",
            "proc_axis_m2_s",
            "proc_omega_rad2_s",
            "moving_speed_min_m_s",
            "moving_chi2",
            "moving_confirm_s",
            "moving_axis_max_m",
        )
        for name in non_negative:
            if getattr(self, name) < 0.0:
                raise LcnavInputError(f"estimator.{name}: must be >= 0, got {getattr(self, name)}")
        if not self.breakpoint_lambda_rad < _HALF_PI:
            raise LcnavInputError(
                f"estimator.breakpoint_lambda_rad: must be below pi/2 (a grazing angle), got "
                f"{self.breakpoint_lambda_rad}"
            )
        if not 0.0 <= self.gate_min_fraction <= 1.0:
            raise LcnavInputError(
                f"estimator.gate_min_fraction: must be in [0, 1], got {self.gate_min_fraction}"
            )
        if not isinstance(self.max_missing_beams, int) or self.max_missing_beams < 0:
            raise LcnavInputError(
                f"estimator.max_missing_beams: must be an integer >= 0, got "
                f"{self.max_missing_beams!r}"
            )
        if not isinstance(self.max_points_long_track, int) or self.max_points_long_track < 5:
            raise LcnavInputError(
                f"estimator.max_points_long_track: must be an integer >= 5, got "
                f"{self.max_points_long_track!r}"
            )
        if not isinstance(self.max_points_per_track, int) or self.max_points_per_track < 5:
            raise LcnavInputError(
                f"estimator.max_points_per_track: must be an integer >= 5 (a conic needs 5 "
                f"points), got {self.max_points_per_track!r}"
            )


# --------------------------------------------------------------------------------------------
# State and outputs
# --------------------------------------------------------------------------------------------


_Arr = TypeVar("_Arr", bound=NDArray[Any])


def _ro(a: _Arr) -> _Arr:
    """Mark an array read-only: a state is a value, nobody may edit it in place."""
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class TrackEstimate:
    """One tracked obstacle as the navigator sees it (world frame).

    ellipse (5,): (h_m, k_m, A_m, B_m, Omega_rad), the surrounding ellipse, A >= B > 0;
    covariance (5, 5): its filter covariance (m^2, m*rad, rad^2); n_points: stored points;
    last_seen_s: time of the last scan that gave it points; velocity_m_s (2,): centre velocity
    (0 for a track longer than `EstimatorParams.moving_axis_max_m`, which never moves).
    """

    id: int
    ellipse: FloatArray
    covariance: FloatArray
    n_points: int
    last_seen_s: float
    velocity_m_s: FloatArray


@dataclass(frozen=True, eq=False)
class EstimatorState:
    """All the estimator remembers between scans (read-only arrays; build it with
    `initial_state()` and advance it with `estimator_step`).

    Tracks, one row each, rows sorted by id (ids only grow, so appending keeps the order):
        ids (T,) int64; x (T, 7) filter mean (h, k, A, B, Omega, vx, vy) [m, m, m, m, rad,
        m/s, m/s]; P (T, 7, 7) its covariance; last_seen_s (T,); moving (T,) bool;
        significant_since_s (T,) since when its velocity has been significant (inf: not);
        cell_m (T,) the track's current thinning cell (m).
    Points, world frame, grouped by track in row order, oldest first within a track:
        pt_id (N,) owning track id; pt_xy (N, 2) m; pt_var (N,) m^2; pt_t (N,) s.
    t_s: time of the last scan processed (None before the first); next_id: the next new id.
    """

    t_s: float | None
    next_id: int
    ids: IntArray
    x: FloatArray
    P: FloatArray
    last_seen_s: FloatArray
    moving: BoolArray
    significant_since_s: FloatArray
    cell_m: FloatArray
    pt_id: IntArray
    pt_xy: FloatArray
    pt_var: FloatArray
    pt_t: FloatArray

    @property
    def n_tracks(self) -> int:
        return int(self.ids.shape[0])


def initial_state() -> EstimatorState:
    """The empty estimator: no tracks, no points, next id 0."""
    return EstimatorState(
        t_s=None,
        next_id=0,
        ids=_ro(np.zeros(0, np.int64)),
        x=_ro(np.zeros((0, N_STATE))),
        P=_ro(np.zeros((0, N_STATE, N_STATE))),
        last_seen_s=_ro(np.zeros(0)),
        moving=_ro(np.zeros(0, bool)),
        significant_since_s=_ro(np.zeros(0)),
        cell_m=_ro(np.zeros(0)),
        pt_id=_ro(np.zeros(0, np.int64)),
        pt_xy=_ro(np.zeros((0, 2))),
        pt_var=_ro(np.zeros(0)),
        pt_t=_ro(np.zeros(0)),
    )


# --------------------------------------------------------------------------------------------
# Speed notes
# --------------------------------------------------------------------------------------------
# One step handles ~10 tracks, ~30 hits and ~1,600 stored points: batched numpy spent its
# time in per-call overhead (~500 calls, 0.74 ms a step). The stages are therefore compiled
# loops (`lcnav_core.estimation_kernels`, one call per stage); what stays here is the
# bookkeeping between them and the rare paths (a segment matching two tracks, merges, new
# tracks). Arrays handed to the kernels must be C-contiguous float64 / int64 / bool, which is
# what every producer below makes (a kernel refuses anything else with a TypeError).


def _c(a: NDArray[Any]) -> NDArray[Any]:
    """`a` as a C-contiguous array (a no-op for the arrays this module makes itself)."""
    return a if a.flags.c_contiguous else np.ascontiguousarray(a)


def _f64(a: ArrayLike) -> FloatArray:
    """A caller's array as C-contiguous float64 (a no-op when it already is)."""
    return np.ascontiguousarray(a, np.float64)


def _scan_arrays(scan: Scan) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
    """(pose, angles, ranges, hit) of a scan in the kernels' types: a Scan built by hand may
    hold integers or float32."""
    return (_f64(scan.pose), _f64(scan.angles_rad), _f64(scan.ranges_m),
            np.ascontiguousarray(scan.hit, np.bool_))  # fmt: skip


# --------------------------------------------------------------------------------------------
# 1. Points
# --------------------------------------------------------------------------------------------


def _hits(scan: Scan, params: EstimatorParams) -> tuple[
    IntArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray
]:  # fmt: skip
    """The scan's hits, shared by the point and the clustering stages: (beam indices (K,),
    ranges r (K,) m, r cos(a), r sin(a) (K,) m with a the beam's world angle, world points
    (K, 2) m, variances (K,) m^2)."""
    out: tuple[IntArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]
    out = kernels.scan_hits(*_scan_arrays(scan), float(scan.sigma_m), params.angular_sigma_rad)
    return out


def scan_points(scan: Scan, params: EstimatorParams) -> tuple[FloatArray, FloatArray, IntArray]:
    """World points of a scan's hits, in beam order.

    Returns (points (K, 2) m world frame, variances (K,) m^2, beam indices (K,)). The variance
    is `sigma_m^2 + (r angular_sigma_rad)^2`: the range noise plus the lateral error of the
    beam direction, which grows with the range r. `Scan` has already refused NaN and inf, so
    everything here is finite.
    """
    beams, _, _, _, pts, var = _hits(scan, params)
    return pts, var, beams


def carved_points(scan: Scan, pts: FloatArray, params: EstimatorParams) -> BoolArray:
    """Which world points (N, 2) this scan shows to be free space.

    A point is carved when the two beams on either side of its bearing (adjacent beams,
    angularly) both returned a range (or no return: max range) longer than the point's range
    by more than `carve_margin_m`, the point lying within the sensor's range: the wedge
    between them is empty up to beyond the point. Testing the whole wedge rather than the
    nearest beam matters at a static obstacle's silhouette, where one beam grazes past the
    obstacle while its neighbour still hits it, so the stored points there survive.
    Returns (N,) bool.
    """
    pose, angles, ranges, _ = _scan_arrays(scan)
    out: BoolArray = kernels.carved(
        pose, angles, ranges, float(scan.range_max_m), _f64(pts), params.carve_margin_m
    )
    return out


# --------------------------------------------------------------------------------------------
# 2. Clustering
# --------------------------------------------------------------------------------------------


def _is_full_circle(angles_rad: FloatArray) -> bool:
    """True when the beams cover 360 degrees, i.e. the last beam neighbours the first."""
    n = angles_rad.shape[0]
    if n < 3:
        return False
    span = float(angles_rad[-1] - angles_rad[0])
    step = span / (n - 1)
    return bool(abs(2.0 * math.pi - span - step) <= 0.5 * abs(step))


def _segments(
    scan: Scan,
    beams: IntArray,
    r: FloatArray,
    x: FloatArray,
    y: FloatArray,
    params: EstimatorParams,
) -> tuple[IntArray, IntArray]:
    """The segments of `cluster_points` as (order (K,), bounds (S + 1,)): segment i is
    `order[bounds[i]:bounds[i + 1]]`. x, y are the hits relative to the sensor (m)."""
    out: tuple[IntArray, IntArray] = kernels.segments(
        _f64(scan.angles_rad), beams, r, x, y, _is_full_circle(scan.angles_rad),
        params.breakpoint_lambda_rad, params.breakpoint_sigma_mult, float(scan.sigma_m),
        params.max_missing_beams,
    )  # fmt: skip
    return out


def cluster_points(scan: Scan, params: EstimatorParams) -> list[IntArray]:
    """Adaptive-breakpoint segments of a scan's hits.

    Returns a list of index arrays into the hit points of `scan_points` (K points), each in
    sweep order; together they partition range(K). Consecutive hits (skipping at most
    `max_missing_beams` beams with no return) at beam separation dphi and ranges r1, r2
    are one surface unless dphi >= lambda or their distance exceeds
    `min(r1, r2) sin(dphi)/sin(lambda - dphi) + k sigma`. On a 360-degree scan the last
    and first hits are neighbours too, so an object straddling beam 0 is one segment (its
    indices run ..., K-1, 0, 1, ...).
    """
    beams, r, rc, rs, _, _ = _hits(scan, params)
    order, bounds = _segments(scan, beams, r, rc, rs, params)
    b = bounds.tolist()
    return [order[b[i] : b[i + 1]] for i in range(len(b) - 1)]


# --------------------------------------------------------------------------------------------
# 3. Fit
# --------------------------------------------------------------------------------------------


def fit_ellipses(
    pts: FloatArray, weights: FloatArray, params: EstimatorParams
) -> tuple[FloatArray, BoolArray]:
    """Ellipse-specific weighted least-squares fits, batched over tracks.

    pts (T, P, 2) world points (m); weights (T, P) >= 0, 0 marks padding (each row needs one
    weight > 0). Returns (ellipses (T, 5), fallback (T,) True where the box was used).

    The conic fit is Fitzgibbon's (constraint 4ac - b^2 = 1) solved as Halir & Flusser (1998):
    the scatter matrix is split into quadratic and linear parts, the linear part is eliminated,
    and the 3x3 reduced eigenproblem is solved; the eigenvector with 4ac - b^2 > 0 is the fit.
    Points are centred on their weighted mean and scaled to unit RMS radius first, which is
    what keeps the 6x6 scatter well conditioned (coordinates in metres far from the origin
    would make x^2 and 1 differ by orders of magnitude).

    Fallback (fewer than 5 points, (near-)collinear points, or a conic that is not an ellipse
    or extrapolates far beyond the points): the principal-axis box of the points, as the
    ellipse through its corners, with semi-minor at least `min_minor_axis_m`. Always a
    finite ellipse with A >= B >= min_minor_axis_m, never an exception.
    """
    out: tuple[FloatArray, BoolArray] = kernels.fit_ellipses(
        _f64(pts), _f64(weights),
        params.min_minor_axis_m, params.collinear_thickness_m, params.collinear_ratio,
        params.fit_max_extent_ratio,
    )  # fmt: skip
    return out


def fit_ellipse(
    points: ArrayLike, variances: ArrayLike | None = None, params: EstimatorParams | None = None
) -> tuple[FloatArray, bool]:
    """The raw fit of one point set: points (N, 2) m, variances (N,) m^2 (None: all equal).

    Returns (ellipse (5,), fallback): see `fit_ellipses`. N = 0 gives a circle of radius
    `min_minor_axis_m` at the origin (there is nothing to fit); N >= 1 never raises.
    """
    p = params if params is not None else EstimatorParams()
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if pts.shape[0] == 0:
        return np.array([0.0, 0.0, p.min_minor_axis_m, p.min_minor_axis_m, 0.0]), True
    if not np.all(np.isfinite(pts)):
        raise LcnavInputError("fit_ellipse: points must be finite numbers")
    if variances is None:
        w = np.ones(pts.shape[0])
    else:
        var = np.asarray(variances, np.float64).reshape(-1)
        if var.shape[0] != pts.shape[0] or not np.all(np.isfinite(var) & (var > 0)):
            raise LcnavInputError(
                "fit_ellipse: variances must be one finite positive number per point"
            )
        w = 1.0 / var
        w = w / w.mean()
    ell, fb = fit_ellipses(pts[None], w[None], p)
    return ell[0], bool(fb[0])


# --------------------------------------------------------------------------------------------
# 4. Surrounding
# --------------------------------------------------------------------------------------------


def surround_ellipses(
    ell: FloatArray, pts: FloatArray, mask: BoolArray, margin_m: float
) -> FloatArray:
    """Grow each ellipse about its centre until it holds all its points, then add a margin.

    ell (T, 5); pts (T, P, 2) world points (m); mask (T, P) real points (False = padding).
    Both axes are scaled by max(1, max normalised radius of the points), so the farthest
    point lands on the boundary, then `margin_m` is added to both. Returns (T, 5).
    """
    ell = _f64(ell)
    scale = kernels.min_scale_to_contain(ell, _f64(pts), np.ascontiguousarray(mask, np.bool_))
    out: FloatArray = ell.copy()
    out[:, 2:4] = ell[:, 2:4] * scale[:, None] + margin_m
    return out


# --------------------------------------------------------------------------------------------
# 5. Filter
# --------------------------------------------------------------------------------------------
# A Kalman filter on (h, k, A, B, Omega, vx, vy) per track, written out in
# `estimation_kernels` (`predict`, `_kf_update`): constant-velocity centre, random-walk
# shape. The measurement is the state's first five components, so H = [I 0]; the filter is
# "extended" only in the angle: the Omega innovation is wrapped modulo pi, and the
# measurement is taken in whichever of its two names, (A, B, O) or (B, A, O + pi/2), lies
# closer (Mahalanobis) to the prediction, so a near circle swapping its axes is no jump.
# Joseph form keeps P symmetric positive definite. The measurement noise is diagonal:
# meas_center_sigma_m^2 (+ the growth term) on the centre, meas_axis_sigma_m^2 on the axes,
# and (meas_omega_sigma_rad / max(1 - B/A, 0.05))^2 on Omega (a near circle's tilt is not
# observed).


def _predict(
    x: FloatArray, P: FloatArray, dt: float, params: EstimatorParams
) -> tuple[FloatArray, FloatArray]:
    """Constant-velocity centre, random-walk shape, over dt seconds (batched over tracks)."""
    out: tuple[FloatArray, FloatArray] = kernels.predict(
        _c(x), _c(P), dt, params.proc_center_m2_s, params.proc_accel_m2_s3,
        params.proc_axis_m2_s, params.proc_omega_rad2_s,
    )  # fmt: skip
    return out


def _update(
    x: FloatArray,
    P: FloatArray,
    z: FloatArray,
    params: EstimatorParams,
    centre_extra_var: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Kalman update of rows x (U, 7), P (U, 7, 7) with measured ellipses z (U, 5).

    `centre_extra_var` (U,) m^2 is added to the centre's measurement variance: while a
    surrounding ellipse grows (more of the obstacle comes into view) its centre moves without
    the obstacle moving, and that shift must not be read as velocity. Returns new arrays.
    """
    xn = np.array(x, np.float64, order="C")
    Pn = np.array(P, np.float64, order="C")
    extra = np.zeros(xn.shape[0]) if centre_extra_var is None else _f64(centre_extra_var)
    failed = kernels.kf_update(
        xn, Pn, _f64(z), extra, params.meas_center_sigma_m,
        params.meas_axis_sigma_m, params.meas_omega_sigma_rad,
    )  # fmt: skip
    if failed:
        raise np.linalg.LinAlgError("estimator: singular innovation covariance")
    return xn, Pn


# --------------------------------------------------------------------------------------------
# 6. The step
# --------------------------------------------------------------------------------------------


def _bridges(seg_pts: FloatArray, j: int, ratio: float) -> bool:
    """Does the assignment change between points j-1 and j of a segment happen without a
    jump, i.e. is the gap there at most `ratio` times the neighbouring spacings?"""
    gaps = np.hypot(*(np.diff(seg_pts, axis=0).T))  # gaps[i] between points i and i+1
    ref = [gaps[i] for i in (j - 2, j) if 0 <= i < gaps.shape[0]]
    if not ref:
        return False
    return bool(gaps[j - 1] <= ratio * max(ref))


def _associate(
    pts: FloatArray,
    order: IntArray,
    bounds: IntArray,
    x: FloatArray,
    P: FloatArray,
    params: EstimatorParams,
) -> tuple[IntArray, int, list[tuple[int, int]]]:
    """Rows for the scan's points: existing rows 0..T-1, new rows T.. (one per unmatched
    segment, in segment order), and pairs of existing rows to merge.

    A segment matches a track when enough of its points lie in the track's gate (its
    ellipse grown by a margin and its centre's capped uncertainty, see `EstimatorParams`).
    All segments are matched at once (`estimation_kernels.associate`); only a segment that
    matches several tracks is looked at point by point here: each point goes to the track in
    whose gate it lies deepest, and the tracks merge where the points bridge them."""
    row, n_new, rho2, matched, n_match = kernels.associate(
        pts, order, bounds, _c(x), _c(P), params.gate_margin_m, params.gate_sigma_mult,
        params.gate_sigma_max_m, params.gate_min_fraction,
    )  # fmt: skip
    merges: list[tuple[int, int]] = []
    if n_match.shape[0] and n_match.max() > 1:
        b = bounds.tolist()
        for i in np.flatnonzero(n_match > 1).tolist():
            seg = order[b[i] : b[i + 1]]
            hit = np.flatnonzero(matched[i])
            choice = hit[np.argmin(rho2[np.ix_(seg, hit)], axis=1)]
            row[seg] = choice
            seg_pts = pts[seg]
            for j in (np.flatnonzero(choice[1:] != choice[:-1]) + 1).tolist():
                if _bridges(seg_pts, j, params.bridge_gap_ratio):
                    a, c = int(choice[j - 1]), int(choice[j])
                    merges.append((min(a, c), max(a, c)))
    return row, int(n_new), merges


def _merge_swallows_sensor(
    pair: tuple[int, int],
    pose: FloatArray,
    pt_rows: IntArray,
    pt_xy: FloatArray,
    pt_var: FloatArray,
    new_rows: IntArray,
    new_pts: FloatArray,
    new_var: FloatArray,
    params: EstimatorParams,
) -> bool:
    """Would merging the two tracks of `pair` give a surrounding ellipse that holds the
    sensor? The sensor stands in free space, so such a merge is wrong: two obstacles that a
    scan sees as one continuous surface (in a corner between them) are not one convex blob,
    and a robot inside the ellipse it avoids has no limit cycle between it and the obstacles
    (it drove into the second one in the traces, see the README). The merge is then
    refused and the segment's points stay split between the two tracks."""
    old = (pt_rows == pair[0]) | (pt_rows == pair[1])
    new = (new_rows == pair[0]) | (new_rows == pair[1])
    pts = np.concatenate([pt_xy[old], new_pts[new]])
    var = np.concatenate([pt_var[old], new_var[new]])
    w = 1.0 / var
    ell, _ = fit_ellipses(pts[None], (w / w.max())[None], params)
    held = surround_ellipses(ell, pts[None], np.ones((1, pts.shape[0]), bool),
                             params.surround_margin_m)  # fmt: skip
    growth = kernels.min_scale_to_contain(held, _f64(pose[None, None, :2]), np.ones((1, 1), bool))
    return bool(growth[0] <= 1.0)  # the ellipse needs no growth to hold the sensor: inside


def _thin(
    rows: IntArray, xy: FloatArray, cell: FloatArray, cap: int, cell_max: float = math.inf,
    cap_long: int | None = None,
) -> tuple[IntArray, IntArray, FloatArray]:
    """Which points to keep of a track store (any order; among a track's points, a later
    index is newer): the newest point in each grid cell of its track (cell sizes `cell` per
    track row), then at most `cap` per track (`cap_long`, default `cap`, for a track whose
    cell has reached `cell_max`), newest kept.

    Returns (keep: indices into the input, sorted by (row, index), i.e. grouped by track with
    the oldest first; their rows; the per-row cell sizes, doubled (up to `cell_max`) for
    tracks that still exceed the cap so the next scans thin them coarser).
    """
    out: tuple[IntArray, IntArray, FloatArray] = kernels.thin(
        rows, xy, _c(cell), cap, cell_max, cap if cap_long is None else cap_long)
    return out


def estimator_step(
    state: EstimatorState, scan: Scan, params: EstimatorParams
) -> tuple[EstimatorState, tuple[TrackEstimate, ...]]:
    """Advance the estimator by one scan (see the module docstring for the pipeline).

    Returns the new state and the tracks after this scan, sorted by id (ids are stable and
    never reused). Scans must come in time order; a scan older than the previous one raises
    `LcnavInputError` (restart from `initial_state()` after a time reset).
    """
    t = float(scan.t_s)
    if not math.isfinite(t):
        raise LcnavInputError("estimator: scan time must be finite")
    if state.t_s is not None and t < state.t_s:
        raise LcnavInputError(
            f"estimator: scan time {t} s is before the previous scan's {state.t_s} s; "
            f"scans must arrive in time order (start again from initial_state() after a reset)"
        )
    dt = 0.0 if state.t_s is None else t - state.t_s

    # -- predict, and drop tracks unseen for too long (state arrays are read-only: whatever
    # is edited in place below is a copy)
    expiry = np.where(state.x[:, 2] > params.moving_axis_max_m, params.long_expiry_s,
                      params.expiry_s)
    alive = (t - state.last_seen_s) <= expiry
    if alive.all():
        x, P = _predict(state.x, state.P, dt, params)
        ids = state.ids
        last_seen = state.last_seen_s.copy()
        moving = state.moving
        since = state.significant_since_s
        cell = state.cell_m
        pt_xy, pt_var, pt_t = state.pt_xy, state.pt_var, state.pt_t
        pt_id = state.pt_id
    else:
        x, P = _predict(state.x[alive], state.P[alive], dt, params)
        ids = state.ids[alive]
        last_seen = state.last_seen_s[alive]
        moving = state.moving[alive]
        since = state.significant_since_s[alive]
        cell = state.cell_m[alive]
        pt_keep = np.isin(state.pt_id, ids)
        pt_id = state.pt_id[pt_keep]
        pt_xy, pt_var, pt_t = state.pt_xy[pt_keep], state.pt_var[pt_keep], state.pt_t[pt_keep]
    n_old = ids.shape[0]
    pt_rows = np.searchsorted(ids, pt_id)
    if dt > 0.0 and moving.any():
        # a moving obstacle's points move with it; its old points are dropped so an error in
        # the velocity cannot smear the fit for long
        mv = moving[pt_rows]
        pt_xy = pt_xy.copy()
        pt_xy[mv] += x[pt_rows[mv], 5:7] * dt
        fresh = ~mv | ((t - pt_t) <= params.moving_point_max_age_s)
        pt_rows, pt_xy, pt_var, pt_t = pt_rows[fresh], pt_xy[fresh], pt_var[fresh], pt_t[fresh]
    if pt_xy.shape[0]:
        # free-space carving: a stored point that a beam of this scan passes through is no
        # longer an obstacle (the obstacle moved), so it must not hold the fit back
        kept = ~carved_points(scan, pt_xy, params)
        if not kept.all():
            pt_rows, pt_xy, pt_var, pt_t = pt_rows[kept], pt_xy[kept], pt_var[kept], pt_t[kept]

    # -- perceive and associate
    beams, r, rc, rs, new_pts, new_var = _hits(scan, params)
    seg_order, seg_bounds = _segments(scan, beams, r, rc, rs, params)
    new_rows, n_new, merges = _associate(new_pts, seg_order, seg_bounds, x, P, params)
    if merges:
        merges = [m for m in merges if not _merge_swallows_sensor(
            m, scan.pose, pt_rows, pt_xy, pt_var, new_rows, new_pts, new_var, params)]

    if merges or n_new:
        (
            ids, x, P, last_seen, moving, since, cell, fresh_track, pt_rows, new_rows, n_rows
        ) = _new_and_merged(
            state.next_id, n_old, n_new, merges, ids, x, P, last_seen, moving, since, cell,
            pt_rows, new_rows, t, params,
        )  # fmt: skip
    else:
        fresh_track = None
        n_rows = n_old

    # -- accumulate points (old then new; thinning groups them by row, oldest first)
    all_rows, all_xy, all_var, all_t, cell, counts = kernels.accumulate(
        pt_rows, _c(pt_xy), _c(pt_var), _c(pt_t), new_rows, new_pts, new_var, t, _c(cell),
        params.max_points_per_track, params.thin_cell_max_m,
        max(params.max_points_long_track, params.max_points_per_track),
    )  # fmt: skip

    # -- fit, surround, filter the tracks that got points this scan
    seen = np.zeros(n_rows, bool)
    seen[new_rows] = True
    upd = np.flatnonzero(seen)
    if upd.shape[0]:
        last_seen[upd] = t
        is_new = np.zeros(upd.shape[0], bool) if fresh_track is None else fresh_track[upd]
        failed = kernels.fit_and_filter(
            x, P, upd, is_new, all_xy, all_var, np.cumsum(counts) - counts, counts,
            params.min_minor_axis_m, params.collinear_thickness_m, params.collinear_ratio,
            params.fit_max_extent_ratio, params.surround_margin_m, params.shrink_step_m,
            params.meas_center_sigma_m, params.meas_axis_sigma_m, params.meas_omega_sigma_rad,
            params.meas_growth_gain, params.init_velocity_sigma_m_s,
        )  # fmt: skip
        if failed:  # P + R is positive definite unless P holds NaN: a bug, not bad input
            raise np.linalg.LinAlgError("estimator: singular innovation covariance")

    # -- motion classification: speed well above its uncertainty and above a floor
    since, moving = kernels.classify_motion(
        x, P, _c(since), t, params.moving_speed_min_m_s, params.moving_chi2,
        params.moving_confirm_s, params.moving_axis_max_m,
    )  # fmt: skip

    new_state = EstimatorState(
        t_s=t,
        next_id=state.next_id + n_new,
        ids=_ro(ids),
        x=_ro(x),
        P=_ro(P),
        last_seen_s=_ro(last_seen),
        moving=_ro(moving),
        significant_since_s=_ro(since),
        cell_m=_ro(cell),
        pt_id=_ro(ids[all_rows]),
        pt_xy=_ro(all_xy),
        pt_var=_ro(all_var),
        pt_t=_ro(all_t),
    )
    return new_state, _estimates(new_state, counts, params.moving_axis_max_m)


def _new_and_merged(
    next_id: int,
    n_old: int,
    n_new: int,
    merges: list[tuple[int, int]],
    ids: IntArray,
    x: FloatArray,
    P: FloatArray,
    last_seen: FloatArray,
    moving: BoolArray,
    since: FloatArray,
    cell: FloatArray,
    pt_rows: IntArray,
    new_rows: IntArray,
    t: float,
    params: EstimatorParams,
) -> tuple[
    IntArray, FloatArray, FloatArray, FloatArray, BoolArray, FloatArray, FloatArray,
    BoolArray, IntArray, IntArray, int,
]:  # fmt: skip
    """The track table after this scan's merges and new tracks (the uncommon path).

    Merges: union-find onto the smallest row (= smallest id), in a fixed order; survivors
    keep their order (old by id, then new in segment order); new rows get fresh ids.
    Returns the new table, which rows are fresh (new or merged), the points' rows remapped
    (old store, scan) and the number of rows."""
    parent = np.arange(n_old + n_new)
    for a, b in sorted(merges):
        ra, rb = a, b
        while parent[ra] != ra:
            ra = int(parent[ra])
        while parent[rb] != rb:
            rb = int(parent[rb])
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    for i in range(parent.shape[0]):
        r = i
        while parent[r] != r:
            r = int(parent[r])
        parent[i] = r
    merged_into = np.zeros(n_old + n_new, bool)
    merged_into[parent[parent != np.arange(parent.shape[0])]] = True
    survivor = parent == np.arange(parent.shape[0])
    compact = np.cumsum(survivor) - 1
    row_map = compact[parent]
    n_rows = int(survivor.sum())

    keep_old = survivor[:n_old]
    ids = np.concatenate([ids[keep_old], next_id + np.arange(n_new, dtype=np.int64)])
    x = np.concatenate([x[keep_old], np.zeros((n_new, N_STATE))])
    P = np.concatenate([P[keep_old], np.zeros((n_new, N_STATE, N_STATE))])
    last_seen = np.concatenate([last_seen[keep_old], np.full(n_new, t)])
    moving = np.concatenate([moving[keep_old], np.zeros(n_new, bool)])
    since = np.concatenate([since[keep_old], np.full(n_new, np.inf)])
    cell = np.concatenate([cell[keep_old], np.full(n_new, params.thin_cell_m)])
    fresh_track = np.concatenate([merged_into[:n_old][keep_old], np.ones(n_new, bool)])
    since[fresh_track] = np.inf
    if np.any(merged_into[:n_old]):
        # a merged track has lost its meaning for velocity; its cells restart fine
        cell[fresh_track] = params.thin_cell_m
    return (
        ids, x, P, last_seen, moving, since, cell, fresh_track, row_map[pt_rows],
        row_map[new_rows], n_rows,
    )  # fmt: skip


def estimates(state: EstimatorState,
              params: EstimatorParams | None = None) -> tuple[TrackEstimate, ...]:
    """The state's tracks as `TrackEstimate`s, sorted by id (as `estimator_step` returned
    them under `params`, default EstimatorParams())."""
    counts = np.bincount(np.searchsorted(state.ids, state.pt_id), minlength=state.n_tracks)
    long_axis_m = (params or EstimatorParams()).moving_axis_max_m
    return _estimates(state, counts, long_axis_m)


def _estimates(state: EstimatorState, counts: IntArray,
               long_axis_m: float) -> tuple[TrackEstimate, ...]:
    # one copy per field for all tracks; each track gets its own rows of them
    ell = state.x[:, :5].copy()
    cov = state.P[:, :5, :5].copy()
    # A long track's velocity is reported as 0: it is never moving (moving_axis_max_m), and
    # its estimate wanders by up to several m/s (its centre moves as more of it comes into
    # view, or jumps when its fit goes over a corner), which would make it a mover to the
    # navigator (circled by a swept ellipse, left out of the plan over walls, predicted by
    # the safety layer's look-ahead). A short track's velocity is reported as it is: the
    # motion test rarely passes for a 0.3 m/s mover (its velocity's variance stays large),
    # and the navigator's look-ahead needs a crosser's velocity from the first scans.
    vel = np.where((state.x[:, 2] > long_axis_m)[:, None], 0.0, state.x[:, 5:7])
    return tuple(
        TrackEstimate(
            id=i, ellipse=ell[row], covariance=cov[row], n_points=n, last_seen_s=seen,
            velocity_m_s=vel[row],
        )
        for row, (i, n, seen) in enumerate(
            zip(state.ids.tolist(), counts.tolist(), state.last_seen_s.tolist(), strict=True)
        )
    )  # fmt: skip


def track_points(state: EstimatorState, track_id: int) -> FloatArray:
    """The stored world points (N, 2) m of one track (empty if the id is unknown)."""
    return np.asarray(state.pt_xy[state.pt_id == track_id])


CHAIN_CELL_M = 1.0  # the grid of a wall's point links (lcnav_core.chains.point_links)
CHAIN_LENGTH_MIN_M = 3.2  # a track whose points extend further is a wall: longer than any
# shape of the random families (ellipses and rectangles of at most 3 m), so only walls change
CHAIN_EMPTY_EXTENT_M = 1.5  # ... and so is a track extending further whose ellipse is
CHAIN_EMPTY_LEVEL = 0.35  # mostly free space: the median of (p - c)^T Q (p - c) over its
# points under this (the points of a wall's face lie along the axis, an L's round the inside
# of its corner; an ellipse fitted to a round obstacle's arc has them on its boundary, near 1)
CHAIN_EMPTY_MINOR_M = 0.5  # ... or it is thicker than this round thin points (an L)
CHAIN_THIN_FRACTION = 0.6  # ... and, either way, with this much of its 1 m cells thin (their
CHAIN_THIN_M = 0.05  # points within this of their axis: a face, not an arc; a mover's track
# smeared along its way or two obstacles merged over a gap are arcs, and stay ellipses)
CHAIN_THIN_FRACTION_SHORT = 0.25  # a shorter one has few cells, a corner or an end among them
_CHAIN_HALF_WIDTH_M = 0.05  # a link's box is at least this half-thick (a face is a line)


def chain_cell_for(navigator: Any) -> float:
    """The `cell_m` of `chained_estimates` for a navigator's parameters
    (`navigator.NavigatorParams`): CHAIN_CELL_M when it uses chains (lcnav's method with
    `chain_link_m` > 0), 0 under the printed method, whose walls are one ellipse."""
    return CHAIN_CELL_M if navigator.lcnav and navigator.chain_link_m > 0 else 0.0


def chained_estimates(state: EstimatorState, tracks: tuple[TrackEstimate, ...],
                      cell_m: float) -> tuple[TrackEstimate, ...]:
    """The tracks, with walls replaced by the links round their points
    (`lcnav_core.chains.point_links` on a `cell_m` grid), each a `TrackEstimate` with id
    `chains.link_id(track id, k)` (so `chains.parent_ids` finds the wall), velocity 0 and
    the wall's covariance, point count and last time seen. A wall is a track the estimator
    calls static whose cells are mostly thin (CHAIN_THIN_M) and whose points extend over
    CHAIN_LENGTH_MIN_M along its axis (CHAIN_THIN_FRACTION of its cells thin), or over
    CHAIN_EMPTY_EXTENT_M with its ellipse mostly free space (CHAIN_EMPTY_LEVEL,
    CHAIN_EMPTY_MINOR_M; CHAIN_THIN_FRACTION_SHORT). One ellipse
    round a wall overhangs its ends by a fifth of its length and closes the openings beside
    them; a track merged over a corner is worse. The links are static: the velocity estimate
    of a wall the estimator calls static is noise, which would make them movers to the
    navigator. Tracks with ids from `chains.PARENT_ID_MAX` on stay one ellipse (their links'
    ids would leave the links' range). `cell_m` 0: the tracks unchanged."""
    from lcnav_core.chains import PARENT_ID_MAX, link_id, point_links

    candidate = [row for row, tr in enumerate(tracks)
                 if cell_m > 0 and tr.id < PARENT_ID_MAX and not state.moving[row]
                 and tr.n_points >= 5 and tr.ellipse[2] > 0.5 * CHAIN_EMPTY_EXTENT_M]
    if not candidate:
        return tracks
    ids = [tracks[row].id for row in candidate]
    take = np.isin(state.pt_id, ids)
    pts, owner = state.pt_xy[take], state.pt_id[take]
    links, link_owner, thin = point_links(pts, owner, cell_m, _CHAIN_HALF_WIDTH_M,
                                          thin_m=CHAIN_THIN_M)
    links_of: dict[int, FloatArray] = {}
    for row in candidate:
        tr = tracks[row]
        if thin[tr.id] < CHAIN_THIN_FRACTION_SHORT:
            continue
        h, k, a, b, om = tr.ellipse
        rel = pts[owner == tr.id] - np.array([h, k])
        u = rel[:, 0] * math.cos(om) + rel[:, 1] * math.sin(om)
        v = -rel[:, 0] * math.sin(om) + rel[:, 1] * math.cos(om)
        extent = float(np.max(u) - np.min(u))
        level = float(np.median((u / a) ** 2 + (v / b) ** 2))
        empty = level < CHAIN_EMPTY_LEVEL or b > CHAIN_EMPTY_MINOR_M
        if ((extent > CHAIN_LENGTH_MIN_M and thin[tr.id] >= CHAIN_THIN_FRACTION)
                or (extent > CHAIN_EMPTY_EXTENT_M and empty)):
            links_of[tr.id] = links[link_owner == tr.id]
    if not links_of:
        return tracks
    out: list[TrackEstimate] = []
    for tr in tracks:
        if tr.id not in links_of:
            out.append(tr)
            continue
        out.extend(TrackEstimate(id=link_id(tr.id, k), ellipse=link, covariance=tr.covariance,
                                 n_points=tr.n_points, last_seen_s=tr.last_seen_s,
                                 velocity_m_s=np.zeros(2))
                   for k, link in enumerate(links_of[tr.id]))
    return tuple(out)
