"""Per-message cost of building, encoding and decoding every payload type, in microseconds.

Run by hand from the repo root:

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_messages.py

It imports ``services`` from PYTHONPATH when set (so ``PYTHONPATH=/other/checkout`` measures
that checkout's messages with this same script) and from this repository otherwise; the tree
measured is printed. It uses only names every version of ``services/bus/messages.py`` has: the
payload classes built with keyword arguments, ``encode()``, and the registry's
``TopicSpec.decode`` (what a subscriber runs: size limits, then the typed decode).

For each type, with realistic sizes (``--beams`` ranges per scan, ``--tracks`` tracks per
obstacles message and obstacles per truth message), it times three things, each the median
over ``--repeats`` of the mean over a batch of calls:

- build: the constructor (which validates and normalises the values);
- encode: ``msg.encode()``;
- decode: ``TOPICS[name].decode(payload)`` (bounded, validating).

``--msgpack`` adds, when msgspec is importable and the messages are msgspec Structs,
MessagePack encode and decode of the same Structs (the question of issue 14: is it worth a
second wire format?), and ``--e2e`` the time one payload takes from ``put`` on one Zenoh
session to the subscriber's callback on another over TCP on 127.0.0.1, for the JSON and the
MessagePack bytes of the same scan and obstacles messages.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import statistics
import sys
import threading
import time
import timeit
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
try:  # PYTHONPATH first: the checkout to measure
    import services  # noqa: F401
except ImportError:
    sys.path.insert(0, str(REPO))

from services.bus import messages as m  # noqa: E402
from services.bus import topics  # noqa: E402

# ---------------------------------------------------------------------------------------------
# Realistic messages (the sizes the stack sends).


def _covariance(i: int) -> list[list[float]]:
    return [[(0.01 + 0.001 * i) if r == c else 0.0001 * (r + c) for c in range(5)]
            for r in range(5)]  # fmt: skip


def sample_messages(beams: int, tracks: int) -> dict[str, tuple[str, Any]]:
    """Topic name -> (message class name, keyword arguments) for every payload type."""
    stamp = {"stamp_s": 12.349999999999998, "seq": 247}
    ranges = [None if i % 9 == 4 else round(0.3 + 3.7 * abs(math.sin(0.37 * i)), 6) + 1e-9 * i
              for i in range(beams)]  # fmt: skip
    truth_obstacles = [
        {"id": i, "kind": "rectangle" if i % 4 == 0 else "circle",
         "ellipse": [1.5 * i - 3.1, 0.7 * i + 0.2, 0.61 + 0.1 * i, 0.6, 0.1 * i],
         "vertices": [[1.5 * i - 3.5, 0.7 * i], [1.5 * i - 2.7, 0.7 * i],
                      [1.5 * i - 2.7, 0.7 * i + 0.4], [1.5 * i - 3.5, 0.7 * i + 0.4]]
         if i % 4 == 0 else [],
         "vx_m_s": 0.1 * (i % 3), "vy_m_s": -0.05 * (i % 2)}
        for i in range(tracks)
    ]  # fmt: skip
    track_list = [
        {"id": i + 1, "ellipse": [1.5 * i - 3.1, 0.7 * i + 0.2, 0.61 + 0.1 * i, 0.6, 0.1 * i],
         "covariance": _covariance(i), "n_points": 17 + i, "last_seen_s": 12.3,
         "vx_m_s": 0.1 * (i % 3), "vy_m_s": -0.05 * (i % 2)}
        for i in range(tracks)
    ]  # fmt: skip
    topic_names = ["clock", "pose", "scan", "obstacles", "cmd_vel", "nav_state", "safety"]
    counters = {t: 4321 + i for i, t in enumerate(topic_names)}
    return {
        "clock": ("Clock", {**stamp, "tick": 247, "t_s": 12.35, "dt_s": 0.05, "mode": "lockstep"}),
        "pose": ("Pose", {**stamp, "tick": 247, "x_m": 3.141592653589793, "y_m": -1.2345678901,
                          "theta_rad": 0.7853981633974483, "v_m_s": 0.4999999, "w_rad_s": -0.125}),
        "scan": ("Scan", {**stamp, "tick": 247, "pose": [3.14159, -1.23456, 0.785398],
                          "angle_min_rad": -math.pi, "angle_increment_rad": 2 * math.pi / beams,
                          "range_max_m": 4.0, "ranges": ranges}),
        "truth": ("Truth", {**stamp, "tick": 247, "obstacles": truth_obstacles,
                            "target": [9.0, 9.0, 0.2]}),
        "obstacles": ("Obstacles", {**stamp, "tick": 247, "source": "estimated",
                                    "tracks": track_list}),
        "goal": ("Goal", {**stamp, "x_m": 9.0, "y_m": 9.0, "radius_m": 0.2}),
        "cmd_vel": ("CmdVel", {**stamp, "tick": 247, "v_m_s": 0.4999999, "w_rad_s": -0.125}),
        "nav_state": ("NavState", {
            **stamp, "tick": 247, "controller": "avoidance", "avoided_id": 3, "direction": 1,
            "phase": "repulsive", "theta_d_rad": 0.912, "theta_e_rad": -0.0123,
            "v_nominal_m_s": 0.5, "w_nominal_rad_s": 0.31, "v_m_s": 0.4999999, "w_rad_s": 0.3,
            "G_v": 0.01, "G_w": -0.02, "T_s": 1.7, "V": 0.000123, "stability_ok": True,
            "events": ["switched_obstacle"], "stop_reason": "", "v_unfiltered_m_s": 0.5,
            "w_unfiltered_rad_s": 0.31, "filter": "ellipse", "filter_stability_ok": True}),
        "safety": ("SafetyState", {
            **stamp, "tick": 247, "v_unfiltered_m_s": 0.5, "w_unfiltered_rad_s": 0.31,
            "v_m_s": 0.4999999, "w_rad_s": 0.3, "dv_m_s": -1e-7, "dw_rad_s": -0.01,
            "filter": "ellipse", "intervened": True, "h_min_m": 0.73}),
        "events": ("WorldEvent", {**stamp, "tick": 247, "kind": "reached",
                                  "detail": "target reached at t=12.35 s"}),
        "vehicle_status": ("VehicleStatus", {
            **stamp, "autopilot": "ardupilot", "mode": "GUIDED", "armed": True,
            "ekf_ready": True, "link_alive": True, "valid": True,
            "statustext": "EKF3 IMU0 is using GPS", "commanding": True}),
        "vehicle_limits": ("VehicleLimits", {
            **stamp, "autopilot": "ardupilot", "kinematic": "unicycle", "r_min_m": 0.0,
            "v_max_m_s": 2.0, "w_max_rad_s": 1.5, "lateral_accel_max_m_s2": 0.0,
            "accel_max_m_s2": 1.0, "decel_max_m_s2": 1.6, "alpha_max_rad_s2": 0.0,
            "command_timeout_s": 0.5, "braking_factor": 0.8,
            "params": {f"PARAM_{i}": 0.5 * i for i in range(12)},
            "fallbacks": {"ATC_DECEL_MAX": "not set: the default 0 means no limit"}}),
        "result": ("RunResult", {
            **stamp, "outcome": "reached", "final_pose": [9.0, 8.9, 0.7], "seed": 3,
            "metrics": {
                "I_v": 0.0123, "I_w": 0.456, "time_to_target_s": 12.35, "path_length_m": 13.9,
                "min_clearance_m": 0.31, "collisions": 0, "stability_violations": 0,
                "ticks": 247, "duration_s": 12.35, "events": {"reached": 1, "started": 1},
                "interventions": 3, "intervention_fraction": 0.012, "filter_brakes": 1,
                "filter_dv_sum": 0.4, "filter_dw_sum": 1.2, "filter_stability_violations": 0,
                "max_obstacle_switches_1s": 1}}),
        "stats/world": ("ServiceStats", {
            **stamp, "service": "world", "received": counters, "published": counters,
            "dropped": {"scan": 2}, "drop_reasons": {"scan: too large": 2},
            "latency_ms": {h: [0.8, 2.5, 7.0, 4000] for h in ("pose", "scan", "cmd_vel")}}),
        "log/gap": ("LogGap", {**stamp, "topic": "lcnav/r1/scan", "reason": "queue full",
                               "count": 12, "size_bytes": 18_000, "first_s": 1.5,
                               "last_s": 2.5}),
    }


def spec_of(name: str) -> Any:
    if name == "log/gap":
        return topics.LOG_GAP
    if name.startswith("stats/"):
        return topics.STATS_SPEC
    return topics.TOPICS[name]


# ---------------------------------------------------------------------------------------------
# Timing.


def per_call_us(fn: Callable[[], Any], repeats: int, budget_s: float) -> float:
    """Median over ``repeats`` of the mean time (us) of a batch sized to take ~budget_s."""
    timer = timeit.Timer(fn)
    number, _ = timer.autorange()  # smallest batch of >= 0.2 s
    number = max(1, int(number * budget_s / 0.2))
    return statistics.median(t / number for t in timer.repeat(repeats, number)) * 1e6


def machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import msgspec

        ms = f"msgspec {msgspec.__version__}"
    except ImportError:
        ms = "no msgspec"
    load = ""
    if hasattr(os, "getloadavg"):
        load = ", load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    return (f"{model}, {os.cpu_count()} CPUs{load}; Python {platform.python_version()}, {ms}")


def measure(args: argparse.Namespace) -> list[dict[str, Any]]:
    rows = []
    for name, (cls_name, kwargs) in sample_messages(args.beams, args.tracks).items():
        cls = getattr(m, cls_name)
        msg = cls(**kwargs)
        payload = msg.encode()
        spec = spec_of(name)
        assert spec.decode(payload) == msg, name
        row = {"topic": name, "type": cls_name, "bytes": len(payload),
               "build_us": per_call_us(lambda c=cls, k=kwargs: c(**k), args.repeats, args.budget_s),
               "encode_us": per_call_us(msg.encode, args.repeats, args.budget_s),
               "decode_us": per_call_us(lambda s=spec, p=payload: s.decode(p), args.repeats,
                                        args.budget_s)}  # fmt: skip
        if args.msgpack:
            row |= msgpack_costs(cls, msg, args)
        rows.append(row)
    return rows


def _is_struct(msg: Any) -> bool:
    try:
        import msgspec
    except ImportError:
        return False
    return isinstance(msg, msgspec.Struct)


def msgpack_costs(cls: type, msg: Any, args: argparse.Namespace) -> dict[str, Any]:
    if not _is_struct(msg):
        return {}
    import msgspec

    enc, decode = msgspec.msgpack.Encoder(), msgpack_decoder(cls)
    blob = enc.encode(msg)
    assert decode(blob) == msg
    return {"msgpack_bytes": len(blob),
            "msgpack_encode_us": per_call_us(lambda: enc.encode(msg), args.repeats, args.budget_s),
            "msgpack_decode_us": per_call_us(lambda: decode(blob), args.repeats,
                                             args.budget_s)}  # fmt: skip


def msgpack_decoder(cls: type) -> Callable[[bytes], Any]:
    """A MessagePack decoder of ``cls`` as messages.py would run it: in its "already typed"
    state, so that construction's second validation pass is skipped as it is for JSON."""
    import msgspec

    dec = msgspec.msgpack.Decoder(cls)
    typed = getattr(m, "_typed_decode", None)
    return dec.decode if typed is None else functools.partial(typed, dec)


