"""Kill trials on the real-time stack, shared by tests/faults/test_kills.py (a few) and
benchmarks/bench_faults.py (many).

A trial starts ``lcnav up --realtime`` (tests/stack/stackrun.py's ``up``) on a short scenario
written into the trial's own directory, waits (on the world's poses, not on a clock) until the
robot has driven a seeded number of ticks, and SIGKILLs one service: the navigator, the
estimator (under ``--perception estimated``) or the logger. The victim is found by scanning
/proc/*/cmdline for ``-m services.<name>`` together with the trial directory (every service
of the run holds it: the scenario path or the log path), so no other run's process is touched.
A trial with no victim runs with ``--inject-loss`` / ``--inject-delay-ms`` instead.

What a trial measures, from the world's poses in the MCAP segments (stamps are wall time in
real time, the same clock as the kill time taken just before ``os.kill``):

* ``stop_s``: from the kill to the first pose after it with ``v_m_s == 0``. The pose's speed is
  the command actuated over the previous tick, so that pose is the first one published after the
  world started stopping the robot.
* ``lateness_s``: how late the world published that pose on its own tick grid (stamp - (t0 +
  tick * period), t0 from its least late tick): the scheduling part of ``stop_s``.
* ``moved_again``: a pose after the stop with a non-zero speed.
* logger kills: every message the test's own bus subscriber received (clock, pose, scan,
  obstacles, cmd_vel, nav_state: each carries the world's wall stamp) is looked up in the log
  segments (``log.mcap`` killed, read through ``lcnav log recover``; ``log.1.mcap`` the
  restarted one): missing ones older than kill - 1 s (the crash-safety promise), in the last
  second before the kill, and after it (the downtime, expected).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av
import numpy as np

from lcnav import logtools
from services.bus import messages as msgs
from services.bus import topics
from tests.stack.stackrun import (
    SMALL_SCENARIO,
    Logged,
    bus,
    read_mcap,
    service_name,
    stack_pids,
    up,
    wait_until,
)

SERVICES = ("navigator", "estimator", "logger")
RATE_HZ = 20.0
PERIOD_S = 1.0 / RATE_HZ
"""`lcnav up --realtime` steps at 1 / dt = 20 Hz on the small scenario."""
CMD_STALE_S = topics.TOPICS["cmd_vel"].stale_s or 0.3
OBSTACLES_STALE_S = topics.TOPICS["obstacles"].stale_s or 0.5
KILL_TICKS = (30, 110)
"""The kill happens once the world has published a pose of a tick drawn in this range (1.5 to
5.5 s of driving; the robot needs ~11 s to reach the target), so there is driving before and
after it."""
SCENARIO = SMALL_SCENARIO.replace("name: small", "name: kills").replace(
    "timeout_s: 30", "timeout_s: 60")
"""tests/stack's small scenario (~11 s of driving at 1 m/s) with room for a restart."""
RECORDED = ("clock", "pose", "scan", "obstacles", "cmd_vel", "nav_state")
"""Topics the trial's own subscriber records for the logger's loss account."""
TRIAL_TIMEOUT_S = 180.0


def stop_bound_s(service: str) -> float:
    """Analytic bound on kill -> first zero-speed pose, without scheduling slack.

    navigator: the world stops once its newest command is older than cmd_vel's stale timeout,
        checked at each tick's deadline, and publishes the next pose right after: stale + 1 tick.
    estimator: the navigator stops once its obstacles are older than their stale timeout, which
        it checks on each pose (+1 tick to see a pose past the timeout); the world actuates that
        stop command over the tick and shows it in the next pose (+1 tick): stale + 2 ticks.
    """
    if service == "navigator":
        return CMD_STALE_S + PERIOD_S
    if service == "estimator":
        return OBSTACLES_STALE_S + 2 * PERIOD_S
    raise ValueError(f"no stop bound for a {service} kill")


@dataclass(frozen=True)
class Trial:
    """One run: kill `service` once the pose of `kill_tick` is out (service None: no kill, the
    run uses the fault injection instead)."""

    index: int
    service: str | None
    kill_tick: int
    seed: int
    loss: float = 0.0
    delay_ms: float = 0.0

    @property
    def perception(self) -> str:
        return "estimated" if self.service == "estimator" else "truth"

    @property
    def name(self) -> str:
        what = self.service or f"loss{self.loss:g}-delay{self.delay_ms:g}ms"
        return f"trial{self.index:02d}-{what}"


