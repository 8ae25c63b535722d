"""lcnav-logger: record every ``lcnav/**`` message into an MCAP file Foxglove can open.

The process: its flags and `main`. What it records and how (the queue, the writer thread,
crash safety, gap records) is services/record/recorder.py; the Foxglove ``/viz`` topics it
derives, services/record/foxglove.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from lcnav_core.errors import LcnavInputError
from services.bus import transport as tr
from services.bus.segments import segment_path
from services.record.recorder import load_params, record
from services.service import set_on_signal, watch_launcher


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lcnav-logger", description=__doc__.splitlines()[0])
    tr.add_common_args(p)
    p.add_argument(
        "--out",
        type=Path,
        default=Path("lcnav.mcap"),
        help="MCAP file; if it exists, the next free name.N.mcap is used",
    )
    p.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="stop after this many seconds (default: until SIGINT/SIGTERM)",
    )
    p.add_argument("--no-viz", action="store_true", help="do not write the /viz Foxglove topics")
    return p



def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        params = load_params(args.config)
        if args.no_viz:
            params = dataclasses.replace(params, viz=False)
        cfg = tr.config_from_args(args)
    except (LcnavInputError, tr.TransportError, ValueError) as exc:
        print(f"lcnav-logger: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    set_on_signal(stop)  # SIGINT, SIGTERM
    watch_launcher(stop)  # under lcnav up: stop, and exit, once the launcher is gone
    path = segment_path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    record(cfg, args.robot, path, params, args.duration_s, stop)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

