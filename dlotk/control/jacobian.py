"""Online estimation of the deformation Jacobian ``dX ~ J dr`` (26 x 6).

The paper's small-deformation stage (after Zhu et al. 2018) linearises the DLO around its
current shape and estimates the Jacobian online; the update is the weighted least squares of
Jin et al. 2019 over a sliding window of recent motions. Here:

* **Units.** Actions are scaled by the env's step bounds, ``u = dr / bound`` (so a full step
  of any axis is 1 and yaw is not dwarfed by metres); the estimator works with ``J_u = J
  diag(bound)`` and :meth:`OnlineJacobian.jacobian` converts back.
* **Window and weights.** The last ``window`` (default 30) pairs ``(u_k, dX_k)``; the pair
  ``k`` steps old weighs ``forgetting**k`` (default 0.9, an effective memory of about 10
  steps), so the estimate follows the shape as it changes.
* **Regularisation.** A ridge pull towards the previous estimate, ``ridge`` (default 0.1, in
  units of ``sum w u u^T``): ``J = (S_xu + mu J_prev) (S_uu + mu I)^-1``. Directions the recent
  motions did not excite keep their previous value instead of becoming noise.
* **Small motions are skipped** (scaled norm below ``min_motion``, default 0.1, i.e. 1 mm):
  the simulated DLO lags a step by about 2 mm (:mod:`dlotk.sim.config`), so near the target,
  where the servo's increments shrink, the pairs are mostly lag and the estimate drifted
  (measured on six small-deformation cases: with 0.02 the servo reached 2-3 mm and drifted
  back to 10 mm; with 0.1 it stayed below 1 mm).
* **Start.** ``J = 0`` and not :attr:`~OnlineJacobian.ready` until the window holds at least
  ``min_pairs`` (default 6) informative pairs spanning all six directions (the smallest
  singular value of ``S_uu`` at least ``min_excitation``). In the two-stage controller the RL
  stage's motions fill it; on its own the servo first makes one small probing motion per
  axis (see :class:`~dlotk.control.servo.VisualServo`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from dlotk.constants import ACTION_DIM, N_KEYPOINTS
from dlotk.errors import DlotkError


@dataclass(frozen=True)
class JacobianConfig:
    """Parameters of :class:`OnlineJacobian` (see the module docstring).

    Attributes:
        window: Pairs kept.
        forgetting: Weight factor per step of age, in ``(0, 1]``.
        ridge: Pull towards the previous estimate (units of ``sum w u u^T``).
        min_pairs: Informative pairs before the estimate is :attr:`~OnlineJacobian.ready`.
        min_excitation: Smallest eigenvalue of the weighted ``S_uu`` for readiness.
        min_motion: Pairs whose scaled action norm is below it carry no information and are skipped.
    """

    window: int = 30
    forgetting: float = 0.9
    ridge: float = 0.1
    min_pairs: int = 6
    min_excitation: float = 0.02
    min_motion: float = 0.1

    def __post_init__(self) -> None:
        if not 1 <= self.window <= 100_000:
            raise ValueError(f"jacobian window={self.window} is out of range [1, 100000]")
        if not (math.isfinite(self.forgetting) and 0 < self.forgetting <= 1):
            raise ValueError(f"jacobian forgetting={self.forgetting} must be in (0, 1]")
        for name in ("ridge", "min_excitation", "min_motion"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"jacobian {name}={v} must be finite and >= 0")
        if not 1 <= self.min_pairs <= self.window:
            raise ValueError(f"jacobian min_pairs={self.min_pairs} must be in [1, window={self.window}]")


class OnlineJacobian:
    """Sliding-window, forgetting, ridge-regularised least squares of ``dX = J dr``.

    Args:
        bound: The env's per-step bounds ``(6,)`` that scale the actions.
        config: Window, weights and regularisation.
    """

    def __init__(self, bound: np.ndarray, config: JacobianConfig | None = None) -> None:
        self.bound = np.asarray(bound, dtype=np.float64).reshape(ACTION_DIM)
        if not np.all(self.bound > 0):
            raise DlotkError(f"step bounds must be positive, got {self.bound.tolist()}")
        self.config = config or JacobianConfig()
        self._pairs: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.config.window)
        self.J_u = np.zeros((2 * N_KEYPOINTS, ACTION_DIM))
        self.n_updates = 0

    def reset(self, J: np.ndarray | None = None) -> None:
        """Forget every pair; start from ``J`` ``(26, 6)`` in dr units (default 0)."""
        self._pairs.clear()
        self.n_updates = 0
        self.J_u = np.zeros((2 * N_KEYPOINTS, ACTION_DIM)) if J is None else np.asarray(J) * self.bound

    def update(self, dr: np.ndarray, dX: np.ndarray) -> bool:
        """Add the pair (increment applied, shape change) and re-estimate.

        Args:
            dr: ``(2, 3)`` or ``(6,)`` the increment actually applied.
            dX: ``(13, 2)`` or ``(26,)`` the change of the keypoints it caused.

        Returns:
            Whether the pair was used (tiny motions and non-finite values are skipped).
        """
        u = np.asarray(dr, dtype=np.float64).reshape(ACTION_DIM) / self.bound
        x = np.asarray(dX, dtype=np.float64).reshape(2 * N_KEYPOINTS)
        if (
            not (np.all(np.isfinite(u)) and np.all(np.isfinite(x)))
            or np.linalg.norm(u) < self.config.min_motion
        ):
            return False
        self._pairs.append((u, x))
        S_uu, S_xu = self._moments()
        mu = self.config.ridge
        # J (S_uu + mu I) = S_xu + mu J_prev, solved as a symmetric 6 x 6 system.
        rhs = S_xu + mu * self.J_u
        self.J_u = np.asarray(np.linalg.solve(S_uu + mu * np.eye(ACTION_DIM), rhs.T).T, dtype=np.float64)
        self.n_updates += 1
        return True

    def _moments(self) -> tuple[np.ndarray, np.ndarray]:
        n = len(self._pairs)
        U = np.stack([p[0] for p in self._pairs])  # oldest first
        Xd = np.stack([p[1] for p in self._pairs])
        w = self.config.forgetting ** np.arange(n - 1, -1, -1, dtype=np.float64)
        return (U * w[:, None]).T @ U, (Xd * w[:, None]).T @ U

    @property
    def n_pairs(self) -> int:
        """Pairs in the window."""
        return len(self._pairs)

    @property
    def ready(self) -> bool:
        """Whether the window has excited all six directions (see the module docstring)."""
        if len(self._pairs) < self.config.min_pairs:
            return False
        S_uu, _ = self._moments()
        return bool(np.linalg.eigvalsh(S_uu)[0] >= self.config.min_excitation)

    def jacobian(self) -> np.ndarray:
        """The estimate ``J`` ``(26, 6)`` in env units (m of keypoint motion per m or rad)."""
        return self.J_u / self.bound

    def predict(self, dr: np.ndarray) -> np.ndarray:
        """Predicted keypoint change ``(13, 2)`` for an increment ``dr``."""
        u = np.asarray(dr, dtype=np.float64).reshape(ACTION_DIM) / self.bound
        return (self.J_u @ u).reshape(N_KEYPOINTS, 2)
