"""Where af+sm's I_v comes from, per family: each tick's |dv| split over its causes.

    .venv/bin/python benchmarks/speed_decomposition.py [--family random,clutter]
        [--episodes 30] [--seed 0] [--set start_full_speed_rad=0 ...]

Truth perception, af+sm, the family's scenes (`lcnav bench`'s). A tick's change of the
applied speed dv is the sum of the changes of step 10's nominal speed ("eq 9": its
exp(-K_v/d) and heading factors, lcnav's start rule included), of the adaptive term with
the saturation (v_unfiltered - v_nominal: "adaptive") and of the safety layer's change
(v - v_unfiltered, by the layer's code that tick or the one before: "layer:<code>"); |dv|
is shared among the terms that pushed the same way as dv, in proportion, so the shares add
up to I_v. Orthogonally, by context: the first second ("start"), within 1 s after a switch
event ("after an event"), else avoidance or attraction (in attraction, mostly eq 9's
slowing for the target: 1 -> 0.63 m/s at R_T). Averages over the reached episodes.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections import defaultdict

import numpy as np

from lcnav.bench import family_episode
from lcnav_core.navigator import AVOIDANCE
from lcnav_core.safety import FILTER_NAMES
from lcnav_core.scenario import GeneratorParams
from lcnav_core.sim import run_episodes


def _value(text: str) -> float | bool | str:
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def decompose(trace: dict[str, list[float]]) -> tuple[dict[str, float], dict[str, float]]:
    """The causes' and the contexts' shares of one episode's I_v."""
    v, vu, vn = (np.array(trace[k]) for k in ("v", "v_unfiltered", "v_nominal"))
    code, events = np.array(trace["filter_code"], int), np.array(trace["events"], int)
    controller, t = np.array(trace["controller"], int), np.array(trace["t_s"])
    layer, adaptive = v - vu, vu - vn
    event_ticks = np.nonzero(events)[0]
    causes: dict[str, float] = defaultdict(float)
    contexts: dict[str, float] = defaultdict(float)
    for k in range(1, len(v)):
        dv = v[k] - v[k - 1]
        if dv == 0.0:
            continue
        parts = {"eq 9": vn[k] - vn[k - 1], "adaptive": adaptive[k] - adaptive[k - 1],
                 "layer:" + FILTER_NAMES[int(code[k] or code[k - 1])]: layer[k] - layer[k - 1]}
        pushes = {name: max(0.0, float(np.sign(dv)) * x) for name, x in parts.items()}
        total = sum(pushes.values())
        for name, x in pushes.items():
            if total > 0.0:
                causes[name] += abs(dv) * x / total
        if t[k] < 1.0:
            context = "start"
        elif np.any((event_ticks <= k) & (k - event_ticks < 20)):
            context = "after an event"
        else:
            context = "avoidance" if controller[k] == AVOIDANCE else "attraction"
        contexts[context] += abs(dv)
    return causes, contexts


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--family", default="random,clutter,narrow,movers")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="NavigatorParams fields to change, e.g. start_full_speed_rad=0")
    args = p.parse_args()
    changes = {k: _value(v) for k, v in (item.split("=", 1) for item in args.set)}
    for family in args.family.split(","):
        scenes = [family_episode(family, GeneratorParams(), args.seed, i)
                  for i in range(args.episodes)]
        params = [dataclasses.replace(s.navigator, **changes) for s in scenes]
        results = run_episodes(scenes, params, list(range(args.episodes)), "truth",
                               record=range(args.episodes))
        causes: dict[str, float] = defaultdict(float)
        contexts: dict[str, float] = defaultdict(float)
        reached = [r for r in results if r.outcome == "reached"]
        for r in reached:
            c, x = decompose(r.trace)
            for name, value in c.items():
                causes[name] += value / len(reached)
            for name, value in x.items():
                contexts[name] += value / len(reached)
        i_v = np.mean([r.metrics["I_v"] for r in reached])
        print(f"{family}: {len(reached)}/{args.episodes} reached, I_v {i_v:.2f}, time to "
              f"target {np.mean([r.metrics['time_to_target_s'] for r in reached]):.2f} s")
        for title, shares in (("cause", causes), ("context", contexts)):
            print(f"  by {title}: " + ", ".join(
                f"{name} {value:.2f}" for name, value in sorted(shares.items(),
                                                                 key=lambda kv: -kv[1])))


if __name__ == "__main__":
    main()
