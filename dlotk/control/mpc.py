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
* **Episodes in lockstep** (:meth:`GradientMPC.reset_batch`, :meth:`GradientMPC.act_batch`):
  several episodes optimise together, one row each. Their costs are summed before the
  gradient, which leaves each row's gradient its own (no row's cost depends on another's
  ``z``), and Adam's update is elementwise, so each row follows the same iterates as it would
  alone; the best iterate is kept per row. A batch of 25 costs about 1.5 times one episode
  on this CPU (the model's per-call overhead dominates; ``benchmarks/bench_control.py``
  measures it), which is what makes the full evaluation suites affordable.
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
        self._goals = np.zeros((0, N_KEYPOINTS, 2))
        self._has_goal: list[bool] = []
        self._z = np.zeros((0, self.config.horizon, ACTION_DIM))
        self.reset()
        self.last_costs: list[float] = []

    def reset(self, goal: np.ndarray | None = None) -> None:
        """Start one episode (the warm start is cleared); ``None``: aim at the observation's goal."""
        self.reset_batch([goal])

    def reset_batch(self, goals: list[np.ndarray | None]) -> None:
        """Start ``len(goals)`` episodes run in lockstep through :meth:`act_batch`, row ``i`` aiming at ``goals[i]``."""
        n = len(goals)
        if n < 1:
            raise ValueError("reset_batch needs at least one goal")
        self._goals = np.zeros((n, N_KEYPOINTS, 2))
        self._has_goal = [g is not None for g in goals]
        for i, g in enumerate(goals):
            if g is not None:
                self._goals[i] = np.asarray(g, dtype=np.float64).reshape(N_KEYPOINTS, 2)
        self._z = np.zeros((n, self.config.horizon, ACTION_DIM))

    def rollout_cost(self, X: torch.Tensor, goal: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Predicted ``sum_t e(X_t, goal)`` per row: ``X``, ``goal`` ``(B, 13, 2)``, ``z`` ``(B, H, 6)`` -> ``(B,)``."""
        m = self.model
        scale, shift = m.dx_std.float(), m.dx_mean.float()
        dr = torch.tanh(z) * self.bound
        cost = X.new_zeros(X.shape[0])
        Xt = X
        for t in range(z.shape[1]):
            mean, _ = m(Xt, dr[:, t])
            Xt = Xt + mean[0] * scale + shift
            # RMS keypoint distance (eq. 1); the 1e-12 keeps its gradient finite at zero error.
            cost = cost + torch.sqrt(((Xt - goal) ** 2).sum(-1).mean(-1) + 1e-12)
        return cost

    def act(self, observation: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Optimise the horizon and return its first increment (row 0 of the batch)."""
        drs, infos = self.act_batch([observation], [0])
        return drs[0], infos[0]

    def act_batch(
        self, observations: list[np.ndarray], rows: list[int]
    ) -> tuple[list[np.ndarray], list[dict[str, Any]]]:
        """One decision for each of the episodes ``rows`` (those still running), together.

        Args:
            observations: The flat observation of each listed episode.
            rows: Their rows in the batch started by :meth:`reset_batch`.

        Returns:
            The increment ``(2, 3)`` and the info dict of each listed episode, in order.
        """
        if len(observations) != len(rows) or not rows:
            raise ValueError(f"act_batch got {len(observations)} observations for {len(rows)} rows")
        parts = [split_observation(o) for o in observations]
        X_np = np.stack([p[0] for p in parts])
        goal_np = np.stack(
            [self._goals[r] if self._has_goal[r] else p[2] for r, p in zip(rows, parts, strict=True)]
        )
        dev = self.model.device
        X = torch.as_tensor(X_np, dtype=torch.float32, device=dev)
        goal = torch.as_tensor(goal_np, dtype=torch.float32, device=dev)
        start = self._z[rows] if self.config.warm_start else np.zeros_like(self._z[rows])
        z = torch.tensor(start, dtype=torch.float32, device=dev, requires_grad=True)
        opt = torch.optim.Adam([z], lr=self.config.lr)
        best_cost = torch.full((len(rows),), math.inf, device=dev)
        best_z = z.detach().clone()
        costs = []
        for _ in range(self.config.iterations):
            cost = self.rollout_cost(X, goal, z)
            c = cost.detach()
            costs.append(float(c.mean()))
            better = c < best_cost
            best_cost = torch.where(better, c, best_cost)
            best_z[better] = z.detach()[better]
            # Summed: each row's gradient is that row's own (rows do not interact).
            (grad,) = torch.autograd.grad(cost.sum(), [z])
            z.grad = grad
            opt.step()
        self.last_costs = costs
        zb = best_z.cpu().numpy().astype(np.float64)
        self._z[rows] = np.concatenate([zb[:, 1:], zb[:, -1:]], axis=1)
        bound = self.bound.cpu().numpy()
        best = best_cost.cpu().numpy()
        drs = [(np.tanh(zb[i, 0]) * bound).reshape(2, 3) for i in range(len(rows))]
        infos = [
            {
                "stage": "mpc",
                "error": float(shape_error(X_np[i], goal_np[i])),
                "predicted_cost": float(best[i]),
            }
            for i in range(len(rows))
        ]
        return drs, infos
