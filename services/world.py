"""`lcnav-world`: the world and perception simulator as a process (SPEC §5).

Per tick k it observes the world (collision / reached / timeout), publishes clock, pose,
truth, a scan and, under `truth` perception, the obstacles the navigator sees; then it takes
the command answering tick k and steps the world. The tick is lcnav_core.world_tick's, the one
`lcnav sim` steps too, so a lockstep run equals `lcnav sim` on the same scenario and seed.

Lockstep: waits for the cmd_vel of tick k (a timeout counts a miss and stops the robot for
that tick). Real time: steps on the wall clock at --rate; a command older than the cmd_vel
stale timeout means stop. With --robots r1,r2,... one world holds several robots, each on its
own topics `lcnav/<robot>/...` with its own navigator, and each sees the others as moving
obstacles through its sensor.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lcnav_core.scenario import Scenario, crowd_placement
from lcnav_core.world_tick import (
    OUTCOMES,
    Observation,
    TickCommands,
    WorldModel,
    WorldState,
    build_crowd,
    build_world,
    world_reset,
    world_tick,
)
from services import convert, transport
from services import messages as msgs
from services.service import parse, service_parser, stop_event
from services.world_io import publish_perception, run_result

TOPICS_OUT = ("clock", "pose", "truth", "scan", "obstacles", "goal", "events", "result")


@dataclass
class RobotIO:
    """One robot's topics and running figures inside the world."""

    name: str
    pub: dict[str, transport.Publisher[msgs.Message]]
    cmds: transport.Subscriber[msgs.CmdVel]
    nav_states: transport.Subscriber[msgs.NavState]
    goal: msgs.Goal
    rng: np.random.Generator
    missed: int = 0
    stale_stops: int = 0
    finished: bool = False  # its outcome (or "stopped") and result are published


