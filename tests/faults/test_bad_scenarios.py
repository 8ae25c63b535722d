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
import json
import math
import os
import random
import re
import subprocess
import sys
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

REPO = Path(__file__).resolve().parents[2]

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


# ---------------------------------------------------------------------------------------------
# Issue 13, item 5: each finding, as a file a user would write. Every one of these was accepted
# (or misread) before the validation of physical ranges and placement.


def _default_with(**changes: Any) -> dict[str, Any]:
    """The default scenario with `section.key` (or top-level `key`) values replaced; the key
    `obstacles[3].circle.x_m` style is spelled `obstacles__3__circle__x_m`."""
    d = copy.deepcopy(DEFAULT)
    for path, value in changes.items():
        keys: list[Any] = [int(k) if k.isdigit() else k for k in path.split("__")]
        parent = d
        for k in keys[:-1]:
            parent = parent[k]
        parent[keys[-1]] = value
    return d


def _refusal(tmp_path: Path, data: dict[str, Any] | str) -> tuple[Path, str]:
    path = tmp_path / "bad.yaml"
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data), "utf-8")
    with pytest.raises(LcnavInputError) as info:
        load_scenario(path)
    return path, str(info.value)


# (case, changes, what the message must name, the fix it must give)
FINDINGS: list[tuple[str, dict[str, Any], str, str]] = [
    ("circle at 1e300 m", {"obstacles__3__circle__x_m": 1e300}, "obstacles[3].circle",
     "move it into the arena"),
    ("v_max 1e30 m/s", {"robot__v_max_m_s": 1e30}, "robot.v_max_m_s", "at most 100"),
    ("w_max 1e30 rad/s", {"robot__w_max_rad_s": 1e30}, "robot.w_max_rad_s", "at most 100"),
    ("timeout_s 1e9", {"timeout_s": 1e9}, "timeout_s", "at most 86400"),
    ("1e8 beams", {"sensor__beams": 10**8}, "sensor.beams", "at most 4096"),
    ("10**400 beams", {"sensor__beams": 10**400}, "sensor.beams", "at most 4096"),
    ("sensor range 1e300 m", {"sensor__range_max_m": 1e300}, "sensor.range_max_m",
     "within the arena's diagonal"),
    ("ellipse of 1e6 m", {"obstacles__0__ellipse__a_m": 1e6}, "obstacles[0].ellipse",
     "at most the arena's diagonal"),
    ("ellipse 1e-9 m thin", {"obstacles__0__ellipse__b_m": 1e-9}, "obstacles[0].ellipse",
     "at least 0.001 m thick"),
    ("robot outside the arena", {"robot__x_m": -5.0}, "robot", "move the robot inside"),
    ("target outside the arena", {"target__y_m": 25.0}, "target", "move the target inside"),
    ("target inside a circle", {"target__x_m": 13.0, "target__y_m": 12.6}, "obstacles[3]",
     "move the target out"),
    ("target inside the L-shaped wall", {"target__x_m": 6.1, "target__y_m": 13.0},
     "obstacles[5]", "move the target out"),
    ("robot overlapping a circle", {"robot__x_m": 13.0, "robot__y_m": 11.7}, "obstacles[3]",
     "move the robot or the obstacle apart"),
    ("robot inside the rectangle", {"robot__x_m": 15.6, "robot__y_m": 15.0}, "obstacles[4]",
     "move the robot or the obstacle apart"),
    ("control period of 1 microsecond", {"navigator": {"dt_s": 1e-6}}, "navigator.dt_s",
     "must be in [0.001, 1]"),
    ("a day at 1 kHz", {"navigator": {"dt_s": 1e-3}, "timeout_s": 86400}, "timeout_s",
     "shorten timeout_s or lengthen dt_s"),
    ("obstacle speeding at 1e6 m/s",
     {"obstacles__3__motion": {"velocity_m_s": [1e6, 0.0]}}, "obstacles[3].motion",
     "at most 100 m/s"),
    ("ackermann turning radius 1e9 m",
     {"robot__kind": "ackermann", "robot__r_min_m": 1e9}, "robot.r_min_m",
     "within the arena's diagonal"),
    ("braking at 1e9 m/s^2", {"robot__decel_max_m_s2": 1e9}, "robot.decel_max_m_s2",
     "at most 1000"),
    ("a denormal margin (NaN in the safety mode)", {"navigator": {"margin_m": 5e-324}},
     "navigator.margin_m", "give 0 or a value of at least 1e-09"),
]


@pytest.mark.parametrize(("changes", "field", "fix"), [f[1:] for f in FINDINGS],
                         ids=[f[0] for f in FINDINGS])
def test_absurd_or_misplaced_scenarios_are_refused(tmp_path: Path, changes: dict[str, Any],
                                                   field: str, fix: str) -> None:
    path, message = _refusal(tmp_path, _default_with(**changes))
    assert message.startswith(f"{path}: "), message
    assert field in message and fix in message, message


