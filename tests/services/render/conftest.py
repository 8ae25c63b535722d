"""Shared fixtures: one recorded run (default scenario) as messages and as an MCAP log."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.services.render.runlog import run_messages, write_mcap


@pytest.fixture(scope="session")
def recorded_run():  # type: ignore[no-untyped-def]
    """(scenario, result, messages) of the default scenario, seed 0."""
    return run_messages()


@pytest.fixture(scope="session")
def run_mcap(recorded_run, tmp_path_factory: pytest.TempPathFactory) -> Path:  # type: ignore[no-untyped-def]
    return write_mcap(tmp_path_factory.mktemp("log") / "run.mcap", recorded_run[2])
