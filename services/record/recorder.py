"""The logger's recording: Zenoh samples into an MCAP file through a bounded queue and one
writer thread, every drop counted and accounted for in gap records.

Crash safety: the mcap writer keeps the open chunk in memory (1 MiB by default), so a killed
logger would lose everything since the last chunk. Here chunks are small (64 KiB) and a timer
closes the open chunk and flushes the file every ``FLUSH_PERIOD_S`` (0.25 s): after SIGKILL
the file holds every message received more than ~0.25 s (plus the write-queue latency) before
the kill; ``lcnav log recover`` turns it into a clean indexed file. Data reaches the OS page
cache, not the disk (no fsync): a process kill loses nothing more, a power cut may.

Logging never touches the robot: samples are decoded and written on the logger's own thread;
Zenoh's callback only enqueues, within a memory budget (``LoggerParams.queue_max_bytes`` of
payload, ``QUEUE_MAX`` samples), and never blocks. The payload written is the one received,
byte for byte (decoded only to validate it and to derive the Foxglove view). How long samples
wait for the writer is in the stats too (latency ``queue->logger``: receive to written, ms).
What is not written is never lost silently:
a sample refused at the queue (over the budget: reason ``logger queue full``; over its topic's
size limit, ``too large``) or by the writer (``bad payload``, ``write error``) is counted in the
logger's ServiceStats (``dropped`` per topic, ``drop_reasons``), recorded on
``lcnav/<robot>/stats/logger`` every second and at exit, and is accounted for in a gap record on
the MCAP channel ``lcnav/log/gap`` (``messages.LogGap``: key expression, reason, count, bytes,
first and last receive time), written at least every ``FLUSH_PERIOD_S`` while drops go on, so
every message the logger received is either in its channel or in a gap record.

A file that exists is never overwritten: ``--out log.mcap`` becomes ``log.1.mcap``,
``log.2.mcap``... (a restarted logger starts a new segment).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import math
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

import yaml
import zenoh
from mcap.writer import CompressionType

from lcnav_core.config import from_mapping
from lcnav_core.errors import LcnavInputError
from services.bus import messages as msgs
from services.bus import topics
from services.bus import transport as tr
from services.record.foxglove import FOXGLOVE_SCHEMAS, Viz
from services.record.mcap_writer import McapWriter

SERVICE = "logger"
CHUNK_SIZE = 64 * 1024
"""Bytes per MCAP chunk: small, so a crash loses little and each timer flush is cheap."""
FLUSH_PERIOD_S = 0.25
"""Open chunk closed and file flushed at least this often (s)."""
QUEUE_MAX = 200_000
"""Samples buffered between Zenoh's thread and the writer before the logger drops (counted)."""
QUEUE_MAX_BYTES = 64 * 1024 * 1024
"""Default payload bytes buffered between Zenoh's thread and the writer (LoggerParams)."""
QUEUE_HOP = "queue->logger"
"""Latency entry of the logger's stats: receive to written into the MCAP writer (ms), the
oldest sample of each batch the writer takes; it grows when the writer falls behind."""


@dataclasses.dataclass(frozen=True)
class LoggerParams:
    """Logger settings (YAML ``--config``).

    robot_radius_m: R_R, robot disc radius (m), for the ellipses of influence.
    margin_m: Margin (m) added to the obstacle axes for the ellipses of influence.
    trail_points: most recent poses kept for the trail (count).
    viz: also write the Foxglove ``/viz/...`` topics.
    queue_max_bytes: payload bytes the logger buffers before it drops (counted, gap records):
        its memory bound beyond the process's own.
    """

    robot_radius_m: float = 0.3
    margin_m: float = 0.3
    trail_points: int = 2000
    viz: bool = True
    queue_max_bytes: int = QUEUE_MAX_BYTES

    def __post_init__(self) -> None:
        if not (self.robot_radius_m >= 0 and self.margin_m >= 0):
            raise LcnavInputError("logger config: robot_radius_m and margin_m must be >= 0 (m)")
        if self.trail_points < 2:
            raise LcnavInputError("logger config: trail_points must be >= 2")
        if self.queue_max_bytes < 1:
            raise LcnavInputError("logger config: queue_max_bytes must be >= 1 (bytes)")


@functools.cache
def _schema_json(cls: type[msgs.Message]) -> bytes:
    """The JSON Schema of a message type as stored in MCAP (generated once per type)."""
    return json.dumps(cls.json_schema(), separators=(",", ":")).encode()


