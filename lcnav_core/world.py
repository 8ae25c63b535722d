"""The simulated world (SPEC §1): unicycle robots, true obstacle shapes, a range sensor.

True shapes live only here. A world holds a batch of `B` independent episodes; obstacle
shapes are ellipses `(B, M, 5)` (circles are ellipses with A = B) and polygons
`(B, P, V, 2)` (rectangles are 4-gons; shorter polygons are padded by repeating their last
vertex), each with a validity mask. Moving obstacles are described by `Motion`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from lcnav_core import world_kernels as wk
from lcnav_core.errors import LcnavInputError
from lcnav_core.geometry import wrap_angle
from lcnav_core.scan import Scan

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


VEHICLE_KINDS = ("unicycle", "ackermann")


@dataclass(frozen=True)
class RobotParams:
    """The robot disc and its vehicle model: the limits a real vehicle applies to a command.

    `unicycle` (differential drive): |v| <= v_max, |w| <= w_max, and optional rate limits.
    `ackermann` (car-like): the same, plus a minimum turning radius, |w| <= |v| / r_min, so it
    cannot turn in place. Speed grows at most at `accel_max` and shrinks at most at
    `decel_max` (0 for either: no limit; SPEC §1 makes rate limits optional).
    """

    radius_m: float = 0.3  # R_R
    v_max_m_s: float = 1.0
    w_max_rad_s: float = 2.0
    accel_max_m_s2: float = 0.0  # |v| growing: |dv/dt| limit; 0 = none
    alpha_max_rad_s2: float = 0.0  # |dw/dt| limit; 0 = none
    kind: str = "unicycle"  # VEHICLE_KINDS
    r_min_m: float = 0.0  # ackermann: minimum turning radius (> 0 required); unicycle: 0
    decel_max_m_s2: float = 0.0  # |v| shrinking (braking): |dv/dt| limit; 0 = none

    def __post_init__(self) -> None:
        for name in ("radius_m", "v_max_m_s", "w_max_rad_s"):
            if not getattr(self, name) > 0:
                raise LcnavInputError(f"robot.{name} must be positive, got {getattr(self, name)}")
        for name in ("accel_max_m_s2", "alpha_max_rad_s2", "decel_max_m_s2", "r_min_m"):
            if not getattr(self, name) >= 0:
                raise LcnavInputError(f"robot.{name} must be >= 0 (0 = no limit)")
        if self.kind not in VEHICLE_KINDS:
            raise LcnavInputError(
                f"robot.kind must be one of {', '.join(VEHICLE_KINDS)}, got {self.kind!r}")
        if self.kind == "ackermann" and not self.r_min_m > 0:
            raise LcnavInputError("robot.r_min_m must be positive for an ackermann robot "
                                  "(its minimum turning radius, e.g. 0.9)")

    @property
    def curvature_max_1_m(self) -> float:
        """The largest |w / v| the vehicle can drive (inf for a unicycle)."""
        return 1.0 / self.r_min_m if self.kind == "ackermann" else math.inf


@dataclass(frozen=True)
class SensorParams:
    """The range sensor (SPEC §1; defaults of SPEC §3)."""

    beams: int = 64
    fov_rad: float = 2.0 * math.pi
    range_max_m: float = 4.0
    sigma_m: float = 0.01  # Gaussian range noise
    dropout: float = 0.0  # probability that a beam returns nothing

    def __post_init__(self) -> None:
        if self.beams < 1:
            raise LcnavInputError(f"sensor.beams must be at least 1, got {self.beams}")
        if not 0 < self.fov_rad <= 2 * math.pi:
            raise LcnavInputError("sensor.fov_rad must be in (0, 2 pi]")
        if not self.range_max_m > 0:
            raise LcnavInputError("sensor.range_max_m must be positive")
        if not self.sigma_m >= 0:
            raise LcnavInputError("sensor.sigma_m must be >= 0")
        if not 0 <= self.dropout < 1:
            raise LcnavInputError("sensor.dropout must be in [0, 1)")

    @property
    def full_circle(self) -> bool:
        return self.fov_rad >= 2 * math.pi - 1e-12

    @property
    def angle_min_rad(self) -> float:
        return -math.pi if self.full_circle else (-0.5 * self.fov_rad if self.beams > 1 else 0.0)

    @property
    def angle_increment_rad(self) -> float:
        """A full circle does not repeat its first beam."""
        if self.full_circle:
            return 2 * math.pi / self.beams
        return self.fov_rad / (self.beams - 1) if self.beams > 1 else 0.0

    @property
    def angles_rad(self) -> FloatArray:
        """Beam angles in the body frame: angle_min + i * increment (the same formula a
        scan message is decoded with, so both give identical angles)."""
        return beam_angles(self.angle_min_rad, self.angle_increment_rad, self.beams)


def beam_angles(angle_min_rad: float, angle_increment_rad: float, beams: int) -> FloatArray:
    return np.asarray(angle_min_rad + np.arange(beams) * angle_increment_rad, dtype=np.float64)


@dataclass(frozen=True)
class Motion:
    """How an obstacle moves: `static`, constant `velocity`, or a looped `waypoints` path
    of its centre at `speed_m_s` (the first waypoint is where it starts)."""

    kind: str = "static"
    velocity_m_s: tuple[float, float] = (0.0, 0.0)
    waypoints: tuple[tuple[float, float], ...] = ()
    speed_m_s: float = 0.0

    def loop(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, float]:
        """A waypoints path closed into a loop: its points (N, 2), the loop (N + 1, 2), its
        segments (N, 2), their lengths (N,) and the loop's length."""
        pts = np.asarray(self.waypoints, dtype=np.float64)
        loop = np.vstack([pts, pts[:1]])
        seg = np.diff(loop, axis=0)
        lengths = np.hypot(seg[:, 0], seg[:, 1])
        return pts, loop, seg, lengths, float(np.sum(lengths))

    def offset_and_velocity(self, t_s: float) -> tuple[FloatArray, FloatArray]:
        """Displacement (2,) of the obstacle from its initial pose at time t, and its
        velocity (2,)."""
        if self.kind == "velocity":
            v = np.asarray(self.velocity_m_s, dtype=np.float64)
            return v * t_s, v
        if self.kind == "waypoints":
            pts, loop, seg, lengths, total = self.loop()
            if total <= 0 or self.speed_m_s <= 0:
                return np.zeros(2), np.zeros(2)
            s = (self.speed_m_s * t_s) % total
            i = int(np.searchsorted(np.cumsum(lengths), s, side="right"))
            i = min(i, len(lengths) - 1)
            before = float(np.sum(lengths[:i]))
            direction = seg[i] / lengths[i]
            pos = loop[i] + direction * (s - before)
            return pos - pts[0], direction * self.speed_m_s
        return np.zeros(2), np.zeros(2)


