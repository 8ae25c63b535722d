"""The authenticated bus of one `lcnav up` run: per-run credentials and access control.

By default `lcnav up` does not run the open peer-to-peer mesh of ``services/bus/transport.py``
(which any local process that reads the port from ``ps`` can join). It starts a Zenoh
**router** on ``tcp/127.0.0.1:<port>`` (a child process, ``python -m services.bus.transport
--router`` on ``DIR/bus/router.json5``, that dies with the launcher), and every process of the
stack, the launcher included, is a **client** of it:

* **Credentials per run and per service.** Each process of the stack (``navigator``,
  ``navigator@r2``, ``world``, ...) gets a user name and a random 256-bit password, in its own
  client config ``DIR/bus/<name>.json5`` (mode 0600, in a 0700 directory), passed to it with
  ``--zenoh-config``. Zenoh's user/password authentication (``transport/auth/usrpwd``, a
  challenge answered with an HMAC of the password, which never crosses the socket) admits a
  client only with a pair from the router's dictionary; the dictionary file is deleted once
  the router has read it. A client without credentials, or with a wrong password, gets no
  session ("Unable to connect").
* **Access control at the router**, derived from the stack file's ``publishes`` lists: a
  process may put only the topics its service publishes (on its own robot for per-robot
  services), its own ``stats/<service>`` and its own liveliness token; everything may
  subscribe. So ``cmd_vel`` is accepted only from the navigator, ``result`` only from the
  world, and in MAVLink mode the pose and ``vehicle_status`` only from the bridge. A put that
  no rule allows is dropped at the router (``default_permission: deny``).
* Clients have no listening socket and connect to nothing but the router, so every message
  passes the router's checks: there is no direct link to bypass them. The router binds the
  port before any service starts and holds it for the whole run (it exits if the port is
  taken, and `lcnav up` with it), so no other process can stand in for it.
* ``DIR/bus/observer.json5`` is a read-only identity for your own tools (subscribe, no
  publishing): ``python -m services.bus.transport --zenoh-config DIR/bus/observer.json5``.

What it guarantees: a process without the run's credential files cannot receive anything
from the stack nor inject anything into it; and a process with one identity's file can
publish only what that service publishes. Not covered: processes of the same Unix user can
read the run directory (mode 0600 keeps other users out, not the owner) and could also ptrace
the services; loopback traffic is not encrypted (reading it needs root). For several hosts use
the mutual-TLS deployment of ``deploy/zenoh/secure/``.

The cost is one hop through the router for every message. The router is not the launcher's
own session: there it forwarded a message only once the launcher's Python subscribers (pose,
nav_state, each needing the GIL) had it, and the lockstep rate fell from 149 to 83 ticks/s
(medians against the open mesh on a loaded 2-core machine); as a process of its own, 119
against 125, within the noise (README "Security and several hosts").
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import secrets
import signal
import subprocess
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from services.bus import topics
from services.bus import transport as tr

__all__ = ["LAUNCHER", "OBSERVER", "Identity", "RunBus", "access_control"]

OBSERVER = "observer"
"""The read-only identity written for the user's own tools."""
LAUNCHER = "launcher"
"""The launcher's own identity: it subscribes and holds its liveliness token, puts nothing."""


@dataclass(frozen=True)
class Identity:
    """One process of the stack as the router sees it.

    name: the user name (the stack's process key: ``navigator``, ``navigator@r2``).
    service: the node's service name (its ``stats/<service>`` and liveliness token).
    robot: the robot whose topics it may put (``*``: every robot, e.g. the world).
    publishes: registry topic names it may put (``stats/<service>`` is always allowed).
    """

    name: str
    service: str
    robot: str
    publishes: tuple[str, ...]

    def __post_init__(self) -> None:
        if ":" in self.name or not self.name:
            raise ValueError(f"bus identity {self.name!r}: a user name cannot contain ':'")
        for t in self.publishes:
            if t not in topics.TOPICS:
                raise ValueError(f"bus identity {self.name!r}: {t!r} is not a registry topic")

    @property
    def put_keys(self) -> list[str]:
        base = f"{topics.PREFIX}/{self.robot}"
        return [f"{base}/{t}" for t in self.publishes] + [f"{base}/{topics.STATS}/{self.service}"]

    @property
    def token_key(self) -> str:
        return f"{topics.PREFIX}/{self.robot}/alive/{self.service}"


