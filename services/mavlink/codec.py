"""Pure MAVLink codec for driving a ground rover: no sockets, no clocks, no threads.

What lives here:

- command ``(v_m_s, w_rad_s)`` (lcnav: forward speed, yaw rate counter-clockwise positive, ENU)
  -> SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_BODY_NED with type_mask 0x05C7
  (``vx = v``, ``yaw_rate = -w`` because NED yaw rate is clockwise positive), or the
  SET_ATTITUDE_TARGET alternative (type_mask 0x83, ``thrust = v / WP_SPEED``);
- telemetry -> ENU pose: LOCAL_POSITION_NED (x north, y east) + ATTITUDE (yaw clockwise from
  north) -> ``x_enu = y_ned``, ``y_enu = x_ned``, ``theta = wrap(pi/2 - yaw)``,
  ``w = -yawspeed``, signed forward speed = NED velocity projected on the heading;
- mode tables as data (ArduPilot Rover from ``mavutil.mode_mapping_rover``, PX4 main/sub modes);
- parameters: PARAM_REQUEST_READ / PARAM_REQUEST_LIST and PARAM_VALUE (ArduPilot sends a
  parameter's value cast to float; PX4 sends integer parameters byte for byte in the float);
- the two autopilot strategies behind one interface, :class:`ArduPilotRover` and
  :class:`PX4Rover`: which messages to request, how to read EKF readiness, how to change mode,
  arm, encode a setpoint, and which mode means "hold".

Encoding onto bytes uses pymavlink's generated MAVLink 2 object writing into an in-memory buffer
(the pattern of pymavlink ``examples/mavtest.py``), so tests can check the exact bytes.
The facts encoded here come from ``../shared/MAVLINK_ROVER.md`` (beside the checkout).
"""

from __future__ import annotations

import hashlib
import math
import os
import struct
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar, Literal

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from lcnav_core.errors import LcnavInputError

# pymavlink's generated classes are untyped; this alias says "a decoded/encodable message".
MavMessage = Any

# --- protocol constants (names as in the MAVLink XML, values checked in the tests) -------------
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9
#: Position (1|2|4), acceleration (64|128|256) and yaw (1024) ignored: velocity + yaw rate used.
TYPE_MASK_VELOCITY_YAW_RATE = 0x05C7
#: Velocity only (yaw and yaw rate ignored): ArduPilot steers along the velocity vector.
TYPE_MASK_VELOCITY_ONLY = 0x0DC7
#: Roll rate (1), pitch rate (2) and attitude (128) ignored: yaw rate + thrust used.
ATTITUDE_TYPE_MASK_YAW_RATE_THRUST = 0x83
ATTITUDE_TYPE_MASK_THROTTLE_IGNORE = 0x40
ATTITUDE_TYPE_MASK_YAW_RATE_IGNORE = 0x04

MAV_CMD_DO_SET_MODE = 176
MAV_CMD_NAV_SET_YAW_SPEED = 213
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
#: ArduPilot's magic param2 that skips the pre-arm checks; lcnav never sends it.
FORCE_ARM_MAGIC = 21196

MAV_TYPE_GROUND_ROVER = 10
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_AUTOPILOT_INVALID = 8

EKF_POS_HORIZ_ABS = 0x10
EKF_CONST_POS_MODE = 0x80

MSG_ID_ATTITUDE = 30
MSG_ID_LOCAL_POSITION_NED = 32
MSG_ID_GLOBAL_POSITION_INT = 33
MSG_ID_EKF_STATUS_REPORT = 193
MSG_ID_ESTIMATOR_STATUS = 230
MSG_ID_HOME_POSITION = 242

MAV_PARAM_TYPE_UINT8 = 1
MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_UINT16 = 3
MAV_PARAM_TYPE_INT16 = 4
MAV_PARAM_TYPE_UINT32 = 5
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
_INTEGER_PARAM_TYPES = {
    MAV_PARAM_TYPE_UINT8: "<B", MAV_PARAM_TYPE_INT8: "<b", MAV_PARAM_TYPE_UINT16: "<H",
    MAV_PARAM_TYPE_INT16: "<h", MAV_PARAM_TYPE_UINT32: "<I", MAV_PARAM_TYPE_INT32: "<i",
}  # fmt: skip
#: A parameter id is at most 16 characters (MAVLink char[16], no terminator when full).
PARAM_ID_MAX_CHARS = 16

