"""Every payload exchanged between lcnav processes (ARCHITECTURE.md, "Message payloads").

Each message is a frozen dataclass with:

- ``SCHEMA`` (e.g. ``"lcnav.Pose"``) and ``VERSION`` class constants;
- ``stamp_s: float`` (sim time in lockstep, wall time in real time, seconds) and ``seq: int``
  (per-publisher sequence number, assigned by ``transport.Publisher.publish``);
- ``encode() -> bytes``: compact UTF-8 JSON with a ``"_schema": "lcnav.Pose/1"`` member so a
  payload that arrives on the wrong topic is recognised; floats are written with ``repr`` and
  therefore round-trip exactly;
- ``decode(data) -> Self``: parses and validates everything, raising :class:`MessageError`
  that names the schema, the field and what was wrong. NaN and Infinity tokens are rejected;
- ``json_schema()``: the JSON Schema the logger stores in MCAP (encoding ``jsonschema``).

Validation is generic: a message's annotations are compiled once into a tree of small
``_Spec`` objects (number, integer, string, enum, list, tuple, mapping, nested message); the
same tree checks values at construction, decodes JSON, encodes and emits the JSON Schema.
Extra constraints ride on ``typing.Annotated`` metadata (``Ge``, ``Gt``, ``Pattern``, ``Check``).
Construction validates too, so a message object that exists is valid; lists passed in are
stored as tuples (the dataclasses are frozen and hashable in spirit) and numpy scalars are
turned into Python numbers.

Version policy: fields are added, never reused. A payload with the same ``VERSION`` must have
exactly the known fields; a payload from a newer version may carry extra fields, which are
ignored; an older version is decoded only if every field this build requires is present.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import numpy as np

__all__ = [
    "MESSAGE_TYPES",
    "Clock",
    "CmdVel",
    "Goal",
    "LogGap",
    "Message",
    "MessageError",
    "MessageTooLargeError",
    "NavState",
    "Obstacles",
    "Pose",
    "SafetyState",
    "Scan",
    "ServiceStats",
    "Track",
    "Truth",
    "TruthObstacle",
    "VehicleLimits",
    "VehicleStatus",
    "WorldEvent",
    "decode_any",
    "peek_schema",
    "track_from_ellipse",
    "tracks_to_arrays",
    "truth_to_arrays",
]


class MessageError(ValueError):
    """A payload that cannot be decoded or a message built with invalid values.

    ``schema`` is the message type (``"lcnav.Pose"``), ``field`` the dotted path of the bad
    field (``"tracks[2].ellipse"``; empty when the whole payload is wrong), ``problem`` what
    was wrong in plain words.
    """

    def __init__(self, schema: str, field_path: str, problem: str) -> None:
        self.schema = schema
        self.field = field_path
        self.problem = problem
        where = f"{schema}.{field_path}" if field_path else schema
        super().__init__(f"{where}: {problem}")


class MessageTooLargeError(MessageError):
    """A payload over its topic's size limit (``services/topics.py``: bytes, or items in its
    list field): refused before it is validated, so a huge message costs its length check."""


class _InvalidError(Exception):
    """Internal: raised deep in a spec, re-raised as MessageError with the full path."""

    def __init__(self, path: str, problem: str) -> None:
        super().__init__(problem)
        self.path = path
        self.problem = problem


# ---------------------------------------------------------------------------------------------
# Constraints carried in typing.Annotated metadata.


@dataclass(frozen=True)
class Ge:
    """Number must be >= ``bound``."""

    bound: float


@dataclass(frozen=True)
class Gt:
    """Number must be > ``bound``."""

    bound: float


@dataclass(frozen=True)
class Pattern:
    """String must match the regular expression ``regex`` (whole string)."""

    regex: str


@dataclass(frozen=True)
class Check:
    """A check over the whole (already typed) value; ``fn`` returns an error text or None."""

    fn: Callable[[Any], str | None]
    description: str


def _check_ellipse(e: tuple[float, ...]) -> str | None:
    A, B = e[2], e[3]
    if not B > 0:
        return f"semi-axis B must be > 0, got {B!r}"
    if not A >= B:
        return f"semi-axes must satisfy A >= B, got A={A!r} < B={B!r}"
    return None


Finite = float
"""A finite float (the default meaning of ``float`` in a message: NaN/inf are refused)."""
NonNeg = Annotated[float, Ge(0.0)]
Positive = Annotated[float, Gt(0.0)]
Xy = tuple[float, float]
#: (h, k, A, B, Omega): centre (m, world), semi-axes (m, A >= B > 0), orientation (rad).
Ellipse = Annotated[tuple[float, float, float, float, float], Check(_check_ellipse, "A >= B > 0")]
#: 5x5 covariance of (h, k, A, B, Omega), row-major nested lists.
Covariance = tuple[
    tuple[float, float, float, float, float],
    tuple[float, float, float, float, float],
    tuple[float, float, float, float, float],
    tuple[float, float, float, float, float],
    tuple[float, float, float, float, float],
]
#: Lower-case identifier, for open-ended kinds (event names).
Identifier = Annotated[str, Pattern(r"[a-z][a-z0-9_]*")]


# ---------------------------------------------------------------------------------------------
# Field specs: compiled from annotations, used to validate, encode and describe.


class _Spec:
    """One node of a compiled field tree."""

    def coerce(self, value: Any, path: str) -> Any:
        """Return ``value`` converted to its stored form, or raise _InvalidError."""
        raise NotImplementedError

    def to_json(self, value: Any) -> Any:
        """Return the JSON-ready form of a stored value (identity for plain values)."""
        return value

    def schema(self) -> dict[str, Any]:
        raise NotImplementedError


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


class _Number(_Spec):
    def __init__(self, lower: float | None = None, strict: bool = False) -> None:
        self.lower = lower
        self.strict = strict

    def coerce(self, value: Any, path: str) -> float:
        # Fast path first: this runs once per range of every scan.
        if type(value) is not float:
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
                raise _InvalidError(path, f"expected a number, got {_describe(value)}")
            try:
                value = float(value)
            except OverflowError:  # an integer literal beyond the float range
                raise _InvalidError(path, "expected a finite number, got a huge integer") from None
        if not math.isfinite(value):
            raise _InvalidError(path, f"expected a finite number, got {value!r}")
        if self.lower is not None:
            if self.strict and not value > self.lower:
                raise _InvalidError(path, f"must be > {self.lower}, got {value!r}")
            if not self.strict and not value >= self.lower:
                raise _InvalidError(path, f"must be >= {self.lower}, got {value!r}")
        return value

    def schema(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": "number"}
        if self.lower is not None:
            out["exclusiveMinimum" if self.strict else "minimum"] = self.lower
        return out


class _Integer(_Spec):
    def __init__(self, lower: float | None = None) -> None:
        self.lower = lower

    def coerce(self, value: Any, path: str) -> int:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise _InvalidError(path, f"expected an integer, got {_describe(value)}")
        value = int(value)
        if self.lower is not None and value < self.lower:
            raise _InvalidError(path, f"must be >= {self.lower:g}, got {value}")
        return value

    def schema(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": "integer"}
        if self.lower is not None:
            out["minimum"] = self.lower
        return out


class _Bool(_Spec):
    def coerce(self, value: Any, path: str) -> bool:
        if not isinstance(value, (bool, np.bool_)):
            raise _InvalidError(path, f"expected true or false, got {_describe(value)}")
        return bool(value)

    def schema(self) -> dict[str, Any]:
        return {"type": "boolean"}


class _String(_Spec):
    def __init__(self, pattern: str | None = None) -> None:
        self.pattern = pattern
        self._re = re.compile(pattern) if pattern else None

    def coerce(self, value: Any, path: str) -> str:
        if not isinstance(value, str):
            raise _InvalidError(path, f"expected a string, got {_describe(value)}")
        _check_unicode(value, path)
        if self._re is not None and not self._re.fullmatch(value):
            raise _InvalidError(path, f"{value!r} does not match the pattern {self.pattern!r}")
        return value

    def schema(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": "string"}
        if self.pattern:
            out["pattern"] = f"^(?:{self.pattern})$"
        return out


def _check_unicode(text: str, path: str) -> None:
    # JSON can spell a lone surrogate ("\\ud800"); it decodes to a str that encode() cannot
    # write as UTF-8, so it is refused here rather than crashing a later re-encode.
    if not text.isascii():
        try:
            text.encode("utf-8")
        except UnicodeEncodeError:
            raise _InvalidError(path, f"{_describe(text)} holds a lone surrogate") from None


class _Enum(_Spec):
    def __init__(self, allowed: tuple[Any, ...]) -> None:
        self.allowed = allowed
        self._types = {type(a) for a in allowed}

    def coerce(self, value: Any, path: str) -> Any:
        # type() check so that True is not accepted for the literal 1
        if type(value) not in self._types or value not in self.allowed:
            raise _InvalidError(
                path,
                f"{_describe(value)} is not one of {', '.join(map(repr, self.allowed))}",
            )
        return value

    def schema(self) -> dict[str, Any]:
        kind = "string" if all(isinstance(a, str) for a in self.allowed) else "integer"
        return {"type": kind, "enum": list(self.allowed)}


class _Optional(_Spec):
    def __init__(self, inner: _Spec) -> None:
        self.inner = inner

    def coerce(self, value: Any, path: str) -> Any:
        return None if value is None else self.inner.coerce(value, path)

    def to_json(self, value: Any) -> Any:
        return None if value is None else self.inner.to_json(value)

    def schema(self) -> dict[str, Any]:
        return {"anyOf": [self.inner.schema(), {"type": "null"}]}


def _as_sequence(value: Any, path: str) -> Sequence[Any]:
    if isinstance(value, np.ndarray):
        return value.tolist()  # type: ignore[no-any-return]
    if not isinstance(value, (list, tuple)):
        raise _InvalidError(path, f"expected a list, got {_describe(value)}")
    return value


def _finite_floats(seq: Sequence[Any]) -> tuple[float, ...] | None:
    """The values as a tuple when every one is already a finite float (the common case,
    checked without building an error path per element), else None."""
    # C-level checks: a NaN or inf anywhere makes the sum non-finite (so does an overflow of
    # huge finite values, which then takes the slow path and passes there).
    if set(map(type, seq)) <= _FLOAT_ONLY and math.isfinite(sum(seq)):
        return tuple(seq)
    return None


_FLOAT_ONLY = frozenset({float})


class _List(_Spec):
    """Variable-length list, stored as a tuple."""

    def __init__(self, item: _Spec) -> None:
        self.item = item
        self._plain = isinstance(item, (_Number, _Integer, _String, _Bool, _Enum, _Optional))

    def coerce(self, value: Any, path: str) -> tuple[Any, ...]:
        seq = _as_sequence(value, path)
        coerce = self.item.coerce
        return tuple(coerce(v, f"{path}[{i}]") for i, v in enumerate(seq))

    def to_json(self, value: Any) -> Any:
        if self._plain and not isinstance(self.item, _Optional):
            return value
        return [self.item.to_json(v) for v in value]

    def schema(self) -> dict[str, Any]:
        return {"type": "array", "items": self.item.schema()}


class _Tuple(_Spec):
    """Fixed-length list (e.g. an ellipse), stored as a tuple."""

    def __init__(self, items: tuple[_Spec, ...]) -> None:
        self.items = items
        self._nested = any(isinstance(s, (_Tuple, _Message)) for s in items)
        self._plain_floats = all(type(s) is _Number and s.lower is None for s in items)

    def coerce(self, value: Any, path: str) -> tuple[Any, ...]:
        seq = _as_sequence(value, path)
        if len(seq) != len(self.items):
            raise _InvalidError(path, f"expected {len(self.items)} values, got {len(seq)}")
        if self._plain_floats:
            fast = _finite_floats(seq)
            if fast is not None:  # else the slow path below names the bad element
                return fast
        pairs = enumerate(zip(self.items, seq, strict=True))
        return tuple(s.coerce(v, f"{path}[{i}]") for i, (s, v) in pairs)

    def to_json(self, value: Any) -> Any:
        if not self._nested:
            return value
        return [s.to_json(v) for s, v in zip(self.items, value, strict=True)]

    def schema(self) -> dict[str, Any]:
        n = len(self.items)
        first = self.items[0].schema()
        if all(s.schema() == first for s in self.items):
            item_schema: dict[str, Any] = {"items": first}
        else:
            # Draft 2020-12 spelling of a heterogeneous tuple.
            item_schema = {"prefixItems": [s.schema() for s in self.items]}
        return {"type": "array", **item_schema, "minItems": n, "maxItems": n}


class _Mapping(_Spec):
    """str -> value mapping, stored as a plain dict (read-only by convention)."""

    def __init__(self, value: _Spec) -> None:
        self.value = value

    def coerce(self, value: Any, path: str) -> dict[str, Any]:
        if not isinstance(value, Mapping):
            raise _InvalidError(path, f"expected an object, got {_describe(value)}")
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise _InvalidError(path, f"keys must be strings, got {_describe(k)}")
            _check_unicode(k, path)
            out[k] = self.value.coerce(v, f"{path}[{k!r}]")
        return out

    def to_json(self, value: Any) -> Any:
        return {k: self.value.to_json(v) for k, v in value.items()}

    def schema(self) -> dict[str, Any]:
        return {"type": "object", "additionalProperties": self.value.schema()}


class _Checked(_Spec):
    def __init__(self, inner: _Spec, check: Check) -> None:
        self.inner = inner
        self.check = check

    def coerce(self, value: Any, path: str) -> Any:
        value = self.inner.coerce(value, path)
        problem = self.check.fn(value)
        if problem:
            raise _InvalidError(path, problem)
        return value

    def to_json(self, value: Any) -> Any:
        return self.inner.to_json(value)

    def schema(self) -> dict[str, Any]:
        return {**self.inner.schema(), "description": self.check.description}


class _Message(_Spec):
    """A nested dataclass (TruthObstacle, Track) or a whole message."""

    def __init__(self, cls: type) -> None:
        self.cls = cls

    @functools.cached_property
    def fields(self) -> dict[str, _Spec]:
        return _fields_of(self.cls)

    def coerce(self, value: Any, path: str) -> Any:
        if isinstance(value, self.cls):
            return value  # built through its constructor, hence already valid
        if not isinstance(value, Mapping):
            raise _InvalidError(path, f"expected an object, got {_describe(value)}")
        missing = [name for name in self.fields if name not in value]
        if missing:
            raise _InvalidError(f"{path}.{missing[0]}", "required field is missing")
        unknown = [k for k in value if k not in self.fields]
        if unknown:
            raise _InvalidError(f"{path}.{unknown[0]}", "unknown field")
        obj = object.__new__(self.cls)
        for name, spec in self.fields.items():
            object.__setattr__(obj, name, spec.coerce(value[name], f"{path}.{name}"))
        return obj

    def to_json(self, value: Any) -> Any:
        return {name: spec.to_json(getattr(value, name)) for name, spec in self.fields.items()}

    def schema(self) -> dict[str, Any]:
        return {
            "type": "object",
            "properties": {name: spec.schema() for name, spec in self.fields.items()},
            "required": list(self.fields),
            "additionalProperties": False,
        }


def _compile(annotation: Any) -> _Spec:
    """Turn one resolved annotation into a spec."""
    if typing.get_origin(annotation) is Annotated:
        base, *meta = typing.get_args(annotation)
        lower: float | None = None
        strict = False
        pattern = None
        checks = []
        for m in meta:
            if isinstance(m, Ge):
                lower, strict = m.bound, False
            elif isinstance(m, Gt):
                lower, strict = m.bound, True
            elif isinstance(m, Pattern):
                pattern = m.regex
            elif isinstance(m, Check):
                checks.append(m)
        if base is float:
            spec: _Spec = _Number(lower, strict)
        elif base is int:
            spec = _Integer(lower)
        elif base is str:
            spec = _String(pattern)
        else:
            spec = _compile(base)
        for c in checks:
            spec = _Checked(spec, c)
        return spec
    if annotation is float:
        return _Number()
    if annotation is bool:
        return _Bool()
    if annotation is int:
        return _Integer()
    if annotation is str:
        return _String()
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is Literal:
        return _Enum(args)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1 and len(args) == 2:
            return _Optional(_compile(inner[0]))
        raise TypeError(f"unsupported union in a message: {annotation!r}")
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return _List(_compile(args[0]))
        return _Tuple(tuple(_compile(a) for a in args))
    if origin is dict:
        if args[0] is not str:
            raise TypeError(f"message mappings need str keys: {annotation!r}")
        return _Mapping(_compile(args[1]))
    if dataclasses.is_dataclass(annotation) and isinstance(annotation, type):
        return _Message(annotation)
    raise TypeError(f"unsupported annotation in a message: {annotation!r}")


@functools.cache
def _fields_of(cls: type) -> dict[str, _Spec]:
    hints = typing.get_type_hints(cls, include_extras=True)
    return {f.name: _compile(hints[f.name]) for f in dataclasses.fields(cls)}


def _schema_name(cls: type) -> str:
    return str(getattr(cls, "SCHEMA", cls.__name__))


class _Validated:
    """Mixin: validate and normalise every field at construction."""

    def __post_init__(self) -> None:
        specs = _fields_of(type(self))
        try:
            for name, spec in specs.items():
                object.__setattr__(self, name, spec.coerce(getattr(self, name), name))
        except _InvalidError as exc:
            raise MessageError(_schema_name(type(self)), exc.path, exc.problem) from None


def _reject_constant(token: str) -> Any:
    raise ValueError(f"the JSON token {token} is not allowed (numbers must be finite)")


M = TypeVar("M", bound="Message")


class Message(_Validated):
    """Base of every payload; subclasses are frozen dataclasses."""

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int

    @classmethod
    def schema_tag(cls) -> str:
        """The ``"_schema"`` member written into every payload, e.g. ``"lcnav.Pose/1"``."""
        return f"{cls.SCHEMA}/{cls.VERSION}"

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready dict (with ``_schema``) that ``encode`` serialises."""
        out: dict[str, Any] = {"_schema": self.schema_tag()}
        for name, spec in _fields_of(type(self)).items():
            out[name] = spec.to_json(getattr(self, name))
        return out

    def encode(self) -> bytes:
        """Compact UTF-8 JSON; floats are written by ``repr`` so they round-trip exactly."""
        return json.dumps(
            self.to_dict(), separators=(",", ":"), allow_nan=False, ensure_ascii=False
        ).encode("utf-8")

    @classmethod
    def decode(cls: type[M], data: bytes | bytearray | memoryview | str) -> M:
        """Parse and validate one payload; raise MessageError naming the field on any fault."""
        obj = _parse(cls.SCHEMA, data)
        return cls.from_dict(obj)

    @classmethod
    def from_dict(cls: type[M], obj: Any) -> M:
        """Validate a parsed JSON object (with or without ``_schema``) into this message."""
        if not isinstance(obj, dict):
            raise MessageError(cls.SCHEMA, "", f"expected a JSON object, got {_describe(obj)}")
        fields = _fields_of(cls)
        tag = obj.get("_schema")
        version = cls.VERSION
        if tag is not None:
            name, version = _split_tag(cls.SCHEMA, tag)
            if name != cls.SCHEMA:
                raise MessageError(
                    cls.SCHEMA,
                    "_schema",
                    f"payload is a {name} (version {version}), not a {cls.SCHEMA}: "
                    "it was published on the wrong topic",
                )
        if version == cls.VERSION:
            unknown = [k for k in obj if k != "_schema" and k not in fields]
            if unknown:
                raise MessageError(cls.SCHEMA, unknown[0], "unknown field")
        # Newer versions only add fields, so their extras are ignored; missing ones never are.
        kwargs = {}
        for name in fields:
            if name not in obj:
                raise MessageError(cls.SCHEMA, name, "required field is missing")
            kwargs[name] = obj[name]
        return cls(**kwargs)

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """JSON Schema (draft 2020-12) of the encoded payload, as stored in MCAP."""
        body = _Message(cls).schema()
        body["properties"] = {
            "_schema": {"type": "string", "const": cls.schema_tag()},
            **body["properties"],
        }
        body["required"] = ["_schema", *body["required"]]
        return {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": cls.SCHEMA,
            "description": " ".join((cls.__doc__ or "").strip().split("\n\n")[0].split()),
            **body,
        }


