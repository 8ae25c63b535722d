"""lcnav-logger: record every ``lcnav/**`` message into an MCAP file Foxglove can open.

One MCAP channel per key expression (topic ``lcnav/<robot>/<name>``, message encoding
``json``, schema encoding ``jsonschema`` with the message's ``json_schema()``). Where a
Foxglove well-known schema fits, derived messages are also written on ``/viz/<robot>/...``:

==========================  ===========================  =====================================
topic                       schema                       from
==========================  ===========================  =====================================
``/viz/<r>/tf``             foxglove.FrameTransform      pose: world -> base_link
``/viz/<r>/pose``           foxglove.PoseInFrame         pose
``/viz/<r>/scan``           foxglove.LaserScan           scan (frame base_link; None -> inf)
``/viz/<r>/truth``          foxglove.SceneUpdate         truth: true shapes + target
``/viz/<r>/obstacles``      foxglove.SceneUpdate         obstacles: estimated ellipses
``/viz/<r>/influence``      foxglove.SceneUpdate         obstacles: ellipses of influence
                                                         (A + R_R + Margin, B + R_R + Margin)
``/viz/<r>/goal``           foxglove.SceneUpdate         goal: target disc
``/viz/<r>/trail``          foxglove.SceneUpdate         pose: the path so far (<= 2 Hz)
==========================  ===========================  =====================================

Crash safety: the mcap writer keeps the open chunk in memory (1 MiB by default), so a killed
logger would lose everything since the last chunk. Here chunks are small (64 KiB) and a timer
closes the open chunk and flushes the file every ``FLUSH_PERIOD_S`` (0.25 s): after SIGKILL
the file holds every message received more than ~0.25 s (plus the write-queue latency) before
the kill; ``lcnav log recover`` turns it into a clean indexed file. Data reaches the OS page
cache, not the disk (no fsync): a process kill loses nothing more, a power cut may.

Logging never touches the robot: samples are decoded and written on the logger's own thread;
Zenoh's callback only enqueues, within a memory budget (``LoggerParams.queue_max_bytes`` of
payload, ``QUEUE_MAX`` samples), and never blocks. What is not written is never lost silently:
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

import argparse
import collections
import dataclasses
import json
import math
import queue
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any, ClassVar

import yaml
import zenoh
from mcap.writer import CompressionType, Writer

from lcnav_core.config import from_mapping
from lcnav_core.errors import LcnavInputError
from services.bus import messages as msgs
from services.bus import topics
from services.bus import transport as tr
from services.bus.segments import segment_path
from services.service import set_on_signal, watch_launcher

SERVICE = "logger"
CHUNK_SIZE = 64 * 1024
"""Bytes per MCAP chunk: small, so a crash loses little and each timer flush is cheap."""
FLUSH_PERIOD_S = 0.25
"""Open chunk closed and file flushed at least this often (s)."""
QUEUE_MAX = 200_000
"""Samples buffered between Zenoh's thread and the writer before the logger drops (counted)."""
QUEUE_MAX_BYTES = 64 * 1024 * 1024
"""Default payload bytes buffered between Zenoh's thread and the writer (LoggerParams)."""
TRAIL_PERIOD_S = 0.5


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



# ---------------------------------------------------------------------------------------------
# Foxglove well-known schemas (JSON Schema form, after foxglove/schemas `schemas/jsonschema`).


