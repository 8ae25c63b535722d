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

The transform, pose and laser scan follow every message. A SceneUpdate replaces the whole
scene (a delete-all first, entities of lifetime 0), so Foxglove shows the last one until the
next: the truth, obstacles, influence and goal scenes are written when what they draw changes
(an obstacles message whose tracks only got a new covariance draws nothing new) and again every
``SCENE_REFRESH_S`` (1 s) while it does not; their entities are encoded once per content and
reused. This is what makes /viz cheap: in a lockstep run it adds three small messages per tick.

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

import argparse
import collections
import dataclasses
import functools
import io
import itertools
import json
import math
import struct
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any, ClassVar

import msgspec
import yaml
import zenoh
from mcap.opcode import Opcode
from mcap.records import MessageIndex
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


_ENC = msgspec.json.Encoder()
_NS = 1_000_000_000
TRAIL_PERIOD_NS = int(TRAIL_PERIOD_S * _NS)
SCENE_REFRESH_S = 1.0
"""An unchanged scene (truth, obstacles, influence, goal) is written again after this long (s
of receive time), so a reader that starts mid-file or a recovered piece shows it soon."""
ENTITY_CACHE_MAX = 8192
"""Encoded scene entities kept for reuse (moving obstacles make new ones each tick)."""


def _time(t_ns: int) -> dict[str, int]:
    sec, nsec = divmod(t_ns, _NS)
    return {"sec": sec, "nsec": nsec}


def _yaw(theta: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2), "w": math.cos(theta / 2)}


