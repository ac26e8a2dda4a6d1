"""The paper's two-stage controller: the RL policy for large deformations, the servo for the rest.

The policy acts while the shape error is at least ``eps`` (30 mm); below it the visual servo
takes over. The Jacobian is updated from every transition of the episode, the RL stage's
included, so the servo starts with an estimate of the current shape's Jacobian and no probing
(it probes only if the RL stage's motions did not excite all six directions, e.g. a case that
starts below ``eps``).

**Hysteresis.** Once the servo acts, control returns to the policy only if the error rises
above ``eps + hysteresis`` (default 10 mm): near the threshold a single step could otherwise
swap the stages back and forth, and the policy, trained to reach 20 mm, would undo the servo's
fine work whenever noise pushed the error just past 30 mm.

**Stall handover** (not in the paper). If the policy has not lowered its best error by
``stall_improvement`` (2 mm) for ``stall_steps`` (20) steps while still above ``eps``, the
servo takes over there too, and control returns to the policy only if the error rises more
than ``hysteresis`` above where the servo started. A policy trained to 20 mm that parks the
DLO at 31 mm, or wanders at 60 mm, would otherwise hold the controller until the step limit,
while the servo, with a Jacobian already estimated from the policy's motions, often finishes
from there (``stall_steps = 0`` turns it off: the paper's rule alone).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dlotk.constants import EPS_HANDOVER
from dlotk.control.base import Controller, split_observation
from dlotk.control.servo import ServoConfig, VisualServo
from dlotk.sim.config import EnvConfig
from dlotk.sim.shapes import shape_error


@dataclass(frozen=True)
class TwoStageConfig:
    """Parameters of :class:`TwoStage`.

    Attributes:
        eps: The switching threshold (m).
        hysteresis: Extra error (m) above ``eps`` (or above the error at a stall handover)
            before the policy takes control back.
        stall_steps: Steps without ``stall_improvement`` before the servo takes over above
            ``eps`` (0: never).
        stall_improvement: Least improvement of the best error (m) that counts as progress.
        servo: The second stage's parameters.
    """

    eps: float = EPS_HANDOVER
    hysteresis: float = 0.01
    stall_steps: int = 20
    stall_improvement: float = 0.002
    servo: ServoConfig = field(default_factory=ServoConfig)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.eps) and 0 < self.eps <= 1):
            raise ValueError(f"two-stage eps={self.eps} is out of range (0, 1] m")
        if not (math.isfinite(self.hysteresis) and 0 <= self.hysteresis <= 1):
            raise ValueError(f"two-stage hysteresis={self.hysteresis} is out of range [0, 1] m")
        if not 0 <= self.stall_steps <= 100_000:
            raise ValueError(f"two-stage stall_steps={self.stall_steps} is out of range [0, 100000]")
        if not (math.isfinite(self.stall_improvement) and self.stall_improvement >= 0):
            raise ValueError(f"two-stage stall_improvement={self.stall_improvement} must be >= 0")


class TwoStage:
    """RL policy above ``eps``, visual servo below (see the module docstring).

    Args:
        policy: The large-deformation controller (a trained policy).
        env_config: The env (step bounds for the servo).
        config: Threshold, hysteresis and servo parameters.
    """

    name = "two-stage"

    def __init__(
        self, policy: Controller, env_config: EnvConfig, config: TwoStageConfig | None = None
    ) -> None:
        self.policy = policy
        self.config = config or TwoStageConfig()
        self.servo = VisualServo(env_config, self.config.servo)
        self.goal: np.ndarray | None = None
        self.stage = "rl"
        self.switches = 0
        self._ceiling = self.config.eps + self.config.hysteresis
        self._best = math.inf
        self._since_best = 0

    def reset(self, goal: np.ndarray | None = None) -> None:
        """Start an episode in the RL stage with an empty Jacobian window."""
        self.goal = None if goal is None else np.asarray(goal, dtype=np.float64).reshape(-1, 2)
        self.policy.reset(goal)
        self.servo.reset(goal)
        self.stage = "rl"
        self.switches = 0
        self._ceiling = self.config.eps + self.config.hysteresis
        self._best = math.inf
        self._since_best = 0

    def act(self, observation: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Increment for the flat observation; ``info["stage"]`` is ``rl``, ``servo`` or ``probe``."""
        X, _, obs_goal = split_observation(observation)
        goal = obs_goal if self.goal is None else self.goal
        self.servo.observe(X)  # every transition, in both stages
        e = float(shape_error(X, goal))
        cfg = self.config
        if self.stage == "rl":
            if e < self._best - cfg.stall_improvement:
                self._best, self._since_best = e, 0
            else:
                self._since_best += 1
            stalled = cfg.stall_steps > 0 and self._since_best >= cfg.stall_steps
            if e < cfg.eps or stalled:
                self.stage, self.switches = "servo", self.switches + 1
                self._ceiling = max(cfg.eps, e) + cfg.hysteresis
        elif e > self._ceiling:
            self.stage, self.switches = "rl", self.switches + 1
            self._best, self._since_best = e, 0
        if self.stage == "rl":
            dr, _ = self.policy.act(observation)
            stage = "rl"
        else:
            dr, stage = self.servo.command(X, goal)
        dr = np.asarray(dr, dtype=np.float64).reshape(2, 3)
        self.servo.note(X, dr)
        return dr, {"stage": stage, "error": e, "switches": self.switches}

    def executed(self, dr: np.ndarray) -> None:
        """The increment actually applied, for the Jacobian."""
        self.servo.executed(dr)
