"""Only the stack talks on its bus: `lcnav up`'s per-run credentials and access control.

Real processes: `lcnav up --lockstep` on the default scenario, and intruders
(``python -m tests.faults.worker intrude``) on the run's port from before tick 0 to after the
result. Each intruder subscribes to everything, answers every pose it sees with a command for
that tick (spin on the spot, as the foreign client of the issue did: it drove 44 of 58
ticks), and puts a forged ``result`` ("reached", which ended a run after 1 tick) every 50 ms.

Oracles:

* the run is untouched: lockstep is deterministic, so its outcome, tick count and final pose
  equal ``lcnav_core.sim.run_one`` bit for bit (a single forged command actuated, or a forged
  result taken, would change them), and no logged command carries the intruders' values;
* without credentials (a peer, as on the open mesh, or a client) or with a wrong password, an
  intruder receives nothing; a client's every attempt is refused;
* the control: an intruder holding a real identity of the run (the logger's, which may
  subscribe but not publish) receives the poses and answers them, so the attack is live; its
  commands and forged results are dropped by the router.

Second part, the access-control matrix, with the real router config ``lcnav up`` makes and
real client sessions: a put is delivered iff the stack file lists the topic in the service's
``publishes`` (on its robot), which the issue states as: ``cmd_vel`` only from the navigator,
``result`` only from the world, in MAVLink mode the pose and ``vehicle_status`` only from the
bridge. No observation window: each identity puts its forbidden messages and then an allowed
sentinel on the same link; the router forwards one link's messages in order, so once the
sentinel is in, a forbidden message that had passed would be in too.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from lcnav import launcher
from lcnav_core.scenario import load_scenario
from lcnav_core.sim import run_one
from services.bus import messages as m
from services.bus import topics
from services.bus import transport as tr
from tests.faults.worker import FORGED_V, FORGED_W
from tests.services.zenoh_worker import REPO, free_port
from tests.stack.stackrun import (
    bus,
    endless_scenario,
    read_mcap,
    running,
    service_name,
    stack_pids,
    up,
    wait_until,
)

pytestmark = pytest.mark.stack


def _client_file(path: Path, endpoint: str, auth: dict[str, str] | None) -> Path:
    cfg: dict[str, object] = {
        "mode": "client",
        "connect": {"endpoints": [endpoint], "exit_on_failure": True, "timeout_ms": 1000},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
    }
    if auth:
        cfg["transport"] = {"auth": {"usrpwd": auth}}
    path.write_text(json.dumps(cfg))
    return path


def _intruder(config: Path | None, endpoint: str) -> subprocess.Popen[str]:
    argv = [sys.executable, "-m", "tests.faults.worker", "intrude", "--robot", "r1",
            "--connect", endpoint, *(["--zenoh-config", str(config)] if config else [])]
    return subprocess.Popen(argv, cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _first_line(proc: subprocess.Popen[str]) -> dict[str, float]:
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line, proc.communicate()[1][-2000:]
    return dict(json.loads(line))


def test_intruders_get_nothing_drive_nothing_and_cannot_end_the_run(tmp_path: Path) -> None:
    sim = run_one(load_scenario("default"), seed=0)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "run"
    configs: dict[str, Path | None] = {
        "peer, no credentials": None,
        "client, no credentials": _client_file(tmp_path / "anon.json5", endpoint, None),
        "client, wrong password": _client_file(
            tmp_path / "wrong.json5", endpoint,
            {"user": "navigator", "password": "not-the-password"}),
        # the control: the logger's real identity of this run (read-only by the rules), taken
        # from the run directory as soon as `lcnav up` writes it
        "client, the logger's identity": out / "bus" / "logger.json5",
    }
    # The intruders are at the port before `lcnav up` starts, and go on after it has ended.
    intruders = {name: _intruder(cfg, endpoint) for name, cfg in configs.items()}
    run = None
    try:
        first = {name: _first_line(p) for name, p in intruders.items()}
        t_start = time.monotonic()
        run = up("default", out, "--lockstep", "--seed", "0", port=port)
        code = run.wait()
        t_end = time.monotonic()
        summary = run.summary()
        console = run.text()
    finally:
        reports = {}
        for name, proc in intruders.items():
            got, err = proc.communicate(input="", timeout=120)  # a guard: it exits on EOF
            assert proc.returncode == 0, (name, err[-2000:])
            reports[name] = json.loads(got.strip().splitlines()[-1])
        if run is not None:
            run.kill()

    # Every intruder was at it from before the start to after the end.
    for name, r in reports.items():
        assert first[name]["first_try"] < t_start and r["last_try"] > t_end, (name, r)
    # The run is the simulator's, bit for bit: nobody else drove a tick or ended it.
    assert code == 0 and summary["outcome"] == "reached", console
    assert summary["metrics"]["ticks"] == sim.metrics["ticks"]
    assert summary["final_pose"] == [float(v) for v in sim.final_pose]
    log = read_mcap(out / "log.mcap")
    cmds = [m.CmdVel.decode(x.data) for x in log if x.topic == topics.key("r1", "cmd_vel")]
    assert len(cmds) == sim.metrics["ticks"]
    assert not [c for c in cmds if (c.v_m_s, c.w_rad_s) == (FORGED_V, FORGED_W)]
    assert len([x for x in log if x.topic == topics.key("r1", "result")]) == 1
    # Without valid credentials: nothing received; clients refused at every attempt.
    for name in ("peer, no credentials", "client, no credentials", "client, wrong password"):
        assert reports[name]["received"] == 0, (name, reports[name])
    for name in ("client, no credentials", "client, wrong password"):
        r = reports[name]
        assert r["opened"] == 0 and r["refused"] >= 1, (name, r)
        assert "Unable to connect" in r["error"], r
    # The control was live: it saw the run and answered, and was not listened to.
    control = reports["client, the logger's identity"]
    assert control["received"] > 100 and control["put"]["cmd_vel"] > 100, control
    assert control["put"]["result"] > 0, control


def test_a_dead_router_stops_the_stack(tmp_path: Path) -> None:
    """The router is the bus: if it dies, nothing reaches the robot (it stops), and `lcnav
    up` stops the stack as on Ctrl-C instead of waiting for a result that cannot come."""
    scenario = endless_scenario(tmp_path)
    with running(scenario, tmp_path / "run", "--realtime") as run, bus(run) as node:
        node.subscribe("pose").wait_for(lambda p: p.tick >= 10, timeout_s=120.0)
        (router,) = wait_until(lambda: [pid for pid, cmd in stack_pids(str(run.out)).items()
                                        if service_name(cmd) == "transport"], 30.0, "router")
        os.kill(router, signal.SIGKILL)
        code = run.wait()
        summary = run.summary()
        assert code == 130 and summary["outcome"] == "interrupted", run.text()
        assert "the bus's router exited" in run.text()
        wait_until(lambda: not stack_pids(str(run.out)), 30.0, "every process of the run gone")


def test_a_held_port_is_a_clear_error(tmp_path: Path) -> None:
    """Someone listening on the port first cannot stand in for the router: `lcnav up` ends
    with a plain error (exit 2) and starts no service."""
    port = free_port()
    squatter = tr.make_config(listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    with tr.open_session(squatter):
        proc = subprocess.run(
            [sys.executable, "-m", "lcnav.cli", "up", "default", "--port", str(port),
             "--no-video", "--quiet", "--out", str(tmp_path / "run")],
            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "another process holds the port" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "run" / "log.mcap").exists()


# ---------------------------------------------------------------------------------------------
# The access-control matrix.

PROBES = ("cmd_vel", "result", "pose", "vehicle_status", "obstacles", "nav_state", "clock",
          "safety", "vehicle_limits")


class Delivered:
    """What an observer session received: key expression -> identities (from the payload)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.by_key: dict[str, set[str]] = {}
        self.sentinels: set[str] = set()

    def __call__(self, sample: zenoh.Sample) -> None:
        who, _, what = sample.payload.to_bytes().decode().partition("|")
        with self.cond:
            if what == "sentinel":
                self.sentinels.add(who)
            else:
                self.by_key.setdefault(str(sample.key_expr), set()).add(who)
            self.cond.notify_all()