def test_ackermann_without_a_turning_radius_names_it(tmp_path: Path) -> None:
    _, message = _refusal(tmp_path, _default_with(robot__kind="ackermann"))
    assert "robot.r_min_m must be positive" in message, message


def test_yaml_1_2_and_json_numbers_are_numbers(tmp_path: Path) -> None:
    """`1e-3` is a number in YAML 1.2 and JSON; PyYAML's YAML 1.1 read it as a string."""
    text = (DEFAULT_TEXT.replace("sigma_m: 0.01", "sigma_m: 1e-3")
            .replace("timeout_s: 120", "timeout_s: 12e1")
            .replace("range_max_m: 4.0", "range_max_m: 4E+0"))
    path = tmp_path / "exp.yaml"
    path.write_text(text, "utf-8")
    s = load_scenario(path)
    assert (s.sensor.sigma_m, s.timeout_s, s.sensor.range_max_m) == (0.001, 120.0, 4.0)
    as_json = tmp_path / "default.json"
    as_json.write_text(json.dumps(_default_with(sensor__sigma_m=2e-3, timeout_s=1e2)), "utf-8")
    assert "2e-3" not in as_json.read_text() and "0.002" in as_json.read_text()
    as_json.write_text(as_json.read_text().replace("0.002", "2e-3").replace("100.0", "1e2"))
    s = load_scenario(as_json)
    assert (s.sensor.sigma_m, s.timeout_s) == (0.002, 100.0)
    assert s.obstacles == load_scenario("default").obstacles


def test_1e300_is_a_number_refused_for_its_range(tmp_path: Path) -> None:
    """Read as a number, then refused for what it is (not "expected a number")."""
    _, message = _refusal(tmp_path, DEFAULT_TEXT.replace("x_m: 13.0", "x_m: 1e300"))
    assert "expected a number" not in message and "obstacles[3].circle" in message, message
    assert "outside the arena" in message, message


def test_yaml_1_1_only_numbers_are_not_numbers(tmp_path: Path) -> None:
    """YAML 1.1's sexagesimal `1:30` (90) and `1_0` (10) are strings in YAML 1.2: the field
    that wanted a number says so; `010` is ten, not octal eight."""
    for literal in ("1:30", "1_0"):
        _, message = _refusal(tmp_path, DEFAULT_TEXT.replace("timeout_s: 120",
                                                             f"timeout_s: {literal}"))
        assert "timeout_s" in message and "positive number" in message, message
    path = tmp_path / "octal.yaml"
    path.write_text(DEFAULT_TEXT.replace("timeout_s: 120", "timeout_s: 010"), "utf-8")
    assert load_scenario(path).timeout_s == 10.0


def _lcnav(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "lcnav.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("command", ["sim", "up"])
def test_cli_prints_the_error_and_exits_2(tmp_path: Path, command: str) -> None:
    """`lcnav sim|up bad.yaml`: one line on stderr naming the file, the field and the fix;
    exit 2; no traceback (1e8 beams used to end in a MemoryError)."""
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(_default_with(sensor__beams=10**8)), "utf-8")
    done = _lcnav(command, str(bad), "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert "Traceback" not in done.stderr + done.stdout
    assert done.stderr.strip() == (f"lcnav: error: {bad}: sensor.beams is 100000000; it is a "
                                   "number of beams, so at most 4096 (give a value in [0, 4096])")
    assert not (tmp_path / "out" / "result.json").exists()


def test_oversized_inputs_are_refused_before_any_work(tmp_path: Path) -> None:
    """A 17 MB file, 1001 obstacles, a polygon of 1e5 vertices: refused by their size (the
    enclosing ellipse of 1e5 vertices would iterate for minutes)."""
    huge = tmp_path / "huge.yaml"
    with huge.open("wb") as f:
        f.truncate(17 * 1024 * 1024)  # sparse: no disk used
    with pytest.raises(LcnavInputError, match=r"huge\.yaml: 17825792 bytes; a scenario file is at "
                                              r"most 16777216 bytes"):
        load_scenario(huge)
    many = _default_with(obstacles=[{"circle": {"x_m": 10, "y_m": 10, "radius_m": 0.1}}] * 1001)
    _, message = _refusal(tmp_path, many)
    assert "obstacles has 1001 entries; at most 1000" in message, message
    ring = [[10 + 5 * math.cos(t), 10 + 5 * math.sin(t)]
            for t in np.linspace(0, 2 * math.pi, 100_000, endpoint=False)]
    d = _default_with(obstacles=[{"polygon": {"vertices": ring}}])
    with pytest.raises(LcnavInputError, match=r"obstacles\[0\]\.polygon\.vertices: 100000 points; "
                                              "at most 1000"):
        scenario_from_mapping(d, "ring.yaml")
