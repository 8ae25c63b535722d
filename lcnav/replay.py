"""``lcnav replay LOG.mcap --node navigator``: a log's recorded inputs through a node, its
outputs compared with the recorded ones (openpilot's process_replay).

The node (services/navigator.py's NavigatorNode, services/estimator.py's EstimatorNode) is fed
every message of its input topics in the order the logger received them, one at a time, each
at its log time as the node's clock; what it publishes is compared, message by message in
order, with what the log holds on its output topics: every field but ``seq`` (the publisher's
counter) and those given with ``--ignore``. A lockstep log must match bit for bit (its outputs
do not depend on time); a real-time one depends on arrival times the log only approximates.

The report names, per output topic, the counts and the first differing message: its index,
tick, field and both values. Exit code 0: identical; 1: a difference.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import math
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from lcnav_core import estimation
from lcnav_core.errors import LcnavInputError
from lcnav_core.navigator import NavigatorParams
from lcnav_core.scenario import Scenario, load_scenario
from services.bus import messages as msgs
from services.bus import topics
from services.estimator import EstimatorNode
from services.navigator import NavigatorNode
from services.runner import NodeBase, Outputs, Received

NODES = ("navigator", "estimator")
IGNORED = ("seq",)


@dataclasses.dataclass(frozen=True)
class Difference:
    """The first recorded and replayed messages of a topic that differ."""

    index: int
    tick: int | None
    field: str
    recorded: Any
    replayed: Any


@dataclasses.dataclass(frozen=True)
class TopicReport:
    topic: str
    recorded: int
    replayed: int
    differing: int
    """Messages (at the same index in both) that differ."""
    first: Difference | None

    @property
    def same(self) -> bool:
        return self.first is None and self.recorded == self.replayed


@dataclasses.dataclass(frozen=True)
class ReplayReport:
    log: str
    node: str
    mode: str
    inputs: int
    topics: tuple[TopicReport, ...]

    @property
    def same(self) -> bool:
        return all(t.same for t in self.topics)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self) | {"same": self.same}


def read_log(path: Path, robot: str) -> list[tuple[str, int, msgs.Message]]:
    """(topic name, log time ns, message) of every lcnav message of ``robot`` in ``path``, in
    the order the logger wrote them (its receive order)."""
    if not path.is_file():
        raise LcnavInputError(f"log {str(path)!r} does not exist: give an MCAP file that "
                              "`lcnav up` wrote (DIR/log.mcap)")
    prefix = f"lcnav/{topics.check_name('robot', robot)}/"
    out = []
    with open(path, "rb") as fh:
        try:
            records = list(make_reader(fh).iter_messages(log_time_order=False))
        except Exception as exc:  # the mcap reader's errors have no common base
            raise LcnavInputError(f"log {str(path)!r} cannot be read ({exc}); a log cut short "
                                  "can be mended with `lcnav log recover`") from exc
    for _, channel, message in records:
        if not channel.topic.startswith(prefix):
            continue
        name = channel.topic[len(prefix):]
        spec = topics.TOPICS.get(name)
        if spec is not None:
            out.append((name, message.log_time, spec.type.decode(message.data)))
    return out


def _mode(log: list[tuple[str, int, msgs.Message]]) -> str:
    clocks = [m for t, _, m in log if t == "clock"]
    if not clocks:
        raise LcnavInputError("the log has no clock message: was it written by `lcnav up`?")
    return str(clocks[0].mode)  # type: ignore[attr-defined]


def _scenario(log: list[tuple[str, int, msgs.Message]], given: str | None) -> Scenario:
    if given is not None:
        return load_scenario(given)
    started = [m for t, _, m in log if t == "events" and m.kind == "started"]  # type: ignore[attr-defined]
    name = started[0].detail if started else ""  # type: ignore[attr-defined]
    try:
        return load_scenario(name)
    except (LcnavInputError, OSError) as exc:
        raise LcnavInputError(f"the log's scenario {name!r} is not a shipped one: give its "
                              f"file with --scenario ({exc})") from exc


def make_node(name: str, scenario: Scenario, mode: str, *, params: NavigatorParams | None = None,
              vehicle_limits: bool = False) -> NodeBase:
    """The node ``name`` as the stack ran it (``params``: the navigator's, default the
    scenario's)."""
    if name == "navigator":
        return NavigatorNode(params if params is not None else scenario.navigator,
                             scenario.sensor.sigma_m, lockstep=mode == "lockstep",
                             vehicle_limits=vehicle_limits)
    if name == "estimator":  # walls as chains exactly when the navigator uses them
        navigator = params if params is not None else scenario.navigator
        return EstimatorNode(scenario.sensor.sigma_m,
                             chain_cell_m=estimation.chain_cell_for(navigator))
    raise LcnavInputError(f"--node {name!r}: replay knows {', '.join(NODES)}")


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


def _fields(m: msgs.Message, ignore: Sequence[str]) -> Iterator[tuple[str, Any]]:
    for k, v in m.to_dict().items():
        if k not in ignore:
            yield k, v


def compare(topic: str, recorded: list[msgs.Message], replayed: list[msgs.Message],
            ignore: Sequence[str] = IGNORED) -> TopicReport:
    """Message i of ``recorded`` against message i of ``replayed``, field by field."""
    first, differing = None, 0
    for i, (a, b) in enumerate(zip(recorded, replayed, strict=False)):
        fb = dict(_fields(b, ignore))
        bad = [(k, v, fb.get(k)) for k, v in _fields(a, ignore) if not _same(v, fb.get(k))]
        if bad:
            differing += 1
            if first is None:
                first = Difference(i, getattr(a, "tick", None), *bad[0])
    return TopicReport(topic, len(recorded), len(replayed), differing, first)


def replay(path: str | Path, node: str = "navigator", *, robot: str = "r1",
           scenario: str | None = None, params: NavigatorParams | None = None,
           changes: Mapping[str, Any] | None = None,
           ignore: Sequence[str] = IGNORED) -> ReplayReport:
    """Feed the log's recorded inputs of ``node`` into it and compare its outputs.

    The navigator runs with ``params`` if given, else as `lcnav up` runs it: the scenario's
    parameters with the adaptive function and the safety mode on, then ``changes`` (field ->
    value; e.g. ``{"adaptive": False}`` for a run with --no-af)."""
    log = read_log(Path(path), robot)
    mode = _mode(log)
    sc = _scenario(log, scenario)
    if params is None:
        params = dataclasses.replace(sc.navigator, **({"adaptive": True, "safety": True}
                                                       | dict(changes or {})))
    n = make_node(node, sc, mode, params=params,
                  vehicle_limits=any(t == "vehicle_limits" for t, _, _ in log))
    wanted = {s.topic for s in n.subscriptions}
    replayed = Outputs()
    inputs = 0
    for topic, log_ns, msg in log:
        if topic in wanted:
            inputs += 1
            t = log_ns / 1e9
            replayed.extend(n.step(t, [Received(topic, msg, t, robot)]))
    reports = tuple(compare(t, [m for name, _, m in log if name == t], replayed.of(t), ignore)
                    for t, _ in n.publications)
    return ReplayReport(str(path), node, mode, inputs, reports)


def format_report(report: ReplayReport) -> str:
    lines = [f"replay of {report.node} on {report.log} ({report.mode}, {report.inputs} inputs)"]
    for t in report.topics:
        state = "identical" if t.same else f"{t.differing} differ"
        lines.append(f"  {t.topic}: {t.recorded} recorded, {t.replayed} replayed: {state}")
        if t.first is not None:
            d = t.first
            lines.append(f"    first difference: message {d.index} (tick {d.tick}), field "
                         f"{d.field}: recorded {d.recorded!r}, replayed {d.replayed!r}")
    lines.append("same outputs" if report.same else "outputs differ")
    return "\n".join(lines)


def _changes(args: argparse.Namespace) -> dict[str, Any]:
    """The NavigatorParams changes the command line asks for."""
    changes: dict[str, Any] = {"adaptive": not args.no_af, "safety": not args.no_safety}
    names = {f.name for f in dataclasses.fields(NavigatorParams)}
    for item in args.set or ():
        key, _, value = item.partition("=")
        if key not in names:
            close = difflib.get_close_matches(key, names, n=1)
            raise LcnavInputError(f"--set {item!r}: NavigatorParams has no field {key!r}"
                                  + (f"; did you mean {close[0]!r}?" if close else ""))
        try:
            changes[key] = json.loads(value)
        except json.JSONDecodeError as exc:
            raise LcnavInputError(f"--set {item!r}: the value must be JSON, e.g. 2.0, true "
                                  f"or \"paper\" ({exc})") from exc
    return changes


def _cmd_replay(args: argparse.Namespace) -> int:
    report = replay(args.log, args.node, robot=args.robot, scenario=args.scenario,
                    changes=_changes(args), ignore=(*IGNORED, *(args.ignore or ())))
    print(json.dumps(report.to_dict(), indent=2) if args.json else format_report(report))
    return 0 if report.same else 1


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "replay", help="feed a log's recorded inputs into a node and diff its outputs",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", help="an MCAP log written by `lcnav up` (DIR/log.mcap)")
    p.add_argument("--node", choices=NODES, default="navigator",
                   help="the node to replay (default navigator)")
    p.add_argument("--robot", default="r1", help="whose topics (default r1)")
    p.add_argument("--scenario", default=None,
                   help="the run's scenario, file or shipped name (default: the one the log's "
                   "'started' event names, if shipped)")
    p.add_argument("--no-af", action="store_true", help="as `lcnav up --no-af` ran")
    p.add_argument("--no-safety", action="store_true", help="as `lcnav up --no-safety` ran")
    p.add_argument("--set", action="append", metavar="FIELD=VALUE",
                   help="change a NavigatorParams field (JSON value), e.g. --set "
                   "k_p_1_s=2.0: the report shows where the changed navigator departs from "
                   "the log")
    p.add_argument("--ignore", action="append", metavar="FIELD",
                   help="a field not compared (besides seq), repeatable, e.g. stamp_s")
    p.add_argument("--json", action="store_true", help="the report as JSON")
    p.set_defaults(func=_cmd_replay)
