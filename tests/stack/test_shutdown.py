"""Ending a run early leaves nothing behind.

- Ctrl-C (SIGINT to `lcnav up`) mid-run: exit code 130, summary.json says "interrupted",
  log.mcap is a finished, readable file holding the run so far, and no process of the stack
  is left.
- A crashed service (SIGKILL to the navigator mid-run): the launcher ends with the error exit
  code and a message naming the navigator, and no process of the stack is left.

A run's processes are found in /proc by the rendezvous endpoint on their command line (unique
per run: an OS-chosen port). The crash test runs a copy of deploy/stack.yaml in which every
service's restart policy is "stop", so what it tests does not depend on the shipped policy.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest
import yaml

from lcnav.launcher import EXIT, STACK_FILE
from services.bus import messages as msgs
from services.bus import topics
from tests.stack.stackrun import (
    Run,
    bus,
    endless_scenario,
    read_mcap,
    running,
    service_name,
    stack_pids,
    wait_until,
)

pytestmark = pytest.mark.stack

LOCKSTEP_SERVICES = {"logger", "navigator", "world"}


def _services_up(run: Run) -> dict[int, str]:
    """PID -> service of the run's children, once all of them are running."""
    def found() -> dict[int, str] | None:
        pids = {pid: service_name(cmd) for pid, cmd in run.service_pids().items()}
        return pids if set(pids.values()) >= LOCKSTEP_SERVICES else None

    return wait_until(found, 60.0, "the stack's services in /proc")


def _assert_nothing_left(run: Run, pids: dict[int, str]) -> None:
    left = {pid: name for pid, name in pids.items() if Path(f"/proc/{pid}").exists()
            and pid in stack_pids(run.endpoint)}
    assert not left, f"processes left behind: {left}"
    assert not stack_pids(run.endpoint), stack_pids(run.endpoint)
    assert not stack_pids(str(run.out)), stack_pids(str(run.out))


def test_ctrl_c_mid_run(tmp_path: Path) -> None:
    out = tmp_path / "int"
    with running(endless_scenario(tmp_path), out, "--lockstep") as run:
        with bus(run) as node:
            poses = node.subscribe("pose")
            poses.wait_for(lambda p: p.tick >= 40, timeout_s=120.0)
            pids = _services_up(run)
            run.proc.send_signal(signal.SIGINT)
            code = run.wait(timeout_s=60.0)
            last_seen = poses.latest
        summary = run.summary()
        console = run.text()
        _assert_nothing_left(run, pids)

    assert code == EXIT["interrupted"] == 130, console
    assert summary["outcome"] == "interrupted"
    assert summary["exit_codes"].keys() == LOCKSTEP_SERVICES
    log = read_mcap(out / "log.mcap")  # finished: it has its summary section
    key = topics.key("r1", "pose")
    ticks = sorted(msgs.Pose.decode(m.data).tick for m in log if m.topic == key)
    assert ticks[0] == 0 and ticks == list(range(len(ticks)))
    assert last_seen is not None and ticks[-1] >= 40
    # The world reports how it ended: stopped from outside, never reached or collided.
    results = [msgs.RunResult.decode(m.data) for m in log if m.topic == topics.key("r1", "result")]
    assert [r.outcome for r in results] in ([], ["stopped"]), results


def test_crashed_navigator_ends_the_run(tmp_path: Path) -> None:
    stack = yaml.safe_load(STACK_FILE.read_text())
    for service in stack["services"]:
        service["restart"] = "stop"
    stack_file = tmp_path / "stack.yaml"
    stack_file.write_text(yaml.safe_dump(stack))
    out = tmp_path / "crash"
    with running(endless_scenario(tmp_path), out, "--lockstep", "--stack",
                 str(stack_file)) as run:
        with bus(run) as node:
            node.subscribe("pose").wait_for(lambda p: p.tick >= 40, timeout_s=120.0)
            pids = _services_up(run)
            (nav,) = (pid for pid, name in pids.items() if name == "navigator")
            os.kill(nav, signal.SIGKILL)
            code = run.wait(timeout_s=90.0)
        console = run.text()
        _assert_nothing_left(run, pids)

    assert code == EXIT["error"] == 2, console
    assert "navigator" in console and "exited before the run ended" in console, console
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "error" and summary["failed_services"] == ["navigator"]
    assert summary["exit_codes"]["navigator"] == -signal.SIGKILL
