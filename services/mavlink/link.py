"""The MAVLink link loop: the only code in lcnav's MAVLink adapter that blocks.

Two layers:

- :class:`LinkLogic` is the companion's whole behaviour as a state machine with time passed
  in: ``on_message(msg, now)``, ``set_command(v, w, stamp, now)``, ``poll(now) -> messages to
  send``. It waits for the vehicle, asks for telemetry rates, waits for the EKF, switches to
  GUIDED (OFFBOARD on PX4, streaming first), arms only when asked, reads the vehicle's
  parameters (PARAM_REQUEST_READ, retried, with a deadline), streams setpoints from a
  monotonic rate keeper, and runs the failsafes (stale command -> zero speed -> HOLD; someone
  else changed the mode -> stop commanding and never switch back unasked). Every stage and
  failsafe goes into ``log`` with its time, for the operator. No I/O, so tests drive it with
  a fake clock.
- :class:`VehicleLink` owns the transport (``tcp:HOST:PORT``, ``udpin:HOST:PORT``,
  ``udpout:HOST:PORT``, ``udp:`` = ``udpin:``, serial ``/dev/ttyUSB0,57600``), MAVLink 2
  parsing/encoding/signing and a thread running the loop: select on the socket until the next
  deadline, feed what arrived, send what is due; reconnect with backoff when the link is dead
  (nothing is queued while disconnected).

How the Zenoh shell (``services/mavlink_bridge.py``, ~100 lines, written separately) wires it::

    link = VehicleLink(LinkParams(connection=cfg.connection, autopilot=cfg.autopilot,
                                  signing_key=key))
    link.on_pose = lambda sample: pose_pub.put(Pose(... sample.pose.x_m ...).encode())
    with session, link:                       # VehicleLink.__enter__ starts the thread
        cmd_sub = subscribe("cmd_vel", lambda m: link.set_command(m.v_m_s, m.w_rad_s,
                                                                  m.stamp_s))
        if cfg.arm: link.arm()
        while running:                       # 1-5 Hz status loop
            st = link.status()
            status_pub.put(VehicleStatus(autopilot=st.autopilot, mode=st.mode, ...).encode())
            rate_keeper.wait()

Times: every ``now``/``stamp`` here is seconds on the link's monotonic clock (injectable);
the command's own ``stamp_s`` is kept for latency reporting only, staleness is judged from the
moment the link received the command, so a navigator on another clock cannot fool it.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import socket
import termios
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from lcnav_core.errors import LcnavInputError
from services.mavlink import codec
from services.mavlink.codec import AutopilotStrategy, EnuPose, MavMessage

#: MAVLink component id of an onboard companion computer.
MAV_COMP_ID_ONBOARD_COMPUTER = 191
#: Heartbeats from these vehicle types are other ground stations/companions, not the autopilot.
_NOT_AUTOPILOT_TYPES = frozenset({6, 18, 26, 27})  # GCS, ONBOARD_CONTROLLER, GIMBAL, ADSB


# --- parameters and outputs ------------------------------------------------------------------


@dataclass(frozen=True)
class LinkParams:
    """Link configuration.

    Attributes:
        connection: pymavlink/MAVProxy-style string: ``tcp:HOST:PORT``, ``udpin:HOST:PORT``,
            ``udpout:HOST:PORT``, ``udp:HOST:PORT`` (= udpin) or ``/dev/ttyXXX[,BAUD]``.
        autopilot: "ardupilot" or "px4".
        setpoint_rate_hz: setpoint stream rate, Hz (10-20 recommended; ArduPilot's guided
            timeout is 3 s, PX4 offboard needs > 2 Hz).
        telemetry_rate_hz: ATTITUDE and LOCAL_POSITION_NED rate asked for, Hz (20-40).
        heartbeat_period_s: companion HEARTBEAT period, s.
        command_timeout_s: command source silent longer than this -> zero-speed setpoints, s.
        hold_timeout_s: after that, zero setpoints for this long -> request HOLD, s.
        link_timeout_s: no vehicle HEARTBEAT for this long -> link dead, reconnect, s.
        pose_timeout_s: pose older than this makes the status invalid, s.
        retry_s: period for re-sending unanswered requests (intervals, mode, arm), s.
        arm_attempts: arm requests sent per ``arm()`` call before giving up.
        reconnect_backoff_s: first and largest reconnect wait, s (doubles in between).
        auto_guided: switch to GUIDED by itself once the EKF is ready.
        resume_after_hold: after the link's own failsafe HOLD, go back to GUIDED when fresh
            commands return (never after a mode change made by someone else).
        send_on_command: send a new command at once instead of at the next tick (lower latency,
            less even stream: the tick is re-phased after it).
        source_system, source_component: our MAVLink ids (255 like a GCS; 191 = companion).
        signing_key: 32-byte MAVLink 2 secret key, or None for no signing. With a key, our
            messages are signed and unsigned incoming messages are rejected and counted.
        signing_link_id: the link id put in our signatures (0-255).
        param_names: parameters to read once the vehicle is heard (PARAM_REQUEST_READ, asked
            again every ``retry_s`` until answered).
        param_timeout_s: after this long from the first request, the unanswered parameters
            are given up (their defaults apply: services/mavlink/params.py), s.
    """

    connection: str
    autopilot: Literal["ardupilot", "px4"] = "ardupilot"
    setpoint_rate_hz: float = 20.0
    telemetry_rate_hz: float = 25.0
    heartbeat_period_s: float = 1.0
    command_timeout_s: float = 0.5
    hold_timeout_s: float = 1.5
    link_timeout_s: float = 2.0
    pose_timeout_s: float = 0.5
    retry_s: float = 1.0
    arm_attempts: int = 5
    reconnect_backoff_s: tuple[float, float] = (0.2, 2.0)
    auto_guided: bool = True
    resume_after_hold: bool = True
    send_on_command: bool = False
    source_system: int = 255
    source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER
    signing_key: bytes | None = field(default=None, repr=False)
    signing_link_id: int = 1
    param_names: tuple[str, ...] = ()
    param_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        parse_connection(self.connection)  # fail early on a bad string
        codec.strategy_for(self.autopilot)
        if not 2.0 < self.setpoint_rate_hz <= 50.0:
            raise LcnavInputError(
                f"setpoint_rate_hz = {self.setpoint_rate_hz}: use 10-20 Hz (must be > 2, <= 50)"
            )
        if not 20.0 <= self.telemetry_rate_hz <= 40.0:
            raise LcnavInputError(
                f"telemetry_rate_hz = {self.telemetry_rate_hz}: ask for 20-40 Hz "
                "(ArduPilot denies more than 40 Hz at its default loop rate)"
            )
        for name in (
            "heartbeat_period_s", "command_timeout_s", "hold_timeout_s", "link_timeout_s",
            "pose_timeout_s", "retry_s", "param_timeout_s",
        ):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise LcnavInputError(f"LinkParams.{name} = {value!r}: must be positive seconds")
        lo, hi = self.reconnect_backoff_s
        if not 0 < lo <= hi:
            raise LcnavInputError("reconnect_backoff_s must be (first, max) with 0 < first <= max")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise LcnavInputError(
                f"signing_key is {len(self.signing_key)} bytes: a MAVLink 2 key is 32 bytes "
                "(use codec.signing_key_from_passphrase for a passphrase)"
            )
        if self.arm_attempts < 1:
            raise LcnavInputError("arm_attempts must be >= 1")

    @property
    def setpoint_period_s(self) -> float:
        return 1.0 / self.setpoint_rate_hz


@dataclass(frozen=True)
class PoseSample:
    """The latest ENU pose and when the link received the telemetry it came from.

    Attributes:
        pose: ENU pose (see :class:`codec.EnuPose`).
        stamp_s: link-clock time of the newer of the two messages, s.
        time_boot_ms: the autopilot's boot time of that message, ms.
    """

    pose: EnuPose
    stamp_s: float
    time_boot_ms: int


@dataclass(frozen=True)
class LinkStatus:
    """What the link knows; the first eight fields are ``messages.VehicleStatus``'s.

    Attributes:
        autopilot: "ardupilot" or "px4".
        mode: the vehicle's mode name ("" before its first HEARTBEAT).
        armed: vehicle armed (from its HEARTBEAT).
        ekf_ready: estimator reports absolute horizontal position, not const-pos mode.
        link_alive: a vehicle HEARTBEAT within ``link_timeout_s``.
        valid: link alive, EKF ready and a pose younger than ``pose_timeout_s``.
        statustext: the latest vehicle STATUSTEXT or link note (link notes start "lcnav:").
        commanding: setpoints from a fresh command are being streamed.
        overridden: someone else changed the mode; the link stopped and waits for ``engage()``.
        failsafe: "none", "zero" (command stale: streaming zero speed) or "hold" (HOLD asked).
        connected: the transport is open.
        reconnects: transports opened after the first.
        bad_packets: garbage or corrupt frames received (ignored).
        rejected_unsigned: incoming messages rejected for a missing or bad signature.
        setpoints_sent: setpoint messages sent.
        rate_lag_events: times the setpoint rate keeper fell a whole period behind.
    """

    autopilot: str
    mode: str
    armed: bool
    ekf_ready: bool
    link_alive: bool
    valid: bool
    statustext: str
    commanding: bool
    overridden: bool = False
    failsafe: Literal["none", "zero", "hold"] = "none"
    connected: bool = False
    reconnects: int = 0
    bad_packets: int = 0
    rejected_unsigned: int = 0
    setpoints_sent: int = 0
    rate_lag_events: int = 0


class RateKeeper:
    """Deadlines every ``period_s`` on a monotonic clock, without cumulative drift.

    The next deadline is the previous one plus the period (not "now plus the period"), so a
    late wake-up does not shift the whole stream; if more than a period was lost, the schedule
    restarts from now and the lag is counted instead of sending a burst.
    """

    def __init__(self, period_s: float, start_s: float) -> None:
        self.period_s = period_s
        self.next_s = start_s
        self.lag_events = 0

    def due(self, now: float) -> bool:
        """True (and advance the deadline) when ``now`` has reached the deadline."""
        if now < self.next_s:
            return False
        self.next_s += self.period_s
        if now - self.next_s >= 0.0:
            self.lag_events += 1
            self.next_s = now + self.period_s
        return True

    def rephase(self, now: float) -> None:
        """Make the next deadline one period after ``now`` (after an out-of-band send)."""
        self.next_s = now + self.period_s


# --- the state machine -------------------------------------------------------------------------


@dataclass
class _Command:
    v_m_s: float
    w_rad_s: float
    stamp_s: float
    rx_s: float


class LinkLogic:
    """The companion's behaviour towards one vehicle; time always passed in (seconds)."""

    def __init__(self, params: LinkParams, now: float) -> None:
        self.p = params
        self.strategy: AutopilotStrategy = codec.strategy_for(params.autopilot)
        self.t_start = now
        self.connected = False
        self.target: tuple[int, int] | None = None
        self.last_hb_s: float | None = None
        self.mode = ""
        self.armed = False
        self.ekf_ready = False
        self.overridden = False
        self.failsafe: Literal["none", "zero", "hold"] = "none"
        self.want_guided = params.auto_guided
        self.our_hold = False
        self.mode_request: tuple[str, float] | None = None
        self.arm_wanted: bool | None = None
        self.arm_tries = 0
        self.last_arm_s = -math.inf
        self.interval_pending: set[int] = set()
        self.last_interval_s = -math.inf
        self.command: _Command | None = None
        self.zero_since: float | None = None
        self.stream_since: float | None = None
        self.hb_keeper = RateKeeper(params.heartbeat_period_s, now)
        self.sp_keeper = RateKeeper(params.setpoint_period_s, now)
        self.setpoints_sent = 0
        self.bad_packets = 0
        self.rejected_unsigned = 0
        self.reconnects = 0
        self.statustext = ""
        self.texts: deque[str] = deque(maxlen=50)
        self._texts_in = codec.StatusTextAssembler()
        self.acks: deque[tuple[int, int]] = deque(maxlen=50)
        self._local: MavMessage | None = None
        self._local_s = 0.0
        self._att: MavMessage | None = None
        self._att_s = 0.0
        self.pose: PoseSample | None = None
        self._send_now = False
        #: (link-clock time, text) of every stage and failsafe, oldest first (bounded).
        self.log: deque[tuple[float, str]] = deque(maxlen=1000)
        self._now = now
        self.param_values: dict[str, float] = {}
        self.param_pending: set[str] = set(params.param_names)
        self.params_done = not params.param_names
        self.params_since: float | None = None
        self.last_param_s = -math.inf
        self._sent_first_setpoint = False
        self._sent_first_command = False
        self._had_command = False

    def stage(self, text: str) -> None:
        """Record a stage for the operator's log (not shown as the status text)."""
        self.log.append((self._now, text))

    # -- inputs --------------------------------------------------------------------------------
    def note(self, text: str) -> None:
        """Record a link event for the status (and the operator)."""
        self.statustext = f"lcnav: {text}"
        self.texts.append(self.statustext)
        self.log.append((self._now, text))

    def on_connected(self, now: float, first: bool) -> None:
        self._now = now
        self.connected = True
        self.stage("connected" if first else "connected again")
        if not first:
            self.reconnects += 1
        # A new connection may be a restarted autopilot: ask for the rates again.
        self.interval_pending = {codec.MSG_ID_ATTITUDE, codec.MSG_ID_LOCAL_POSITION_NED}
        self.last_interval_s = -math.inf
        self.hb_keeper.next_s = now

    def on_disconnected(self, now: float, why: str) -> None:
        self._now = now
        if self.connected:
            self.note(f"link lost ({why}); reconnecting")
        self.connected = False
        self.mode_request = None
        self.stream_since = None

    def set_command(self, v_m_s: float, w_rad_s: float, stamp_s: float, now: float) -> None:
        """Latest command from the navigator (m/s, rad/s CCW); non-finite values are refused."""
        if not (math.isfinite(v_m_s) and math.isfinite(w_rad_s)):
            raise LcnavInputError(
                f"command v={v_m_s!r} m/s, w={w_rad_s!r} rad/s: must be finite numbers"
            )
        self._now = now
        self.command = _Command(float(v_m_s), float(w_rad_s), float(stamp_s), now)
        if self.p.send_on_command:
            self._send_now = True

    def arm(self) -> None:
        self.arm_wanted, self.arm_tries, self.last_arm_s = True, 0, -math.inf

    def disarm(self) -> None:
        self.arm_wanted, self.arm_tries, self.last_arm_s = False, 0, -math.inf

    def engage(self) -> None:
        """Take control again after someone else changed the mode (an explicit request)."""
        self.overridden = False
        self.want_guided = True
        self.our_hold = False
        self.failsafe = "none"
        self.zero_since = None
        self.mode_request = None
        self.note(f"engage requested: switching to {self.strategy.guided_mode}")

    def on_bad_data(self, msg: MavMessage) -> None:
        if codec.refused_by_signing(msg):
            self.rejected_unsigned += 1
        else:
            self.bad_packets += 1

    def on_message(self, msg: MavMessage, now: float) -> None:
        self._now = now
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.on_bad_data(msg)
            return
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, now)
            return
        if self.target is not None and msg.get_srcSystem() != self.target[0]:
            return  # another vehicle on the same link
        if kind == "ATTITUDE":
            self._att, self._att_s = msg, now
            self._update_pose()
        elif kind == "LOCAL_POSITION_NED":
            self._local, self._local_s = msg, now
            self._update_pose()
        elif kind == "STATUSTEXT":
            text = self._texts_in.feed(msg)
            if text is not None:
                self.statustext = text
                self.texts.append(text)
                self.stage(f"vehicle says: {text}")
        elif kind == "COMMAND_ACK":
            self._on_ack(int(msg.command), int(msg.result))
        elif kind == "PARAM_VALUE":
            self._on_param(msg, now)
        else:
            ready = self.strategy.ekf_ready(msg)
            if ready is not None:
                if ready != self.ekf_ready:
                    self.stage(f"EKF {'ready' if ready else 'not ready'} (flags "
                               f"0x{int(msg.flags):x})")  # fmt: skip
                self.ekf_ready = ready

    def _on_param(self, msg: MavMessage, now: float) -> None:
        name, value = codec.decode_param_value(msg, bytewise=self.strategy.param_bytewise)
        if name not in self.param_pending:
            return  # a parameter we did not ask for (another GCS's list), or a repeat
        self.param_pending.discard(name)
        self.param_values[name] = value
        if not self.param_pending and not self.params_done:
            self.params_done = True
            took = now - (self.params_since if self.params_since is not None else now)
            self.stage(f"parameters read ({len(self.param_values)} in {took:.2f} s): "
                       + ", ".join(f"{k}={v:g}" for k, v in self.param_values.items()))

    def _read_params(self, now: float, out: list[MavMessage], ts: int, tc: int) -> None:
        if self.params_done:
            return
        if self.params_since is None:
            self.params_since = now
            self.stage(f"reading {len(self.param_pending)} parameters: "
                       + ", ".join(self.p.param_names))
        if now - self.params_since >= self.p.param_timeout_s:
            self.params_done = True
            self.note(f"parameters not answered in {self.p.param_timeout_s:g} s: "
                      f"{', '.join(sorted(self.param_pending))} (their defaults apply)")
            return
        if now - self.last_param_s >= self.p.retry_s:
            self.last_param_s = now
            out.extend(codec.param_request_read(name, target_system=ts, target_component=tc)
                       for name in sorted(self.param_pending))  # fmt: skip

    def _update_pose(self) -> None:
        if self._local is None or self._att is None:
            return
        newer = self._local if self._local_s >= self._att_s else self._att
        if self.pose is None:
            self.stage("first pose (LOCAL_POSITION_NED + ATTITUDE)")
        self.pose = PoseSample(
            codec.pose_from_messages(self._local, self._att),
            max(self._local_s, self._att_s),
            int(newer.time_boot_ms),
        )

    def _on_heartbeat(self, msg: MavMessage, now: float) -> None:
        if int(msg.type) in _NOT_AUTOPILOT_TYPES or int(msg.autopilot) == 8:
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.target is None:
            self.target = src
            self.stage(f"heartbeat: system {src[0]} component {src[1]}, type {int(msg.type)}, "
                       f"autopilot {int(msg.autopilot)}")
        elif src != self.target:
            return
        if self.last_hb_s is not None and now - self.last_hb_s > self.p.link_timeout_s:
            self.stage(f"heartbeat again after {now - self.last_hb_s:.1f} s")
        self.last_hb_s = now
        armed = self.strategy.armed(msg)
        if armed != self.armed:
            self.stage("armed" if armed else "disarmed")
        self.armed = armed
        try:
            mode = self.strategy.mode_name(msg)
        except codec.MavlinkModeError:
            mode = f"UNKNOWN({int(msg.custom_mode)})"
        prev, self.mode = self.mode, mode
        if mode != prev:
            self.stage(f"mode {mode}" if not prev else f"mode {prev} -> {mode}")
        if self.armed and self.arm_wanted:
            self.arm_wanted = None  # one-shot: never re-arm after someone else disarms
        if self.arm_wanted is False and not self.armed:
            self.arm_wanted = None
        requested = self.mode_request[0] if self.mode_request else None
        if requested == mode:
            self.mode_request = None
        if mode == prev or self.overridden:
            return
        ours = (self.strategy.guided_mode, self.strategy.hold_mode if self.our_hold else None)
        if prev in ours and mode != requested:
            self.overridden = True
            self.want_guided = False
            self.our_hold = False
            self.note(f"mode changed {prev} -> {mode} by someone else: stopped commanding")

    def _on_ack(self, command: int, result: int) -> None:
        self.acks.append((command, result))
        name = codec.MAV_RESULT_NAMES.get(result, str(result))
        if command == codec.MAV_CMD_SET_MESSAGE_INTERVAL:
            # The ACK does not say which message; the requests go out together, so an
            # ACCEPTED clears one pending id and a DENIED gives up on one (default rate).
            if self.interval_pending:
                mid = min(self.interval_pending)
                self.interval_pending.discard(mid)
                if result != 0:
                    self.note(f"telemetry rate for message {mid} {name}; using the default rate")
                else:
                    self.stage(f"telemetry rate for message {mid} accepted")
        elif command == codec.MAV_CMD_DO_SET_MODE and result != 0:
            self.note(f"mode change {name}")
        elif command == codec.MAV_CMD_COMPONENT_ARM_DISARM and result != 0:
            self.note(f"arm/disarm {name} (see the vehicle's STATUSTEXT)")

    # -- outputs -------------------------------------------------------------------------------
    def link_alive(self, now: float) -> bool:
        return (
            self.connected
            and self.last_hb_s is not None
            and now - self.last_hb_s <= self.p.link_timeout_s
        )

    def fresh(self, now: float) -> bool:
        return self.command is not None and now - self.command.rx_s <= self.p.command_timeout_s

    def _tb_ms(self, now: float) -> int:
        return int((now - self.t_start) * 1000.0) & 0xFFFFFFFF

    def _desired_mode(self, now: float) -> str | None:
        if self.overridden:
            return None
        if self.our_hold and self.p.resume_after_hold and self.fresh(now):
            self.our_hold, self.failsafe, self.want_guided = False, "none", True
            self.note("commands are back: resuming guided control")
        if self.our_hold:
            return self.strategy.hold_mode
        return self.strategy.guided_mode if self.want_guided else None

    def _streaming(self, now: float) -> bool:
        if self.overridden or self.our_hold or not self.want_guided:
            return False
        if self.mode == self.strategy.guided_mode:
            return True
        # PX4 refuses OFFBOARD unless setpoints already flow: stream before the switch.
        return self.strategy.stream_before_mode_switch and self.ekf_ready

    def poll(self, now: float) -> list[MavMessage]:
        """Everything due to be sent at ``now`` (possibly nothing)."""
        self._now = now
        out: list[MavMessage] = []
        if not self.connected:
            return out  # nothing queued while disconnected
        if self.hb_keeper.due(now):
            out.append(codec.heartbeat())
        if self.target is None or not self.link_alive(now):
            return out
        ts, tc = self.target
        self._read_params(now, out, ts, tc)
        if self.interval_pending and now - self.last_interval_s >= self.p.retry_s:
            if self.last_interval_s == -math.inf:
                self.stage(f"asking for telemetry at {self.p.telemetry_rate_hz:g} Hz "
                           "(ATTITUDE, LOCAL_POSITION_NED)")
            self.last_interval_s = now
            out.extend(
                m
                for m in self.strategy.interval_requests(
                    self.p.telemetry_rate_hz, target_system=ts, target_component=tc
                )
                if int(m.param1) in self.interval_pending
            )
        if not self.ekf_ready:
            return out
        self._arming(now, out, ts, tc)
        streaming = self._streaming(now)
        if streaming:
            out.extend(self._setpoint(now, ts, tc))
        else:
            self.stream_since = None
        desired = self._desired_mode(now)
        if (
            desired is not None
            and self.mode != desired
            and (self.mode_request is None or now - self.mode_request[1] >= self.p.retry_s)
        ):
            pre_stream_ok = (
                not self.strategy.stream_before_mode_switch
                or desired != self.strategy.guided_mode
                or (self.stream_since is not None and now - self.stream_since >= 0.5)
            )
            if pre_stream_ok:
                self.stage(f"asking for {desired}")
                self.mode_request = (desired, now)
                out.append(self.strategy.set_mode_command(desired, target_system=ts,
                                                          target_component=tc))  # fmt: skip
        return out

    def _arming(self, now: float, out: list[MavMessage], ts: int, tc: int) -> None:
        if self.arm_wanted is None or now - self.last_arm_s < self.p.retry_s:
            return
        if self.arm_wanted == self.armed:
            self.arm_wanted = None
            return
        if self.arm_tries >= self.p.arm_attempts:
            self.note(f"gave up {'arming' if self.arm_wanted else 'disarming'} after "
                      f"{self.arm_tries} attempts")  # fmt: skip
            self.arm_wanted = None
            return
        self.arm_tries += 1
        self.last_arm_s = now
        self.stage(f"asking to {'arm' if self.arm_wanted else 'disarm'} (attempt "
                   f"{self.arm_tries} of {self.p.arm_attempts})")
        out.append(self.strategy.arm_command(self.arm_wanted, target_system=ts,
                                             target_component=tc))  # fmt: skip

    def _setpoint(self, now: float, ts: int, tc: int) -> list[MavMessage]:
        if self.stream_since is None:
            self.stream_since = now
            self.sp_keeper.next_s = now
        if self._send_now:
            self._send_now = False
            self.sp_keeper.rephase(now)
        elif not self.sp_keeper.due(now):
            return []
        if not self._sent_first_setpoint:
            self._sent_first_setpoint = True
            self.stage(f"first setpoint sent ({self.p.setpoint_rate_hz:g} Hz stream)")
        if self.fresh(now):
            assert self.command is not None
            v, w = self.command.v_m_s, self.command.w_rad_s
            if not self._sent_first_command and (v != 0.0 or w != 0.0):
                self._sent_first_command = True
                self.stage(f"first setpoint from a command: v {v:.3f} m/s, w {w:.3f} rad/s")
            if self.failsafe != "none":
                self.note("commands are back" if self._had_command else "first command")
            self.failsafe, self.zero_since = "none", None
            self._had_command = True
        else:
            v, w = 0.0, 0.0
            if self.failsafe == "none":
                self.failsafe, self.zero_since = "zero", now
                self.note("command source silent: sending zero speed" if self._had_command
                          else "no command yet: sending zero speed")
            elif (
                self.failsafe == "zero"
                and self.zero_since is not None
                and now - self.zero_since >= self.p.hold_timeout_s
            ):
                self.failsafe, self.our_hold = "hold", True
                self.note(f"command source still silent: asking for {self.strategy.hold_mode}")
        self.setpoints_sent += 1
        return [
            self.strategy.setpoint(
                v, w, time_boot_ms=self._tb_ms(now), target_system=ts, target_component=tc
            )
        ]

    def next_wakeup(self, now: float) -> float:
        """Latest time the loop may sleep until (it also wakes on input)."""
        t = min(self.hb_keeper.next_s, self.sp_keeper.next_s if self.stream_since else math.inf)
        return min(t, now + 0.05)  # retries, timeouts and failsafes are checked at >= 20 Hz

    def status(self, now: float) -> LinkStatus:
        alive = self.link_alive(now)
        pose_ok = self.pose is not None and now - self.pose.stamp_s <= self.p.pose_timeout_s
        return LinkStatus(
            autopilot=self.strategy.name,
            mode=self.mode,
            armed=self.armed,
            ekf_ready=self.ekf_ready,
            link_alive=alive,
            valid=alive and self.ekf_ready and pose_ok,
            statustext=self.statustext,
            commanding=alive
            and self.stream_since is not None
            and self.mode == self.strategy.guided_mode
            and self.fresh(now),
            overridden=self.overridden,
            failsafe=self.failsafe,
            connected=self.connected,
            reconnects=self.reconnects,
            bad_packets=self.bad_packets,
            rejected_unsigned=self.rejected_unsigned,
            setpoints_sent=self.setpoints_sent,
            rate_lag_events=self.sp_keeper.lag_events,
        )


