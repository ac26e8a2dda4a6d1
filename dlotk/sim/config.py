"""Configuration of the DLO shape-control environment, validated on creation.

Choices where the paper is silent, with the reason for each:

* **Control period 0.2 s (5 Hz), 100 physics substeps of 2 ms.** With the paper's joint
  damping (0.2 N m s/rad) and stiffness (0.196 N m/rad) the chain relaxes with a time
  constant c/k of about 1 s, so a shape read right after a gripper move lags the
  quasi-static shape. Moving the grippers during the first half of the period (a
  smoothstep, so the mocap clamp imposes no velocity jump) and holding during the second
  keeps the mean lag to about 2 mm for a 10 mm step (measured: 4 mm at 0.1 s periods,
  2.1 mm at 0.2 s), which keeps X close to a Markov state for the dynamics model, at 5 Hz,
  a rate a UR arm with an overhead camera follows easily.
* **Per-step bounds 10 mm per axis and 0.05 rad of yaw per gripper.** A 10 mm step moves
  the keypoints by about 10 mm RMS, so 250 steps span the whole workspace while one step
  stays well inside the 20-30 mm stage thresholds the controllers work with.
* **Stretch limit 1.01 L** between the grippers: the chain is inextensible, so beyond the
  DLO length the weld is being pulled apart; 5 mm past full length is treated as
  overstretching (the paper's failure condition) rather than any slack configuration.
  Ends bent by the gripper yaws shorten the span a DLO can bridge, so the simulator also
  fails an episode when the right clamp is pulled more than 2 mm off the DLO's end.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from dlotk.constants import EPS_RL
from dlotk.sim.model import MaterialParams

InitMode = Literal["straight", "diverse"]


def _check_range(name: str, value: float, lo: float, hi: float) -> None:
    if not (math.isfinite(value) and lo <= value <= hi):
        raise ValueError(f"{name}={value!r} is out of range [{lo:g}, {hi:g}]")


@dataclass(frozen=True)
class WorkspaceBox:
    """Safe box of one gripper in the table frame: bounds on x (m), y (m) and yaw (rad)."""

    x: tuple[float, float]
    y: tuple[float, float]
    yaw: tuple[float, float] = (-2.0, 2.0)

    def __post_init__(self) -> None:
        for name, (lo, hi) in (("x", self.x), ("y", self.y), ("yaw", self.yaw)):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"workspace box {name} bounds {lo, hi} must be finite with low < high")

    def contains(self, pose: tuple[float, float, float] | Any) -> bool:
        """Whether ``(x, y, yaw)`` lies inside the box (bounds included)."""
        x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
        return (
            self.x[0] <= x <= self.x[1] and self.y[0] <= y <= self.y[1] and self.yaw[0] <= yaw <= self.yaw[1]
        )


def _default_boxes() -> tuple[WorkspaceBox, WorkspaceBox]:
    # Separate boxes left and right of the centre so that the two arms can never meet;
    # each is 0.35 m x 0.4 m around the straight-DLO grasp point at x = -/+ 0.25 m.
    return (
        WorkspaceBox(x=(-0.40, -0.05), y=(-0.20, 0.20)),
        WorkspaceBox(x=(0.05, 0.40), y=(-0.20, 0.20)),
    )


UNSAFE_COSTS = ("none", "hold", "forever")
"""What an unsafe end costs: nothing (the paper), holding the current error to the time limit, or for ever."""


@dataclass(frozen=True)
class RewardConfig:
    """Reward of Section IV-B, every constant configurable.

    The reward is ``-error_weight * e``, plus a bonus the first time e drops below each
    milestone, plus a large bonus on success (e < success_threshold).

    An unsafe end (out of bounds, overstretch, a diverged simulation) terminates the episode.
    The paper charges nothing for it, so with ``-error_weight * e`` per step a policy that does
    not expect to succeed collects more return by quitting early than by staying (issue 19).
    ``unsafe_cost="hold"`` (a deviation from the paper, off by default) charges an unsafe end
    what staying would have cost: holding the current error ``e`` for the rest of the episode,
    discounted, ``-error_weight * e * sum_{k=1}^{n} g^k`` with ``n`` the steps left before the
    time limit and ``g = unsafe_discount``, times ``unsafe_scale``. It is the reward term
    ``unsafe`` (0 otherwise). At scale 1 quitting is exactly as good as holding the error, so a
    policy that expects its error to grow (an exploring one does) still gains by quitting;
    a scale above 1 makes quitting strictly worse than holding.

    ``unsafe_cost="forever"`` charges holding ``e`` for ever, ``-error_weight * e * g / (1 - g)``
    (times ``unsafe_scale``), whatever the step. That is what SAC's critic values staying at
    ``e`` at: it bootstraps through the time limit (the observation has no clock), so under
    ``"hold"``, whose cost shrinks as the time limit nears (to about 40 % of it with 50 steps
    left), quitting late in an episode looks cheaper to the critic than staying, and in the
    model's rollouts, which count steps from each branch, it looks dearer.

    Attributes:
        error_weight: Penalty per metre of shape error, per step.
        milestones: Error thresholds (m) that each pay ``milestone_bonus`` once per episode.
        milestone_bonus: Bonus per milestone passed.
        success_threshold: eps_RL (m); the episode succeeds (and terminates) below it.
        success_bonus: Bonus paid on success.
        unsafe_cost: ``"none"`` (the paper's reward), ``"hold"`` or ``"forever"`` (see above).
        unsafe_discount: The discount ``g`` of those costs (SAC's gamma).
        unsafe_scale: Multiplier of those costs, in [1, 100]; 1 with ``"none"``.
    """

    error_weight: float = 10.0
    milestones: tuple[float, ...] = (0.10, 0.07, 0.05, 0.03)
    milestone_bonus: float = 1.0
    success_threshold: float = EPS_RL
    success_bonus: float = 10.0
    unsafe_cost: str = "none"
    unsafe_discount: float = 0.99
    unsafe_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.unsafe_cost not in UNSAFE_COSTS:
            raise ValueError(
                f"reward unsafe_cost {self.unsafe_cost!r} is not one of {', '.join(UNSAFE_COSTS)}"
            )
        if not 0.0 < self.unsafe_discount < 1.0:
            raise ValueError(f"reward unsafe_discount {self.unsafe_discount} must be in (0, 1)")
        _check_range("reward unsafe_scale", self.unsafe_scale, 1.0, 100.0)
        if self.unsafe_cost == "none" and self.unsafe_scale != 1.0:
            raise ValueError(
                f"reward unsafe_scale {self.unsafe_scale} scales an unsafe-end cost; use unsafe_cost 'hold' or 'forever' with it"
            )
        _check_range("reward error_weight", self.error_weight, 0.0, 1e6)
        _check_range("reward milestone_bonus", self.milestone_bonus, 0.0, 1e6)
        _check_range("reward success_threshold", self.success_threshold, 1e-4, 1.0)
        _check_range("reward success_bonus", self.success_bonus, 0.0, 1e6)
        for m in self.milestones:
            _check_range("reward milestone", m, 1e-4, 10.0)


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines the environment; logged with every episode.

    Attributes:
        material: DLO material (the paper's DLO by default).
        timestep: Physics step (s).
        substeps: Physics steps per control step; control period = timestep * substeps.
        move_fraction: Fraction of the control period over which the grippers move.
        max_step_pos: Bound on |dx| and |dy| of each gripper per step (m).
        max_step_yaw: Bound on |dyaw| of each gripper per step (rad).
        boxes: Workspace box of the left and the right gripper.
        stretch_limit: Largest gripper distance, as a multiple of the DLO length.
        max_clamp_gap: Largest distance (m) between the DLO's right end and its gripper
            before the simulated DLO counts as overstretched.
        max_steps: Steps before the episode is truncated (a time limit, never terminal).
        init: Initial condition, ``"straight"`` or ``"diverse"``.
        shape_bank: Dataset folder of diverse reachable shapes (``None``: the shipped one).
        settle_time: Seconds of physics with still grippers after setting a diverse shape.
        terminate_on_success: End the episode when e < eps_RL.
        reward: Reward constants.
    """

    material: MaterialParams = field(default_factory=MaterialParams)
    timestep: float = 0.002
    substeps: int = 100
    move_fraction: float = 0.5
    max_step_pos: float = 0.01
    max_step_yaw: float = 0.05
    boxes: tuple[WorkspaceBox, WorkspaceBox] = field(default_factory=_default_boxes)
    stretch_limit: float = 1.01
    max_clamp_gap: float = 0.002
    max_steps: int = 250
    init: InitMode = "straight"
    shape_bank: str | None = None
    settle_time: float = 0.6
    terminate_on_success: bool = True
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        _check_range("timestep", self.timestep, 1e-5, 0.02)
        _check_range("substeps", self.substeps, 1, 10_000)
        _check_range("move_fraction", self.move_fraction, 0.01, 1.0)
        _check_range("max_step_pos", self.max_step_pos, 1e-5, 0.1)
        _check_range("max_step_yaw", self.max_step_yaw, 1e-5, 0.5)
        _check_range("stretch_limit", self.stretch_limit, 1.0, 1.5)
        _check_range("max_clamp_gap", self.max_clamp_gap, 1e-5, 0.1)
        _check_range("max_steps", self.max_steps, 1, 1_000_000)
        _check_range("settle_time", self.settle_time, 0.0, 10.0)
        if self.init not in ("straight", "diverse"):
            raise ValueError(f"init={self.init!r} is not one of 'straight', 'diverse'")
        if len(self.boxes) != 2:
            raise ValueError("boxes must hold exactly two workspace boxes (left, right)")

    def step_bounds(self) -> np.ndarray:
        """Bound on ``|dr|`` per step, ``(2, 3)``: ``(x, y, yaw)`` of each gripper."""
        return np.tile([self.max_step_pos, self.max_step_pos, self.max_step_yaw], (2, 1))

    @property
    def control_period(self) -> float:
        """Seconds per control step."""
        return self.timestep * self.substeps

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict for logging."""
        return asdict(self)
