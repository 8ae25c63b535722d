"""Top-down frames of an lcnav run: a pure function from a state snapshot to an image.

Three pieces, kept apart so the live renderer (Zenoh) and the offline one (MCAP) produce the
same frames from the same messages:

* `View` and `world_to_pixel`: the world (ENU, metres) -> pixel mapping, y up on screen;
* `Snapshot` and `SnapshotBuilder`: the builder folds messages in stamp order and answers
  "what was the latest Pose/Truth/Obstacles/NavState/Scan/Goal at or before sim time t",
  plus the trail, the planned limit-cycle track, recent switch events and collisions;
* `render_frame(snapshot, view, style, cache)`: draws it with OpenCV into an (H, W, 3) uint8
  BGR image. `FrameCache` only skips redrawing what has not changed (the static layer and the
  trail); a cached frame is pixel-identical to an uncached one (tested).

The builder is pure bookkeeping over messages: it never looks at a clock, so feeding it the
same messages and asking for the same instants gives the same snapshots.
"""

from __future__ import annotations

import bisect
import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from lcnav_core.limit_cycle import field as lc_field
from lcnav_core.limit_cycle import planned_track
from lcnav_core.navigator import CONTROLLER_NAMES, NavigatorParams
from services.bus import messages as msgs

__all__ = [
    "FrameCache",
    "NavGeometry",
    "Snapshot",
    "SnapshotBuilder",
    "Style",
    "View",
    "render_frame",
    "view_for",
    "world_to_pixel",
]

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]

# Fixed-point drawing: OpenCV takes integer pixel coordinates with `SHIFT` fractional bits,
# which keeps thin anti-aliased lines from wobbling by a pixel between frames.
SHIFT = 4
_ONE = 1 << SHIFT


# ---------------------------------------------------------------------------------------------
# World -> pixel.


@dataclass(frozen=True)
class View:
    """A square-pixel window on the world: `centre_m` is drawn at the image centre, with
    `px_per_m` pixels per metre; x right, y up on screen (image rows grow downwards)."""

    width_px: int
    height_px: int
    centre_x_m: float
    centre_y_m: float
    px_per_m: float

    def __post_init__(self) -> None:
        if self.width_px < 16 or self.height_px < 16:
            raise ValueError(f"a frame must be at least 16x16 pixels, got "
                             f"{self.width_px}x{self.height_px}")
        if not (math.isfinite(self.px_per_m) and self.px_per_m > 0):
            raise ValueError(f"px_per_m must be a positive number, got {self.px_per_m}")

    @staticmethod
    def fit(bounds: tuple[float, float, float, float], width_px: int, height_px: int,
            margin_px: int = 24) -> View:
        """The view showing `bounds` = (x_min, y_min, x_max, y_max) whole, centred."""
        x0, y0, x1, y1 = bounds
        span_x, span_y = max(x1 - x0, 1e-6), max(y1 - y0, 1e-6)
        scale = min((width_px - 2 * margin_px) / span_x, (height_px - 2 * margin_px) / span_y)
        return View(width_px, height_px, 0.5 * (x0 + x1), 0.5 * (y0 + y1), scale)

    @staticmethod
    def follow(x_m: float, y_m: float, span_m: float, width_px: int, height_px: int) -> View:
        """A view centred on (x_m, y_m) showing `span_m` metres across the shorter side."""
        return View(width_px, height_px, x_m, y_m, min(width_px, height_px) / span_m)


def world_to_pixel(
    points_m: FloatArray | Sequence[float] | Sequence[Sequence[float]], view: View
) -> FloatArray:
    """World points (..., 2) in metres -> pixel coordinates (..., 2) as (column, row), floats.

    Pixel centres are at integer coordinates: the world point `view.centre` maps to
    ((W - 1)/2, (H - 1)/2) and +y goes up the image.
    """
    p = np.asarray(points_m, dtype=np.float64)
    col = (p[..., 0] - view.centre_x_m) * view.px_per_m + 0.5 * (view.width_px - 1)
    row = 0.5 * (view.height_px - 1) - (p[..., 1] - view.centre_y_m) * view.px_per_m
    return np.stack([col, row], axis=-1)


def _fixed(points_px: FloatArray) -> NDArray[np.int32]:
    """Pixel floats -> OpenCV fixed point (SHIFT fractional bits), clipped to stay in int32."""
    return np.clip(np.round(points_px * _ONE), -2**28, 2**28).astype(np.int32)


