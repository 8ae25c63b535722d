"""The simulator's rule table (MAVLINK_ROVER.md), pure physics first, then over real TCP."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m2

from emulators.rover_sim import (
    GuidedTarget,
    RoverParams,
    RoverServer,
    RoverSim,
    VehicleState,
    main,
    step_vehicle,
    turn_rate_limit,
)
from lcnav_core.errors import LcnavInputError
from services.mavlink import codec
from services.mavlink.codec import MavMessage
from tests.services.mavlink.helpers import FAST, RawClient, running_sim, texts, wait_for

SKID = RoverParams(frame="skid", actuator_delay_s=0.0, actuator_jitter_s=0.0)
ACK = RoverParams(frame="ackermann", actuator_delay_s=0.0, actuator_jitter_s=0.0)


def _run(state: VehicleState, v: float, r: float, p: RoverParams, seconds: float) -> VehicleState:
    for _ in range(round(seconds * p.physics_hz)):
        state = step_vehicle(state, v, r, p)
    return state


# --- pure physics ---------------------------------------------------------------------------------


def test_speed_slews_at_accel_max() -> None:
    s = _run(VehicleState(), 2.0, 0.0, SKID, 1.0)
    assert s.speed_m_s == pytest.approx(1.0)  # 1 m/s^2 for 1 s
    assert s.north_m == pytest.approx(0.5)  # a t^2 / 2
    s = _run(s, 2.0, 0.0, SKID, 1.5)
    assert s.speed_m_s == pytest.approx(2.0)  # then holds the target


def test_braking_is_slower_than_the_slew_as_on_sitl() -> None:
    """SITL braked at ~0.8 m/s^2 with ATC_DECEL_MAX 0 and ATC_ACCEL_MAX 1: from 1 m/s, stopped
    after 1.25 s having covered v^2 / (2 * 0.8) = 0.625 m."""
    assert SKID.braking_m_s2 == pytest.approx(0.8)
    s = _run(VehicleState(speed_m_s=1.0), 0.0, 0.0, SKID, 1.0)
    assert s.speed_m_s == pytest.approx(0.2)
    s = _run(s, 0.0, 0.0, SKID, 0.26)
    assert s.speed_m_s == 0.0  # stops at zero, does not reverse
    assert s.north_m == pytest.approx(1.0 / (2 * 0.8), abs=1e-4)  # within the last step
    # Reversing brakes to zero at the braking rate, then speeds up at ATC_ACCEL_MAX.
    s = _run(VehicleState(speed_m_s=0.8), -1.0, 0.0, SKID, 1.0)
    assert s.speed_m_s == pytest.approx(0.0, abs=1e-12)
    s = _run(s, -1.0, 0.0, SKID, 0.5)
    assert s.speed_m_s == pytest.approx(-0.5)
    # ATC_DECEL_MAX, when set, replaces ATC_ACCEL_MAX for braking.
    assert dataclasses.replace(SKID, decel_max_m_s2=2.0).braking_m_s2 == pytest.approx(1.6)


def test_ackermann_curvature_bound_as_on_sitl() -> None:
    """SITL's rover, asked 2 rad/s at 0.9-1 m/s, turned at most ~1.05 rad/s: |w| <= v / 0.9,
    tracked to 95 %."""
    for v in (0.9, 1.0):
        s = _run(VehicleState(speed_m_s=v), v, 2.0, ACK, 3.0)
        assert s.yaw_rate_rad_s == pytest.approx(0.95 * v / 0.9)
        assert s.yaw_rate_rad_s <= 1.06


def test_sitl_like_defaults() -> None:
    p = RoverParams()
    assert (p.frame, p.min_turn_radius_m, p.wp_speed_m_s, p.accel_max_m_s2) == (
        "ackermann", 0.9, 5.0, 1.0)
    assert p.braking_m_s2 == pytest.approx(0.8)
    assert p.actuator_delay_s - p.actuator_jitter_s == pytest.approx(0.02)
    assert p.actuator_delay_s + p.actuator_jitter_s == pytest.approx(0.06)
    table = p.parameters()
    assert table["WP_SPEED"][0] == 5.0 and table["TURN_RADIUS"][0] == 0.9
    assert table["ATC_STR_RAT_MAX"][0] == pytest.approx(120.0)
    assert (table["SERVO1_FUNCTION"][0], table["SERVO3_FUNCTION"][0]) == (26.0, 70.0)
    skid = RoverParams(frame="skid").parameters()
    assert (skid["SERVO1_FUNCTION"][0], skid["SERVO3_FUNCTION"][0]) == (73.0, 74.0)


def test_actuator_delay_drawn_in_range_and_in_order() -> None:
    """Each guided target acts 20-60 ms after it arrived, and never before an earlier one."""
    sim = RoverSim(RoverParams(seed=3), 0.0)
    for i in range(200):
        sim._set_target(i * 0.005, GuidedTarget("rate", speed_m_s=float(i)))
    acts = [t for t, _ in sim._pending]
    delays = [t - i * 0.005 for i, t in enumerate(acts)]
    assert acts == sorted(acts)
    assert all(d >= 0.02 - 1e-12 for d in delays)
    assert max(d for d in delays) <= 0.06 + 1e-12
    assert len({round(d, 6) for d in delays}) > 50  # drawn, not constant


def test_turn_rate_limit_and_slew() -> None:
    s = _run(VehicleState(), 0.0, 10.0, SKID, 0.5)
    assert s.yaw_rate_rad_s == pytest.approx(math.radians(120) * 0.5)  # slew 120 deg/s^2
    s = _run(s, 0.0, 10.0, SKID, 2.0)
    assert s.yaw_rate_rad_s == pytest.approx(math.radians(120))  # rate limit 120 deg/s


def test_lateral_acceleration_limit() -> None:
    p = dataclasses.replace(SKID, wp_speed_m_s=5.0)
    assert turn_rate_limit(4.0, p) == pytest.approx(0.6 * 9.80665 / 4.0)
    s = _run(VehicleState(speed_m_s=4.0), 4.0, 3.0, p, 3.0)
    assert s.yaw_rate_rad_s == pytest.approx(0.6 * 9.80665 / 4.0)
    assert s.speed_m_s * s.yaw_rate_rad_s == pytest.approx(0.6 * 9.80665)


def test_ackermann_cannot_turn_in_place_skid_can() -> None:
    assert _run(VehicleState(), 0.0, 1.0, ACK, 1.0).yaw_rad == 0.0
    assert _run(VehicleState(), 0.0, 1.0, SKID, 2.0).yaw_rad > 1.0
    # Moving, Ackermann tracks ~95 % of a feasible rate.
    s = _run(VehicleState(speed_m_s=1.0), 1.0, 0.5, ACK, 3.0)
    assert s.yaw_rate_rad_s == pytest.approx(0.95 * 0.5)


def test_kinematics_circle() -> None:
    """Skid at 1 m/s and 0.5 rad/s (NED, clockwise): a circle of radius 2 m, exactly sampled.

    Starting north at the origin and turning clockwise: N(t) = R sin(rt), E(t) = R(1 - cos rt).
    """
    for seconds in (1.0, math.pi, 2 * math.pi / 0.5):
        n = round(seconds * SKID.physics_hz)
        t = n * SKID.dt_s
        s = _run(VehicleState(speed_m_s=1.0, yaw_rate_rad_s=0.5), 1.0, 0.5, SKID, t)
        assert s.north_m == pytest.approx(2.0 * math.sin(0.5 * t), abs=1e-4)
        assert s.east_m == pytest.approx(2.0 * (1.0 - math.cos(0.5 * t)), abs=1e-4)


def test_params_are_validated() -> None:
    with pytest.raises(LcnavInputError, match="jitter"):
        RoverParams(actuator_delay_s=0.01, actuator_jitter_s=0.02)
    with pytest.raises(LcnavInputError, match="braking_efficiency"):
        RoverParams(braking_efficiency=0.0)
    with pytest.raises(LcnavInputError, match="frame"):
        RoverParams(frame="tank")  # type: ignore[arg-type]
    with pytest.raises(LcnavInputError, match="origin_delay_s"):
        RoverParams(origin_delay_s=5.0, ekf_delay_s=1.0)


# --- over TCP -------------------------------------------------------------------------------------


@pytest.fixture
def sim() -> Iterator[RoverServer]:
    with running_sim() as server:
        yield server


@pytest.fixture
def client(sim: RoverServer) -> Iterator[RawClient]:
    c = RawClient(sim.ports[0])
    yield c
    c.close()


def _ready(sim: RoverServer) -> None:
    wait_for(lambda: sim.sim.ekf_ready(sim.clock()), 3.0, "simulated EKF ready")


def _guided_armed(sim: RoverServer, client: RawClient) -> None:
    _ready(sim)
    assert client.command(176, 1, 15)[0] == 0
    assert client.command(400, 1)[0] == 0


def _sp(v: float, r_ned: float, frame: int = 8, mask: int = 0x05C7, vy: float = 0.0,
        yaw: float = 0.0):  # type: ignore[no-untyped-def]  # fmt: skip
    return m2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, mask, 0, 0, 0, v, vy, 0, 0, 0, 0, yaw, r_ned
    )


def _beats(sim: RoverSim, seconds: float) -> list[tuple[float, MavMessage]]:
    """Drive the pure simulator on its own 50 Hz schedule: (sim time, message) sent."""
    out = []
    for k in range(round(seconds * sim.params.physics_hz) + 1):
        t = sim.t0 + k * sim.params.dt_s
        out += [(t - sim.t0, m) for m in sim.due(t)]
    return out


def test_heartbeat_schedule_and_boot_modes() -> None:
    """1 Hz HEARTBEAT on the simulator's own clock: INITIALISING for init_s, then MANUAL."""
    sim = RoverSim(dataclasses.replace(FAST, init_s=1.5), 100.0)
    beats = [(t, m.custom_mode) for t, m in _beats(sim, 4.0) if m.get_type() == "HEARTBEAT"]
    assert [t for t, _ in beats] == pytest.approx([0.0, 1.0, 2.0, 3.0, 4.0])
    assert [mode for _, mode in beats] == [16, 16, 0, 0, 0]


