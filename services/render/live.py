"""The live renderer's two sources (services/renderer.py is the process; its docstring says
when each is used): `render_bus` draws what the bus carries for a robot as it arrives
(`LiveRenderer`: Zenoh's callbacks queue, one worker folds, draws and encodes), `follow_log`
renders the MCAP log the logger is writing, with `lcnav render`'s code, in a worker thread.
Both keep the renderer's liveliness and stats on the main thread and return the process's exit
code (0 also when no pose ever came: there was no run to draw)."""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time
from pathlib import Path

import zenoh
from mcap.writer import MCAP0_MAGIC

from lcnav_core.errors import LcnavInputError
from services.bus import messages as msgs
from services.bus import topics
from services.bus import transport as tr
from services.render.frame import FOLDED, NavGeometry, SnapshotBuilder
from services.render.from_log import RenderResult, render_log
from services.render.sequence import FrameSequencer
from services.render.video import DEFAULT_PRESET, FrameClock, VideoWriter
from services.service import stop_event

SERVICE = "renderer"
_END = None  # queue sentinel: drain, flush and close


class LiveRenderer:
    """Callback side (`on_sample`, Zenoh's threads) and worker side (`run`, one thread)."""

    def __init__(self, node: tr.Node, out: Path, sequencer: FrameSequencer, fps: float,
                 preset: str = DEFAULT_PRESET) -> None:
        self.node = node
        self.out = out
        self.seq = sequencer
        self.fps = fps
        self.preset = preset
        self.queue: queue.SimpleQueue[tuple[str, msgs.Message] | None] = queue.SimpleQueue()
        self.writer: VideoWriter | None = None
        self.error: BaseException | None = None

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Decode and queue; never raise into Zenoh."""
        try:
            ref = topics.parse(str(sample.key_expr))
        except KeyError:
            return
        if ref.name not in FOLDED:
            return
        try:
            m = ref.spec.decode(sample.payload.to_bytes())  # within the topic's size limits
        except msgs.MessageTooLargeError:
            self.node.counters.drop(ref.name, f"{ref.name}: too large")
            return
        except msgs.MessageError as exc:
            self.node.counters.drop(ref.name, f"{ref.name}: bad {exc.field or 'payload'}")
            return
        with self.node.counters.lock:
            self.node.counters.received[ref.name] += 1
        self.queue.put((ref.name, m))

    def run(self) -> None:
        """Worker: fold, draw, encode, until the end sentinel; then flush and close."""
        try:
            while True:
                item = self.queue.get()
                if item is _END:
                    break
                self.seq.push(*item)
                for _t, img in self.seq.due():
                    self._write(img)
            for _t, img in self.seq.flush():
                self._write(img)
        except BaseException as exc:  # reported by main(); the file is still closed below
            self.error = exc
        finally:
            if self.writer is not None:
                self.writer.close()

    def _write(self, img: object) -> None:
        if self.writer is None:
            # Created at the first frame: a run that never started leaves no empty MP4.
            self.writer = VideoWriter(self.out, self.seq.width_px, self.seq.height_px, self.fps,
                                      preset=self.preset)
        self.writer.write(img)  # type: ignore[arg-type]
        with self.node.counters.lock:
            self.node.counters.published["video_frames"] += 1


ORPHAN_RENDER_S = 300.0
"""Once its launcher is gone, the renderer still finishes the video (it drives nothing): as
long as the stack file's grace period for it."""


