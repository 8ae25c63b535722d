"""Frame drawing: the world->pixel map, where the robot is drawn, determinism, caching, and
live (incremental, any topic interleaving) against offline (MCAP) folding."""

from __future__ import annotations

import math
import random
from pathlib import Path

import numpy as np
import pytest

from services.bus import messages as m
from services.render.frame import (
    FOLDED,
    FrameCache,
    Snapshot,
    SnapshotBuilder,
    Style,
    View,
    render_frame,
    world_to_pixel,
)
from services.render.replay import read_log
from services.render.sequence import FrameSequencer
from services.render.video import FrameClock


def _pose(x: float, y: float, theta: float = 0.0, t: float = 0.0) -> m.Pose:
    return m.Pose(stamp_s=t, seq=0, tick=0, x_m=x, y_m=y, theta_rad=theta, v_m_s=0.0,
                  w_rad_s=0.0)


def test_world_to_pixel_analytic() -> None:
    view = View(200, 100, 1.0, 2.0, 10.0)
    px = world_to_pixel([[1.0, 2.0], [3.0, 2.0], [1.0, 5.0], [-1.0, -1.0]], view)
    # Centre at ((W-1)/2, (H-1)/2); +x right, +y up (rows decrease).
    np.testing.assert_allclose(px, [[99.5, 49.5], [119.5, 49.5], [99.5, 19.5], [79.5, 79.5]])


def test_view_fit_shows_the_bounds() -> None:
    view = View.fit((0.0, 0.0, 20.0, 10.0), 400, 400, margin_px=0)
    corners = world_to_pixel([[0.0, 0.0], [20.0, 10.0]], view)
    assert view.px_per_m == pytest.approx(20.0)  # the 20 m side fills the 400 px
    np.testing.assert_allclose(corners, [[-0.5, 299.5], [399.5, 99.5]])


@pytest.mark.parametrize(("x", "y"), [(3.0, -2.0), (-4.0, -3.5)])
def test_robot_drawn_where_its_pose_says(x: float, y: float) -> None:
    style = Style()
    view = View(200, 200, 0.0, 0.0, 20.0)
    # theta = 0: the heading line runs along the centre row, so the pixels 3 px above and
    # below the centre (inside the 6 px disc) are pure robot colour.
    img = render_frame(Snapshot(t_s=0.0, pose=_pose(x, y)), view, style)
    col, row = world_to_pixel([x, y], view)
    r, c = round(row), round(col)
    assert tuple(img[r - 3, c]) == style.robot
    assert tuple(img[r + 3, c]) == style.robot
    # Its mirror image across the x axis (a flipped y) is not the robot.
    mcol, mrow = world_to_pixel([x, -y], view)
    assert tuple(img[round(mrow) - 3, round(mcol)]) != style.robot
    # Outside the disc (radius 0.3 m = 6 px) the robot colour is gone.
    assert tuple(img[r - 9, c]) != style.robot


def test_collision_is_unmistakable() -> None:
    style = Style()
    view = View(200, 200, 0.0, 0.0, 20.0)
    ok = render_frame(Snapshot(t_s=1.0, pose=_pose(0, 0)), view, style)
    hit = render_frame(Snapshot(t_s=1.0, pose=_pose(0, 0), collision_t_s=0.5), view, style)
    border = hit[:5, :, :].reshape(-1, 3)
    assert np.all(border == style.robot_collided)  # a red frame around the whole image
    assert not np.any(np.all(ok[:5].reshape(-1, 3) == style.robot_collided, axis=1))


def _frames(items: list[tuple[str, m.Message]], n_ticks: int) -> list[np.ndarray]:
    seq = FrameSequencer(SnapshotBuilder(), FrameClock(20.0), 320, 320)
    out = []
    for name, msg in items:
        seq.push(name, msg)
        out += [img for _, img in seq.due()]
    return out + [img for _, img in seq.flush()]


def _head(items: list[tuple[str, m.Message]], t_max: float) -> list[tuple[str, m.Message]]:
    return [(n, x) for n, x in items if x.stamp_s <= t_max]


def test_same_messages_same_frames(recorded_run) -> None:  # type: ignore[no-untyped-def]
    items = _head(recorded_run[2], 6.0)
    a, b = _frames(items, 120), _frames(items, 120)
    assert len(a) == len(b) == 121  # 0.00 .. 6.00 s at 20 fps
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    # Frames do change over time (a test on constant frames would prove nothing).
    assert not np.array_equal(a[0], a[-1])


def test_cached_frames_equal_uncached(recorded_run) -> None:  # type: ignore[no-untyped-def]
    builder = SnapshotBuilder()
    for name, msg in _head(recorded_run[2], 8.0):
        builder.push(name, msg)
    cache = FrameCache()
    for t in np.arange(0.0, 8.0, 0.5):
        snap = builder.snapshot(float(t))
        view = View.fit(snap.bounds or (0, 0, 20, 20), 320, 320)
        cached = render_frame(snap, view, Style(), cache)
        fresh = render_frame(snap, view, Style())
        assert np.array_equal(cached, fresh), f"cached frame differs at t = {t}"


