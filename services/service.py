"""What every lcnav service process shares: its command line and a clean stop on signals."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence

from lcnav_core.scenario import Scenario, load_scenario
from services import transport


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


def stop_event() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so a service's loop can end and close its files."""
    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop
