"""lcnav-logger as a real process: every message recorded and schema-valid; SIGKILL-safe.

Oracles: the MCAP read back with the mcap reader holds exactly what was published (per topic
count, seq, bytes), validated against the JSON Schema stored in the file by a hand-written
checker; after SIGKILL, every message published more than 1 s before the kill is readable.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from lcnav import logtools
from services.bus import convert, topics
from services.bus import messages as m
from services.bus import transport as tr
from services.bus.segments import segment_path
from services.record import foxglove
from tests.services.test_messages import _validate
from tests.services.zenoh_worker import finish, free_port, spawn

pytestmark = pytest.mark.stack

TRACK = convert.track_msg(5, [1.0, 2.0, 0.8, 0.4, 0.3], (0.0, 0.0), n_points=9, last_seen_s=1.0)


def examples(i: int) -> dict[str, m.Message]:
    """One message of every type for index i (topic name -> message)."""
    t = 0.05 * i
    return {
        "clock": m.Clock(stamp_s=t, seq=0, tick=i, t_s=t, dt_s=0.05, mode="lockstep"),
        "pose": m.Pose(
            stamp_s=t, seq=0, tick=i, x_m=0.1 * i, y_m=-0.2, theta_rad=0.5, v_m_s=0.4, w_rad_s=0.1
        ),
        "scan": m.Scan(
            stamp_s=t,
            seq=0,
            tick=i,
            pose=(0.1 * i, -0.2, 0.5),
            angle_min_rad=-3.0,
            angle_increment_rad=0.1,
            range_max_m=4.0,
            ranges=[1.0, None, 3.5, 0.2],
        ),
        "truth": m.Truth(
            stamp_s=t,
            seq=0,
            tick=i,
            target=(5.0, 5.0, 0.2),
            obstacles=[
                m.TruthObstacle(id=1, kind="circle", ellipse=(1, 1, 0.5, 0.5, 0)),
                m.TruthObstacle(
                    id=2,
                    kind="rectangle",
                    ellipse=(3, 1, 1.2, 0.8, 0.1),
                    vertices=[(2, 0.5), (4, 0.5), (4, 1.5), (2, 1.5)],
                ),
            ],
        ),
        "obstacles": m.Obstacles(stamp_s=t, seq=0, tick=i, source="estimated", tracks=[TRACK]),
        "goal": m.Goal(stamp_s=t, seq=0, x_m=5.0, y_m=5.0, radius_m=0.2),
        "cmd_vel": m.CmdVel(stamp_s=t, seq=0, tick=i, v_m_s=0.4, w_rad_s=-0.1),
        "nav_state": m.NavState(
            stamp_s=t,
            seq=0,
            tick=i,
            controller="avoidance",
            avoided_id=5,
            direction=1,
            phase="attractive",
            theta_d_rad=0.2,
            theta_e_rad=0.01,
            v_nominal_m_s=0.5,
            w_nominal_rad_s=0.1,
            v_m_s=0.5,
            w_rad_s=0.1,
            G_v=0.0,
            G_w=-0.02,
            T_s=3.0,
            V=5e-5,
            stability_ok=True,
            events=["switch"],
        ),
        "events": m.WorldEvent(stamp_s=t, seq=0, tick=i, kind="started", detail="go"),
        "vehicle_status": m.VehicleStatus(
            stamp_s=t,
            seq=0,
            autopilot="ardupilot",
            mode="GUIDED",
            armed=True,
            ekf_ready=True,
            link_alive=True,
            valid=True,
        ),
        "stats/world": m.ServiceStats(
            stamp_s=t,
            seq=0,
            service="world",
            received={"cmd_vel": i},
            latency_ms={"cmd_vel->world": (1.0, 2.0, 3.0, 4)},
        ),
    }


def _start_logger(out: Path, port: int, *extra: str):  # type: ignore[no-untyped-def]
    return spawn(
        "services.logger",
        "--out",
        str(out),
        *tr.common_argv("lg", connect=[f"tcp/127.0.0.1:{port}"]),
        *extra,
    )


def test_segment_path_never_overwrites(tmp_path: Path) -> None:
    out = tmp_path / "log.mcap"
    assert segment_path(out) == out
    out.write_bytes(b"x")
    assert segment_path(out) == tmp_path / "log.1.mcap"
    (tmp_path / "log.1.mcap").write_bytes(b"x")
    assert segment_path(out) == tmp_path / "log.2.mcap"


def test_logger_round_trip_every_type(tmp_path: Path) -> None:
    port, n = free_port(), 15
    # stats/logger is the logger's own topic: it is not published by this test.
    out = tmp_path / "log.mcap"
    out.write_bytes(b"previous run")  # must survive: the logger opens log.1.mcap instead
    with tr.open_node(tr.make_config(connect=[f"tcp/127.0.0.1:{port}"]), "lg", "test") as node:
        proc = _start_logger(out, port)
        try:
            node.wait_for_alive(["logger"], timeout_s=15.0)
            pubs = {name: node.publisher(name) for name in examples(0)}
            for p in pubs.values():
                p.wait_matched(10.0)
            sent: dict[str, list[bytes]] = {name: [] for name in pubs}
            for i in range(n):
                for name, msg in examples(i).items():
                    sent[name].append(pubs[name].publish(msg).encode())
            bad = b'{"_schema":"lcnav.Pose/1"}'
            node.session.put(topics.key("lg", "pose"), bad)
            # Wait on the data, not on time: the logger publishes its counters once a second.
            stats = node.subscribe("stats/logger")
            stats.wait_for(
                lambda s: all(s.received.get(k, 0) == n for k in pubs) and bool(s.dropped),
                timeout_s=15.0,
            )
        finally:
            deadline = time.monotonic() + 10
            proc.send_signal(signal.SIGTERM)
            rc, err = finish(proc, max(deadline - time.monotonic(), 1.0))
    assert rc == 0, err
    assert out.read_bytes() == b"previous run"
    seg = tmp_path / "log.1.mcap"
    with open(seg, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None  # a clean finish writes the index
        got: dict[str, list[bytes]] = {}
        viz: dict[str, list[dict]] = {}
        gaps: list[m.LogGap] = []
        for schema, channel, msg in reader.iter_messages():
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            body = json.loads(msg.data)
            assert _validate(json.loads(schema.data), body) == [], (channel.topic, body)
            if channel.topic == topics.LOG_GAP_CHANNEL:
                gaps.append(m.LogGap.decode(msg.data))
            elif channel.topic.startswith("lcnav/"):
                ref = topics.parse(channel.topic)
                assert json.loads(schema.data) == ref.spec.type.json_schema()
                ref.spec.type.decode(msg.data)  # decodes and validates
                got.setdefault(ref.name, []).append(msg.data)
            else:
                assert schema.name in foxglove.FOXGLOVE_SCHEMAS
                viz.setdefault(channel.topic, []).append(body)
    for name in sent:
        assert got[name] == sent[name], name  # every message, in order, byte for byte
    assert got["stats/logger"]  # the logger's own counters are in the file
    final = json.loads(got["stats/logger"][-1])
    assert final["dropped"] == {"pose": 1} and final["drop_reasons"] == {"pose: bad stamp_s": 1}
    assert final["received"]["pose"] == n
    # ... and the message it did not write is accounted for in a gap record
    assert [(g.topic, g.reason, g.count, g.size_bytes) for g in gaps] == [
        ("lcnav/lg/pose", "bad payload", 1, len(bad))]
    # Foxglove topics: transform follows the pose, influence ellipse = A,B + R_R + Margin.
    assert len(viz["/viz/lg/tf"]) == n and len(viz["/viz/lg/scan"]) == n
    tf = viz["/viz/lg/tf"][-1]
    assert tf["translation"]["x"] == pytest.approx(0.1 * (n - 1))
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "base_link")
    cyl = viz["/viz/lg/obstacles"][0]["entities"][0]["cylinders"][0]
    assert (cyl["size"]["x"], cyl["size"]["y"]) == pytest.approx((1.6, 0.8))
    pts = viz["/viz/lg/influence"][0]["entities"][0]["lines"][0]["points"]
    # The first outline point lies on the major axis at distance A + 0.6 from the centre.
    assert ((pts[0]["x"] - 1.0) ** 2 + (pts[0]["y"] - 2.0) ** 2) ** 0.5 == pytest.approx(1.4)
    d = logtools.info(seg)
    assert not d["truncated"] and d["drops"]["logger"]["dropped"] == {"pose": 1}


def test_sigkill_keeps_everything_older_than_one_second(tmp_path: Path) -> None:
    port = free_port()
    out = tmp_path / "killed.mcap"
    published: list[tuple[float, int]] = []
    with tr.open_node(tr.make_config(connect=[f"tcp/127.0.0.1:{port}"]), "lg", "test") as node:
        proc = _start_logger(out, port)
        try:
            node.wait_for_alive(["logger"], timeout_s=15.0)
            pub = node.publisher("scan")
            pub.wait_matched(10.0)
            t_end = time.monotonic() + 2.5
            i = 0
            while time.monotonic() < t_end:
                pub.publish(examples(i)["scan"])
                published.append((time.monotonic(), i))
                i += 1
                time.sleep(0.002)  # pacing a stream (~300 Hz), not waiting for a condition
            proc.send_signal(signal.SIGKILL)
            t_kill = time.monotonic()
        finally:
            finish(proc, 5.0)
    assert proc.returncode == -signal.SIGKILL
    old = {tick for t, tick in published if t < t_kill - 1.0}
    assert len(old) > 100
    d = logtools.info(out)
    assert d["truncated"]  # no footer: it really was killed mid-stream
    ticks = set()
    scan = logtools._Scan()
    for rec in logtools._records(out, scan):
        if scan.channels[rec.channel_id].topic == "lcnav/lg/scan":
            ticks.add(m.Scan.decode(rec.data).tick)
    missing = sorted(old - ticks)
    assert not missing, f"{len(missing)} messages older than 1 s lost, first {missing[:5]}"
    # logtools recover yields a clean file holding the same messages.
    r = logtools.recover(out, tmp_path / "clean.mcap")
    assert r["source_truncated"] and r["messages"] == d["messages"]
    clean = logtools.info(tmp_path / "clean.mcap")
    assert not clean["truncated"]
    assert clean["topics"]["lcnav/lg/scan"]["count"] == len(ticks)
