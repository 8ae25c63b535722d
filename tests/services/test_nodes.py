"""The service nodes' logic in process, without Zenoh (services/runner.py): each node is fed
made-up inputs at made-up times, and what it publishes is checked against lcnav_core's own
functions (the oracle) and the failsafes the services promise (a stale pose or stale obstacles
command a stop, a late lockstep input never drives, a missed tick stops the robot)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest

from lcnav_core.navigator import NavigatorParams, NavigatorState, navigator_step
from lcnav_core.perception import obstacles_from_tracks
from lcnav_core.scenario import load_scenario
from lcnav_core.sim import integrate
from lcnav_core.world_tick import build_world, world_reset, world_tick
from services.bus import convert
from services.bus import messages as msgs
from services.estimator import EstimatorNode
from services.mavlink.codec import EnuPose
from services.mavlink.link import LinkParams, LinkStatus, PoseSample
from services.mavlink_bridge import BridgeNode, BridgeSettings
from services.navigator import NavigatorNode, stop_state
from services.runner import NodeBase, Outputs, Received
from services.vehicle_world import VehicleWorldNode, VehicleWorldSettings
from services.world import WorldNode, WorldSettings

REPO = Path(__file__).resolve().parents[2]
PARAMS = NavigatorParams()
ELLIPSE = (2.0, 0.3, 0.6, 0.4, 0.2)


def pose(tick: int, stamp_s: float, x_m: float = 0.0) -> msgs.Pose:
    return msgs.Pose(stamp_s=stamp_s, seq=0, tick=tick, x_m=x_m, y_m=0.0, theta_rad=0.1,
                     v_m_s=0.0, w_rad_s=0.0)


def obstacles(tick: int, stamp_s: float, source: str = "truth") -> msgs.Obstacles:
    track = convert.track_msg(7, ELLIPSE, (0.0, 0.0), last_seen_s=stamp_s)
    return msgs.Obstacles(stamp_s=stamp_s, seq=0, tick=tick, source=source,  # type: ignore[arg-type]
                          tracks=(track,))


GOAL = msgs.Goal(stamp_s=0.0, seq=0, x_m=5.0, y_m=0.0, radius_m=0.2)


def feed(node: NavigatorNode, now_s: float, *items: tuple[str, msgs.Message]) -> Outputs:
    return node.step(now_s, [Received(t, m, now_s) for t, m in items])


def core_command(state: NavigatorState, x_m: float = 0.0) -> tuple[np.ndarray, NavigatorState]:
    """What lcnav_core's navigator commands at pose (x_m, 0, 0.1) among the one ellipse."""
    view = obstacles_from_tracks([[(7, ELLIPSE, (0.0, 0.0))]])
    command, new_state, _ = navigator_step(state, np.array([[x_m, 0.0, 0.1]]), view,
                                           np.array([[5.0, 0.0, 0.2]]), PARAMS)
    return command, new_state


def test_lockstep_answers_a_tick_once_pose_obstacles_and_goal_are_there() -> None:
    node = NavigatorNode(PARAMS, 0.01, lockstep=True)
    assert feed(node, 0.0, ("pose", pose(0, 0.0)), ("obstacles", obstacles(0, 0.0))).messages == []
    out = feed(node, 0.0, ("goal", GOAL))  # the goal, last, still completes tick 0
    assert [t for t, _, _ in out.messages] == ["nav_state", "safety", "cmd_vel"]
    want, state = core_command(NavigatorState.initial(1))
    (cmd,) = out.of("cmd_vel")
    assert (cmd.tick, cmd.stamp_s, cmd.v_m_s, cmd.w_rad_s) == (0, 0.0, want[0, 0], want[0, 1])
    assert out.of("nav_state")[0].stop_reason == ""
    # Tick 1 is answered from the state tick 0 left (the core's own sequence).
    out = feed(node, 9.0, ("obstacles", obstacles(1, 0.05)), ("pose", pose(1, 0.05, 0.01)))
    want, _ = core_command(state, 0.01)
    (cmd,) = out.of("cmd_vel")
    assert (cmd.tick, cmd.v_m_s, cmd.w_rad_s) == (1, want[0, 0], want[0, 1])


