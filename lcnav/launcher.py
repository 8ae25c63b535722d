"""`lcnav up`: start the multi-process stack of `deploy/stack.yaml`, follow the run, stop it.

The launcher starts the run's Zenoh router first (on 127.0.0.1, with credentials made for the
run in DIR/bus and access control from the stack file: lcnav/bus.py; `--open-bus` for the
open peer mesh), starts the services in the stack file's order, waits for their
liveliness tokens, shows progress (sim time, distance to target, controller), and ends at the
world's result or on Ctrl-C. It stops every child (SIGTERM, then SIGKILL after a grace period)
so no process is left behind, writes `DIR/summary.json`, prints the summary and exits with a
code per outcome (0 reached, 3 collision, 4 timeout, 2 error, 130 interrupted).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import yaml

from lcnav.shutdown import HURRY_GRACE_S, Shutdown, StopRequested, child_setup
from lcnav_core.errors import LcnavInputError
from lcnav_core.scenario import load_scenario

STACK_FILE = Path(__file__).resolve().parent.parent / "deploy" / "stack.yaml"
MAVLINK_STACK_FILE = STACK_FILE.with_name("stack-mavlink.yaml")
EXIT = {"reached": 0, "collision": 3, "struck_while_stopped": 3, "timeout": 4, "stopped": 2,
        "error": 2, "interrupted": 130}


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    module: str
    args: tuple[str, ...]
    when: str = "always"
    restart: str = "stop"
    nice: int = 0  # added to the process's niceness: observers yield the CPU to the loop
    per_robot: bool = False  # one instance per robot (navigator, estimator) with --robots N
    grace_s: float = 8.0  # after SIGTERM, how long before SIGKILL
    idle: bool = False  # Linux SCHED_IDLE: runs only on CPU time nothing else wants
    robot: str | None = None  # the instance's robot; None: the stack's main robot
    stop_first: bool = False  # it commands the vehicle: stopped before any other service
    publishes: tuple[str, ...] = ()  # registry topics it puts: the bus's access control

    @property
    def key(self) -> str:
        """Process, log file and liveliness name: `navigator`, or `navigator@r2`."""
        return self.name if self.robot is None else f"{self.name}@{self.robot}"


def load_stack(path: Path = STACK_FILE) -> list[ServiceSpec]:
    """The services of a stack file, validated."""
    from services.bus.topics import TOPICS

    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise LcnavInputError(f"stack file {path}: cannot read it ({exc})") from exc
    if not isinstance(data, dict) or not isinstance(data.get("services"), list):
        raise LcnavInputError(f"stack file {path}: expected 'services:' with a list of services")
    specs = []
    for i, item in enumerate(data["services"]):
        where = f"stack file {path}: services[{i}]"
        if not isinstance(item, dict) or not {"name", "module"} <= set(item):
            raise LcnavInputError(f"{where}: each service needs a name and a module")
        unknown = set(item) - {"name", "module", "args", "when", "restart", "nice", "per_robot",
                               "grace_s", "idle", "publishes", "stop_first"}
        if unknown:
            raise LcnavInputError(f"{where}: unknown keys {', '.join(sorted(unknown))}")
        if item.get("when", "always") not in ("always", "estimated", "video"):
            raise LcnavInputError(f"{where}: when must be always, estimated or video")
        if item.get("restart", "stop") not in ("stop", "restart"):
            raise LcnavInputError(f"{where}: restart must be stop or restart")
        publishes = tuple(str(t) for t in item.get("publishes", ()))
        if bad := [t for t in publishes if t not in TOPICS]:
            raise LcnavInputError(f"{where}: publishes: {', '.join(bad)} not a topic; "
                                  f"topics are {', '.join(TOPICS)}")
        specs.append(ServiceSpec(str(item["name"]), str(item["module"]),
                                 tuple(str(a) for a in item.get("args", ())),
                                 item.get("when", "always"), item.get("restart", "stop"),
                                 int(item.get("nice", 0)), bool(item.get("per_robot", False)),
                                 float(item.get("grace_s", 8.0)), bool(item.get("idle", False)),
                                 publishes=publishes,
                                 stop_first=bool(item.get("stop_first", False))))
    return specs


def _lower_priority(spec: ServiceSpec) -> None:
    """In the child before exec: add niceness, and SCHED_IDLE where asked and available."""
    if spec.nice:
        os.nice(spec.nice)
    if spec.idle and hasattr(os, "SCHED_IDLE"):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _expand(args: tuple[str, ...], values: dict[str, str]) -> list[str]:
    out: list[str] = []
    for a in args:
        if a in ("{nav_flags}", "{bridge_flags}"):
            out += values[a[1:-1]].split()
            continue
        out.append(a.format(**values))
    return out


class Stack:
    """The child processes of one `lcnav up`, started and stopped as a unit."""

    def __init__(self, specs: list[ServiceSpec], values: dict[str, str], common: list[str],
                 out_dir: Path, robot: str) -> None:
        self.specs = specs
        self.values = values
        self.common = common  # transport flags shared by every process
        self.out_dir = out_dir
        self.robot = robot
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.per_service: dict[str, list[str]] = {}  # flags of one process (its bus identity)
        self.restarts: dict[str, int] = {}
        self.died_at: dict[str, float] = {}

    MAX_RESTARTS = 5

    def start(self, spec: ServiceSpec, shutdown: Shutdown | None = None) -> None:
        """Start one service. It gets SIGTERM from the kernel if the launcher dies
        (lcnav/shutdown.py) and watches that its parent is still the launcher
        (services/service.py: it exits anyway if its clean stop hangs); a stop request
        waits until its pid is recorded, so `stop` knows every child."""
        log = open(self.out_dir / f"{spec.key}.log", "ab")  # noqa: SIM115 - the child owns it
        cmd = [sys.executable, "-m", spec.module, "--robot", spec.robot or self.robot,
               *self.common, *self.per_service.get(spec.key, ()), *_expand(spec.args, self.values)]
        from services.service import LAUNCHER_PID_ENV  # the services' own watch of us

        then = (lambda s=spec: _lower_priority(s)) if spec.nice or spec.idle else None
        with shutdown.deferred() if shutdown is not None else contextlib.nullcontext():
            self.procs[spec.key] = subprocess.Popen(
                cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                start_new_session=True,  # our Ctrl-C must not reach them before we decide
                preexec_fn=child_setup(os.getpid(), then),
                env=os.environ | {LAUNCHER_PID_ENV: str(os.getpid())})
            log.close()

    def dead(self) -> list[str]:
        return [n for n, p in self.procs.items() if p.poll() is not None]

    def supervise(self, now: float, shutdown: Shutdown | None = None) -> list[str]:
        """Restart dead services whose policy says so, with exponential backoff (0.5 s,
        1 s, 2 s, ... capped at 5 s, at most MAX_RESTARTS each); return the dead ones whose
        policy is to stop the stack."""
        fatal = []
        for spec in self.specs:
            proc = self.procs.get(spec.key)
            if proc is None or proc.poll() is None:
                continue
            n = self.restarts.get(spec.key, 0)
            if spec.restart != "restart" or n >= self.MAX_RESTARTS:
                fatal.append(spec.key)
                continue
            due = self.died_at.setdefault(spec.key, now) + min(0.5 * 2**n, 5.0)
            if now >= due:
                self.restarts[spec.key] = n + 1
                del self.died_at[spec.key]
                self.start(spec, shutdown)
        return fatal

    def stop_order(self) -> list[str]:
        """The services that command the vehicle (`stop_first`: the world in simulation, the
        MAVLink bridge) first, so the first act of a shutdown is a zero command; then the
        others in reverse start order: the world before the logger, so what the producers
        sent before they exited still reaches the recorder, and the renderer (first in the
        stack file) last, as it renders the file the logger closes."""
        first = {s.key for s in self.specs if s.stop_first}
        names = list(reversed(list(self.procs)))
        return [n for n in names if n in first] + [n for n in names if n not in first]

    def stop(self, waiters: Mapping[str, Waiter] | None = None,
             hurry: Callable[[], bool] = lambda: False) -> dict[str, int | None]:
        """Stop the children one by one in `stop_order`. Each gets SIGTERM, then SIGKILL after
        its service's grace period (the renderer's is long: it finishes encoding its backlog),
        or after HURRY_GRACE_S once `hurry()` (a second signal). A failure to stop one child
        never leaves the next one running."""
        grace = {s.key: s.grace_s for s in self.specs}
        for name in self.stop_order():
            p = self.procs[name]
            try:
                with contextlib.suppress(ProcessLookupError):
                    if p.poll() is None:
                        p.send_signal(signal.SIGTERM)
                start = time.monotonic()
                budget = grace.get(name, 8.0)

                def expired(start: float = start, budget: float = budget) -> bool:
                    waited = time.monotonic() - start
                    return waited >= budget or (hurry() and waited >= HURRY_GRACE_S)

                # a waiter (the renderer's progress bar) returns once p has exited, or raises
                # TimeoutExpired once expired()
                (waiters or {}).get(name, _wait)(p, expired)
            except Exception:  # TimeoutExpired, or a failing waiter: it must not stay
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.pid, signal.SIGKILL)  # its session: whatever it started too
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
                p.wait()
        return {n: p.returncode for n, p in self.procs.items()}


Waiter = Callable[[subprocess.Popen[bytes], Callable[[], bool]], None]
"""Waits for a stopping child: returns once it has exited, raises TimeoutExpired once the
callable (its grace period is over) says so."""


def _video_progress(stats: Mapping[str, Any], frames: int | None,
                    proc: subprocess.Popen[bytes], expired: Callable[[], bool]) -> None:
    """Wait for the renderer to exit (TimeoutExpired once `expired()`), with a bar of the
    frames it has written (its stats/renderer, once a second) out of the run's `frames`."""
    from tqdm import tqdm

    with tqdm(total=frames, unit="frame", desc="video.mp4", file=sys.stderr) as bar:
        while True:
            try:
                proc.wait(timeout=0.2)
            except subprocess.TimeoutExpired:
                if expired():
                    raise
            st = stats.get("renderer")
            if st is not None:
                bar.n = int(st.published.get("video_frames", 0))
                bar.refresh()
            if proc.returncode is not None:
                return


