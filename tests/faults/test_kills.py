"""kill -9 mid-run, on the real-time stack: every failure of deploy/stack.yaml's restartable
services ends safe, and the stack resumes.

Four seeded trials (tests/faults/killtrials.py: the RNG orders navigator, estimator, logger in
blocks of three and picks the tick of the kill) and one run under injected loss and delay;
~15 s each. Oracles per trial:

* every run reaches its target without collision (summary.json), and the killed service was
  restarted once (summary.json ``restarts``);
* navigator / estimator: the robot was moving when the kill landed, stopped (a pose with
  ``v_m_s == 0``) within the analytic bound ``killtrials.stop_bound_s`` (cmd_vel stale + 1 tick;
  obstacles stale + 2 ticks) plus the world's own lateness on its tick grid at that pose (read
  from the poses' wall stamps) plus SLACK_S, not before the stale timeout minus a tick, and moved
  again afterwards;
* logger: the killed segment holds every message the test's own subscriber received with a stamp
  older than kill - 1 s (no pose seq gap), and the next segment holds every later pose to the end;
  the live renderer (on for this trial) followed both segments: video.mp4 has one frame per
  20 fps grid instant from the first pose to the last logged stamp;
* loss 0.1 / delay 20 ms: the injected drops in summary.json are a binomial sample of the asked
  probability (within 4 sigma), and each hop's median latency includes the delay.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from tests.faults.killtrials import (
    CMD_STALE_S,
    OBSTACLES_STALE_S,
    PERIOD_S,
    Trial,
    TrialResult,
    plan,
    run_trial,
    stop_bound_s,
)

pytestmark = pytest.mark.stack

SEED = 7
SLACK_S = 0.03
"""Scheduling slack beyond the bound and the world's measured lateness: what the lateness does
not see (a command in flight when the kill lands, cmd_vel->world a few ms on loopback; the
wake-up of the world's loop after its deadline before it stamps the pose). Measured with
benchmarks/bench_faults.py (30 kills, 2-core VM at load 4-6): stop times p50/max 339/345 ms
after navigator kills (bound 350 ms) and 544/594 ms after estimator kills (bound 600 ms), at most
-4.9 ms beyond bound + lateness; 30 ms leaves room for a busier machine."""
LOSS, DELAY_MS = 0.1, 20.0
TRIALS = [*plan(4, SEED), Trial(4, None, 0, SEED, LOSS, DELAY_MS)]


def _explain(r: TrialResult) -> str:
    return f"{r.trial}\n{ {k: v for k, v in r.as_dict().items() if k != 'injected'} }\n{r.console}"


@pytest.mark.parametrize("trial", TRIALS, ids=[t.name for t in TRIALS])
def test_kill_trial(trial: Trial, tmp_path: Path) -> None:
    r = run_trial(trial, tmp_path)
    why = _explain(r)
    assert r.code == 0 and r.outcome == "reached", why
    assert r.collisions == 0, why
    if trial.service is None:
        _check_injection(r, why)
        return
    assert r.restarts == 1 and r.restarted_pid != r.victim_pid, why
    assert r.moving_at_kill, "the kill must land while the robot drives: " + why
    if trial.service == "logger":
        _check_segments(r, why)
    else:
        _check_stop(r, why)


def _check_stop(r: TrialResult, why: str) -> None:
    service = r.trial.service
    assert service is not None and r.stop_s is not None, "the robot never stopped: " + why
    assert r.lateness_s is not None
    bound = stop_bound_s(service)
    assert r.stop_s <= bound + r.lateness_s + SLACK_S, (
        f"stopped {r.stop_s:.3f} s after the {service} kill: bound {bound:.3f} s + world "
        f"lateness {r.lateness_s:.3f} s + slack {SLACK_S} s\n{why}")
    # Not before the timeout: it is the staleness that stopped it (the last input may have
    # arrived up to a tick before the kill).
    stale = CMD_STALE_S if service == "navigator" else OBSTACLES_STALE_S
    assert r.stop_s >= stale - 2 * PERIOD_S, why
    assert r.moved_again, "the robot did not move again after the restart: " + why


def _check_segments(r: TrialResult, why: str) -> None:
    assert r.segments == ["log.mcap", "log.1.mcap"], why
    assert r.recorded_old, "nothing was older than kill - 1 s: the check would be empty; " + why
    assert r.lost_old == 0, f"{r.lost_old} messages older than kill - 1 s are in no segment; {why}"
    assert r.pose_gap_before == [], why
    assert r.next_segment_ok, "the restarted logger's segment misses later poses: " + why
    # the live video went on from the cut segment into the next: one frame per grid instant
    assert r.video_frames is not None and r.video_frames == r.grid_frames > 100, why
    _check_continuity(r, why)


def _check_continuity(r: TrialResult, why: str) -> None:
    """summary.json says what the kill lost: each logger instance's counts, and the ticks in
    no segment (those the test's own subscriber received and no segment holds), in ticks and
    seconds; `lcnav log info DIR` says the same."""
    log = r.summary["log"]
    assert r.clock_missing, "a SIGKILL and a restart lose some ticks: " + why
    (gap,) = log["missing"]
    assert gap["where"] == "between log.mcap and log.1.mcap", why
    lost = set(range(gap["first_tick"], gap["last_tick"] + 1))
    assert lost & set(r.clock_recorded) == set(r.clock_missing), why
    assert gap["ticks"] == len(lost) and gap["seconds"] == pytest.approx(len(lost) * PERIOD_S)
    assert [s["file"] for s in log["segments"]] == ["log.mcap", "log.1.mcap"]
    assert log["segments"][0]["truncated"] and not log["segments"][1]["truncated"], why
    logger = r.summary["services"]["logger"]
    runs = logger["instances"]
    assert [i["instance"] for i in runs] == [0, 1], why
    assert all(sum(i["received"].values()) > 0 for i in runs), why
    for topic, n in logger["received"].items():  # the total is over both instances
        assert n == sum(i["received"].get(topic, 0) for i in runs), topic
    text = logtools_text(r)
    assert (f"missing: ticks {gap['first_tick']}-{gap['last_tick']} ({gap['ticks']} ticks, "
            f"{gap['seconds']:.2f} s) between log.mcap and log.1.mcap") in text, text


def logtools_text(r: TrialResult) -> str:
    """`lcnav log info RUN_DIR`, run as a user would."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "lcnav.cli", "log", "info", str(r.out)],
                          capture_output=True, text=True, timeout=120, check=True)
    return proc.stdout


def _check_injection(r: TrialResult, why: str) -> None:
    drops = r.injected_drops()
    for service in ("world", "navigator"):
        lost, received = drops[service]
        n = lost + received
        sigma = math.sqrt(LOSS * (1 - LOSS) / n)
        assert abs(lost / n - LOSS) <= 4 * sigma, (service, lost, n, why)
    assert drops["logger"][0] == 0, "the logger records the wire, never injected"
    lat = r.summary["latency_ms"]
    for hop in ("pose->navigator", "obstacles->navigator", "cmd_vel->world"):
        assert lat[hop]["p50_ms"] >= DELAY_MS, (hop, lat[hop], why)
