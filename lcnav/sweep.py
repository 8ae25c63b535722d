"""`lcnav sweep SPEC.yaml`: a grid or random search over navigator and estimator parameters,
scenario families, perception and seeds, run as chunks of episodes on a Dask cluster.

A *setting* is one value per swept parameter; a *cell* is a setting on one family, one
perception and one scenario seed, run for `episodes` scenarios under every mode (noaf, af,
af+sm). Episode i of a family and seed is the same scenario in every setting (it is drawn
from the stream (seed, i) with the default navigator parameters), so settings are compared
on the same scenes (paired), as the modes are.

Outputs in DIR: `sweep.parquet` and `sweep.csv` (one row per episode and mode),
`summary.parquet` and `summary.csv` (one row per setting, family, perception and mode),
`sweep.md`, `pareto.png`, `sensitivity.png`, `paired.png`, `distributions.png`, and
`cells/`, one Parquet file per finished chunk, named by a hash of its cell's settings. A
sweep that was interrupted and started again with the same output directory reuses the
chunks already there and runs only the missing episodes (`--fresh` starts over).

Families: a family name maps to a scenario generator through `family_scenario`; today
`random` (SPEC §4's generator, `lcnav_core.scenario.random_scenario`), with the
`GeneratorParams` a family entry gives (`generator: {obstacles: 25}`).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import json
import math
import os
import sys
import time
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from lcnav_core import families
from lcnav_core.config import _suggest, from_mapping
from lcnav_core.errors import LcnavInputError
from lcnav_core.navigator import NavigatorParams
from lcnav_core.scenario import GeneratorParams, Scenario
from lcnav_core.sim import run_episodes

# Bump when a change to the code changes the episodes' results: old chunk files are then
# not reused (their key no longer matches).
RESULTS_VERSION = 5  # 2: the safety layer, groups, dwell, movers; 3: chains, stall reversal,
# the movers look-ahead, the car escape; 4: the path past walls, the estimator's walls as chains;
# 5: the start rule, the path through clutter, the yield's clearance, the car's approach and
# gear dwell, the estimator's long tracks
MODE_NAMES = ("noaf", "af", "af+sm")

# --- families -------------------------------------------------------------------------------

# A family generator draws episode i of its family for a seed, with a GeneratorParams.
FamilyGenerator = Callable[[int, int, GeneratorParams], Scenario]


def _family(family: str) -> FamilyGenerator:
    def make(seed: int, episode: int, gen: GeneratorParams) -> Scenario:
        from lcnav.bench import family_episode

        return family_episode(family, gen, seed, episode)

    return make


# The benchmark families of lcnav_core.families, drawn as `lcnav bench --family` draws them.
SCENARIO_FAMILIES: dict[str, FamilyGenerator] = {f: _family(f) for f in families.FAMILIES}


def family_scenario(family: str, generator: GeneratorParams, seed: int, episode: int,
                    ) -> Scenario:
    """Episode `episode` of family `family` with scenario seed `seed`: drawn from its own
    stream (seed, episode), so it does not depend on how many others are drawn, nor on the
    setting it runs under. For `random` this is `lcnav bench`'s scenario (same stream)."""
    try:
        make = SCENARIO_FAMILIES[family]
    except KeyError:
        raise LcnavInputError(
            f"unknown scenario family '{family}'{_suggest(family, list(SCENARIO_FAMILIES))}"
        ) from None
    return make(seed, episode, generator)


# --- the spec --------------------------------------------------------------------------------


@dataclass(frozen=True)
class FamilySpec:
    """One entry of `families:`. `name` labels it in the tables; `family` is the generator
    (default: the name); `generator` overrides GeneratorParams fields."""

    name: str
    family: str = ""
    generator: GeneratorParams = GeneratorParams()

    @property
    def generator_name(self) -> str:
        return self.family or self.name

    def __post_init__(self) -> None:
        if not self.name:
            raise LcnavInputError("families[]: every family needs a name")
        if self.generator_name not in SCENARIO_FAMILIES:
            known = list(SCENARIO_FAMILIES)
            raise LcnavInputError(f"family '{self.generator_name}' is not a scenario family"
                                  f"{_suggest(self.generator_name, known)}")