def test_lockstep_miss_a_late_input_never_drives() -> None:
    """Tick 1's obstacles never come (lost): no answer for tick 1; tick 2 is answered; tick 1's
    obstacles arriving after that are forgotten, not served as if fresh."""
    node = NavigatorNode(PARAMS, 0.01, lockstep=True)
    feed(node, 0.0, ("goal", GOAL), ("pose", pose(0, 0.0)), ("obstacles", obstacles(0, 0.0)))
    assert feed(node, 0.1, ("pose", pose(1, 0.05))).messages == []
    out = feed(node, 0.2, ("pose", pose(2, 0.1)), ("obstacles", obstacles(2, 0.1)))
    assert [c.tick for c in out.of("cmd_vel")] == [2]
    assert feed(node, 0.3, ("obstacles", obstacles(1, 0.05))).messages == []


def test_lockstep_estimated_obstacles_wait_for_the_scan_of_their_tick() -> None:
    sensor = load_scenario("default").sensor
    node = NavigatorNode(PARAMS, sensor.sigma_m, lockstep=True)
    scan = msgs.Scan(stamp_s=0.0, seq=0, tick=0, pose=(0.0, 0.0, 0.1), angle_min_rad=-1.0,
                     angle_increment_rad=0.5, range_max_m=5.0, ranges=(None, 1.5, None, 2.0, None))
    assert feed(node, 0.0, ("goal", GOAL), ("pose", pose(0, 0.0)),
                ("obstacles", obstacles(0, 0.0, "estimated"))).messages == []
    out = feed(node, 0.0, ("scan", scan))
    assert [c.tick for c in out.of("cmd_vel")] == [0]


def test_truth_perception_navigator_reads_no_scans_and_refuses_estimated_obstacles() -> None:
    """--perception truth: no scan subscription, the same answers as a navigator reading scans
    (truth ellipses never use them), and estimated obstacles, which need the scans' guard, are
    a counted drop that never drives."""
    lean = NavigatorNode(PARAMS, 0.01, lockstep=True, scans=False)
    full = NavigatorNode(PARAMS, 0.01, lockstep=True)
    assert "scan" not in {s.topic for s in lean.subscriptions}
    assert "scan" in {s.topic for s in full.subscriptions}
    inputs = (("goal", GOAL), ("pose", pose(0, 0.0)), ("obstacles", obstacles(0, 0.0)))
    assert feed(lean, 0.0, *inputs).of("cmd_vel") == feed(full, 0.0, *inputs).of("cmd_vel") != []
    out = feed(lean, 0.1, ("pose", pose(1, 0.05)), ("obstacles", obstacles(1, 0.05, "estimated")))
    assert out.messages == []
    assert out.drops == [("obstacles", "obstacles: estimated, but the navigator reads no scans "
                          "(--perception truth)")]


def test_realtime_stale_obstacles_command_a_stop_and_keep_the_state() -> None:
    node = NavigatorNode(PARAMS, 0.01, lockstep=False)
    feed(node, 100.0, ("goal", GOAL), ("obstacles", obstacles(0, 100.0)))
    fresh = feed(node, 100.2, ("pose", pose(0, 100.2)))
    want, _ = core_command(NavigatorState.initial(1))
    assert fresh.of("cmd_vel")[0].v_m_s == want[0, 0] > 0
    state_after_drive = node.state
    # 0.6 s later the obstacles (arrived at 100.0) are older than their 0.5 s stale timeout.
    out = feed(node, 100.6, ("pose", pose(1, 100.6)))
    (cmd,) = out.of("cmd_vel")
    (state,) = out.of("nav_state")
    assert (cmd.v_m_s, cmd.w_rad_s) == (0.0, 0.0)
    assert state.controller == "stopped" and state.stop_reason.startswith("obstacles stale")
    assert node.state is state_after_drive, "a stop does not advance the navigator's state"


def test_realtime_obstacles_stale_by_stamp_though_just_arrived() -> None:
    """A set held up on the way (stamped 0.8 s ago, arrived now) is stale too."""
    node = NavigatorNode(PARAMS, 0.01, lockstep=False)
    out = feed(node, 100.0, ("goal", GOAL), ("obstacles", obstacles(0, 99.2)),
               ("pose", pose(0, 100.0)))
    assert out.of("cmd_vel")[0].v_m_s == 0.0
    assert out.of("nav_state")[0].stop_reason.startswith("obstacles stale")


