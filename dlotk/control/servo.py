"""Jacobian-based visual servoing, the paper's small-deformation stage.

``dr = lambda J^+ (X^d - X)`` with ``lambda = 0.05``: each step asks for 5 % of the
Gauss-Newton correction, so the DLO creeps onto the target rather than overshooting a
linearisation that only holds near the current shape. ``J^+`` is the damped pseudo-inverse
``(J_u^T J_u + rho^2 I)^-1 J_u^T`` of the bound-scaled Jacobian (``rho = 1 mm`` of keypoint
motion per full step: it only matters in directions that barely move the DLO), and the
increment is clipped to the env's step bounds.

On its own the servo starts with no Jacobian: it first makes small probing motions, one axis
at a time (30 % of the step bound; lateral axes first, x towards the centre), until
the estimator is ready (:class:`~dlotk.control.jacobian.OnlineJacobian`); six steps when
every motion is informative. It probes again whenever the window stops spanning all six
directions (the servo's own motions shrink and align as it converges). Those steps count as
the episode's steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dlotk.constants import ACTION_DIM
from dlotk.control.base import split_observation, step_bound
from dlotk.control.jacobian import JacobianConfig, OnlineJacobian
from dlotk.sim.config import EnvConfig
from dlotk.sim.shapes import shape_error

# Probe directions (x, y, yaw of the left, then the right gripper). x moves towards the
# centre (left +x, right -x): away from the centre a taut DLO would be overstretched. The
# lateral axes go first: a straight DLO pushed along its axis buckles (a 3 mm push bows it by
# about 20 mm, to a side set by the cable's imperfection), a jump no linear estimate can use.
_PROBE_SIGNS = np.array([1.0, 1.0, 1.0, -1.0, 1.0, 1.0])
_PROBE_ORDER = (1, 2, 4, 5, 0, 3)


@dataclass(frozen=True)
class ServoConfig:
    """Parameters of :class:`VisualServo` (see the module docstring).

    Attributes:
        gain: ``lambda``.
        damping: ``rho`` in metres of keypoint motion per full step.
        probe: Size of a probing motion as a fraction of the step bound.
        jacobian: The online estimator's parameters.
    """

    gain: float = 0.05
    damping: float = 1e-3
    probe: float = 0.3
    jacobian: JacobianConfig = field(default_factory=JacobianConfig)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gain) and 0 < self.gain <= 10):
            raise ValueError(f"servo gain={self.gain} is out of range (0, 10]")
        if not (math.isfinite(self.damping) and self.damping >= 0):
            raise ValueError(f"servo damping={self.damping} must be finite and >= 0")
        if not (math.isfinite(self.probe) and 0 < self.probe <= 1):
            raise ValueError(f"servo probe={self.probe} must be in (0, 1]")


def servo_step(J_u: np.ndarray, error: np.ndarray, gain: float, damping: float) -> np.ndarray:
    """Scaled increment ``u = gain (J_u^T J_u + damping^2 I)^-1 J_u^T error``, clipped to ``[-1, 1]``.

    Args:
        J_u: ``(26, 6)`` Jacobian per unit of scaled action.
        error: ``(26,)`` ``X^d - X``.
        gain: ``lambda``.
        damping: ``rho``.
    """
    A = J_u.T @ J_u + damping**2 * np.eye(J_u.shape[1])
    return np.clip(gain * np.linalg.solve(A, J_u.T @ error), -1.0, 1.0)


class VisualServo:
    """The visual servo on its own, or as the second stage of :class:`~dlotk.control.TwoStage`.

    Args:
        env_config: The env (its step bounds scale and clip the increments).
        config: Gain, damping, probing and the Jacobian estimator.
    """

    name = "servo"

    def __init__(self, env_config: EnvConfig, config: ServoConfig | None = None) -> None:
        self.config = config or ServoConfig()
        self.bound = step_bound(env_config)
        self.jacobian = OnlineJacobian(self.bound, self.config.jacobian)
        self.goal: np.ndarray | None = None
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._n_probes = 0

    def reset(self, goal: np.ndarray | None = None) -> None:
        """Start an episode: no Jacobian, no previous motion."""
        self.goal = None if goal is None else np.asarray(goal, dtype=np.float64).reshape(-1, 2)
        self.jacobian.reset()
        self._last = None
        self._n_probes = 0

    # -- the pieces the two-stage controller drives ------------------------------------------
    def observe(self, X: np.ndarray) -> None:
        """Update the Jacobian with the last increment and the shape change it caused."""
        if self._last is not None:
            X_prev, dr = self._last
            self.jacobian.update(dr, np.asarray(X) - X_prev)
        self._last = None

    def note(self, X: np.ndarray, dr: np.ndarray) -> None:
        """Remember the increment sent from shape ``X`` (the next :meth:`observe` learns from it)."""
        self._last = (np.array(X, dtype=np.float64), np.array(dr, dtype=np.float64).reshape(ACTION_DIM))

    def executed(self, dr: np.ndarray) -> None:
        """The increment actually applied (after clipping) replaces the one sent."""
        if self._last is not None:
            self._last = (self._last[0], np.array(dr, dtype=np.float64).reshape(ACTION_DIM))

    def command(self, X: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, str]:
        """``(dr (2, 3), stage)``: a probing motion while the Jacobian is not ready, else the servo law."""
        # Probing whenever the window no longer spans all six directions (persistent
        # excitation): the servo's own motions are small and alike, and with the first six
        # probes alone the estimate was too crude (measured on nine 20-64 mm cases: probing
        # once, 3 converged and 6 overstretched; re-probing, 8 reached 1.3 mm or less).
        if not self.jacobian.ready:
            axis = _PROBE_ORDER[self._n_probes % ACTION_DIM]
            # Later rounds flip y and yaw every other round, so repeated probing does not drift.
            flip = axis % 3 != 0 and (self._n_probes // ACTION_DIM) % 2 == 1
            sign = _PROBE_SIGNS[axis] * (-1.0 if flip else 1.0)
            u = np.zeros(ACTION_DIM)
            u[axis] = sign * self.config.probe
            self._n_probes += 1
            return (u * self.bound).reshape(2, 3), "probe"
        e = (np.asarray(goal) - np.asarray(X)).reshape(-1)
        u = servo_step(self.jacobian.J_u, e, self.config.gain, self.config.damping)
        return (u * self.bound).reshape(2, 3), "servo"

    # -- the controller interface ------------------------------------------------------------
    def act(self, observation: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Increment for the flat observation (see :class:`~dlotk.control.Controller`)."""
        X, _, obs_goal = split_observation(observation)
        goal = obs_goal if self.goal is None else self.goal
        self.observe(X)
        dr, stage = self.command(X, goal)
        self.note(X, dr)
        return dr, {"stage": stage, "error": float(shape_error(X, goal))}