def access_control(identities: Sequence[Identity]) -> dict[str, Any]:
    """The router's ``access_control`` block: everyone may subscribe and receive; each
    identity may put only its ``put_keys`` and declare only its own liveliness token."""
    everyone = [i.name for i in identities]
    rules: list[dict[str, Any]] = [
        {"id": "subscribe", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber",
                      "liveliness_query"],
         "key_exprs": [topics.ALL_PATTERN]},
        # egress: what the router hands on to its clients
        {"id": "receive", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "declare_subscriber", "liveliness_token",
                      "declare_liveliness_subscriber", "liveliness_query", "reply"],
         "key_exprs": [topics.ALL_PATTERN]},
    ]
    policies: list[dict[str, Any]] = [
        {"id": "everyone", "rules": ["subscribe", "receive"], "subjects": everyone}]
    for i in identities:
        rules.append({"id": f"put {i.name}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put"], "key_exprs": i.put_keys})
        rules.append({"id": f"token {i.name}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"], "key_exprs": [i.token_key]})
        policies.append({"id": f"publish {i.name}", "rules": [f"put {i.name}",
                                                              f"token {i.name}"],
                         "subjects": [i.name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": i.name, "usernames": [i.name]} for i in identities],
        "policies": policies,
    }


def _private_write(path: Path, text: str) -> None:
    """Write ``path`` readable and writable by the owner only (0600: created so, never wider
    for a moment), atomically (a reader sees the whole file or none)."""
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        os.fchmod(fh.fileno(), 0o600)  # an existing file keeps its mode through O_CREAT
        fh.write(text)
    os.replace(tmp, path)


def client_config(endpoint: str, user: str, password: str,
                  publishes: Sequence[str] = ()) -> dict[str, Any]:
    """A service's Zenoh config: a client of the run's router, with its credentials, and the
    topics it may put (so that ``transport.Node.publisher`` refuses another at once)."""
    return {
        "metadata": {tr.PUBLISHES_KEY: list(publishes)},
        "mode": "client",
        # no router, no run: fail at start naming the endpoint rather than run disconnected
        "connect": {"endpoints": [endpoint], "exit_on_failure": True, "timeout_ms": 10000},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "timestamping": {"enabled": True},
        "transport": {
            "auth": {"usrpwd": {"user": user, "password": password}},
            "link": {"rx": {"max_message_size": topics.WIRE_MAX_BYTES}},
        },
    }


@dataclass
class RunBus:
    """The credentials and configs of one run (``make`` writes them into ``DIR/bus``)."""

    directory: Path
    endpoint: str
    identities: tuple[Identity, ...]
    router_config: zenoh.Config
    dictionary: Path

    @classmethod
    def make(cls, out_dir: Path, endpoint: str, identities: Iterable[Identity]) -> RunBus:
        """Fresh credentials for ``identities`` (plus the read-only observer): one client
        config per identity in ``out_dir/bus`` (0600), and the router's config."""
        ids = [*identities, Identity(LAUNCHER, LAUNCHER, "*", ()),
               Identity(OBSERVER, OBSERVER, "*", ())]
        names = [i.name for i in ids]
        if len(set(names)) != len(names):
            raise ValueError(f"bus identities must be unique: {names}")
        d = out_dir / "bus"
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        d.chmod(0o700)
        for stale in d.glob("*.json5"):  # a previous run's, now worthless: do not mislead
            stale.unlink()
        passwords = {n: secrets.token_urlsafe(32) for n in names}
        for i in ids:
            cfg_text = json.dumps(client_config(endpoint, i.name, passwords[i.name],
                                                i.publishes), indent=2)
            _private_write(d / f"{i.name}.json5", cfg_text + "\n")
        dictionary = d / "credentials.txt"
        _private_write(dictionary, "".join(f"{n}:{pw}\n" for n, pw in passwords.items()))
        router = {
            "mode": "router",
            # the port must be ours: a process holding it first makes the run fail, not join
            "listen": {"endpoints": [endpoint], "exit_on_failure": True},
            "connect": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "timestamping": {"enabled": True},
            "transport": {
                "auth": {"usrpwd": {"user": "router", "password": secrets.token_urlsafe(32),
                                    "dictionary_file": str(dictionary)}},
                "link": {"rx": {"max_message_size": topics.WIRE_MAX_BYTES}},
            },
            "access_control": access_control(ids),
        }
        _private_write(d / "router.json5", json.dumps(router, indent=2) + "\n")
        cfg = tr.make_config(d / "router.json5")
        return cls(d, endpoint, tuple(ids), cfg, dictionary)

    def config_file(self, name: str) -> Path:
        """The client config of identity ``name``."""
        return self.directory / f"{name}.json5"

    def argv(self, name: str) -> list[str]:
        """The flags that put the service ``name`` on this bus."""
        return ["--zenoh-config", str(self.config_file(name))]

    def forget_dictionary(self) -> None:
        """Delete the password dictionary once the router has read it (at session open)."""
        self.dictionary.unlink(missing_ok=True)

    def start_router(self, log: Path) -> subprocess.Popen[bytes]:
        """The router as a child process (``python -m services.bus.transport --router`` on
        ``DIR/bus/router.json5``), output into ``log``. A process of its own, not the
        launcher's session: the router forwards every message of the stack, and in the
        launcher it would wait for the launcher's Python (its subscribers' callbacks hold the
        GIL) before forwarding. It dies with the launcher (parent-death signal)."""
        with open(log, "ab") as fh:
            return subprocess.Popen(
                [sys.executable, "-m", "services.bus.transport", "--router", "--zenoh-config",
                 str(self.directory / "router.json5")],
                stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                start_new_session=True, preexec_fn=_die_with_parent)


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the parent dies (Linux prctl PR_SET_PDEATHSIG),
    so a killed launcher does not leave its router holding the bus."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)
