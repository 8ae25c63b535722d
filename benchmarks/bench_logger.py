"""Messages per second lcnav-logger sustains with zero drops (real logger process).

Run by hand from the repo root: ``.venv/bin/python benchmarks/bench_logger.py``.
Publishes Scan messages (64 beams, the SPEC default sensor; ~1.3 kB of JSON each, plus the
Foxglove LaserScan the logger derives) at stepped rates for a few seconds each, then reads the
logger's own stats (``stats/logger``) to check that every message was received and nothing
dropped. Reports, per repeat, the highest step sustained with zero drops; prints the median.
"""

from __future__ import annotations

import argparse
import os
import platform
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.bus import messages as m
from services.bus import transport as tr
from tests.services.zenoh_worker import finish, free_port, spawn


def scan(i: int) -> m.Scan:
    return m.Scan(
        stamp_s=0.05 * i,
        seq=0,
        tick=i,
        pose=(0.1, 0.2, 0.3),
        angle_min_rad=-3.14159,
        angle_increment_rad=0.0982,
        range_max_m=4.0,
        ranges=[1.0 + 0.01 * (k % 50) if k % 7 else None for k in range(64)],
    )


def run_step(rate_hz: float, seconds: float) -> tuple[bool, int, int, float]:
    """One logger process, one rate. Returns (all received and zero drops, received, dropped,
    achieved publish rate in msg/s: the publisher itself may not keep up with the target)."""
    port = free_port()
    with tempfile.TemporaryDirectory() as d:
        cfg = tr.make_config(connect=[f"tcp/127.0.0.1:{port}"])
        with tr.open_node(cfg, "bench", "bench") as node:
            proc = spawn(
                "services.logger",
                "--out",
                str(Path(d) / "b.mcap"),
                *tr.common_argv("bench", connect=[f"tcp/127.0.0.1:{port}"]),
            )
            try:
                node.wait_for_alive(["logger"], timeout_s=20)
                stats = node.subscribe("stats/logger")
                pub = node.publisher("scan")
                pub.wait_matched(10)
                msgs = [scan(i) for i in range(1000)]
                n = int(rate_hz * seconds)
                t0 = time.perf_counter()
                for i in range(n):
                    # pace: publish message i at t0 + i / rate
                    delay = t0 + i / rate_hz - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                    pub.publish(msgs[i % 1000])
                achieved = n / (time.perf_counter() - t0)
                try:
                    st = stats.wait_for(
                        lambda s: s.received.get("scan", 0) >= n or sum(s.dropped.values()) > 0,
                        timeout_s=10,
                    )
                    received, dropped = st.received.get("scan", 0), sum(st.dropped.values())
                except tr.TransportError:
                    last = stats.latest
                    received = last.received.get("scan", 0) if last else 0
                    dropped = n - received
            finally:
                proc.send_signal(signal.SIGTERM)
                finish(proc, 30)
    return received == n and dropped == 0, received, dropped, achieved


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rates", type=float, nargs="+", default=[1000, 2000, 4000, 8000, 16000])
    args = ap.parse_args()
    best = []
    for rep in range(args.repeats):
        ok_rate = 0.0
        for rate in args.rates:
            ok, received, dropped, achieved = run_step(rate, args.seconds)
            print(
                f"repeat {rep}: target {rate:6.0f} msg/s, published at {achieved:6.0f} msg/s "
                f"-> received {received}, dropped {dropped}{'' if ok else '  FAIL'}",
                flush=True,
            )
            if not ok:
                break
            ok_rate = max(ok_rate, achieved)
        best.append(ok_rate)
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}; Scan with 64 beams, viz on"
    )
    print("highest zero-drop rate per repeat (msg/s):", ", ".join(f"{b:.0f}" for b in best))
    print(f"median: {statistics.median(best):.0f} msg/s sustained with zero drops")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
