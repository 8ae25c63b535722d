"""`lcnav-estimator`: the ellipse estimator (SPEC §2) as a process.

Each scan becomes an estimator step (lcnav_core.estimation) and one `obstacles` message for
the same tick, with source "estimated". Lockstep or real time makes no difference here: it
answers every scan in order; a scan it cannot use (e.g. older than the last one) is a counted
drop.
"""

from __future__ import annotations

from collections.abc import Sequence

from lcnav_core import estimation
from lcnav_core.errors import LcnavInputError
from services.bus import convert, transport
from services.bus import messages as msgs
from services.runner import NodeBase, Outputs, Received, Subscription, run_node
from services.service import parse, service_parser, stop_event


class EstimatorNode(NodeBase):
    """The estimator service's logic (services/runner.py): scans in, obstacles out.

    ``sigma_m``: the scans' range noise, m; ``params``: the estimator's parameters;
    ``chain_cell_m``: walls are published as the links round their points on this grid
    (`estimation.chained_estimates`, `estimation.chain_cell_for` the scenario's navigator;
    0: every track one ellipse)."""

    service = "estimator"
    subscriptions = (Subscription("scan"),)
    publications = (("obstacles", None),)

    def __init__(self, sigma_m: float,
                 params: estimation.EstimatorParams | None = None,
                 chain_cell_m: float = 0.0) -> None:
        self.sigma_m = sigma_m
        self.chain_cell_m = chain_cell_m
        self.params = params if params is not None else estimation.EstimatorParams()
        self.state = estimation.initial_state()

    def step(self, now_s: float, inputs: Sequence[Received]) -> Outputs:
        out = Outputs()
        for r in inputs:
            msg: msgs.Scan = r.msg
            try:
                scan = convert.scan_from_msg(msg, self.sigma_m)
                self.state, tracks = estimation.estimator_step(self.state, scan, self.params)
                tracks = estimation.chained_estimates(self.state, tracks, self.chain_cell_m)
            except LcnavInputError as exc:  # e.g. a scan older than the last one
                out.drops.append(("scan", f"scan: {exc}"[:120]))
                continue
            out.publish("obstacles", convert.obstacles_msg(
                [convert.track_fields(t.id, t.ellipse, t.velocity_m_s, t.n_points,
                                      t.last_seen_s, t.covariance) for t in tracks],
                msg.tick, msg.stamp_s, "estimated"))
        return out


def main(argv: Sequence[str] | None = None) -> int:
    args, scenario = parse(service_parser("estimator", __doc__.split("\n\n")[0]), argv)
    assert scenario is not None
    node = EstimatorNode(scenario.sensor.sigma_m,
                         chain_cell_m=estimation.chain_cell_for(scenario.navigator))
    return run_node(node, transport.config_from_args(args), args.robot, stop_event())


if __name__ == "__main__":
    raise SystemExit(main())
