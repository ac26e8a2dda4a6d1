"""The MuJoCo DLO simulator: model builder, gymnasium env, vector env, shapes and exploration.

Its gymnasium ids are registered by ``import dlotk`` (see :mod:`dlotk.registry`).
"""

from __future__ import annotations