def decode_bounded(
    cls: type[M],
    data: bytes | bytearray | memoryview,
    *,
    max_bytes: int,
    max_items: tuple[str, int] | None = None,
) -> M:
    """``cls.decode(data)`` within a size limit: raise MessageTooLargeError when ``data`` is longer
    than ``max_bytes`` (before parsing) or when the list field ``max_items[0]`` holds more than
    ``max_items[1]`` entries (before they are validated, the costly part)."""
    if len(data) > max_bytes:
        raise MessageTooLargeError(
            cls.SCHEMA, "", f"payload of {len(data)} bytes is over the limit of {max_bytes} bytes"
        )
    obj = _parse(cls.SCHEMA, data)
    if max_items is not None and isinstance(obj, dict):
        name, most = max_items
        items = obj.get(name)
        if isinstance(items, list) and len(items) > most:
            raise MessageTooLargeError(
                cls.SCHEMA, name, f"{len(items)} entries, over the limit of {most}"
            )
    return cls.from_dict(obj)


def _split_tag(schema: str, tag: Any) -> tuple[str, int]:
    if isinstance(tag, str) and "/" in tag:
        name, _, version = tag.rpartition("/")
        if version.isascii() and version.isdigit():  # not "²", which int() refuses
            return name, int(version)
    raise MessageError(schema, "_schema", f"expected 'Name/version', got {_describe(tag)}")


