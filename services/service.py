"""What every lcnav service process shares: its command line and a clean stop on signals."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence

from lcnav_core.scenario import Scenario, load_scenario
from services.bus import transport


def realtime_friendly() -> None:
    """Zenoh hands samples to Python on its own threads; with CPython's default 5 ms GIL
    switch interval a waiting service loop can sit that long before it runs. 0.5 ms keeps a
    lockstep tick's hand-offs short (measured: see benchmarks/bench_stack.py)."""
    sys.setswitchinterval(0.0005)


def service_parser(name: str, description: str, scenario: bool = True) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"lcnav-{name}", description=description)
    transport.add_common_args(parser)
    if scenario:
        parser.add_argument("--scenario", default="default",
                            help="scenario YAML file or shipped name (its robot, sensor and "
                            "navigator sections configure this service); default: default")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep: tick by tick, deterministic; realtime: on the wall clock")
    return parser


def parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> tuple[
        argparse.Namespace, Scenario | None]:
    args = parser.parse_args(argv)
    realtime_friendly()
    scenario = load_scenario(args.scenario) if hasattr(args, "scenario") else None
    return args, scenario


LAUNCHER_PID_ENV = "LCNAV_LAUNCHER_PID"
"""Set by `lcnav up` in its services' environment: the pid of the launcher."""
ORPHAN_EXIT_S = 5.0
"""How long a service whose launcher is gone may take over its clean stop before it exits
anyway."""


def set_on_signal(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set `stop`, from a thread of its own: the handler runs on the main
    thread between two bytecodes, possibly inside `stop.wait()` while it holds the event's
    (non-reentrant) lock, and an `Event.set()` right there would wait for that lock for ever
    (seen: a world hung until SIGKILL, services left behind by a killed launcher)."""

    def handler(signum: int, frame: object) -> None:
        threading.Thread(target=stop.set, name="stop", daemon=True).start()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def stop_event(orphan_grace_s: float = ORPHAN_EXIT_S) -> threading.Event:
    """An event set by SIGINT or SIGTERM, so a service's loop can end and close its files;
    under `lcnav up`, also set when the launcher is gone (`watch_launcher`)."""
    stop = threading.Event()
    set_on_signal(stop)
    watch_launcher(stop, orphan_grace_s)
    return stop


def watch_launcher(stop: threading.Event, grace_s: float = ORPHAN_EXIT_S) -> None:
    """Under `lcnav up` (LCNAV_LAUNCHER_PID set): once the launcher is no longer our parent
    (it died, however), set `stop`, and if the clean stop has not ended the process `grace_s`
    later (hung in a blocked publish, or in closing the Zenoh session with its peers gone at
    once), exit anyway. The kernel's parent-death signal (lcnav/shutdown.py) normally sets
    `stop` first; this is the backstop, so no service outlives its launcher by more than
    `grace_s` plus a poll."""
    launcher = os.environ.get(LAUNCHER_PID_ENV, "")
    if not launcher.isdigit():
        return  # started by hand: nobody to watch

    def watch() -> None:
        while os.getppid() == int(launcher):
            time.sleep(0.1)
        stop.set()
        time.sleep(grace_s)
        print(f"{os.path.basename(sys.argv[0])}: the launcher is gone and the clean stop did "
              f"not end within {grace_s:g} s; exiting", file=sys.stderr, flush=True)
        os._exit(3)

    threading.Thread(target=watch, name="launcher watch", daemon=True).start()
