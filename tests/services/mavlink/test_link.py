"""The link: LinkLogic with a fake clock, then VehicleLink end to end against the simulator."""

from __future__ import annotations

import itertools
import os
import select
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m2

from emulators.rover_sim import RoverServer
from lcnav_core.errors import LcnavInputError
from services.mavlink import codec
from services.mavlink.link import (
    LinkLogic,
    LinkParams,
    RateKeeper,
    VehicleLink,
    parse_connection,
)
from tests.services.mavlink.helpers import FAST, RawClient, running_sim, wait_for

# --- pure logic, fake clock -----------------------------------------------------------------------


def _hb(mode: int, armed: bool = True, autopilot: int = 3) -> Any:
    msg = m2.MAVLink_heartbeat_message(10, autopilot, 1 | (128 if armed else 0), mode, 4, 3)
    msg._header = m2.MAVLink_header(0, srcSystem=1, srcComponent=1)
    return msg


def _ekf(flags: int = 0x33F) -> Any:
    msg = m2.MAVLink_ekf_status_report_message(flags, 0, 0, 0, 0, 0)
    msg._header = m2.MAVLink_header(193, srcSystem=1, srcComponent=1)
    return msg


def _logic(**kw: Any) -> LinkLogic:
    p = LinkParams(connection="tcp:127.0.0.1:5760", **kw)
    logic = LinkLogic(p, 0.0)
    logic.on_connected(0.0, first=True)
    return logic


def _kinds(msgs: list[Any]) -> list[str]:
    return [m.get_type() for m in msgs]


def test_rate_keeper_has_no_drift_and_counts_lag() -> None:
    rk = RateKeeper(0.05, 0.0)
    sends = []
    t = 0.0
    while t < 10.0:
        t += 0.013 + (0.004 if int(t * 1000) % 3 else 0.0)  # jittery wake-ups
        if rk.due(t):
            sends.append(t)
    assert len(sends) == pytest.approx(200, abs=1)  # 20 Hz for 10 s, however late we woke
    assert rk.lag_events == 0
    assert rk.due(20.0) and rk.lag_events == 1 and rk.next_s == pytest.approx(20.05)


def test_logic_guided_then_stream_then_failsafe_zero_then_hold() -> None:
    logic = _logic(hold_timeout_s=1.0)
    logic.on_message(_hb(0, armed=True), 0.0)
    assert "COMMAND_LONG" in _kinds(logic.poll(0.0))  # interval requests
    logic.on_message(_ekf(), 0.1)
    out = logic.poll(0.1)
    mode_cmds = [m for m in out if m.get_type() == "COMMAND_LONG" and m.command == 176]
    assert [(m.param1, m.param2) for m in mode_cmds] == [(1.0, 15.0)]
    assert "SET_POSITION_TARGET_LOCAL_NED" not in _kinds(out)  # ArduPilot: only once GUIDED
    logic.on_message(_hb(15), 0.2)
    logic.set_command(1.0, 0.25, stamp_s=123.0, now=0.2)
    sent: list[tuple[float, float, float]] = []
    t = 0.2
    while t < 3.5:
        for m in logic.poll(t):
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                sent.append((t, m.vx, m.yaw_rate))
            if m.get_type() == "COMMAND_LONG" and m.command == 176:
                sent.append((t, -1.0, m.param2))
        t = round(t + 0.01, 6)
    live = [s for s in sent if s[1] == 1.0]
    zeros = [s for s in sent if s[1] == 0.0]
    holds = [s for s in sent if s[1] == -1.0]
    assert live and live[-1][0] <= 0.7 + 1e-9  # fresh for command_timeout_s = 0.5 s
    assert live[0][2] == pytest.approx(-0.25)  # NED yaw rate
    assert zeros and zeros[0][0] <= 0.7 + 0.05 + 1e-9  # zero within one period of the timeout
    assert holds and holds[0][2] == 4.0  # HOLD
    assert 0.7 + 1.0 - 1e-9 <= holds[0][0] <= 0.7 + 1.0 + 0.1
    assert all(s[0] <= holds[0][0] for s in zeros)  # streaming stops with HOLD
    st = logic.status(holds[0][0])
    assert st.failsafe == "hold" and not st.commanding
    # rate steadiness of the stream: 20 Hz
    times = [s[0] for s in sent if s[1] != -1.0]
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert max(gaps) <= 0.05 + 0.01 + 1e-9 and min(gaps) >= 0.05 - 0.01 - 1e-9


