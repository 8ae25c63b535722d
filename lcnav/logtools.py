"""``lcnav log info`` and ``lcnav log recover``: read MCAP files, whole or truncated.

Both read the file sequentially record by record (never trusting the summary at its end,
which a killed logger never wrote), so a truncated or partly corrupt file yields everything
before the damage and a plain account of what could not be read.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

__all__ = ["continuity", "info", "recover", "register"]


@dataclass
class _Scan:
    """What a sequential read found."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    complete: bool = False  # footer and closing magic read
    data_end: bool = False
    bad_chunks: int = 0
    problems: list[str] = field(default_factory=list)
    bytes_read: int = 0


def _records(path: Path, scan: _Scan) -> Iterator[Message]:
    """Yield every readable message of ``path`` in file order, filling ``scan`` as it goes."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        reader = StreamReader(fh, emit_chunks=True, record_size_limit=size + 1)
        it = reader.records
        while True:
            try:
                record = next(it)
            except StopIteration:
                scan.complete = True
                break
            except Exception as exc:  # any damage ends the readable part: say where and why
                # A footer followed by a cut closing magic is still a cut file (indexed readers
                # cannot open it): only a clean end of the stream counts as complete.
                scan.complete = False
                where = fh.tell()
                scan.problems.append(
                    f"unreadable from about byte {scan.bytes_read} of {size} "
                    f"({type(exc).__name__}: {str(exc) or 'the file ends inside a record'}); "
                    f"{size - scan.bytes_read} byte(s) after that were not read"
                    if where >= size
                    else f"stopped at byte {where} of {size}: {type(exc).__name__}: {exc}"
                )
                break
            scan.bytes_read = fh.tell()
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as exc:  # a corrupt chunk is skipped, the rest still read
                    scan.bad_chunks += 1
                    scan.problems.append(f"a chunk failed to decode and was skipped: {exc}")
                    continue
                for r in inner:
                    yield from _handle(r, scan)
            else:
                yield from _handle(record, scan)
                if isinstance(record, Footer):
                    scan.complete = True
                elif isinstance(record, DataEnd):
                    scan.data_end = True


def _handle(record: Any, scan: _Scan) -> Iterator[Message]:
    if isinstance(record, Schema):
        scan.schemas[record.id] = record
    elif isinstance(record, Channel):
        scan.channels[record.id] = record
    elif isinstance(record, Message):
        yield record


def info(path: str | Path) -> dict[str, Any]:
    """Describe an MCAP file: topics (schema, count, rate Hz, time span), drops, damage.

    Times are MCAP log times in seconds (wall clock of the logger). ``drops`` holds, per
    service, the dropped counts of its last recorded ``stats/<service>`` message. ``truncated``
    is True when the file does not end with a footer; ``problems`` says what could not be read.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no MCAP file at {str(p)!r}")
    scan = _Scan()
    per: dict[int, dict[str, Any]] = {}
    last_stats: dict[str, dict[str, Any]] = {}
    unknown_channel = 0
    for m in _records(p, scan):
        ch = scan.channels.get(m.channel_id)
        if ch is None:
            unknown_channel += 1
            continue
        t = m.log_time / 1e9
        s = per.setdefault(m.channel_id, {"count": 0, "first_s": t, "last_s": t})
        s["count"] += 1
        s["first_s"] = min(s["first_s"], t)
        s["last_s"] = max(s["last_s"], t)
        if "/stats/" in ch.topic and ch.message_encoding == "json":
            try:
                body = json.loads(m.data)
                last_stats[body["service"]] = {
                    "dropped": body.get("dropped", {}),
                    "drop_reasons": body.get("drop_reasons", {}),
                    "received": body.get("received", {}),
                }
            except (ValueError, KeyError, TypeError):
                scan.problems.append(f"unreadable stats message on {ch.topic}")
    topics_out: dict[str, Any] = {}
    for cid, ch in sorted(scan.channels.items(), key=lambda kv: kv[1].topic):
        s = per.get(cid, {"count": 0, "first_s": None, "last_s": None})
        schema = scan.schemas.get(ch.schema_id)
        span = (s["last_s"] - s["first_s"]) if s["count"] > 1 else None
        topics_out[ch.topic] = {
            "schema": schema.name if schema else None,
            "schema_encoding": schema.encoding if schema else None,
            "message_encoding": ch.message_encoding,
            "count": s["count"],
            "first_s": s["first_s"],
            "last_s": s["last_s"],
            # (n - 1) intervals over the span: the mean rate between first and last message
            "rate_hz": (s["count"] - 1) / span if span else None,
        }
    if unknown_channel:
        scan.problems.append(f"{unknown_channel} message(s) refer to a channel never defined")
    firsts = [t["first_s"] for t in topics_out.values() if t["first_s"] is not None]
    lasts = [t["last_s"] for t in topics_out.values() if t["last_s"] is not None]
    return {
        "path": str(p),
        "size_bytes": p.stat().st_size,
        "messages": sum(t["count"] for t in topics_out.values()),
        "start_s": min(firsts) if firsts else None,
        "end_s": max(lasts) if lasts else None,
        "duration_s": (max(lasts) - min(firsts)) if firsts else None,
        "topics": topics_out,
        "drops": last_stats,
        "truncated": not scan.complete,
        "bad_chunks": scan.bad_chunks,
        "problems": scan.problems,
    }


