"""`lcnav-world`: the world and perception simulator as a process (SPEC §5).

Per tick k it observes the world (collision / reached / timeout), publishes clock, pose,
truth, a scan and, under `truth` perception, the obstacles the navigator sees; then it takes
the command answering tick k and integrates it. The tick's maths are lcnav_core.sim's, so a
lockstep run equals `lcnav sim` on the same scenario and seed.

Lockstep: waits for the cmd_vel of tick k (a timeout counts a miss and stops the robot for
that tick). Real time: steps on the wall clock at --rate; a command older than the cmd_vel
stale timeout means stop.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from lcnav_core.metrics import MetricsAccumulator
from lcnav_core.sim import COLLISION, OUTCOMES, REACHED, RUNNING, build_world, integrate, observe
from lcnav_core.world import take_scan
from services import convert, transport
from services import messages as msgs
from services.service import parse, service_parser, stop_event


def main(argv: Sequence[str] | None = None) -> int:
    parser = service_parser("world", __doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    parser.add_argument("--perception", choices=("truth", "estimated"), default="truth",
                        help="truth: publish the discovered true ellipses as obstacles; "
                        "estimated: leave obstacles to lcnav-estimator")
    parser.add_argument("--rate", type=float, default=None,
                        help="real-time tick rate in Hz (default 1/dt of the scenario)")
    parser.add_argument("--wait-for", default="", help="comma-separated services that must be "
                        "alive before tick 0 (e.g. navigator,estimator,logger)")
    parser.add_argument("--cmd-timeout", type=float, default=2.0,
                        help="lockstep: seconds to wait for the command of a tick (a miss)")
    args, scenario = parse(parser, argv)
    assert scenario is not None
    stop = stop_event()
    world = build_world([scenario])
    dt = scenario.navigator.dt_s
    period = 1.0 / args.rate if args.rate else dt
    sensor = scenario.sensor
    rng = np.random.default_rng([args.seed, 1])  # the stream lcnav_core.sim uses
    lockstep = args.mode == "lockstep"

    with transport.open_node(transport.config_from_args(args), args.robot, "world") as node:
        pub = {name: node.publisher(name) for name in
               ("clock", "pose", "truth", "scan", "obstacles", "goal", "events", "result")}
        nav_states = node.subscribe("nav_state", queue_size=256)
        cmds = node.subscribe("cmd_vel", queue_size=256)
        node.declare_alive()
        wanted = [s for s in args.wait_for.split(",") if s]
        if wanted:
            node.wait_for_alive(wanted, timeout_s=30.0)
        goal = msgs.Goal(stamp_s=0.0, seq=0, x_m=scenario.target[0], y_m=scenario.target[1],
                         radius_m=scenario.target[2])

        pose = world.starts.copy()
        actuated = np.zeros((1, 2))
        discovered = np.zeros(world.truth_valid.shape, dtype=bool)
        acc = MetricsAccumulator.zeros(1)
        missed = stale_stops = 0
        outcome = RUNNING
        tick = 0
        t0_wall = time.monotonic()
        pub["events"].publish(msgs.WorldEvent(stamp_s=0.0, seq=0, tick=0, kind="started",
                                              detail=scenario.name))
        while not stop.is_set():
            t = tick * dt
            stamp = t if lockstep else time.time()
            obs = observe(world, pose, t, discovered)
            discovered = obs.discovered
            acc = acc.observe(pose, obs.clearance_m)
            outcome = int(obs.outcome[0])
            if outcome != RUNNING:
                break
            if tick % 20 == 0:  # 1 Hz, so late joiners get them; truth every tick if it moves
                pub["goal"].publish(goal)
            pub["clock"].publish(msgs.Clock(stamp_s=stamp, seq=0, tick=tick, t_s=t, dt_s=dt,
                                            mode=args.mode))
            pub["pose"].publish(msgs.Pose(
                stamp_s=stamp, seq=0, tick=tick, x_m=float(pose[0, 0]), y_m=float(pose[0, 1]),
                theta_rad=float(pose[0, 2]), v_m_s=float(actuated[0, 0]),
                w_rad_s=float(actuated[0, 1])))
            if world.movers or tick % 20 == 0:
                pub["truth"].publish(convert.truth_msg(scenario, obs.truth, obs.truth_velocity,
                                                       tick, stamp))
            scan = take_scan(pose[0], t, obs.shapes, sensor, rng)
            pub["scan"].publish(convert.scan_to_msg(scan, tick, stamp, sensor.angle_min_rad,
                                                    sensor.angle_increment_rad))
            if args.perception == "truth":
                view = obs.truth_view(world)
                tracks = tuple(convert.track_msg(view.ids[0, i], view.ellipses[0, i],
                                                 view.velocity[0, i], last_seen_s=t)
                               for i in np.nonzero(view.valid[0])[0])
                pub["obstacles"].publish(msgs.Obstacles(stamp_s=stamp, seq=0, tick=tick,
                                                        source="truth", tracks=tracks))
            sent_wall = time.monotonic()

            if lockstep:
                cmd = _await_tick(cmds, tick, args.cmd_timeout, stop)
                if cmd is None:
                    missed += 1
                    pub["events"].publish(msgs.WorldEvent(stamp_s=stamp, seq=0, tick=tick,
                                                          kind="miss"))
            else:
                deadline = t0_wall + (tick + 1) * period
                while (remaining := deadline - time.monotonic()) > 0 and not stop.is_set():
                    got = cmds.get(timeout_s=remaining)
                    if got is not None:
                        _latency(node, "scan->cmd_vel", time.monotonic() - sent_wall,
                                 got.tick == tick)
                # Behind schedule the loop above does not run: the commands that arrived meanwhile
                # still count. The newest one drives, if it arrived within cmd_vel's stale timeout.
                cmds.drain()
                cmd = cmds.fresh()
                if cmd is None and tick > 0:
                    stale_stops += 1
                if time.monotonic() - deadline > period:  # a scheduling hiccup: skip ahead
                    missed += 1
            if lockstep and cmd is not None:
                _latency(node, "scan->cmd_vel", time.monotonic() - sent_wall, True)
            command = np.array([[cmd.v_m_s, cmd.w_rad_s]]) if cmd is not None else np.zeros((1, 2))
            state = (_nav_state_for(nav_states, cmd.tick, 0.05 if lockstep else 0.0)
                     if cmd is not None else None)
            events = np.array([convert.event_bits(state.events) if state else 0])
            ok = np.array([state.stability_ok if state else True])
            acc = acc.command(command, events, ok)
            pose, actuated = integrate(pose, command, actuated, world.robot, dt)
            tick += 1
            node.publish_stats(stamp)

        t = tick * dt
        stamp = t if lockstep else time.time()
        name = OUTCOMES[outcome] if outcome != RUNNING else "stopped"
        summary = acc.summary(0, t, outcome == REACHED, outcome == COLLISION)
        pub["events"].publish(msgs.WorldEvent(stamp_s=stamp, seq=0, tick=tick, kind=name))
        pub["result"].publish(msgs.RunResult(
            stamp_s=stamp, seq=0, outcome=name, I_v=summary["I_v"], I_w=summary["I_w"],  # type: ignore[arg-type]
            time_to_target_s=summary["time_to_target_s"], path_length_m=summary["path_length_m"],
            min_clearance_m=summary["min_clearance_m"], collisions=summary["collisions"],
            stability_violations=summary["stability_violations"], ticks=summary["ticks"],
            duration_s=t, final_pose=tuple(float(v) for v in pose[0]),  # type: ignore[arg-type]
            seed=args.seed, events=summary["events"], missed_ticks=missed,
            stale_stops=stale_stops))
        node.publish_stats(stamp, force=True)
        # Stay on the bus until stopped so late subscribers (the launcher) can see the result.
        stop.wait(timeout=30.0)
    return 0


def _await_tick(cmds: transport.Subscriber[msgs.CmdVel], tick: int, timeout_s: float,
                stop: object) -> msgs.CmdVel | None:
    """The command answering `tick`; older ones are skipped (a late answer to a missed tick)."""
    deadline = time.monotonic() + timeout_s
    while (remaining := deadline - time.monotonic()) > 0:
        cmd = cmds.get(timeout_s=min(remaining, 0.25))
        if cmd is not None and cmd.tick == tick:
            return cmd
        if getattr(stop, "is_set")():
            return None
    return None


def _nav_state_for(states: transport.Subscriber[msgs.NavState], tick: int,
                   wait_s: float) -> msgs.NavState | None:
    """The navigator's state for `tick`. It is published just before the tick's command, but
    Zenoh may hand the two topics to us on different threads, so wait briefly for it."""
    deadline = time.monotonic() + wait_s
    while True:
        for s in states.drain():
            if s.tick == tick:
                return s
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return None
        s = states.get(timeout_s=remaining)
        if s is not None and s.tick == tick:
            return s


def _latency(node: transport.Node, hop: str, seconds: float, answered: bool) -> None:
    if answered:
        with node.counters.lock:
            node.counters.add_latency(hop, 1e3 * seconds)


if __name__ == "__main__":
    raise SystemExit(main())