def test_realtime_stale_pose_commands_one_stop_and_a_pose_rearms_it() -> None:
    node = NavigatorNode(PARAMS, 0.01, lockstep=False)
    out = feed(node, 100.0, ("goal", GOAL), ("obstacles", obstacles(0, 100.0)),
               ("pose", pose(0, 100.0)))
    assert out.of("cmd_vel")[0].v_m_s > 0
    assert out.wake_at_s is not None and 100.5 < out.wake_at_s < 100.6
    assert node.step(100.4, []).messages == [], "0.4 s: the pose is still fresh"
    out = node.step(100.51, [])
    (cmd,) = out.of("cmd_vel")
    (state,) = out.of("nav_state")
    assert (cmd.tick, cmd.v_m_s, cmd.w_rad_s, cmd.stamp_s) == (-1, 0.0, 0.0, 100.51)
    assert state.controller == "stopped" and state.stop_reason.startswith("pose stale")
    assert out.wake_at_s is None, "one stop per outage: nothing more to wake for"
    assert node.step(101.5, []).messages == []
    out = feed(node, 102.0, ("obstacles", obstacles(1, 102.0)), ("pose", pose(1, 102.0)))
    assert out.of("cmd_vel")[0].tick == 1 and out.of("cmd_vel")[0].v_m_s > 0
    assert node.step(102.6, []).of("cmd_vel")[0].tick == -1, "the next outage stops again"


def test_realtime_serves_only_the_newest_of_a_backlog_of_poses() -> None:
    node = NavigatorNode(PARAMS, 0.01, lockstep=False)
    out = feed(node, 100.0, ("goal", GOAL), ("obstacles", obstacles(0, 100.0)),
               ("pose", pose(3, 99.9)), ("pose", pose(4, 99.95)), ("pose", pose(5, 100.0)))
    assert [c.tick for c in out.of("cmd_vel")] == [5]


def _limits(v_max_m_s: float) -> msgs.VehicleLimits:
    return msgs.VehicleLimits(
        stamp_s=100.0, seq=0, autopilot="ardupilot", kinematic="unicycle", r_min_m=0.0,
        v_max_m_s=v_max_m_s, w_max_rad_s=1.0, lateral_accel_max_m_s2=0.0, accel_max_m_s2=0.0,
        decel_max_m_s2=2.0, alpha_max_rad_s2=0.0, command_timeout_s=0.5, braking_factor=1.0)


def test_vehicle_limits_no_motion_before_them_then_planned_with() -> None:
    node = NavigatorNode(PARAMS, 0.01, lockstep=False, vehicle_limits=True)
    out = feed(node, 100.0, ("goal", GOAL), ("obstacles", obstacles(0, 100.0)),
               ("pose", pose(0, 100.0)))
    assert out.of("cmd_vel")[0].v_m_s == 0.0
    assert out.of("nav_state")[0].stop_reason.startswith("waiting for the vehicle's limits")
    out = feed(node, 100.05, ("vehicle_limits", _limits(0.3)), ("pose", pose(1, 100.05)))
    assert node.params.v_max_m_s == 0.3 and out.log and out.log[0].startswith("vehicle limits")
    assert 0 < out.of("cmd_vel")[0].v_m_s <= 0.3
    # The same limits again (a new stamp) are not applied again.
    again = msgspec.structs.replace(_limits(0.3), stamp_s=101.0)
    out = feed(node, 100.1, ("vehicle_limits", again), ("pose", pose(2, 100.1)))
    assert out.log == []


def test_estimator_node_answers_each_scan_and_counts_a_bad_one() -> None:
    sensor = load_scenario("default").sensor
    node = EstimatorNode(sensor.sigma_m)
    ranges = tuple(None if abs(i - 20) > 4 else 2.0 for i in range(41))
    scans = [msgs.Scan(stamp_s=t, seq=0, tick=k, pose=(0.0, 0.0, 0.0), angle_min_rad=-1.0,
                       angle_increment_rad=0.05, range_max_m=5.0, ranges=ranges)
             for k, t in ((0, 0.0), (1, 0.05))]
    out = node.step(0.0, [Received("scan", s, 0.0) for s in scans])
    assert [(o.tick, o.source) for o in out.of("obstacles")] == [(0, "estimated"),
                                                                 (1, "estimated")]
    assert len(out.of("obstacles")[1].tracks) >= 1
    out = node.step(0.1, [Received("scan", scans[0], 0.1)])  # older than the last one
    assert out.messages == [] and len(out.drops) == 1 and out.drops[0][0] == "scan"