def _wait(proc: subprocess.Popen[bytes], expired: Callable[[], bool]) -> None:
    while True:
        try:
            proc.wait(timeout=0.05)
            return
        except subprocess.TimeoutExpired:
            if expired():
                raise


def vehicle_stack(args: argparse.Namespace, scenario: Any, out: Path) -> tuple[
        Path, Any, dict[str, str]] | None:
    """MAVLink mode (`--vehicle mavlink:URL`): the stack file, the scenario and the extra
    placeholders; None without --vehicle. The navigator's limits come from the vehicle at run
    time (the bridge's vehicle_limits); `write_vehicle_scenario` records them."""
    if not args.vehicle:
        if args.arm:
            raise LcnavInputError("--arm needs --vehicle mavlink:URL")
        return None
    kind, _, url = args.vehicle.partition(":")
    if kind != "mavlink" or not url:
        raise LcnavInputError(f"--vehicle {args.vehicle!r}: use mavlink:URL, e.g. "
                              "mavlink:tcp:127.0.0.1:5760 (SITL) or mavlink:/dev/ttyUSB0,57600")
    if not args.wp_speed > 0:
        raise LcnavInputError(f"--wp-speed {args.wp_speed:g}: must be a positive speed in m/s")
    flags = ["--wp-speed", repr(args.wp_speed)] + (["--arm"] if args.arm else [])
    if args.signing_key:
        flags += ["--signing-key", str(Path(args.signing_key).resolve())]
    (out / "scenario-vehicle.yaml").unlink(missing_ok=True)  # a previous run's record
    return MAVLINK_STACK_FILE, scenario, {"mode": "realtime", "url": url,
                                          "autopilot": args.autopilot,
                                          "bridge_flags": " ".join(flags)}