# ---------------------------------------------------------------------------------------------
# Snapshot and builder.


@dataclass(frozen=True)
class NavGeometry:
    """What the renderer needs to know of the navigator to draw its constructions: the
    ellipse of influence adds `influence_m` (R_R + Margin) to each axis; the attractive limit
    cycle is the EI minus `xi_m`; `mu` and `form` select the field (lcnav_core.limit_cycle)."""

    robot_radius_m: float = 0.3
    influence_m: float = 0.6
    xi_m: float = 0.1
    mu: float = 1.0
    form: str = "elliptic"
    v_max_m_s: float = 1.0

    @staticmethod
    def from_params(p: NavigatorParams) -> NavGeometry:
        return NavGeometry(p.robot_radius_m, p.influence_m, p.xi_m, p.mu, p.cycle_field,
                           p.v_max_m_s)


TrailPoint = tuple[float, float, int]  # x_m, y_m, controller code (-1 unknown)
CONTROLLER_CODES = {name: i for i, name in enumerate(CONTROLLER_NAMES)}
CONTROLLER_CODES["stopped"] = len(CONTROLLER_NAMES)


@dataclass(frozen=True)
class Snapshot:
    """The state drawn in one frame: the latest message of each kind stamped at or before
    `t_s` (None when none yet), the trail so far, the planned track of the current avoidance,
    the switch events of the last `flash_s`, and the collision time if the robot collided."""

    t_s: float
    pose: msgs.Pose | None = None
    truth: msgs.Truth | None = None
    estimated: msgs.Obstacles | None = None  # latest Obstacles with source "estimated"
    perceived: msgs.Obstacles | None = None  # latest Obstacles of either source
    nav: msgs.NavState | None = None
    scan: msgs.Scan | None = None
    goal: msgs.Goal | None = None
    trail: tuple[TrailPoint, ...] = ()
    planned: tuple[tuple[float, float], ...] = ()
    planned_id: int = -1
    recent_events: tuple[tuple[float, tuple[str, ...]], ...] = ()
    collision_t_s: float | None = None
    last_world_event: tuple[float, str, str] | None = None  # stamp, kind, detail
    bounds: tuple[float, float, float, float] | None = None  # frozen at the first pose
    geometry: NavGeometry = field(default_factory=NavGeometry)

    @property
    def target(self) -> tuple[float, float, float] | None:
        """The target (x, y, radius): the goal topic if any, else the world's truth."""
        if self.goal is not None:
            return (self.goal.x_m, self.goal.y_m, self.goal.radius_m)
        if self.truth is not None:
            return tuple(self.truth.target)  # type: ignore[return-value]
        return None


STAMP_TOLERANCE_S = 1e-9
"""Stamps this close after a frame's instant count as at it (float noise in tick * dt)."""

# Topic names the builder folds; anything else is ignored (cmd_vel, stats, vehicle_status).
FOLDED = ("goal", "truth", "obstacles", "scan", "pose", "nav_state", "events")
# Messages with equal stamps are folded in this topic order (then in arrival order), so
# the way topics interleave on the bus or in a log cannot change a frame: the world's
# messages of tick k first, then the navigator's answer to them.
_PRIORITY = {name: i for i, name in enumerate(FOLDED)}


