"""lcnav-logger: messages per second with zero drops, its CPU per lockstep tick, the cost of the
Foxglove /viz topics, each beside its floor measured in the same run.

Run by hand from the repo root: ``.venv/bin/python benchmarks/bench_logger.py``.

1. Floor: the stock mcap ``Writer`` alone (this process, the logger's chunk size and LZ4) on
   the same Scan payloads (64 beams, the SPEC default sensor), and the logger's own write path
   (``Recorder._write``: validate, write, derive /viz) on them, viz on and off. Both in CPU
   time of this process (``time.process_time``), which other processes' load disturbs less
   than the wall clock.
2. Throughput: a real logger process; this process puts the encoded Scans on Zenoh (the bytes
   prepared in advance, so the publisher is not what limits) at stepped rates for a few seconds
   each. A step passes when the logger's stats (``stats/logger``) say every message was
   received and written, none dropped, and its write queue kept up: the oldest sample of a
   batch never waited more than ``--max-lag-s`` (the stats' ``queue->logger`` latency). The
   rate reported for a step is what was written: n / (publish time + the last lag). Per
   repeat, the highest passing step (a repeat ends at a drop or at two failed steps in a row:
   on a loaded machine one step can fail on a burst of others' work); the median over
   repeats. Beside it, the CPU per message of the logger and of a bare Python subscriber.
3. Lockstep tick: the bus messages of a lockstep run of the default scenario (a log made by
   ``lcnav up default --lockstep --no-video`` unless ``--log`` names one) replayed tick by tick
   into a real logger process at ``--tick-rate`` ticks/s; the logger process's CPU time
   (/proc, all its threads: Zenoh's, the writer's) per tick, viz on and off, beside its floor
   measured the same way: a bare Python subscriber process that only takes each sample's key,
   bytes and timestamp; and the write path alone in this process on the same messages.
"""

from __future__ import annotations

import argparse
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mcap.reader import make_reader  # noqa: E402
from mcap.writer import CompressionType, Writer  # noqa: E402

from services.bus import messages as m  # noqa: E402
from services.bus import topics  # noqa: E402
from services.bus import transport as tr  # noqa: E402
from services.record import recorder  # noqa: E402
from tests.services.zenoh_worker import finish, free_port, spawn  # noqa: E402

ROBOT = "bench"
Item = tuple[str, bytes]  # (topic name, payload)



def paced(n: int, rate_hz: float, t0: float) -> Iterator[int]:
    """0, 1, ... n - 1, each i yielded at t0 + i / rate_hz (sleeping only when ahead)."""
    for i in range(n):
        delay = t0 + i / rate_hz - time.perf_counter()
        if delay > 0.0005:
            time.sleep(delay)
        yield i

def scan(i: int) -> m.Scan:
    return m.Scan(
        stamp_s=0.05 * i,
        seq=i,
        tick=i,
        pose=(0.1, 0.2, 0.3),
        angle_min_rad=-3.14159,
        angle_increment_rad=0.0982,
        range_max_m=4.0,
        ranges=[1.0 + 0.01 * (k % 50) if k % 7 else None for k in range(64)],
    )


# ---------------------------------------------------------------------------------------------
# In this process: the floor and the logger's write path.


def raw_writer_rate(items: Sequence[Item], n: int) -> float:
    """msg/s of the stock mcap Writer alone (one channel per topic, 64 KiB LZ4 chunks)."""
    with tempfile.TemporaryDirectory() as d, open(Path(d) / "raw.mcap", "wb") as fh:
        w = Writer(fh, chunk_size=recorder.CHUNK_SIZE, compression=CompressionType.LZ4)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        cids = {name: w.register_channel(topics.key(ROBOT, name), "json", sid)
                for name in {name for name, _ in items}}
        t0 = time.process_time()
        for i in range(n):
            name, payload = items[i % len(items)]
            now = time.time_ns()
            w.add_message(cids[name], now, payload, now, i & 0xFFFFFFFF)
        dt = time.process_time() - t0
        w.finish()
    return n / dt


def write_path_s(items: Sequence[Item], n: int, viz: bool) -> float:
    """Seconds per message of the logger's write path (validate, write, derive) alone."""
    with tempfile.TemporaryDirectory() as d:
        rec = recorder.Recorder(Path(d) / "w.mcap", recorder.LoggerParams(viz=viz), ROBOT)
        keys = [(topics.key(ROBOT, name), payload) for name, payload in items]
        with rec._wlock:  # the writer thread idles: this thread writes
            t0 = time.process_time()
            for i in range(n):
                key, payload = keys[i % len(keys)]
                now = time.time_ns()
                rec._write(key, payload, now, now)
            dt = time.process_time() - t0
        st = rec.close()
        assert not st.dropped, st.dropped
    return dt / n