# ---------------------------------------------------------------------------------------------
# End to end over Zenoh: put on one session, callback on another (TCP on 127.0.0.1).


def zenoh_hop_us(payload: bytes, n: int) -> float:
    """Median time (us) from put to the other session's callback, one payload in flight."""
    import zenoh

    from services.bus import transport as tr
    from tests.services.zenoh_worker import free_port

    port = free_port()
    # both meet at one rendezvous endpoint (the first listens on it, the second connects)
    listen = tr.loopback_config(rendezvous=[f"tcp/127.0.0.1:{port}"])
    connect = tr.loopback_config(rendezvous=[f"tcp/127.0.0.1:{port}"])
    got = threading.Event()
    times: list[float] = []
    with zenoh.open(listen) as a, zenoh.open(connect) as b:
        sub = b.declare_subscriber("bench/hop", lambda s: got.set())
        pub = a.declare_publisher("bench/hop")
        for _ in range(50):  # until the route is up
            got.clear()
            pub.put(payload)
            if got.wait(0.2):
                break
        for _ in range(n):
            got.clear()
            t0 = time.perf_counter()
            pub.put(payload)
            if not got.wait(2.0):
                raise RuntimeError("a sample was lost on loopback")
            times.append(time.perf_counter() - t0)
        sub.undeclare()
    return statistics.median(times) * 1e6