def render_bus(args: argparse.Namespace, cfg: zenoh.Config, geometry: NavGeometry,
                 clock: FrameClock) -> int:
    """Draw what the bus carries for the robot into the video until stopped."""
    builder = SnapshotBuilder(geometry)
    sequencer = FrameSequencer(builder, clock, args.size, args.size, follow=args.follow,
                               lag_s=args.lag_s)
    stop = stop_event(orphan_grace_s=ORPHAN_RENDER_S)
    with tr.open_node(cfg, args.robot, SERVICE) as node:
        live = LiveRenderer(node, args.out, sequencer, args.fps, args.preset)
        worker = threading.Thread(target=live.run, name="renderer worker", daemon=True)
        worker.start()
        sub = node.session.declare_subscriber(topics.robot_pattern(args.robot), live.on_sample)
        node.declare_alive()
        print(f"lcnav-renderer: drawing {topics.robot_pattern(args.robot)} into {args.out}",
              flush=True)
        while not stop.wait(tr.Node.STATS_PERIOD_S) and worker.is_alive():
            node.publish_stats(time.time())
        # nothing new after the stop: what is queued is drawn, then the end (zenoh's stub
        # leaves undeclare untyped)
        sub.undeclare()  # type: ignore[no-untyped-call]
        live.queue.put(_END)
        worker.join()
        node.publish_stats(time.time(), force=True)
    if live.error is not None:
        print(f"lcnav-renderer: rendering failed: {live.error!r}", file=sys.stderr)
        return 1
    if live.writer is None:
        print(f"lcnav-renderer: no pose received on {topics.robot_pattern(args.robot)}; "
              f"no video written", file=sys.stderr)
        return 0
    late = f", {builder.late} message(s) arrived late" if builder.late else ""
    print(f"lcnav-renderer: wrote {args.out}: {live.writer.frames} frames{late}", flush=True)
    return 0


def _frame_written(counters: tr._Counters, n: int) -> None:
    """Progress in stats/renderer (``published["video_frames"]``): lcnav up's bar reads it."""
    with counters.lock:
        counters.published["video_frames"] = n


def _closed_log(path: Path) -> bool:
    """Does the file end with MCAP's closing magic (the logger finished it)?"""
    try:
        with path.open("rb") as f:
            f.seek(-len(MCAP0_MAGIC), 2)
            return f.read() == MCAP0_MAGIC
    except OSError:  # not there yet, or shorter than the magic
        return False


def follow_log(args: argparse.Namespace, cfg: zenoh.Config, geometry: NavGeometry) -> int:
    """`--from-log`: render the log as it grows, in a worker thread; the main thread keeps the
    node's liveliness and stats."""
    stop = stop_event(orphan_grace_s=ORPHAN_RENDER_S)
    outcome: list[RenderResult | BaseException] = []

    def work(counters: tr._Counters) -> None:
        if args.mode == "lockstep":
            # Lockstep runs as fast as the CPU allows, so any drawing meanwhile slows it (even
            # under SCHED_IDLE: ~10 % measured, caches and memory bandwidth) and cannot keep up
            # anyway: draw the log once the loop is over (the stop, or a log already closed).
            # The video is ready about as soon.
            while not stop.wait(0.2) and not _closed_log(args.from_log):
                pass
        try:
            outcome.append(render_log(args.from_log, args.out, fps=args.fps, size=args.size,
                                      follow=args.follow, speed=args.speed, robot=args.robot,
                                      progress=False, preset=args.preset,
                                      stopping=stop.is_set, geometry=geometry,
                                      on_frame=lambda n: _frame_written(counters, n)))
        except BaseException as exc:  # reported below
            outcome.append(exc)

    with tr.open_node(cfg, args.robot, SERVICE) as node:
        worker = threading.Thread(target=work, args=(node.counters,), name="renderer worker",
                                  daemon=True)
        worker.start()
        node.declare_alive()
        print(f"lcnav-renderer: drawing {args.from_log} (robot {args.robot}) into {args.out}",
              flush=True)
        while worker.is_alive():  # after the stop too: it is when lockstep draws
            worker.join(tr.Node.STATS_PERIOD_S)
            node.publish_stats(time.time())
        node.publish_stats(time.time(), force=True)
    result = outcome[0] if outcome else RuntimeError("the worker ended without a result")
    if isinstance(result, LcnavInputError):  # no pose in the log: the run never started
        print(f"lcnav-renderer: {result}; no video written", file=sys.stderr)
        return 0
    if isinstance(result, BaseException):
        print(f"lcnav-renderer: rendering failed: {result!r}", file=sys.stderr)
        return 1
    for line in result.missing:
        print(f"lcnav-renderer: warning: {line}", file=sys.stderr)
    print(f"lcnav-renderer: wrote {args.out}: {result.frames} frames", flush=True)
    return 0
