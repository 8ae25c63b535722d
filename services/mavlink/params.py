"""The vehicle's own limits from its autopilot's parameters (pure: no sockets, no clocks).

The bridge reads the parameters below with PARAM_REQUEST_READ (services/mavlink/link.py) and
turns them into a ``vehicle_limits`` message with :func:`derive_limits`. A parameter that did
not answer in time takes the default stated here, and the message says so (``fallbacks``).

ArduPilot Rover (names and defaults from its parameter docs; rover.parm, SITL's defaults file,
changes only WP_SPEED and CRUISE_SPEED, to 5 m/s):

- kinematic: unicycle when ``SERVO1_FUNCTION`` or ``SERVO3_FUNCTION`` is 73/74 (throttle
  left/right: skid steering) or ``FRAME_TYPE`` is non-zero (omni frames); ackermann otherwise.
  (ArduPilot's FRAME_TYPE only names omni frames; skid steering is told by the outputs.)

| field | parameters |
|---|---|
| r_min_m | ``TURN_RADIUS`` (ackermann; 0.9 m) |
| v_max_m_s | ``WP_SPEED`` (``CRUISE_SPEED`` when it is 0) |
| w_max_rad_s | ``ATC_STR_RAT_MAX`` (deg/s) |
| lateral_accel_max_m_s2 | ``ATC_TURN_MAX_G`` x 9.80665 |
| accel_max_m_s2 | ``ATC_ACCEL_MAX`` (0: no limit) |
| decel_max_m_s2 | ``ATC_DECEL_MAX`` (``ATC_ACCEL_MAX`` when 0, Rover's rule) x braking factor |
| alpha_max_rad_s2 | ``ATC_STR_ACC_MAX`` (deg/s^2) |

PX4 rovers (1.16+, the ``RO_``/``RA_`` parameter groups): ``SYS_AUTOSTART`` 50xxx
(differential) and 52xxx (mecanum) are unicycles, anything else ackermann; ``r_min_m`` =
``RA_WHEEL_BASE / tan(RA_MAX_STR_ANG)``; ``RO_SPEED_LIM``, ``RO_YAW_RATE_LIM`` (deg/s),
``RO_ACCEL_LIM``, ``RO_DECEL_LIM`` (<= 0: not set). PX4 has no lateral-acceleration or
yaw-acceleration parameter here (0: no limit).

Braking factor: with ATC_DECEL_MAX 0 and ATC_ACCEL_MAX 1 m/s^2, ArduPilot's SITL rover braked
at ~0.8 m/s^2 (../shared/MAVLINK_ROVER.md): the speed controller does not achieve the slew
limit exactly. ``decel_max_m_s2`` is the parameter times the factor (default 0.8), so a
braking-distance margin built on it is not optimistic.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from lcnav_core.errors import LcnavInputError
from services.bus import messages as msgs

G_M_S2 = 9.80665
#: Skid steering on ArduPilot: SERVOn_FUNCTION 73 (throttle left) / 74 (throttle right).
SKID_SERVO_FUNCTIONS = frozenset({73, 74})
#: Braking assumed when the parameters give none (or say "no limit"), m/s^2, before the factor.
DEFAULT_DECEL_M_S2 = 1.0
#: See the module docstring: SITL braked at ~0.8 of its ATC_ACCEL_MAX.
DEFAULT_BRAKING_FACTOR = 0.8


@dataclass(frozen=True)
class ParamSpec:
    """One parameter the bridge reads: its name, the default it falls back to, and the unit."""

    name: str
    default: float
    unit: str


def ardupilot_params(wp_speed_default_m_s: float) -> tuple[ParamSpec, ...]:
    """ArduPilot Rover's parameters and defaults (WP_SPEED's default is lcnav's --wp-speed)."""
    return (
        ParamSpec("FRAME_TYPE", 0.0, ""),
        ParamSpec("SERVO1_FUNCTION", 26.0, ""),  # ground steering
        ParamSpec("SERVO3_FUNCTION", 70.0, ""),  # throttle
        ParamSpec("TURN_RADIUS", 0.9, "m"),
        ParamSpec("WP_SPEED", wp_speed_default_m_s, "m/s"),
        ParamSpec("CRUISE_SPEED", 2.0, "m/s"),
        ParamSpec("ATC_STR_RAT_MAX", 120.0, "deg/s"),
        ParamSpec("ATC_STR_ACC_MAX", 120.0, "deg/s/s"),
        ParamSpec("ATC_TURN_MAX_G", 0.6, "g"),
        ParamSpec("ATC_ACCEL_MAX", 1.0, "m/s/s"),
        ParamSpec("ATC_DECEL_MAX", 0.0, "m/s/s"),
    )