def _parse(schema: str, data: bytes | bytearray | memoryview | str) -> Any:
    try:
        text = data if isinstance(data, str) else bytes(data).decode("utf-8")
        return json.loads(text, parse_constant=_reject_constant)
    except UnicodeDecodeError as exc:
        raise MessageError(schema, "", f"payload is not UTF-8 text ({exc.reason})") from None
    except ValueError as exc:  # json.JSONDecodeError and the NaN/Infinity refusal
        raise MessageError(schema, "", f"payload is not valid JSON: {exc}") from None
    except RecursionError:
        raise MessageError(schema, "", "payload is nested too deeply to parse") from None


# ---------------------------------------------------------------------------------------------
# The payloads. Field order is the wire order; add fields at the end, never reuse a name.

ClockMode = Literal["lockstep", "realtime", "mavlink"]


@dataclass(frozen=True)
class Clock(Message):
    """Simulation clock tick: tick k covers [t_s, t_s + dt_s)."""

    SCHEMA: ClassVar[str] = "lcnav.Clock"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    tick: int
    t_s: float
    dt_s: Positive
    mode: ClockMode


@dataclass(frozen=True)
class Pose(Message):
    """Robot pose in the world frame (ENU, m, rad) and body velocities (m/s, rad/s)."""

    SCHEMA: ClassVar[str] = "lcnav.Pose"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    tick: int
    x_m: float
    y_m: float
    theta_rad: float
    v_m_s: float
    w_rad_s: float
    frame_id: str = "world"