def continuity(first: str | Path, robot: str | None = None,
               final_tick: int | None = None) -> dict[str, Any]:
    """What a run's log segments (``log.mcap``, ``log.1.mcap``, ... as a restarted logger
    writes them) hold and miss, in ticks of the world's clock.

    ``first`` is the first segment (or the run directory holding ``log.mcap``); ``robot`` the
    robot whose ``clock`` is the reference (default: the first one in the log); ``final_tick``
    the run's last tick (default: from the robot's ``result`` in the log: ticks - 1). Returns
    ``segments`` (per file: messages, whether it was cut, first/last tick and log time, the
    gap records the logger wrote, per topic and reason) and ``missing``: every range of ticks
    whose clock is in no segment, with where it lies (before the first segment, inside one,
    between two, after the last), its length in ticks and in seconds (ticks x dt).
    """
    from services.bus.segments import existing_segments

    p = Path(first)
    if p.is_dir():
        p = p / "log.mcap"
    files = existing_segments(p)
    if not files:
        raise FileNotFoundError(f"no log segments at {str(p)!r} (expected {p.name}, "
                                f"{p.stem}.1{p.suffix}, ...)")
    segments: list[dict[str, Any]] = []
    held: dict[int, int] = {}  # tick -> index of the first segment holding its clock
    dt_s = None
    result_ticks = None
    for index, path in enumerate(files):
        scan = _Scan()
        ticks: set[int] = set()
        gaps: dict[str, dict[str, int]] = {}
        n = 0
        t0 = t1 = None
        for m in _records(path, scan):
            n += 1
            t = m.log_time / 1e9
            t0 = t if t0 is None else min(t0, t)
            t1 = t if t1 is None else max(t1, t)
            ch = scan.channels.get(m.channel_id)
            if ch is None:
                continue
            parts = ch.topic.split("/")
            try:
                if ch.topic == "lcnav/log/gap":
                    g = json.loads(m.data)
                    by = gaps.setdefault(g["topic"], {})
                    by[g["reason"]] = by.get(g["reason"], 0) + int(g["count"])
                elif len(parts) == 3 and parts[0] == "lcnav" and parts[2] in ("clock", "result"):
                    robot = robot or parts[1]
                    if parts[1] != robot:
                        continue
                    body = json.loads(m.data)
                    if parts[2] == "clock":
                        ticks.add(int(body["tick"]))
                        dt_s = float(body["dt_s"])
                    else:
                        result_ticks = int(body["metrics"]["ticks"])
            except (ValueError, KeyError, TypeError):
                scan.problems.append(f"unreadable message on {ch.topic}")
        for k in ticks:
            held.setdefault(k, index)
        segments.append({
            "file": path.name, "messages": n, "truncated": not scan.complete,
            "first_tick": min(ticks) if ticks else None,
            "last_tick": max(ticks) if ticks else None,
            "ticks": len(ticks), "first_s": t0, "last_s": t1, "gap_records": gaps,
            "problems": scan.problems,
        })
    if final_tick is None:
        final_tick = result_ticks - 1 if result_ticks is not None else max(held, default=-1)
    missing: list[dict[str, Any]] = []
    k = 0
    while k <= final_tick:
        if k in held:
            k += 1
            continue
        a = k
        while k <= final_tick and k not in held:
            k += 1
        b = k - 1
        before, after = held.get(a - 1), held.get(b + 1)
        if before is None:  # a == 0: the range is maximal
            where = f"before {files[after].name}" if after is not None else "in no segment"
        elif after is None:
            where = f"after {files[before].name}"
        elif before == after:
            where = f"inside {files[before].name}"
        else:
            where = f"between {files[before].name} and {files[after].name}"
        missing.append({"where": where, "first_tick": a, "last_tick": b, "ticks": b - a + 1,
                        "seconds": (b - a + 1) * dt_s if dt_s else None})
    total = sum(g["ticks"] for g in missing)
    return {
        "robot": robot,
        "dt_s": dt_s,
        "final_tick": final_tick,
        "segments": segments,
        "missing": missing,
        "missing_ticks": total,
        "missing_s": total * dt_s if dt_s else None,
    }


