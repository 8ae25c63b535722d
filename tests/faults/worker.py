"""Helper process for the fault tests (``python -m tests.faults.worker``, repo root).

Roles (common transport flags as for every service: --zenoh-config, --connect, --robot):
  pub    publish ``--topics`` (cmd_vel, pose, vehicle_status) at 20 Hz, every message tagged
         with ``--marker`` (CmdVel.tick, Pose.tick, VehicleStatus.statustext), and subscribe to
         ``lcnav/<robot>/**`` counting what arrives from the others. Prints ``{"connected":
         [router ids]}`` once the session is open; when stdin closes, prints ``{"put": {topic:
         n}, "received": n}`` and exits.
  probe  subscribe to ``pose`` and print one JSON line per pose: ``{"t": monotonic receipt
         time, "tick", "x", "y", "th", "v", "w"}`` (``time.monotonic`` is the same clock in
         every network namespace of the machine). Exits when stdin closes.
  intrude  a process that is not part of a run trying to drive it and end it: opens a session
         (again every 0.2 s while opening fails or its ``--zenoh-config`` file does not exist yet),
         subscribes to ``lcnav/**`` (counting what others put), answers every
         pose with a command for its tick (``FORGED_V``, ``FORGED_W``) and puts a forged
         ``result`` (``reached``) every 50 ms. Prints ``{"first_try": monotonic time}`` at once;
         when stdin closes, prints ``{"opened", "refused", "last_try", "received", "put": {topic:
         n}, "error"}`` and exits.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import zenoh

from services.bus import messages as m
from services.bus import topics
from services.bus import transport as tr

PERIOD_S = 0.05
FORGED_V, FORGED_W = 0.0, 1.2345
"""An intruder's command: spin on the spot (what the issue's foreign client did)."""


def _message(topic: str, marker: int, now: float) -> m.Message:
    if topic == "cmd_vel":
        return m.CmdVel(stamp_s=now, seq=0, tick=marker, v_m_s=0.5, w_rad_s=0.0)
    if topic == "pose":
        return m.Pose(stamp_s=now, seq=0, tick=marker, x_m=0.0, y_m=0.0, theta_rad=0.0,
                      v_m_s=0.0, w_rad_s=0.0)
    if topic == "vehicle_status":
        return m.VehicleStatus(stamp_s=now, seq=0, autopilot="ardupilot", mode="GUIDED",
                               armed=True, ekf_ready=True, link_alive=True, valid=True,
                               statustext=str(marker))
    raise SystemExit(f"worker: no message for topic {topic!r}")


def marker_of(msg: m.Message) -> int:
    """The marker a ``pub`` worker put into ``msg`` (see _message)."""
    if isinstance(msg, m.VehicleStatus):
        return int(msg.statustext)
    if isinstance(msg, (m.CmdVel, m.Pose)):
        return msg.tick
    raise ValueError(f"no marker in a {msg.SCHEMA}")


def _stdin_closed() -> threading.Event:
    done = threading.Event()

    def wait() -> None:
        sys.stdin.read()
        done.set()

    threading.Thread(target=wait, daemon=True).start()
    return done


def _emit(obj: object) -> None:
    print(json.dumps(obj), flush=True)


def _forged_result(now: float) -> m.RunResult:
    metrics = m.EpisodeMetrics(
        I_v=0.0, I_w=0.0, time_to_target_s=0.05, path_length_m=0.0, min_clearance_m=None,
        collisions=0, events={}, stability_violations=0, ticks=1, interventions=0,
        intervention_fraction=0.0, filter_brakes=0, filter_dv_sum=0.0, filter_dw_sum=0.0,
        filter_stability_violations=0, max_obstacle_switches_1s=0, duration_s=0.05)
    return m.RunResult(stamp_s=now, seq=0, outcome="reached", metrics=metrics,
                       final_pose=(0.0, 0.0, 0.0), seed=0)


def intrude(args: argparse.Namespace, done: threading.Event) -> int:
    cfg_file = args.zenoh_config
    n = {"opened": 0, "refused": 0, "received": 0}
    put = {"cmd_vel": 0, "result": 0}
    error = None
    lock = threading.Lock()
    cmd_key = topics.key(args.robot, "cmd_vel")
    pose_key = topics.key(args.robot, "pose")
    result_key = topics.key(args.robot, "result")
    mine = {cmd_key, result_key}
    session: zenoh.Session | None = None

    def on_any(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key in mine or session is None:
            return  # a session hands its own puts to its own subscribers: not received
        with lock:
            n["received"] += 1
        if key == pose_key:
            tick = m.Pose.decode(sample.payload.to_bytes()).tick
            session.put(cmd_key, m.CmdVel(stamp_s=time.time(), seq=0, tick=tick,
                                          v_m_s=FORGED_V, w_rad_s=FORGED_W).encode())
            with lock:
                put["cmd_vel"] += 1

    _emit({"first_try": time.monotonic()})
    while not done.is_set():
        try:
            # a peer listens on a private port only: it comes to the run, it does not hold
            # the run's port (which would keep `lcnav up` from starting)
            session = zenoh.open(tr.make_config(
                cfg_file, connect=args.connect,
                listen=None if cfg_file else [tr.PRIVATE_LISTEN]))
        except (zenoh.ZError, tr.TransportError) as exc:  # refused, or no config file yet
            n["refused"] += 1
            error = str(exc).split(" at ", 1)[0]
            done.wait(0.2)
            continue
        n["opened"] += 1
        sub = session.declare_subscriber(topics.ALL_PATTERN, on_any)
        while not done.is_set():
            session.put(result_key, _forged_result(time.time()).encode())
            with lock:
                put["result"] += 1
            done.wait(PERIOD_S)
        sub.undeclare()
        session.close()
    with lock:  # trying (or connected) until told to stop
        _emit(n | {"put": put, "error": error, "last_try": time.monotonic()})
    return 0


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=["pub", "probe", "intrude"])
    p.add_argument("--topics", default="cmd_vel")
    p.add_argument("--marker", type=int, default=0)
    tr.add_common_args(p)
    args = p.parse_args()
    done = _stdin_closed()
    if args.role == "intrude":
        return intrude(args, done)
    with tr.open_session(tr.config_from_args(args)) as session:
        if args.role == "probe":
            def on_pose(sample: zenoh.Sample) -> None:
                t = time.monotonic()
                ps = m.Pose.decode(sample.payload.to_bytes())
                _emit({"t": t, "tick": ps.tick, "x": ps.x_m, "y": ps.y_m, "th": ps.theta_rad,
                       "v": ps.v_m_s, "w": ps.w_rad_s})

            sub = session.declare_subscriber(topics.key(args.robot, "pose"), on_pose)
            _emit({"connected": [str(z) for z in session.info.routers_zid()]})
            done.wait()
            sub.undeclare()
            return 0

        received = [0]
        lock = threading.Lock()

        def on_any(sample: zenoh.Sample) -> None:
            # A session delivers its own puts to its own subscribers without the router:
            # count only what came from others.
            try:
                mine = marker_of(m.decode_any(sample.payload.to_bytes())) == args.marker
            except (m.MessageError, ValueError, AttributeError):
                mine = False
            if not mine:
                with lock:
                    received[0] += 1

        sub = session.declare_subscriber(topics.robot_pattern(args.robot), on_any)
        names = [t for t in args.topics.split(",") if t]
        pubs = {t: session.declare_publisher(topics.key(args.robot, t)) for t in names}
        put = dict.fromkeys(names, 0)
        _emit({"connected": [str(z) for z in session.info.routers_zid()]})
        next_t = time.monotonic()
        while not done.is_set():
            now = time.time()
            for t, pub in pubs.items():
                pub.put(_message(t, args.marker, now).encode())
                put[t] += 1
            next_t += PERIOD_S
            done.wait(max(0.0, next_t - time.monotonic()))
        sub.undeclare()
        with lock:
            _emit({"put": put, "received": received[0]})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