def write_vehicle_scenario(scenario: Any, limits: Any, path: Path) -> Any:
    """The scenario as the navigator plans it for the vehicle of `limits` (a vehicle_limits
    message), written to `path` (DIR/scenario-vehicle.yaml) as a record; returns it."""
    from lcnav_core.scenario import scenario_to_mapping
    from services.bus.convert import navigator_params_for

    nav = navigator_params_for(scenario.navigator, limits)
    robot = dataclasses.replace(scenario.robot, v_max_m_s=nav.v_max_m_s,
                                w_max_rad_s=nav.w_max_rad_s, kind=nav.vehicle_kind,
                                r_min_m=nav.r_min_m, accel_max_m_s2=nav.accel_max_m_s2,
                                decel_max_m_s2=nav.decel_max_m_s2,
                                alpha_max_rad_s2=nav.alpha_max_rad_s2)
    derived = dataclasses.replace(scenario, navigator=nav, robot=robot)
    path.write_text(yaml.safe_dump(scenario_to_mapping(derived), sort_keys=False))
    return derived


def run_up(args: argparse.Namespace) -> int:
    """`lcnav up`, with every early end (signals, a broken output, an exception) going
    through one ordered shutdown (lcnav/shutdown.py)."""
    shutdown = Shutdown()
    with shutdown.installed():
        try:
            return _run_up(args, shutdown)
        except StopRequested as stop:  # before any service was started: nothing to stop
            print(f"lcnav up: {stop.reason} before the stack started", file=sys.stderr)
            return stop.exit_code


