"""From a stream of messages to the frames of a video, in order: shared by the live renderer
service and `lcnav render`, which is what makes their frames the same.

Frames sit on the global grid `t = i * period` (`FrameClock`), starting at the run's start
(`SnapshotBuilder.start_stamp_s`: the first pose, or the goal when it comes later).
A frame at `t` is drawn once every message stamped at or before `t` has had a chance to
arrive: when some message stamped later than `t + lag_s` has been seen (the watermark), or
when the stream ends (`flush`). Messages are folded by stamp, not by arrival, so the order in
which topics interleave on the bus or in the log does not change a frame.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray

from services.bus import messages as msgs
from services.render.frame import FrameCache, SnapshotBuilder, Style, render_frame, view_for
from services.render.video import FrameClock

__all__ = ["LAG_S", "FrameSequencer"]

LAG_S = 10.0
"""Sim seconds a frame waits for late messages. Generous on purpose: the logger receives each
publisher on its own link, and in lockstep (sim time many times faster than wall time) one
link was seen to lag another by 2.6 s of sim time under load; in real time it only delays
the live video, never the loop. Holding 10 s of messages costs a few thousand small objects."""


class FrameSequencer:
    """Feed it messages with `push`; take finished frames with `due` (streaming) and `flush`
    (end of stream). Each item is (sim time, BGR image)."""

    def __init__(self, builder: SnapshotBuilder, clock: FrameClock, width_px: int,
                 height_px: int, follow: bool = False, style: Style | None = None,
                 lag_s: float = LAG_S) -> None:
        self.builder = builder
        self.clock = clock
        self.width_px, self.height_px = width_px, height_px
        self.follow = follow
        self.style = style or Style()
        self.lag_s = lag_s
        self.cache = FrameCache()
        self._next: int | None = None  # grid index of the next frame to draw
        self.rendered = 0

    def push(self, name: str, msg: msgs.Message) -> None:
        """One decoded message of topic `name` (``"pose"``, ``"nav_state"``, ...)."""
        self.builder.push(name, msg)
        if self._next is None and self.builder.start_stamp_s is not None:
            self._next = self.clock.first_index(self.builder.start_stamp_s)

    def next_instant(self) -> float | None:
        """Sim time of the next frame to draw (None before the first pose)."""
        return None if self._next is None else self.clock.instant(self._next)

    def due(self) -> Iterator[tuple[float, NDArray[np.uint8]]]:
        """Frames whose instant is at least `lag_s` behind the latest stamp seen."""
        yield from self._upto(self.builder.last_stamp_s - self.lag_s)

    def flush(self) -> Iterator[tuple[float, NDArray[np.uint8]]]:
        """Every remaining frame up to the latest stamp seen (end of the stream). A stream with
        poses and no goal is drawn from its first pose."""
        if self._next is None and self.builder.first_stamp_s is not None:
            self._next = self.clock.first_index(self.builder.first_stamp_s)
        yield from self._upto(self.builder.last_stamp_s)

    def _upto(self, t_end_s: float) -> Iterator[tuple[float, NDArray[np.uint8]]]:
        while self._next is not None and self.clock.instant(self._next) <= t_end_s + 1e-9:
            t = self.clock.instant(self._next)
            self._next += 1
            yield t, self.render(t)

    def render(self, t_s: float) -> NDArray[np.uint8]:
        """The frame at `t_s` (instants must go forward)."""
        snap = self.builder.snapshot(t_s)
        view = view_for(snap, self.width_px, self.height_px, self.follow, self.style)
        self.rendered += 1
        return render_frame(snap, view, self.style, self.cache)
