"""End to end in MAVLink mode: `lcnav up SCENARIO --vehicle mavlink:tcp:127.0.0.1:P --arm`
in real time against a vehicle process over real TCP, with real Zenoh on 127.0.0.1 and free
ports. The vehicle is the project's `lcnav-rover-sim` with its SITL-like defaults (car-like,
0.9 m turning radius, WP_SPEED 5, braking ~0.8 m/s^2), and, when LCNAV_ARDUROVER names an
ArduPilot Rover SITL binary, the same cases run against SITL (`vehicle` is parametrized).

The vehicle is watched independently of the stack: a second MAVLink client on its extra port
(what a GCS sees: LOCAL_POSITION_NED, ATTITUDE and HEARTBEAT, stamped with the vehicle's own
boot clock), and the stack's Zenoh topics through a session on the launcher's rendezvous port.
Oracles: the outcome and vehicle_limits in summary.json; the vehicle's true poses against the
placed scenario's obstacles (lcnav_core's clearance); distances braking takes (the physics)
and the vehicle's mode as its heartbeats report it. Waits are on events and counts.
"""

from __future__ import annotations

import json
import math
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lcnav_core.scenario import load_scenario
from lcnav_core.sim import build_world
from lcnav_core.world import signed_clearance
from services.bus import messages as msgs
from services.bus import transport
from services.mavlink import codec
from tests.services.mavlink.bridgeruns import TURN_TOLERANCE_RAD_S, free_ports, run_scene
from tests.services.mavlink.helpers import RawClient, wait_for
from tests.stack.stackrun import observer_config