@dataclass(frozen=True)
class Axis:
    """One swept parameter: `group.field` with grid values (or choices), or a random range."""

    group: Literal["navigator", "estimator"]
    field: str
    values: tuple[Any, ...] = ()
    low: float | None = None
    high: float | None = None
    log: bool = False

    @property
    def name(self) -> str:
        return f"{self.group}.{self.field}"


@dataclass(frozen=True)
class SweepSpec:
    """A sweep (see the module docstring and deploy/sweeps/example.yaml)."""

    name: str = "sweep"
    search: Literal["grid", "random"] = "grid"
    samples: int = 10  # random search: how many settings are drawn
    sample_seed: int = 0  # random search: the draw's seed
    episodes: int = 100  # scenarios per cell
    seeds: tuple[int, ...] = (0,)  # scenario seeds: each a different set of scenarios
    perception: tuple[Literal["truth", "estimated"], ...] = ("truth",)
    modes: tuple[str, ...] = MODE_NAMES
    chunk_episodes: int = 25  # scenarios per task (all modes of a scenario run together)
    families: tuple[FamilySpec, ...] = (FamilySpec("random"),)
    parameters: tuple[Axis, ...] = ()  # parsed by load_spec from a mapping
    navigator: NavigatorParams = NavigatorParams()  # the base every setting changes
    estimator: Any = None  # EstimatorParams (imported lazily: it loads the numba kernels)

    def __post_init__(self) -> None:
        for name in ("samples", "episodes", "chunk_episodes"):
            if getattr(self, name) < 1:
                raise LcnavInputError(f"{name} must be >= 1, got {getattr(self, name)}")
        for m in self.modes:
            if m not in MODE_NAMES:
                raise LcnavInputError(f"modes: unknown mode '{m}'{_suggest(m, list(MODE_NAMES))}")
        for key, values in (("modes", self.modes), ("seeds", self.seeds),
                            ("perception", self.perception),
                            ("families", [f.name for f in self.families])):
            if not values:
                raise LcnavInputError(f"{key}: give at least one")
            if len(set(values)) != len(values):
                raise LcnavInputError(f"{key}: an entry is listed twice")
        if len({a.name for a in self.parameters}) != len(self.parameters):
            raise LcnavInputError("parameters: a parameter is listed twice")


def _params_classes() -> dict[str, type]:
    from lcnav_core.estimation import EstimatorParams

    return {"navigator": NavigatorParams, "estimator": EstimatorParams}


