"""Transport over real Zenoh sessions on 127.0.0.1 (multicast off, OS-chosen ports).

Oracles: every tick published by one process comes back, in order, through a second process
to the test process (the third); malformed payloads injected on the topic show up as exactly
that many drops with the right reasons while the valid stream stays complete.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import threading
import time
from collections.abc import Callable

import pytest
import zenoh

from services.bus import messages as m
from services.bus import topics
from services.bus import transport as tr
from tests.services.zenoh_worker import BAD_PAYLOADS, finish, free_port, spawn

pytestmark = pytest.mark.stack


def _get(cfg: zenoh.Config, key: str) -> object:
    return json.loads(cfg.get_json(key))


def _cfg(port: int) -> zenoh.Config:
    return tr.make_config(connect=[f"tcp/127.0.0.1:{port}"])


def test_default_config_is_loopback_without_multicast() -> None:
    cfg = tr.loopback_config()
    assert _get(cfg, "mode") == "peer"
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "connect/endpoints") == [tr.DEFAULT_RENDEZVOUS]
    assert _get(cfg, "listen/endpoints") == [tr.DEFAULT_RENDEZVOUS, "tcp/127.0.0.1:0"]
    for ep in [*_get(cfg, "listen/endpoints"), *_get(cfg, "connect/endpoints")]:
        assert ep.startswith("tcp/127.0.0.1:")


def test_cli_flags_build_the_config(tmp_path: object) -> None:
    p = tr.add_common_args(argparse.ArgumentParser())
    args = p.parse_args(["--robot", "r7", "--connect", "tcp/127.0.0.1:1234"])
    cfg = tr.config_from_args(args)
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:1234"]
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:1234", "tcp/127.0.0.1:0"]
    args = p.parse_args(["--listen", "tcp/127.0.0.1:9", "--listen", "tcp/127.0.0.1:0"])
    assert _get(tr.config_from_args(args), "listen/endpoints") == [
        "tcp/127.0.0.1:9",
        "tcp/127.0.0.1:0",
    ]
    with pytest.raises(ValueError, match="robot name"):
        tr.config_from_args(p.parse_args(["--robot", "a/b"]))


@pytest.mark.parametrize("name", ["peer-loopback.json5", "router.json5", "client-via-router.json5"])
def test_shipped_configs_load_with_multicast_off(name: str) -> None:
    cfg = tr.make_config(tr.REPO_DEPLOY / name, listen=["tcp/127.0.0.1:0"])
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:0"]


def test_every_config_lcnav_makes_or_ships_bounds_zenohs_message_size() -> None:
    from services.bus import topics

    shipped = sorted(tr.REPO_DEPLOY.glob("*.json5")) + sorted(tr.REPO_DEPLOY.glob("secure/*.json5"))
    assert len(shipped) == 10
    for cfg in [tr.loopback_config(), *(zenoh.Config.from_file(str(p)) for p in shipped)]:
        assert _get(cfg, "transport/link/rx/max_message_size") == topics.WIRE_MAX_BYTES
    # ... and above every topic's own limit, so what lies between is refused and counted
    assert all(t.max_bytes < topics.WIRE_MAX_BYTES
               for t in [*topics.TOPICS.values(), topics.STATS_SPEC])


def test_missing_config_file_names_it(tmp_path: object) -> None:
    with pytest.raises(tr.TransportError, match=r"nope\.json5.*does not exist"):
        tr.make_config("nope.json5")


def test_three_processes_pub_sub_liveliness_and_malformed_drops() -> None:
    port = free_port()
    ep = [f"tcp/127.0.0.1:{port}"]
    n, inject = 60, [5, 30]
    with tr.open_node(_cfg(port), "t1", "sink") as node:
        cmds = node.subscribe("cmd_vel", queue_size=1000)
        stats = node.subscribe("stats/echo", queue_size=10)
        node.declare_alive()
        common = tr.common_argv("t1", connect=ep)
        echo = spawn("tests.services.zenoh_worker", "echo", *common)
        source = spawn(
            "tests.services.zenoh_worker",
            "source",
            "-n",
            str(n),
            "--inject",
            *map(str, inject),
            *common,
        )
        try:
            alive = node.wait_for_alive(["echo", "source"], timeout_s=15.0)
            assert {"echo", "source", "sink"} <= alive
            # Peer mode does not forward between peers, so seeing both tokens means two direct
            # links from the sink: the mesh is complete from here.
            assert len(list(node.session.info.peers_zid())) == 2
            st = stats.wait_for(timeout_s=20.0)
            # Each subscriber has its own delivery thread (zenoh-python runs a Python callback
            # on a thread per subscriber), so order holds within a topic, not across topics:
            # the echo's stats may be handed over before its last commands. Wait by count.
            cmds.wait_for(count=n, timeout_s=10.0)
            got = cmds.drain()
            # The source never talks to the sink directly: a tick can only arrive via the
            # echo, so a complete stream proves the source-echo link the gossip created.
            assert [c.tick for c in got] == list(range(n))
            assert [c.seq for c in got] == list(range(n))
            assert st.received["pose"] == n + 1  # + the stop pose
            assert st.published["cmd_vel"] == n
            assert st.dropped["pose"] == len(inject) * len(BAD_PAYLOADS)
            expected_reasons: dict[str, int] = {}
            for _, field in BAD_PAYLOADS:
                r = f"pose: bad {field}" if field else "pose: bad payload"
                expected_reasons[r] = expected_reasons.get(r, 0) + len(inject)
            assert st.drop_reasons == expected_reasons
            assert st.latency_ms["pose->echo"][3] == n + 1
            for proc in (source, echo):
                rc, err = finish(proc, 10.0)
                assert rc == 0, err
            assert node.counters.received["cmd_vel"] == n
        finally:
            for proc in (echo, source):
                if proc.returncode is None:
                    finish(proc, 0.0)


def test_liveliness_wait_times_out_naming_the_missing_service() -> None:
    port = free_port()
    with tr.open_node(_cfg(port), "t2", "a") as node:
        node.declare_alive()
        assert "a" in node.wait_for_alive(["a"], timeout_s=5.0)
        with pytest.raises(tr.TransportError, match="not alive: ghost"):
            node.wait_for_alive(["a", "ghost"], timeout_s=0.3)


def test_token_appears_and_disappears_between_sessions() -> None:
    port = free_port()
    seen: list[tuple[str, str]] = []
    gone = threading.Event()

    def on(sample: zenoh.Sample) -> None:
        seen.append((str(sample.key_expr), str(sample.kind)))
        if sample.kind == zenoh.SampleKind.DELETE:
            gone.set()

    with tr.open_session(_cfg(port)) as watcher:
        sub = watcher.liveliness().declare_subscriber(topics.alive_pattern("t3"), on)
        with tr.open_node(_cfg(port), "t3", "worker") as node:
            node.declare_alive()
            assert tr.wait_for_alive(watcher, "t3", ["worker"], timeout_s=10.0) >= {"worker"}
        assert gone.wait(10.0)
        sub.undeclare()
    assert seen[-1][0] == "lcnav/t3/alive/worker"


def test_matched_is_false_until_a_subscriber_exists() -> None:
    # zenoh's MatchingStatus object is always truthy: `matched` must read its flag, or
    # wait_matched returns at once and the first message goes to nobody
    port = free_port()
    with tr.open_node(_cfg(port), "t6", "pub") as a, tr.open_node(_cfg(port), "t6", "sub") as b:
        pub = a.publisher("goal")
        assert pub.matched is False
        with pytest.raises(tr.TransportError, match=r"no subscriber for lcnav/t6/goal"):
            pub.wait_matched(0.3)
        b.subscribe("goal")
        pub.wait_matched(10.0)
        assert pub.matched is True


def test_subscriber_latest_age_stale_and_wrong_type_publish() -> None:
    port = free_port()
    with tr.open_node(_cfg(port), "t4", "pub") as a, tr.open_node(_cfg(port), "t4", "sub") as b:
        sub = b.subscribe("goal")
        pub = a.publisher("goal")
        assert sub.latest is None and sub.age_s() == float("inf") and sub.fresh() is None
        pub.wait_matched(10.0)
        sent = pub.publish(m.Goal(stamp_s=1.0, seq=99, x_m=1.0, y_m=2.0, radius_m=0.2))
        assert sent.seq == 0  # the publisher owns the sequence number
        got = sub.wait_for(timeout_s=10.0)
        assert got == sent and sub.fresh() == sent  # goal never goes stale
        assert 0.0 <= sub.age_s() < 10.0
        with pytest.raises(TypeError, match=r"carries lcnav\.Goal"):
            pub.publish(m.CmdVel(stamp_s=0.0, seq=0, tick=0, v_m_s=0.0, w_rad_s=0.0))
        with pytest.raises(tr.TransportError, match=r"waited 0\.2 s on lcnav/t4/goal"):
            sub.wait_for(lambda g: g.x_m > 5, timeout_s=0.2)
        # cmd_vel has a 0.3 s stale timeout: evaluate freshness at a later instant.
        cmd_sub = b.subscribe("cmd_vel")
        cmd_pub = a.publisher("cmd_vel")
        cmd_pub.wait_matched(10.0)
        cmd_pub.publish(m.CmdVel(stamp_s=0.0, seq=0, tick=-1, v_m_s=0.3, w_rad_s=0.0))
        c = cmd_sub.wait_for(timeout_s=10.0)
        t_rx = cmd_sub._latest_t
        assert cmd_sub.fresh(now=t_rx + 0.29) == c
        assert cmd_sub.fresh(now=t_rx + 0.31) is None


def test_callback_exception_is_counted_not_raised() -> None:
    port = free_port()
    with tr.open_node(_cfg(port), "t5", "pub") as a, tr.open_node(_cfg(port), "t5", "sub") as b:

        def boom(msg: m.Goal) -> None:
            raise RuntimeError("boom")

        sub = b.subscribe("goal", callback=boom)
        pub = a.publisher("goal")
        pub.wait_matched(10.0)
        for i in range(3):
            pub.publish(m.Goal(stamp_s=float(i), seq=0, x_m=0.0, y_m=0.0, radius_m=1.0))
        sub.wait_for(lambda g: g.stamp_s == 2.0, timeout_s=10.0)
        st = b.stats(0.0)
        assert st.received["goal"] == 3
        assert st.dropped["goal"] == 3 and st.drop_reasons == {"goal: callback error": 3}
        assert "boom" in (sub.last_error or "")


def test_latest_subscriber_decodes_only_the_newest_and_counts_a_bad_one() -> None:
    """``Node.latest``: Zenoh keeps the newest sample and only a read decodes it, so five
    messages read once cost fewer than five decodes; a bad payload is a counted drop and the
    previous message stays the latest."""
    port = free_port()
    with tr.open_node(_cfg(port), "t9", "pub") as a, \
            tr.open_node(_cfg(port), "t9", "bar") as b, \
            tr.open_node(_cfg(port), "t9", "all") as c:
        latest, every = b.latest("goal"), c.subscribe("goal")
        pub = a.publisher("goal")
        pub.wait_matched(10.0)
        assert latest.latest is None
        # wait_matched returns once one reader matches: warm up until both have heard one
        deadline = time.monotonic() + 10.0
        while every.count < 1 or latest.latest is None:
            assert time.monotonic() < deadline, "the two readers never heard the publisher"
            pub.publish(m.Goal(stamp_s=-1.0, seq=0, x_m=0.0, y_m=0.0, radius_m=1.0))
            with contextlib.suppress(tr.TransportError):  # not yet: publish again
                every.wait_for(count=1, timeout_s=0.2)
        warm, decoded = every.count, b.stats(0.0).received["goal"]
        for i in range(5):
            pub.publish(m.Goal(stamp_s=float(i), seq=0, x_m=0.0, y_m=0.0, radius_m=1.0))
        every.wait_for(count=warm + 5, timeout_s=10.0)  # all five have reached the bus's readers

        def read_until(done: Callable[[m.Goal | None], bool], what: str) -> m.Goal | None:
            """Read ``latest`` until ``done`` holds (each read decodes at most one sample)."""
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                got = latest.latest
                if done(got):
                    return got
            raise AssertionError(f"waited 10 s for {what}")

        newest = read_until(lambda g: g is not None and g.stamp_s == 4.0, "the newest goal")
        assert b.stats(0.0).received["goal"] - decoded < 5, "messages in between were decoded"
        a.session.put(topics.key("t9", "goal"), b'{"_schema": "lcnav.Goal/1", "stamp_s": 9.0, '
                      b'"seq": 0, "x_m": "no", "y_m": 0.0, "radius_m": 1.0}')
        read_until(lambda g: b.stats(0.0).dropped.get("goal", 0) == 1, "the bad goal's drop")
        assert latest.latest == newest
        assert set(b.stats(0.0).drop_reasons) == {"goal: bad x_m"}
