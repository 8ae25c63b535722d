"""The Zenoh layer every lcnav service uses: config, session, typed pub/sub, liveliness, stats.

How peers on loopback find each other without multicast
-------------------------------------------------------
Multicast scouting is off everywhere (loopback only, nothing leaks onto a LAN), so a peer can
only learn about another through a TCP endpoint it was told. The embedded default solves this
with one well-known *rendezvous* endpoint, ``tcp/127.0.0.1:7460`` unless told otherwise:

* every peer **connects** to the rendezvous endpoint (retrying in the background);
* every peer also **tries once** to listen on the rendezvous endpoint (``exit_on_failure:
  false``, ``timeout_ms: 0``), plus a private OS-chosen port ``tcp/127.0.0.1:0``. The first
  peer to start binds the rendezvous port; the others fail to bind it, carry on, and serve on
  their private port;
* Zenoh's **gossip scouting** (on by default in peer mode, multicast not needed) tells every
  peer that connects to the rendezvous holder the locators of the others, so the full peer mesh
  forms (each of 3 processes ends up with 2 direct peers; the 3-process test in
  ``tests/services/test_transport.py`` proves a source -> echo link that only gossip can make);
* if the rendezvous holder exits, the others stay meshed (their links are direct), but a
  process started *after* that cannot join until the port is held again. So a launcher should
  start a long-lived service first (the world, or ``python -m services.bus.transport --router``).
  Retrying the listen in the background would self-heal (tried: another peer takes the port
  over within 0.5 s), but zenoh 1.10 then cannot close the session: ``close()`` waits for the
  retry task and fails after 10 s, so it is not used.

Startup order therefore does not matter and nothing has to be installed or started besides
the services themselves. ``--connect tcp/127.0.0.1:P`` moves the rendezvous to port P (the
tests use an OS-chosen free port per test); ``--listen`` replaces the listen list entirely.
The alternative, giving every peer every other peer's endpoint, needs a port plan per
service and breaks when one is renumbered, so it is not the default.

Across hosts, use a Zenoh router and ``deploy/zenoh/client-via-router.json5`` (see
``deploy/zenoh/README.md``; the eclipse-zenoh Python package runs a router itself with
``python -m services.bus.transport --router``).

Fault injection (``--inject-loss P --inject-delay-ms D [--inject-seed S]``, off by default): every
``Subscriber`` of the process drops a received sample with probability P (a counted drop, reason
``<topic>: injected loss``) and hands the others over D ms late, through one delay thread per
node (Zenoh's thread only enqueues). It acts on the receiving side only, so the logger, which
records the wire through a raw session subscriber, still sees every published message. The
injection travels with the ``zenoh.Config`` made by ``config_from_args`` (in its free-form
``metadata`` object, which Zenoh only shows in its admin space), so every service that does
``open_node(config_from_args(args), ...)`` gets it without further code; ``open_node(...,
faults=FaultInjection(...))`` sets it explicitly.

Threading: Zenoh delivers samples on its own threads. Subscriber callbacks here only decode,
count and store under a lock; they never raise (a malformed payload is a counted drop with a
reason). Ages use ``time.monotonic()``. Order is kept per subscriber, not across them:
zenoh-python runs each subscriber's Python callback on a thread of its own, so two topics
published in order by one process may be handed over in either order. Nothing in lcnav relies
on cross-topic order (lockstep matches messages by tick; the logger records through a single
subscriber).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import copy
import dataclasses
import heapq
import itertools
import json
import logging
import math
import queue
import threading
import time
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Generic, TypeVar

import msgspec
import numpy as np
import zenoh

from services.bus import messages as msgs
from services.bus import topics

__all__ = [
    "DEFAULT_RENDEZVOUS",
    "FaultInjection",
    "Node",
    "Publisher",
    "Subscriber",
    "TransportError",
    "add_common_args",
    "config_from_args",
    "faults_from_args",
    "faults_of",
    "loopback_config",
    "make_config",
    "open_node",
    "open_session",
    "wait_for_alive",
]

log = logging.getLogger(__name__)

DEFAULT_PORT = 7460
"""Rendezvous port of the embedded default (not 7447, Zenoh's router default, so that a router
installed for something else on the machine does not silently join the lcnav mesh)."""
DEFAULT_RENDEZVOUS = f"tcp/127.0.0.1:{DEFAULT_PORT}"
REPO_DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
"""Where the shipped Zenoh JSON5 configs live."""
PRIVATE_LISTEN = "tcp/127.0.0.1:0"

# Fast retries: on loopback a refused connection is cheap, and the default 1-4 s backoff would
# make a stack started in the "wrong" order take seconds to connect.
_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}

M = TypeVar("M", bound=msgs.Message)


class TransportError(RuntimeError):
    """The Zenoh layer could not do what was asked (config, session, waiting for peers)."""


# ---------------------------------------------------------------------------------------------
# Fault injection on the receiving side.

_FAULTS_KEY = "lcnav_fault_injection"
"""Key of the injection inside the zenoh.Config's ``metadata`` object (see the module doc)."""