@pytest.mark.parametrize("stack", ["stack.yaml", "stack-mavlink.yaml"])
def test_nodes_declare_only_what_their_stack_file_lets_them_publish(stack: str) -> None:
    """A publisher the bus's rules do not list fails at start (lcnav/bus.py): each node's
    publications are within its service's ``publishes``."""
    import yaml

    scenario = load_scenario("default")
    if stack == "stack.yaml":
        nodes: list[NodeBase] = [WorldNode(scenario, WorldSettings())]
    else:
        link = LinkParams(connection="tcp:127.0.0.1:5760")
        nodes = [VehicleWorldNode(scenario, VehicleWorldSettings(), "r1"),
                 BridgeNode(FakeLink(), BridgeSettings(link))]
    nodes += [NavigatorNode(PARAMS, 0.01, lockstep=True), EstimatorNode(0.01)]
    allowed = {s["name"]: set(s["publishes"]) for s in
               yaml.safe_load((REPO / "deploy" / stack).read_text())["services"]}
    for n in nodes:
        assert {t for t, _ in n.publications} <= allowed[n.service], n.service


# ---------------------------------------------------------------------------------------------
# The MAVLink bridge node, around a fake link (the link's own failsafes, zero speed after the
# command timeout and HOLD after more, are LinkLogic's: tests/services/mavlink/test_link.py).


class FakeLink:
    """The part of VehicleLink the bridge node uses; a set_command counts as a setpoint sent
    unless ``sending`` is off (a link that no longer streams)."""

    def __init__(self) -> None:
        self.on_pose: Any = None
        self.commands: list[tuple[float, float, float]] = []
        self.sending = True
        self.setpoints = 0
        self.params_done = False
        self.mode = "GUIDED"
        self.log: list[tuple[float, str]] = []

    def set_command(self, v_m_s: float, w_rad_s: float, stamp_s: float) -> None:
        self.commands.append((v_m_s, w_rad_s, stamp_s))
        self.setpoints += int(self.sending)

    def arm(self) -> None:
        self.log.append((0.0, "arming"))

    def status(self) -> LinkStatus:
        return LinkStatus(autopilot="ardupilot", mode=self.mode, armed=True, ekf_ready=True,
                          link_alive=True, valid=True, statustext="", commanding=True,
                          setpoints_sent=self.setpoints)

    def drain_log(self) -> list[tuple[float, str]]:
        out, self.log = self.log, []
        return out

    def params(self) -> tuple[bool, dict[str, float], set[str]]:
        return self.params_done, {}, set()

    def __enter__(self) -> FakeLink:
        return self

    def __exit__(self, *exc: object) -> None:
        pass


