"""`lcnav-navigator`: the reactive navigator (SPEC §3) as a process.

Lockstep: for each tick k it waits until it holds both the pose and the obstacles of tick k
(and, with estimated obstacles, the scan of tick k, which the safety layer checks near the
robot), steps lcnav_core's navigator and publishes nav_state, safety then cmd_vel (tick k).
Real time: it steps on every new pose with the latest obstacles and scan; when the obstacles go
stale it commands a stop instead of driving blind (nav_state.stop_reason says why), and when
the poses stop (none newer than pose's stale timeout) it commands a stop once (cmd_vel and
nav_state of tick -1, stop_reason "pose stale ..."), then waits for a pose: the consumer's own
command timeout (the world's, the MAVLink bridge's) holds the stop from there.

MAVLink mode (`--vehicle-limits`): the vehicle's own limits come from the bridge's
`vehicle_limits` message; the navigator plans with them (kinematic model, turning radius,
accelerations, the bridge's command timeout; v_max and w_max only ever lowered:
lcnav_core.placement.navigator_for_vehicle) and commands no motion before it has them.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from lcnav_core.navigator import (
    NavigatorParams,
    NavigatorState,
    Obstacles,
    Trace,
    navigator_step,
)
from lcnav_core.scenario import Scenario
from services.bus import convert, topics, transport
from services.bus import messages as msgs
from services.runner import NodeBase, Outputs, Received, Subscription, run_node
from services.service import parse, service_parser, stop_event


def _stamp_free(m: msgs.Message) -> dict[str, object]:
    """A message's content without its stamp and sequence number."""
    return {k: v for k, v in m.to_dict().items() if k not in ("stamp_s", "seq")}


def stop_state(tick: int, stamp_s: float, reason: str) -> msgs.NavState:
    """The nav_state of a stop commanded without a navigator step (no pose to step from)."""
    return msgs.NavState(
        stamp_s=stamp_s, seq=0, tick=tick, controller="stopped", avoided_id=-1, direction=0,
        phase="none", theta_d_rad=0.0, theta_e_rad=0.0, v_nominal_m_s=0.0, w_nominal_rad_s=0.0,
        v_m_s=0.0, w_rad_s=0.0, G_v=0.0, G_w=0.0, T_s=0.0, V=0.0, stability_ok=True,
        stop_reason=reason)


