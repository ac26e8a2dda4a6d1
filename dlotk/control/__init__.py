"""Shape controllers behind one interface (paper, Section IV-A and V-C).

Every controller has ``reset(goal)`` and ``act(observation) -> (dr, info)``, where the
observation is the env's flat ``[X (26), r (6), X^d (26)]`` and ``info["stage"]`` names the
part that acted; the simulator's evaluation and the rig's control loop drive them alike.

* :class:`OnlineJacobian`: the deformation Jacobian estimated online from recent motions.
* :class:`VisualServo`: ``dr = lambda J^+ (X^d - X)``, the small-deformation stage.
* :class:`TwoStage`: the RL policy for large deformations, the servo below ``eps``.
* :class:`GradientMPC`: model-predictive control through one ensemble member (a baseline).
* :class:`~dlotk.rl.sac.SACPolicyController`: the RL policy alone.

The names load on first use (PEP 562): the interface (:mod:`dlotk.control.base`) imports
without torch, which only the MPC needs.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from dlotk.control.base import Controller, split_observation
    from dlotk.control.jacobian import JacobianConfig, OnlineJacobian
    from dlotk.control.mpc import GradientMPC, MPCConfig
    from dlotk.control.servo import ServoConfig, VisualServo
    from dlotk.control.two_stage import TwoStage, TwoStageConfig

_HOMES = {
    "Controller": "dlotk.control.base",
    "split_observation": "dlotk.control.base",
    "JacobianConfig": "dlotk.control.jacobian",
    "OnlineJacobian": "dlotk.control.jacobian",
    "GradientMPC": "dlotk.control.mpc",
    "MPCConfig": "dlotk.control.mpc",
    "ServoConfig": "dlotk.control.servo",
    "VisualServo": "dlotk.control.servo",
    "TwoStage": "dlotk.control.two_stage",
    "TwoStageConfig": "dlotk.control.two_stage",
}

__all__ = [
    "Controller",
    "GradientMPC",
    "JacobianConfig",
    "MPCConfig",
    "OnlineJacobian",
    "ServoConfig",
    "TwoStage",
    "TwoStageConfig",
    "VisualServo",
    "split_observation",
]


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        return getattr(importlib.import_module(_HOMES[name]), name)
    raise AttributeError(f"module 'dlotk.control' has no attribute {name!r}")
