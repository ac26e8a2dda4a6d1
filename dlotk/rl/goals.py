"""Goal generators: where the training episodes' target shapes come from.

MBPO and SAC training ask a generator for the goal of every new environment episode. The
generator is refreshed at the start of each epoch with a :class:`GoalContext` (the real buffer,
the current policy and, for MBPO, the dynamics model), which is all the paper's self-curriculum
(Section IV-C: imagined evaluation of candidate goals, difficulty filter, weighted farthest
point sampling) needs; it plugs in behind the same :class:`GoalGenerator` interface.

This module has the paper's "no curriculum" variant, :class:`UniformBufferGoals`: a goal is a
DLO shape reached in an earlier real transition, drawn uniformly from the real buffer.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from dlotk.constants import N_KEYPOINTS
from dlotk.errors import DlotkError

if TYPE_CHECKING:
    from dlotk.models.ensemble import Ensemble
    from dlotk.rl.buffers import ReplayBuffer
    from dlotk.rl.sac import SAC
    from dlotk.sim.config import EnvConfig


@dataclass
class GoalContext:
    """What a generator may look at when an epoch starts.

    Attributes:
        epoch: The epoch about to start (0-based); -1 for the random-policy phase before it.
        real: The real replay buffer (every environment transition so far).
        agent: The current policy.
        model: The dynamics ensemble (MBPO), ``None`` for model-free training.
        env_config: The environment's configuration (rules, thresholds).
        rng: The trainer's generator; draws made through it are reproducible and resumable.
        initial_states: ``(n, rng) -> (X (n, 13, 2), r (n, 2, 3))``: ``n`` initial states
            as the environment starts its episodes (straight, or drawn from the bank).
        backend: Where model-based goal evaluation runs: ``"local"`` (this process) or
            ``"ray"`` (:func:`dlotk.rl.curriculum.evaluate_candidates`).
        address: The Ray cluster's address (``None``: the connected Ray or a local cluster).
        num_cpus: CPUs of a local Ray cluster.
        task_candidates: Candidate goals per Ray task.
    """

    epoch: int
    real: ReplayBuffer
    agent: SAC
    model: Ensemble | None
    env_config: EnvConfig
    rng: np.random.Generator
    initial_states: Callable[[int, np.random.Generator], tuple[np.ndarray, np.ndarray]]
    backend: str = "local"
    address: str | None = None
    num_cpus: int = 1
    task_candidates: int = 250  # dlotk.rl.curriculum.CANDIDATES_PER_TASK (imported lazily there)


class GoalGenerator(Protocol):
    """The interface the trainer uses; implementations must be resumable (state dicts)."""

    name: str

    def begin_epoch(self, context: GoalContext) -> dict[str, float]:
        """Prepare this epoch's goals; returns statistics for the run's metrics."""
        ...

    def sample(self, real: ReplayBuffer, rng: np.random.Generator) -> np.ndarray | None:
        """The goal ``(13, 2)`` of a new episode; ``None``: the episode's initial shape.

        ``real`` is the real buffer as it is now (it grows between epochs and within one).
        """
        ...

    def state_dict(self) -> dict[str, Any]:
        """State to checkpoint."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        ...


def reached_shapes(real: ReplayBuffer) -> np.ndarray:
    """The shapes ``X`` after every real transition, ``(n, 13, 2)`` (a view into the buffer)."""
    return real.next_obs[: real.size, : 2 * N_KEYPOINTS].reshape(-1, N_KEYPOINTS, 2)


class UniformBufferGoals:
    """Goals drawn uniformly from shapes reached in the real buffer (the paper's "no curriculum").

    Sampling reads the buffer at the moment of the draw, so shapes reached earlier in the same
    epoch are candidates too. With an empty buffer (the first episode of a run) the goal is the
    episode's own initial shape.
    """

    name = "uniform"

    def begin_epoch(self, context: GoalContext) -> dict[str, float]:
        """Nothing to prepare; reports how many shapes goals are drawn from."""
        return {"goal_candidates": float(len(context.real))}

    def sample(self, real: ReplayBuffer, rng: np.random.Generator) -> np.ndarray | None:
        """A shape reached in a uniformly drawn real transition, or ``None`` while there is none."""
        if len(real) == 0:
            return None
        shapes = reached_shapes(real)
        return np.array(shapes[int(rng.integers(len(shapes)))], dtype=np.float64)

    def state_dict(self) -> dict[str, Any]:
        """No state of its own: the buffer is rebuilt from the run's logs."""
        return {"name": self.name}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Check that the checkpoint was written by the same kind of generator."""
        if state.get("name") != self.name:
            raise DlotkError(f"checkpoint holds goal generator {state.get('name')!r}, not {self.name!r}")


VARIANTS = ("full", "no-difficulty", "no-diversity")
"""The self-curriculum's variants (:mod:`dlotk.rl.curriculum`): the paper's, and its two ablations."""

GENERATORS = ("uniform", *VARIANTS)
"""Goal generators by name: ``uniform`` (the paper's "no curriculum") and the self-curriculum's variants."""
