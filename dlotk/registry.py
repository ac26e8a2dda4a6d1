"""dlotk's gymnasium ids, registered on ``import dlotk`` without importing gymnasium early.

Gymnasium 1.x has no plugin entry points (the ``gymnasium.envs`` entry-point group of gym
0.2x was removed), so an id is known only once some module calls ``gymnasium.register``.
``import dlotk`` does it: at once if gymnasium is already imported, else right after gymnasium
is first imported, so that ``import dlotk`` stays cheap for the CLI (gymnasium and numpy
cost about 0.2 s) and ``import dlotk, gymnasium; gymnasium.make(...)`` works in either order.
``gymnasium.make("dlotk:dlotk/DLOShape-v0")`` works without importing dlotk at all (gymnasium
imports the module before the ``:``). The entry points are strings: the simulator and MuJoCo
load only when an env is made.
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import sys
from collections.abc import Sequence
from importlib.machinery import ModuleSpec
from types import ModuleType
from typing import Any

from dlotk.constants import ENV_ID

NORMALIZED_ENV_ID = "dlotk/DLOShapeNormalized-v0"
""":class:`~dlotk.sim.env.DLOShapeNormalizedEnv`: float32 spaces, actions in [-1, 1] (SB3's convention)."""

ENTRY_POINTS = {
    ENV_ID: "dlotk.sim.env:DLOShapeEnv",
    NORMALIZED_ENV_ID: "dlotk.sim.env:DLOShapeNormalizedEnv",
}
"""Every id dlotk registers and the class it makes."""


def register(gymnasium: Any) -> None:
    """Register dlotk's ids with ``gymnasium`` (the module); ids already there are kept."""
    for env_id, entry_point in ENTRY_POINTS.items():
        if env_id not in gymnasium.registry:
            # The env handles its own time limit (a truncation), so no TimeLimit wrapper.
            gymnasium.register(id=env_id, entry_point=entry_point, disable_env_checker=False)


class _RegisterAfterImport(importlib.abc.MetaPathFinder):
    """Finds nothing itself: when ``gymnasium`` is first imported, registers right after it runs."""

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> ModuleSpec | None:
        if fullname != "gymnasium":
            return None
        # One shot, and out of the way before the real finders run (no recursion).
        remove_hook()
        spec = importlib.util.find_spec(fullname)
        loader = spec.loader if spec is not None else None
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        run_module = loader.exec_module

        def exec_module(module: ModuleType) -> None:
            # An instance attribute on this module's own loader, removed once it has run.
            del loader.exec_module  # type: ignore[union-attr]
            run_module(module)
            register(module)

        loader.exec_module = exec_module  # type: ignore[method-assign]
        return spec


_HOOK = _RegisterAfterImport()


def remove_hook() -> None:
    """Take the after-import hook off ``sys.meta_path`` (idempotent)."""
    if _HOOK in sys.meta_path:
        sys.meta_path.remove(_HOOK)


def register_envs() -> None:
    """Register now if gymnasium is imported, else as soon as it is."""
    gymnasium = sys.modules.get("gymnasium")
    if gymnasium is not None:
        register(gymnasium)
    elif _HOOK not in sys.meta_path:
        sys.meta_path.insert(0, _HOOK)
