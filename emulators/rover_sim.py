"""lcnav's own MAVLink rover simulator: ArduPilot Rover's GUIDED behaviour, served on TCP.

It reproduces what ``../shared/MAVLINK_ROVER.md`` (beside the checkout) records of ArduPilot
Rover 4.7 and its SITL ``rover`` model with rover.parm, so the bridge can be developed and
tested without SITL. By default it behaves like that SITL: car-like (Ackermann) with a 0.9 m
turning radius, WP_SPEED 5 m/s, speed slew 1 m/s^2 and ~0.8 m/s^2 of braking, 20-60 ms
actuator delay; only the EKF is quicker (2 s instead of ~40 s; ``--ekf-delay``).

- Like SITL it waits for its first client on the first port (SERIAL0) before it simulates
  anything (the EKF timeline counts from that connection), and only then listens on the
  extra ports.
- Parameters: PARAM_REQUEST_READ (by name or index) and PARAM_REQUEST_LIST answered with
  PARAM_VALUE, with ArduPilot's names and the values of the simulated vehicle (rover.parm's
  where it sets them: WP_SPEED 5, CRUISE_SPEED 5, ...; skid-steer: SERVO1/3_FUNCTION 73/74).

- HEARTBEAT (type 10 GROUND_ROVER, autopilot 3 ARDUPILOTMEGA, sysid 1, custom_mode = mode) at
  1 Hz; INITIALISING at boot, then MANUAL; DO_SET_MODE (176) and SET_MODE change mode; modes
  that need a position (GUIDED, AUTO, ...) are refused until the EKF is ready.
- Arming (400) refused with COMMAND_ACK FAILED (4) and STATUSTEXTs until the EKF is ready
  (``ekf_delay_s``; real SITL takes ~40 s, the default here is 2 s for tests), unless forced
  (param2 21196, which ArduPilot honours and lcnav never sends).
- EKF origin after ``origin_delay_s``; LOCAL_POSITION_NED (relative to it) and
  GLOBAL_POSITION_INT only exist once it does. EKF_STATUS_REPORT flags follow.
- Every stream at 1 Hz by default; REQUEST_DATA_STREAM sets stream groups;
  SET_MESSAGE_INTERVAL (511) accepted up to 40 Hz, DENIED (2) beyond; REQUEST_MESSAGE (512)
  for HOME_POSITION.
- SET_POSITION_TARGET_LOCAL_NED and SET_ATTITUDE_TARGET with ArduPilot's frame and type-mask
  rules and silent drops; the 3000 ms guided timeout ("target not received last 3secs,
  stopping"; the vehicle stays GUIDED and armed); NAV_SET_YAW_SPEED -> ACK 3;
  DO_CHANGE_SPEED -> ACK 4.
- Vehicle response: speed slew ATC_ACCEL_MAX, braking at ATC_DECEL_MAX (ATC_ACCEL_MAX when 0)
  times the braking efficiency SITL showed (~0.8), turn-rate limit / slew,
  lateral-acceleration limit, an actuator delay drawn in 20-60 ms (seeded, never reordering
  setpoints), an Ackermann model (cannot turn in place, tracks ~95 % of the asked
  rate) or a skid-steer one; kinematic integration at a fixed physics rate.
- Optional MAVLink 2 signing: then every unsigned message (except RADIO_STATUS, as ArduPilot)
  is rejected and counted.

Not modelled: the ~20 % speed overshoot of SITL's Ackermann model, sensor noise, the
LOCAL_POSITION_NED rate shortfall seen on SITL (~23 Hz for 25 asked), per-channel stream rates
(rates here are shared by all clients), and mission/AUTO behaviour.

Layout: :class:`RoverSim` is the whole vehicle and its rules, driven by explicit ``now``
arguments and returning message objects (no sockets, testable alone); :class:`RoverServer`
is the small socket loop around it; :func:`main` is the ``lcnav-rover-sim`` command.
"""

from __future__ import annotations

import argparse
import math
import random
import select
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from lcnav_core.errors import LcnavInputError
from services.mavlink import codec
from services.mavlink.codec import MavMessage

SYSID = 1
COMPID = 1
GUIDED = 15
MANUAL = 0
HOLD = 4
INITIALISING = 16
#: Rover modes that need a position estimate (Rover's ``requires_position()``).
MODES_NEEDING_POSITION = frozenset({5, 6, 8, 9, 10, 11, 12, 15})
#: 0x01 attitude | 0x80 const-pos mode: before the origin exists.
EKF_FLAGS_BOOT = 0x81
#: Relative position only, still in constant-position mode: origin set, GPS not used yet.
EKF_FLAGS_ORIGIN = 0x01 | 0x02 | 0x08 | 0x80
#: Attitude, velocities, relative + absolute horizontal position, vertical, predicted.
EKF_FLAGS_READY = 0x01 | 0x02 | 0x04 | 0x08 | 0x10 | 0x20 | 0x100 | 0x200
SEV_CRITICAL = 2
SEV_WARNING = 4
SEV_INFO = 6
#: ArduPilot SITL's default home (CMAC, Canberra), degrees.
DEFAULT_HOME_DEG = (-35.363261, 149.165230)
EARTH_RADIUS_M = 6378137.0

POS_IGNORE = 0x007
VEL_IGNORE = 0x038
ACC_IGNORE = 0x1C0
YAW_IGNORE = 0x400
YAW_RATE_IGNORE = 0x800