class NavigatorNode(NodeBase):
    """The navigator service's logic, without transport or clock (services/runner.py).

    ``params``: the navigator's parameters (in MAVLink mode the base the vehicle's limits
    tighten); ``sigma_m``: the range noise of the scans (their points guard the robot under
    estimated perception); ``lockstep``: match inputs by tick, else serve the newest pose with
    fresh inputs; ``vehicle_limits``: plan with the bridge's vehicle_limits, no motion before;
    ``scans``: read the scans (estimated obstacles need them; under truth perception they are
    never used, and not reading them spares a message and its decoding every tick).
    """

    service = "navigator"
    publications = (("nav_state", None), ("safety", None), ("cmd_vel", None))

    def __init__(self, params: NavigatorParams, sigma_m: float, *, lockstep: bool,
                 vehicle_limits: bool = False, scans: bool = True) -> None:
        self.base = self.params = params
        self.sigma_m = sigma_m
        self.lockstep = lockstep
        self.wants_limits = vehicle_limits
        # The goal also wakes the node: it may arrive after the pose and obstacles of tick 0
        # (another topic, another Zenoh thread), and then nothing else would answer tick 0.
        self.scans = scans
        self.subscriptions = tuple(Subscription(t) for t in (
            "goal", "pose", "obstacles", *(("scan",) if scans else ()),
            *(("vehicle_limits",) if vehicle_limits else ())))
        self.obstacles_stale_s = topics.TOPICS["obstacles"].stale_s or 0.5
        self.scan_stale_s = topics.TOPICS["scan"].stale_s or 0.5
        self.pose_stale_s = topics.TOPICS["pose"].stale_s or 0.5
        self.state = NavigatorState.initial(1)
        self.goal: msgs.Goal | None = None
        self.limits: msgs.VehicleLimits | None = None
        self.applied: msgs.VehicleLimits | None = None
        self.by_tick: dict[str, dict[int, msgs.Message]] = {"pose": {}, "obstacles": {},
                                                            "scan": {}}
        self.latest: dict[str, Received] = {}
        self.pose_stop_sent = False

    @classmethod
    def from_args(cls, args: argparse.Namespace, scenario: Scenario) -> NavigatorNode:
        params = dataclasses.replace(scenario.navigator, adaptive=not args.no_af,
                                     safety=not args.no_safety)
        return cls(params, scenario.sensor.sigma_m, lockstep=args.mode == "lockstep",
                   vehicle_limits=args.vehicle_limits, scans=args.perception != "truth")

    def step(self, now_s: float, inputs: Sequence[Received]) -> Outputs:
        out = Outputs()
        if self.lockstep:
            for r in inputs:  # one at a time: each input may complete a tick
                self._take(r, out)
                self._serve_lockstep(out)
            return out
        for r in inputs:
            self._take(r, out)
        poses = [r for r in inputs if r.topic == "pose"]
        if poses:
            # Serve the newest pose only: after falling behind (load, a pause) a backlog of
            # old poses must not be answered one by one, each answer already late.
            self.pose_stop_sent = False
            self._serve_realtime(now_s, poses[-1].msg, out)
        elif "pose" in self.latest and not self.pose_stop_sent and (
                now_s - self.latest["pose"].arrived_s > self.pose_stale_s):
            self._stop_on_stale_pose(now_s, out)
        if "pose" in self.latest and not self.pose_stop_sent:
            out.wake_at_s = self.latest["pose"].arrived_s + self.pose_stale_s + 1e-3
        return out

    def _take(self, r: Received, out: Outputs) -> None:
        if r.topic == "obstacles" and not self.scans and r.msg.source != "truth":
            # Estimated obstacles need the scans' guard, which this navigator does not read:
            # never drive on them (lockstep: the world misses the tick; real time: stale).
            out.drops.append(("obstacles", "obstacles: estimated, but the navigator reads no "
                              "scans (--perception truth)"))
            return
        if r.topic == "goal":
            self.goal = r.msg
        elif r.topic == "vehicle_limits":
            self.limits = r.msg
        else:
            self.latest[r.topic] = r
            if self.lockstep:
                self.by_tick[r.topic][r.msg.tick] = r.msg

    def _serve_lockstep(self, out: Outputs) -> None:
        if self.goal is None:
            return
        poses, seen, scans = (self.by_tick[k] for k in ("pose", "obstacles", "scan"))
        ready = sorted(k for k in set(poses) & set(seen)
                       if seen[k].source == "truth" or k in scans)  # type: ignore[attr-defined]
        if not ready:
            return
        tick = ready[-1]
        self._serve(tick, poses[tick], seen[tick], scans.get(tick), "", out)  # type: ignore[arg-type]

    def _serve_realtime(self, now_s: float, pose: msgs.Pose, out: Outputs) -> None:
        if self.goal is None:
            return
        obstacles = self._fresh("obstacles", now_s, self.obstacles_stale_s)
        # Stale by arrival, or by stamp (the wall time of the scan they come from): a set held
        # up on the way must not pass for fresh.
        if obstacles is not None and now_s - obstacles.stamp_s > self.obstacles_stale_s:
            obstacles = None
        stop_reason = "" if obstacles is not None else (
            f"obstacles stale (none newer than {self.obstacles_stale_s:g} s)")
        self._serve(pose.tick, pose, obstacles, self._fresh("scan", now_s, self.scan_stale_s),
                    stop_reason, out)

    def _fresh(self, topic: str, now_s: float, stale_s: float) -> Any:
        r = self.latest.get(topic)
        return r.msg if r is not None and now_s - r.arrived_s <= stale_s else None

    def _stop_on_stale_pose(self, now_s: float, out: Outputs) -> None:
        """No pose newer than its stale timeout: command a stop once (no drive on a lost
        position); the next pose re-arms it."""
        self.pose_stop_sent = True
        reason = f"pose stale (none newer than {self.pose_stale_s:g} s)"
        out.publish("nav_state", stop_state(-1, now_s, reason))
        out.publish("cmd_vel", msgs.CmdVel(stamp_s=now_s, seq=0, tick=-1, v_m_s=0.0,
                                           w_rad_s=0.0))

    def _apply_limits(self, out: Outputs) -> str:
        """Plan with the vehicle's latest limits; the stop reason while none came ("")."""
        limits = self.limits
        if limits is not None and (self.applied is None
                                   or _stamp_free(limits) != _stamp_free(self.applied)):
            p = self.params = convert.navigator_params_for(self.base, limits)
            self.applied = limits
            out.log.append(
                f"vehicle limits: {limits.kinematic}, r_min {p.r_min_m:g} m, v_max "
                f"{p.v_max_m_s:g} m/s, w_max {p.w_max_rad_s:.4g} rad/s, accel "
                f"{p.accel_max_m_s2:g}, decel {p.decel_max_m_s2:g} m/s^2, command timeout "
                f"{p.command_timeout_s:g} s")
        return "" if self.applied is not None else (
            "waiting for the vehicle's limits (vehicle_limits)")

    def _serve(self, tick: int, pose: msgs.Pose, obstacles: msgs.Obstacles | None,
               scan: msgs.Scan | None, stop_reason: str, out: Outputs) -> None:
        """One navigator step answering ``tick``; a stop (old state kept) if ``stop_reason``."""
        assert self.goal is not None
        if self.wants_limits:
            waiting = self._apply_limits(out)
            stop_reason = stop_reason or waiting
        # Forget what is older than the tick served: a late message never drives the robot.
        for k in self.by_tick:
            self.by_tick[k] = {t: m for t, m in self.by_tick[k].items() if t > tick}
        command, new_state, trace = self._navigate(pose, obstacles, scan)
        if stop_reason:
            command = np.zeros((1, 2))  # never drive blind; keep the old state
        else:
            self.state = new_state
        stamp = pose.stamp_s
        out.publish("nav_state", convert.nav_state_msg(trace, tick, stamp, stop_reason))
        out.publish("safety", convert.safety_msg(trace, command, tick, stamp))
        v, w = command[0].tolist()
        out.publish("cmd_vel", msgs.CmdVel.from_dict({"stamp_s": stamp, "seq": 0, "tick": tick,
                                                      "v_m_s": v, "w_rad_s": w}))

    def _navigate(self, pose: msgs.Pose, obstacles: msgs.Obstacles | None,
                  scan: msgs.Scan | None) -> tuple[np.ndarray, NavigatorState, Trace]:
        """lcnav_core's navigator step on the messages (batch of one)."""
        assert self.goal is not None
        pose_arr = np.array([[pose.x_m, pose.y_m, pose.theta_rad]])
        target = np.array([[self.goal.x_m, self.goal.y_m, self.goal.radius_m]])
        view = (convert.obstacles_to_core(obstacles) if obstacles is not None
                else Obstacles.none(1))
        # The raw scan guards what estimated ellipses miss (truth ellipses hold the shapes,
        # and `lcnav sim` gives none there: the lockstep run stays equal to it).
        points = valid = None
        if scan is not None and obstacles is not None and obstacles.source == "estimated":
            points = convert.scan_from_msg(scan, self.sigma_m).points_world()[None]
            valid = np.ones(points.shape[:2], dtype=bool)
        return navigator_step(self.state, pose_arr, view, target, self.params,
                              scan_points=points, scan_valid=valid)


def main(argv: Sequence[str] | None = None) -> int:
    parser = service_parser("navigator", __doc__.split("\n\n")[0])
    parser.add_argument("--no-af", action="store_true", help="turn the adaptive function off")
    parser.add_argument("--no-safety", action="store_true", help="turn the safety mode off")
    parser.add_argument("--perception", choices=("truth", "estimated"), default="estimated",
                        help="truth: the obstacles are the world's true ellipses and the scans "
                        "are not read (they are never used then); estimated (default): the "
                        "scans are read too, their points near the robot guard what estimated "
                        "ellipses miss. Estimated obstacles under truth are refused (a counted "
                        "drop: no drive without the scans' guard)")
    parser.add_argument("--vehicle-limits", action="store_true",
                        help="MAVLink mode: plan with the vehicle's limits (the bridge's "
                        "vehicle_limits message) and command no motion before they arrive")
    args, scenario = parse(parser, argv)
    assert scenario is not None
    node = NavigatorNode.from_args(args, scenario)
    return run_node(node, transport.config_from_args(args), args.robot, stop_event())


if __name__ == "__main__":
    raise SystemExit(main())
