"""The MuJoCo DLO simulator: model builder, gymnasium env, vector env, shapes and exploration."""

from __future__ import annotations

import gymnasium

from dlotk.constants import ENV_ID

if ENV_ID not in gymnasium.registry:
    # The env handles its own time limit (truncation), so no TimeLimit wrapper is added.
    gymnasium.register(id=ENV_ID, entry_point="dlotk.sim.env:DLOShapeEnv", disable_env_checker=False)