#: Telemetry the simulator can stream: message id -> (name, data-stream group).
STREAMS: dict[int, tuple[str, int]] = {
    codec.MSG_ID_ATTITUDE: ("ATTITUDE", 10),  # EXTRA1
    codec.MSG_ID_LOCAL_POSITION_NED: ("LOCAL_POSITION_NED", 6),  # POSITION
    codec.MSG_ID_GLOBAL_POSITION_INT: ("GLOBAL_POSITION_INT", 6),  # POSITION
    74: ("VFR_HUD", 11),  # EXTRA2
    codec.MSG_ID_EKF_STATUS_REPORT: ("EKF_STATUS_REPORT", 12),  # EXTRA3
}


@dataclass(frozen=True)
class RoverParams:
    """Simulated rover and autopilot parameters (ArduPilot names in brackets).

    Attributes:
        frame: "ackermann" (car steering, no turn in place) or "skid" (skid-steer).
        wp_speed_m_s: maximum guided speed [WP_SPEED; rover.parm sets 5], m/s.
        accel_max_m_s2: speed slew when speeding up [ATC_ACCEL_MAX], m/s^2.
        decel_max_m_s2: speed slew when slowing [ATC_DECEL_MAX; 0 = ATC_ACCEL_MAX], m/s^2.
        braking_efficiency: fraction of that slew the vehicle achieves when slowing (SITL
            braked at ~0.8 m/s^2 with ATC_DECEL_MAX 0 and ATC_ACCEL_MAX 1).
        turn_rate_max_rad_s: turn-rate limit [ATC_STR_RAT_MAX 120 deg/s], rad/s.
        turn_accel_max_rad_s2: turn-rate slew [ATC_STR_ACC_MAX 120 deg/s^2], rad/s^2.
        turn_max_g: lateral acceleration limit [ATC_TURN_MAX_G], in g (9.80665 m/s^2).
        min_turn_radius_m: Ackermann only: tightest turn, m (bounds |w| by |v|/R).
        ackermann_rate_tracking: Ackermann only: fraction of the asked turn rate achieved.
        actuator_delay_s: time from a setpoint's arrival to the actuators acting on it, s
            (the middle of the drawn range).
        actuator_jitter_s: the delay is drawn uniformly in delay +- this (SITL: 20-60 ms), s.
        seed: seed of the actuator-delay draws.
        silent_params: parameter names never answered (for tests of the bridge's defaults).
        physics_hz: fixed integration and scheduling rate [SCHED_LOOP_RATE], Hz.
        init_s: time spent in INITIALISING after boot, s.
        origin_delay_s: time after boot at which the EKF origin is set, s.
        ekf_delay_s: time after boot at which the EKF uses GPS and arming is allowed, s
            (SITL: ~40 s; keep it small in tests).
        guided_timeout_s: guided speed/turn-rate target timeout (3 s hard-coded in Rover 4.7).
        max_message_rate_hz: highest SET_MESSAGE_INTERVAL rate accepted (40 Hz at 50 Hz loop).
        home_deg: EKF origin / home (latitude, longitude), degrees.
    """

    frame: Literal["ackermann", "skid"] = "ackermann"
    wp_speed_m_s: float = 5.0
    accel_max_m_s2: float = 1.0
    decel_max_m_s2: float = 0.0
    braking_efficiency: float = 0.8
    turn_rate_max_rad_s: float = math.radians(120.0)
    turn_accel_max_rad_s2: float = math.radians(120.0)
    turn_max_g: float = 0.6
    min_turn_radius_m: float = 0.9
    ackermann_rate_tracking: float = 0.95
    actuator_delay_s: float = 0.04
    actuator_jitter_s: float = 0.02
    seed: int = 0
    silent_params: tuple[str, ...] = ()
    physics_hz: float = 50.0
    init_s: float = 0.2
    origin_delay_s: float = 1.0
    ekf_delay_s: float = 2.0
    guided_timeout_s: float = 3.0
    max_message_rate_hz: float = 40.0
    home_deg: tuple[float, float] = DEFAULT_HOME_DEG

    def __post_init__(self) -> None:
        if self.frame not in ("ackermann", "skid"):
            raise LcnavInputError(f"frame {self.frame!r}: use 'ackermann' or 'skid'")
        positive = (
            "wp_speed_m_s", "accel_max_m_s2", "turn_rate_max_rad_s", "turn_accel_max_rad_s2",
            "turn_max_g", "min_turn_radius_m", "physics_hz", "guided_timeout_s",
            "max_message_rate_hz",
        )  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise LcnavInputError(f"RoverParams.{name} = {value!r}: must be positive")
        for name in ("actuator_delay_s", "init_s", "origin_delay_s", "ekf_delay_s",
                     "decel_max_m_s2", "actuator_jitter_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise LcnavInputError(f"RoverParams.{name} = {value!r}: must be >= 0 s")
        if self.origin_delay_s > self.ekf_delay_s:
            raise LcnavInputError(
                f"origin_delay_s ({self.origin_delay_s}) > ekf_delay_s ({self.ekf_delay_s}): "
                "the EKF sets its origin before it is ready; lower origin_delay_s"
            )
        if not 0 < self.ackermann_rate_tracking <= 1:
            raise LcnavInputError("RoverParams.ackermann_rate_tracking must be in (0, 1]")
        if not 0 < self.braking_efficiency <= 1:
            raise LcnavInputError("RoverParams.braking_efficiency must be in (0, 1]")
        if self.actuator_jitter_s > self.actuator_delay_s:
            raise LcnavInputError(
                f"actuator_jitter_s ({self.actuator_jitter_s}) > actuator_delay_s "
                f"({self.actuator_delay_s}): a delay cannot be negative; lower the jitter")

    @property
    def dt_s(self) -> float:
        """Physics step, s."""
        return 1.0 / self.physics_hz

    @property
    def lateral_accel_max_m_s2(self) -> float:
        """Lateral acceleration limit, m/s^2."""
        return self.turn_max_g * 9.80665

    @property
    def braking_m_s2(self) -> float:
        """Deceleration achieved when slowing, m/s^2."""
        slew = self.decel_max_m_s2 if self.decel_max_m_s2 > 0 else self.accel_max_m_s2
        return slew * self.braking_efficiency

    def parameters(self) -> dict[str, tuple[float, int]]:
        """The parameters served over MAVLink: ArduPilot name -> (value, MAV_PARAM_TYPE), with
        the values this vehicle simulates (rover.parm's where it sets them)."""
        real, i8, i16 = codec.MAV_PARAM_TYPE_REAL32, codec.MAV_PARAM_TYPE_INT8, \
            codec.MAV_PARAM_TYPE_INT16
        skid = self.frame == "skid"
        return {
            "SYSID_THISMAV": (float(SYSID), i16),
            "FRAME_CLASS": (1.0, i8),  # rover
            "FRAME_TYPE": (0.0, i8),  # not an omni frame
            "SERVO1_FUNCTION": (73.0 if skid else 26.0, i16),  # throttle left / steering
            "SERVO3_FUNCTION": (74.0 if skid else 70.0, i16),  # throttle right / throttle
            "TURN_RADIUS": (self.min_turn_radius_m, real),
            "WP_SPEED": (self.wp_speed_m_s, real),
            "CRUISE_SPEED": (self.wp_speed_m_s, real),  # rover.parm: 5, as WP_SPEED
            "CRUISE_THROTTLE": (30.0, i8),
            "WP_RADIUS": (3.0, real),
            "ATC_STR_RAT_MAX": (math.degrees(self.turn_rate_max_rad_s), real),
            "ATC_STR_ACC_MAX": (math.degrees(self.turn_accel_max_rad_s2), real),
            "ATC_TURN_MAX_G": (self.turn_max_g, real),
            "ATC_ACCEL_MAX": (self.accel_max_m_s2, real),
            "ATC_DECEL_MAX": (self.decel_max_m_s2, real),
            "ATC_SPEED_P": (0.1, real),
            "ATC_STR_RAT_FF": (0.75, real),
            "SCHED_LOOP_RATE": (self.physics_hz, i16),
        }


# --- pure vehicle physics ------------------------------------------------------------------------


@dataclass(frozen=True)
class VehicleState:
    """Kinematic state in the local NED frame (origin = EKF origin).

    Attributes:
        north_m, east_m: position, m.
        yaw_rad: heading clockwise from north, rad, wrapped to (-pi, pi].
        speed_m_s: signed forward speed, m/s.
        yaw_rate_rad_s: yaw rate, clockwise positive (NED), rad/s.
    """

    north_m: float = 0.0
    east_m: float = 0.0
    yaw_rad: float = 0.0
    speed_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0


def _clamp(x: float, lim: float) -> float:
    return max(-lim, min(lim, x))


def turn_rate_limit(speed_m_s: float, params: RoverParams) -> float:
    """Largest achievable |yaw rate| (rad/s) at a forward speed, from the three limits."""
    lim = params.turn_rate_max_rad_s
    s = abs(speed_m_s)
    if s > 1e-9:
        lim = min(lim, params.lateral_accel_max_m_s2 / s)
    if params.frame == "ackermann":
        # Car steering: yaw rate = v / R, so no rotation without motion.
        lim = min(lim, s / params.min_turn_radius_m)
    return lim


def _slew_speed(speed: float, target: float, params: RoverParams) -> float:
    dt = params.dt_s
    slowing = speed != 0.0 and (target * speed < 0.0 or abs(target) < abs(speed))
    if not slowing:
        return speed + _clamp(target - speed, params.accel_max_m_s2 * dt)
    step = params.braking_m_s2 * dt
    floor = abs(target) if target * speed >= 0.0 else 0.0  # through zero: stop first
    return math.copysign(max(floor, abs(speed) - step), speed)


def step_vehicle(
    state: VehicleState, speed_d_m_s: float, yaw_rate_d_rad_s: float, params: RoverParams
) -> VehicleState:
    """Advance the vehicle by one physics step towards a desired speed and yaw rate (NED).

    Speed slews at ``accel_max`` when speeding up and at ``braking_m_s2`` when slowing (to
    zero first when the sign changes); the yaw-rate target is clipped by :func:`turn_rate_limit`
    (Ackermann also scaled by its tracking fraction), slewed at ``turn_accel_max``, and clipped
    again at the new speed (steering geometry binds instantly). Position integrates with the
    mid-step heading.
    """
    dt = params.dt_s
    speed = _slew_speed(state.speed_m_s, speed_d_m_s, params)
    gain = params.ackermann_rate_tracking if params.frame == "ackermann" else 1.0
    lim = turn_rate_limit(speed, params)
    target_rate = _clamp(yaw_rate_d_rad_s, lim) * gain
    rate = state.yaw_rate_rad_s + _clamp(
        target_rate - state.yaw_rate_rad_s, params.turn_accel_max_rad_s2 * dt
    )
    rate = _clamp(rate, lim)
    yaw_mid = state.yaw_rad + 0.5 * rate * dt
    mean_speed = 0.5 * (speed + state.speed_m_s)
    return VehicleState(
        north_m=state.north_m + mean_speed * math.cos(yaw_mid) * dt,
        east_m=state.east_m + mean_speed * math.sin(yaw_mid) * dt,
        yaw_rad=codec.wrap_pi(state.yaw_rad + rate * dt),
        speed_m_s=speed,
        yaw_rate_rad_s=rate,
    )


# --- guided targets ------------------------------------------------------------------------------


@dataclass(frozen=True)
class GuidedTarget:
    """What GUIDED is doing (Rover's guided sub-modes), all NED.

    kind: "stop"; "rate" (speed + turn rate); "heading" (speed + heading); "position".
    """

    kind: Literal["stop", "rate", "heading", "position"] = "stop"
    speed_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0
    heading_rad: float = 0.0
    north_m: float = 0.0
    east_m: float = 0.0


STOP = GuidedTarget()
#: Heading-hold gain, (rad/s) per rad of heading error.
HEADING_GAIN_1_S = 2.0
#: Position target reached within this distance, m.
POSITION_RADIUS_M = 0.5


def desired_speed_rate(
    target: GuidedTarget, state: VehicleState, params: RoverParams
) -> tuple[float, float]:
    """Desired (speed m/s, NED yaw rate rad/s) for a guided target at the current state."""
    if target.kind == "rate":
        return target.speed_m_s, target.yaw_rate_rad_s
    if target.kind == "heading":
        err = codec.wrap_pi(target.heading_rad - state.yaw_rad)
        return target.speed_m_s, HEADING_GAIN_1_S * err
    if target.kind == "position":
        dn, de = target.north_m - state.north_m, target.east_m - state.east_m
        dist = math.hypot(dn, de)
        if dist < POSITION_RADIUS_M:
            return 0.0, 0.0
        err = codec.wrap_pi(math.atan2(de, dn) - state.yaw_rad)
        speed = min(params.wp_speed_m_s, math.sqrt(2.0 * params.accel_max_m_s2 * dist))
        return speed * max(0.0, math.cos(err)), HEADING_GAIN_1_S * err
    return 0.0, 0.0


@dataclass(frozen=True)
class Decision:
    """Outcome of one guided message: a new target, or a drop with its reason (+ text)."""

    target: GuidedTarget | None
    drop_reason: str = ""
    statustext: str = ""


def decide_position_target(
    msg: MavMessage, state: VehicleState, *, guided: bool, has_origin: bool, params: RoverParams
) -> Decision:
    """ArduPilot Rover's handling of SET_POSITION_TARGET_LOCAL_NED (GCS_MAVLink_Rover.cpp)."""
    if not guided:
        return Decision(None, "not_guided")
    if not has_origin:
        return Decision(None, "no_origin")
    frame = int(msg.coordinate_frame)
    if frame not in (
        codec.MAV_FRAME_LOCAL_NED, codec.MAV_FRAME_LOCAL_OFFSET_NED,
        codec.MAV_FRAME_BODY_NED, codec.MAV_FRAME_BODY_OFFSET_NED,
    ):  # fmt: skip
        return Decision(None, "unsupported_frame")
    mask = int(msg.type_mask)
    pos_ignore = mask & POS_IGNORE == POS_IGNORE
    vel_ignore = mask & VEL_IGNORE == VEL_IGNORE
    acc_ignore = mask & ACC_IGNORE == ACC_IGNORE
    yaw_ignore = bool(mask & YAW_IGNORE)
    rate_ignore = bool(mask & YAW_RATE_IGNORE)
    if not acc_ignore:
        return Decision(
            None,
            "acc_not_ignored",
            "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask",
        )
    body = frame in (codec.MAV_FRAME_BODY_NED, codec.MAV_FRAME_BODY_OFFSET_NED)
    c, s = math.cos(state.yaw_rad), math.sin(state.yaw_rad)
    if not pos_ignore and vel_ignore and yaw_ignore and rate_ignore:
        x, y = float(msg.x), float(msg.y)
        if body:
            x, y = c * x - s * y, s * x + c * y
        if frame != codec.MAV_FRAME_LOCAL_NED:
            x, y = x + state.north_m, y + state.east_m
        return Decision(GuidedTarget("position", north_m=x, east_m=y))
    if pos_ignore and not vel_ignore:
        vx, vy = float(msg.vx), float(msg.vy)
        speed = min(math.hypot(vx, vy), params.wp_speed_m_s)
        if yaw_ignore and rate_ignore:
            # Heading follows the velocity vector (a body vx < 0 turns the rover round).
            vn, ve = (c * vx - s * vy, s * vx + c * vy) if body else (vx, vy)
            heading = math.atan2(ve, vn) if speed > 0 else state.yaw_rad
            return Decision(GuidedTarget("heading", speed_m_s=speed, heading_rad=heading))
        signed = -speed if vx < 0 else speed
        if yaw_ignore and not rate_ignore:
            return Decision(
                GuidedTarget("rate", speed_m_s=signed, yaw_rate_rad_s=float(msg.yaw_rate))
            )
        if not yaw_ignore and rate_ignore:
            return Decision(GuidedTarget("heading", speed_m_s=signed, heading_rad=float(msg.yaw)))
    # e.g. velocity + yaw + yaw rate all used: Rover does nothing and says nothing.
    return Decision(None, "unsupported_mask")


def decide_attitude_target(msg: MavMessage, *, guided: bool, params: RoverParams) -> Decision:
    """ArduPilot Rover's handling of SET_ATTITUDE_TARGET (thrust = fraction of WP_SPEED)."""
    if not guided:
        return Decision(None, "not_guided")
    mask = int(msg.type_mask)
    if mask & codec.ATTITUDE_TYPE_MASK_THROTTLE_IGNORE:
        return Decision(None, "throttle_ignored")
    speed = max(-1.0, min(1.0, float(msg.thrust))) * params.wp_speed_m_s
    if mask & codec.ATTITUDE_TYPE_MASK_YAW_RATE_IGNORE:
        w, x, y, z = (float(q) for q in msg.q)
        heading = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return Decision(GuidedTarget("heading", speed_m_s=speed, heading_rad=heading))
    return Decision(GuidedTarget("rate", speed_m_s=speed, yaw_rate_rad_s=float(msg.body_yaw_rate)))


# --- the simulated autopilot ---------------------------------------------------------------------


@dataclass
class Outbox:
    """Messages produced by one call: ``reply`` to the sender only, ``broadcast`` to all."""

    reply: list[MavMessage] = field(default_factory=list)
    broadcast: list[MavMessage] = field(default_factory=list)


class RoverSim:
    """The simulated Rover: modes, arming, EKF timeline, streams, guided rules and physics.

    Time is always passed in (``now`` in seconds on any monotonic clock; boot is ``t0``).
    Mutating, but deterministic in its inputs; no I/O.
    """

    def __init__(self, params: RoverParams, t0: float, *, booted: bool = True) -> None:
        self.params = params
        self.booted = booted
        self.t0 = t0
        self.t_physics = t0
        self.state = VehicleState()
        self.mode = INITIALISING
        self.armed = False
        self.target: GuidedTarget = STOP
        self.last_target_s: float | None = None
        #: Guided targets waiting out the actuator delay: (time they act, target).
        self._pending: deque[tuple[float, GuidedTarget]] = deque()
        self._acting: GuidedTarget = STOP
        self.drops: Counter[str] = Counter()
        self.accepted_setpoints = 0
        self.group_rate_hz: dict[int, float] = {g: 1.0 for _, g in STREAMS.values()}
        self.interval_override_hz: dict[int, float] = {}
        self._next_due: dict[int, float] = {}
        self._next_heartbeat = t0
        self._outbox = Outbox()
        self._text_id = 0
        self._rng = random.Random(params.seed)
        self._param_table = params.parameters()
        self._param_names = list(self._param_table)

    def boot(self, now: float) -> None:
        """Start the vehicle's clock (SITL starts simulating when its first client connects):
        the INITIALISING time, the EKF timeline and the physics all count from ``now``."""
        self.booted = True
        self.t0 = self.t_physics = self._next_heartbeat = now
        self._next_due.clear()

    # -- timeline ----------------------------------------------------------------------------------
    def has_origin(self, now: float) -> bool:
        return self.booted and now - self.t0 >= self.params.origin_delay_s

    def ekf_ready(self, now: float) -> bool:
        return self.booted and now - self.t0 >= self.params.ekf_delay_s

    def ekf_flags(self, now: float) -> int:
        if self.ekf_ready(now):
            return EKF_FLAGS_READY
        return EKF_FLAGS_ORIGIN if self.has_origin(now) else EKF_FLAGS_BOOT

    def time_boot_ms(self, now: float) -> int:
        return int((now - self.t0) * 1000.0) & 0xFFFFFFFF

    # -- actions that any source (a GCS message, the pilot's switch) can take -----------------
    def _text(self, severity: int, text: str) -> None:
        # MAVLink 2 STATUSTEXT carries 50 characters; longer texts go out in chunks sharing
        # a non-zero id, as ArduPilot does; the last chunk is shorter than 50 (or empty).
        raw = text.encode("ascii")
        if len(raw) <= 50:
            self._outbox.broadcast.append(mavlink2.MAVLink_statustext_message(severity, raw))
            return
        self._text_id = self._text_id % 65535 + 1
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")
        for seq, chunk in enumerate(chunks):
            self._outbox.broadcast.append(
                mavlink2.MAVLink_statustext_message(severity, chunk, self._text_id, seq)
            )

    def _set_target(self, now: float, target: GuidedTarget) -> None:
        self.target = target
        p = self.params
        delay = p.actuator_delay_s + self._rng.uniform(-p.actuator_jitter_s, p.actuator_jitter_s)
        # A later setpoint never acts before an earlier one (the actuators see them in order).
        acts = max(now + delay, self._pending[-1][0] if self._pending else -math.inf)
        self._pending.append((acts, target))

    def set_mode(self, mode: int, now: float) -> int:
        """Change mode as Rover does; returns a MAV_RESULT (0 accepted, 4 failed)."""
        if mode not in codec.ARDUPILOT_ROVER_MODES.values() or mode == INITIALISING:
            return 4
        if mode in MODES_NEEDING_POSITION and not self.ekf_ready(now):
            name = codec.ardupilot_mode_name(mode)
            self._text(SEV_CRITICAL, f"Mode change to {name} failed: requires position")
            return 4
        if mode != self.mode:
            self.mode = mode
            # Entering GUIDED starts in its Stop sub-mode; other modes stop guided targets.
            self.last_target_s = None
            self._set_target(now, STOP)
        return 0

    def arm(self, arm: bool, force: bool, now: float) -> int:
        """Arm/disarm as Rover does; returns a MAV_RESULT."""
        if not arm:
            if self.armed:
                self.armed = False
                self._text(SEV_INFO, "Throttle disarmed")
            return 0
        if self.armed:
            return 0
        if not force and not self.ekf_ready(now):
            if not self.has_origin(now):
                self._text(SEV_CRITICAL, "Arm: Gyros inconsistent")
            else:
                self._text(SEV_CRITICAL, "Arm: AHRS: not using configured AHRS type")
            return 4
        self.armed = True
        self._text(SEV_INFO, "Throttle armed")
        return 0

    # -- incoming ----------------------------------------------------------------------------------
    def handle(self, msg: MavMessage, now: float) -> Outbox:
        """Process one decoded message; returns what to send (ACKs to the sender)."""
        self.advance(now)
        out = Outbox()
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._apply(
                decide_position_target(
                    msg,
                    self.state,
                    guided=self.mode == GUIDED,
                    has_origin=self.has_origin(now),
                    params=self.params,
                ),
                now,
            )
        elif kind == "SET_ATTITUDE_TARGET":
            self._apply(
                decide_attitude_target(msg, guided=self.mode == GUIDED, params=self.params), now
            )
        elif kind == "COMMAND_LONG":
            result = self._command(msg, now, out)
            out.reply.append(mavlink2.MAVLink_command_ack_message(int(msg.command), result))
        elif kind == "SET_MODE":
            result = (
                self.set_mode(int(msg.custom_mode), now)
                if int(msg.base_mode) & codec.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                else 4
            )
            out.reply.append(mavlink2.MAVLink_command_ack_message(11, result))
        elif kind == "PARAM_REQUEST_READ":
            self._param_read(msg, out)
        elif kind == "PARAM_REQUEST_LIST":
            for index in range(len(self._param_names)):
                self._param_value(index, out)
        elif kind == "REQUEST_DATA_STREAM":
            rate = float(msg.req_message_rate) if msg.start_stop else 0.0
            rate = min(rate, self.params.physics_hz)
            sid = int(msg.req_stream_id)
            for group in self.group_rate_hz:
                if sid in (0, group):
                    self.group_rate_hz[group] = rate
        out.broadcast.extend(self._take_broadcast().broadcast)
        return out

    def _param_read(self, msg: MavMessage, out: Outbox) -> None:
        index = int(msg.param_index)
        if index < 0:  # by name
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            name = name.split("\x00", 1)[0]
            if name not in self._param_table:
                return  # an unknown name gets no answer, as on ArduPilot
            index = self._param_names.index(name)
        if index < len(self._param_names):
            self._param_value(index, out)

    def _param_value(self, index: int, out: Outbox) -> None:
        name = self._param_names[index]
        if name in self.params.silent_params:
            return
        value, ptype = self._param_table[name]
        out.reply.append(codec.param_value_message(
            name, value, param_type=ptype, count=len(self._param_names), index=index))

    def _apply(self, decision: Decision, now: float) -> None:
        if decision.statustext:
            self._text(SEV_WARNING, decision.statustext)
        if decision.target is None:
            self.drops[decision.drop_reason] += 1
            return
        self.accepted_setpoints += 1
        self.last_target_s = now
        self._set_target(now, decision.target)

    def _command(self, msg: MavMessage, now: float, out: Outbox) -> int:
        cmd = int(msg.command)
        if cmd == codec.MAV_CMD_DO_SET_MODE:
            if not int(msg.param1) & codec.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return 4
            return self.set_mode(int(msg.param2), now)
        if cmd == codec.MAV_CMD_COMPONENT_ARM_DISARM:
            return self.arm(msg.param1 == 1.0, int(msg.param2) == codec.FORCE_ARM_MAGIC, now)
        if cmd == codec.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(int(msg.param1), float(msg.param2))
        if cmd == codec.MAV_CMD_REQUEST_MESSAGE:
            mid = int(msg.param1)
            if mid == codec.MSG_ID_HOME_POSITION:
                if not self.has_origin(now):
                    return 4
                out.reply.append(self._home_position())
                return 0
            if mid in STREAMS:
                one = self._telemetry(mid, now)
                if one is None:
                    return 4
                out.reply.append(one)
                return 0
            return 2
        if cmd == codec.MAV_CMD_NAV_SET_YAW_SPEED:
            return 3  # compiled out of Rover 4.7
        if cmd == codec.MAV_CMD_DO_CHANGE_SPEED:
            return 4  # fails in the guided sub-modes lcnav uses (and in MANUAL/HOLD)
        return 3

    def _set_interval(self, mid: int, interval_us: float) -> int:
        if mid not in STREAMS:
            return 2  # this simulator cannot stream that message
        if interval_us < 0:
            self.interval_override_hz[mid] = 0.0
            return 0
        if interval_us == 0:
            self.interval_override_hz.pop(mid, None)  # back to the stream-group default
            return 0
        rate = 1e6 / interval_us
        if rate > self.params.max_message_rate_hz + 1e-6:
            return 2
        self.interval_override_hz[mid] = rate
        self._next_due.pop(mid, None)
        return 0

    # -- time passing ------------------------------------------------------------------------------
    def advance(self, now: float) -> None:
        """Run the fixed-rate physics up to ``now`` (whole steps only) and the guided timeout."""
        p = self.params
        if self.mode == INITIALISING and now - self.t0 >= p.init_s:
            self.mode = MANUAL
        if (
            self.mode == GUIDED
            and self.last_target_s is not None
            and self.target.kind in ("rate", "heading")
            and now - self.last_target_s > p.guided_timeout_s
        ):
            secs = round(p.guided_timeout_s)
            self._text(SEV_WARNING, f"target not received last {secs}secs, stopping")
            self.last_target_s = None
            self._set_target(now, STOP)
        while self.t_physics + p.dt_s <= now:
            self.t_physics += p.dt_s
            while self._pending and self._pending[0][0] <= self.t_physics:
                self._acting = self._pending.popleft()[1]
            if self.armed and self.mode == GUIDED:
                speed_d, rate_d = desired_speed_rate(self._acting, self.state, p)
            else:
                speed_d, rate_d = 0.0, 0.0  # MANUAL without RC input, HOLD, or disarmed
            self.state = step_vehicle(self.state, speed_d, rate_d, p)

    def _rate_hz(self, mid: int) -> float:
        if mid in self.interval_override_hz:
            return self.interval_override_hz[mid]
        return self.group_rate_hz[STREAMS[mid][1]]

    def due(self, now: float) -> list[MavMessage]:
        """Advance to ``now`` and return the telemetry due (at most one of each per call)."""
        self.advance(now)
        out = self._take_broadcast().broadcast
        if now >= self._next_heartbeat:
            out.append(self._heartbeat(now))
            self._next_heartbeat += 1.0
            if now > self._next_heartbeat:
                self._next_heartbeat = now + 1.0
        for mid in STREAMS:
            rate = self._rate_hz(mid)
            if rate <= 0:
                continue
            period = 1.0 / rate
            nxt = self._next_due.get(mid, now)
            if now + 1e-9 >= nxt:
                # Keep the schedule (no drift) unless we fell more than a period behind.
                self._next_due[mid] = nxt + period if now - nxt < period else now + period
                msg = self._telemetry(mid, now)
                if msg is not None:
                    out.append(msg)
        return out

    def _take_broadcast(self) -> Outbox:
        box, self._outbox = self._outbox, Outbox()
        return box

    # -- telemetry messages ----------------------------------------------------------------------
    def _heartbeat(self, now: float) -> MavMessage:
        base = codec.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= codec.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode == GUIDED:
            base |= 8  # MAV_MODE_FLAG_GUIDED_ENABLED
        status = 1 if self.mode == INITIALISING else (4 if self.armed else 3)
        return mavlink2.MAVLink_heartbeat_message(
            codec.MAV_TYPE_GROUND_ROVER, codec.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode,
            status, 3,
        )  # fmt: skip

    def _latlon_e7(self) -> tuple[int, int]:
        lat0, lon0 = self.params.home_deg
        lat = lat0 + math.degrees(self.state.north_m / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(
            self.state.east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0)))
        )
        return round(lat * 1e7), round(lon * 1e7)

    def _home_position(self) -> MavMessage:
        lat0, lon0 = self.params.home_deg
        return mavlink2.MAVLink_home_position_message(
            round(lat0 * 1e7), round(lon0 * 1e7), 584000, 0.0, 0.0, 0.0,
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
        )  # fmt: skip

    def _telemetry(self, mid: int, now: float) -> MavMessage | None:
        s, tb = self.state, self.time_boot_ms(now)
        vn, ve = s.speed_m_s * math.cos(s.yaw_rad), s.speed_m_s * math.sin(s.yaw_rad)
        if mid == codec.MSG_ID_ATTITUDE:
            return mavlink2.MAVLink_attitude_message(tb, 0.0, 0.0, s.yaw_rad, 0.0, 0.0,
                                                     s.yaw_rate_rad_s)  # fmt: skip
        if mid == codec.MSG_ID_EKF_STATUS_REPORT:
            return mavlink2.MAVLink_ekf_status_report_message(
                self.ekf_flags(now), 0.01, 0.01, 0.01, 0.01, 0.0
            )
        if mid == 74:
            hdg = round(math.degrees(s.yaw_rad)) % 360
            return mavlink2.MAVLink_vfr_hud_message(0.0, abs(s.speed_m_s), hdg, 0, 0.0, 0.0)
        if not self.has_origin(now):
            return None  # no local or global position before the EKF origin exists
        if mid == codec.MSG_ID_LOCAL_POSITION_NED:
            return mavlink2.MAVLink_local_position_ned_message(
                tb, s.north_m, s.east_m, 0.0, vn, ve, 0.0
            )
        lat, lon = self._latlon_e7()
        hdg_cdeg = round(math.degrees(s.yaw_rad) * 100.0) % 36000
        return mavlink2.MAVLink_global_position_int_message(
            tb, lat, lon, 584000, 0, round(vn * 100), round(ve * 100), 0, hdg_cdeg
        )