@dataclass(frozen=True)
class Scan(Message):
    """Planar range scan; beam i has angle angle_min_rad + i * angle_increment_rad (body frame).

    ``pose`` is (x_m, y_m, theta_rad) of the robot when the scan was taken; ``ranges`` in m,
    None meaning no return (beyond range_max_m or a dropout).
    """

    SCHEMA: ClassVar[str] = "lcnav.Scan"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    tick: int
    pose: tuple[float, float, float]
    angle_min_rad: float
    angle_increment_rad: float
    range_max_m: Positive
    ranges: tuple[NonNeg | None, ...]


ObstacleKind = Literal["ellipse", "circle", "rectangle", "polygon"]


@dataclass(frozen=True)
class TruthObstacle(_Validated):
    """One true obstacle: enclosing ellipse (h, k, A, B, Omega), polygon vertices (m, world;
    empty unless kind is rectangle/polygon) and velocity (m/s, world)."""

    SCHEMA: ClassVar[str] = "lcnav.TruthObstacle"

    id: int
    kind: ObstacleKind
    ellipse: Ellipse
    vertices: tuple[Xy, ...] = ()
    vx_m_s: float = 0.0
    vy_m_s: float = 0.0


@dataclass(frozen=True)
class Truth(Message):
    """Ground truth from the world: every obstacle and the target (x_m, y_m, radius_m)."""

    SCHEMA: ClassVar[str] = "lcnav.Truth"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    tick: int
    obstacles: tuple[TruthObstacle, ...]
    target: tuple[float, float, NonNeg]