pytestmark = [pytest.mark.stack, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[3]
CMD_TIMEOUT_S = 0.5  # the bridge's default --cmd-timeout
HOLD_AFTER_S = 1.5  # the bridge's default --hold-after
BRAKING_M_S2 = 0.8  # ATC_ACCEL_MAX 1 x the braking SITL showed; the bridge's assumption too
SITL = os.environ.get("LCNAV_ARDUROVER")

SMALL = """\
name: e2e-small
arena: [0, 0, 12, 6]
timeout_s: 60
robot: {x_m: 1.0, y_m: 3.0, theta_rad: 0.0, radius_m: 0.3, v_max_m_s: 1.0, w_max_rad_s: 1.5}
target: {x_m: 10.0, y_m: 3.5, radius_m: 0.3}
sensor: {beams: 64, range_max_m: 4.0, sigma_m: 0.01}
obstacles:
  - ellipse: {x_m: 5.0, y_m: 3.1, a_m: 0.9, b_m: 0.5, omega_rad: 0.3}
"""

# A straight run with an obstacle well off the path: steady speed for the failsafe tests.
STRAIGHT = """\
name: e2e-straight
arena: [0, -3, 16, 3]
timeout_s: 90
robot: {x_m: 0.0, y_m: 0.0, theta_rad: 0.0, radius_m: 0.3, v_max_m_s: 1.0, w_max_rad_s: 1.5}
target: {x_m: 14.0, y_m: 0.0, radius_m: 0.3}
sensor: {beams: 32, range_max_m: 3.0, sigma_m: 0.01}
obstacles:
  - circle: {x_m: 7.0, y_m: 2.5, radius_m: 0.4}
"""

# Static obstacles on and near the way: the rover must come close to them at speed, where a
# lost command source matters (the kill test).
APPROACH = """\
name: e2e-approach
arena: [0, -4, 16, 4]
timeout_s: 90
robot: {x_m: 0.0, y_m: 0.0, theta_rad: 0.0, radius_m: 0.3, v_max_m_s: 1.0, w_max_rad_s: 2.0}
target: {x_m: 14.0, y_m: 0.5, radius_m: 0.3}
sensor: {beams: 64, range_max_m: 4.0, sigma_m: 0.01}
obstacles:
  - circle: {x_m: 5.0, y_m: 0.2, radius_m: 0.6}
  - ellipse: {x_m: 9.5, y_m: -0.6, a_m: 1.2, b_m: 0.5, omega_rad: 0.4}
  - rectangle: {x_m: 9.0, y_m: 2.2, length_m: 2.0, width_m: 0.4, angle_rad: 0.0}
"""


def _connectable(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
        return True
    except OSError:
        return False


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


@dataclass
class Vehicle:
    kind: str  # "rover-sim" or "sitl"
    port: int
    extra_port: int
    proc: subprocess.Popen[bytes]
    #: s to allow for the EKF before the vehicle can arm (SITL: ~40 s from the first client).
    ekf_s: float


def _start_rover_sim(tmp_path: Path) -> Vehicle:
    port, extra = free_ports(2)
    log_path = tmp_path / "vehicle.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "emulators.rover_sim", "--port", str(port), "--extra-port",
             str(extra), "--ekf-delay", "1"], cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    # Ready when it says so: probing its port would be its first client and boot it.
    wait_for(lambda: proc.poll() is not None or b"waiting for a client" in log_path.read_bytes(),
             30.0, "rover sim listening", poll_s=0.05)
    assert proc.poll() is None, log_path.read_text()
    return Vehicle("rover-sim", port, extra, proc, ekf_s=1.0)


def _interfaces_besides_loopback() -> list[str]:
    """The network interfaces of this process's network namespace other than loopback."""
    return [name for _, name in socket.if_nameindex() if name != "lo"]


def _start_sitl(tmp_path: Path) -> Vehicle:
    binary = shutil.which(SITL or "") or SITL
    assert binary and os.access(binary, os.X_OK), f"LCNAV_ARDUROVER={SITL!r} is not executable"
    # SITL's TCP serial ports listen on every interface (MAVLINK_ROVER.md: no bind address):
    # started here it would take connections (and arming) from the network. The tests run it
    # only where loopback is the whole network: a namespace of its own.
    others = _interfaces_besides_loopback()
    if others:
        pytest.fail(f"ArduPilot SITL listens on all interfaces, and this network namespace has "
                    f"{', '.join(others)} besides lo: run the SITL tests in one with only "
                    "loopback, e.g. `unshare -rn sh -c 'ip link set lo up; LCNAV_ARDUROVER=... "
                    "pytest ...'` (or `ip netns exec NS ...`)")
    defaults = os.environ.get("LCNAV_ARDUROVER_DEFAULTS")
    if not defaults or not Path(defaults).is_file():
        pytest.fail(f"LCNAV_ARDUROVER_DEFAULTS={defaults!r}: name ArduPilot's "
                    "Tools/autotest/default_params/rover.parm (the defaults the tests expect: "
                    "WP_SPEED 5)")
    # SITL instance N serves SERIAL0 on 5760 + 10 N and SERIAL1 on 5762 + 10 N: a free one.
    instance = next(i for i in range(1, 60)
                    if all(_port_free(5760 + 10 * i + k) for k in (0, 2, 3)))
    cmd = [binary, "--model", "rover", "--speedup", "1", "-I", str(instance),
           "--home", "-35.363261,149.165230,584,0", "--defaults", str(Path(defaults).resolve())]
    # cwd: a fresh eeprom.bin each time, so every run starts from the default parameters.
    with open(tmp_path / "sitl.log", "wb") as log:
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT)
    port = 5760 + 10 * instance
    # SITL listens on SERIAL0 at once and starts simulating on its first client: the stack's
    # bridge. Wait for the port to be bound (not connectable: that would be a client).
    wait_for(lambda: proc.poll() is not None or not _port_free(port), 30.0, "SITL listening",
             poll_s=0.2)
    assert proc.poll() is None, "SITL exited at start:\n" + (tmp_path / "sitl.log").read_text(
        errors="replace")
    return Vehicle("sitl", port, port + 2, proc, ekf_s=60.0)


@pytest.fixture(params=["rover-sim", pytest.param("sitl", marks=pytest.mark.skipif(
    not SITL, reason="set LCNAV_ARDUROVER to an ArduPilot Rover SITL binary (e.g. "
    "build/sitl/bin/ardurover) and LCNAV_ARDUROVER_DEFAULTS to rover.parm"))])
def vehicle(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Vehicle]:
    v = _start_rover_sim(tmp_path) if request.param == "rover-sim" else _start_sitl(tmp_path)
    try:
        yield v
    finally:
        v.proc.terminate()
        v.proc.wait(timeout=10)


@dataclass(frozen=True)
class Sample:
    """The vehicle's true pose (ENU, from the EKF origin) at its own boot time."""

    t_s: float  # the vehicle's boot clock
    pose: codec.EnuPose


