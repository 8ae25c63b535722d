"""Truncated MCAP logs through the user-facing commands: `lcnav log info/recover`, `lcnav render`.

The log is written by the logger's own Recorder (services/logger.py: 64 KiB LZ4 chunks, one
channel per key, the Foxglove /viz topics derived) from the first ticks of a real in-process
run of the default scenario, then cut at every 1/50th of its size, a few seeded random
offsets and the structural edges (empty, magic only, one byte short).

Oracles, per cut:
- ``lcnav log info CUT --json`` exits 0 and says ``truncated`` (False only for the whole file)
  with a problem sentence; its message count never exceeds the full log's, never decreases as
  the cut moves later, and is at least the messages of the chunks that end before the cut;
- ``lcnav log recover CUT -o OUT`` exits 0 and OUT is a clean indexed MCAP (summary present)
  whose messages, in file order, are exactly the first n messages of the full log, n being
  what ``info`` reported;
- ``lcnav render`` on a few cuts writes an MP4 with fewer frames than the whole log's and
  says what is missing; a cut that holds no pose at all exits 2 with a plain error.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path
from typing import Any

import av
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from lcnav import cli
from services.bus import topics
from services.record import recorder
from tests.services.render.runlog import run_messages
from tests.services.zenoh_worker import REPO

TICKS = 120  # 6 s of sim time: a small log, several chunks


@pytest.fixture(scope="module")
def full_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    _, _, items = run_messages()
    path = tmp_path_factory.mktemp("trunc") / "run.mcap"
    rec = recorder.Recorder(path, recorder.LoggerParams(), "r1")
    t0 = 1_700_000_000_000_000_000
    for name, msg in items:
        if getattr(msg, "tick", 0) >= TICKS:
            break
        ns = t0 + round(msg.stamp_s * 1e9)
        rec.offer(topics.key("r1", name), msg.encode(), ns, ns)
    rec.close()
    return path


def _file_order(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        return [
            (ch.topic, msg.log_time, bytes(msg.data))
            for _, ch, msg in reader.iter_messages(log_time_order=False)
        ]


def _chunk_ends(path: Path) -> list[tuple[int, int]]:
    """(end offset, messages) of every chunk of the complete file."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    out = []
    for ci in summary.chunk_indexes:
        with open(path, "rb") as fh:
            fh.seek(ci.chunk_start_offset)
            rec = next(StreamReader(fh, skip_magic=True, emit_chunks=True).records)
            assert isinstance(rec, Chunk)
            n = sum(isinstance(r, Message) for r in breakup_chunk(rec))
        out.append((ci.chunk_start_offset + ci.chunk_length, n))
    return out


def _lcnav(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _cuts(size: int) -> list[int]:
    rng = random.Random(31)
    cuts = {size * k // 50 for k in range(51)}
    cuts |= {rng.randrange(size) for _ in range(6)}
    cuts |= {0, 1, 8, 9, size - 1, size}
    return sorted(cuts)


def test_info_and_recover_at_every_cut(
    full_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = full_log.read_bytes()
    full = _file_order(full_log)
    chunks = _chunk_ends(full_log)
    assert len(chunks) >= 4, "the log should span several chunks"
    assert {t for t, _, _ in full} >= {"lcnav/r1/pose", "lcnav/r1/truth", "/viz/r1/tf"}
    previous = -1
    for cut in _cuts(len(data)):
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(data[:cut])
        rc, out, err = _lcnav(["log", "info", str(p), "--json"], capsys)
        assert rc == 0, (cut, err)
        d: dict[str, Any] = json.loads(out)
        n = d["messages"]
        assert d["truncated"] == (cut < len(data)), cut
        if cut < len(data):
            assert d["problems"], f"cut at {cut}: a truncated file must say what is missing"
        assert previous <= n <= len(full), (cut, previous, n)
        previous = n
        assert n >= sum(k for end, k in chunks if end <= cut), cut
        assert sum(t["count"] for t in d["topics"].values()) == n
        out_path = tmp_path / f"rec{cut}.mcap"
        rc, out, err = _lcnav(["log", "recover", str(p), "-o", str(out_path)], capsys)
        assert rc == 0, (cut, err)
        assert f"recovered {n} messages" in out
        with open(out_path, "rb") as fh:
            assert make_reader(fh).get_summary() is not None  # a clean, indexed file
        assert _file_order(out_path) == full[:n], cut
        # info on the recovered file agrees, and it is no longer truncated
        rc, out, _ = _lcnav(["log", "info", str(out_path), "--json"], capsys)
        again = json.loads(out)
        assert rc == 0 and not again["truncated"] and again["messages"] == n
        p.unlink()
        out_path.unlink()
    assert previous == len(full)


def test_console_script_on_a_truncated_log(full_log: Path, tmp_path: Path) -> None:
    """The installed entry point, as a user runs it (exit codes, JSON on stdout)."""
    cut = tmp_path / "half.mcap"
    cut.write_bytes(full_log.read_bytes()[: full_log.stat().st_size // 2])
    exe = [sys.executable, "-m", "lcnav.cli"]
    info = subprocess.run(
        [*exe, "log", "info", str(cut), "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert info.returncode == 0, info.stderr
    d = json.loads(info.stdout)
    assert d["truncated"] and 0 < d["messages"] < len(_file_order(full_log))
    text = subprocess.run(
        [*exe, "log", "info", str(cut)], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert text.returncode == 0 and "(TRUNCATED)" in text.stdout and "problem:" in text.stdout


def _frames(path: Path) -> int:
    with av.open(str(path)) as c:
        return sum(1 for _ in c.decode(video=0))


def test_render_what_a_truncated_log_holds(
    full_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = full_log.read_bytes()
    args = ["--size", "64", "--fps", "5", "-q"]
    whole = tmp_path / "whole.mp4"
    rc, out, err = _lcnav(["render", str(full_log), "-o", str(whole), *args], capsys)
    assert rc == 0, err
    n_whole = _frames(whole)
    assert n_whole > 20 and "warning" not in err
    frames = []
    data_end = _chunk_ends(full_log)[-1][0]  # the summary after it holds no message
    for frac in (0.3, 0.6, 0.9):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(data_end * frac)])
        video = tmp_path / f"cut{frac}.mp4"
        rc, out, err = _lcnav(["render", str(cut), "-o", str(video), *args], capsys)
        assert rc == 0, err
        n = _frames(video)
        assert f"{n} frames" in out
        assert "ends early" in err and "lcnav log recover" in err  # says what is missing
        frames.append(n)
    assert 0 < frames[0] <= frames[1] <= frames[2] < n_whole
    # A cut before the first pose: nothing to draw, a plain error and no empty MP4 left behind.
    head = tmp_path / "head.mcap"
    head.write_bytes(data[:200])
    video = tmp_path / "head.mp4"
    rc, out, err = _lcnav(["render", str(head), "-o", str(video), *args], capsys)
    assert rc == 2 and "no pose message" in err and "ends early" in err
    assert not video.exists()