@dataclass(frozen=True)
class Track(_Validated):
    """One obstacle seen by the navigator: ellipse (h, k, A, B, Omega), its 5x5 covariance,
    points of the last fit, last time seen (s) and velocity (m/s, world)."""

    SCHEMA: ClassVar[str] = "lcnav.Track"

    id: Annotated[int, Ge(0)]
    ellipse: Ellipse
    covariance: Covariance
    n_points: Annotated[int, Ge(0)]
    last_seen_s: float
    vx_m_s: float = 0.0
    vy_m_s: float = 0.0


@dataclass(frozen=True)
class Obstacles(Message):
    """Obstacle set for the navigator, from truth perception or from the estimator."""

    SCHEMA: ClassVar[str] = "lcnav.Obstacles"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    tick: int
    source: Literal["truth", "estimated"]
    tracks: tuple[Track, ...]


@dataclass(frozen=True)
class Goal(Message):
    """Target position (m, world) and the radius (m) within which it counts as reached."""

    SCHEMA: ClassVar[str] = "lcnav.Goal"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    x_m: float
    y_m: float
    radius_m: Positive


@dataclass(frozen=True)
class CmdVel(Message):
    """Velocity command (m/s, rad/s) answering ``tick`` (-1 in real time, tied to no tick)."""

    SCHEMA: ClassVar[str] = "lcnav.CmdVel"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    tick: Annotated[int, Ge(-1)]
    v_m_s: float
    w_rad_s: float


