"""Signal trials on a real `lcnav up`, shared by tests/faults/test_signals.py (a few) and
benchmarks/bench_signals.py (many).

A trial starts ``lcnav up`` (lockstep, real time, or MAVLink mode against the project's rover
simulator, run here on a thread so its record of accepted setpoints is at hand) on a scenario
whose target is out of reach, waits until the robot drives (poses on the bus; in MAVLink mode
the rover's own speed), and ends the launcher one way (`HOWS`). Then it waits for the launcher
and for every service of the run to exit and reads back what happened:

* ``exit_code`` of the launcher (or of `timeout`), and ``summary.json`` if written;
* ``orphans``: services of the run still alive ORPHAN_WAIT_S after the launcher ended (found
  in /proc by the run's rendezvous endpoint on their command line; zombies are dead);
* ``stop_s``: from the signal to the zero command reaching the vehicle: in simulation the
  world's own log line "stopped integrating ... at wall time T" (no integration after it), in
  MAVLink mode the first zero guided target the rover simulator accepted after the signal;
* ``nonzero_after_zero``: MAVLink: non-zero targets the rover accepted after that zero one;
* ``services_gone_s``: from the signal to the last service's exit (polled every 10 ms).

Every wait is on an event (a pose, a file, a process exit) with a generous deadline; nothing
here asserts a duration.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from emulators.rover_sim import GuidedTarget, RoverParams, RoverServer
from services.bus import transport as tr
from tests.services.zenoh_worker import REPO, free_port
from tests.stack.stackrun import (
    ENDLESS_SCENARIO,
    observer_config,
    service_name,
    stack_pids,
    wait_until,
)

MODES = ("lockstep", "realtime", "mavlink")
HOWS = {
    "TERM": "SIGTERM to the launcher (kill, docker stop's first step)",
    "HUP": "SIGHUP to the launcher (its terminal closed)",
    "INT": "SIGINT to the launcher (Ctrl-C; systemctl stop of deploy/systemd's unit)",
    "PIPE": "the reader of the launcher's stdout/stderr pipe goes (| head -1, tee killed)",
    "INT+PIPE": "Ctrl-C while piped into tee: SIGINT, and the reader gone with it",
    "GROUP-TERM": "systemctl stop with KillMode=control-group: SIGTERM to every process",
    "TIMEOUT": "under `timeout 600`: SIGTERM to timeout, which forwards it",
    "TERM+KILL": "docker stop: SIGTERM, then SIGKILL mid-shutdown (once the world is gone)",
    "KILL": "SIGKILL to the launcher (the OOM killer): the services must stop by themselves",
    "ERROR": "an exception in the launcher's loop (injected: FAULTY_LAUNCHER)",
}
EXPECTED_EXIT = {"TERM": 143, "HUP": 129, "INT": 130, "PIPE": 141, "INT+PIPE": 130,
                 "GROUP-TERM": 143, "TIMEOUT": 143, "TERM+KILL": -9, "KILL": -9, "ERROR": 2}
SERVICES = {"lockstep": {"logger", "navigator", "world"},
            "realtime": {"logger", "navigator", "world"},
            "mavlink": {"logger", "navigator", "mavlink_bridge", "vehicle_world"}}
DRIVE_TICKS = 30
"""The signal comes once the world has published this tick (1.5 s of driving in real time)."""
DRIVE_SPEED_M_S = 0.3
"""MAVLink: the signal comes once the rover drives at least this fast."""
START_TIMEOUT_S = 120.0
EXIT_TIMEOUT_S = 60.0
ORPHAN_WAIT_S = 20.0
WORLD_STOPPED = re.compile(r"stopped integrating after tick \d+ at wall time ([0-9.]+)")
FAULTY_LAUNCHER = """
import os, sys
from pathlib import Path
from lcnav import launcher
supervise = launcher.Stack.supervise
def faulty(self, now, shutdown=None):
    if Path(os.environ["LCNAV_TEST_FAULT_FILE"]).exists():
        raise RuntimeError("injected launcher fault")
    return supervise(self, now, shutdown)
