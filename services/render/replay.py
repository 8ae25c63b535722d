"""Reading lcnav messages back from an MCAP log, including a truncated one.

The logger (services/logger.py) writes one channel per key expression ``lcnav/<robot>/<name>``
with JSON payloads, plus Foxglove ``/viz/...`` channels that are derived data and are skipped
here. The file is read front to back with mcap's non-seeking reader, so a log cut short by a
crash (no summary, no footer, a partial last record) yields everything before the cut; the
cut is reported in `LogReport`, never raised.

A log that the logger is still writing can be read too (`read_log(..., writer_done=...)`,
`read_segments`): reads wait for the bytes to arrive, so the live renderer follows the run
from the file the logger writes, at its own pace, without one more subscriber on the bus.
"""

from __future__ import annotations

import itertools
import struct
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader

from lcnav_core.errors import LcnavInputError
from services.bus import messages as msgs
from services.bus import topics
from services.bus.segments import segment_name

__all__ = ["GrowingFile", "LogReport", "read_log", "read_segments"]


@dataclass
class LogReport:
    """What reading a log found: counts per topic, the stamps covered, bad payloads, and, for
    a truncated file, where and why reading stopped (`truncated` is then a sentence)."""

    path: Path
    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    robots: set[str] = field(default_factory=set)
    first_stamp_s: float | None = None
    last_stamp_s: float | None = None
    bad_payloads: int = 0
    bad_examples: list[str] = field(default_factory=list)
    truncated: str | None = None
    bytes_read: int = 0
    bytes_total: int = 0

    def missing(self, wanted: tuple[str, ...] = ("pose", "truth", "nav_state")) -> list[str]:
        """Sentences naming what the log lacks for a complete picture."""
        out = []
        if self.truncated:
            out.append(self.truncated)
        for name in wanted:
            if not self.per_topic.get(name):
                out.append(f"no '{name}' messages in the log")
        if self.bad_payloads:
            out.append(f"{self.bad_payloads} payload(s) failed validation and were skipped "
                       f"(first: {self.bad_examples[0]})")
        return out


class GrowingFile:
    """A binary file another process is appending to, read as a stream: `read(n)` waits until
    n bytes are there, and returns short (what there is) only once `writer_done()` is true.

    mcap's stream reader asks for exact record lengths, so a record the logger has only half
    flushed is simply waited for instead of being taken for a truncated file."""

    def __init__(self, f: BinaryIO, writer_done: Callable[[], bool], poll_s: float = 0.05) -> None:
        self._f = f
        self._writer_done = writer_done
        self._poll_s = poll_s

    def read(self, n: int = -1) -> bytes:
        if n < 0:
            raise ValueError("GrowingFile.read needs a length")
        parts, need = [], n
        while need > 0:
            data = self._f.read(need)
            if data:
                parts.append(data)
                need -= len(data)
            elif self._writer_done():
                break
            else:
                time.sleep(self._poll_s)
        return b"".join(parts)

    def tell(self) -> int:
        return self._f.tell()


def _channel_ref(parsed: dict[int, topics.TopicRef | None],
                 channel: Any) -> topics.TopicRef | None:
    """The registry topic of an MCAP channel, cached per channel id (None: /viz/... and
    anything foreign)."""
    ref = parsed.get(channel.id, ...)
    if ref is ...:
        try:
            ref = topics.parse(channel.topic)
        except KeyError:
            ref = None
        parsed[channel.id] = ref
    return ref


def _decode_counted(rep: LogReport, ref: topics.TopicRef, topic: str,
                    data: bytes) -> msgs.Message | None:
    """The message of one record, counted in ``rep``; None (counted as bad) if invalid."""
    try:
        m = ref.spec.type.decode(data)
    except msgs.MessageError as exc:
        rep.bad_payloads += 1
        if len(rep.bad_examples) < 3:
            rep.bad_examples.append(f"{topic}: {exc}")
        return None
    rep.messages += 1
    rep.per_topic[ref.name] = rep.per_topic.get(ref.name, 0) + 1
    if rep.first_stamp_s is None or m.stamp_s < rep.first_stamp_s:
        rep.first_stamp_s = m.stamp_s
    if rep.last_stamp_s is None or m.stamp_s > rep.last_stamp_s:
        rep.last_stamp_s = m.stamp_s
    return m


def _truncation(p: Path, pos: int, rep: LogReport, exc: Exception) -> str:
    return (f"{p.name} ends early: reading stopped at byte {pos} of {rep.bytes_total} "
            f"({type(exc).__name__}: {exc or 'end of data'}); everything after the last "
            f"complete chunk is missing (last stamp read: "
            f"{'none' if rep.last_stamp_s is None else f'{rep.last_stamp_s:.2f} s'}). "
            "`lcnav log recover` rewrites the readable part as a clean file")