@dataclasses.dataclass(frozen=True)
class FaultInjection:
    """Seeded faults a node's subscribers apply to what they receive (tests, benchmarks).

    loss: probability (0..1) that a received sample is dropped before decoding; counted as a
        drop with reason ``<topic>: injected loss``.
    delay_ms: every sample that is kept is delivered this many milliseconds (>= 0) after it
        arrived (its age counts from delivery, so staleness checks see the delay).
    seed: seeds one ``numpy.random.Generator`` per subscriber, drawn from
        ``[seed, crc32(service), crc32(key expression)]``: a topic's losses do not depend on the
        interleaving of other topics, nor on which other services use the same seed.
    """

    loss: float = 0.0
    delay_ms: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (0.0 <= self.loss <= 1.0):
            raise ValueError(
                f"fault injection: loss must be a probability in [0, 1], got "
                f"{self.loss!r} (--inject-loss)"
            )
        if not (math.isfinite(self.delay_ms) and self.delay_ms >= 0.0):
            raise ValueError(
                f"fault injection: delay_ms must be finite and >= 0 ms, got "
                f"{self.delay_ms!r} (--inject-delay-ms)"
            )

    @property
    def active(self) -> bool:
        """True when it changes anything."""
        return self.loss > 0.0 or self.delay_ms > 0.0

    def rng(self, service: str, key_expr: str) -> np.random.Generator:
        """The loss draws of one subscriber."""
        return np.random.default_rng(
            [self.seed, zlib.crc32(service.encode()), zlib.crc32(key_expr.encode())]
        )


class _DelayLine:
    """One thread that runs callables at their due time (monotonic), in due order; the Zenoh
    callback only pushes onto its heap, so Zenoh's threads are never held up by a delay."""

    def __init__(self, name: str) -> None:
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._order = itertools.count()  # equal due times keep arrival order
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def call_at(self, due: float, fn: Callable[[], None]) -> None:
        with self._cond:
            heapq.heappush(self._heap, (due, next(self._order), fn))
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._closed and (not self._heap or self._heap[0][0] > time.monotonic()):
                    timeout = self._heap[0][0] - time.monotonic() if self._heap else None
                    self._cond.wait(timeout)
                if self._closed:
                    return
                _, _, fn = heapq.heappop(self._heap)
            fn()  # Subscriber._deliver never raises

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=1.0)


# ---------------------------------------------------------------------------------------------
# Configuration.


def loopback_config(
    rendezvous: Sequence[str] = (DEFAULT_RENDEZVOUS,),
    listen: Sequence[str] | None = None,
) -> zenoh.Config:
    """The embedded default: a peer on loopback meeting others through ``rendezvous``.

    ``rendezvous``: endpoints every peer connects to and tries (once) to listen on.
    ``listen``: replaces the listen endpoints (default: the rendezvous endpoints plus a private
    ``tcp/127.0.0.1:0``). Multicast scouting is off, gossip on, timestamps on (latency stats).
    """
    cfg = zenoh.Config()
    listen_eps = list(listen) if listen is not None else [*rendezvous, PRIVATE_LISTEN]
    _insert(cfg, "mode", "peer")
    _insert(cfg, "scouting/multicast/enabled", False)
    _insert(cfg, "scouting/gossip/enabled", True)
    _insert(cfg, "listen/endpoints", listen_eps)
    # Binding the rendezvous port fails for every peer but one: try once and carry on
    # (a background retry, timeout_ms -1, makes session.close() hang for 10 s in zenoh 1.10).
    _insert(cfg, "listen/exit_on_failure", False)
    _insert(cfg, "listen/timeout_ms", 0)
    _insert(cfg, "connect/endpoints", list(rendezvous))
    _insert(cfg, "connect/exit_on_failure", False)
    _insert(cfg, "connect/retry", _RETRY)
    _insert(cfg, "timestamping/enabled", True)
    _insert(cfg, "transport/link/rx/max_message_size", topics.WIRE_MAX_BYTES)
    return cfg


