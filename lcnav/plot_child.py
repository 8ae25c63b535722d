"""A process that draws a command's plots, started before the command's heavy imports.

    child = PlotChild.start()        # first thing: it imports matplotlib meanwhile
    ...                              # the parent imports numba's kernels, runs the episodes
    paths = child.draw(jobs)         # [(name in lcnav.plots, args), ...] -> the files

Why: `lcnav bench` spends ~0.7 s importing matplotlib and ~1 s importing and loading the
compiled kernels, one after the other in one process, while the machine's other core waits.
Forked first (before numpy and numba are imported here), the child imports matplotlib and
`lcnav.plots` on that core while the parent imports the kernels; when the episodes are done
and their tables written, it draws the plots (in two processes where there are two cores),
and the parent waits for it: the command still exits only once every file is written.

The child imports nothing of the parent's after the fork and holds no kernel. It ends when
it has drawn (it is killed by `close()` when nothing is to be drawn, and it ends when the
parent's end of the pipe closes: a parent that died leaves no child behind). A plot that
fails comes back as `PlotError` naming it and its cause (the child's traceback in
`details`); a child that died comes back as `PlotError` naming its exit code. Where the
platform cannot fork, `start()` returns None and the caller draws in its own process.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import traceback
from collections.abc import Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

Job = tuple[str, tuple[Any, ...]]  # (function name in lcnav.plots, its arguments)


class PlotError(RuntimeError):
    """A plot could not be drawn: the message names it and its cause; `details` holds the
    plotting process's traceback when it came from there."""

    details: str = ""


def _warm() -> None:
    """What the first figure of a process pays on top of the imports (the font list, the Agg
    canvas, text layout), paid while the parent is busy."""
    import io

    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 2), layout="constrained")
    ax.plot([1.0, 10.0], [1.0, 10.0], label="warm")
    ax.set_xscale("log")
    ax.legend()
    fig.savefig(io.BytesIO(), format="png", dpi=20)
    plt.close(fig)


def draw_jobs(jobs: Sequence[Job], parallel: bool = True) -> list[Path]:
    """Draw (function name in lcnav.plots, args) jobs in this process, or in a pool of forked
    processes, one per core, when `parallel` and the platform forks (they inherit the
    imported matplotlib). Returns the files in the order of the jobs."""
    from lcnav import plots

    calls = [(getattr(plots, name), args) for name, args in jobs]
    workers = min(os.cpu_count() or 1, len(calls))
    if not parallel or workers < 2 or "fork" not in multiprocessing.get_all_start_methods():
        return [_named(name, lambda fn=fn, args=args: fn(*args))
                for (name, _), (fn, args) in zip(jobs, calls, strict=True)]
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"),
                             initializer=_ignore_sigint) as pool:
        futures = [pool.submit(_call, name, args) for name, args in jobs]
        return [_named(name, f.result) for (name, _), f in zip(jobs, futures, strict=True)]


def _call(name: str, args: tuple[Any, ...]) -> Any:
    """A pool worker's job: the plot by its name (what goes through the pipe is the name,
    never a function object)."""
    from lcnav import plots

    return getattr(plots, name)(*args)


def _named(name: str, call: Any) -> Path:
    """call()'s file; its failure as a PlotError naming the plot and the cause."""
    try:
        return Path(call())
    except Exception as exc:
        raise PlotError(f"{name}: {type(exc).__name__}: {exc}") from exc


def _ignore_sigint() -> None:
    """Ctrl-C is the parent's to handle: it stops the run and closes the pipe."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _serve(conn: Connection, other_end: Connection) -> None:
    """The child: import and warm matplotlib, then draw one batch of jobs and answer."""
    other_end.close()  # so that the parent's end closing is seen here as the end of input
    _ignore_sigint()
    try:
        import matplotlib

        matplotlib.use("Agg")
        import lcnav.plots  # noqa: F401  (the slow import, while the parent works)

        _warm()
    except Exception:  # reported when the jobs come, with the jobs' names
        failure: str | None = traceback.format_exc()
    else:
        failure = None
    try:
        request = conn.recv()
    except (EOFError, OSError):
        return  # the parent closed (or died) without asking for plots
    if request is None:
        return
    jobs, parallel = request
    if failure is not None:
        last = failure.strip().splitlines()[-1]
        conn.send(("error", (f"importing matplotlib / lcnav.plots failed: {last}", failure)))
        return
    try:
        paths = draw_jobs(jobs, parallel)
    except Exception as exc:  # every failure goes back to the parent, which reports it
        conn.send(("error", (str(exc), traceback.format_exc())))
    else:
        conn.send(("ok", [str(p) for p in paths]))


class PlotChild:
    """The forked plotting process (see the module docstring)."""

    def __init__(self, process: Any, conn: Connection) -> None:
        self._process = process
        self._conn = conn
        self._used = False

    @classmethod
    def start(cls) -> PlotChild | None:
        """Fork the child now (call before importing numba or the kernels); None where the
        platform does not fork."""
        if "fork" not in multiprocessing.get_all_start_methods():
            return None
        ctx = multiprocessing.get_context("fork")
        parent_end, child_end = ctx.Pipe(duplex=True)
        # Not a daemon: a daemonic process may not fork its own drawing pool.
        process = ctx.Process(target=_serve, args=(child_end, parent_end), name="lcnav-plots")
        process.start()
        child_end.close()
        return cls(process, parent_end)

    @property
    def pid(self) -> int:
        return int(self._process.pid)

    def draw(self, jobs: Sequence[Job], parallel: bool = True) -> list[Path]:
        """Have the child draw `jobs`; wait for it; the files in the jobs' order. Once only."""
        if self._used:
            raise RuntimeError("PlotChild.draw: the child draws one batch of jobs")
        self._used = True
        names = ", ".join(dict.fromkeys(name for name, _ in jobs))
        try:
            self._conn.send((list(jobs), parallel))
            status, payload = self._conn.recv()
        except (EOFError, OSError, BrokenPipeError):
            self._process.join(timeout=5.0)
            raise PlotError(f"the plotting process died (exit code {self._process.exitcode}) "
                            f"before drawing {names}") from None
        finally:
            self._conn.close()
        self._process.join()
        if status != "ok":
            cause, details = payload
            error = PlotError(f"{cause} (in the plotting process)")
            error.details = details  # the child's traceback
            raise error
        return [Path(p) for p in payload]

    def close(self) -> None:
        """End the child without drawing (the run failed, or drew nothing): at once, it has
        done nothing worth waiting for."""
        if not self._used:
            self._used = True
            self._conn.close()
            self._process.kill()
        self._process.join()