class SnapshotBuilder:
    """Folds lcnav messages in stamp order and hands out `Snapshot`s at given instants.

    `push(name, msg)` queues a message (name = topic name under ``lcnav/<robot>/``, e.g.
    ``"pose"``); `snapshot(t_s)` applies, in (stamp, topic, arrival) order, every queued message
    stamped at or before `t_s` and returns the state at `t_s`. Instants must not go backwards.
    Messages stamped before the last snapshot's instant are applied at the next one (they were
    late) and counted in `late`, so a live renderer that lags still renders in order.

    The arena bounds drawn by a fitted view are frozen at the first snapshot that has a pose,
    from what is known then (true obstacles, target, pose), so that the view never jumps.
    """

    def __init__(self, geometry: NavGeometry | None = None, flash_s: float = 0.6,
                 bounds: tuple[float, float, float, float] | None = None,
                 planned_duration_s: float = 12.0, scan: bool = True) -> None:
        self.geometry = geometry or NavGeometry()
        self.flash_s = flash_s
        self.planned_duration_s = planned_duration_s
        self.keep_scan = scan
        self._queue: list[tuple[float, int, int, str, Any]] = []
        self._arrival = 0
        self._goal_key: tuple[float, float, float] | None = None
        self._t = -math.inf
        self.late = 0
        self._state = Snapshot(t_s=-math.inf, bounds=bounds, geometry=self.geometry)
        self._trail: list[TrailPoint] = []
        self._events: list[tuple[float, tuple[str, ...]]] = []
        self.first_stamp_s: float | None = None  # of the first pose
        self.goal_stamp_s: float | None = None  # of the first goal
        self.last_stamp_s = -math.inf

    def push(self, name: str, msg: msgs.Message) -> None:
        """Queue one decoded message of topic `name` for folding."""
        if name not in FOLDED or (name == "scan" and not self.keep_scan):
            return
        if isinstance(msg, msgs.Goal):
            # The world repeats the goal at 1 Hz for late joiners, stamped when it was set: a
            # repeat changes nothing and is not a late message.
            key = (msg.x_m, msg.y_m, msg.radius_m)
            if key == self._goal_key:
                return
            self._goal_key = key
        stamp = float(msg.stamp_s)
        if stamp < self._t - STAMP_TOLERANCE_S:
            self.late += 1
        if name == "pose" and (self.first_stamp_s is None or stamp < self.first_stamp_s):
            self.first_stamp_s = stamp
        if name == "goal" and self.goal_stamp_s is None:
            self.goal_stamp_s = stamp
        self.last_stamp_s = max(self.last_stamp_s, stamp)
        heapq.heappush(self._queue, (stamp, _PRIORITY[name], self._arrival, name, msg))
        self._arrival += 1

    @property
    def start_stamp_s(self) -> float | None:
        """Where frames start: the first pose, or the goal if it came later. A simulated world
        sets its goal at t = 0, so that is its first pose; in MAVLink mode the bridge publishes
        the vehicle's pose from the start (the EKF wait included) and the world sets the goal
        when it places the scenario, armed: the video starts with the run."""
        if self.first_stamp_s is None or self.goal_stamp_s is None:
            return None
        return max(self.first_stamp_s, self.goal_stamp_s)

    @property
    def pending(self) -> int:
        """Messages queued and not yet folded."""
        return len(self._queue)

    def snapshot(self, t_s: float) -> Snapshot:
        """The state at sim time `t_s` (>= every earlier call's)."""
        if t_s < self._t:
            raise ValueError(f"snapshots must go forward in time: asked for t = {t_s} s after "
                             f"t = {self._t} s")
        self._t = t_s
        s = self._state
        # A 1 ns tolerance: a stamp computed as 3 * 0.1 belongs to the frame at 0.3 s.
        while self._queue and self._queue[0][0] <= t_s + STAMP_TOLERANCE_S:
            _, _, _, name, msg = heapq.heappop(self._queue)
            s = self._apply(s, name, msg)
        cut = bisect.bisect_left([e[0] for e in self._events], t_s - self.flash_s)
        del self._events[:cut]
        if s.bounds is None and s.pose is not None:
            s = replace(s, bounds=self._bounds(s))
        self._state = replace(s, t_s=t_s, trail=tuple(self._trail),
                              recent_events=tuple(self._events))
        return self._state

    def _apply(self, s: Snapshot, name: str, msg: Any) -> Snapshot:
        if name == "pose":
            code = CONTROLLER_CODES.get(s.nav.controller, -1) if s.nav is not None else -1
            self._trail.append((msg.x_m, msg.y_m, code))
            return replace(s, pose=msg)
        if name == "truth":
            return replace(s, truth=msg)
        if name == "obstacles":
            if msg.source == "estimated":
                return replace(s, estimated=msg, perceived=msg)
            return replace(s, perceived=msg)
        if name == "scan":
            return replace(s, scan=msg)
        if name == "goal":
            return replace(s, goal=msg)
        if name == "events":
            if msg.kind in ("collision", "struck_while_stopped") and s.collision_t_s is None:
                s = replace(s, collision_t_s=msg.stamp_s)
            return replace(s, last_world_event=(msg.stamp_s, msg.kind, msg.detail))
        # nav_state
        if msg.events:
            self._events.append((msg.stamp_s, tuple(msg.events)))
        return self._planned(replace(s, nav=msg), s.nav, msg)

    def _planned(self, s: Snapshot, prev: msgs.NavState | None, nav: msgs.NavState) -> Snapshot:
        """Integrate the planned limit-cycle track when an obstacle starts being avoided
        (the paper's dashed "planned track"); keep it while that obstacle stays avoided."""
        if nav.controller != "avoidance" or nav.avoided_id < 0:
            return replace(s, planned=(), planned_id=-1) if s.planned_id != -1 else s
        starting = (prev is None or prev.controller != "avoidance"
                    or prev.avoided_id != nav.avoided_id)
        if not starting or s.pose is None:
            return s
        ellipse = _obstacle_ellipse(s, nav.avoided_id)
        if ellipse is None:
            return replace(s, planned=(), planned_id=nav.avoided_id)
        g = self.geometry
        cycle = np.array(ellipse, dtype=np.float64)
        cycle[2:4] += g.influence_m - g.xi_m
        track = planned_track(np.array([s.pose.x_m, s.pose.y_m]), cycle, float(nav.direction),
                              g.mu, speed_m_s=g.v_max_m_s, dt_s=0.1,
                              duration_s=self.planned_duration_s, form=g.form)
        return replace(s, planned=tuple(map(tuple, track.tolist())), planned_id=nav.avoided_id)

    def _bounds(self, s: Snapshot) -> tuple[float, float, float, float]:
        pts: list[tuple[float, float]] = []
        if s.pose is not None:
            pts.append((s.pose.x_m, s.pose.y_m))
        target = s.target
        if target is not None:
            pts.append((target[0], target[1]))
        if s.truth is not None:
            for o in s.truth.obstacles:
                h, k, a = o.ellipse[0], o.ellipse[1], o.ellipse[2]
                pts += [(h - a, k - a), (h + a, k + a)]
        arr = np.asarray(pts)
        lo, hi = arr.min(axis=0) - 1.0, arr.max(axis=0) + 1.0
        # Square, at least 10 m, so short runs are not drawn absurdly zoomed in.
        span = max(float(np.max(hi - lo)), 10.0)
        c = 0.5 * (lo + hi)
        return (c[0] - span / 2, c[1] - span / 2, c[0] + span / 2, c[1] + span / 2)