def test_logic_resumes_after_own_hold_but_not_after_override() -> None:
    logic = _logic()
    logic.on_message(_ekf(), 0.0)
    logic.on_message(_hb(15), 0.0)
    logic.our_hold, logic.failsafe, logic.mode_request = True, "hold", ("HOLD", 0.05)
    logic.on_message(_hb(4), 0.1)  # our HOLD
    assert not logic.overridden
    logic.set_command(0.5, 0.0, 0.0, 0.2)
    out = logic.poll(0.2)
    assert [m.param2 for m in out if m.get_type() == "COMMAND_LONG" and m.command == 176] == [15.0]
    logic.on_message(_hb(15), 0.3)
    logic.on_message(_hb(0), 0.4)  # the pilot takes over
    assert logic.overridden
    logic.set_command(0.5, 0.0, 0.0, 0.5)
    for t in (0.5, 1.6, 2.7):
        logic.on_message(_hb(0), t)  # the vehicle stays in MANUAL, link alive
        out = [m for m in logic.poll(t) if m.get_type() != "HEARTBEAT"]
        assert not [m for m in out if getattr(m, "command", 0) != 511]  # only rate requests
    logic.engage()
    assert any(m.get_type() == "COMMAND_LONG" and m.command == 176 for m in logic.poll(2.8))


def test_logic_arms_once_and_never_rearms() -> None:
    logic = _logic()
    logic.on_message(_ekf(), 0.0)
    logic.on_message(_hb(15, armed=False), 0.0)
    assert not any(getattr(m, "command", 0) == 400 for m in logic.poll(0.0))  # not asked
    logic.arm()
    arms = [m for m in logic.poll(0.1) if getattr(m, "command", 0) == 400]
    assert [(m.param1, m.param2) for m in arms] == [(1.0, 0.0)]
    logic.on_message(_hb(15, armed=True), 0.2)
    logic.on_message(_hb(15, armed=False), 0.3)  # someone disarmed
    assert not any(getattr(m, "command", 0) == 400 for m in logic.poll(2.0))


def test_logic_px4_streams_before_offboard() -> None:
    logic = _logic(autopilot="px4")
    hb = _hb(codec.px4_mode("MANUAL").custom_mode, autopilot=12)
    logic.on_message(hb, 0.0)
    est = m2.MAVLink_estimator_status_message(0, 0x33F, 0, 0, 0, 0, 0, 0, 0, 0)
    est._header = m2.MAVLink_header(230, srcSystem=1, srcComponent=1)
    logic.on_message(est, 0.0)
    first_setpoint = first_switch = None
    t = 0.0
    while t < 1.5 and first_switch is None:
        for m in logic.poll(t):
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and first_setpoint is None:
                first_setpoint = t
            if m.get_type() == "COMMAND_LONG" and m.command == 176:
                first_switch = t
                assert m.param2 == 6.0 and int(m.param1) & 1
        logic.on_message(hb, t)
        t = round(t + 0.01, 6)
    assert first_setpoint is not None and first_switch is not None
    assert first_switch - first_setpoint >= 0.5  # PX4 needs the stream before the switch


def test_params_and_connection_strings() -> None:
    assert parse_connection("tcp:127.0.0.1:5760").kind == "tcp"
    assert parse_connection("udpin:0.0.0.0:14550").kind == "udpin"
    assert parse_connection("udp:127.0.0.1:14550").kind == "udpin"
    assert parse_connection("udpout:127.0.0.1:14550").port == 14550
    s = parse_connection("/dev/ttyUSB0,115200")
    assert (s.kind, s.device, s.baud) == ("serial", "/dev/ttyUSB0", 115200)
    with pytest.raises(LcnavInputError, match="not understood"):
        parse_connection("tcp:5760")
    with pytest.raises(LcnavInputError, match="20-40 Hz"):
        LinkParams(connection="tcp:127.0.0.1:1", telemetry_rate_hz=50.0)
    with pytest.raises(LcnavInputError, match="32 bytes"):
        LinkParams(connection="tcp:127.0.0.1:1", signing_key=b"short")
    with pytest.raises(LcnavInputError, match="finite"):
        _logic().set_command(float("nan"), 0.0, 0.0, 0.0)


