"""dlotk: shape control of deformable linear objects by two robot arms."""

from __future__ import annotations

from dlotk import gl as _gl
from dlotk import registry as _registry

__version__ = "0.1.0"

# Before anything imports mujoco, which reads MUJOCO_GL once: without a display, an offscreen
# backend instead of GLFW (which fails there), unless the user chose one.
_gl.choose_backend()

# gymnasium.make("dlotk/DLOShape-v0") after `import dlotk`, without importing gymnasium here.
_registry.register_envs()
