"""`lcnav-estimator`: the ellipse estimator (SPEC §2) as a process.

Each scan becomes an estimator step (lcnav_core.estimation) and one `obstacles` message for
the same tick, with source "estimated". Lockstep or real time makes no difference here: it
answers every scan in order.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from lcnav_core import estimation
from lcnav_core.errors import LcnavInputError
from services import convert, transport
from services import messages as msgs
from services.service import parse, service_parser, stop_event


def main(argv: Sequence[str] | None = None) -> int:
    parser = service_parser("estimator", __doc__.split("\n\n")[0])
    args, scenario = parse(parser, argv)
    assert scenario is not None
    params = estimation.EstimatorParams()
    sigma = scenario.sensor.sigma_m
    stop = stop_event()
    with transport.open_node(transport.config_from_args(args), args.robot, "estimator") as node:
        scans = node.subscribe("scan", queue_size=1024)
        out = node.publisher("obstacles")
        node.declare_alive()
        state = estimation.initial_state()
        while not stop.is_set():
            msg = scans.get(timeout_s=0.2)
            if msg is None:
                node.publish_stats(time.time())
                continue
            try:
                scan = convert.scan_from_msg(msg, sigma)
                state, tracks = estimation.estimator_step(state, scan, params)
            except LcnavInputError as exc:  # e.g. a scan older than the last one
                node.counters.drop("scan", f"scan: {exc}"[:120])
                continue
            out.publish(msgs.Obstacles(
                stamp_s=msg.stamp_s, seq=0, tick=msg.tick, source="estimated",
                tracks=tuple(convert.track_msg(t.id, t.ellipse, t.velocity_m_s, t.n_points,
                                               t.last_seen_s, t.covariance) for t in tracks)))
            node.publish_stats(time.time())
        node.publish_stats(time.time(), force=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