def test_heartbeat_identity_over_tcp() -> None:
    """Type 10, autopilot 3, sysid 1; INITIALISING first, then MANUAL."""
    with running_sim(dataclasses.replace(FAST, init_s=1.5)) as sim:
        c = RawClient(sim.ports[0])
        modes: list[int] = []
        while not modes or modes[-1] != 0:
            hb = c.wait_msg(lambda m: m.get_type() == "HEARTBEAT", 2.5, "HEARTBEAT")
            assert (hb.type, hb.autopilot, hb.get_srcSystem()) == (10, 3, 1)
            modes.append(int(hb.custom_mode))
        assert modes[0] == 16 and set(modes[:-1]) == {16}
        c.close()


def test_waits_for_its_first_client_before_simulating() -> None:
    """As SITL: no simulation, no EKF timeline and no extra port before a client connects to
    the first port; the EKF delay counts from that connection."""
    with running_sim(dataclasses.replace(FAST, ekf_delay_s=0.4), n_ports=2) as sim:
        with pytest.raises(OSError):
            RawClient(sim.ports[1]).close()  # SERIAL1 not open yet
        assert not sim.booted.is_set() and not sim.sim.ekf_ready(sim.clock() + 100.0)
        c = RawClient(sim.ports[0])
        wait_for(sim.booted.is_set, 2.0, "the simulator booting on its first client")
        booted_at = sim.sim.t0
        gcs = RawClient(sim.ports[1])  # now listening
        gcs.wait_msg(lambda m: m.get_type() == "HEARTBEAT", 2.0, "HEARTBEAT on SERIAL1")
        _ready(sim)
        assert sim.sim.ekf_ready(booted_at + 0.401) and not sim.sim.ekf_ready(booted_at + 0.39)
        gcs.close()
        c.close()