def plan(n: int, seed: int) -> list[Trial]:
    """`n` kill trials: services in seeded random order, each block of three holding every
    service once (so any three consecutive trials cover all of them); seeded kill ticks."""
    rng = np.random.default_rng(seed)
    order: list[str] = []
    while len(order) < n:
        order += [SERVICES[i] for i in rng.permutation(len(SERVICES))]
    return [Trial(i, s, int(rng.integers(KILL_TICKS[0], KILL_TICKS[1] + 1)),
                  int(rng.integers(0, 2**31 - 1))) for i, s in enumerate(order[:n])]


@dataclass
class TrialResult:
    trial: Trial
    code: int
    summary: dict[str, Any]
    console: str
    kill_wall_s: float | None = None
    victim_pid: int | None = None
    restarted_pid: int | None = None
    moving_at_kill: bool | None = None
    stop_s: float | None = None
    lateness_s: float | None = None
    moved_again: bool | None = None
    max_lateness_s: float = 0.0
    segments: list[str] = field(default_factory=list)
    pose_gap_before: list[int] = field(default_factory=list)  # killed segment, stamp < kill - 1
    next_segment_ok: bool | None = None
    lost_old: int | None = None  # recorded, stamp < kill - 1 s, in no segment
    lost_last_s: int | None = None  # recorded, kill - 1 s <= stamp < kill, in no segment
    lost_after: int | None = None  # recorded, stamp >= kill, in no segment (downtime)
    recorded_old: int | None = None
    out: Path | None = None  # the run directory
    clock_recorded: list[int] = field(default_factory=list)  # ticks of the clocks we received
    clock_missing: list[int] = field(default_factory=list)  # ... that are in no segment
    video_frames: int | None = None  # decoded from video.mp4, when the trial rendered
    grid_frames: int | None = None  # 20 fps grid instants, first pose to last stamp

    @property
    def outcome(self) -> str:
        return str(self.summary.get("outcome"))

    @property
    def collisions(self) -> int:
        return int(self.summary.get("metrics", {}).get("collisions") or 0) + (
            self.outcome == "collision")

    @property
    def restarts(self) -> int:
        return int(self.summary.get("restarts", {}).get(self.trial.service or "", 0))

    def injected_drops(self) -> dict[str, tuple[int, int]]:
        """Per service: (injected losses, samples received) from summary.json."""
        out = {}
        for name, s in self.summary.get("services", {}).items():
            lost = sum(n for r, n in s["drop_reasons"].items() if r.endswith("injected loss"))
            out[name] = (lost, sum(s["received"].values()))
        return out

    def as_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in dataclasses.asdict(self).items()
             if k not in ("summary", "console", "out", "clock_recorded")}
        return d | {"outcome": self.outcome, "collisions": self.collisions,
                    "restarts": self.restarts, "injected": self.injected_drops()}


def find_service(marker: str, service: str) -> list[int]:
    """PIDs of live `python -m services.<service>` processes whose command line holds
    `marker` (the trial directory)."""
    return [pid for pid, cmd in stack_pids(marker).items() if service_name(cmd) == service]


def read_segment(path: Path) -> list[Logged]:
    """Every readable message of one log segment, finished or cut by a kill (through
    `lcnav log recover`, which reads it record by record)."""
    with tempfile.TemporaryDirectory() as tmp:
        clean = Path(tmp) / "clean.mcap"
        logtools.recover(path, clean)
        return read_mcap(clean)


def _segments(out: Path) -> list[Path]:
    paths = [out / "log.mcap"]
    n = 1
    while (p := out / f"log.{n}.mcap").exists():
        paths.append(p)
        n += 1
    return [p for p in paths if p.exists()]


def _poses(log: list[Logged]) -> list[msgs.Pose]:
    key = topics.key("r1", "pose")
    return sorted((msgs.Pose.decode(m.data) for m in log if m.topic == key),
                  key=lambda p: p.tick)


