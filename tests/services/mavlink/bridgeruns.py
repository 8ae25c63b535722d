"""One scene through the real stack in MAVLink mode, watched on the wire: shared by
test_bridge_e2e.py (a few runs) and benchmarks/bench_mavlink_family.py (many).

A run is `lcnav up SCENE --vehicle mavlink:tcp:127.0.0.1:P --arm` in real time against a
vehicle (a fresh `lcnav-rover-sim` with its SITL-like defaults, or ArduPilot's SITL), with a
:class:`SetpointTap` between the bridge and the vehicle: a TCP relay on 127.0.0.1 that passes
every byte on unchanged and decodes the bridge -> vehicle direction, so the guided setpoints
are seen as the vehicle receives them (vx and the NED yaw rate, after the bridge's conversion
and MAVLink's float32), not as the navigator meant them. The oracle for a car-like vehicle is
then on those bytes: |yaw_rate| <= |vx| / R_min (+ a tolerance for float32 rounding).
"""

from __future__ import annotations

import json
import math
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from services.mavlink import codec

REPO = Path(__file__).resolve().parents[3]
#: |yaw_rate| may exceed |vx| / R_min by this much, rad/s: float32 rounding of two values near
#: 1 rad/s is ~1e-7; anything of the order of the vehicle's own response (0.01) is a real excess.
TURN_TOLERANCE_RAD_S = 1e-4
#: Wall time a run may take beyond the scenario's timeout and the vehicle's EKF wait: imports,
#: the router, the stack's start and stop on a loaded two-core machine.
STARTUP_MARGIN_S = 120.0


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass(frozen=True)
class Setpoint:
    """A speed + turn-rate setpoint as the vehicle received it."""

    t_s: float  # monotonic clock of the tap, when the bytes passed
    vx_m_s: float  # forward speed (body frame)
    yaw_rate_rad_s: float  # NED: clockwise positive (lcnav's w is -yaw_rate)


class SetpointTap:
    """A TCP relay 127.0.0.1:``port`` -> 127.0.0.1:``upstream`` that records the
    SET_POSITION_TARGET_LOCAL_NED and SET_ATTITUDE_TARGET messages the client sends. One client
    at a time is relayed (as the vehicle's port takes one); a reconnecting bridge gets a new
    upstream connection and a new parser."""

    def __init__(self, upstream: int) -> None:
        self.upstream = upstream
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.server.getsockname()[1])
        self.lock = threading.Lock()
        self.setpoints: list[Setpoint] = []
        self.undecodable = 0  # bytes pymavlink could not frame (must stay 0)
        self._pairs: list[tuple[socket.socket, socket.socket, Any]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            socks = [self.server, *(s for a, b, _ in self._pairs for s in (a, b))]
            r, _, _ = select.select(socks, [], [], 0.05)
            for s in r:
                if s is self.server:
                    a, _ = self.server.accept()
                    try:
                        b = socket.create_connection(("127.0.0.1", self.upstream), timeout=5.0)
                    except OSError:
                        a.close()
                        continue
                    parser, _ = codec.new_mavlink(250, 191)
                    parser.robust_parsing = True
                    self._pairs.append((a, b, parser))
                    continue
                pair = next((p for p in self._pairs if s in p[:2]), None)
                if pair is None:
                    continue
                a, b, parser = pair
                try:
                    data = s.recv(65536)
                except OSError:
                    data = b""
                if not data:
                    self._close(pair)
                    continue
                try:
                    (b if s is a else a).sendall(data)
                except OSError:
                    self._close(pair)
                    continue
                if s is a:
                    self._record(parser, data)

    def _record(self, parser: Any, data: bytes) -> None:
        now = time.monotonic()
        got = []
        for m in parser.parse_buffer(data) or []:
            kind = m.get_type()
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                got.append(Setpoint(now, float(m.vx), float(m.yaw_rate)))
            elif kind == "SET_ATTITUDE_TARGET":  # speed is thrust x WP_SPEED: not comparable
                got.append(Setpoint(now, math.nan, float(m.body_yaw_rate)))
            elif kind == "BAD_DATA":
                self.undecodable += 1
        with self.lock:
            self.setpoints.extend(got)

    def _close(self, pair: tuple[socket.socket, socket.socket, Any]) -> None:
        for s in pair[:2]:
            s.close()
        if pair in self._pairs:
            self._pairs.remove(pair)

    def seen(self) -> list[Setpoint]:
        with self.lock:
            return list(self.setpoints)

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=2)
        for pair in list(self._pairs):
            self._close(pair)
        self.server.close()


