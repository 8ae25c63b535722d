"""The navigator process in MAVLink mode (`--vehicle-limits`), over real Zenoh on 127.0.0.1:
no motion before the bridge's vehicle_limits arrive, then the vehicle's limits bound its
commands (car-like SITL rover: |w| <= v_max / R = 1 / 0.9 rad/s instead of the scenario's 2).
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from emulators.rover_sim import RoverParams
from services.bus import messages as msgs
from services.bus import transport
from services.mavlink import params as vp
from tests.services.mavlink.helpers import wait_for

pytestmark = pytest.mark.stack

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_navigator_waits_for_the_vehicle_limits_then_plans_with_them(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    cfg = transport.make_config(None, connect=[endpoint])
    cmds: list[msgs.CmdVel] = []
    states: list[msgs.NavState] = []
    with transport.open_node(cfg, "r1", "test") as node:
        node.subscribe("cmd_vel", callback=cmds.append)
        node.subscribe("nav_state", callback=states.append)
        pub = {n: node.publisher(n) for n in ("pose", "obstacles", "goal", "vehicle_limits")}
        node.declare_alive()
        log_path = tmp_path / "navigator.log"
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "services.navigator", "--robot", "r1", "--connect",
                 endpoint, "--mode", "realtime", "--vehicle-limits", "--scenario", "default"],
                cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        stop = threading.Event()

        def feed() -> None:
            # The robot faces 0.6 rad off the goal: the navigator turns as hard as it may
            # (K_p theta_e = 2.4 rad/s without the vehicle's bound) while it drives.
            tick = 0
            while not stop.wait(0.05):
                now = time.time()
                pub["goal"].publish(msgs.Goal(stamp_s=now, seq=0, x_m=10.0, y_m=0.0,
                                              radius_m=0.2))
                pub["obstacles"].publish(msgs.Obstacles(stamp_s=now, seq=0, tick=tick,
                                                        source="truth", tracks=()))
                pub["pose"].publish(msgs.Pose(stamp_s=now, seq=0, tick=tick, x_m=0.0, y_m=0.0,
                                              theta_rad=0.6, v_m_s=0.0, w_rad_s=0.0))
                tick += 1

        feeder = threading.Thread(target=feed, daemon=True)
        try:
            node.wait_for_alive(["navigator"], timeout_s=60.0)
            feeder.start()
            wait_for(lambda: len(cmds) >= 20, 30.0, "20 commands before the limits")
            assert all(c.v_m_s == 0.0 and c.w_rad_s == 0.0 for c in cmds)
            assert "vehicle's limits" in states[-1].stop_reason
            sitl = {k: v for k, (v, _) in RoverParams().parameters().items()}
            limits = vp.derive_limits("ardupilot", sitl, wp_speed_default_m_s=2.0,
                                      command_timeout_s=0.5)
            pub["vehicle_limits"].publish(limits)
            n0 = len(cmds)
            wait_for(lambda: len(cmds) >= n0 + 20 and any(c.v_m_s > 0.0 for c in cmds[n0:]),
                     30.0, "driving commands after the limits")
            driving = cmds[n0 + 5:]
            assert max(abs(c.w_rad_s) for c in driving) <= 1.0 / 0.9 + 1e-12  # not 2 rad/s
            assert max(c.v_m_s for c in driving) <= 1.0  # WP_SPEED 5 does not raise v_max
            assert states[-1].stop_reason == ""
            text = log_path.read_text()
            assert "vehicle limits: ackermann, r_min 0.9 m, v_max 1 m/s, w_max 1.111" in text
            assert "decel 0.8 m/s^2, command timeout 0.5 s" in text
        finally:
            stop.set()
            proc.terminate()
            proc.wait(timeout=15)
