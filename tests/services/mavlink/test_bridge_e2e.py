"""End to end in MAVLink mode: `lcnav up SCENARIO --vehicle mavlink:tcp:127.0.0.1:P --arm`
against the project's rover simulator as its own process (real TCP, real Zenoh on 127.0.0.1,
free ports), and against ArduPilot Rover SITL when LCNAV_ARDUROVER names its binary.

The vehicle's state is read independently of the stack: a second MAVLink client on the
simulator's extra port (what a GCS would see), and the stack's own Zenoh topics through a
session on the launcher's rendezvous port. Oracles: the outcome in summary.json, the stop
bound of the stale-command failsafe (command timeout + deceleration at ATC_ACCEL_MAX), the
vehicle's mode as its heartbeats report it, link_alive transitions in vehicle_status.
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

import pytest

from services import messages as msgs
from services import transport
from services.mavlink import codec
from tests.services.mavlink.helpers import RawClient, wait_for
from tests.stack.stackrun import observer_config

pytestmark = [pytest.mark.stack, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[3]
ACCEL_M_S2 = 1.0  # the simulator's ATC_ACCEL_MAX (deceleration the same)
CMD_TIMEOUT_S = 0.5  # the bridge's default --cmd-timeout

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


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


def _connectable(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
        return True
    except OSError:
        return False


@dataclass
class Sim:
    port: int
    extra_port: int
    proc: subprocess.Popen[bytes]


@pytest.fixture
def rover_sim(tmp_path: Path) -> Iterator[Sim]:
    port, extra = free_ports(2)
    log = open(tmp_path / "rover_sim.log", "wb")  # noqa: SIM115 - the child writes it
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.rover_sim", "--port", str(port), "--extra-port",
         str(extra), "--ekf-delay", "1"], cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: proc.poll() is not None or _connectable(extra), 20.0, "rover sim up",
                 poll_s=0.1)
        assert proc.poll() is None, (tmp_path / "rover_sim.log").read_text()
        yield Sim(port, extra, proc)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        log.close()


class Watcher:
    """A second MAVLink client (a GCS on the extra port): speed from LOCAL_POSITION_NED and
    the mode from HEARTBEAT, with the monotonic time each arrived."""

    def __init__(self, port: int) -> None:
        self.client = RawClient(port, sysid=250)
        self.lock = threading.Lock()
        self.speed: list[tuple[float, float]] = []
        self.modes: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        c = self.client
        while not self._stop.is_set():
            r, _, _ = select.select([c.sock], [], [], 0.05)
            if not r:
                continue
            data = c.sock.recv(65536)
            if not data:
                return
            now = time.monotonic()
            for m in c.rx.parse_buffer(data) or []:
                kind = m.get_type()
                with self.lock:
                    if kind == "LOCAL_POSITION_NED":
                        self.speed.append((now, math.hypot(m.vx, m.vy)))
                    elif kind == "HEARTBEAT" and int(m.type) == codec.MAV_TYPE_GROUND_ROVER:
                        self.modes.append((now, int(m.custom_mode)))

    def latest_speed(self) -> float:
        with self.lock:
            return self.speed[-1][1] if self.speed else 0.0

    def speeds_since(self, t0: float) -> list[tuple[float, float]]:
        with self.lock:
            return [s for s in self.speed if s[0] >= t0]

    def modes_since(self, t0: float) -> list[int]:
        with self.lock:
            return [m for t, m in self.modes if t >= t0]

    def set_mode(self, mode: int) -> None:
        self.client.send(codec.command_long(codec.MAV_CMD_DO_SET_MODE, 1, mode,
                                            target_system=1, target_component=1))

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=2)
        self.client.close()


@dataclass
class Up:
    """One `lcnav up` in MAVLink mode, plus a Zenoh session on its rendezvous port."""

    proc: subprocess.Popen[bytes]
    out: Path
    zport: int
    statuses: list[tuple[float, msgs.VehicleStatus]] = field(default_factory=list)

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
        return node

    yield open_on
    for ctx in reversed(nodes):
        ctx.__exit__(None, None, None)


def finish(up: Up, timeout_s: float) -> tuple[int, str]:
    try:
        out, _ = up.proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        up.proc.send_signal(signal.SIGINT)
        out, _ = up.proc.communicate(timeout=30)
        raise AssertionError(f"lcnav up did not end in {timeout_s} s\n{out.decode()}\n"
                             f"{up.logs()}") from None
    return up.proc.returncode, out.decode()


def moving(w: Watcher, v: float, up: Up) -> None:
    wait_for(lambda: w.latest_speed() > v or up.proc.poll() is not None, 60.0,
             f"vehicle faster than {v} m/s", poll_s=0.05)
    assert up.proc.poll() is None, up.logs()


# --- the tests --------------------------------------------------------------------------------


def test_reaches_the_target_without_collision(rover_sim: Sim, tmp_path: Path) -> None:
    up = start_up(tmp_path, SMALL, f"tcp:127.0.0.1:{rover_sim.port}")
    code, text = finish(up, 120.0)
    s = up.summary()
    assert (code, s["outcome"]) == (0, "reached"), text + up.logs()
    assert s["mode"] == "mavlink" and s["metrics"]["collisions"] == 0
    assert s["metrics"]["min_clearance_m"] > 0.05
    assert s["params"]["v_max_m_s"] <= 2.0  # WP_SPEED caps the navigator
    # The world never publishes a pose in MAVLink mode: the bridge does.
    assert "pose" not in s["services"]["world"]["published"]
    assert s["services"]["mavlink"]["published"]["pose"] > 50
    assert s["services"]["mavlink"]["received"]["cmd_vel"] > 50
    # The obstacles were placed around the vehicle: the placed start is where it was.
    placed = (up.out / "scenario-placed.yaml").read_text()
    assert "e2e-small" in placed
    print(f"\ntime to target {s['metrics']['time_to_target_s']:.2f} s, path "
          f"{s['metrics']['path_length_m']:.2f} m, min clearance "
          f"{s['metrics']['min_clearance_m']:.3f} m")


def _braking(w: Watcher, t0: float, v0: float) -> list[tuple[float, float]]:
    """Speed samples after ``t0`` (time relative to it); braking must not start before the
    command is stale, so it was the failsafe that acted."""
    samples = [(t - t0, v) for t, v in w.speeds_since(t0)]
    assert all(v > 0.9 * v0 for t, v in samples if t < CMD_TIMEOUT_S - 0.1), samples
    return samples


def test_a_hung_navigator_stops_the_vehicle_then_hold_then_it_resumes(
        rover_sim: Sim, tmp_path: Path) -> None:
    """SIGSTOP: the navigator is alive but silent, so the launcher does not restart it and the
    whole failsafe shows: zero speed after the command timeout, HOLD after --hold-after."""
    w = Watcher(rover_sim.extra_port)
    up = start_up(tmp_path, STRAIGHT, f"tcp:127.0.0.1:{rover_sim.port}")
    nav = 0
    try:
        moving(w, 0.95, up)
        time.sleep(0.5)  # steady: the navigator drives at v_max on the straight
        v0 = w.latest_speed()
        nav = up.child("services.navigator")
        os.kill(nav, signal.SIGSTOP)
        t0 = time.monotonic()
        wait_for(lambda: w.latest_speed() < 0.02, 6.0, "vehicle stopped", poll_s=0.02)
        samples = _braking(w, t0, v0)
        t_stop = next(t for t, v in samples if v < 0.02)
        bound = CMD_TIMEOUT_S + v0 / ACCEL_M_S2 + 0.05 + 0.3  # + a setpoint period, slack
        wait_for(lambda: 4 in w.modes_since(t0), 4.0, "HOLD asked by the bridge")
        t_hold = next(t for t, m in w.modes if t >= t0 and m == 4) - t0
        print(f"\nstopped {t_stop:.2f} s after the navigator hung at {v0:.2f} m/s (bound "
              f"{bound:.2f} s); HOLD after {t_hold:.2f} s")
        assert t_stop <= bound
        assert CMD_TIMEOUT_S + 1.5 - 0.1 <= t_hold <= CMD_TIMEOUT_S + 1.5 + 1.2  # + heartbeat
        os.kill(nav, signal.SIGCONT)
        nav = 0
        code, text = finish(up, 120.0)
        assert (code, up.summary()["outcome"]) == (0, "reached"), text + up.logs()
    finally:
        if nav:
            os.kill(nav, signal.SIGCONT)
        w.close()
        if up.proc.poll() is None:
            up.proc.send_signal(signal.SIGINT)
            up.proc.communicate(timeout=30)


def test_a_killed_navigator_brakes_the_vehicle_and_is_restarted(
        rover_sim: Sim, tmp_path: Path) -> None:
    """SIGKILL: the vehicle brakes at ATC_ACCEL_MAX from the command timeout on, until the
    launcher's restarted navigator drives again (it may be back before a full stop)."""
    w = Watcher(rover_sim.extra_port)
    up = start_up(tmp_path, STRAIGHT, f"tcp:127.0.0.1:{rover_sim.port}")
    try:
        moving(w, 0.95, up)
        time.sleep(0.5)
        v0 = w.latest_speed()
        os.kill(up.child("services.navigator"), signal.SIGKILL)
        t0 = time.monotonic()
        wait_for(lambda: w.latest_speed() < 0.5 * v0, 4.0, "braking", poll_s=0.02)
        samples = _braking(w, t0, v0)
        t_half = next(t for t, v in samples if v < 0.5 * v0)
        # Half speed after the timeout plus half the slew time (a setpoint period, slack).
        assert t_half <= CMD_TIMEOUT_S + 0.5 * v0 / ACCEL_M_S2 + 0.05 + 0.3, samples
        code, text = finish(up, 120.0)
        s = up.summary()
        assert (code, s["outcome"]) == (0, "reached"), text + up.logs()
        assert s["restarts"].get("navigator") == 1
        print(f"\nhalf speed {t_half:.2f} s after the navigator was killed; restarted, reached")
    finally:
        w.close()
        if up.proc.poll() is None:
            up.proc.send_signal(signal.SIGINT)
            up.proc.communicate(timeout=30)