def _run_up(args: argparse.Namespace, shutdown: Shutdown) -> int:
    from tqdm import tqdm

    from services.bus import messages as msgs
    from services.bus import transport

    scenario = load_scenario(args.scenario)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # A previous run's files must not be taken for this one's (the live renderer reads
    # log.mcap and the segments log.1.mcap, ... a restarted logger adds).
    from services.bus.segments import existing_segments

    for stale in (*existing_segments(out / "log.mcap"), out / "video.mp4", out / "summary.json"):
        stale.unlink(missing_ok=True)
    vehicle = vehicle_stack(args, scenario, out)
    if vehicle is not None:
        scenario = vehicle[1]
    specs = load_stack(vehicle[0] if vehicle else Path(args.stack))
    if args.no_restart:
        specs = [dataclasses.replace(s, restart="stop") for s in specs]
    video = not args.no_video
    chosen = [s for s in specs if s.when == "always" or (s.when == "estimated" and
              args.perception == "estimated") or (s.when == "video" and video)]
    if video and not any(s.when == "video" for s in chosen):
        video = False
    if any(s.when == "estimated" for s in chosen):
        # the estimator's compiled kernels: built into numba's on-disk cache here, once per
        # install, rather than in the estimator process while the world waits on it
        importlib.import_module("lcnav_core.estimation")
    robots = [args.robot] if args.robots == 1 else [f"r{i + 1}" for i in range(args.robots)]
    if len(robots) > 1:
        if vehicle is not None:
            raise LcnavInputError("--robots N runs simulated robots; it does not go with --vehicle")
        args.robot = robots[0]
        chosen = [dataclasses.replace(s, robot=r) if s.per_robot else s
                  for s in chosen for r in (robots if s.per_robot else [None])]
    port = args.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--zenoh-config", str(args.zenoh_config)] if args.zenoh_config else [
        "--connect", endpoint]
    if args.inject_loss or args.inject_delay_ms:  # every service's subscribers (transport.py)
        try:
            transport.FaultInjection(args.inject_loss, args.inject_delay_ms, args.seed)
        except ValueError as exc:
            raise LcnavInputError(str(exc)) from exc
        common += ["--inject-loss", repr(args.inject_loss), "--inject-delay-ms",
                   repr(args.inject_delay_ms), "--inject-seed", str(args.seed)]
    others = [f"{s.robot}/{s.name}" if s.robot else s.name for s in chosen if s.name != "world"]
    nav_flags = " ".join(f for f, on in (("--no-af", args.no_af), ("--no-safety", args.no_safety))
                         if on)
    scenario_arg = (str(Path(args.scenario).resolve()) if Path(args.scenario).exists()
                    else args.scenario)
    values = {"out": str(out.resolve()), "scenario": scenario_arg, "seed": str(args.seed),
              "mode": "realtime" if args.realtime else "lockstep", "perception": args.perception,
              "robot": args.robot, "rate": str(args.rate or 1.0 / scenario.navigator.dt_s),
              "nav_flags": nav_flags, "wait_for": ",".join([*others, "launcher"]),
              "robots": ",".join(robots) if len(robots) > 1 else ""}
    if vehicle is not None:
        values |= vehicle[2]
    bus = None if args.zenoh_config or args.open_bus else run_bus(out, endpoint, chosen, robots)
    cfg = transport.make_config(bus.config_file("launcher")) if bus else transport.make_config(
        args.zenoh_config, connect=None if args.zenoh_config else [endpoint])
    result: msgs.RunResult | None = None
    failed: list[str] = []  # services that died with a stop policy: the run ends in error
    error: Exception | None = None  # the launcher's own failure
    stats: dict[str, msgs.ServiceStats] = {}
    stack = Stack(chosen, values, common, out, args.robot)
    if bus is not None:
        stack.per_service = {s.key: bus.argv(s.key) for s in chosen}
    t_wall = time.monotonic()
    with _launcher_node(cfg, args.robot, endpoint, bus, out) as node:
        results = {r: node.subscribe("result", robot=r) for r in robots}
        result_sub = results[args.robot]  # the main robot's: summary.json's top level
        # Wall time the run starts: the loop's rate excludes start-up. Tick 0's pose; in
        # MAVLink mode, the world's "started" event (the bridge publishes poses from the start,
        # through the EKF wait and arming; the run starts when the scenario is placed around
        # the armed vehicle).
        first_pose: list[float] = []
        mavlink_mode = vehicle is not None
        # The bar reads the newest pose and nav_state a few times a second: decoded only then
        # (in lockstep the launcher would otherwise decode two messages per tick on a CPU the
        # stack shares). The first pose's time comes from a subscriber of its own, closed once
        # it has it.
        pose_sub, nav_sub = node.latest("pose"), node.latest("nav_state")
        first_sub = None if mavlink_mode else node.subscribe(
            "pose", callback=lambda m: first_pose.append(time.monotonic())
            if not first_pose else None)
        goal_sub = node.subscribe("goal")  # MAVLink mode places the target around the vehicle
        instances: dict[str, dict[int, msgs.ServiceStats]] = {}  # key -> restarts -> latest

        def on_stats(key: str, m: msgs.ServiceStats) -> None:
            stats[key] = m
            # restarts[key] grows before the new process starts: its counters never land on
            # its predecessor's
            instances.setdefault(key, {})[stack.restarts.get(key, 0)] = m

        run_clock: Any = None
        limits_sub: Any = None
        planned = scenario  # MAVLink mode: replaced by the scenario planned for the vehicle
        if mavlink_mode:
            run_clock = node.subscribe("clock")
            node.subscribe("events", callback=lambda m: first_pose.append(time.monotonic())
                           if m.kind == "started" and not first_pose else None)
            limits_sub = node.subscribe("vehicle_limits")
        limits_seen = None
        for spec in chosen:
            node.subscribe(f"stats/{spec.name}", robot=spec.robot,
                           callback=functools.partial(on_stats, spec.key))
        node.declare_alive()
        try:
            for spec in chosen:
                stack.start(spec, shutdown)
            for robot in robots:
                transport.wait_for_alive(
                    node.session, robot,
                    [s.name for s in chosen if (s.robot or args.robot) == robot],
                    args.start_timeout)
            total = scenario.timeout_s
            with tqdm(total=round(total, 1), unit="s sim", disable=args.quiet,
                      bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} s sim {postfix}") as bar:
                while result is None or any(r.latest is None for r in results.values()):
                    shutdown.check()  # a broken output; signals raise by themselves
                    with contextlib.suppress(transport.TransportError):
                        result = result_sub.wait_for(timeout_s=0.2)
                    if first_sub is not None and first_pose:
                        first_sub.close()
                        first_sub = None
                    pose, nav = pose_sub.latest, nav_sub.latest
                    if limits_sub is not None and limits_sub.latest is not None \
                            and limits_seen is None:
                        limits_seen = limits_sub.latest
                        planned = write_vehicle_scenario(scenario, limits_seen,
                                                         out / "scenario-vehicle.yaml")
                    if pose is not None and (run_clock is None or first_pose):
                        goal = goal_sub.latest
                        tx, ty = (goal.x_m, goal.y_m) if goal else scenario.target[:2]
                        d = math.hypot(tx - pose.x_m, ty - pose.y_m)
                        sim_t = (pose.tick * scenario.navigator.dt_s if run_clock is None
                                 else run_clock.latest.t_s if run_clock.latest else 0.0)
                        bar.n = round(sim_t, 1)
                        bar.set_postfix_str(f"d={d:.2f} m {nav.controller if nav else ''}")
                    failed = stack.supervise(time.monotonic(), shutdown)
                    if failed and result is None:
                        break
                if result is not None:
                    bar.n = round(result.metrics.duration_s, 1)
                    bar.refresh()
            # Let the services publish their final counters before they are stopped.
            time.sleep(0.3)
            loop_s = time.monotonic() - first_pose[0] if first_pose else None
        except StopRequested:  # the loop so far, for the rate of the ticks it ran
            loop_s = time.monotonic() - first_pose[0] if first_pose else None
        except Exception as exc:  # the launcher's own failure: the stack still stops in order
            error, loop_s = exc, None
            shutdown.failed(exc, show_traceback=not isinstance(
                exc, (transport.TransportError, LcnavInputError)))
        finally:
            shutdown.begin_stop()  # from here on a signal or a broken pipe never interrupts
            waiters: dict[str, Waiter] = {}
            try:  # a progress bar must never cost the stop
                if video and not args.quiet:
                    print("lcnav up: stopping the stack; the renderer finishes video.mp4 last",
                          file=sys.stderr)
                    from services.render.video import FrameClock  # av and cv2: when needed

                    frames = (None if result is None
                              else FrameClock(20.0).count(0.0, result.metrics.duration_s))
                    waiters["renderer"] = functools.partial(_video_progress, stats, frames)
            except Exception as exc:
                print(f"lcnav up: no progress bar for the video ({exc})", file=sys.stderr)
            codes = stack.stop(waiters, hurry=shutdown.hurried)
    if limits_seen is None and limits_sub is not None and limits_sub.latest is not None:
        limits_seen = limits_sub.latest  # arrived after the loop's last look (an interrupt)
        planned = write_vehicle_scenario(scenario, limits_seen, out / "scenario-vehicle.yaml")
    wall = time.monotonic() - t_wall
    # Stopped early, the world still publishes a result: "stopped", whose metrics describe
    # the run so far (the outcome stays the launcher's, "interrupted"), or, when the run had
    # ended just before the stop and its result was still on the way, that result.
    late = result_sub.latest if result is None else None
    if late is not None and late.outcome != "stopped":
        result = late
    summary = build_summary(result or late, stats, codes, planned if limits_seen else scenario,
                            args, wall, video, out, dict(stack.restarts), loop_s)
    if result is None:
        summary["outcome"] = "interrupted"
    account_instances_and_log(summary, instances, out, args.robot, result)
    if vehicle is not None:
        summary |= {"mode": "mavlink", "vehicle": args.vehicle,
                    "vehicle_limits": vehicle_limits_summary(limits_seen)}
    if len(robots) > 1:
        summary["robots"] = {r: msgspec.structs.asdict(sub.latest) if sub.latest else None
                             for r, sub in results.items()}
    if failed and result is None:
        summary |= {"outcome": "error", "failed_services": failed}
    summary["stopped_by"] = shutdown.reason  # None: the run ended by itself
    if error is not None:
        summary |= {"outcome": "error", "launcher_error": f"{type(error).__name__}: {error}"}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print_summary(summary, out)
    if failed and result is None:
        print(f"lcnav up: error: service(s) {', '.join(failed)} exited before the run ended; "
              "see " + ", ".join(str(out / f"{n}.log") for n in failed), file=sys.stderr)
        return EXIT["error"]
    if error is not None:
        return EXIT["error"]
    if shutdown.exit_code is not None and result is None:
        return shutdown.exit_code  # 130 SIGINT, 143 SIGTERM, 129 SIGHUP, 141 broken pipe
    return EXIT.get(summary["outcome"], 2)


