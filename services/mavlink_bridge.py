"""`lcnav-mavlink`: the MAVLink bridge, a thin Zenoh shell around services.mavlink.link.

cmd_vel (m/s, rad/s CCW) goes to the autopilot as guided speed + turn-rate setpoints at
--rate; the autopilot's telemetry comes back as `pose` (ENU relative to its EKF origin,
tick = a counter of poses published), `vehicle_status` (2 Hz and on every change) and
`vehicle_limits` (the vehicle's own limits from its parameters, services/mavlink/params.py;
1 Hz once read, so a late or restarted navigator gets them). All
the behaviour (waiting for the EKF, GUIDED/OFFBOARD, arming only with --arm, the stale-command
failsafe: zero speed after --cmd-timeout, HOLD after --hold-after more; a mode change by
someone else stops the commanding for good; reconnecting) is VehicleLink's. SIGTERM sends a
zero setpoint, then closes the link.

Its log (stdout, `DIR/mavlink.log` under `lcnav up`) has one line per stage (connected,
heartbeat, telemetry rates, parameters read, EKF, mode, arming, first setpoint) and per
failsafe, with the wall time and the seconds since the bridge started.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any, Protocol

from lcnav_core.errors import LcnavInputError
from services.bus import messages as msgs
from services.bus import transport
from services.mavlink import codec
from services.mavlink import params as vparams
from services.mavlink.link import LinkParams, LinkStatus, PoseSample, VehicleLink
from services.runner import IDLE_S, NodeBase, Outputs, Received, Subscription, run_node
from services.service import service_parser, stop_event

STATUS_PERIOD_S = 0.5
#: vehicle_limits is repeated this often, s (topics.py: it never goes stale).
LIMITS_PERIOD_S = 1.0


def log_line(t0: float, t: float, text: str, wall_s: float) -> str:
    """One line of the bridge's log: the wall time of the event (``wall_s``; ``t`` on the
    monotonic clock the link uses), seconds since start, what happened. The runner prints it
    flushed at once: stdout is a file under `lcnav up`, and a killed bridge must leave its
    story."""
    wall = datetime.fromtimestamp(wall_s).strftime("%H:%M:%S.%f")[:-3]
    return f"{wall} +{t - t0:8.3f} s  {text}"


def _status_msg(st: LinkStatus, stamp_s: float) -> msgs.VehicleStatus:
    return msgs.VehicleStatus(
        stamp_s=stamp_s, seq=0, autopilot=st.autopilot,  # type: ignore[arg-type]
        mode=st.mode, armed=st.armed, ekf_ready=st.ekf_ready, link_alive=st.link_alive,
        valid=st.valid, statustext=st.statustext[:200], commanding=st.commanding)


def _content(m: msgs.Message) -> dict[str, object]:
    """Everything but stamp and seq."""
    return {k: v for k, v in m.to_dict().items() if k not in ("stamp_s", "seq")}


def _changed(a: msgs.VehicleStatus | None, b: msgs.VehicleStatus) -> bool:
    return a is None or _content(a) != _content(b)


class Link(Protocol):
    """What the bridge node uses of services.mavlink.link.VehicleLink (a fake in tests)."""

    on_pose: Callable[[PoseSample], None] | None

    def set_command(self, v_m_s: float, w_rad_s: float, stamp_s: float) -> None: ...

    def arm(self) -> None: ...

    def status(self) -> LinkStatus: ...

    def drain_log(self) -> list[tuple[float, str]]: ...

    def params(self) -> tuple[bool, dict[str, float], set[str]]: ...

    def __enter__(self) -> Any: ...

    def __exit__(self, *exc: object) -> None: ...


@dataclasses.dataclass(frozen=True)
class BridgeSettings:
    """The bridge's flags (see --help) beyond the link's own (``link``: url, autopilot,
    setpoint rate, command timeout, HOLD after, parameter read timeout): the highest pose rate
    (Hz), the assumed WP_SPEED (m/s), the braking factor, and whether to arm."""

    link: LinkParams
    pose_rate_hz: float = 30.0
    wp_speed_m_s: float = 2.0
    braking_factor: float = vparams.DEFAULT_BRAKING_FACTOR
    arm: bool = False


class BridgeNode(NodeBase):
    """The bridge's logic around a link (services/runner.py): cmd_vel to the link; the link's
    poses, status and the vehicle's limits to the bus; on stop a zero command that no later
    cmd_vel overwrites. ``mono``: the link's clock (its log times, the pose rate limit)."""

    service = "mavlink"
    subscriptions = (Subscription("cmd_vel"),)
    publications = (("pose", None), ("vehicle_status", None), ("vehicle_limits", None))

    def __init__(self, link: Link, settings: BridgeSettings, *,
                 clock: Callable[[], float] = time.time,
                 mono: Callable[[], float] = time.monotonic) -> None:
        self.link, self.settings, self.clock, self.mono = link, settings, clock, mono
        self.t0 = mono()
        self.limits: msgs.VehicleLimits | None = None
        self.limits_at = self.sent_at = self.last_pose_s = -math.inf
        self.sent: msgs.VehicleStatus | None = None
        self.tick = 0
        self.stopping = False

    def attach(self, post: Callable[[Received], None]) -> Any:
        # The link's thread only hands the sample over: a Zenoh put may block (congestion
        # control BLOCK) and must never delay the setpoint stream.
        self.link.on_pose = lambda sample: post(Received("", sample, self.clock()))
        return self.link

    def _log(self, t: float, text: str, now_s: float) -> str:
        return log_line(self.t0, t, text, now_s - (self.mono() - t))

    def start(self, now_s: float) -> Outputs:
        s, lp = self.settings, self.settings.link
        out = Outputs(wake_at_s=now_s + IDLE_S)
        out.log.append(self._log(self.t0, (
            f"lcnav-mavlink: {lp.autopilot} at {lp.connection}, setpoints "
            f"{lp.setpoint_rate_hz:g} Hz, command timeout {lp.command_timeout_s:g} s, HOLD "
            f"after {lp.hold_timeout_s:g} s more"
            + (", arming once the EKF is ready" if s.arm else ", not arming (no --arm)")), now_s))
        if s.arm:
            self.link.arm()
        return out

    def step(self, now_s: float, inputs: Sequence[Received]) -> Outputs:
        out = Outputs(wake_at_s=now_s + IDLE_S)
        samples = [r for r in inputs if r.topic == ""]
        for r in inputs:
            if r.topic == "cmd_vel" and not self.stopping:
                # once stopping, the zero setpoint must not be overwritten
                self.link.set_command(r.msg.v_m_s, r.msg.w_rad_s, r.msg.stamp_s)
        out.log += [self._log(t, text, now_s) for t, text in self.link.drain_log()]
        self._limits(now_s, out)
        if samples:
            self._pose(samples[-1].msg, now_s, out)
        st = _status_msg(self.link.status(), now_s)
        if _changed(self.sent, st) or self.mono() - self.sent_at >= STATUS_PERIOD_S:
            self.sent, self.sent_at = st, self.mono()
            out.publish("vehicle_status", st)
        return out

    def _limits(self, now_s: float, out: Outputs) -> None:
        """The vehicle's limits once its parameters are read, then every LIMITS_PERIOD_S."""
        s, lp = self.settings, self.settings.link
        if self.limits is None:
            done, read, _ = self.link.params()
            if not done:
                return
            self.limits = vparams.derive_limits(
                lp.autopilot, read, wp_speed_default_m_s=s.wp_speed_m_s,
                command_timeout_s=lp.command_timeout_s, braking_factor=s.braking_factor,
                missing_reason=f"not answered in {lp.param_timeout_s:g} s")
            out.log.append(self._log(self.mono(), "vehicle limits: "
                                     + vparams.describe(self.limits), now_s))
        if self.mono() - self.limits_at >= LIMITS_PERIOD_S:
            self.limits_at = self.mono()
            out.publish("vehicle_limits", type(self.limits).from_dict(
                {**self.limits.to_dict(), "stamp_s": now_s}))

    def _pose(self, sample: PoseSample, now_s: float, out: Outputs) -> None:
        """The newest telemetry pose, at most ``pose_rate_hz``, stamped with the wall time
        its telemetry arrived."""
        if sample.stamp_s - self.last_pose_s < 1.0 / self.settings.pose_rate_hz:
            return
        self.last_pose_s, p = sample.stamp_s, sample.pose
        wall = now_s - (self.mono() - sample.stamp_s)
        out.publish("pose", msgs.Pose(stamp_s=wall, seq=0, tick=self.tick, x_m=p.x_m,
                                      y_m=p.y_m, theta_rad=p.theta_rad, v_m_s=p.v_m_s,
                                      w_rad_s=p.w_rad_s))
        self.tick += 1

    def finish(self, now_s: float, wait: Callable[[float], None] = time.sleep) -> Outputs:
        """Clean stop: one zero setpoint out (if we are streaming), then the link closes."""
        self.stopping = True
        before = self.link.status().setpoints_sent
        self.link.on_pose = None
        self.link.set_command(0.0, 0.0, now_s)
        deadline = self.mono() + 3.0 / self.settings.link.setpoint_rate_hz
        while self.link.status().setpoints_sent == before and self.mono() < deadline:
            wait(0.005)
        out = Outputs(log=[self._log(t, text, now_s) for t, text in self.link.drain_log()])
        out.log.append(self._log(self.mono(), "stopping: zero setpoint sent, closing the link",
                                 now_s))
        return out


