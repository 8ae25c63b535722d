"""lcnav_core depends on the standard library, numpy, numba and pyyaml only: importing every core
module in a fresh interpreter loads none of the service-side packages."""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys

import lcnav_core

FORBIDDEN = ("zenoh", "pymavlink", "cv2", "mcap", "av", "matplotlib", "services", "lcnav")


def core_modules() -> list[str]:
    return sorted(f"lcnav_core.{m.name}" for m in pkgutil.iter_modules(lcnav_core.__path__))


def test_core_modules_are_found() -> None:
    mods = core_modules()
    for expected in ("geometry", "limit_cycle", "navigator", "world", "perception",
                     "estimation", "scenario", "metrics", "sim", "config"):
        assert f"lcnav_core.{expected}" in mods


def test_importing_the_core_loads_no_service_package() -> None:
    code = (
        "import importlib, json, sys\n"
        f"for m in {core_modules()!r}: importlib.import_module(m)\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=300)  # a first compile of the kernels
    loaded = set(json.loads(out.stdout))
    assert set(core_modules()) <= loaded  # the imports did happen
    bad = sorted(m for m in loaded if m.split(".")[0] in FORBIDDEN)
    assert bad == []
