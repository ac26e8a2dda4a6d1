"""In-memory form of one logged episode, shared by the writer, the reader and the viewers.

An episode of ``T`` control steps has ``T + 1`` observations: index 0 is the state after
``reset`` (no action, no reward), index ``k >= 1`` is the state reached by action ``k - 1``.
Per-step arrays (``dr``, ``reward``, ``terms``, flags, ``stage``) have length ``T`` and entry
``k - 1`` belongs to the transition into observation ``k``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

SCHEMA_VERSION = 1
"""Version of the dlotk protobuf training record; bump on any incompatible change."""

REWARD_TERMS = ("error", "milestone", "success", "unsafe")
"""Names of the reward terms, in the order they are logged (a term's field number is its place).

``unsafe`` (the cost of an unsafe end, :class:`dlotk.sim.config.RewardConfig`) came later: files
written before it hold the first three and read unchanged, and an episode re-written from one
(``dlotk dataset import``) keeps its own terms (``EpisodeWriter(reward_terms=...)``)."""


@dataclass
class EpisodeData:
    """One episode as numpy arrays (metres, radians, seconds).

    Attributes:
        episode_id: Unique id inside its dataset, e.g. ``"ep-000012"``.
        t: Episode clock of each observation, shape ``(T + 1,)``.
        X: Keypoints, ``(T + 1, 13, 2)``.
        r: Gripper poses ``[[x, y, yaw], [x, y, yaw]]``, ``(T + 1, 2, 3)``.
        goal: Target shape X^d in force at each observation, ``(T + 1, 13, 2)``.
        error: Shape error e (RMS over keypoints, m), ``(T + 1,)``.
        dr: Actions actually applied (after clipping), ``(T, 2, 3)``.
        reward: Total reward, ``(T,)``.
        terms: Reward terms by name (see :data:`REWARD_TERMS`), each ``(T,)``.
        terminated: ``(T,)`` bool; only the last entry can be true.
        truncated: ``(T,)`` bool; only the last entry can be true.
        stage: Controller or stage that acted at each step, ``(T,)`` strings.
        config: The episode's full configuration (env, material, seed, init, versions).
        end_reason: Why the episode ended: ``"success"``, ``"out_of_bounds"``,
            ``"overstretch"``, ``"time_limit"``, ``"stopped"``, on the rig also
            ``"safety_stop"`` and ``"hardware_error"``, and ``"crashed"`` for an episode
            whose writer died, recovered by ``dlotk dataset recover`` (see
            :mod:`dlotk.logs.recover`).
    """

    episode_id: str
    t: np.ndarray
    X: np.ndarray
    r: np.ndarray
    goal: np.ndarray
    error: np.ndarray
    dr: np.ndarray
    reward: np.ndarray
    terms: dict[str, np.ndarray]
    terminated: np.ndarray
    truncated: np.ndarray
    stage: list[str]
    config: dict[str, Any] = field(default_factory=dict)
    end_reason: str = ""

    @property
    def n_steps(self) -> int:
        """Number of control steps T."""
        return int(self.dr.shape[0])
