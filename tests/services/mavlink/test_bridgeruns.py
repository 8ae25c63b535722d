"""The e2e tests' oracle for car-like vehicles: the setpoint relay and the curvature check
(tests/services/mavlink/bridgeruns.py), against hand-derived values and real bytes."""

from __future__ import annotations

import math

import pytest

from services.mavlink import codec
from tests.services.mavlink.bridgeruns import TURN_TOLERANCE_RAD_S, Setpoint, SetpointTap, TurnCheck
from tests.services.mavlink.helpers import RawClient, running_sim, wait_for


def _sp(vx: float, yaw_rate: float) -> Setpoint:
    return Setpoint(0.0, vx, yaw_rate)


def test_turn_check_against_hand_values() -> None:
    r = 0.9
    check = TurnCheck.of([
        _sp(0.0, 0.0),  # the zero stream: not a motion, not counted
        _sp(1.0, 1.0 / 0.9),  # at the bound: allowed
        _sp(-0.5, 0.5 / 0.9),  # reversing at the bound: allowed
        _sp(0.5, -0.6),  # 0.6 > 0.5 / 0.9 = 0.5556: over by 0.0444
        _sp(0.0, 0.1),  # turning in place: a car cannot
    ], r)
    assert (check.setpoints, check.moving, check.violations) == (5, 4, 2)
    assert check.max_excess_rad_s == pytest.approx(0.1)  # the in-place turn
    assert check.max_curvature_1_m == pytest.approx(1.2)  # 0.6 / 0.5
    within = TurnCheck.of([_sp(1.0, 1.0 / 0.9 + 0.5 * TURN_TOLERANCE_RAD_S)], r)
    assert within.violations == 0 and within.max_excess_rad_s == pytest.approx(
        0.5 * TURN_TOLERANCE_RAD_S)


def test_an_attitude_target_cannot_pass_the_check() -> None:
    """SET_ATTITUDE_TARGET carries thrust, not speed: the check cannot vouch for it."""
    check = TurnCheck.of([Setpoint(0.0, math.nan, 0.3)], 0.9)
    assert check.violations == 1 and check.max_excess_rad_s == math.inf


def test_the_tap_relays_both_ways_and_records_what_the_vehicle_receives() -> None:
    with running_sim() as sim:
        tap = SetpointTap(sim.ports[0])
        try:
            client = RawClient(tap.port)
            try:
                # The vehicle's heartbeats come back through the relay.
                client.wait_msg(lambda m: m.get_type() == "HEARTBEAT", 5.0, "a heartbeat")
                for v, w in ((0.7, 0.4), (-0.2, -0.1)):
                    client.send(codec.velocity_yaw_rate_setpoint(
                        v, w, time_boot_ms=1, target_system=1, target_component=1))
                client.marker()  # the vehicle answered a command sent after them
                seen = wait_for(lambda: len(tap.seen()) == 2 and tap.seen(), 5.0,
                                "two setpoints at the tap")
            finally:
                client.close()
        finally:
            tap.close()
    # float32 on the wire, NED yaw rate = -w
    assert [(s.vx_m_s, s.yaw_rate_rad_s) for s in seen] == [
        (pytest.approx(0.7, abs=1e-7), pytest.approx(-0.4, abs=1e-7)),
        (pytest.approx(-0.2, abs=1e-7), pytest.approx(0.1, abs=1e-7))]
    assert tap.undecodable == 0
