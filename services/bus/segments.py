"""The names of a log's segments: one place for the scheme the logger writes and its readers
(the live renderer, `lcnav up`'s clean-up) follow.

A file that exists is never overwritten: ``log.mcap`` is segment 0, and a logger started again
on the same path (a restart after a crash) writes ``log.1.mcap``, then ``log.2.mcap``, ...
"""

from __future__ import annotations

import itertools
from pathlib import Path

__all__ = ["existing_segments", "segment_name", "segment_path"]


def segment_name(first: Path, n: int) -> Path:
    """Segment `n` of the log whose first segment is `first` (n = 0 is `first` itself)."""
    if n == 0:
        return first
    return first.with_name(f"{first.stem}.{n}{first.suffix or '.mcap'}")


def segment_path(out: Path) -> Path:
    """``out`` if free, else the first free segment name: where a new logger writes."""
    return next(p for n in itertools.count() if not (p := segment_name(out, n)).exists())


def existing_segments(first: Path) -> list[Path]:
    """The segments that exist, in order, stopping at the first missing one."""
    names = (segment_name(first, n) for n in itertools.count())
    return list(itertools.takewhile(Path.exists, names))
