"""The secure Zenoh deployment (deploy/zenoh/secure/) with a real router and real clients.

The router is ``python -m services.bus.transport --router`` with the shipped router.json5; the
clients use the shipped per-service JSON5 files. Only the certificate directory is moved to a
temporary one (make-certs.sh writes fresh certificates there) and the port is an OS-chosen
free one on 127.0.0.1. Oracles:

- access control: every (certificate, topic) pair the rule set allows is delivered to a
  subscriber (the path works, continuously, during the whole observation window), and every
  pair it forbids is delivered zero times over that window although its publisher, connected
  to the router, put at least a second's worth of messages;
- the real world and navigator services, each with its shipped client config, drive the
  robot through the router (liveliness, poses, commands all pass the rules);
- a client that presents no certificate, a certificate from another CA, or plain TCP does not
  get a session at all, while an authorised client connects to the same router.
"""

from __future__ import annotations

import collections
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from services.bus import messages as m
from services.bus import topics
from services.bus import transport as tr
from tests.faults.worker import marker_of

REPO = Path(__file__).resolve().parents[2]
SECURE = REPO / "deploy" / "zenoh" / "secure"
CERTS_IN_CONFIGS = "deploy/zenoh/secure/certs/"
ROBOT = "r1"

#: Who runs (marker -> certificate CN, topics it puts). The marker rides in every message.
PUBLISHERS = {
    1: ("navigator", ("cmd_vel", "vehicle_status", "pose")),
    2: ("intruder", ("cmd_vel", "vehicle_status", "pose")),
    3: ("mavlink", ("cmd_vel", "vehicle_status", "pose")),
    4: ("world", ("cmd_vel", "pose")),
}
#: What router.json5 allows among those: (CN, topic).
ALLOWED = {("navigator", "cmd_vel"), ("mavlink", "vehicle_status"), ("mavlink", "pose"),
           ("world", "pose")}
WINDOW_S = 1.5

pytestmark = [
    pytest.mark.stack,
    pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed"),
]


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Secure:
    """Certificates and configs in a temporary directory, and the router's endpoint."""

    def __init__(self, root: Path, endpoint: str) -> None:
        self.root = root
        self.endpoint = endpoint

    def config_file(self, name: str) -> Path:
        return self.root / "cfg" / f"{name}.json5"

    def client_config(self, name: str, **overrides: object) -> zenoh.Config:
        return tr.make_config(self.config_file(name), connect=[self.endpoint],
                              overrides=overrides)


def _install(root: Path, certs: Path) -> None:
    """The shipped JSON5 files with the certificate directory moved to ``certs``, plus an
    ``intruder.json5`` client (the navigator's file with the intruder's certificate)."""
    (root / "cfg").mkdir()
    for src in SECURE.glob("*.json5"):
        text = src.read_text()
        assert CERTS_IN_CONFIGS in text, f"{src.name} no longer points to {CERTS_IN_CONFIGS}"
        (root / "cfg" / src.name).write_text(text.replace(CERTS_IN_CONFIGS, f"{certs}/"))
    nav = (root / "cfg" / "navigator.json5").read_text()
    (root / "cfg" / "intruder.json5").write_text(nav.replace("navigator.", "intruder."))


def _make_certs(out: Path, *names: str) -> None:
    subprocess.run([str(SECURE / "make-certs.sh"), str(out), *names], check=True,
                   capture_output=True, timeout=30)


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Secure]:
    root = tmp_path_factory.mktemp("secure")
    _make_certs(root / "certs", "navigator", "intruder", "mavlink", "world", "logger")
    _make_certs(root / "rogue", "navigator")  # an independent CA, same CN
    _install(root, root / "certs")
    endpoint = f"tls/127.0.0.1:{_free_port()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "services.bus.transport", "--router", "--zenoh-config",
         str(root / "cfg" / "router.json5"), "--listen", endpoint],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        yield Secure(root, endpoint)
    finally:
        router.terminate()
        try:
            _, err = router.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            router.kill()
            _, err = router.communicate()
        assert router.returncode in (0, -15), err.decode(errors="replace")[-2000:]