@dataclass(frozen=True)
class MotionTable:
    """Several `Motion`s as arrays, so that `at(t)` moves them all at once (a batch of worlds
    has hundreds of movers). It gives the very numbers `Motion.offset_and_velocity` gives one
    by one: the same operations, elementwise, on the same precomputed values."""

    velocity: FloatArray  # (K, 2) constant velocity (kind velocity), else 0
    on_path: BoolArray  # (K,) waypoints with a loop of positive length and a positive speed
    speed: FloatArray  # (K,)
    total: FloatArray  # (K,) loop length
    cum: FloatArray  # (K, L) cumulative segment lengths, +inf past a loop's last segment
    before: FloatArray  # (K, L) length of the loop before segment i
    start: FloatArray  # (K, L, 2) segment i's first point
    direction: FloatArray  # (K, L, 2) segment i's unit direction
    segments: NDArray[np.int64]  # (K,)
    first: FloatArray  # (K, 2) the first waypoint (offsets are from it)

    @staticmethod
    def of(motions: list[Motion]) -> MotionTable:
        k = len(motions)
        paths = [m for m in motions if m.kind == "waypoints"]
        width = max([len(m.waypoints) for m in paths] or [1])
        t = MotionTable(np.zeros((k, 2)), np.zeros(k, dtype=bool), np.zeros(k), np.ones(k),
                        np.full((k, width), np.inf), np.zeros((k, width)),
                        np.zeros((k, width, 2)), np.zeros((k, width, 2)),
                        np.ones(k, dtype=np.int64), np.zeros((k, 2)))
        for j, m in enumerate(motions):
            if m.kind == "velocity":
                t.velocity[j] = m.velocity_m_s
            elif m.kind == "waypoints":
                pts, loop, seg, lengths, total = m.loop()
                if total <= 0 or m.speed_m_s <= 0:
                    continue
                n = len(lengths)
                t.on_path[j], t.speed[j], t.total[j], t.segments[j] = True, m.speed_m_s, total, n
                t.cum[j, :n] = np.cumsum(lengths)
                # np.sum of each prefix, not the cumulative sum: numpy sums 8 or more values
                # pairwise, and these must be offset_and_velocity's numbers exactly.
                t.before[j, :n] = [float(np.sum(lengths[:i])) for i in range(n)]
                t.start[j, :n] = loop[:n]
                with np.errstate(divide="ignore", invalid="ignore"):  # as the scalar version
                    t.direction[j, :n] = seg / lengths[:, None]
                t.first[j] = pts[0]
        return t

    def take(self, index: NDArray[np.int64]) -> MotionTable:
        return MotionTable(*(getattr(self, f)[index] for f in self.__dataclass_fields__))

    def at(self, t_s: float) -> tuple[FloatArray, FloatArray]:
        """Every motion's displacement (K, 2) from its initial pose at t, and velocity (K, 2)."""
        offset = self.velocity * t_s
        velocity = self.velocity.copy()
        k = np.nonzero(self.on_path)[0]
        if k.size:
            s = np.mod(self.speed[k] * t_s, self.total[k])
            i = np.minimum(np.sum(self.cum[k] <= s[:, None], axis=1), self.segments[k] - 1)
            direction = self.direction[k, i]
            pos = self.start[k, i] + direction * (s - self.before[k, i])[:, None]
            offset[k] = pos - self.first[k]
            velocity[k] = direction * self.speed[k][:, None]
        return offset, velocity


