"""Shared test fixtures: repository paths and a CPU hog per core."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PLANTS = ROOT / "plants"

# A pure-Python busy loop: one per core keeps every core fully busy for as long as it runs.
_BUSY_LOOP = "while True:\n    pass\n"


@pytest.fixture
def root() -> Path:
    """The repository's root folder."""
    return ROOT


@pytest.fixture
def plants() -> Path:
    """The folder of the plant files (``plants/*.toml``)."""
    return PLANTS


@pytest.fixture
def cpu_hogs() -> Iterator[list[subprocess.Popen]]:
    """One busy-loop process per core (``os.cpu_count()``), killed at teardown whatever the test did."""
    hogs: list[subprocess.Popen] = []
    try:
        for _ in range(os.cpu_count() or 1):
            hogs.append(subprocess.Popen([sys.executable, "-c", _BUSY_LOOP], stdin=subprocess.DEVNULL))
        yield hogs
    finally:
        for hog in hogs:
            hog.kill()
        for hog in hogs:
            hog.wait(timeout=10)


@pytest.fixture(scope="session")
def live_session(tmp_path_factory) -> tuple[dict, Path]:
    """One live tuning session on montech-belt over the virtual bus per test run: its report and its
    CAN log (``session.log``, candump -L), for the replay tests."""
    from sessions import tune

    tmp = tmp_path_factory.mktemp("live-session")
    report, _ = tune(PLANTS / "montech-belt.toml", tmp)
    return report, tmp / "report" / "session.log"
