"""`lcnav render LOG.mcap -o FILE`: the top-down video of a recorded run.

The work is `services.render.from_log.render_log`, which the live renderer service runs too
(on the log as it is being written): a truncated log renders up to where it ends, and says so.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from lcnav_core.scenario import load_scenario
from services.render.frame import NavGeometry
from services.render.from_log import RenderResult, render_log
from services.render.video import DEFAULT_PRESET, PRESETS

__all__ = ["RenderResult", "register", "render_log"]


def _run(args: argparse.Namespace) -> int:
    geometry = None
    if args.scenario is not None:
        geometry = NavGeometry.from_params(load_scenario(args.scenario).navigator)
    result = render_log(args.log, args.out, fps=args.fps, size=args.size, follow=args.follow,
                        speed=args.speed, robot=args.robot, progress=not args.quiet,
                        preset=args.preset, geometry=geometry)
    span = ("" if result.t_first_s is None else
            f", sim time {result.t_first_s:.2f}-{result.t_last_s:.2f} s")
    print(f"wrote {result.out}: {result.frames} frames{span}")
    for line in result.missing:
        print(f"warning: {line}", file=sys.stderr)
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add `lcnav render` to an argparse subparsers object; the handler is `args.func`."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "render", help="render a logged run (MCAP) as a top-down MP4 video",
        description="Render the run recorded in an MCAP log as a top-down H.264 MP4: true and "
        "estimated obstacles, ellipses of influence, trail by controller, planned limit-cycle "
        "track, field arrows and a HUD. A truncated log renders up to where it ends.")
    p.add_argument("log", type=Path, help="the .mcap file written by lcnav-logger")
    p.add_argument("-o", "--out", type=Path, required=True, help="output .mp4 file")
    p.add_argument("--fps", type=float, default=20.0, help="video frames per second (20)")
    p.add_argument("--size", type=int, default=800, help="frame width = height in pixels (800)")
    p.add_argument("--follow", action="store_true",
                   help="centre the view on the robot (for large arenas)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="seconds of sim time per second of video (1.0)")
    p.add_argument("--robot", default=None, help="robot to draw (default: the first in the log)")
    p.add_argument("--preset", choices=PRESETS, default=DEFAULT_PRESET,
                   help=f"libx264 preset: the default {DEFAULT_PRESET} is the fastest; "
                   "superfast and slower give smaller files")
    p.add_argument("--scenario", default=None,
                   help="the run's scenario (file or shipped name): its navigator section sizes "
                   "the drawn ellipses of influence and limit cycles (default: SPEC's values; "
                   "lcnav up's video uses the run's scenario)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
    return p
