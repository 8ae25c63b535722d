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

import argparse
import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from lcnav_core.scenario import Scenario, crowd_placement
from lcnav_core.world_tick import (
    OUTCOMES,
    Observation,
    TickCommands,
    WorldState,
    build_crowd,
    build_world,
    world_reset,
    world_tick,
)
from services.bus import convert, topics, transport
from services.bus import messages as msgs
from services.bus.world_io import publish_perception, run_result
from services.runner import NodeBase, Outputs, Received, Subscription, run_node
from services.service import parse, service_parser, stop_event

TOPICS_OUT = ("clock", "pose", "truth", "scan", "obstacles", "goal", "events", "result")


@dataclasses.dataclass(frozen=True)
class WorldSettings:
    """The world's flags (see --help): robots, sensor noise seed, perception, lockstep or real
    time, the real-time tick period (s), the lockstep command timeout (s), the services to
    wait for as (robot, service)."""

    robots: tuple[str, ...] = ("r1",)
    seed: int = 0
    perception: str = "truth"
    lockstep: bool = True
    period_s: float = 0.05
    cmd_timeout_s: float = 2.0
    wait_for: tuple[tuple[str, str], ...] = ()


@dataclasses.dataclass
class RobotState:
    """One robot's inputs and running figures inside the world."""

    name: str
    goal: msgs.Goal
    rng: np.random.Generator
    missed: int = 0
    stale_stops: int = 0
    finished: bool = False  # its outcome (or "stopped") and result are published
    cmds: dict[int, Received] = dataclasses.field(default_factory=dict)
    latest_cmd: Received | None = None
    nav_states: dict[int, msgs.NavState] = dataclasses.field(default_factory=dict)