# --- the socket loop -----------------------------------------------------------------------------


class _Channel:
    """One listening TCP port (a SITL SERIALn): at most one client at a time."""

    def __init__(self, host: str, port: int, signing_key: bytes | None, listen: bool) -> None:
        # Bound at once (the port is ours and known), listening maybe later: SITL opens its
        # extra ports only once SERIAL0 has a client, and refuses connections before.
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind((host, port))
        self.listener.setblocking(False)
        self.listening = False
        if listen:
            self.listen()
        self.port: int = self.listener.getsockname()[1]
        self.signing_key = signing_key
        self.client: socket.socket | None = None
        self.mav: Any = None
        self.sink = codec.ByteSink()

    def listen(self) -> None:
        if not self.listening:
            self.listener.listen(1)
            self.listening = True

    def accept(self, now_wall_s: float) -> None:
        sock, _ = self.listener.accept()
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(0.5)  # a client that stops reading is dropped, not waited on
        self.client = sock
        self.mav, _ = codec.new_mavlink(SYSID, COMPID, self.sink)
        if self.signing_key is not None:
            # ArduPilot accepts only RADIO_STATUS (109) unsigned once signing is on.
            codec.enable_signing(self.mav, self.signing_key, link_id=0,
                                 allow_unsigned=lambda _mav, msg_id: msg_id == 109,
                                 now_wall_s=now_wall_s)

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        self.client, self.mav = None, None

    def send(self, msgs: Sequence[MavMessage]) -> None:
        if self.client is None or not msgs:
            return
        data = codec.encode_all(self.mav, msgs)
        try:
            self.client.sendall(data)
        except OSError:
            self.close()