def _parse_axis(key: Any, value: Any, search: str, where: str) -> Axis:
    classes = _params_classes()
    group, _, name = str(key).partition(".")
    if group not in classes or not name:
        raise LcnavInputError(f"{where}: '{key}' should be navigator.FIELD or estimator.FIELD "
                              "(e.g. navigator.k_p_1_s)")
    cls = classes[group]
    fields = [f.name for f in dataclasses.fields(cls)]
    if name not in fields:
        raise LcnavInputError(f"{where}: {group} has no field '{name}'{_suggest(name, fields)}")
    if group == "navigator" and name in ("adaptive", "safety"):
        raise LcnavInputError(f"{where}: navigator.{name} is set by the modes; sweep "
                              "`modes: [noaf, af, af+sm]` instead")

    def check(v: Any, at: str) -> Any:
        # Validates the value's type and range against the defaults of the other fields.
        return getattr(from_mapping(cls, {name: v}, at), name)

    if isinstance(value, list):
        if not value:
            raise LcnavInputError(f"{where}: give at least one value")
        vals = tuple(check(v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(set(vals)) != len(vals):
            raise LcnavInputError(f"{where}: a value is listed twice")
        return Axis(group, name, values=vals)  # type: ignore[arg-type]
    if isinstance(value, Mapping):
        if search != "random":
            raise LcnavInputError(f"{where}: a range {{low, high}} needs `search: random`; a "
                                  "grid takes a list of values")
        unknown = set(value) - {"low", "high", "log"}
        if unknown:
            k = sorted(map(str, unknown))[0]
            raise LcnavInputError(
                f"{where}: unknown key '{k}'{_suggest(k, ['low', 'high', 'log'])}")
        hint = typing.get_type_hints(cls)[name]
        if hint not in (float, int):
            raise LcnavInputError(f"{where}: {group}.{name} is not a number; give a list of "
                                  "choices")
        try:
            low, high = float(value["low"]), float(value["high"])
        except (KeyError, TypeError, ValueError):
            raise LcnavInputError(f"{where}: a range needs numbers low and high") from None
        log = value.get("log", False)
        if not isinstance(log, bool):
            raise LcnavInputError(f"{where}.log: expected true or false")
        if not (math.isfinite(low) and math.isfinite(high) and low < high) or (log and low <= 0):
            raise LcnavInputError(f"{where}: need low < high (and low > 0 with log)")
        check(int(low) if hint is int else low, f"{where}.low")
        check(int(high) if hint is int else high, f"{where}.high")
        return Axis(group, name, low=low, high=high, log=log)  # type: ignore[arg-type]
    raise LcnavInputError(f"{where}: give a list of values (or, with `search: random`, a "
                          "range {low: ..., high: ...})")


def spec_from_mapping(data: Any, where: str = "sweep") -> SweepSpec:
    """Validate a sweep spec mapping (from YAML) into a SweepSpec."""
    if not isinstance(data, Mapping):
        raise LcnavInputError(f"{where}: expected a mapping of keys to values")
    data = dict(data)
    params = data.pop("parameters", None) or {}
    estimator = data.pop("estimator", None)
    families = data.get("families")
    if isinstance(families, list):  # a bare name is a family with the default generator
        data["families"] = [{"name": f} if isinstance(f, str) else f for f in families]
    for key in ("seeds", "perception", "modes"):
        if isinstance(data.get(key), (int, str)):
            data[key] = [data[key]]
    spec = from_mapping(SweepSpec, data, where)
    if not isinstance(params, Mapping):
        raise LcnavInputError(f"{where}.parameters: expected a mapping of "
                              "navigator.FIELD / estimator.FIELD to values")
    axes = tuple(_parse_axis(k, v, spec.search, f"{where}.parameters.{k}")
                 for k, v in params.items())
    est: Any = from_mapping(_params_classes()["estimator"], estimator, f"{where}.estimator")
    spec = dataclasses.replace(spec, parameters=axes, estimator=est)
    settings(spec)  # every combination must be a valid parameter set: fail before running
    return spec


def load_spec(path: str | Path) -> SweepSpec:
    import yaml

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise LcnavInputError(f"{p}: cannot read the sweep spec ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise LcnavInputError(f"{p}: not valid YAML ({exc})") from None
    return spec_from_mapping(data, p.name)


# --- settings, cells, chunks -----------------------------------------------------------------


@dataclass(frozen=True)
class Setting:
    index: int
    values: tuple[tuple[str, Any], ...]  # (axis name, value), in spec order
    navigator: NavigatorParams
    estimator: Any

    @property
    def label(self) -> str:
        return ", ".join(f"{k.split('.', 1)[1]}={_fmt_value(v)}" for k, v in self.values) \
            or "defaults"


def _fmt_value(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _draw(axis: Axis, rng: np.random.Generator) -> Any:
    if axis.values:
        return axis.values[int(rng.integers(len(axis.values)))]
    assert axis.low is not None and axis.high is not None
    if axis.log:
        x = math.exp(rng.uniform(math.log(axis.low), math.log(axis.high)))
    else:
        x = float(rng.uniform(axis.low, axis.high))
    classes = _params_classes()
    return round(x) if typing.get_type_hints(classes[axis.group])[axis.field] is int else x


def settings(spec: SweepSpec) -> list[Setting]:
    """The settings of a sweep, in a fixed order: the grid's product in spec order, or
    `samples` draws from a generator seeded with `sample_seed`."""
    axes = spec.parameters
    if spec.search == "grid":
        combos: list[tuple[Any, ...]] = list(itertools.product(*(a.values for a in axes)))
    else:
        rng = np.random.default_rng(spec.sample_seed)
        combos = [tuple(_draw(a, rng) for a in axes) for _ in range(spec.samples)]
    out = []
    for i, combo in enumerate(combos):
        nav = {a.field: v for a, v in zip(axes, combo, strict=True) if a.group == "navigator"}
        est = {a.field: v for a, v in zip(axes, combo, strict=True) if a.group == "estimator"}
        values = tuple((a.name, v) for a, v in zip(axes, combo, strict=True))
        try:
            navigator = dataclasses.replace(spec.navigator, **nav)
            estimator = dataclasses.replace(spec.estimator, **est) if spec.estimator else None
        except (LcnavInputError, TypeError, ValueError) as exc:
            label = ", ".join(f"{k}={v}" for k, v in values)
            raise LcnavInputError(f"sweep setting {i} ({label}): {exc}") from None
        out.append(Setting(i, values, navigator, estimator))
    return out


@dataclass(frozen=True)
class Cell:
    setting: Setting
    family: FamilySpec
    perception: str
    seed: int
    modes: tuple[str, ...]

    @property
    def key(self) -> str:
        """A hash of everything that decides the cell's results (not of its labels)."""
        payload = {
            "version": RESULTS_VERSION,
            "navigator": dataclasses.asdict(self.setting.navigator),
            "estimator": (dataclasses.asdict(self.setting.estimator)
                          if self.perception == "estimated" else None),
            "family": self.family.generator_name,
            "generator": dataclasses.asdict(self.family.generator),
            "perception": self.perception, "seed": self.seed, "modes": list(self.modes),
        }
        text = json.dumps(payload, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:20]


def cells(spec: SweepSpec) -> list[Cell]:
    return [Cell(s, f, p, seed, spec.modes) for s in settings(spec) for f in spec.families
            for p in spec.perception for seed in spec.seeds]


@dataclass(frozen=True)
class Chunk:
    """One task: some episodes of one cell, every mode."""

    key: str  # the cell's key
    family: str
    generator: GeneratorParams
    seed: int
    episodes: tuple[int, ...]
    modes: tuple[str, ...]
    navigator: NavigatorParams
    estimator: Any
    perception: str

    @property
    def name(self) -> str:
        return f"{self.key}_{self.episodes[0]:06d}_{len(self.episodes)}"


METRIC_COLUMNS: tuple[tuple[str, str], ...] = (
    ("I_v", "float64"), ("I_w", "float64"), ("time_to_target_s", "float64"),
    ("path_length_m", "float64"), ("min_clearance_m", "float64"), ("duration_s", "float64"),
    ("stability_violations", "int64"), ("ticks", "int64"), ("controller_switch", "int64"),
    ("obstacle_switch", "int64"), ("phase_repulsive", "int64"), ("setpoint_jump", "int64"),
    ("target_change", "int64"))
CHUNK_COLUMNS: tuple[tuple[str, str], ...] = (
    ("episode", "int64"), ("mode", "string"), ("outcome", "string"), ("noise_seed", "int64"),
    *METRIC_COLUMNS)


def run_chunk(chunk: Chunk) -> dict[str, list[Any]]:
    """Run a chunk (on a worker): its rows as columns, ordered by episode then mode."""
    from lcnav.bench import MODES

    scenarios, params, seeds, rows = [], [], [], []
    for i in chunk.episodes:
        scenario = family_scenario(chunk.family, chunk.generator, chunk.seed, i)
        for mode in chunk.modes:
            scenarios.append(scenario)
            # The family's vehicle (the car-like one of `ackermann`), as lcnav bench runs it.
            base = families.family_navigator(chunk.family, chunk.navigator)
            params.append(dataclasses.replace(base, **MODES[mode]))
            seeds.append(chunk.seed * 1_000_003 + i)  # lcnav bench's noise seed of episode i
            rows.append((i, mode))
    results = run_episodes(scenarios, params, seeds, chunk.perception,
                           estimator_params=chunk.estimator)
    cols: dict[str, list[Any]] = {name: [] for name, _ in CHUNK_COLUMNS}
    for (i, mode), r in zip(rows, results, strict=True):
        m = {**r.metrics, **r.metrics["events"]}
        cols["episode"].append(i)
        cols["mode"].append(mode)
        cols["outcome"].append(r.outcome)
        cols["noise_seed"].append(r.seed)
        for name, _ in METRIC_COLUMNS:
            cols[name].append(m[name])
    return cols


# --- running, resuming -----------------------------------------------------------------------


def _schema(columns: Sequence[tuple[str, str]]) -> Any:
    import pyarrow as pa

    return pa.schema([(n, pa.string() if t == "string" else getattr(pa, t)())
                      for n, t in columns])


def _write_table(table: Any, path: Path) -> None:
    """Write atomically: a file that exists is complete (an interrupt leaves only a .tmp)."""
    import pyarrow.parquet as pq

    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def _chunk_file(cells_dir: Path, chunk: Chunk) -> Path:
    return cells_dir / f"{chunk.name}.parquet"


def _done_chunks(cells_dir: Path) -> dict[str, list[Path]]:
    """Finished chunk files by cell key."""
    done: dict[str, list[Path]] = {}
    if cells_dir.is_dir():
        for p in sorted(cells_dir.glob("*.parquet")):
            done.setdefault(p.name.split("_", 1)[0], []).append(p)
    return done


def plan(spec: SweepSpec, cells_dir: Path) -> tuple[list[Chunk], dict[str, Any], int]:
    """The chunks still to run, the finished tables by cell key, and their episode count."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    done = _done_chunks(cells_dir)
    finished: dict[str, Any] = {}
    todo: list[Chunk] = []
    reused = 0
    schema = _schema(CHUNK_COLUMNS)
    for cell in cells(spec):
        have: set[int] = set()
        parts = []
        for p in done.get(cell.key, []):
            t = pq.read_table(p, schema=schema)
            # A spec whose `episodes` went down reuses the first ones (and one whose went up
            # runs only the new ones).
            t = t.filter(pc.less(t["episode"], spec.episodes))
            if len(t):
                parts.append(t)
                have.update(t.column("episode").to_pylist())
        if parts:
            finished[cell.key] = pa.concat_tables(parts)
            reused += sum(len(t) for t in parts)
        missing = [i for i in range(spec.episodes) if i not in have]
        for first in range(0, len(missing), spec.chunk_episodes):
            todo.append(Chunk(cell.key, cell.family.generator_name, cell.family.generator,
                              cell.seed, tuple(missing[first:first + spec.chunk_episodes]),
                              spec.modes, cell.setting.navigator,
                              cell.setting.estimator if cell.perception == "estimated" else None,
                              cell.perception))
    return todo, finished, reused


@dataclass
class SweepRun:
    spec: SweepSpec
    episodes: Any  # pyarrow.Table, one row per episode and mode
    summary: Any  # pyarrow.Table, one row per setting, family, perception and mode
    wall_s: float
    computed: int  # episode runs computed now (one per episode and mode)
    reused: int  # episode runs read back from finished chunks
    where: str
    written: list[Path] = field(default_factory=list)


def run_sweep(spec: SweepSpec, out_dir: Path, workers: int | None = None,
              cluster: str | None = None, fresh: bool = False,
              progress: Callable[[int, int, int], Any] | None = None) -> SweepRun:
    """Run (or finish) a sweep into out_dir and write its tables and plots.

    `progress(total, reused, chunks)` is called once before the chunks run (episode runs in
    all, already finished, chunks to run) and returns a callable taking the number of episode
    runs each finished chunk adds (e.g. a tqdm bar's update).
    """
    import pyarrow as pa

    t0 = time.perf_counter()
    cells_dir = out_dir / "cells"
    if fresh and cells_dir.is_dir():
        for p in cells_dir.iterdir():
            if p.suffix in (".parquet", ".tmp"):
                p.unlink()
    cells_dir.mkdir(parents=True, exist_ok=True)
    for p in cells_dir.glob("*.tmp"):  # a write cut short by an interrupt
        p.unlink()
    (out_dir / "spec.json").write_text(json.dumps(_spec_json(spec), indent=2))
    todo, finished, reused = plan(spec, cells_dir)
    total = len(cells(spec)) * spec.episodes * len(spec.modes)
    update = progress(total, reused, len(todo)) if progress else None
    schema = _schema(CHUNK_COLUMNS)
    computed = 0
    where = "nothing to run"
    if todo:
        from lcnav import distributed

        prepare = distributed.warm_kernels if "estimated" in spec.perception else None

        with distributed.open_engine(workers, cluster, prepare) as engine:
            where = engine.where
            keys = [f"lcnav-sweep-{c.name}" for c in todo]
            for index, cols in engine.run(run_chunk, todo, keys):
                chunk = todo[index]
                table = pa.table(cols, schema=schema)
                _write_table(table, _chunk_file(cells_dir, chunk))
                finished[chunk.key] = (pa.concat_tables([finished[chunk.key], table])
                                       if chunk.key in finished else table)
                computed += len(table)
                if update:
                    update(len(table))
    episodes = assemble(spec, finished)
    summary = summarise(spec, episodes)
    run = SweepRun(spec, episodes, summary, time.perf_counter() - t0, computed, reused, where)
    run.written = write_outputs(out_dir, run)
    return run


def _spec_json(spec: SweepSpec) -> dict[str, Any]:
    d = dataclasses.asdict(spec)
    d["estimator"] = dataclasses.asdict(spec.estimator) if spec.estimator else None
    return json.loads(json.dumps(d, default=str))


# --- tables ----------------------------------------------------------------------------------


def _axis_type(axis: Axis) -> str:
    hint = typing.get_type_hints(_params_classes()[axis.group])[axis.field]
    return {float: "float64", int: "int64", bool: "bool_"}.get(hint, "string")


def _lead_columns(spec: SweepSpec) -> list[tuple[str, str]]:
    return [("setting", "int64"), ("setting_label", "string"),
            *((a.name, _axis_type(a)) for a in spec.parameters),
            ("family", "string"), ("perception", "string"), ("seed", "int64")]


def assemble(spec: SweepSpec, finished: Mapping[str, Any]) -> Any:
    """The episode table: cells in spec order, then episode, then mode (a fixed order, so the
    table is the same whatever ran where and in which order)."""
    import pyarrow as pa

    lead = _lead_columns(spec)
    schema = _schema([*lead, *CHUNK_COLUMNS])
    mode_rank = {m: k for k, m in enumerate(spec.modes)}
    parts = []
    for cell in cells(spec):
        t = finished.get(cell.key)
        if t is None:
            raise RuntimeError(f"sweep cell {cell.key} has no results")
        episode, mode = t.column("episode").to_pylist(), t.column("mode").to_pylist()
        order = sorted(range(len(t)), key=lambda r: (episode[r], mode_rank[mode[r]]))
        t = t.take(pa.array(order, pa.int64()))
        runs = list(zip(t.column("episode").to_pylist(), t.column("mode").to_pylist(),
                        strict=True))
        if len(set(runs)) != len(runs) or {i for i, _ in runs} != set(range(spec.episodes)):
            raise LcnavInputError(f"sweep cell {cell.key}: cells/ holds a duplicate or a "
                                  "missing episode; rerun with --fresh")
        n = len(t)
        lead_values: dict[str, Any] = {"setting": cell.setting.index,
                                       "setting_label": cell.setting.label,
                                       **dict(cell.setting.values), "family": cell.family.name,
                                       "perception": cell.perception, "seed": cell.seed}
        cols = {name: pa.array([lead_values[name]] * n, schema.field(name).type)
                for name, _ in lead}
        cols.update({name: t.column(name) for name, _ in CHUNK_COLUMNS})
        parts.append(pa.table(cols, schema=schema))
    return pa.concat_tables(parts)


def _pairs_gain(base: Sequence[Any], other: Sequence[Any]) -> float | None:
    """Median over scenarios both reached of 1 - I(other)/I(base) (paired)."""
    g = [1.0 - o / b for b, o in zip(base, other, strict=True)
         if b is not None and o is not None and b > 0]
    return float(np.median(g)) if g else None


SUMMARY_COLUMNS: tuple[tuple[str, str], ...] = (
    ("mode", "string"), ("episodes", "int64"), ("success_rate", "float64"),
    ("collision_rate", "float64"), ("timeout_rate", "float64"), ("I_v_mean", "float64"),
    ("I_v_median", "float64"), ("I_w_mean", "float64"), ("I_w_median", "float64"),
    ("time_to_target_mean_s", "float64"), ("min_clearance_median_m", "float64"),
    ("I_w_gain_vs_noaf", "float64"))


def summarise(spec: SweepSpec, episodes: Any) -> Any:
    """One row per setting, family, perception and mode, over every seed and episode. The
    smoothness figures are over reached episodes; the gain is paired on scenarios that noaf
    and the mode both reached."""
    import pyarrow as pa

    lead = [c for c in _lead_columns(spec) if c[0] != "seed"]
    schema = _schema([*lead, *SUMMARY_COLUMNS])
    d = episodes.to_pydict()
    groups: dict[tuple[Any, ...], list[int]] = {}
    for r in range(episodes.num_rows):
        groups.setdefault((d["setting"][r], d["family"][r], d["perception"][r], d["mode"][r]),
                          []).append(r)
    rows: dict[str, list[Any]] = {name: [] for name in schema.names}
    family_rank = {f.name: k for k, f in enumerate(spec.families)}
    mode_rank = {m: k for k, m in enumerate(spec.modes)}
    perc_rank = {p: k for k, p in enumerate(spec.perception)}
    for key in sorted(groups, key=lambda k: (k[0], family_rank[k[1]], perc_rank[k[2]],
                                             mode_rank[k[3]])):
        idx = groups[key]
        first = idx[0]
        for name, _ in lead:
            rows[name].append(d[name][first])
        outcomes = [d["outcome"][r] for r in idx]
        reached = [r for r in idx if d["outcome"][r] == "reached"]
        n = len(idx)

        def stat(col: str, fn: Callable[[Any], Any], among: list[int]) -> float | None:
            vals = [d[col][r] for r in among if d[col][r] is not None]
            return float(fn(vals)) if vals else None

        gain = None
        if "noaf" in spec.modes and key[3] != "noaf":
            base_rows = groups[(key[0], key[1], key[2], "noaf")]
            both = [(b, o) for b, o in zip(base_rows, idx, strict=True)
                    if d["outcome"][b] == d["outcome"][o] == "reached"]
            gain = _pairs_gain([d["I_w"][b] for b, _ in both], [d["I_w"][o] for _, o in both])
        rows["mode"].append(key[3])
        rows["episodes"].append(n)
        rows["success_rate"].append(outcomes.count("reached") / n)
        rows["collision_rate"].append(outcomes.count("collision") / n)
        rows["timeout_rate"].append(outcomes.count("timeout") / n)
        rows["I_v_mean"].append(stat("I_v", np.mean, reached))
        rows["I_v_median"].append(stat("I_v", np.median, reached))
        rows["I_w_mean"].append(stat("I_w", np.mean, reached))
        rows["I_w_median"].append(stat("I_w", np.median, reached))
        rows["time_to_target_mean_s"].append(stat("time_to_target_s", np.mean, reached))
        rows["min_clearance_median_m"].append(stat("min_clearance_m", np.median, idx))
        rows["I_w_gain_vs_noaf"].append(gain)
    return pa.table(rows, schema=schema)


def markdown(run: SweepRun) -> str:
    s = run.summary.to_pydict()
    spec = run.spec
    lines = [f"lcnav sweep '{spec.name}': {len(settings(spec))} settings x "
             f"{len(spec.families)} families x {len(spec.perception)} perception x "
             f"{len(spec.seeds)} seeds x {spec.episodes} scenarios x {len(spec.modes)} modes; "
             f"{run.computed} episode runs computed, {run.reused} reused; "
             f"wall {run.wall_s:.1f} s ({run.where})", "",
             "| setting | family | perception | mode | success | collision | I_w median "
             "| I_w gain vs noaf (median paired) |", "|---|---|---|---|---|---|---|---|"]

    def pct(v: Any) -> str:
        return "-" if v is None else f"{100 * v:.1f} %"

    for r in range(run.summary.num_rows):
        iw = s["I_w_median"][r]
        lines.append(f"| {s['setting'][r]}: {s['setting_label'][r]} | {s['family'][r]} | "
                     f"{s['perception'][r]} | {s['mode'][r]} | {pct(s['success_rate'][r])} | "
                     f"{pct(s['collision_rate'][r])} | {'-' if iw is None else f'{iw:.3f}'} | "
                     f"{pct(s['I_w_gain_vs_noaf'][r])} |")
    return "\n".join(lines) + "\n"


def write_outputs(out_dir: Path, run: SweepRun) -> list[Path]:
    import pyarrow.csv as pcsv

    from lcnav import plots

    written = []
    for name, table in (("sweep", run.episodes), ("summary", run.summary)):
        _write_table(table, out_dir / f"{name}.parquet")
        pcsv.write_csv(table, out_dir / f"{name}.csv")
        written += [out_dir / f"{name}.parquet", out_dir / f"{name}.csv"]
    (out_dir / "sweep.md").write_text(markdown(run))
    written.append(out_dir / "sweep.md")
    s = run.summary.to_pylist()
    axes = [a.name for a in run.spec.parameters]
    written.append(plots.plot_pareto(s, out_dir / "pareto.png"))
    if axes:
        written.append(plots.plot_sensitivity(s, axes, out_dir / "sensitivity.png"))
    pairs = _paired_series(run)
    if pairs:
        written.append(plots.plot_paired(pairs, out_dir / "paired.png",
                                         title_note="every setting, seed and scenario"))
    e = run.episodes.to_pydict()
    per_mode = {m: {k: [v for v, mm, o in zip(e[k], e["mode"], e["outcome"], strict=True)
                        if mm == m and o == "reached"] for k in ("I_v", "I_w")}
                for m in run.spec.modes}
    written.append(plots.plot_distributions(per_mode, out_dir / "distributions.png"))
    return written


def _paired_series(run: SweepRun) -> dict[str, dict[str, tuple[list[float], list[float]]]]:
    """Per family: I_v and I_w of af (y) against noaf (x) on the same scenario, over every
    setting and seed, where both reached."""
    modes = run.spec.modes
    if "noaf" not in modes or "af" not in modes:
        return {}
    e = run.episodes.to_pydict()
    index: dict[tuple[Any, ...], int] = {}
    for r in range(run.episodes.num_rows):
        index[(e["setting"][r], e["family"][r], e["perception"][r], e["seed"][r],
               e["episode"][r], e["mode"][r])] = r
    out: dict[str, dict[str, tuple[list[float], list[float]]]] = {}
    for key, r in index.items():
        if key[5] != "noaf":
            continue
        same_scene_af = (*key[:5], "af")
        o = index[same_scene_af]
        if e["outcome"][r] != "reached" or e["outcome"][o] != "reached":
            continue
        fam = out.setdefault(str(key[1]), {"I_v": ([], []), "I_w": ([], [])})
        for k in ("I_v", "I_w"):
            fam[k][0].append(e[k][r])
            fam[k][1].append(e[k][o])
    return out


# --- the command -----------------------------------------------------------------------------


def _positive_int(text: str) -> int:
    from lcnav.cli import _positive_int as check

    return check(text)


def _run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from lcnav import distributed

    spec = load_spec(args.spec)
    cluster = distributed.parse_cluster(args.cluster) if args.cluster else None
    out = Path(args.out) if args.out else Path("runs") / "sweep" / spec.name
    bars: list[Any] = []

    def progress(total: int, reused: int, chunks: int) -> Callable[[int], Any]:
        if reused:
            print(f"lcnav sweep: reusing {reused} finished episode runs from {out / 'cells'}; "
                  f"{chunks} chunks to run", file=sys.stderr)
        bar = tqdm(total=total, initial=reused, unit="episode", desc=f"lcnav sweep {spec.name}",
                   disable=args.quiet, smoothing=0.1)
        bars.append(bar)
        return bar.update  # type: ignore[no-any-return]

    try:
        run = run_sweep(spec, out, workers=args.workers, cluster=cluster, fresh=args.fresh,
                        progress=progress)
    except KeyboardInterrupt:
        for bar in bars:
            bar.close()
        print(f"lcnav sweep: interrupted; the finished chunks are kept in {out / 'cells'}: run "
              "the same command again to resume", file=sys.stderr)
        raise
    finally:
        for bar in bars:
            bar.close()
    print(markdown(run))
    print(f"{run.computed} episode runs in {run.wall_s:.1f} s ({run.where}); wrote "
          f"{', '.join(str(p) for p in run.written)}")
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add `lcnav sweep` to an argparse subparsers object; the handler is `args.func`."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "sweep", help="parameter sweeps (grid or random search) on a Dask cluster",
        description="Run a sweep spec (YAML; see deploy/sweeps/example.yaml): every setting of "
        "the swept navigator./estimator. parameters x family x perception x seed, each on the "
        "same scenarios under every mode. Writes DIR/sweep.parquet and .csv (per episode), "
        "summary.parquet and .csv, sweep.md, pareto.png, sensitivity.png, paired.png, "
        "distributions.png. Interrupted (Ctrl-C), it keeps the finished chunks in DIR/cells/ "
        "and the same command resumes from them. Results are identical bit for bit whatever "
        "the workers or chunking.")
    p.add_argument("spec", help="the sweep spec YAML file")
    p.add_argument("--out", default=None,
                   help="output directory (default runs/sweep/<spec name>)")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="worker processes of the embedded Dask cluster on 127.0.0.1 "
                   "(default: one per core); 1 runs in this process")
    p.add_argument("--cluster", default=None, metavar="tcp://HOST:PORT",
                   help="run on a running Dask scheduler instead (`dask scheduler`, `dask "
                   "worker`); the workers must import the same lcnav")
    p.add_argument("--fresh", action="store_true",
                   help="ignore the finished chunks in DIR/cells/ and start over")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
    return p