@contextlib.contextmanager
def _launcher_node(cfg: Any, robot: str, endpoint: str, bus: Any, out: Path) -> Any:
    """The launcher's node; on the authenticated bus, first the router every service connects
    to (a child process, stopped after everything else). A port held by another process is a
    plain error, not a traceback."""
    from services.bus import transport

    with contextlib.ExitStack() as stack:
        if bus is not None:
            router = bus.start_router(out / "router.log")
            stopping, running = threading.Event(), threading.Event()
            stack.callback(_stop_router, router, stopping)
            threading.Thread(target=_watch_router, args=(router, running, stopping, out),
                             daemon=True, name="router-watch").start()
        try:
            node = stack.enter_context(transport.open_node(cfg, robot, "launcher"))
        except transport.TransportError as exc:
            why = (out / "router.log").read_text(errors="replace")[-600:] if bus else ""
            raise LcnavInputError(
                f"cannot open the stack's bus on {endpoint}: {exc}. If the address is in use, "
                "another process holds the port: leave out --port (a free one is chosen) or "
                "give another" + (f". The router said: {why.strip()}" if why.strip() else "")
            ) from exc
        if bus is not None:
            bus.forget_dictionary()  # the router has read it: it just admitted us
            running.set()
        yield node


def _watch_router(router: subprocess.Popen[bytes], running: threading.Event,
                  stopping: threading.Event, out: Path) -> None:
    """A router that dies mid-run takes the bus with it (the robot stops: no command reaches
    it): stop the stack as Ctrl-C does, rather than wait for a result that cannot come. (One
    that dies at start, e.g. on a taken port, makes the launcher's connection fail instead.)"""
    code = router.wait()
    if running.is_set() and not stopping.is_set():
        print(f"lcnav up: error: the bus's router exited ({code}); stopping the stack. See "
              f"{out / 'router.log'}", file=sys.stderr)
        os.kill(os.getpid(), signal.SIGINT)


