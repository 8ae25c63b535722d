"""Bare Zenoh relay A -> B -> C -> A over loopback: round trips per second.

Run by hand from the repo root: ``.venv/bin/python benchmarks/bench_zenoh_relay.py``.
A (this process) puts a small payload on ``bench/ab``; B (a subprocess) forwards it to
``bench/bc``; C forwards it to ``bench/ca``; A waits for it and sends the next one (one in
flight, so this is the latency-bound rate). Sessions use the lcnav loopback default (peer mode,
multicast off, rendezvous on an OS-chosen port). Prints the median of the repeats.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from services.bus import transport as tr
from tests.services.zenoh_worker import free_port


def relay(port: int, src: str, dst: str) -> None:
    with tr.open_session(tr.make_config(connect=[f"tcp/127.0.0.1:{port}"])) as s:
        pub = s.declare_publisher(dst, congestion_control=zenoh.CongestionControl.BLOCK)
        s.declare_subscriber(src, lambda sample: pub.put(sample.payload))
        token = s.liveliness().declare_token(f"bench/alive/{src}")
        sys.stdin.read()  # until the parent closes our stdin
        del token


def machine() -> str:
    """The machine line every lcnav benchmark prints: the figures depend on it."""
    try:
        load = "load average " + " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        load = "load unknown"
    return (f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
            f"{platform.python_version()}, {platform.system()} {platform.release()}, {load}")


@contextlib.contextmanager
def ring(timeout_s: float = 30.0) -> Iterator[Callable[[float], float]]:
    """Start the two relay processes, wait for them and for one warm-up round trip, and yield
    a function that measures round trips/s over a given number of seconds."""
    port = free_port()
    with tr.open_session(tr.make_config(connect=[f"tcp/127.0.0.1:{port}"])) as s:
        procs = [
            subprocess.Popen(
                [sys.executable, __file__, "--relay", str(port), a, b], stdin=subprocess.PIPE
            )
            for a, b in (("bench/ab", "bench/bc"), ("bench/bc", "bench/ca"))
        ]
        try:
            got = threading.Event()
            s.declare_subscriber("bench/ca", lambda _s: got.set())
            pub = s.declare_publisher("bench/ab",
                                      congestion_control=zenoh.CongestionControl.BLOCK)
            ready = threading.Event()
            seen: set[str] = set()

            def on_alive(sample: zenoh.Sample) -> None:
                seen.add(str(sample.key_expr))
                if len(seen) == 2:
                    ready.set()

            s.liveliness().declare_subscriber("bench/alive/**", on_alive, history=True)
            if not ready.wait(timeout_s):
                raise SystemExit(f"relays did not come up in {timeout_s:g} s")
            payload = b"x" * 64
            # Warm-up round trip (also proves the whole ring is connected).
            while True:
                got.clear()
                pub.put(payload)
                if got.wait(0.5):
                    break

            def round_trips_per_s(seconds: float) -> float:
                n, t0 = 0, time.perf_counter()
                while time.perf_counter() - t0 < seconds:
                    got.clear()
                    pub.put(payload)
                    if not got.wait(5):
                        raise SystemExit("a round trip was lost")
                    n += 1
                return n / (time.perf_counter() - t0)

            yield round_trips_per_s
        finally:
            for p in procs:
                p.stdin.close()  # type: ignore[union-attr]
                p.wait(15)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0, help="duration of one repeat (s)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--relay", nargs=3, metavar=("PORT", "SRC", "DST"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.relay:
        relay(int(args.relay[0]), args.relay[1], args.relay[2])
        return 0
    with ring(timeout_s=20.0) as measure:
        rates = [measure(args.seconds) for _ in range(args.repeats)]
    print(machine() + "; eclipse-zenoh 1.x (loopback, peer mode)")
    print("round trips/s per repeat:", ", ".join(f"{r:.0f}" for r in rates))
    med = statistics.median(rates)
    print(f"median: {med:.0f} round trips/s ({1e6 / med:.0f} us per A->B->C->A round trip)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