# --- transports --------------------------------------------------------------------------------


class LinkClosedError(Exception):
    """The transport was closed by the other end."""


@dataclass(frozen=True)
class ConnectionSpec:
    """A parsed connection string."""

    kind: Literal["tcp", "udpin", "udpout", "serial"]
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 57600


def parse_connection(text: str) -> ConnectionSpec:
    """Parse ``tcp:H:P``, ``udpin:H:P``, ``udp:H:P``, ``udpout:H:P`` or ``/dev/X[,BAUD]``."""
    s = text.strip()
    fix = "use tcp:HOST:PORT, udpin:HOST:PORT, udpout:HOST:PORT or /dev/ttyUSB0,57600"
    if s.startswith("/dev/") or s.startswith("COM"):
        dev, _, baud = s.partition(",")
        try:
            return ConnectionSpec("serial", device=dev, baud=int(baud) if baud else 57600)
        except ValueError:
            raise LcnavInputError(f"connection {text!r}: baud {baud!r} is not a number") from None
    scheme, _, rest = s.partition(":")
    host, _, port = rest.rpartition(":")
    kinds = {"tcp": "tcp", "udpin": "udpin", "udp": "udpin", "udpout": "udpout"}
    if scheme not in kinds or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise LcnavInputError(f"connection {text!r} not understood: {fix}")
    return ConnectionSpec(kinds[scheme], host=host, port=int(port))  # type: ignore[arg-type]