launcher.Stack.supervise = faulty
from lcnav.cli import main
sys.exit(main(sys.argv[1:]))
"""
"""`lcnav up` whose loop raises once the trial creates the file LCNAV_TEST_FAULT_FILE names."""
ROVER = RoverParams(frame="skid", ekf_delay_s=0.4, origin_delay_s=0.2, init_s=0.05)
"""The simulator with a short EKF timeline (SITL's is ~40 s)."""


@dataclass
class SignalResult:
    mode: str
    how: str
    exit_code: int | None
    summary: dict[str, Any] | None
    console: str
    services: dict[int, str]  # pid -> service, as running at the signal
    orphans: dict[int, str] = field(default_factory=dict)
    stop_s: float | None = None
    nonzero_after_zero: int = 0
    rover_at_rest: bool | None = None  # MAVLink: the rover's speed came down to 0
    services_gone_s: float | None = None
    out: Path | None = None

    @property
    def expected_exit(self) -> int:
        return EXPECTED_EXIT[self.how]

    def describe(self) -> str:
        return (f"{self.mode}/{self.how}: exit {self.exit_code} (expected {self.expected_exit}),"
                f" summary {'yes' if self.summary else 'no'}, orphans {self.orphans}, stop_s "
                f"{self.stop_s}\n--- console ---\n{self.console[-3000:]}")


class RoverRecord:
    """A rover simulator on a thread, with the monotonic time of every guided target it
    accepted (what the autopilot would act on)."""

    def __init__(self) -> None:
        self.server = RoverServer(ROVER, ports=[0])
        self.targets: list[tuple[float, GuidedTarget]] = []
        sim = self.server.sim
        apply = sim._apply

        def recording_apply(decision: Any, now: float) -> None:
            apply(decision, now)
            if decision.target is not None:
                self.targets.append((time.monotonic(), decision.target))

        sim._apply = recording_apply  # type: ignore[method-assign]

    @property
    def port(self) -> int:
        return self.server.ports[0]

    def speed_m_s(self) -> float:
        with self.server.lock:
            return abs(self.server.sim.state.speed_m_s)

    def __enter__(self) -> RoverRecord:
        self.server.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.stop()


def is_zero(target: GuidedTarget) -> bool:
    return target.kind == "stop" or (target.kind == "rate" and target.speed_m_s == 0.0
                                     and target.yaw_rate_rad_s == 0.0)


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


class _Drain:
    """Reads the launcher's piped output from the test's thread without blocking, so the
    pipe never fills; `close` is the reader going away."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None
        self.pipe = proc.stdout
        fd = self.pipe.fileno()
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) | os.O_NONBLOCK)
        self.data = bytearray()

    def poll(self) -> None:
        if self.pipe.closed:
            return
        with contextlib.suppress(BlockingIOError):
            while chunk := os.read(self.pipe.fileno(), 65536):
                self.data += chunk

    def close(self) -> None:
        self.poll()
        self.pipe.close()


@contextlib.contextmanager
def _bus(port: int, out: Path) -> Iterator[tr.Node]:
    """On the run's authenticated bus, with its read-only observer credentials."""
    cfg = tr.make_config(observer_config(out), connect=[f"tcp/127.0.0.1:{port}"])
    with tr.open_node(cfg, "r1", "signaltrial") as node:
        yield node


def run_trial(mode: str, how: str, base: Path) -> SignalResult:
    """One trial under `base`; never leaves a process behind (what is left is counted as an
    orphan, then killed)."""
    assert mode in MODES and how in HOWS, (mode, how)
    base.mkdir(parents=True, exist_ok=True)
    scenario = base / "endless.yaml"
    scenario.write_text(ENDLESS_SCENARIO)
    out = base / "run"
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with contextlib.ExitStack() as stack:
        rover = stack.enter_context(RoverRecord()) if mode == "mavlink" else None
        flags = {"lockstep": ["--lockstep"], "realtime": ["--realtime"],
                 "mavlink": ["--vehicle", f"mavlink:tcp:127.0.0.1:{rover.port if rover else 0}",
                             "--arm"]}[mode]
        piped = how in ("PIPE", "INT+PIPE")
        fault = base / "raise-now"
        fault.unlink(missing_ok=True)
        argv = [sys.executable, *(["-c", FAULTY_LAUNCHER] if how == "ERROR" else
                                  ["-m", "lcnav.cli"]),
                "up", str(scenario), "--out", str(out), "--port", str(port), "--no-video",
                *flags, *([] if piped else ["--quiet"])]
        if how == "TIMEOUT":
            argv = ["timeout", "600", *argv]
        console = base / "console.txt"
        with open(console, "wb") as fh:
            proc = subprocess.Popen(argv, cwd=REPO, stdin=subprocess.DEVNULL,
                                    env=os.environ | {"LCNAV_TEST_FAULT_FILE": str(fault)},
                                    stdout=subprocess.PIPE if piped else fh,
                                    stderr=subprocess.STDOUT)
        drain = _Drain(proc) if piped else None
        services: dict[int, str] = {}
        try:
            launcher = proc.pid
            if how == "TIMEOUT":
                launcher = wait_until(lambda: (_children(proc.pid) or [None])[0], 30.0,
                                      "the launcher under timeout")
            _wait_driving(mode, port, out, rover, drain, proc)
            services = wait_until(lambda: _services(endpoint, mode), 30.0,
                                  f"every service of the {mode} stack in /proc")
            t_wall, t_mono = time.time(), time.monotonic()
            _deliver(how, proc, launcher, services, drain, fault)
            code = proc.wait(timeout=EXIT_TIMEOUT_S)
            gone = _wait_gone(services)
            res = SignalResult(mode, how, code, _summary(out), "", services, out=out)
            res.services_gone_s = None if gone is None else gone - t_mono
            res.orphans = {p: n for p, n in services.items() if _alive(p)}
            if rover is not None:
                _rover_stop(res, rover, t_mono)
            else:
                _world_stop(res, out, t_wall)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            for pid in [*services, *stack_pids(endpoint)]:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            if drain is not None and not drain.pipe.closed:
                drain.close()
        res.console = console.read_text(errors="replace") + (
            drain.data.decode(errors="replace") if drain else "")
        return res


def _services(endpoint: str, mode: str) -> dict[int, str] | None:
    found = {pid: service_name(cmd) for pid, cmd in stack_pids(endpoint).items()}
    return found if set(found.values()) >= SERVICES[mode] else None


def _wait_driving(mode: str, port: int, out: Path, rover: RoverRecord | None,
                  drain: _Drain | None, proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S

    def check() -> None:
        if drain is not None:
            drain.poll()
        if proc.poll() is not None:
            raise AssertionError(f"lcnav up ended before the signal (exit {proc.returncode})")
        if time.monotonic() > deadline:
            raise AssertionError(f"the {mode} stack did not drive within {START_TIMEOUT_S} s")

    if rover is not None:
        while rover.speed_m_s() < DRIVE_SPEED_M_S:
            check()
            time.sleep(0.02)
        return
    with _bus(port, out) as node:
        poses = node.subscribe("pose")
        while True:
            check()
            with contextlib.suppress(tr.TransportError):  # not yet: look at the process
                poses.wait_for(lambda p: p.tick >= DRIVE_TICKS, timeout_s=0.1)
                return


def _deliver(how: str, proc: subprocess.Popen[bytes], launcher: int,
             services: dict[int, str], drain: _Drain | None, fault: Path) -> None:
    if how in ("TERM", "HUP", "INT", "INT+PIPE", "KILL"):
        sig = {"TERM": signal.SIGTERM, "HUP": signal.SIGHUP, "KILL": signal.SIGKILL}.get(
            how, signal.SIGINT)
        os.kill(launcher, sig)
    if how in ("PIPE", "INT+PIPE"):
        assert drain is not None
        drain.close()
    elif how == "GROUP-TERM":
        for pid in (launcher, *services):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGTERM)
    elif how == "TIMEOUT":
        os.kill(proc.pid, signal.SIGTERM)
    elif how == "ERROR":
        fault.touch()
    elif how == "TERM+KILL":
        os.kill(launcher, signal.SIGTERM)
        # The grace period ends mid-shutdown: once the first service (the world, or the
        # MAVLink bridge: stop_first) is gone, the launcher is killed.
        wait_until(lambda: not all(_alive(p) for p in services), 30.0,
                   "the first service to stop", poll_s=0.005)
        os.kill(launcher, signal.SIGKILL)


def _wait_gone(services: dict[int, str]) -> float | None:
    """Monotonic time when the last service had exited; None if some never did."""
    deadline = time.monotonic() + ORPHAN_WAIT_S
    while any(_alive(p) for p in services):
        if time.monotonic() > deadline:
            return None
        time.sleep(0.01)
    return time.monotonic()


def _summary(out: Path) -> dict[str, Any] | None:
    path = out / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _world_stop(res: SignalResult, out: Path, t_wall: float) -> None:
    try:
        found = WORLD_STOPPED.findall((out / "world.log").read_text())
    except OSError:
        return
    if found:  # the log is appended to: this run's line is the last
        res.stop_s = float(found[-1]) - t_wall


def _rover_stop(res: SignalResult, rover: RoverRecord, t_mono: float) -> None:
    after = [(t, g) for t, g in list(rover.targets) if t >= t_mono]
    zero = next((i for i, (_, g) in enumerate(after) if is_zero(g)), None)
    if zero is not None:
        res.stop_s = after[zero][0] - t_mono
        res.nonzero_after_zero = sum(not is_zero(g) for _, g in after[zero:])
    # It brakes at ATC_ACCEL_MAX (1 m/s^2) from about 1 m/s: at rest about a second later.
    deadline = time.monotonic() + 10.0
    while rover.speed_m_s() > 1e-3 and time.monotonic() < deadline:
        time.sleep(0.02)
    res.rover_at_rest = rover.speed_m_s() <= 1e-3

