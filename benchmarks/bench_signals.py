"""Signal trials in bulk: every way of ending `lcnav up` x lockstep, real time and MAVLink mode.

Run by hand from the repo root (one trial is one `lcnav up` of ~6-10 s)::

    .venv/bin/python benchmarks/bench_signals.py                      # 10 of each: 120 trials
    .venv/bin/python benchmarks/bench_signals.py --trials 3 --json out.json
    .venv/bin/python benchmarks/bench_signals.py --hows TERM,KILL --modes mavlink

The trials are tests/faults/signaltrials.py's (tests/faults/test_signals.py runs a few): the
stack drives an endless scenario (MAVLink mode: the project's rover simulator on a thread of
this process, with its record of accepted guided targets), the launcher is ended one way
(TERM, HUP, INT, PIPE = the reader of its output pipe goes, by default; also GROUP-TERM,
TIMEOUT, TERM+KILL, KILL, ERROR), then the script waits for every process of the run to exit.
Printed per mode and way: trials, wrong exit codes, runs without summary.json (expected for
the SIGKILLed launcher), orphans (services still alive 20 s after the launcher ended), and the
time from the signal to the zero command reaching the vehicle, p50 / p99 / max: in simulation
the world's own log line "stopped integrating ... at wall time T" (the robot moves no more
after it); in MAVLink mode the first zero guided target the rover simulator accepted after the
signal. Also the time until the last service had exited. Trials run one after another: the
stop times are real-time measurements, and parallel runs on a small machine would measure
each other.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.faults.signaltrials import HOWS, MODES, SignalResult, run_trial


def _pct(xs: list[float]) -> str:
    if not xs:
        return "-"
    a = 1e3 * np.array(xs)
    return f"{np.percentile(a, 50):.0f} / {np.percentile(a, 99):.0f} / {a.max():.0f} ms"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=10, help="trials per mode and way (10)")
    ap.add_argument("--modes", default=",".join(MODES), help=f"of {', '.join(MODES)}")
    ap.add_argument("--hows", default="TERM,HUP,INT,PIPE", help=f"of {', '.join(HOWS)}")
    ap.add_argument("--json", type=Path, default=None, help="write every trial's figures here")
    args = ap.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    hows = [h for h in args.hows.split(",") if h]
    for name, allowed in (("mode", MODES), ("way", HOWS)):
        bad = set(modes if name == "mode" else hows) - set(allowed)
        if bad:
            ap.error(f"unknown {name}(s) {', '.join(sorted(bad))}: use {', '.join(allowed)}")
    results: list[SignalResult] = []
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="lcnav-signals-") as tmp:
        # Interleaved (mode, way) blocks, so the machine's load drifts over all of them alike.
        for i in range(args.trials):
            for mode in modes:
                for how in hows:
                    try:
                        res = run_trial(mode, how, Path(tmp) / f"{mode}-{how}-{i}")
                    except AssertionError as exc:  # the stack did not start: count, go on
                        print(f"{mode}/{how} #{i}: trial failed to start: {exc}", flush=True)
                        continue
                    results.append(res)
                    flag = "" if (res.exit_code == res.expected_exit and not res.orphans) \
                        else "  <-- " + res.describe().splitlines()[0]
                    stop = "-" if res.stop_s is None else f"{1e3 * res.stop_s:.0f} ms"
                    gone = ("-" if res.services_gone_s is None
                            else f"{res.services_gone_s:.2f} s")
                    print(f"{mode:8s} {how:10s} #{i}: exit {res.exit_code}, stop {stop}, "
                          f"gone {gone}{flag}", flush=True)
    wall = time.monotonic() - t0
    print(f"\n{len(results)} trials in {wall:.0f} s on {platform.machine()} "
          f"({os.cpu_count()} cores, Python {platform.python_version()}, {platform.node()})")
    header = ("| mode | way | trials | wrong exit | no summary | orphans | signal -> zero command "
              "p50 / p99 / max | -> all services gone p50 / p99 / max |")
    print(header)
    print("|---" * (header.count("|") - 1) + "|")
    for mode in modes:
        for how in hows:
            rs = [r for r in results if r.mode == mode and r.how == how]
            if not rs:
                continue
            print(f"| {mode} | {how} | {len(rs)} | "
                  f"{sum(r.exit_code != r.expected_exit for r in rs)} | "
                  f"{sum(r.summary is None for r in rs)} | {sum(len(r.orphans) for r in rs)} | "
                  f"{_pct([r.stop_s for r in rs if r.stop_s is not None])}"
                  f"{'' if all(r.stop_s is not None for r in rs) else ' (some none!)'} | "
                  f"{_pct([r.services_gone_s for r in rs if r.services_gone_s is not None])} |")
    stops = [r.stop_s for r in results if r.stop_s is not None]
    print(f"\nall: {sum(len(r.orphans) for r in results)} orphans, "
          f"{sum(r.summary is None and r.expected_exit >= 0 for r in results)} runs without a "
          f"summary (where the launcher lives to write one), "
          f"{sum(r.nonzero_after_zero for r in results)} non-zero targets after the zero one; "
          f"signal -> zero command {_pct(stops)}")
    if args.json is not None:
        args.json.write_text(json.dumps([{
            "mode": r.mode, "how": r.how, "exit_code": r.exit_code, "expected": r.expected_exit,
            "summary": r.summary is not None, "orphans": list(r.orphans.values()),
            "service_exit_codes": (r.summary or {}).get("exit_codes"),
            "stop_s": r.stop_s, "services_gone_s": r.services_gone_s,
            "nonzero_after_zero": r.nonzero_after_zero, "rover_at_rest": r.rover_at_rest}
            for r in results], indent=1))
    bad = any(r.orphans or r.exit_code != r.expected_exit for r in results)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
