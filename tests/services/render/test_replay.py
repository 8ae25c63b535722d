"""Following a log while it is written: `read_segments` over a file that grows in uneven
pieces, and over the segments a restarted logger leaves (a cut first one, then log.1.mcap),
yields exactly what reading the finished files yields."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from services.render.frame import FOLDED
from services.render.replay import LogReport, read_log, read_segments
from tests.services.render.runlog import write_mcap


def _trickle(data: bytes, path: Path, piece: int, pause_s: float) -> threading.Thread:
    """Append `data` to `path` in pieces of `piece` bytes (so records are split), in a thread."""

    def run() -> None:
        with path.open("ab") as f:
            for i in range(0, len(data), piece):
                f.write(data[i:i + piece])
                f.flush()
                time.sleep(pause_s)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def _decoded(path: Path) -> list[tuple[str, str, object]]:
    return list(read_log(path, "r1", FOLDED))


class Stopping:
    """The `stopping` callable given to read_segments, which asks it only while it waits: for
    the first file to appear, or at the end of what has been written so far. Counting the
    questions tells the test, without a clock, that the reader has read all there is."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.asked = 0
        self._cond = threading.Condition()

    def __call__(self) -> bool:
        with self._cond:
            self.asked += 1
            self._cond.notify_all()
        return self.stop.is_set()

    def wait_asked(self, n: int = 1, timeout_s: float = 30.0) -> None:
        with self._cond:
            assert self._cond.wait_for(lambda: self.asked >= n, timeout_s), (
                f"the reader asked {self.asked} time(s) whether to stop, expected {n}")


def _follow(live: Path, stopping: Stopping, got: list[tuple[str, str, object]],
            report: LogReport | None = None, **kw: float) -> threading.Thread:
    """read_segments in a thread, appending each item to `got` as it is yielded."""

    def run() -> None:
        for item in read_segments(live, stopping, "r1", FOLDED, report, **kw):
            got.append(item)

    reader = threading.Thread(target=run, daemon=True)
    reader.start()
    return reader


@pytest.fixture(scope="module")
def items(recorded_run):  # type: ignore[no-untyped-def]
    return [(n, x) for n, x in recorded_run[2] if x.stamp_s <= 4.0]


def test_growing_log_yields_what_the_finished_file_holds(items, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    whole = write_mcap(tmp_path / "whole.mcap", items)
    expected = _decoded(whole)
    assert len(expected) > 100
    live = tmp_path / "live" / "log.mcap"
    live.parent.mkdir()
    stopping = Stopping()
    got: list[tuple[str, str, object]] = []
    reader = _follow(live, stopping, got)  # before the file exists: it waits for it
    stopping.wait_asked()
    assert reader.is_alive() and got == []
    # 997-byte pieces: records and chunks are cut mid-way and must be waited for
    writer = _trickle(whole.read_bytes(), live, 997, 0.001)
    writer.join(30)
    reader.join(30)  # ends at the footer, without being told to stop
    assert not reader.is_alive()
    assert got == expected


def test_follows_a_restarted_loggers_segments(items, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    first = write_mcap(tmp_path / "a.mcap", items[: len(items) // 2])
    second = write_mcap(tmp_path / "b.mcap", items[len(items) // 2:])
    data = first.read_bytes()
    cut = data[: len(data) // 2]  # the logger was killed: no footer, a partial chunk
    live = tmp_path / "live" / "log.mcap"
    live.parent.mkdir()
    live.write_bytes(cut)
    (tmp_path / "cut.mcap").write_bytes(cut)
    readable_first = _decoded(tmp_path / "cut.mcap")
    assert 0 < len(readable_first) < len(_decoded(first))
    stopping = Stopping()
    report = LogReport(live)
    got: list[tuple[str, str, object]] = []
    reader = _follow(live, stopping, got, report)
    stopping.wait_asked(3)  # at the end of the cut file, asking again and again
    # Waiting on the cut file (the logger might still be writing), with what it holds read.
    assert reader.is_alive()
    assert got == readable_first
    _trickle(second.read_bytes(), live.with_name("log.1.mcap"), 4096, 0.001).join(30)
    reader.join(10)  # the second segment's footer ends the log
    assert not reader.is_alive()
    assert got == readable_first + _decoded(second)
    assert report.path == live.with_name("log.1.mcap")
    assert report.truncated is not None and report.truncated.startswith("log.mcap ends early")


def test_stop_ends_a_log_that_stopped_growing(items, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    whole = write_mcap(tmp_path / "whole.mcap", items)
    live = tmp_path / "log.mcap"
    live.write_bytes(whole.read_bytes()[:-3000])
    readable = _decoded(live)
    stopping = Stopping()
    report = LogReport(live)
    got: list[tuple[str, str, object]] = []
    reader = _follow(live, stopping, got, report, idle_end_s=0.2)
    stopping.wait_asked(3)
    assert reader.is_alive()  # not told to stop: the logger might still be writing
    assert got == readable
    stopping.stop.set()
    reader.join(10)
    assert not reader.is_alive()
    assert got == readable and report.truncated is not None and "ends early" in report.truncated


def test_stop_before_the_log_appears_yields_nothing(tmp_path: Path) -> None:
    stop = threading.Event()
    stop.set()
    assert list(read_segments(tmp_path / "never.mcap", stop.is_set, "r1")) == []
