"""Malformed scenario files: only LcnavInputError, naming the file and the field.

Inputs: mutations of the shipped default scenario (keys deleted, renamed, retyped; negative,
zero, huge, NaN and infinite numbers; strings for numbers; nested garbage), damaged YAML text
(truncated, bytes flipped, not UTF-8, deep nesting, aliases), and hypothesis-generated YAML
documents. Everything is seeded (``random.Random``; hypothesis ``derandomize=True``).

Oracles: ``scenario_from_mapping`` / ``load_scenario`` either return a Scenario whose geometry
is finite (ellipses with A >= B > 0, finite start, target and arena) or raise
``LcnavInputError`` whose message names the source (file path) and, for a mutation of one
field, that field (one of the keys on its path); no other exception type, ever.
"""

from __future__ import annotations

import copy
import math
import random
import re
from collections import Counter
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lcnav_core import scenario as sc
from lcnav_core.errors import LcnavInputError
from lcnav_core.scenario import Scenario, load_scenario, scenario_from_mapping

DEFAULT_TEXT = (resources.files("lcnav_core") / "scenarios" / "default.yaml").read_text("utf-8")
DEFAULT = yaml.safe_load(DEFAULT_TEXT)
MUTATIONS = 1000
TEXT_CASES = 400
FILE_CASES = 150


@pytest.fixture(autouse=True)
def _memo_enclosing_ellipse(monkeypatch: pytest.MonkeyPatch) -> None:
    """Memoise the (pure, ~0.1 s) enclosing ellipse by vertex bytes: an unchanged polygon of
    the default scenario is then solved once, not once per mutation. Same results."""
    inner = sc.enclosing_ellipse
    memo: dict[bytes, np.ndarray] = {}

    def cached(verts: np.ndarray) -> np.ndarray:
        key = np.ascontiguousarray(verts, dtype=np.float64).tobytes()
        if key not in memo:
            memo[key] = inner(verts)
        return memo[key].copy()

    monkeypatch.setattr(sc, "enclosing_ellipse", cached)


_BAD_VALUES: list[Any] = [
    None,
    "",
    "abc",
    "1.0",
    "nan",
    "-1",
    True,
    False,
    0,
    -1,
    0.0,
    -0.0,
    -1.5,
    1e-320,
    1e308,
    -1e308,
    10**400,
    -(10**400),
    2**63,
    float("nan"),
    float("inf"),
    float("-inf"),
    [],
    {},
    [1, 2],
    [[1, 2]],
    {"a": 1},
    {"x_m": None},
    [[[[[]]]]],
    {"a": {"b": {"c": [1, {"d": None}]}}},
    "日本",
    [float("nan")] * 5,
    [0] * 4,
    [0, 0, -1, -1],
    ["a", "b", "c", "d"],
]


