"""The Foxglove view of a run: what the logger derives on ``/viz/<robot>/...`` from the
messages it records (services/record/recorder.py writes them).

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
"""

from __future__ import annotations

import collections
import math
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

import msgspec

from services.bus import messages as msgs

if TYPE_CHECKING:
    from services.record.recorder import LoggerParams

TRAIL_PERIOD_S = 0.5
"""The trail scene gains a point at most this often (s)."""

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
