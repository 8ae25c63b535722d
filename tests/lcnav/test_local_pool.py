"""`lcnav bench`'s default engine: a local pool of forked processes (lcnav.distributed). Its
results equal a run in this process bit for bit; a worker that dies ends the run with an
error naming it, and the run does not hang."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest

from lcnav import bench, distributed
from lcnav.cli import main


def _square(x: int) -> int:
    return x * x


def _die(x: int) -> int:
    if x == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    return x


def test_the_pool_runs_every_task_and_tags_results_by_index() -> None:
    with distributed.open_engine(workers=2, pool=True) as engine:
        assert engine.where == "local process pool (2 workers)"
        got = dict(engine.run(_square, list(range(7))))
    assert got == {i: i * i for i in range(7)}


def test_a_dead_pool_worker_ends_the_run_with_an_error_naming_it() -> None:
    with pytest.raises(RuntimeError, match="worker process of the local pool died"), \
            distributed.open_engine(workers=2, pool=True) as engine:
        dict(engine.run(_die, list(range(4))))


def test_the_default_bench_runs_on_the_pool_and_equals_a_run_in_process(tmp_path: Path) -> None:
    pooled, pooled_results = bench.run_protocol(episodes=4)
    serial, serial_results = bench.run_protocol(episodes=4, workers=1)
    assert pooled["executor"].startswith("local process pool") or os.cpu_count() == 1
    assert serial["executor"] == "in process"
    for mode in serial_results:
        assert [r.metrics for r in pooled_results[mode]] == \
            [r.metrics for r in serial_results[mode]]
        assert [r.trace for r in pooled_results[mode]] == \
            [r.trace for r in serial_results[mode]]
    # The command writes every output, its plots drawn by forked processes.
    assert main(["bench", "--episodes", "4", "--quiet", "--out", str(tmp_path)]) == 0
    written = json.loads((tmp_path / "bench.json").read_text())
    assert written["modes"] == json.loads(json.dumps(serial["modes"]))
    for name in ("distributions", "paired", "commands", "adaptive", "lyapunov"):
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
