"""Scenario files (named errors) and the random generator of SPEC §4."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lcnav_core.errors import LcnavInputError
from lcnav_core.geometry import ellipse_level
from lcnav_core.navigator import NavigatorParams, influence_ellipses
from lcnav_core.scenario import (
    GeneratorParams,
    load_scenario,
    random_scenario,
    scenario_from_mapping,
    scenario_to_mapping,
    shipped_scenarios,
)

GOOD: dict[str, Any] = {
    "name": "t",
    "robot": {"x_m": 0.0, "y_m": 0.0, "theta_rad": 0.0},
    "target": {"x_m": 10.0, "y_m": 0.0},
    "obstacles": [{"ellipse": {"x_m": 5, "y_m": 0, "a_m": 1.0, "b_m": 0.5}}],
}


def edited(path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    """GOOD with the item at `path` set to `value` (or deleted when value is ...)."""
    data = copy.deepcopy(GOOD)
    node = data
    for key in path[:-1]:
        node = node[key]
    if value is ...:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


def test_good_mapping_loads() -> None:
    s = scenario_from_mapping(GOOD, "t.yaml")
    assert s.start == (0.0, 0.0, 0.0) and s.target == (10.0, 0.0, 0.2)
    assert s.obstacles[0].ellipse == (5.0, 0.0, 1.0, 0.5, 0.0)


@pytest.mark.parametrize(("data", "fragments"), [
    ({**GOOD, "robt": {}}, ["t.yaml", "unknown key 'robt'", "did you mean 'robot'"]),
    (edited(("robot", "radus_m"), 0.3), ["robot", "'radus_m'", "did you mean 'radius_m'"]),
    ({**GOOD, "navigator": {"k_p": 4.0}}, ["navigator", "'k_p'", "did you mean"]),
    (edited(("robot",), ...), ["t.yaml", "missing 'robot'"]),
    (edited(("target", "y_m"), ...), ["target", "missing y_m"]),
    (edited(("obstacles", 0, "ellipse", "a_m"), -1.0), ["obstacles[0].ellipse", "a_m"]),
    ({**GOOD, "obstacles": [{"circle": {"x_m": 0, "y_m": 3, "radius_m": -0.5}}]},
     ["obstacles[0].circle", "radius_m must be positive"]),
    (edited(("robot", "x_m"), "abc"), ["robot.x_m", "expected a number", "'abc'"]),
    (edited(("obstacles", 0, "ellipse", "b_m"), [1]), ["obstacles[0].ellipse.b_m",
                                                       "expected a number"]),
    ({**GOOD, "obstacles": [{"polygon": {"vertices": [[0, 0], [1, 0]]}}]},
     ["obstacles[0].polygon", "at least 3 vertices"]),
    ({**GOOD, "obstacles": [{"triangle": {"x_m": 0}}]},
     ["obstacles[0]", "exactly one shape", "triangle"]),
    ({**GOOD, "obstacles": [{"circle": {"x_m": 0, "y_m": 3, "radius_m": 0.5},
                             "motion": {"velocity_m_s": [1, 0], "waypoints": [[0, 0], [1, 1]]}}]},
     ["obstacles[0].motion", "not both"]),
    ({**GOOD, "timeout_s": -3}, ["timeout_s"]),
    ({**GOOD, "navigator": {"k_p_1_s": -1.0}}, ["navigator.k_p_1_s", "positive"]),
])
def test_bad_scenarios_name_the_field(data: dict[str, Any], fragments: list[str]) -> None:
    with pytest.raises(LcnavInputError) as info:
        scenario_from_mapping(data, "t.yaml")
    for fragment in fragments:
        assert fragment in str(info.value)


def test_bad_yaml_and_missing_file(tmp_path: Path) -> None:
    bad = tmp_path / "broken.yaml"
    bad.write_text("robot: {x_m: 1, y_m: [\n", encoding="utf-8")
    with pytest.raises(LcnavInputError, match="not valid YAML") as info:
        load_scenario(bad)
    assert str(bad) in str(info.value)
    with pytest.raises(LcnavInputError, match="does not exist"):
        load_scenario(tmp_path / "nope.yaml")
    with pytest.raises(LcnavInputError, match=r"no scenario named 'nope'.*default"):
        load_scenario("nope")
    nonmap = tmp_path / "list.yaml"
    nonmap.write_text("- 1\n- 2\n", encoding="utf-8")
    with pytest.raises(LcnavInputError, match="mapping"):
        load_scenario(nonmap)


def test_shipped_scenarios_load_and_round_trip() -> None:
    assert "default" in shipped_scenarios()
    s = load_scenario("default")
    assert {o.kind for o in s.obstacles} == {"ellipse", "circle", "rectangle", "polygon"}
    again = scenario_from_mapping(scenario_to_mapping(s), "default.yaml")
    assert again.start == s.start and again.target == s.target
    assert again.navigator == s.navigator and again.robot == s.robot
    for a, b in zip(again.obstacles, s.obstacles, strict=True):
        np.testing.assert_allclose(a.ellipse, b.ellipse, atol=1e-9)
        assert a.vertices == b.vertices


# -- the random generator ------------------------------------------------------------------


def dense_boundary(e: tuple[float, ...], n: int = 4000) -> np.ndarray:
    h, k, a, b, om = e
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    c, s = math.cos(om), math.sin(om)
    x, y = a * np.cos(t), b * np.sin(t)
    return np.stack([h + c * x - s * y, k + s * x + c * y], axis=-1)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_scenario_respects_spec(seed: int) -> None:
    gen = GeneratorParams()
    nav = NavigatorParams()
    s = random_scenario(np.random.default_rng(seed), gen, nav)
    assert len(s.obstacles) == 10
    start, target = np.array(s.start[:2]), np.array(s.target[:2])
    assert np.all(np.abs(start - 1.5) <= 1.0)  # opposite corners, within the jitter
    assert np.all(np.abs(target - 18.5) <= 1.0)
    assert -math.pi <= s.start[2] <= math.pi
    for o in s.obstacles:
        h, k, a, b, _ = o.ellipse
        assert 0.4 <= a <= 1.5 and 0.2 <= b <= a
        assert 0.0 <= h <= 20.0 and 0.0 <= k <= 20.0
        ei = influence_ellipses(np.array(o.ellipse), nav)
        assert np.all(ellipse_level(np.stack([start, target]), ei) > 1.0)
    # No two obstacles overlap: checked on 4000 boundary points each, and centres.
    for i, o1 in enumerate(s.obstacles):
        for o2 in s.obstacles[i + 1:]:
            e1, e2 = np.array(o1.ellipse), np.array(o2.ellipse)
            assert np.all(ellipse_level(dense_boundary(o1.ellipse), e2) > 1.0)
            assert np.all(ellipse_level(dense_boundary(o2.ellipse), e1) > 1.0)


def test_random_scenario_is_reproducible_from_its_seed() -> None:
    a = random_scenario(np.random.default_rng(42))
    b = random_scenario(np.random.default_rng(42))
    c = random_scenario(np.random.default_rng(43))
    assert a == b
    assert a != c
    kinds = GeneratorParams(obstacles=5, kinds=("circle", "rectangle", "polygon", "wall"))
    assert (random_scenario(np.random.default_rng(5), kinds)
            == random_scenario(np.random.default_rng(5), kinds))


def test_generator_rejects_bad_parameters() -> None:
    with pytest.raises(LcnavInputError, match="unknown shape 'blob'"):
        GeneratorParams(kinds=("blob",))
    with pytest.raises(LcnavInputError, match="could not place"):
        random_scenario(np.random.default_rng(0), GeneratorParams(arena_m=4.0, obstacles=10,
                                                                  max_attempts=50))
