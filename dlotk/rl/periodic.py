"""Periodic evaluation during training: a fixed set of targets per initial condition.

The paper (Section V-B) evaluates the success rate "periodically throughout training" on "a
separate fixed test set of 50 random target shapes for each condition". Here that set is drawn
from the shipped bank of diverse reachable shapes (``datasets/diverse_shapes``) with a fixed
seed of its own, so every run, algorithm and seed is measured on the same targets, and every
target is known to be reachable (the bank holds states the simulator reached from straight).

* ``straight``: 50 bank shapes as goals, each episode starting from the straight DLO.
* ``diverse``: 50 (initial state, goal) pairs of distinct bank states.

These are training-time diagnostics, not the final evaluation suites of ``dlotk eval``, which
are generated separately and are never used while training. Episodes run the deterministic
policy (the squashed mean), up to the env's step limit, and end on success (error below
eps_RL = the reward's success threshold, 20 mm), a safety failure or the limit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dlotk.constants import N_KEYPOINTS, OBS_DIM
from dlotk.errors import DlotkError
from dlotk.sim.bank import ShapeBank
from dlotk.sim.config import EnvConfig, InitMode
from dlotk.sim.env import VecDLOEnv
from dlotk.sim.shapes import shape_error, straight_shape

if TYPE_CHECKING:
    from dlotk.logs.dataset import Dataset

PERIODIC_EVAL_SEED = 20_260_001
"""Seed of the periodic evaluation targets; the final suites use other seeds."""

Policy = Callable[[np.ndarray], np.ndarray]
"""Maps observations ``(B, 58)`` to actions ``(B, 6)`` in env units."""


@dataclass(frozen=True)
class PeriodicTargets:
    """A fixed evaluation set.

    Attributes:
        init: The initial condition.
        goals: Target shapes ``(n, 13, 2)``.
        init_X: Initial shapes ``(n, 13, 2)`` (``diverse``), else ``None``.
        init_r: Initial gripper poses ``(n, 2, 3)`` (``diverse``), else ``None``.
        source: Where the targets came from.
    """

    init: InitMode
    goals: np.ndarray
    init_X: np.ndarray | None = None
    init_r: np.ndarray | None = None
    source: str = ""

    def __len__(self) -> int:
        return int(self.goals.shape[0])

    def save(self, path: Path) -> None:
        """Write them as ``.npz`` (the run directory keeps the set it was measured on)."""
        arrays: dict[str, Any] = {
            "goals": self.goals,
            "init": np.array(self.init),
            "source": np.array(self.source),
        }
        if self.init_X is not None and self.init_r is not None:
            arrays |= {"init_X": self.init_X, "init_r": self.init_r}
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> PeriodicTargets:
        """Read :meth:`save`'s file."""
        try:
            z = np.load(path)
            init = str(z["init"])
            goals = np.asarray(z["goals"], dtype=np.float64)
            init_X = np.asarray(z["init_X"], dtype=np.float64) if "init_X" in z else None
            init_r = np.asarray(z["init_r"], dtype=np.float64) if "init_r" in z else None
            source = str(z["source"])
        except (OSError, KeyError, ValueError) as exc:
            raise DlotkError(
                f"evaluation targets {path} cannot be read ({exc}); delete it to redraw"
            ) from None
        if goals.ndim != 3 or goals.shape[1:] != (N_KEYPOINTS, 2):
            raise DlotkError(
                f"evaluation targets {path} have goals of shape {goals.shape}; delete it to redraw"
            )
        return cls(init, goals, init_X, init_r, source)  # type: ignore[arg-type]


def periodic_targets(
    init: InitMode, bank: ShapeBank, n: int = 50, seed: int = PERIODIC_EVAL_SEED
) -> PeriodicTargets:
    """The fixed periodic-evaluation set for ``init`` (see the module docstring).

    Args:
        init: ``"straight"`` or ``"diverse"``.
        bank: The shape bank to draw from.
        n: Number of targets.
        seed: Seed of the draw; the default is the one every training run uses.
    """
    if n < 1:
        raise ValueError(f"eval targets n={n} must be >= 1")
    if len(bank) < 2:
        raise DlotkError(
            f"the shape bank {bank.source} holds {len(bank)} states; evaluation needs at least 2"
        )
    rng = np.random.default_rng([seed, 0 if init == "straight" else 1])
    goal_idx = rng.choice(len(bank), size=n, replace=n > len(bank))
    if init == "straight":
        return PeriodicTargets("straight", bank.X[goal_idx].copy(), source=bank.source)
    if init != "diverse":
        raise DlotkError(f"init={init!r} is not one of 'straight', 'diverse'")
    start_idx = rng.integers(0, len(bank) - 1, size=n)
    start_idx = np.where(start_idx >= goal_idx, start_idx + 1, start_idx)  # never the goal itself
    return PeriodicTargets(
        "diverse", bank.X[goal_idx].copy(), bank.X[start_idx].copy(), bank.r[start_idx].copy(), bank.source
    )


