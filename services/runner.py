"""The one runner of every lcnav service: transport, clock and scheduling around a node's step.

A service is a *node*: an object with a step ``step(now_s, inputs) -> Outputs`` that holds the
service's logic (freshness, lockstep matching by tick, failsafes) and does no I/O: it is handed
the messages received since its last step, each with its arrival time, and returns the messages
to publish, when it wants to run next (``Outputs.wake_at_s``) and whether its run is over
(openpilot's update/publish split; Gymnasium's functional env). The same node runs

* in a process, under ``run_node`` here: Zenoh subscribers put what they receive into one
  inbox (in arrival order per topic, stamped with the runner's clock), the runner steps the
  node on every batch of inputs or at its wake time, publishes its outputs, counts its drops and
  latencies into the service's stats, and on a stop (signal, launcher gone) or at the end of
  its run calls ``finish``;
* in a test or in ``lcnav replay``, called directly with made-up or logged inputs and times.

Scheduling is the node's: lockstep nodes answer ticks as their inputs complete; real-time nodes
ask to be woken at their next deadline. The clock is the runner's: wall time (``time.time``),
since in real time message stamps are this host's wall times and freshness compares them.
"""

from __future__ import annotations

import collections
import contextlib
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from services.bus import messages as msgs
from services.bus import transport

IDLE_S = 0.05
"""Longest wait between two looks at the stop event (a signal's stop must not wait long)."""
INBOX_SIZE = 4096
"""Inputs held for a node at most (about 40 s of every topic of a robot at 20 Hz)."""


@dataclass(frozen=True)
class Subscription:
    """A registry topic a node reads (``robot`` None: the node's own robot)."""

    topic: str
    robot: str | None = None


@dataclass(frozen=True)
class Received:
    """One input: a message of ``topic`` (of ``robot``), or any other event a node posts to
    itself (topic "" then, e.g. the MAVLink bridge's telemetry samples), and the runner's clock
    when it arrived, s."""

    topic: str
    msg: Any
    arrived_s: float
    robot: str = ""


@dataclass
class Outputs:
    """What one step of a node does on the outside, applied by the runner in this order: log
    lines printed, files written, drops and latencies counted, messages published."""

    messages: list[tuple[str, str | None, msgs.Message]] = field(default_factory=list)
    wake_at_s: float | None = None
    """Step again by this time (runner's clock) even if nothing arrives (None: on input only)."""
    done: bool = False
    """The node's run is over: the runner calls ``finish`` and lingers (``Node.linger_s``)."""
    drops: list[tuple[str, str]] = field(default_factory=list)
    latency_ms: list[tuple[str, float]] = field(default_factory=list)
    log: list[str] = field(default_factory=list)
    files: list[tuple[Path, str]] = field(default_factory=list)

    def publish(self, topic: str, msg: msgs.Message, robot: str | None = None) -> None:
        self.messages.append((topic, robot, msg))

    def publishers(self, robot: str | None = None) -> _Publishers:
        """``topic -> publisher`` whose ``publish`` adds to these outputs (for helpers written
        against transport publishers, such as services.bus.world_io)."""
        return _Publishers(self, robot)

    def of(self, topic: str) -> list[Any]:
        """The messages of ``topic`` (tests, replay)."""
        return [m for t, _, m in self.messages if t == topic]

    def extend(self, other: Outputs) -> Outputs:
        self.messages += other.messages
        self.drops += other.drops
        self.latency_ms += other.latency_ms
        self.log += other.log
        self.files += other.files
        self.done = self.done or other.done
        if other.wake_at_s is not None:
            self.wake_at_s = (other.wake_at_s if self.wake_at_s is None
                              else min(self.wake_at_s, other.wake_at_s))
        return self


class _Publisher:
    def __init__(self, out: Outputs, topic: str, robot: str | None) -> None:
        self.out, self.topic, self.robot = out, topic, robot

    def publish(self, msg: msgs.Message) -> msgs.Message:
        self.out.publish(self.topic, msg, self.robot)
        return msg


class _Publishers:
    def __init__(self, out: Outputs, robot: str | None) -> None:
        self.out, self.robot = out, robot

    def __getitem__(self, topic: str) -> _Publisher:
        return _Publisher(self.out, topic, self.robot)