def build_parser() -> argparse.ArgumentParser:
    parser = service_parser("mavlink", __doc__.split("\n\n")[0], scenario=False)
    parser.add_argument("--url", default="tcp:127.0.0.1:5760",
                        help="autopilot connection as pymavlink takes it: tcp:HOST:PORT, "
                        "udpin:HOST:PORT, udpout:HOST:PORT, /dev/ttyUSB0,57600")
    parser.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    parser.add_argument("--arm", action="store_true",
                        help="arm the vehicle once its EKF is ready (never re-arms)")
    parser.add_argument("--signing-key", metavar="FILE", type=Path, default=None,
                        help="MAVLink 2 signing key: raw 32 bytes, 64 hex digits or a passphrase")
    parser.add_argument("--rate", type=float, default=20.0, help="setpoint rate, Hz (10-20)")
    parser.add_argument("--cmd-timeout", type=float, default=0.5,
                        help="s without cmd_vel before zero-speed setpoints")
    parser.add_argument("--hold-after", type=float, default=1.5,
                        help="s of zero-speed setpoints before asking for HOLD")
    parser.add_argument("--pose-rate", type=float, default=30.0,
                        help="highest pose publishing rate, Hz (telemetry arrives at 25-40 Hz)")
    parser.add_argument("--param-timeout", type=float, default=5.0,
                        help="s to read the vehicle's parameters; the unanswered ones take "
                        "their defaults (said in the log and in vehicle_limits.fallbacks)")
    parser.add_argument("--wp-speed", type=float, default=2.0,
                        help="m/s: the speed limit assumed when WP_SPEED (PX4: RO_SPEED_LIM) "
                        "cannot be read")
    parser.add_argument("--braking-factor", type=float, default=vparams.DEFAULT_BRAKING_FACTOR,
                        help="braking assumed = the vehicle's deceleration parameter x this "
                        "(SITL braked at ~0.8 of ATC_ACCEL_MAX); in (0, 1]")
    return parser


