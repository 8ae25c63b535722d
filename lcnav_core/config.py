"""Typed configuration: mappings (from YAML or CLI) validated into frozen dataclasses.

Unknown keys fail with a "did you mean" so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from lcnav_core.errors import LcnavInputError

T = TypeVar("T")


def _suggest(key: str, known: list[str]) -> str:
    close = difflib.get_close_matches(key, known, n=1)
    return f" (did you mean '{close[0]}'?)" if close else f" (known keys: {', '.join(known)})"


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    origin = typing.get_origin(annotation)
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise LcnavInputError(f"{where}: expected a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:  # an integer beyond the float range
            raise LcnavInputError(f"{where}: expected a finite number, got a huge integer") \
                from None
        if not math.isfinite(value):
            raise LcnavInputError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise LcnavInputError(f"{where}: expected an integer, got {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise LcnavInputError(f"{where}: expected true or false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise LcnavInputError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is typing.Literal:
        allowed = typing.get_args(annotation)
        if value not in allowed:
            raise LcnavInputError(
                f"{where}: {value!r} is not one of {', '.join(map(repr, allowed))}"
            )
        return value
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(annotation) if a is not type(None)]
        if value is None:
            return None
        return _coerce(value, members[0], where)
    if origin is tuple:
        args = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            raise LcnavInputError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise LcnavInputError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]")
                     for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if dataclasses.is_dataclass(annotation) and isinstance(annotation, type):
        return from_mapping(annotation, value, where)
    return value


def from_mapping(cls: type[T], data: Any, where: str = "config") -> T:
    """Build the frozen dataclass `cls` from a mapping, checking keys and types.

    Missing keys take the dataclass default; unknown keys raise `LcnavInputError` with a
    suggestion; the dataclass's own `__post_init__` checks ranges.
    """
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise LcnavInputError(f"{where}: expected a mapping of keys to values, got {data!r}")
    assert dataclasses.is_dataclass(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            raise LcnavInputError(f"{where}: unknown key '{key}'{_suggest(str(key), list(fields))}")
        kwargs[key] = _coerce(value, hints[key], f"{where}.{key}")
    try:
        return cls(**kwargs)
    except LcnavInputError as exc:
        if str(exc).startswith(where):
            raise
        # A range check in __post_init__ names the field, not the file: add where it was,
        # once ("f.yaml: robot.v_max_m_s ...", not "f.yaml: robot: robot.v_max_m_s ...").
        source, _, section = where.rpartition(": ")
        if source and str(exc).startswith(f"{section}."):
            raise LcnavInputError(f"{source}: {exc}") from exc
        raise LcnavInputError(f"{where}: {exc}") from exc
    except (TypeError, ValueError) as exc:
        raise LcnavInputError(f"{where}: {exc}") from exc