def test_sigterm_to_the_bridge_sends_a_zero_setpoint_and_it_comes_back(
        rover_sim: Sim, tmp_path: Path, bus: Any) -> None:
    """The bridge's clean stop brakes the rover at once (not after ArduPilot's 3 s guided
    timeout); the launcher restarts it, it reconnects without re-arming trouble, and the run
    reaches the target."""
    w = Watcher(rover_sim.extra_port)
    up = start_up(tmp_path, STRAIGHT, f"tcp:127.0.0.1:{rover_sim.port}")
    try:
        moving(w, 0.95, up)
        time.sleep(0.3)
        v0 = w.latest_speed()
        os.kill(up.child("services.mavlink_bridge"), signal.SIGTERM)
        t0 = time.monotonic()
        wait_for(lambda: w.latest_speed() < v0 - 0.2, 3.0, "braking", poll_s=0.02)
        t_brake = next(t for t, v in w.speeds_since(t0) if v < v0 - 0.2) - t0
        # 0.2 m/s of braking at 1 m/s^2 takes 0.2 s; the guided timeout would take 3 s.
        assert t_brake <= 0.2 / ACCEL_M_S2 + 0.5, w.speeds_since(t0)
        code, text = finish(up, 120.0)
        s = up.summary()
        assert (code, s["outcome"]) == (0, "reached"), text + up.logs()
        assert s["restarts"].get("mavlink") == 1
        print(f"\nbraking {t_brake:.2f} s after SIGTERM to the bridge; restarted, reached")
    finally:
        w.close()
        if up.proc.poll() is None:
            up.proc.send_signal(signal.SIGINT)
            up.proc.communicate(timeout=30)


