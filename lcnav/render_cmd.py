"""`lcnav render LOG.mcap -o FILE`: the top-down video of a recorded run.

Reads the log front to back (a truncated log renders up to where it ends, and says so),
folds the messages into snapshots exactly as the live renderer service does
(`services.render.sequence.FrameSequencer`) and encodes an H.264 MP4.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from lcnav_core.errors import LcnavInputError
from services.render.frame import FOLDED, SnapshotBuilder
from services.render.replay import LogReport, read_log
from services.render.sequence import FrameSequencer
from services.render.video import FrameClock, VideoWriter

__all__ = ["RenderResult", "register", "render_log"]


@dataclass
class RenderResult:
    """What `render_log` wrote: frame count, the sim-time span, and what was missing."""

    out: Path
    frames: int
    t_first_s: float | None
    t_last_s: float | None
    report: LogReport
    missing: list[str] = field(default_factory=list)


def render_log(mcap_path: str | Path, out: str | Path, fps: float = 20, size: int = 800,
               follow: bool = False, speed: float = 1.0, robot: str | None = None,
               progress: bool = True, preset: str = "superfast") -> RenderResult:
    """Render the run recorded in `mcap_path` into the MP4 `out` (size x size pixels, `fps`
    frames per second of video, `speed` seconds of sim time per second of video).

    Works on a truncated log: it renders what was read and lists what is missing in
    `RenderResult.missing` (also printed to stderr). Raises LcnavInputError when the log holds
    no pose at all (nothing to draw).
    """
    if size % 2 or size < 64:
        raise LcnavInputError(f"--size must be an even number of pixels >= 64, got {size}")
    out = Path(out)
    report = LogReport(Path(mcap_path))
    clock = FrameClock(fps, speed)
    seq = FrameSequencer(SnapshotBuilder(), clock, size, size, follow=follow)
    total = Path(mcap_path).stat().st_size if Path(mcap_path).is_file() else 0
    bar = tqdm(total=total, unit="B", unit_scale=True, desc=f"render {Path(mcap_path).name}",
               disable=not progress, file=sys.stderr)
    t_first = t_last = None
    # The file is only created once there is something to draw: a log without poses must
    # not leave an empty, unplayable MP4 behind.
    writer: VideoWriter | None = None
    try:
        for _robot, name, msg in read_log(mcap_path, robot, FOLDED, report, bar.update):
            seq.push(name, msg)
            for t, img in seq.due():
                if writer is None:
                    writer = VideoWriter(out, size, size, fps, preset=preset, background=True)
                writer.write(img)
                t_first = t if t_first is None else t_first
                t_last = t
        for t, img in seq.flush():
            if writer is None:
                writer = VideoWriter(out, size, size, fps, preset=preset, background=True)
            writer.write(img)
            t_first = t if t_first is None else t_first
            t_last = t
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    if writer is None:
        raise LcnavInputError(
            f"{mcap_path}: no pose message for robot {robot or '(any)'} in the log, so there is "
            f"nothing to draw (topics read: {', '.join(sorted(report.per_topic)) or 'none'}"
            + (f"; {report.truncated}" if report.truncated else "") + ")")
    missing = report.missing()
    if seq.builder.late:
        missing.append(f"{seq.builder.late} message(s) were logged more than "
                       f"{seq.lag_s:g} s of sim time after their stamp and drawn late")
    return RenderResult(out, writer.frames, t_first, t_last, report, missing)


def _run(args: argparse.Namespace) -> int:
    result = render_log(args.log, args.out, fps=args.fps, size=args.size, follow=args.follow,
                        speed=args.speed, robot=args.robot, progress=not args.quiet)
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
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
    return p