class Transport(Protocol):
    def fileno(self) -> int: ...
    def read(self) -> bytes: ...
    def write(self, data: bytes) -> None: ...
    def close(self) -> None: ...


class _TcpTransport:
    def __init__(self, spec: ConnectionSpec, timeout_s: float) -> None:
        self.sock = socket.create_connection((spec.host, spec.port), timeout=timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.settimeout(0.5)  # bounds a write to a peer that stopped reading

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self) -> bytes:
        try:
            data = self.sock.recv(65536)
        except (TimeoutError, BlockingIOError):
            return b""
        except OSError as e:
            raise LinkClosedError(str(e)) from e
        if not data:
            raise LinkClosedError("closed by the vehicle")
        return data

    def write(self, data: bytes) -> None:
        try:
            self.sock.sendall(data)
        except OSError as e:
            raise LinkClosedError(str(e)) from e

    def close(self) -> None:
        self.sock.close()


class _UdpTransport:
    """udpin: listen and answer the last sender; udpout: send to a fixed address."""

    def __init__(self, spec: ConnectionSpec) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.peer: tuple[str, int] | None = None
        if spec.kind == "udpin":
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((spec.host, spec.port))
        else:
            self.peer = (spec.host, spec.port)
        self.listen = spec.kind == "udpin"

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self) -> bytes:
        try:
            data, addr = self.sock.recvfrom(65536)
        except (BlockingIOError, ConnectionRefusedError):
            return b""
        if self.listen:
            self.peer = addr
        return data

    def write(self, data: bytes) -> None:
        if self.peer is None:
            return  # udpin before the vehicle spoke: nowhere to send yet
        with contextlib.suppress(BlockingIOError, ConnectionRefusedError):
            self.sock.sendto(data, self.peer)

    def close(self) -> None:
        self.sock.close()