def _obj(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": props}


_NUM = {"type": "number"}
_TIME = _obj(
    "time",
    {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
)
_DURATION = _obj(
    "duration",
    {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
)
_VEC3 = _obj("foxglove.Vector3", {"x": _NUM, "y": _NUM, "z": _NUM})
_POINT3 = _obj("foxglove.Point3", {"x": _NUM, "y": _NUM, "z": _NUM})
_QUAT = _obj("foxglove.Quaternion", {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
_POSE = _obj("foxglove.Pose", {"position": _VEC3, "orientation": _QUAT})
_COLOR = _obj("foxglove.Color", {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM})
_KV = _obj("foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}})


def _arr(item: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": item}


_LINE = _obj(
    "foxglove.LinePrimitive",
    {
        "type": {
            "title": "foxglove.LineType",
            "type": "integer",
            "oneOf": [
                {"title": "LINE_STRIP", "const": 0},
                {"title": "LINE_LOOP", "const": 1},
                {"title": "LINE_LIST", "const": 2},
            ],
        },
        "pose": _POSE,
        "thickness": {"type": "number", "minimum": 0},
        "scale_invariant": {"type": "boolean"},
        "points": _arr(_POINT3),
        "color": _COLOR,
        "colors": _arr(_COLOR),
        "indices": _arr({"type": "integer", "minimum": 0}),
    },
)
_CYLINDER = _obj(
    "foxglove.CylinderPrimitive",
    {"pose": _POSE, "size": _VEC3, "bottom_scale": _NUM, "top_scale": _NUM, "color": _COLOR},
)
_SPHERE = _obj("foxglove.SpherePrimitive", {"pose": _POSE, "size": _VEC3, "color": _COLOR})
_TEXT = _obj(
    "foxglove.TextPrimitive",
    {
        "pose": _POSE,
        "billboard": {"type": "boolean"},
        "font_size": _NUM,
        "scale_invariant": {"type": "boolean"},
        "color": _COLOR,
        "text": {"type": "string"},
    },
)
_ENTITY = _obj(
    "foxglove.SceneEntity",
    {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _DURATION,
        "frame_locked": {"type": "boolean"},
        "metadata": _arr(_KV),
        "arrows": _arr({"title": "foxglove.ArrowPrimitive", "type": "object"}),
        "cubes": _arr({"title": "foxglove.CubePrimitive", "type": "object"}),
        "spheres": _arr(_SPHERE),
        "cylinders": _arr(_CYLINDER),
        "lines": _arr(_LINE),
        "triangles": _arr({"title": "foxglove.TriangleListPrimitive", "type": "object"}),
        "texts": _arr(_TEXT),
        "models": _arr({"title": "foxglove.ModelPrimitive", "type": "object"}),
    },
)
_DELETION = _obj(
    "foxglove.SceneEntityDeletion",
    {
        "timestamp": _TIME,
        "type": {
            "title": "foxglove.SceneEntityDeletionType",
            "type": "integer",
            "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}],
        },
        "id": {"type": "string"},
    },
)
FOXGLOVE_SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.FrameTransform": _obj(
        "foxglove.FrameTransform",
        {
            "timestamp": _TIME,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _VEC3,
            "rotation": _QUAT,
        },
    ),
    "foxglove.PoseInFrame": _obj(
        "foxglove.PoseInFrame", {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}
    ),
    "foxglove.LaserScan": _obj(
        "foxglove.LaserScan",
        {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": _POSE,
            "start_angle": _NUM,
            "end_angle": _NUM,
            "ranges": _arr(_NUM),
            "intensities": _arr(_NUM),
        },
    ),
    "foxglove.SceneUpdate": _obj(
        "foxglove.SceneUpdate", {"deletions": _arr(_DELETION), "entities": _arr(_ENTITY)}
    ),
}


def _time(t_s: float) -> dict[str, int]:
    sec = math.floor(t_s)
    return {"sec": sec, "nsec": min(round((t_s - sec) * 1e9), 999_999_999)}


def _yaw(theta: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2), "w": math.cos(theta / 2)}


def _pose(x: float, y: float, theta: float, z: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": _yaw(theta)}


def _rgba(r: float, g: float, b: float, a: float) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _entity(t_s: float, eid: str, **prims: list[dict[str, Any]]) -> dict[str, Any]:
    ent: dict[str, Any] = {
        "timestamp": _time(t_s),
        "frame_id": "world",
        "id": eid,
        # lifetime 0 = until replaced or deleted; each update starts with a delete-all
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": [],
        "cylinders": [],
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    }
    ent.update(prims)
    return ent


def _cylinder(
    h: float,
    k: float,
    A: float,
    B: float,
    omega: float,
    color: dict[str, float],
    height_m: float = 0.05,
) -> dict[str, Any]:
    # A flat cylinder scaled (2A, 2B) and yawed by Omega is exactly the ellipse.
    return {
        "pose": _pose(h, k, omega, height_m / 2),
        "size": {"x": 2 * A, "y": 2 * B, "z": height_m},
        "bottom_scale": 1.0,
        "top_scale": 1.0,
        "color": color,
    }


def _ellipse_line(
    h: float, k: float, A: float, B: float, omega: float, color: dict[str, float], n: int = 48
) -> dict[str, Any]:
    c, s = math.cos(omega), math.sin(omega)
    pts = []
    for i in range(n):
        a = 2 * math.pi * i / n
        ex, ey = A * math.cos(a), B * math.sin(a)
        pts.append({"x": h + c * ex - s * ey, "y": k + s * ex + c * ey, "z": 0.02})
    return {
        "type": 1,
        "pose": _pose(0, 0, 0),
        "thickness": 0.02,
        "scale_invariant": False,
        "points": pts,
        "color": color,
        "colors": [],
        "indices": [],
    }


def _scene(t_s: float, entities: list[dict[str, Any]]) -> dict[str, Any]:
    return {"deletions": [{"timestamp": _time(t_s), "type": 1, "id": ""}], "entities": entities}


_TRUE = _rgba(0.4, 0.4, 0.4, 0.8)
_EST = _rgba(0.1, 0.5, 0.9, 0.5)
_EI = _rgba(0.95, 0.6, 0.1, 1.0)
_TARGET = _rgba(0.1, 0.8, 0.2, 0.6)
_TRAIL = _rgba(0.9, 0.1, 0.1, 1.0)


class Viz:
    """Turns lcnav messages into Foxglove messages: ``derive(robot, msg, t_s) -> [(topic,
    schema, dict)]`` with t_s the receive time (s, wall clock, like the MCAP log time)."""

    def __init__(self, params: LoggerParams) -> None:
        self.p = params
        self.trails: dict[str, collections.deque[tuple[float, float]]] = {}
        self.last_trail_t: dict[str, float] = {}

    def derive(self, robot: str, m: msgs.Message, t_s: float) -> list[tuple[str, str, Any]]:
        derive = self._BY_TYPE.get(type(m))
        return derive(self, f"/viz/{robot}", robot, m, t_s) if derive is not None else []

    def _of_pose(self, base: str, robot: str, m: msgs.Pose,
                 t_s: float) -> list[tuple[str, str, Any]]:
        out: list[tuple[str, str, Any]] = [
            (f"{base}/tf", "foxglove.FrameTransform", {
                "timestamp": _time(t_s),
                "parent_frame_id": m.frame_id,
                "child_frame_id": "base_link",
                "translation": {"x": m.x_m, "y": m.y_m, "z": 0.0},
                "rotation": _yaw(m.theta_rad),
            }),
            (f"{base}/pose", "foxglove.PoseInFrame", {
                "timestamp": _time(t_s),
                "frame_id": m.frame_id,
                "pose": _pose(m.x_m, m.y_m, m.theta_rad),
            }),
        ]
        trail = self.trails.setdefault(robot, collections.deque(maxlen=self.p.trail_points))
        trail.append((m.x_m, m.y_m))
        if t_s - self.last_trail_t.get(robot, -math.inf) >= TRAIL_PERIOD_S and len(trail) > 1:
            self.last_trail_t[robot] = t_s
            line = {
                "type": 0,
                "pose": _pose(0, 0, 0),
                "thickness": 0.03,
                "scale_invariant": False,
                "points": [{"x": x, "y": y, "z": 0.01} for x, y in trail],
                "color": _TRAIL,
                "colors": [],
                "indices": [],
            }
            out.append((f"{base}/trail", "foxglove.SceneUpdate",
                        _scene(t_s, [_entity(t_s, "trail", lines=[line])])))
        return out

    def _of_scan(self, base: str, robot: str, m: msgs.Scan,
                 t_s: float) -> list[tuple[str, str, Any]]:
        n = len(m.ranges)
        return [(f"{base}/scan", "foxglove.LaserScan", {
            "timestamp": _time(t_s),
            "frame_id": "base_link",
            "pose": _pose(0, 0, 0),
            "start_angle": m.angle_min_rad,
            "end_angle": m.angle_min_rad + m.angle_increment_rad * max(n - 1, 0),
            # JSON has no inf: a value beyond range_max shows as no return.
            "ranges": [r if r is not None else m.range_max_m * 2 for r in m.ranges],
            "intensities": [],
        })]

    def _of_truth(self, base: str, robot: str, m: msgs.Truth,
                  t_s: float) -> list[tuple[str, str, Any]]:
        ents = []
        for o in m.obstacles:
            if o.vertices:
                pts = [{"x": x, "y": y, "z": 0.02} for x, y in o.vertices]
                prim = {"lines": [{
                    "type": 1,
                    "pose": _pose(0, 0, 0),
                    "thickness": 0.03,
                    "scale_invariant": False,
                    "points": pts,
                    "color": _TRUE,
                    "colors": [],
                    "indices": [],
                }]}
            else:
                prim = {"cylinders": [_cylinder(*o.ellipse, color=_TRUE)]}
            ents.append(_entity(t_s, f"truth/{o.id}", **prim))
        x, y, r = m.target
        ents.append(_entity(t_s, "target", cylinders=[_cylinder(x, y, r, r, 0.0, _TARGET)]))
        return [(f"{base}/truth", "foxglove.SceneUpdate", _scene(t_s, ents))]

    def _of_obstacles(self, base: str, robot: str, m: msgs.Obstacles,
                      t_s: float) -> list[tuple[str, str, Any]]:
        grow = self.p.robot_radius_m + self.p.margin_m
        est, ei = [], []
        for tr_ in m.tracks:
            h, k, A, B, om = tr_.ellipse
            est.append(_entity(t_s, f"{m.source}/{tr_.id}",
                               cylinders=[_cylinder(h, k, A, B, om, _EST)]))
            ei.append(_entity(t_s, f"ei/{tr_.id}",
                              lines=[_ellipse_line(h, k, A + grow, B + grow, om, _EI)]))
        return [(f"{base}/obstacles", "foxglove.SceneUpdate", _scene(t_s, est)),
                (f"{base}/influence", "foxglove.SceneUpdate", _scene(t_s, ei))]

    def _of_goal(self, base: str, robot: str, m: msgs.Goal,
                 t_s: float) -> list[tuple[str, str, Any]]:
        goal = _cylinder(m.x_m, m.y_m, m.radius_m, m.radius_m, 0.0, _TARGET)
        return [(f"{base}/goal", "foxglove.SceneUpdate",
                 _scene(t_s, [_entity(t_s, "goal", cylinders=[goal])]))]

    _BY_TYPE: ClassVar[dict[type, Callable[..., list[tuple[str, str, Any]]]]] = {
        msgs.Pose: _of_pose, msgs.Scan: _of_scan, msgs.Truth: _of_truth,
        msgs.Obstacles: _of_obstacles, msgs.Goal: _of_goal,
    }


# ---------------------------------------------------------------------------------------------
# The recorder.


class Recorder:
    """MCAP writing with its own thread: ``offer`` from any thread, ``close`` to finish."""

    def __init__(self, path: Path, params: LoggerParams, robot: str) -> None:
        self.path = path
        self.robot = robot
        self.viz = Viz(params) if params.viz else None
        self._fh: IO[bytes] = open(path, "xb")  # noqa: SIM115 - closed in close(); x: never overwrite
        self._writer = Writer(self._fh, chunk_size=CHUNK_SIZE, compression=CompressionType.LZ4)
        self._writer.start(profile="", library="lcnav-logger")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._queue: queue.Queue[tuple[str, bytes, int, int] | None] = queue.Queue(QUEUE_MAX)
        self.max_bytes = params.queue_max_bytes
        self._queued_bytes = 0  # payload bytes in the queue or being written
        self._qlock = threading.Lock()
        # (key expression, reason) -> [count, bytes, first ns, last ns], not yet written
        self._gaps: dict[tuple[str, str], list[int]] = {}
        self.gap_records = 0
        self.counters = tr._Counters()
        self._wlock = threading.Lock()
        self._stop = threading.Event()
        self.next_stats_seq = 0
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._flusher = threading.Thread(target=self._flush_loop, name="mcap-flush", daemon=True)
        self._thread.start()
        self._flusher.start()

    # Zenoh's thread: enqueue only.
    def on_sample(self, sample: zenoh.Sample) -> None:
        recv_ns = time.time_ns()
        key = str(sample.key_expr)
        if not self._admissible(key, len(sample.payload), recv_ns):
            return  # refused before it is copied out of Zenoh
        ts = sample.timestamp
        pub_ns = int(ts.get_time().timestamp() * 1e9) if ts is not None else recv_ns
        self._enqueue(key, sample.payload.to_bytes(), recv_ns, pub_ns)

    def _admissible(self, key: str, n_bytes: int, recv_ns: int) -> bool:
        """False (counted, gap record) for a sample over its topic's limit or the budget."""
        try:
            limit: int | None = topics.lookup(key).max_bytes
        except KeyError:
            limit = None  # the writer counts an unknown topic
        if limit is not None and n_bytes > limit:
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

    def _enqueue(self, key: str, payload: bytes, recv_ns: int, pub_ns: int) -> None:
        """Queue an admissible sample within the byte budget, or count it as lost."""
        n = len(payload)
        with self._qlock:
            full = self._queued_bytes + n > self.max_bytes
            if not full:
                try:
                    self._queue.put_nowait((key, payload, recv_ns, pub_ns))
                    self._queued_bytes += n
                except queue.Full:
                    full = True
        if full:
            self._lost(key, "queue full", n, recv_ns)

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
                                msgs.LogGap.json_schema())
            self._writer.add_message(cid, log_time=first_ns, publish_time=last_ns,
                                     data=rec.encode(), sequence=rec.seq)
            self.gap_records += 1

    def _channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                sid = self._writer.register_schema(
                    name=schema_name,
                    encoding="jsonschema",
                    data=json.dumps(schema, separators=(",", ":")).encode(),
                )
                self._schemas[schema_name] = sid
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
        return cid

    def _write(self, key: str, payload: bytes, recv_ns: int, pub_ns: int) -> None:
        name = _topic_name(key)
        try:
            ref = topics.parse(key)
        except KeyError:
            self._lost(key, "unknown topic", len(payload), recv_ns, "unknown topic")
            return
        try:
            m = ref.spec.decode(payload)
        except msgs.MessageTooLargeError:
            self._lost(key, "too large", len(payload), recv_ns)
            return
        except msgs.MessageError as exc:
            self._lost(key, "bad payload", len(payload), recv_ns,
                       f"{name}: bad {exc.field or 'payload'}")
            return
        with self.counters.lock:
            self.counters.received[name] += 1
            self.counters.add_latency(f"{name}->logger", max(recv_ns - pub_ns, 0) / 1e6)
        cls = ref.spec.type
        with self._wlock:
            cid = self._channel(key, cls.SCHEMA, cls.json_schema())
            self._writer.add_message(
                cid,
                log_time=recv_ns,
                data=payload,
                publish_time=pub_ns,
                sequence=m.seq & 0xFFFFFFFF,
            )
            if self.viz is not None:
                for topic, schema_name, body in self.viz.derive(ref.robot, m, recv_ns / 1e9):
                    vid = self._channel(topic, schema_name, FOXGLOVE_SCHEMAS[schema_name])
                    self._writer.add_message(
                        vid,
                        log_time=recv_ns,
                        publish_time=pub_ns,
                        data=json.dumps(body, separators=(",", ":"), allow_nan=False).encode(),
                    )

    def write_stats(self) -> msgs.ServiceStats:
        """Record the logger's counters on ``lcnav/<robot>/stats/logger`` directly (at close,
        when the bus is gone; while running they are published and recorded like any topic)."""
        now_ns = time.time_ns()
        st = self.counters.snapshot(SERVICE, now_ns / 1e9, self.next_stats_seq)
        key = topics.stats_key(self.robot, SERVICE)
        with self._wlock:
            cid = self._channel(key, msgs.ServiceStats.SCHEMA, msgs.ServiceStats.json_schema())
            self._writer.add_message(
                cid, log_time=now_ns, publish_time=now_ns, data=st.encode(), sequence=st.seq
            )
        return st

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                self._write(*item)
            except Exception as exc:  # a bug in one message must not stop the recording
                self._lost(item[0], "write error", len(item[1]), item[2], "logger write error")
                print(
                    f"lcnav-logger: cannot write a message of {item[0]}: {exc!r}", file=sys.stderr
                )
            finally:
                with self._qlock:  # its memory is free once written
                    self._queued_bytes -= len(item[1])

    def _flush_loop(self) -> None:
        while not self._stop.wait(FLUSH_PERIOD_S):
            with self._wlock:
                self._write_gaps()
                self._writer.flush()

    def queued_bytes(self) -> int:
        """Payload bytes queued or being written now (at most ``max_bytes``)."""
        with self._qlock:
            return self._queued_bytes

    def pending(self) -> int:
        return self._queue.qsize()

    def close(self) -> msgs.ServiceStats:
        """Write what is queued, the final stats and the MCAP summary; close the file."""
        self._queue.put(None)
        self._thread.join()
        self._stop.set()
        self._flusher.join()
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lcnav-logger", description=__doc__.splitlines()[0])
    tr.add_common_args(p)
    p.add_argument(
        "--out",
        type=Path,
        default=Path("lcnav.mcap"),
        help="MCAP file; if it exists, the next free name.N.mcap is used",
    )
    p.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="stop after this many seconds (default: until SIGINT/SIGTERM)",
    )
    p.add_argument("--no-viz", action="store_true", help="do not write the /viz Foxglove topics")
    return p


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


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        params = load_params(args.config)
        if args.no_viz:
            params = dataclasses.replace(params, viz=False)
        cfg = tr.config_from_args(args)
    except (LcnavInputError, tr.TransportError, ValueError) as exc:
        print(f"lcnav-logger: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    set_on_signal(stop)  # SIGINT, SIGTERM
    watch_launcher(stop)  # under lcnav up: stop, and exit, once the launcher is gone
    path = segment_path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    record(cfg, args.robot, path, params, args.duration_s, stop)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
