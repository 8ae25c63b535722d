"""Any scenario input either runs or is refused cleanly: hypothesis over the scenario loader.

Inputs: random scenes written as YAML or JSON (arenas, robots, targets, sensors, navigator
fields, 0-5 obstacles of every kind with motions), some of their numbers replaced by extreme
values (1e300, 1e-300, NaN, inf, 10**400, 1e8, strings, nulls); mutations of every shipped
scenario; the default scenario's number literals rewritten in YAML 1.1, YAML 1.2 and JSON
spellings. Everything is derandomized.

Oracle: `load_scenario` raises `LcnavInputError` naming the file, or returns a Scenario that
passes `validate_scenario`, starts clear of every obstacle (the simulator's own clearance at
t = 0 is positive) and runs: `run_one` (random scenes: truth or estimated perception), its
timeout cut to 12 ticks, ends reached, collision or timeout, with a finite pose and finite
commands on every tick. Never another exception, a
NaN, or a hang (an example that takes a minute fails).

Also: the random generator's scenarios and every shipped scenario pass the validation.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import re
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from lcnav_core.errors import LcnavInputError
from lcnav_core.navigator import NavigatorParams
from lcnav_core.scenario import (
    GeneratorParams,
    load_scenario,
    parse_scenario_text,
    random_scenario,
    shipped_scenarios,
    validate_scenario,
)
from lcnav_core.sim import run_one

SHORT_TICKS = 12
HANG_S = 60  # far beyond any example's cost (a loaded 2-core machine included)
FUZZ = settings(max_examples=120, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow,
                                       HealthCheck.function_scoped_fixture])

EXTREMES: list[Any] = [1e300, -1e300, 1e30, 1e9, 10**8, 10**400, float("nan"), float("inf"),
                       float("-inf"), 1e-300, 5e-324, 0, 0.0, -1, -1e-3, 2**63, "1e-3", None,
                       [], {}, True, "nan"]


@contextmanager
def no_hang(what: str) -> Iterator[None]:
    def alarm(signum: int, frame: Any) -> None:
        raise AssertionError(f"{what} did not finish in {HANG_S} s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(HANG_S)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def runs_or_refused(path: Path, perception: str = "truth") -> str:
    """The oracle; "refused" or the run's outcome."""
    with no_hang(f"loading and running {path.read_text('utf-8', 'replace')[:300]!r}"):
        try:
            s = load_scenario(path)
        except LcnavInputError as exc:
            assert str(exc).startswith(f"{path}: "), exc
            event("refused")
            return "refused"
        assert validate_scenario(s, str(path)) is s
        short = dataclasses.replace(s, timeout_s=min(s.timeout_s, SHORT_TICKS * s.navigator.dt_s))
        result = run_one(short, seed=0, perception=perception)
    assert result.outcome in ("reached", "collision", "timeout"), result.outcome
    assert all(map(math.isfinite, result.final_pose)), result.final_pose
    trace = result.trace
    assert trace is not None
    if not trace["t_s"]:  # no tick taken: the start is already within the target's radius
        assert result.outcome == "reached", result.outcome
    for key in ("x_m", "y_m", "theta_rad", "v", "w"):
        values = np.asarray(trace[key], dtype=np.float64)
        assert len(values) == len(trace["t_s"]) and np.all(np.isfinite(values)), (key, values)
    if trace["t_s"]:
        assert trace["clearance_m"][0] > 0.0, "accepted a robot that starts in contact"
    event(f"ran: {result.outcome}")
    return result.outcome


def write(tmp_path: Path, data: Any, as_json: bool) -> Path:
    path = tmp_path / ("scene.json" if as_json else "scene.yaml")
    if as_json:  # NaN and infinities become the non-JSON tokens NaN, Infinity: refused too
        path.write_text(json.dumps(data, allow_nan=True), "utf-8")
    else:
        path.write_text(yaml.safe_dump(data, allow_unicode=True), "utf-8")
    return path