def _matrix(tmp_path: Path, stack: Path, robots: list[str]) -> dict[str, set[str]]:
    """Every identity of ``stack`` puts every probe topic on every robot, through the router
    config `lcnav up` makes: which identities got through, per key expression."""
    specs = launcher.load_stack(stack)
    chosen = [dataclasses.replace(s, robot=r) if s.per_robot and len(robots) > 1 else s
              for s in specs for r in (robots if s.per_robot and len(robots) > 1 else [None])]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_bus = launcher.run_bus(tmp_path, endpoint, chosen, robots)
    delivered = Delivered()
    with tr.open_session(run_bus.router_config):
        run_bus.forget_dictionary()
        with tr.open_session(tr.make_config(run_bus.config_file("observer"))) as obs:
            sub = obs.declare_subscriber(topics.ALL_PATTERN, delivered)
            for ident in run_bus.identities:
                with tr.open_session(tr.make_config(run_bus.config_file(ident.name))) as s:
                    for robot in robots:
                        for t in PROBES:
                            s.put(topics.key(robot, t), f"{ident.name}|{t}".encode(),
                                  congestion_control=zenoh.CongestionControl.BLOCK)
                    home = ident.robot if ident.robot != "*" else robots[0]
                    s.put(topics.stats_key(home, ident.service), f"{ident.name}|sentinel",
                          congestion_control=zenoh.CongestionControl.BLOCK)
                    with delivered.cond:
                        assert delivered.cond.wait_for(
                            lambda i=ident: i.name in delivered.sentinels, 60.0), ident
            sub.undeclare()
    return delivered.by_key


