"""Reinforcement learning: Soft Actor-Critic and the replay buffers of MBPO (paper, Section IV-B)."""

from __future__ import annotations

from dlotk.rl.buffers import ReplayBuffer, TransitionBatch, observations_from_transitions, sample_mixed
from dlotk.rl.sac import SAC, SACConfig, SACPolicyController

__all__ = [
    "SAC",
    "ReplayBuffer",
    "SACConfig",
    "SACPolicyController",
    "TransitionBatch",
    "observations_from_transitions",
    "sample_mixed",
]
