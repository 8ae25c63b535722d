"""`lcnav sweep` and the Dask engine: spec validation, the tables against the episodes run
directly, chunking- and worker-independence bit for bit, resume after an interrupt, and real
`dask scheduler` / `dask worker` processes on 127.0.0.1 (a sweep and a bench through
`--cluster` equal the local run; a worker killed mid-sweep loses no cell)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from lcnav import plots
from lcnav.bench import MODES, make_scenario
from lcnav.cli import main
from lcnav.sweep import (
    family_scenario,
    load_spec,
    run_sweep,
    settings,
    spec_from_mapping,
)
from lcnav_core.errors import LcnavInputError
from lcnav_core.navigator import NavigatorParams
from lcnav_core.scenario import GeneratorParams
from lcnav_core.sim import run_episodes
from tests.services.zenoh_worker import REPO, free_port

# 2 settings x 2 families x 4 scenarios x 3 modes = 48 episode runs in 16 chunks.
SMALL = """\
name: small
episodes: 4
chunk_episodes: 1
parameters:
  navigator.k_p_1_s: [2.0, 4.0]
families:
  - {name: sparse, family: random, generator: {obstacles: 6}}
  - {name: dense, family: random, generator: {obstacles: 14}}
"""
DASK = Path(sys.executable).with_name("dask")
ENV = {**os.environ, "PYTHONPATH": str(REPO)}


def _spec(tmp_path: Path, text: str = SMALL, **changes: object) -> Path:
    p = tmp_path / "spec.yaml"
    lines = text + "".join(f"{k}: {v}\n" for k, v in changes.items())
    p.write_text(lines, encoding="utf-8")
    return p


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The small sweep run in this process, one chunk at a time: the table every other
    way of running it must reproduce byte for byte."""
    d = tmp_path_factory.mktemp("ref")
    run_sweep(load_spec(_spec(d)), d / "out", workers=1)
    return d / "out"


