"""lcnav-renderer: the live top-down video of a run, into an MP4.

Two sources. With ``--from-log DIR/log.mcap`` (what `lcnav up` uses) it follows the MCAP file
the logger is writing (and the segments a restarted logger adds), with exactly the code of
`lcnav render` (`services.render.from_log.render_log`), so the live video *is* the offline rendering
of the run's log; it adds no subscriber to the bus, so the publishers pay nothing for it, and
on SIGTERM it finishes once the logger has closed the file (the launcher stops it last). In
real time it draws as the log grows; in lockstep (``--mode lockstep``) it waits for the end
of the run and then draws, so that the loop runs at full speed.

Without ``--from-log`` it subscribes ``lcnav/<robot>/**`` (to watch a stack logged
elsewhere). Zenoh's callback only decodes, validates and queues (a malformed payload is a
counted drop); a worker thread folds the messages by stamp
(`services.render.sequence.FrameSequencer`, the same code as `lcnav render`) and draws and
encodes the frames. The queue is unbounded on purpose: in lockstep the world does not wait
for the renderer, so when drawing falls behind the renderer lags (the backlog is reported
in its stats) but still renders every frame's sim instant, in order, and the video equals
the offline rendering of the same messages.

A frame at sim time t is drawn once a message stamped after t + --lag-s has arrived, so that
every topic of tick t is in (or at the end, on SIGINT/SIGTERM: the worker drains the queue,
draws the remaining frames and finishes the MP4 so it is playable).

This module is the process (flags, then one of the two sources); the sources are
`services.render.live.render_bus` and `services.render.live.follow_log`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from lcnav_core.errors import LcnavInputError
from services.bus import transport as tr
from services.render.frame import NavGeometry
from services.render.live import SERVICE, follow_log, render_bus
from services.render.sequence import LAG_S
from services.render.video import DEFAULT_PRESET, PRESETS, FrameClock
from services.service import parse, service_parser


def build_parser() -> argparse.ArgumentParser:
    p = service_parser(SERVICE, __doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("video.mp4"), help="output MP4 file")
    p.add_argument("--fps", type=float, default=20.0, help="video frames per second (20)")
    p.add_argument("--size", type=int, default=800, help="frame width = height, pixels (800)")
    p.add_argument("--speed", type=float, default=1.0, help="sim seconds per video second (1)")
    p.add_argument("--follow", action="store_true", help="centre the view on the robot")
    p.add_argument("--lag-s", type=float, default=LAG_S,
                   help=f"sim-time wait for late topics before a frame is drawn ({LAG_S:g} s)")
    p.add_argument("--preset", choices=PRESETS, default=DEFAULT_PRESET,
                   help=f"libx264 preset: faster or smaller files ({DEFAULT_PRESET})")
    p.add_argument("--from-log", type=Path, default=None, metavar="MCAP",
                   help="follow this log as the logger writes it (and its later segments "
                   "NAME.1.mcap, ...) instead of subscribing to the bus")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args: argparse.Namespace
    try:
        args, scenario = parse(build_parser(), argv)
        if args.size % 2 or args.size < 64:
            raise LcnavInputError(f"--size must be an even number >= 64, got {args.size}")
        clock = FrameClock(args.fps, args.speed)
        cfg = tr.config_from_args(args)
    except (LcnavInputError, tr.TransportError, ValueError) as exc:
        print(f"lcnav-renderer: {exc}", file=sys.stderr)
        return 2
    assert scenario is not None
    geometry = NavGeometry.from_params(scenario.navigator)
    if args.from_log is not None:
        return follow_log(args, cfg, geometry)
    return render_bus(args, cfg, geometry, clock)


if __name__ == "__main__":
    raise SystemExit(main())
