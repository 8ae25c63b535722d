"""The transport's receiving-side fault injector (services/bus/transport.py, FaultInjection).

Oracles: the drops are exactly the samples the seeded generator marks (a second draw of the
same stream, in the same order, predicts which ticks arrive); the drop count and reason are in
the node's counters; a delayed sample's age starts at delivery, at least delay_ms after it was
published; the flags of add_common_args reach open_node through config_from_args.
"""

from __future__ import annotations

import argparse
import time

import pytest

from services.bus import messages as msgs
from services.bus import transport as tr
from tests.services.zenoh_worker import free_port

N = 400


def _cfg(port: int) -> tr.zenoh.Config:
    return tr.make_config(connect=[f"tcp/127.0.0.1:{port}"])


def _cmd(k: int, stamp: float = 0.0) -> msgs.CmdVel:
    return msgs.CmdVel(stamp_s=stamp, seq=0, tick=k, v_m_s=0.1, w_rad_s=0.0)


def test_flags_travel_with_the_config_and_validate() -> None:
    p = tr.add_common_args(argparse.ArgumentParser())
    args = p.parse_args(["--inject-loss", "0.25", "--inject-delay-ms", "7", "--inject-seed", "3"])
    assert tr.faults_of(tr.config_from_args(args)) == tr.FaultInjection(0.25, 7.0, 3)
    assert tr.faults_of(tr.config_from_args(p.parse_args([]))) is None  # off by default
    with pytest.raises(ValueError, match="inject-loss"):
        tr.config_from_args(p.parse_args(["--inject-loss", "1.5"]))
    with pytest.raises(ValueError, match="inject-delay-ms"):
        tr.FaultInjection(delay_ms=float("nan"))


def test_seeded_loss_is_counted_and_predictable() -> None:
    faults = tr.FaultInjection(loss=0.2, delay_ms=0.0, seed=11)
    port = free_port()
    with tr.open_node(_cfg(port), "fi", "sink", faults=faults) as sink, \
            tr.open_node(_cfg(port), "fi", "src") as src:
        sub = sink.subscribe("cmd_vel", queue_size=N)
        pub = src.publisher("cmd_vel")
        pub.wait_matched(10.0)
        for k in range(N):
            pub.publish(_cmd(k))
        pub.publish(_cmd(N))  # the end marker may be lost too: wait on the counters instead
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            with sink.counters.lock:
                seen = sink.counters.received["cmd_vel"] + sink.counters.dropped["cmd_vel"]
            if seen == N + 1:
                break
            time.sleep(0.01)
        got = [c.tick for c in sub.drain() if c.tick < N]
        st = sink.stats(0.0)
    rng = faults.rng("sink", "lcnav/fi/cmd_vel")
    expected = [k for k in range(N + 1) if not rng.random() < faults.loss]
    assert got == [k for k in expected if k < N]
    assert st.dropped["cmd_vel"] == N + 1 - len(expected)
    assert st.drop_reasons == {"cmd_vel: injected loss": N + 1 - len(expected)}
    assert 0.1 < st.dropped["cmd_vel"] / (N + 1) < 0.3


def test_delay_holds_each_sample_keeps_order_and_ages_from_delivery() -> None:
    delay_ms = 40.0
    port = free_port()
    faults = tr.FaultInjection(0.0, delay_ms, 0)
    with tr.open_node(_cfg(port), "fe", "sink", faults=faults) as sink, \
            tr.open_node(_cfg(port), "fe", "src") as src:
        # Per delivery: tick, publish -> callback (wall s), age of the sample at the callback (s).
        got: list[tuple[int, float, float]] = []
        subs: list[tr.Subscriber[msgs.CmdVel]] = []
        subs.append(sink.subscribe("cmd_vel", callback=lambda m: got.append(
            (m.tick, time.time() - m.stamp_s, subs[0].age_s()))))
        pub = src.publisher("cmd_vel")
        pub.wait_matched(10.0)
        for k in range(20):
            pub.publish(_cmd(k, stamp=time.time()))
            time.sleep(0.005)  # the stimulus: samples spaced closer than the delay
        subs[0].wait_for(lambda m: m.tick == 19, timeout_s=10.0)
    assert [k for k, _, _ in got] == list(range(20)), "delivered in arrival order"
    # Publisher and subscriber share this machine's wall clock. lag - age is the time from
    # publishing to delivery, whatever the scheduler did after: at least the delay, so the age
    # (what staleness checks read) counts from delivery, not from arrival.
    assert min(lag - age for _, lag, age in got) >= delay_ms / 1e3 - 1e-3