Controller = Literal["attraction", "avoidance", "reached", "stopped"]
Phase = Literal["attractive", "repulsive", "none"]
FilterKind = Literal["none", "vehicle", "ellipse", "scan", "brake", "mover"]  # safety.FILTER_NAMES


@dataclass(frozen=True)
class NavState(Message):
    """Navigator internals for one tick (SPEC §3): controller, avoided obstacle, direction
    (+1 clockwise, -1 counter-clockwise, 0 none), angles (rad), nominal and applied commands,
    adaptive terms G_v (m/s) and G_w (rad/s), T_s (s), Lyapunov V and the stability check."""

    SCHEMA: ClassVar[str] = "lcnav.NavState"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    tick: int
    controller: Controller
    avoided_id: Annotated[int, Ge(-1)]
    direction: Literal[-1, 0, 1]
    phase: Phase
    theta_d_rad: float
    theta_e_rad: float
    v_nominal_m_s: float
    w_nominal_rad_s: float
    v_m_s: float
    w_rad_s: float
    G_v: float
    G_w: float
    T_s: NonNeg
    V: NonNeg
    stability_ok: bool
    events: tuple[str, ...] = ()
    stop_reason: str = ""
    # The safety layer (lcnav_core.safety): the method's command before it, and what it did.
    v_unfiltered_m_s: float = 0.0
    w_unfiltered_rad_s: float = 0.0
    filter: FilterKind = "none"
    filter_stability_ok: bool = True  # eq 17 with the layer's change in place of G_w


@dataclass(frozen=True)
class SafetyState(Message):
    """The safety layer on one tick (lcnav_core.safety): the method's command (v, w before
    the layer), the applied one, by how much the layer changed them, what made it act
    (`filter`: none, vehicle limits, an ellipse, a raw scan point, or braking with no safe
    speed) and the smallest barrier value h_min (m; clearance beyond margin and stopping
    distance; None when nothing is near)."""

    SCHEMA: ClassVar[str] = "lcnav.SafetyState"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    tick: int
    v_unfiltered_m_s: float
    w_unfiltered_rad_s: float
    v_m_s: float
    w_rad_s: float
    dv_m_s: float
    dw_rad_s: float
    filter: FilterKind
    intervened: bool
    h_min_m: float | None = None


