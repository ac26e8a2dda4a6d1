"""Test set-up shared by every test module."""

from __future__ import annotations

import os

# Offscreen rendering through EGL (Mesa on the CI machine); must be set before mujoco loads.
os.environ.setdefault("MUJOCO_GL", "egl")