MAV_RESULT_NAMES: Mapping[int, str] = MappingProxyType(
    {
        0: "ACCEPTED",
        1: "TEMPORARILY_REJECTED",
        2: "DENIED",
        3: "UNSUPPORTED",
        4: "FAILED",
        5: "IN_PROGRESS",
        6: "CANCELLED",
    }
)


class MavlinkModeError(LcnavInputError):
    """A flight mode name or number that the autopilot's mode table does not know."""


# --- in-memory encoding --------------------------------------------------------------------------


class ByteSink:
    """A write-only file for pymavlink's ``MAVLink`` object: collects the bytes it sends."""

    def __init__(self) -> None:
        self.data = bytearray()

    def write(self, buf: bytes | bytearray) -> int:
        self.data.extend(buf)
        return len(buf)

    def take(self) -> bytes:
        """Return everything written so far and empty the sink."""
        out = bytes(self.data)
        self.data.clear()
        return out


def new_mavlink(
    src_system: int, src_component: int, sink: ByteSink | None = None
) -> tuple[Any, ByteSink]:
    """A MAVLink 2 encoder/decoder that writes into ``sink`` (created if not given).

    ``robust_parsing`` is on so garbage bytes come back as ``BAD_DATA`` messages the caller
    counts, instead of exceptions that would abort a read loop.
    """
    sink = sink if sink is not None else ByteSink()
    mav = mavlink2.MAVLink(sink, srcSystem=src_system, srcComponent=src_component)
    mav.robust_parsing = True
    return mav, sink


def encode(mav: Any, msg: MavMessage) -> bytes:
    """Pack ``msg`` into MAVLink 2 bytes with ``mav``'s sequence number and signing state."""
    buf: bytes = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return bytes(buf)


def encode_all(mav: Any, msgs: Iterable[MavMessage]) -> bytes:
    """:func:`encode` each of ``msgs`` in order, as one write."""
    return b"".join(encode(mav, m) for m in msgs)


def decode_all(mav: Any, data: bytes) -> list[MavMessage]:
    """The messages in ``data`` (with ``mav``'s parser state: a message split across reads
    comes out whole from the read that completes it). Garbage and refused signatures come back
    as ``BAD_DATA`` messages (``robust_parsing``): :func:`refused_by_signing` tells which."""
    return list(mav.parse_buffer(data) or [])


def refused_by_signing(bad_data: MavMessage) -> bool:
    """Is this ``BAD_DATA`` a message refused by signing (unsigned, or badly signed) rather
    than bytes that are not MAVLink?"""
    return "signature" in str(getattr(bad_data, "reason", "")).lower()


# --- signing keys ---------------------------------------------------------------------------------


