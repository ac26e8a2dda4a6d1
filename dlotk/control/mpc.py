"""Gradient-based model-predictive control through one learned dynamics model (a baseline).

The paper's MPC baseline (Section V-C): at every step, optimise the next ``H = 5`` increments
by gradient descent on the predicted cumulative shape error ``sum_t e(X_t, X^d)``, the
dynamics being one member of the learned ensemble (its mean prediction, ``X_{t+1} = X_t +
mu(X_t, dr_t)``), apply the first increment, and warm-start the next step's optimisation with
the rest of the sequence shifted by one.

* **Bounds** by parametrisation: ``dr = bound tanh(z)``, so every iterate is inside the env's
  step bounds and the optimiser (Adam, ``lr`` on ``z``) needs no projection.
* **Member**: the best elite (lowest holdout NLL) unless one is named.
* **Result**: the lowest-cost sequence among the iterates (Adam is not monotone).
* The optimisation runs on a frozen one-member copy of the model (``Ensemble.members``), on
  the model's device, with ``torch.autograd.grad`` with respect to ``z`` only: the weights'
  gradients are never computed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from dlotk.constants import ACTION_DIM, N_KEYPOINTS
from dlotk.control.base import split_observation, step_bound
from dlotk.errors import DlotkError
from dlotk.models.ensemble import Ensemble
from dlotk.sim.config import EnvConfig
from dlotk.sim.shapes import shape_error


@dataclass(frozen=True)
class MPCConfig:
    """Parameters of :class:`GradientMPC`.

    Attributes:
        horizon: ``H``, increments optimised per step.
        iterations: Gradient steps per control step.
        lr: Adam's step size on the tanh parameters.
        member: Ensemble member used as the model; ``None``: the best elite.
        warm_start: Start from the previous step's solution shifted by one (else from zero).
    """

    horizon: int = 5
    iterations: int = 15
    lr: float = 0.3
    member: int | None = None
    warm_start: bool = True

    def __post_init__(self) -> None:
        if not 1 <= self.horizon <= 100:
            raise ValueError(f"mpc horizon={self.horizon} is out of range [1, 100]")
        if not 1 <= self.iterations <= 10_000:
            raise ValueError(f"mpc iterations={self.iterations} is out of range [1, 10000]")
        if not (math.isfinite(self.lr) and 0 < self.lr <= 10):
            raise ValueError(f"mpc lr={self.lr} is out of range (0, 10]")
        if self.member is not None and self.member < 0:
            raise ValueError(f"mpc member={self.member} must be >= 0")


class GradientMPC:
    """MPC by gradient descent through one ensemble member (see the module docstring).

    Args:
        model: A trained ensemble.
        env_config: The env (step bounds).
        config: Horizon, iterations, step size, member, warm start.
    """

    name = "mpc"

    def __init__(self, model: Ensemble, env_config: EnvConfig, config: MPCConfig | None = None) -> None:
        self.config = config or MPCConfig()
        member = int(model.elites[0]) if self.config.member is None else self.config.member
        if member >= model.n_members:
            raise DlotkError(
                f"mpc member {member} does not exist: the ensemble has {model.n_members} members"
            )
        self.member = member
        # A private, frozen one-member copy: no per-call weight gathering, no weight gradients.
        self.model = model.members([member]).requires_grad_(False)
        self.bound = torch.as_tensor(step_bound(env_config), dtype=torch.float32, device=model.device)
        self.goal: np.ndarray | None = None
        self._z = np.zeros((self.config.horizon, ACTION_DIM))
        self.last_costs: list[float] = []

    def reset(self, goal: np.ndarray | None = None) -> None:
        """Start an episode (the warm start is cleared)."""
        self.goal = None if goal is None else np.asarray(goal, dtype=np.float64).reshape(-1, 2)
        self._z = np.zeros((self.config.horizon, ACTION_DIM))

    def rollout_cost(self, X: torch.Tensor, goal: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Predicted ``sum_t e(X_t, goal)`` over the horizon for parameters ``z`` ``(H, 6)``."""
        m = self.model
        scale, shift = m.dx_std.float(), m.dx_mean.float()
        dr = torch.tanh(z) * self.bound
        cost = X.new_zeros(())
        Xt = X
        for t in range(z.shape[0]):
            mean, _ = m(Xt, dr[t : t + 1])
            Xt = Xt + mean[0] * scale + shift
            # RMS keypoint distance (eq. 1); the 1e-12 keeps its gradient finite at zero error.
            cost = cost + torch.sqrt(((Xt - goal) ** 2).sum(-1).mean() + 1e-12)
        return cost

    def act(self, observation: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Optimise the horizon and return its first increment."""
        X_np, _, obs_goal = split_observation(observation)
        goal_np = obs_goal if self.goal is None else self.goal
        dev = self.model.device
        X = torch.as_tensor(X_np, dtype=torch.float32, device=dev).reshape(1, N_KEYPOINTS, 2)
        goal = torch.as_tensor(goal_np, dtype=torch.float32, device=dev).reshape(1, N_KEYPOINTS, 2)
        start = self._z if self.config.warm_start else np.zeros_like(self._z)
        z = torch.tensor(start, dtype=torch.float32, device=dev, requires_grad=True)
        opt = torch.optim.Adam([z], lr=self.config.lr)
        best_cost, best_z = math.inf, z.detach().clone()
        costs = []
        for _ in range(self.config.iterations):
            cost = self.rollout_cost(X, goal, z)
            c = float(cost.detach())
            costs.append(c)
            if c < best_cost:
                best_cost, best_z = c, z.detach().clone()
            (grad,) = torch.autograd.grad(cost, [z])
            z.grad = grad
            opt.step()
        self.last_costs = costs
        zb = best_z.cpu().numpy().astype(np.float64)
        self._z = np.concatenate([zb[1:], zb[-1:]], axis=0)
        dr = (np.tanh(zb[0]) * self.bound.cpu().numpy()).reshape(2, 3)
        return dr, {"stage": "mpc", "error": float(shape_error(X_np, goal_np)), "predicted_cost": best_cost}