class Watcher:
    """A second MAVLink client (a GCS on the extra port): the vehicle's poses and modes, with
    the vehicle's own clock (time_boot_ms). The port opens once the bridge is connected."""

    def __init__(self, port: int, up: Up) -> None:
        self.client: RawClient = wait_for(lambda: up.proc.poll() is not None or
                                          _try_client(port), 120.0, f"the vehicle's port {port}",
                                          poll_s=0.1)  # fmt: skip
        assert up.proc.poll() is None, up.logs()
        self.lock = threading.Lock()
        self.samples: list[Sample] = []
        self.modes: list[tuple[float, int]] = []  # (vehicle time, custom_mode)
        self._att: Any = None
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        c = self.client
        while not self._stop.is_set():
            r, _, _ = select.select([c.sock], [], [], 0.05)
            if not r:
                continue
            try:
                data = c.sock.recv(65536)
            except OSError:
                return
            if not data:
                return
            for m in c.rx.parse_buffer(data) or []:
                kind = m.get_type()
                with self.lock:
                    if kind == "ATTITUDE":
                        self._att = m
                    elif kind == "LOCAL_POSITION_NED" and self._att is not None:
                        pose = codec.pose_from_messages(m, self._att)
                        self.samples.append(Sample(m.time_boot_ms / 1000.0, pose))
                    elif kind == "HEARTBEAT" and int(m.type) == codec.MAV_TYPE_GROUND_ROVER:
                        self.modes.append((self.now(), int(m.custom_mode)))

    def now(self) -> float:
        """The vehicle's clock as last heard (s since its boot)."""
        return self.samples[-1].t_s if self.samples else 0.0

    def latest(self) -> Sample | None:
        with self.lock:
            return self.samples[-1] if self.samples else None

    def speed(self) -> float:
        s = self.latest()
        return abs(s.pose.v_m_s) if s else 0.0

    def since(self, t_s: float) -> list[Sample]:
        with self.lock:
            return [s for s in self.samples if s.t_s >= t_s]

    def count(self) -> int:
        with self.lock:
            return len(self.samples)

    def modes_since(self, t_s: float) -> list[int]:
        with self.lock:
            return [m for t, m in self.modes if t >= t_s]

    def set_mode(self, mode: int) -> None:
        self.client.send(codec.command_long(codec.MAV_CMD_DO_SET_MODE, 1, mode,
                                            target_system=1, target_component=1))

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=2)
        self.client.close()


def _try_client(port: int) -> RawClient | None:
    try:
        return RawClient(port, sysid=250)
    except OSError:
        return None


