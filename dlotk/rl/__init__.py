"""Reinforcement learning: Soft Actor-Critic and the replay buffers of MBPO (paper, Section IV-B).

The names below load on first use (PEP 562), so that the light modules of this package (the
run configuration the command line is built from, the goal generators' names) import without
torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from dlotk.rl.buffers import ReplayBuffer, TransitionBatch, observations_from_transitions, sample_mixed
    from dlotk.rl.sac import SAC, SACConfig, SACPolicyController

_HOMES = {
    "ReplayBuffer": "dlotk.rl.buffers",
    "TransitionBatch": "dlotk.rl.buffers",
    "observations_from_transitions": "dlotk.rl.buffers",
    "sample_mixed": "dlotk.rl.buffers",
    "SAC": "dlotk.rl.sac",
    "SACConfig": "dlotk.rl.sac",
    "SACPolicyController": "dlotk.rl.sac",
}

__all__ = [
    "SAC",
    "ReplayBuffer",
    "SACConfig",
    "SACPolicyController",
    "TransitionBatch",
    "observations_from_transitions",
    "sample_mixed",
]


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        return getattr(importlib.import_module(_HOMES[name]), name)
    raise AttributeError(f"module 'dlotk.rl' has no attribute {name!r}")