def test_parameters_by_name_index_and_list(sim: RoverServer, client: RawClient) -> None:
    table = sim.sim.params.parameters()
    client.send(codec.param_request_read("TURN_RADIUS", target_system=1, target_component=1))
    m = client.wait_msg(lambda m: m.get_type() == "PARAM_VALUE", 2.0, "PARAM_VALUE")
    assert codec.decode_param_value(m) == ("TURN_RADIUS", 0.9)
    assert (m.param_type, m.param_count) == (codec.MAV_PARAM_TYPE_REAL32, len(table))
    client.send(m2.MAVLink_param_request_read_message(1, 1, b"", m.param_index))  # by index
    again = client.wait_msg(lambda m: m.get_type() == "PARAM_VALUE", 2.0, "PARAM_VALUE")
    assert codec.decode_param_value(again)[0] == "TURN_RADIUS"
    client.send(codec.param_request_read("NO_SUCH_PARAM", target_system=1, target_component=1))
    seen = client.marker()
    assert not any(x.get_type() == "PARAM_VALUE" for x in seen)  # unknown: no answer
    client.send(codec.param_request_list(target_system=1, target_component=1))
    values = {}
    while len(values) < len(table):
        x = client.wait_msg(lambda m: m.get_type() == "PARAM_VALUE", 2.0, "PARAM_VALUE list")
        name, value = codec.decode_param_value(x)
        values[name] = value
    assert values["WP_SPEED"] == 2.0  # FAST's; the default is rover.parm's 5
    assert values["SERVO1_FUNCTION"] == 73.0 and values["ATC_DECEL_MAX"] == 0.0
    assert values == {k: pytest.approx(v) for k, (v, _) in table.items()}