def signing_key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte MAVLink 2 secret key that MAVProxy's ``signing setup PASSPHRASE`` derives.

    MAVProxy (and ArduPilot's tools) use ``sha256(passphrase.encode("utf-8"))``.
    """
    if not passphrase:
        raise LcnavInputError("MAVLink signing passphrase is empty: give a non-empty passphrase")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def signing_key_from_bytes(content: bytes, where: str = "signing key") -> bytes:
    """Interpret a key file's content: exactly 32 bytes is a raw key; otherwise a passphrase.

    A file holding 64 hex digits (optionally followed by a newline) is the raw key in hex.
    Anything else is taken as a UTF-8 passphrase (trailing newline stripped) and hashed the
    MAVProxy way. A 32-character passphrase in a file is therefore read as a raw key: pass it
    as a passphrase explicitly instead.
    """
    if len(content) == 32:
        return content
    text = content.decode("utf-8", errors="strict").strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    if not text:
        raise LcnavInputError(
            f"{where}: empty; put a 32-byte raw key, 64 hex digits or a passphrase in it"
        )
    return signing_key_from_passphrase(text)


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """Read a signing key file (raw 32 bytes, 64 hex digits, or a passphrase)."""
    try:
        with open(path, "rb") as f:
            content = f.read()
    except OSError as e:
        where = f"signing key file {str(path)!r}"
        raise LcnavInputError(f"{where}: cannot read it ({e.strerror})") from e
    return signing_key_from_bytes(content, where=f"signing key file {str(path)!r}")


#: MAVLink 2 signing timestamps count 10 us since 2015-01-01 00:00 UTC (this Unix time).
SIGNING_EPOCH_UNIX_S = 1420070400


def enable_signing(
    mav: Any,
    key: bytes,
    *,
    link_id: int,
    allow_unsigned: Callable[[Any, int], bool],
    now_wall_s: float,
) -> None:
    """Sign what ``mav`` sends with ``key`` and refuse incoming unsigned messages unless
    ``allow_unsigned(mav, msg_id)``; the timestamp starts at the wall clock (it must never go
    back between a link's connections)."""
    sg = mav.signing
    sg.secret_key = key
    sg.sign_outgoing = True
    sg.link_id = link_id
    sg.allow_unsigned_callback = allow_unsigned
    sg.timestamp = int(max(0.0, now_wall_s - SIGNING_EPOCH_UNIX_S) * 1e5)


# --- commands -------------------------------------------------------------------------------------


def velocity_yaw_rate_setpoint(
    v_m_s: float,
    w_rad_s: float,
    *,
    time_boot_ms: int,
    target_system: int,
    target_component: int,
) -> MavMessage:
    """SET_POSITION_TARGET_LOCAL_NED asking for forward speed and turn rate.

    Args:
        v_m_s: forward speed along the body x axis, m/s (negative = reverse).
        w_rad_s: yaw rate, rad/s, counter-clockwise positive seen from above (lcnav/ENU).
        time_boot_ms: sender's milliseconds since its start (uint32, wraps).

    Frame MAV_FRAME_BODY_NED (8), type_mask 0x05C7: only ``vx`` and ``yaw_rate`` are read.
    NED yaw rate is clockwise positive, hence ``yaw_rate = -w_rad_s``.
    """
    _require_finite(v_m_s=v_m_s, w_rad_s=w_rad_s)
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        time_boot_ms & 0xFFFFFFFF,
        target_system,
        target_component,
        MAV_FRAME_BODY_NED,
        TYPE_MASK_VELOCITY_YAW_RATE,
        0.0, 0.0, 0.0,  # position (ignored)
        float(v_m_s), 0.0, 0.0,  # velocity, body frame
        0.0, 0.0, 0.0,  # acceleration (ignored)
        0.0,  # yaw (ignored)
        -float(w_rad_s),
    )  # fmt: skip


def attitude_thrust_setpoint(
    v_m_s: float,
    w_rad_s: float,
    *,
    wp_speed_m_s: float,
    time_boot_ms: int,
    target_system: int,
    target_component: int,
) -> MavMessage:
    """SET_ATTITUDE_TARGET alternative: ``thrust = v / WP_SPEED`` (clamped to -1..1).

    ArduPilot Rover turns thrust into speed as ``thrust * WP_SPEED``, so ``wp_speed_m_s`` must
    equal the vehicle's WP_SPEED parameter (m/s) for the speed to come out right.
    ``body_yaw_rate = -w_rad_s`` (NED, clockwise positive). type_mask 0x83: yaw rate + thrust.
    """
    _require_finite(v_m_s=v_m_s, w_rad_s=w_rad_s)
    if not (wp_speed_m_s > 0 and math.isfinite(wp_speed_m_s)):
        raise LcnavInputError(
            f"wp_speed_m_s = {wp_speed_m_s!r}: must be the vehicle's WP_SPEED, a positive m/s"
        )
    thrust = max(-1.0, min(1.0, v_m_s / wp_speed_m_s))
    return mavlink2.MAVLink_set_attitude_target_message(
        time_boot_ms & 0xFFFFFFFF,
        target_system,
        target_component,
        ATTITUDE_TYPE_MASK_YAW_RATE_THRUST,
        [1.0, 0.0, 0.0, 0.0],  # identity quaternion (ignored)
        0.0,
        0.0,
        -float(w_rad_s),
        thrust,
    )


def command_long(
    command: int,
    *params: float,
    target_system: int,
    target_component: int,
) -> MavMessage:
    """COMMAND_LONG with up to seven params (missing ones are 0), confirmation 0."""
    if len(params) > 7:
        raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    return mavlink2.MAVLink_command_long_message(target_system, target_component, command, 0, *p)


def message_interval_command(
    message_id: int, rate_hz: float, *, target_system: int, target_component: int
) -> MavMessage:
    """MAV_CMD_SET_MESSAGE_INTERVAL (511): param1 message id, param2 interval in microseconds."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise LcnavInputError(f"telemetry rate {rate_hz!r} Hz: must be a positive number")
    return command_long(
        MAV_CMD_SET_MESSAGE_INTERVAL,
        message_id,
        1e6 / rate_hz,
        target_system=target_system,
        target_component=target_component,
    )


def heartbeat(type_: int = MAV_TYPE_ONBOARD_CONTROLLER) -> MavMessage:
    """The companion's own HEARTBEAT (not an autopilot: autopilot = INVALID, state ACTIVE)."""
    return mavlink2.MAVLink_heartbeat_message(type_, MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)


# --- parameters -----------------------------------------------------------------------------------


def param_request_read(name: str, *, target_system: int, target_component: int) -> MavMessage:
    """PARAM_REQUEST_READ for one parameter by name (param_index -1: the name is used)."""
    raw = name.encode("ascii")
    if not 0 < len(raw) <= PARAM_ID_MAX_CHARS:
        raise LcnavInputError(
            f"parameter name {name!r}: must be 1-{PARAM_ID_MAX_CHARS} ASCII characters"
        )
    return mavlink2.MAVLink_param_request_read_message(target_system, target_component, raw, -1)


def param_request_list(*, target_system: int, target_component: int) -> MavMessage:
    """PARAM_REQUEST_LIST: the vehicle answers with every parameter as PARAM_VALUE."""
    return mavlink2.MAVLink_param_request_list_message(target_system, target_component)


def param_value_message(
    name: str, value: float, *, param_type: int, count: int, index: int, bytewise: bool = False
) -> MavMessage:
    """PARAM_VALUE as an autopilot sends it (``bytewise``: PX4's integer encoding)."""
    return mavlink2.MAVLink_param_value_message(
        name.encode("ascii"), encode_param_value(value, param_type, bytewise=bytewise),
        param_type, count, index,
    )  # fmt: skip


def encode_param_value(value: float, param_type: int, *, bytewise: bool = False) -> float:
    """The float a PARAM_VALUE carries for ``value``: a cast (ArduPilot), or for an integer
    type with ``bytewise`` its bytes reinterpreted as a float32 (PX4)."""
    fmt = _INTEGER_PARAM_TYPES.get(param_type)
    if not bytewise or fmt is None:
        return float(value)
    raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
    return float(struct.unpack("<f", raw)[0])


def decode_param_value(msg: MavMessage, *, bytewise: bool = False) -> tuple[str, float]:
    """``(name, value)`` of a PARAM_VALUE. ArduPilot casts every value to float32; PX4 puts
    integer parameters byte for byte in the float field (``bytewise``). A float32 value comes
    back with the 7 significant digits it holds (0.9, not 0.8999999761581421)."""
    raw_id = msg.param_id
    name = raw_id if isinstance(raw_id, str) else raw_id.decode("ascii", "replace")
    name = name.split("\x00", 1)[0]
    ptype = int(msg.param_type)
    fmt = _INTEGER_PARAM_TYPES.get(ptype)
    raw = float(msg.param_value)
    if fmt is not None and bytewise:
        size = struct.calcsize(fmt)
        value = float(struct.unpack(fmt, struct.pack("<f", raw)[:size])[0])
    elif fmt is not None:
        value = float(round(raw))
    else:
        value = float(f"{raw:.7g}") if math.isfinite(raw) else raw
    return name, value


# --- telemetry ------------------------------------------------------------------------------------


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi] (the lcnav convention, SPEC §0)."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