def _stop_router(router: subprocess.Popen[bytes], stopping: threading.Event) -> None:
    stopping.set()
    if router.poll() is None:
        router.send_signal(signal.SIGTERM)
    try:
        router.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        router.kill()
        router.wait()


def run_bus(out: Path, endpoint: str, chosen: list[ServiceSpec], robots: list[str]) -> Any:
    """The run's authenticated bus (lcnav/bus.py): a user name and password per process in
    DIR/bus, and the router's access control from the stack file's ``publishes``."""
    from lcnav.bus import Identity, RunBus

    return RunBus.make(out, endpoint, [
        Identity(s.key, s.name, s.robot or (robots[0] if len(robots) == 1 else "*"), s.publishes)
        for s in chosen])


def vehicle_limits_summary(limits: Any) -> dict[str, Any]:
    """summary.json's `vehicle_limits`: the bridge's message without stamp and seq, or why
    there is none."""
    if limits is None:
        return {"received": False,
                "note": "the bridge published no vehicle_limits (see mavlink.log): the "
                        "navigator commanded no motion"}
    d = msgspec.structs.asdict(limits)
    del d["stamp_s"], d["seq"]
    return {"received": True, **d}


def build_summary(result: Any, stats: dict[str, Any], codes: dict[str, int | None],
                  scenario: Any, args: argparse.Namespace, wall_s: float, video: bool,
                  out: Path, restarts: dict[str, int], loop_s: float | None) -> dict[str, Any]:
    """summary.json: result.json's fields plus latency, message counts and drops per service."""
    r = msgspec.to_builtins(result) if result is not None else {}
    # Hops are named by the receiving service; with several robots, suffixed by the robot.
    latency = {hop + (f"@{name.partition('@')[2]}" if "@" in name else ""):
               {"p50_ms": v[0], "p99_ms": v[1], "max_ms": v[2], "n": v[3]}
               for name, s in stats.items() for hop, v in s.latency_ms.items()}
    ticks = r.get("metrics", {}).get("ticks", 0)
    return {
        "outcome": r.get("outcome", "interrupted"),
        "metrics": r.get("metrics", {}),
        "final_pose": list(r.get("final_pose", ())),
        "seed": args.seed,
        "params": dataclasses.asdict(scenario.navigator)
        | {"adaptive": not args.no_af, "safety": not args.no_safety},
        "scenario": scenario.name,
        "mode": "realtime" if args.realtime else "lockstep",
        "perception": args.perception,
        "missed_ticks": r.get("missed_ticks"),
        "stale_stops": r.get("stale_stops"),
        "wall_s": wall_s,
        "loop_s": loop_s,  # from tick 0 to the result, without start-up and shutdown
        "ticks_per_s": ticks / loop_s if loop_s else None,
        "latency_ms": latency,
        "services": {name: {"received": s.received, "published": s.published,
                            "dropped": s.dropped, "drop_reasons": s.drop_reasons}
                     for name, s in stats.items()},
        "exit_codes": codes,
        "restarts": restarts,
        "files": {"log": str(out / "log.mcap"), "video": str(out / "video.mp4") if video else None},
    }