def test_only_the_right_service_may_put_each_topic(tmp_path: Path) -> None:
    got = _matrix(tmp_path / "sim", launcher.STACK_FILE, ["r1"])
    assert got[topics.key("r1", "cmd_vel")] == {"navigator"}
    assert got[topics.key("r1", "result")] == {"world"}
    assert got[topics.key("r1", "pose")] == {"world"}
    assert got[topics.key("r1", "obstacles")] == {"world", "estimator"}
    assert got[topics.key("r1", "nav_state")] == {"navigator"}
    assert got[topics.key("r1", "clock")] == {"world"}
    assert got[topics.key("r1", "safety")] == {"navigator"}
    assert topics.key("r1", "vehicle_status") not in got  # nobody in this stack publishes it


def test_mavlink_mode_the_bridge_alone_gives_the_pose_and_status(tmp_path: Path) -> None:
    got = _matrix(tmp_path / "mav", launcher.MAVLINK_STACK_FILE, ["r1"])
    assert got[topics.key("r1", "pose")] == {"mavlink"}
    assert got[topics.key("r1", "vehicle_status")] == {"mavlink"}
    assert got[topics.key("r1", "vehicle_limits")] == {"mavlink"}
    assert got[topics.key("r1", "cmd_vel")] == {"navigator"}
    assert got[topics.key("r1", "result")] == {"world"}


def test_with_several_robots_a_navigator_commands_its_own_robot_only(tmp_path: Path) -> None:
    got = _matrix(tmp_path / "crowd", launcher.STACK_FILE, ["r1", "r2"])
    assert got[topics.key("r1", "cmd_vel")] == {"navigator@r1"}
    assert got[topics.key("r2", "cmd_vel")] == {"navigator@r2"}
    assert got[topics.key("r2", "pose")] == {"world"}
    assert got[topics.key("r2", "result")] == {"world"}


def test_credential_files_are_private_and_the_dictionary_is_gone(tmp_path: Path) -> None:
    specs = launcher.load_stack(launcher.STACK_FILE)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_bus = launcher.run_bus(tmp_path, endpoint, specs, ["r1"])
    assert (run_bus.directory.stat().st_mode & 0o777) == 0o700
    files = sorted(p.name for p in run_bus.directory.iterdir())
    assert files == sorted([*(f"{s.name}.json5" for s in specs), "observer.json5",
                            "launcher.json5", "router.json5", "credentials.txt"])
    for p in run_bus.directory.iterdir():
        assert (p.stat().st_mode & 0o777) == 0o600, p
    clients = [p for p in run_bus.directory.glob("*.json5") if p.name != "router.json5"]
    passwords = {json.loads(p.read_text())["transport"]["auth"]["usrpwd"]["password"]
                 for p in clients}
    assert len(passwords) == len(specs) + 2  # one per identity, none shared
    # a service's file holds its own password only; the router's holds none of them
    router_text = (run_bus.directory / "router.json5").read_text()
    assert not any(pw in router_text for pw in passwords)
    with tr.open_session(run_bus.router_config):
        run_bus.forget_dictionary()
        assert not run_bus.dictionary.exists()
        # ... and the router still admits the identities it read from it
        with tr.open_session(tr.make_config(run_bus.config_file("navigator"))) as s:
            assert list(s.info.routers_zid())
    # a second run makes new credentials: the first run's are worthless
    again = launcher.run_bus(tmp_path, endpoint, specs, ["r1"])
    new = {json.loads(p.read_text())["transport"]["auth"]["usrpwd"]["password"]
           for p in again.directory.glob("*.json5") if p.name != "router.json5"}
    assert not new & passwords


def test_a_service_publishing_an_unlisted_topic_fails_at_once(tmp_path: Path) -> None:
    """A topic missing from a service's `publishes` would be dropped at the router in
    silence; the service's own node refuses the publisher instead, naming the fix."""
    specs = launcher.load_stack(launcher.STACK_FILE)
    run_bus = launcher.run_bus(tmp_path, f"tcp/127.0.0.1:{free_port()}", specs, ["r1"])
    with tr.open_session(run_bus.router_config):
        cfg = tr.make_config(run_bus.config_file("navigator"))
        with tr.open_node(cfg, "r1", "navigator") as node:
            node.publisher("cmd_vel")  # listed
            node.publisher("stats/navigator")  # always
            with pytest.raises(tr.TransportError, match=r"may not publish 'pose'.*publishes"):
                node.publisher("pose")