_BAUDS = {
    9600: termios.B9600, 19200: termios.B19200, 38400: termios.B38400, 57600: termios.B57600,
    115200: termios.B115200, 230400: termios.B230400, 460800: termios.B460800,
    921600: termios.B921600,
}  # fmt: skip


class _SerialTransport:
    """Raw 8N1 serial port through termios (no pyserial dependency)."""

    def __init__(self, spec: ConnectionSpec) -> None:
        if spec.baud not in _BAUDS:
            raise LcnavInputError(
                f"serial baud {spec.baud} unsupported: use one of {sorted(_BAUDS)}"
            )
        self.fd = os.open(spec.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        attrs = termios.tcgetattr(self.fd)
        attrs[0] = 0  # iflag: raw
        attrs[1] = 0  # oflag: raw
        attrs[2] = termios.CS8 | termios.CREAD | termios.CLOCAL
        attrs[3] = 0  # lflag: no echo, non-canonical
        attrs[4] = attrs[5] = _BAUDS[spec.baud]
        termios.tcsetattr(self.fd, termios.TCSANOW, attrs)

    def fileno(self) -> int:
        return self.fd

    def read(self) -> bytes:
        try:
            return os.read(self.fd, 4096)
        except BlockingIOError:
            return b""
        except OSError as e:
            raise LinkClosedError(str(e)) from e

    def write(self, data: bytes) -> None:
        try:
            os.write(self.fd, data)
        except OSError as e:
            raise LinkClosedError(str(e)) from e

    def close(self) -> None:
        os.close(self.fd)


def open_transport(spec: ConnectionSpec, timeout_s: float = 1.0) -> Transport:
    """Open the transport a connection string names (raises OSError when it cannot)."""
    if spec.kind == "tcp":
        return _TcpTransport(spec, timeout_s)
    if spec.kind in ("udpin", "udpout"):
        return _UdpTransport(spec)
    return _SerialTransport(spec)


# --- the blocking loop ---------------------------------------------------------------------------


class VehicleLink:
    """Runs :class:`LinkLogic` over a real transport on a background thread.

    Thread-safe entry points: :meth:`set_command`, :meth:`arm`, :meth:`disarm`,
    :meth:`engage`, :meth:`status`, :meth:`pose`. ``on_pose`` (if set) is called on the link
    thread with each new :class:`PoseSample`; ``on_send`` (if set) with ``(bytes, now)`` right
    after bytes are written (benchmarks). ``clock`` is injectable (monotonic seconds).
    """

    def __init__(self, params: LinkParams, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.p = params
        self.spec = parse_connection(params.connection)
        self.clock = clock
        self.logic = LinkLogic(params, clock())
        self.lock = threading.Lock()
        self.on_pose: Callable[[PoseSample], None] | None = None
        self.on_send: Callable[[bytes, float], None] | None = None
        self.received: Counter[str] = Counter()
        self._transport: Transport | None = None
        self._mav: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._opened = 0

    # -- API -----------------------------------------------------------------------------------
    def set_command(self, v_m_s: float, w_rad_s: float, stamp_s: float) -> None:
        """Hand the latest navigator command (m/s, rad/s CCW; stamp in the sender's clock)."""
        with self.lock:
            self.logic.set_command(v_m_s, w_rad_s, stamp_s, self.clock())
        if self.p.send_on_command:
            self._wake()

    def arm(self) -> None:
        with self.lock:
            self.logic.arm()

    def disarm(self) -> None:
        with self.lock:
            self.logic.disarm()

    def engage(self) -> None:
        """Take control back after a mode change by someone else (explicit operator request)."""
        with self.lock:
            self.logic.engage()

    def status(self) -> LinkStatus:
        with self.lock:
            return self.logic.status(self.clock())

    def pose(self) -> PoseSample | None:
        with self.lock:
            return self.logic.pose

    def drain_log(self) -> list[tuple[float, str]]:
        """The stages and failsafes logged since the last call, oldest first."""
        with self.lock:
            out = list(self.logic.log)
            self.logic.log.clear()
            return out

    def params(self) -> tuple[bool, dict[str, float], set[str]]:
        """(reading finished, values read, names not answered)."""
        with self.lock:
            lg = self.logic
            return lg.params_done, dict(lg.param_values), set(lg.param_pending)

    def texts(self) -> list[str]:
        """Recent STATUSTEXTs and link notes, oldest first."""
        with self.lock:
            return list(self.logic.texts)

    def start(self) -> VehicleLink:
        self._thread = threading.Thread(target=self.run, name="vehicle-link", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
        self._close("stopped")
        self._wake_r.close()
        self._wake_w.close()

    def __enter__(self) -> VehicleLink:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- loop ----------------------------------------------------------------------------------
    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\x00")

    def _open(self) -> bool:
        try:
            transport = open_transport(self.spec)
        except OSError as e:
            with self.lock:
                self.logic.note(f"cannot open {self.p.connection}: {e}; retrying")
            return False
        mav, _ = codec.new_mavlink(self.p.source_system, self.p.source_component)
        if self.p.signing_key is not None:
            codec.enable_signing(mav, self.p.signing_key, link_id=self.p.signing_link_id,
                                 allow_unsigned=lambda _mav, _msg_id: False,
                                 now_wall_s=time.time())
        with self.lock:
            self._transport, self._mav = transport, mav
            self.logic.on_connected(self.clock(), first=self._opened == 0)
        self._opened += 1
        return True

    def _close(self, why: str) -> None:
        with self.lock:
            transport, self._transport = self._transport, None
            self.logic.on_disconnected(self.clock(), why)
        if transport is not None:
            transport.close()

    def run(self) -> None:
        """The loop (blocks until :meth:`stop`)."""
        lo, hi = self.p.reconnect_backoff_s
        backoff = lo
        opened_at = self.clock()
        while not self._stop.is_set():
            if self._transport is None:
                if not self._open():
                    self._stop.wait(backoff)
                    backoff = min(hi, backoff * 2.0)
                    continue
                opened_at = self.clock()
            transport = self._transport
            assert transport is not None
            with self.lock:
                wait = self.logic.next_wakeup(self.clock()) - self.clock()
            readable, _, _ = select.select(
                [transport.fileno(), self._wake_r.fileno()], [], [], max(0.0, wait)
            )
            if self._wake_r.fileno() in readable:
                with contextlib.suppress(BlockingIOError):
                    self._wake_r.recv(4096)
            try:
                if transport.fileno() in readable:
                    self._receive(transport.read())
                self._send_due(transport)
            except LinkClosedError as e:
                self._close(str(e))
                self._stop.wait(backoff)
                backoff = min(hi, backoff * 2.0)
                continue
            now = self.clock()
            with self.lock:
                alive = self.logic.link_alive(now)
                heard = self.logic.last_hb_s
            if alive:
                backoff = lo
            elif now - max(opened_at, heard or -math.inf) > self.p.link_timeout_s:
                self._close(f"no HEARTBEAT for {self.p.link_timeout_s:g} s")
                self._stop.wait(backoff)
                backoff = min(hi, backoff * 2.0)

    def _receive(self, data: bytes) -> None:
        if not data:
            return
        msgs = codec.decode_all(self._mav, data)
        now = self.clock()
        new_pose: PoseSample | None = None
        with self.lock:
            for msg in msgs:
                self.received[msg.get_type()] += 1
                before = self.logic.pose
                self.logic.on_message(msg, now)
                if self.logic.pose is not before:
                    new_pose = self.logic.pose
        if new_pose is not None and self.on_pose is not None:
            self.on_pose(new_pose)

    def _send_due(self, transport: Transport) -> None:
        with self.lock:
            msgs = self.logic.poll(self.clock())
            if not msgs:
                return
            data = codec.encode_all(self._mav, msgs)
        transport.write(data)
        if self.on_send is not None:
            self.on_send(data, self.clock())
