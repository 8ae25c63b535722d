"""Topic registry: keys build and parse back, every payload type has a topic, names are safe."""

from __future__ import annotations

import msgspec
import pytest
import zenoh

from services.bus import convert, messages, topics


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


def _obstacles_payload(n_tracks: int) -> bytes:
    track = convert.track_msg(1, [1.0, 2.0, 0.5, 0.25, 0.1], (0.0, 0.0))
    return messages.Obstacles(stamp_s=0.0, seq=0, tick=0, source="truth",
                              tracks=[track] * n_tracks).encode()


def test_a_topic_refuses_more_entries_than_its_limit_before_validating_them() -> None:
    spec = topics.TOPICS["obstacles"]
    assert spec.max_items == ("tracks", topics.MAX_TRACKS) == ("tracks", 256)
    assert len(spec.decode(_obstacles_payload(256)).tracks) == 256  # the limit itself passes
    payload = _obstacles_payload(257)
    assert len(payload) < spec.max_bytes  # refused by its count, not its size
    with pytest.raises(messages.MessageTooLargeError, match="257 entries, over the limit") as e:
        spec.decode(payload)
    assert e.value.field == "tracks"
    # the count is checked before the entries are validated: a broken 257th entry is not the
    # reason given
    broken = payload.replace(b'"vy_m_s":0.0}]', b'"vy_m_s":"fast"}]')
    assert broken != payload
    with pytest.raises(messages.MessageTooLargeError):
        spec.decode(broken)


def test_a_topic_refuses_a_payload_over_its_byte_limit_before_parsing_it() -> None:
    spec = topics.TOPICS["pose"]
    junk = b"{" * (spec.max_bytes + 1)  # would be a parse error, were it parsed
    with pytest.raises(messages.MessageTooLargeError, match=f"over the limit of {spec.max_bytes}"):
        spec.decode(junk)
    with pytest.raises(messages.MessageError) as e:  # within the limit: parsed, and refused
        spec.decode(junk[: spec.max_bytes])
    assert not isinstance(e.value, messages.MessageTooLargeError)


def test_a_publisher_does_not_send_a_message_its_receivers_would_refuse() -> None:
    from services.bus import transport as tr
    from tests.services.zenoh_worker import free_port

    cfg = tr.make_config(connect=[f"tcp/127.0.0.1:{free_port()}"])
    with tr.open_node(cfg, "r1", "world") as node:
        got = node.subscribe("obstacles", queue_size=10)
        pub = node.publisher("obstacles")
        track = convert.track_msg(1, [1.0, 2.0, 0.5, 0.25, 0.1], (0.0, 0.0))
        big = messages.Obstacles(stamp_s=0.0, seq=0, tick=0, source="truth",
                                 tracks=[track] * 300)
        small = msgspec.structs.replace(big, tick=1, tracks=(track,))
        assert len(big.encode()) < topics.TOPICS["obstacles"].max_bytes  # but 300 tracks
        pub.max_bytes = len(small.encode()) + 10  # the byte limit on the sending side
        pub.publish(big)
        pub.publish(small)
        assert got.get(timeout_s=10.0).tick == 1  # the one sent; the big one never went out
        st = node.stats(0.0)
    assert st.published == {"obstacles": 1}
    assert st.drop_reasons == {"obstacles: too large to send": 1}  # not refused on receipt