def px4_params(wp_speed_default_m_s: float) -> tuple[ParamSpec, ...]:
    """PX4 rover parameters and the defaults lcnav assumes when one does not answer
    (conservative values: a small car-like rover)."""
    return (
        ParamSpec("SYS_AUTOSTART", 51000.0, ""),  # generic Ackermann rover
        ParamSpec("RA_WHEEL_BASE", 0.5, "m"),
        ParamSpec("RA_MAX_STR_ANG", 30.0, "deg"),
        ParamSpec("RO_SPEED_LIM", wp_speed_default_m_s, "m/s"),
        ParamSpec("RO_YAW_RATE_LIM", 60.0, "deg/s"),
        ParamSpec("RO_ACCEL_LIM", 0.5, "m/s/s"),
        ParamSpec("RO_DECEL_LIM", 0.5, "m/s/s"),
    )


def params_for(autopilot: str, wp_speed_default_m_s: float) -> tuple[ParamSpec, ...]:
    """The parameters to read from ``autopilot`` ("ardupilot" or "px4")."""
    if not (math.isfinite(wp_speed_default_m_s) and wp_speed_default_m_s > 0):
        raise LcnavInputError(
            f"WP_SPEED default {wp_speed_default_m_s!r}: must be a positive speed in m/s"
        )
    if autopilot == "ardupilot":
        return ardupilot_params(wp_speed_default_m_s)
    if autopilot == "px4":
        return px4_params(wp_speed_default_m_s)
    raise LcnavInputError(f"unknown autopilot {autopilot!r}: use 'ardupilot' or 'px4'")


def derive_limits(
    autopilot: str,
    read: Mapping[str, float],
    *,
    wp_speed_default_m_s: float,
    command_timeout_s: float,
    braking_factor: float = DEFAULT_BRAKING_FACTOR,
    missing_reason: str = "not answered",
) -> msgs.VehicleLimits:
    """The vehicle_limits message (stamp 0) from the parameters ``read`` (name -> value).

    Every parameter of :func:`params_for` missing from ``read`` takes its default and is listed
    in ``fallbacks`` with ``missing_reason``; a value that means "no limit" where lcnav needs
    one (no braking limit, a non-positive speed) also falls back, with its own reason.
    """
    if not 0 < braking_factor <= 1:
        raise LcnavInputError(f"braking factor {braking_factor!r}: must be in (0, 1]")
    values, fallbacks = _values(params_for(autopilot, wp_speed_default_m_s), read,
                                missing_reason)
    derive = _ardupilot_limits if autopilot == "ardupilot" else _px4_limits
    kind, r_min, v_max, w_max, lateral, accel, decel, alpha = derive(
        values, fallbacks, wp_speed_default_m_s)
    return msgs.VehicleLimits(
        stamp_s=0.0, seq=0, autopilot=autopilot,  # type: ignore[arg-type]
        kinematic=kind,  # type: ignore[arg-type]
        r_min_m=r_min if kind == "ackermann" else 0.0,
        v_max_m_s=v_max, w_max_rad_s=w_max, lateral_accel_max_m_s2=lateral,
        accel_max_m_s2=accel, decel_max_m_s2=decel * braking_factor,
        alpha_max_rad_s2=alpha, command_timeout_s=command_timeout_s,
        braking_factor=braking_factor, params=values, fallbacks=fallbacks,
    )  # fmt: skip


def _values(specs: Sequence[ParamSpec], read: Mapping[str, float],
            missing_reason: str) -> tuple[dict[str, float], dict[str, str]]:
    """Every parameter's value as used (read, or its default) and why each default was."""
    values: dict[str, float] = {}
    fallbacks: dict[str, str] = {}
    for spec in specs:
        value = read.get(spec.name)
        if value is None or not math.isfinite(value):
            values[spec.name] = spec.default
            text = f"{missing_reason}: default {spec.default:g} {spec.unit}"
            fallbacks[spec.name] = text.rstrip()
        else:
            values[spec.name] = float(value)
    return values, fallbacks


