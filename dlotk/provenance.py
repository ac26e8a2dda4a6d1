"""Where a result came from: dlotk version, git revision, library versions, machine."""

from __future__ import annotations

import functools
import platform
import subprocess
from pathlib import Path
from typing import Any

from dlotk import __version__


@functools.cache
def git_revision() -> str:
    """Commit of the dlotk checkout (``-dirty`` when it has changes), or ``"unknown"``."""
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("-dirty" if dirty else "")


@functools.cache
def provenance() -> dict[str, Any]:
    """Versions and machine, for the configuration logged with every episode."""
    import mujoco

    return {
        "dlotk_version": __version__,
        "git_revision": git_revision(),
        "mujoco_version": mujoco.__version__,
        "python": platform.python_version(),
        "machine": f"{platform.system()} {platform.machine()}",
    }
