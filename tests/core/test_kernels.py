"""How lcnav_core's kernels are cached (lcnav_core.kernels): the stamp that decides whether a
cached kernel is still the code on disk."""

from __future__ import annotations

import shutil
from pathlib import Path

import lcnav_core
from lcnav_core import kernels, navigator_kernels, safety_kernels

PACKAGE = Path(lcnav_core.__file__).parent


def test_a_change_to_any_compiled_module_changes_every_kernel_s_stamp(tmp_path: Path) -> None:
    """The navigator's kernel calls the safety layer's filter_robot: numba's own stamp (the
    kernel's file alone) would keep the old filter after safety_kernels.py changed."""
    copy = tmp_path / "pkg"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__", "scenarios"))
    before = kernels.compiled_sources_digest(copy)
    assert before == kernels.SOURCES_DIGEST  # the copy is the package as imported
    helper_file = copy / "safety_kernels.py"
    helper_file.write_text(helper_file.read_text() + "\n# changed\n")
    assert kernels.compiled_sources_digest(copy) != before
    # A module numba never compiles does not force a recompilation.
    helper_file.write_text((PACKAGE / "safety_kernels.py").read_text())
    plain = copy / "errors.py"
    assert b"numba" not in plain.read_bytes()
    plain.write_text(plain.read_text() + "\n# changed\n")
    assert kernels.compiled_sources_digest(copy) == before


def test_every_kernel_is_cached_under_the_package_stamp() -> None:
    for compiled in (navigator_kernels.navigator_kernel, safety_kernels.filter_kernel,
                     safety_kernels.filter_robot):
        locator = compiled._cache._impl.locator  # numba's cache of that dispatcher
        assert locator.get_source_stamp() == kernels.SOURCES_DIGEST