def read_log(path: str | Path, robot: str | None = None,
             names: tuple[str, ...] | None = None, report: LogReport | None = None,
             progress: Callable[[int], None] | None = None,
             writer_done: Callable[[], bool] | None = None,
             ) -> Iterator[tuple[str, str, msgs.Message]]:
    """Yield (robot, topic name, decoded message) in log order from the MCAP at `path`.

    `robot`: only that robot's topics (default: the first robot seen with a pose... more
    precisely, the first robot any lcnav message is seen for). `names`: only these topic names
    (decoding is skipped for the others, which is most of the cost). `report` is filled in as
    reading goes; `progress(bytes)` is called with the bytes consumed since the last call.
    `writer_done`: the file is still being written; reading waits for more data until the
    file's footer, or until `writer_done()` returns True (what is then incomplete counts as a
    truncation, as for a crashed logger).
    """
    p = Path(path)
    if not p.is_file():
        raise LcnavInputError(f"log file {str(p)!r} does not exist: give the .mcap the logger "
                              "wrote (lcnav-logger --out FILE)")
    rep = report if report is not None else LogReport(p)
    rep.bytes_total = p.stat().st_size
    parsed: dict[int, topics.TopicRef | None] = {}
    with p.open("rb") as f:
        stream: BinaryIO | GrowingFile = f if writer_done is None else GrowingFile(f, writer_done)
        reader = NonSeekingReader(stream, validate_crcs=False)  # type: ignore[arg-type]
        last_pos = 0
        try:
            # log_time_order=False: the default sorts the whole file in memory first, which
            # both costs memory and yields nothing at all from a truncated file.
            messages = reader.iter_messages(log_time_order=False)
            for count, (_schema, channel, message) in enumerate(messages):
                if progress is not None and count % 256 == 0:
                    # tell() is not free on a buffered file: report progress in steps.
                    pos = f.tell()
                    progress(pos - last_pos)
                    last_pos = pos
                ref = _channel_ref(parsed, channel)
                if ref is None:
                    continue
                if robot is None:
                    robot = ref.robot
                rep.robots.add(ref.robot)
                if ref.robot != robot or (names is not None and ref.name not in names):
                    continue
                m = _decode_counted(rep, ref, channel.topic, message.data)
                if m is not None:
                    yield ref.robot, ref.name, m
        except (McapError, struct.error, zlib.error, EOFError, ValueError) as exc:
            # A log cut short (crash, kill, copy in progress): keep what was read, say where.
            rep.truncated = _truncation(p, f.tell(), rep, exc)
        finally:
            rep.bytes_read = f.tell()
            rep.bytes_total = max(rep.bytes_total, rep.bytes_read)
            if progress is not None and rep.bytes_read > last_pos:
                progress(rep.bytes_read - last_pos)


def read_segments(first: str | Path, stopping: Callable[[], bool], robot: str,
                  names: tuple[str, ...] | None = None, report: LogReport | None = None,
                  idle_end_s: float = 2.0, poll_s: float = 0.05,
                  ) -> Iterator[tuple[str, str, msgs.Message]]:
    """Follow a log while the logger writes it: `read_log` over ``first`` and then each later
    segment (a restarted logger starts ``log.1.mcap``, ...; services.bus.segments),
    waiting for data as it comes. `robot`: whose topics.

    Waits for ``first`` to appear. The log ends at a segment's footer (the logger closed it:
    the run is over), or once `stopping()` is true and the file has not grown for `idle_end_s`
    seconds. A segment without a footer whose next segment appears was cut by a logger that
    died; what it holds is read, then the next one (`report.truncated` says what was cut).
    """
    first = Path(first)
    rep = report if report is not None else LogReport(first)
    for n in itertools.count():
        path, nxt = segment_name(first, n), segment_name(first, n + 1)
        while not path.exists():
            if stopping():
                return
            time.sleep(poll_s)
        size, grown_t = -1, time.monotonic()

        def done(path: Path = path, nxt: Path = nxt) -> bool:
            nonlocal size, grown_t
            now_size = path.stat().st_size
            if now_size != size:
                size, grown_t = now_size, time.monotonic()
            if nxt.exists():
                return True
            return stopping() and time.monotonic() - grown_t >= idle_end_s

        rep.path, earlier, rep.truncated = path, rep.truncated, None
        yield from read_log(path, robot, names, rep, writer_done=done)
        cut, rep.truncated = rep.truncated, "; ".join(filter(None, (earlier, rep.truncated)))
        if not cut or not nxt.exists():
            return  # the footer (the logger closed the file: the run is over), or the stop
