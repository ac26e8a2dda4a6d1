"""Replay buffers for SAC and MBPO: a ring buffer, real data from dlotk datasets, mixed sampling.

Storage is preallocated numpy **float32**: the networks compute in float32, and float32 holds
a position of 0.5 m to 0.03 µm, far below anything the simulator or the camera resolves, at
half the memory and copy time of float64 (a synthetic MBPO buffer holds millions of rows).

Only ``terminated`` reaches a sampled :class:`TransitionBatch`, because it is the one flag the
Bellman target may use: a time-limit truncation is not a terminal state and must bootstrap.
``truncated`` is stored for bookkeeping (episode boundaries, statistics) and never sampled, so
there is no ``done`` to misuse.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch
from numpy.typing import ArrayLike

from dlotk.constants import ACTION_DIM, OBS_DIM
from dlotk.errors import DlotkError

if TYPE_CHECKING:
    from dlotk.logs.cache import Transitions


class TransitionBatch(NamedTuple):
    """A sampled batch of transitions as float32 torch tensors.

    Attributes:
        obs: Observations ``(B, obs_dim)``.
        action: Actions in env units ``(B, act_dim)``.
        reward: ``(B,)``.
        next_obs: Observations after the action ``(B, obs_dim)``.
        terminated: ``(B,)`` 1.0 where ``next_obs`` is a true terminal state (no bootstrap).
    """

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor


def observations_from_transitions(t: Transitions) -> tuple[np.ndarray, np.ndarray]:
    """``(obs, next_obs)`` of a dataset's transitions, laid out like the env's observation.

    ``obs = concat(X, r, goal)`` and ``next_obs = concat(X_next, r_next, goal_next)``, each part
    flattened row-major, as :func:`dlotk.sim.env.make_observation` builds them.
    """
    n = len(t)
    obs = np.concatenate([t.X.reshape(n, -1), t.r.reshape(n, -1), t.goal.reshape(n, -1)], axis=1)
    nxt = np.concatenate(
        [t.X_next.reshape(n, -1), t.r_next.reshape(n, -1), t.goal_next.reshape(n, -1)], axis=1
    )
    return obs, nxt


class ReplayBuffer:
    """Preallocated ring buffer of transitions (numpy float32), optionally growing.

    A ring buffer (``grow=False``) overwrites its oldest rows once full: that is the synthetic
    MBPO buffer, which keeps the rollouts of the last few epochs. A growing buffer
    (``grow=True``) doubles its storage instead and never forgets: that is the real buffer,
    which holds every logged environment step.

    Args:
        capacity: Rows held (ring) or initially allocated (growing).
        obs_dim: Observation size (58 for the DLO env).
        act_dim: Action size (6 for the DLO env).
        grow: Double the storage when full instead of overwriting the oldest rows.
        device: Where sampled batches are put.
    """

    def __init__(
        self,
        capacity: int,
        obs_dim: int = OBS_DIM,
        act_dim: int = ACTION_DIM,
        grow: bool = False,
        device: str | torch.device = "cpu",
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity={capacity} must be >= 1")
        self.obs_dim, self.act_dim, self.grow = obs_dim, act_dim, grow
        self.device = torch.device(device)
        self._alloc(capacity)
        self.ptr = 0  # next row to write
        self.size = 0
        self._episodes: set[str] = set()  # dataset episodes already added (see add_transitions)

    def _alloc(self, capacity: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, self.obs_dim), dtype=np.float32)
        self.action = np.zeros((capacity, self.act_dim), dtype=np.float32)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.next_obs = np.zeros((capacity, self.obs_dim), dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.truncated = np.zeros(capacity, dtype=bool)

    def _fields(self) -> tuple[np.ndarray, ...]:
        return self.obs, self.action, self.reward, self.next_obs, self.terminated, self.truncated

    def __len__(self) -> int:
        return self.size

    @classmethod
    def for_model_rollouts(
        cls,
        rollout_length: int,
        rollouts_per_epoch: int,
        retain_epochs: int,
        obs_dim: int = OBS_DIM,
        act_dim: int = ACTION_DIM,
        device: str | torch.device = "cpu",
    ) -> ReplayBuffer:
        """The synthetic MBPO buffer: a ring holding ``retain_epochs`` epochs of model rollouts.

        Args:
            rollout_length: Model steps per branched rollout.
            rollouts_per_epoch: Rollouts started per epoch (over all rollout rounds of an epoch).
            retain_epochs: Epochs of rollouts kept before the oldest are overwritten.
            obs_dim: Observation size.
            act_dim: Action size.
            device: Where sampled batches are put.
        """
        for name, v in (
            ("rollout_length", rollout_length),
            ("rollouts_per_epoch", rollouts_per_epoch),
            ("retain_epochs", retain_epochs),
        ):
            if v < 1:
                raise ValueError(f"{name}={v} must be >= 1")
        return cls(rollout_length * rollouts_per_epoch * retain_epochs, obs_dim, act_dim, False, device)

    def add(
        self,
        obs: ArrayLike,
        action: ArrayLike,
        reward: ArrayLike,
        next_obs: ArrayLike,
        terminated: ArrayLike,
        truncated: ArrayLike,
    ) -> None:
        """Add one transition or a batch (leading axis); actions may be ``(..., 2, 3)``.

        Args:
            obs: ``(obs_dim,)`` or ``(n, obs_dim)``.
            action: ``(act_dim,)``, ``(n, act_dim)`` or ``(n, 2, 3)``, in env units.
            reward: Scalar or ``(n,)``.
            next_obs: Same shape as ``obs``.
            terminated: True terminal state (the target does not bootstrap), scalar or ``(n,)``.
            truncated: Cut by a time limit (bookkeeping only; the target bootstraps).
        """
        o = np.asarray(obs, dtype=np.float32).reshape(-1, self.obs_dim)
        n = o.shape[0]
        a = np.asarray(action, dtype=np.float32).reshape(n, self.act_dim)
        no = np.asarray(next_obs, dtype=np.float32).reshape(n, self.obs_dim)
        rew = np.broadcast_to(np.asarray(reward, dtype=np.float32).reshape(-1), (n,))
        term = np.broadcast_to(np.asarray(terminated, dtype=bool).reshape(-1), (n,))
        trunc = np.broadcast_to(np.asarray(truncated, dtype=bool).reshape(-1), (n,))
        if np.any(term & trunc):
            raise DlotkError("a transition is both terminated and truncated; gymnasium envs report one")
        if n == 0:
            return
        if self.grow and self.size + n > self.capacity:
            self._resize(max(2 * self.capacity, self.size + n))
        cols: tuple[np.ndarray, ...] = (o, a, rew, no, term, trunc)
        if n > self.capacity:  # a ring keeps only the newest rows, where a row-by-row add puts them
            cols = tuple(c[-self.capacity :] for c in cols)
            self.ptr = (self.ptr + n - self.capacity) % self.capacity
            n = self.capacity
        idx = (self.ptr + np.arange(n)) % self.capacity
        for dst, src in zip(self._fields(), cols, strict=True):
            dst[idx] = src
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def _resize(self, capacity: int) -> None:
        # Only growing buffers resize, and they never wrap, so rows 0..size-1 are in order.
        old = [a[: self.size] for a in self._fields()]
        self._alloc(capacity)
        for dst, src in zip(self._fields(), old, strict=True):
            dst[: self.size] = src
        self.ptr = self.size

    def add_transitions(self, t: Transitions) -> int:
        """Add a dataset's transitions, skipping episodes this buffer already holds.

        Call it again with ``Dataset.open(p).transitions()`` after more episodes have been
        logged: only the new episodes' rows are added (episodes are matched by id, so a
        reordered dataset adds nothing twice). Transitions without episode ids are all added.

        Returns:
            The number of rows added.
        """
        if t.episode_ids:
            new = [i for i, e in enumerate(t.episode_ids) if e not in self._episodes]
            rows = np.isin(t.episode, np.asarray(new, dtype=np.int64))
            self._episodes.update(t.episode_ids[i] for i in new)
        else:
            rows = np.ones(len(t), dtype=bool)
        obs, nxt = observations_from_transitions(t)
        n = len(t)
        action = t.dr.reshape(n, -1)
        self.add(obs[rows], action[rows], t.reward[rows], nxt[rows], t.terminated[rows], t.truncated[rows])
        return int(rows.sum())

    @classmethod
    def from_transitions(
        cls,
        t: Transitions,
        capacity: int | None = None,
        grow: bool = True,
        device: str | torch.device = "cpu",
    ) -> ReplayBuffer:
        """A buffer filled from ``Dataset.open(path).transitions()``.

        Args:
            t: The dataset's transitions.
            capacity: Initial rows allocated; by default twice the dataset (room to grow).
            grow: Keep every row (the real buffer) rather than a ring.
            device: Where sampled batches are put.
        """
        n = len(t)
        obs_dim = int(np.prod(t.X.shape[1:]) + np.prod(t.r.shape[1:]) + np.prod(t.goal.shape[1:]))
        act_dim = int(np.prod(t.dr.shape[1:]))
        buf = cls(capacity or max(2 * n, 1), obs_dim, act_dim, grow, device)
        buf.add_transitions(t)
        return buf

    def indices(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` uniformly drawn row indices (with replacement)."""
        if self.size == 0:
            raise DlotkError("cannot sample from an empty replay buffer; add transitions first")
        return rng.integers(0, self.size, size=n)

    def sample(self, n: int, rng: np.random.Generator) -> TransitionBatch:
        """``n`` transitions drawn uniformly with replacement, as torch tensors on ``device``."""
        return _to_batch([self._gather(self.indices(n, rng))], self.device)

    def _gather(self, idx: np.ndarray) -> tuple[np.ndarray, ...]:
        return self.obs[idx], self.action[idx], self.reward[idx], self.next_obs[idx], self.terminated[idx]