@dataclass(frozen=True)
class EnuPose:
    """Vehicle pose in the lcnav world frame (ENU, origin = the EKF origin).

    Attributes:
        x_m: east of the EKF origin, m.
        y_m: north of the EKF origin, m.
        theta_rad: heading counter-clockwise from east, rad, in (-pi, pi].
        v_m_s: signed forward speed (horizontal velocity projected on the heading), m/s.
        w_rad_s: yaw rate counter-clockwise positive, rad/s.
    """

    x_m: float
    y_m: float
    theta_rad: float
    v_m_s: float
    w_rad_s: float


def pose_from_ned(
    x_north_m: float,
    y_east_m: float,
    vx_north_m_s: float,
    vy_east_m_s: float,
    yaw_ned_rad: float,
    yawspeed_ned_rad_s: float,
) -> EnuPose:
    """Convert NED local position/velocity and NED yaw (clockwise from north) to an ENU pose."""
    forward = vx_north_m_s * math.cos(yaw_ned_rad) + vy_east_m_s * math.sin(yaw_ned_rad)
    return EnuPose(
        x_m=y_east_m,
        y_m=x_north_m,
        theta_rad=wrap_pi(math.pi / 2.0 - yaw_ned_rad),
        v_m_s=forward,
        w_rad_s=-yawspeed_ned_rad_s,
    )


