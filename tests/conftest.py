"""Test set-up shared by every test module."""

from __future__ import annotations

import os

# Offscreen rendering through EGL (Mesa on the CI machine); must be set before mujoco loads.
os.environ.setdefault("MUJOCO_GL", "egl")

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Any]:
    """A loopback rerun server saving to ``tmp_path / "received.rrd"`` (:class:`helpers.LoopbackServer`)."""
    from helpers import LoopbackServer  # the CLI and rerun: only for the tests that stream

    srv = LoopbackServer(tmp_path / "received.rrd")
    try:
        yield srv
    finally:
        if srv.proc.poll() is None:
            srv.proc.kill()
            srv.proc.wait()
