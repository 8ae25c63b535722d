"""Lockstep over Zenoh equals the in-process simulator; the logger records the whole run.

Oracle (SPEC §5): `lcnav up SCENARIO --lockstep --seed N` runs the world, the navigator (and
the estimator) as separate processes, yet must give the trajectory `lcnav_core.sim.run_one`
gives on the same scenario and seed: every logged pose, every navigator state, the final pose
and the metrics, to 1e-9 (in practice bit for bit: JSON floats round-trip exactly).

Second oracle, the logger: every message the world and the navigator report as published
(summary.json ``services.<name>.published``) is in log.mcap, and every logged message decodes
with services.bus.messages under the schema its channel declares.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lcnav_core.navigator import CONTROLLER_NAMES, PHASE_NAMES
from lcnav_core.scenario import load_scenario
from lcnav_core.sim import EpisodeResult, run_one
from services.bus import messages as msgs
from services.bus import topics
from tests.stack.stackrun import Logged, read_mcap, running, small_scenario

pytestmark = pytest.mark.stack

TOL = 1e-9
FLOAT_METRICS = ("I_v", "I_w", "time_to_target_s", "path_length_m", "min_clearance_m",
                 "duration_s", "intervention_fraction", "filter_dv_sum", "filter_dw_sum")
EXACT_METRICS = ("collisions", "events", "stability_violations", "ticks", "interventions",
                 "filter_brakes", "filter_stability_violations", "max_obstacle_switches_1s")


class LockstepRun:
    def __init__(self, scenario: str | Path, seed: int, perception: str, out: Path) -> None:
        self.scenario = scenario
        self.seed = seed
        self.perception = perception
        with running(scenario, out, "--lockstep", "--seed", str(seed),
                     "--perception", perception) as run:
            self.code = run.wait()
            self.console = run.text()
            self.summary = run.summary()
        self.log = read_mcap(out / "log.mcap")
        self.sim = run_one(load_scenario(str(scenario)), seed=seed, perception=perception)

    def messages(self, name: str) -> list[Any]:
        cls = topics.TOPICS[name].type
        return [cls.decode(m.data) for m in self.log if m.topic == topics.key("r1", name)]


@pytest.fixture(scope="module")
def default_truth(tmp_path_factory: pytest.TempPathFactory) -> LockstepRun:
    return LockstepRun("default", 0, "truth", tmp_path_factory.mktemp("up") / "default")


@pytest.fixture(scope="module")
def small_estimated(tmp_path_factory: pytest.TempPathFactory) -> LockstepRun:
    d = tmp_path_factory.mktemp("up")
    return LockstepRun(small_scenario(d), 3, "estimated", d / "small")


def _assert_same_run(run: LockstepRun) -> None:
    sim: EpisodeResult = run.sim
    assert sim.trace is not None
    assert run.code == 0 and run.summary["outcome"] == sim.outcome == "reached", run.console
    assert run.summary["missed_ticks"] == 0, "a lockstep miss makes the world stop the robot"

    poses = sorted(run.messages("pose"), key=lambda p: p.tick)
    ticks = [p.tick for p in poses]
    assert ticks == list(range(len(sim.trace["x_m"]))), "one pose per simulated tick, in order"
    got = np.array([[p.x_m, p.y_m, p.theta_rad] for p in poses])
    want = np.array([sim.trace["x_m"], sim.trace["y_m"], sim.trace["theta_rad"]]).T
    err = np.abs(got - want).max(axis=1)
    first = int(np.argmax(err > TOL)) if np.any(err > TOL) else None
    assert first is None, (f"pose of tick {first} differs by {err[first]:.3g}: stack "
                           f"{got[first].tolist()}, sim {want[first].tolist()}")
    # The pose carries the command actuated over the previous tick (no rate limits here).
    v = np.array([p.v_m_s for p in poses[1:]])
    np.testing.assert_allclose(v, sim.trace["v"][:-1], rtol=0, atol=TOL)

    states = sorted(run.messages("nav_state"), key=lambda s: s.tick)
    assert [s.tick for s in states] == ticks
    for name, key in (("theta_d_rad", "theta_d"), ("theta_e_rad", "theta_e"), ("v_m_s", "v"),
                      ("w_rad_s", "w"), ("G_v", "g_v"), ("G_w", "g_w"), ("V", "V")):
        np.testing.assert_allclose([getattr(s, name) for s in states], sim.trace[key],
                                   rtol=0, atol=TOL, err_msg=f"nav_state.{name}")
    assert [s.controller for s in states] == [CONTROLLER_NAMES[int(c)]
                                              for c in sim.trace["controller"]]
    assert [s.phase for s in states] == [PHASE_NAMES[int(c)] for c in sim.trace["phase"]]
    assert [s.avoided_id for s in states] == [int(i) for i in sim.trace["avoided_id"]]

    np.testing.assert_allclose(run.summary["final_pose"], sim.final_pose, rtol=0, atol=TOL)
    m, w = run.summary["metrics"], sim.metrics
    assert set(m) == set(w) == {*FLOAT_METRICS, *EXACT_METRICS}, "result.json's metrics, all"
    for k in FLOAT_METRICS:
        assert m[k] == pytest.approx(w[k], rel=0, abs=TOL), k
    for k in EXACT_METRICS:
        assert m[k] == w[k], k
    assert run.summary["seed"] == sim.seed


def test_lockstep_over_zenoh_equals_sim_truth(default_truth: LockstepRun) -> None:
    assert default_truth.summary["perception"] == "truth"
    _assert_same_run(default_truth)


def test_lockstep_over_zenoh_equals_sim_estimated(small_estimated: LockstepRun) -> None:
    assert small_estimated.summary["perception"] == "estimated"
    assert {m.topic for m in small_estimated.log} >= {"lcnav/r1/stats/estimator"}
    estimated = small_estimated.messages("obstacles")
    assert all(obs.source == "estimated" for obs in estimated)
    assert max(len(obs.tracks) for obs in estimated) >= 2, "the estimator saw the obstacles"
    _assert_same_run(small_estimated)


def _lcnav_messages(log: list[Logged]) -> list[Logged]:
    return [m for m in log if m.topic.startswith(topics.PREFIX + "/")]


@pytest.mark.parametrize("which", ["default_truth", "small_estimated"])
def test_logger_recorded_every_published_message(which: str,
                                                 request: pytest.FixtureRequest) -> None:
    run: LockstepRun = request.getfixturevalue(which)
    logged = Counter(topics.parse(m.topic).name for m in _lcnav_messages(run.log))
    services = run.summary["services"]
    expected = {"world", "navigator", "logger"} | (
        {"estimator"} if run.perception == "estimated" else set())
    assert set(services) == expected, services.keys()
    checked = 0
    for name in expected - {"logger"}:
        for topic, n in services[name]["published"].items():
            if topic.startswith(topics.STATS + "/"):
                # Not part of the run: a service's first stats may go out before it has met the
                # logger, its last as it is stopped (the logger may be gone). See the seq test.
                continue
            assert logged[topic] == n, f"{name} published {n} {topic}, log.mcap holds " \
                                       f"{logged[topic]}"
            checked += n
    assert checked > 0
    assert services["logger"]["dropped"] == {}
    for name in expected:
        assert services[name]["dropped"] == {}, (name, services[name]["drop_reasons"])


@pytest.mark.parametrize("which", ["default_truth", "small_estimated"])
def test_every_logged_message_is_schema_valid(which: str,
                                              request: pytest.FixtureRequest) -> None:
    run: LockstepRun = request.getfixturevalue(which)
    lcnav = _lcnav_messages(run.log)
    assert len(lcnav) > 1000
    seq: dict[str, list[int]] = {}
    for m in lcnav:
        cls = topics.lookup(m.topic).type
        assert m.schema == cls.SCHEMA, m.topic
        assert json.loads(m.schema_data) == cls.json_schema(), m.topic
        msg = cls.decode(m.data)  # raises MessageError if invalid
        assert msgs.decode_any(m.data) == msg
        assert msg.encode() == m.data, f"{m.topic}: re-encoding changes the bytes"
        seq.setdefault(m.topic, []).append(msg.seq)
    for topic, numbers in seq.items():
        numbers.sort()
        if topics.parse(topic).name.startswith(topics.STATS + "/"):
            # Stats may miss their first and last (see above), never one in between. The
            # logger writes its final stats itself, reusing the next sequence number.
            start = numbers[0]
            assert numbers[:-1] == list(range(start, start + len(numbers) - 1)), topic
            continue
        assert numbers == list(range(len(numbers))), f"{topic}: sequence gaps or repeats"
    # The Foxglove /viz topics are derived JSON: they must parse.
    for m in run.log:
        if m.topic.startswith("/viz/"):
            assert isinstance(m.json(), dict)