class _Route:
    """What the writer needs of one key expression, worked out on its first message."""

    __slots__ = ("cid", "hop", "name", "robot", "spec", "viz_failed")

    def __init__(self, ref: topics.TopicRef) -> None:
        self.spec = ref.spec
        self.robot = ref.robot
        self.name = ref.name
        self.hop = f"{ref.name}->logger"
        self.cid = 0  # MCAP channel id, registered with the first message written
        self.viz_failed = False  # said once on stderr


def _publish_ns(ts: Any, recv_ns: int) -> int:
    """Publish time (ns since the Unix epoch) of a Zenoh timestamp (None: not stamped, the
    receive time). Read as NTP64 nanoseconds: exact, and 1/15 of the time of the datetime
    that ``get_time`` builds (kept for a Zenoh without ``get_time_as_ntp64``)."""
    if ts is None:
        return recv_ns
    try:
        return int(ts.get_time_as_ntp64().as_nanos())
    except AttributeError:
        return int(ts.get_time().timestamp() * 1e9)


class Recorder:
    """MCAP writing with its own thread: ``offer`` from any thread, ``close`` to finish.

    Between Zenoh's thread and the writer is a deque (appending and popping are atomic and
    take no lock); the writer sleeps on an event only when the deque is empty and takes what
    is queued in batches, under the write lock, closing the open chunk every
    ``FLUSH_PERIOD_S``. The bytes queued are the bytes admitted minus the bytes written, each
    counter moved by one side only."""

    BATCH = 512
    """Messages written per hold of the write lock (the flush waits at most one batch)."""

    def __init__(self, path: Path, params: LoggerParams, robot: str) -> None:
        self.path = path
        self.robot = robot
        self.viz = Viz(params) if params.viz else None
        self._fh: IO[bytes] = open(path, "xb")  # noqa: SIM115 - closed in close(); x: never overwrite
        self._writer = McapWriter(self._fh, chunk_size=CHUNK_SIZE, compression=CompressionType.LZ4)
        self._writer.start(profile="", library="lcnav-logger")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._routes: dict[str, _Route] = {}
        self._limits: dict[str, int] = {}  # key expression -> max bytes (-1: not a topic)
        self._queue: collections.deque[tuple[str, bytes, int, Any]] = collections.deque()
        self._wake = threading.Event()
        self.max_bytes = params.queue_max_bytes
        self._in_bytes = 0  # payload bytes admitted (offer side, under _qlock)
        self._out_bytes = 0  # payload bytes written or given up (writer thread only)
        self._qlock = threading.Lock()
        # (key expression, reason) -> [count, bytes, first ns, last ns], not yet written
        self._gaps: dict[tuple[str, str], list[int]] = {}
        self.gap_records = 0
        self.counters = tr._Counters()
        self._wlock = threading.Lock()
        self._closing = False
        self.next_stats_seq = 0
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    # Zenoh's thread: enqueue only.
    def on_sample(self, sample: zenoh.Sample) -> None:
        recv_ns = time.time_ns()
        key = str(sample.key_expr)
        payload = sample.payload
        if self._admissible(key, len(payload), recv_ns):  # else refused before it is copied
            # the publish time is worked out by the writer, off Zenoh's thread
            self._enqueue(key, payload.to_bytes(), recv_ns, sample.timestamp)

    def _admissible(self, key: str, n_bytes: int, recv_ns: int) -> bool:
        """False (counted, gap record) for a sample over its topic's limit or the budget."""
        limit = self._limits.get(key)
        if limit is None:
            try:
                limit = topics.lookup(key).max_bytes
            except KeyError:
                limit = -1  # the writer counts an unknown topic
            if len(self._limits) < 4096:  # keys are few; a flood of odd ones is not kept
                self._limits[key] = limit
        if n_bytes > limit >= 0:
            self._lost(key, "too large", n_bytes, recv_ns)
            return False
        if n_bytes > self.max_bytes:
            self._lost(key, "queue full", n_bytes, recv_ns)
            return False
        return True

    def offer(self, key: str, payload: bytes, recv_ns: int, pub_ns: int) -> None:
        """Queue a sample for the writer, or refuse it (counted, gap record); never blocks."""
        if self._admissible(key, len(payload), recv_ns):
            self._enqueue(key, payload, recv_ns, pub_ns)

    def _enqueue(self, key: str, payload: bytes, recv_ns: int, pub: Any) -> None:
        """Queue an admissible sample within the byte budget, or count it as lost. ``pub``: the
        publish time (ns), or the Zenoh timestamp to read it from, or None."""
        n = len(payload)
        with self._qlock:
            full = (self._in_bytes - self._out_bytes + n > self.max_bytes
                    or len(self._queue) >= QUEUE_MAX)
            if not full:
                self._in_bytes += n
                self._queue.append((key, payload, recv_ns, pub))
        if full:
            self._lost(key, "queue full", n, recv_ns)
        elif not self._wake.is_set():
            self._wake.set()

    def _lost(self, key: str, reason: str, n_bytes: int, recv_ns: int,
              drop_reason: str | None = None) -> None:
        """Count a sample that will not be written (``drop_reason`` in the stats; default
        ``<topic>: <reason>``, ``logger queue full`` for the budget) and add it to its
        pending gap record (``reason``)."""
        name = _topic_name(key)
        if drop_reason is None:
            drop_reason = {"queue full": "logger queue full"}.get(reason, f"{name}: {reason}")
        self.counters.drop(name, drop_reason)
        with self._qlock:
            gap = self._gaps.get((key, reason))
            if gap is None:
                self._gaps[(key, reason)] = [1, n_bytes, recv_ns, recv_ns]
            else:
                gap[0] += 1
                gap[1] += n_bytes
                gap[2] = min(gap[2], recv_ns)
                gap[3] = max(gap[3], recv_ns)

    def _write_gaps(self) -> None:
        """Write the pending gap records (one per key expression and reason) on
        ``lcnav/log/gap``; the caller holds the write lock."""
        with self._qlock:
            gaps, self._gaps = self._gaps, {}
        for (key, reason), (count, n_bytes, first_ns, last_ns) in sorted(gaps.items()):
            rec = msgs.LogGap(stamp_s=last_ns / 1e9, seq=self.gap_records, topic=key,
                              reason=reason, count=count, size_bytes=n_bytes,
                              first_s=first_ns / 1e9, last_s=last_ns / 1e9)
            cid = self._channel(topics.LOG_GAP_CHANNEL, msgs.LogGap.SCHEMA,
                                _schema_json(msgs.LogGap))
            self._writer.add_message(cid, log_time=first_ns, publish_time=last_ns,
                                     data=rec.encode(), sequence=rec.seq)
            self.gap_records += 1

    def _channel(self, topic: str, schema_name: str, schema: bytes) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                sid = self._writer.register_schema(
                    name=schema_name, encoding="jsonschema", data=schema)
                self._schemas[schema_name] = sid
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
        return cid

    def _viz_channel(self, topic: str, schema_name: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            schema = json.dumps(FOXGLOVE_SCHEMAS[schema_name], separators=(",", ":")).encode()
            cid = self._channel(topic, schema_name, schema)
        return cid

    def _write(self, key: str, payload: bytes, recv_ns: int, pub: Any) -> None:
        """Validate one sample and write it (and what Foxglove derives from it), or count it
        lost. The caller holds the write lock."""
        route = self._routes.get(key)
        if route is None:
            try:
                route = _Route(topics.parse(key))
            except KeyError:
                self._lost(key, "unknown topic", len(payload), recv_ns, "unknown topic")
                return
            self._routes[key] = route
        try:
            m = route.spec.decode(payload)
        except msgs.MessageTooLargeError:
            self._lost(key, "too large", len(payload), recv_ns)
            return
        except msgs.MessageError as exc:
            self._lost(key, "bad payload", len(payload), recv_ns,
                       f"{route.name}: bad {exc.field or 'payload'}")
            return
        pub_ns = pub if type(pub) is int else _publish_ns(pub, recv_ns)
        counters = self.counters
        with counters.lock:
            counters.received[route.name] += 1
            counters.add_latency(route.hop, max(recv_ns - pub_ns, 0) / 1e6)
        cid = route.cid
        if not cid:
            cls = route.spec.type
            cid = route.cid = self._channel(key, cls.SCHEMA, _schema_json(cls))
        add = self._writer.add_message
        add(cid, recv_ns, payload, pub_ns, m.seq & 0xFFFFFFFF)
        if self.viz is not None:
            try:
                derived = self.viz.derive(route.robot, m, recv_ns, payload)
            except Exception as exc:  # the message is recorded; only its picture is missing
                with counters.lock:
                    counters.drop_reasons[f"{route.name}: no viz"] += 1
                if not route.viz_failed:
                    route.viz_failed = True
                    print(f"lcnav-logger: no Foxglove view of a {route.name} message (further "
                          f"ones counted as '{route.name}: no viz'): {exc!r}", file=sys.stderr)
                return
            for topic, schema_name, data in derived:
                add(self._viz_channel(topic, schema_name), recv_ns, data, pub_ns)

    def write_stats(self) -> msgs.ServiceStats:
        """Record the logger's counters on ``lcnav/<robot>/stats/logger`` directly (at close,
        when the bus is gone; while running they are published and recorded like any topic)."""
        now_ns = time.time_ns()
        st = self.counters.snapshot(SERVICE, now_ns / 1e9, self.next_stats_seq)
        key = topics.stats_key(self.robot, SERVICE)
        with self._wlock:
            cid = self._channel(key, msgs.ServiceStats.SCHEMA, _schema_json(msgs.ServiceStats))
            self._writer.add_message(
                cid, log_time=now_ns, publish_time=now_ns, data=st.encode(), sequence=st.seq
            )
        return st

    def _run(self) -> None:
        q, wake = self._queue, self._wake
        next_flush = time.monotonic() + FLUSH_PERIOD_S
        while True:
            if not q:
                if self._closing:
                    return
                wake.clear()
                if not q and not self._closing:  # re-checked after the clear: an append or
                    # a close in between set it again
                    wake.wait(max(next_flush - time.monotonic(), 0.0))
            with self._wlock:
                n = min(len(q), self.BATCH)
                oldest_ns = q[0][2] if n else 0
                for _ in range(n):
                    item = q.popleft()
                    try:
                        self._write(*item)
                    except Exception as exc:  # a bug in one message must not stop the recording
                        self._lost(item[0], "write error", len(item[1]), item[2],
                                   "logger write error")
                        print(f"lcnav-logger: cannot write a message of {item[0]}: {exc!r}",
                              file=sys.stderr)
                    self._out_bytes += len(item[1])  # its memory is free once written
                if n:  # how long the oldest of the batch waited: the queue's lag
                    with self.counters.lock:
                        self.counters.add_latency(QUEUE_HOP, (time.time_ns() - oldest_ns) / 1e6)
                if time.monotonic() >= next_flush:
                    next_flush = time.monotonic() + FLUSH_PERIOD_S
                    self._write_gaps()
                    self._writer.flush()

    def queued_bytes(self) -> int:
        """Payload bytes queued or being written now (at most ``max_bytes``)."""
        with self._qlock:
            return self._in_bytes - self._out_bytes

    def pending(self) -> int:
        return len(self._queue)

    def close(self) -> msgs.ServiceStats:
        """Write what is queued, the final stats and the MCAP summary; close the file."""
        self._closing = True
        self._wake.set()
        self._thread.join()
        with self._wlock:
            self._write_gaps()
        st = self.write_stats()
        with self._wlock:
            self._writer.finish()
        self._fh.close()
        return st


def _topic_name(key: str) -> str:
    parts = key.split("/", 2)
    return parts[2] if len(parts) == 3 else key


def load_params(path: Path | None) -> LoggerParams:
    if path is None:
        return LoggerParams()
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise LcnavInputError(f"logger config {str(path)!r}: cannot read it ({exc})") from exc
    return from_mapping(LoggerParams, data, where=str(path))


def record(cfg: zenoh.Config, robot: str, path: Path, params: LoggerParams,
           duration_s: float | None, stop: threading.Event) -> msgs.ServiceStats:
    """Record ``lcnav/**`` into ``path`` until ``stop`` (or ``duration_s``); the final stats."""
    rec = Recorder(path, params, robot)
    with tr.open_node(cfg, robot, SERVICE) as node:
        sub = node.session.declare_subscriber(topics.ALL_PATTERN, rec.on_sample)
        node.declare_alive()
        print(f"lcnav-logger: recording {topics.ALL_PATTERN} into {path}", flush=True)
        stats_pub = node.publisher(f"{topics.STATS}/{SERVICE}")
        t_end = math.inf if duration_s is None else time.monotonic() + duration_s
        while not stop.wait(min(tr.Node.STATS_PERIOD_S, max(t_end - time.monotonic(), 0))):
            if time.monotonic() >= t_end:
                break
            # Published, hence also recorded through the subscription like any other stats.
            sent = stats_pub.publish(rec.counters.snapshot(SERVICE, time.time()))
            rec.next_stats_seq = sent.seq + 1
        sub.undeclare()
    st = rec.close()
    total = sum(st.received.values())
    dropped = sum(st.dropped.values())
    print(f"lcnav-logger: wrote {total} messages to {path} ({dropped} dropped"
          + (f": {dict(st.dropped)}, in {rec.gap_records} gap record(s) on "
             f"{topics.LOG_GAP_CHANNEL}" if dropped else "") + ")", flush=True)
    return st