class RoverServer:
    """Serves a :class:`RoverSim` on TCP ports of ``host``, one client per port.

    Like SITL, nothing is simulated until the first client connects to the first port; then
    the vehicle boots (its EKF timeline starts) and the other ports start listening.

    ``run()`` blocks; ``start()`` runs it on a daemon thread (tests). The vehicle and counters
    are guarded by ``lock`` so a test can read them or act as the pilot (``pilot_set_mode``).
    Fault injection for tests: ``freeze`` (stop reading and sending, socket left open, like a
    hung autopilot) and ``drop_clients`` (close every connection).
    """

    def __init__(
        self,
        params: RoverParams,
        *,
        host: str = "127.0.0.1",
        ports: Sequence[int] = (5760,),
        signing_key: bytes | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.clock = clock
        self.sim = RoverSim(params, clock(), booted=False)
        self.channels = [_Channel(host, p, signing_key, listen=i == 0)
                         for i, p in enumerate(ports)]
        self.booted = threading.Event()
        self.lock = threading.Lock()
        self.frozen = False
        self.bad_packets = 0
        self.rejected_unsigned = 0
        self.received: Counter[str] = Counter()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def ports(self) -> list[int]:
        return [c.port for c in self.channels]

    def start(self) -> RoverServer:
        self._thread = threading.Thread(target=self.run, name="rover-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for ch in self.channels:
            ch.close()
            ch.listener.close()

    def pilot_set_mode(self, mode: int) -> int:
        """Change mode as an RC mode switch would (no MAVLink involved)."""
        with self.lock:
            return self.sim.set_mode(mode, self.clock())

    def drop_clients(self) -> None:
        with self.lock:
            for ch in self.channels:
                ch.close()

    def run(self) -> None:
        dt = self.sim.params.dt_s
        next_tick = self.clock()
        while not self._stop.is_set():
            socks: list[socket.socket] = []
            if not self.frozen:  # a frozen autopilot reads nothing (and must not spin on it)
                for ch in self.channels:
                    if ch.client is not None:
                        socks.append(ch.client)
                    elif ch.listening:
                        socks.append(ch.listener)
            # Before the first client there is nothing to simulate: just wait for it.
            timeout = max(0.0, next_tick - self.clock()) if self.sim.booted else dt
            readable, _, _ = select.select(socks, [], [], min(timeout, dt))
            with self.lock:
                if not self.frozen:
                    for ch in self.channels:
                        self._service(ch, readable)
                now = self.clock()
                if not self.sim.booted:
                    next_tick = now
                elif now >= next_tick:
                    next_tick = next_tick + dt if now - next_tick < dt else now + dt
                    out = self.sim.due(now)
                    if not self.frozen:
                        for ch in self.channels:
                            ch.send(out)

    def _service(self, ch: _Channel, readable: list[socket.socket]) -> None:
        if ch.client is None:
            if ch.listening and ch.listener in readable:
                ch.accept(time.time())
                if not self.sim.booted:
                    self.sim.boot(self.clock())
                    for other in self.channels:
                        other.listen()
                    self.booted.set()
            return
        if ch.client not in readable:
            return
        try:
            data = ch.client.recv(65536)
        except OSError:
            data = b""
        if not data:
            ch.close()  # the client went; the port takes the next one
            return
        for msg in codec.decode_all(ch.mav, data):
            if msg.get_type() == "BAD_DATA":
                if codec.refused_by_signing(msg):
                    self.rejected_unsigned += 1
                else:
                    self.bad_packets += 1
                continue
            self.received[msg.get_type()] += 1
            box = self.sim.handle(msg, self.clock())
            # Texts raised while handling go out before the ACK, as on ArduPilot.
            for other in self.channels:
                other.send(box.broadcast)
            ch.send(box.reply)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="lcnav-rover-sim",
        description="MAVLink 2 rover simulator with ArduPilot Rover's GUIDED behaviour.",
    )
    ap.add_argument("--host", default="127.0.0.1", help="address to listen on")
    ap.add_argument("--port", type=int, default=5760, help="TCP port (SITL SERIAL0 is 5760)")
    ap.add_argument(
        "--extra-port",
        type=int,
        action="append",
        default=[],
        help="more TCP ports on the same vehicle (SITL also has 5762, 5763)",
    )
    ap.add_argument("--frame", choices=("ackermann", "skid"), default="ackermann")
    ap.add_argument(
        "--ekf-delay",
        type=float,
        default=2.0,
        help="s from the first client until the EKF is ready and arming allowed (default 2; "
        "real SITL: ~40 s)",
    )
    ap.add_argument(
        "--origin-delay",
        type=float,
        default=None,
        help="s until the EKF origin exists (default: half of --ekf-delay; SITL ~20)",
    )
    ap.add_argument("--wp-speed", type=float, default=5.0,
                    help="WP_SPEED, m/s (default 5, as SITL's rover.parm)")
    ap.add_argument("--turn-radius", type=float, default=0.9,
                    help="TURN_RADIUS, m: the Ackermann rover's tightest turn (default 0.9)")
    ap.add_argument("--braking-efficiency", type=float, default=0.8,
                    help="fraction of ATC_ACCEL_MAX achieved when braking (SITL: ~0.8)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the actuator-delay draws")
    ap.add_argument("--silent-param", action="append", default=[], metavar="NAME",
                    help="never answer this parameter (to test a companion's defaults)")
    ap.add_argument("--physics-hz", type=float, default=50.0)
    ap.add_argument(
        "--signing-key",
        metavar="FILE",
        default=None,
        help="MAVLink 2 signing key file: raw 32 bytes, 64 hex digits or a passphrase",
    )
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """``lcnav-rover-sim``: serve the simulated rover until interrupted."""
    args = build_parser().parse_args(argv)  # fmt: skip
    origin = args.origin_delay if args.origin_delay is not None else args.ekf_delay / 2.0
    params = RoverParams(
        frame=args.frame,
        wp_speed_m_s=args.wp_speed,
        min_turn_radius_m=args.turn_radius,
        braking_efficiency=args.braking_efficiency,
        seed=args.seed,
        silent_params=tuple(args.silent_param),
        ekf_delay_s=args.ekf_delay,
        origin_delay_s=origin,
        physics_hz=args.physics_hz,
    )
    key = codec.load_signing_key(args.signing_key) if args.signing_key else None
    server = RoverServer(
        params, host=args.host, ports=[args.port, *args.extra_port], signing_key=key
    )
    print(f"lcnav-rover-sim: {params.frame} rover on {args.host}:{server.ports}; waiting for "
          f"a client on {server.ports[0]} before simulating (EKF ready "
          f"{params.ekf_delay_s:g} s after it connects)", flush=True)
    try:
        server.run()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