def pose_from_messages(local_position_ned: MavMessage, attitude: MavMessage) -> EnuPose:
    """ENU pose from a LOCAL_POSITION_NED and an ATTITUDE message (fields in m, m/s, rad)."""
    return pose_from_ned(
        local_position_ned.x,
        local_position_ned.y,
        local_position_ned.vx,
        local_position_ned.vy,
        attitude.yaw,
        attitude.yawspeed,
    )


def ekf_flags_ready(flags: int) -> bool:
    """EKF (ArduPilot EKF_STATUS_REPORT / PX4 ESTIMATOR_STATUS) usable for driving.

    Needs an absolute horizontal position (0x10) and not the constant-position fallback (0x80),
    which the EKF is in before GPS is used.
    """
    return bool(flags & EKF_POS_HORIZ_ABS) and not flags & EKF_CONST_POS_MODE


class StatusTextAssembler:
    """Joins MAVLink 2 STATUSTEXT chunks (same non-zero ``id``; last chunk < 50 characters)."""

    def __init__(self) -> None:
        self._parts: dict[tuple[int, int], list[str]] = {}

    def feed(self, msg: MavMessage) -> str | None:
        """The complete text once it is complete, else None."""
        text = msg.text if isinstance(msg.text, str) else msg.text.decode("ascii", "replace")
        ident = int(getattr(msg, "id", 0))
        if ident == 0:
            return str(text)
        key = (msg.get_srcSystem(), ident)
        parts = self._parts.setdefault(key, [])
        parts.append(text)
        if len(text) < 50 or len(parts) >= 8:  # 8 chunks bounds a lost final chunk
            del self._parts[key]
            return "".join(parts)
        return None


# --- mode tables ----------------------------------------------------------------------------------

#: ArduPilot Rover: mode name -> custom_mode number (from pymavlink's table).
ARDUPILOT_ROVER_MODES: Mapping[str, int] = MappingProxyType(
    {name: num for num, name in mavutil.mode_mapping_rover.items()}
)


@dataclass(frozen=True)
class Px4Mode:
    """A PX4 mode as DO_SET_MODE takes it: base mode flags, main mode, sub mode."""

    base_mode: int
    main_mode: int
    sub_mode: int

    @property
    def custom_mode(self) -> int:
        """The HEARTBEAT ``custom_mode`` PX4 reports: main mode in bits 16-23, sub in 24-31."""
        return (self.main_mode << 16) | (self.sub_mode << 24)


