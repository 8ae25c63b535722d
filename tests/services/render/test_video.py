"""The MP4 output: decodes with the expected frames, size and codec; `lcnav render` over a
whole and over a truncated log."""

from __future__ import annotations

import argparse
from pathlib import Path

import av
import numpy as np
import pytest

from lcnav.render_cmd import register, render_log
from services.render.video import FrameClock, VideoWriter


def _probe(path: Path) -> tuple[int, int, int, str, str]:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        n = sum(1 for _ in c.decode(s))
        return n, s.codec_context.width, s.codec_context.height, s.codec_context.name, \
            s.codec_context.pix_fmt


@pytest.mark.parametrize("background", [False, True])
def test_video_decodes_with_expected_frames(tmp_path: Path, background: bool) -> None:
    out = tmp_path / "v.mp4"
    with VideoWriter(out, 64, 48, fps=10, background=background) as w:
        for i in range(25):
            img = np.zeros((48, 64, 3), np.uint8)
            img[:, : 2 * i + 2] = (0, 0, 255)  # a red bar growing by 2 px per frame
            w.write(img)
    n, width, height, codec, pix = _probe(out)
    assert (n, width, height, codec, pix) == (25, 64, 48, "h264", "yuv420p")
    with av.open(str(out)) as c:
        frames = [f.to_ndarray(format="bgr24") for f in c.decode(video=0)]
    # Frame order survives: the red bar's width (red > 128) grows frame to frame.
    widths = [int(np.sum(f[24, :, 2] > 128)) for f in frames]
    assert widths == sorted(widths) and widths[0] < 6 < 44 < widths[-1]


def test_frame_clock_grid() -> None:
    clock = FrameClock(fps=20, speed=2.0)
    assert clock.period_s == pytest.approx(0.1)
    assert clock.first_index(0.3) == 3  # 0.3 is on the grid despite float noise
    assert clock.count(0.0, 28.7) == 288


def test_odd_size_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="even"):
        VideoWriter(tmp_path / "x.mp4", 63, 48)


def test_render_log_frame_count(run_mcap: Path, recorded_run, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "run.mp4"
    res = render_log(run_mcap, out, fps=10, size=320, speed=2.0, progress=False)
    t_end = recorded_run[1].trace["t_s"][-1]  # 25.85 s (the default run, planned past its walls)
    expected = FrameClock(10, 2.0).count(0.0, t_end)
    assert res.frames == expected == 130  # sim 0.0 .. 25.8 s every 0.2 s
    assert _probe(out) == (expected, 320, 320, "h264", "yuv420p")
    assert res.missing == []


def test_truncated_log_renders_what_it_holds(run_mcap: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    data = run_mcap.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.5)])
    out = tmp_path / "cut.mp4"
    res = render_log(cut, out, fps=10, size=160, progress=False)
    full = render_log(run_mcap, tmp_path / "full.mp4", fps=10, size=160, progress=False)
    assert 0 < res.frames < full.frames
    assert _probe(out)[0] == res.frames
    assert res.report.truncated is not None
    assert any("ends early" in line for line in res.missing)
    # It covers the run up to where the file ends, not less.
    assert res.t_last_s is not None and res.report.last_stamp_s is not None
    assert res.t_last_s == pytest.approx(res.report.last_stamp_s, abs=0.1 + 1e-9)


def test_log_without_pose_is_a_plain_error(tmp_path: Path) -> None:
    empty = tmp_path / "none.mcap"
    empty.write_bytes(b"")
    from lcnav_core.errors import LcnavInputError

    with pytest.raises(LcnavInputError, match="no pose"):
        render_log(empty, tmp_path / "x.mp4", progress=False)
    assert not (tmp_path / "x.mp4").exists()


def test_register_adds_render_subcommand() -> None:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["render", "log.mcap", "-o", "v.mp4", "--fps", "10", "--follow"])
    assert (args.log, args.out, args.fps, args.follow, args.size) == (
        Path("log.mcap"), Path("v.mp4"), 10.0, True, 800)
