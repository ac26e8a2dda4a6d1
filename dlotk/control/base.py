"""The controller interface shared by every dlotk controller, in simulation and on the rig."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from dlotk.constants import ACTION_DIM, N_KEYPOINTS, OBS_DIM
from dlotk.errors import DlotkError


@runtime_checkable
class Controller(Protocol):
    """What the evaluation runner and the rig's loop call.

    ``reset(goal)`` starts an episode (``None``: aim at the observation's own goal part);
    ``act(observation)`` returns the gripper increment ``dr`` ``(2, 3)`` and an ``info`` dict
    whose ``"stage"`` names the acting part (``"rl"``, ``"servo"``, ``"probe"``, ``"mpc"``).
    A controller that learns from what happened (the online Jacobian) also has
    ``executed(dr)``, which the loop calls with the increment actually applied after the
    env's or the driver's clipping; one without it is never told.
    """

    name: str

    def reset(self, goal: np.ndarray | None = None) -> None:
        """Start an episode towards ``goal`` ``(13, 2)``."""
        ...

    def act(self, observation: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """The next increment for the flat observation ``(58,)``."""
        ...


@runtime_checkable
class BatchController(Controller, Protocol):
    """A controller that decides for several episodes in one call (gradient MPC).

    The evaluation runner drives a worker's cases in lockstep through it: ``reset_batch``
    starts them, ``act_batch`` decides for those still running (their indices ``rows``).
    """

    def reset_batch(self, goals: list[np.ndarray | None]) -> None:
        """Start one episode per goal."""
        ...

    def act_batch(
        self, observations: list[np.ndarray], rows: list[int]
    ) -> tuple[list[np.ndarray], list[dict[str, Any]]]:
        """One decision for each of the episodes ``rows``."""
        ...


def split_observation(observation: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(X (13, 2), r (2, 3), goal (13, 2))`` of one flat observation ``(58,)``.

    Raises:
        DlotkError: Wrong size or non-finite values.
    """
    obs = np.asarray(observation, dtype=np.float64).reshape(-1)
    if obs.shape != (OBS_DIM,):
        raise DlotkError(
            f"observation has {obs.size} values; expected {OBS_DIM} = [X (26), r (6), goal (26)]"
        )
    if not np.all(np.isfinite(obs)):
        raise DlotkError("observation contains NaN or infinite values (a lost keypoint?)")
    n = 2 * N_KEYPOINTS
    return (
        obs[:n].reshape(N_KEYPOINTS, 2),
        obs[n : n + ACTION_DIM].reshape(2, 3),
        obs[n + ACTION_DIM :].reshape(N_KEYPOINTS, 2),
    )


def step_bound(env_config: Any) -> np.ndarray:
    """The env's per-step bound on ``|dr|`` as a ``(6,)`` vector (x, y, yaw per gripper)."""
    return np.asarray(env_config.step_bounds()).reshape(-1)
