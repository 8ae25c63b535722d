"""Garbage and truncated MAVLink frames on a real TCP link, in volume and in both directions.

tests/services/mavlink already checks that a dozen noise bursts towards the link and one
towards the simulator are counted (``test_garbage_on_the_link_is_ignored_and_counted``,
``test_garbage_and_truncated_frames_to_sim_are_counted``), with lower bounds. Here:

- hundreds of damage units (random bytes, frames cut short, frames with flipped bytes, frames
  claiming a 255-byte payload) interleaved with valid traffic, in both directions at once
  (simulator -> link and link -> simulator), through a recording proxy;
- exact oracles: a fresh parser (``codec.new_mavlink``, the configuration both ends use) fed
  the very bytes each end received gives the expected counts, and the ends' counters must
  equal them: ``RoverServer.bad_packets`` and ``received`` for the simulator,
  ``LinkStatus.bad_packets`` and ``VehicleLink.received`` (which also counts ``BAD_DATA``) for
  the link;
- no valid frame is lost: every damage unit ends with 280 zero bytes (the largest MAVLink 2
  frame) and is only inserted at a frame boundary, so the valid messages parsed from the
  damaged stream equal those parsed from the stream without the damage;
- it keeps working: after the garbage, commands still move the rover (speed reached) and the
  link stays valid.
"""

from __future__ import annotations

import random
import select
import socket
import threading
import time
from collections import Counter
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as m2

from services.mavlink import codec
from services.mavlink.link import LinkParams, VehicleLink
from tests.services.mavlink.helpers import RawClient, running_sim, wait_for

PAD = bytes(280)  # the largest MAVLink 2 frame: any cut frame before it completes inside it
YAW_SPEED = codec.MAV_CMD_NAV_SET_YAW_SPEED  # a harmless command the sim ACKs with 3


def _sample_frames(rng: random.Random) -> list[bytes]:
    mav, _ = codec.new_mavlink(rng.randint(1, 250), 1)
    msgs = [
        m2.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0),
        m2.MAVLink_heartbeat_message(10, 3, 129, 15, 4, 3),
        codec.command_long(YAW_SPEED, target_system=1, target_component=1),
        m2.MAVLink_statustext_message(6, b"x" * 50),
        m2.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 8, 0x05C7, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0.2
        ),
    ]
    return [codec.encode(mav, m) for m in msgs]


def damage(rng: random.Random) -> tuple[str, bytes]:
    """One damage unit, always ending with PAD so the next valid frame survives."""
    frame = rng.choice(_sample_frames(rng))
    r = rng.random()
    if r < 0.3:
        kind, body = "random", rng.randbytes(rng.randint(1, 64))
    elif r < 0.55:
        kind, body = "truncated", frame[: rng.randint(1, len(frame) - 1)]
    elif r < 0.8:
        b = bytearray(frame)
        for _ in range(rng.randint(1, 3)):
            b[rng.randrange(1, len(b))] ^= 1 << rng.randrange(8)
        kind, body = "flipped", bytes(b)
    else:
        kind, body = "long_claim", b"\xfd\xff" + rng.randbytes(rng.randint(0, 40))
    return kind, body + PAD


class Tracker:
    """A fresh parser fed exactly the bytes one end received: the expected counters."""

    def __init__(self) -> None:
        self.mav, _ = codec.new_mavlink(99, 99)
        self.types: Counter[str] = Counter()
        self.raw = bytearray()

    def feed(self, data: bytes) -> None:
        self.raw += data
        for msg in self.mav.parse_buffer(data) or []:
            self.types[msg.get_type()] += 1

    def bad_bounds(self) -> tuple[int, int]:
        """Bounds of the BAD_DATA count a receiver reports for these bytes, however TCP split
        them: pymavlink reports a run of bad prefix bytes once per read it spans, so the count
        is least when all bytes come in one read (L) and can grow by at most one per bad prefix
        byte (P): L <= count <= L + P. Every other message is independent of the split."""
        mav, _ = codec.new_mavlink(98, 98)
        bad = [m for m in mav.parse_buffer(bytes(self.raw)) or [] if m.get_type() == "BAD_DATA"]
        prefix = sum(len(m.data) for m in bad if m.reason == "Bad prefix")
        return len(bad), len(bad) + prefix

    def at_boundary(self) -> bool:
        return bool(self.mav.buf_len() == 0)

    def valid(self) -> Counter[str]:
        """Known message types only (a damaged message id parses as ``UNKNOWN_<id>``: no
        CRC extra to check it against, so it is passed on and ignored, not counted bad)."""
        return Counter(
            {
                k: v
                for k, v in self.types.items()
                if k != "BAD_DATA" and not k.startswith("UNKNOWN_")
            }
        )

    def not_bad(self) -> Counter[str]:
        return Counter({k: v for k, v in self.types.items() if k != "BAD_DATA"})


