"""Real time: the stack reaches the target on the wall clock, reports its latencies, and a
stale command stops the robot (SPEC §5).

The stale-command oracle: the navigator is frozen (SIGSTOP) for 1 s mid-run. The world's last
command then ages; once it is older than cmd_vel's stale timeout (services/bus/topics.py) the
world commands a stop, so the speed in the logged poses (``v_m_s``, the command actuated over
the previous tick) must be exactly 0 from at most stale timeout + one tick after that last
command arrived, and not before stale timeout - one tick; after SIGCONT the robot moves again
and still reaches the target. Times are the world's wall-clock stamps and the logger's receive
times (one machine, one clock); the world's own lateness on its tick grid is measured from the
stamps and allowed for, so the check holds on a loaded machine.
"""

from __future__ import annotations

import math
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from services.bus import messages as msgs
from services.bus import topics
from tests.stack.stackrun import bus, read_mcap, running, service_name

pytestmark = pytest.mark.stack

FREEZE_S = 1.0
CLOCK_SLACK_S = 0.02
"""Logger receive time vs world receive time of the same sample (both on loopback)."""


def test_realtime_reaches_target_latency_and_stale_stop(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    with running("default", out, "--realtime") as run:
        with bus(run) as node:
            poses = node.subscribe("pose")
            poses.wait_for(lambda p: p.tick >= 100, timeout_s=120.0)
            nav = [pid for pid, cmd in run.service_pids().items()
                   if service_name(cmd) == "navigator"]
            assert len(nav) == 1, run.service_pids()
            os.kill(nav[0], signal.SIGSTOP)
            try:
                time.sleep(FREEZE_S)  # the stimulus itself, not a synchronisation
            finally:
                t_cont = time.time()
                os.kill(nav[0], signal.SIGCONT)
        code = run.wait()
        summary = run.summary()
        console = run.text()

    assert code == 0 and summary["outcome"] == "reached", console
    assert summary["mode"] == "realtime"
    # Latency per hop, with the control loop's scan -> cmd_vel among them.
    lat = summary["latency_ms"]
    ticks = summary["metrics"]["ticks"]
    for hop in ("scan->cmd_vel", "pose->navigator", "cmd_vel->world", "nav_state->world"):
        h = lat[hop]
        assert 0 <= h["p50_ms"] <= h["p99_ms"] <= h["max_ms"] < math.inf, (hop, h)
        assert h["n"] > 0, hop
    assert lat["scan->cmd_vel"]["n"] >= ticks // 2, "most ticks are answered in their window"
    assert isinstance(summary["missed_ticks"], int) and summary["missed_ticks"] >= 0
    assert summary["stale_stops"] >= 1

    log = read_mcap(out / "log.mcap")
    pose_key, cmd_key = topics.key("r1", "pose"), topics.key("r1", "cmd_vel")
    pose = sorted((msgs.Pose.decode(m.data) for m in log if m.topic == pose_key),
                  key=lambda p: p.tick)
    cmd_recv = np.array(sorted(m.log_time_ns / 1e9 for m in log if m.topic == cmd_key))
    tick = np.array([p.tick for p in pose])
    stamp = np.array([p.stamp_s for p in pose])
    v = np.array([p.v_m_s for p in pose])
    assert np.array_equal(tick, np.arange(len(pose))), "a pose per tick"
    period = 1.0 / 20.0  # `lcnav up --realtime` default rate: 1 / dt
    stale = topics.TOPICS["cmd_vel"].stale_s
    assert stale is not None
    # The world's lateness on its tick grid t0 + k * period (t0: its least late tick).
    lateness = stamp - tick * period
    lateness -= lateness.min()

    last_cmd = cmd_recv[cmd_recv < t_cont].max()  # the navigator's last word before the freeze
    after = stamp > last_cmd
    stopped = np.nonzero(after & (v == 0.0))[0]
    assert stopped.size, "the robot never stopped while the navigator was frozen"
    first = stopped[0]
    waited = stamp[first] - last_cmd
    assert waited <= stale + period + lateness[first] + CLOCK_SLACK_S, (
        f"the robot stopped {waited:.3f} s after the last command (stale timeout {stale} s, "
        f"tick {period} s, world late by {lateness[first]:.3f} s)")
    early = after & (stamp <= last_cmd + stale - period - CLOCK_SLACK_S)
    assert np.all(v[early] != 0.0), "stopped before the command went stale"
    # Stopped until the navigator spoke again, then moving.
    resumed = cmd_recv[cmd_recv > t_cont].min()
    frozen = (tick >= tick[first]) & (stamp < resumed - CLOCK_SLACK_S)
    assert np.all(v[frozen] == 0.0)
    assert frozen.sum() >= 5
    assert np.any(v[stamp > resumed + 2 * period] != 0.0), "the robot did not resume"
