"""Helper process for the transport tests (``python -m tests.services.zenoh_worker``, repo root).

Roles:
  echo    subscribe ``pose``, answer every pose with a ``cmd_vel`` for the same tick; stop on
          tick -1, then publish its ServiceStats (so the test sees its drop counters).
  source  wait until ``echo`` and ``sink`` are alive, publish poses 0..N-1 with a malformed
          raw payload injected after each pose in INJECT, then the stop pose (tick -1).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from services.bus import messages as m
from services.bus import topics
from services.bus import transport as tr

#: Malformed payloads the source injects, each with the field its MessageError names.
BAD_PAYLOADS: list[tuple[bytes, str]] = [
    (b"{not json", ""),
    (b'{"_schema":"lcnav.Pose/1","stamp_s":NaN}', ""),
    (m.Goal(stamp_s=0.0, seq=0, x_m=0.0, y_m=0.0, radius_m=1.0).encode(), "_schema"),
    (
        m.Pose(stamp_s=0.0, seq=0, tick=0, x_m=0, y_m=0, theta_rad=0, v_m_s=0, w_rad_s=0)
        .encode()
        .replace(b'"x_m":0.0', b'"x_m":"zero"'),
        "x_m",
    ),
]


def pose(tick: int) -> m.Pose:
    return m.Pose(
        stamp_s=0.05 * tick,
        seq=0,
        tick=tick,
        x_m=0.1 * tick,
        y_m=0.0,
        theta_rad=0.0,
        v_m_s=0.5,
        w_rad_s=0.0,
    )


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=["echo", "source"])
    p.add_argument("-n", type=int, default=50)
    p.add_argument("--inject", type=int, nargs="*", default=[])
    tr.add_common_args(p)
    args = p.parse_args()
    cfg = tr.config_from_args(args)
    with tr.open_node(cfg, args.robot, args.role) as node:
        if args.role == "echo":
            poses = node.subscribe("pose", queue_size=10_000)
            cmd = node.publisher("cmd_vel")
            node.declare_alive()
            cmd.wait_matched(10.0)
            while True:
                ps = poses.get(timeout_s=20.0)
                if ps is None:
                    print("echo: no pose for 20 s", file=sys.stderr)
                    return 1
                if ps.tick == -1:
                    break
                cmd.publish(
                    m.CmdVel(stamp_s=ps.stamp_s, seq=0, tick=ps.tick, v_m_s=0.5, w_rad_s=0.0)
                )
            stats_pub = node.publisher(f"stats/{node.service}")
            stats_pub.wait_matched(10.0)
            stats_pub.publish(node.stats(0.0))
        else:
            pub = node.publisher("pose")
            node.declare_alive()
            node.wait_for_alive(["echo", "sink"], timeout_s=10.0)
            pub.wait_matched(10.0)
            key = topics.key(args.robot, "pose")
            for i in range(args.n):
                pub.publish(pose(i))
                if i in args.inject:
                    for blob, _ in BAD_PAYLOADS:
                        node.session.put(key, blob)
            pub.publish(pose(-1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


# ---------------------------------------------------------------------------------------------
# Helpers shared by the multi-process tests.

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    """A TCP port on 127.0.0.1 the OS just reported free (bound, then released)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def spawn(module: str, *argv: str) -> subprocess.Popen[bytes]:
    """Start ``python -m module argv...`` from the repo root, output captured."""
    return subprocess.Popen(
        [sys.executable, "-m", module, *argv],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def finish(proc: subprocess.Popen[bytes], timeout_s: float) -> tuple[int, str]:
    """Wait for ``proc`` (kill it after ``timeout_s``); return (exit code, stderr text)."""
    try:
        _, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return proc.returncode, err.decode(errors="replace")
