"""The learned model as an environment: imagined, batched rollouts with the simulator's rules.

``ModelEnv`` has the simulator's step signature, batched over ``B`` imagined episodes:
``reset(obs (B, 58)) -> obs`` and ``step(actions (B, 6)) -> (obs, reward, terminated,
truncated, info)``. Every step:

1. actions are clipped with :meth:`EpisodeRules.clip` (the simulator's bounds);
2. the elites predict ``dX`` for every sample (one batched pass); the next shape is
   ``X + dX`` where ``dX`` is, by ``mode``:

   * ``"random_elite"``: for each sample an elite drawn uniformly at random, and a sample of
     its Gaussian (MBPO rollouts: aleatoric noise from the Gaussian, epistemic from the draw);
   * ``"elite_mean"``: the mean over elites of their means, deterministic (the
     self-curriculum's imagined evaluation, Section IV-C);

3. the next gripper pose is ``r + clipped dr`` (the grippers are position-controlled);
4. reward, success, milestones, safety and time limit follow :class:`EpisodeRules`, exactly
   as in the simulator, with one exception: the clamp-gap overstretch test needs the
   simulator's weld (the distance between the DLO's end and its gripper) and is **not applied**
   to imagined states (``safety_codes(r_next, X=None)``); the stretch limit between the
   grippers and the workspace boxes are.

``info["variance"]`` is the paper's sigma^2: the variance across elites of their predicted
means (population variance, over the ``B'`` elites), averaged over the 26 keypoint
coordinates, in m^2; it is computed in both modes.

Where things run: the ensemble, the state and the sampling run in torch on the model's device;
the rules run in numpy on the CPU (``EpisodeRules`` is numpy, and it is the single
implementation the simulator uses); per step only the ``(B, 6)`` actions, ``(B,)`` errors,
``(B, 2, 3)`` poses and the milestone flags cross the boundary. Nothing loops in Python over
samples. The state is float64; observations are returned as float32 tensors on the device.

Samples are not masked after they end (as in mbrl-lib's model env): a caller that keeps
stepping a terminated sample gets further imagined steps; ``info["done"]`` tells which samples
had already ended before the step.
"""

from __future__ import annotations

from typing import Any, Literal, Protocol

import numpy as np
import torch
from torch import Tensor

from dlotk.constants import ACTION_DIM, N_KEYPOINTS, OBS_DIM
from dlotk.errors import DlotkError
from dlotk.sim.config import EnvConfig
from dlotk.sim.rules import EpisodeRules

Mode = Literal["random_elite", "elite_mean"]


class ElitePredictor(Protocol):
    """What the model env needs from a dynamics model (an :class:`~dlotk.models.ensemble.Ensemble`)."""

    @property
    def device(self) -> torch.device:
        """Where predictions are computed."""
        ...

    def predict_elites(self, X: Tensor, dr: Tensor) -> tuple[Tensor, Tensor]:
        """Per-elite Gaussians over ``dX``: ``(mean, var)``, each ``(n_elites, n, 13, 2)``, metres."""
        ...