def account_instances_and_log(summary: dict[str, Any], instances: dict[str, dict[int, Any]],
                              out: Path, robot: str, result: Any) -> None:
    """Add to summary.json what restarts hide: ``services.<name>`` becomes the total over every
    instance of a restarted service, with ``instances`` listing each one's counts (its last
    stats); ``log`` says which ticks no log segment holds (lcnav/logtools.py ``continuity``)."""
    from lcnav import logtools

    for name, by_run in instances.items():
        entry = summary["services"].get(name)
        if entry is None or len(by_run) < 2:
            continue
        runs = [{"instance": k, "received": s.received, "published": s.published,
                 "dropped": s.dropped, "drop_reasons": s.drop_reasons}
                for k, s in sorted(by_run.items())]
        for field in ("received", "published", "dropped", "drop_reasons"):
            total: dict[str, int] = {}
            for r in runs:
                for k, v in r[field].items():
                    total[k] = total.get(k, 0) + v
            entry[field] = total
        entry["instances"] = runs
    try:
        summary["log"] = logtools.continuity(
            out / "log.mcap", robot,
            final_tick=result.metrics.ticks - 1 if result is not None else None)
    except FileNotFoundError:
        summary["log"] = None  # no logger ran


def _m(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f} m"


def print_summary(summary: dict[str, Any], out: Path) -> None:
    m = summary["metrics"]
    print(f"outcome: {summary['outcome']}  ({summary['mode']}, perception "
          f"{summary['perception']}, {summary['wall_s']:.1f} s wall)")
    if m.get("I_v") is not None:
        print(f"  I_v {m['I_v']:.4f}  I_w {m['I_w']:.4f}  path {m['path_length_m']:.2f} m  "
              f"min clearance {_m(m['min_clearance_m'])}  ticks {m['ticks']} "
              f"({summary['ticks_per_s'] or 0:.0f}/s)  missed {summary['missed_ticks']}")
    for hop, lat in summary["latency_ms"].items():
        if hop.endswith("->logger") or hop.startswith(("goal", "stats")):
            continue  # every hop is in summary.json; print the control loop's
        print(f"  latency {hop}: p50 {lat['p50_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms")
    drops = {n: sum(s["dropped"].values()) for n, s in summary["services"].items()}
    print("  drops per service: " + ", ".join(f"{n} {d}" for n, d in drops.items()))
    log = summary.get("log")
    for g in (log or {}).get("missing", ()):
        print(f"  log: ticks {g['first_tick']}-{g['last_tick']} ({g['ticks']} ticks) are in no "
              f"segment ({g['where']}); `lcnav log info {out}` says more")
    print(f"wrote {out / 'summary.json'}, {out / 'log.mcap'}"
          + (f", {out / 'video.mp4'}" if summary["files"]["video"] else ""))