@dataclass
class PeriodicResult:
    """Outcome of one evaluation.

    Attributes:
        success_rate: Fraction of targets reached within eps_RL.
        mean_min_error: Mean over targets of the smallest error along the episode (m).
        mean_final_error: Mean error at the episode's end (m).
        min_errors: Per target, the smallest error (m).
        successes: Per target, whether it was reached.
        steps: Environment steps the evaluation took.
        end_reasons: Count of each episode end.
        episode_ids: Logged episodes, in target order (empty when not logged).
    """

    success_rate: float
    mean_min_error: float
    mean_final_error: float
    min_errors: list[float]
    successes: list[bool]
    steps: int
    end_reasons: dict[str, int] = field(default_factory=dict)
    episode_ids: list[str] = field(default_factory=list)


def evaluate_policy(
    policy: Policy,
    targets: PeriodicTargets,
    config: EnvConfig,
    n_envs: int = 16,
    nthread: int = 2,
    dataset: Dataset | None = None,
    meta: dict[str, Any] | None = None,
    seed: int = 0,
    visuals: bool = False,
) -> PeriodicResult:
    """Run ``policy`` once towards every target, ``n_envs`` episodes at a time.

    Args:
        policy: Batched deterministic policy.
        targets: The evaluation set.
        config: Env configuration (``terminate_on_success`` should be on: success ends it).
        n_envs: Episodes in flight.
        nthread: Physics threads.
        dataset: When given, every evaluation episode is logged into it.
        meta: Extra metadata for the logged episodes.
        seed: Seed of the episodes' resets (only the simulator's settling uses it).
        visuals: The logged episodes also carry the Foxglove topics that viewers draw.
    """
    n = len(targets)
    n_slots = max(1, min(n_envs, n))
    venv = VecDLOEnv(n_slots, config, nthread=nthread)
    threshold = config.reward.success_threshold
    ids = dataset.allocate_ids(n) if dataset is not None else []
    min_err = np.full(n, np.inf)
    final_err = np.zeros(n)
    success = np.zeros(n, dtype=bool)
    reasons: dict[str, int] = {}
    slot_target: list[int | None] = [None] * n_slots
    writers: list[Any] = [None] * n_slots
    obs = np.zeros((n_slots, OBS_DIM))
    pending = list(range(n))[::-1]
    steps = 0

    def start(slot: int) -> None:
        j = pending.pop()
        state = None
        if targets.init_X is not None and targets.init_r is not None:
            state = (targets.init_X[j], targets.init_r[j])
        o, info = venv.reset_one(slot, seed=seed + j, goal=targets.goals[j], init=targets.init, state=state)
        obs[slot] = o
        min_err[j] = info["error"]
        slot_target[slot] = j
        if dataset is not None:
            w = dataset.writer(
                ids[j], {**(meta or {}), "eval_target": j, "init": targets.init}, visuals=visuals
            )
            venv.log_reset(w, slot, info["error"])
            writers[slot] = w

    try:
        for slot in range(n_slots):
            start(slot)
        while any(t is not None for t in slot_target):
            active = np.array([s for s in range(n_slots) if slot_target[s] is not None])
            actions = np.asarray(policy(obs[active]), dtype=np.float64).reshape(len(active), -1)
            o, rew, term, trunc, infos = venv.step(actions, active)
            steps += len(active)
            for k, s in enumerate(active):
                j = slot_target[s]
                assert j is not None
                obs[s] = o[k]
                info = infos[k]
                min_err[j] = min(min_err[j], info["error"])
                if writers[s] is not None:
                    venv.log_step(writers[s], s, info, rew[k], term[k], trunc[k], "rl")
                if term[k] or trunc[k]:
                    final_err[j] = info["error"]
                    success[j] = bool(min_err[j] < threshold)
                    reasons[info["end_reason"]] = reasons.get(info["end_reason"], 0) + 1
                    if writers[s] is not None:
                        writers[s].close(info["end_reason"])
                        writers[s] = None
                    slot_target[s] = None
                    if pending:
                        start(int(s))
    finally:
        for w in writers:
            if w is not None:
                w.abort()
    return PeriodicResult(
        success_rate=float(success.mean()),
        mean_min_error=float(min_err.mean()),
        mean_final_error=float(final_err.mean()),
        min_errors=min_err.tolist(),
        successes=success.tolist(),
        steps=steps,
        end_reasons=reasons,
        episode_ids=ids,
    )


def initial_errors(targets: PeriodicTargets, length: float) -> np.ndarray:
    """Error of each target's initial shape to its goal (m): how hard the set is."""
    start = (
        targets.init_X
        if targets.init_X is not None
        else np.broadcast_to(straight_shape(length), targets.goals.shape)
    )
    return shape_error(start, targets.goals)