# --- end to end over TCP --------------------------------------------------------------------------

QUICK = {"retry_s": 0.3, "reconnect_backoff_s": (0.1, 0.4)}


@pytest.fixture
def sim() -> Iterator[RoverServer]:
    with running_sim(FAST, n_ports=2) as server:
        yield server


def _link(port: int, **kw: Any) -> VehicleLink:
    args = {**QUICK, **kw}
    return VehicleLink(LinkParams(connection=f"tcp:127.0.0.1:{port}", **args)).start()


class Feeder:
    """A navigator stand-in: hands the link a command at 20 Hz on its own thread."""

    def __init__(self, link: VehicleLink, v: float, w: float) -> None:
        self.link, self.v, self.w = link, v, w
        self.running = threading.Event()
        self.running.set()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.running.is_set():
                self.link.set_command(self.v, self.w, time.monotonic())
            self._stop.wait(0.05)

    def stop(self) -> None:
        self._stop.set()
        self._t.join()


def _drive(sim: RoverServer, link: VehicleLink) -> None:
    link.arm()
    wait_for(lambda: (st := link.status()).commanding and st.armed, 5.0, "link commanding")


def test_end_to_end_rover_moves_as_commanded(sim: RoverServer) -> None:
    link = _link(sim.ports[0])
    feeder = Feeder(link, 1.0, 0.5)
    try:
        st = wait_for(lambda: (s := link.status()).ekf_ready and s, 5.0, "EKF ready via link")
        assert st.link_alive
        _drive(sim, link)
        wait_for(lambda: sim.sim.state.speed_m_s > 0.99, 3.0, "rover at 1 m/s")
        wait_for(lambda: abs(sim.sim.state.yaw_rate_rad_s + 0.5) < 1e-6, 3.0, "turning")
        # NED yaw rate -0.5 = counter-clockwise 0.5 rad/s in lcnav's frame.
        assert sim.sim.interval_override_hz == {30: 25.0, 32: 25.0}
        # The link's pose shows the commanded motion (CCW +0.5 rad/s in ENU).
        wait_for(
            lambda: (p := link.pose()) and abs(p.pose.v_m_s - 1.0) < 1e-3
            and abs(p.pose.w_rad_s - 0.5) < 1e-3,
            2.0,
            "pose at 1 m/s, +0.5 rad/s",
        )  # fmt: skip
        with sim.lock:  # freeze the sim while both are read
            sample = link.pose()
            s = sim.sim.state
            age_s = sim.clock() - sample.stamp_s if sample else 1.0
        assert sample is not None
        # At 1 m/s the sim is ahead by the pose's age, plus one physics step of rounding.
        tol_m = 1.0 * age_s + 0.03
        assert sample.pose.x_m == pytest.approx(s.east_m, abs=tol_m)
        assert sample.pose.y_m == pytest.approx(s.north_m, abs=tol_m)
        assert sample.pose.v_m_s == pytest.approx(1.0, abs=1e-3)
        assert sample.pose.w_rad_s == pytest.approx(0.5, abs=1e-3)
        st = link.status()
        assert st.valid and st.mode == "GUIDED" and st.armed and st.statustext
        assert link.received["LOCAL_POSITION_NED"] > 10
    finally:
        feeder.stop()
        link.stop()