def test_silent_parameter_is_never_answered() -> None:
    with running_sim(dataclasses.replace(FAST, silent_params=("TURN_RADIUS",))) as sim:
        c = RawClient(sim.ports[0])
        c.send(codec.param_request_read("TURN_RADIUS", target_system=1, target_component=1))
        c.send(codec.param_request_read("WP_SPEED", target_system=1, target_component=1))
        m = c.wait_msg(lambda m: m.get_type() == "PARAM_VALUE", 2.0, "PARAM_VALUE")
        assert codec.decode_param_value(m)[0] == "WP_SPEED"
        seen = c.marker()
        assert not any(x.get_type() == "PARAM_VALUE" for x in seen)
        c.close()


def test_arming_refused_until_ekf_ready_then_accepted(sim: RoverServer, client: RawClient) -> None:
    result, seen = client.command(400, 1)
    assert result == 4
    assert any(t.startswith("Arm: ") for t in texts(seen))
    assert not sim.sim.armed
    _ready(sim)
    result, seen = client.command(400, 1)
    assert result == 0 and sim.sim.armed
    client.marker()
    assert "Throttle armed" in texts(client.inbox) + texts(seen) or sim.sim.armed


def test_guided_refused_until_position_then_set_mode_message(
    sim: RoverServer, client: RawClient
) -> None:
    result, seen = client.command(176, 1, 15)
    assert result == 4 and sim.sim.mode != 15
    assert "Mode change to GUIDED failed: requires position" in texts(seen)
    _ready(sim)
    client.inbox.clear()
    client.send(m2.MAVLink_set_mode_message(1, 1, 15))  # the SET_MODE message path
    ack = client.wait_msg(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 11, 2, "ack")
    assert ack.result == 0 and sim.sim.mode == 15
    hb = client.wait_msg(lambda m: m.get_type() == "HEARTBEAT", 2.0, "HEARTBEAT")
    assert hb.custom_mode == 15
    assert client.command(176, 1, 99)[0] == 4  # unknown mode number
    assert client.command(176, 0, 4)[0] == 4  # custom-mode flag missing


def test_force_arm_is_honoured(sim: RoverServer, client: RawClient) -> None:
    assert client.command(400, 1, 21196)[0] == 0 and sim.sim.armed


def test_message_intervals(sim: RoverServer, client: RawClient) -> None:
    assert client.command(511, 30, 1e6 / 40)[0] == 0  # 40 Hz accepted
    assert client.command(511, 30, 1e6 / 50)[0] == 2  # 50 Hz DENIED
    assert client.command(511, 32, 1e6 / 25)[0] == 0
    assert sim.sim._rate_hz(30) == 40.0 and sim.sim._rate_hz(32) == 25.0
    client.inbox.clear()
    wait_for(lambda: (client.pump(), sum(m.get_type() == "ATTITUDE" for m in client.inbox))[1]
             >= 40, 5.0, "40 ATTITUDE messages")  # fmt: skip


def test_message_interval_schedule_on_the_sim_clock() -> None:
    """40 Hz and 25 Hz asked, served from the 50 Hz loop: 40 and 25 messages per second of the
    simulator's own time (its schedule keeps phase, it does not drift)."""
    sim = RoverSim(FAST, 0.0)
    for mid, rate in ((30, 40.0), (32, 25.0)):
        cmd = codec.command_long(511, mid, 1e6 / rate, target_system=1, target_component=1)
        assert sim.handle(cmd, 0.0).reply[0].result == 0
    sent = [(t, m.get_type()) for t, m in _beats(sim, 3.0)]
    in_last_two_s = [kind for t, kind in sent if 1.0 <= t < 3.0]  # LOCAL_POSITION_NED: origin
    assert in_last_two_s.count("ATTITUDE") == 80
    assert in_last_two_s.count("LOCAL_POSITION_NED") == 50