@dataclass
class Up:
    """One `lcnav up` in MAVLink mode, plus a Zenoh session on its rendezvous port."""

    proc: subprocess.Popen[bytes]
    out: Path
    zport: int
    statuses: list[tuple[float, msgs.VehicleStatus]] = field(default_factory=list)
    commands: list[tuple[float, msgs.CmdVel]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        return json.loads((self.out / "summary.json").read_text())

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}"
                         for p in sorted(self.out.glob("*.log")))

    def children(self) -> dict[int, list[bytes]]:
        """The launcher's children (ours only, by parentage): pid -> command line."""
        kids = {}
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                stat = (entry / "stat").read_text()
                cmd = (entry / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == self.proc.pid:
                kids[int(entry.name)] = cmd
        return kids

    def child(self, module: str) -> int:
        """Pid of the launcher's child running ``python -m module``."""
        pids = [p for p, cmd in self.children().items() if module.encode() in cmd]
        assert len(pids) == 1, f"children of lcnav up: {self.children()}"
        return pids[0]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            self.proc.communicate(timeout=60)


def start_up(tmp_path: Path, scenario: str, url: str, *extra: str) -> Up:
    path = tmp_path / "scenario.yaml"
    path.write_text(scenario)
    out = tmp_path / "run"
    zport = free_ports(1)[0]
    cmd = [sys.executable, "-m", "lcnav.cli", "up", str(path), "--vehicle", f"mavlink:{url}",
           "--arm", "--no-video", "--quiet", "--out", str(out), "--port", str(zport), *extra]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    return Up(proc, out, zport)


@pytest.fixture
def bus() -> Iterator[Any]:
    """A factory opening a test node on an `lcnav up`'s rendezvous port."""
    nodes: list[Any] = []

    def open_on(up: Up) -> transport.Node:
        # the run's read-only identity on its authenticated bus
        cfg = transport.make_config(observer_config(up.out), connect=[f"tcp/127.0.0.1:{up.zport}"])
        ctx = transport.open_node(cfg, "r1", "e2e")
        node = ctx.__enter__()
        nodes.append(ctx)
        node.subscribe("vehicle_status",
                       callback=lambda m: up.statuses.append((time.monotonic(), m)))
        node.subscribe("cmd_vel", callback=lambda m: up.commands.append((time.monotonic(), m)))
        return node

    yield open_on
    for ctx in reversed(nodes):
        ctx.__exit__(None, None, None)


def finish(up: Up, timeout_s: float) -> tuple[int, str]:
    try:
        out, _ = up.proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        up.proc.send_signal(signal.SIGINT)
        out, _ = up.proc.communicate(timeout=60)
        raise AssertionError(f"lcnav up did not end in {timeout_s} s\n{out.decode()}\n"
                             f"{up.logs()}") from None
    return up.proc.returncode, out.decode()


def cruising(w: Watcher, up: Up, v: float = 0.95, samples: int = 10) -> float:
    """Wait until the last `samples` poses are all faster than `v`: the navigator cruises.
    Returns the speed."""
    def steady() -> bool:
        with w.lock:
            last = w.samples[-samples:]
        return len(last) == samples and all(abs(s.pose.v_m_s) > v for s in last)
    wait_for(lambda: steady() or up.proc.poll() is not None, 60.0 + 60.0,
             f"{samples} poses faster than {v} m/s", poll_s=0.02)
    assert up.proc.poll() is None, up.logs()
    return w.speed()


def run_time(vehicle: Vehicle) -> float:
    """How long a run may take: the EKF wait, start-up and the scenario's timeout."""
    return vehicle.ekf_s + 150.0


def stopping_distance_m(v: float) -> float:
    """What the failsafe lets the vehicle travel from v: v for the command timeout, one
    setpoint period (20 Hz) and the actuator delay (<= 60 ms), then braking at 0.8 m/s^2."""
    return v * (CMD_TIMEOUT_S + 0.05 + 0.06) + v * v / (2 * BRAKING_M_S2)


class Obstacles:
    """The placed scenario's true obstacles (static ones): disc clearance of any poses."""

    def __init__(self, placed_yaml: Path) -> None:
        self.scenario = load_scenario(str(placed_yaml))
        assert all(o.motion.kind == "static" for o in self.scenario.obstacles)
        world = build_world([self.scenario])
        self.shapes0 = world.shapes0
        self.robot = world.robot

    def clearance(self, xyt: np.ndarray) -> np.ndarray:
        """Signed clearance (N,) of the robot disc at poses (N, 3); <= 0 is contact."""
        shapes = self.shapes0.take(np.zeros(len(xyt), dtype=np.int64))
        return signed_clearance(np.asarray(xyt, dtype=np.float64), shapes, self.robot)

    def free_ahead(self, pose: codec.EnuPose, reach_m: float = 4.0) -> float:
        """How far the disc can go straight along its heading before contact (reach if free)."""
        s = np.arange(0.0, reach_m, 0.02)
        pts = np.stack([pose.x_m + s * math.cos(pose.theta_rad),
                        pose.y_m + s * math.sin(pose.theta_rad),
                        np.full_like(s, pose.theta_rad)], axis=1)
        hit = np.nonzero(self.clearance(pts) <= 0.0)[0]
        return float(s[hit[0]]) if len(hit) else reach_m


def _poses(samples: list[Sample]) -> np.ndarray:
    return np.array([[s.pose.x_m, s.pose.y_m, s.pose.theta_rad] for s in samples])


def _path_m(samples: list[Sample]) -> float:
    xy = _poses(samples)[:, :2]
    return float(np.sum(np.hypot(*np.diff(xy, axis=0).T))) if len(xy) > 1 else 0.0


# --- the tests --------------------------------------------------------------------------------


@pytest.mark.parametrize("scenario", [SMALL, "default"], ids=["small", "default"])
def test_reaches_the_target_without_collision(vehicle: Vehicle, tmp_path: Path,
                                              scenario: str) -> None:
    """The vehicle's own limits reach the navigator (vehicle_limits: car-like, R 0.9 m, read
    from its parameters), and the run reaches the target without touching an obstacle."""
    text = ((REPO / "lcnav_core" / "scenarios" / "default.yaml").read_text()
            if scenario == "default" else scenario)
    up = start_up(tmp_path, text, f"tcp:127.0.0.1:{vehicle.port}")
    code, out = finish(up, run_time(vehicle))
    s = up.summary()
    lim = s["vehicle_limits"]
    assert lim["received"] and lim["fallbacks"] == {}, lim
    assert (lim["kinematic"], lim["r_min_m"]) == ("ackermann", pytest.approx(0.9))
    assert lim["params"]["WP_SPEED"] == 5.0  # rover.parm (SITL) and the simulator's default
    assert lim["command_timeout_s"] == CMD_TIMEOUT_S
    p = s["params"]  # what the navigator planned with
    assert (p["vehicle_kind"], p["r_min_m"], p["command_timeout_s"]) == ("ackermann", 0.9, 0.5)
    assert p["decel_max_m_s2"] == pytest.approx(BRAKING_M_S2)
    assert p["v_max_m_s"] == 1.0 and p["w_max_rad_s"] <= 1.0 / 0.9 + 1e-12
    assert (up.out / "scenario-vehicle.yaml").exists()  # the record of those parameters
    # The run clock starts at the world's start, not at the bridge's (the EKF wait).
    assert s["loop_s"] <= s["metrics"]["duration_s"] + 2.0
    log = (up.out / "mavlink.log").read_text()
    for stage in ("heartbeat:", "parameters read", "EKF ready", "armed", "mode MANUAL -> GUIDED",
                  "first setpoint sent", "first setpoint from a command", "vehicle limits:"):
        assert stage in log, log
    assert (code, s["outcome"]) == (0, "reached"), out + up.logs()
    assert s["mode"] == "mavlink" and s["metrics"]["collisions"] == 0
    assert "pose" not in s["services"]["world"]["published"]  # the bridge publishes the pose
    print(f"\n{vehicle.kind}/{s['scenario']}: time to target "
          f"{s['metrics']['time_to_target_s']:.2f} s, path {s['metrics']['path_length_m']:.2f} m,"
          f" min clearance {s['metrics']['min_clearance_m']:.3f} m, {s['ticks_per_s']:.1f} "
          "ticks/s")


def test_the_car_like_scene_reaches_and_never_asks_the_car_to_turn_tighter_than_it_can(
        vehicle: Vehicle, tmp_path: Path) -> None:
    """The shipped `ackermann` scenario (a scene of the safety issue's car-like family: the
    start faces away from the target, so the car turns round with its 0.9 m radius) through
    the bridge. A relay between the bridge and the vehicle decodes every setpoint the vehicle
    receives: none asks for a turn rate above |vx| / R_min (the vehicle's own TURN_RADIUS, as
    the bridge read it), and the run reaches the target with no collision."""
    text = (REPO / "lcnav_core" / "scenarios" / "ackermann.yaml").read_text()
    run = run_scene("ackermann", text, tmp_path, vehicle.port, run_time(vehicle))
    up_log = (tmp_path / "up.log").read_text(errors="replace")
    logs = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}"
                     for p in sorted(Path(run.out).glob("*.log")))
    assert (run.exit_code, run.outcome, run.collisions) == (0, "reached", 0), up_log + logs
    assert run.r_min_m == pytest.approx(0.9)
    turns = run.turns
    # The relay saw the stream: 20 Hz for the run's duration (at least half of it).
    assert run.duration_s is not None
    assert turns["moving"] >= 0.5 * 20.0 * run.duration_s, turns
    assert turns["violations"] == 0, turns
    assert turns["max_excess_rad_s"] <= TURN_TOLERANCE_RAD_S
    # Not vacuous: turning round, the car was asked for more than half its tightest curvature.
    assert turns["max_curvature_1_m"] > 0.5 / 0.9, turns
    print(f"\n{vehicle.kind}/ackermann: time to target {run.time_to_target_s:.2f} s, min "
          f"clearance {run.min_clearance_m:.3f} m, {turns['setpoints']} setpoints, largest "
          f"curvature asked {turns['max_curvature_1_m']:.3f} 1/m (bound {1 / 0.9:.3f})")