def _leaves(obj: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out: list[tuple[Any, ...]] = []
    items = (obj.items() if isinstance(obj, dict)
             else enumerate(obj) if isinstance(obj, list) else ())
    for k, v in items:
        out.append((*path, k))
        out += _leaves(v, (*path, k))
    return out


def corrupt(data: Any, picks: list[tuple[int, Any]]) -> Any:
    """`data` with the leaves (or branches) chosen by index replaced by the given values."""
    d = copy.deepcopy(data)
    for index, value in picks:
        paths = _leaves(d)
        if not paths:
            return value
        path = paths[index % len(paths)]
        parent = d
        for k in path[:-1]:
            parent = parent[k]
        parent[path[-1]] = copy.deepcopy(value)
    return d


# -- random scenes ----------------------------------------------------------------------------

def _between(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def scenes(draw: st.DrawFn) -> dict[str, Any]:
    x0, y0 = draw(_between(-50, 50)), draw(_between(-50, 50))
    w, h = draw(_between(2, 40)), draw(_between(2, 40))

    def point() -> list[float]:  # in the arena (the corruptions and mutations move it out)
        return [draw(_between(x0, x0 + w)), draw(_between(y0, y0 + h))]

    rx, ry = point()
    robot: dict[str, Any] = {"x_m": rx, "y_m": ry, "theta_rad": draw(_between(-4, 4)),
                             "radius_m": draw(_between(0.05, 0.8)),
                             "v_max_m_s": draw(_between(0.1, 4)),
                             "w_max_rad_s": draw(_between(0.2, 4))}
    if draw(st.booleans()):
        robot.update(kind="ackermann", r_min_m=draw(_between(0.1, 3)))
    for name in draw(st.sets(st.sampled_from(("accel_max_m_s2", "decel_max_m_s2",
                                               "alpha_max_rad_s2")))):
        robot[name] = draw(_between(0, 10))
    tx, ty = point()
    data: dict[str, Any] = {
        "name": draw(st.text(max_size=8)), "arena": [x0, y0, x0 + w, y0 + h],
        "timeout_s": draw(_between(0.1, 300)), "robot": robot,
        "target": {"x_m": tx, "y_m": ty, "radius_m": draw(_between(0.05, 1))},
    }
    if draw(st.booleans()):
        data["sensor"] = {"beams": draw(st.integers(1, 128)),
                          "range_max_m": draw(_between(0.5, 8)),
                          "sigma_m": draw(_between(0, 0.1)),
                          "fov_rad": draw(_between(0.1, 2 * math.pi)),
                          "dropout": draw(_between(0, 0.5))}
    if draw(st.booleans()):
        data["navigator"] = draw(navigator_fields())
    data["obstacles"] = [draw(obstacles(x0, y0, w, h)) for _ in range(draw(st.integers(0, 5)))]
    return data


@st.composite
def navigator_fields(draw: st.DrawFn) -> dict[str, Any]:
    out: dict[str, Any] = {}
    fields = {f.name: f for f in dataclasses.fields(NavigatorParams)}
    for name in draw(st.sets(st.sampled_from(sorted(fields)), max_size=3)):
        default = fields[name].default
        if isinstance(default, bool):
            out[name] = draw(st.booleans())
        elif isinstance(default, str):
            out[name] = draw(st.sampled_from(("lcnav", "paper", "elliptic", "deepest",
                                              "avoided", "unicycle", "ackermann")))
        else:
            out[name] = draw(st.sampled_from((0.0, 0.5, 1.0, 2.0))) * float(default) \
                + draw(_between(0, 0.2))
    return out


@st.composite
def obstacles(draw: st.DrawFn, x0: float, y0: float, w: float, h: float) -> dict[str, Any]:
    cx, cy = draw(_between(x0, x0 + w)), draw(_between(y0, y0 + h))
    kind = draw(st.sampled_from(("ellipse", "circle", "rectangle", "polygon")))
    if kind == "ellipse":
        shape: dict[str, Any] = {"x_m": cx, "y_m": cy, "a_m": draw(_between(0.05, 3)),
                                 "b_m": draw(_between(0.05, 3)),
                                 "omega_rad": draw(_between(-4, 4))}
    elif kind == "circle":
        shape = {"x_m": cx, "y_m": cy, "radius_m": draw(_between(0.05, 2))}
    elif kind == "rectangle":
        shape = {"x_m": cx, "y_m": cy, "length_m": draw(_between(0.05, 6)),
                 "width_m": draw(_between(0.05, 2)), "angle_rad": draw(_between(-4, 4))}
    else:  # a star-shaped polygon round (cx, cy): vertices at increasing angles
        n = draw(st.integers(3, 7))
        shape = {"vertices": [[cx + r * math.cos(2 * math.pi * i / n),
                               cy + r * math.sin(2 * math.pi * i / n)]
                              for i, r in enumerate(draw(st.lists(_between(0.1, 2.5),
                                                                  min_size=n, max_size=n)))]}
    item: dict[str, Any] = {kind: shape}
    motion = draw(st.sampled_from(("static", "velocity", "waypoints")))
    if motion == "velocity":
        item["motion"] = {"velocity_m_s": [draw(_between(-1, 1)), draw(_between(-1, 1))]}
    elif motion == "waypoints":
        item["motion"] = {"waypoints": draw(st.lists(st.lists(_between(-3, 3), min_size=2,
                                                              max_size=2),
                                                     min_size=2, max_size=4)),
                          "speed_m_s": draw(_between(0.05, 1))}
    return item


_picks = st.lists(st.tuples(st.integers(0, 10**6), st.sampled_from(EXTREMES)), max_size=2)


@FUZZ
@given(scene=scenes(), picks=_picks, as_json=st.booleans(),
       perception=st.sampled_from(("truth", "estimated")))
def test_random_scenes_run_or_are_refused(scene: dict[str, Any], picks: list[tuple[int, Any]],
                                          as_json: bool, perception: str,
                                          tmp_path: Path) -> None:
    runs_or_refused(write(tmp_path, corrupt(scene, picks), as_json), perception)


# -- mutations of the shipped scenarios ------------------------------------------------------

SHIPPED = {name: parse_scenario_text(
    (resources.files("lcnav_core") / "scenarios" / f"{name}.yaml").read_text("utf-8"), name)
    for name in shipped_scenarios()}


def _scaled(data: Any, picks: list[tuple[int, float]]) -> Any:
    """`data` with numeric leaves chosen by index multiplied by the given factors."""
    d = copy.deepcopy(data)
    numeric = [p for p in _leaves(d) if _is_number(_get(d, p))]
    for index, factor in picks:
        if numeric:
            path = numeric[index % len(numeric)]
            parent = _get(d, path[:-1])
            parent[path[-1]] = parent[path[-1]] * factor
    return d


def _get(d: Any, path: tuple[Any, ...]) -> Any:
    for k in path:
        d = d[k]
    return d


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


@FUZZ
@given(name=st.sampled_from(sorted(SHIPPED)),
       scale=st.lists(st.tuples(st.integers(0, 10**6),
                                st.sampled_from((0.0, -1.0, 0.5, 1.5, 3.0, 10.0, 1e-3, 1e3,
                                                 1e300, 1e-300))), max_size=3),
       picks=_picks, as_json=st.booleans())
def test_mutated_shipped_scenarios_run_or_are_refused(name: str, scale: list[tuple[int, float]],
                                                      picks: list[tuple[int, Any]],
                                                      as_json: bool, tmp_path: Path) -> None:
    runs_or_refused(write(tmp_path, corrupt(_scaled(SHIPPED[name], scale), picks), as_json))


# -- number literals as people write them -----------------------------------------------------

DEFAULT_TEXT = (resources.files("lcnav_core") / "scenarios" / "default.yaml").read_text("utf-8")
NUMBER = re.compile(r"(?<=[\s\[,:])-?[0-9]+(?:\.[0-9]+)?(?=[\s\],}])")
LITERALS = st.from_regex(
    r"[-+]?(?:[0-9]{1,4}(?:\.[0-9]{0,3})?(?:[eE][-+]?[0-9]{1,3})?|\.[0-9]{1,3}"
    r"|0x[0-9a-fA-F]{1,3}|0o[0-7]{1,3}|[0-9]{1,2}_[0-9]{1,2}|[0-9]{1,2}:[0-9]{2}|\.inf|\.nan)",
    fullmatch=True)


@FUZZ
@given(index=st.integers(0, 10**6), literal=LITERALS)
def test_number_literals_run_or_are_refused(index: int, literal: str, tmp_path: Path) -> None:
    spots = list(NUMBER.finditer(DEFAULT_TEXT.split("obstacles:")[0]))  # robot, target, ...
    spot = spots[index % len(spots)]
    path = tmp_path / "literal.yaml"
    path.write_text(DEFAULT_TEXT[:spot.start()] + literal + DEFAULT_TEXT[spot.end():], "utf-8")
    runs_or_refused(path)


# -- what must be accepted --------------------------------------------------------------------

@pytest.mark.parametrize(("kinds", "seeds"), [
    (("ellipse",), 200),  # SPEC's protocol
    (("ellipse", "circle", "rectangle", "polygon", "wall"), 40),  # fitting polygons is slower
])
def test_random_generator_scenarios_pass_the_validation(kinds: tuple[str, ...],
                                                        seeds: int) -> None:
    gen = GeneratorParams(kinds=kinds)
    for seed in range(seeds):
        s = random_scenario(np.random.default_rng(seed), gen)
        assert validate_scenario(s, f"seed {seed}") is s


def test_shipped_scenarios_pass_the_validation() -> None:
    for name in shipped_scenarios():
        s = load_scenario(name)
        assert validate_scenario(s, name) is s
