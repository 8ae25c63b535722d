"""Top-down rendering of lcnav runs: frames drawn with OpenCV (`frame`), encoded to H.264 MP4
with PyAV (`video`), and the fold from messages to frames shared by the live renderer service
and `lcnav render` (`replay`)."""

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
