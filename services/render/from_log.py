"""A logged run (MCAP) to an H.264 MP4: what `lcnav render` and the live renderer both run.

Reads the log front to back (a truncated log renders up to where it ends, and says so), or
follows it while the logger writes it; folds the messages into snapshots
(`services.render.sequence.FrameSequencer`) and encodes the frames.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from lcnav_core.errors import LcnavInputError
from services.render.frame import FOLDED, NavGeometry, SnapshotBuilder
from services.render.replay import LogReport, read_log, read_segments
from services.render.sequence import FrameSequencer
from services.render.video import DEFAULT_PRESET, FrameClock, VideoWriter

__all__ = ["RenderResult", "render_log"]


@dataclass
class RenderResult:
    """What `render_log` wrote: frame count, the sim-time span, and what was missing."""

    out: Path
    frames: int
    t_first_s: float | None
    t_last_s: float | None
    report: LogReport
    missing: list[str] = field(default_factory=list)


def _encode(frames: Iterator[tuple[float, NDArray[np.uint8]]], out: Path, size: int,
            fps: float, preset: str, on_frame: Callable[[int], None] | None,
            ) -> tuple[VideoWriter | None, float | None, float | None]:
    """Write ``frames`` (sim time, image) into the MP4 ``out``: (the closed writer, or None
    if there was no frame, and the first and last frame's sim time)."""
    t_first = t_last = None
    # The file is only created once there is something to draw: a log without poses must
    # not leave an empty, unplayable MP4 behind.
    writer: VideoWriter | None = None
    try:
        for t, img in frames:
            if writer is None:
                writer = VideoWriter(out, size, size, fps, preset=preset, background=True)
            writer.write(img)
            t_first = t if t_first is None else t_first
            t_last = t
            if on_frame is not None:
                on_frame(writer.frames)
    finally:
        if writer is not None:
            writer.close()
    return writer, t_first, t_last


def render_log(mcap_path: str | Path, out: str | Path, fps: float = 20, size: int = 800,
               follow: bool = False, speed: float = 1.0, robot: str | None = None,
               progress: bool = True, preset: str = DEFAULT_PRESET,
               stopping: Callable[[], bool] | None = None,
               geometry: NavGeometry | None = None,
               on_frame: Callable[[int], None] | None = None) -> RenderResult:
    """Render the run recorded in `mcap_path` into the MP4 `out` (size x size pixels, `fps`
    frames per second of video, `speed` seconds of sim time per second of video).

    Works on a truncated log: it renders what was read and lists what is missing in
    `RenderResult.missing` (also printed to stderr). Raises LcnavInputError when the log holds
    no pose at all (nothing to draw).

    `stopping` (with `robot`): the log is still being written (the live renderer); follow it
    and its later segments (`services.render.replay.read_segments`) until the logger has
    finished and `stopping()` is true. `geometry`: the navigator's constructions to draw
    (ellipses of influence, limit cycles), from the run's scenario; default SPEC's values.
    `on_frame(n)` is called after the n-th frame is written (progress).
    """
    if size % 2 or size < 64:
        raise LcnavInputError(f"--size must be an even number of pixels >= 64, got {size}")
    out = Path(out)
    report = LogReport(Path(mcap_path))
    clock = FrameClock(fps, speed)
    seq = FrameSequencer(SnapshotBuilder(geometry), clock, size, size, follow=follow)
    total = Path(mcap_path).stat().st_size if Path(mcap_path).is_file() else 0
    bar = tqdm(total=total, unit="B", unit_scale=True, desc=f"render {Path(mcap_path).name}",
               disable=not progress, file=sys.stderr)
    if stopping is None:
        messages = read_log(mcap_path, robot, FOLDED, report, bar.update)
    else:
        if robot is None:
            raise ValueError("following a log that is being written needs the robot's name")
        messages = read_segments(mcap_path, stopping, robot, FOLDED, report)

    def frames() -> Iterator[tuple[float, NDArray[np.uint8]]]:
        for _robot, name, msg in messages:
            seq.push(name, msg)
            yield from seq.due()
        yield from seq.flush()

    try:
        writer, t_first, t_last = _encode(frames(), out, size, fps, preset, on_frame)
    finally:
        bar.close()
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

