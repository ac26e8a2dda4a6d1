"""``--backend ray`` through a real local Ray cluster, kept on the loopback.

Ray 2.61's GCS and raylet listen on every interface of the host, whatever node IP they are
given (checked with ``ss -ltnp``), and the project's rule is that tests listen on the
loopback only. So the Ray tests (``tests/ray_cases.py``) run in a network namespace of their
own (``unshare -n``, as root or with unprivileged user namespaces) whose only interface is
``lo``: there Ray binds 127.0.0.1, and nothing outside the machine can reach it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent


def test_ray_backend_in_a_loopback_only_network_namespace() -> None:
    unshare = shutil.which("unshare")
    assert unshare is not None, "the Ray tests need util-linux's unshare (a loopback-only network namespace)"
    flags = ["-n"] if os.geteuid() == 0 else ["-r", "-n"]
    script = f"ip link set lo up 2>/dev/null || true; exec {sys.executable} -m pytest -q -p no:cacheprovider ray_cases.py"
    proc = subprocess.run(
        [unshare, *flags, "sh", "-c", script],
        cwd=HERE,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
    )
    assert proc.returncode == 0, proc.stdout[-6000:] + proc.stderr[-3000:]
    assert " passed" in proc.stdout and "skipped" not in proc.stdout, proc.stdout[-2000:]
