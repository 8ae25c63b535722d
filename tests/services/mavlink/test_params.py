"""The vehicle's limits from its parameters: the derivation (hand-computed values), the link's
reading of them (fake clock), PX4's byte-wise integers, and the navigator's use of them."""

from __future__ import annotations

import math
from typing import Any

import msgspec
import pytest
from pymavlink.dialects.v20 import ardupilotmega as m2

from emulators.rover_sim import RoverParams
from lcnav_core.errors import LcnavInputError
from lcnav_core.navigator import NavigatorParams
from lcnav_core.placement import VehicleModel, navigator_for_vehicle
from services.bus import convert
from services.mavlink import codec
from services.mavlink import params as vp
from services.mavlink.link import LinkLogic, LinkParams

SITL = {name: value for name, (value, _) in RoverParams().parameters().items()}


def _derive(read: dict[str, float], autopilot: str = "ardupilot", **kw: Any) -> Any:
    return vp.derive_limits(autopilot, read, wp_speed_default_m_s=2.0, command_timeout_s=0.5,
                            **kw)


def test_ardupilot_sitl_rover_limits_by_hand() -> None:
    """rover.parm on the `rover` model: car-like, R 0.9 m, WP_SPEED 5, 120 deg/s, 0.6 g,
    ATC_ACCEL_MAX 1 and ATC_DECEL_MAX 0 -> braking 1 x 0.8 m/s^2."""
    lim = _derive(SITL)
    assert (lim.kinematic, lim.r_min_m, lim.v_max_m_s) == ("ackermann", 0.9, 5.0)
    assert lim.w_max_rad_s == pytest.approx(math.radians(120.0))
    assert lim.lateral_accel_max_m_s2 == pytest.approx(0.6 * 9.80665)
    assert (lim.accel_max_m_s2, lim.decel_max_m_s2, lim.braking_factor) == (1.0, 0.8, 0.8)
    assert lim.alpha_max_rad_s2 == pytest.approx(math.radians(120.0))
    assert lim.command_timeout_s == 0.5 and lim.fallbacks == {}
    assert lim.params["WP_SPEED"] == 5.0


def test_skid_steer_and_omni_are_unicycles() -> None:
    assert _derive({**SITL, "SERVO1_FUNCTION": 73, "SERVO3_FUNCTION": 74}).kinematic == "unicycle"
    skid = _derive({**SITL, "SERVO1_FUNCTION": 73, "SERVO3_FUNCTION": 74})
    assert skid.r_min_m == 0.0  # a unicycle has no turning radius
    assert _derive({**SITL, "FRAME_TYPE": 2}).kinematic == "unicycle"  # OmniX


def test_rover_rules_decel_and_cruise_speed() -> None:
    assert _derive({**SITL, "ATC_DECEL_MAX": 2.5}).decel_max_m_s2 == pytest.approx(2.0)
    assert _derive({**SITL, "WP_SPEED": 0.0, "CRUISE_SPEED": 3.0}).v_max_m_s == 3.0
    assert _derive({**SITL, "ATC_ACCEL_MAX": 0.0}).accel_max_m_s2 == 0.0  # no limit
    assert _derive(SITL, braking_factor=1.0).decel_max_m_s2 == 1.0
    with pytest.raises(LcnavInputError, match="braking factor"):
        _derive(SITL, braking_factor=1.5)