def _obstacle_ellipse(s: Snapshot, track_id: int) -> tuple[float, ...] | None:
    if s.perceived is not None:
        for t in s.perceived.tracks:
            if t.id == track_id:
                return tuple(t.ellipse)
    return None


# ---------------------------------------------------------------------------------------------
# Drawing.


@dataclass(frozen=True)
class Style:
    """Colours (BGR) and sizes. `follow_span_m` is the width shown by the follow view."""

    background: tuple[int, int, int] = (250, 250, 250)
    grid: tuple[int, int, int] = (228, 228, 228)
    obstacle: tuple[int, int, int] = (90, 90, 90)
    estimated: tuple[int, int, int] = (200, 140, 0)  # blue-ish outline
    influence: tuple[int, int, int] = (170, 170, 170)
    target: tuple[int, int, int] = (60, 170, 60)
    robot: tuple[int, int, int] = (180, 60, 20)  # dark blue disc
    robot_collided: tuple[int, int, int] = (20, 20, 220)
    heading: tuple[int, int, int] = (255, 255, 255)
    planned: tuple[int, int, int] = (180, 0, 180)
    arrows: tuple[int, int, int] = (0, 130, 230)
    scan: tuple[int, int, int] = (40, 40, 230)
    trail: tuple[tuple[int, int, int], ...] = (
        (200, 120, 30),  # attraction: blue
        (20, 140, 250),  # avoidance: orange
        (60, 170, 60),  # reached: green
        (120, 120, 120),  # stopped: grey
    )
    trail_unknown: tuple[int, int, int] = (160, 160, 160)
    flash: tuple[int, int, int] = (0, 200, 255)
    text: tuple[int, int, int] = (20, 20, 20)
    hud_panel: tuple[int, int, int] = (255, 255, 255)
    follow_span_m: float = 10.0
    font_scale: float = 0.45


@dataclass
class FrameCache:
    """Reusable layers between consecutive frames (one per renderer; not thread-safe).

    The static layer (background, grid, scale bar, true obstacles, target) is redrawn when its
    inputs change; the trail is drawn incrementally onto a copy of it. Both are drawn segment
    by segment exactly as an uncached frame draws them, so frames are pixel-identical.
    """

    key: Any = None
    static: Image | None = None
    trail_layer: Image | None = None
    trail_len: int = 0
    trail_last: TrailPoint | None = None
    outlines: dict[Any, Any] = field(default_factory=dict)  # (view, ellipse) -> pixel segments


