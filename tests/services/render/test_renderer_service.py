"""The lcnav-renderer process over real Zenoh on 127.0.0.1: its video equals the offline
rendering of the same messages, and SIGTERM leaves a playable file."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pytest

from lcnav.render_cmd import render_log
from services.bus import transport as tr
from services.render.frame import FOLDED
from tests.services.render.runlog import write_mcap

pytestmark = [pytest.mark.stack, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[3]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _decoded(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="bgr24") for f in c.decode(video=0)]


def test_live_video_equals_offline(recorded_run, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    items = [(n, x) for n, x in recorded_run[2] if x.stamp_s <= 8.0]
    ep = f"tcp/127.0.0.1:{_free_port()}"
    live_mp4 = tmp_path / "live.mp4"
    proc = subprocess.Popen([sys.executable, "-m", "services.renderer", "--connect", ep,
                             "--out", str(live_mp4), "--size", "320"], cwd=ROOT)
    try:
        with tr.open_node(tr.make_config(connect=[ep]), "r1", "testpub") as node:
            node.wait_for_alive(["renderer"], 30)
            stats = node.subscribe("stats/renderer")
            pubs = {}
            for name, msg in items:
                if name not in pubs:
                    pubs[name] = node.publisher(name)
                pubs[name].publish(msg)
            folded = sum(1 for n, _ in items if n in FOLDED)
            # Wait until the renderer has received every message (its stats say so).
            stats.wait_for(lambda s: sum(s.received.values()) >= folded, timeout_s=30)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    offline_mp4 = tmp_path / "offline.mp4"
    render_log(write_mcap(tmp_path / "log.mcap", items), offline_mp4, size=320, progress=False)
    live, offline = _decoded(live_mp4), _decoded(offline_mp4)
    assert len(live) == len(offline) == 161
    assert all(np.array_equal(a, b) for a, b in zip(live, offline, strict=True))


def test_from_log_on_a_closed_log_ends_by_itself(recorded_run, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """`--from-log` in lockstep mode waits for the run to end, and a log the logger has already
    closed means it has: the renderer draws it and exits without being signalled."""
    items = [(n, x) for n, x in recorded_run[2] if x.stamp_s <= 3.0]
    log = write_mcap(tmp_path / "log.mcap", items)
    out = tmp_path / "live.mp4"
    proc = subprocess.run([sys.executable, "-m", "services.renderer", "--connect",
                           f"tcp/127.0.0.1:{_free_port()}", "--from-log", str(log), "--out",
                           str(out), "--size", "320", "--mode", "lockstep"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    render_log(log, tmp_path / "offline.mp4", size=320, progress=False)
    live, offline = _decoded(out), _decoded(tmp_path / "offline.mp4")
    assert len(live) == len(offline) == 61
    assert all(np.array_equal(a, b) for a, b in zip(live, offline, strict=True))