def test_failsafe_zero_then_hold(sim: RoverServer) -> None:
    link = _link(sim.ports[0], command_timeout_s=0.3, hold_timeout_s=0.5,
                 resume_after_hold=False)  # fmt: skip
    feeder = Feeder(link, 1.0, 0.0)
    try:
        _drive(sim, link)
        wait_for(lambda: sim.sim.target.speed_m_s == 1.0, 2.0, "driving")
        feeder.running.clear()
        t_silent = time.monotonic()
        wait_for(lambda: sim.sim.target.speed_m_s == 0.0, 1.0, "zero-speed setpoint")
        t_zero = time.monotonic() - t_silent
        wait_for(lambda: sim.sim.mode == 4, 2.0, "HOLD")
        t_hold = time.monotonic() - t_silent
        assert t_zero <= 0.3 + 0.05 + 0.1 + 0.05  # timeout + period + feeder gap + slack
        assert 0.3 + 0.5 - 0.05 <= t_hold <= 0.3 + 0.5 + 0.3
        st = link.status()
        assert st.failsafe == "hold" and not st.commanding and not st.overridden
    finally:
        feeder.stop()
        link.stop()


def test_link_closed_by_sim_then_reconnects(sim: RoverServer) -> None:
    link = _link(sim.ports[0])
    try:
        wait_for(lambda: link.status().link_alive, 3.0, "link alive")
        sim.drop_clients()
        t0 = time.monotonic()
        wait_for(lambda: not link.status().link_alive, 2.0, "link seen dead")
        assert time.monotonic() - t0 < 2.0
        wait_for(lambda: (s := link.status()).link_alive and s.reconnects >= 1, 4.0, "reconnect")
    finally:
        link.stop()


def test_link_silent_invalid_within_2s_then_reconnects(sim: RoverServer) -> None:
    link = _link(sim.ports[0])
    try:
        wait_for(lambda: link.status().valid, 4.0, "link valid")
        sim.frozen = True
        t0 = time.monotonic()
        wait_for(lambda: not link.status().valid, 1.0, "status invalid (stale pose)")
        wait_for(lambda: not link.status().link_alive, 2.2, "link dead")
        assert time.monotonic() - t0 <= 2.2
        sent = link.status().setpoints_sent
        # Observe the dead link for a while: it sends no setpoints into the void.
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            assert not link.status().link_alive
            time.sleep(0.05)
        assert link.status().setpoints_sent == sent
        sim.frozen = False
        wait_for(lambda: (s := link.status()).valid and s.reconnects >= 1, 6.0, "valid again")
    finally:
        link.stop()


@pytest.mark.parametrize("who", ["another_client", "pilot"])
def test_mode_changed_by_someone_else(sim: RoverServer, who: str) -> None:
    link = _link(sim.ports[0])
    feeder = Feeder(link, 0.5, 0.0)
    try:
        _drive(sim, link)
        if who == "pilot":
            assert sim.pilot_set_mode(0) == 0
        else:
            gcs = RawClient(sim.ports[1])
            assert gcs.command(176, 1, 0)[0] == 0
            gcs.close()
        st = wait_for(lambda: (s := link.status()).overridden and s, 3.0, "override seen")
        assert not st.commanding and "by someone else" in st.statustext
        n_sp = sim.received["SET_POSITION_TARGET_LOCAL_NED"]
        n_cmd = sim.received["COMMAND_LONG"]
        # Observe for several retry periods: no setpoint, no mode request comes back.
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            assert sim.sim.mode == 0
            time.sleep(0.05)
        assert sim.received["SET_POSITION_TARGET_LOCAL_NED"] <= n_sp + 1  # one in flight
        assert sim.received["COMMAND_LONG"] == n_cmd
        link.engage()  # an explicit request takes control back
        wait_for(lambda: sim.sim.mode == 15, 2.0, "GUIDED again after engage()")
    finally:
        feeder.stop()
        link.stop()


def test_signed_link_works_and_unsigned_is_rejected() -> None:
    key = codec.signing_key_from_passphrase("lcnav")
    with running_sim(FAST, signing_key=key) as sim:
        link = _link(sim.ports[0], signing_key=key)
        feeder = Feeder(link, 0.5, 0.0)
        try:
            _drive(sim, link)
            wait_for(lambda: sim.sim.state.speed_m_s > 0.4, 3.0, "signed commands obeyed")
            assert sim.rejected_unsigned == 0
        finally:
            feeder.stop()
            link.stop()
    with running_sim(FAST, signing_key=key) as sim:
        link = _link(sim.ports[0])  # no key
        try:
            wait_for(lambda: link.status().ekf_ready, 4.0, "telemetry (unsigned side reads it)")
            wait_for(lambda: sim.rejected_unsigned >= 3, 3.0, "sim rejecting unsigned")
            assert sim.sim.mode != 15 and sim.received["COMMAND_LONG"] == 0
        finally:
            link.stop()
    with running_sim(FAST) as sim:
        link = _link(sim.ports[0], signing_key=key)  # we sign, the vehicle does not
        try:
            wait_for(lambda: link.status().rejected_unsigned >= 3, 3.0, "link rejecting")
            assert not link.status().link_alive
        finally:
            link.stop()