class NodeBase:
    """What ``run_node`` needs of a node (see the module doc); subclasses set ``service``,
    ``subscriptions`` and ``publications`` and write ``step``."""

    service: str = ""
    subscriptions: tuple[Subscription, ...] = ()
    publications: tuple[tuple[str, str | None], ...] = ()
    """(topic, robot) published (robot None: the node's own)."""
    wait_for: tuple[tuple[str, str], ...] = ()
    """(robot, service) pairs whose liveliness the runner awaits before ``start``."""
    linger_s: float = 0.0
    """After ``done``, how long the process stays on the bus (late subscribers: the result)."""

    def start(self, now_s: float) -> Outputs:
        return Outputs()

    def step(self, now_s: float, inputs: Sequence[Received]) -> Outputs:
        raise NotImplementedError

    def finish(self, now_s: float) -> Outputs:
        return Outputs()

    def attach(self, post: Callable[[Received], None]) -> AbstractContextManager[Any]:
        """Open the node's own devices (the MAVLink link) with ``post`` to hand the runner what
        they receive; closed when the run ends."""
        return contextlib.nullcontext()



class _Bus:
    """The runner's side of a node: its publishers and counters on a transport.Node."""

    def __init__(self, bus: transport.Node, node: NodeBase) -> None:
        self.bus = bus
        self.pubs = {(t, r): bus.publisher(t, robot=r) for t, r in node.publications}

    def apply(self, out: Outputs) -> None:
        for line in out.log:
            print(line, flush=True)
        for path, text in out.files:
            path.write_text(text)
        for topic, reason in out.drops:
            self.bus.counters.drop(topic, reason)
        if out.latency_ms:
            with self.bus.counters.lock:
                for hop, ms in out.latency_ms:
                    self.bus.counters.add_latency(hop, ms)
        if not out.messages:
            return
        # Everything encoded first, then put back to back: Zenoh batches puts that come
        # together, so a tick's messages cross as one write and wake each receiver once.
        ready = []
        for topic, robot, msg in out.messages:
            pub = self.pubs[(topic, robot)]
            payload = pub.prepare(msg)[1]
            if payload is not None:
                ready.append((pub, payload))
        for pub, payload in ready:
            pub.put(payload)
        counters = self.bus.counters
        with counters.lock:
            for pub, _ in ready:
                counters.published[pub.topic] += 1


class Inbox:
    """What the subscribers (on Zenoh's threads) hand the runner, oldest first, at most
    ``size`` items: when full, the oldest is dropped and counted (``<topic>: queue full``),
    since a node that fell that far behind must serve the newest."""

    def __init__(self, counters: Any, size: int = INBOX_SIZE) -> None:
        self._items: collections.deque[Received] = collections.deque()
        self._size = size
        self._counters = counters
        self._cond = threading.Condition()

    def post(self, item: Received) -> None:
        with self._cond:
            if len(self._items) >= self._size:
                old = self._items.popleft()
                self._counters.drop(old.topic, f"{old.topic}: queue full")
            self._items.append(item)
            self._cond.notify()

    def batch(self, timeout_s: float) -> list[Received]:
        """Everything queued, waiting up to ``timeout_s`` for the first item."""
        with self._cond:
            if not self._items:
                self._cond.wait(max(0.0, timeout_s))
            items = list(self._items)
            self._items.clear()
        return items


@contextlib.contextmanager
def _open(config: zenoh.Config | None, robot: str, node: NodeBase,
          clock: Callable[[], float]) -> Iterator[tuple[_Bus, Inbox]]:
    """The node on the bus: publishers, its devices, subscribers, liveliness, peers awaited."""
    with transport.open_node(config, robot, node.service) as bus:
        io, inbox = _Bus(bus, node), Inbox(bus.counters)
        with node.attach(inbox.post):
            for s in node.subscriptions:
                def deliver(m: Any, s: Subscription = s) -> None:
                    inbox.post(Received(s.topic, m, clock(), s.robot or robot))
                bus.subscribe(s.topic, robot=s.robot, callback=deliver)
            bus.declare_alive()
            for peer_robot, service in node.wait_for:
                transport.wait_for_alive(bus.session, peer_robot, [service], 30.0)
            yield io, inbox


def run_node(node: NodeBase, config: zenoh.Config | None, robot: str, stop: threading.Event,
             clock: Callable[[], float] = time.time) -> int:
    """Run ``node`` on the bus until ``stop`` is set or its run is done; return 0."""
    with _open(config, robot, node, clock) as (io, inbox):
        out = node.start(clock())
        io.apply(out)
        wake_at = out.wake_at_s
        while not stop.is_set() and not out.done:
            now = clock()
            wait = IDLE_S if wake_at is None else min(IDLE_S, wake_at - now)
            batch = inbox.batch(wait)
            now = clock()
            if batch or (wake_at is not None and now >= wake_at):
                out = node.step(now, batch)
                io.apply(out)
                wake_at = out.wake_at_s
            io.bus.publish_stats(now)
        io.apply(node.finish(clock()))
        io.bus.publish_stats(clock(), force=True)
        if out.done:
            stop.wait(node.linger_s)
    return 0