@dataclass(frozen=True)
class Shapes:
    """True obstacle shapes of a batch of worlds at one instant.

    `ellipses` (B, M, 5) + `ellipse_valid` (B, M); `polygons` (B, P, V, 2) + `polygon_valid`
    (B, P). `ellipse_ids` (B, M), `polygon_ids` (B, P) are the obstacles' scenario ids.
    """

    ellipses: FloatArray
    ellipse_valid: BoolArray
    ellipse_ids: NDArray[np.int64]
    polygons: FloatArray
    polygon_valid: BoolArray
    polygon_ids: NDArray[np.int64]

    @property
    def batch(self) -> int:
        return int(self.ellipses.shape[0])

    def take(self, index: NDArray[np.int64]) -> Shapes:
        return Shapes(self.ellipses[index], self.ellipse_valid[index], self.ellipse_ids[index],
                      self.polygons[index], self.polygon_valid[index], self.polygon_ids[index])


def unicycle_step(pose: FloatArray, command: FloatArray, dt_s: float) -> FloatArray:
    """Exact integration (an arc) of eq 6 over dt with the command held constant.

    `pose` (B, 3), `command` (B, 2) as (v_m_s, w_rad_s).
    """
    x, y, th = pose[:, 0], pose[:, 1], pose[:, 2]
    v, w = command[:, 0], command[:, 1]
    dth = w * dt_s
    # The chord of the arc, v dt sinc(dth/2) along the mid heading: the same as
    # (v/w)(sin(th + dth) - sin th, cos th - cos(th + dth)) but without its cancellation,
    # which for |dth| ~ 1e-9 costs 1e-9 m (hypothesis found it), and with no branch at w = 0.
    chord = v * dt_s * np.sinc(dth / (2.0 * np.pi))
    mid = th + 0.5 * dth
    sx = chord * np.cos(mid)
    sy = chord * np.sin(mid)
    return np.stack([x + sx, y + sy, wrap_angle(th + dth)], axis=-1)


