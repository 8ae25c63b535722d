"""The topic registry: key expression -> message type, expected rate, logged, stale timeout.

Key expressions are ``lcnav/<robot>/<name>`` (e.g. ``lcnav/r1/pose``) and
``lcnav/<robot>/stats/<service>`` for per-service counters. Liveliness tokens live at
``lcnav/<robot>/alive/<service>`` (liveliness is a separate Zenoh namespace, so the logger's
``lcnav/**`` subscriber does not see them).

Publishers, subscribers (decoding and staleness), the logger (MCAP schemas) and tests all
read this table; nobody spells a key expression by hand.

Rates follow the SPEC §3 defaults (dt = 0.05 s, i.e. 20 Hz); in lockstep the real rate is
whatever the slowest service allows, so rates are expectations for real time, not contracts.
``stale_s`` is the age after which a consumer must treat the last value as gone (stop the robot,
publish valid=False); None means the value does not expire (the goal holds until replaced).

Size limits: ``max_bytes`` (payload) and ``max_items`` (entries of the message's list field) bound
what a receiver accepts; ``TopicSpec.decode`` refuses a larger payload before parsing it, or
before validating its entries, with ``messages.MessageTooLargeError`` (a counted drop, reason
``<topic>: too large``), so one huge message costs a length check, not seconds of decoding. The
limits sit well above what the stack sends (64-beam scans of ~1.5 KB; 256 tracks of ~0.9 KB
each, ~240 KB). Zenoh's own limit, ``WIRE_MAX_BYTES``, is set in every config lcnav makes.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from services.bus import messages as msg

__all__ = [
    "ALIVE_PATTERN",
    "ALL_PATTERN",
    "LOG_GAP_CHANNEL",
    "MAX_TRACKS",
    "TOPICS",
    "WIRE_MAX_BYTES",
    "TopicSpec",
    "alive_key",
    "alive_pattern",
    "key",
    "lookup",
    "robot_pattern",
    "stats_key",
]

PREFIX = "lcnav"
ALL_PATTERN = f"{PREFIX}/**"
"""What the logger and the renderer subscribe to: every lcnav topic of every robot."""
ALIVE_PATTERN = f"{PREFIX}/*/alive/*"
"""Liveliness tokens of every service of every robot."""

# Zenoh reserves '*', '$', '?', '#' and '/' separates chunks; keep names boring so that a robot
# or service name can never turn into a wildcard.
_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")


@dataclass(frozen=True)
class TopicSpec:
    """One topic: its name under ``lcnav/<robot>/``, payload type, expected rate (Hz, None =
    event-driven), whether the logger records it, and the age (s) after which it is stale."""

    name: str
    type: type[msg.Message]
    rate_hz: float | None
    logged: bool = True
    stale_s: float | None = None
    max_bytes: int = 64 * 1024
    """Largest payload a receiver accepts (bytes of encoded JSON)."""
    max_items: tuple[str, int] | None = None
    """(list field, most entries) a receiver accepts, e.g. ("tracks", 256)."""

    def decode(self, payload: bytes | bytearray | memoryview) -> msg.Message:
        """Decode and validate a payload of this topic within its size limits; raise
        MessageError (MessageTooLargeError for a payload over a limit)."""
        return msg.decode_bounded(
            self.type, payload, max_bytes=self.max_bytes, max_items=self.max_items
        )

    @property
    def period_s(self) -> float | None:
        """Expected period (s), or None for event-driven topics."""
        return None if self.rate_hz is None else 1.0 / self.rate_hz


MAX_TRACKS = 256
"""Most tracks an obstacles message may hold (the navigator's obstacle set)."""
MAX_OBSTACLES = 1024
"""Most obstacles a truth message may hold."""
MAX_BEAMS = 4096
"""Most ranges a scan may hold."""
WIRE_MAX_BYTES = 32 * 1024 * 1024
"""Zenoh's own limit (``transport/link/rx/max_message_size``, default 1 GiB), set in every
config lcnav makes and ships: Zenoh drops a larger message before it is reassembled (uncounted:
Zenoh does not tell). It is far above every topic's ``max_bytes``, so what lies between is
refused by lcnav's decoders and counted; lcnav's publishers never send over a topic's limit
(``transport.Publisher`` counts such a message as a drop, reason ``<topic>: too large to
send``)."""

STATS = "stats"
"""Name prefix of the per-service stats topics (``stats/<service>``)."""

TOPICS: dict[str, TopicSpec] = {
    t.name: t
    for t in (
        TopicSpec("clock", msg.Clock, 20.0, stale_s=0.5),
        TopicSpec("pose", msg.Pose, 20.0, stale_s=0.5),
        # 4096 beams (the scenario's bound) of up to 24 characters each
        TopicSpec("scan", msg.Scan, 20.0, stale_s=0.5, max_bytes=128 * 1024,
                  max_items=("ranges", MAX_BEAMS)),
        TopicSpec("truth", msg.Truth, 20.0, stale_s=1.0, max_bytes=1024 * 1024,
                  max_items=("obstacles", MAX_OBSTACLES)),
        TopicSpec("obstacles", msg.Obstacles, 20.0, stale_s=0.5, max_bytes=512 * 1024,
                  max_items=("tracks", MAX_TRACKS)),
        # The goal is republished at 1 Hz so late joiners get it; it never expires.
        TopicSpec("goal", msg.Goal, 1.0, stale_s=None),
        # A command older than 0.3 s (6 ticks) means stop: SPEC §5 real-time mode.
        TopicSpec("cmd_vel", msg.CmdVel, 20.0, stale_s=0.3),
        TopicSpec("nav_state", msg.NavState, 20.0, stale_s=1.0),
        TopicSpec("safety", msg.SafetyState, 20.0, stale_s=1.0),
        TopicSpec("events", msg.WorldEvent, None, stale_s=None),
        TopicSpec("vehicle_status", msg.VehicleStatus, 2.0, stale_s=2.0),
        # Re-published at 1 Hz by the bridge: a late or restarted navigator gets it; it holds
        # until replaced (the vehicle's parameters do not expire).
        TopicSpec("vehicle_limits", msg.VehicleLimits, 1.0, stale_s=None),
        TopicSpec("result", msg.RunResult, None, stale_s=None),
    )
}
"""Topic name -> spec, for every fixed topic (the stats topics are matched by ``lookup``)."""

STATS_SPEC = TopicSpec(STATS, msg.ServiceStats, 1.0, stale_s=5.0, max_bytes=256 * 1024)
"""Spec shared by every ``stats/<service>`` topic (published once a second)."""

LOG_GAP = TopicSpec("log/gap", msg.LogGap, None)
"""The logger's gap records: an MCAP channel (``LOG_GAP_CHANNEL``), never a bus topic."""
LOG_GAP_CHANNEL = f"{PREFIX}/log/gap"


def check_name(what: str, name: str) -> str:
    """Return ``name`` if usable as one key-expression chunk, else raise ValueError."""
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise ValueError(
            f"{what} name {name!r} is not usable in a Zenoh key expression: use letters, "
            "digits, '_', '-' or '.', starting with a letter, digit or '_'"
        )
    return name


def key(robot: str, name: str) -> str:
    """Key expression of topic ``name`` for ``robot``: ``lcnav/<robot>/<name>``.

    ``name`` is a registry name (``"pose"``) or ``"stats/<service>"``.
    """
    check_name("robot", robot)
    if name.startswith(STATS + "/"):
        check_name("service", name[len(STATS) + 1 :])
    elif name not in TOPICS:
        raise ValueError(
            f"unknown topic {name!r}: known topics are {', '.join(TOPICS)} and stats/<service>"
        )
    return f"{PREFIX}/{robot}/{name}"


def stats_key(robot: str, service: str) -> str:
    """``lcnav/<robot>/stats/<service>``."""
    return key(robot, f"{STATS}/{check_name('service', service)}")


def alive_key(robot: str, service: str) -> str:
    """Liveliness token key of ``service``: ``lcnav/<robot>/alive/<service>``."""
    return f"{PREFIX}/{check_name('robot', robot)}/alive/{check_name('service', service)}"


def alive_pattern(robot: str) -> str:
    """Liveliness tokens of every service of ``robot``."""
    return f"{PREFIX}/{check_name('robot', robot)}/alive/*"


def robot_pattern(robot: str) -> str:
    """Every topic of ``robot``: ``lcnav/<robot>/**``."""
    return f"{PREFIX}/{check_name('robot', robot)}/**"


@dataclass(frozen=True)
class TopicRef:
    """A parsed key expression: robot, topic name (``"pose"``, ``"stats/world"``) and spec."""

    robot: str
    name: str
    spec: TopicSpec


def parse(key_expr: str) -> TopicRef:
    """Split ``lcnav/<robot>/<name>`` into robot, name and spec; raise KeyError if unknown."""
    parts = str(key_expr).split("/")
    if len(parts) >= 3 and parts[0] == PREFIX and _NAME_RE.fullmatch(parts[1]):
        rest = parts[2:]
        if len(rest) == 1 and rest[0] in TOPICS:
            return TopicRef(parts[1], rest[0], TOPICS[rest[0]])
        if len(rest) == 2 and rest[0] == STATS and _NAME_RE.fullmatch(rest[1]):
            return TopicRef(parts[1], f"{STATS}/{rest[1]}", STATS_SPEC)
    raise KeyError(
        f"{key_expr!r} is not an lcnav topic: expected lcnav/<robot>/<name> with name one of "
        f"{', '.join(TOPICS)} or stats/<service>"
    )


def lookup(key_expr: str) -> TopicSpec:
    """The spec of a concrete key expression (``lcnav/r1/pose`` -> the Pose spec).

    Raises KeyError naming the key expression when it is not a registered topic.
    """
    return parse(key_expr).spec