def _same_tables(a: Path, b: Path) -> None:
    for name in ("sweep.csv", "summary.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    for name in ("sweep.parquet", "summary.parquet"):
        assert pq.read_table(a / name).equals(pq.read_table(b / name)), name


# --- the spec -------------------------------------------------------------------------------


@pytest.mark.parametrize(("change", "words"), [
    ({"episodess": 3}, ["unknown key 'episodess'", "did you mean 'episodes'"]),
    ({"parameters": {"navigator.k_p": [1.0]}}, ["no field 'k_p'", "k_p_1_s"]),
    ({"parameters": {"navigatr.k_p_1_s": [1.0]}}, ["navigator.FIELD"]),
    ({"parameters": {"navigator.k_p_1_s": [-1.0]}}, ["k_p_1_s", "positive"]),
    ({"parameters": {"navigator.adaptive": [True]}}, ["modes"]),
    ({"parameters": {"navigator.k_p_1_s": {"low": 1, "high": 2}}}, ["search: random"]),
    ({"parameters": {"estimator.gate_margin_mm": [0.1]}}, ["did you mean 'gate_margin_m'"]),
    ({"modes": ["af", "noa"]}, ["unknown mode 'noa'", "noaf"]),
    ({"families": [{"name": "x", "family": "randon"}]}, ["did you mean 'random'"]),
    ({"families": [{"name": "x", "generator": {"obstacle": 3}}]}, ["did you mean 'obstacles'"]),
    ({"episodes": 0}, ["episodes must be >= 1"]),
])
def test_bad_specs_name_the_field_and_the_fix(change: dict, words: list[str]) -> None:
    data = {"episodes": 2, **change}
    with pytest.raises(LcnavInputError) as err:
        spec_from_mapping(data, "s.yaml")
    for w in words:
        assert w in str(err.value)


def test_a_combination_out_of_range_fails_before_running() -> None:
    # xi_m must stay below robot_radius_m + margin_m: each value is valid with the defaults
    # (0.3 + 0.3), but setting 1 (margin 0.1, xi 0.5) is not.
    with pytest.raises(LcnavInputError, match=r"sweep setting 1 \(navigator.margin_m=0.1"):
        spec_from_mapping({"parameters": {"navigator.margin_m": [0.1, 0.5],
                                          "navigator.xi_m": [0.1, 0.5]}})


def test_grid_and_random_settings() -> None:
    grid = settings(spec_from_mapping({"parameters": {"navigator.k_p_1_s": [2.0, 4.0],
                                                      "navigator.t_max_s": [1.0, 2.0, 3.0]}}))
    assert [s.values for s in grid][:2] == [(("navigator.k_p_1_s", 2.0),
                                             ("navigator.t_max_s", 1.0)),
                                            (("navigator.k_p_1_s", 2.0),
                                             ("navigator.t_max_s", 2.0))]
    assert len(grid) == 6 and grid[5].navigator.k_p_1_s == 4.0
    assert grid[5].navigator.t_max_s == 3.0 and grid[5].navigator.margin_m == 0.3
    rand = {"search": "random", "samples": 40, "sample_seed": 3, "parameters": {
        "navigator.t_max_s": {"low": 0.5, "high": 8.0, "log": True},
        "navigator.cycle_field": ["elliptic", "paper"]}}
    a, b = settings(spec_from_mapping(rand)), settings(spec_from_mapping(rand))
    assert [s.values for s in a] == [s.values for s in b]  # seeded: reproducible
    t = np.array([s.navigator.t_max_s for s in a])
    assert np.all((t >= 0.5) & (t <= 8.0)) and len(set(t)) == 40
    assert {s.navigator.cycle_field for s in a} == {"elliptic", "paper"}


def test_the_example_spec_is_the_documented_size() -> None:
    spec = load_spec(REPO / "deploy" / "sweeps" / "example.yaml")
    assert len(settings(spec)) == 9 and len(spec.families) == 2 and spec.episodes == 200


def test_random_family_draws_the_bench_scenarios() -> None:
    # Family `random` with the bench's generator is lcnav bench's scenario i (same stream), so
    # a sweep and a bench compare on the same scenes.
    gen = GeneratorParams(obstacles=10)
    for i in (0, 7):
        assert family_scenario("random", gen, 5, i).obstacles == \
            make_scenario(i, 10, 5, ("ellipse",)).obstacles
    with pytest.raises(LcnavInputError, match="did you mean 'random'"):
        family_scenario("randm", gen, 0, 0)


def test_pareto_front_by_hand() -> None:
    pts = [(1.0, 0.5), (2.0, 0.9), (1.5, 0.4), (3.0, 0.9), (0.5, 0.2), (2.5, 1.0)]
    # Lower x and higher y are better: (0.5, 0.2), (1.0, 0.5), (2.0, 0.9), (2.5, 1.0).
    assert plots.pareto_front(pts, maximise_y=True) == [4, 0, 1, 5]
    # Lower y is better: only (0.5, 0.2) is not dominated.
    assert plots.pareto_front(pts, maximise_y=False) == [4]


# --- the tables -----------------------------------------------------------------------------


def test_the_table_holds_the_episodes_run_directly(reference: Path) -> None:
    rows = pq.read_table(reference / "sweep.parquet").to_pylist()
    assert len(rows) == 2 * 2 * 4 * 3
    # Setting 1 (K_p 4), family dense, scenario 2: rerun it alone, by hand, under af.
    row = next(r for r in rows if r["setting"] == 1 and r["family"] == "dense"
               and r["episode"] == 2 and r["mode"] == "af")
    scenario = family_scenario("random", GeneratorParams(obstacles=14), 0, 2)
    params = dataclasses.replace(NavigatorParams(k_p_1_s=4.0), **MODES["af"])
    alone = run_episodes([scenario], params, [2])[0]
    assert row["outcome"] == alone.outcome and row["noise_seed"] == 2
    for key in ("I_v", "I_w", "path_length_m", "min_clearance_m", "ticks"):
        assert row[key] == alone.metrics[key], key
    assert row["navigator.k_p_1_s"] == 4.0 and row["setting_label"] == "k_p_1_s=4"
    order = [(r["setting"], r["family"], r["episode"], r["mode"]) for r in rows]
    assert order == sorted(order, key=lambda k: (k[0], k[1] == "dense", k[2],
                                                 ("noaf", "af", "af+sm").index(k[3])))


def test_the_summary_agrees_with_the_episodes(reference: Path) -> None:
    rows = pq.read_table(reference / "sweep.parquet").to_pylist()
    summary = pq.read_table(reference / "summary.parquet").to_pylist()
    assert len(summary) == 2 * 2 * 3
    for s in summary:
        mine = [r for r in rows if (r["setting"], r["family"], r["mode"]) ==
                (s["setting"], s["family"], s["mode"])]
        reached = [r for r in mine if r["outcome"] == "reached"]
        assert s["episodes"] == 4
        assert s["success_rate"] == len(reached) / 4
        assert s["collision_rate"] == sum(r["outcome"] == "collision" for r in mine) / 4
        if reached:
            assert s["I_w_median"] == pytest.approx(np.median([r["I_w"] for r in reached]))
        if s["mode"] == "af":
            base = {r["episode"]: r for r in rows if (r["setting"], r["family"], r["mode"]) ==
                    (s["setting"], s["family"], "noaf")}
            gains = [1 - r["I_w"] / base[r["episode"]]["I_w"] for r in reached
                     if base[r["episode"]]["outcome"] == "reached"]
            assert s["I_w_gain_vs_noaf"] == pytest.approx(np.median(gains))
    for name in ("pareto.png", "sensitivity.png", "paired.png", "distributions.png"):
        assert (reference / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert "| 1: k_p_1_s=4 | dense | truth | af+sm |" in (reference / "sweep.md").read_text()


def test_chunking_does_not_change_a_bit(reference: Path, tmp_path: Path) -> None:
    run_sweep(load_spec(_spec(tmp_path, SMALL.replace("chunk_episodes: 1",
                                                      "chunk_episodes: 3"))), tmp_path / "o",
              workers=1)
    _same_tables(reference, tmp_path / "o")


def test_resume_runs_only_the_missing_chunks(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    shutil_copy_tree(reference / "cells", out / "cells")
    files = sorted((out / "cells").glob("*.parquet"))
    assert len(files) == 16
    for p in files[::3]:  # as if the sweep had been stopped before these chunks
        p.unlink()
    (out / "cells" / "half-written.parquet.tmp").write_bytes(b"PAR1")
    kept = {p.name: p.stat().st_mtime_ns for p in files if p.exists()}
    run = run_sweep(load_spec(_spec(tmp_path)), out, workers=1)
    assert run.computed == 6 * 3 and run.reused == 10 * 3
    assert {p.name: p.stat().st_mtime_ns for p in files if p.name in kept} == kept
    assert not list((out / "cells").glob("*.tmp"))
    _same_tables(reference, out)


def test_fewer_episodes_reuse_the_first_ones(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    shutil_copy_tree(reference / "cells", out / "cells")
    run = run_sweep(load_spec(_spec(tmp_path, SMALL.replace("episodes: 4", "episodes: 2"))),
                    out, workers=1)
    assert run.computed == 0 and run.reused == 2 * 2 * 2 * 3
    want = [r for r in pq.read_table(reference / "sweep.parquet").to_pylist()
            if r["episode"] < 2]
    assert run.episodes.to_pylist() == want


def shutil_copy_tree(src: Path, dst: Path) -> None:
    import shutil

    shutil.copytree(src, dst)


@pytest.mark.slow
def test_ctrl_c_then_the_same_command_resumes(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "lcnav.cli", "sweep", str(_spec(tmp_path)), "--workers", "1",
           "--out", str(out), "--quiet"]
    # SIGINT as the default in the child, even where this runs in a background job (whose
    # shell ignores SIGINT, which a child inherits).
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 60
        while not list((out / "cells").glob("*.parquet")):  # wait for a finished chunk
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no chunk finished in 60 s"
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "run the same command again to resume" in err
    done = len(list((out / "cells").glob("*.parquet")))
    assert 1 <= done < 16
    again = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert f"reusing {done * 3} finished episode runs" in again.stderr
    assert f"{(16 - done) * 3} episode runs computed, {done * 3} reused" in again.stdout
    _same_tables(reference, out)


@pytest.mark.slow
def test_the_embedded_cluster_equals_the_run_in_process(reference: Path, tmp_path: Path) -> None:
    # The default engine: a LocalCluster of worker processes on 127.0.0.1, started here.
    assert main(["sweep", str(_spec(tmp_path)), "--workers", "2", "--out", str(tmp_path / "o"),
                 "--quiet"]) == 0
    _same_tables(reference, tmp_path / "o")
    assert "embedded LocalCluster tcp://127.0.0.1:" in (tmp_path / "o" / "sweep.md").read_text()


def test_cli_errors_are_plain(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sweep", str(_spec(tmp_path, SMALL + "episods: 3\n")), "--out",
                 str(tmp_path / "o")]) == 2
    assert "did you mean 'episodes'" in capsys.readouterr().err
    assert main(["sweep", str(_spec(tmp_path)), "--cluster", "127.0.0.1:8786", "--out",
                 str(tmp_path / "o")]) == 2
    assert "tcp://HOST:PORT" in capsys.readouterr().err
    assert main(["sweep", str(tmp_path / "missing.yaml")]) == 2
    assert "cannot read" in capsys.readouterr().err


# --- a real Dask scheduler and workers on 127.0.0.1 ------------------------------------------


def _start(args: list[str]) -> subprocess.Popen[bytes]:
    # A session of its own: SIGKILL to the group takes the nanny and its worker process.
    return subprocess.Popen([str(DASK), *args], env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)


def _stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _worker(address: str) -> subprocess.Popen[bytes]:
    return _start(["worker", address, "--host", "127.0.0.1", "--nworkers", "1", "--nthreads",
                   "1", "--no-dashboard"])


@pytest.fixture(scope="module")
def cluster() -> Iterator[tuple[str, object]]:
    """`dask scheduler` and two `dask worker`s on 127.0.0.1 (no dashboard), as subprocesses;
    yields the scheduler address and a Client watching it."""
    from distributed import Client

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [_start(["scheduler", "--host", "127.0.0.1", "--port", str(port),
                     "--no-dashboard", "--dashboard-address", "127.0.0.1:0"])]
    try:
        procs += [_worker(address), _worker(address)]
        with Client(address, timeout=60, set_as_default=False) as client:
            client.wait_for_workers(2, timeout=60)
            yield address, client
    finally:
        for p in reversed(procs):
            _stop(p)


@pytest.mark.slow
def test_a_sweep_through_the_cluster_equals_the_local_run(
        reference: Path, tmp_path: Path, cluster: tuple[str, object]) -> None:
    address, _ = cluster
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "lcnav.cli", "sweep", str(_spec(tmp_path)),
                        "--cluster", address, "--out", str(out), "--quiet"],
                       env=ENV, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert f"scheduler {address} (2 workers)" in r.stdout
    _same_tables(reference, out)


@pytest.mark.slow
def test_a_bench_through_the_cluster_equals_the_local_run(
        tmp_path: Path, cluster: tuple[str, object]) -> None:
    address, _ = cluster
    args = ["bench", "--episodes", "8", "--quiet"]
    assert main([*args, "--workers", "1", "--out", str(tmp_path / "local")]) == 0
    assert main([*args, "--cluster", address, "--out", str(tmp_path / "dask")]) == 0
    local = json.loads((tmp_path / "local" / "episodes.json").read_text())
    remote = json.loads((tmp_path / "dask" / "episodes.json").read_text())
    assert local == remote and len(local["af"]) == 8
    a = json.loads((tmp_path / "local" / "bench.json").read_text())
    b = json.loads((tmp_path / "dask" / "bench.json").read_text())
    assert a["modes"] == b["modes"] and a["gains_by_mode"] == b["gains_by_mode"]
    assert b["workers"] == 2 and address in b["executor"]
    assert (tmp_path / "dask" / "traces.json").read_bytes() == \
        (tmp_path / "local" / "traces.json").read_bytes()
    assert (tmp_path / "dask" / "paired.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_a_worker_killed_mid_sweep_loses_no_cell(
        reference: Path, tmp_path: Path, cluster: tuple[str, object]) -> None:
    address, client = cluster
    before = set(client.scheduler_info()["workers"])  # type: ignore[attr-defined]
    victim = _worker(address)
    try:
        client.wait_for_workers(len(before) + 1, timeout=60)  # type: ignore[attr-defined]
        (victim_address,) = set(client.scheduler_info()["workers"]) - before  # type: ignore[attr-defined]
        out = tmp_path / "o"
        sweep = subprocess.Popen(
            [sys.executable, "-m", "lcnav.cli", "sweep", str(_spec(tmp_path)), "--cluster",
             address, "--out", str(out), "--quiet"],
            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            # Wait until the victim holds a chunk of the sweep, then kill it outright.
            deadline = time.monotonic() + 60
            while not any(k.startswith("lcnav-sweep-") for k in
                          client.processing(workers=[victim_address]).get(  # type: ignore[attr-defined]
                              victim_address, ())):
                assert sweep.poll() is None, sweep.communicate()
                assert time.monotonic() < deadline, "the victim never got a chunk"
                time.sleep(0.02)
            _stop(victim, signal.SIGKILL)
            out_text, err = sweep.communicate(timeout=120)
        finally:
            if sweep.poll() is None:
                sweep.kill()
                sweep.wait()
        assert sweep.returncode == 0, err
        assert victim_address not in client.scheduler_info()["workers"]  # type: ignore[attr-defined]
        assert "48 episode runs computed, 0 reused" in out_text
        _same_tables(reference, out)
    finally:
        _stop(victim, signal.SIGKILL)