def test_a_parameter_that_does_not_answer_falls_back_and_says_so(tmp_path: Path) -> None:
    """The simulator never answers TURN_RADIUS: the bridge uses its stated default (0.9 m),
    and mavlink.log and summary.json say so."""
    port, extra = free_ports(2)
    log_path = tmp_path / "vehicle.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "emulators.rover_sim", "--port", str(port), "--extra-port",
             str(extra), "--ekf-delay", "1", "--silent-param", "TURN_RADIUS",
             "--turn-radius", "1.5"], cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: b"waiting for a client" in log_path.read_bytes(), 30.0, "rover sim")
        up = start_up(tmp_path, SMALL, f"tcp:127.0.0.1:{port}")
        up_log = up.out / "mavlink.log"
        wait_for(lambda: (up_log.exists() and b"vehicle limits:" in up_log.read_bytes())
                 or up.proc.poll() is not None, 60.0, "the bridge's vehicle limits")
        up.stop()
        text = up_log.read_text()
        assert "parameters not answered in 5 s: TURN_RADIUS" in text, text
        assert "defaults used: TURN_RADIUS (not answered in 5 s: default 0.9 m)" in text
        lim = up.summary()["vehicle_limits"]
        assert lim["fallbacks"] == {"TURN_RADIUS": "not answered in 5 s: default 0.9 m"}
        assert lim["r_min_m"] == 0.9  # the default, not the vehicle's (unread) 1.5
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_a_killed_navigator_stops_the_rover_short_of_every_obstacle(
        vehicle: Vehicle, tmp_path: Path) -> None:
    """SIGKILL to the navigator at the worst moment of the approach: just after the rover came
    closest to being unable to stop (the free distance straight ahead minus the stopping
    distance at its speed, at its minimum; detected one pose late, ~40 ms, when that margin
    has grown again: the state is physically the same, the straight-ahead margin is not,
    as the heading sweeps past an obstacle's edge). From the kill to standstill (a restarted
    navigator is held with SIGSTOP meanwhile, so the failsafe alone acts: the last command
    for --cmd-timeout, then zero speed) the rover must not touch any obstacle. Measured on the
    vehicle's true poses (the GCS port) against the placed scenario's obstacles."""
    up = start_up(tmp_path, APPROACH, f"tcp:127.0.0.1:{vehicle.port}")
    w = Watcher(vehicle.extra_port, up)
    held: list[int] = []
    try:
        placed = up.out / "scenario-placed.yaml"
        wait_for(lambda: placed.exists() or up.proc.poll() is not None, vehicle.ekf_s + 60.0,
                 "the scenario placed around the armed vehicle")
        assert up.proc.poll() is None, up.logs()
        obstacles = Obstacles(placed)
        # Follow the margin m = free distance ahead - stopping distance, pose by pose.
        margin_min, seen = math.inf, 0

        def worst_moment_passed() -> bool:
            nonlocal margin_min, seen
            samples = w.since(-1.0)[seen:]
            seen += len(samples)
            for s in samples:
                if abs(s.pose.v_m_s) < 0.3:
                    continue  # not under way: nothing to stop
                m = obstacles.free_ahead(s.pose) - stopping_distance_m(abs(s.pose.v_m_s))
                margin_min = min(margin_min, m)
                if margin_min < 1.0 and m > margin_min + 0.05:
                    return True
            return up.proc.poll() is not None
        wait_for(worst_moment_passed, vehicle.ekf_s + 90.0, "the closest approach", poll_s=0.01)
        assert up.proc.poll() is None, "the run ended before the closest approach\n" + up.logs()
        nav = up.child("services.navigator")
        os.kill(nav, signal.SIGKILL)
        at_kill = w.latest()
        assert at_kill is not None
        t_kill = at_kill.t_s

        def hold_restarted_and_stopped() -> bool:
            for pid, cmd in up.children().items():  # the launcher restarts it: keep it frozen
                if pid != nav and pid not in held and b"services.navigator" in cmd:
                    os.kill(pid, signal.SIGSTOP)
                    held.append(pid)
            after = w.since(t_kill)
            return len(after) > 10 and all(abs(s.pose.v_m_s) < 0.02 for s in after[-5:])
        wait_for(hold_restarted_and_stopped, 15.0, "the rover at a standstill", poll_s=0.01)
        braking = w.since(t_kill)
        clear = obstacles.clearance(_poses(braking))
        v0 = abs(at_kill.pose.v_m_s)
        travelled = _path_m(braking)
        stop_at = next(s.t_s for s in braking if abs(s.pose.v_m_s) < 0.02)
        print(f"\n{vehicle.kind}: killed at {v0:.2f} m/s with {margin_min:.2f} m of margin at "
              f"the closest approach (free ahead {obstacles.free_ahead(at_kill.pose):.2f} m, "
              f"clearance {float(obstacles.clearance(_poses([at_kill]))[0]):.2f} m); travelled "
              f"{travelled:.2f} m in {stop_at - t_kill:.2f} s (vehicle clock), bound "
              f"{stopping_distance_m(v0):.2f} m; least clearance while stopping "
              f"{float(clear.min()):.3f} m")
        assert travelled <= stopping_distance_m(v0) + 0.1  # the failsafe acted as it says
        assert float(clear.min()) > 0.0, "the rover touched an obstacle while stopping"
        # The navigator planned with the braking and the timeout the stop depends on.
        nav_log = (up.out / "navigator.log").read_text()
        assert "decel 0.8 m/s^2, command timeout 0.5 s" in nav_log, nav_log
    finally:
        for pid in held:
            os.kill(pid, signal.SIGCONT)
        w.close()
        up.stop()


