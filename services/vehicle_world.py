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

import argparse
import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from lcnav_core.placement import place_scenario
from lcnav_core.scenario import Scenario, scenario_to_mapping
from lcnav_core.world_tick import (
    OUTCOMES,
    TickCommands,
    WorldModel,
    WorldState,
    account_commands,
    build_world,
    initial_state,
    world_observe,
)
from services.bus import convert, topics, transport, world_io
from services.bus import messages as msgs
from services.runner import IDLE_S, NodeBase, Outputs, Received, Subscription, run_node
from services.service import parse, service_parser, stop_event


@dataclasses.dataclass(frozen=True)
class VehicleWorldSettings:
    """The vehicle world's flags (see --help): sensor noise seed, perception, tick period (s),
    whether to wait for the vehicle to be armed and for its limits, where to write the placed
    scenario, the services to wait for."""

    seed: int = 0
    perception: str = "truth"
    period_s: float = 0.05
    wait_armed: bool = True
    wait_limits: bool = True
    placed_out: Path | None = None
    wait_for: tuple[str, ...] = ()


class VehicleWorldNode(NodeBase):
    """The vehicle world's logic (services/runner.py): it waits for the vehicle (pose, limits,
    armed), places the scenario at its pose, then every period observes the world around the
    latest fresh pose and publishes what the navigator perceives; a stale pose publishes no
    perception (the navigator's obstacles go stale: it stops)."""

    service = "world"
    subscriptions = tuple(Subscription(t) for t in
                          ("pose", "vehicle_status", "vehicle_limits", "nav_state", "cmd_vel"))
    publications = tuple((t, None) for t in
                         ("clock", "truth", "scan", "obstacles", "goal", "events", "result"))
    linger_s = 30.0  # stay on the bus so late subscribers see the result

    def __init__(self, scenario: Scenario, settings: VehicleWorldSettings, robot: str) -> None:
        self.scenario, self.settings = scenario, settings
        self.wait_for = tuple((robot, s) for s in settings.wait_for)
        self.rng = np.random.default_rng([settings.seed, 1])
        self.latest: dict[str, Received] = {}
        self.nav_states: list[msgs.NavState] = []
        self.world: WorldModel | None = None  # placed: running
        self.finished = False

    def start(self, now_s: float) -> Outputs:
        s = self.settings
        return Outputs(wake_at_s=now_s + IDLE_S, log=[
            "waiting for the vehicle's pose" + ("" if not s.wait_limits else ", its limits")
            + ("" if not s.wait_armed else " and for it to be armed")])

    def _fresh(self, topic: str, now_s: float) -> Any:
        r = self.latest.get(topic)
        stale_s = topics.TOPICS[topic].stale_s
        if r is None or (stale_s is not None and now_s - r.arrived_s > stale_s):
            return None
        return r.msg

    def step(self, now_s: float, inputs: Sequence[Received]) -> Outputs:
        out = Outputs()
        for r in inputs:
            self.latest[r.topic] = r
            if r.topic == "nav_state":
                self.nav_states.append(r.msg)
            elif r.topic == "cmd_vel":
                # Telemetry arrival at the bridge -> command back here (the navigator stamps
                # its command with the pose's stamp; both this host's wall clock on loopback).
                out.latency_ms.append(("pose->cmd_vel", 1e3 * (r.arrived_s - r.msg.stamp_s)))
        if self.finished:
            return out
        if self.world is None:
            if not self._vehicle_ready(now_s):
                out.wake_at_s = now_s + IDLE_S
                return out
            self._place(now_s, out)
        if now_s >= self.deadline:
            self._tick(now_s, out)
            self._schedule(now_s)
        out.wake_at_s = None if out.done else self.deadline
        return out

    def _vehicle_ready(self, now_s: float) -> bool:
        s = self.settings
        status = self._fresh("vehicle_status", now_s)
        return (self._fresh("pose", now_s) is not None
                and (not s.wait_armed or (status is not None and status.armed))
                and (not s.wait_limits or "vehicle_limits" in self.latest))

    def _place(self, now_s: float, out: Outputs) -> None:
        """The scenario placed at the vehicle's pose; the run starts."""
        start: msgs.Pose = self.latest["pose"].msg
        sc = self.scenario = place_scenario(self.scenario, (start.x_m, start.y_m,
                                                            start.theta_rad))
        if self.settings.placed_out is not None:
            out.files.append((self.settings.placed_out,
                              yaml.safe_dump(scenario_to_mapping(sc))))
        out.log.append(f"placed {sc.name} at the vehicle's pose ({start.x_m:.2f}, "
                       f"{start.y_m:.2f}, {start.theta_rad:.3f}); target {sc.target}")
        self.world = build_world([sc])
        self.goal = msgs.Goal(stamp_s=now_s, seq=0, x_m=sc.target[0], y_m=sc.target[1],
                              radius_m=sc.target[2])
        # The autopilot drives: no plant, so no applied commands (a contact is a collision).
        window = max(1, round(1 / self.settings.period_s))
        self.state: WorldState = dataclasses.replace(
            initial_state(self.world, window_ticks=window), actuated=None)
        self.missed = self.stale_stops = self.pose_stale = 0
        self.tick = 0
        self.pose_arr = np.array([[start.x_m, start.y_m, start.theta_rad]])
        self.nav_states.clear()
        out.publish("events", msgs.WorldEvent(
            stamp_s=now_s, seq=0, tick=0, kind="started",
            detail=f"{sc.name} placed at ({start.x_m:.3f}, {start.y_m:.3f}, "
                   f"{start.theta_rad:.4f})"))
        self.t0 = self.deadline = now_s

    def _schedule(self, now_s: float) -> None:
        period = self.settings.period_s
        self.deadline += period
        if now_s - self.deadline > period:  # a scheduling hiccup: skip ahead
            self.missed += 1
            self.deadline = now_s + period

    def _tick(self, now_s: float, out: Outputs) -> None:
        """One tick: perception around the latest fresh pose, the command's metrics."""
        assert self.world is not None
        t = now_s - self.t0
        pose = self._fresh("pose", now_s)
        if pose is None:  # no perception without a pose: the navigator stops
            self.pose_stale += 1
            if self.pose_stale == 1:
                out.publish("events", msgs.WorldEvent(stamp_s=now_s, seq=0, tick=self.tick,
                                                      kind="stopped_stale",
                                                      detail="vehicle pose stale"))
        else:
            self.pose_stale = 0
            self.pose_arr = np.array([[pose.x_m, pose.y_m, pose.theta_rad]])
            if not self._perceive(t, now_s, out):
                self._final(now_s, out)
                return
        cmd = self._fresh("cmd_vel", now_s)
        if cmd is None and self.tick > 0:
            self.stale_stops += 1
        states, self.nav_states = self.nav_states, []  # the navigator steps per pose
        bits = 0
        for s in states:
            bits |= convert.event_bits(s.events)
        ok = np.array([all(s.stability_ok for s in states)])
        command = (np.array([[cmd.v_m_s, cmd.w_rad_s]]) if cmd is not None
                   else np.zeros((1, 2)))
        self.state = account_commands(self.state, TickCommands(command, np.array([bits]), ok))
        self.tick += 1

    def _perceive(self, t: float, now_s: float, out: Outputs) -> bool:
        """Observe the world at the vehicle's pose and publish the perception; False once the
        run has an outcome (collision, reached, timeout)."""
        assert self.world is not None
        self.state, obs = world_observe(self.world, dataclasses.replace(
            self.state, tick=self.tick, pose=self.pose_arr), [self.rng], t_s=t)
        if not self.state.running[0]:
            return False
        if self.tick % 20 == 0:
            out.publish("goal", self.goal)
        out.publish("clock", msgs.Clock(stamp_s=now_s, seq=0, tick=self.tick, t_s=t,
                                        dt_s=self.settings.period_s, mode="mavlink"))
        world_io.publish_perception(out.publishers(), self.scenario, self.world, obs,  # type: ignore[arg-type]
                                    t, self.tick, now_s, self.settings.perception)
        return True

    def _final(self, now_s: float, out: Outputs) -> None:
        """The outcome (or "stopped") and the RunResult; the run is over."""
        t = now_s - self.t0
        name = "stopped" if self.state.running[0] else OUTCOMES[int(self.state.outcome[0])]
        out.publish("events", msgs.WorldEvent(stamp_s=now_s, seq=0, tick=self.tick, kind=name))
        out.publish("result", world_io.run_result(self.state.metrics, name, t, self.pose_arr[0],
                                                  self.settings.seed, now_s, self.missed,
                                                  self.stale_stops))
        self.finished = out.done = True

    def finish(self, now_s: float) -> Outputs:
        out = Outputs()
        if self.world is not None and not self.finished:  # stopped from outside
            self._final(now_s, out)
        return out


def build_parser() -> argparse.ArgumentParser:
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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args, scenario = parse(build_parser(), argv)
    assert scenario is not None
    settings = VehicleWorldSettings(
        seed=args.seed, perception=args.perception,
        period_s=1.0 / args.rate if args.rate else scenario.navigator.dt_s,
        wait_armed=not args.no_wait_armed, wait_limits=not args.no_wait_limits,
        placed_out=args.placed_out, wait_for=tuple(s for s in args.wait_for.split(",") if s))
    node = VehicleWorldNode(scenario, settings, args.robot)
    return run_node(node, transport.config_from_args(args), args.robot, stop_event())


if __name__ == "__main__":
    raise SystemExit(main())
