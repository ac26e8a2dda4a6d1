"""Where a result came from: dlotk version, git revision, library versions, machine."""

from __future__ import annotations

import functools
import os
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


MATRIX_FEATURES = ("amx_bf16", "avx512_bf16", "avx512f", "avx2", "fma")
"""CPU flags that decide how fast dlotk's matmuls run (see ``/proc/cpuinfo``)."""


@functools.cache
def cpu() -> dict[str, Any]:
    """This machine's CPU: model name, logical cores, and which of :data:`MATRIX_FEATURES` it has.

    Every timing depends on these (bf16 is about 8x fp32 with AMX and emulated without), so a
    figure is reported beside them. Off Linux the model is :func:`platform.processor`'s and the
    features are not known (``None``).
    """
    model: str | None = None
    flags: set[str] | None = None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = (part.strip() for part in line.partition(":"))
                if key == "model name" and model is None:
                    model = value
                elif key == "flags" and flags is None:
                    flags = set(value.split())
    except OSError:
        pass
    return {
        "model": model or platform.processor() or "unknown",
        "cores": os.cpu_count(),
        "features": None if flags is None else [f for f in MATRIX_FEATURES if f in flags],
    }


def describe_machine(prov: dict[str, Any]) -> str:
    """One line naming the machine of a :func:`provenance` record, e.g. ``"AMD EPYC, 2 cores (avx2, fma)"``."""
    info = prov.get("cpu")
    if not isinstance(info, dict):
        return (
            f"{prov.get('machine', 'unknown machine')} (CPU not recorded: written before dlotk recorded it)"
        )
    features = info.get("features")
    shown = ", ".join(features) if features else ("no AVX2" if features == [] else "features unknown")
    return f"{info.get('model', 'unknown CPU')}, {info.get('cores', '?')} cores ({shown})"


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
        "cpu": cpu(),
    }
