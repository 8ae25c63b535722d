"""Codec: setpoint fields, bytes and units; NED -> ENU; mode tables; strategies; signing keys."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from lcnav_core.errors import LcnavInputError
from services.mavlink import codec

finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)


def _decode(data: bytes):  # type: ignore[no-untyped-def]
    rx, _ = codec.new_mavlink(1, 1)
    msgs = rx.parse_buffer(data)
    assert msgs is not None and len(msgs) == 1
    return msgs[0]


def test_velocity_setpoint_fields_and_sign_of_yaw_rate() -> None:
    # lcnav w = +0.3 rad/s is counter-clockwise; NED yaw rate is clockwise positive: -0.3.
    msg = codec.velocity_yaw_rate_setpoint(
        1.5, 0.3, time_boot_ms=1234, target_system=1, target_component=1
    )
    mav, _ = codec.new_mavlink(255, 191)
    out = _decode(codec.encode(mav, msg))
    assert out.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert out.coordinate_frame == 8
    assert out.type_mask == 0x05C7 == 1479
    assert out.vx == 1.5
    assert out.yaw_rate == pytest.approx(-0.3, abs=1e-7)
    assert (out.x, out.y, out.z, out.vy, out.vz, out.afx, out.afy, out.afz, out.yaw) == (0,) * 9
    assert out.time_boot_ms == 1234
    assert out.get_srcSystem() == 255 and out.get_srcComponent() == 191


def test_velocity_setpoint_bytes_layout() -> None:
    """The wire bytes: MAVLink 2 magic, msg id 84, and the float fields where the XML puts them."""
    mav, _ = codec.new_mavlink(255, 191)
    data = codec.encode(
        mav,
        codec.velocity_yaw_rate_setpoint(
            -0.5, -1.0, time_boot_ms=7, target_system=1, target_component=1
        ),
    )
    assert data[0] == 0xFD  # MAVLink 2
    assert data[5] == 255 and data[6] == 191  # sysid, compid
    assert int.from_bytes(data[7:10], "little") == 84
    payload = data[10 : 10 + data[1]] + bytes(53 - data[1])  # v2 trims trailing zeros
    # Wire order (sorted by size): time_boot_ms, x, y, z, vx, vy, vz, afx, afy, afz, yaw,
    # yaw_rate, type_mask (u16), target_system, target_component, coordinate_frame.
    fields = struct.unpack("<I11fHBBB", payload)
    assert fields[0] == 7
    assert fields[4] == -0.5  # vx: reverse
    assert fields[11] == 1.0  # yaw_rate = -w: clockwise for a clockwise lcnav command
    assert fields[12:] == (0x05C7, 1, 1, 8)


def test_attitude_alternative_thrust_is_fraction_of_wp_speed() -> None:
    msg = codec.attitude_thrust_setpoint(
        1.0, 0.2, wp_speed_m_s=2.0, time_boot_ms=0, target_system=1, target_component=1
    )
    out = _decode(codec.encode(codec.new_mavlink(255, 191)[0], msg))
    assert out.type_mask == 0x83
    assert out.thrust == 0.5
    assert out.body_yaw_rate == pytest.approx(-0.2, abs=1e-7)
    over = codec.attitude_thrust_setpoint(
        9.0, 0.0, wp_speed_m_s=2.0, time_boot_ms=0, target_system=1, target_component=1
    )
    assert over.thrust == 1.0  # clamped to the -1..1 range ArduPilot accepts
    with pytest.raises(LcnavInputError, match="WP_SPEED"):
        codec.attitude_thrust_setpoint(
            1.0, 0.0, wp_speed_m_s=0.0, time_boot_ms=0, target_system=1, target_component=1
        )


def test_non_finite_setpoint_is_refused() -> None:
    with pytest.raises(LcnavInputError, match="finite"):
        codec.velocity_yaw_rate_setpoint(
            math.nan, 0.0, time_boot_ms=0, target_system=1, target_component=1
        )


@pytest.mark.parametrize(
    ("north", "east", "vn", "ve", "yaw", "yawspeed", "expected"),
    [
        # Facing north (yaw 0) = ENU theta pi/2; driving north at 1 m/s is forward +1.
        (3.0, 4.0, 1.0, 0.0, 0.0, 0.0, (4.0, 3.0, math.pi / 2, 1.0, 0.0)),
        # Facing east (yaw pi/2) = theta 0; moving west while facing east is reverse -2.
        (0.0, 0.0, 0.0, -2.0, math.pi / 2, 0.1, (0.0, 0.0, 0.0, -2.0, -0.1)),
        # Facing south-west (yaw -135 deg): theta = pi/2 + 3pi/4 = 5pi/4, wrapped to -3pi/4.
        (-1.0, -2.0, -1.0, -1.0, -3 * math.pi / 4, -0.5,
         (-2.0, -1.0, -3 * math.pi / 4, math.sqrt(2.0), 0.5)),
        # Facing west (yaw -pi/2) = theta pi (wrapped into (-pi, pi]).
        (0.0, 0.0, 0.0, 0.0, -math.pi / 2, 0.0, (0.0, 0.0, math.pi, 0.0, 0.0)),
    ],
)  # fmt: skip
def test_pose_from_ned_hand_derived(north, east, vn, ve, yaw, yawspeed, expected) -> None:  # type: ignore[no-untyped-def]
    p = codec.pose_from_ned(north, east, vn, ve, yaw, yawspeed)
    assert (p.x_m, p.y_m, p.theta_rad, p.v_m_s, p.w_rad_s) == pytest.approx(expected, abs=1e-12)


@given(finite, finite, st.floats(-1e3, 1e3), st.floats(-20, 20), finite)
def test_pose_from_ned_invariants(north, east, yaw, speed, yawspeed) -> None:  # type: ignore[no-untyped-def]
    """A vehicle moving along its heading: forward speed is recovered, heading maps back."""
    vn, ve = speed * math.cos(yaw), speed * math.sin(yaw)
    p = codec.pose_from_ned(north, east, vn, ve, yaw, yawspeed)
    assert (p.x_m, p.y_m, p.w_rad_s) == (east, north, -yawspeed)
    assert p.v_m_s == pytest.approx(speed, abs=1e-9 * (1 + abs(speed)))
    assert -math.pi < p.theta_rad <= math.pi
    # ENU heading unit vector (cos th, sin th) = (east, north) components of NED (cos y, sin y).
    assert math.cos(p.theta_rad) == pytest.approx(math.sin(yaw), abs=1e-9)
    assert math.sin(p.theta_rad) == pytest.approx(math.cos(yaw), abs=1e-9)


@given(st.floats(-1e4, 1e4))
def test_wrap_pi_range_and_equivalence(a: float) -> None:
    w = codec.wrap_pi(a)
    assert -math.pi < w <= math.pi
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-8)
    assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-8)


def test_wrap_pi_boundaries() -> None:
    assert codec.wrap_pi(math.pi) == math.pi
    assert codec.wrap_pi(-math.pi) == math.pi


def test_pose_from_messages_uses_the_right_fields() -> None:
    from pymavlink.dialects.v20 import ardupilotmega as m2

    local = m2.MAVLink_local_position_ned_message(10, 1.0, 2.0, 0.0, 0.0, 3.0, 0.0)
    att = m2.MAVLink_attitude_message(10, 0.0, 0.0, math.pi / 2, 0.0, 0.0, 0.25)
    p = codec.pose_from_messages(local, att)
    assert (p.x_m, p.y_m, p.theta_rad, p.v_m_s, p.w_rad_s) == pytest.approx(
        (2.0, 1.0, 0.0, 3.0, -0.25)
    )


def test_ardupilot_mode_table() -> None:
    expected = {"MANUAL": 0, "ACRO": 1, "STEERING": 3, "HOLD": 4, "LOITER": 5, "FOLLOW": 6,
                "SIMPLE": 7, "AUTO": 10, "RTL": 11, "SMART_RTL": 12, "GUIDED": 15,
                "INITIALISING": 16}  # fmt: skip
    for name, num in expected.items():
        assert codec.ardupilot_mode_number(name) == num
        assert codec.ardupilot_mode_name(num) == name
    assert codec.ardupilot_mode_number("guided") == 15
    with pytest.raises(codec.MavlinkModeError, match="unknown ArduPilot Rover mode 'GUIDD'"):
        codec.ardupilot_mode_number("GUIDD")
    with pytest.raises(codec.MavlinkModeError, match="mode number 99"):
        codec.ardupilot_mode_name(99)


def test_px4_mode_table() -> None:
    off = codec.px4_mode("OFFBOARD")
    assert off.main_mode == 6 and off.sub_mode == 0 and off.base_mode & 1
    assert off.custom_mode == 6 << 16
    assert codec.px4_mode_name(6 << 16) == "OFFBOARD"
    loiter = codec.px4_mode("LOITER")
    assert (loiter.main_mode, loiter.sub_mode) == (4, 3)
    assert codec.px4_mode_name((4 << 16) | (3 << 24)) == "LOITER"
    assert codec.px4_mode_name(1 << 16) == "MANUAL"
    with pytest.raises(codec.MavlinkModeError, match="unknown PX4 mode 'GUIDED'"):
        codec.px4_mode("GUIDED")
    with pytest.raises(codec.MavlinkModeError, match="main 99"):
        codec.px4_mode_name(99 << 16)


def test_ardupilot_strategy_commands() -> None:
    s = codec.ArduPilotRover()
    mode = s.set_mode_command("GUIDED", target_system=1, target_component=1)
    assert (mode.command, mode.param1, mode.param2) == (176, 1.0, 15.0)
    arm = s.arm_command(target_system=1, target_component=1)
    assert (arm.command, arm.param1, arm.param2) == (400, 1.0, 0.0)  # never force (21196)
    reqs = s.interval_requests(25.0, target_system=1, target_component=1)
    assert [(r.command, r.param1, r.param2) for r in reqs] == [(511, 30, 40000.0),
                                                               (511, 32, 40000.0)]  # fmt: skip
    with pytest.raises(LcnavInputError, match="20 Hz"):
        s.interval_requests(10.0, target_system=1, target_component=1)
    assert s.hold_mode == "HOLD" and not s.stream_before_mode_switch
    with pytest.raises(codec.MavlinkModeError):
        s.set_mode_command("OFFBOARD", target_system=1, target_component=1)


def test_px4_strategy_commands() -> None:
    s = codec.PX4Rover()
    mode = s.set_mode_command("OFFBOARD", target_system=1, target_component=1)
    assert mode.command == 176 and int(mode.param1) & 1 and mode.param2 == 6.0
    assert s.stream_before_mode_switch


@pytest.mark.parametrize(
    ("flags", "ready"),
    [(0x00, False), (0x81, False), (0x10, True), (0x33F, True), (0x90, False), (0x8B, False)],
)
def test_ekf_readiness(flags: int, ready: bool) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as m2

    assert codec.ekf_flags_ready(flags) is ready
    ekf = m2.MAVLink_ekf_status_report_message(flags, 0, 0, 0, 0, 0)
    est = m2.MAVLink_estimator_status_message(0, flags, 0, 0, 0, 0, 0, 0, 0, 0)
    assert codec.ArduPilotRover().ekf_ready(ekf) is ready
    assert codec.PX4Rover().ekf_ready(est) is ready
    assert codec.ArduPilotRover().ekf_ready(est) is None  # not ArduPilot's message


def test_signing_keys() -> None:
    # sha256("abc") is the FIPS 180-2 test vector.
    abc = bytes.fromhex("ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad")
    assert codec.signing_key_from_passphrase("abc") == abc
    assert codec.signing_key_from_bytes(b"abc\n") == abc
    raw = bytes(range(32))
    assert codec.signing_key_from_bytes(raw) == raw
    assert codec.signing_key_from_bytes(raw.hex().encode() + b"\n") == raw
    with pytest.raises(LcnavInputError, match="empty"):
        codec.signing_key_from_bytes(b"\n")


def test_garbage_is_bad_data_not_an_exception() -> None:
    rx, _ = codec.new_mavlink(1, 1)
    msgs = rx.parse_buffer(b"\x01\x02\x03 not mavlink")
    assert msgs and all(m.get_type() == "BAD_DATA" for m in msgs)
    assert not any(codec.refused_by_signing(m) for m in msgs)


def test_signing_both_ways_and_an_unsigned_message_refused(tmp_path) -> None:  # type: ignore[no-untyped-def]
    key_file = tmp_path / "key"
    key_file.write_bytes(b"abc\n")
    key = codec.load_signing_key(key_file)
    assert key == codec.signing_key_from_passphrase("abc")
    with pytest.raises(LcnavInputError, match="cannot read it"):
        codec.load_signing_key(tmp_path / "missing")
    tx, _ = codec.new_mavlink(255, 191)
    rx, _ = codec.new_mavlink(1, 1)
    for mav in (tx, rx):
        codec.enable_signing(mav, key, link_id=1, allow_unsigned=lambda _m, _id: False,
                             now_wall_s=1420070400 + 10.0)
    assert tx.signing.timestamp == 10 * 100_000  # 10 us units since 2015-01-01
    hb = codec.heartbeat()
    signed = codec.decode_all(rx, codec.encode_all(tx, [hb, hb]))
    assert [m.get_type() for m in signed] == ["HEARTBEAT", "HEARTBEAT"]
    plain, _ = codec.new_mavlink(255, 191)
    refused = codec.decode_all(rx, codec.encode(plain, hb))
    assert [m.get_type() for m in refused] == ["BAD_DATA"]
    assert codec.refused_by_signing(refused[0])