def test_a_mode_change_by_someone_else_is_respected(
        rover_sim: Sim, tmp_path: Path, bus: Any) -> None:
    w = Watcher(rover_sim.extra_port)
    up = start_up(tmp_path, STRAIGHT, f"tcp:127.0.0.1:{rover_sim.port}")
    kids: dict[int, list[bytes]] = {}
    try:
        bus(up)
        moving(w, 0.5, up)
        kids = up.children()
        t_change = time.monotonic()
        w.set_mode(0)  # MANUAL, as a GCS or the RC mode switch would
        st = wait_for(lambda: next((m for t, m in reversed(up.statuses) if t > t_change
                                    and m.mode == "MANUAL" and not m.commanding), None),
                      5.0, "vehicle_status MANUAL, not commanding")
        assert "someone else" in st.statustext
        time.sleep(3.0)  # the bridge must not switch back to GUIDED
        assert set(w.modes_since(t_change + 1.0)) == {0}
        assert all(m.mode == "MANUAL" and not m.commanding
                   for t, m in up.statuses if t > t_change + 1.0)
        assert up.proc.poll() is None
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
    """A TCP relay between the bridge and the simulator; ``cut()`` closes both sides (the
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
        rover_sim: Sim, tmp_path: Path, bus: Any) -> None:
    proxy = Proxy(rover_sim.port)
    w = Watcher(rover_sim.extra_port)
    up = start_up(tmp_path, STRAIGHT, f"tcp:127.0.0.1:{proxy.port}")
    try:
        bus(up)
        moving(w, 0.5, up)
        t_cut = time.monotonic()
        proxy.cut()
        wait_for(lambda: any(t > t_cut and not m.link_alive for t, m in up.statuses), 5.0,
                 "vehicle_status link_alive false")
        st = wait_for(lambda: next((m for t, m in reversed(up.statuses) if t > t_cut
                                    and m.link_alive and m.commanding), None),
                      10.0, "link alive and commanding again")
        t_back = time.monotonic() - t_cut
        assert proxy.accepted >= 2 and st.mode == "GUIDED"
        print(f"\nlink back and commanding {t_back:.2f} s after the cut")
        code, text = finish(up, 120.0)
        assert (code, up.summary()["outcome"]) == (0, "reached"), text + up.logs()
    finally:
        w.close()
        if up.proc.poll() is None:
            up.proc.send_signal(signal.SIGINT)
            up.proc.communicate(timeout=30)
        proxy.close()


SITL = os.environ.get("LCNAV_ARDUROVER")


@pytest.mark.skipif(not SITL, reason="set LCNAV_ARDUROVER to an ArduPilot Rover SITL binary "
                    "(e.g. build/sitl/bin/ardurover) to run the stack against real ArduPilot")
def test_reaches_the_target_on_ardupilot_rover_sitl(tmp_path: Path) -> None:
    binary = shutil.which(SITL or "") or SITL
    assert binary and os.access(binary, os.X_OK), f"LCNAV_ARDUROVER={SITL!r} is not executable"
    # SITL instance N serves SERIAL0 on 5760 + 10 N: take a free one.
    instance = next(i for i in range(1, 60) if not _connectable(5760 + 10 * i)
                    and free_port_ok(5760 + 10 * i))
    port = 5760 + 10 * instance
    defaults = os.environ.get("LCNAV_ARDUROVER_DEFAULTS")
    # The colleague's SITL command line (tests/services/mavlink/test_link.py), on instance N.
    cmd = [binary, "--model", "rover", "--speedup", "1", "-I", str(instance),
           "--home", "-35.363261,149.165230,584,0"] + (["--defaults", defaults] if defaults else [])
    sitl = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: _connectable(port), 30.0, "SITL listening", poll_s=0.5)
        up = start_up(tmp_path, SMALL, f"tcp:127.0.0.1:{port}")
        code, text = finish(up, 300.0)  # ~40 s before SITL can arm, then the run
        s = up.summary()
        assert (code, s["outcome"]) == (0, "reached"), text + up.logs()
        assert s["metrics"]["collisions"] == 0
    finally:
        sitl.terminate()
        sitl.wait(timeout=10)


def free_port_ok(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False
