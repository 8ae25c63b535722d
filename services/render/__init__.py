"""Top-down rendering of lcnav runs: frames drawn with OpenCV (`frame`), encoded to H.264 MP4
with PyAV (`video`), the fold from messages to frames (`sequence`), reading a log whole or
while it is written (`replay`), and the log-to-video job that `lcnav render` and the live
renderer service both run (`from_log`); the live renderer's two sources, the bus and a log
being written (`live`; services/renderer.py is its process)."""

from services.render.frame import (
    FrameCache,
    NavGeometry,
    Snapshot,
    SnapshotBuilder,
    Style,
    View,
    render_frame,
    view_for,
    world_to_pixel,
)
from services.render.video import FrameClock, VideoWriter

__all__ = [
    "FrameCache",
    "FrameClock",
    "NavGeometry",
    "Snapshot",
    "SnapshotBuilder",
    "Style",
    "VideoWriter",
    "View",
    "render_frame",
    "view_for",
    "world_to_pixel",
]
