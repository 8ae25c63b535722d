"""`lcnav-vehicle-world`: the world of MAVLink mode (SPEC §5): perception, collisions and
metrics of the scenario's virtual obstacles around a real (or SITL) vehicle.

The autopilot owns the motion and the MAVLink bridge publishes its pose; this service never
publishes a pose. It waits for the bridge's pose and the vehicle's limits (vehicle_limits: the
navigator plans with them) and, by default, for the vehicle to be armed; then it places the
scenario rigidly so that its start pose is the vehicle's pose
(lcnav_core.placement), then on the wall clock at the scenario's rate observes the world
around the latest pose (collision / reached / timeout) and publishes clock (mode "mavlink"),
truth, scan, obstacles (truth perception), goal and events, and the final result. A pose
older than its stale timeout means no perception that tick, so the navigator stops.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import yaml

from lcnav_core.placement import place_scenario
from lcnav_core.scenario import scenario_to_mapping
from lcnav_core.world_tick import (
    OUTCOMES,
    TickCommands,
    account_commands,
    build_world,
    initial_state,
    world_observe,
)
from services import convert, transport, world_io
from services import messages as msgs
from services.service import parse, service_parser, stop_event


def main(argv: Sequence[str] | None = None) -> int:
    parser = service_parser("vehicle-world", __doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    parser.add_argument("--perception", choices=("truth", "estimated"), default="truth")
    parser.add_argument("--rate", type=float, default=None,
                        help="tick rate in Hz (default 1/dt of the scenario)")
    parser.add_argument("--wait-for", default="", help="comma-separated services that must be "
                        "alive before the run starts")
    parser.add_argument("--no-wait-armed", action="store_true",
                        help="start at the first pose instead of when the vehicle is armed")
    parser.add_argument("--no-wait-limits", action="store_true",
                        help="start without the bridge's vehicle_limits (the navigator, which "
                        "needs them to drive, may still be waiting)")
    parser.add_argument("--placed-out", type=Path, default=None,
                        help="write the placed scenario (world-frame YAML) to this file")
    args, scenario = parse(parser, argv)
    assert scenario is not None
    stop = stop_event()
    period = 1.0 / args.rate if args.rate else scenario.navigator.dt_s
    rng = np.random.default_rng([args.seed, 1])

    with transport.open_node(transport.config_from_args(args), args.robot, "world") as node:
        pub = {name: node.publisher(name) for name in
               ("clock", "truth", "scan", "obstacles", "goal", "events", "result")}
        poses = node.subscribe("pose")
        status = node.subscribe("vehicle_status")
        limits = node.subscribe("vehicle_limits")
        nav_states = node.subscribe("nav_state", queue_size=256)
        cmds = node.subscribe("cmd_vel", callback=lambda m: _latency(node, m))
        node.declare_alive()
        wanted = [s for s in args.wait_for.split(",") if s]
        if wanted:
            node.wait_for_alive(wanted, timeout_s=30.0)
        print("waiting for the vehicle's pose" + ("" if args.no_wait_limits else ", its limits")
              + ("" if args.no_wait_armed else " and for it to be armed"), flush=True)
        while not stop.is_set() and (poses.fresh() is None or not (
                args.no_wait_armed or ((st := status.fresh()) is not None and st.armed))
                or not (args.no_wait_limits or limits.latest is not None)):
            stop.wait(0.05)
        if stop.is_set():
            return 0
        start = poses.latest
        assert start is not None
        scenario = place_scenario(scenario, (start.x_m, start.y_m, start.theta_rad))
        if args.placed_out is not None:
            args.placed_out.write_text(yaml.safe_dump(scenario_to_mapping(scenario)))
        print(f"placed {scenario.name} at the vehicle's pose ({start.x_m:.2f}, "
              f"{start.y_m:.2f}, {start.theta_rad:.3f}); target {scenario.target}", flush=True)
        world = build_world([scenario])
        goal = msgs.Goal(stamp_s=time.time(), seq=0, x_m=scenario.target[0],
                         y_m=scenario.target[1], radius_m=scenario.target[2])
        # The autopilot drives: no plant, so no applied commands (a contact is a collision).
        state = dataclasses.replace(initial_state(world, window_ticks=max(1, round(1 / period))),
                                    actuated=None)
        missed = stale_stops = pose_stale = 0
        tick = 0
        pose_arr = np.array([[start.x_m, start.y_m, start.theta_rad]])
        pub["events"].publish(msgs.WorldEvent(
            stamp_s=time.time(), seq=0, tick=0, kind="started",
            detail=f"{scenario.name} placed at ({start.x_m:.3f}, {start.y_m:.3f}, "
                   f"{start.theta_rad:.4f})"))
        t0 = deadline = time.monotonic()
        while not stop.is_set():
            t, stamp = time.monotonic() - t0, time.time()
            pose = poses.fresh()
            if pose is None:  # no perception without a pose: the navigator stops
                pose_stale += 1
                if pose_stale == 1:
                    pub["events"].publish(msgs.WorldEvent(stamp_s=stamp, seq=0, tick=tick,
                                                          kind="stopped_stale",
                                                          detail="vehicle pose stale"))
            else:
                pose_stale = 0
                pose_arr = np.array([[pose.x_m, pose.y_m, pose.theta_rad]])
                state, obs = world_observe(world, dataclasses.replace(
                    state, tick=tick, pose=pose_arr), [rng], t_s=t)
                if not state.running[0]:
                    break
                if tick % 20 == 0:
                    pub["goal"].publish(goal)
                pub["clock"].publish(msgs.Clock(stamp_s=stamp, seq=0, tick=tick, t_s=t,
                                                dt_s=period, mode="mavlink"))
                world_io.publish_perception(pub, scenario, world, obs, t, tick, stamp,
                                            args.perception)
            cmd = cmds.fresh()
            if cmd is None and tick > 0:
                stale_stops += 1
            states = nav_states.drain()  # the navigator steps per pose, faster than us
            bits = 0
            for s in states:
                bits |= convert.event_bits(s.events)
            events = np.array([bits])
            ok = np.array([all(s.stability_ok for s in states)])
            command = np.array([[cmd.v_m_s, cmd.w_rad_s]]) if cmd is not None else np.zeros((1, 2))
            state = account_commands(state, TickCommands(command, events, ok))
            tick += 1
            node.publish_stats(stamp)
            deadline += period
            if time.monotonic() - deadline > period:  # a scheduling hiccup: skip ahead
                missed += 1
                deadline = time.monotonic() + period
            stop.wait(max(0.0, deadline - time.monotonic()))

        t, stamp = time.monotonic() - t0, time.time()
        name = "stopped" if state.running[0] else OUTCOMES[int(state.outcome[0])]
        pub["events"].publish(msgs.WorldEvent(stamp_s=stamp, seq=0, tick=tick, kind=name))
        pub["result"].publish(world_io.run_result(state.metrics, name, t, pose_arr[0],
                                                  args.seed, stamp, missed, stale_stops))
        node.publish_stats(stamp, force=True)
        stop.wait(timeout=30.0)  # stay on the bus so late subscribers see the result
    return 0


def _latency(node: transport.Node, cmd: msgs.CmdVel) -> None:
    """Telemetry arrival at the bridge -> command back here (the navigator stamps its command
    with the pose's stamp; both are this host's wall clock on loopback)."""
    with node.counters.lock:
        node.counters.add_latency("pose->cmd_vel", 1e3 * (time.time() - cmd.stamp_s))


if __name__ == "__main__":
    raise SystemExit(main())
