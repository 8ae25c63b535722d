"""Test helpers: a raw MAVLink TCP client, condition waits with deadlines, a sim factory."""

from __future__ import annotations

import select
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

from emulators.rover_sim import RoverParams, RoverServer
from services.mavlink import codec

T = TypeVar("T")

#: Short EKF timeline so tests do not wait SITL's ~40 s; WP_SPEED 2 (the link tests' speeds).
FAST = RoverParams(frame="skid", wp_speed_m_s=2.0, ekf_delay_s=0.4, origin_delay_s=0.2,
                   init_s=0.05)


def wait_for(cond: Callable[[], T], timeout_s: float, what: str, poll_s: float = 0.01) -> T:
    """Poll ``cond`` until it returns something truthy; fail naming ``what`` at the deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


@contextmanager
def running_sim(
    params: RoverParams = FAST, *, n_ports: int = 1, signing_key: bytes | None = None
) -> Iterator[RoverServer]:
    """A simulator on OS-chosen free ports of 127.0.0.1, on a thread."""
    server = RoverServer(params, ports=[0] * n_ports, signing_key=signing_key).start()
    try:
        yield server
    finally:
        server.stop()


class RawClient:
    """A bare MAVLink 2 client over TCP: send messages, collect what comes back."""

    def __init__(self, port: int, signing_key: bytes | None = None, sysid: int = 255) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        self.tx, _ = codec.new_mavlink(sysid, 190)
        self.rx, _ = codec.new_mavlink(sysid, 190)
        if signing_key is not None:  # signs what it sends; reads whatever comes back
            codec.enable_signing(self.tx, signing_key, link_id=7,
                                 allow_unsigned=lambda _mav, _msg_id: True, now_wall_s=time.time())
        self.inbox: list[Any] = []

    def close(self) -> None:
        self.sock.close()

    def send(self, msg: Any) -> None:
        self.sock.sendall(codec.encode(self.tx, msg))

    def send_raw(self, data: bytes) -> None:
        self.sock.sendall(data)

    def pump(self, timeout_s: float = 0.02) -> None:
        r, _, _ = select.select([self.sock], [], [], timeout_s)
        if r:
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("simulator closed the connection")
            self.inbox.extend(codec.decode_all(self.rx, data))

    def wait_msg(
        self,
        pred: Callable[[Any], bool],
        timeout_s: float,
        what: str,
        before: list[Any] | None = None,
    ) -> Any:
        """First message (already received or arriving) matching ``pred``; consumes up to it.

        The messages that came before the match are appended to ``before`` if given.
        """
        deadline = time.monotonic() + timeout_s
        i = 0
        while True:
            while i < len(self.inbox):
                m = self.inbox[i]
                if pred(m):
                    if before is not None:
                        before.extend(self.inbox[:i])
                    del self.inbox[: i + 1]
                    return m
                i += 1
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
            self.pump()

    def command(self, cmd: int, *params: float, timeout_s: float = 2.0) -> tuple[int, list[Any]]:
        """Send a COMMAND_LONG; return its ACK result and the messages received before it."""
        self.inbox.clear()
        self.send(codec.command_long(cmd, *params, target_system=1, target_component=1))
        seen: list[Any] = []
        ack = self.wait_msg(
            lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd,
            timeout_s,
            f"COMMAND_ACK for {cmd}",
            before=seen,
        )
        return int(ack.result), seen

    def marker(self) -> list[Any]:
        """Round-trip a harmless command: everything sent before it has been handled.

        Returns the messages that arrived before the marker's ACK (to check for STATUSTEXTs).
        """
        result, seen = self.command(codec.MAV_CMD_NAV_SET_YAW_SPEED)
        assert result == 3
        return seen


def texts(msgs: list[Any]) -> list[str]:
    """Complete STATUSTEXTs (chunks joined) among ``msgs``."""
    joiner = codec.StatusTextAssembler()
    out = [joiner.feed(m) for m in msgs if m.get_type() == "STATUSTEXT"]
    return [t for t in out if t is not None]