def test_default_one_hz_and_request_data_stream(sim: RoverServer, client: RawClient) -> None:
    assert sim.sim._rate_hz(30) == 1.0
    client.send(m2.MAVLink_request_data_stream_message(1, 1, 0, 10, 1))
    client.marker()
    assert all(sim.sim._rate_hz(mid) == 10.0 for mid in (30, 32, 33, 193))


def test_local_position_only_once_origin_exists() -> None:
    p = dataclasses.replace(FAST, origin_delay_s=1.0, ekf_delay_s=1.2)
    with running_sim(p) as sim:
        c = RawClient(sim.ports[0])
        assert c.command(511, 32, 1e6 / 20)[0] == 0
        assert c.command(511, 30, 1e6 / 20)[0] == 0
        c.wait_msg(lambda m: m.get_type() == "ATTITUDE", 1.0, "ATTITUDE before origin")
        assert not sim.sim.has_origin(sim.clock())
        assert not any(m.get_type() == "LOCAL_POSITION_NED" for m in c.inbox)
        assert c.command(512, 242)[0] == 4  # HOME_POSITION: no home yet
        m = c.wait_msg(lambda m: m.get_type() == "LOCAL_POSITION_NED", 2.0, "LOCAL_POSITION_NED")
        assert sim.sim.has_origin(sim.clock()) and m.x == 0.0
        result, seen = c.command(512, 242)
        assert result == 0
        home = [x for x in seen + c.inbox if x.get_type() == "HOME_POSITION"]
        c.marker()
        home += [x for x in c.inbox if x.get_type() == "HOME_POSITION"]
        assert home and home[0].latitude == round(-35.363261 * 1e7)
        c.close()


def test_ekf_status_report_flags_follow_timeline() -> None:
    p = dataclasses.replace(FAST, origin_delay_s=0.5, ekf_delay_s=1.0)
    with running_sim(p) as sim:
        c = RawClient(sim.ports[0])
        assert c.command(511, 193, 1e6 / 20)[0] == 0
        flags = set()
        wait_for(lambda: (c.pump(), [flags.add(m.flags) for m in c.inbox
                                     if m.get_type() == "EKF_STATUS_REPORT"],
                          c.inbox.clear(), 0x33F in flags)[-1], 3.0, "EKF ready flags")  # fmt: skip
        assert codec.ekf_flags_ready(0x33F)
        assert {0x81, 0x8B} & flags  # went through the not-ready states first
        c.close()


def test_global_position_int_heading_centidegrees(sim: RoverServer, client: RawClient) -> None:
    _guided_armed(sim, client)
    client.command(511, 33, 1e6 / 20)
    wait_for(lambda: (client.send(_sp(0.0, 1.0)), abs(sim.sim.state.yaw_rad) > 0.5)[1], 3.0,
             "rover turning")  # fmt: skip
    # A report sent after this instant (one still in the socket may predate the turn).
    since_ms = sim.sim.time_boot_ms(time.monotonic())
    m = client.wait_msg(lambda m: m.get_type() == "GLOBAL_POSITION_INT"
                        and m.time_boot_ms >= since_ms, 2.0, "GPI")
    yaw_deg = math.degrees(sim.sim.state.yaw_rad) % 360
    assert 0 <= m.hdg < 36000
    assert abs(m.hdg / 100.0 - yaw_deg) < 30.0  # centidegrees, same heading (it keeps turning)


def test_velocity_yaw_rate_drives_and_sign(sim: RoverServer, client: RawClient) -> None:
    _guided_armed(sim, client)
    wait_for(lambda: (client.send(_sp(1.0, 0.5)), client.pump(0.02),
                      sim.sim.state.speed_m_s > 0.99)[-1], 3.0, "speed 1 m/s")  # fmt: skip
    assert sim.sim.state.yaw_rate_rad_s == pytest.approx(0.5)  # NED yaw rate passed through
    wait_for(lambda: (client.send(_sp(-9.0, 0.0)), client.pump(0.02),
                      sim.sim.state.speed_m_s < -1.99)[-1], 6.0, "reverse 2 m/s")  # fmt: skip
    assert sim.sim.target.speed_m_s == -2.0  # |v| clamped to WP_SPEED, sign of vx = reverse