def _pose(x: float, y: float, theta: float, z: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": _yaw(theta)}


def _rgba(r: float, g: float, b: float, a: float) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


_ORIGIN = _pose(0, 0, 0)


def _numbers(data: bytes) -> bytes:
    """``data`` if it holds no ``null``: msgspec writes a non-finite float as null, which the
    Foxglove schemas (numbers only) refuse, so such a message is a write error instead."""
    if b"null" in data:
        raise ValueError("a derived Foxglove value is not finite (JSON has no inf or NaN)")
    return data


def _entity_rest(eid: str, cylinders: Sequence[dict[str, Any]] = (),
                 lines: Sequence[dict[str, Any]] = ()) -> bytes:
    """A SceneEntity's JSON after its timestamp (``,"frame_id":...}``). It holds everything
    but the time, so an entity that does not change is encoded once (``Viz`` caches it) and
    only its timestamp is written in front of it at each emission."""
    ent: dict[str, Any] = {
        "frame_id": "world",
        "id": eid,
        # lifetime 0 = until replaced or deleted; each update starts with a delete-all
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": [],
        "cylinders": cylinders,
        "lines": lines,
        "triangles": [],
        "texts": [],
        "models": [],
    }
    return b"," + _numbers(_ENC.encode(ent))[1:]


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
    return _line(1, 0.02, pts, color)


def _line(kind: int, thickness_m: float, points: list[dict[str, float]],
          color: dict[str, float]) -> dict[str, Any]:
    return {
        "type": kind,  # 0 LINE_STRIP, 1 LINE_LOOP
        "pose": _ORIGIN,
        "thickness": thickness_m,
        "scale_invariant": False,
        "points": points,
        "color": color,
        "colors": [],
        "indices": [],
    }


def _scene(t_ns: int, rests: Sequence[bytes]) -> bytes:
    """A SceneUpdate (delete-all, then the entities) from entities' ``_entity_rest``."""
    ts = _ENC.encode(_time(t_ns))
    head = b'{"timestamp":' + ts
    return b"".join((b'{"deletions":[{"timestamp":', ts, b',"type":1,"id":""}],"entities":[',
                     b",".join([head + r for r in rests]), b"]}"))


_TRUE = _rgba(0.4, 0.4, 0.4, 0.8)
_EST = _rgba(0.1, 0.5, 0.9, 0.5)
_EI = _rgba(0.95, 0.6, 0.1, 1.0)
_TARGET = _rgba(0.1, 0.8, 0.2, 0.6)
_TRAIL = _rgba(0.9, 0.1, 0.1, 1.0)


def _truth_rest(o: msgs.TruthObstacle) -> bytes:
    if o.vertices:
        pts = [{"x": x, "y": y, "z": 0.02} for x, y in o.vertices]
        return _entity_rest(f"truth/{o.id}", lines=[_line(1, 0.03, pts, _TRUE)])
    return _entity_rest(f"truth/{o.id}", cylinders=[_cylinder(*o.ellipse, color=_TRUE)])


def _target_rest(x: float, y: float, r: float) -> bytes:
    return _entity_rest("target", cylinders=[_cylinder(x, y, r, r, 0.0, _TARGET)])


def _estimate_rest(source: str, tid: int, ellipse: tuple[float, ...]) -> bytes:
    return _entity_rest(f"{source}/{tid}", cylinders=[_cylinder(*ellipse, color=_EST)])


def _influence_rest(tid: int, ellipse: tuple[float, ...], grow_m: float) -> bytes:
    h, k, A, B, om = ellipse
    return _entity_rest(f"ei/{tid}",
                        lines=[_ellipse_line(h, k, A + grow_m, B + grow_m, om, _EI)])


class _Ranges(msgspec.Struct):
    ranges: msgspec.Raw  # the JSON text of a Scan's ranges; the other members are skipped


_RANGES = msgspec.json.Decoder(_Ranges)
_SCAN_JSON = (b'{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"base_link","pose":'
              + _ENC.encode(_ORIGIN)
              + b',"start_angle":%s,"end_angle":%s,"ranges":%s,"intensities":[]}')

_TF = "foxglove.FrameTransform"
_PIF = "foxglove.PoseInFrame"
_LS = "foxglove.LaserScan"
_SU = "foxglove.SceneUpdate"

Derived = list[tuple[str, str, bytes]]
"""(topic, Foxglove schema name, JSON payload) of the messages derived from one message."""


class _RobotViz:
    """One robot's topics and what was last written on them."""

    def __init__(self, robot: str, trail_points: int) -> None:
        base = f"/viz/{robot}"
        self.tf, self.pose, self.scan = f"{base}/tf", f"{base}/pose", f"{base}/scan"
        self.truth, self.goal, self.trail = f"{base}/truth", f"{base}/goal", f"{base}/trail"
        self.obstacles, self.influence = f"{base}/obstacles", f"{base}/influence"
        self.trail_xy: collections.deque[tuple[float, float]] = collections.deque(
            maxlen=trail_points)
        self.last_trail_ns: int | None = None
        # scene name -> (what it showed, when it was written, ns)
        self.scenes: dict[str, tuple[Any, int]] = {}


class Viz:
    """Turns lcnav messages into Foxglove messages: ``derive(robot, msg, t_ns) -> [(topic,
    schema, JSON bytes)]`` with t_ns the receive time (ns, wall clock, like the MCAP log time).

    Per message: the transform, the pose and the laser scan (cheap: one small encode each).
    Scenes (truth, obstacles with their ellipses of influence, goal) are written when what they
    show changes, and again every ``SCENE_REFRESH_S`` while it does not: each SceneUpdate
    replaces the whole scene (delete-all, lifetime 0), so Foxglove shows the last one until the
    next, and one per tick of an unchanged world would only repeat it. Each entity is encoded
    once per content and reused (only its timestamp is new); the trail at most every
    ``TRAIL_PERIOD_S``."""

    def __init__(self, params: LoggerParams) -> None:
        self.p = params
        self.grow_m = params.robot_radius_m + params.margin_m
        self._robots: dict[str, _RobotViz] = {}
        self._rests: dict[Any, bytes] = {}

    def derive(self, robot: str, m: msgs.Message, t_ns: int, payload: bytes) -> Derived:
        """What Foxglove is shown of ``m``, received at ``t_ns`` as ``payload`` (its JSON)."""
        derive = self._BY_TYPE.get(type(m))
        if derive is None:
            return []
        rv = self._robots.get(robot)
        if rv is None:
            rv = self._robots[robot] = _RobotViz(robot, self.p.trail_points)
        return derive(self, rv, m, t_ns, payload)

    def _changed(self, rv: _RobotViz, scene: str, shown: Any, t_ns: int) -> bool:
        """True (and noted) when ``scene`` must be written: first, changed, or due again."""
        last = rv.scenes.get(scene)
        if last is not None and last[0] == shown and t_ns - last[1] < SCENE_REFRESH_S * _NS:
            return False
        rv.scenes[scene] = (shown, t_ns)
        return True

    def _rest(self, key: Any, make: Callable[..., bytes], *args: Any) -> bytes:
        """``make(*args)``, an entity's ``_entity_rest``, encoded once per ``key``."""
        rest = self._rests.get(key)
        if rest is None:
            if len(self._rests) >= ENTITY_CACHE_MAX:
                self._rests.clear()
            rest = self._rests[key] = make(*args)
        return rest

    def _of_pose(self, rv: _RobotViz, m: msgs.Pose, t_ns: int, _: bytes) -> Derived:
        ts = _time(t_ns)
        pose = _pose(m.x_m, m.y_m, m.theta_rad)
        out = [
            (rv.tf, _TF, _ENC.encode({
                "timestamp": ts,
                "parent_frame_id": m.frame_id,
                "child_frame_id": "base_link",
                "translation": {"x": m.x_m, "y": m.y_m, "z": 0.0},
                "rotation": pose["orientation"],
            })),
            (rv.pose, _PIF, _ENC.encode({"timestamp": ts, "frame_id": m.frame_id, "pose": pose})),
        ]
        trail = rv.trail_xy
        trail.append((m.x_m, m.y_m))
        last = rv.last_trail_ns
        if (last is None or t_ns - last >= TRAIL_PERIOD_NS) and len(trail) > 1:
            rv.last_trail_ns = t_ns
            line = _line(0, 0.03, [{"x": x, "y": y, "z": 0.01} for x, y in trail], _TRAIL)
            out.append((rv.trail, _SU, _scene(t_ns, [_entity_rest("trail", lines=[line])])))
        return out

    def _of_scan(self, rv: _RobotViz, m: msgs.Scan, t_ns: int, payload: bytes) -> Derived:
        n = len(m.ranges)
        end = m.angle_min_rad + m.angle_increment_rad * max(n - 1, 0)
        # The ranges as the payload spells them (validated numbers and nulls): formatting
        # the floats again would cost more than all the rest.
        ranges = bytes(_RANGES.decode(payload).ranges)
        if b"null" in ranges:
            # JSON has no inf: a value beyond range_max shows as no return.
            beyond = min(m.range_max_m * 2, sys.float_info.max)
            ranges = ranges.replace(b"null", _ENC.encode(beyond))
        if not math.isfinite(end):
            raise ValueError("the scan's last beam angle is not finite")
        sec, nsec = divmod(t_ns, _NS)
        # the members of foxglove.LaserScan in its order (a template: half a dict's encode)
        return [(rv.scan, _LS, _SCAN_JSON % (
            sec, nsec, _ENC.encode(m.angle_min_rad), _ENC.encode(end), ranges))]

    def _of_truth(self, rv: _RobotViz, m: msgs.Truth, t_ns: int, _: bytes) -> Derived:
        if not self._changed(rv, "truth", (m.obstacles, m.target), t_ns):
            return []
        rests = [self._rest(o, _truth_rest, o) for o in m.obstacles]
        rests.append(self._rest(("target", m.target), _target_rest, *m.target))
        return [(rv.truth, _SU, _scene(t_ns, rests))]

    def _of_obstacles(self, rv: _RobotViz, m: msgs.Obstacles, t_ns: int, _: bytes) -> Derived:
        shown = (m.source, tuple([(t.id, t.ellipse) for t in m.tracks]))
        if not self._changed(rv, "obstacles", shown, t_ns):
            return []
        grow = self.grow_m
        est, ei = [], []
        for tid, ellipse in shown[1]:
            est.append(self._rest((m.source, tid, ellipse), _estimate_rest, m.source, tid,
                                  ellipse))
            ei.append(self._rest(("ei", tid, ellipse), _influence_rest, tid, ellipse, grow))
        return [(rv.obstacles, _SU, _scene(t_ns, est)), (rv.influence, _SU, _scene(t_ns, ei))]

    def _of_goal(self, rv: _RobotViz, m: msgs.Goal, t_ns: int, _: bytes) -> Derived:
        if not self._changed(rv, "goal", (m.x_m, m.y_m, m.radius_m), t_ns):
            return []
        goal = _cylinder(m.x_m, m.y_m, m.radius_m, m.radius_m, 0.0, _TARGET)
        return [(rv.goal, _SU, _scene(t_ns, [_entity_rest("goal", cylinders=[goal])]))]

    _BY_TYPE: ClassVar[dict[type, Callable[..., Derived]]] = {
        msgs.Pose: _of_pose, msgs.Scan: _of_scan, msgs.Truth: _of_truth,
        msgs.Obstacles: _of_obstacles, msgs.Goal: _of_goal,
    }


# ---------------------------------------------------------------------------------------------
# The recorder.


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
"""An MCAP Message record up to its data: opcode, record length, channel id, sequence, log
time, publish time (the layout of mcap.records.Message.write)."""


class _MessageIndex(MessageIndex):
    """mcap's MessageIndex written in one pack instead of two calls per message."""

    def write(self, stream: Any) -> None:
        recs = self.records
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write(struct.pack(f"<HI{2 * len(recs)}Q", self.channel_id, 16 * len(recs),
                                 *itertools.chain.from_iterable(recs)))
        stream.finish_record()


class _Writer(Writer):
    """mcap's Writer with ``add_message`` in one function: the record packed in one go into the
    open chunk, the same indexes and statistics kept (the stock method builds a Message object
    and writes it field by field: 3x the time). Bytes identical to the stock method's (tested);
    when this mcap version's internals are not the ones it knows, the stock method is used."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._fast = False
        chunk = getattr(self, "_Writer__chunk_builder", None)
        stats = getattr(self, "_Writer__statistics", None)
        if (chunk is not None and stats is not None
                and hasattr(chunk, "message_indices") and hasattr(chunk, "num_messages")
                and isinstance(getattr(chunk.record_writer, "_buffer", None), io.BytesIO)
                and hasattr(stats, "channel_message_counts")
                and hasattr(self, "_Writer__finalize_chunk")):
            self._chunk, self._stats, self._fast = chunk, stats, True
            self._chunk_size: int = self._Writer__chunk_size  # type: ignore[attr-defined]
            self._finalize: Callable[[], None] = self._Writer__finalize_chunk  # type: ignore[attr-defined]

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        if not self._fast:
            super().add_message(channel_id, log_time, data, publish_time, sequence)
            return
        st, cb = self._stats, self._chunk
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        buf = cb.record_writer._buffer
        index = cb.message_indices.get(channel_id)
        if index is None:
            index = cb.message_indices[channel_id] = _MessageIndex(channel_id=channel_id,
                                                                   records=[])
        index.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence,
                                     log_time, publish_time))
        buf.write(data)
        if buf.tell() > self._chunk_size:
            self._finalize()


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
        self._writer = _Writer(self._fh, chunk_size=CHUNK_SIZE, compression=CompressionType.LZ4)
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
