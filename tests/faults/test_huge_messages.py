"""Bounded messages: a huge valid message is refused at decode, counted, and changes nothing.

The issue's case: one valid obstacles message of 1e5 tracks (~23 MB of JSON) stalled the
navigator 3.4 s while it decoded and used it, and the logger took 25 s and 2.8 GB. The
registry's limits (``services/bus/topics.py``: 256 tracks, 512 KiB) refuse it before it is parsed.

* navigator (a real process, lockstep, this test playing the world): the huge message sent
  for tick K, before that tick's normal obstacles and pose, is dropped and counted (reason
  ``obstacles: too large``), and every command of the run, tick K included, equals what
  ``navigator_step`` computes in this process on the normal inputs alone (the same oracle as
  the lockstep stack against the simulator). How long it took is measured by
  ``benchmarks/bench_huge_messages.py``, not here.
* logger (in process, its writer thread held, so what fits in the byte budget is exact): a
  flood beyond ``queue_max_bytes`` is refused at the queue, counted per topic, and accounted
  for in gap records, so the file's messages plus the gap records' counts are exactly what
  was offered; the queued bytes never exceed the budget.
* logger (a real process whose budget is smaller than a scan, flooded with poses and scans
  over Zenoh): every scan is refused, and every message it received is either in its channel
  or counted in a gap record.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from lcnav_core.navigator import NavigatorState, navigator_step
from lcnav_core.scenario import load_scenario
from services.bus import convert, topics
from services.bus import messages as m
from services.bus import transport as tr
from services.record import recorder
from tests.services.zenoh_worker import finish, free_port, spawn

pytestmark = pytest.mark.stack

HUGE_TRACKS = 100_000
TICKS, HUGE_AT = 12, 6


def _obstacles(tick: int, tracks: list[m.Track]) -> m.Obstacles:
    return m.Obstacles(stamp_s=0.05 * tick, seq=0, tick=tick, source="truth", tracks=tracks)


def _pose(tick: int) -> m.Pose:
    return m.Pose(stamp_s=0.05 * tick, seq=0, tick=tick, x_m=1.5 + 0.04 * tick,
                  y_m=1.5 + 0.04 * tick, theta_rad=0.78, v_m_s=0.8, w_rad_s=0.0)


NEAR = [convert.track_msg(1, [3.0, 3.2, 1.0, 0.5, 0.3], (0.0, 0.0)),
        convert.track_msg(2, [6.0, 5.5, 0.6, 0.6, 0.0], (0.0, 0.0))]


def huge_payload(tick: int) -> bytes:
    """A valid obstacles message of HUGE_TRACKS tracks far from everything (~23 MB)."""
    one = convert.track_msg(0, [1000.0, 1000.0, 0.5, 0.25, 0.1], (0.0, 0.0),
                            covariance=np.eye(5) * 0.01)
    body = json.loads(_obstacles(tick, [one]).encode())
    row = body["tracks"][0]
    body["tracks"] = [row | {"id": i, "ellipse": [1000.0 + i, 1000.0, 0.5, 0.25, 0.1]}
                      for i in range(HUGE_TRACKS)]
    return json.dumps(body, separators=(",", ":")).encode()


def test_the_navigator_refuses_a_huge_obstacles_message_and_drives_on(tmp_path: Path) -> None:
    huge = huge_payload(HUGE_AT)
    assert len(huge) > 20e6
    # valid by every rule but its size: without the limit it would be decoded and used
    assert len(m.Obstacles.decode(huge).tracks) == HUGE_TRACKS
    with pytest.raises(m.MessageTooLargeError):
        topics.TOPICS["obstacles"].decode(huge)

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    scenario = load_scenario("default")
    goal = m.Goal(stamp_s=0.0, seq=0, x_m=scenario.target[0], y_m=scenario.target[1],
                  radius_m=scenario.target[2])
    with tr.open_node(tr.make_config(connect=[endpoint]), "r1", "world") as node:
        proc = spawn("services.navigator", "--mode", "lockstep", "--scenario", "default",
                     *tr.common_argv("r1", connect=[endpoint]))
        try:
            node.wait_for_alive(["navigator"], timeout_s=60.0)
            cmds = node.subscribe("cmd_vel", queue_size=100)
            stats = node.subscribe("stats/navigator")
            pubs = {t: node.publisher(t) for t in ("goal", "obstacles", "pose")}
            for p in pubs.values():
                p.wait_matched(10.0)
            pubs["goal"].publish(goal)
            got: list[m.CmdVel] = []
            for k in range(TICKS):
                if k == HUGE_AT:  # past the publisher's own limit: straight onto the wire
                    node.session.put(topics.key("r1", "obstacles"), huge,
                                     congestion_control=zenoh.CongestionControl.BLOCK)
                pubs["obstacles"].publish(_obstacles(k, NEAR))
                pubs["pose"].publish(_pose(k))
                cmd = cmds.get(timeout_s=60.0)
                assert cmd is not None and cmd.tick == k, (k, cmd)
                got.append(cmd)
            final = stats.wait_for(lambda s: s.dropped.get("obstacles", 0) >= 1, timeout_s=30.0)
        finally:
            proc.send_signal(signal.SIGTERM)
            rc, err = finish(proc, 20.0)
    assert rc == 0, err[-2000:]
    assert final.dropped == {"obstacles": 1}
    assert final.drop_reasons == {"obstacles: too large": 1}
    assert final.received["obstacles"] == TICKS  # every normal one, and not the huge one

    # The second implementation: the core step on the same normal inputs.
    params = scenario.navigator
    state = NavigatorState.initial(1)
    target = np.array([[goal.x_m, goal.y_m, goal.radius_m]])
    for k, cmd in enumerate(got):
        p = _pose(k)
        command, state, _ = navigator_step(
            state, np.array([[p.x_m, p.y_m, p.theta_rad]]),
            convert.obstacles_to_core(_obstacles(k, NEAR)), target, params)
        assert (cmd.v_m_s, cmd.w_rad_s) == (float(command[0, 0]), float(command[0, 1])), k


def _scan(i: int, beams: int = 2000) -> bytes:
    return m.Scan(stamp_s=0.05 * i, seq=i, tick=i, pose=(0.0, 0.0, 0.0), angle_min_rad=-3.0,
                  angle_increment_rad=0.003, range_max_m=4.0,
                  ranges=[1.0 + 1e-4 * k for k in range(beams)]).encode()


def _read(path: Path) -> tuple[dict[str, int], list[m.LogGap]]:
    counts: dict[str, int] = {}
    gaps: list[m.LogGap] = []
    with open(path, "rb") as fh:
        for _, ch, msg in make_reader(fh).iter_messages():
            if ch.topic == topics.LOG_GAP_CHANNEL:
                gaps.append(m.LogGap.decode(msg.data))
            elif ch.topic.startswith("lcnav/"):
                counts[ch.topic] = counts.get(ch.topic, 0) + 1
    return counts, gaps


def test_a_flood_beyond_the_logger_budget_is_counted_and_in_gap_records(tmp_path: Path) -> None:
    payload = _scan(0)
    budget = 10 * len(payload) + len(payload) // 2  # room for exactly 10 scans
    params = dataclasses.replace(recorder.LoggerParams(viz=False), queue_max_bytes=budget)
    rec = recorder.Recorder(tmp_path / "flood.mcap", params, "r1")
    key = topics.key("r1", "scan")
    big = huge_payload(0)
    with rec._wlock:  # the writer is stuck (a slow disk): nothing leaves the queue
        # the writer may hold the first item, waiting on the lock: bytes count until written
        for i in range(100):
            rec.offer(key, _scan(i), time.time_ns(), time.time_ns())
            assert rec.queued_bytes() <= budget
        rec.offer(topics.key("r1", "obstacles"), big, time.time_ns(), time.time_ns())
        assert rec.queued_bytes() == sum(len(_scan(i)) for i in range(10))
    st = rec.close()
    counts, gaps = _read(tmp_path / "flood.mcap")
    assert counts[key] == 10
    assert st.dropped == {"scan": 90, "obstacles": 1}
    assert st.drop_reasons == {"logger queue full": 90, "obstacles: too large": 1}
    by = {(g.topic, g.reason): g for g in gaps}
    assert set(by) == {(key, "queue full"), (topics.key("r1", "obstacles"), "too large")}
    assert by[(key, "queue full")].count == 90
    assert by[(key, "queue full")].size_bytes == sum(len(_scan(i)) for i in range(10, 100))
    assert by[(topics.key("r1", "obstacles"), "too large")].size_bytes == len(big)
    g = by[(key, "queue full")]
    assert g.first_s <= g.last_s


def test_a_real_logger_flooded_over_zenoh_loses_nothing_silently(tmp_path: Path) -> None:
    """Poses and scans as fast as Zenoh takes them, into a real logger whose budget is one
    byte short of a scan: every scan is refused (whatever the timing), poses are written or
    refused as the queue allows, and the file accounts for every one of them."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    one = min(len(_scan(i)) for i in range(200))
    config = tmp_path / "logger.yaml"
    config.write_text(f"queue_max_bytes: {one - 1}\nviz: false\n")
    out = tmp_path / "log.mcap"
    n = 200
    with tr.open_node(tr.make_config(connect=[endpoint]), "r1", "flood") as node:
        proc = spawn("services.logger", "--out", str(out), "--config", str(config),
                     *tr.common_argv("r1", connect=[endpoint]))
        try:
            node.wait_for_alive(["logger"], timeout_s=60.0)
            stats = node.subscribe("stats/logger")
            pubs = {t: node.publisher(t) for t in ("pose", "scan")}
            for p in pubs.values():
                p.wait_matched(10.0)
            for i in range(n):
                pubs["pose"].publish(_pose(i))
                pubs["scan"].publish(m.Scan.decode(_scan(i)))

            def accounted(s: m.ServiceStats) -> bool:  # written or dropped, nothing between
                return all(s.received.get(t, 0) + s.dropped.get(t, 0) == n for t in pubs)

            stats.wait_for(accounted, timeout_s=60.0)
        finally:
            proc.send_signal(signal.SIGTERM)
            rc, err = finish(proc, 30.0)
    assert rc == 0, err[-2000:]
    counts, gaps = _read(out)
    lost = {t: sum(g.count for g in gaps if g.topic == topics.key("r1", t)) for t in pubs}
    assert {g.reason for g in gaps} == {"queue full"}
    assert counts.get(topics.key("r1", "scan"), 0) == 0 and lost["scan"] == n
    for t in pubs:  # every message in its channel or in a gap record
        assert counts.get(topics.key("r1", t), 0) + lost[t] == n, t
    with open(out, "rb") as fh:
        final = json.loads([msg.data for _, ch, msg in make_reader(fh).iter_messages()
                            if ch.topic == topics.stats_key("r1", "logger")][-1])
    assert final["dropped"] == {t: k for t, k in lost.items() if k}
    assert final["drop_reasons"] == {"logger queue full": sum(lost.values())}