def register(subparsers: Any) -> None:
    up = subparsers.add_parser(
        "up", help="run the multi-process stack over Zenoh; writes log.mcap, summary.json, video",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    up.add_argument("scenario", nargs="?", default="default",
                    help="scenario YAML file or shipped name (default: default)")
    clock = up.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true", default=True,
                       help="tick by tick, deterministic (the default)")
    clock.add_argument("--realtime", action="store_true", help="the world steps on the wall clock")
    up.add_argument("--rate", type=float, default=None, help="real-time tick rate in Hz "
                    "(default 1/dt = 20)")
    up.add_argument("--seed", type=int, default=0)
    up.add_argument("--perception", choices=("truth", "estimated"), default="truth")
    up.add_argument("--no-af", action="store_true", help="adaptive function off")
    up.add_argument("--no-safety", action="store_true", help="safety mode off")
    up.add_argument("--no-video", action="store_true", help="do not start the live renderer")
    up.add_argument("--out", default="runs/up", help="output directory (default runs/up)")
    up.add_argument("--robot", default="r1", help="robot name (topics lcnav/<robot>/...)")
    up.add_argument("--robots", type=int, default=1, metavar="N",
                    help="N robots r1..rN in one world, each with its own navigator (and "
                    "estimator), seeing the others as moving obstacles; placed antipodally")
    up.add_argument("--stack", default=str(STACK_FILE),
                    help="stack file (default deploy/stack.yaml)")
    up.add_argument("--zenoh-config", type=Path, default=None,
                    help="Zenoh JSON5 config for every process, e.g. deploy/zenoh/secure/ "
                    "(default: the run's authenticated bus on 127.0.0.1)")
    up.add_argument("--port", type=int, default=None,
                    help="the bus's port on 127.0.0.1 (default: a free one)")
    up.add_argument("--open-bus", action="store_true",
                    help="no credentials nor access control: the peer-to-peer mesh of "
                    "services/bus/transport.py, which any local process can join (default: the "
                    "run's "
                    "router admits only this run's processes, each with its own credentials in "
                    "DIR/bus, and lets each publish only its own topics)")
    up.add_argument("--start-timeout", type=float, default=30.0,
                    help="seconds to wait for every service to come alive")
    up.add_argument("--no-restart", action="store_true",
                    help="a crashed service stops the stack, whatever its restart policy")
    up.add_argument("--quiet", action="store_true", help="no progress bar")
    up.add_argument("--inject-loss", type=float, default=0.0, metavar="P",
                    help="fault injection: every service drops each received sample with "
                    "probability P (seeded by --seed; counted in summary.json's drops)")
    up.add_argument("--inject-delay-ms", type=float, default=0.0, metavar="D",
                    help="fault injection: every service receives each sample D ms late")
    mav = up.add_argument_group("MAVLink mode (deploy/stack-mavlink.yaml)")
    mav.add_argument("--vehicle", default=None, metavar="mavlink:URL",
                     help="drive a MAVLink rover (e.g. mavlink:tcp:127.0.0.1:5760): the "
                     "autopilot owns the motion, the scenario is placed around its pose")
    mav.add_argument("--arm", action="store_true", help="let the bridge arm the vehicle")
    mav.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    mav.add_argument("--wp-speed", type=float, default=2.0,
                     help="m/s: the speed limit assumed when the vehicle's WP_SPEED cannot be "
                     "read (the navigator's v_max is capped by the vehicle's)")
    mav.add_argument("--signing-key", default=None, metavar="FILE",
                     help="MAVLink 2 signing key file for the bridge")
    up.set_defaults(func=run_up)