def view_for(snapshot: Snapshot, width_px: int, height_px: int, follow: bool = False,
             style: Style = Style()) -> View:
    """The view a frame of `snapshot` uses: fitted to the frozen bounds, or following the
    robot. Before any pose, a 20 m view around the origin."""
    if follow and snapshot.pose is not None:
        return View.follow(snapshot.pose.x_m, snapshot.pose.y_m, style.follow_span_m,
                           width_px, height_px)
    bounds = snapshot.bounds or (-10.0, -10.0, 10.0, 10.0)
    return View.fit(bounds, width_px, height_px)


def render_frame(snapshot: Snapshot, view: View, style: Style = Style(),
                 cache: FrameCache | None = None) -> Image:
    """Draw `snapshot` as seen through `view`: an (H, W, 3) uint8 BGR image."""
    static_key = (view, _truth_key(snapshot.truth), snapshot.target)
    if cache is not None and cache.key == static_key and cache.static is not None:
        static = cache.static
    else:
        static = _static_layer(snapshot, view, style)
        if cache is not None:
            cache.key, cache.static = static_key, static
            cache.trail_layer, cache.trail_len, cache.trail_last = None, 0, None
    img = _with_trail(static, snapshot.trail, view, style, cache)
    _draw_dynamic(img, snapshot, view, style, cache)
    return img


def _truth_key(truth: msgs.Truth | None) -> Any:
    return None if truth is None else tuple((o.ellipse, o.vertices, o.kind)
                                            for o in truth.obstacles)


def _static_layer(s: Snapshot, view: View, style: Style) -> Image:
    img = np.empty((view.height_px, view.width_px, 3), dtype=np.uint8)
    img[:] = style.background
    _draw_grid(img, view, style)
    if s.truth is not None:
        for o in s.truth.obstacles:
            if o.kind in ("rectangle", "polygon") and o.vertices:
                pts = _fixed(world_to_pixel(np.asarray(o.vertices), view))
                cv2.fillPoly(img, [pts], style.obstacle, cv2.LINE_AA, SHIFT)
            else:
                _fill_ellipse(img, o.ellipse, view, style.obstacle)
    target = s.target
    if target is not None:
        c = _fixed(world_to_pixel([target[0], target[1]], view))
        r = max(round(target[2] * view.px_per_m * _ONE), 3 * _ONE)
        cv2.circle(img, tuple(c), r, style.target, -1, cv2.LINE_AA, SHIFT)
        cv2.circle(img, tuple(c), r + 4 * _ONE, style.target, 1, cv2.LINE_AA, SHIFT)
    return img