class Mono:
    """A hand-driven monotonic clock."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


def bridge(rate_hz: float = 20.0, **settings: Any) -> tuple[BridgeNode, FakeLink, Mono]:
    link, mono = FakeLink(), Mono()
    params = LinkParams(connection="tcp:127.0.0.1:5760", setpoint_rate_hz=rate_hz)
    return BridgeNode(link, BridgeSettings(params, **settings), mono=mono), link, mono


def cmd(v: float, stamp_s: float) -> Received:
    return Received("cmd_vel", msgs.CmdVel(stamp_s=stamp_s, seq=0, tick=-1, v_m_s=v,
                                           w_rad_s=0.1), stamp_s)


def test_bridge_forwards_commands_and_on_stop_sends_zero_that_no_command_overwrites() -> None:
    node, link, mono = bridge()
    node.start(1000.0)
    node.step(1000.0, [cmd(0.5, 999.99)])
    assert link.commands == [(0.5, 0.1, 999.99)]
    out = node.finish(1000.1, wait=mono.sleep)
    assert link.commands[-1] == (0.0, 0.0, 1000.1) and link.on_pose is None
    assert mono.t == 0.0, "the zero setpoint went out at once: no wait"
    assert out.log[-1].endswith("stopping: zero setpoint sent, closing the link")
    node.step(1000.2, [cmd(0.7, 1000.2)])  # a command racing the stop
    assert link.commands[-1] == (0.0, 0.0, 1000.1)


def test_bridge_stop_waits_at_most_three_setpoint_periods_for_the_zero_setpoint() -> None:
    node, link, mono = bridge(rate_hz=20.0)
    link.sending = False  # e.g. not streaming (not in GUIDED): nothing will go out
    node.finish(1000.0, wait=mono.sleep)
    assert link.commands == [(0.0, 0.0, 1000.0)]
    assert 3 / 20 <= mono.t < 3 / 20 + 0.01


def test_bridge_publishes_poses_at_most_at_the_pose_rate() -> None:
    node, _, mono = bridge(pose_rate_hz=30.0)
    published = []
    for k in range(5):  # telemetry at 40 Hz
        mono.t = 0.025 * k
        sample = PoseSample(pose=EnuPose(x_m=float(k), y_m=0.0, theta_rad=0.0, v_m_s=0.0,
                                         w_rad_s=0.0), stamp_s=mono.t, time_boot_ms=25 * k)
        published += node.step(1000.0 + mono.t, [Received("", sample, 1000.0 + mono.t)]).of("pose")
    assert [(p.tick, p.x_m) for p in published] == [(0, 0.0), (1, 2.0), (2, 4.0)]
    assert [p.stamp_s for p in published] == [1000.0, 1000.05, 1000.1]


def test_bridge_limits_once_read_then_every_second_and_status_on_change() -> None:
    node, link, mono = bridge()
    out = node.step(1000.0, [])
    assert out.of("vehicle_limits") == [] and len(out.of("vehicle_status")) == 1
    link.params_done = True
    mono.t = 0.1
    out = node.step(1000.1, [])
    (limits,) = out.of("vehicle_limits")
    assert limits.stamp_s == 1000.1 and limits.command_timeout_s == 0.5
    assert any("vehicle limits: " in line for line in out.log)
    assert out.of("vehicle_status") == [], "unchanged status: only every 0.5 s"
    mono.t = 0.7
    out = node.step(1000.7, [])
    assert out.of("vehicle_limits") == [] and len(out.of("vehicle_status")) == 1
    link.mode = "HOLD"
    mono.t = 0.75
    out = node.step(1000.75, [])
    assert [s.mode for s in out.of("vehicle_status")] == ["HOLD"], "a change: at once"
    mono.t = 1.1
    assert len(node.step(1001.1, []).of("vehicle_limits")) == 1


# ---------------------------------------------------------------------------------------------
# The vehicle world (MAVLink mode).


def _status(armed: bool) -> msgs.VehicleStatus:
    return msgs.VehicleStatus(stamp_s=0.0, seq=0, autopilot="ardupilot", mode="GUIDED",
                              armed=armed, ekf_ready=True, link_alive=True, valid=True,
                              statustext="", commanding=False)


def test_vehicle_world_waits_places_then_a_stale_pose_stops_perception() -> None:
    scenario = load_scenario("default")
    node = VehicleWorldNode(scenario, VehicleWorldSettings(period_s=0.05), "r1")
    assert "armed" in node.start(100.0).log[0]
    vehicle = msgs.Pose(stamp_s=100.0, seq=0, tick=0, x_m=50.0, y_m=-20.0, theta_rad=1.0,
                        v_m_s=0.0, w_rad_s=0.0)
    assert node.step(100.0, [Received("pose", vehicle, 100.0),
                             Received("vehicle_status", _status(False), 100.0)]).messages == []
    assert node.step(100.01, [Received("vehicle_status", _status(True), 100.01)]).messages == []
    out = node.step(100.02, [Received("vehicle_limits", _limits(0.5), 100.02)])
    assert [m.kind for m in out.of("events")] == ["started"]
    assert set(t for t, _, _ in out.messages) == {"events", "goal", "clock", "truth", "scan",
                                                  "obstacles"}
    assert node.scenario.start == pytest.approx((50.0, -20.0, 1.0)), "placed at the vehicle"
    assert out.of("scan")[0].pose == pytest.approx((50.0, -20.0, 1.0))
    assert out.wake_at_s == pytest.approx(100.07)
    assert node.step(100.05, []).messages == [], "before the next tick"
    # No pose since 100.0: stale (0.5 s) at 100.55; one stopped_stale event, no perception.
    out = node.step(100.56, [])
    assert [(m.kind, m.detail) for m in out.of("events")] == [("stopped_stale",
                                                               "vehicle pose stale")]
    assert out.of("scan") == out.of("clock") == []
    assert node.step(100.62, []).messages == [], "stale still: said once"
    out = node.finish(101.0)
    (result,) = out.of("result")
    assert result.outcome == "stopped" and [m.kind for m in out.of("events")] == ["stopped"]
    assert result.stale_stops == 2, "ticks after the first without a fresh command"
    assert node.finish(101.1).messages == [], "the result goes out once"


# ---------------------------------------------------------------------------------------------
# The world: lockstep matching, the miss, the real-time grid and stale commands.


def _cmd(tick: int, v: float, stamp_s: float, at_s: float) -> Received:
    return Received("cmd_vel", msgs.CmdVel(stamp_s=stamp_s, seq=0, tick=tick, v_m_s=v,
                                           w_rad_s=0.2), at_s, "r1")


def _state(tick: int, at_s: float) -> Received:
    return Received("nav_state", stop_state(tick, 0.0, ""), at_s, "r1")


def _after(pose0: np.ndarray, v: float, w: float, world: WorldNode) -> np.ndarray:
    """lcnav_core's plant from ``pose0`` (3,) under (v, w) for one tick, from rest."""
    new, _ = integrate(pose0[None], np.array([[v, w]]), np.zeros((1, 2)), world.world.robot,
                       world.dt)
    return new[0]