def limit_command(command: FloatArray, previous: FloatArray, robot: RobotParams,
                  dt_s: float) -> FloatArray:
    """What the vehicle does with a command (B, 2): saturate (v, w) to the box, slew v at
    `accel_max` (speeding up) or `decel_max` (slowing down), slew w at `alpha_max`, then, for
    an ackermann robot, bound the turn rate by the speed: |w| <= |v| / r_min."""
    v = np.clip(command[:, 0], -robot.v_max_m_s, robot.v_max_m_s)
    w = np.clip(command[:, 1], -robot.w_max_rad_s, robot.w_max_rad_s)
    v = slew_speed(v, previous[:, 0], robot, dt_s)
    if robot.alpha_max_rad_s2 > 0:
        dw = robot.alpha_max_rad_s2 * dt_s
        w = np.clip(w, previous[:, 1] - dw, previous[:, 1] + dw)
    if robot.kind == "ackermann":
        bound = np.abs(v) / robot.r_min_m
        w = np.clip(w, -bound, bound)
    return np.stack([v, w], axis=-1)


def slew_speed(v: FloatArray, v_prev: FloatArray, robot: RobotParams, dt_s: float) -> FloatArray:
    """v limited to what the speed can reach from v_prev in dt: |v| grows by at most
    accel_max dt and shrinks by at most decel_max dt (0: unlimited). Through zero, the
    braking part is limited by decel_max and the rest by accel_max."""
    lo, hi = speed_bounds(v_prev, robot.accel_max_m_s2, robot.decel_max_m_s2, dt_s)
    return np.clip(v, lo, hi)


def speed_bounds(v_prev: FloatArray, accel_m_s2: float, decel_m_s2: float,
                 dt_s: float) -> tuple[FloatArray, FloatArray]:
    """The interval [lo, hi] of speeds reachable from v_prev (B,) in dt (see `slew_speed`)."""
    up = accel_m_s2 * dt_s if accel_m_s2 > 0 else math.inf
    down = decel_m_s2 * dt_s if decel_m_s2 > 0 else math.inf
    hi = np.where(v_prev >= 0, v_prev + up, _through_zero(-v_prev, down, up))
    lo = np.where(v_prev <= 0, v_prev - up, -_through_zero(v_prev, down, up))
    return lo, hi


def _through_zero(speed: FloatArray, down: float, up: float) -> FloatArray:
    """The furthest signed speed reached in one tick from |speed| (> 0) in the opposite
    direction: brake by `down`; if that stops the vehicle within the tick, accelerate the other
    way for the rest of the tick at the `up` budget."""
    if not math.isfinite(down):
        return np.full(np.shape(speed), up)
    left = np.clip(1.0 - speed / down, 0.0, 1.0)  # fraction of the tick left after stopping
    gained = np.where(left > 0, left * up if math.isfinite(up) else math.inf, 0.0)
    return np.where(speed >= down, down - speed, gained)


def signed_clearance(pose: FloatArray, shapes: Shapes, robot: RobotParams,
                     exact_below: FloatArray | None = None) -> FloatArray:
    """Distance (B,) from the robot disc to the nearest true obstacle; <= 0 is a collision.

    Exact distances are only computed for the ellipses that could be nearest: those whose
    lower bound |p - c| - A does not exceed the smallest upper bound |p - c| - D_OE (the
    distance to the boundary point on the ray from the centre), which keeps a batch of
    thousands of robots cheap while staying exact. With `exact_below` (B,) (>= 0), rows whose
    clearance certainly exceeds it get a lower bound that also exceeds it instead of the exact
    value: enough for collision checks and a running minimum. Compiled
    (`world_kernels.signed_clearance`).
    """
    pose = np.ascontiguousarray(pose, dtype=np.float64)
    b = pose.shape[0]
    below = (np.full(b, np.inf) if exact_below is None
             else np.ascontiguousarray(exact_below, dtype=np.float64))
    out = np.empty(b)
    wk.signed_clearance(pose, *compiled_shapes(shapes), below, robot.radius_m, out)
    return out