def link_from_args(args: argparse.Namespace) -> tuple[VehicleLink, BridgeSettings]:
    """The link and the settings the flags ask for; LcnavInputError on a bad flag."""
    if not 10.0 <= args.rate <= 20.0:
        raise LcnavInputError(f"--rate {args.rate:g}: use 10-20 Hz setpoints")
    key = codec.load_signing_key(args.signing_key) if args.signing_key is not None else None
    specs = vparams.params_for(args.autopilot, args.wp_speed)
    if not 0 < args.braking_factor <= 1:
        raise LcnavInputError(f"--braking-factor {args.braking_factor:g}: use a value in (0, 1]")
    params = LinkParams(connection=args.url, autopilot=args.autopilot,
                        setpoint_rate_hz=args.rate, command_timeout_s=args.cmd_timeout,
                        hold_timeout_s=args.hold_after, signing_key=key,
                        param_names=tuple(p.name for p in specs),
                        param_timeout_s=args.param_timeout)
    return VehicleLink(params), BridgeSettings(
        link=params, pose_rate_hz=args.pose_rate, wp_speed_m_s=args.wp_speed,
        braking_factor=args.braking_factor, arm=args.arm)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    link, settings = link_from_args(args)
    stop = stop_event()
    node = BridgeNode(link, settings)
    return run_node(node, transport.config_from_args(args), args.robot, stop)


if __name__ == "__main__":
    raise SystemExit(main())
