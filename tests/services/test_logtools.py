"""lcnav log info / recover on whole, truncated and corrupt MCAP files (no processes).

Oracles: a file written by the logger's Recorder with known content; cutting it at any byte
never raises, never reports more than was written, never loses a message that lies in a chunk
completely before the cut, and recover() writes a file the indexed mcap reader agrees with.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from lcnav import logtools
from services.bus import messages as m
from services.record import recorder
from tests.services.zenoh_worker import REPO

N = 400


@pytest.fixture(scope="module")
def log_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("logs") / "known.mcap"
    rec = recorder.Recorder(path, recorder.LoggerParams(viz=False), "r1")
    t0 = 1_700_000_000_000_000_000
    for i in range(N):
        pose = m.Pose(
            stamp_s=0.05 * i,
            seq=i,
            tick=i,
            x_m=float(i),
            y_m=0.0,
            theta_rad=0.0,
            v_m_s=0.0,
            w_rad_s=0.0,
        )
        rec.offer("lcnav/r1/pose", pose.encode(), t0 + i * 50_000_000, t0 + i * 50_000_000)
    rec.offer("lcnav/r1/pose", b"{bad", t0, t0)
    rec.offer("lcnav/r1/nonsense", b"{}", t0, t0)
    rec.close()
    return path


def test_info_on_a_clean_file(log_file: Path) -> None:
    d = logtools.info(log_file)
    assert not d["truncated"] and d["problems"] == []
    pose = d["topics"]["lcnav/r1/pose"]
    assert pose["count"] == N and pose["schema"] == "lcnav.Pose"
    assert pose["rate_hz"] == pytest.approx(20.0)
    # the final stats record is stamped at close (now), so the span is at least the poses'
    assert d["duration_s"] >= (N - 1) * 0.05 - 1e-6
    drops = d["drops"]["logger"]
    assert drops["dropped"] == {"pose": 1, "nonsense": 1}
    assert drops["drop_reasons"] == {"pose: bad payload": 1, "unknown topic": 1}


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(frac=st.floats(0.0, 1.0))
def test_truncated_anywhere_never_raises(
    log_file: Path, frac: float, tmp_path_factory: pytest.TempPathFactory
) -> None:
    data = log_file.read_bytes()
    cut = int(frac * len(data))
    p = tmp_path_factory.mktemp("cut") / "cut.mcap"
    p.write_bytes(data[:cut])
    d = logtools.info(p)
    n = d["topics"].get("lcnav/r1/pose", {"count": 0})["count"]
    assert 0 <= n <= N
    assert d["truncated"] == (cut < len(data))
    if cut < len(data):
        assert d["problems"], "a truncated file must say what could not be read"
    # Every chunk that ends before the cut is read: count messages of complete chunks.
    with open(log_file, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    complete_chunks = [
        ci for ci in summary.chunk_indexes if ci.chunk_start_offset + ci.chunk_length <= cut
    ]
    lower = 0
    for ci in complete_chunks:
        lower += _pose_messages_in_chunk(log_file, ci)
    assert d["messages"] >= lower  # (lower counts every message, poses and stats)
    r = logtools.recover(p, p.with_name("rec.mcap"))
    assert r["messages"] == d["messages"]
    with open(p.with_name("rec.mcap"), "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary() is not None
        assert sum(1 for _ in reader.iter_messages(topics=["lcnav/r1/pose"])) == n


def _pose_messages_in_chunk(path: Path, ci) -> int:  # type: ignore[no-untyped-def]
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    with open(path, "rb") as fh:
        fh.seek(ci.chunk_start_offset)
        rec = next(StreamReader(fh, skip_magic=True, emit_chunks=True).records)
        assert isinstance(rec, Chunk)
        return sum(isinstance(r, Message) for r in breakup_chunk(rec))


def test_corrupt_chunk_is_skipped_and_reported(log_file: Path, tmp_path: Path) -> None:
    data = bytearray(log_file.read_bytes())
    with open(log_file, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert len(summary.chunk_indexes) >= 2  # type: ignore[union-attr]
    # The first chunk holds the channel definitions: damage the last one, which holds poses.
    ci = summary.chunk_indexes[-1]  # type: ignore[union-attr]
    # Flip bytes inside the chunk's compressed payload (past its header).
    mid = ci.chunk_start_offset + ci.chunk_length - 10
    data[mid : mid + 4] = bytes(b ^ 0xFF for b in data[mid : mid + 4])
    p = tmp_path / "corrupt.mcap"
    p.write_bytes(bytes(data))
    d = logtools.info(p)
    assert d["bad_chunks"] == 1
    assert 0 < d["topics"]["lcnav/r1/pose"]["count"] < N
    assert any("chunk" in s for s in d["problems"])


def test_cli_info_json_and_recover(log_file: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log_file.read_bytes()[: log_file.stat().st_size // 2])
    out = subprocess.run(
        [sys.executable, "-m", "lcnav.logtools", "info", str(cut), "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    d = json.loads(out.stdout)
    assert d["truncated"] and d["problems"]
    clean = tmp_path / "clean.mcap"
    out = subprocess.run(
        [sys.executable, "-m", "lcnav.logtools", "recover", str(cut), "-o", str(clean)],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    assert "source was truncated" in out.stdout
    assert logtools.info(clean)["messages"] == d["messages"]
    bad = subprocess.run(
        [sys.executable, "-m", "lcnav.logtools", "info", "nope.mcap"],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "no MCAP file at 'nope.mcap'" in bad.stdout


def _segment(path: Path, ticks: list[int], result_ticks: int | None = None,
             flood: int = 0) -> None:
    """A log segment written by the logger's Recorder: the clock of `ticks` (and `flood`
    samples refused over its budget, which it puts in a gap record)."""
    params = recorder.LoggerParams(viz=False, queue_max_bytes=10_000_000)
    rec = recorder.Recorder(path, params, "r1")
    t0 = 1_700_000_000_000_000_000
    for k in ticks:
        clock = m.Clock(stamp_s=0.05 * k, seq=k, tick=k, t_s=0.05 * k, dt_s=0.05,
                        mode="lockstep")
        rec.offer("lcnav/r1/clock", clock.encode(), t0 + k * 50_000_000, t0 + k * 50_000_000)
    for i in range(flood):  # over the 64 KiB limit of a pose: refused, in a gap record
        rec.offer("lcnav/r1/pose", b"x" * 70_000, t0 + i, t0 + i)
    if result_ticks is not None:
        metrics = m.EpisodeMetrics(
            I_v=0.0, I_w=0.0, time_to_target_s=1.0, path_length_m=1.0, min_clearance_m=None,
            collisions=0, events={}, stability_violations=0, ticks=result_ticks,
            interventions=0, intervention_fraction=0.0, filter_brakes=0, filter_dv_sum=0.0,
            filter_dw_sum=0.0, filter_stability_violations=0, max_obstacle_switches_1s=0,
            duration_s=1.0)
        r = m.RunResult(stamp_s=0.0, seq=0, outcome="reached", metrics=metrics,
                        final_pose=(0.0, 0.0, 0.0), seed=0)
        rec.offer("lcnav/r1/result", r.encode(), t0 + 10**12, t0 + 10**12)
    rec.close()


def test_continuity_says_which_ticks_no_segment_holds_and_where(tmp_path: Path) -> None:
    _segment(tmp_path / "log.mcap", [*range(0, 40), *range(43, 60)], flood=3)
    _segment(tmp_path / "log.1.mcap", list(range(75, 100)))
    _segment(tmp_path / "log.2.mcap", list(range(100, 110)), result_ticks=120)
    c = logtools.continuity(tmp_path)
    assert (c["robot"], c["dt_s"], c["final_tick"]) == ("r1", 0.05, 119)
    assert [(g["where"], g["first_tick"], g["last_tick"], g["ticks"]) for g in c["missing"]] == [
        ("inside log.mcap", 40, 42, 3),
        ("between log.mcap and log.1.mcap", 60, 74, 15),
        ("after log.2.mcap", 110, 119, 10),
    ]
    assert c["missing"][1]["seconds"] == pytest.approx(15 * 0.05)
    assert c["missing_ticks"] == 28
    assert [(s["file"], s["first_tick"], s["last_tick"]) for s in c["segments"]] == [
        ("log.mcap", 0, 59), ("log.1.mcap", 75, 99), ("log.2.mcap", 100, 109)]
    assert c["segments"][0]["gap_records"] == {"lcnav/r1/pose": {"too large": 3}}
    # the run's CLI says the same
    out = subprocess.run([sys.executable, "-m", "lcnav.cli", "log", "info", str(tmp_path)],
                         cwd=REPO, capture_output=True, text=True, check=True).stdout
    assert "missing: ticks 60-74 (15 ticks, 0.75 s) between log.mcap and log.1.mcap" in out
    assert "log.mcap: not written, in gap records: lcnav/r1/pose 3 (too large)" in out
    data = json.loads(subprocess.run(
        [sys.executable, "-m", "lcnav.cli", "log", "info", str(tmp_path), "--json"],
        cwd=REPO, capture_output=True, text=True, check=True).stdout)
    assert data["continuity"] == json.loads(json.dumps(c))
    assert len(data["segments"]) == 3


def test_continuity_of_a_complete_log_misses_nothing(tmp_path: Path) -> None:
    _segment(tmp_path / "log.mcap", list(range(30)), result_ticks=30)
    c = logtools.continuity(tmp_path / "log.mcap")
    assert c["missing"] == [] and c["missing_ticks"] == 0 and c["final_tick"] == 29
    with pytest.raises(FileNotFoundError, match="no log segments"):
        logtools.continuity(tmp_path / "elsewhere")