def _to_batch(parts: list[tuple[np.ndarray, ...]], device: torch.device) -> TransitionBatch:
    cols = [p[0] if len(parts) == 1 else np.concatenate(p) for p in zip(*parts, strict=True)]
    return TransitionBatch(*(torch.from_numpy(c).to(device, non_blocking=True) for c in cols))


def sample_mixed(
    real: ReplayBuffer,
    synthetic: ReplayBuffer,
    n: int,
    synthetic_fraction: float,
    rng: np.random.Generator,
) -> TransitionBatch:
    """One batch with ``round(n * synthetic_fraction)`` synthetic rows and the rest real.

    The split is exact inside every batch (the paper: 99 % synthetic, 1 % real), not a coin
    per row. While the synthetic buffer is empty (before the first model rollouts) the whole
    batch is real; while the real one is empty, it is all synthetic. Real rows come first.

    Args:
        real: Environment transitions.
        synthetic: Model rollouts.
        n: Batch size.
        synthetic_fraction: Share of synthetic rows, in [0, 1].
        rng: Source of the indices.
    """
    if not 0.0 <= synthetic_fraction <= 1.0:
        raise ValueError(f"synthetic_fraction={synthetic_fraction} must be in [0, 1]")
    if len(real) == 0 and len(synthetic) == 0:
        raise DlotkError("both replay buffers are empty; collect real transitions first")
    n_syn = round(n * synthetic_fraction)
    if len(synthetic) == 0:
        n_syn = 0
    elif len(real) == 0:
        n_syn = n
    parts = []
    if n - n_syn > 0:
        parts.append(real._gather(real.indices(n - n_syn, rng)))
    if n_syn > 0:
        parts.append(synthetic._gather(synthetic.indices(n_syn, rng)))
    return _to_batch(parts, real.device)
