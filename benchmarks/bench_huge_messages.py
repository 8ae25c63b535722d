"""Huge and flooding messages: how long the navigator stalls, how much memory the logger takes.

Run by hand from the repo root: ``.venv/bin/python benchmarks/bench_huge_messages.py``.
It uses only raw Zenoh puts and the services' command lines, so it also runs against an older
checkout (``PYTHONPATH=/path/to/old/checkout``) for a before/after figure.

1. navigator stall: a real navigator (``--mode realtime``); this script plays the world at
   20 Hz (goal, obstacles, pose) and records when each command arrives. Once it drives, one
   *valid* obstacles message of ``--tracks`` tracks (1e5: ~23 MB of JSON) is put. Reported: the
   longest gap between two commands after it (one tick is 50 ms), and the obstacles drops the
   navigator counts.
2. logger memory: a real logger; this script puts ``--floods`` huge obstacles messages, then
   a flood of ``--scans`` 2000-beam scans as fast as Zenoh takes them, sampling the logger's
   resident memory (VmRSS from /proc/PID/status, and its peak VmHWM) every 10 ms. Reported:
   the peak, what the logger counted as dropped, and how long it took to catch up.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import itertools

import zenoh

from services.bus import messages as m
from services.bus import topics
from services.bus import transport as tr
from tests.faults.test_huge_messages import NEAR, huge_payload
from tests.services.zenoh_worker import finish, free_port, spawn

BLOCK = zenoh.CongestionControl.BLOCK


def rss_mb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of ``pid`` in MB."""
    fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text()
                  .splitlines() if ":" in line)
    return (int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024)


def navigator_stall(huge: bytes, seconds: float) -> dict[str, object]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = tr.make_config(connect=[endpoint])
    arrivals: list[float] = []
    with tr.open_session(cfg) as s:
        proc = spawn("services.navigator", "--mode", "realtime", "--scenario", "default",
                     *tr.common_argv("r1", connect=[endpoint]))
        stats: list[dict[str, object]] = []
        try:
            s.declare_subscriber(topics.key("r1", "cmd_vel"),
                                 lambda _: arrivals.append(time.monotonic()))
            s.declare_subscriber(topics.stats_key("r1", "navigator"),
                                 lambda x: stats.append(json.loads(x.payload.to_bytes())))
            goal = m.Goal(stamp_s=0.0, seq=0, x_m=18.5, y_m=18.5, radius_m=0.2).encode()
            t0 = time.monotonic()
            t_huge = None
            k = 0
            while time.monotonic() - t0 < seconds:
                now = time.time()
                if k % 20 == 0:
                    s.put(topics.key("r1", "goal"), goal)
                if t_huge is None and len(arrivals) > 40:
                    t_huge = time.monotonic()
                    s.put(topics.key("r1", "obstacles"), huge, congestion_control=BLOCK)
                s.put(topics.key("r1", "obstacles"), m.Obstacles(
                    stamp_s=now, seq=k, tick=k, source="truth", tracks=NEAR).encode())
                s.put(topics.key("r1", "pose"), m.Pose(
                    stamp_s=now, seq=k, tick=k, x_m=1.5, y_m=1.5, theta_rad=0.78, v_m_s=0.0,
                    w_rad_s=0.0).encode())
                k += 1
                time.sleep(max(0.0, t0 + k * 0.05 - time.monotonic()))
        finally:
            proc.send_signal(signal.SIGTERM)
            finish(proc, 20.0)
    after = [t for t in arrivals if t_huge is not None and t >= t_huge]
    gaps = [b - a for a, b in itertools.pairwise(after)]
    first = (after[0] - t_huge) if after and t_huge is not None else None
    last = stats[-1] if stats else {}
    return {"huge_bytes": len(huge), "commands_after": len(after),
            "first_command_after_s": first, "max_gap_after_s": max(gaps, default=None),
            "dropped": last.get("dropped"), "drop_reasons": last.get("drop_reasons")}


def logger_memory(huge: bytes, floods: int, scans: int, out: Path) -> dict[str, object]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    scan = m.Scan(stamp_s=0.0, seq=0, tick=0, pose=(0.0, 0.0, 0.0), angle_min_rad=-3.0,
                  angle_increment_rad=0.003, range_max_m=4.0,
                  ranges=[1.0 + 1e-4 * i for i in range(2000)]).encode()
    with tr.open_session(tr.make_config(connect=[endpoint])) as s:
        proc = spawn("services.logger", "--out", str(out),
                     *tr.common_argv("r1", connect=[endpoint]))
        peak = [0.0]
        stop = threading.Event()

        def sample() -> None:
            while not stop.wait(0.01):
                try:
                    peak[0] = max(peak[0], rss_mb(proc.pid)[1])
                except (OSError, KeyError):
                    return

        stats: list[dict[str, object]] = []
        s.declare_subscriber(topics.stats_key("r1", "logger"),
                             lambda x: stats.append(json.loads(x.payload.to_bytes())))
        try:
            tr.wait_for_alive(s, "r1", ["logger"], 60.0)
            idle = rss_mb(proc.pid)[0]
            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()
            t0 = time.monotonic()
            for _ in range(floods):
                s.put(topics.key("r1", "obstacles"), huge, congestion_control=BLOCK)
            for _ in range(scans):
                s.put(topics.key("r1", "scan"), scan, congestion_control=BLOCK)
            sent_s = time.monotonic() - t0
            want = floods + scans
            while True:  # until the logger has accounted for every message
                last = stats[-1] if stats else {}
                done = sum(last.get("received", {}).values()) + sum(  # type: ignore[union-attr]
                    last.get("dropped", {}).values())  # type: ignore[union-attr]
                if done >= want or time.monotonic() - t0 > 300:
                    break
                time.sleep(0.2)
            caught_up_s = time.monotonic() - t0
        finally:
            stop.set()
            proc.send_signal(signal.SIGTERM)
            finish(proc, 120.0)
    last = stats[-1] if stats else {}
    return {"idle_rss_mb": round(idle, 1), "peak_rss_mb": round(peak[0], 1),
            "sent_in_s": round(sent_s, 2), "accounted_in_s": round(caught_up_s, 2),
            "received": last.get("received"), "dropped": last.get("dropped"),
            "drop_reasons": last.get("drop_reasons")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=100_000)
    ap.add_argument("--floods", type=int, default=3, help="huge messages put to the logger")
    ap.add_argument("--scans", type=int, default=5000, help="2000-beam scans put to the logger")
    ap.add_argument("--seconds", type=float, default=8.0, help="navigator trial length")
    args = ap.parse_args()
    import tests.faults.test_huge_messages as th

    th.HUGE_TRACKS = args.tracks
    huge = huge_payload(0)
    print(f"one obstacles message of {args.tracks} tracks: {len(huge) / 1e6:.1f} MB", flush=True)
    print("navigator:", json.dumps(navigator_stall(huge, args.seconds)), flush=True)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        print("logger:", json.dumps(logger_memory(huge, args.floods, args.scans,
                                                  Path(d) / "log.mcap")), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
