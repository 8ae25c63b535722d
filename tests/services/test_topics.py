"""Topic registry: keys build and parse back, every payload type has a topic, names are safe."""

from __future__ import annotations

import pytest
import zenoh

from services import messages, topics


@pytest.mark.parametrize("name", list(topics.TOPICS))
def test_key_and_lookup_are_inverse(name: str) -> None:
    k = topics.key("r1", name)
    assert k == f"lcnav/r1/{name}"
    ref = topics.parse(k)
    assert (ref.robot, ref.name, ref.spec) == ("r1", name, topics.TOPICS[name])
    assert topics.lookup(k).type is topics.TOPICS[name].type
    # The logger's pattern really covers it (Zenoh's own key-expression algebra is the oracle).
    assert zenoh.KeyExpr(topics.ALL_PATTERN).includes(zenoh.KeyExpr(k))
    assert zenoh.KeyExpr(topics.robot_pattern("r1")).includes(zenoh.KeyExpr(k))
    assert not zenoh.KeyExpr(topics.robot_pattern("r2")).includes(zenoh.KeyExpr(k))


def test_stats_topics() -> None:
    k = topics.stats_key("r1", "navigator")
    assert k == "lcnav/r1/stats/navigator"
    assert topics.lookup(k).type is messages.ServiceStats
    assert topics.parse(k).name == "stats/navigator"
    assert zenoh.KeyExpr(topics.ALL_PATTERN).includes(zenoh.KeyExpr(k))


def test_every_message_type_has_exactly_one_topic() -> None:
    # LogGap: the logger's own MCAP channel lcnav/log/gap, never on the bus
    types = [t.type for t in topics.TOPICS.values()] + [topics.STATS_SPEC.type,
                                                        topics.LOG_GAP.type]
    assert sorted(t.SCHEMA for t in types) == sorted(messages.MESSAGE_TYPES)


def test_alive_keys_match_pattern_and_not_topics() -> None:
    k = topics.alive_key("r1", "world")
    assert k == "lcnav/r1/alive/world"
    assert zenoh.KeyExpr(topics.alive_pattern("r1")).includes(zenoh.KeyExpr(k))
    assert zenoh.KeyExpr(topics.ALIVE_PATTERN).includes(zenoh.KeyExpr(k))
    with pytest.raises(KeyError, match="not an lcnav topic"):
        topics.lookup(k)


@pytest.mark.parametrize(
    "bad", ["lcnav/r1/posture", "lcnav/r1", "other/r1/pose", "lcnav/*/pose", "lcnav/r1/pose/x"]
)
def test_lookup_unknown_raises_with_the_key(bad: str) -> None:
    with pytest.raises(KeyError, match="not an lcnav topic"):
        topics.lookup(bad)


@pytest.mark.parametrize("robot", ["", "a/b", "*", "r$1", "r 1", "**", "-r"])
def test_unsafe_robot_names_refused(robot: str) -> None:
    with pytest.raises(ValueError, match="robot name"):
        topics.key(robot, "pose")


def test_unknown_topic_name_refused() -> None:
    with pytest.raises(ValueError, match="unknown topic 'posture'"):
        topics.key("r1", "posture")


def test_specs_are_consistent() -> None:
    for spec in [*topics.TOPICS.values(), topics.STATS_SPEC]:
        assert spec.rate_hz is None or spec.rate_hz > 0
        if spec.rate_hz is not None and spec.stale_s is not None:
            # Stale only after several missed periods, else jitter alone would stop the robot.
            assert spec.stale_s >= 2 * spec.period_s  # type: ignore[operator]
