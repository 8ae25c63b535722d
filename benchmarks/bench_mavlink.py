"""Benchmark the MAVLink link (run by hand: ``.venv/bin/python benchmarks/bench_mavlink.py``).

Figures, each over ``--repeats`` runs (medians quoted), against a minimal fake vehicle on a
127.0.0.1 TCP socket (so the vehicle side adds no scheduling of its own):

1. command -> bytes: from ``VehicleLink.set_command`` to the setpoint carrying that command
   arriving at the vehicle's socket (p50/p99), for the steady stream (latency up to one
   period by design) and for ``send_on_command``.
2. setpoint stream steadiness at 20 Hz: mean rate and worst interval deviation, at the
   vehicle's socket (goal: within 5 %).
3. telemetry -> pose: from the vehicle writing a LOCAL_POSITION_NED + ATTITUDE pair to the
   link's ``on_pose`` callback (p50/p99).
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import select
import socket
import statistics
import threading
import time
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as m2

from services.mavlink import codec
from services.mavlink.link import LinkParams, VehicleLink


class FakeVehicle:
    """GUIDED, armed, EKF-ready vehicle: records setpoint arrivals, sends pose on demand."""

    def __init__(self) -> None:
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.arrivals: list[tuple[float, float]] = []  # (t, vx)
        self.lock = threading.Lock()
        self.mav, _ = codec.new_mavlink(1, 1)
        self.rx, _ = codec.new_mavlink(1, 1)
        self.sock: socket.socket | None = None
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def send(self, *msgs: Any) -> float:
        data = codec.encode_all(self.mav, msgs)
        with self.lock:
            assert self.sock is not None
            t = time.monotonic()
            self.sock.sendall(data)
        return t

    def _run(self) -> None:
        self.sock, _ = self.listener.accept()
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 0.2
                self.send(
                    m2.MAVLink_heartbeat_message(10, 3, 1 | 128, 15, 4, 3),
                    m2.MAVLink_ekf_status_report_message(0x33F, 0, 0, 0, 0, 0),
                )
            r, _, _ = select.select([self.sock], [], [], 0.01)
            if r:
                data = self.sock.recv(65536)
                t = time.monotonic()
                if not data:
                    return
                for m in codec.decode_all(self.rx, data):
                    if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                        self.arrivals.append((t, m.vx))

    def stop(self) -> None:
        self._stop.set()
        self._t.join()
        if self.sock:
            self.sock.close()
        self.listener.close()


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, round(q * (len(xs) - 1)))]


def _wait(cond: Any, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise RuntimeError("the link did not start commanding the fake vehicle")
        time.sleep(0.01)


def run_once(send_on_command: bool, seconds: float) -> dict[str, float]:
    veh = FakeVehicle()
    link = VehicleLink(
        LinkParams(
            connection=f"tcp:127.0.0.1:{veh.port}",
            setpoint_rate_hz=20.0,
            send_on_command=send_on_command,
            command_timeout_s=1.0,
        )
    )
    pose_times: dict[float, float] = {}
    link.on_pose = lambda s: pose_times.setdefault(s.pose.y_m, time.monotonic())
    link.start()
    try:
        link.set_command(0.0, 0.0, 0.0)
        _wait(lambda: link.status().commanding, 5.0)
        # 1. command -> bytes, commands at 7 Hz (not a multiple of the stream rate).
        lat: list[float] = []
        n = int(seconds * 7)
        for i in range(1, n + 1):
            v = i * 1e-3
            t0 = time.monotonic()
            link.set_command(v, 0.0, t0)
            deadline = t0 + 0.5
            while time.monotonic() < deadline:
                hit = [t for t, vx in veh.arrivals[-5:] if abs(vx - v) < 1e-7]
                if hit:
                    lat.append(hit[0] - t0)
                    break
                time.sleep(0.0005)
            time.sleep(1 / 7 - (time.monotonic() - t0) % (1 / 7))
        # 2. steadiness: constant command, stream only.
        link.set_command(0.5, 0.0, time.monotonic())
        start = len(veh.arrivals)
        end_t = time.monotonic() + seconds
        while time.monotonic() < end_t:
            link.set_command(0.5, 0.0, time.monotonic())  # keep fresh (same value)
            time.sleep(0.1)
        arr = [t for t, _ in veh.arrivals[start:]]
        gaps = [b - a for a, b in itertools.pairwise(arr)]
        rate = (len(arr) - 1) / (arr[-1] - arr[0])
        worst = max(abs(g - 0.05) for g in gaps) / 0.05
        # 3. telemetry -> pose
        pl: list[float] = []
        for i in range(1, int(seconds * 25) + 1):
            x = float(i)
            t_send = veh.send(
                m2.MAVLink_local_position_ned_message(i, x, 0.0, 0.0, 0.0, 0.0, 0.0),
                m2.MAVLink_attitude_message(i, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            )
            deadline = t_send + 0.5
            while x not in pose_times and time.monotonic() < deadline:
                time.sleep(0.0002)
            if x in pose_times:
                pl.append(pose_times[x] - t_send)
            time.sleep(0.04)
        return {
            "cmd_p50_ms": 1e3 * _pct(lat, 0.5),
            "cmd_p99_ms": 1e3 * _pct(lat, 0.99),
            "cmd_n": len(lat),
            "rate_hz": rate,
            "worst_dev_pct": 100 * worst,
            "pose_p50_ms": 1e3 * _pct(pl, 0.5),
            "pose_p99_ms": 1e3 * _pct(pl, 0.99),
            "lag_events": link.status().rate_lag_events,
        }
    finally:
        link.stop()
        veh.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0, help="per phase per repeat")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()} {platform.processor() or ''} cpus={os.cpu_count()} "
        f"python={platform.python_version()} {platform.system()} {platform.release()}"
    )
    for soc in (False, True):
        runs = [run_once(soc, args.seconds) for _ in range(args.repeats)]
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        label = "send_on_command" if soc else "steady stream  "
        print(
            f"{label}: command->bytes p50 {med['cmd_p50_ms']:.2f} ms, p99 "
            f"{med['cmd_p99_ms']:.2f} ms (n={med['cmd_n']:.0f}/run) | stream "
            f"{med['rate_hz']:.3f} Hz (goal 20), worst interval deviation "
            f"{med['worst_dev_pct']:.1f} % | telemetry->pose p50 {med['pose_p50_ms']:.3f} ms, "
            f"p99 {med['pose_p99_ms']:.3f} ms | lag events {med['lag_events']:.0f} "
            f"[median of {args.repeats} repeats]"
        )


if __name__ == "__main__":
    main()
