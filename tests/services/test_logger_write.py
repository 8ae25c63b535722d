"""The logger's write path in this process (no Zenoh): its MCAP writer, the Foxglove /viz
messages it derives, and what its stats say.

Oracles: mcap's stock ``Writer`` (the logger's one-function ``add_message`` must give the same
bytes for any sequence of messages, hypothesis); hand-derived geometry; the Foxglove JSON
Schemas (every derived message validates); a fresh ``Viz`` (a scene built from cached entities
is byte for byte the one built from nothing); the message's own numbers (the LaserScan's
ranges are the Scan's, no return shown beyond range_max).
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from services.bus import convert, topics
from services.bus import messages as m
from services.record import foxglove, mcap_writer, recorder
from tests.services.test_messages import _validate

T0 = 1_700_000_000_000_000_000  # a receive time (ns)
S = 1_000_000_000


def _write_all(cls: type[Writer], ops: list[tuple[Any, ...]], chunk_size: int) -> bytes:
    out = io.BytesIO()
    w = cls(out, chunk_size=chunk_size, compression=CompressionType.LZ4)
    w.start(profile="", library="t")
    sid = w.register_schema("s", "jsonschema", b"{}")
    for op in ops:
        if op[0] == "channel":
            w.register_channel(topic=op[1], message_encoding="json", schema_id=sid)
        elif op[0] == "flush":
            w.flush()
        else:
            _, cid, log_ns, data, pub_ns, seq = op
            w.add_message(cid, log_time=log_ns, data=data, publish_time=pub_ns, sequence=seq)
    w.finish()
    return out.getvalue()


_message = st.tuples(st.just("message"), st.integers(1, 3), st.integers(0, 2**63),
                     st.binary(max_size=300), st.integers(0, 2**63), st.integers(0, 2**32 - 1))


@settings(max_examples=60, deadline=None)
@given(ops=st.lists(st.one_of(_message, st.just(("flush",))), max_size=60),
       chunk_size=st.sampled_from([64, 1024, 64 * 1024]))
def test_the_fast_add_message_writes_the_bytes_of_the_stock_one(
        ops: list[tuple[Any, ...]], chunk_size: int) -> None:
    ops = [("channel", "a"), ("channel", "b"), ("channel", "c"), *ops]
    fast = mcap_writer.McapWriter
    assert fast(io.BytesIO())._fast  # the fast path is in use with this mcap version
    assert _write_all(fast, ops, chunk_size) == _write_all(Writer, ops, chunk_size)


# ---------------------------------------------------------------------------------------------
# Foxglove messages.


def _valid(derived: foxglove.Derived) -> list[tuple[str, dict[str, Any]]]:
    """(topic, body) of each derived message, each checked against its Foxglove schema."""
    out = []
    for topic, schema, data in derived:
        body = json.loads(data)
        assert _validate(foxglove.FOXGLOVE_SCHEMAS[schema], body) == [], (topic, body)
        out.append((topic, body))
    return out


def _derive(viz: foxglove.Viz, msg: m.Message, t_ns: int) -> list[tuple[str, dict[str, Any]]]:
    return _valid(viz.derive("r1", msg, t_ns, msg.encode()))


def _truth(dx: float = 0.0) -> m.Truth:
    return m.Truth(stamp_s=0.0, seq=0, tick=0, target=(5.0, 5.0, 0.2), obstacles=[
        m.TruthObstacle(id=1, kind="circle", ellipse=(1 + dx, 1, 0.5, 0.5, 0)),
        m.TruthObstacle(id=2, kind="rectangle", ellipse=(3, 1, 1.2, 0.8, 0.1),
                        vertices=[(2, 0.5), (4, 0.5), (4, 1.5), (2, 1.5)])])


def test_a_scene_is_written_when_it_changes_and_once_a_second_while_it_does_not() -> None:
    viz = foxglove.Viz(recorder.LoggerParams())
    written = []
    for i in range(30):  # 20 Hz, 1.5 s: the world does not move, then obstacle 1 does
        t_ns = T0 + i * S // 20
        for topic, body in _derive(viz, _truth(dx=0.0 if i < 25 else 0.01 * i), t_ns):
            assert topic == "/viz/r1/truth"
            written.append((i, body))
    # first, refreshed after SCENE_REFRESH_S (1 s = 20 ticks), then every change (25..29)
    assert [i for i, _ in written] == [0, 20, 25, 26, 27, 28, 29]
    for i, body in written:
        t_ns = T0 + i * S // 20
        stamp = {"sec": t_ns // S, "nsec": t_ns % S}
        assert body["deletions"] == [{"timestamp": stamp, "type": 1, "id": ""}]
        assert [e["id"] for e in body["entities"]] == ["truth/1", "truth/2", "target"]
        assert all(e["timestamp"] == stamp for e in body["entities"])
        circle = body["entities"][0]["cylinders"][0]
        assert circle["pose"]["position"]["x"] == pytest.approx(1 + (0.01 * i if i >= 25 else 0))
        assert (circle["size"]["x"], circle["size"]["y"]) == (1.0, 1.0)
    rect = written[0][1]["entities"][1]["lines"][0]
    assert [(p["x"], p["y"]) for p in rect["points"]] == [(2, 0.5), (4, 0.5), (4, 1.5), (2, 1.5)]
    # Built from cached entities, the refresh is byte for byte a scene built from nothing.
    t20 = T0 + 20 * S // 20
    fresh = foxglove.Viz(recorder.LoggerParams())
    t = t20 + 2 * S
    assert viz.derive("r1", _truth(), t, b"") == fresh.derive("r1", _truth(), t, b"")


def test_obstacles_and_their_ellipses_of_influence() -> None:
    viz = foxglove.Viz(recorder.LoggerParams(robot_radius_m=0.25, margin_m=0.35))
    h, k, A, B, om = 1.0, 2.0, 0.8, 0.4, 0.3
    track = convert.track_msg(5, [h, k, A, B, om], (0.0, 0.0), n_points=9, last_seen_s=1.0)
    msg = m.Obstacles(stamp_s=0.0, seq=0, tick=0, source="estimated", tracks=[track])
    got = dict(_derive(viz, msg, T0))
    assert set(got) == {"/viz/r1/obstacles", "/viz/r1/influence"}
    (est,) = got["/viz/r1/obstacles"]["entities"]
    assert est["id"] == "estimated/5"
    cyl = est["cylinders"][0]
    assert (cyl["size"]["x"], cyl["size"]["y"]) == pytest.approx((2 * A, 2 * B))
    assert cyl["pose"]["orientation"]["z"] == pytest.approx(math.sin(om / 2))
    (ei,) = got["/viz/r1/influence"]["entities"]
    pts = ei["lines"][0]["points"]
    assert ei["id"] == "ei/5" and len(pts) == 48 and ei["lines"][0]["type"] == 1  # a loop
    g = 0.25 + 0.35
    # angle 0 lies on the major axis, angle pi/2 (point 12 of 48) on the minor one
    assert (pts[0]["x"], pts[0]["y"]) == pytest.approx(
        (h + (A + g) * math.cos(om), k + (A + g) * math.sin(om)))
    assert (pts[12]["x"], pts[12]["y"]) == pytest.approx(
        (h - (B + g) * math.sin(om), k + (B + g) * math.cos(om)))
    # Only what is drawn counts as a change: a new covariance or fit alone redraws nothing.
    refit = convert.track_msg(5, [h, k, A, B, om], (0.0, 0.0), n_points=30, last_seen_s=1.05)
    assert viz.derive("r1", msg.__class__(stamp_s=0.05, seq=1, tick=1, source="estimated",
                                          tracks=[refit]), T0 + S // 20, b"") == []
    moved = convert.track_msg(5, [h + 0.1, k, A, B, om], (0.0, 0.0))
    again = _derive(viz, m.Obstacles(stamp_s=0.1, seq=2, tick=2, source="estimated",
                                     tracks=[moved]), T0 + S // 10)
    assert [t for t, _ in again] == ["/viz/r1/obstacles", "/viz/r1/influence"]


def test_the_laser_scan_has_the_scans_numbers_and_no_return_beyond_range() -> None:
    ranges = [1.0, None, 3.5, 0.2, 1 / 3, None]
    scan = m.Scan(stamp_s=0.0, seq=0, tick=0, pose=(0.0, 0.0, 0.0), angle_min_rad=-3.0,
                  angle_increment_rad=0.1, range_max_m=4.0, ranges=ranges)
    ((topic, body),) = _derive(foxglove.Viz(recorder.LoggerParams()), scan, T0 + 123)
    assert topic == "/viz/r1/scan" and body["frame_id"] == "base_link"
    assert body["timestamp"] == {"sec": T0 // S, "nsec": 123}
    assert body["ranges"] == [r if r is not None else 8.0 for r in ranges]
    assert body["start_angle"] == -3.0 and body["end_angle"] == pytest.approx(-3.0 + 0.5)


def test_pose_transform_and_trail() -> None:
    viz = foxglove.Viz(recorder.LoggerParams(trail_points=3))
    trails = []
    for i in range(12):  # 10 Hz: the trail at most every TRAIL_PERIOD_S (0.5 s)
        pose = m.Pose(stamp_s=0.1 * i, seq=i, tick=i, x_m=0.5 * i, y_m=-1.0, theta_rad=0.4,
                      v_m_s=0.5, w_rad_s=0.0, frame_id="map")
        got = dict(_derive(viz, pose, T0 + i * S // 10))
        tf, p = got["/viz/r1/tf"], got["/viz/r1/pose"]
        assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("map", "base_link")
        assert tf["translation"] == {"x": 0.5 * i, "y": -1.0, "z": 0.0}
        assert tf["rotation"]["z"] == pytest.approx(math.sin(0.2))
        assert tf["rotation"]["w"] == pytest.approx(math.cos(0.2))
        assert p["frame_id"] == "map" and p["pose"]["position"]["x"] == 0.5 * i
        if "/viz/r1/trail" in got:
            line = got["/viz/r1/trail"]["entities"][0]["lines"][0]
            trails.append((i, [q["x"] for q in line["points"]]))
    # first with two poses (i = 1), then every 5 ticks; the last 3 poses
    assert trails == [(1, [0.0, 0.5]), (6, [2.0, 2.5, 3.0]), (11, [4.5, 5.0, 5.5])]


def test_goal_scene() -> None:
    viz = foxglove.Viz(recorder.LoggerParams())
    goal = m.Goal(stamp_s=0.0, seq=0, x_m=5.0, y_m=-2.0, radius_m=0.3)
    ((topic, body),) = _derive(viz, goal, T0)
    cyl = body["entities"][0]["cylinders"][0]
    assert topic == "/viz/r1/goal" and body["entities"][0]["id"] == "goal"
    assert (cyl["pose"]["position"]["x"], cyl["pose"]["position"]["y"]) == (5.0, -2.0)
    assert (cyl["size"]["x"], cyl["size"]["y"]) == (0.6, 0.6)
    assert viz.derive("r1", goal, T0 + S // 2, b"") == []  # republished, unchanged


# ---------------------------------------------------------------------------------------------
# The Recorder.


def _read(path: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    with open(path, "rb") as fh:
        for _, ch, msg in make_reader(fh).iter_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append(bytes(msg.data))
    return out


def test_a_message_whose_view_fails_is_recorded_and_counted(tmp_path: Path) -> None:
    """A track so large that its drawn size overflows to inf: JSON cannot say it, so there is
    no Foxglove view of that message; the message itself is recorded, and the next ones too."""
    rec = recorder.Recorder(tmp_path / "v.mcap", recorder.LoggerParams(), "r1")
    key = topics.key("r1", "obstacles")
    big = convert.track_msg(1, [0.0, 0.0, 1e308, 1e308, 0.0], (0.0, 0.0))
    fine = convert.track_msg(1, [0.0, 0.0, 1.0, 0.5, 0.0], (0.0, 0.0))
    sent = [m.Obstacles(stamp_s=0.05 * i, seq=i, tick=i, source="truth",
                        tracks=[big if i == 1 else fine]).encode() for i in range(3)]
    for i, payload in enumerate(sent):
        rec.offer(key, payload, T0 + i * S, T0 + i * S)
    st = rec.close()
    got = _read(tmp_path / "v.mcap")
    assert got[key] == sent
    assert len(got["/viz/r1/obstacles"]) == 2  # ticks 0 and 2
    assert st.received["obstacles"] == 3 and st.dropped == {}
    assert st.drop_reasons == {"obstacles: no viz": 1}


def test_stats_hold_the_write_queue_lag(tmp_path: Path) -> None:
    rec = recorder.Recorder(tmp_path / "q.mcap", recorder.LoggerParams(viz=False), "r1")
    key = topics.key("r1", "clock")
    for i in range(100):
        clock = m.Clock(stamp_s=0.05 * i, seq=i, tick=i, t_s=0.05 * i, dt_s=0.05,
                        mode="lockstep")
        rec.offer(key, clock.encode(), T0 + i, T0 + i)
    st = rec.close()
    p50, p99, most, n = st.latency_ms[recorder.QUEUE_HOP]
    assert 1 <= n <= 100 and 0 <= p50 <= p99 <= most
    assert st.received == {"clock": 100}
    assert len(_read(tmp_path / "q.mcap")[key]) == 100


class _NTP64:
    def __init__(self, ns: int) -> None:
        self.ns = ns

    def as_nanos(self) -> int:
        return self.ns


class _Stamp:
    def __init__(self, ns: int) -> None:
        self.ns = ns

    def get_time_as_ntp64(self) -> _NTP64:
        return _NTP64(self.ns)


class _OldStamp:
    """A Zenoh timestamp without NTP64 (older bindings): a datetime only."""

    def __init__(self, ns: int) -> None:
        self.ns = ns

    def get_time(self) -> Any:
        import datetime

        return datetime.datetime.fromtimestamp(self.ns / 1e9, tz=datetime.timezone.utc)


def test_publish_time_of_a_zenoh_timestamp() -> None:
    ns = T0 + 123_456_789
    assert recorder._publish_ns(_Stamp(ns), 7) == ns
    assert abs(recorder._publish_ns(_OldStamp(ns), 7) - ns) < 1000  # microseconds of a datetime
    assert recorder._publish_ns(None, 7) == 7
