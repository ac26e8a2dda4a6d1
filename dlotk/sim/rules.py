"""The episode rules: action bounds, safety checks, reward and time limit.

One contract for every front end that steps a DLO: the gymnasium env and the vector env
(:mod:`dlotk.sim.env`), the learned model env of imagined rollouts
(:mod:`dlotk.models.model_env`) and the rig loop (:mod:`dlotk.hw.run`). It needs no simulator,
so those that only judge states (the model env, the rig, the shape bank) import it alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dlotk.sim.config import EnvConfig


@dataclass
class EpisodeState:
    """Per-episode bookkeeping of one simulation."""

    goal: np.ndarray
    n_milestones: int = 0
    steps: int = 0
    milestones_passed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    done: bool = False

    def __post_init__(self) -> None:
        if self.milestones_passed.shape != (self.n_milestones,):
            self.milestones_passed = np.zeros(self.n_milestones, dtype=bool)


FAILURES = ("", "out_of_bounds", "overstretch", "sim_unstable")
"""Safety outcomes by code: 0 safe, 1 a gripper left its box, 2 the DLO is overstretched."""


class EpisodeRules:
    """Action bounds, safety checks, reward and time limit, shared by all env front ends.

    The checks are written once, batched over a leading axis, so that the single env, the
    vector env and the learned model env (imagined rollouts) apply exactly the same rules.
    """

    def __init__(self, config: EnvConfig) -> None:
        self.config = config
        self.bound = config.step_bounds()
        self._lo = np.array([[b.x[0], b.y[0], b.yaw[0]] for b in config.boxes])
        self._hi = np.array([[b.x[1], b.y[1], b.yaw[1]] for b in config.boxes])
        self._milestones = np.asarray(config.reward.milestones, dtype=np.float64)

    def new_episode(self, goal: np.ndarray, done: bool = False) -> EpisodeState:
        """Bookkeeping for a fresh episode towards ``goal``."""
        return EpisodeState(goal=goal, n_milestones=len(self._milestones), done=done)

    def clip(self, dr: np.ndarray) -> np.ndarray:
        """Clip increments ``(..., 2, 3)`` to the per-step bounds."""
        return np.clip(dr, -self.bound, self.bound)

    def safety_codes(self, r: np.ndarray, X: np.ndarray | None = None) -> np.ndarray:
        """Safety of states, batched: codes into :data:`FAILURES` with shape ``r.shape[:-2]``.

        Args:
            r: Gripper poses ``(..., 2, 3)``.
            X: Keypoints ``(..., 13, 2)``, when known. In simulation the right clamp is a weld
                that gives when a taut DLO is pulled further; a gap between the DLO's end and
                its gripper larger than ``max_clamp_gap`` is overstretching too, even while the
                grippers are closer than the stretch limit (bent ends shorten the span).
        """
        r = np.asarray(r)
        outside = np.any((r < self._lo) | (r > self._hi), axis=(-2, -1))
        span = np.linalg.norm(r[..., 1, :2] - r[..., 0, :2], axis=-1)
        stretched = span > self.config.stretch_limit * self.config.material.length
        if X is not None:
            gap = np.linalg.norm(np.asarray(X)[..., -1, :] - r[..., 1, :2], axis=-1)
            stretched |= gap > self.config.max_clamp_gap
        return np.where(outside, 1, np.where(stretched, 2, 0))

    def safety(self, r: np.ndarray, X: np.ndarray | None = None) -> str:
        """``""`` if one state is safe, else ``"out_of_bounds"`` or ``"overstretch"``."""
        return FAILURES[int(self.safety_codes(r, X))]

    def rewards(
        self, error: np.ndarray, passed: np.ndarray, codes: np.ndarray, steps: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """Rewards of transitions, batched over a leading axis.

        Args:
            error: Shape errors (m) after the transitions, ``(B,)``.
            passed: Milestones already paid in each episode, bool ``(B, n_milestones)``.
            codes: Safety codes of the states reached (:meth:`safety_codes`), ``(B,)``.
            steps: Steps taken in each episode, this transition included, ``(B,)``.

        Returns:
            Total reward ``(B,)``, the terms by name, success ``(B,)``, updated ``passed``.
        """
        rc = self.config.reward
        e = np.asarray(error, dtype=np.float64)
        below = e[:, None] < self._milestones[None, :]
        new = below & ~passed
        success = e < rc.success_threshold
        unsafe = np.zeros_like(e)
        if rc.unsafe_cost == "hold":
            # Quitting costs what staying would (e held for the steps left, discounted), times
            # unsafe_scale: above 1, strictly more than holding.
            g = rc.unsafe_discount
            left = np.maximum(self.config.max_steps - np.asarray(steps), 0)
            held = rc.error_weight * e * g * (1.0 - g**left) / (1.0 - g)
            unsafe = np.where(np.asarray(codes) > 0, -rc.unsafe_scale * held, 0.0)
        elif rc.unsafe_cost == "forever":
            # Holding e for ever: what the critic, bootstrapping through the time limit, values staying at.
            g = rc.unsafe_discount
            held = rc.error_weight * e * g / (1.0 - g)
            unsafe = np.where(np.asarray(codes) > 0, -rc.unsafe_scale * held, 0.0)
        terms = {
            "error": -rc.error_weight * e,
            "milestone": rc.milestone_bonus * new.sum(axis=1),
            "success": np.where(success, rc.success_bonus, 0.0),
            "unsafe": unsafe,
        }
        total = terms["error"] + terms["milestone"] + terms["success"] + terms["unsafe"]
        return total, terms, success, passed | new

    def outcomes(
        self,
        error: np.ndarray,
        r: np.ndarray,
        X: np.ndarray | None,
        episodes: list[EpisodeState],
        unstable: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Reward, terminated, truncated and info of transitions into ``(X, r)``, batched.

        Updates each :class:`EpisodeState` (step count, milestones, done). ``unstable`` marks
        transitions whose simulation diverged (:attr:`BatchSim.unstable`): they terminate as
        the failure ``sim_unstable``.
        """
        passed = np.stack([ep.milestones_passed for ep in episodes])
        codes = self.safety_codes(r, X)
        if unstable is not None:
            codes = np.where(np.asarray(unstable, dtype=bool), 3, codes)
        steps = np.array([ep.steps + 1 for ep in episodes])
        reward, terms, success, passed = self.rewards(error, passed, codes, steps)
        terminated = (codes > 0) | (success & self.config.terminate_on_success)
        truncated = ~terminated & (steps >= self.config.max_steps)
        infos = []
        for k, ep in enumerate(episodes):
            ep.steps = int(steps[k])
            ep.milestones_passed = passed[k]
            ep.done = bool(terminated[k] or truncated[k])
            failure = FAILURES[int(codes[k])]
            reason = failure or ("success" if terminated[k] else ("time_limit" if truncated[k] else ""))
            infos.append(
                {
                    "error": float(error[k]),
                    "reward_terms": {name: float(v[k]) for name, v in terms.items()},
                    "is_success": bool(success[k]),
                    "failure": failure,
                    "end_reason": reason,
                    "step": ep.steps,
                }
            )
        return reward, terminated, truncated, infos
