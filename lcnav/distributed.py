"""Chunks of episodes as tasks: in this process, on an embedded Dask cluster, or on a running
Dask scheduler. Used by `lcnav bench` and `lcnav sweep`.

    with open_engine(workers=2, cluster=None) as engine:
        for index, result in engine.run(fn, tasks, keys):
            ...

- `workers=1`, no cluster: the tasks run one after the other in this process (no Dask, no
  start-up cost; what the tests and small runs use).
- `workers=N > 1`, no cluster: an embedded `distributed.LocalCluster` of N single-threaded
  worker processes, every socket on 127.0.0.1 and no dashboard.
- `pool=True` (what `lcnav bench` uses when neither `--workers` nor `--cluster` is given): a
  local pool of N worker processes (`concurrent.futures`), forked from this process where the
  platform can (they start in milliseconds with everything this process has imported: no
  Dask scheduler, no sockets, none of the LocalCluster's 3-5 s start-up). A worker that dies
  ends the run with an error naming it (a pool does not reschedule; Dask does).
- `cluster="tcp://HOST:PORT"`: a running scheduler (`dask scheduler`, with `dask worker`s
  connected to it). The workers must import this lcnav (same version, on their PYTHONPATH).

Results come back in completion order, tagged with the task's index, so a caller puts them in
place by index and never depends on which worker ran what. Every episode is seeded on its own
and an episode's result does not depend on what else is in its batch
(`lcnav_core.sim.run_episodes`), so results are bit for bit the same whatever the number of
workers or the chunking.

A worker that dies takes its running task with it; the scheduler gives the task to another
worker (after `distributed.scheduler.allowed-failures` deaths of workers running the same
task, 3 by default, it gives up and the run fails with `KilledWorker`). An exception raised by
a task is not retried: it is a bug or a bad input, and it ends the run with its message.

The estimator's numba kernels are compiled into numba's on-disk cache beside the sources the
first time they are imported (`lcnav_core/estimation_kernels.py`, `cache=True`); every worker
process on the machine then loads them from that cache (~0.4 s) instead of compiling.
`warm_kernels()` compiles them in this process before an embedded cluster starts, so its
workers do not all compile at once.
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

from lcnav_core.errors import LcnavInputError

T = TypeVar("T")
R = TypeVar("R")

# A scheduler address as `dask scheduler` prints it: tcp://HOST:PORT (tls:// for TLS setups).
_ADDRESS = re.compile(r"^(tcp|tls)://(\[[0-9a-fA-F:]+\]|[A-Za-z0-9_.-]+):(\d{1,5})$")
CONNECT_TIMEOUT_S = 20.0


def parse_cluster(text: str) -> str:
    """Check a `--cluster` value: tcp://HOST:PORT of a running Dask scheduler."""
    m = _ADDRESS.match(text.strip())
    if not m or not 0 < int(m.group(3)) < 65536:
        raise LcnavInputError(
            f"--cluster: {text!r} is not a scheduler address; give tcp://HOST:PORT as "
            "`dask scheduler` prints it, e.g. tcp://127.0.0.1:8786")
    return text.strip()


def warm_kernels() -> None:
    """Load (compiling once into the on-disk cache if needed) the estimator's kernels."""
    import lcnav_core.estimation  # noqa: F401  (the import is the compile)


@dataclass
class Engine:
    """Where tasks run (see the module docstring). `workers` is how many run at once: the
    embedded cluster's size, or the workers a running scheduler had when we connected."""

    workers: int
    cluster: str | None = None  # the scheduler address, None in this process
    client: Any = None  # distributed.Client, None when serial
    _local: Any = field(default=None, repr=False)
    pool: Any = None  # concurrent.futures.ProcessPoolExecutor (a local pool)

    @property
    def where(self) -> str:
        if self.pool is not None:
            return f"local process pool ({self.workers} workers)"
        if self.client is None:
            return "in process"
        kind = "embedded LocalCluster" if self._local is not None else "scheduler"
        return f"{kind} {self.cluster} ({self.workers} workers)"

    def run(self, fn: Callable[[T], R], tasks: Sequence[T],
            keys: Sequence[str] | None = None) -> Iterator[tuple[int, R]]:
        """Run fn(task) for every task; yield (index, result) as tasks finish.

        `keys` name the tasks on the scheduler (unique; e.g. a hash of the task's settings).
        Stopping the iteration early (an error, Ctrl-C) cancels the tasks not yet done.
        """
        if self.pool is not None:
            yield from self._run_pool(fn, tasks)
            return
        if self.client is None:
            for i, task in enumerate(tasks):
                yield i, fn(task)
            return
        from distributed import as_completed

        names = list(keys) if keys is not None else None
        if names is not None and len(set(names)) != len(tasks):
            raise ValueError("Engine.run: one unique key per task")
        futures = [self.client.submit(fn, task, pure=False,
                                      key=None if names is None else names[i])
                   for i, task in enumerate(tasks)]
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in as_completed(futures, loop=self.client.loop):
                # result() (not as_completed's with_results): when the worker holding a finished
                # result dies before we fetch it, the scheduler recomputes it and this waits.
                yield index[fut.key], fut.result()
                fut.release()
        finally:
            pending = [f for f in futures if not f.done()]
            if pending:
                self.client.cancel(pending)


    def _run_pool(self, fn: Callable[[T], R], tasks: Sequence[T]) -> Iterator[tuple[int, R]]:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        futures = {self.pool.submit(fn, task): i for i, task in enumerate(tasks)}
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    try:
                        result = fut.result()
                    except BrokenProcessPool:
                        raise RuntimeError(
                            "a worker process of the local pool died (killed, or out of "
                            "memory); run again, or use --workers N (Dask reruns a lost "
                            "worker's task) or --workers 1") from None
                    yield futures[fut], result
        finally:
            for fut in pending:
                fut.cancel()