def test_live_incremental_equals_offline_mcap(recorded_run, run_mcap: Path) -> None:  # type: ignore[no-untyped-def]
    t_max = 10.0
    offline = _frames([(n, x) for _, n, x in read_log(run_mcap, None, FOLDED)
                       if x.stamp_s <= t_max], 200)
    # Live: the same messages, but the topics of each tick arrive in a random order (as
    # they may over Zenoh), one at a time.
    rng = random.Random(1)
    by_tick: dict[float, list[tuple[str, m.Message]]] = {}
    for n, x in _head(recorded_run[2], t_max):
        by_tick.setdefault(x.stamp_s, []).append((n, x))
    live_items = []
    for t in sorted(by_tick):
        group = by_tick[t]
        rng.shuffle(group)
        live_items += group
    live = _frames(live_items, 200)
    assert len(live) == len(offline) == 201
    diff = [i for i, (a, b) in enumerate(zip(live, offline, strict=True))
            if not np.array_equal(a, b)]
    assert diff == []


def test_snapshot_is_latest_at_or_before() -> None:
    b = SnapshotBuilder()
    for i in range(5):
        b.push("pose", _pose(float(i), 0.0, t=0.1 * i))
    assert b.snapshot(0.25).pose.x_m == 2.0  # type: ignore[union-attr]
    assert b.snapshot(0.3).pose.x_m == 3.0  # type: ignore[union-attr]
    assert [p[0] for p in b.snapshot(0.3).trail] == [0.0, 1.0, 2.0, 3.0]
    with pytest.raises(ValueError, match="forward"):
        b.snapshot(0.1)


def test_planned_track_appears_when_avoidance_starts(recorded_run) -> None:  # type: ignore[no-untyped-def]
    b = SnapshotBuilder()
    items = recorded_run[2]
    for name, msg in items:
        b.push(name, msg)
    navs = [x for n, x in items if n == "nav_state"]
    first = next(x for x in navs if x.controller == "avoidance")
    before = b.snapshot(first.stamp_s - 0.05)
    at = b.snapshot(first.stamp_s)
    assert before.planned == ()
    assert at.planned_id == first.avoided_id and len(at.planned) > 10
    # The track starts at the robot and ends on the limit cycle (attractive-phase ellipse).
    track = np.asarray(at.planned)
    assert math.dist(track[0], (at.pose.x_m, at.pose.y_m)) < 1e-9  # type: ignore[union-attr]
    ell = next(t.ellipse for t in at.perceived.tracks if t.id == first.avoided_id)  # type: ignore[union-attr]
    h, k, a, bb, om = ell
    a, bb = a + 0.6 - 0.1, bb + 0.6 - 0.1
    dx, dy = track[-1, 0] - h, track[-1, 1] - k
    xs, ys = math.cos(om) * dx + math.sin(om) * dy, -math.sin(om) * dx + math.cos(om) * dy
    assert (xs / a) ** 2 + (ys / bb) ** 2 == pytest.approx(1.0, abs=0.05)


def test_frames_start_with_the_run_not_with_the_first_pose() -> None:
    """MAVLink mode: the bridge publishes the vehicle's pose from its start (through the EKF
    wait); the world sets the goal when it places the scenario. Frames start at the goal.
    A simulated world's goal is stamped 0, so there the first pose starts the frames."""
    clock = FrameClock(20.0)
    seq = FrameSequencer(SnapshotBuilder(), clock, 64, 64)
    for i in range(200):  # 10 s of poses before the run
        seq.push("pose", _pose(0.0, 0.0, t=1000.0 + 0.05 * i))
    assert seq.next_instant() is None  # no goal yet: no frame
    seq.push("goal", m.Goal(stamp_s=1010.0, seq=0, x_m=5.0, y_m=5.0, radius_m=0.2))
    assert seq.next_instant() == pytest.approx(1010.0)
    sim = FrameSequencer(SnapshotBuilder(), clock, 64, 64)
    sim.push("goal", m.Goal(stamp_s=0.0, seq=0, x_m=5.0, y_m=5.0, radius_m=0.2))
    sim.push("pose", _pose(0.0, 0.0, t=0.0))
    assert sim.next_instant() == 0.0
    poses_only = FrameSequencer(SnapshotBuilder(), clock, 64, 64)  # a log without its goal
    poses_only.push("pose", _pose(0.0, 0.0, t=2.0))
    poses_only.push("pose", _pose(0.0, 0.0, t=2.1))
    assert [t for t, _ in poses_only.flush()] == pytest.approx([2.0, 2.05, 2.1])