def test_missing_and_unusable_parameters_fall_back_and_say_so() -> None:
    read = {k: v for k, v in SITL.items() if k not in ("TURN_RADIUS", "WP_SPEED")}
    lim = _derive(read, missing_reason="not answered in 5 s")
    assert lim.r_min_m == 0.9 and lim.v_max_m_s == 2.0  # TURN_RADIUS default, lcnav's --wp-speed
    assert lim.fallbacks == {"TURN_RADIUS": "not answered in 5 s: default 0.9 m",
                             "WP_SPEED": "not answered in 5 s: default 2 m/s"}
    assert "defaults used: TURN_RADIUS" in vp.describe(lim)
    # No braking limit at all: a braking distance needs one, so the stated default applies.
    none = _derive({**SITL, "ATC_ACCEL_MAX": 0.0, "ATC_DECEL_MAX": 0.0})
    assert none.decel_max_m_s2 == pytest.approx(vp.DEFAULT_DECEL_M_S2 * 0.8)
    assert "ATC_DECEL_MAX" in none.fallbacks
    nothing = _derive({})
    assert set(nothing.fallbacks) == {p.name for p in vp.ardupilot_params(2.0)}
    assert nothing.kinematic == "ackermann"  # the defaults are SERVO1 26, SERVO3 70


def test_px4_limits_and_bytewise_integers() -> None:
    """PX4 sends SYS_AUTOSTART (INT32) byte for byte in the float field; a cast would read
    50000 as 7e-41."""
    sent = codec.param_value_message("SYS_AUTOSTART", 50000, param_type=codec.MAV_PARAM_TYPE_INT32,
                                     count=1, index=0, bytewise=True)
    assert sent.param_value != 50000.0
    assert codec.decode_param_value(sent, bytewise=True) == ("SYS_AUTOSTART", 50000.0)
    read = {"SYS_AUTOSTART": 51000, "RA_WHEEL_BASE": 0.5, "RA_MAX_STR_ANG": 30.0,
            "RO_SPEED_LIM": 3.0, "RO_YAW_RATE_LIM": 90.0, "RO_ACCEL_LIM": 1.5,
            "RO_DECEL_LIM": 2.0}
    lim = _derive(read, "px4")
    assert lim.kinematic == "ackermann"
    assert lim.r_min_m == pytest.approx(0.5 / math.tan(math.radians(30.0)))  # 0.866 m
    assert (lim.v_max_m_s, lim.accel_max_m_s2) == (3.0, 1.5)
    assert lim.w_max_rad_s == pytest.approx(math.pi / 2)
    assert lim.decel_max_m_s2 == pytest.approx(1.6) and lim.lateral_accel_max_m_s2 == 0.0
    assert _derive({**read, "SYS_AUTOSTART": 50000}, "px4").kinematic == "unicycle"
    assert _derive({**read, "SYS_AUTOSTART": 52000}, "px4").kinematic == "unicycle"


def test_ardupilot_float_values_read_back_as_set() -> None:
    for value in (0.9, 0.6, 120.0, 5.0):
        msg = codec.param_value_message("X", value, param_type=codec.MAV_PARAM_TYPE_REAL32,
                                        count=1, index=0)
        packed = msg.pack(m2.MAVLink(None, 1, 1))
        decoded = m2.MAVLink(None, 2, 2).parse_char(packed)
        assert codec.decode_param_value(decoded) == ("X", value)  # not 0.8999999761581421


# --- the link reads them ----------------------------------------------------------------------


def _hb() -> Any:
    msg = m2.MAVLink_heartbeat_message(10, 3, 1, 0, 4, 3)
    msg._header = m2.MAVLink_header(0, srcSystem=1, srcComponent=1)
    return msg


def _value(name: str, value: float) -> Any:
    msg = codec.param_value_message(name, value, param_type=codec.MAV_PARAM_TYPE_REAL32,
                                    count=3, index=0)
    msg._header = m2.MAVLink_header(22, srcSystem=1, srcComponent=1)
    return msg


def _requests(out: list[Any]) -> list[str]:
    return sorted(codec.decode_param_value(_value(m.param_id, 0))[0]
                  for m in out if m.get_type() == "PARAM_REQUEST_READ")