@pytest.mark.parametrize(
    ("setup", "msg", "reason", "text"),
    [
        ("none", _sp(1.0, 0.0), "not_guided", None),
        ("guided", _sp(1.0, 0.0, frame=12), "unsupported_frame", None),  # BODY_FRD
        ("guided", _sp(1.0, 0.0, frame=20), "unsupported_frame", None),  # LOCAL_FRD
        ("guided", _sp(1.0, 0.0, mask=0x0407), "acc_not_ignored",
         "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask"),
        ("guided", _sp(1.0, 0.5, mask=0x01C7), "unsupported_mask", None),  # vel+yaw+yaw rate
        ("none", m2.MAVLink_set_attitude_target_message(0, 1, 1, 0x83, [1, 0, 0, 0], 0, 0, 0.5,
                                                        0.5), "not_guided", None),
        ("guided", m2.MAVLink_set_attitude_target_message(0, 1, 1, 0x83 | 0x40, [1, 0, 0, 0],
                                                          0, 0, 0.5, 0.5),
         "throttle_ignored", None),
    ],
)  # fmt: skip
def test_silent_drops(sim: RoverServer, client: RawClient, setup, msg, reason, text) -> None:  # type: ignore[no-untyped-def]
    _ready(sim)
    if setup == "guided":
        _guided_armed(sim, client)
    client.marker()
    client.inbox.clear()
    client.send(msg)
    seen = client.marker()
    assert sim.sim.drops[reason] == 1
    assert sim.sim.accepted_setpoints == 0
    assert sim.sim.target.kind == "stop"
    assert not any(m.get_type() == "COMMAND_ACK" and m.command != 213 for m in seen)
    assert texts(seen) == ([text] if text else [])


def test_dropped_before_origin() -> None:
    p = dataclasses.replace(FAST, origin_delay_s=30.0, ekf_delay_s=30.0)
    with running_sim(p) as sim:
        c = RawClient(sim.ports[0])
        sim.sim.mode = 15  # reach GUIDED without the position check, to isolate the rule
        c.send(_sp(1.0, 0.0))
        c.marker()
        assert sim.sim.drops["no_origin"] == 1 and sim.sim.accepted_setpoints == 0
        # SET_ATTITUDE_TARGET has no origin check.
        c.send(m2.MAVLink_set_attitude_target_message(0, 1, 1, 0x83, [1, 0, 0, 0], 0, 0, 0.5, 0.5))
        c.marker()
        assert sim.sim.accepted_setpoints == 1 and sim.sim.target.speed_m_s == 1.0
        c.close()


def test_velocity_only_heading_follows_vector(sim: RoverServer, client: RawClient) -> None:
    _guided_armed(sim, client)
    client.send(_sp(-1.0, 0.0, mask=0x0DC7))  # body vx < 0: turn round, not reverse
    client.marker()
    t = sim.sim.target
    assert t.kind == "heading" and t.speed_m_s == 1.0
    assert abs(codec.wrap_pi(t.heading_rad - math.pi)) < 1e-9
    client.send(_sp(0.0, 0.0, frame=1, mask=0x0DC7, vy=1.0))  # LOCAL_NED: heading east
    client.marker()
    assert sim.sim.target.heading_rad == pytest.approx(math.pi / 2)


def test_attitude_target_thrust_times_wp_speed(sim: RoverServer, client: RawClient) -> None:
    _guided_armed(sim, client)
    client.send(m2.MAVLink_set_attitude_target_message(0, 1, 1, 0x83, [1, 0, 0, 0], 0, 0, -0.3,
                                                       0.25))  # fmt: skip
    client.marker()
    t = sim.sim.target
    assert (t.kind, t.speed_m_s) == ("rate", 0.5)
    assert t.yaw_rate_rad_s == pytest.approx(-0.3)


def test_unsupported_commands(sim: RoverServer, client: RawClient) -> None:
    assert client.command(213)[0] == 3  # NAV_SET_YAW_SPEED compiled out
    _guided_armed(sim, client)
    assert client.command(178, 1, 1.5)[0] == 4  # DO_CHANGE_SPEED fails in guided