#: PX4: mode name -> (base mode, main mode, sub mode), from pymavlink's ``px4_map``.
#: OFFBOARD is main mode 6; HOLD on a PX4 rover is AUTO (4) / LOITER (3).
PX4_MODES: Mapping[str, Px4Mode] = MappingProxyType(
    {name: Px4Mode(*triple) for name, triple in mavutil.px4_map.items()}
)


def ardupilot_mode_number(name: str) -> int:
    """ArduPilot Rover custom_mode number for a mode name (case-insensitive)."""
    key = name.strip().upper()
    if key not in ARDUPILOT_ROVER_MODES:
        known = ", ".join(sorted(ARDUPILOT_ROVER_MODES))
        raise MavlinkModeError(f"unknown ArduPilot Rover mode {name!r}; known modes: {known}")
    return ARDUPILOT_ROVER_MODES[key]


def ardupilot_mode_name(number: int) -> str:
    """ArduPilot Rover mode name for a HEARTBEAT custom_mode number."""
    if number not in mavutil.mode_mapping_rover:
        known = ", ".join(f"{n}={m}" for n, m in sorted(mavutil.mode_mapping_rover.items()))
        raise MavlinkModeError(
            f"unknown ArduPilot Rover mode number {number}; known numbers: {known}"
        )
    return str(mavutil.mode_mapping_rover[number])


def px4_mode(name: str) -> Px4Mode:
    """PX4 mode triple for a mode name (case-insensitive)."""
    key = name.strip().upper()
    if key not in PX4_MODES:
        raise MavlinkModeError(
            f"unknown PX4 mode {name!r}; known modes: {', '.join(sorted(PX4_MODES))}"
        )
    return PX4_MODES[key]


def px4_mode_name(custom_mode: int) -> str:
    """PX4 mode name for a HEARTBEAT custom_mode (main mode bits 16-23, sub mode 24-31)."""
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    for name, mode in PX4_MODES.items():
        # Non-AUTO main modes carry no meaningful sub mode.
        if mode.main_mode == main and (main != 4 or mode.sub_mode == sub):
            return name
    raise MavlinkModeError(
        f"unknown PX4 mode: custom_mode 0x{custom_mode:08x} (main {main}, sub {sub}) is not in "
        "pymavlink's PX4 table"
    )


# --- strategies -----------------------------------------------------------------------------------


