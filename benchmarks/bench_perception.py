"""Accuracy of the ellipse estimator against the TRUE shapes, with OpenCV baselines.

Run by hand: `python benchmarks/bench_perception.py [--scenarios N] [--shapes ...]
[--sigmas ...] [--out DIR]` (the same as `lcnav bench-perception`). Over random scenarios of
each shape kind (ellipse, circle, rectangle, L-polygon, wall) and range noise (0.005, 0.01,
0.03 m) the robot drives its truth-perception path while a seeded sensor scans the true
shapes; every track is matched to a true obstacle and measured: IoU with the true shape,
centre error, fraction of the true boundary enclosed, time until stable (centre and axes move
< 1 cm over 1 s), per-scan cost; cv2.fitEllipse / fitEllipseDirect / fitEllipseAMS on the same
accumulated points of each track as baselines. Prints a Markdown table with the machine noted.
See `lcnav/bench_perception.py` for the definitions.
"""

from __future__ import annotations

import argparse
import sys

from lcnav.bench_perception import _run, add_arguments


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    add_arguments(parser)
    return _run(parser.parse_args())


if __name__ == "__main__":
    sys.exit(main())