#: Event kinds the world publishes today; ``WorldEvent.kind`` accepts any lower-case identifier
#: so a new kind does not need a schema version.
KNOWN_EVENT_KINDS = ("collision", "reached", "timeout", "started", "stopped_stale", "miss",
                     "struck_while_stopped")


@dataclass(frozen=True)
class WorldEvent(Message):
    """A discrete world event (kind: see KNOWN_EVENT_KINDS) with a free-text detail."""

    SCHEMA: ClassVar[str] = "lcnav.WorldEvent"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    tick: int
    kind: Identifier
    detail: str = ""


@dataclass(frozen=True)
class VehicleStatus(Message):
    """Autopilot link state from the MAVLink bridge; ``valid`` is False when its data is stale."""

    SCHEMA: ClassVar[str] = "lcnav.VehicleStatus"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    autopilot: Literal["ardupilot", "px4"]
    mode: str
    armed: bool
    ekf_ready: bool
    link_alive: bool
    valid: bool
    statustext: str = ""
    commanding: bool = False


@dataclass(frozen=True)
class ServiceStats(Message):
    """Per-service counters: messages received/published/dropped per topic name, drop reasons,
    and latency per hop in ms as [p50, p99, max, n] (n = number of samples)."""

    SCHEMA: ClassVar[str] = "lcnav.ServiceStats"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    service: str
    received: dict[str, Annotated[int, Ge(0)]] = field(default_factory=dict)
    published: dict[str, Annotated[int, Ge(0)]] = field(default_factory=dict)
    dropped: dict[str, Annotated[int, Ge(0)]] = field(default_factory=dict)
    drop_reasons: dict[str, Annotated[int, Ge(0)]] = field(default_factory=dict)
    latency_ms: dict[str, tuple[NonNeg, NonNeg, NonNeg, Annotated[int, Ge(0)]]] = field(
        default_factory=dict
    )


@dataclass(frozen=True)
class RunResult(Message):
    """The outcome of a run as the world saw it: the fields of `lcnav sim`'s result.json
    (metrics of SPEC §4), published once when the episode ends."""

    SCHEMA: ClassVar[str] = "lcnav.RunResult"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    outcome: Literal["reached", "collision", "timeout", "stopped", "struck_while_stopped"]
    I_v: NonNeg
    I_w: NonNeg
    time_to_target_s: NonNeg | None
    path_length_m: NonNeg
    min_clearance_m: float | None  # None: no obstacle was ever near
    collisions: Annotated[int, Ge(0)]
    stability_violations: Annotated[int, Ge(0)]
    ticks: Annotated[int, Ge(0)]
    duration_s: NonNeg
    final_pose: tuple[float, float, float]
    seed: int
    events: dict[str, Annotated[int, Ge(0)]] = field(default_factory=dict)
    missed_ticks: Annotated[int, Ge(0)] = 0
    stale_stops: Annotated[int, Ge(0)] = 0
    # The safety layer and the chattering figure (lcnav_core.metrics).
    interventions: Annotated[int, Ge(0)] = 0
    intervention_fraction: NonNeg = 0.0
    filter_brakes: Annotated[int, Ge(0)] = 0
    filter_stability_violations: Annotated[int, Ge(0)] = 0
    max_obstacle_switches_1s: Annotated[int, Ge(0)] = 0


@dataclass(frozen=True)
class VehicleLimits(Message):
    """What the vehicle can do, read from its autopilot's parameters by the MAVLink bridge
    (services/mavlink/params.py says which parameter gives which field); the navigator and its
    safety layer plan with it. Published before the run starts and repeated (1 Hz) so a late
    or restarted subscriber gets it.

    ``kinematic``: "unicycle" (skid-steer, omni: turns in place) or "ackermann" (car-like,
    |w| <= |v| / r_min_m; r_min_m is 0 for a unicycle). Speeds m/s, rates rad/s, accelerations
    m/s^2, rad/s^2; 0 for lateral_accel, accel and alpha means "no limit". ``decel_max_m_s2``
    is the braking the vehicle is assumed to achieve (the parameter times
    ``braking_factor``). ``command_timeout_s``: the bridge's --cmd-timeout, how long the
    vehicle keeps the last command when commands stop. ``params``: every parameter's value
    as used (read, or the default). ``fallbacks``: parameter -> why its default was used."""

    SCHEMA: ClassVar[str] = "lcnav.VehicleLimits"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    autopilot: Literal["ardupilot", "px4"]
    kinematic: Literal["unicycle", "ackermann"]
    r_min_m: NonNeg
    v_max_m_s: Positive
    w_max_rad_s: Positive
    lateral_accel_max_m_s2: NonNeg
    accel_max_m_s2: NonNeg
    decel_max_m_s2: Positive
    alpha_max_rad_s2: NonNeg
    command_timeout_s: Positive
    braking_factor: Positive
    params: dict[str, float] = field(default_factory=dict)
    fallbacks: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class LogGap(Message):
    """What the logger received and did not write to its channel (MCAP channel
    ``lcnav/log/gap``, never on the bus): ``count`` messages, ``size_bytes`` of payload, of key
    expression ``topic``, received between ``first_s`` and ``last_s`` (wall clock, s), for
    ``reason`` (``queue full``: over the logger's memory budget; ``too large``: over the topic's
    size limit; ``bad payload``: failed validation; ``unknown topic``; ``write error``)."""

    SCHEMA: ClassVar[str] = "lcnav.LogGap"
    VERSION: ClassVar[int] = 1

    stamp_s: float
    seq: int
    topic: str
    reason: str
    count: Annotated[int, Ge(1)]
    size_bytes: Annotated[int, Ge(0)]
    first_s: float
    last_s: float


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.SCHEMA: cls
    for cls in (
        Clock,
        Pose,
        Scan,
        Truth,
        Obstacles,
        Goal,
        CmdVel,
        NavState,
        SafetyState,
        WorldEvent,
        VehicleStatus,
        ServiceStats,
        RunResult,
        LogGap,
        VehicleLimits,
    )
}
"""Schema name -> message class."""


