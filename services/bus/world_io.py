"""What a world service publishes about one tick and at the end of a run, from lcnav_core's
observation and metrics (shared by the world services; conversions stay in services.bus.convert).

`publish_perception` sends truth, scan and (under `truth` perception) obstacles for one tick;
`run_result` builds the final RunResult from the metrics accumulator.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from lcnav_core.metrics import MetricsAccumulator
from lcnav_core.scenario import Scenario
from lcnav_core.world_tick import Observation, WorldModel
from services.bus import convert
from services.bus import messages as msgs
from services.bus.transport import Publisher


def publish_perception(pub: Mapping[str, Publisher[Any]], scenario: Scenario, world: WorldModel,
                       obs: Observation, t_s: float, tick: int, stamp_s: float, perception: str,
                       row: int = 0, with_truth: bool = True) -> None:
    """Publish truth (if ``with_truth``), the world's scan and, under ``truth`` perception, the
    discovered true ellipses as obstacles, for batch row ``row`` of ``obs`` (a robot of a
    crowd; its scan from lcnav_core.world_tick.world_observe)."""
    sensor = scenario.sensor
    if with_truth:
        pub["truth"].publish(convert.truth_msg(scenario, obs.truth[row:row + 1],
                                               obs.truth_velocity[row:row + 1], tick, stamp_s))
    scan = obs.scans[row]
    assert scan is not None, "the world scans every running robot"
    pub["scan"].publish(convert.scan_to_msg(scan, tick, stamp_s, sensor.angle_min_rad,
                                            sensor.angle_increment_rad))
    if perception == "truth":
        view = obs.truth_view(world)
        tracks = [convert.track_fields(view.ids[row, i], view.ellipses[row, i],
                                       view.velocity[row, i], last_seen_s=t_s)
                  for i in np.nonzero(view.valid[row])[0]]
        pub["obstacles"].publish(convert.obstacles_msg(tracks, tick, stamp_s, "truth"))


def run_result(acc: MetricsAccumulator, outcome: str, t_s: float, pose: np.ndarray, seed: int,
               stamp_s: float, missed_ticks: int = 0, stale_stops: int = 0,
               row: int = 0) -> msgs.RunResult:
    """The RunResult of batch row ``row`` (``outcome``: reached, collision, timeout or
    stopped; ``pose`` (3,) its final pose)."""
    summary = acc.summary(row, t_s, outcome == "reached",
                          outcome in ("collision", "struck_while_stopped"))
    return msgs.RunResult(
        stamp_s=stamp_s, seq=0, outcome=outcome,  # type: ignore[arg-type]
        metrics=msgs.EpisodeMetrics(**summary),
        final_pose=tuple(float(v) for v in pose),  # type: ignore[arg-type]
        seed=seed, missed_ticks=missed_ticks, stale_stops=stale_stops)