def test_a_hung_navigator_stops_the_vehicle_then_hold_then_it_resumes(
        vehicle: Vehicle, tmp_path: Path) -> None:
    """SIGSTOP: the navigator is alive but silent, so the launcher does not restart it and the
    whole failsafe shows: zero speed after the command timeout (the vehicle travels no more
    than the last command's speed for that long, then brakes), HOLD after --hold-after."""
    up = start_up(tmp_path, STRAIGHT, f"tcp:127.0.0.1:{vehicle.port}")
    w = Watcher(vehicle.extra_port, up)
    nav = 0
    try:
        v0 = cruising(w, up)
        nav = up.child("services.navigator")
        os.kill(nav, signal.SIGSTOP)
        t0 = w.now()
        wait_for(lambda: len(w.since(t0)) > 5 and w.speed() < 0.02, 10.0, "vehicle stopped",
                 poll_s=0.02)
        after = w.since(t0)
        travelled = _path_m(after)
        assert travelled <= stopping_distance_m(v0) + 0.1, (travelled, v0)
        # It kept going until the command went stale: it was the failsafe that braked.
        assert travelled >= v0 * (CMD_TIMEOUT_S - 0.15)
        wait_for(lambda: 4 in w.modes_since(t0), 6.0, "HOLD asked by the bridge")
        t_hold = next(t for t, m in w.modes if t >= t0 and m == 4) - t0
        print(f"\n{vehicle.kind}: travelled {travelled:.2f} m after the navigator hung at "
              f"{v0:.2f} m/s (bound {stopping_distance_m(v0):.2f} m); HOLD {t_hold:.2f} s later")
        assert t_hold >= CMD_TIMEOUT_S + HOLD_AFTER_S - 0.1  # not before the bridge's timeouts
        os.kill(nav, signal.SIGCONT)
        nav = 0
        code, text = finish(up, run_time(vehicle))
        assert (code, up.summary()["outcome"]) == (0, "reached"), text + up.logs()
        log = (up.out / "mavlink.log").read_text()
        for failsafe in ("command source silent: sending zero speed",
                         "command source still silent: asking for HOLD",
                         "commands are back: resuming guided control"):
            assert failsafe in log, log
    finally:
        if nav:
            os.kill(nav, signal.SIGCONT)
        w.close()
        up.stop()


