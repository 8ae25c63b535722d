"""Long shapes as chains of link ellipses (lcnav_core.chains), the navigator's rules for
them, and its stall reversal: against hand-derived geometry and closed-loop runs."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lcnav_core.chains import LINK_ID_BASE, chain_links, link_id, parent_ids
from lcnav_core.geometry import ellipse_level, enclosing_ellipse, rectangle_vertices
from lcnav_core.grouping import group_obstacles
from lcnav_core.navigator import NavigatorParams, NavigatorState, Obstacles, navigator_step
from lcnav_core.sim import build_world, run_one
from tests.core.test_safety import scenario


def rectangle(length: float, width: float, angle: float = 0.0,
              x: float = 0.0, y: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    v = rectangle_vertices(x, y, length, width, angle)
    return v, enclosing_ellipse(v)


def test_a_wall_becomes_links_that_overhang_its_ends_by_a_fifth_of_a_link() -> None:
    v, e = rectangle(10.0, 0.3)
    links = chain_links(v, e, 1.5)
    assert len(links) == 2 + 6  # two 0.5 m ends, and ceil(9 / 1.5) slices between
    # A link is the minimum-area ellipse round its slice's box, sqrt(2) x its half-sizes:
    # the end links reach (sqrt(2) - 1) x 0.25 = 0.104 m past the wall's ends; one ellipse
    # round the wall reaches (sqrt(2) - 1) x 5 = 2.07 m past.
    reach = np.max(links[:, 0] + links[:, 2])
    assert math.isclose(reach - 5.0, (math.sqrt(2) - 1) * 0.25, rel_tol=1e-9)
    assert math.isclose(e[2] - 5.0, (math.sqrt(2) - 1) * 5.0, rel_tol=1e-3)
    assert np.allclose(links[:, 3], math.sqrt(2) * 0.15)  # as thick as the one ellipse
    assert np.allclose(links[1:-1, 2], math.sqrt(2) * 0.75)  # 1.5 m slices


@settings(max_examples=60, deadline=None)
@given(length=st.floats(2.0, 20.0), width=st.floats(0.05, 0.6), angle=st.floats(-3.2, 3.2),
       link=st.floats(0.5, 3.0))
def test_the_links_cover_the_shape(length: float, width: float, angle: float,
                                   link: float) -> None:
    v, e = rectangle(length, width, angle, 3.0, -2.0)
    links = chain_links(v, e, link)
    # Points of the rectangle (a grid in its frame): each lies in some link.
    u, w = np.meshgrid(np.linspace(-0.5, 0.5, 41) * length, np.linspace(-0.5, 0.5, 5) * width)
    c, s = math.cos(angle), math.sin(angle)
    pts = np.stack([3.0 + c * u - s * w, -2.0 + s * u + c * w], axis=-1).reshape(-1, 2)
    inside = ellipse_level(pts[:, None, :], links[None, :, :]) <= 1.0 + 1e-9
    assert np.all(np.any(inside, axis=1))


def test_short_or_round_shapes_stay_one_ellipse() -> None:
    for length, width in ((1.2, 0.3), (3.0, 2.0)):
        v, e = rectangle(length, width)
        assert np.array_equal(chain_links(v, e, 1.5), e[None, :])
    v, e = rectangle(10.0, 0.3)
    assert np.array_equal(chain_links(v, e, 0.0), e[None, :])


def test_link_ids_name_their_shape() -> None:
    ids = np.array([link_id(7, 0), link_id(7, 12), link_id(999, 3), 7, 1003, -1, 1_000_042])
    assert parent_ids(ids).tolist() == [7, 7, 999, 7, 1003, -1, 1_000_042]
    assert link_id(0, 0) == LINK_ID_BASE


def test_truth_perception_sees_chains_and_the_paper_method_one_ellipse() -> None:
    wall = {"rectangle": {"x_m": 6.0, "y_m": 0.0, "length_m": 0.3, "width_m": 9.0,
                          "angle_rad": 0.0}}
    s = scenario([wall, {"circle": {"x_m": 3.0, "y_m": 3.0, "radius_m": 0.5}}])
    world = build_world([s])
    assert world.truth_valid.sum() == 8 + 1  # 2 ends + ceil(8 / 1.5) links, and the circle
    assert parent_ids(world.truth_ids[0]).tolist() == [0] * 8 + [1]
    paper = build_world([s.with_navigator(method="paper")])
    assert paper.truth_valid.sum() == 2
    assert np.allclose(paper.truth0[0, 0], s.obstacles[0].ellipse)


def test_links_of_one_wall_are_not_grouped_but_a_close_obstacle_joins_one() -> None:
    v, e = rectangle(6.0, 0.3, 0.0, 5.0, 0.0)
    links = chain_links(v, e, 1.5)  # 2 + 4 links along y = 0
    circle = np.array([[5.75, 0.8, 0.3, 0.3, 0.0]])  # 0.35 m above the second link's face
    ell = np.concatenate([links, circle])[None]
    ids = np.array([[link_id(2, k) for k in range(6)] + [9]])
    _, gv, gi, _ = group_obstacles(ell, np.ones(ids.shape, bool), ids, np.zeros((1, 7, 2)),
                                    np.array([[5.0, -4.0]]), np.array([[5.0, 4.0]]), 1.2, 0.6)
    # Only the circle and the links it is near (within 1.2 m of its boundary) form a group;
    # the links the circle is far from stay links.
    near = [k for k in range(6) if abs(links[k, 0] - 5.75) < links[k, 2] + 0.3 + 1.2]
    assert 2 <= len(near) < 6
    assert gv[0].sum() == 6 - len(near) + 1
    assert all(gi[0, k] == ids[0, k] for k in range(6) if k not in near)


def test_a_wall_is_passed_by_the_end_on_the_shorter_way() -> None:
    """A 10 m wall across the way from y = -3 to y = 7; the robot starts at (2, -1), the
    target is (8, 0). It first meets the link centred at y = -0.86, and the robot is on the
    side of the line link -> target that SPEC's rule passes by the far end (measured: round
    y = 7, in 21.7 s). From (2, -1) it knows the links within 4 m, from the lower end at y = -3
    to about y = 2.5; round the lower end the way is 3.6 + 4.2 = 7.8 m, round the upper known
    link 5.3 + 4.3 = 9.6 m, so it goes round the lower end."""
    wall = {"rectangle": {"x_m": 5.0, "y_m": 2.0, "length_m": 0.3, "width_m": 10.0,
                          "angle_rad": 0.0}}
    s = scenario([wall], start=(2.0, -1.0, 0.0), target=(8.0, 0.0))
    result = run_one(s)
    assert result.outcome == "reached"
    tr = result.trace
    assert tr is not None
    at_wall = [y for x, y in zip(tr["x_m"], tr["y_m"], strict=True) if 4.5 < x < 5.5]
    assert max(at_wall) < -3.0  # round the wall's lower end (the upper one is at y = 7)
    assert min(tr["clearance_m"]) > 0.0  # without touching it
    assert result.metrics["time_to_target_s"] < 15.0  # round the upper end: 21.7 s


def test_a_robot_held_still_in_avoidance_reverses_its_direction() -> None:
    params = NavigatorParams()
    obs = Obstacles(np.array([[[2.0, 0.0, 0.5, 0.5, 0.0]]]), np.ones((1, 1), bool),
                    np.array([[4]]))
    base = dataclasses.replace(NavigatorState.initial(1), started=np.ones(1, bool),
                               controller=np.array([1]), avoided_id=np.array([4]),
                               direction=np.array([1]), held_s=np.array([5.0]))
    pose, target = np.array([[0.5, 0.0, 0.0]]), np.array([[6.0, 0.0, 0.2]])
    _, kept, _ = navigator_step(dataclasses.replace(base, stalled_s=np.array([0.5])), pose, obs,
                                target, params)
    _, flipped, _ = navigator_step(dataclasses.replace(base, stalled_s=np.array([1.0])), pose,
                                   obs, target, params)
    assert kept.direction.tolist() == [1] and flipped.direction.tolist() == [-1]
    assert flipped.stalled_s.tolist() == [0.0]  # the count starts again after a reversal
    _, off, _ = navigator_step(dataclasses.replace(base, stalled_s=np.array([1.0])), pose, obs,
                               target, dataclasses.replace(params, stall_reverse_s=0.0))
    assert off.direction.tolist() == [1]