def main(argv: Sequence[str] | None = None) -> int:
    parser = service_parser("world", __doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    parser.add_argument("--perception", choices=("truth", "estimated"), default="truth",
                        help="truth: publish the discovered true ellipses as obstacles; "
                        "estimated: leave obstacles to lcnav-estimator")
    parser.add_argument("--rate", type=float, default=None,
                        help="real-time tick rate in Hz (default 1/dt of the scenario)")
    parser.add_argument("--robots", default="",
                        help="comma-separated robot names for several robots in one world "
                        "(default: just --robot); starts and targets are placed antipodally")
    parser.add_argument("--wait-for", default="", help="comma-separated services that must be "
                        "alive before tick 0, as SERVICE or ROBOT/SERVICE")
    parser.add_argument("--cmd-timeout", type=float, default=2.0,
                        help="lockstep: seconds to wait for the command of a tick (a miss)")
    args, scenario = parse(parser, argv)
    assert scenario is not None
    stop = stop_event()
    names = [r for r in args.robots.split(",") if r] or [args.robot]
    if len(names) == 1:
        world = build_world([scenario])
        targets = [scenario.target]
    else:
        starts, targets = crowd_placement(scenario, len(names))
        world = build_crowd(scenario, starts, targets)
    dt = scenario.navigator.dt_s
    period = 1.0 / args.rate if args.rate else dt
    lockstep = args.mode == "lockstep"

    with transport.open_node(transport.config_from_args(args), args.robot, "world") as node:
        robots = [RobotIO(
            name=r, pub={t: node.publisher(t, robot=r) for t in TOPICS_OUT},
            cmds=node.subscribe("cmd_vel", robot=r, queue_size=256),
            nav_states=node.subscribe("nav_state", robot=r, queue_size=256),
            goal=msgs.Goal(stamp_s=0.0, seq=0, x_m=targets[j][0], y_m=targets[j][1],
                           radius_m=targets[j][2]),
            # Robot 0 draws from the stream lcnav_core.sim uses, so a lone robot matches it.
            rng=np.random.default_rng([args.seed, 1] if j == 0 else [args.seed, 1, j]))
            for j, r in enumerate(names)]
        node.declare_alive()
        for entry in filter(None, args.wait_for.split(",")):
            robot, _, service = entry.rpartition("/")
            transport.wait_for_alive(node.session, robot or args.robot, [service], 30.0)

        rngs = [r.rng for r in robots]
        state, obs = world_reset(world, rngs)
        t0_wall = time.monotonic()
        for r in robots:
            r.pub["events"].publish(msgs.WorldEvent(stamp_s=0.0, seq=0, tick=0, kind="started",
                                                    detail=scenario.name))
        while not stop.is_set():
            tick = state.tick
            t = tick * dt
            stamp = t if lockstep else time.time()
            for ended in np.nonzero(state.ended_now)[0].tolist():
                _finish(robots[ended], state, ended, dt, lockstep, args.seed)
            active: list[int] = np.nonzero(state.running)[0].tolist()
            if not active:
                break
            for j in active:
                _publish_tick(robots[j], j, t, stamp, state, obs, world, scenario, args.mode,
                              args.perception)
            sent_wall = time.monotonic()

            command = np.zeros((len(robots), 2))
            reports = [TickCommands.unreported(command[j:j + 1]) for j in range(len(robots))]
            deadline = t0_wall + (tick + 1) * period
            for j in active:
                r = robots[j]
                if lockstep:
                    cmd = _await_tick(r.cmds, tick, args.cmd_timeout, stop)
                    if cmd is None:
                        r.missed += 1
                        r.pub["events"].publish(msgs.WorldEvent(stamp_s=stamp, seq=0, tick=tick,
                                                                kind="miss"))
                    else:
                        _latency(node, "scan->cmd_vel", time.monotonic() - sent_wall)
                else:
                    remaining = deadline - time.monotonic()
                    if remaining > 0:
                        try:
                            r.cmds.wait_for(lambda m, k=tick: m.tick == k, timeout_s=remaining)
                            _latency(node, "scan->cmd_vel", time.monotonic() - sent_wall)
                        except transport.TransportError:
                            pass  # no answer this tick: the last fresh command, or a stop
                    # Behind schedule there is no wait: the commands that arrived meanwhile
                    # still count. The newest drives, if within cmd_vel's stale timeout.
                    r.cmds.drain()
                    cmd = r.cmds.fresh()
                    # Fresh on arrival is not enough: a command held up on the way (a stalled
                    # link, a backlog) answers an old pose. Its stamp is that pose's wall time.
                    if cmd is not None and time.time() - cmd.stamp_s > (r.cmds.stale_s or 0.3):
                        cmd = None
                    if cmd is None and tick > 0:
                        r.stale_stops += 1
                if cmd is not None:
                    command[j] = (cmd.v_m_s, cmd.w_rad_s)
                # Lockstep waits as long as for the command, so the metrics stay those of
                # `lcnav sim` even under load; real time takes what is there.
                nav = (_nav_state_for(r.nav_states, cmd.tick,
                                      args.cmd_timeout if lockstep else 0.0)
                       if cmd is not None else None)
                reports[j] = convert.tick_commands(command[j:j + 1], nav)
            if not lockstep:
                if (remaining := deadline - time.monotonic()) > 0:
                    stop.wait(remaining)  # every robot answered early: hold the tick grid
                if time.monotonic() - deadline > period:  # a scheduling hiccup
                    for j in active:
                        robots[j].missed += 1
            state, obs = world_tick(world, state, TickCommands.concat(reports), rngs)
            node.publish_stats(stamp)

        # No integration after this line: the robot stands still. The signal trials
        # (benchmarks/bench_signals.py) time a shutdown's zero command from this wall time.
        print(f"lcnav-world: stopped integrating after tick {state.tick} at wall time "
              f"{time.time():.6f}", flush=True)
        for j, r in enumerate(robots):
            if not r.finished:  # stopped from outside (or ended on the last tick stepped)
                _finish(r, state, j, dt, lockstep, args.seed)
        node.publish_stats(time.time(), force=True)
        # Stay on the bus until stopped so late subscribers (the launcher) can see the result.
        stop.wait(timeout=30.0)
    return 0


def _publish_tick(r: RobotIO, j: int, t: float, stamp: float, state: WorldState,
                  obs: Observation, world: WorldModel, scenario: Scenario, mode: str,
                  perception: str) -> None:
    """Everything robot j's navigator and the observers need for tick k."""
    tick, pose, actuated = state.tick, state.pose, state.actuated
    assert actuated is not None  # this world drives the plant
    if tick % 20 == 0:  # 1 Hz, so late joiners get it
        r.pub["goal"].publish(r.goal)
    r.pub["clock"].publish(msgs.Clock(stamp_s=stamp, seq=0, tick=tick, t_s=t,
                                      dt_s=world.dt_s, mode=mode))  # type: ignore[arg-type]
    r.pub["pose"].publish(msgs.Pose(
        stamp_s=stamp, seq=0, tick=tick, x_m=float(pose[j, 0]), y_m=float(pose[j, 1]),
        theta_rad=float(pose[j, 2]), v_m_s=float(actuated[j, 0]), w_rad_s=float(actuated[j, 1])))
    # Static truth is republished at 1 Hz for late joiners; moving truth every tick.
    publish_perception(r.pub, scenario, world, obs, t, tick, stamp, perception, row=j,
                       with_truth=bool(world.movers) or tick % 20 == 0)


def _finish(r: RobotIO, state: WorldState, j: int, dt: float, lockstep: bool,
            seed: int) -> None:
    """Publish robot r's (row j's) outcome, "stopped" if it has none, and its RunResult."""
    t = state.tick * dt
    stamp = t if lockstep else time.time()
    name = "stopped" if state.running[j] else OUTCOMES[int(state.outcome[j])]
    r.pub["events"].publish(msgs.WorldEvent(stamp_s=stamp, seq=0, tick=state.tick, kind=name))
    r.pub["result"].publish(run_result(state.metrics, name, t, state.pose[j], seed, stamp,
                                       r.missed, r.stale_stops, row=j))
    r.finished = True


def _await_tick(cmds: transport.Subscriber[msgs.CmdVel], tick: int, timeout_s: float,
                stop: threading.Event) -> msgs.CmdVel | None:
    """The command answering `tick`; older ones are skipped (a late answer to a missed tick)."""
    deadline = time.monotonic() + timeout_s
    while (remaining := deadline - time.monotonic()) > 0:
        # SIGTERM's handler runs inside this wait, which then resumes: look every 50 ms.
        cmd = cmds.get(timeout_s=min(remaining, 0.05))
        if cmd is not None and cmd.tick == tick:
            return cmd
        if stop.is_set():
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


def _latency(node: transport.Node, hop: str, seconds: float) -> None:
    with node.counters.lock:
        node.counters.add_latency(hop, 1e3 * seconds)


if __name__ == "__main__":
    raise SystemExit(main())