def _not_bad(c: Counter[str]) -> Counter[str]:
    return Counter({k: v for k, v in c.items() if k != "BAD_DATA"})


class DamagingProxy:
    """TCP proxy link <-> simulator that inserts damage units at frame boundaries, both ways,
    while ``damaging`` is set; records what each side received (damaged) and what it would
    have received without the damage (clean)."""

    def __init__(self, upstream_port: int, seed: int) -> None:
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.upstream = upstream_port
        self.rng = random.Random(seed)
        self.damaging = threading.Event()
        self.forwarding = threading.Event()
        self.forwarding.set()
        self.lock = threading.Lock()
        self.to_link, self.to_sim = Tracker(), Tracker()
        self.clean_link, self.clean_sim = Tracker(), Tracker()
        self.injected: Counter[str] = Counter()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _forward(
        self, data: bytes, dst: socket.socket, seen: Tracker, clean: Tracker, where: str
    ) -> None:
        out = bytearray()
        # Split the real bytes at a random point too, so damage also lands between two frames
        # of one TCP segment (only where the receiver's parser is at a frame boundary).
        cut = self.rng.randint(0, len(data))
        for part in (data[:cut], data[cut:]):
            if self.damaging.is_set() and seen.at_boundary() and self.rng.random() < 0.8:
                kind, unit = damage(self.rng)
                self.injected[f"{where}:{kind}"] += 1
                seen.feed(unit)
                out += unit
            seen.feed(part)
            clean.feed(part)
            out += part
        dst.sendall(bytes(out))

    def _run(self) -> None:
        down, _ = self.listener.accept()
        up = socket.create_connection(("127.0.0.1", self.upstream))
        try:
            while not self._stop.is_set():
                if not self.forwarding.is_set():
                    self._stop.wait(0.01)
                    continue
                r, _, _ = select.select([down, up], [], [], 0.02)
                with self.lock:
                    if up in r:
                        data = up.recv(65536)
                        if not data:
                            break
                        self._forward(data, down, self.to_link, self.clean_link, "to_link")
                    if down in r:
                        data = down.recv(65536)
                        if not data:
                            break
                        self._forward(data, up, self.to_sim, self.clean_sim, "to_sim")
        except OSError:
            # A peer closing with bytes unread resets the connection: the end of the stream.
            pass
        finally:
            down.close()
            up.close()

    def stop(self) -> None:
        self._stop.set()
        self._t.join(timeout=3.0)
        self.listener.close()


