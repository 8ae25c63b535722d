"""Every way `lcnav up` can end early stops the robot and leaves no process behind.

Whole runs (tests/faults/signaltrials.py): a real `lcnav up` driving an endless scenario is
ended by `systemctl stop` (SIGTERM to every process of the unit, KillMode=control-group),
SIGHUP, `timeout`, a closed pipe (`| head -1`), Ctrl-C into a `| tee`, `docker stop` (SIGTERM,
then SIGKILL mid-shutdown), SIGKILL, and an exception in the launcher; in lockstep, real time
and MAVLink mode against the project's rover simulator. The launcher's own ends exit with
their documented code (130 / 143 / 129 / 141 / 2) and write summary.json saying who stopped
the run; the killed launcher's services stop the robot (the world's "stopped integrating"
line after the signal; the rover's last accepted target is a zero one and it comes to rest)
and exit by themselves (parent-death signal). No duration is asserted: the stop latencies are
benchmarks/bench_signals.py's.

Below them, the parts without processes of the stack: the safe output streams, the pipe
watch, the deferred section, the stop order, the SIGKILL fallback and the parent-death
signal on a plain child.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import pytest

from lcnav import launcher
from lcnav import shutdown as shutdown_module
from lcnav.shutdown import (
    EXIT_BROKEN_PIPE,
    REPEAT_GAP_S,
    Shutdown,
    StopRequested,
    _reader_gone,
    _SafeStream,
)
from services.bus import messages as msgs
from services.bus import topics
from tests.faults.signaltrials import SignalResult, run_trial
from tests.stack.stackrun import read_mcap, wait_until

STOPPED_BY = {"GROUP-TERM": "SIGTERM", "HUP": "SIGHUP", "TIMEOUT": "SIGTERM",
              "PIPE": "broken pipe", "INT+PIPE": "SIGINT", "TERM": "SIGTERM"}


def _stopped_in_order(res: SignalResult) -> None:
    """The launcher's own shutdown: its exit code, summary.json, every service gone after a
    clean stop of its own, the robot stopped after the signal."""
    assert res.exit_code == res.expected_exit, res.describe()
    assert res.summary is not None, res.describe()
    assert res.summary["outcome"] == "interrupted"
    assert res.summary["stopped_by"] == STOPPED_BY[res.how]
    assert res.summary["metrics"]["ticks"] > 0  # the world's "stopped" result: the run so far
    assert not res.orphans, res.describe()
    # Each service stopped by itself. Under GROUP-TERM the launcher's own SIGTERM may find one
    # that has already returned from main (Python resets its handlers while it finalizes).
    clean = {0, -signal.SIGTERM} if res.how == "GROUP-TERM" else {0}
    assert set(res.summary["exit_codes"].values()) <= clean, res.summary["exit_codes"]
    assert res.stop_s is not None and res.stop_s >= 0.0, res.describe()
    assert res.out is not None
    read_mcap(res.out / "log.mcap")  # finished: it has its summary section


# -- whole runs: the launcher shuts down ----------------------------------------------------------
@pytest.mark.stack
@pytest.mark.parametrize(("mode", "how"), [
    ("lockstep", "GROUP-TERM"),   # systemctl stop of a default unit
    ("realtime", "HUP"),          # the terminal closed
    ("realtime", "TIMEOUT"),      # timeout(1)
    ("lockstep", "PIPE"),         # lcnav up ... 2>&1 | head -1
    ("realtime", "INT+PIPE"),     # Ctrl-C on lcnav up ... 2>&1 | tee run.txt
])
def test_launcher_stops_the_stack_in_order(mode: str, how: str, tmp_path: Path) -> None:
    _stopped_in_order(run_trial(mode, how, tmp_path))


@pytest.mark.stack
def test_mavlink_sigterm_sends_the_zero_setpoint_first(tmp_path: Path) -> None:
    res = run_trial("mavlink", "TERM", tmp_path)
    _stopped_in_order(res)
    assert res.summary is not None and res.summary["mode"] == "mavlink"
    assert res.stop_s is not None, "the rover accepted no zero target after the signal"
    assert res.nonzero_after_zero == 0, res.describe()
    assert res.rover_at_rest, res.describe()


@pytest.mark.stack
def test_an_exception_in_the_launcher_stops_the_stack(tmp_path: Path) -> None:
    res = run_trial("lockstep", "ERROR", tmp_path)
    assert res.exit_code == 2, res.describe()
    assert res.summary is not None, res.describe()
    assert res.summary["outcome"] == "error"
    assert res.summary["launcher_error"] == "RuntimeError: injected launcher fault"
    assert "injected launcher fault" in res.console and "Traceback" in res.console
    assert not res.orphans, res.describe()
    assert set(res.summary["exit_codes"].values()) == {0}, res.summary["exit_codes"]


# -- whole runs: the launcher is killed -----------------------------------------------------------
@pytest.mark.stack
def test_services_of_a_killed_launcher_stop_by_themselves(tmp_path: Path) -> None:
    # docker stop: SIGTERM, and the grace period ends mid-shutdown (a plain SIGKILL: the
    # MAVLink test below, and benchmarks/bench_signals.py --hows KILL)
    res = run_trial("lockstep", "TERM+KILL", tmp_path)
    assert res.exit_code == -signal.SIGKILL, res.describe()
    assert not res.orphans, res.describe()
    assert res.stop_s is not None and res.stop_s >= 0.0, res.describe()
    assert res.out is not None
    # The logger got SIGTERM too (from the kernel, or from the launcher before it died) and
    # closed its file: the log is whole and ends with the world's "stopped" result.
    log = read_mcap(res.out / "log.mcap")
    poses = [msgs.Pose.decode(m.data).tick for m in log if m.topic == topics.key("r1", "pose")]
    assert poses and poses == sorted(poses) and poses[-1] >= 30


@pytest.mark.stack
def test_mavlink_bridge_of_a_killed_launcher_stops_the_rover(tmp_path: Path) -> None:
    res = run_trial("mavlink", "KILL", tmp_path)
    assert res.exit_code == -signal.SIGKILL, res.describe()
    assert not res.orphans, res.describe()
    assert res.stop_s is not None, "the rover accepted no zero target after the kill"
    assert res.nonzero_after_zero == 0, res.describe()
    assert res.rover_at_rest, res.describe()


# -- the parts ----------------------------------------------------------------------------------
def test_a_write_to_a_closed_pipe_is_dropped_and_asks_for_the_stop() -> None:
    r, w = os.pipe()
    os.close(r)  # the reader has gone
    stream = os.fdopen(w, "w", buffering=1)
    shutdown = Shutdown()
    safe = _SafeStream(stream, shutdown._on_broken_output)  # type: ignore[arg-type]
    assert safe.write("progress\n") == len("progress\n")  # no BrokenPipeError
    safe.flush()
    assert safe.broken and shutdown.reason == "broken pipe"
    with pytest.raises(StopRequested) as raised:
        shutdown.check()
    assert raised.value.exit_code == EXIT_BROKEN_PIPE == 141
    shutdown.check()  # raised once: the stop path itself is never interrupted
    with pytest.raises(OSError):
        stream.close()  # its buffer cannot be flushed either


def test_the_pipe_watch_sees_the_reader_go_without_a_write() -> None:
    r, w = os.pipe()
    try:
        assert not _reader_gone(w)
        os.close(r)
        assert _reader_gone(w)
    finally:
        os.close(w)


def test_a_signal_in_a_deferred_section_is_raised_after_it() -> None:
    shutdown = Shutdown()
    with shutdown.installed():
        done = []
        with pytest.raises(StopRequested) as raised, shutdown.deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            wait_until(lambda: shutdown.reason, 5.0, "the handler to run")
            done.append("the section ran to its end")
        assert done and raised.value.exit_code == 143
        shutdown._first_s -= REPEAT_GAP_S  # the first one came a while ago
        os.kill(os.getpid(), signal.SIGHUP)  # a second one: counted, not raised
        wait_until(lambda: shutdown.hurried(), 5.0, "the handler to run")
        assert shutdown.reason == "SIGTERM"
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_two_signals_at_once_are_one_request(monkeypatch: pytest.MonkeyPatch) -> None:
    """`timeout` sends SIGTERM to the launcher and then to its process group: not a hurry."""
    now = [100.0]
    monkeypatch.setattr(shutdown_module, "time", types.SimpleNamespace(monotonic=lambda: now[0]))
    shutdown = Shutdown()
    shutdown._request("SIGTERM", 143)
    now[0] += 0.01
    shutdown._request("SIGTERM", 143)
    assert not shutdown.hurried()
    now[0] += REPEAT_GAP_S
    shutdown._request("SIGINT", 130)  # someone asks again: the stop must hurry
    assert shutdown.hurried() and (shutdown.reason, shutdown.exit_code) == ("SIGTERM", 143)


def _stack(tmp_path: Path, yaml_text: str) -> launcher.Stack:
    path = tmp_path / "stack.yaml"
    path.write_text(textwrap.dedent(yaml_text))
    return launcher.Stack(launcher.load_stack(path), {}, [], tmp_path, "r1")


def test_services_that_command_the_vehicle_stop_first(tmp_path: Path) -> None:
    stack = _stack(tmp_path, """\
        services:
          - {name: renderer, module: m}
          - {name: logger, module: m}
          - {name: navigator, module: m}
          - {name: mavlink, module: m, stop_first: true}
          - {name: world, module: m}
        """)
    stack.procs = dict.fromkeys(("renderer", "logger", "navigator", "mavlink", "world"))  # type: ignore[arg-type]
    assert stack.stop_order() == ["mavlink", "world", "navigator", "logger", "renderer"]
    shipped = launcher.load_stack(launcher.STACK_FILE)
    assert [s.name for s in shipped if s.stop_first] == ["world"]
    mav = launcher.load_stack(launcher.MAVLINK_STACK_FILE)
    assert [s.name for s in mav if s.stop_first] == ["mavlink"]


IGNORES_TERM = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); " \
               "print('ready', flush=True); time.sleep(600)"


def test_a_second_signal_cuts_the_grace_period(tmp_path: Path) -> None:
    stack = _stack(tmp_path, """\
        services:
          - {name: stubborn, module: m, grace_s: 600}
        """)
    proc = subprocess.Popen([sys.executable, "-c", IGNORES_TERM], stdout=subprocess.PIPE,
                            start_new_session=True)  # as Stack.start does
    stack.procs["stubborn"] = proc
    with proc.stdout:  # type: ignore[union-attr]
        assert proc.stdout is not None and proc.stdout.readline() == b"ready\n"
        # Without the hurry this would wait the 600 s grace (and the test time out).
        codes = stack.stop(hurry=lambda: True)
    assert codes == {"stubborn": -signal.SIGKILL}


ORPHAN_PARENT = """
import subprocess, sys
from lcnav.shutdown import child_setup
import os
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"],
                         preexec_fn=child_setup(os.getpid()))
