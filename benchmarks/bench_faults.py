"""Kill -9 trials in bulk on the real-time stack, and runs under injected loss and delay.

Run by hand from the repo root (one trial is one `lcnav up --realtime` of ~15 s)::

    .venv/bin/python benchmarks/bench_faults.py                    # 30 kill trials + 3 loss runs
    .venv/bin/python benchmarks/bench_faults.py --trials 6 --loss-trials 1 --json out.json

The trials are tests/faults/killtrials.py's (the same as tests/faults/test_kills.py runs a
few of): a seeded RNG picks the service to SIGKILL (navigator; estimator, under
``--perception estimated``; logger; each once per block of three) and the tick at which to kill
it. Printed: trials run, kills survived (the run reached its target, the service was restarted
and the robot moved again, or the restarted logger wrote the next segment), collisions (must
be 0), the stop time after navigator and estimator kills (kill -> first zero-speed pose, p50 /
p99 / max, against its analytic bound stale + 1 or 2 ticks, and what is left after removing the
world's own lateness on its tick grid), messages lost per logger kill (older than kill - 1 s:
must be 0; within the last second; during the downtime) and, for the runs with
``--inject-loss P --inject-delay-ms D``, outcome, injected drops per service and hop latency.
Trials run one after another: the stop times are real-time measurements, and parallel runs on a
small machine would measure each other.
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

from tests.faults.killtrials import Trial, TrialResult, plan, run_trial, stop_bound_s


def _pct(xs: list[float]) -> str:
    if not xs:
        return "-"
    a = np.asarray(xs)
    return (f"p50 {np.percentile(a, 50) * 1e3:.0f} ms, p99 {np.percentile(a, 99) * 1e3:.0f} ms, "
            f"max {a.max() * 1e3:.0f} ms (n={a.size})")


def survived(r: TrialResult) -> bool:
    """The run still reached its target without collision, the killed service was restarted,
    and the stack resumed: the robot moved again after its stop, or the logger's next segment
    holds every later pose."""
    if r.outcome != "reached" or r.collisions or r.restarts < 1:
        return False
    if r.trial.service == "logger":
        return bool(r.next_segment_ok) and r.lost_old == 0
    return bool(r.moved_again)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=30, help="kill trials (default 30)")
    p.add_argument("--seed", type=int, default=2024, help="seed of the trial plan")
    p.add_argument("--loss-trials", type=int, default=3, help="runs with injected loss/delay")
    p.add_argument("--loss", type=float, default=0.1, help="injected loss probability")
    p.add_argument("--delay-ms", type=float, default=20.0, help="injected delay (ms)")
    p.add_argument("--out", type=Path, default=None, help="keep the runs here (default: tmp)")
    p.add_argument("--json", type=Path, default=None, help="write every trial's figures here")
    args = p.parse_args(argv)

    trials = plan(args.trials, args.seed)
    rng = np.random.default_rng([args.seed, 1])
    trials += [Trial(args.trials + i, None, 0, int(rng.integers(0, 2**31 - 1)), args.loss,
                     args.delay_ms) for i in range(args.loss_trials)]
    root = args.out or Path(tempfile.mkdtemp(prefix="bench-faults-"))
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cpus, load "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}; runs in {root}", flush=True)
    results: list[TrialResult] = []
    t0 = time.monotonic()
    for t in trials:
        r = run_trial(t, root)
        results.append(r)
        extra = (f"stop {r.stop_s:.3f} s" if r.stop_s is not None else
                 f"lost old {r.lost_old} last-1s {r.lost_last_s} down {r.lost_after}"
                 if t.service == "logger" else "")
        print(f"  {t.name:<34} kill@{t.kill_tick:<4} {r.outcome:<9} restarts {r.restarts} "
              f"{extra}", flush=True)
    wall = time.monotonic() - t0

    kills = [r for r in results if r.trial.service is not None]
    print(f"\ntrials run: {len(kills)} kills + {len(results) - len(kills)} loss/delay runs "
          f"in {wall:.0f} s (load now {os.getloadavg()[0]:.1f})")
    print(f"kills survived: {sum(survived(r) for r in kills)}/{len(kills)}")
    print(f"collisions: {sum(r.collisions for r in results)} (must be 0)")
    for service in ("navigator", "estimator"):
        rs = [r for r in kills if r.trial.service == service]
        stops = [r.stop_s for r in rs if r.stop_s is not None]
        excess = [r.stop_s - stop_bound_s(service) - (r.lateness_s or 0.0)
                  for r in rs if r.stop_s is not None]
        print(f"stop time after a {service} kill (bound {stop_bound_s(service) * 1e3:.0f} ms): "
              f"{_pct(stops)}; never stopped: {len(rs) - len(stops)}")
        if excess:
            print(f"  beyond bound + world lateness: max {max(excess) * 1e3:+.1f} ms, "
                  f"p99 {np.percentile(excess, 99) * 1e3:+.1f} ms")
        lat = [r.lateness_s for r in rs if r.lateness_s is not None]
        if lat:
            print(f"  world lateness at the stop pose: max {max(lat) * 1e3:.1f} ms")
    lg = [r for r in kills if r.trial.service == "logger"]
    if lg:
        print(f"logger kills: {len(lg)}; messages lost per kill (clock, pose, scan, obstacles, "
              f"cmd_vel, nav_state):")
        for label, attr in (("older than kill - 1 s", "lost_old"),
                            ("in the last second", "lost_last_s"),
                            ("during the downtime", "lost_after")):
            xs = [getattr(r, attr) for r in lg]
            print(f"  {label}: mean {np.mean(xs):.1f}, max {max(xs)}, total {sum(xs)}")
        print(f"  pose gaps before kill - 1 s: {sum(len(r.pose_gap_before) for r in lg)}; "
              f"next segment complete: {sum(bool(r.next_segment_ok) for r in lg)}/{len(lg)}")
    for r in results:
        if r.trial.service is not None:
            continue
        drops = r.injected_drops()
        frac = ", ".join(f"{n} {lost}/{lost + rec} ({lost / max(lost + rec, 1):.3f})"
                         for n, (lost, rec) in drops.items() if n != "logger")
        lat = r.summary.get("latency_ms", {})
        hops = ", ".join(f"{h} p50 {lat[h]['p50_ms']:.1f} ms" for h in
                         ("pose->navigator", "cmd_vel->world", "scan->cmd_vel") if h in lat)
        print(f"loss {r.trial.loss:g} delay {r.trial.delay_ms:g} ms: {r.outcome}, collisions "
              f"{r.collisions}, stale stops {r.summary.get('stale_stops')}, missed ticks "
              f"{r.summary.get('missed_ticks')}; injected drops {frac}; {hops}")
    if args.json:
        args.json.write_text(json.dumps([r.as_dict() for r in results], indent=1, default=str))
    bad = sum(r.collisions for r in results) or not all(survived(r) for r in kills)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
