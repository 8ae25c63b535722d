"""Helpers for the stack tests: start `lcnav up` as a real process, watch it over Zenoh, read
its outputs back, and find (and, on failure, end) the processes of one run.

Every run gets its own OS-chosen port; its services are the only processes whose command line
holds ``tcp/127.0.0.1:<port>`` (the launcher passes ``--connect`` with it), which is how a test
finds them in /proc without psutil.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from services.bus import transport as tr
from tests.services.zenoh_worker import REPO, free_port

SMALL_SCENARIO = """\
# Three obstacles on a short diagonal: a stack run of it takes a few seconds.
name: small
arena: [0, 0, 10, 10]
timeout_s: 30
robot: {x_m: 1.0, y_m: 1.0, theta_rad: 0.5, radius_m: 0.3, v_max_m_s: 1.0, w_max_rad_s: 2.0}
target: {x_m: 8.0, y_m: 7.5, radius_m: 0.2}
sensor: {beams: 64, range_max_m: 4.0, sigma_m: 0.01}
obstacles:
  - ellipse: {x_m: 3.5, y_m: 3.0, a_m: 1.0, b_m: 0.5, omega_rad: -0.5}
  - circle: {x_m: 6.0, y_m: 5.8, radius_m: 0.6}
  - rectangle: {x_m: 6.5, y_m: 3.5, length_m: 1.5, width_m: 0.3, angle_rad: 0.8}
"""

ENDLESS_SCENARIO = SMALL_SCENARIO.replace("name: small", "name: endless").replace(
    "arena: [0, 0, 10, 10]", "arena: [0, 0, 10000, 10]").replace(
    "timeout_s: 30", "timeout_s: 86400").replace("x_m: 8.0, y_m: 7.5", "x_m: 9990.0, y_m: 7.5")
"""The small scenario with its target 10 km away (the longest arena side and timeout a scenario
may have): the run goes on for hours, until it is stopped."""

RUN_TIMEOUT_S = 240.0
"""Generous: a loaded 2-core machine may run the stack several times slower than idle."""


def small_scenario(directory: Path) -> Path:
    path = directory / "small.yaml"
    path.write_text(SMALL_SCENARIO)
    return path


def endless_scenario(directory: Path) -> Path:
    path = directory / "endless.yaml"
    path.write_text(ENDLESS_SCENARIO)
    return path


@dataclass
class Run:
    """One `lcnav up` process and where its outputs go."""

    proc: subprocess.Popen[bytes]
    out: Path
    port: int
    argv: list[str]
    console: Path
    _finished: bool = field(default=False, repr=False)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def wait(self, timeout_s: float = RUN_TIMEOUT_S) -> int:
        """The launcher's exit code; on timeout, end the whole run and fail naming it."""
        try:
            code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(
                f"lcnav up did not end within {timeout_s:g} s\n{self.text()}") from None
        self._finished = True
        return code

    def text(self) -> str:
        """The launcher's console output (stdout and stderr) so far."""
        return self.console.read_text(errors="replace") if self.console.exists() else ""

    def summary(self) -> dict[str, Any]:
        path = self.out / "summary.json"
        assert path.is_file(), f"no summary.json in {self.out}\n{self.text()}"
        return json.loads(path.read_text())

    def service_pids(self) -> dict[int, str]:
        return stack_pids(self.endpoint)

    def kill(self) -> None:
        """End the launcher and every service of this run (ours only: found by our port)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for pid in self.service_pids():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def up(scenario: str | Path, out: Path, *flags: str, port: int | None = None,
       video: bool = False) -> Run:
    """Start ``lcnav up SCENARIO --out OUT --port P [--no-video] --quiet FLAGS``."""
    port = port or free_port()
    out.mkdir(parents=True, exist_ok=True)
    console = out.parent / f"{out.name}.console.txt"
    argv = [sys.executable, "-m", "lcnav.cli", "up", str(scenario), "--out", str(out),
            "--port", str(port), *([] if video else ["--no-video"]), "--quiet", *flags]
    with open(console, "wb") as fh:
        proc = subprocess.Popen(argv, cwd=REPO, stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
    return Run(proc, out, port, argv, console)


@contextlib.contextmanager
def running(scenario: str | Path, out: Path, *flags: str, video: bool = False) -> Iterator[Run]:
    """`up` that never leaves a process behind, whatever the test does."""
    run = up(scenario, out, *flags, video=video)
    try:
        yield run
    finally:
        run.kill()


def stack_pids(marker: str) -> dict[int, str]:
    """PID -> command line of every live process whose command line contains ``marker``."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            raw = (entry / "cmdline").read_bytes()
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:  # gone meanwhile, or not ours to read
            continue
        if state == "Z":
            continue  # a zombie is dead; its parent has not reaped it yet
        cmd = raw.replace(b"\0", b" ").decode(errors="replace")
        if marker in cmd:
            found[int(entry.name)] = cmd
    return found


def service_name(cmdline: str) -> str:
    """``services.world`` -> ``world``, ``services.bus.transport`` -> ``transport`` (the
    module run by ``python -m``)."""
    for word in cmdline.split():
        if word.startswith("services."):
            return word.rsplit(".", 1)[1]
    return cmdline


def wait_until(condition: Callable[[], Any], timeout_s: float, what: str,
               poll_s: float = 0.05) -> Any:
    """Poll ``condition`` until it returns a truthy value (returned) or fail naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"waited {timeout_s:g} s for {what}")
        time.sleep(poll_s)


def observer_config(out: Path, timeout_s: float = 60.0) -> Path:
    """The read-only client config `lcnav up` writes for the user's tools (DIR/bus), once it
    exists (the launcher writes it before it opens its router)."""
    path = out / "bus" / "observer.json5"
    wait_until(path.exists, timeout_s, f"{path} (lcnav up writes it at start)")
    return path


@contextlib.contextmanager
def bus(run: Run, service: str = "stacktest") -> Iterator[tr.Node]:
    """A Zenoh node of our own on the run's bus: on the default authenticated bus, a client
    with the run's read-only observer credentials; with ``--open-bus``, a peer that listens
    on a private port only, so it never takes the rendezvous port from the launcher."""
    if "--open-bus" in run.argv:
        cfg = tr.make_config(connect=[run.endpoint], listen=[tr.PRIVATE_LISTEN])
    else:
        cfg = tr.make_config(observer_config(run.out), connect=[run.endpoint])
    with tr.open_node(cfg, "r1", service) as node:
        yield node


@dataclass(frozen=True)
class Logged:
    topic: str
    schema: str
    schema_data: bytes
    log_time_ns: int
    publish_time_ns: int
    data: bytes

    def json(self) -> Any:
        return json.loads(self.data)


def read_mcap(path: Path) -> list[Logged]:
    """Every message of an MCAP file (a cleanly finished one: it must have its summary)."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary() is not None, f"{path} has no summary section (unfinished)"
        return [Logged(ch.topic, sch.name if sch else "", sch.data if sch else b"",
                       m.log_time, m.publish_time, m.data)
                for sch, ch, m in reader.iter_messages(log_time_order=False)]