def run_trial(trial: Trial, root: Path) -> TrialResult:
    """Run one trial under `root/<trial name>`; never leaves a process behind."""
    base = root / trial.name
    base.mkdir(parents=True, exist_ok=True)
    scenario = base / "scenario.yaml"
    scenario.write_text(SCENARIO)
    out = base / "run"
    flags = ["--realtime", "--perception", trial.perception, "--seed", str(trial.seed)]
    if trial.loss or trial.delay_ms:
        flags += ["--inject-loss", str(trial.loss), "--inject-delay-ms", str(trial.delay_ms)]
    # The logger trial also renders: the live renderer must follow the killed logger's cut
    # segment into the restarted one's.
    run = up(scenario, out, *flags, video=trial.service == "logger")
    recorded: dict[tuple[str, int], float] = {}  # (topic, seq) -> stamp_s
    kill_t = victim = restarted = None
    try:
        with bus(run, "killtrial") as node:
            for name in RECORDED:
                node.subscribe(name, callback=lambda m, n=name: recorded.__setitem__(
                    (n, m.seq), m.stamp_s))
            poses = node.subscribe("pose")
            poses.wait_for(lambda p: p.tick >= trial.kill_tick, timeout_s=TRIAL_TIMEOUT_S)
            if trial.service is not None:
                (victim,) = wait_until(lambda: find_service(str(base), trial.service), 30.0,
                                       f"the {trial.service} of {base}")
                kill_t = time.time()
                os.kill(victim, signal.SIGKILL)
                restarted = wait_until(
                    lambda: [p for p in find_service(str(base), trial.service) if p != victim],
                    30.0, f"the restarted {trial.service}")[0]
            code = run.wait(TRIAL_TIMEOUT_S)
        summary = run.summary() if (out / "summary.json").exists() else {}
    finally:
        run.kill()
    res = TrialResult(trial, code, summary, run.text(), kill_t, victim, restarted)
    res.out = out
    segs = _segments(out)
    res.segments = [p.name for p in segs]
    logs = [read_segment(p) for p in segs]
    if (out / "video.mp4").exists():
        _video_account(res, out / "video.mp4", segs)
    poses_all = sorted({p.tick: p for log in logs for p in _poses(log)}.values(),
                       key=lambda p: p.tick)
    tick = np.array([p.tick for p in poses_all])
    stamp = np.array([p.stamp_s for p in poses_all])
    v = np.array([p.v_m_s for p in poses_all])
    lateness = stamp - tick * PERIOD_S
    lateness -= lateness.min()
    res.max_lateness_s = float(lateness.max())
    if kill_t is None:
        return res
    before = np.nonzero(stamp < kill_t)[0]
    res.moving_at_kill = bool(before.size and v[before[-1]] != 0.0)
    if trial.service in ("navigator", "estimator"):
        stopped = np.nonzero((stamp > kill_t) & (v == 0.0))[0]
        if stopped.size:
            first = stopped[0]
            res.stop_s = float(stamp[first] - kill_t)
            res.lateness_s = float(lateness[first])
            res.moved_again = bool(np.any(v[first:] != 0.0))
    else:
        _logger_account(res, logs, recorded, kill_t)
    return res


def _video_account(res: TrialResult, video: Path, segments: list[Path]) -> None:
    from services.render.frame import FOLDED
    from services.render.replay import read_log
    from services.render.video import FrameClock

    with av.open(str(video)) as c:
        res.video_frames = sum(1 for _ in c.decode(video=0))
    stamps = [(n, m.stamp_s) for seg in segments for _, n, m in read_log(seg, "r1", FOLDED)]
    first = min(t for n, t in stamps if n == "pose")
    res.grid_frames = FrameClock(20.0).count(first, max(t for _, t in stamps))


def _logger_account(res: TrialResult, logs: list[list[Logged]],
                    recorded: dict[tuple[str, int], float], kill_t: float) -> None:
    """Which recorded messages the segments hold, around a logger kill at `kill_t`."""
    held = set()
    for log in logs:
        for m in log:
            name = m.topic.split("/", 2)[-1]
            if name in RECORDED:
                held.add((name, json.loads(m.data)["seq"]))
    old = {k for k, s in recorded.items() if s < kill_t - 1.0}
    last = {k for k, s in recorded.items() if kill_t - 1.0 <= s < kill_t}
    after = {k for k, s in recorded.items() if s >= kill_t}
    res.recorded_old = len(old)
    # one robot, one clock publisher: a clock's seq is its tick
    res.clock_recorded = sorted(seq for (n, seq) in recorded if n == "clock")
    res.clock_missing = sorted(seq for (n, seq) in recorded
                               if n == "clock" and (n, seq) not in held)
    res.lost_old, res.lost_last_s, res.lost_after = (
        len(old - held), len(last - held), len(after - held))
    killed = _poses(logs[0])
    seqs = [p.seq for p in killed if p.stamp_s < kill_t - 1.0]
    expected = sorted(seq for (n, seq), s in recorded.items()
                      if n == "pose" and s < kill_t - 1.0)
    res.pose_gap_before = sorted(set(expected) - set(seqs))
    if len(logs) > 1:
        later = [p.seq for p in _poses(logs[1])]
        last_seq = max(seq for (n, seq) in recorded if n == "pose")
        res.next_segment_ok = bool(
            later and later == list(range(later[0], later[-1] + 1)) and later[-1] == last_seq
            and all(p.stamp_s > kill_t for p in _poses(logs[1])))
    else:
        res.next_segment_ok = False
