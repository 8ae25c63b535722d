"""Every message decoder fed bad input: arbitrary bytes, JSON mutations, truncations.

Oracles, for every case and every message type:
- ``cls.decode`` either returns a message or raises ``MessageError``, nothing else;
- a payload that decodes re-encodes and decodes to an equal message (``repr`` equal too, so
  floats are bit exact), and the re-encoded bytes are stable;
- ``decode_any`` agrees: only ``MessageError``, and the same message when both decode;
- ``peek_schema`` never raises;
- the transport ``Subscriber`` over a real Zenoh session counts exactly the payloads the
  decoder refuses as drops and the others as received, and never lets an exception out into
  Zenoh's thread.

Cases come from a fixed-seed ``random.Random`` per message type (reproducible, fast: about
20 us a case), so the counts are exact and asserted; a small hypothesis test
(``derandomize=True``) adds arbitrary JSON documents on top.
"""

from __future__ import annotations

import contextlib
import json
import random
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

import msgspec.inspect as mi
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.bus import messages as m
from services.bus import topics
from services.bus import transport as tr
from services.bus.messages import MESSAGE_TYPES, MessageError
from tests.services.zenoh_worker import free_port

CASES_PER_TYPE = 10_000
ALL = list(MESSAGE_TYPES.values())

# ---------------------------------------------------------------------------------------------
# Valid messages, generated from the Structs' msgspec type info (a new field is covered by
# itself).

_TRICKY_FLOATS = (0.0, -0.0, 5e-324, -5e-324, 1.7976931348623157e308, 0.1, 1 / 3, 1e-300, 2.5)
_TEXT_POOL = ("", "world", "GUIDED", "Ångström", "日本語", "emoji 🚀", "tab\tnew\nline",
              "quote\"back\\slash", "\x00nul", "\u202eRTL", "z" * 70)  # fmt: skip


def _valid(t: Any, rng: random.Random, depth: int = 0) -> Any:
    if isinstance(t, mi.FloatType):
        lo = t.gt if t.gt is not None else t.ge
        v = rng.choice(_TRICKY_FLOATS) if rng.random() < 0.4 else rng.uniform(-1e3, 1e3)
        if lo is not None and lo > -1.0:  # NonNeg, Positive (Finite's bound is -max)
            v = abs(v) + lo
            if t.gt is not None and not v > lo:
                v = lo + 1.0
        return v
    if isinstance(t, mi.IntType):
        lo = -(2**70) if t.ge is None else int(t.ge)
        return rng.choice([lo, lo + 1, rng.randint(lo, lo + 1000), 2**63, 2**70])
    if isinstance(t, mi.BoolType):
        return rng.random() < 0.5
    if isinstance(t, mi.StrType):
        if t.pattern:
            return rng.choice(m.KNOWN_EVENT_KINDS)
        return rng.choice(_TEXT_POOL)
    if isinstance(t, mi.LiteralType):
        return rng.choice(t.values)
    if isinstance(t, mi.UnionType):  # X | None
        inner = [u for u in t.types if not isinstance(u, mi.NoneType)]
        return None if rng.random() < 0.3 else _valid(inner[0], rng, depth)
    if isinstance(t, mi.VarTupleType):
        n = rng.randint(0, 4 if depth else 6)
        return [_valid(t.item_type, rng, depth + 1) for _ in range(n)]
    if isinstance(t, mi.TupleType):
        return [_valid(u, rng, depth + 1) for u in t.item_types]
    if isinstance(t, mi.DictType):
        return {rng.choice(_TEXT_POOL) + str(i): _valid(t.value_type, rng, depth + 1)
                for i in range(rng.randint(0, 3))}  # fmt: skip
    if isinstance(t, mi.StructType):
        out = {f.name: _valid(f.type, rng, depth + 1) for f in t.fields}
        if "ellipse" in out:  # A >= B > 0
            a, b = sorted((rng.uniform(1e-3, 10.0), rng.uniform(1e-3, 10.0)), reverse=True)
            out["ellipse"] = [rng.uniform(-50, 50), rng.uniform(-50, 50), a, b, rng.uniform(-4, 4)]
        return out
    raise AssertionError(f"no generator for {t!r}")


def valid_payload(cls: type[m.Message], rng: random.Random) -> bytes:
    """A valid encoded payload of ``cls`` (built through the constructor, so it validates)."""
    fields = _valid(mi.type_info(cls), rng)
    return cls(**fields).encode()


# ---------------------------------------------------------------------------------------------
# Mutations. Text placeholders let a mutation inject what json.dumps cannot write (huge number
# literals, deep nesting, lone surrogates).

