"""A recorded run as the distributed stack would publish it, for render tests and benchmarks.

`run_messages` runs the default scenario in process (lcnav_core.sim.run_one) and turns its
trace into the messages the world, perception and navigator services publish on each tick
(clock, pose, truth, obstacles, nav_state, cmd_vel, and a final world event), with sim-time
stamps. `write_mcap` stores them as the logger does: one channel per key expression, JSON
message encoding, the message's JSON Schema.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from mcap.writer import Writer

from lcnav_core.navigator import CONTROLLER_NAMES, PHASE_NAMES, event_names
from lcnav_core.scenario import Scenario, load_scenario
from lcnav_core.sim import EpisodeResult, run_one
from services.bus import convert, topics
from services.bus import messages as m

Item = tuple[str, m.Message]  # (topic name, message)


def run_messages(scenario: Scenario | None = None, seed: int = 0, source: str = "estimated",
                 collision_at_tick: int | None = None,
                 ) -> tuple[Scenario, EpisodeResult, list[Item]]:
    """(scenario, result, messages in publication order) of one in-process run."""
    s = scenario or load_scenario("default")
    r = run_one(s, seed=seed)
    assert r.trace is not None
    tr = r.trace
    truth_obs = [m.TruthObstacle(id=o.id, kind=o.kind, ellipse=o.ellipse, vertices=o.vertices)
                 for o in s.obstacles]
    tracks = [convert.track_msg(o.id, o.ellipse, (0.0, 0.0)) for o in s.obstacles]
    out: list[Item] = [("goal", m.Goal(stamp_s=0.0, seq=0, x_m=s.target[0], y_m=s.target[1],
                                       radius_m=s.target[2]))]
    dt = s.navigator.dt_s
    for i, t in enumerate(tr["t_s"]):
        out.append(("clock", m.Clock(stamp_s=t, seq=i, tick=i, t_s=t, dt_s=dt, mode="lockstep")))
        out.append(("pose", m.Pose(stamp_s=t, seq=i, tick=i, x_m=tr["x_m"][i], y_m=tr["y_m"][i],
                                   theta_rad=tr["theta_rad"][i], v_m_s=tr["v"][i],
                                   w_rad_s=tr["w"][i])))
        out.append(("truth", m.Truth(stamp_s=t, seq=i, tick=i, obstacles=truth_obs,
                                     target=list(s.target))))
        out.append(("obstacles", m.Obstacles(stamp_s=t, seq=i, tick=i, source=source,
                                             tracks=tracks)))
        out.append(("nav_state", m.NavState(
            stamp_s=t, seq=i, tick=i, controller=CONTROLLER_NAMES[int(tr["controller"][i])],
            avoided_id=int(tr["avoided_id"][i]), direction=int(tr["direction"][i]),
            phase=PHASE_NAMES[int(tr["phase"][i])], theta_d_rad=tr["theta_d"][i],
            theta_e_rad=tr["theta_e"][i], v_nominal_m_s=tr["v_nominal"][i],
            w_nominal_rad_s=tr["w_nominal"][i], v_m_s=tr["v"][i], w_rad_s=tr["w"][i],
            G_v=tr["g_v"][i], G_w=tr["g_w"][i], T_s=tr["T_s"][i], V=tr["V"][i],
            stability_ok=bool(tr["stability_ok"][i]),
            events=event_names(int(tr["events"][i])))))
        out.append(("cmd_vel", m.CmdVel(stamp_s=t, seq=i, tick=i, v_m_s=tr["v"][i],
                                        w_rad_s=tr["w"][i])))
        if collision_at_tick == i:
            out.append(("events", m.WorldEvent(stamp_s=t, seq=0, tick=i, kind="collision",
                                               detail="test")))
    t_end = tr["t_s"][-1]
    out.append(("events", m.WorldEvent(stamp_s=t_end, seq=1, tick=len(tr["t_s"]) - 1,
                                       kind=r.outcome, detail="")))
    return s, r, out


def write_mcap(path: Path, items: Iterable[Item], robot: str = "r1") -> Path:
    """Write `items` as the logger does (log time = stamp, ns)."""
    with path.open("wb") as f:
        w = Writer(f, chunk_size=64 * 1024)
        w.start(profile="", library="lcnav-tests")
        channels: dict[str, int] = {}
        schemas: dict[str, int] = {}
        for name, msg in items:
            key = topics.key(robot, name)
            if key not in channels:
                cls = type(msg)
                if cls.SCHEMA not in schemas:
                    schemas[cls.SCHEMA] = w.register_schema(
                        name=cls.SCHEMA, encoding="jsonschema",
                        data=json.dumps(cls.json_schema()).encode())
                channels[key] = w.register_channel(topic=key, message_encoding="json",
                                                   schema_id=schemas[cls.SCHEMA])
            ns = round(msg.stamp_s * 1e9)
            w.add_message(channel_id=channels[key], log_time=ns, publish_time=ns,
                          data=msg.encode(), sequence=msg.seq)
        w.finish()
    return path