class ModelEnv:
    """Imagined episodes through the elites of a learned ensemble (see the module docstring).

    Args:
        model: The ensemble (or anything with ``device`` and ``predict_elites``).
        config: The simulator's configuration, for its rules (bounds, boxes, reward, limits).
        mode: ``"random_elite"`` or ``"elite_mean"``.
        generator: Torch generator on the model's device for elite draws and Gaussian noise;
            a fresh unseeded one when ``None``.
    """

    def __init__(
        self,
        model: ElitePredictor,
        config: EnvConfig | None = None,
        mode: Mode = "random_elite",
        generator: torch.Generator | None = None,
    ) -> None:
        if mode not in ("random_elite", "elite_mean"):
            raise DlotkError(f"mode={mode!r} is not one of 'random_elite', 'elite_mean'")
        self.model = model
        self.config = config or EnvConfig()
        self.rules = EpisodeRules(self.config)
        self.mode: Mode = mode
        self.device = model.device
        self.generator = generator if generator is not None else torch.Generator(device=self.device)
        self._n_milestones = len(self.config.reward.milestones)
        self.X = torch.zeros(0, N_KEYPOINTS, 2, dtype=torch.float64, device=self.device)
        self.r = torch.zeros(0, 2, 3, dtype=torch.float64, device=self.device)
        self.goal = torch.zeros_like(self.X)
        self.steps = np.zeros(0, dtype=np.int64)
        self.passed = np.zeros((0, self._n_milestones), dtype=bool)
        self.done = np.zeros(0, dtype=bool)

    @property
    def batch_size(self) -> int:
        """Imagined episodes in flight."""
        return int(self.X.shape[0])

    def observation(self) -> Tensor:
        """Current observations ``(B, 58)`` float32: ``[X (26), r (6), goal (26)]``."""
        B = self.batch_size
        return torch.cat([self.X.reshape(B, -1), self.r.reshape(B, -1), self.goal.reshape(B, -1)], 1).float()

    def reset(
        self,
        obs: Tensor | np.ndarray,
        steps: Tensor | np.ndarray | None = None,
        passed: Tensor | np.ndarray | None = None,
    ) -> Tensor:
        """Start ``B`` imagined episodes from observations.

        Args:
            obs: ``(B, 58)`` observations (e.g. states from the replay buffer).
            steps: Steps already taken in each episode (for the time limit); default 0.
            passed: Milestones already paid, bool ``(B, n_milestones)``; default none.

        Returns:
            The observations ``(B, 58)`` as float32 on the model's device.
        """
        o = torch.as_tensor(np.asarray(obs) if not isinstance(obs, Tensor) else obs)
        o = o.to(device=self.device, dtype=torch.float64)
        if o.dim() != 2 or o.shape[1] != OBS_DIM:
            raise DlotkError(
                f"obs has shape {tuple(o.shape)}; expected (B, {OBS_DIM}) = [X (26), r (6), goal (26)]"
            )
        B, n = o.shape[0], 2 * N_KEYPOINTS
        self.X = o[:, :n].reshape(B, N_KEYPOINTS, 2).clone()
        self.r = o[:, n : n + ACTION_DIM].reshape(B, 2, 3).clone()
        self.goal = o[:, n + ACTION_DIM :].reshape(B, N_KEYPOINTS, 2).clone()
        self.steps = np.zeros(B, dtype=np.int64) if steps is None else _np(steps).astype(np.int64).reshape(B)
        if passed is None:
            self.passed = np.zeros((B, self._n_milestones), dtype=bool)
        else:
            self.passed = _np(passed).astype(bool).reshape(B, self._n_milestones)
        self.done = np.zeros(B, dtype=bool)
        return self.observation()

    @torch.no_grad()
    def step(self, actions: Tensor | np.ndarray) -> tuple[Tensor, Tensor, Tensor, Tensor, dict[str, Any]]:
        """Advance every imagined episode by one action.

        Args:
            actions: ``(B, 6)`` or ``(B, 2, 3)`` gripper increments (clipped here).

        Returns:
            ``(obs (B, 58) float32, reward (B,) float32, terminated (B,) bool, truncated (B,)
            bool, info)`` as tensors on the model's device; ``info`` holds ``error`` (m),
            ``variance`` (m^2), ``reward_terms`` (by name), ``is_success``, ``failure_code``
            (codes into :data:`dlotk.sim.rules.FAILURES`), ``dr`` (the clipped action),
            ``member`` (elite position per sample in ``random_elite`` mode, else -1) and
            ``done`` (samples that had ended before this step).
        """
        B = self.batch_size
        if B == 0:
            raise DlotkError("step() before reset(): give reset() a (B, 58) batch of observations")
        a = _np(actions).astype(np.float64)
        if a.size != B * ACTION_DIM:
            raise DlotkError(f"actions have shape {a.shape}; expected ({B}, 6) or ({B}, 2, 3)")
        if not np.isfinite(a).all():
            raise DlotkError("actions contain NaN or infinite values")
        dr_np = self.rules.clip(a.reshape(B, 2, 3))
        dr = torch.from_numpy(dr_np).to(self.device)

        # The elites' outputs stay float32 (as predicted) until reduced or gathered to one per
        # sample: converting all of them to float64 first copied five times what is needed.
        mean, var = self.model.predict_elites(self.X.float(), dr.float())
        n_elites = mean.shape[0]
        # The population variance written out: torch's var over the leading (strided) dim ran
        # 50x slower than these two elementwise passes (30 ms per step for 5000 samples).
        elite_mean = mean.mean(dim=0)
        spread = mean - elite_mean
        variance = (spread * spread).mean(dim=0).mean(dim=(1, 2)).double()
        rows = torch.arange(B, device=self.device)
        if self.mode == "random_elite":
            member = torch.randint(n_elites, (B,), generator=self.generator, device=self.device)
            noise = torch.randn(
                mean.shape[1:], generator=self.generator, device=self.device, dtype=torch.float64
            )
            dX = mean[member, rows].double() + var[member, rows].double().sqrt() * noise
        else:
            member = torch.full((B,), -1, dtype=torch.long, device=self.device)
            dX = elite_mean.double()

        self.X = self.X + dX
        self.r = self.r + dr
        error = torch.sqrt(((self.X - self.goal) ** 2).sum(-1).mean(-1))
        error_np = error.cpu().numpy()
        # X=None: the clamp-gap test needs the simulator's weld; see the module docstring.
        codes = self.rules.safety_codes(self.r.cpu().numpy(), None)
        self.steps = self.steps + 1
        reward, terms, success, self.passed = self.rules.rewards(error_np, self.passed, codes, self.steps)
        terminated = (codes > 0) | (success & self.config.terminate_on_success)
        truncated = ~terminated & (self.steps >= self.config.max_steps)
        was_done = self.done
        self.done = was_done | terminated | truncated

        def dev(x: np.ndarray, dtype: torch.dtype | None = None) -> Tensor:
            return torch.as_tensor(x, device=self.device, dtype=dtype)

        info: dict[str, Any] = {
            "error": error,
            "variance": variance,
            "reward_terms": {k: dev(v, torch.float32) for k, v in terms.items()},
            "is_success": dev(success),
            "failure_code": dev(codes),
            "dr": dr.reshape(B, ACTION_DIM),
            "member": member,
            "done": dev(was_done),
        }
        return self.observation(), dev(reward, torch.float32), dev(terminated), dev(truncated), info


def _np(a: Tensor | np.ndarray) -> np.ndarray:
    return a.detach().cpu().numpy() if isinstance(a, Tensor) else np.asarray(a)
