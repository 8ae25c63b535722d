"""The random generator's compiled placement test (lcnav_core/scenario_kernels.py): hand-made
cases, and the same scenarios bit for bit as the numpy formulation it replaced (below, as it
was) on many seeds and every shape mix: what keeps `lcnav bench`'s scenes, hence its
figures, unchanged."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lcnav_core import scenario_kernels as sk
from lcnav_core.geometry import disc_ellipse_overlap, ellipse_level
from lcnav_core.navigator import NavigatorParams, influence_ellipses
from lcnav_core.scenario import (
    SAMPLE_COS,
    SAMPLE_SIN,
    GeneratorParams,
    ObstacleSpec,
    Scenario,
    _boundary_samples,
    _draw_shape,
    _inside,
    random_scenario,
    robot_for,
)


def reference_samples(o: ObstacleSpec) -> np.ndarray:
    """_boundary_samples as it was (the angle grid's trigonometry computed every call)."""
    if o.is_polygon:
        return _boundary_samples(o)
    h, k, a, b, om = o.ellipse
    t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    c, s = math.cos(om), math.sin(om)
    x, y = a * np.cos(t), b * np.sin(t)
    return np.stack([h + c * x - s * y, k + s * x + c * y], axis=-1)


def reference_overlaps(o: ObstacleSpec, mine: np.ndarray, placed: list[ObstacleSpec],
                       placed_samples: list[np.ndarray]) -> bool:
    ell = [i for i, p in enumerate(placed) if not p.is_polygon]
    if ell and not o.is_polygon:
        others = np.array([placed[i].ellipse for i in ell])
        if np.any(ellipse_level(mine[:, None, :], others[None]) <= 1.0):
            return True
        theirs = np.stack([placed_samples[i] for i in ell])
        if np.any(ellipse_level(theirs, np.asarray(o.ellipse)) <= 1.0):
            return True
        rest = [i for i, p in enumerate(placed) if p.is_polygon]
    else:
        rest = list(range(len(placed)))
    return any(_inside(mine, placed[i]) or _inside(placed_samples[i], o) for i in rest)


def reference_scenario(rng: np.random.Generator, gen: GeneratorParams,
                       navigator: NavigatorParams = NavigatorParams()) -> Scenario:
    """random_scenario in its numpy formulation, before the compiled placement test."""
    side, off = gen.arena_m, gen.corner_offset_m
    start_xy = np.array([off, off]) + rng.uniform(-gen.jitter_m, gen.jitter_m, 2)
    target_xy = np.array([side - off, side - off]) + rng.uniform(-gen.jitter_m, gen.jitter_m, 2)
    heading = rng.uniform(-math.pi, math.pi)
    ends = np.stack([start_xy, target_xy])
    obstacles: list[ObstacleSpec] = []
    samples: list[np.ndarray] = []
    while len(obstacles) < gen.obstacles:
        kind = gen.kinds[len(obstacles) % len(gen.kinds)]
        o = _draw_shape(kind, len(obstacles), rng, gen)
        ei = influence_ellipses(np.asarray(o.ellipse), navigator)
        if np.any(ellipse_level(ends, ei) <= 1.0):
            continue
        if o.is_polygon and np.any(disc_ellipse_overlap(ends, navigator.influence_m,
                                                        np.asarray(o.ellipse))):
            continue
        mine = reference_samples(o)
        if reference_overlaps(o, mine, obstacles, samples):
            continue
        obstacles.append(o)
        samples.append(mine)
    return Scenario(
        name="random", start=(float(start_xy[0]), float(start_xy[1]), float(heading)),
        target=(float(target_xy[0]), float(target_xy[1]), 0.2), obstacles=tuple(obstacles),
        arena=(0.0, 0.0, side, side), navigator=navigator, robot=robot_for(navigator))


@pytest.mark.parametrize("kinds, obstacles, seeds", [
    (("ellipse",), 10, 400),  # SPEC §4's protocol
    (("ellipse",), 25, 60),  # crowded: many rejections
    (("circle", "ellipse"), 12, 80),
    (("ellipse", "circle", "rectangle", "polygon", "wall"), 10, 80),
])
def test_scenarios_match_the_numpy_formulation(kinds: tuple[str, ...], obstacles: int,
                                               seeds: int) -> None:
    gen = GeneratorParams(obstacles=obstacles, kinds=kinds)
    for i in range(seeds):
        fast = random_scenario(np.random.default_rng([3, i]), gen)
        slow = reference_scenario(np.random.default_rng([3, i]), gen)
        assert fast == slow, (kinds, i)


def test_samples_are_the_reference_grid() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        o = _draw_shape("ellipse", 0, rng, GeneratorParams())
        assert np.array_equal(_boundary_samples(o), reference_samples(o))
    assert SAMPLE_COS.shape == SAMPLE_SIN.shape == (48,)


def test_placement_by_hand() -> None:
    # A unit circle at (5, 5); influence 0.5: an end at (6.4, 5) is outside the grown circle
    # (1.5 from its centre... 1.4 < 1.5: inside), one at (6.6, 5) outside.
    e = np.array([5.0, 5.0, 1.0, 1.0, 0.0])
    none_e, none_s = np.empty((0, 5)), np.empty((0, 48, 2))
    out = np.empty((48, 2))
    far = np.array([[0.0, 0.0], [20.0, 20.0]])
    assert sk.placement_ok(e, 0.5, far, none_e, none_s, SAMPLE_COS, SAMPLE_SIN, out)
    assert np.allclose(np.hypot(out[:, 0] - 5.0, out[:, 1] - 5.0), 1.0)
    assert not sk.placement_ok(e, 0.5, np.array([[6.4, 5.0], [20.0, 20.0]]), none_e, none_s,
                               SAMPLE_COS, SAMPLE_SIN, out)
    assert sk.placement_ok(e, 0.5, np.array([[6.6, 5.0], [20.0, 20.0]]), none_e, none_s,
                           SAMPLE_COS, SAMPLE_SIN, out)
    # A second circle of radius 1 at distance 2.1: apart; at 1.9: overlapping.
    for dx, ok in ((2.1, True), (1.9, False)):
        other = np.array([[5.0 + dx, 5.0, 1.0, 1.0, 0.0]])
        theirs = np.stack([np.stack([5.0 + dx + SAMPLE_COS, 5.0 + SAMPLE_SIN], -1)])
        assert sk.placement_ok(e, 0.5, far, other, theirs, SAMPLE_COS, SAMPLE_SIN, out) == ok
        assert sk.overlaps(out, e, other, theirs) == (not ok)
    # A small circle inside a big one: none of its samples is outside, all inside -> overlap.
    big = np.array([[5.0, 5.0, 3.0, 3.0, 0.0]])
    big_s = np.stack([np.stack([5.0 + 3.0 * SAMPLE_COS, 5.0 + 3.0 * SAMPLE_SIN], -1)])
    assert not sk.placement_ok(e, 0.5, far, big, big_s, SAMPLE_COS, SAMPLE_SIN, out)