# ---------------------------------------------------------------------------------------------
# A real logger process.


def _cpu_s(pid: int) -> float:
    """CPU time (user + system, s) of a process, all its threads."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bare_subscriber(endpoint: str) -> int:
    """The floor of any Python subscriber: ``lcnav/**`` into a callback that takes the key,
    payload bytes and timestamp (what the logger's takes) and counts; its count published as
    ``stats/logger`` every 0.2 s. Runs as ``bench_logger.py --bare-subscriber ENDPOINT``."""
    n = [0]

    def taken(sample: Any) -> None:
        str(sample.key_expr), sample.payload.to_bytes(), sample.timestamp
        n[0] += 1

    with tr.open_node(tr.make_config(connect=[endpoint]), ROBOT, "logger") as node:
        sub = node.session.declare_subscriber(topics.ALL_PATTERN, taken)
        node.declare_alive()
        stats = node.publisher("stats/logger")
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        while not stop.wait(0.2):
            stats.publish(m.ServiceStats(stamp_s=time.time(), seq=0, service="bare",
                                         received={"all": n[0]}))
        sub.undeclare()
    return 0


class Logger:
    """A logger process (or the bare subscriber) on its own port, with raw publishers for the
    given topics."""

    def __init__(self, directory: Path, names: Sequence[str], viz: bool,
                 bare: bool = False) -> None:
        port = free_port()
        endpoint = [f"tcp/127.0.0.1:{port}"]
        self.node_cm = tr.open_node(tr.make_config(connect=endpoint), ROBOT, "bench")
        self.node = self.node_cm.__enter__()
        if bare:
            self.proc = spawn("benchmarks.bench_logger", "--bare-subscriber", endpoint[0])
        else:
            self.proc = spawn("services.logger", "--out", str(directory / "b.mcap"),
                              *tr.common_argv(ROBOT, connect=endpoint),
                              *([] if viz else ["--no-viz"]))
        self.node.wait_for_alive(["logger"], timeout_s=60)
        self.stats = self.node.subscribe("stats/logger")
        self.pubs: dict[str, Any] = {}
        for name in names:
            p = self.node.publisher(name)
            p.wait_matched(10)
            # the encoded bytes as they are, not re-encoded: the Zenoh publisher underneath
            self.pubs[name] = p._pub
        self.t_start = time.perf_counter()  # for the pid's start-up CPU to settle

    def cpu_s(self) -> float:
        return _cpu_s(self.proc.pid)

    def wait_written(self, counts: dict[str, int], timeout_s: float) -> m.ServiceStats | None:
        """The logger's first stats showing every message received (or a drop), else None."""
        try:
            return self.stats.wait_for(
                lambda s: all(s.received.get(k, 0) >= n for k, n in counts.items())
                or sum(s.dropped.values()) > 0, timeout_s=timeout_s)
        except tr.TransportError:
            return self.stats.latest

    def close(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        rc, err = finish(self.proc, 60)
        self.node_cm.__exit__(None, None, None)
        if rc != 0:
            raise SystemExit(f"logger exited {rc}: {err}")


def lag_s(st: m.ServiceStats) -> float:
    lat = st.latency_ms.get(recorder.QUEUE_HOP)
    return lat[2] / 1e3 if lat else 0.0


def throughput_step(rate_hz: float, seconds: float, viz: bool, max_lag_s: float,
                    payloads: Sequence[bytes], bare: bool = False) -> dict[str, Any]:
    """One logger process (or the bare subscriber), Scans at one rate: what it received,
    dropped, its lag, its rate, its CPU per message."""
    n = int(rate_hz * seconds)
    with tempfile.TemporaryDirectory() as d:
        lgp = Logger(Path(d), ["scan"], viz, bare)
        try:
            put = lgp.pubs["scan"].put
            cpu0 = lgp.cpu_s()
            t0 = time.perf_counter()
            for i in paced(n, rate_hz, t0):
                put(payloads[i % len(payloads)])
            pub_s = time.perf_counter() - t0
            st = lgp.wait_written({"all" if bare else "scan": n}, timeout_s=30)
            cpu = lgp.cpu_s() - cpu0
        finally:
            lgp.close()
    received = st.received.get("all" if bare else "scan", 0) if st else 0
    dropped = sum(st.dropped.values()) if st else n - received
    lag = lag_s(st) if st else float("inf")
    ok = received == n and dropped == 0 and lag <= max_lag_s
    return {"ok": ok, "n": n, "received": received, "dropped": dropped, "lag_s": lag,
            "published_hz": n / pub_s, "written_hz": n / (pub_s + lag),
            "cpu_us_per_msg": 1e6 * cpu / max(received, 1)}


# ---------------------------------------------------------------------------------------------
# Lockstep ticks.


def lockstep_log(out: Path) -> Path:
    """A lockstep run of the default scenario (its log.mcap)."""
    cmd = [sys.executable, "-m", "lcnav.cli", "up", "default", "--lockstep", "--no-video",
           "--quiet", "--out", str(out), "--port", str(free_port())]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        raise SystemExit(f"lcnav up failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return out / "log.mcap"


def ticks_of(log: Path) -> list[list[Item]]:
    """The bus messages of a log (robot r1, not the logger's own stats) grouped by tick: a
    group starts at each clock message."""
    ticks: list[list[Item]] = [[]]
    with open(log, "rb") as fh:
        for _, ch, msg in make_reader(fh).iter_messages(log_time_order=True):
            if not ch.topic.startswith("lcnav/r1/") or ch.topic.endswith("/stats/logger"):
                continue
            name = topics.parse(ch.topic).name
            if name == "clock" and ticks[-1]:
                ticks.append([])
            ticks[-1].append((name, bytes(msg.data)))
    return [t for t in ticks if t]


def tick_step(ticks: Sequence[Sequence[Item]], n_ticks: int, tick_rate: float,
              viz: bool, bare: bool = False) -> dict[str, Any]:
    """A logger process (or the bare subscriber) fed ``n_ticks`` ticks at ``tick_rate``: its
    CPU per tick."""
    names = sorted({name for t in ticks for name, _ in t})
    counts: dict[str, int] = {}
    for i in range(n_ticks):
        for name, _ in ticks[i % len(ticks)]:
            counts[name] = counts.get(name, 0) + 1
    if bare:
        counts = {"all": sum(counts.values())}
    with tempfile.TemporaryDirectory() as d:
        lgp = Logger(Path(d), names, viz, bare)
        try:
            puts = {name: p.put for name, p in lgp.pubs.items()}
            time.sleep(1.0)  # let the fresh process's start-up work end before measuring
            cpu0 = lgp.cpu_s()
            t0 = time.perf_counter()
            for i in paced(n_ticks, tick_rate, t0):
                for name, payload in ticks[i % len(ticks)]:
                    puts[name](payload)
            pub_s = time.perf_counter() - t0
            st = lgp.wait_written(counts, timeout_s=30)
            # idle CPU over the wait (its 1 s stats timer) is counted too: a small overestimate
            cpu = lgp.cpu_s() - cpu0
        finally:
            lgp.close()
    received = sum(st.received.get(k, 0) for k in counts) if st else 0
    dropped = sum(st.dropped.values()) if st else -1
    return {"ms_per_tick": 1e3 * cpu / n_ticks, "ticks_per_s": n_ticks / pub_s,
            "received": received, "expected": sum(counts.values()), "dropped": dropped,
            "msgs_per_tick": sum(counts.values()) / n_ticks}


# ---------------------------------------------------------------------------------------------


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="length of each rate step (s)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rates", type=float, nargs="+",
                    default=[10000, 20000, 30000, 40000, 50000, 60000, 80000],
                    help="Scan rates to step through (msg/s)")
    ap.add_argument("--max-lag-s", type=float, default=0.5,
                    help="most a sample may wait in the logger's queue for a step to pass (s)")
    ap.add_argument("--no-viz-steps", action="store_true",
                    help="also step the throughput with --no-viz")
    ap.add_argument("--log", type=Path, default=None,
                    help="lockstep log to replay (default: made with lcnav up)")
    ap.add_argument("--ticks", type=int, default=3000, help="ticks replayed per lockstep run")
    ap.add_argument("--tick-rate", type=float, default=1000.0,
                    help="ticks/s of the replay (the lockstep goal is 1,000)")
    ap.add_argument("--skip", choices=("throughput", "ticks"), action="append", default=[])
    ap.add_argument("--bare-subscriber", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.bare_subscriber:
        return bare_subscriber(args.bare_subscriber)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}, load average {os.getloadavg()[0]:.1f}", flush=True)

    payloads = [scan(i).encode() for i in range(1000)]
    items = [("scan", p) for p in payloads]
    floor = raw_writer_rate(items, 50_000)
    on, off = write_path_s(items, 20_000, True), write_path_s(items, 20_000, False)
    print(f"floor, in this process, Scan of {len(payloads[0])} bytes: stock mcap Writer "
          f"{floor:,.0f} msg/s; logger write path {1 / on:,.0f} msg/s with viz "
          f"({1e6 * on:.1f} us/msg), {1 / off:,.0f} without ({1e6 * off:.1f} us/msg)",
          flush=True)

    if "throughput" not in args.skip:
        for viz in (True, False) if args.no_viz_steps else (True,):
            best = []
            for rep in range(args.repeats):
                floor = raw_writer_rate(items, 50_000)
                ok_rate, failed = 0.0, 0
                for rate in args.rates:
                    r = throughput_step(rate, args.seconds, viz, args.max_lag_s, payloads)
                    print(f"  viz {'on ' if viz else 'off'} repeat {rep}: target {rate:6.0f} "
                          f"msg/s, put at {r['published_hz']:6.0f}, written {r['written_hz']:6.0f}"
                          f" -> received {r['received']}/{r['n']}, dropped {r['dropped']}, "
                          f"queue lag {r['lag_s'] * 1e3:.0f} ms, logger CPU "
                          f"{r['cpu_us_per_msg']:.1f} us/msg{'' if r['ok'] else '  FAIL'}",
                          flush=True)
                    # a lag from a burst of other load fails one step: two in a row, or a
                    # drop, end the repeat
                    failed = 0 if r["ok"] else failed + 1
                    if r["dropped"] or failed == 2:
                        break
                    if r["ok"]:
                        ok_rate = max(ok_rate, r["written_hz"])
                best.append(ok_rate)
                print(f"  repeat {rep}: {ok_rate:,.0f} msg/s with zero drops; floor (stock "
                      f"mcap Writer, same run) {floor:,.0f} msg/s: {ok_rate / floor:.0%} of it",
                      flush=True)
                if rep == 0 and viz:
                    r = throughput_step(args.rates[0], args.seconds, False, args.max_lag_s,
                                        payloads, bare=True)
                    print(f"  floor, a bare Python subscriber at {args.rates[0]:.0f} msg/s: "
                          f"{r['cpu_us_per_msg']:.1f} us/msg of CPU (the logger's is above)",
                          flush=True)
            print(f"logger, viz {'on' if viz else 'off'}: median {statistics.median(best):,.0f} "
                  "msg/s sustained with zero drops (per repeat: "
                  + ", ".join(f"{b:,.0f}" for b in best) + ")", flush=True)

    if "ticks" not in args.skip:
        with tempfile.TemporaryDirectory() as d:
            log = args.log or lockstep_log(Path(d) / "run")
            ticks = ticks_of(log)
        flat = [it for t in ticks for it in t]
        per_tick = len(flat) / len(ticks)
        on, off = write_path_s(flat, 20_000, True), write_path_s(flat, 20_000, False)
        print(f"lockstep log: {len(ticks)} ticks, {per_tick:.1f} bus messages per tick; write "
              f"path alone {1e3 * on * per_tick:.3f} ms/tick with viz, "
              f"{1e3 * off * per_tick:.3f} without (viz: {1e3 * (on - off) * per_tick:.3f} "
              "ms/tick)", flush=True)
        r = tick_step(ticks, args.ticks, args.tick_rate, False, bare=True)
        print(f"  floor, a bare Python subscriber (same run): {r['ms_per_tick']:.3f} ms CPU per "
              f"tick at {r['ticks_per_s']:.0f} ticks/s", flush=True)
        for viz in (True, False):
            r = tick_step(ticks, args.ticks, args.tick_rate, viz)
            print(f"  logger process, viz {'on ' if viz else 'off'}: {r['ms_per_tick']:.3f} ms "
                  f"CPU per tick at {r['ticks_per_s']:.0f} ticks/s ({r['msgs_per_tick']:.1f} "
                  f"msg/tick; received {r['received']}/{r['expected']}, dropped "
                  f"{r['dropped']})", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