def test_link_reads_parameters_retries_and_gives_up_at_the_deadline() -> None:
    names = ("TURN_RADIUS", "WP_SPEED", "ATC_DECEL_MAX")
    logic = LinkLogic(LinkParams(connection="tcp:127.0.0.1:5760", param_names=names,
                                 retry_s=1.0, param_timeout_s=2.5), 0.0)
    logic.on_connected(0.0, first=True)
    assert _requests(logic.poll(0.0)) == []  # nobody to ask before the vehicle is heard
    logic.on_message(_hb(), 0.1)
    assert _requests(logic.poll(0.1)) == sorted(names)
    assert _requests(logic.poll(0.5)) == []  # not before retry_s
    logic.on_message(_value("TURN_RADIUS", 0.9), 0.6)
    logic.on_message(_value("SOMETHING_ELSE", 1.0), 0.6)  # not asked: ignored
    assert _requests(logic.poll(1.1)) == ["ATC_DECEL_MAX", "WP_SPEED"]  # only the pending ones
    logic.on_message(_value("WP_SPEED", 5.0), 1.2)
    assert not logic.params_done
    logic.on_message(_hb(), 2.0)  # the vehicle is still there
    logic.poll(2.6)  # 2.5 s after the first request
    assert logic.params_done and logic.param_pending == {"ATC_DECEL_MAX"}
    assert logic.param_values == {"TURN_RADIUS": 0.9, "WP_SPEED": 5.0}
    logic.on_message(_hb(), 3.0)
    assert _requests(logic.poll(3.5)) == []  # given up: no more requests
    log = [text for _, text in logic.log]
    assert any("parameters not answered in 2.5 s: ATC_DECEL_MAX" in t for t in log)
    assert [t for t, text in logic.log if text.startswith("heartbeat")] == [0.1]


def test_link_logs_every_stage_with_its_time() -> None:
    logic = LinkLogic(LinkParams(connection="tcp:127.0.0.1:5760", param_names=("WP_SPEED",)),
                      0.0)
    logic.on_connected(0.0, first=True)
    logic.on_message(_hb(), 0.2)
    logic.poll(0.2)
    logic.on_message(_value("WP_SPEED", 5.0), 0.3)
    stages = {text.split(" (")[0].split(":")[0]: t for t, text in logic.log}
    assert stages["connected"] == 0.0 and stages["heartbeat"] == 0.2
    assert stages["mode MANUAL"] == 0.2
    assert stages["parameters read"] == 0.3


# --- the navigator plans with them ---------------------------------------------------------------


def test_navigator_for_vehicle_never_raises_v_or_w() -> None:
    """Scenario v 1, w 2 on the SITL rover: w = min(2, 2.09, 5.88 / 1, 1 / 0.9) = 1.111."""
    lim = _derive(SITL)
    nav = convert.navigator_params_for(NavigatorParams(), lim)
    assert nav.v_max_m_s == 1.0  # WP_SPEED 5 does not raise the scenario's 1 m/s
    assert nav.w_max_rad_s == pytest.approx(1.0 / 0.9)
    assert (nav.vehicle_kind, nav.r_min_m, nav.decel_max_m_s2) == ("ackermann", 0.9, 0.8)
    assert (nav.accel_max_m_s2, nav.command_timeout_s) == (1.0, 0.5)
    slow = navigator_for_vehicle(NavigatorParams(v_max_m_s=2.0, w_max_rad_s=0.5), VehicleModel(
        kind="unicycle", r_min_m=0.0, v_max_m_s=1.5, w_max_rad_s=3.0,
        lateral_accel_max_m_s2=0.0, accel_max_m_s2=0.0, decel_max_m_s2=1.0,
        alpha_max_rad_s2=0.0, command_timeout_s=0.5))
    assert (slow.v_max_m_s, slow.w_max_rad_s, slow.vehicle_kind) == (1.5, 0.5, "unicycle")
    fast = msgspec.structs.replace(lim, v_max_m_s=3.0, w_max_rad_s=1.0)
    nav3 = convert.navigator_params_for(NavigatorParams(v_max_m_s=3.0, w_max_rad_s=2.0), fast)
    assert nav3.w_max_rad_s == pytest.approx(min(1.0, 0.6 * 9.80665 / 3.0, 3.0 / 0.9))
