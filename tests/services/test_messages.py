"""Messages: exact round trips (hypothesis), malformed payloads name the field, JSON Schema.

Oracles: decode(encode(m)) == m for generated m; a hand-written minimal JSON Schema checker
(a second implementation) accepts every encoded payload and rejects the malformed ones.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

import msgspec.inspect as mi
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.bus import messages as m
from services.bus.messages import MESSAGE_TYPES, MessageError

# ---------------------------------------------------------------------------------------------
# Strategies, built from the Structs' msgspec type info so that a new field is covered
# automatically.


def _strategy(t: Any) -> st.SearchStrategy[Any]:
    if isinstance(t, mi.FloatType):
        return st.floats(
            min_value=t.gt if t.gt is not None else t.ge,
            exclude_min=t.gt is not None,
            max_value=t.le,
            allow_nan=False,
            allow_infinity=False,
            allow_subnormal=True,
        )
    if isinstance(t, mi.IntType):
        return st.integers(min_value=t.ge)
    if isinstance(t, mi.BoolType):
        return st.booleans()
    if isinstance(t, mi.StrType):
        return st.from_regex(t.pattern, fullmatch=True) if t.pattern else st.text()
    if isinstance(t, mi.LiteralType):
        return st.sampled_from(t.values)
    if isinstance(t, mi.NoneType):
        return st.none()
    if isinstance(t, mi.UnionType):
        return st.one_of(*(_strategy(u) for u in t.types))
    if isinstance(t, mi.VarTupleType):
        return st.lists(_strategy(t.item_type), max_size=6).map(tuple)
    if isinstance(t, mi.TupleType):
        return st.tuples(*(_strategy(u) for u in t.item_types))
    if isinstance(t, mi.DictType):
        return st.dictionaries(st.text(max_size=8), _strategy(t.value_type), max_size=4)
    if isinstance(t, mi.StructType):
        fields = {f.name: _strategy(f.type) for f in t.fields}
        if "ellipse" in fields:  # A >= B > 0, bounded so that the axes stay apart from 0
            pos = st.floats(min_value=1e-3, max_value=1e3)
            fields["ellipse"] = st.tuples(
                st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), pos, pos, st.floats(-4.0, 4.0)
            ).map(lambda e: (e[0], e[1], max(e[2], e[3]), min(e[2], e[3]), e[4]))
        return st.fixed_dictionaries(fields).map(lambda kw: t.cls(**kw))
    raise AssertionError(f"no strategy for {t!r}")


ALL = list(MESSAGE_TYPES.values())


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.SCHEMA)
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_round_trip_is_exact(cls: type[m.Message], data: st.DataObject) -> None:
    msg = data.draw(_strategy(mi.type_info(cls)))
    blob = msg.encode()
    back = cls.decode(blob)
    assert back == msg
    # Exact float round trip, not merely ==: the bit patterns (and signs of zero) survive.
    assert repr(back) == repr(msg)
    assert back.encode() == blob
    assert m.decode_any(blob) == msg
    assert json.loads(blob)["_schema"] == f"{cls.SCHEMA}/{cls.VERSION}"
    assert list(json.loads(blob)) == ["_schema", *cls.__struct_fields__]  # the wire order
    assert _validate(cls.json_schema(), json.loads(blob)) == []


def test_specific_floats_round_trip_bit_exact() -> None:
    values = [0.1, 1 / 3, -0.0, 5e-324, 1.7976931348623157e308, 2.0**-1074 * 3, math.pi]
    for v in values:
        p = m.Pose(stamp_s=v, seq=0, tick=0, x_m=v, y_m=-v, theta_rad=0.0, v_m_s=0, w_rad_s=0)
        q = m.Pose.decode(p.encode())
        assert math.copysign(1, q.x_m) == math.copysign(1, v) and q.x_m.hex() == v.hex()


# ---------------------------------------------------------------------------------------------
# Malformed payloads: each kind raises MessageError naming schema and field.


def _track() -> dict[str, Any]:
    return {
        "id": 3,
        "ellipse": [1.0, 2.0, 0.5, 0.25, 0.1],
        "covariance": [[0.0] * 5 for _ in range(5)],
        "n_points": 12,
        "last_seen_s": 1.5,
        "vx_m_s": 0.0,
        "vy_m_s": 0.0,
    }


def _obstacles(**over: Any) -> dict[str, Any]:
    base = {
        "_schema": "lcnav.Obstacles/1",
        "stamp_s": 1.0,
        "seq": 4,
        "tick": 20,
        "source": "estimated",
        "tracks": [_track()],
    }
    base.update(over)
    return base


def _with_track(**over: Any) -> dict[str, Any]:
    t = _track()
    t.update(over)
    return _obstacles(tracks=[_track(), t])


def _blob(obj: Any) -> bytes:
    return json.dumps(obj).encode()


MALFORMED: list[tuple[str, bytes, str, str]] = [
    ("not json", b"{not json", "", "not valid JSON"),
    ("not utf-8", b'{"source": "\xff"}', "", "not UTF-8"),
    ("not an object", b"[1, 2]", "", "expected a JSON object"),
    ("NaN token", b'{"_schema":"lcnav.Obstacles/1","stamp_s":NaN}', "", "NaN"),
    ("Infinity token", b'{"_schema":"lcnav.Obstacles/1","stamp_s":Infinity}', "", "Infinity"),
    ("-Infinity token", b'{"_schema":"lcnav.Obstacles/1","stamp_s":-Infinity}', "", "Infinity"),
    ("wrong topic", _blob({**_obstacles(), "_schema": "lcnav.Pose/1"}), "_schema", "wrong topic"),
    ("bad tag", _blob({**_obstacles(), "_schema": "Obstacles"}), "_schema", "Name/version"),
    ("missing", _blob({k: v for k, v in _obstacles().items() if k != "tick"}), "tick", "missing"),
    ("unknown", _blob(_obstacles(colour="red")), "colour", "unknown field"),
    ("string for int", _blob(_obstacles(seq="4")), "seq", "expected an integer"),
    ("float for int", _blob(_obstacles(tick=2.5)), "tick", "expected an integer"),
    ("bool for number", _blob(_obstacles(stamp_s=True)), "stamp_s", "expected a number"),
    (
        "huge number",
        _blob(_obstacles()).replace(b'"stamp_s": 1.0', b'"stamp_s": 1e999'),
        "stamp_s",
        "finite",
    ),
    ("enum", _blob(_obstacles(source="guessed")), "source", "not one of"),
    ("list expected", _blob(_obstacles(tracks={})), "tracks", "expected a list"),
    ("nested missing", _blob(_obstacles(tracks=[{"id": 1}])), "tracks[0].ellipse", "missing"),
    ("ellipse length", _blob(_with_track(ellipse=[1, 2, 3, 1])), "tracks[1].ellipse", "5 values"),
    ("ellipse A<B", _blob(_with_track(ellipse=[0, 0, 1, 2, 0])), "tracks[1].ellipse", "A >= B"),
    ("ellipse B=0", _blob(_with_track(ellipse=[0, 0, 1, 0, 0])), "tracks[1].ellipse[3]", "> 0"),
    (
        "ellipse string",
        _blob(_with_track(ellipse=[0, "0", 1, 1, 0])),
        "tracks[1].ellipse[1]",
        "expected a number",
    ),
    (
        "covariance 4x5",
        _blob(_with_track(covariance=[[0.0] * 5] * 4)),
        "tracks[1].covariance",
        "5 values",
    ),
    (
        "covariance 5x4",
        _blob(_with_track(covariance=[[0.0] * 5] * 4 + [[0.0] * 4])),
        "tracks[1].covariance[4]",
        "5 values",
    ),
    ("negative id", _blob(_with_track(id=-2)), "tracks[1].id", ">= 0"),
]


@pytest.mark.parametrize(
    ("case", "blob", "field", "words"), MALFORMED, ids=[c[0] for c in MALFORMED]
)
def test_malformed_payload_names_field(case: str, blob: bytes, field: str, words: str) -> None:
    with pytest.raises(MessageError) as info:
        m.Obstacles.decode(blob)
    err = info.value
    assert err.schema == "lcnav.Obstacles"
    assert err.field == field
    assert words in str(err)
    assert str(err).startswith("lcnav.Obstacles")


def test_valid_reference_payload_decodes() -> None:
    # The base of MALFORMED is valid: otherwise the cases above would prove nothing.
    msg = m.Obstacles.decode(_blob(_obstacles()))
    assert msg.tracks[0].ellipse == (1.0, 2.0, 0.5, 0.25, 0.1)
    assert _validate(m.Obstacles.json_schema(), _obstacles()) == []


@pytest.mark.parametrize(
    ("cls", "kwargs", "field"),
    [
        (m.Goal, {"x_m": 0.0, "y_m": 0.0, "radius_m": 0.0}, "radius_m"),
        (
            m.Scan,
            {
                "tick": 0,
                "pose": (0, 0, 0),
                "angle_min_rad": 0.0,
                "angle_increment_rad": 0.1,
                "range_max_m": 4.0,
                "ranges": [1.0, -0.5],
            },
            "ranges[1]",
        ),
        (
            m.Scan,
            {
                "tick": 0,
                "pose": (0, 0),
                "angle_min_rad": 0.0,
                "angle_increment_rad": 0.1,
                "range_max_m": 4.0,
                "ranges": [],
            },
            "pose",
        ),
        (m.Clock, {"tick": 0, "t_s": 0.0, "dt_s": 0.05, "mode": "fast"}, "mode"),
        (m.Clock, {"tick": 0, "t_s": float("nan"), "dt_s": 0.05, "mode": "lockstep"}, "t_s"),
        (
            m.Pose,
            {
                "tick": 0,
                "x_m": float("inf"),
                "y_m": 0.0,
                "theta_rad": 0.0,
                "v_m_s": 0.0,
                "w_rad_s": 0.0,
            },
            "x_m",
        ),
        (m.CmdVel, {"tick": -2, "v_m_s": 0.0, "w_rad_s": 0.0}, "tick"),
        (m.WorldEvent, {"tick": 0, "kind": "Bad Kind"}, "kind"),
        (
            m.VehicleStatus,
            {
                "autopilot": "inav",
                "mode": "HOLD",
                "armed": False,
                "ekf_ready": False,
                "link_alive": True,
                "valid": False,
            },
            "autopilot",
        ),
        (
            m.VehicleStatus,
            {
                "autopilot": "px4",
                "mode": "HOLD",
                "armed": 1,
                "ekf_ready": False,
                "link_alive": True,
                "valid": False,
            },
            "armed",
        ),
        (
            m.ServiceStats,
            {"service": "nav", "latency_ms": {"a": [1.0, 2.0, 3.0]}},
            "latency_ms[...]",
        ),
        (m.ServiceStats, {"service": "nav", "dropped": {"pose": -1}}, "dropped[...]"),
        (
            m.Truth,
            {
                "tick": 0,
                "obstacles": [
                    {
                        "id": 1,
                        "kind": "blob",
                        "ellipse": [0, 0, 1, 1, 0],
                        "vertices": [],
                        "vx_m_s": 0.0,
                        "vy_m_s": 0.0,
                    }
                ],
                "target": [0, 0, 1],
            },
            "obstacles[0].kind",
        ),
        (m.Truth, {"tick": 0, "obstacles": [], "target": [0, 0, -1]}, "target[2]"),
    ],
)
def test_construction_validates(cls: type[m.Message], kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(MessageError) as info:
        cls(stamp_s=0.0, seq=0, **kwargs)
    assert info.value.field == field
    assert info.value.schema == cls.SCHEMA
    # The same values arriving as JSON are refused with the same field (NaN/inf cannot be
    # written as JSON, so those cases are covered by the token tests above).
    finite = all(not isinstance(v, float) or math.isfinite(v) for v in kwargs.values())
    if finite:
        obj = {"_schema": cls.schema_tag(), "stamp_s": 0.0, "seq": 0}
        obj.update(kwargs)  # the other fields have defaults
        with pytest.raises(MessageError) as info2:
            cls.decode(json.dumps(obj).encode())
        assert info2.value.field == field


def test_newer_version_extra_fields_ignored_but_same_version_refused() -> None:
    g = m.Goal(stamp_s=1.0, seq=2, x_m=1.0, y_m=2.0, radius_m=0.2)
    obj = json.loads(g.encode())
    obj["colour"] = "red"
    with pytest.raises(MessageError, match="unknown field"):
        m.Goal.decode(_blob(obj))
    obj["_schema"] = "lcnav.Goal/2"
    assert m.Goal.decode(_blob(obj)) == g


def test_numpy_inputs_are_normalised() -> None:
    s = m.Scan(
        stamp_s=np.float64(0.5),
        seq=np.int64(3),
        tick=np.int32(1),
        pose=np.array([1.0, 2.0, 0.5]),
        angle_min_rad=-np.pi,
        angle_increment_rad=2 * np.pi / 4,
        range_max_m=4.0,
        ranges=[np.float32(1.5), None, 2.0, 4.0],
    )
    assert type(s.seq) is int and type(s.ranges[0]) is float and s.ranges[1] is None
    assert m.Scan.decode(s.encode()) == s


def test_json_schema_rejects_what_decode_rejects() -> None:
    schema = m.Obstacles.json_schema()
    assert _validate(schema, _obstacles(source="guessed"))
    assert _validate(schema, _obstacles(tick="x"))
    assert _validate(schema, {k: v for k, v in _obstacles().items() if k != "tick"})
    assert _validate(schema, _with_track(covariance=[[0.0] * 5] * 4))
    assert _validate(schema, _obstacles(colour="red"))
    assert _validate(schema, _obstacles(_schema="lcnav.Pose/1"))


# ---------------------------------------------------------------------------------------------
# A minimal JSON Schema checker for the subset json_schema() emits (a second implementation).


def _validate(schema: dict[str, Any] | bool, value: Any, path: str = "$") -> list[str]:
    if isinstance(schema, bool):  # true: anything; false: nothing (tuples' "items": false)
        return [] if schema else [f"{path}: not allowed"]
    errs: list[str] = []
    if "anyOf" in schema:
        if all(_validate(s, value, path) for s in schema["anyOf"]):
            errs.append(f"{path}: matches no alternative")
        return errs
    t = schema.get("type")
    checks = {
        "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
        "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
        "string": lambda v: isinstance(v, str),
        "boolean": lambda v: isinstance(v, bool),
        "null": lambda v: v is None,
        "array": lambda v: isinstance(v, list),
        "object": lambda v: isinstance(v, dict),
    }
    if t is not None and not checks[t](value):
        return [f"{path}: not {t}"]
    if "const" in schema and value != schema["const"]:
        errs.append(f"{path}: not {schema['const']!r}")
    if "enum" in schema and value not in schema["enum"]:
        errs.append(f"{path}: not in enum")
    if "minimum" in schema and value < schema["minimum"]:
        errs.append(f"{path}: below minimum")
    if "exclusiveMinimum" in schema and not value > schema["exclusiveMinimum"]:
        errs.append(f"{path}: not above exclusiveMinimum")
    if "maximum" in schema and value > schema["maximum"]:
        errs.append(f"{path}: above maximum")
    if "pattern" in schema and not re.search(schema["pattern"], value):
        errs.append(f"{path}: does not match {schema['pattern']}")
    if t == "array":
        if len(value) < schema.get("minItems", 0) or len(value) > schema.get("maxItems", 1e18):
            errs.append(f"{path}: wrong length")
        for i, v in enumerate(value):
            if "prefixItems" in schema and i < len(schema["prefixItems"]):
                errs += _validate(schema["prefixItems"][i], v, f"{path}[{i}]")
            elif "items" in schema:
                errs += _validate(schema["items"], v, f"{path}[{i}]")
    if t == "object":
        props = schema.get("properties", {})
        for r in schema.get("required", []):
            if r not in value:
                errs.append(f"{path}.{r}: missing")
        for k, v in value.items():
            if k in props:
                errs += _validate(props[k], v, f"{path}.{k}")
            elif schema.get("additionalProperties") is False:
                errs.append(f"{path}.{k}: not allowed")
            elif isinstance(schema.get("additionalProperties"), dict):
                errs += _validate(schema["additionalProperties"], v, f"{path}.{k}")
    return errs