class AutopilotStrategy(ABC):
    """What differs between autopilots when a companion drives a rover.

    Everything returns message objects (not bytes) so the link can sign and sequence them.
    """

    #: "ardupilot" or "px4", as in VehicleStatus.autopilot.
    name: ClassVar[Literal["ardupilot", "px4"]]
    #: Mode in which the companion's setpoints are obeyed.
    guided_mode: ClassVar[str]
    #: Mode the link falls back to when the command source is gone.
    hold_mode: ClassVar[str]
    #: PX4 OFFBOARD only engages if setpoints are already streaming when it is requested.
    stream_before_mode_switch: ClassVar[bool]
    #: PX4 sends integer parameters byte for byte in PARAM_VALUE's float; ArduPilot casts.
    param_bytewise: ClassVar[bool] = False

    #: The message whose ``flags`` say whether the estimator is ready (EKF_STATUS_REPORT bits).
    ekf_message: ClassVar[str]

    @abstractmethod
    def mode_of_custom(self, custom_mode: int) -> str:
        """A mode name from a HEARTBEAT's ``custom_mode`` (raises MavlinkModeError if unknown)."""

    @abstractmethod
    def set_mode_params(self, name: str) -> tuple[float, ...]:
        """DO_SET_MODE's params for a mode name (raises MavlinkModeError if unknown)."""

    def mode_name(self, heartbeat_msg: MavMessage) -> str:
        """The vehicle's mode name from its HEARTBEAT (raises MavlinkModeError if unknown)."""
        return self.mode_of_custom(int(heartbeat_msg.custom_mode))

    def set_mode_command(
        self, name: str, *, target_system: int, target_component: int
    ) -> MavMessage:
        """MAV_CMD_DO_SET_MODE (176) for a mode name (raises MavlinkModeError if unknown)."""
        return command_long(
            MAV_CMD_DO_SET_MODE,
            *self.set_mode_params(name),
            target_system=target_system,
            target_component=target_component,
        )

    #: The speed-and-turn-rate setpoint message (lcnav units: m/s, rad/s CCW): a body-frame
    #: velocity + yaw-rate target, which ArduPilot Rover and PX4 rovers both accept.
    setpoint = staticmethod(velocity_yaw_rate_setpoint)

    def ekf_ready(self, msg: MavMessage) -> bool | None:
        """Readiness from an estimator message, or None if ``msg`` is not one."""
        if msg.get_type() != self.ekf_message:
            return None
        return ekf_flags_ready(int(msg.flags))

    def interval_requests(
        self, rate_hz: float, *, target_system: int, target_component: int
    ) -> list[MavMessage]:
        """SET_MESSAGE_INTERVAL commands for the pose messages (ATTITUDE, LOCAL_POSITION_NED)."""
        if rate_hz < 20.0:
            raise LcnavInputError(
                f"telemetry rate {rate_hz} Hz is below the 20 Hz the navigator needs; "
                "ask for 20-40 Hz"
            )
        return [
            message_interval_command(
                mid, rate_hz, target_system=target_system, target_component=target_component
            )
            for mid in (MSG_ID_ATTITUDE, MSG_ID_LOCAL_POSITION_NED)
        ]

    def arm_command(
        self, arm: bool = True, *, target_system: int, target_component: int
    ) -> MavMessage:
        """MAV_CMD_COMPONENT_ARM_DISARM (400), param1 = 1 arm / 0 disarm; never forced."""
        return command_long(
            MAV_CMD_COMPONENT_ARM_DISARM,
            1.0 if arm else 0.0,
            0.0,  # param2 = 0: pre-arm checks apply (21196 would force)
            target_system=target_system,
            target_component=target_component,
        )

    @staticmethod
    def armed(heartbeat_msg: MavMessage) -> bool:
        """Armed flag of a HEARTBEAT's base_mode."""
        return bool(heartbeat_msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)


class ArduPilotRover(AutopilotStrategy):
    """ArduPilot Rover in GUIDED: speed + turn rate by SET_POSITION_TARGET_LOCAL_NED (0x05C7)."""

    name = "ardupilot"
    guided_mode = "GUIDED"
    hold_mode = "HOLD"
    stream_before_mode_switch = False
    ekf_message = "EKF_STATUS_REPORT"

    def mode_of_custom(self, custom_mode: int) -> str:
        return ardupilot_mode_name(custom_mode)

    def set_mode_params(self, name: str) -> tuple[float, ...]:
        return (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ardupilot_mode_number(name))


class PX4Rover(AutopilotStrategy):
    """PX4 rover in OFFBOARD: setpoints must stream (> 2 Hz) before and during the switch."""

    name = "px4"
    guided_mode = "OFFBOARD"
    hold_mode = "LOITER"  # PX4 rovers hold position in AUTO.LOITER ("Hold" in QGC)
    stream_before_mode_switch = True
    param_bytewise = True
    # PX4 has no EKF_STATUS_REPORT; ESTIMATOR_STATUS carries the same flag bits.
    ekf_message = "ESTIMATOR_STATUS"

    def mode_of_custom(self, custom_mode: int) -> str:
        return px4_mode_name(custom_mode)

    def set_mode_params(self, name: str) -> tuple[float, ...]:
        mode = px4_mode(name)
        return (mode.base_mode, mode.main_mode, mode.sub_mode)


def strategy_for(autopilot: str) -> AutopilotStrategy:
    """The strategy for ``"ardupilot"`` or ``"px4"``."""
    key = autopilot.strip().lower()
    if key == "ardupilot":
        return ArduPilotRover()
    if key == "px4":
        return PX4Rover()
    raise LcnavInputError(f"unknown autopilot {autopilot!r}: use 'ardupilot' or 'px4'")


def _require_finite(**values: float) -> None:
    for name, value in values.items():
        if not math.isfinite(value):
            raise LcnavInputError(f"{name} = {value!r}: a setpoint must be a finite number")
