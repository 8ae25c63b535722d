"""Malformed payloads injected into a live real-time run are dropped, counted, and harmless.

While `lcnav up --realtime` runs, the test joins the run's bus with its own Zenoh session and
puts four bad payloads on every topic the navigator (pose, obstacles, goal) and the world
(cmd_vel, nav_state) subscribe to: raw garbage bytes, JSON with NaN, a valid message of the
wrong schema, and the right message with a required field missing. Oracle: summary.json
counts exactly those 4 drops per topic for the service that subscribes to it, with the reason
naming the topic and the field (transport.Subscriber: ``<topic>: bad <field>``), the logger
(which records ``lcnav/**``) dropped the same 20, and the run still reaches the target.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.bus import messages as msgs
from services.bus import topics
from tests.stack.stackrun import bus, running, small_scenario, wait_until

pytestmark = pytest.mark.stack

SUBSCRIBER = {"pose": "navigator", "obstacles": "navigator", "goal": "navigator",
              "cmd_vel": "world", "nav_state": "world"}

# A valid message of each type, the float field to turn into NaN and the field to remove.
_TEMPLATES: dict[str, tuple[msgs.Message, str, str]] = {
    "pose": (msgs.Pose(stamp_s=0.0, seq=0, tick=1, x_m=1.0, y_m=1.0, theta_rad=0.0,
                       v_m_s=0.0, w_rad_s=0.0), "x_m", "tick"),
    "obstacles": (msgs.Obstacles(stamp_s=0.0, seq=0, tick=1, source="truth", tracks=()),
                  "stamp_s", "tracks"),
    "goal": (msgs.Goal(stamp_s=0.0, seq=0, x_m=0.0, y_m=0.0, radius_m=1.0), "x_m", "radius_m"),
    "cmd_vel": (msgs.CmdVel(stamp_s=0.0, seq=0, tick=1, v_m_s=1.0, w_rad_s=0.0),
                "v_m_s", "w_rad_s"),
    "nav_state": (msgs.NavState(stamp_s=0.0, seq=0, tick=1, controller="attraction",
                                avoided_id=-1, direction=0, phase="none", theta_d_rad=0.0,
                                theta_e_rad=0.0, v_nominal_m_s=0.0, w_nominal_rad_s=0.0,
                                v_m_s=0.0, w_rad_s=0.0, G_v=0.0, G_w=0.0, T_s=0.0, V=0.0,
                                stability_ok=True), "theta_d_rad", "controller"),
}
WRONG_TYPE = msgs.WorldEvent(stamp_s=0.0, seq=0, tick=0, kind="started").encode()


def bad_payloads(topic: str) -> list[tuple[bytes, str]]:
    """(payload, the drop reason transport.Subscriber gives it) for one topic."""
    msg, nan_field, missing = _TEMPLATES[topic]
    with_nan: dict[str, Any] = msg.to_dict() | {nan_field: math.nan}
    without = {k: v for k, v in msg.to_dict().items() if k != missing}
    return [
        (b"\xff\x00\x9c garbage \x01", f"{topic}: bad payload"),
        (json.dumps(with_nan).encode(), f"{topic}: bad payload"),  # NaN is not JSON
        (WRONG_TYPE, f"{topic}: bad _schema"),
        (json.dumps(without).encode(), f"{topic}: bad {missing}"),
    ]


def test_malformed_payloads_are_dropped_counted_and_harmless(tmp_path: Path) -> None:
    for topic in SUBSCRIBER:  # the payloads are as bad as meant, before they go anywhere
        cls = topics.TOPICS[topic].type
        for blob, _ in bad_payloads(topic):
            with pytest.raises(msgs.MessageError):
                cls.decode(blob)
    scenario = small_scenario(tmp_path)
    # --open-bus: on the default authenticated bus only the stack's own services may put these
    # topics (tests/faults/test_bus_auth.py); here the decoders are the subject
    with running(scenario, tmp_path / "rt", "--realtime", "--open-bus") as run:
        with bus(run) as node:
            # Data from the world and from the navigator: our links to both are up, and with
            # them their subscriptions, so what we put reaches them.
            poses = node.subscribe("pose")
            cmds = node.subscribe("cmd_vel")
            stats = {s: node.subscribe(f"stats/{s}") for s in ("navigator", "world")}
            poses.wait_for(lambda p: p.tick >= 20, timeout_s=120.0)
            cmds.wait_for(timeout_s=60.0)
            for topic in SUBSCRIBER:
                key = topics.key("r1", topic)
                for blob, _ in bad_payloads(topic):
                    node.session.put(key, blob, congestion_control=zenoh.CongestionControl.BLOCK)

            def counted() -> bool:
                got = {s: sub.latest for s, sub in stats.items()}
                return all(m is not None and sum(m.dropped.values()) >= 8 + 4 * (s == "navigator")
                           for s, m in got.items())

            wait_until(counted, 60.0, "the services' stats to show the drops")
        code = run.wait()
        summary = run.summary()
        console = run.text()

    assert code == 0 and summary["outcome"] == "reached", console
    services = summary["services"]
    for service in ("navigator", "world"):
        mine = [t for t, s in SUBSCRIBER.items() if s == service]
        assert services[service]["dropped"] == {t: 4 for t in mine}, service
        reasons = Counter(r for t in mine for _, r in bad_payloads(t))
        assert services[service]["drop_reasons"] == dict(reasons), service
    assert services["logger"]["dropped"] == {t: 4 for t in SUBSCRIBER}