def _positive(fallbacks: dict[str, str], name: str, value: float, default: float,
              unit: str) -> float:
    """``value`` if it is a usable (positive) limit, else ``default``, said in fallbacks."""
    if value > 0:
        return value
    fallbacks.setdefault(name, f"{value:g} is not a usable limit: default {default:g} {unit}")
    return default


_Limits = tuple[str, float, float, float, float, float, float, float]
"""kind, r_min (m), v_max (m/s), w_max (rad/s), lateral, accel, decel (m/s^2), alpha (rad/s^2)"""


def _ardupilot_limits(values: dict[str, float], fallbacks: dict[str, str],
                      wp_speed_default_m_s: float) -> _Limits:
    outputs = {int(values["SERVO1_FUNCTION"]), int(values["SERVO3_FUNCTION"])}
    skid = outputs & SKID_SERVO_FUNCTIONS
    kind = "unicycle" if skid or int(values["FRAME_TYPE"]) != 0 else "ackermann"
    r_min = _positive(fallbacks, "TURN_RADIUS", values["TURN_RADIUS"], 0.9, "m")
    speed = values["WP_SPEED"] if values["WP_SPEED"] > 0 else values["CRUISE_SPEED"]
    v_max = _positive(fallbacks, "WP_SPEED", speed, wp_speed_default_m_s, "m/s")
    w_max = math.radians(_positive(fallbacks, "ATC_STR_RAT_MAX", values["ATC_STR_RAT_MAX"],
                                   120.0, "deg/s"))
    lateral = max(0.0, values["ATC_TURN_MAX_G"]) * G_M_S2
    accel = max(0.0, values["ATC_ACCEL_MAX"])
    braking = values["ATC_DECEL_MAX"] if values["ATC_DECEL_MAX"] > 0 else accel
    decel = _positive(fallbacks, "ATC_DECEL_MAX", braking, DEFAULT_DECEL_M_S2, "m/s/s")
    alpha = math.radians(max(0.0, values["ATC_STR_ACC_MAX"]))
    return kind, r_min, v_max, w_max, lateral, accel, decel, alpha


def _px4_limits(values: dict[str, float], fallbacks: dict[str, str],
                wp_speed_default_m_s: float) -> _Limits:
    family = int(values["SYS_AUTOSTART"]) // 1000
    kind = "unicycle" if family in (50, 52) else "ackermann"
    base = _positive(fallbacks, "RA_WHEEL_BASE", values["RA_WHEEL_BASE"], 0.5, "m")
    angle = values["RA_MAX_STR_ANG"]
    if not 0 < angle < 90:
        fallbacks.setdefault("RA_MAX_STR_ANG", f"{angle:g} is not a steering angle: default 30 deg")
        angle = 30.0
    r_min = base / math.tan(math.radians(angle))
    v_max = _positive(fallbacks, "RO_SPEED_LIM", values["RO_SPEED_LIM"], wp_speed_default_m_s,
                      "m/s")
    w_max = math.radians(_positive(fallbacks, "RO_YAW_RATE_LIM", values["RO_YAW_RATE_LIM"],
                                   60.0, "deg/s"))
    accel = max(0.0, values["RO_ACCEL_LIM"])
    decel = _positive(fallbacks, "RO_DECEL_LIM", values["RO_DECEL_LIM"], 0.5, "m/s/s")
    return kind, r_min, v_max, w_max, 0.0, accel, decel, 0.0


def describe(limits: msgs.VehicleLimits) -> str:
    """One line for the log: the limits and what fell back."""
    text = (f"{limits.kinematic}, r_min {limits.r_min_m:.3g} m, v_max {limits.v_max_m_s:.3g} m/s, "
            f"w_max {limits.w_max_rad_s:.3g} rad/s, lateral {limits.lateral_accel_max_m_s2:.3g} "
            f"m/s^2, accel {limits.accel_max_m_s2:.3g} m/s^2, braking {limits.decel_max_m_s2:.3g}"
            f" m/s^2 (x{limits.braking_factor:g}), command timeout {limits.command_timeout_s:g} s")
    if limits.fallbacks:
        text += "; defaults used: " + "; ".join(f"{k} ({v})" for k, v in limits.fallbacks.items())
    return text