def test_world_lockstep_steps_once_the_command_and_state_of_the_tick_are_in() -> None:
    scenario = load_scenario("default")
    node = WorldNode(scenario, WorldSettings(cmd_timeout_s=2.0))
    out = node.start(1000.0)
    (p0,) = out.of("pose")
    assert (p0.tick, p0.stamp_s) == (0, 0.0) and [e.kind for e in out.of("events")] == ["started"]
    assert out.wake_at_s == 1002.0
    out = node.step(1000.1, [_cmd(0, 0.5, 0.0, 1000.1)])
    assert out.of("pose") == [], "the command is in, the navigator's state of tick 0 not yet"
    assert out.latency_ms == [("scan->cmd_vel", pytest.approx(100.0))]
    out = node.step(1000.2, [_state(0, 1000.2)])
    (p1,) = out.of("pose")
    assert (p1.tick, p1.stamp_s) == (1, scenario.navigator.dt_s)
    want = _after(np.array(scenario.start), 0.5, 0.2, node)
    assert (p1.x_m, p1.y_m, p1.theta_rad) == tuple(want)
    assert out.wake_at_s == 1002.2


def test_world_lockstep_miss_stops_the_robot_for_that_tick_and_a_late_answer_is_ignored() -> None:
    scenario = load_scenario("default")
    node = WorldNode(scenario, WorldSettings(cmd_timeout_s=2.0))
    node.start(1000.0)
    assert node.step(1001.9, []).messages == []
    out = node.step(1002.0, [])  # 2 s without tick 0's command: a miss
    assert [(e.kind, e.tick) for e in out.of("events")] == [("miss", 0)]
    (p1,) = out.of("pose")
    assert (p1.tick, p1.x_m, p1.y_m, p1.v_m_s) == (1, scenario.start[0], scenario.start[1], 0.0)
    late = node.step(1002.1, [_cmd(0, 0.5, 0.0, 1002.1), _state(0, 1002.1)])
    assert late.messages == [] and late.latency_ms == [], "tick 0 is gone"
    out = node.step(1002.2, [_cmd(1, 0.5, 0.05, 1002.2), _state(1, 1002.2)])
    assert [p.tick for p in out.of("pose")] == [2] and out.of("pose")[0].v_m_s > 0
    (result,) = node.finish(1002.3).of("result")
    assert (result.outcome, result.missed_ticks) == ("stopped", 1)