def test_guided_timeout(sim: RoverServer, client: RawClient) -> None:
    p = dataclasses.replace(FAST, guided_timeout_s=0.6)
    with running_sim(p) as fast_sim:
        c = RawClient(fast_sim.ports[0])
        _guided_armed(fast_sim, c)
        c.send(_sp(1.0, 0.0))
        m = c.wait_msg(lambda m: m.get_type() == "STATUSTEXT" and "target not received" in m.text,
                       3.0, "guided timeout STATUSTEXT")  # fmt: skip
        assert m.severity == 4 and m.text == "target not received last 1secs, stopping"
        assert fast_sim.sim.mode == 15 and fast_sim.sim.armed  # stays GUIDED and armed
        wait_for(lambda: abs(fast_sim.sim.state.speed_m_s) < 1e-9, 2.0, "braked to a stop")
        c.send(_sp(1.0, 0.0))  # the next setpoint resumes
        wait_for(lambda: fast_sim.sim.state.speed_m_s > 0.1, 2.0, "moving again")
        c.close()
    # The real timeout text at the default 3 s (the default params object is checked only).
    assert RoverParams().guided_timeout_s == 3.0


def test_actuator_delay() -> None:
    p = dataclasses.replace(FAST, actuator_delay_s=0.3, actuator_jitter_s=0.0)
    with running_sim(p) as sim:
        c = RawClient(sim.ports[0])
        _guided_armed(sim, c)
        c.send(_sp(1.0, 0.0))
        c.marker()
        t_sent = sim.sim.last_target_s
        assert t_sent is not None
        wait_for(lambda: sim.sim.state.speed_m_s > 0.0, 2.0, "the rover starting")
        with sim.lock:
            started = sim.sim.t_physics
        assert 0.3 - 0.03 <= started - t_sent <= 0.3 + 0.06
        c.close()


def test_one_client_per_port_and_next_client_accepted(sim: RoverServer) -> None:
    a = RawClient(sim.ports[0])
    a.wait_msg(lambda m: m.get_type() == "HEARTBEAT", 2.0, "first client's HEARTBEAT")
    b = RawClient(sim.ports[0])  # queued by the kernel, not served while a is connected
    b.pump(0.3)
    assert b.inbox == []
    a.close()
    b.wait_msg(lambda m: m.get_type() == "HEARTBEAT", 2.5, "second client's HEARTBEAT")
    b.close()


def test_garbage_and_truncated_frames_to_sim_are_counted(sim: RoverServer,
                                                         client: RawClient) -> None:  # fmt: skip
    ok = codec.encode(client.tx, codec.command_long(213, target_system=1, target_component=1))
    client.send_raw(b"\x00\x11garbage\x22" + ok[:7])  # noise, then a frame cut short
    client.send_raw(ok)
    wait_for(lambda: sim.bad_packets >= 1, 2.0, "bad packets counted")
    assert client.command(213)[0] == 3  # still serving


def test_signing_sim_rejects_unsigned() -> None:
    key = codec.signing_key_from_passphrase("lcnav-test")
    with running_sim(signing_key=key) as sim:
        bad = RawClient(sim.ports[0])  # the first client boots the simulator
        wait_for(sim.booted.is_set, 2.0, "the simulator booting")
        _ready(sim)
        bad.send(codec.command_long(176, 1, 15, target_system=1, target_component=1))
        bad.send(_sp(1.0, 0.0))
        wait_for(lambda: sim.rejected_unsigned >= 2, 2.0, "unsigned messages rejected")
        assert sim.sim.mode == 0 and sim.sim.accepted_setpoints == 0
        bad.close()
        good = RawClient(sim.ports[0], signing_key=key)
        assert good.command(176, 1, 15)[0] == 0 and sim.sim.mode == 15
        hb = good.wait_msg(lambda m: m.get_type() == "HEARTBEAT", 2.0, "signed HEARTBEAT")
        assert hb._header.incompat_flags & 1  # the sim signs what it sends
        good.close()


def test_main_rejects_bad_arguments(tmp_path) -> None:  # type: ignore[no-untyped-def]
    empty = tmp_path / "key"
    empty.write_bytes(b"")
    with pytest.raises(LcnavInputError, match="empty"):
        main(["--port", "0", "--signing-key", str(empty)])
    with pytest.raises(LcnavInputError, match="cannot read"):
        main(["--port", "0", "--signing-key", str(tmp_path / "missing")])