def peek_schema(data: bytes | bytearray | memoryview) -> str | None:
    """The ``"_schema"`` tag of a payload (``"lcnav.Pose/1"``) or None if unreadable."""
    try:
        obj = json.loads(bytes(data), parse_constant=_reject_constant)
    except (ValueError, RecursionError):
        return None
    tag = obj.get("_schema") if isinstance(obj, dict) else None
    return tag if isinstance(tag, str) else None


def decode_any(data: bytes | bytearray | memoryview) -> Message:
    """Decode a payload whose type is given only by its ``_schema`` tag."""
    obj = _parse("lcnav", data)
    tag = obj.get("_schema") if isinstance(obj, dict) else None
    name, _ = _split_tag("lcnav", tag)
    cls = MESSAGE_TYPES.get(name)
    if cls is None:
        raise MessageError("lcnav", "_schema", f"unknown message type {name!r}")
    return cls.from_dict(obj)


# ---------------------------------------------------------------------------------------------
# Array views for the navigator (batch of one).


def tracks_to_arrays(
    msg: Obstacles, pad_to: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Obstacle set as the navigator's arrays, B = 1.

    Returns ``ellipses (1, M, 5)`` float64 (h, k, A, B, Omega), ``valid (1, M)`` bool and
    ``ids (1, M)`` int64, with M = len(tracks) or ``pad_to`` (padding rows: ellipse
    (0, 0, 1, 1, 0) so downstream maths stays finite, valid False, id -1).
    """
    return _to_arrays([t.ellipse for t in msg.tracks], [t.id for t in msg.tracks], pad_to)


def truth_to_arrays(
    msg: Truth, pad_to: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True obstacles' enclosing ellipses as ``(ellipses (1,M,5), valid (1,M), ids (1,M))``."""
    return _to_arrays([o.ellipse for o in msg.obstacles], [o.id for o in msg.obstacles], pad_to)


def _to_arrays(
    ellipses: list[tuple[float, ...]], ids: list[int], pad_to: int | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = len(ellipses)
    m = n if pad_to is None else pad_to
    if m < n:
        raise ValueError(f"pad_to={pad_to} is smaller than the {n} obstacles in the message")
    out = np.tile(np.array([0.0, 0.0, 1.0, 1.0, 0.0]), (1, m, 1))
    valid = np.zeros((1, m), dtype=bool)
    id_arr = np.full((1, m), -1, dtype=np.int64)
    if n:
        # One conversion of the nested tuples: the cheap path for M in the tens.
        out[0, :n] = np.asarray(ellipses, dtype=np.float64)
        valid[0, :n] = True
        id_arr[0, :n] = ids
    return out, valid, id_arr


def track_from_ellipse(
    track_id: int,
    ellipse: Sequence[float] | np.ndarray,
    *,
    last_seen_s: float,
    covariance: np.ndarray | None = None,
    n_points: int = 0,
    velocity_m_s: tuple[float, float] = (0.0, 0.0),
) -> Track:
    """Build a Track from array values (covariance defaults to zeros, 5x5)."""
    cov = np.zeros((5, 5)) if covariance is None else np.asarray(covariance, dtype=np.float64)
    return Track(
        id=track_id,
        ellipse=tuple(float(v) for v in ellipse),  # type: ignore[arg-type]
        covariance=cov.tolist(),
        n_points=n_points,
        last_seen_s=last_seen_s,
        vx_m_s=velocity_m_s[0],
        vy_m_s=velocity_m_s[1],
    )