def recover(src: str | Path, dst: str | Path) -> dict[str, Any]:
    """Copy every readable message of ``src`` (possibly truncated) into a clean indexed MCAP
    ``dst`` (same schemas, channels, times). Returns counts and what could not be read."""
    s, d = Path(src), Path(dst)
    if not s.is_file():
        raise FileNotFoundError(f"no MCAP file at {str(s)!r}")
    if d.exists() and os.path.samefile(s, d):
        raise ValueError(f"recover would overwrite its input {str(s)!r}: give another -o file")
    scan = _Scan()
    count = 0
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    with open(d, "wb") as fh:
        w = Writer(fh, compression=CompressionType.LZ4)
        w.start(profile="", library="lcnav log recover")
        for m in _records(s, scan):
            cid = channel_map.get(m.channel_id)
            if cid is None:
                ch = scan.channels.get(m.channel_id)
                if ch is None:
                    continue
                sid = 0
                if ch.schema_id:
                    sid = schema_map.get(ch.schema_id, 0)
                    sc = scan.schemas.get(ch.schema_id)
                    if not sid and sc is not None:
                        sid = schema_map[ch.schema_id] = w.register_schema(
                            sc.name, sc.encoding, sc.data
                        )
                cid = channel_map[m.channel_id] = w.register_channel(
                    ch.topic, ch.message_encoding, sid, dict(ch.metadata)
                )
            w.add_message(
                cid,
                log_time=m.log_time,
                data=m.data,
                publish_time=m.publish_time,
                sequence=m.sequence,
            )
            count += 1
        w.finish()
    return {
        "src": str(s),
        "dst": str(d),
        "messages": count,
        "channels": len(channel_map),
        "source_truncated": not scan.complete,
        "bad_chunks": scan.bad_chunks,
        "problems": scan.problems,
    }


# ---------------------------------------------------------------------------------------------
# CLI: `lcnav log info FILE [--json]`, `lcnav log recover FILE -o OUT`.


