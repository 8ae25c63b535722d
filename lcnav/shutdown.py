"""How `lcnav up` ends early: one ordered shutdown whatever the cause, and children that
never outlive their launcher.

Causes, and the exit code each gives when it comes before the run's result:

| cause                                   | exit | why this code                         |
|-----------------------------------------|------|---------------------------------------|
| SIGINT (Ctrl-C, `systemctl stop` of the | 130  | 128 + 2, the shell's convention       |
| shipped unit: KillSignal=SIGINT)        |      |                                       |
| SIGTERM (`kill`, `timeout`, `docker     | 143  | 128 + 15                              |
| stop`, a default systemd unit)          |      |                                       |
| SIGHUP (the terminal closed)            | 129  | 128 + 1                               |
| stdout or stderr broken (`| head -1`,   | 141  | 128 + SIGPIPE, what a program killed  |
| the reader of a `| tee` killed)         |      | by the broken pipe would report       |
| an exception in the launcher            | 2    | an error, as a service dying is       |

Every cause goes through the same path: the first one is raised in the launcher's main thread
(StopRequested, or the exception itself), later ones are only recorded; the launcher stops its
children in order (`Stack.stop`: the services that command the vehicle first, so a zero
command is the first thing to happen, then the world, the logger, the renderer last), writes
summary.json and exits. A second signal during the stop (REPEAT_GAP_S or more after the
first) shortens every remaining wait to HURRY_GRACE_S.

A broken output never interrupts the stop: stdout and stderr are wrapped so that a write to
a closed pipe or a hung-up terminal is dropped (and asks for the shutdown) instead of raising
BrokenPipeError out of a `finally`. The launcher also polls whether the reader of a piped
stdout/stderr has gone, so a quiet run notices too.

Children: each is started with Linux's parent-death signal (prctl PR_SET_PDEATHSIG = SIGTERM),
so however the launcher dies (even SIGKILL) every service gets SIGTERM at once and makes its
own clean stop: the world stops integrating, the MAVLink bridge sends its zero setpoint, the
logger closes its file. The kernel sends it when the *thread* that forked the child ends, so
children are only ever started from the launcher's main thread (asserted).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import select
import signal
import stat
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from typing import Any, TextIO

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
EXIT_BROKEN_PIPE = 128 + signal.SIGPIPE  # 141
EXIT_ERROR = 2
HURRY_GRACE_S = 1.0
"""After a second signal, how long each remaining service gets before SIGKILL."""
REPEAT_GAP_S = 0.5
"""A signal this soon after the first is the same request, not a second one: `timeout` sends
SIGTERM to its child and then to its whole process group, so the launcher gets two at once."""

PR_SET_PDEATHSIG = 1
_BROKEN_ERRNOS = {errno.EPIPE, errno.EIO, errno.ECONNRESET, errno.ENXIO}


class StopRequested(BaseException):
    """Raised in the launcher's main thread by the first signal (or, at its next check, by a
    broken output), as KeyboardInterrupt is by Ctrl-C. A BaseException, so `except Exception`
    in library code does not swallow it."""

    def __init__(self, reason: str, exit_code: int) -> None:
        super().__init__(reason)
        self.reason = reason
        self.exit_code = exit_code


def exit_code_for_signal(signum: int) -> int:
    return 128 + int(signum)


class _SafeStream:
    """A text stream whose writes to a reader that has gone are dropped, not raised."""

    def __init__(self, inner: TextIO, on_broken: Callable[[], None]) -> None:
        self._inner = inner
        self._on_broken = on_broken
        self.broken = False

    def _guard(self, fn: Callable[[], Any], default: Any) -> Any:
        if self.broken:
            return default
        try:
            return fn()
        except OSError as exc:  # BrokenPipeError, EIO of a hung-up terminal, ...
            if exc.errno not in _BROKEN_ERRNOS and not isinstance(exc, BrokenPipeError):
                raise
            self.broken = True
            self._on_broken()
            return default
        except ValueError:  # written after close: nobody reads it either
            self.broken = True
            return default

    def write(self, text: str) -> int:
        return int(self._guard(lambda: self._inner.write(text), len(text)))

    def flush(self) -> None:
        self._guard(self._inner.flush, None)

    def __getattr__(self, name: str) -> Any:  # encoding, isatty, fileno, ... for tqdm
        return getattr(self._inner, name)


def _reader_gone(fd: int) -> bool:
    """Has the reading end of pipe/socket `fd` been closed? (poll reports POLLERR on a pipe
    whose reader has gone, POLLHUP on a socket whose peer has.)"""
    poller = select.poll()
    poller.register(fd, 0)  # no events asked: only ERR/HUP/NVAL can come back
    return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poller.poll(0))


def _is_pipe_or_socket(stream: TextIO) -> int | None:
    try:
        fd = stream.fileno()
        mode = os.fstat(fd).st_mode
    except (OSError, ValueError, AttributeError):
        return None
    return fd if stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode) else None


class Shutdown:
    """The launcher's stop request: which cause came first, whether the stop has begun, and
    whether someone asked twice (`hurried`).

    Use::

        shutdown = Shutdown()
        with shutdown.installed():          # handlers and safe streams, restored after
            try:
                ... shutdown.check() in the loop ...
            except StopRequested:
                ...
            except Exception as exc:
                shutdown.failed(exc)
            finally:
                shutdown.begin_stop()       # from here on nothing raises
                stack.stop(hurry=shutdown.hurried)
    """

    def __init__(self) -> None:
        self.reason: str | None = None
        self.exit_code: int | None = None
        self.stopping = False
        self.repeats = 0
        self._first_s = 0.0
        self._deferred = 0
        self._streams: list[_SafeStream] = []
        self._watched_fds: list[int] = []

    # -- causes --------------------------------------------------------------------------------
    def _request(self, reason: str, code: int) -> None:
        now = time.monotonic()
        if self.reason is None:
            self.reason, self.exit_code, self._first_s = reason, code, now
        elif now - self._first_s >= REPEAT_GAP_S:
            self.repeats += 1

    def _on_signal(self, signum: int, frame: object) -> None:
        self._request(signal.Signals(signum).name, exit_code_for_signal(signum))
        self._raise_if_due()

    def _on_broken_output(self) -> None:
        # Called from inside a write: never raise here (it may be in a `finally`); the
        # launcher's next check() does.
        self._request("broken pipe", EXIT_BROKEN_PIPE)

    def failed(self, exc: BaseException, *, show_traceback: bool = True) -> None:
        """An exception in the launcher: report it (with its traceback, unless it is an
        expected failure with a plain-words message), and stop as for a signal."""
        self._request(f"launcher error: {exc}", EXIT_ERROR)
        if show_traceback:
            traceback.print_exception(exc, file=sys.stderr)
        print(f"lcnav up: error: {exc}; stopping the stack", file=sys.stderr)

    def _raise_if_due(self) -> None:
        if self.reason is not None and not self.stopping and self._deferred == 0:
            self.stopping = True  # raised once; the stop path itself is never interrupted
            assert self.exit_code is not None
            raise StopRequested(self.reason, self.exit_code)

    def check(self) -> None:
        """In the launcher's loop: raise StopRequested if a cause arrived meanwhile, or if
        the reader of our piped stdout/stderr has gone."""
        if self.reason is None and any(_reader_gone(fd) for fd in self._watched_fds):
            self._on_broken_output()
        self._raise_if_due()

    @contextlib.contextmanager
    def deferred(self) -> Iterator[None]:
        """A section a signal must not cut (starting a child and recording its pid): the
        request is held and raised at the end of it."""
        self._deferred += 1
        try:
            yield
        finally:
            self._deferred -= 1
        self._raise_if_due()

    def begin_stop(self) -> None:
        """From here on signals and broken outputs are recorded, never raised."""
        self.stopping = True

    def hurried(self) -> bool:
        return self.repeats > 0

    @property
    def output_broken(self) -> bool:
        return any(s.broken for s in self._streams)

    # -- installation ----------------------------------------------------------------------------
    @contextlib.contextmanager
    def installed(self) -> Iterator[Shutdown]:
        """Signal handlers for SIGINT, SIGTERM, SIGHUP and safe stdout/stderr, for the
        duration; the previous handlers and streams are put back after."""
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("lcnav up must run in the main thread (signals, parent-death)")
        previous = {s: signal.signal(s, self._on_signal) for s in SIGNALS}
        streams = (sys.stdout, sys.stderr)
        self._watched_fds = [fd for fd in map(_is_pipe_or_socket, streams) if fd is not None]
        sys.stdout, sys.stderr = (_SafeStream(s, self._on_broken_output) for s in streams)
        self._streams = [sys.stdout, sys.stderr]  # type: ignore[list-item]
        try:
            yield self
        finally:
            self.stopping = True
            out, err = self._streams
            sys.stdout, sys.stderr = streams
            for safe, fd in ((out, 1), (err, 2)):
                if safe.broken:
                    # Nobody reads it: point the descriptor at /dev/null, so the interpreter's
                    # final flush does not fail ("Exception ignored ... BrokenPipeError").
                    with contextlib.suppress(OSError):
                        devnull = os.open(os.devnull, os.O_WRONLY)
                        os.dup2(devnull, fd)
                        os.close(devnull)
            for s, handler in previous.items():
                signal.signal(s, handler)


# -- children -------------------------------------------------------------------------------------
_libc: Any = None


def _prctl() -> Any:
    """libc's prctl, loaded in the parent (loading a library in a forked child of a threaded
    process could deadlock)."""
    global _libc
    if _libc is None and sys.platform.startswith("linux"):
        _libc = ctypes.CDLL(None, use_errno=True)
    return None if _libc is None else _libc.prctl


def child_setup(parent_pid: int, then: Callable[[], None] | None = None) -> Callable[[], None]:
    """A `preexec_fn` for a service: SIGTERM to the child when the launcher dies, and
    `then` (priority changes). Must be passed to Popen from the launcher's main thread."""
    if threading.current_thread() is not threading.main_thread():
        raise RuntimeError("children must be forked from the main thread: the parent-death "
                           "signal fires when the forking thread ends")
    prctl = _prctl()

    def setup() -> None:
        if prctl is not None:
            prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
            if os.getppid() != parent_pid:
                os._exit(1)  # the launcher died before the signal was armed: do not start
        if then is not None:
            then()

    return setup