_HOLE = "\u0001HOLE{}\u0001"
_RAW_TEXT = [
    "1e999", "-1e999", "1e-999", "9" * 400, "-" + "9" * 400, "1" * 5000,  # > int digit limit
    "[" * 100_000 + "]" * 100_000, "[" * 900 + "]" * 900, "{\"a\":" * 5000 + "1" + "}" * 5000,
    '"\\ud800"', '"a\\udfffb"', '"\\u0000"', "NaN", "Infinity", "-Infinity", "nan", "1.", ".5",
    "01", "0x10", "+1", "true1", '"' + "x" * 10_000 + '"',
]  # fmt: skip
_WRONG_VALUES: list[Any] = [
    "x", "", "1.0", "NaN", 1, -1, 0, 2**64, -(2**64), 1.5, -0.0, True, False, None, [], {}, [1, 2],
    [[0.0] * 5] * 5, {"a": 1}, {"": None}, ["x"], [None], float("nan"), float("inf"),
    float("-inf"), "日本", "\U0001f680",
]  # fmt: skip
_TAGS: list[Any] = [
    "lcnav.Pose/1", "lcnav.Goal/1", "lcnav.Nope/1", "lcnav.Pose", "Pose", "/1", "", "lcnav.Pose/",
    "lcnav.Pose/x", "lcnav.Pose/\u00b2", "lcnav.Pose/\u0663", "lcnav.Pose/-1", "lcnav.Pose/1/1",
    1, None, ["lcnav.Pose/1"], {"a": 1}, True, "lcnav.Pose/99999999999999999999999",
]  # fmt: skip


_KINDS = ("delete", "retype", "nonfinite", "raw", "huge_list", "tag", "unicode", "extra", "wrap",
          "multi")  # fmt: skip
_WEIGHTS = (4, 4, 4, 4, 0.3, 4, 4, 4, 4, 4)