def make_config(
    config_file: str | Path | None = None,
    *,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """Build a zenoh.Config: a JSON5 file if given, else the embedded loopback default.

    ``listen``/``connect`` replace the endpoint lists (for the default, ``connect`` sets the
    rendezvous endpoints); ``overrides`` maps Zenoh config paths (``"scouting/gossip/enabled"``)
    to JSON values, applied last.
    """
    if config_file is None:
        cfg = loopback_config(
            rendezvous=list(connect) if connect else (DEFAULT_RENDEZVOUS,), listen=listen
        )
    else:
        path = Path(config_file)
        if not path.is_file():
            raise TransportError(
                f"Zenoh config file {str(path)!r} does not exist: give a JSON5 file such as "
                "deploy/zenoh/peer-loopback.json5, or drop --zenoh-config to use the default"
            )
        try:
            cfg = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise TransportError(f"Zenoh config file {str(path)!r} is invalid: {exc}") from exc
        if listen is not None:
            _insert(cfg, "listen/endpoints", list(listen))
        if connect is not None:
            _insert(cfg, "connect/endpoints", list(connect))
    for path_key, value in (overrides or {}).items():
        _insert(cfg, path_key, value)
    return cfg


def _insert(cfg: zenoh.Config, path: str, value: Any) -> None:
    try:
        cfg.insert_json5(path, json.dumps(value))
    except zenoh.ZError as exc:
        raise TransportError(f"Zenoh config key {path!r} = {value!r} is refused: {exc}") from exc


def add_common_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the flags every service shares: --robot, --config, --zenoh-config, --listen and
    --connect (repeatable)."""
    g = parser.add_argument_group("lcnav transport")
    g.add_argument("--robot", default="r1", help="robot name: topics are lcnav/<robot>/...")
    g.add_argument("--config", type=Path, default=None, help="service YAML config file")
    g.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        help="Zenoh JSON5 config (default: embedded loopback peer, multicast off)",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="Zenoh listen endpoint, repeatable (replaces the listen list)",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh connect endpoint, repeatable (default rendezvous {DEFAULT_RENDEZVOUS})",
    )
    f = parser.add_argument_group("fault injection (tests; off by default)")
    f.add_argument(
        "--inject-loss",
        type=float,
        default=0.0,
        metavar="P",
        help="drop each received sample with probability P (counted as a drop)",
    )
    f.add_argument(
        "--inject-delay-ms",
        type=float,
        default=0.0,
        metavar="D",
        help="deliver each received sample D ms late",
    )
    f.add_argument(
        "--inject-seed", type=int, default=0, metavar="S", help="seed of the injected losses"
    )
    return parser


def faults_from_args(args: argparse.Namespace) -> FaultInjection | None:
    """The fault injection asked for by the flags of ``add_common_args``; None when off."""
    faults = FaultInjection(
        loss=getattr(args, "inject_loss", 0.0),
        delay_ms=getattr(args, "inject_delay_ms", 0.0),
        seed=getattr(args, "inject_seed", 0),
    )
    return faults if faults.active else None


PUBLISHES_KEY = "lcnav_publishes"
"""Key, in a zenoh.Config's ``metadata``, of the topics the bus lets this process put (the
per-run configs of ``lcnav up``, lcnav/bus.py): ``Node.publisher`` refuses any other at once
rather than have the router drop its messages in silence."""


def publishes_of(config: zenoh.Config) -> frozenset[str] | None:
    """The topic names ``config`` says this process may put (None: no such rule)."""
    meta = json.loads(config.get_json("metadata"))
    names = meta.get(PUBLISHES_KEY) if isinstance(meta, dict) else None
    return frozenset(names) if isinstance(names, list) else None


def faults_of(config: zenoh.Config) -> FaultInjection | None:
    """The fault injection carried by ``config`` (put there by ``config_from_args``)."""
    meta = json.loads(config.get_json("metadata"))
    spec = meta.get(_FAULTS_KEY) if isinstance(meta, dict) else None
    return FaultInjection(**spec) if spec else None


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """The zenoh.Config described by the flags of ``add_common_args`` (with the fault
    injection, if any, in its ``metadata``: ``open_node`` applies it)."""
    topics.check_name("robot", args.robot)
    cfg = make_config(args.zenoh_config, listen=args.listen, connect=args.connect)
    faults = faults_from_args(args)
    if faults is not None:
        meta = json.loads(cfg.get_json("metadata"))
        meta = meta if isinstance(meta, dict) else {}
        _insert(cfg, "metadata", meta | {_FAULTS_KEY: dataclasses.asdict(faults)})
    return cfg


def common_argv(robot: str, connect: Sequence[str] = (), listen: Sequence[str] = ()) -> list[str]:
    """The command-line form of the common flags (for launchers and tests starting services)."""
    argv = ["--robot", robot]
    for ep in connect:
        argv += ["--connect", ep]
    for ep in listen:
        argv += ["--listen", ep]
    return argv


@contextlib.contextmanager
def open_session(config: zenoh.Config | None = None) -> Iterator[zenoh.Session]:
    """Open a Zenoh session (default: the embedded loopback config); close it on exit."""
    try:
        session = zenoh.open(config if config is not None else loopback_config())
    except zenoh.ZError as exc:
        raise TransportError(
            f"cannot open a Zenoh session: {exc}. Check the --listen/--connect endpoints "
            "and the --zenoh-config file"
        ) from exc
    try:
        yield session
    finally:
        session.close()


# ---------------------------------------------------------------------------------------------
# Counters shared by a node's publishers and subscribers.


class _Counters:
    """Thread-safe per-topic counters and latency samples, rendered as ServiceStats."""

    _LATENCY_WINDOW = 2000  # samples kept per hop: enough for a stable p99 at 20 Hz

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.received: collections.Counter[str] = collections.Counter()
        self.published: collections.Counter[str] = collections.Counter()
        self.dropped: collections.Counter[str] = collections.Counter()
        self.drop_reasons: collections.Counter[str] = collections.Counter()
        self.latency: dict[str, collections.deque[float]] = {}
        self.latency_n: collections.Counter[str] = collections.Counter()

    def drop(self, topic: str, reason: str) -> None:
        with self.lock:
            self.dropped[topic] += 1
            self.drop_reasons[reason] += 1

    def add_latency(self, hop: str, ms: float) -> None:
        # caller holds the lock
        d = self.latency.get(hop)
        if d is None:
            d = self.latency[hop] = collections.deque(maxlen=self._LATENCY_WINDOW)
        d.append(ms)
        self.latency_n[hop] += 1

    def snapshot(self, service: str, stamp_s: float, seq: int = 0) -> msgs.ServiceStats:
        with self.lock:
            lat = {}
            for hop, d in self.latency.items():
                if d:
                    s = sorted(d)
                    p50 = s[(len(s) - 1) // 2]
                    p99 = s[min(len(s) - 1, math.ceil(0.99 * len(s)) - 1)]
                    lat[hop] = (max(p50, 0.0), max(p99, 0.0), max(s[-1], 0.0), self.latency_n[hop])
            return msgs.ServiceStats(
                stamp_s=stamp_s,
                seq=seq,
                service=service,
                received=dict(self.received),
                published=dict(self.published),
                dropped=dict(self.dropped),
                drop_reasons=dict(self.drop_reasons),
                latency_ms=lat,
            )


# ---------------------------------------------------------------------------------------------
# Publisher and subscriber.


class _Endpoint(Generic[M]):
    """What a publisher and a subscriber of one topic share: the session, key, type and
    counters (``session, key_expr, msg_type, counters, topic``); each kind's own options are
    keywords, declared on the session by its ``_declare``."""

    def __init__(self, session: zenoh.Session, key_expr: str, msg_type: type[M],
                 counters: _Counters, topic: str, **options: Any) -> None:
        self.key_expr = key_expr
        self.msg_type = msg_type
        self.topic = topic
        self._counters = counters
        self._declare(session, **options)

    def _declare(self, session: zenoh.Session) -> None:
        raise NotImplementedError


class Publisher(_Endpoint[M]):
    """Publishes one message type on one key expression; assigns ``seq`` and counts.

    ``publish`` is ``prepare`` (sequence number, encoding, size check) then ``put``; a caller
    with several messages to send at once (the runner, after a node's step) prepares them all
    first and then puts them back to back, so that Zenoh carries them in one batch (one write,
    one wake-up of each receiver) rather than one by one."""

    def _declare(
        self, session: zenoh.Session, *, max_bytes: int | None = None
    ) -> None:
        self.max_bytes = max_bytes
        """A message that encodes to more is not sent (a counted drop): receivers refuse it."""
        self._seq = 0
        self._lock = threading.Lock()
        self._pub = session.declare_publisher(
            self.key_expr,
            encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(self.msg_type.schema_tag()),
            # Control data: block rather than silently drop when the link is congested.
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def publish(self, msg: M) -> M:
        """Send ``msg`` with the next sequence number; return the message as sent.

        A message over the topic's ``max_bytes`` is not sent, since every receiver would refuse
        it: it is counted as a drop (reason ``<topic>: too large to send``)."""
        sent, payload = self.prepare(msg)
        if payload is not None:
            self.put(payload)
            with self._counters.lock:
                self._counters.published[self.topic] += 1
        return sent

    def prepare(self, msg: M) -> tuple[M, bytes | None]:
        """``msg`` with the next sequence number and its payload (None: too large to send, a
        counted drop); ``put`` sends the payload, and the caller counts it as published."""
        if not isinstance(msg, self.msg_type):
            raise TypeError(
                f"{self.key_expr} carries {self.msg_type.SCHEMA}, not {type(msg).__name__}"
            )
        with self._lock:
            seq = self._seq
            self._seq += 1
        if msg.seq != seq:
            # A copy with the field set, not structs.replace: the message is valid already and
            # replace would validate it again (12 us of a 2 us encode, measured).
            msg = copy.copy(msg)
            msgspec.structs.force_setattr(msg, "seq", seq)
        payload = msg.encode()
        if self.max_bytes is not None and len(payload) > self.max_bytes:
            self._counters.drop(self.topic, f"{self.topic}: too large to send")
            return msg, None
        return msg, payload

    def put(self, payload: bytes) -> None:
        """Send a payload made by ``prepare`` (not counted here)."""
        self._pub.put(payload)

    @property
    def matched(self) -> bool:
        """True when at least one subscriber matches this publisher's key expression."""
        # `matching_status` is a MatchingStatus object, always truthy: the answer is its flag
        return bool(self._pub.matching_status.matching)

    def wait_matched(self, timeout_s: float) -> None:
        """Block until a subscriber matches, or raise TransportError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        event = threading.Event()
        listener = self._pub.declare_matching_listener(
            lambda status: event.set() if status.matching else None
        )
        try:
            while not self.matched:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TransportError(
                        f"no subscriber for {self.key_expr} after {timeout_s:g} s: is the "
                        "consuming service running and on the same Zenoh network?"
                    )
                event.wait(min(remaining, 0.1))
        finally:
            listener.undeclare()

    def close(self) -> None:
        self._pub.undeclare()


class Subscriber(_Endpoint[M]):
    """Decodes and validates every sample of one topic; keeps the latest value and its age.

    ``queue_size > 0`` also keeps messages in arrival order (``get``/``drain``); when the queue
    is full the oldest is dropped and counted (reason ``<topic>: queue full``). A payload that
    fails validation is dropped and counted with reason ``<topic>: bad <field>``, one over the
    topic's size limits (``spec``, from the registry) with ``<topic>: too large``; the full
    error text is kept in ``last_error``. ``callback`` (optional) runs on Zenoh's thread after a
    successful decode; an exception from it is counted (``<topic>: callback error``), logged
    and never propagated into Zenoh.
    """

    def _declare(
        self,
        session: zenoh.Session,
        *,
        queue_size: int = 0,
        callback: Callable[[M], None] | None = None,
        stale_s: float | None = None,
        hop: str | None = None,
        faults: FaultInjection | None = None,
        delay_line: _DelayLine | None = None,
        service: str = "",
        spec: topics.TopicSpec | None = None,
    ) -> None:
        key_expr = self.key_expr
        # decoding within the topic's size limits (registry); without a spec, unbounded
        self._decode: Callable[[bytes], Any] = (spec.decode if spec is not None
                                                else self.msg_type.decode)
        self.stale_s = stale_s
        self.last_error: str | None = None
        self._callback = callback
        self._hop = hop or self.topic
        self._cond = threading.Condition()
        self._latest: M | None = None
        self._latest_t = -math.inf
        self._count = 0
        self._queue: queue.Queue[M] | None = queue.Queue(queue_size) if queue_size > 0 else None
        self._faults = faults if faults is not None and faults.active else None
        self._loss_rng = self._faults.rng(service, key_expr) if self._faults else None
        self._loss_lock = threading.Lock()  # Zenoh may call back on several threads
        if self._faults is not None and self._faults.delay_ms > 0 and delay_line is None:
            raise TransportError(f"subscriber on {key_expr}: an injected delay needs a delay line")
        self._delay_line = delay_line
        self._sub: Any = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload, ts = sample.payload.to_bytes(), sample.timestamp
        faults = self._faults
        if faults is None:
            self._deliver(payload, ts)
            return
        if faults.loss > 0.0:
            assert self._loss_rng is not None
            with self._loss_lock:
                lost = bool(self._loss_rng.random() < faults.loss)
            if lost:
                self._counters.drop(self.topic, f"{self.topic}: injected loss")
                return
        if faults.delay_ms > 0.0:
            assert self._delay_line is not None
            self._delay_line.call_at(
                time.monotonic() + faults.delay_ms / 1e3, lambda: self._deliver(payload, ts)
            )
        else:
            self._deliver(payload, ts)

    def _deliver(self, payload: bytes, ts: zenoh.Timestamp | None) -> None:
        """Decode, count, store and call back; never raises."""
        now = time.monotonic()
        try:
            msg = self._decode(payload)
        except msgs.MessageTooLargeError as exc:
            self.last_error = str(exc)
            self._counters.drop(self.topic, f"{self.topic}: too large")
            return
        except msgs.MessageError as exc:
            self.last_error = str(exc)
            reason = f"{self.topic}: bad {exc.field}" if exc.field else f"{self.topic}: bad payload"
            self._counters.drop(self.topic, reason)
            return
        with self._counters.lock:
            self._counters.received[self.topic] += 1
            if ts is not None:
                # Both clocks are this machine's wall clock (Zenoh HLC), so on loopback this is
                # the publish -> decoded latency of this hop.
                # (NTP64 seconds: half the cost of a datetime)
                self._counters.add_latency(
                    self._hop, (time.time() - ts.get_time_as_ntp64().as_secs_f64()) * 1e3
                )
        with self._cond:
            self._latest = msg
            self._latest_t = now
            self._count += 1
            if self._queue is not None:
                if self._queue.full():
                    with contextlib.suppress(queue.Empty):
                        self._queue.get_nowait()
                    self._counters.drop(self.topic, f"{self.topic}: queue full")
                self._queue.put_nowait(msg)
            self._cond.notify_all()
        if self._callback is not None:
            try:
                self._callback(msg)
            except Exception as exc:  # an exception must not unwind into Zenoh's thread
                self.last_error = f"callback on {self.key_expr} raised {exc!r}"
                self._counters.drop(self.topic, f"{self.topic}: callback error")
                log.exception("callback on %s failed", self.key_expr)

    @property
    def latest(self) -> M | None:
        """The last valid message received, or None."""
        return self._latest

    @property
    def count(self) -> int:
        """Valid messages received so far."""
        return self._count

    def age_s(self, now: float | None = None) -> float:
        """Seconds (monotonic) since the latest valid message arrived; inf if none yet."""
        return (time.monotonic() if now is None else now) - self._latest_t

    def fresh(self, now: float | None = None) -> M | None:
        """The latest message if younger than the topic's stale timeout, else None."""
        if self._latest is None:
            return None
        if self.stale_s is not None and self.age_s(now) > self.stale_s:
            return None
        return self._latest

    def get(self, timeout_s: float | None = None) -> M | None:
        """Next queued message in arrival order (needs queue_size > 0); None on timeout."""
        if self._queue is None:
            raise TransportError(f"subscriber on {self.key_expr} was declared without a queue")
        try:
            return self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def drain(self) -> list[M]:
        """Every queued message, oldest first."""
        out: list[M] = []
        if self._queue is not None:
            with contextlib.suppress(queue.Empty):
                while True:
                    out.append(self._queue.get_nowait())
        return out

    def wait_for(
        self, predicate: Callable[[M], bool] | None = None, *, count: int = 1, timeout_s: float
    ) -> M:
        """Block until ``count`` valid messages have arrived in total and the latest satisfies
        ``predicate``; return it. Raise TransportError naming the topic after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                m = self._latest
                if m is not None and self._count >= count and (predicate is None or predicate(m)):
                    return m
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TransportError(
                        f"waited {timeout_s:g} s on {self.key_expr}: {self._count} valid "
                        f"message(s), wanted {count}"
                        + (" matching the condition" if predicate else "")
                        + (f"; last error: {self.last_error}" if self.last_error else "")
                    )
                self._cond.wait(remaining)

    def close(self) -> None:
        """Undeclare the subscriber (again: nothing)."""
        if self._sub is not None:
            sub, self._sub = self._sub, None
            sub.undeclare()


class LatestSubscriber(_Endpoint[M]):
    """The newest message of one topic for an observer that looks now and then (the
    launcher's progress bar): Zenoh keeps only the newest sample (a ring of one) and it is
    decoded when ``latest`` is read, so the messages in between cost no Python work at all.
    ``received`` counts the samples decoded, not every one that arrived; a bad one is a
    counted drop and ``latest`` stays the previous message."""

    def _declare(  # type: ignore[override]
        self, session: zenoh.Session, *, spec: topics.TopicSpec
    ) -> None:
        self._spec = spec
        self._latest: M | None = None
        self._sub: Any = session.declare_subscriber(self.key_expr,
                                                    zenoh.handlers.RingChannel(1))

    @property
    def latest(self) -> M | None:
        """The newest valid message received so far, or None."""
        sample = self._sub.try_recv() if self._sub is not None else None
        if sample is not None:
            try:
                self._latest = self._spec.decode(sample.payload.to_bytes())  # type: ignore[assignment]
            except msgs.MessageError as exc:
                self._counters.drop(self.topic, f"{self.topic}: bad {exc.field or 'payload'}")
            else:
                with self._counters.lock:
                    self._counters.received[self.topic] += 1
        return self._latest

    def close(self) -> None:
        if self._sub is not None:
            sub, self._sub = self._sub, None
            sub.undeclare()


# ---------------------------------------------------------------------------------------------
# A service's handle on the bus.


class Node:
    """One service on the bus: session, liveliness token, typed publishers and subscribers, and
    the counters published as ``stats/<service>``.

    Use ``open_node(config, robot, service)``; the node closes its session on exit. Typical
    service::

        with open_node(config_from_args(args), args.robot, "navigator") as node:
            pose = node.subscribe("pose")
            cmd = node.publisher("cmd_vel")
            node.declare_alive()
            while running:
                p = pose.fresh()          # None when stale -> stop
                ...
                cmd.publish(CmdVel(stamp_s=now, seq=0, tick=k, v_m_s=v, w_rad_s=w))
                node.publish_stats(now)
    """

    STATS_PERIOD_S = 1.0

    def __init__(
        self, session: zenoh.Session, robot: str, service: str, faults: FaultInjection | None = None
    ) -> None:
        self.session = session
        self.robot = topics.check_name("robot", robot)
        self.service = topics.check_name("service", service)
        self.faults = faults if faults is not None and faults.active else None
        """What this node's subscribers inject (None: nothing)."""
        self._delay_line = (
            _DelayLine(f"lcnav-delay-{service}")
            if self.faults is not None and self.faults.delay_ms > 0
            else None
        )
        self.counters = _Counters()
        self._closables: list[Publisher[Any] | Subscriber[Any] | LatestSubscriber[Any]] = []
        self._stats_pub: Publisher[msgs.ServiceStats] | None = None
        self._last_stats_t = -math.inf
        self._token: zenoh.LivelinessToken | None = None
        self.may_publish: frozenset[str] | None = None
        """Topics the bus lets this node put besides its stats (None: any; ``open_node``
        sets it from the config, see ``PUBLISHES_KEY``)."""

    def declare_alive(self) -> None:
        """Declare the liveliness token ``lcnav/<robot>/alive/<service>``.

        Call it after declaring the subscribers: a peer that sees the token and starts
        publishing then knows it is being listened to (declarations travel in order on a link).
        """
        if self._token is None:
            self._token = self.session.liveliness().declare_token(
                topics.alive_key(self.robot, self.service)
            )

    def publisher(self, name: str, robot: str | None = None) -> Publisher[Any]:
        """Publisher for registry topic ``name`` (``"pose"``, ``"stats/<service>"``)."""
        if (self.may_publish is not None and name not in self.may_publish
                and not name.startswith(topics.STATS + "/")):
            raise TransportError(
                f"{self.service} may not publish {name!r} on this bus: the router would drop "
                f"its messages. Add {name!r} to the service's `publishes` in the stack file "
                "(deploy/stack.yaml)")
        key = topics.key(robot or self.robot, name)
        spec = topics.lookup(key)
        pub: Publisher[Any] = Publisher(
            self.session, key, spec.type, self.counters, name, max_bytes=spec.max_bytes
        )
        self._closables.append(pub)
        return pub

    def latest(self, name: str, *, robot: str | None = None) -> LatestSubscriber[Any]:
        """The newest message of registry topic ``name``, decoded only when read (see
        ``LatestSubscriber``)."""
        key = topics.key(robot or self.robot, name)
        spec = topics.lookup(key)
        sub: LatestSubscriber[Any] = LatestSubscriber(
            self.session, key, spec.type, self.counters, name, spec=spec)
        self._closables.append(sub)
        return sub

    def subscribe(
        self,
        name: str,
        *,
        robot: str | None = None,
        queue_size: int = 0,
        callback: Callable[[Any], None] | None = None,
    ) -> Subscriber[Any]:
        """Subscriber for registry topic ``name``; stale timeout taken from the registry."""
        key = topics.key(robot or self.robot, name)
        spec = topics.lookup(key)
        sub: Subscriber[Any] = Subscriber(
            self.session,
            key,
            spec.type,
            self.counters,
            name,
            queue_size=queue_size,
            callback=callback,
            stale_s=spec.stale_s,
            hop=f"{name}->{self.service}",
            faults=self.faults,
            delay_line=self._delay_line,
            service=self.service,
            spec=spec,
        )
        self._closables.append(sub)
        return sub

    def stats(self, stamp_s: float) -> msgs.ServiceStats:
        """The node's counters now, as a ServiceStats message."""
        return self.counters.snapshot(self.service, stamp_s)

    def publish_stats(self, stamp_s: float, *, force: bool = False) -> msgs.ServiceStats | None:
        """Publish ``stats/<service>`` at most once per STATS_PERIOD_S (monotonic); call it
        from the service loop. Returns the message sent, or None if it was not yet time."""
        now = time.monotonic()
        if not force and now - self._last_stats_t < self.STATS_PERIOD_S:
            return None
        self._last_stats_t = now
        if self._stats_pub is None:
            self._stats_pub = self.publisher(f"{topics.STATS}/{self.service}")
        return self._stats_pub.publish(self.stats(stamp_s))

    def wait_for_alive(self, services: Iterable[str], timeout_s: float) -> set[str]:
        """Wait until every service in ``services`` of this robot holds its liveliness token."""
        return wait_for_alive(self.session, self.robot, services, timeout_s)

    def close(self) -> None:
        for c in reversed(self._closables):
            with contextlib.suppress(zenoh.ZError):
                c.close()
        self._closables.clear()
        if self._delay_line is not None:
            self._delay_line.close()  # what is still in it is lost, as on a closed link
            self._delay_line = None
        if self._token is not None:
            with contextlib.suppress(zenoh.ZError):
                self._token.undeclare()
            self._token = None

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def open_node(
    config: zenoh.Config | None, robot: str, service: str, *, faults: FaultInjection | None = None
) -> Iterator[Node]:
    """Open a session and a Node for ``service`` of ``robot``; close both on exit.

    ``faults``: what the node's subscribers inject; default: what ``config`` carries (see
    ``config_from_args``), usually nothing."""
    if faults is None and config is not None:
        faults = faults_of(config)
    with open_session(config) as session, Node(session, robot, service, faults) as node:
        if config is not None:
            node.may_publish = publishes_of(config)
        yield node


# ---------------------------------------------------------------------------------------------
# Liveliness.


def wait_for_alive(
    session: zenoh.Session, robot: str, services: Iterable[str], timeout_s: float
) -> set[str]:
    """Block until every named service of ``robot`` holds its liveliness token.

    Returns the set of services alive at that moment (a superset of ``services``). Raises
    TransportError naming the missing ones after ``timeout_s``. Event-driven: a liveliness
    subscriber with history reports tokens already present and every later change.
    """
    wanted = {topics.check_name("service", s) for s in services}
    alive: set[str] = set()
    cond = threading.Condition()

    def on_change(sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with cond:
            if sample.kind == zenoh.SampleKind.PUT:
                alive.add(name)
            else:
                alive.discard(name)
            cond.notify_all()

    sub = session.liveliness().declare_subscriber(
        topics.alive_pattern(robot), on_change, history=True
    )
    try:
        with cond:
            ok = cond.wait_for(lambda: wanted <= alive, timeout=timeout_s)
            if not ok:
                missing = ", ".join(sorted(wanted - alive))
                raise TransportError(
                    f"after {timeout_s:g} s these services of robot {robot!r} are not alive: "
                    f"{missing} (alive: {', '.join(sorted(alive)) or 'none'}); start them or "
                    "check that they use the same --connect rendezvous endpoint"
                )
            return set(alive)
    finally:
        sub.undeclare()


def alive_services(session: zenoh.Session, robot: str, timeout_s: float = 1.0) -> set[str]:
    """Services of ``robot`` whose liveliness token is present now (one liveliness query)."""
    replies = session.liveliness().get(topics.alive_pattern(robot), timeout=timeout_s)
    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}


# ---------------------------------------------------------------------------------------------
# `python -m services.bus.transport --router`: a Zenoh router from the Python package itself.


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m services.bus.transport``."""
    p = argparse.ArgumentParser(
        prog="python -m services.bus.transport",
        description="Run a Zenoh router from the eclipse-zenoh Python package, or list the "
        "lcnav services alive on the bus.",
    )
    p.add_argument("--router", action="store_true", help="run a router until interrupted")
    p.add_argument("--robot", default="r1")
    p.add_argument("--zenoh-config", type=Path, default=None)
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run a Zenoh router (``--router``) or a peer that prints which lcnav services are alive."""
    args = build_parser().parse_args(argv)
    if args.router:
        if args.zenoh_config is None:
            cfg = make_config(
                REPO_DEPLOY / "router.json5",
                listen=args.listen,
                connect=args.connect,
            )
        else:
            cfg = make_config(args.zenoh_config, listen=args.listen, connect=args.connect)
        _insert(cfg, "mode", "router")
        with open_session(cfg) as session:
            print(f"zenoh router {session.info.zid()} running; Ctrl-C to stop", flush=True)
            with contextlib.suppress(KeyboardInterrupt):
                threading.Event().wait()
        return 0
    with open_session(
        make_config(args.zenoh_config, listen=args.listen, connect=args.connect)
    ) as s:
        print(" ".join(sorted(alive_services(s, args.robot))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
