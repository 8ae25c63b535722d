"""`lcnav-mavlink`: the MAVLink bridge, a thin Zenoh shell around services.mavlink.link.

cmd_vel (m/s, rad/s CCW) goes to the autopilot as guided speed + turn-rate setpoints at
--rate; the autopilot's telemetry comes back as `pose` (ENU relative to its EKF origin,
tick = a counter of poses published) and `vehicle_status` (2 Hz and on every change). All
the behaviour (waiting for the EKF, GUIDED/OFFBOARD, arming only with --arm, the stale-command
failsafe: zero speed after --cmd-timeout, HOLD after --hold-after more; a mode change by
someone else stops the commanding for good; reconnecting) is VehicleLink's. SIGTERM sends a
zero setpoint, then closes the link.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import astuple
from pathlib import Path

from lcnav_core.errors import LcnavInputError
from services import messages as msgs
from services import transport
from services.mavlink import codec
from services.mavlink.link import LinkParams, LinkStatus, PoseSample, VehicleLink
from services.service import service_parser, stop_event

STATUS_PERIOD_S = 0.5


def _status_msg(st: LinkStatus) -> msgs.VehicleStatus:
    return msgs.VehicleStatus(
        stamp_s=time.time(), seq=0, autopilot=st.autopilot,  # type: ignore[arg-type]
        mode=st.mode, armed=st.armed, ekf_ready=st.ekf_ready, link_alive=st.link_alive,
        valid=st.valid, statustext=st.statustext[:200], commanding=st.commanding)


def _changed(a: msgs.VehicleStatus | None, b: msgs.VehicleStatus) -> bool:
    return a is None or astuple(a)[2:] != astuple(b)[2:]  # everything but stamp and seq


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
    params = LinkParams(connection=args.url, autopilot=args.autopilot,
                        setpoint_rate_hz=args.rate, command_timeout_s=args.cmd_timeout,
                        hold_timeout_s=args.hold_after, signing_key=key)
    stop = stop_event()
    link = VehicleLink(params)
    min_gap_s = 1.0 / args.pose_rate
    latest: list[PoseSample] = []
    wake = threading.Event()

    with transport.open_node(transport.config_from_args(args), args.robot, "mavlink") as node:
        pose_pub = node.publisher("pose")
        status_pub = node.publisher("vehicle_status")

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
            if link.status().setpoints_sent > before:  # in mavlink.log: when the stop went out
                print(f"lcnav-mavlink: zero setpoint sent at wall time {time.time():.6f}",
                      flush=True)
        node.publish_stats(time.time(), force=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