@dataclass(frozen=True)
class TurnCheck:
    """Setpoints against a car-like vehicle's curvature bound |yaw_rate| <= |vx| / R_min."""

    setpoints: int
    moving: int  # setpoints with vx != 0 or yaw_rate != 0
    violations: int  # |yaw_rate| > |vx| / R_min + TURN_TOLERANCE_RAD_S
    max_excess_rad_s: float  # max of |yaw_rate| - |vx| / R_min (<= 0: always within)
    max_curvature_1_m: float  # max |yaw_rate| / |vx| over moving setpoints with vx != 0

    @staticmethod
    def of(setpoints: list[Setpoint], r_min_m: float) -> TurnCheck:
        excess, curv, moving, bad = -math.inf, 0.0, 0, 0
        for sp in setpoints:
            if sp.vx_m_s == 0.0 and sp.yaw_rate_rad_s == 0.0:
                continue
            moving += 1
            e = abs(sp.yaw_rate_rad_s) - abs(sp.vx_m_s) / r_min_m  # nan for attitude targets
            if not e <= TURN_TOLERANCE_RAD_S:
                bad += 1
            excess = max(excess, e) if math.isfinite(e) else math.inf
            if sp.vx_m_s != 0.0:
                curv = max(curv, abs(sp.yaw_rate_rad_s) / abs(sp.vx_m_s))
        return TurnCheck(len(setpoints), moving, bad, excess, curv)


def start_rover_sim(workdir: Path, ekf_delay_s: float | None = None,
                    extra: tuple[str, ...] = ()) -> tuple[subprocess.Popen[bytes], int, int]:
    """A fresh `lcnav-rover-sim` (SITL-like defaults) on free ports of 127.0.0.1: (process,
    port, extra port). Ready when it says it waits for a client (probing its port would be its
    first client and boot it)."""
    port, extra_port = free_ports(2)
    workdir.mkdir(parents=True, exist_ok=True)
    log_path = workdir / "vehicle.log"
    cmd = [sys.executable, "-m", "emulators.rover_sim", "--port", str(port), "--extra-port",
           str(extra_port), *extra]
    if ekf_delay_s is not None:
        cmd += ["--ekf-delay", f"{ekf_delay_s:g}"]
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 60.0
    while b"waiting for a client" not in log_path.read_bytes():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            raise RuntimeError(f"lcnav-rover-sim did not start:\n{log_path.read_text()}")
        time.sleep(0.05)
    return proc, port, extra_port


@dataclass
class SceneRun:
    """What one run through the bridge gave (the benchmark's row)."""

    scene: str
    outcome: str  # reached | collision | timeout | "error: ..." (the run did not finish)
    exit_code: int | None
    time_to_target_s: float | None
    duration_s: float | None
    min_clearance_m: float | None
    collisions: int | None
    path_length_m: float | None
    wall_s: float
    ticks_per_s: float | None
    stale_stops: int | None
    r_min_m: float | None  # the vehicle's, as the bridge read it
    turns: dict[str, Any] = field(default_factory=dict)  # TurnCheck of the tapped setpoints
    out: str = ""

    def row(self) -> dict[str, Any]:
        return asdict(self)


def run_scene(scene: str, scenario_yaml: str, workdir: Path, vehicle_port: int,
              run_timeout_s: float, extra: tuple[str, ...] = ()) -> SceneRun:
    """`lcnav up` of ``scenario_yaml`` against the vehicle on ``vehicle_port`` (through a
    SetpointTap), to its end; ``run_timeout_s`` bounds the whole wall time."""
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / "scenario.yaml"
    path.write_text(scenario_yaml)
    out = workdir / "run"
    tap = SetpointTap(vehicle_port)
    zport = free_ports(1)[0]
    cmd = [sys.executable, "-m", "lcnav.cli", "up", str(path), "--vehicle",
           f"mavlink:tcp:127.0.0.1:{tap.port}", "--arm", "--no-video", "--quiet", "--out",
           str(out), "--port", str(zport), *extra]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    error = ""
    try:
        text, _ = proc.communicate(timeout=run_timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        text, _ = proc.communicate(timeout=60)
        error = f"error: lcnav up did not end in {run_timeout_s:g} s"
    except BaseException:  # interrupted: stop the stack as Ctrl-C does, never leave it driving
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
        raise
    finally:
        tap.close()
    wall = time.monotonic() - t0
    (workdir / "up.log").write_bytes(text)
    summary_path = out / "summary.json"
    if not summary_path.exists():
        return SceneRun(scene, error or "error: no summary.json", proc.returncode, None, None,
                        None, None, None, wall, None, None, None, out=str(out))
    s = json.loads(summary_path.read_text())
    m = s.get("metrics", {})
    lim = s.get("vehicle_limits", {})
    r_min = lim.get("r_min_m") if lim.get("kinematic") == "ackermann" else None
    turns = asdict(TurnCheck.of(tap.seen(), r_min)) if r_min else {}
    return SceneRun(
        scene=scene, outcome=error or s["outcome"], exit_code=proc.returncode,
        time_to_target_s=m.get("time_to_target_s"), duration_s=m.get("duration_s"),
        min_clearance_m=m.get("min_clearance_m"), collisions=m.get("collisions"),
        path_length_m=m.get("path_length_m"), wall_s=wall, ticks_per_s=s.get("ticks_per_s"),
        stale_stops=s.get("stale_stops"), r_min_m=r_min, turns=turns, out=str(out))