def test_a_killed_navigator_brakes_the_vehicle_and_is_restarted(
        vehicle: Vehicle, tmp_path: Path) -> None:
    """SIGKILL: the vehicle brakes from the command timeout on, until the launcher's restarted
    navigator (which waits for vehicle_limits again) drives again."""
    up = start_up(tmp_path, STRAIGHT, f"tcp:127.0.0.1:{vehicle.port}")
    w = Watcher(vehicle.extra_port, up)
    try:
        v0 = cruising(w, up)
        os.kill(up.child("services.navigator"), signal.SIGKILL)
        t0 = w.now()
        wait_for(lambda: w.speed() < 0.5 * v0, 6.0, "braking", poll_s=0.02)
        half = next(i for i, s in enumerate(w.since(t0)) if abs(s.pose.v_m_s) < 0.5 * v0)
        to_half = _path_m(w.since(t0)[: half + 1])
        # Half speed: the stale time at v0, then braking from v0 to v0 / 2.
        bound = v0 * (CMD_TIMEOUT_S + 0.11) + (v0**2 - (v0 / 2) ** 2) / (2 * BRAKING_M_S2)
        assert to_half <= bound + 0.1, (to_half, bound)
        code, text = finish(up, run_time(vehicle))
        s = up.summary()
        assert (code, s["outcome"]) == (0, "reached"), text + up.logs()
        assert s["restarts"].get("navigator") == 1
        print(f"\n{vehicle.kind}: {to_half:.2f} m to half speed after the kill (bound "
              f"{bound:.2f} m); restarted, reached")
    finally:
        w.close()
        up.stop()


def test_sigterm_to_the_bridge_sends_a_zero_setpoint_and_it_comes_back(
        vehicle: Vehicle, tmp_path: Path) -> None:
    """The bridge's clean stop brakes the rover at once (not after ArduPilot's 3 s guided
    timeout); the launcher restarts it, it reconnects, and the run reaches the target."""
    up = start_up(tmp_path, STRAIGHT, f"tcp:127.0.0.1:{vehicle.port}")
    w = Watcher(vehicle.extra_port, up)
    try:
        v0 = cruising(w, up)
        os.kill(up.child("services.mavlink_bridge"), signal.SIGTERM)
        t0 = w.now()
        wait_for(lambda: w.speed() < v0 - 0.2, 5.0, "braking", poll_s=0.02)
        i = next(i for i, s in enumerate(w.since(t0)) if abs(s.pose.v_m_s) < v0 - 0.2)
        before_brake = _path_m(w.since(t0)[: i + 1])
        # Braking 0.2 m/s takes ~0.25 s (~0.25 m); the guided timeout would be 3 s (~3 m).
        assert before_brake <= v0 * 0.6, before_brake
        code, text = finish(up, run_time(vehicle))
        s = up.summary()
        assert (code, s["outcome"]) == (0, "reached"), text + up.logs()
        assert s["restarts"].get("mavlink") == 1
        print(f"\n{vehicle.kind}: {before_brake:.2f} m before braking after SIGTERM to the "
              "bridge; restarted, reached")
    finally:
        w.close()
        up.stop()


