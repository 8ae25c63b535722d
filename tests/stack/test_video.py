"""`lcnav up` with the live renderer on: it leaves DIR/video.mp4 next to DIR/log.mcap, an
H.264 yuv420p MP4 at 20 fps of sim time whose frames are, pixel for pixel, what `lcnav render`
makes of that log."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest

from lcnav.render_cmd import render_log
from lcnav_core.scenario import load_scenario
from services.render.frame import FOLDED, NavGeometry
from services.render.replay import read_log
from services.render.video import FrameClock
from tests.stack.stackrun import running, small_scenario

pytestmark = [pytest.mark.stack, pytest.mark.slow]


def _frames(path: Path) -> tuple[list[np.ndarray], str, str, int, int]:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        info = (s.codec_context.name, s.codec_context.pix_fmt or "", s.width, s.height)
        return [f.to_ndarray(format="bgr24") for f in c.decode(video=0)], *info


def test_up_leaves_a_video_equal_to_the_rendered_log(tmp_path: Path) -> None:
    out = tmp_path / "run"
    scenario = small_scenario(tmp_path)
    with running(scenario, out, "--lockstep", video=True) as run:
        assert run.wait() == 0, run.text()
        summary = run.summary()
    assert summary["files"]["video"] == str(out / "video.mp4")
    live, codec, pix_fmt, width, height = _frames(out / "video.mp4")
    assert (codec, pix_fmt, width, height) == ("h264", "yuv420p", 800, 800)
    # one frame per 50 ms of sim time from the first pose to the last message drawn
    stamps = [m.stamp_s for _, _, m in read_log(out / "log.mcap", "r1", FOLDED)]
    assert len(live) == FrameClock(20.0).count(0.0, max(stamps)) > 100
    # the renderer's progress counter (lcnav up's video bar) ends at the frames written
    assert summary["services"]["renderer"]["published"]["video_frames"] == len(live)
    geometry = NavGeometry.from_params(load_scenario(scenario).navigator)
    offline = render_log(out / "log.mcap", tmp_path / "offline.mp4", progress=False,
                         geometry=geometry)
    assert offline.missing == []
    again, *_ = _frames(tmp_path / "offline.mp4")
    assert len(again) == len(live)
    assert all(np.array_equal(a, b) for a, b in zip(live, again, strict=True))