def _spawn_pub(s: Secure, marker: int) -> subprocess.Popen[str]:
    cn, names = PUBLISHERS[marker]
    return subprocess.Popen(
        [sys.executable, "-m", "tests.faults.worker", "pub", "--robot", ROBOT,
         "--zenoh-config", str(s.config_file(cn)), "--connect", s.endpoint,
         "--topics", ",".join(names), "--marker", str(marker)],
        cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)


def _read_json_line(proc: subprocess.Popen[str], timeout_s: float) -> dict[str, object]:
    """The next JSON line of ``proc``'s stdout, or fail after ``timeout_s``."""
    stdout = proc.stdout
    assert stdout is not None
    out: list[str] = []
    reader = threading.Thread(target=lambda: out.append(stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    if not out or not out[0]:
        proc.kill()
        _, err = proc.communicate()
        raise AssertionError(f"worker gave no line within {timeout_s} s: {err[-2000:]}")
    line: dict[str, object] = json.loads(out[0])
    return line


class Tally:
    """Counts samples per (marker, topic name), from Zenoh's thread; waits on conditions."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.counts: collections.Counter[tuple[int, str]] = collections.Counter()

    def __call__(self, sample: zenoh.Sample) -> None:
        ref = topics.parse(str(sample.key_expr))
        msg = m.decode_any(sample.payload.to_bytes())
        with self.cond:
            self.counts[(marker_of(msg), ref.name)] += 1
            self.cond.notify_all()

    def snapshot(self) -> collections.Counter[tuple[int, str]]:
        with self.cond:
            return collections.Counter(self.counts)

    def wait_for(self, keys: set[tuple[int, str]], n: int, timeout_s: float) -> None:
        with self.cond:
            ok = self.cond.wait_for(lambda: all(self.counts[k] >= n for k in keys), timeout_s)
            assert ok, f"after {timeout_s} s: {dict(self.counts)}, wanted >= {n} of {keys}"


def test_only_the_authorised_certificates_publish_what_the_rules_allow(secure: Secure) -> None:
    tally = Tally()
    # The subscriber is the logger's identity (read only), over TLS like everyone else.
    with tr.open_session(secure.client_config("logger")) as session:
        sub = session.declare_subscriber(topics.robot_pattern(ROBOT), tally)
        procs = {marker: _spawn_pub(secure, marker) for marker in PUBLISHERS}
        try:
            for marker, proc in procs.items():
                hello = _read_json_line(proc, 30.0)
                assert hello["connected"], f"{PUBLISHERS[marker][0]} has no router: {hello}"
            allowed = {(mk, t) for mk, (cn, names) in PUBLISHERS.items() for t in names
                       if (cn, t) in ALLOWED}
            denied = {(mk, t) for mk, (cn, names) in PUBLISHERS.items() for t in names
                      if (cn, t) not in ALLOWED}
            assert len(allowed) == 4 and len(denied) == 7
            # The path works for every allowed pair before non-delivery means anything.
            tally.wait_for(allowed, 5, timeout_s=20.0)
            before = tally.snapshot()
            time.sleep(WINDOW_S)  # a bounded observation window, not a synchronisation
            after = tally.snapshot()
        finally:
            reports = {}
            for marker, proc in procs.items():
                out, err = proc.communicate(input="", timeout=20)
                assert proc.returncode == 0, err[-2000:]
                reports[marker] = json.loads(out.strip().splitlines()[-1])
        sub.undeclare()

    for key in allowed:  # still flowing during the window: >= half the 20 Hz rate
        assert after[key] - before[key] >= WINDOW_S * 20 / 2, (key, before[key], after[key])
    for key in denied:
        assert after[key] == 0, f"{PUBLISHERS[key[0]][0]} published {key[1]}: {after[key]}"
        # ... although it did put them: at least as many as the window lasted.
        assert reports[key[0]]["put"][key[1]] >= WINDOW_S * 20, reports[key[0]]
    # Authorised identities may subscribe; the intruder (valid certificate, CN not in the
    # rule set) receives nothing of what the others publish.
    assert reports[1]["received"] > 0 and reports[3]["received"] > 0
    assert reports[2]["received"] == 0, reports[2]


def test_the_real_stack_drives_through_the_secure_router(secure: Secure) -> None:
    """World and navigator services, real time, each with its shipped client config: the
    access control leaves the liveliness wait, the poses and the commands working."""
    poses: list[m.Pose] = []
    cmds: list[m.CmdVel] = []
    cond = threading.Condition()

    def on_sample(sample: zenoh.Sample) -> None:
        msg = m.decode_any(sample.payload.to_bytes())
        with cond:
            if isinstance(msg, m.Pose):
                poses.append(msg)
            elif isinstance(msg, m.CmdVel):
                cmds.append(msg)
            cond.notify_all()

    def moved_m() -> float:
        return math.hypot(poses[-1].x_m - poses[0].x_m, poses[-1].y_m - poses[0].y_m)

    common = ["--mode", "realtime", "--scenario", "default", "--robot", ROBOT,
              "--connect", secure.endpoint]
    with tr.open_session(secure.client_config("logger")) as session:
        sub = session.declare_subscriber(topics.robot_pattern(ROBOT), on_sample)
        procs = [subprocess.Popen(
            [sys.executable, "-m", f"services.{name}", *common, "--zenoh-config",
             str(secure.config_file(name)), *extra],
            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            for name, extra in (("navigator", []), ("world", ["--wait-for", "navigator"]))]
        try:
            with cond:
                ok = cond.wait_for(lambda: len(poses) > 1 and moved_m() >= 1.0, timeout=40.0)
                assert ok, f"{len(poses)} poses, {len(cmds)} commands"
                assert len(cmds) >= 10 and any(c.v_m_s > 0 for c in cmds)
        finally:
            for proc in procs:
                proc.terminate()
            errs = [proc.communicate(timeout=15)[1] for proc in procs]
        sub.undeclare()
    assert [proc.returncode for proc in procs] == [0, 0], [e[-2000:] for e in errs]


@pytest.mark.parametrize("case", ["no certificate", "certificate from another CA",
                                  "plain tcp"])
def test_unauthenticated_clients_cannot_connect(secure: Secure, case: str) -> None:
    # An authorised client connects to the very same router: the refusal below is not an
    # absent router.
    with tr.open_session(secure.client_config("navigator")) as ok:
        assert ok.info.routers_zid()
    fail_fast = {"connect/timeout_ms": 3000}
    if case == "no certificate":
        cfg = secure.client_config(
            "navigator", **fail_fast, **{"transport/link/tls/connect_certificate": None,
                                         "transport/link/tls/connect_private_key": None})
    elif case == "certificate from another CA":
        rogue = secure.root / "rogue"
        cfg = secure.client_config(
            "navigator", **fail_fast,
            **{"transport/link/tls/connect_certificate": str(rogue / "navigator.pem"),
               "transport/link/tls/connect_private_key": str(rogue / "navigator.key")})
    else:
        port = secure.endpoint.rsplit(":", 1)[1]
        cfg = tr.make_config(REPO / "deploy" / "zenoh" / "client-via-router.json5",
                             connect=[f"tcp/127.0.0.1:{port}"], overrides=fail_fast)
    t0 = time.monotonic()
    with pytest.raises(tr.TransportError, match="Unable to connect"), tr.open_session(cfg):
        pass
    assert time.monotonic() - t0 < 10.0


def test_shipped_client_configs_name_their_own_certificate() -> None:
    files = sorted(p.stem for p in SECURE.glob("*.json5") if p.stem != "router")
    assert files == ["estimator", "logger", "mavlink", "navigator", "renderer", "world"]
    for name in files:
        cfg = zenoh.Config.from_file(str(SECURE / f"{name}.json5"))
        tls = json.loads(cfg.get_json("transport/link/tls"))
        assert tls["connect_certificate"] == f"{CERTS_IN_CONFIGS}{name}.pem"
        assert tls["connect_private_key"] == f"{CERTS_IN_CONFIGS}{name}.key"
        assert tls["enable_mtls"] is True
        assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    router = zenoh.Config.from_file(str(SECURE / "router.json5"))
    acl = json.loads(router.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert json.loads(router.get_json("listen/endpoints")) == ["tls/127.0.0.1:7448"]
    assert os.access(SECURE / "make-certs.sh", os.X_OK)