print(child.pid, flush=True)
import time; time.sleep(600)
"""


def test_a_child_gets_sigterm_when_its_launcher_is_killed() -> None:
    parent = subprocess.Popen([sys.executable, "-c", ORPHAN_PARENT], stdout=subprocess.PIPE,
                              env=os.environ | {"PYTHONPATH": str(Path(__file__).parents[2])})
    assert parent.stdout is not None
    with parent.stdout:
        child = int(parent.stdout.readline())
    try:
        assert Path(f"/proc/{child}").exists()
        parent.kill()
        parent.wait()
        wait_until(lambda: not _running(child), 30.0, "the orphaned child to exit")
    finally:
        if _running(child):
            os.kill(child, signal.SIGKILL)


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


HUNG_SERVICE = """
import sys, threading, time
from pathlib import Path
from services.service import watch_launcher
stop = threading.Event()
watch_launcher(stop, grace_s=0.5)
print("watching", flush=True)
stop.wait()
Path(sys.argv[1]).touch()  # asked to stop
time.sleep(600)  # a clean stop that hangs (a blocked publish, a session close)
"""
LAUNCHER_OF_HUNG = """
import os, subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", sys.argv[1], sys.argv[2]], stdout=sys.stdout,
                         env=os.environ | {"LCNAV_LAUNCHER_PID": str(os.getpid())})
