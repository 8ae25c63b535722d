"""H.264 MP4 output through PyAV (libx264, yuv420p), and the sim-time frame clock.

A video has a constant frame rate `fps` in *video* time; frame i shows the world at sim time
`t_i = t_0 + i * speed / fps` (`speed` > 1 plays faster than the run). The instants are
computed by multiplication from a start snapped to the frame grid, never by accumulating,
so the same run renders the same frames whoever renders it (live or offline) and whenever.
"""

from __future__ import annotations

import math
import queue
import threading
from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import cast

import av
import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["DEFAULT_PRESET", "PRESETS", "FrameClock", "VideoWriter"]

DEFAULT_PRESET = "ultrafast"
PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow")
"""libx264's presets, fastest first (smaller files the further down)."""


class FrameClock:
    """The sim-time instants of the frames of a video at `fps` played `speed` times faster
    than the run. `period_s` is the sim time between two frames."""

    def __init__(self, fps: float, speed: float = 1.0) -> None:
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a positive number, got {fps}")
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive number, got {speed}")
        self.fps = fps
        self.speed = speed
        self.period_s = speed / fps

    def first_index(self, t_start_s: float) -> int:
        """Index on the global grid (t = index * period_s) of the first frame at or after
        `t_start_s`; the tolerance absorbs float noise in stamps such as 0.1 * 3."""
        return math.ceil(t_start_s / self.period_s - 1e-9)

    def instant(self, index: int) -> float:
        """Sim time of grid index `index`."""
        return index * self.period_s

    def count(self, t_start_s: float, t_end_s: float) -> int:
        """Frames whose instant lies in [t_start_s, t_end_s]."""
        first = self.first_index(t_start_s)
        last = math.floor(t_end_s / self.period_s + 1e-9)
        return max(0, last - first + 1)


class VideoWriter:
    """Writes BGR uint8 frames (H, W, 3) to an H.264 MP4 (yuv420p, constant frame rate).

    Width and height must be even (yuv420p subsamples chroma by 2). `preset`, `crf` and
    `threads` are libx264's. The default "ultrafast" encodes an 800x800 frame in ~1.6 ms on
    one core here ("superfast" ~2.8 ms for files ~40 % smaller); the flat-coloured frames stay
    sharp. One x264 thread by default: it leaves the other core to the drawing (22x against
    20x real time with x264's own count), and every writer turns the same frames into the
    same bits whatever the machine.

    With `background=True` the colour conversion and encoding run in a thread fed by a bounded
    queue (`write` blocks when it is full, never drops). x264 runs without the GIL, so drawing
    and encoding overlap on two cores; the frame is handed to PyAV without a copy, as the copy
    would hold the GIL. (An encoder child process was tried, fed through a pipe or through
    shared memory: its start-up, ~0.25 s, and the extra copies made a 30 s run slower, 17-19x
    against 23x.) Use as a context manager, or call `close()`: the file is only playable once
    the encoder has been flushed and the container closed.
    """

    def __init__(self, path: str | Path, width_px: int, height_px: int, fps: float = 20.0,
                 crf: int = 23, preset: str = DEFAULT_PRESET, threads: int = 1,
                 background: bool = False, queue_frames: int = 8) -> None:
        if width_px % 2 or height_px % 2:
            raise ValueError(f"H.264 yuv420p needs an even frame size, got "
                             f"{width_px}x{height_px}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.width_px, self.height_px = width_px, height_px
        self.frames = 0  # frames accepted by write()
        self._encoded = 0  # frames handed to the encoder (pts)
        self._container = av.open(str(self.path), mode="w")
        rate = _as_fraction(fps)
        self._stream = self._container.add_stream("libx264", rate=rate)
        self._stream.width = width_px
        self._stream.height = height_px
        self._stream.pix_fmt = "yuv420p"
        self._stream.codec_context.time_base = 1 / Fraction(rate)
        self._stream.codec_context.options = {"preset": preset, "crf": str(crf)}
        if threads:
            self._stream.codec_context.thread_count = threads
        self._closed = False
        self._error: BaseException | None = None
        self._queue: queue.Queue[NDArray[np.uint8] | None] | None = None
        self._thread: threading.Thread | None = None
        if background:
            self._queue = queue.Queue(maxsize=queue_frames)
            self._thread = threading.Thread(target=self._run, name=f"encode {self.path.name}",
                                            daemon=True)
            self._thread.start()

    def _run(self) -> None:
        assert self._queue is not None
        while True:
            image = self._queue.get()
            if image is None:
                return
            if self._error is None:
                try:
                    self._encode(image)
                except BaseException as exc:  # re-raised in the writer's thread
                    self._error = exc

    def _encode(self, image_bgr: NDArray[np.uint8]) -> None:
        # OpenCV's BGR -> I420 is several times faster than letting swscale do it.
        yuv = cast("NDArray[np.uint8]", cv2.cvtColor(image_bgr, cv2.COLOR_BGR2YUV_I420))
        # Wraps the array, no copy: from_ndarray's copy holds the GIL ~0.4 ms a frame, which
        # the drawing thread then waits for. `yuv` is new each frame and never written again,
        # so the encoder may hold on to it (look-ahead presets do) for as long as it likes.
        frame = av.VideoFrame.from_numpy_buffer(yuv, format="yuv420p")
        frame.pts = self._encoded
        self._encoded += 1
        for packet in self._stream.encode(frame):
            self._container.mux(packet)

    def _raise_pending(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"{self.path}: encoding failed: {self._error}") from self._error

    def write(self, image_bgr: NDArray[np.uint8]) -> None:
        """Append one frame (H, W, 3) uint8 BGR."""
        if self._closed:
            raise ValueError(f"{self.path}: the video is already closed")
        if image_bgr.shape != (self.height_px, self.width_px, 3) or image_bgr.dtype != np.uint8:
            raise ValueError(f"{self.path}: expected a {self.height_px}x{self.width_px}x3 uint8 "
                             f"frame, got {image_bgr.shape} {image_bgr.dtype}")
        self._raise_pending()
        self.frames += 1
        if self._queue is not None:
            # Not copied (a copy per frame costs ~10% of the budget): the caller hands the
            # array over and must not modify it afterwards (render_frame returns a new one).
            self._queue.put(image_bgr)
        else:
            self._encode(image_bgr)

    def close(self) -> None:
        """Flush the encoder and finish the MP4 (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._queue is not None and self._thread is not None:
            self._queue.put(None)
            self._thread.join()
        try:
            self._raise_pending()
            for packet in self._stream.encode(None):
                self._container.mux(packet)
        finally:
            self._container.close()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _as_fraction(fps: float) -> int | Fraction:
    """PyAV wants the rate as an int or a Fraction (29.97 -> 30000/1001)."""
    f = Fraction(fps).limit_denominator(1001)
    return int(f) if f.denominator == 1 else f
