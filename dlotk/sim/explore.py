"""Exploration controllers for data collection.

They have the controller interface ``reset(goal)`` / ``act(observation) -> (dr, info)``
that every dlotk controller shares.

* ``random``: independent uniform increments within the per-step bounds, as in the paper's
  random-policy initial dataset. From the straight start it ends early (half of all first
  steps pull the DLO taut), which is faithful but wasteful.
* ``scripted``: a smooth random walk (AR(1) increments) with a safety shield that turns an
  increment back before it would leave a workspace box or overstretch the DLO. It wanders
  much further from the start, which is what the diverse shape bank needs.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from dlotk.constants import N_KEYPOINTS
from dlotk.sim.config import EnvConfig
from dlotk.sim.safety import safe_increment

ExploreMode = Literal["random", "scripted"]


class Explorer:
    """Random or scripted exploration (see the module docstring).

    Args:
        config: The env configuration (bounds, boxes, stretch limit).
        mode: ``"random"`` or ``"scripted"``.
        rng: Source of randomness; seed it for reproducible collection.
        smoothness: AR(1) coefficient of the scripted walk (0: white noise).
        max_span: Largest gripper distance the scripted walk moves to, as a fraction of the
            DLO length. Ends bent by the gripper yaws cannot bridge the full length, and one
            10 mm step from 0.97 L can already pull a bent DLO taut, hence the margin.
    """

    def __init__(
        self,
        config: EnvConfig,
        mode: ExploreMode,
        rng: np.random.Generator,
        smoothness: float = 0.8,
        max_span: float = 0.95,
    ) -> None:
        if mode not in ("random", "scripted"):
            raise ValueError(f"explorer mode {mode!r} is not one of 'random', 'scripted'")
        if not 0.0 <= smoothness < 1.0:
            raise ValueError(f"smoothness={smoothness} must be in [0, 1)")
        self.config = config
        self.mode = mode
        self.rng = rng
        self.smoothness = smoothness
        self.max_span = max_span
        self.bound = config.step_bounds()
        self._prev = np.zeros((2, 3))

    def reset(self, goal: np.ndarray | None = None) -> None:
        """Start a new episode (the goal is ignored: exploration has none)."""
        self._prev = np.zeros((2, 3))

    def act(self, observation: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Next increment ``(2, 3)`` for the flat observation ``(58,)``."""
        noise = self.rng.uniform(-1.0, 1.0, size=(2, 3)) * self.bound
        if self.mode == "random":
            return noise, {"stage": "random"}
        r = np.asarray(observation)[2 * N_KEYPOINTS : 2 * N_KEYPOINTS + 6].reshape(2, 3)
        a = self.smoothness
        dr = np.clip(a * self._prev + np.sqrt(1 - a * a) * noise * 1.5, -self.bound, self.bound)
        X = np.asarray(observation)[: 2 * N_KEYPOINTS].reshape(N_KEYPOINTS, 2)
        dr = self._shield(r, dr, X)
        self._prev = dr
        return dr, {"stage": "scripted"}

    def _shield(self, r: np.ndarray, dr: np.ndarray, X: np.ndarray | None = None) -> np.ndarray:
        """Reverse the parts of ``dr`` that would leave a box or overstretch the DLO.

        :func:`~dlotk.sim.safety.safe_increment` in ``"reflect"`` mode: the box check keeps a
        one-step margin; near the stretch limit, or with the DLO already taut (``X`` given),
        the separating part of the relative motion is removed and the grippers pushed
        slightly together.
        """
        return safe_increment(self.config, r, dr, X, mode="reflect", max_span=self.max_span)