print(child.pid, flush=True)
time.sleep(600)
"""


def test_a_service_whose_clean_stop_hangs_still_exits_after_its_launcher(
        tmp_path: Path) -> None:
    """The backstop behind the parent-death signal (services/service.py watch_launcher):
    no parent-death signal here, and a stop that never ends."""
    asked = tmp_path / "asked-to-stop"
    parent = subprocess.Popen([sys.executable, "-c", LAUNCHER_OF_HUNG, HUNG_SERVICE, str(asked)],
                              stdout=subprocess.PIPE,
                              env=os.environ | {"PYTHONPATH": str(Path(__file__).parents[2])})
    assert parent.stdout is not None
    with parent.stdout:
        child = int(parent.stdout.readline())
        assert parent.stdout.readline() == b"watching\n"
    try:
        assert not asked.exists()
        parent.kill()
        parent.wait()
        wait_until(asked.exists, 30.0, "the service to be asked to stop")
        wait_until(lambda: not _running(child), 30.0, "the hung service to exit anyway")
    finally:
        if _running(child):
            os.kill(child, signal.SIGKILL)


SIGNAL_INSIDE_WAIT = """
import os, signal, threading
from services.service import set_on_signal
stop = threading.Event()
set_on_signal(stop)
with stop._cond:  # what stop.wait() holds between its checks
    os.kill(os.getpid(), signal.SIGTERM)
    n = sum(range(100000))  # bytecodes: the handler runs here, with the lock held
assert stop.wait(timeout=20)
print("stopped", flush=True)
"""


def test_a_stop_signal_inside_stop_wait_does_not_hang() -> None:
    """A service's SIGTERM handler may run while its main thread holds the stop event's lock
    (inside `stop.wait()`); setting the event right there used to wait for that lock for
    ever."""
    done = subprocess.run([sys.executable, "-c", SIGNAL_INSIDE_WAIT], capture_output=True,
                          timeout=60, env=os.environ | {
                              "PYTHONPATH": str(Path(__file__).parents[2])})
    assert done.returncode == 0 and done.stdout == b"stopped\n", done.stderr.decode()
