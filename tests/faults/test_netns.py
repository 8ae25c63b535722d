"""The stack split across hosts through a Zenoh router, in network namespaces made here.

Three namespaces stand for three hosts, joined by two veth pairs (private 10.77.0.0/16
addresses that exist only inside these namespaces)::

    host A (world, probe)            router host              host B (navigator)
    lna 10.77.1.2/24  <-- veth -->  lra 10.77.1.1/24
                                    lrb 10.77.2.1/24  <-- veth -->  lnb 10.77.2.2/24

The router is ``python -m services.bus.transport --router`` listening on its two addresses; the
world (host A) and the navigator (host B) run in real time on the ``default`` scenario with
``deploy/zenoh/client-via-router.json5`` and ``--connect`` pointing at their side of the
router. A probe in host A prints the world's poses with their receipt time.

Oracles: the robot drives (the pose advances); taking the router's veth to host B down stops
the robot (the world's own poses, seen in host A, stop changing) no later than the cmd_vel
stale bound plus one tick after the cut, and not before the stale bound minus the ticks a
command can be old when the link is cut; bringing the link back up makes it drive again.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from services.bus import topics

REPO = Path(__file__).resolve().parents[2]
CLIENT = REPO / "deploy" / "zenoh" / "client-via-router.json5"
ROUTER_PORT = 7447  # inside the router's own namespace: no clash with anything on the machine
STALE_S = topics.TOPICS["cmd_vel"].stale_s or 0.3
TICK_S = 0.05  # the default scenario's dt (checked against the scenario below)
#: What the stop measurement may add to the world's own reaction: the probe sees the stop in
#: the pose published right after the decision, one router hop later, on a loaded machine.
MEASURE_SLACK_S = 0.1

pytestmark = [pytest.mark.stack, pytest.mark.slow]


def _ip(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *argv], capture_output=True, text=True, timeout=10)


def _must(*argv: str) -> None:
    r = _ip(*argv)
    assert r.returncode == 0, f"ip {' '.join(argv)}: {r.stderr.strip()}"


@dataclass(frozen=True)
class Hosts:
    a: str
    router: str
    b: str
    router_a_ip: str = "10.77.1.1"
    router_b_ip: str = "10.77.2.1"
    router_b_dev: str = ""


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    """Three fresh namespaces joined by veths; deleted (with their veths) afterwards."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (ip netns add)")
    if shutil.which("ip") is None:
        pytest.skip("iproute2 'ip' is not installed (apt-get install iproute2)")
    sfx = str(os.getpid() % 100000)
    names = Hosts(a=f"lcnav-a-{sfx}", router=f"lcnav-r-{sfx}", b=f"lcnav-b-{sfx}",
                  router_b_dev=f"lrb{sfx}")
    made: list[str] = []
    try:
        for ns in (names.a, names.router, names.b):
            r = _ip("netns", "add", ns)
            if r.returncode != 0:
                pytest.skip(f"'ip netns add' is not available here: {r.stderr.strip()}")
            made.append(ns)
            _must("-n", ns, "link", "set", "lo", "up")
        for side, host, host_ip, router_ip in (("a", names.a, "10.77.1.2", names.router_a_ip),
                                               ("b", names.b, "10.77.2.2", names.router_b_ip)):
            host_dev, router_dev = f"ln{side}{sfx}", f"lr{side}{sfx}"
            _must("link", "add", host_dev, "netns", host, "type", "veth",
                  "peer", "name", router_dev, "netns", names.router)
            _must("-n", host, "addr", "add", f"{host_ip}/24", "dev", host_dev)
            _must("-n", names.router, "addr", "add", f"{router_ip}/24", "dev", router_dev)
            _must("-n", host, "link", "set", host_dev, "up")
            _must("-n", names.router, "link", "set", router_dev, "up")
        yield names
    finally:
        for ns in made:
            _ip("netns", "del", ns)


class Procs:
    """Processes started in namespaces; all stopped (TERM, then KILL) by ``stop_all``."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen[str]] = {}

    def start(self, name: str, ns: str, *argv: str) -> subprocess.Popen[str]:
        # The probe exits when its stdin closes: give it a pipe that stays open until then.
        proc = subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, *argv], cwd=REPO, text=True,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.procs[name] = proc
        return proc

    def check_alive(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                err = proc.stderr.read() if proc.stderr is not None else ""
                raise AssertionError(f"{name} exited with {proc.returncode}: {err[-3000:]}")

    def stop_all(self) -> dict[str, str]:
        errs = {}
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.terminate()
        for name, proc in self.procs.items():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            # stdout may be another thread's to read (the probe's); stderr is ours.
            errs[name] = proc.stderr.read() if proc.stderr is not None else ""
            for pipe in (proc.stdin, proc.stdout, proc.stderr):
                if pipe is not None:
                    pipe.close()
        return errs


@dataclass(frozen=True)
class PoseSeen:
    t: float  # monotonic receipt time in host A
    tick: int
    x: float
    y: float
    th: float
    v: float
    w: float

    @property
    def stopped(self) -> bool:
        """The world applied a zero command in the step that led here."""
        return self.v == 0.0 and self.w == 0.0


class PoseLog:
    """The probe's poses, read from its stdout on a thread; waits on conditions."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.cond = threading.Condition()
        self.poses: list[PoseSeen] = []
        self.connected = False
        self._proc = proc
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            obj = json.loads(line)
            with self.cond:
                if "connected" in obj:
                    self.connected = True
                else:
                    self.poses.append(PoseSeen(**obj))
                self.cond.notify_all()

    def wait(self, what: str, pred: Callable[[list[PoseSeen]], object], timeout_s: float,
             procs: Procs) -> object:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                got = pred(self.poses)
                if got:
                    return got
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    last = self.poses[-3:]
                    raise AssertionError(f"{what}: not within {timeout_s} s; last poses {last}")
                self.cond.wait(min(remaining, 0.5))
                procs.check_alive()