def test_a_mode_change_by_someone_else_is_respected(
        vehicle: Vehicle, tmp_path: Path, bus: Any) -> None:
    up = start_up(tmp_path, STRAIGHT, f"tcp:127.0.0.1:{vehicle.port}")
    bus(up)
    w = Watcher(vehicle.extra_port, up)
    kids: dict[int, list[bytes]] = {}
    try:
        cruising(w, up, v=0.5, samples=3)
        kids = up.children()
        t_change = time.monotonic()
        w.set_mode(0)  # MANUAL, as a GCS or the RC mode switch would
        st = wait_for(lambda: next((m for t, m in reversed(up.statuses) if t > t_change
                                    and m.mode == "MANUAL" and not m.commanding), None),
                      5.0, "vehicle_status MANUAL, not commanding")
        assert "someone else" in st.statustext
        # The bridge must not switch back to GUIDED: three more heartbeats all say MANUAL.
        t_seen = w.now()
        wait_for(lambda: len(w.modes_since(t_seen)) >= 3, 10.0, "three more heartbeats")
        assert set(w.modes_since(t_seen)) == {0}
        assert all(m.mode == "MANUAL" and not m.commanding
                   for t, m in up.statuses if t > t_change + 1.0)
        assert up.proc.poll() is None
        assert "mode changed GUIDED -> MANUAL by someone else" in (
            up.out / "mavlink.log").read_text()
    finally:
        w.close()
        up.proc.send_signal(signal.SIGINT)
        code, _ = finish(up, 60.0)
    assert code == 130
    assert len(kids) >= 4  # logger, navigator, mavlink, world
    for pid in kids:  # none left behind
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


class Proxy:
    """A TCP relay between the bridge and the vehicle; ``cut()`` closes both sides (the
    vehicle keeps running; the bridge sees its link die)."""

    def __init__(self, upstream: int) -> None:
        self.upstream = upstream
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.server.getsockname()[1])
        self.pairs: list[tuple[socket.socket, socket.socket]] = []
        self.accepted = 0
        self._stop = threading.Event()
        self._cut = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._cut.is_set():
                for pair in list(self.pairs):
                    self._close(pair)
                self._cut.clear()
            socks = [self.server, *(s for p in self.pairs for s in p)]
            r, _, _ = select.select(socks, [], [], 0.05)
            for s in r:
                if s is self.server:
                    a, _ = self.server.accept()
                    self.pairs.append((a, socket.create_connection(("127.0.0.1", self.upstream))))
                    self.accepted += 1
                    continue
                pair = next((p for p in self.pairs if s in p), None)
                if pair is None:
                    continue
                other = pair[1] if s is pair[0] else pair[0]
                try:
                    data = s.recv(65536)
                    if data:
                        other.sendall(data)
                        continue
                except OSError:
                    pass
                self._close(pair)

    def _close(self, pair: tuple[socket.socket, socket.socket]) -> None:
        for s in pair:
            s.close()
        if pair in self.pairs:
            self.pairs.remove(pair)

    def cut(self) -> None:
        """Close every relayed connection (done on the relay's thread, which owns them)."""
        self._cut.set()
        wait_for(lambda: not self._cut.is_set(), 2.0, "proxy cut")

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=2)
        for pair in list(self.pairs):
            self._close(pair)
        self.server.close()


def test_a_cut_link_reconnects_and_the_run_goes_on(
        vehicle: Vehicle, tmp_path: Path, bus: Any) -> None:
    proxy = Proxy(vehicle.port)
    up = start_up(tmp_path, STRAIGHT, f"tcp:127.0.0.1:{proxy.port}")
    bus(up)
    w = Watcher(vehicle.extra_port, up)
    try:
        cruising(w, up, v=0.5, samples=3)
        t_cut = time.monotonic()
        proxy.cut()
        wait_for(lambda: any(t > t_cut and not m.link_alive for t, m in up.statuses), 5.0,
                 "vehicle_status link_alive false")
        st = wait_for(lambda: next((m for t, m in reversed(up.statuses) if t > t_cut
                                    and m.link_alive and m.commanding), None),
                      10.0, "link alive and commanding again")
        assert proxy.accepted >= 2 and st.mode == "GUIDED"
        code, text = finish(up, run_time(vehicle))
        assert (code, up.summary()["outcome"]) == (0, "reached"), text + up.logs()
        log = (up.out / "mavlink.log").read_text()
        assert "link lost" in log and "connected again" in log, log
    finally:
        w.close()
        up.stop()
        proxy.close()