def _paths(obj: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.append((*path, k))
            out += _paths(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out.append((*path, i))
            out += _paths(v, (*path, i))
    return out


def _typo(key: str, rng: random.Random) -> str:
    ops = [
        lambda s: s + rng.choice("sx_"),
        lambda s: s[:-1],
        lambda s: s.upper(),
        lambda s: s.replace("_", "-"),
        lambda s: s[1:] + s[0],
        lambda s: "",
    ]
    new = rng.choice(ops)(key)
    return new if new != key else key + "_"


def mutate(rng: random.Random) -> tuple[str, dict[str, Any], list[str]]:
    """A mutated copy of the default scenario: (kind, mapping, tokens naming the field)."""
    d = copy.deepcopy(DEFAULT)
    paths = _paths(d)
    kind = rng.choice(("delete", "rename", "retype", "negate", "scale", "garbage", "multi"))
    tokens: list[str] = []
    for _ in range(rng.randint(2, 4) if kind == "multi" else 1):
        op = kind if kind != "multi" else rng.choice(("delete", "rename", "retype", "negate"))
        path = rng.choice(paths)
        try:
            parent = d
            for k in path[:-1]:
                parent = parent[k]
            value = parent[path[-1]]
        except (KeyError, IndexError, TypeError):
            continue  # an earlier mutation removed or retyped that branch
        key = path[-1]
        tokens += [str(k) for k in path if isinstance(k, str)]
        tokens += [f"obstacles[{k}]" for k in path[1:2] if path[0] == "obstacles"]
        if op == "delete":
            del parent[key]
        elif op == "rename" and isinstance(parent, dict):
            new = _typo(str(key), rng)
            parent[new] = parent.pop(key)
            tokens.append(new)
        elif op == "retype":
            parent[key] = copy.deepcopy(rng.choice(_BAD_VALUES))
        elif op == "negate" and isinstance(value, (int, float)) and not isinstance(value, bool):
            parent[key] = rng.choice((-value, 0, -abs(value) - 1.0, value * 1e300))
        elif op == "scale" and isinstance(value, (int, float)) and not isinstance(value, bool):
            parent[key] = value * rng.choice((0.0, -1.0, 1e-300, 1e300, float("nan")))
        elif op == "garbage":
            parent[key] = _garbage(rng, 4)
    return kind, d, tokens


def _garbage(rng: random.Random, depth: int) -> Any:
    r = rng.random()
    if depth == 0 or r < 0.3:
        return copy.deepcopy(rng.choice(_BAD_VALUES))
    if r < 0.65:
        return [_garbage(rng, depth - 1) for _ in range(rng.randint(0, 4))]
    return {
        rng.choice(("x_m", "a", "", "circle", "motion", 1, None)): _garbage(rng, depth - 1)
        for _ in range(rng.randint(0, 4))
    }


# ---------------------------------------------------------------------------------------------
# The oracle.


class Tally:
    def __init__(self) -> None:
        self.kinds: Counter[str] = Counter()
        self.accepted = 0
        self.refused = 0
        self.failures: list[str] = []

    def fail(self, text: str) -> None:
        if len(self.failures) < 15:
            self.failures.append(text)
        else:
            self.failures.append("")

    def assert_clean(self, at_least: int) -> None:
        shown = "\n".join(filter(None, self.failures))
        assert not self.failures, f"{len(self.failures)} failure(s):\n{shown}"
        assert sum(self.kinds.values()) >= at_least


def _finite_scenario(s: Scenario) -> str | None:
    if not all(map(math.isfinite, (*s.start, *s.target, *s.arena))):
        return f"non-finite start/target/arena {s.start} {s.target} {s.arena}"
    for o in s.obstacles:
        e = np.asarray(o.ellipse)
        if not (np.all(np.isfinite(e)) and e[2] >= e[3] > 0):
            return f"obstacle {o.id} has ellipse {o.ellipse}"
        if o.vertices and not np.all(np.isfinite(np.asarray(o.vertices))):
            return f"obstacle {o.id} has non-finite vertices"
    return None


def check(kind: str, run: Any, source: str, tokens: list[str], tally: Tally, what: Any) -> None:
    tally.kinds[kind] += 1
    try:
        s = run()
    except LcnavInputError as exc:
        tally.refused += 1
        text = str(exc)
        if source not in text:
            tally.fail(f"[{kind}] message does not name {source!r}: {text}")
        elif tokens and not any(re.search(rf"\b{re.escape(t)}\b", text) for t in tokens if t):
            tally.fail(f"[{kind}] message names none of {tokens}: {text}")
        return
    except Exception as exc:
        tally.fail(f"[{kind}] {type(exc).__name__}: {exc!s:.150} on {what!r:.300}")
        return
    problem = _finite_scenario(s)
    if problem:
        tally.fail(f"[{kind}] accepted a scenario with {problem}: {what!r:.300}")
    tally.accepted += 1


def test_mutations_of_the_default_scenario() -> None:
    assert isinstance(scenario_from_mapping(DEFAULT, "default.yaml"), Scenario)  # base valid
    rng = random.Random(2024)
    tally = Tally()
    for _ in range(MUTATIONS):
        kind, d, tokens = mutate(rng)
        check(
            kind,
            lambda d=d: scenario_from_mapping(d, "mutated.yaml"),
            "mutated.yaml",
            tokens,
            tally,
            d,
        )
    tally.assert_clean(MUTATIONS)
    assert tally.refused > MUTATIONS // 2 and tally.accepted > 50, (tally.accepted, tally.kinds)


def test_mutated_files_through_load_scenario(tmp_path: Path) -> None:
    """The same mutations written as YAML files (NaN as .nan), loaded by path."""
    rng = random.Random(99)
    tally = Tally()
    path = tmp_path / "bad scenario.yaml"
    for _ in range(FILE_CASES):
        kind, d, tokens = mutate(rng)
        path.write_text(yaml.safe_dump(d, allow_unicode=rng.random() < 0.5), "utf-8")
        check(kind, lambda: load_scenario(path), str(path), tokens, tally, d)
    tally.assert_clean(FILE_CASES)


def _text_case(rng: random.Random) -> tuple[str, bytes]:
    raw = DEFAULT_TEXT.encode()
    r = rng.random()
    if r < 0.3:
        return "truncated", raw[: rng.randrange(len(raw))]
    if r < 0.5:
        b = bytearray(raw)
        for _ in range(rng.randint(1, 6)):
            b[rng.randrange(len(b))] = rng.choice(b"{}[]:,-'\"&*!|>%@`#\t\n \x00\xff0")
        return "flipped", bytes(b)
    if r < 0.6:
        return "bytes", rng.randbytes(rng.randint(0, 200))
    fixed = [
        b"",
        b"---\n",
        b"~\n",
        b"[1, 2]\n",
        b"42\n",
        b"'just a string'\n",
        b"---\na: 1\n---\nb: 2\n",
        b"\xff\xfe\x00r\x00o\x00",
        "robot: {x_m: 1, y_m: 1}\ntarget: {x_m: 2, y_m: \u00e9}\n".encode(),
        b"[" * 10_000 + b"]" * 10_000,
        b"{a: " * 3000 + b"1" + b"}" * 3000,
        b"robot: &r {x_m: 1, y_m: 1}\ntarget: *r\nobstacles: [*r, *r]\n",
        b"robot: !!python/object/apply:os.system ['true']\n",
        b"robot:\n\t- x_m: 1\n",
        b"robot: {x_m: 1, y_m: 1}\ntarget: {x_m: 5, y_m: 5}\ntimeout_s: 2001-01-01\n",
        b"robot: {x_m: 1, y_m: 1}\ntarget: {x_m: 5, y_m: 5}\narena: [0, 0, .inf, 20]\n",
        b"robot: {x_m: 1, y_m: 1}\ntarget: {x_m: 5, y_m: 5}\ntimeout_s: 1" + b"0" * 500 + b"\n",
        b"robot: {x_m: 1, y_m: 1}\ntarget: {x_m: 5, y_m: 5}\nrobot: {x_m: 2}\n",
        b"? [a, b]\n: 1\n",
        b"robot: {x_m: 1, y_m: 1\n",
        DEFAULT_TEXT.encode() + b"\n  - bad",
        DEFAULT_TEXT.replace("obstacles:", "navigator: [1, 2]\nobstacles:").encode(),
        DEFAULT_TEXT.replace("x_m: 1.5", "x_m: 1" + "0" * 400).encode(),
    ]
    return "fixed", rng.choice(fixed)


def test_damaged_yaml_text(tmp_path: Path) -> None:
    rng = random.Random(5)
    tally = Tally()
    path = tmp_path / "damaged.yaml"
    for _ in range(TEXT_CASES):
        kind, data = _text_case(rng)
        path.write_bytes(data)
        check(kind, lambda: load_scenario(path), str(path), [], tally, data)
    tally.assert_clean(TEXT_CASES)
    assert tally.kinds["fixed"] > 100


def test_missing_file_and_unknown_name_name_them(tmp_path: Path) -> None:
    with pytest.raises(LcnavInputError, match=r"nope\.yaml does not exist"):
        load_scenario(tmp_path / "nope.yaml")
    with pytest.raises(LcnavInputError, match="no scenario named 'nope'"):
        load_scenario("nope")


_yaml_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(
            st.sampled_from(
                [
                    "x_m",
                    "y_m",
                    "radius_m",
                    "a_m",
                    "b_m",
                    "vertices",
                    "circle",
                    "ellipse",
                    "motion",
                    "id",
                    "q",
                ]
            ),
            inner,
            max_size=4,
        )
    ),
    max_leaves=15,
)
_top = st.dictionaries(
    st.sampled_from(
        [
            "name",
            "arena",
            "timeout_s",
            "robot",
            "target",
            "sensor",
            "navigator",
            "obstacles",
            "robt",
        ]
    ),
    _yaml_values,
    max_size=8,
)


@settings(
    max_examples=200,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(doc=_top | _yaml_values)
def test_generated_yaml_documents(doc: Any, tmp_path: Path) -> None:
    path = tmp_path / "gen.yaml"
    path.write_text(yaml.safe_dump(doc), "utf-8")
    tally = Tally()
    check("generated", lambda: load_scenario(path), str(path), [], tally, doc)
    tally.assert_clean(1)