def _slots(obj: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    """Every (container path, key) position inside a parsed JSON value."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield (*path, k)
            yield from _slots(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield (*path, i)
            yield from _slots(v, (*path, i))


def _parent(obj: Any, path: tuple[Any, ...]) -> Any:
    for k in path[:-1]:
        obj = obj[k]
    return obj


def _rand_text(rng: random.Random) -> str:
    alphabet = 'az09_-/. "\\\t\n\x00\x7f\u00e9\u4e2d\u202e\U0001f680\ufffd'
    return "".join(rng.choice(alphabet) for _ in range(rng.randint(0, 12)))


def mutate(obj: dict[str, Any], rng: random.Random) -> tuple[str, bytes]:
    """One JSON-shaped mutation of a parsed valid payload: (kind, bytes)."""
    holes: list[str] = []

    def hole(text: str) -> str:
        holes.append(text)
        return _HOLE.format(len(holes) - 1)

    slots = list(_slots(obj))
    # huge lists are rare: one costs as much as a hundred other cases
    kind = rng.choices(_KINDS, _WEIGHTS)[0]
    for _ in range(rng.randint(2, 5) if kind == "multi" else 1):
        op = rng.choice(("delete", "retype", "nonfinite", "raw", "unicode")) if kind == "multi" \
            else kind  # fmt: skip
        path = rng.choice(slots) if slots else ("_schema",)
        try:
            parent = _parent(obj, path)
        except (KeyError, IndexError, TypeError):
            continue  # an earlier mutation removed the branch
        key = path[-1]
        if op == "delete":
            if isinstance(parent, dict):
                parent.pop(key, None)
            elif isinstance(parent, list) and isinstance(key, int) and key < len(parent):
                del parent[key]
        elif op == "retype":
            _set(parent, key, rng.choice(_WRONG_VALUES))
        elif op == "nonfinite":
            _set(parent, key, rng.choice((float("nan"), float("inf"), float("-inf"))))
        elif op == "raw":
            _set(parent, key, hole(rng.choice(_RAW_TEXT)))
        elif op == "huge_list":
            n = rng.choice((1000, 3000, 10_000))
            item = rng.choice((0.0, 1.0, None, "x", [0.0] * 5))
            _set(parent, key, [item] * n)
        elif op == "tag":
            obj["_schema"] = rng.choice(_TAGS)
        elif op == "unicode":
            text = _rand_text(rng)
            _set(parent, key, hole(json.dumps(text) if rng.random() < 0.7 else '"\\ud83d"'))
        elif op == "extra":
            obj[_rand_text(rng) or "colour"] = rng.choice(_WRONG_VALUES)
        elif op == "wrap":
            _set(parent, key, rng.choice(([_get(parent, key)], {"v": _get(parent, key)})))
    try:
        text = json.dumps(obj, allow_nan=True, ensure_ascii=rng.random() < 0.5)
    except (TypeError, ValueError):  # pragma: no cover - the pools hold only JSON values
        raise
    for i, raw in enumerate(holes):
        text = text.replace(json.dumps(_HOLE.format(i), ensure_ascii=False), raw)
        text = text.replace(json.dumps(_HOLE.format(i), ensure_ascii=True), raw)
    return kind, text.encode("utf-8", "surrogatepass")


def _set(parent: Any, key: Any, value: Any) -> None:
    if isinstance(parent, dict) or (
        isinstance(parent, list) and isinstance(key, int) and key < len(parent)
    ):
        parent[key] = value


def _get(parent: Any, key: Any) -> Any:
    try:
        return parent[key]
    except (KeyError, IndexError, TypeError):
        return None


def cases(cls: type[m.Message], seed: int) -> Iterator[tuple[str, bytes]]:
    """CASES_PER_TYPE (kind, payload) cases for ``cls``, reproducible from ``seed``."""
    rng = random.Random(seed)
    seeds = [valid_payload(cls, rng) for _ in range(40)]
    n = 0
    while n < CASES_PER_TYPE:
        base = rng.choice(seeds)
        r = rng.random()
        if r < 0.12:
            kind, data = "bytes", rng.randbytes(rng.randint(0, 80))
        elif r < 0.17:
            # bytes that look like JSON: structural tokens and fragments of a real payload
            toks = [b"{", b"}", b"[", b"]", b",", b":", b'"', b"\\", b"1", b"-", b"e", b"null",
                    b"true", b"NaN", b"\xff", b"\xc3", base[: rng.randint(0, 20)]]  # fmt: skip
            kind, data = "tokens", b"".join(rng.choice(toks) for _ in range(rng.randint(1, 30)))
        elif r < 0.35:
            kind, data = "truncated", base[: rng.randrange(len(base))]
        elif r < 0.42:
            b = bytearray(base)
            for _ in range(rng.randint(1, 4)):
                b[rng.randrange(len(b))] = rng.randrange(256)
            kind, data = "flipped", bytes(b)
        elif r < 0.45:
            kind, data = "valid", base
        else:
            kind, data = mutate(json.loads(base), rng)
        n += 1
        yield kind, data


# ---------------------------------------------------------------------------------------------
# The oracle.


class Tally:
    def __init__(self) -> None:
        self.by_kind: Counter[str] = Counter()
        self.decoded = 0
        self.rejected = 0
        self.crashes: list[str] = []

    def crash(self, what: str, kind: str, data: bytes, exc: BaseException) -> None:
        if len(self.crashes) < 20:
            self.crashes.append(f"{what} [{kind}] {type(exc).__name__}: {exc!s:.120} on "
                                f"{data[:100]!r}{'...' if len(data) > 100 else ''}")  # fmt: skip
        else:
            self.crashes.append("")


def check(cls: type[m.Message], kind: str, data: bytes, tally: Tally) -> bool | None:
    """Apply the oracle to one payload; True decoded, False refused, None crashed."""
    tally.by_kind[kind] += 1
    try:
        msg = cls.decode(data)
    except MessageError as exc:
        assert exc.schema == cls.SCHEMA and str(exc).startswith(cls.SCHEMA)
        msg = None
    except Exception as exc:
        tally.crash(f"{cls.__name__}.decode", kind, data, exc)
        return None
    try:
        other: m.Message | None = m.decode_any(data)
    except MessageError:
        other = None
    except Exception as exc:
        tally.crash("decode_any", kind, data, exc)
        return None
    try:
        tag = m.peek_schema(data)
        assert tag is None or isinstance(tag, str)
    except Exception as exc:
        tally.crash("peek_schema", kind, data, exc)
        return None
    if msg is None:
        tally.rejected += 1
        return False
    try:
        blob = msg.encode()
        again = cls.decode(blob)
    except Exception as exc:
        tally.crash(f"{cls.__name__} re-encode/decode", kind, data, exc)
        return None
    assert again == msg and repr(again) == repr(msg), (kind, data[:200])
    assert again.encode() == blob
    if other is not None:
        # decode_any picks the class by the tag; on this type's payload it is the same message
        assert type(other) is cls and other == msg, (kind, data[:200])
    tally.decoded += 1
    return True


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.SCHEMA)
def test_decoder_fuzz(cls: type[m.Message]) -> None:
    tally = Tally()
    seed = sum(cls.SCHEMA.encode())  # fixed per type: the same cases on every run
    t0 = time.perf_counter()
    for kind, data in cases(cls, seed):
        check(cls, kind, data, tally)
    elapsed = time.perf_counter() - t0
    total = sum(tally.by_kind.values())
    assert total >= CASES_PER_TYPE, f"only {total} cases ran"
    shown = "\n".join(filter(None, tally.crashes))
    assert not tally.crashes, f"{len(tally.crashes)} crash(es) of {total} cases:\n{shown}"
    assert tally.decoded + tally.rejected == total
    # The generator is not degenerate: both outcomes and every kind of damage occur.
    assert tally.decoded >= 0.02 * total and tally.rejected >= 0.5 * total, tally.by_kind
    for kind in (
        "bytes",
        "tokens",
        "truncated",
        "flipped",
        "valid",
        "delete",
        "retype",
        "nonfinite",
        "raw",
        "huge_list",
        "tag",
        "unicode",
        "extra",
        "wrap",
        "multi",
    ):
        assert tally.by_kind[kind] > 0, kind
    print(f"{cls.SCHEMA}: {total} cases ({tally.decoded} decoded, {tally.rejected} refused) "
          f"in {elapsed:.2f} s; {dict(tally.by_kind)}")  # fmt: skip


def test_every_prefix_of_a_payload_of_each_type() -> None:
    """Each truncation of one large payload per type, byte by byte (multi-byte UTF-8 cut)."""
    tally = Tally()
    rng = random.Random(7)
    for cls in ALL:
        blob = max((valid_payload(cls, rng) for _ in range(8)), key=len)
        for k in range(len(blob)):
            assert check(cls, "prefix", blob[:k], tally) is not True or k == len(blob)
    assert not tally.crashes, "\n".join(filter(None, tally.crashes))
    assert tally.by_kind["prefix"] > 2000


# Arbitrary JSON documents (hypothesis, derandomized): any shape at any depth, with or without
# a valid tag.
_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                max_size=4),
    max_leaves=12,
)  # fmt: skip


@settings(max_examples=600, derandomize=True, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
@given(cls=st.sampled_from(ALL), body=st.dictionaries(st.text(max_size=10), _json, max_size=6),
       tagged=st.booleans())  # fmt: skip
def test_arbitrary_json_objects(cls: type[m.Message], body: dict[str, Any], tagged: bool) -> None:
    if tagged:
        body["_schema"] = cls.schema_tag()
    data = json.dumps(body, allow_nan=True).encode("utf-8", "surrogatepass")
    tally = Tally()
    check(cls, "json", data, tally)
    assert not tally.crashes, tally.crashes


# ---------------------------------------------------------------------------------------------
# The transport Subscriber over a real Zenoh session.


def test_subscriber_counts_garbage_as_drops_and_never_raises(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    escaped: list[str] = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: escaped.append(repr(u.exc_value)))
    monkeypatch.setattr(threading, "excepthook", lambda a: escaped.append(repr(a.exc_value)))
    rng = random.Random(11)
    payloads: list[bytes] = [data for i, (_, data) in enumerate(cases(m.Pose, 3)) if i < 400]
    payloads += [
        b"[" * 100_000,  # deep nesting (was RecursionError)
        m.Pose(0.0, 0, 0, 0, 0, 0, 0, 0).encode().replace(b'"x_m":0.0', b'"x_m":' + b"9" * 400),
        m.Pose(0.0, 0, 0, 0, 0, 0, 0, 0).encode().replace(b"world", b"\\ud800"),
        rng.randbytes(5000),
        b"",
    ]
    expected_ok = []
    for data in payloads:
        with contextlib.suppress(MessageError):
            expected_ok.append(m.Pose.decode(data))
    n_bad = len(payloads) - len(expected_ok)
    assert n_bad > 300 and len(expected_ok) > 10
    port = free_port()
    cfg = tr.loopback_config(rendezvous=[f"tcp/127.0.0.1:{port}"])
    key = topics.key("fz", "pose")
    counters = tr._Counters()
    sentinel = m.Pose(stamp_s=1.0, seq=0, tick=-9, x_m=0, y_m=0, theta_rad=0, v_m_s=0, w_rad_s=0)
    with tr.open_session(cfg) as session:
        sub = tr.Subscriber(session, key, m.Pose, counters, "pose", queue_size=10_000)
        try:
            for data in payloads:
                session.put(key, data)
            session.put(key, sentinel.encode())
            sub.wait_for(lambda p: p.tick == -9, timeout_s=20.0)
            _wait(lambda: counters.dropped["pose"] + counters.received["pose"] >= len(payloads) + 1)
            got = sub.drain()
        finally:
            sub.close()
    assert escaped == []
    assert counters.dropped["pose"] == n_bad
    assert counters.received["pose"] == len(expected_ok) + 1
    assert got == [*expected_ok, sentinel]  # order kept, nothing valid lost
    assert sum(counters.drop_reasons.values()) == n_bad
    assert all(r.startswith("pose: bad ") for r in counters.drop_reasons)
    assert sub.last_error is not None and sub.last_error.startswith("lcnav.Pose")


def _wait(cond: Callable[[], bool], timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "subscriber did not account for every sample"
        time.sleep(0.01)