def _moved_since(t0: float, dist_m: float) -> Callable[[list[PoseSeen]], PoseSeen | None]:
    """The first pose received after ``t0`` that is ``dist_m`` away from the first one after
    ``t0`` (None while there is none)."""

    def pred(poses: list[PoseSeen]) -> PoseSeen | None:
        after = [p for p in poses if p.t >= t0]
        for p in after[1:]:
            if math.hypot(p.x - after[0].x, p.y - after[0].y) >= dist_m:
                return p
        return None

    return pred


def test_cutting_the_link_to_the_navigator_host_stops_the_robot(hosts: Hosts) -> None:
    from lcnav_core.scenario import load_scenario

    assert load_scenario("default").navigator.dt_s == TICK_S
    client = ["--zenoh-config", str(CLIENT)]
    via_a = [*client, "--connect", f"tcp/{hosts.router_a_ip}:{ROUTER_PORT}"]
    via_b = [*client, "--connect", f"tcp/{hosts.router_b_ip}:{ROUTER_PORT}"]
    procs = Procs()
    try:
        procs.start("router", hosts.router, "-m", "services.bus.transport", "--router",
                    "--listen", f"tcp/{hosts.router_a_ip}:{ROUTER_PORT}",
                    "--listen", f"tcp/{hosts.router_b_ip}:{ROUTER_PORT}")
        probe = procs.start("probe", hosts.a, "-m", "tests.faults.worker", "probe", *via_a)
        log = PoseLog(probe)
        procs.start("navigator", hosts.b, "-m", "services.navigator", "--mode", "realtime",
                    "--scenario", "default", *via_b)
        procs.start("world", hosts.a, "-m", "services.world", "--mode", "realtime",
                    "--scenario", "default", "--wait-for", "navigator", *via_a)

        # 1. The robot drives: its pose advances by 1 m (v_max 1 m/s), every step a move.
        log.wait("first pose", lambda ps: len(ps) > 0, 40.0, procs)
        t_first = log.poses[0].t
        log.wait("driving", _moved_since(t_first, 1.0), 15.0, procs)
        with log.cond:
            # From its first move on (the first command may take a few ticks to come through
            # the router on a loaded machine: the robot waits still till then).
            start = next(i for i, p in enumerate(log.poses) if not p.stopped)
            driving = log.poses[start:]
            moving = [p for p in driving if not p.stopped]
            assert len(moving) >= 15 and len(moving) >= len(driving) - 2, log.poses[-5:]

        # 2. Cut host B off the router: the world stops on the stale command.
        t_cut0 = time.monotonic()
        _must("-n", hosts.router, "link", "set", hosts.router_b_dev, "down")
        t_cut1 = time.monotonic()

        def first_stop(poses: list[PoseSeen]) -> PoseSeen | None:
            return next((p for p in poses if p.t > t_cut0 and p.stopped), None)

        stop = log.wait("stop after the cut", first_stop, 3.0, procs)
        assert isinstance(stop, PoseSeen)
        stop_s = stop.t - t_cut0
        # Held still while cut: 1 s more of poses, all at the stop position.
        t_hold = time.monotonic()
        log.wait("poses while cut", lambda ps: ps[-1].t > t_hold + 1.0, 3.0, procs)
        with log.cond:
            held = [p for p in log.poses if p.t >= stop.t]
        assert all(p.stopped and (p.x, p.y, p.th) == (held[0].x, held[0].y, held[0].th)
                   for p in held[1:]), held[:5]
        ticks_cut = held[-1].tick - stop.tick

        # 3. Restore the link: commands flow again and the robot drives on.
        t_up = time.monotonic()
        _must("-n", hosts.router, "link", "set", hosts.router_b_dev, "up")
        resumed = log.wait("drive after the link is restored",
                           lambda ps: next((p for p in ps if p.t > t_up and not p.stopped), None),
                           15.0, procs)
        assert isinstance(resumed, PoseSeen)
        resume_s = resumed.t - t_up
        log.wait("driving again", _moved_since(resumed.t, 0.3), 5.0, procs)
        procs.check_alive()
    finally:
        errs = procs.stop_all()

    print(f"netns: stop {stop_s:.3f} s after the cut (ip took {t_cut1 - t_cut0:.3f} s; bound "
          f"{STALE_S + TICK_S:.3f} s + {MEASURE_SLACK_S} s measurement), held {ticks_cut} "
          f"ticks, resumed {resume_s:.3f} s after the link came back")
    assert stop_s <= STALE_S + TICK_S + MEASURE_SLACK_S, (stop_s, errs["world"][-2000:])
    # Not earlier than staleness explains: the last command may be up to 2 ticks old at the cut.
    assert stop.t - t_cut1 >= STALE_S - 2 * TICK_S, stop_s