class WorldNode(NodeBase):
    """The world's logic (services/runner.py): per tick k it observes, publishes, collects
    the command answering tick k (lockstep: each robot's, or a miss after ``cmd_timeout_s``;
    real time: the latest fresh one at the tick's deadline on the wall-clock grid) and steps
    the world."""

    service = "world"
    linger_s = 30.0  # stay on the bus until stopped so late subscribers see the result
    state: WorldState  # the world at tick k (lcnav_core.world_tick), from start() on
    obs: Observation  # what it looks like at tick k, each running robot's scan included

    def __init__(self, scenario: Scenario, settings: WorldSettings) -> None:
        self.scenario, self.settings = scenario, settings
        names = settings.robots
        if len(names) == 1:
            self.world, targets = build_world([scenario]), [scenario.target]
        else:
            starts, targets = crowd_placement(scenario, len(names))
            self.world = build_crowd(scenario, starts, targets)
        self.robots = [RobotState(
            name=r, goal=msgs.Goal(stamp_s=0.0, seq=0, x_m=targets[j][0], y_m=targets[j][1],
                                   radius_m=targets[j][2]),
            # Robot 0 draws from the stream lcnav_core.sim uses, so a lone robot matches it.
            rng=np.random.default_rng([settings.seed, 1] if j == 0 else [settings.seed, 1, j]))
            for j, r in enumerate(names)]
        self.subscriptions = tuple(Subscription(t, robot=r) for r in names
                                   for t in ("cmd_vel", "nav_state"))
        self.publications = tuple((t, r) for r in names for t in TOPICS_OUT)
        self.wait_for = settings.wait_for
        self.cmd_stale_s = topics.TOPICS["cmd_vel"].stale_s or 0.3
        self.dt = scenario.navigator.dt_s
        self.done = False

    # -- the simulation: one method per tick, the rest is messages and scheduling ----------

    def _simulate(self, commands: list[tuple[np.ndarray, msgs.NavState | None]] | None) -> None:
        """One tick of lcnav_core.world_tick (``None``: reset to tick 0): each running robot's
        command with what its navigator reported of it (an ended one gets an unreported
        stop) into the metrics, the plant, and the world observed and scanned at the new tick
        (the outcome of a run that ends on it included)."""
        rngs = [r.rng for r in self.robots]
        if commands is None:
            self.state, self.obs = world_reset(self.world, rngs)
            return
        reports = [convert.tick_commands(commands[j][0], commands[j][1]) if j in self.active
                   else TickCommands.unreported(np.zeros((1, 2)))
                   for j in range(len(self.robots))]
        self.state, self.obs = world_tick(self.world, self.state, TickCommands.concat(reports),
                                          rngs)

    @property
    def tick(self) -> int:
        return self.state.tick

    # -- per tick ------------------------------------------------------------------------------

    def _stamp(self, now_s: float) -> float:
        return self.tick * self.dt if self.settings.lockstep else now_s

    def _begin_tick(self, now_s: float, out: Outputs) -> None:
        """After the simulation: results of robots that ended, tick k published; or the end."""
        for j in np.nonzero(self.state.ended_now)[0].tolist():
            self._finish_robot(j, now_s, out)
        self.active: list[int] = np.nonzero(self.state.running)[0].tolist()
        if not self.active:
            self._end(now_s, out)
            return
        stamp = self._stamp(now_s)
        for j in self.active:
            self._publish_tick(j, stamp, out.publishers(self.robots[j].name))
        self.sent_s = now_s
        for r in self.robots:  # a late answer to an earlier tick never drives
            r.cmds = {k: c for k, c in r.cmds.items() if k >= self.tick}
            r.nav_states = {k: s for k, s in r.nav_states.items() if k >= self.tick}

    def _publish_tick(self, j: int, stamp: float, pub: Any) -> None:
        """Everything robot j's navigator and the observers need for tick k."""
        r, tick, t = self.robots[j], self.tick, self.tick * self.dt
        pose, actuated = self.state.pose, self.state.actuated
        assert actuated is not None  # this world drives the plant
        if tick % 20 == 0:  # 1 Hz, so late joiners get it
            pub["goal"].publish(r.goal)
        mode = "lockstep" if self.settings.lockstep else "realtime"
        # from_dict: validated in one conversion (services/bus/convert.py says why)
        pub["clock"].publish(msgs.Clock.from_dict({"stamp_s": stamp, "seq": 0, "tick": tick,
                                                   "t_s": t, "dt_s": self.dt, "mode": mode}))
        x, y, theta = pose[j].tolist()
        v, w = actuated[j].tolist()
        pub["pose"].publish(msgs.Pose.from_dict({
            "stamp_s": stamp, "seq": 0, "tick": tick, "x_m": x, "y_m": y, "theta_rad": theta,
            "v_m_s": v, "w_rad_s": w}))
        # Static truth is republished at 1 Hz for late joiners; moving truth every tick.
        publish_perception(pub, self.scenario, self.world, self.obs, t, tick, stamp,
                           self.settings.perception, row=j,
                           with_truth=bool(self.world.movers) or tick % 20 == 0)

    def _answered(self, now_s: float) -> bool:
        """Lockstep: every robot has its command of tick k and the navigator's state of it,
        or has waited ``cmd_timeout_s`` for them. Real time: the tick's deadline is past."""
        if not self.settings.lockstep:
            return now_s >= self.deadline(self.tick)
        timeout = self.settings.cmd_timeout_s
        for j in self.active:
            r = self.robots[j]
            cmd = r.cmds.get(self.tick)
            if cmd is None and now_s < self.sent_s + timeout:
                return False
            # The state is published just before the command, but Zenoh may hand the two
            # topics over on different threads: wait as long for it, so the metrics stay
            # those of `lcnav sim` even under load.
            if (cmd is not None and self.tick not in r.nav_states
                    and now_s < cmd.arrived_s + timeout):
                return False
        return True

    def deadline(self, tick: int) -> float:
        """Real time: when tick ``tick``'s command is taken (the wall-clock tick grid)."""
        return self.t0 + (tick + 1) * self.settings.period_s

    def _wake_at(self) -> float | None:
        if self.done:
            return None
        if not self.settings.lockstep:
            return self.deadline(self.tick)
        timeout, times = self.settings.cmd_timeout_s, []
        for j in self.active:
            r = self.robots[j]
            cmd = r.cmds.get(self.tick)
            times.append(self.sent_s + timeout if cmd is None else cmd.arrived_s + timeout)
        return min(times)

    def _commands(self, now_s: float, out: Outputs) -> list[tuple[np.ndarray,
                                                                   msgs.NavState | None]]:
        """Each robot's command of tick k (a stop if none) and the navigator's state of it."""
        commands: list[tuple[np.ndarray, msgs.NavState | None]] = []
        stamp = self._stamp(now_s)
        for r in self.robots:
            got = r.cmds.get(self.tick) if self.settings.lockstep else self._fresh_cmd(r, now_s)
            if got is None and not r.finished:
                if self.settings.lockstep:
                    r.missed += 1
                    out.publish("events", msgs.WorldEvent(stamp_s=stamp, seq=0, tick=self.tick,
                                                          kind="miss"), r.name)
                elif self.tick > 0:
                    r.stale_stops += 1
            cmd: msgs.CmdVel | None = got.msg if got is not None else None
            command = (np.array([[cmd.v_m_s, cmd.w_rad_s]]) if cmd is not None
                       else np.zeros((1, 2)))
            commands.append((command, r.nav_states.get(cmd.tick) if cmd is not None else None))
        if not self.settings.lockstep and now_s - self.deadline(self.tick) > \
                self.settings.period_s:  # a scheduling hiccup
            for j in self.active:
                self.robots[j].missed += 1
        return commands

    def _fresh_cmd(self, r: RobotState, now_s: float) -> Received | None:
        """Real time: the newest command, if within cmd_vel's stale timeout by arrival and by
        stamp (a command held up on the way answers an old pose; its stamp is that pose's
        wall time)."""
        c = r.latest_cmd
        if c is None or now_s - c.arrived_s > self.cmd_stale_s:
            return None
        return c if now_s - c.msg.stamp_s <= self.cmd_stale_s else None

    # -- the node ------------------------------------------------------------------------------

    def start(self, now_s: float) -> Outputs:
        out = Outputs()
        self.t0 = now_s
        for r in self.robots:
            out.publish("events", msgs.WorldEvent(stamp_s=0.0, seq=0, tick=0, kind="started",
                                                  detail=self.scenario.name), r.name)
        self._simulate(None)
        self._begin_tick(now_s, out)
        out.wake_at_s = self._wake_at()
        return out

    def step(self, now_s: float, inputs: Sequence[Received]) -> Outputs:
        out = Outputs()
        by_name = {r.name: r for r in self.robots}
        for item in inputs:
            r = by_name[item.robot]
            if item.topic == "nav_state":
                r.nav_states[item.msg.tick] = item.msg
                continue
            r.cmds[item.msg.tick], r.latest_cmd = item, item
            if item.msg.tick == self.tick and not self.done:
                out.latency_ms.append(("scan->cmd_vel", 1e3 * (item.arrived_s - self.sent_s)))
        # Real time behind schedule: tick after tick without waiting, each taking the newest
        # command there is; lockstep: one tick per complete set of answers.
        while not self.done and self._answered(now_s):
            self._simulate(self._commands(now_s, out))
            self._begin_tick(now_s, out)
        out.wake_at_s = self._wake_at()
        out.done = self.done
        return out

    def _finish_robot(self, j: int, now_s: float, out: Outputs) -> None:
        """Publish robot j's outcome ("stopped" if it has none) and its RunResult."""
        r, state = self.robots[j], self.state
        t, stamp = self.tick * self.dt, self._stamp(now_s)
        name = "stopped" if state.running[j] else OUTCOMES[int(state.outcome[j])]
        out.publish("events", msgs.WorldEvent(stamp_s=stamp, seq=0, tick=self.tick, kind=name),
                    r.name)
        out.publish("result", run_result(state.metrics, name, t, state.pose[j],
                                         self.settings.seed, stamp, r.missed, r.stale_stops,
                                         row=j), r.name)
        r.finished = True

    def _end(self, now_s: float, out: Outputs) -> None:
        # No integration after this: the robot stands still. The signal trials
        # (benchmarks/bench_signals.py) time a shutdown's zero command from this wall time.
        out.log.append(f"lcnav-world: stopped integrating after tick {self.tick} at wall time "
                       f"{now_s:.6f}")
        for j, r in enumerate(self.robots):
            if not r.finished:  # stopped from outside before an outcome
                self._finish_robot(j, now_s, out)
        self.done = out.done = True

    def finish(self, now_s: float) -> Outputs:
        out = Outputs()
        if not self.done:
            self._end(now_s, out)
        return out


def build_parser() -> argparse.ArgumentParser:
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
    return parser


def settings_from_args(args: argparse.Namespace, scenario: Scenario) -> WorldSettings:
    wait_for = []
    for entry in filter(None, args.wait_for.split(",")):
        robot, _, service = entry.rpartition("/")
        wait_for.append((robot or args.robot, service))
    return WorldSettings(
        robots=tuple(r for r in args.robots.split(",") if r) or (args.robot,), seed=args.seed,
        perception=args.perception, lockstep=args.mode == "lockstep",
        period_s=1.0 / args.rate if args.rate else scenario.navigator.dt_s,
        cmd_timeout_s=args.cmd_timeout, wait_for=tuple(wait_for))


def main(argv: Sequence[str] | None = None) -> int:
    args, scenario = parse(build_parser(), argv)
    assert scenario is not None
    node = WorldNode(scenario, settings_from_args(args, scenario))
    return run_node(node, transport.config_from_args(args), args.robot, stop_event())


if __name__ == "__main__":
    raise SystemExit(main())
