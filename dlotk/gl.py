"""Which OpenGL backend MuJoCo renders with, chosen before MuJoCo is imported.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is first imported, and on Linux falls back
to GLFW, which needs a display: on a server or in CI the twin's camera then fails with GLFW
warnings. :func:`choose_backend` (run by ``import dlotk``) picks an offscreen backend when
there is no display and the user chose none; :func:`open_renderer` names the backend in use
when a renderer cannot be opened, and says how to change it.

This module imports nothing heavy at import time (``import dlotk`` runs it).
"""

from __future__ import annotations

import os
import sys
from typing import Any

from dlotk.errors import DlotkError

OFFSCREEN_LIBRARIES = {
    "egl": ("libEGL.so.1",),
    "osmesa": ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so"),
}
"""The shared libraries each offscreen backend loads, in dlotk's order of preference."""

INSTALL = {"egl": "apt-get install libegl1 libgl1-mesa-dri", "osmesa": "apt-get install libosmesa6"}
"""How to get each offscreen backend on Debian/Ubuntu."""

chosen: str | None = None
"""The backend :func:`choose_backend` set ``MUJOCO_GL`` to, or ``None`` if it left it alone."""


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _loadable(backend: str) -> bool:
    import ctypes  # here, not at the top: only a display-less Linux process with no MUJOCO_GL needs it

    for name in OFFSCREEN_LIBRARIES[backend]:
        try:
            ctypes.CDLL(name)
        except OSError:
            continue
        return True
    return False


def choose_backend() -> str | None:
    """Set ``MUJOCO_GL`` to an offscreen backend if there is no display and it is unset.

    Only on Linux, and only before ``mujoco`` is imported (later it would have no effect):
    ``egl`` if libEGL loads, else ``osmesa`` if libOSMesa loads. A ``PYOPENGL_PLATFORM`` set
    to one of them is respected, since MuJoCo's EGL backend refuses any other.

    Returns:
        The backend chosen (also kept in :data:`chosen`), or ``None`` if ``MUJOCO_GL`` was
        left as it was.
    """
    global chosen
    if os.environ.get("MUJOCO_GL") or not sys.platform.startswith("linux") or "mujoco" in sys.modules:
        return None
    if _has_display():
        return None
    platform = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    for backend in OFFSCREEN_LIBRARIES:
        if platform and platform != backend:
            continue
        if _loadable(backend):
            os.environ["MUJOCO_GL"] = chosen = backend
            return backend
    return None


def describe_backend() -> str:
    """The backend in use and where it came from, for messages (``MUJOCO_GL=egl, chosen by dlotk ...``)."""
    value = os.environ.get("MUJOCO_GL", "").strip().lower()
    if value and value == chosen:
        return f"MUJOCO_GL={value}, which dlotk chose as there is no display"
    if value:
        return f"MUJOCO_GL={value}, as set in the environment"
    if _has_display():
        return "MUJOCO_GL unset, so GLFW on the display"
    return "MUJOCO_GL unset and no display, and neither libEGL nor libOSMesa loads"


def remedy() -> str:
    """How to get a working backend, given the one in use."""
    value = os.environ.get("MUJOCO_GL", "").strip().lower()
    if value in INSTALL:
        other = "osmesa" if value == "egl" else "egl"
        return f"install it ({INSTALL[value]}) or set MUJOCO_GL={other} ({INSTALL[other]})"
    return f"set MUJOCO_GL=egl ({INSTALL['egl']}) or MUJOCO_GL=osmesa ({INSTALL['osmesa']})"


def open_renderer(
    model: Any, height: int, width: int, where: str, error: type[DlotkError] = DlotkError
) -> Any:
    """A ``mujoco.Renderer``, or one line naming the backend that failed and how to change it.

    Args:
        model: The ``mujoco.MjModel`` to draw.
        height: Image height (px).
        width: Image width (px).
        where: What renders, for the message (``"sim camera"``).
        error: The :class:`DlotkError` subclass to raise (the twin's camera raises a
            ``HardwareError``, like every device).

    Raises:
        DlotkError: The renderer cannot be opened with the backend in use.
    """
    import mujoco

    try:
        return mujoco.Renderer(model, height, width)
    except Exception as exc:  # the GL backends raise assorted types
        detail = " ".join(str(exc).split())
        raise error(
            f"{where}: cannot open an offscreen renderer with {describe_backend()} ({detail}); {remedy()}"
        ) from exc
