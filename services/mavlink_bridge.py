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

import threading
import time
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path

import msgspec

from lcnav_core.errors import LcnavInputError
from services import messages as msgs
from services import transport
from services.mavlink import codec
from services.mavlink import params as vparams
from services.mavlink.link import LinkParams, LinkStatus, PoseSample, VehicleLink
from services.service import service_parser, stop_event

STATUS_PERIOD_S = 0.5
#: vehicle_limits is repeated this often, s (topics.py: it never goes stale).
LIMITS_PERIOD_S = 1.0


def log(t0: float, t: float, text: str) -> None:
    """One line of the bridge's log: the wall time of the event (``t`` on the monotonic clock
    the link uses), seconds since start, what happened. Flushed at once: stdout is a file under
    `lcnav up`, and a killed bridge must leave its story."""
    when = datetime.fromtimestamp(time.time() - (time.monotonic() - t))
    wall = when.strftime("%H:%M:%S.%f")[:-3]
    print(f"{wall} +{t - t0:8.3f} s  {text}", flush=True)


def _status_msg(st: LinkStatus) -> msgs.VehicleStatus:
    return msgs.VehicleStatus(
        stamp_s=time.time(), seq=0, autopilot=st.autopilot,  # type: ignore[arg-type]
        mode=st.mode, armed=st.armed, ekf_ready=st.ekf_ready, link_alive=st.link_alive,
        valid=st.valid, statustext=st.statustext[:200], commanding=st.commanding)


def _changed(a: msgs.VehicleStatus | None, b: msgs.VehicleStatus) -> bool:
    # everything but stamp and seq
    return a is None or msgspec.structs.astuple(a)[2:] != msgspec.structs.astuple(b)[2:]


def main(argv: Sequence[str] | None = None) -> int:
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
    args = parser.parse_args(argv)
    if not 10.0 <= args.rate <= 20.0:
        raise LcnavInputError(f"--rate {args.rate:g}: use 10-20 Hz setpoints")
    key = None
    if args.signing_key is not None:
        try:
            content = args.signing_key.read_bytes()
        except OSError as e:
            raise LcnavInputError(f"--signing-key {args.signing_key}: {e.strerror}") from e
        key = codec.signing_key_from_bytes(content, where=f"signing key file {args.signing_key}")
    specs = vparams.params_for(args.autopilot, args.wp_speed)
    if not 0 < args.braking_factor <= 1:
        raise LcnavInputError(f"--braking-factor {args.braking_factor:g}: use a value in (0, 1]")
    params = LinkParams(connection=args.url, autopilot=args.autopilot,
                        setpoint_rate_hz=args.rate, command_timeout_s=args.cmd_timeout,
                        hold_timeout_s=args.hold_after, signing_key=key,
                        param_names=tuple(p.name for p in specs),
                        param_timeout_s=args.param_timeout)
    stop = stop_event()
    link = VehicleLink(params)
    t0 = time.monotonic()  # the link's clock
    log(t0, t0, f"lcnav-mavlink: {args.autopilot} at {args.url}, setpoints {args.rate:g} Hz, "
        f"command timeout {args.cmd_timeout:g} s, HOLD after {args.hold_after:g} s more"
        + (", arming once the EKF is ready" if args.arm else ", not arming (no --arm)"))
    min_gap_s = 1.0 / args.pose_rate
    latest: list[PoseSample] = []
    wake = threading.Event()

    with transport.open_node(transport.config_from_args(args), args.robot, "mavlink") as node:
        pose_pub = node.publisher("pose")
        status_pub = node.publisher("vehicle_status")
        limits_pub = node.publisher("vehicle_limits")
        limits: msgs.VehicleLimits | None = None
        limits_at = -1.0

        def on_pose(sample: PoseSample) -> None:
            # The link's thread only hands the sample over: a Zenoh put may block (congestion
            # control BLOCK) and must never delay the setpoint stream.
            latest[:] = [sample]
            wake.set()

        def on_cmd(m: msgs.CmdVel) -> None:  # Zenoh's thread
            if not stop.is_set():  # once stopping, the zero setpoint must not be overwritten
                link.set_command(m.v_m_s, m.w_rad_s, m.stamp_s)

        link.on_pose = on_pose
        with link:
            node.subscribe("cmd_vel", callback=on_cmd)
            node.declare_alive()
            if args.arm:
                link.arm()
            sent: msgs.VehicleStatus | None = None
            sent_at = last_pose_s = -1.0
            tick = 0
            while not stop.is_set():
                wake.wait(0.05)
                wake.clear()
                for t, text in link.drain_log():
                    log(t0, t, text)
                if limits is None:
                    done, read, _ = link.params()
                    if done:
                        limits = vparams.derive_limits(
                            args.autopilot, read, wp_speed_default_m_s=args.wp_speed,
                            command_timeout_s=args.cmd_timeout,
                            braking_factor=args.braking_factor,
                            missing_reason=f"not answered in {args.param_timeout:g} s")
                        log(t0, time.monotonic(), "vehicle limits: " + vparams.describe(limits))
                if limits is not None and time.monotonic() - limits_at >= LIMITS_PERIOD_S:
                    limits_at = time.monotonic()
                    limits_pub.publish(msgspec.structs.replace(limits, stamp_s=time.time()))
                sample = latest[0] if latest else None
                if sample is not None and sample.stamp_s - last_pose_s >= min_gap_s:
                    last_pose_s, p = sample.stamp_s, sample.pose
                    wall = time.time() - (time.monotonic() - sample.stamp_s)  # when it arrived
                    pose_pub.publish(msgs.Pose(stamp_s=wall, seq=0, tick=tick, x_m=p.x_m,
                                               y_m=p.y_m, theta_rad=p.theta_rad,
                                               v_m_s=p.v_m_s, w_rad_s=p.w_rad_s))
                    tick += 1
                st = _status_msg(link.status())
                now = time.monotonic()
                if _changed(sent, st) or now - sent_at >= STATUS_PERIOD_S:
                    sent, sent_at = status_pub.publish(st), now
                node.publish_stats(time.time())
            # Clean stop: one zero setpoint out (if we are streaming), then close.
            before = link.status().setpoints_sent
            link.on_pose = None
            link.set_command(0.0, 0.0, time.time())
            deadline = time.monotonic() + 3.0 / args.rate
            while link.status().setpoints_sent == before and time.monotonic() < deadline:
                time.sleep(0.005)
            for t, text in link.drain_log():
                log(t0, t, text)
            log(t0, time.monotonic(), "stopping: zero setpoint sent, closing the link")
        node.publish_stats(time.time(), force=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