def _print_info(d: dict[str, Any]) -> None:
    print(f"{d['path']}: {d['messages']} messages, {d['size_bytes']} bytes", end="")
    if d["duration_s"] is not None:
        print(f", {d['duration_s']:.3f} s", end="")
    print(" (TRUNCATED)" if d["truncated"] else "")
    width = max((len(t) for t in d["topics"]), default=5)
    for topic, t in d["topics"].items():
        rate = f"{t['rate_hz']:8.2f} Hz" if t["rate_hz"] else "       - Hz"
        print(f"  {topic:<{width}}  {t['count']:>8}  {rate}  {t['schema']}")
    for service, s in d["drops"].items():
        n = sum(s["dropped"].values())
        if n:
            print(f"  drops reported by {service}: {n} {s['drop_reasons']}")
    for problem in d["problems"]:
        print(f"  problem: {problem}")


def _print_continuity(c: dict[str, Any]) -> None:
    names = ", ".join(
        f"{s['file']} (ticks {s['first_tick']}-{s['last_tick']}"
        + (", cut: no footer" if s["truncated"] else "") + ")" for s in c["segments"])
    print(f"{len(c['segments'])} segment(s) of robot {c['robot']}'s run to tick "
          f"{c['final_tick']}: {names}")
    if not c["missing"]:
        print("  every tick's clock is in a segment")
    for g in c["missing"]:
        secs = f", {g['seconds']:.2f} s" if g["seconds"] is not None else ""
        print(f"  missing: ticks {g['first_tick']}-{g['last_tick']} ({g['ticks']} ticks{secs}) "
              f"{g['where']}")
    for s in c["segments"]:
        for topic, reasons in s["gap_records"].items():
            print(f"  {s['file']}: not written, in gap records: {topic} "
                  + ", ".join(f"{n} ({r})" for r, n in reasons.items()))


def _cmd_info(args: argparse.Namespace) -> int:
    if Path(args.file).is_dir():  # a run directory: its segments and what they miss
        from services.bus.segments import existing_segments

        c = continuity(args.file)
        files = [info(p) for p in existing_segments(Path(args.file) / "log.mcap")]
        if args.json:
            print(json.dumps({"continuity": c, "segments": files}, indent=2))
            return 0
        _print_continuity(c)
        for d in files:
            _print_info(d)
        return 0
    d = info(args.file)
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        _print_info(d)
    return 0


def _cmd_recover(args: argparse.Namespace) -> int:
    r = recover(args.file, args.out)
    print(
        f"recovered {r['messages']} messages on {r['channels']} channels into {r['dst']}"
        + (" (source was truncated)" if r["source_truncated"] else "")
    )
    for problem in r["problems"]:
        print(f"  problem: {problem}")
    return 0


def register(subparsers: Any) -> None:
    """Add ``log info`` and ``log recover`` to an argparse subparsers object; each parser
    sets ``func(args) -> int``."""
    log = subparsers.add_parser("log", help="inspect and repair MCAP logs")
    sub = log.add_subparsers(dest="log_command", required=True)
    pi = sub.add_parser("info", help="topics, counts, rates, time span, drops, damage; for a "
                        "run directory also which ticks no segment holds")
    pi.add_argument("file", type=Path, help="an MCAP file, or a run directory (lcnav up --out): "
                    "its segments log.mcap, log.1.mcap, ... and the ticks missing between them")
    pi.add_argument("--json", action="store_true", help="print the result as JSON")
    pi.set_defaults(func=_cmd_info)
    pr = sub.add_parser("recover", help="rewrite a truncated MCAP as a clean indexed file")
    pr.add_argument("file", type=Path)
    pr.add_argument("-o", "--out", type=Path, required=True, help="output MCAP file")
    pr.set_defaults(func=_cmd_recover)


def main(argv: list[str] | None = None) -> int:
    """Standalone entry (``python -m lcnav.logtools info FILE``), same as ``lcnav log``."""
    p = argparse.ArgumentParser(prog="lcnav log")
    sub = p.add_subparsers(dest="cmd", required=True)
    register(sub)
    args = p.parse_args(["log", *(argv if argv is not None else sys.argv[1:])])
    try:
        return int(args.func(args))
    except (FileNotFoundError, ValueError) as exc:
        print(f"lcnav log: {exc}")
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
