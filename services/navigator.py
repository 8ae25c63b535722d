"""`lcnav-navigator`: the reactive navigator (SPEC §3) as a process.

Lockstep: for each tick k it waits until it holds both the pose and the obstacles of tick k
(and, with estimated obstacles, the scan of tick k, which the safety layer checks near the
robot), steps lcnav_core's navigator and publishes nav_state, safety then cmd_vel (tick k).
Real time: it steps on every new pose with the latest obstacles and scan; when the obstacles go
stale it commands a stop instead of driving blind (nav_state.stop_reason says why).

MAVLink mode (`--vehicle-limits`): the vehicle's own limits come from the bridge's
`vehicle_limits` message; the navigator plans with them (kinematic model, turning radius,
accelerations, the bridge's command timeout; v_max and w_max only ever lowered:
lcnav_core.placement.navigator_for_vehicle) and commands no motion before it has them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import time
from collections.abc import Sequence

import msgspec
import numpy as np

from lcnav_core.navigator import NavigatorState, Obstacles, navigator_step
from services import convert, topics, transport
from services import messages as msgs
from services.service import parse, service_parser, stop_event


def main(argv: Sequence[str] | None = None) -> int:
    parser = service_parser("navigator", __doc__.split("\n\n")[0])
    parser.add_argument("--no-af", action="store_true", help="turn the adaptive function off")
    parser.add_argument("--no-safety", action="store_true", help="turn the safety mode off")
    parser.add_argument("--vehicle-limits", action="store_true",
                        help="MAVLink mode: plan with the vehicle's limits (the bridge's "
                        "vehicle_limits message) and command no motion before they arrive")
    args, scenario = parse(parser, argv)
    assert scenario is not None
    base = dataclasses.replace(scenario.navigator, adaptive=not args.no_af,
                               safety=not args.no_safety)
    params = base
    stop = stop_event()
    lockstep = args.mode == "lockstep"
    inbox: queue.Queue[msgs.Pose | msgs.Obstacles | msgs.Goal | msgs.Scan] = queue.Queue()
    obstacles_stale = topics.TOPICS["obstacles"].stale_s or 0.5

    with transport.open_node(transport.config_from_args(args), args.robot, "navigator") as node:
        # The goal also wakes the loop: it may arrive after the pose and obstacles of tick 0
        # (another topic, another Zenoh thread), and then nothing else would answer tick 0.
        goal_sub = node.subscribe("goal", callback=inbox.put)
        node.subscribe("pose", callback=inbox.put)
        obstacles_sub = node.subscribe("obstacles", callback=inbox.put)
        scan_sub = node.subscribe("scan", callback=inbox.put)
        cmd_pub = node.publisher("cmd_vel")
        state_pub = node.publisher("nav_state")
        safety_pub = node.publisher("safety")
        limits_sub = node.subscribe("vehicle_limits") if args.vehicle_limits else None
        applied: msgs.VehicleLimits | None = None
        node.declare_alive()
        state = NavigatorState.initial(1)
        poses: dict[int, msgs.Pose] = {}
        seen: dict[int, msgs.Obstacles] = {}
        scans: dict[int, msgs.Scan] = {}
        while not stop.is_set():
            try:
                item = inbox.get(timeout=0.2)
            except queue.Empty:
                node.publish_stats(time.time())
                continue
            if not lockstep:
                # Serve the newest pose only: after falling behind (load, a pause) a backlog of
                # old poses must not be answered one by one, each answer already late.
                with contextlib.suppress(queue.Empty):
                    while True:
                        newer = inbox.get_nowait()
                        if isinstance(newer, msgs.Pose) or not isinstance(item, msgs.Pose):
                            item = newer
            if isinstance(item, msgs.Pose):
                poses[item.tick] = item
            elif isinstance(item, msgs.Obstacles):
                seen[item.tick] = item
            elif isinstance(item, msgs.Scan):
                scans[item.tick] = item
            goal = goal_sub.latest
            if goal is None:
                continue
            if lockstep:
                ready = sorted(k for k in set(poses) & set(seen)
                               if seen[k].source == "truth" or k in scans)
                if not ready:
                    continue
                tick = ready[-1]
                pose, obstacles = poses[tick], seen[tick]
                scan = scans.get(tick)
                stop_reason = ""
            else:
                if not isinstance(item, msgs.Pose):
                    continue
                tick, pose = item.tick, item
                obstacles = obstacles_sub.fresh()
                # Stale by arrival, or by stamp (the wall time of the scan they come from): a
                # set held up on the way must not pass for fresh.
                if obstacles is not None and time.time() - obstacles.stamp_s > obstacles_stale:
                    obstacles = None
                stop_reason = "" if obstacles is not None else (
                    f"obstacles stale (none newer than {obstacles_stale:g} s)")
                scan = scan_sub.fresh()
            if limits_sub is not None:
                limits = limits_sub.latest
                if limits is not None and (applied is None or msgspec.structs.astuple(limits)[2:]
                                           != msgspec.structs.astuple(applied)[2:]):
                    params, applied = convert.navigator_params_for(base, limits), limits
                    print(f"vehicle limits: {limits.kinematic}, r_min {params.r_min_m:g} m, "
                          f"v_max {params.v_max_m_s:g} m/s, w_max {params.w_max_rad_s:.4g} "
                          f"rad/s, accel {params.accel_max_m_s2:g}, decel "
                          f"{params.decel_max_m_s2:g} m/s^2, command timeout "
                          f"{params.command_timeout_s:g} s", flush=True)
                if applied is None and not stop_reason:
                    stop_reason = "waiting for the vehicle's limits (vehicle_limits)"
            # Forget what is older than the tick served: a late message never drives the robot.
            poses = {k: v for k, v in poses.items() if k > tick}
            seen = {k: v for k, v in seen.items() if k > tick}
            scans = {k: v for k, v in scans.items() if k > tick}

            pose_arr = np.array([[pose.x_m, pose.y_m, pose.theta_rad]])
            target = np.array([[goal.x_m, goal.y_m, goal.radius_m]])
            view = (convert.obstacles_to_core(obstacles) if obstacles is not None
                    else Obstacles.none(1))
            # The raw scan guards what estimated ellipses miss (truth ellipses hold the shapes,
            # and `lcnav sim` gives none there: the lockstep run stays equal to it).
            points = valid = None
            if scan is not None and obstacles is not None and obstacles.source == "estimated":
                points = convert.scan_from_msg(scan, scenario.sensor.sigma_m).points_world()[None]
                valid = np.ones(points.shape[:2], dtype=bool)
            command, new_state, trace = navigator_step(state, pose_arr, view, target, params,
                                                       scan_points=points, scan_valid=valid)
            if stop_reason:
                command = np.zeros((1, 2))  # never drive blind; keep the old state
            else:
                state = new_state
            stamp = pose.stamp_s
            state_pub.publish(convert.nav_state_msg(trace, tick, stamp, stop_reason))
            safety_pub.publish(convert.safety_msg(trace, command, tick, stamp))
            cmd_pub.publish(msgs.CmdVel(stamp_s=stamp, seq=0, tick=tick,
                                        v_m_s=float(command[0, 0]), w_rad_s=float(command[0, 1])))
            node.publish_stats(time.time())
        node.publish_stats(time.time(), force=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