@contextlib.contextmanager
def open_engine(workers: int | None = None, cluster: str | None = None,
                prepare: Callable[[], None] | None = None,
                pool: bool = False) -> Iterator[Engine]:
    """An Engine for the duration of the block; an embedded cluster or pool is shut down
    after it.

    `workers`: the embedded cluster's (or pool's) size (default one per core, at most 8); 1
    means in this process. Ignored with `cluster`. `pool`: a local process pool instead of an
    embedded Dask cluster. `prepare` runs here first (e.g. `warm_kernels`; forked pool workers
    inherit what it loaded).
    """
    if prepare is not None:
        prepare()
    if cluster is not None:
        from distributed import Client

        address = parse_cluster(cluster)
        try:
            client = Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except OSError as exc:
            raise LcnavInputError(
                f"--cluster: no Dask scheduler answers at {address} ({exc}); start one with "
                "`dask scheduler --host 127.0.0.1` and connect workers with `dask worker "
                f"{address}`") from None
        with client:
            n = len(client.scheduler_info(n_workers=-1).get("workers", {}))
            if n == 0:
                # Tasks would wait for a worker forever: say so now rather than hang.
                try:
                    client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
                except TimeoutError:
                    raise LcnavInputError(
                        f"--cluster: the scheduler at {address} has no workers; connect some "
                        f"with `dask worker {address}`") from None
                n = len(client.scheduler_info(n_workers=-1).get("workers", {}))
            yield Engine(workers=max(1, n), cluster=address, client=client)
        return
    n = workers or min(os.cpu_count() or 1, 8)
    if n <= 1:
        yield Engine(workers=1)
        return
    if pool:
        with _process_pool(n) as executor:
            yield Engine(workers=n, pool=executor)
        return
    from distributed import Client, LocalCluster

    # Loopback only, no dashboard; one thread per worker process (the episodes are numpy and
    # numba code that holds the GIL most of the time, so threads would not add throughput).
    # The scheduler serves its health routes over HTTP even without a dashboard: on
    # 127.0.0.1 and a free port (not 8787, which another cluster may hold).
    with _workers_ignore_sigint():
        local = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                             host="127.0.0.1", dashboard_address=None, scheduler_port=0,
                             scheduler_kwargs={"dashboard": False,
                                               "dashboard_address": "127.0.0.1:0"})
    with local, Client(local, set_as_default=False) as client:
        yield Engine(workers=n, cluster=local.scheduler_address, client=client, _local=local)


def ignore_sigint() -> None:
    """A pool worker's initializer: Ctrl-C is the parent's to handle (see below)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def _process_pool(n: int) -> Iterator[Any]:
    """A ProcessPoolExecutor of n workers, forked where the platform has fork. Leaving the
    block normally waits for the workers; leaving it by an exception (an error, Ctrl-C) kills
    them at once rather than let them finish chunks nobody will read."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    executor = ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context(method),
                                   initializer=ignore_sigint)
    try:
        yield executor
    except BaseException:
        processes = list(getattr(executor, "_processes", {}).values())
        executor.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            proc.kill()
        raise
    executor.shutdown(wait=True)


@contextlib.contextmanager
def _workers_ignore_sigint() -> Iterator[None]:
    """Start worker processes with SIGINT ignored (they inherit it): a Ctrl-C in the terminal
    reaches the whole process group, and it is this process that should stop the run and
    shut the cluster down, not every worker dying on its own with a traceback."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