def _nice_step(span_m: float) -> float:
    """A 1-2-5 step close to a fifth of `span_m`."""
    raw = span_m / 5.0
    mag = 10.0 ** math.floor(math.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if raw <= m * mag:
            return m * mag
    return 10.0 * mag


def _draw_grid(img: Image, view: View, style: Style) -> None:
    w, h = view.width_px, view.height_px
    span = w / view.px_per_m
    step = _nice_step(span)
    # The world window visible, then every grid line inside it.
    x_min = view.centre_x_m - 0.5 * w / view.px_per_m
    x_max = view.centre_x_m + 0.5 * w / view.px_per_m
    y_min = view.centre_y_m - 0.5 * h / view.px_per_m
    y_max = view.centre_y_m + 0.5 * h / view.px_per_m
    for gx in np.arange(math.ceil(x_min / step) * step, x_max, step):
        c = round(world_to_pixel([gx, 0.0], view)[0])
        cv2.line(img, (c, 0), (c, h - 1), style.grid, 1)
    for gy in np.arange(math.ceil(y_min / step) * step, y_max, step):
        r = round(world_to_pixel([0.0, gy], view)[1])
        cv2.line(img, (0, r), (w - 1, r), style.grid, 1)
    # Scale bar, bottom right: one grid step.
    bar_px = round(step * view.px_per_m)
    x1, y = w - 16, h - 16
    x0 = x1 - bar_px
    cv2.rectangle(img, (x0 - 6, y - 22), (x1 + 6, y + 6), style.background, -1)
    cv2.line(img, (x0, y), (x1, y), style.text, 2)
    for x in (x0, x1):
        cv2.line(img, (x, y - 5), (x, y + 5), style.text, 2)
    label = f"{step:g} m"
    (tw, _), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, style.font_scale, 1)
    cv2.putText(img, label, ((x0 + x1 - tw) // 2, y - 8), cv2.FONT_HERSHEY_SIMPLEX,
                style.font_scale, style.text, 1, cv2.LINE_AA)


def _ellipse_args(e: Sequence[float], view: View) -> tuple[tuple[int, int], tuple[int, int],
                                                          float]:
    c = _fixed(world_to_pixel([e[0], e[1]], view))
    axes = (max(round(e[2] * view.px_per_m * _ONE), 1),
            max(round(e[3] * view.px_per_m * _ONE), 1))
    # OpenCV's angle is clockwise in image coordinates: with y flipped that is -Omega.
    return (int(c[0]), int(c[1])), axes, -math.degrees(e[4])


def _fill_ellipse(img: Image, e: Sequence[float], view: View, colour: tuple[int, int, int],
                  thickness: int = -1) -> None:
    centre, axes, angle = _ellipse_args(e, view)
    cv2.ellipse(img, centre, axes, angle, 0, 360, colour, thickness, cv2.LINE_AA, SHIFT)


def _outline_ellipse(img: Image, e: Sequence[float], view: View,
                     colour: tuple[int, int, int]) -> None:
    """A 2-pixel anti-aliased outline as two 1-pixel ones, 1 px apart: OpenCV's thick
    anti-aliased ellipse costs 7x its thin one (60 vs 8 us at 800x800), and the estimates
    change every frame, so this is most of the drawing budget otherwise."""
    centre, axes, angle = _ellipse_args(e, view)
    outer = (axes[0] + _ONE, axes[1] + _ONE)
    for ax in (axes, outer):
        cv2.ellipse(img, centre, ax, angle, 0, 360, colour, 1, cv2.LINE_AA, SHIFT)


def _ellipse_points(e: Sequence[float], n: int = 72) -> FloatArray:
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    c, s = math.cos(e[4]), math.sin(e[4])
    x, y = e[2] * np.cos(t), e[3] * np.sin(t)
    return np.stack([e[0] + c * x - s * y, e[1] + s * x + c * y], axis=-1)


def _dashed_ellipse(img: Image, e: Sequence[float], view: View, colour: tuple[int, int, int],
                    cache: FrameCache | None = None) -> None:
    key = (view, tuple(e))
    segments = cache.outlines.get(key) if cache is not None else None
    if segments is None:
        pts = _fixed(world_to_pixel(_ellipse_points(e), view))
        # Every other chord of a 72-gon: a dashed outline (OpenCV has no dashed style).
        segments = list(np.stack([pts[0::2], np.roll(pts, -1, axis=0)[0::2]], axis=1))
        if cache is not None:
            if len(cache.outlines) > 512:  # estimates change every tick: bound the memo
                cache.outlines.clear()
            cache.outlines[key] = segments
    cv2.polylines(img, segments, False, colour, 1, cv2.LINE_AA, SHIFT)


def _trail_segment(img: Image, a: TrailPoint, b: TrailPoint, view: View, style: Style) -> None:
    colour = style.trail[b[2]] if 0 <= b[2] < len(style.trail) else style.trail_unknown
    p = _fixed(world_to_pixel([[a[0], a[1]], [b[0], b[1]]], view))
    cv2.line(img, tuple(p[0]), tuple(p[1]), colour, 2, cv2.LINE_AA, SHIFT)


def _with_trail(static: Image, trail: Sequence[TrailPoint], view: View, style: Style,
                cache: FrameCache | None) -> Image:
    """A copy of the static layer with the trail drawn on it, segment by segment in order."""
    start = 1
    base: Image
    if (cache is not None and cache.trail_layer is not None and 0 < cache.trail_len
            <= len(trail) and trail[cache.trail_len - 1] == cache.trail_last):
        base, start = cache.trail_layer, cache.trail_len
    else:
        base = static.copy()
    for i in range(start, len(trail)):
        _trail_segment(base, trail[i - 1], trail[i], view, style)
    if cache is not None and trail:
        cache.trail_layer, cache.trail_len, cache.trail_last = base, len(trail), trail[-1]
    return base.copy() if cache is not None else base


def _draw_dynamic(img: Image, s: Snapshot, view: View, style: Style,
                  cache: FrameCache | None) -> None:
    g = s.geometry
    # What the navigator perceives: ellipses of influence, dashed.
    if s.perceived is not None:
        for t in s.perceived.tracks:
            ei = list(t.ellipse)
            ei[2] += g.influence_m
            ei[3] += g.influence_m
            _dashed_ellipse(img, ei, view, style.influence, cache)
    # Estimated ellipses outlined, with their ids.
    if s.estimated is not None:
        for t in s.estimated.tracks:
            _outline_ellipse(img, t.ellipse, view, style.estimated)
            c = world_to_pixel([t.ellipse[0], t.ellipse[1]], view)
            cv2.putText(img, str(t.id), (int(c[0]) - 4, int(c[1]) + 4),
                        cv2.FONT_HERSHEY_SIMPLEX, style.font_scale, style.estimated, 1,
                        cv2.LINE_AA)
    if s.scan is not None:
        _draw_scan(img, s.scan, view, style)
    if len(s.planned) >= 2:
        pts = _fixed(world_to_pixel(np.asarray(s.planned), view))
        cv2.polylines(img, [pts], False, style.planned, 1, cv2.LINE_AA, SHIFT)
    if s.pose is not None:
        _draw_field(img, s, view, style)
        _draw_robot(img, s, view, style)
    _draw_hud(img, s, style)


def _draw_scan(img: Image, scan: msgs.Scan, view: View, style: Style) -> None:
    x, y, th = scan.pose
    ranges = np.array([np.nan if r is None else r for r in scan.ranges], dtype=np.float64)
    angles = th + scan.angle_min_rad + scan.angle_increment_rad * np.arange(ranges.size)
    hit = np.isfinite(ranges) & (ranges < scan.range_max_m)
    pts = np.stack([x + ranges[hit] * np.cos(angles[hit]), y + ranges[hit] * np.sin(angles[hit])],
                   axis=-1)
    for p in _fixed(world_to_pixel(pts, view)):
        cv2.circle(img, (int(p[0]), int(p[1])), 2 * _ONE, style.scan, -1, cv2.LINE_AA, SHIFT)


def _draw_field(img: Image, s: Snapshot, view: View, style: Style) -> None:
    """A 3x3 patch of unit arrows of the active set-point field around the robot: the
    limit-cycle field while avoiding (attractive-phase cycle; the repulsive growth is not
    published, so it is left out), the bearing to the target under attraction."""
    assert s.pose is not None
    nav = s.nav
    spacing = 0.6
    offsets = np.array([(i, j) for j in (-1, 0, 1) for i in (-1, 0, 1)], dtype=np.float64)
    pts = np.array([s.pose.x_m, s.pose.y_m]) + spacing * offsets
    if nav is not None and nav.controller == "avoidance":
        e = _obstacle_ellipse(s, nav.avoided_id)
        if e is None:
            return
        cycle = np.array(e, dtype=np.float64)
        cycle[2:4] += s.geometry.influence_m - s.geometry.xi_m
        f = lc_field(pts, np.broadcast_to(cycle, (len(pts), 5)), float(nav.direction),
                     s.geometry.mu, s.geometry.form)
    elif s.target is not None and (nav is None or nav.controller == "attraction"):
        f = np.array(s.target[:2]) - pts
    else:
        return
    n = np.hypot(f[:, 0], f[:, 1])
    ok = n > 1e-9
    tips = pts[ok] + 0.4 * f[ok] / n[ok, None]
    a = world_to_pixel(pts[ok], view)
    b = world_to_pixel(tips, view)
    for p, q in zip(a, b, strict=True):
        cv2.arrowedLine(img, (round(p[0]), round(p[1])),
                        (round(q[0]), round(q[1])), style.arrows, 1, cv2.LINE_AA,
                        0, 0.3)


def _draw_robot(img: Image, s: Snapshot, view: View, style: Style) -> None:
    assert s.pose is not None
    p = s.pose
    collided = s.collision_t_s is not None
    c = _fixed(world_to_pixel([p.x_m, p.y_m], view))
    r_px = max(s.geometry.robot_radius_m * view.px_per_m, 3.0)
    r = round(r_px * _ONE)
    flashing = bool(s.recent_events)
    if flashing:  # a switch event: a bright ring around the robot for flash_s
        cv2.circle(img, tuple(c), r + int(6 * _ONE), style.flash, 3, cv2.LINE_AA, SHIFT)
    cv2.circle(img, tuple(c), r, style.robot_collided if collided else style.robot, -1,
               cv2.LINE_AA, SHIFT)
    tip = _fixed(world_to_pixel([p.x_m + 0.9 * s.geometry.robot_radius_m * math.cos(p.theta_rad),
                                 p.y_m + 0.9 * s.geometry.robot_radius_m * math.sin(p.theta_rad)],
                                view))
    cv2.line(img, tuple(c), tuple(tip), style.heading, 2, cv2.LINE_AA, SHIFT)
    if collided:
        k = round(1.6 * r_px * _ONE)
        for d in ((k, k), (k, -k)):
            cv2.line(img, (int(c[0] - d[0]), int(c[1] - d[1])),
                     (int(c[0] + d[0]), int(c[1] + d[1])), style.robot_collided, 3,
                     cv2.LINE_AA, SHIFT)


_SOLIDS: dict[tuple[tuple[int, ...], tuple[int, int, int]], Image] = {}


def _solid(shape: tuple[int, ...], colour: tuple[int, int, int]) -> Image:
    """A constant image (read-only, memoised: filling one per frame costs more than the HUD)."""
    key = (shape, colour)
    img = _SOLIDS.get(key)
    if img is None:
        img = np.empty(shape, dtype=np.uint8)
        img[:] = colour
        img.setflags(write=False)
        _SOLIDS[key] = img
    return img


def _fmt(value: float | None, unit: str = "", digits: int = 3) -> str:
    return "-" if value is None else f"{value:+.{digits}f}{unit}"


def _draw_hud(img: Image, s: Snapshot, style: Style) -> None:
    nav = s.nav
    pose = s.pose
    direction = {1: "clockwise", -1: "counter-clockwise", 0: "none"}
    lines = [f"t = {s.t_s:7.2f} s" if math.isfinite(s.t_s) else "t = -"]
    v = nav.v_m_s if nav is not None else (pose.v_m_s if pose is not None else None)
    w = nav.w_rad_s if nav is not None else (pose.w_rad_s if pose is not None else None)
    lines += [f"v   {_fmt(v, ' m/s')}", f"w   {_fmt(w, ' rad/s')}"]
    if nav is not None:
        lines += [
            f"G_v {_fmt(nav.G_v)}", f"G_w {_fmt(nav.G_w)}", f"T   {nav.T_s:.3f} s",
            f"V   {nav.V:.4f}", f"controller {nav.controller}",
            f"phase {nav.phase}" + (f"  obstacle {nav.avoided_id}" if nav.avoided_id >= 0 else ""),
            f"direction {direction.get(nav.direction, '?')}",
        ]
        if nav.filter != "none":  # the safety layer changed the command (lcnav_core.safety)
            lines.append(f"safety {nav.filter}: dv {_fmt(nav.v_m_s - nav.v_unfiltered_m_s)} "
                         f"dw {_fmt(nav.w_rad_s - nav.w_unfiltered_rad_s, digits=2)}")
        if nav.stop_reason:
            lines.append(f"stop: {nav.stop_reason}")
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, style.font_scale
    line_h = round(22 * scale / 0.45)
    width = round(230 * scale / 0.45)
    # A light panel under the text so it stays readable over obstacles and trail.
    panel = img[6:10 + line_h * len(lines), 6:6 + width]
    cv2.addWeighted(panel, 0.3, _solid(panel.shape, style.hud_panel), 0.7, 0.0, dst=panel)
    for i, text in enumerate(lines):
        cv2.putText(img, text, (12, 6 + line_h * (i + 1) - 6), font, scale, style.text, 1,
                    cv2.LINE_AA)
    h, w_px = img.shape[:2]
    if s.recent_events:
        names = sorted({n for _, ev in s.recent_events for n in ev})
        banner = "SWITCH: " + ", ".join(n.replace("_", " ") for n in names)
        cv2.rectangle(img, (0, h - 34), (w_px - 1, h - 1), style.flash, -1)
        cv2.putText(img, banner, (10, h - 11), font, scale * 1.2, style.text, 1, cv2.LINE_AA)
    if s.collision_t_s is not None:
        # Unmistakable: a thick red border and a banner that stays for the rest of the video.
        cv2.rectangle(img, (0, 0), (w_px - 1, h - 1), style.robot_collided, 10)
        text = f"COLLISION at t = {s.collision_t_s:.2f} s"
        (tw, th), _ = cv2.getTextSize(text, font, 1.0, 2)
        x0 = (w_px - tw) // 2
        cv2.rectangle(img, (x0 - 10, 14), (x0 + tw + 10, 24 + th), style.robot_collided, -1)
        cv2.putText(img, text, (x0, 18 + th), font, 1.0, (255, 255, 255), 2, cv2.LINE_AA)
    elif s.last_world_event is not None and s.last_world_event[1] in ("reached", "timeout"):
        text = s.last_world_event[1].upper()
        cv2.putText(img, text, (w_px // 2 - 60, 40), font, 1.0, style.target, 2, cv2.LINE_AA)