def test_world_node_runs_the_core_world_tick_and_its_stopped_result_has_the_last_step() -> None:
    """Three answered lockstep ticks, then a stop from outside: the scans and the RunResult are
    lcnav_core.world_tick's, driven by the same commands with what the navigator's state of
    each tick says (tick 1's a violated eq 17, tick 2's a switch), the last tick stepped
    included."""
    scenario = load_scenario("default")
    node = WorldNode(scenario, WorldSettings(seed=3))
    states = [stop_state(k, 0.0, "") for k in range(3)]
    states[1] = msgspec.structs.replace(states[1], stability_ok=False)
    states[2] = msgspec.structs.replace(states[2], events=("obstacle_switch",))
    scans = node.start(1000.0).of("scan")
    for k in range(3):
        at = 1000.1 + k
        scans += node.step(at, [_cmd(k, 0.5, 0.05 * k, at),
                                Received("nav_state", states[k], at, "r1")]).of("scan")
    (result,) = node.finish(1010.0).of("result")

    world, rngs = build_world([scenario]), [np.random.default_rng([3, 1])]
    state, obs = world_reset(world, rngs)
    want_scans = [obs.scans[0]]
    for k in range(3):
        commands = convert.tick_commands(np.array([[0.5, 0.2]]), states[k])
        state, obs = world_tick(world, state, commands, rngs)
        want_scans.append(obs.scans[0])
    assert [s.tick for s in scans] == [0, 1, 2, 3]
    assert None not in want_scans and [s.ranges for s in scans] == [
        convert.scan_to_msg(w, 0, 0.0, 0.0, 0.0).ranges for w in want_scans if w is not None]
    want = state.metrics.summary(0, 3 * scenario.navigator.dt_s, False, False)
    assert (result.outcome, result.final_pose) == ("stopped", tuple(state.pose[0]))
    assert msgspec.structs.asdict(result.metrics) == want, "the core's metrics, field for field"
    assert (want["ticks"], want["stability_violations"]) == (3, 1) and want["path_length_m"] > 0
    assert result.metrics.events["obstacle_switch"] == 1


def test_world_realtime_takes_the_fresh_command_at_the_deadline_and_stops_on_a_stale_one() -> None:
    scenario = load_scenario("default")
    node = WorldNode(scenario, WorldSettings(lockstep=False, period_s=0.05))
    out = node.start(1000.0)
    assert out.of("pose")[0].stamp_s == 1000.0 and out.wake_at_s == pytest.approx(1000.05)
    assert node.step(1000.02, [_cmd(0, 0.5, 1000.0, 1000.02)]).of("pose") == [], "held"
    out = node.step(1000.05, [])
    (p1,) = out.of("pose")
    assert p1.tick == 1 and p1.stamp_s == 1000.05
    assert (p1.x_m, p1.y_m) == tuple(_after(np.array(scenario.start), 0.5, 0.2, node)[:2])
    # Tick 1's answer arrives in time but stamped 0.35 s ago (held up on the way): a stop.
    out = node.step(1000.1, [_cmd(1, 0.5, 999.75, 1000.09)])
    (p2,) = out.of("pose")
    assert p2.v_m_s < p1.v_m_s, "the robot brakes"
    (result,) = node.finish(1000.12).of("result")
    assert (result.stale_stops, result.missed_ticks) == (1, 0)


def test_world_realtime_behind_schedule_runs_the_ticks_it_owes_and_counts_the_hiccup() -> None:
    node = WorldNode(load_scenario("default"), WorldSettings(lockstep=False, period_s=0.05))
    node.start(1000.0)
    out = node.step(1000.19, [])  # 3 deadlines passed: 1000.05, .10, .15
    assert [p.tick for p in out.of("pose")] == [1, 2, 3]
    assert out.wake_at_s == pytest.approx(1000.2), "back on the grid"
    (result,) = node.finish(1000.195).of("result")
    assert result.missed_ticks == 2, "ticks 0 and 1 were taken over a period late"


def test_the_runner_inbox_keeps_order_and_drops_the_oldest_when_full_counting_it() -> None:
    from services.runner import Inbox

    class Counters:
        def __init__(self) -> None:
            self.drops: list[tuple[str, str]] = []

        def drop(self, topic: str, reason: str) -> None:
            self.drops.append((topic, reason))

    counters = Counters()
    inbox = Inbox(counters, size=3)
    for k in range(5):
        inbox.post(Received("pose" if k % 2 else "scan", k, float(k)))
    assert [r.msg for r in inbox.batch(0.0)] == [2, 3, 4]
    assert counters.drops == [("scan", "scan: queue full"), ("pose", "pose: queue full")]
    assert inbox.batch(0.0) == [], "a batch empties the inbox; no wait when told 0 s"