def end_to_end(args: argparse.Namespace) -> list[str]:
    import msgspec

    out = []
    samples = sample_messages(args.beams, args.tracks)
    for name in ("scan", "obstacles"):
        cls_name, kwargs = samples[name]
        cls = getattr(m, cls_name)
        msg = cls(**kwargs)
        if not _is_struct(msg):
            return ["--e2e needs msgspec messages (this tree's are not Structs)"]
        as_json, as_mp = msg.encode(), msgspec.msgpack.encode(msg)
        jdec, mdec = spec_of(name).decode, msgpack_decoder(cls)
        mp_encode = functools.partial(msgspec.msgpack.encode, msg)
        for label, blob, dec, enc in (("json", as_json, jdec, msg.encode),
                                      ("msgpack", as_mp, mdec, mp_encode)):  # fmt: skip
            hop = zenoh_hop_us(blob, args.e2e)
            codec = (per_call_us(enc, args.repeats, args.budget_s)
                     + per_call_us(lambda d=dec, b=blob: d(b), args.repeats, args.budget_s))
            out.append(f"{name:<10} {label:<8} {len(blob):>6} B  zenoh hop {hop:8.1f} us  "
                       f"encode+decode {codec:7.1f} us  total {hop + codec:8.1f} us")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog="Sizes: --beams ranges per scan, --tracks tracks (and "
                                "truth obstacles). Figures are medians over --repeats.")
    p.add_argument("--beams", type=int, default=64, help="ranges per scan (default 64)")
    p.add_argument("--tracks", type=int, default=10,
                   help="tracks per obstacles message and obstacles per truth (default 10)")
    p.add_argument("--repeats", type=int, default=7, help="timed batches per figure (default 7)")
    p.add_argument("--budget-s", type=float, default=0.05,
                   help="seconds per timed batch (default 0.05)")
    p.add_argument("--msgpack", action="store_true",
                   help="also time MessagePack encode/decode of the same Structs")
    p.add_argument("--e2e", type=int, default=0, metavar="N",
                   help="also time N Zenoh hops (put -> callback) of JSON and MessagePack scan "
                        "and obstacles payloads")  # fmt: skip
    p.add_argument("--json", type=Path, help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    print(f"tree: {Path(m.__file__).resolve().parents[1]}")
    print(f"machine: {machine()}")
    print(f"sizes: scan {args.beams} beams, obstacles {args.tracks} tracks, truth {args.tracks} "
          f"obstacles; median of {args.repeats} batches of ~{args.budget_s} s")
    rows = measure(args)
    cols = ["bytes", "build_us", "encode_us", "decode_us"]
    if args.msgpack and "msgpack_bytes" in rows[0]:
        cols += ["msgpack_bytes", "msgpack_encode_us", "msgpack_decode_us"]
    print(f"{'topic':<15}{'type':<14}" + "".join(f"{c:>18}" for c in cols))
    for r in rows:
        cells = "".join(f"{r[c]:>18.2f}" if c.endswith("_us") else f"{r[c]:>18d}" for c in cols)
        print(f"{r['topic']:<15}{r['type']:<14}{cells}")
    if args.e2e:
        print("\n".join(end_to_end(args)))
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