def cast_rays(pose: FloatArray, angles_rad: FloatArray, shapes: Shapes) -> FloatArray:
    """Exact ranges (B, N) from each pose along body-frame beam angles to the nearest shape
    (inf where a beam meets nothing). Compiled (`world_kernels.cast_rays`)."""
    pose = np.ascontiguousarray(pose, dtype=np.float64)
    angles = np.ascontiguousarray(angles_rad, dtype=np.float64)
    out = np.empty((pose.shape[0], angles.shape[0]))
    wk.cast_rays(pose, angles, *compiled_shapes(shapes), out)
    return out


def compiled_shapes(shapes: Shapes) -> tuple[FloatArray, BoolArray, FloatArray, BoolArray]:
    """The shape arrays as the kernels take them (C order, float64 and bool; no copy when
    they already are)."""
    return (np.ascontiguousarray(shapes.ellipses, dtype=np.float64),
            np.ascontiguousarray(shapes.ellipse_valid, dtype=np.bool_),
            np.ascontiguousarray(shapes.polygons, dtype=np.float64),
            np.ascontiguousarray(shapes.polygon_valid, dtype=np.bool_))


def take_scan(pose: FloatArray, t_s: float, shapes: Shapes, sensor: SensorParams,
              rng: np.random.Generator) -> Scan:
    """One noisy scan of a single robot (pose (3,)) with seeded noise and dropout."""
    exact = cast_rays(pose[None, :], sensor.angles_rad, shapes.take(np.zeros(1, dtype=np.int64)))
    return noisy_scan(pose, t_s, exact[0], sensor, rng)


def noisy_scan(pose: FloatArray, t_s: float, exact: FloatArray, sensor: SensorParams,
               rng: np.random.Generator, angles_rad: FloatArray | None = None) -> Scan:
    """The scan of one robot (pose (3,)) from its exact ranges (N,) (`cast_rays`): Gaussian
    noise and dropout drawn from `rng` (in that order), clipped at 0 and at the sensor's range.
    `angles_rad`: the sensor's beam angles, when the caller has them already."""
    angles = sensor.angles_rad if angles_rad is None else angles_rad
    noise = rng.normal(0.0, sensor.sigma_m, size=angles.shape) if sensor.sigma_m > 0 else 0.0
    dropped = rng.random(angles.shape) < sensor.dropout if sensor.dropout > 0 else False
    measured = np.maximum(exact + noise, 0.0)
    hit = np.isfinite(exact) & (measured < sensor.range_max_m) & ~np.asarray(dropped)
    ranges = np.where(hit, measured, sensor.range_max_m)
    return Scan(t_s=t_s, pose=np.asarray(pose, dtype=np.float64).copy(), angles_rad=angles,
                ranges_m=ranges, hit=np.asarray(hit, dtype=bool), range_max_m=sensor.range_max_m,
                sigma_m=sensor.sigma_m)


def moved_shapes(initial: Shapes, motions: tuple[tuple[int, str, int, Motion], ...],
                 t_s: float) -> tuple[Shapes, dict[int, FloatArray]]:
    """Shapes at time t from their initial ones. `motions` lists (batch row, "ellipse" or
    "polygon", index, Motion) of the moving obstacles only. Returns the shapes and each moving
    obstacle's velocity by its id."""
    if not motions:
        return initial, {}
    ellipses = initial.ellipses.copy()
    polygons = initial.polygons.copy()
    velocities: dict[int, FloatArray] = {}
    for row, kind, index, motion in motions:
        offset, velocity = motion.offset_and_velocity(t_s)
        if kind == "ellipse":
            ellipses[row, index, :2] += offset
            velocities[int(initial.ellipse_ids[row, index])] = velocity
        else:
            polygons[row, index] += offset
            velocities[int(initial.polygon_ids[row, index])] = velocity
    return replace(initial, ellipses=ellipses, polygons=polygons), velocities
