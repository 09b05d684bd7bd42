"""Fixtures of the Python client's tests (helpers in client_helpers.py: a real sentineld per
test with a unique service prefix and temp folders)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from client_helpers import Daemon  # noqa: E402


@pytest.fixture
def daemon(tmp_path):
    d = Daemon(tmp_path, "daemon")
    yield d
    d.stop()


@pytest.fixture
def make_daemon(tmp_path):
    """Starts daemons with options (calibrations); stops them all at the end."""
    started = []

    def make(name: str, calibrations: Optional[dict] = None) -> Daemon:
        d = Daemon(tmp_path / f"d{len(started)}", name, calibrations)
        started.append(d)
        return d

    yield make
    for d in started:
        d.stop()


