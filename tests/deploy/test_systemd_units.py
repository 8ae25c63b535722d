"""The systemd units in deploy/systemd stay in step with the commands they run: each
ExecStart, with its specifiers and ${VARS} filled in, parses with that command's own argument
parser, names files that exist in the checkout, and addresses nothing but loopback."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from lcnav.cli import build_parser as lcnav_parser
from services.bus.transport import build_parser as transport_parser

REPO = Path(__file__).resolve().parents[2]
UNITS = sorted((REPO / "deploy" / "systemd").glob("*.service"))
CHECKOUT = "/opt/lcnav"  # where the units expect the checkout


def parse_unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    """Sections -> (key, value) lines, in order (systemd allows repeated keys)."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = line.strip("[]")
            sections.setdefault(current, [])
            continue
        key, sep, value = line.partition("=")
        assert sep and current is not None, f"{path.name}: not key=value: {raw!r}"
        sections[current].append((key.strip(), value.strip()))
    return sections


def exec_argv(path: Path, instance: str = "default") -> list[str]:
    """ExecStart as argv, with %i/%I and the unit's own Environment= values substituted."""
    service = parse_unit(path)["Service"]
    env = dict(item.split("=", 1) for k, v in service if k == "Environment" for item in [v])
    (cmd,) = [v for k, v in service if k == "ExecStart"]
    cmd = cmd.replace("%I", instance).replace("%i", instance)
    cmd = re.sub(r"\$\{(\w+)\}", lambda m: env[m.group(1)], cmd)
    return shlex.split(cmd)


def test_there_are_units():
    assert {p.name for p in UNITS} >= {"lcnav-run@.service", "lcnav-zenoh-router.service"}


@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_exec_start_parses_with_the_commands_own_parser(unit):
    argv = exec_argv(unit)
    assert argv[0].startswith(f"{CHECKOUT}/.venv/bin/")
    if Path(argv[0]).name == "lcnav":
        args = lcnav_parser().parse_args(argv[1:])
        assert args.command == "up" and args.realtime and args.vehicle.startswith("mavlink:")
    else:
        assert argv[1:3] == ["-m", "services.bus.transport"]
        args = transport_parser().parse_args(argv[3:])
        assert args.router
        assert (REPO / args.zenoh_config).is_file()  # relative to WorkingDirectory


@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_units_stop_like_ctrl_c_and_address_only_loopback(unit):
    service = dict(parse_unit(unit)["Service"])
    assert service["WorkingDirectory"] == CHECKOUT
    # lcnav up and the router both end cleanly on SIGINT (the launcher stops its children in
    # order and writes summary.json); SIGTERM would cut that short
    assert service["KillSignal"] == "SIGINT"
    addresses = re.findall(r"\b\d{1,3}(?:\.\d{1,3}){3}\b", unit.read_text())
    assert set(addresses) <= {"127.0.0.1"}