class _GarbageProxy:
    """TCP proxy sim -> link that injects noise and truncated frames into the vehicle stream."""

    def __init__(self, upstream_port: int) -> None:
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.upstream = upstream_port
        self.injected = 0
        self.chunks = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        down, _ = self.listener.accept()
        up = socket.create_connection(("127.0.0.1", self.upstream))
        junk_mav, _ = codec.new_mavlink(1, 1)
        frame = codec.encode(junk_mav, m2.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0))
        try:
            while not self._stop.is_set():
                r, _, _ = select.select([down, up], [], [], 0.05)
                if up in r:
                    data = up.recv(65536)
                    if not data:
                        break
                    self.chunks += 1
                    # A cut frame swallows the bytes after it; spare HEARTBEATs (payload
                    # length 9) so the link's liveness is not what this test measures.
                    if self.injected < 12 and self.chunks % 2 and b"\xfd\x09" not in data:
                        # noise, then a frame cut short, then the real bytes
                        data = b"\x00\x13noise\xfe\x01" + frame[: len(frame) // 2] + data
                        self.injected += 1
                    down.sendall(data)
                if down in r:
                    data = down.recv(65536)
                    if not data:
                        break
                    up.sendall(data)
        except OSError:
            # The link closing its socket with bytes unread resets the connection: that is
            # the end of the stream here, not a failure of the proxy.
            pass
        finally:
            down.close()
            up.close()

    def stop(self) -> None:
        self._stop.set()
        self._t.join()
        self.listener.close()


def test_garbage_on_the_link_is_ignored_and_counted(sim: RoverServer) -> None:
    proxy = _GarbageProxy(sim.ports[0])
    link = _link(proxy.port)
    try:
        wait_for(lambda: proxy.injected >= 12, 8.0, "garbage injected")
        st = wait_for(lambda: (s := link.status()).valid and s, 4.0, "valid despite garbage")
        assert st.bad_packets >= 12
        assert link.received["HEARTBEAT"] >= 1
    finally:
        link.stop()
        proxy.stop()


SITL = os.environ.get("LCNAV_ARDUROVER")


@pytest.mark.slow
@pytest.mark.skipif(not SITL, reason="set LCNAV_ARDUROVER to an ArduPilot Rover SITL binary")
def test_against_real_ardupilot_rover_sitl(tmp_path) -> None:  # type: ignore[no-untyped-def]
    binary = shutil.which(SITL or "") or SITL
    assert binary and os.access(binary, os.X_OK), f"LCNAV_ARDUROVER={SITL!r} is not executable"
    proc = subprocess.Popen(
        [binary, "--model", "rover", "--speedup", "1", "--home", "-35.363261,149.165230,584,0",
         "--defaults", os.environ.get("LCNAV_ARDUROVER_DEFAULTS", "")] if
        os.environ.get("LCNAV_ARDUROVER_DEFAULTS") else
        [binary, "--model", "rover", "--speedup", "1", "-I0"],
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        link = VehicleLink(LinkParams(connection="tcp:127.0.0.1:5760"))
        link.start()
        feeder = Feeder(link, 1.0, 0.3)
        try:
            wait_for(lambda: link.status().ekf_ready, 90.0, "SITL EKF ready", poll_s=0.2)
            link.arm()
            wait_for(lambda: link.status().commanding, 20.0, "SITL commanding", poll_s=0.1)
            sample = wait_for(
                lambda: (p := link.pose()) and p.pose.v_m_s > 0.8 and p, 10.0, "SITL moving"
            )
            assert sample.pose.w_rad_s > 0.15  # counter-clockwise, as commanded
        finally:
            feeder.stop()
            link.stop()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