def test_damage_both_ways_through_the_link_is_counted_exactly_and_harmless() -> None:
    with running_sim() as sim:
        proxy = DamagingProxy(sim.ports[0], seed=17)
        link = VehicleLink(
            LinkParams(
                connection=f"tcp:127.0.0.1:{proxy.port}",
                retry_s=0.3,
                reconnect_backoff_s=(0.1, 0.4),
            )
        ).start()
        stop_feed = threading.Event()

        def feed() -> None:
            while not stop_feed.is_set():
                link.set_command(1.0, 0.3, time.monotonic())
                stop_feed.wait(0.05)

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        try:
            wait_for(lambda: link.status().ekf_ready, 8.0, "EKF ready via the proxy")
            proxy.damaging.set()
            link.arm()
            wait_for(lambda: sum(proxy.injected.values()) >= 400, 30.0, "400 damage units")
            proxy.damaging.clear()
            # Still working after all that: the link commands and the rover drives.
            st = wait_for(
                lambda: (s := link.status()).commanding and s.armed and s,
                8.0,
                "link commanding after the damage",
            )
            wait_for(lambda: sim.sim.state.speed_m_s > 0.99, 8.0, "rover at 1 m/s")
            assert st.valid
            # Freeze the proxy, then both ends must have counted exactly what they received.
            with proxy.lock:
                proxy.forwarding.clear()

            def settled() -> bool:
                with sim.lock, link.lock:
                    return (
                        _not_bad(link.received) == proxy.to_link.not_bad()
                        and sim.received == proxy.to_sim.not_bad()
                    )

            try:
                wait_for(settled, 1.5, "both ends to process every byte")
            except AssertionError:
                exp = proxy.to_link.not_bad()
                raise AssertionError(
                    f"link {sorted((_not_bad(link.received) - exp).items())} / "
                    f"{sorted((exp - _not_bad(link.received)).items())}; sim "
                    f"{sorted((sim.received - proxy.to_sim.not_bad()).items())} / "
                    f"{sorted((proxy.to_sim.not_bad() - sim.received).items())}; {link.status()}"
                ) from None
            link_lo, link_hi = proxy.to_link.bad_bounds()
            sim_lo, sim_hi = proxy.to_sim.bad_bounds()
            n_link = sum(v for k, v in proxy.injected.items() if k.startswith("to_link"))
            n_sim = sum(v for k, v in proxy.injected.items() if k.startswith("to_sim"))
            with sim.lock, link.lock:
                # every damage unit is counted at least once, and nothing more than its bytes
                assert n_link <= link_lo <= link.logic.bad_packets <= link_hi
                assert link.received["BAD_DATA"] == link.logic.bad_packets
                assert link.logic.rejected_unsigned == 0
                assert n_sim <= sim_lo <= sim.bad_packets <= sim_hi
                assert sim.rejected_unsigned == 0
            # Nothing valid was lost to the damage, in either direction.
            assert proxy.to_link.valid() == proxy.clean_link.valid()
            assert proxy.to_sim.valid() == proxy.clean_sim.valid()
            assert proxy.clean_link.types["BAD_DATA"] == proxy.clean_sim.types["BAD_DATA"] == 0
            injected = proxy.injected
            for where in ("to_link", "to_sim"):
                for kind in ("random", "truncated", "flipped", "long_claim"):
                    assert injected[f"{where}:{kind}"] > 0, (where, kind, injected)
            assert proxy.to_sim.types["SET_POSITION_TARGET_LOCAL_NED"] > 20
            assert proxy.to_link.types["LOCAL_POSITION_NED"] > 20
        finally:
            stop_feed.set()
            feeder.join()
            link.stop()
            proxy.stop()


def test_raw_client_garbage_volume_then_commands_still_work() -> None:
    """Towards the simulator only, from a bare client: 500 damage units between 100 valid
    commands, written in random-sized pieces so frames straddle TCP segments. Every command
    is answered, the counters match a parser fed the same bytes, and the rover then drives."""
    rng = random.Random(23)
    with running_sim() as sim:
        client = RawClient(sim.ports[0])
        try:
            stream = bytearray()
            tracker = Tracker()
            n_cmd = 0
            for i in range(600):
                if i % 6 == 0:
                    unit = codec.encode(
                        client.tx,
                        codec.command_long(YAW_SPEED, target_system=1, target_component=1),
                    )
                    n_cmd += 1
                else:
                    unit = damage(rng)[1]
                tracker.feed(unit)
                stream += unit
            assert tracker.valid() == Counter({"COMMAND_LONG": n_cmd})
            expected_received = tracker.not_bad()
            pos = 0
            acks = 0
            while pos < len(stream):
                step = rng.randint(1, 700)
                client.send_raw(bytes(stream[pos : pos + step]))
                pos += step
                client.pump(0.0)
            deadline = time.monotonic() + 10.0
            while acks < n_cmd and time.monotonic() < deadline:
                client.pump(0.05)
                acks += sum(
                    1
                    for m in client.inbox
                    if m.get_type() == "COMMAND_ACK" and m.command == YAW_SPEED
                )
                client.inbox = [m for m in client.inbox if m.get_type() != "COMMAND_ACK"]
            assert acks == n_cmd
            wait_for(lambda: sim.received == expected_received, 3.0, "sim to read every byte")
            lo, hi = tracker.bad_bounds()
            with sim.lock:
                assert 500 <= lo <= sim.bad_packets <= hi
                assert sim.rejected_unsigned == 0
            # A valid command after the garbage still moves the rover.
            wait_for(lambda: sim.sim.ekf_ready(sim.clock()), 5.0, "simulated EKF ready")
            assert client.command(176, 1, 15)[0] == 0
            assert client.command(400, 1)[0] == 0
            sp = m2.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 8, 0x05C7, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0.0
            )

            def driving() -> Any:
                client.send(sp)
                client.pump(0.02)
                return sim.sim.state.speed_m_s > 0.99

            wait_for(driving, 5.0, "rover at 1 m/s after the garbage")
        finally:
            client.close()
