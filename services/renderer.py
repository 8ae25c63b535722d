"""lcnav-renderer: the live top-down video of a run, from the bus, into an MP4.

Subscribes ``lcnav/<robot>/**``. Zenoh's callback only decodes, validates and queues (a
malformed payload is a counted drop); a worker thread folds the messages by stamp
(`services.render.sequence.FrameSequencer`, the same code as `lcnav render`) and draws and
encodes the frames. The queue is unbounded on purpose: in lockstep the world does not wait
for the renderer, so when drawing falls behind the renderer lags (the backlog is reported
in its stats) but still renders every frame's sim instant, in order, and the video equals
the offline rendering of the same messages.

A frame at sim time t is drawn once a message stamped after t + --lag-s has arrived, so that
every topic of tick t is in (or at the end, on SIGINT/SIGTERM: the worker drains the queue,
draws the remaining frames and finishes the MP4 so it is playable).
"""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from lcnav_core.errors import LcnavInputError
from services import messages as msgs
from services import topics
from services import transport as tr
from services.render.frame import FOLDED, NavGeometry, SnapshotBuilder
from services.render.sequence import FrameSequencer
from services.render.video import FrameClock, VideoWriter
from services.service import parse, service_parser, stop_event

SERVICE = "renderer"
_END = None  # queue sentinel: drain, flush and close


class LiveRenderer:
    """Callback side (`on_sample`, Zenoh's threads) and worker side (`run`, one thread)."""

    def __init__(self, node: tr.Node, out: Path, sequencer: FrameSequencer, fps: float,
                 preset: str = "superfast") -> None:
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
            m = ref.spec.type.decode(sample.payload.to_bytes())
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


def main(argv: Sequence[str] | None = None) -> int:
    p = service_parser(SERVICE, __doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("video.mp4"), help="output MP4 file")
    p.add_argument("--fps", type=float, default=20.0, help="video frames per second (20)")
    p.add_argument("--size", type=int, default=800, help="frame width = height, pixels (800)")
    p.add_argument("--speed", type=float, default=1.0, help="sim seconds per video second (1)")
    p.add_argument("--follow", action="store_true", help="centre the view on the robot")
    p.add_argument("--lag-s", type=float, default=0.5,
                   help="sim-time wait for late topics before a frame is drawn (0.5 s)")
    args: argparse.Namespace
    try:
        args, scenario = parse(p, argv)
        if args.size % 2 or args.size < 64:
            raise LcnavInputError(f"--size must be an even number >= 64, got {args.size}")
        clock = FrameClock(args.fps, args.speed)
        cfg = tr.config_from_args(args)
    except (LcnavInputError, tr.TransportError, ValueError) as exc:
        print(f"lcnav-renderer: {exc}", file=sys.stderr)
        return 2
    assert scenario is not None
    geometry = NavGeometry.from_params(scenario.navigator)
    builder = SnapshotBuilder(geometry)
    sequencer = FrameSequencer(builder, clock, args.size, args.size, follow=args.follow,
                               lag_s=args.lag_s)
    stop = stop_event()
    with tr.open_node(cfg, args.robot, SERVICE) as node:
        live = LiveRenderer(node, args.out, sequencer, args.fps)
        worker = threading.Thread(target=live.run, name="renderer worker", daemon=True)
        worker.start()
        sub = node.session.declare_subscriber(topics.robot_pattern(args.robot), live.on_sample)
        node.declare_alive()
        print(f"lcnav-renderer: drawing {topics.robot_pattern(args.robot)} into {args.out}",
              flush=True)
        while not stop.wait(tr.Node.STATS_PERIOD_S) and worker.is_alive():
            node.publish_stats(time.time())
        sub.undeclare()  # nothing new after the stop: what is queued is drawn, then the end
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


if __name__ == "__main__":
    raise SystemExit(main())
