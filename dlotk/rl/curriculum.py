"""Self-curriculum goal selection (paper Section IV-C, Algorithm 1): the pieces, batched.

At the start of an epoch the self-curriculum

1. samples ``M`` candidate goals from shapes reached in the real buffer;
2. evaluates every candidate in imagination: ``K`` trajectories from the epoch's initial state
   ``X_ini`` through the elite-mean model (:class:`~dlotk.models.model_env.ModelEnv` in
   ``"elite_mean"`` mode), actions from the current (stochastic) policy conditioned on the
   candidate; each trajectory's minimum shape error, averaged over the ``K`` into ``e_min``,
   and the elites' prediction variance along the trajectories, averaged into ``sigma^2``
   (:func:`imagined_evaluation`: all ``M K`` trajectories are one batch, never a loop over
   candidates);
3. keeps the candidates of intermediate difficulty, ``eps_RL < e_min < eps_upper``
   (:func:`intermediate_pool`);
4. picks ``N_g`` of them by weighted farthest point sampling (:func:`weighted_fps`), which
   the epoch's interaction goals are then drawn from at random.

:func:`select_goals` runs steps 3 and 4 for each variant of the paper's ablation: ``full``
(both), ``no-difficulty`` (weighted FPS over all candidates), ``no-diversity`` (the
intermediate set itself, no FPS).

**Fewer than ``N_g`` candidates in the band** (early epochs, when the policy reaches almost
nothing): the pool is topped up to ``N_g`` with the candidates nearest to the band, by the
distance of ``e_min`` to ``[eps_RL, eps_upper]``, so a weak policy practises the goals it
comes closest to and a strong one the least easy of those it already reaches. The number that
came from the band itself is reported with every selection. With fewer than ``N_g``
candidates at all, every candidate is in the pool.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dlotk.constants import ACTION_DIM, EPS_HANDOVER, EPS_RL, N_KEYPOINTS, PAPER_CANDIDATES
from dlotk.errors import DlotkError
from dlotk.logs.curriculum_record import CurriculumRecord
from dlotk.models.ensemble import Ensemble
from dlotk.models.model_env import ElitePredictor, ModelEnv
from dlotk.rl.goals import GENERATORS, VARIANTS, GoalGenerator, UniformBufferGoals, reached_shapes
from dlotk.rl.run_config import CANDIDATES_PER_TASK, TrainRunConfig
from dlotk.rl.sac import policy_from_state, policy_state
from dlotk.scale import run_ray
from dlotk.sim.config import EnvConfig
from dlotk.sim.shapes import straight_shape

Policy = Callable[[Tensor, Tensor], "Tensor | np.ndarray"]
"""Actions ``(B, 6)`` in env units for observations ``(B, 58)`` and standard normal noise
``(B, 6)`` (both float32, on the model's device); a stochastic policy samples with that noise."""


@dataclass(frozen=True)
class CurriculumConfig:
    """Parameters of the self-curriculum (paper defaults).

    Attributes:
        n_candidates: ``M``, candidate goals sampled from the real buffer per epoch.
        n_rollouts: ``K``, imagined trajectories per candidate.
        horizon: Imagined steps per trajectory. 20 by default: a step moves the keypoints by up
            to about 10 mm RMS (the 10 mm per-gripper bound), so 20 steps can cover the
            distances between reached shapes and the start (up to about 220 mm for the
            straight start), while the ``M K`` = 25k trajectories of 20 steps take about
            60 s an epoch on two cores even when almost none ends early
            (``benchmarks/bench_curriculum.py``; ended ones leave the batch).
        eps_rl: Lower bound of the intermediate band (the task's success threshold), m.
        eps_upper: Upper bound of the band, m.
        alpha: Weight of diversity against uncertainty in weighted FPS, in ``[0, 1]``.
        n_goals: ``N_g``, goals chosen per epoch.
        variant: One of :data:`VARIANTS`.
    """

    n_candidates: int = 5000
    n_rollouts: int = 5
    horizon: int = 20
    eps_rl: float = EPS_RL
    eps_upper: float = EPS_HANDOVER
    alpha: float = 0.8
    n_goals: int = 20
    variant: str = "full"

    def __post_init__(self) -> None:
        for name in ("n_candidates", "n_rollouts", "horizon", "n_goals"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if not 0 < self.eps_rl < self.eps_upper:
            raise ValueError(
                f"need 0 < eps_rl < eps_upper, got eps_rl={self.eps_rl}, eps_upper={self.eps_upper}"
            )
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha={self.alpha} must be in [0, 1]")
        if self.variant not in VARIANTS:
            raise ValueError(f"variant {self.variant!r} is not one of {', '.join(VARIANTS)}")


def weighted_fps(
    points: np.ndarray, uncertainty: np.ndarray, n: int, alpha: float, rng: np.random.Generator
) -> np.ndarray:
    """Weighted farthest point sampling, exactly as the paper's Algorithm 1.

    Weights are the uncertainties divided by their maximum (so, like the distance term, they
    lie in ``[0, 1]`` with a maximum of 1; all zero if every uncertainty is zero). The first
    pick is uniform at random; then, ``n - 1`` times: update each point's distance to the
    nearest pick, score ``alpha d_min / max d_min + (1 - alpha) w`` and take the best point
    not yet picked (ties: the lowest index).

    Args:
        points: ``(P, D)`` points (flattened shapes), or ``(P, 13, 2)``.
        uncertainty: ``(P,)`` non-negative uncertainties (``sigma^2``).
        n: How many to pick; ``min(n, P)`` are returned.
        alpha: Weight of the distance term, in ``[0, 1]``.
        rng: Draws the first pick.

    Returns:
        Indices into ``points`` in the order picked, ``(min(n, P),)``.
    """
    pts = np.asarray(points, dtype=np.float64)
    P = len(pts)
    pts = pts.reshape(P, int(np.prod(pts.shape[1:])))
    u = np.asarray(uncertainty, dtype=np.float64).reshape(-1)
    if len(u) != P:
        raise DlotkError(f"{P} points but {len(u)} uncertainties")
    if not (np.isfinite(pts).all() and np.isfinite(u).all()) or (u < 0).any():
        raise DlotkError("points and uncertainties must be finite, uncertainties >= 0")
    if P == 0 or n < 1:
        return np.zeros(0, dtype=np.int64)
    top = u.max()
    w = u / top if top > 0 else np.zeros(P)
    picked = [int(rng.integers(P))]
    chosen = np.zeros(P, dtype=bool)
    chosen[picked[0]] = True
    d_min = np.full(P, np.inf)
    for _ in range(1, min(n, P)):
        d_min = np.minimum(d_min, np.linalg.norm(pts - pts[picked[-1]], axis=1))
        far = d_min.max()
        # All remaining points coincide with picks (far == 0): the distance term is 0 for all.
        score = alpha * (d_min / far if far > 0 else np.zeros(P)) + (1 - alpha) * w
        score[chosen] = -np.inf
        j = int(np.argmax(score))
        picked.append(j)
        chosen[j] = True
    return np.array(picked, dtype=np.int64)


def band_distance(e_min: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Distance of each ``e_min`` to the band: 0 strictly inside ``(lo, hi)``, else to its nearer edge."""
    e = np.asarray(e_min, dtype=np.float64)
    inside = (e > lo) & (e < hi)
    return np.where(inside, 0.0, np.minimum(np.abs(e - lo), np.abs(e - hi)))


def intermediate_pool(
    e_min: np.ndarray, eps_rl: float, eps_upper: float, n_goals: int
) -> tuple[np.ndarray, int]:
    """The candidates of intermediate difficulty, topped up to ``n_goals`` (module docstring).

    Args:
        e_min: ``(M,)`` mean minimum errors, m.
        eps_rl: Lower bound of the band (exclusive).
        eps_upper: Upper bound of the band (exclusive).
        n_goals: The smallest pool wanted.

    Returns:
        ``(indices, n_in_band)``: the pool (every in-band candidate, then the nearest others
        until there are ``n_goals``, in that order) and how many of it are in the band.
    """
    e = np.asarray(e_min, dtype=np.float64).reshape(-1)
    if not np.isfinite(e).all():
        raise DlotkError("e_min holds NaN or infinite values")
    in_band = np.flatnonzero((e > eps_rl) & (e < eps_upper))
    if len(in_band) >= n_goals:
        return in_band, len(in_band)
    rest = np.setdiff1d(np.arange(len(e)), in_band)
    # Stable sort: equally near candidates keep their sampling order.
    nearest = rest[np.argsort(band_distance(e[rest], eps_rl, eps_upper), kind="stable")]
    return np.concatenate([in_band, nearest[: n_goals - len(in_band)]]).astype(np.int64), len(in_band)


@dataclass
class Selection:
    """One epoch's goal selection, for the trainer and the run's record.

    Attributes:
        pool: Indices (into the candidates) of the set selection chose from: the
            intermediate set (topped up) or, for ``no-difficulty``, every candidate.
        chosen: Indices (into the candidates) of the interaction goals ``G_interact``.
        n_in_band: Candidates with ``eps_RL < e_min < eps_upper``.
    """

    pool: np.ndarray
    chosen: np.ndarray
    n_in_band: int

    def stats(self, e_min: np.ndarray, sigma2: np.ndarray) -> dict[str, float]:
        """Numbers for the epoch's metrics line."""
        return {
            "curriculum_in_band": float(self.n_in_band),
            "curriculum_pool": float(len(self.pool)),
            "curriculum_goals": float(len(self.chosen)),
            "curriculum_goal_e_min_mm": float(np.mean(e_min[self.chosen]) * 1e3)
            if len(self.chosen)
            else np.nan,
            "curriculum_goal_sigma2": float(np.mean(sigma2[self.chosen])) if len(self.chosen) else np.nan,
        }


def select_goals(
    candidates: np.ndarray,
    e_min: np.ndarray,
    sigma2: np.ndarray,
    config: CurriculumConfig,
    rng: np.random.Generator,
) -> Selection:
    """Steps 3 and 4 of the curriculum for ``config.variant`` (see the module docstring).

    Args:
        candidates: ``(M, 13, 2)`` candidate goals.
        e_min: ``(M,)`` their mean minimum errors from :func:`imagined_evaluation`, m.
        sigma2: ``(M,)`` their mean prediction variances, m^2.
        config: The curriculum's parameters and variant.
        rng: Draws weighted FPS's first pick.

    Returns:
        The pool, the chosen goals and the number in the band.
    """
    M = len(candidates)
    if len(e_min) != M or len(sigma2) != M:
        raise DlotkError(f"{M} candidates but {len(e_min)} e_min and {len(sigma2)} sigma2 values")
    n_in_band = int(np.count_nonzero((e_min > config.eps_rl) & (e_min < config.eps_upper)))
    if config.variant == "no-difficulty":
        pool = np.arange(M, dtype=np.int64)
    else:
        pool, n_in_band = intermediate_pool(e_min, config.eps_rl, config.eps_upper, config.n_goals)
    if config.variant == "no-diversity":
        return Selection(pool, pool.copy(), n_in_band)
    pick = weighted_fps(candidates[pool], sigma2[pool], config.n_goals, config.alpha, rng)
    return Selection(pool, pool[pick], n_in_band)


def candidate_noise(seed: int, ids: np.ndarray, n_rollouts: int, horizon: int) -> np.ndarray:
    """The policy noise of candidates ``ids``' trajectories: ``(horizon, len(ids) K, 6)`` float32.

    Candidate ``m``'s ``K`` trajectories draw from a stream of their own, seeded by
    ``(seed, m)``. So a candidate's statistics do not depend on which other candidates share
    its batch, and the evaluation can be split across processes or machines
    (:func:`evaluate_candidates`) with the result of one batch.
    """
    out = np.empty((horizon, len(ids) * n_rollouts, ACTION_DIM), dtype=np.float32)
    for j, m in enumerate(np.asarray(ids, dtype=np.int64)):
        rng = np.random.default_rng([int(seed), int(m)])
        out[:, j * n_rollouts : (j + 1) * n_rollouts] = rng.standard_normal(
            (horizon, n_rollouts, ACTION_DIM), dtype=np.float32
        )
    return out


@torch.no_grad()
def imagined_evaluation(
    model: ElitePredictor,
    policy: Policy,
    env_config: EnvConfig,
    goals: np.ndarray,
    init_X: np.ndarray,
    init_r: np.ndarray,
    n_rollouts: int,
    horizon: int,
    *,
    noise_seed: int,
    candidate_ids: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``e_min`` and ``sigma^2`` of every candidate goal, all ``M K`` trajectories in one batch.

    Trajectory ``k`` of goal ``m`` is sample ``m K + k`` of one :class:`ModelEnv` batch in
    ``"elite_mean"`` mode. Each step is one policy call and one ensemble pass for the whole
    batch. The initial error counts (a candidate equal to ``X_ini`` has ``e_min = 0``). A
    trajectory that ends (success, a safety rule, the time limit) keeps the statistics it had
    at its end and leaves the batch, so easy goals (reached early) and failures cost less.
    The policy's noise is :func:`candidate_noise`'s, so any split of the candidates into
    batches gives the same statistics.

    Args:
        model: The ensemble (elites).
        policy: Actions for observations, see :data:`Policy`; stochastic, so the ``K``
            trajectories of a goal differ (the elite-mean model is deterministic).
        env_config: The simulator's rules (bounds, boxes, success threshold, time limit).
        goals: ``(M, 13, 2)`` candidate goals.
        init_X: ``(13, 2)`` the epoch's initial shape, or ``(M * K, 13, 2)`` one per trajectory
            (diverse initial states).
        init_r: ``(2, 3)`` or ``(M * K, 2, 3)`` the matching gripper poses.
        n_rollouts: ``K``.
        horizon: Imagined steps.
        noise_seed: Seed of the policy noise (the epoch's draw from the trainer's generator).
        candidate_ids: ``(M,)`` each goal's index in the whole candidate set, which names its
            noise stream; ``0 .. M-1`` when ``None``.

    Returns:
        ``(e_min (M,), sigma2 (M,))`` float64: the mean over the ``K`` trajectories of each
        one's minimum error (m), and the mean over them of the per-step elite variance (m^2,
        :class:`ModelEnv`'s ``info["variance"]``) over the steps each trajectory ran.
    """
    g = np.asarray(goals, dtype=np.float64)
    if g.ndim != 3 or g.shape[1:] != (N_KEYPOINTS, 2):
        raise DlotkError(f"goals have shape {g.shape}; expected (M, {N_KEYPOINTS}, 2)")
    if not np.isfinite(g).all():
        raise DlotkError("goals hold NaN or infinite values")
    M, K = len(g), n_rollouts
    B = M * K
    X0 = np.broadcast_to(
        np.asarray(init_X, dtype=np.float64).reshape(-1, N_KEYPOINTS, 2), (B, N_KEYPOINTS, 2)
    )
    r0 = np.broadcast_to(np.asarray(init_r, dtype=np.float64).reshape(-1, 2, 3), (B, 2, 3))
    obs = np.concatenate(
        [X0.reshape(B, -1), r0.reshape(B, -1), np.repeat(g, K, axis=0).reshape(B, -1)], axis=1
    )
    ids = np.arange(M) if candidate_ids is None else np.asarray(candidate_ids, dtype=np.int64)
    if ids.shape != (M,):
        raise DlotkError(f"candidate_ids have shape {ids.shape}; expected ({M},), one per goal")
    env = ModelEnv(model, env_config, mode="elite_mean")
    o = env.reset(obs)
    dev = env.device
    noise = torch.from_numpy(candidate_noise(noise_seed, ids, K, horizon)).to(dev)
    e_min = torch.sqrt(((env.X - env.goal) ** 2).sum(-1).mean(-1))
    var_sum = torch.zeros(B, dtype=torch.float64, device=dev)
    n_steps = torch.zeros(B, dtype=torch.float64, device=dev)
    rows = torch.arange(B, device=dev)  # the trajectory each sample of the env batch belongs to
    for t in range(horizon):
        a = policy(o, noise[t, rows])
        a = torch.as_tensor(np.asarray(a) if not isinstance(a, Tensor) else a, device=dev)
        o, _, terminated, truncated, info = env.step(a.reshape(len(rows), ACTION_DIM))
        e_min[rows] = torch.minimum(e_min[rows], info["error"])
        var_sum[rows] += info["variance"]
        n_steps[rows] += 1.0
        keep = ~(terminated | truncated)
        if not keep.any():
            break
        if not keep.all():
            # Ended trajectories leave the batch: later steps cost only what is still running.
            # The state is carried over in float64 (the observations are float32).
            k = keep.nonzero().squeeze(1)
            kn = k.cpu().numpy()
            n = len(k)
            state = torch.cat(
                [env.X[k].reshape(n, -1), env.r[k].reshape(n, -1), env.goal[k].reshape(n, -1)], 1
            )
            o = env.reset(state, steps=env.steps[kn], passed=env.passed[kn])
            rows = rows[k]
    sigma2 = var_sum / n_steps.clamp(min=1.0)
    return (
        e_min.reshape(M, K).mean(1).cpu().numpy(),
        sigma2.reshape(M, K).mean(1).cpu().numpy(),
    )


def sac_policy(agent: Any) -> Policy:
    """:data:`Policy` of a :class:`~dlotk.rl.sac.SAC` agent: its actions sampled with the given noise."""

    def act(obs: Tensor, noise: Tensor) -> np.ndarray:
        return np.asarray(agent.act(obs.cpu().numpy(), deterministic=False, noise=noise))

    return act


def affordable_candidates(
    model: Any,
    n_rollouts: int,
    horizon: int,
    budget_s: float,
    *,
    floor: int = 200,
    cap: int = PAPER_CANDIDATES,
    probe_states: int = 1024,
) -> tuple[int, dict[str, Any]]:
    """The largest ``M`` whose imagined evaluation fits ``budget_s`` on this machine, from a measured rate.

    An epoch's evaluation costs ``M K horizon`` elite-mean predictions at most (every
    trajectory running the whole horizon, as with a trained policy that rarely ends early);
    the ensemble's pass is almost all of it (the policy's MLP is about 0.3 % of the
    arithmetic). So this times :meth:`~dlotk.models.ensemble.Ensemble.predict_elites` on
    ``probe_states`` random states, the best of three after an untimed warm-up (which also
    compiles the cell kernels), and divides. The rate depends on the CPU's matrix units (on
    an AMX Xeon bf16 runs several times fp32; on Zen 3 fp32 is the floor), on the threads
    and on what else runs, so the choice and the rate are recorded in the run's config.

    Args:
        model: The run's :class:`~dlotk.models.ensemble.Ensemble` (its weights do not matter).
        n_rollouts: ``K``.
        horizon: Imagined steps per trajectory.
        budget_s: Seconds of goal selection an epoch to aim for.
        floor: The fewest candidates chosen, however slow the machine (a band needs a pool).
        cap: The most (the paper's ``M``).
        probe_states: States per timed prediction.

    Returns:
        ``(M, record)``: ``M`` rounded down to a multiple of 100 within ``[floor, cap]``, and
        what it came from (the rate, the budget, the estimated seconds at ``M``).
    """
    if not (np.isfinite(budget_s) and budget_s > 0):
        raise DlotkError(f"curriculum budget {budget_s} s must be positive")
    if not 1 <= floor <= cap:
        raise DlotkError(f"need 1 <= floor ({floor}) <= cap ({cap})")
    import time

    # Straight shapes, perturbed, and small actions: what the cost is does not depend on them.
    rng = np.random.default_rng(0)
    X = straight_shape(0.5)[None] + 0.02 * rng.standard_normal((probe_states, N_KEYPOINTS, 2))
    dr = 0.005 * rng.standard_normal((probe_states, ACTION_DIM))
    with torch.no_grad():
        model.predict_elites(X, dr)  # warm-up: kernels compiled, buffers allocated
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            model.predict_elites(X, dr)
            best = min(best, time.perf_counter() - t0)
    rate = probe_states / best  # elite-mean states per second
    per_candidate = n_rollouts * horizon / rate
    M = int(budget_s / per_candidate) // 100 * 100
    M = max(floor, min(cap, M))
    return M, {
        "candidates": M,
        "budget_s": float(budget_s),
        "states_per_s": round(float(rate), 1),
        "estimated_s": round(float(M * per_candidate), 1),
        "floor": floor,
        "cap": cap,
    }


_WORKER_MODELS: dict[str, tuple[Any, Any, EnvConfig]] = {}
"""The model, policy and env config a Ray worker last rebuilt, by the epoch's token."""


def _imagine_task(
    shared: dict[str, Any],
    goals: np.ndarray,
    init_X: np.ndarray,
    init_r: np.ndarray,
    ids: np.ndarray,
    n_rollouts: int,
    horizon: int,
    noise_seed: int,
) -> tuple[np.ndarray, np.ndarray]:
    """One Ray task of :func:`evaluate_candidates`: :func:`imagined_evaluation` of ``ids``."""
    token = shared["token"]
    if token not in _WORKER_MODELS:
        _WORKER_MODELS.clear()  # only the current epoch's weights are ever asked for again
        model = Ensemble.from_checkpoint(shared["model"], device="cpu", precision=shared["precision"])
        _WORKER_MODELS[token] = (model, policy_from_state(shared["policy"]), shared["env_config"])
    model, agent, env_config = _WORKER_MODELS[token]
    return imagined_evaluation(
        model,
        sac_policy(agent),
        env_config,
        goals,
        init_X,
        init_r,
        n_rollouts,
        horizon,
        noise_seed=noise_seed,
        candidate_ids=ids,
    )


def evaluate_candidates(
    model: Any,
    agent: Any,
    env_config: EnvConfig,
    goals: np.ndarray,
    init_X: np.ndarray,
    init_r: np.ndarray,
    n_rollouts: int,
    horizon: int,
    *,
    noise_seed: int,
    backend: str = "local",
    address: str | None = None,
    num_cpus: int = 1,
    candidates_per_task: int = CANDIDATES_PER_TASK,
) -> tuple[np.ndarray, np.ndarray, list[Any]]:
    """The curriculum's imagined evaluation of all candidates, here or as Ray tasks.

    ``backend="local"`` is :func:`imagined_evaluation` of the whole set as one batch in this
    process. ``"ray"`` splits the candidates into tasks of ``candidates_per_task``; the
    model's checkpoint (its matmul precision pinned to this process's, so a worker without
    AMX still computes what this one would) and the policy's weights go to the object store
    once, and each worker rebuilds them once per epoch on its CPU. Every candidate's noise
    is its own (:func:`candidate_noise`), so the statistics equal the local backend's up to
    float rounding (a CUDA model gives CPU workers' float32 results). A task whose worker
    died is rerun (it writes nothing, so a rerun is always safe) and reported.

    Args:
        model: The :class:`~dlotk.models.ensemble.Ensemble`.
        agent: The :class:`~dlotk.rl.sac.SAC` agent whose stochastic policy acts.
        env_config: The simulator's rules.
        goals: ``(M, 13, 2)`` candidates.
        init_X: ``(13, 2)`` or ``(M K, 13, 2)`` initial shapes.
        init_r: ``(2, 3)`` or ``(M K, 2, 3)`` initial gripper poses.
        n_rollouts: ``K``.
        horizon: Imagined steps.
        noise_seed: Seed of the policy noise.
        backend: ``"local"`` or ``"ray"``.
        address: A Ray cluster's address (``None``: the connected Ray, or a local cluster).
        num_cpus: CPUs of a local Ray cluster started here.
        candidates_per_task: Candidates per Ray task.

    Returns:
        ``(e_min (M,), sigma2 (M,), retries)``: as :func:`imagined_evaluation`, and the
        :class:`~dlotk.scale.Retry` of every rerun task.
    """
    if backend == "local":
        e_min, sigma2 = imagined_evaluation(
            model,
            sac_policy(agent),
            env_config,
            goals,
            init_X,
            init_r,
            n_rollouts,
            horizon,
            noise_seed=noise_seed,
        )
        return e_min, sigma2, []
    import uuid

    g = np.asarray(goals, dtype=np.float64)
    M, K = len(g), n_rollouts
    X0 = np.broadcast_to(
        np.asarray(init_X, dtype=np.float64).reshape(-1, N_KEYPOINTS, 2), (M * K, N_KEYPOINTS, 2)
    )
    r0 = np.broadcast_to(np.asarray(init_r, dtype=np.float64).reshape(-1, 2, 3), (M * K, 2, 3))
    shared = {
        "token": uuid.uuid4().hex,
        "model": model.checkpoint(),
        "precision": "bf16" if model.compute_dtype == torch.bfloat16 else "fp32",
        "policy": policy_state(agent),
        "env_config": env_config,
    }
    step = max(1, int(candidates_per_task))
    tasks = [
        (
            g[i : i + step],
            np.ascontiguousarray(X0[i * K : (i + step) * K]),
            np.ascontiguousarray(r0[i * K : (i + step) * K]),
            np.arange(i, min(i + step, M)),
            K,
            horizon,
            noise_seed,
        )
        for i in range(0, M, step)
    ]
    results, retries = run_ray(_imagine_task, tasks, address=address, num_cpus=num_cpus, shared=shared)
    e_min = np.concatenate([r[0] for r in results]) if results else np.zeros(0)
    sigma2 = np.concatenate([r[1] for r in results]) if results else np.zeros(0)
    return e_min, sigma2, retries


class SelfCurriculumGoals:
    """The paper's self-curriculum as a :class:`~dlotk.rl.goals.GoalGenerator` (MBPO only).

    :meth:`begin_epoch` runs the whole selection for the epoch about to start (with the model
    just trained on all real data): ``M`` candidates drawn without replacement from the shapes
    reached in the real buffer, ``X_ini`` per trajectory from the context's initial states,
    imagined evaluation with the current policy, then :func:`select_goals`. :meth:`sample`
    draws the epoch's interaction goals uniformly from the chosen set. Before the first epoch
    (the random-policy phase), or with nothing chosen, goals come uniformly from the buffer as
    in the ``none`` variant. The last selection is kept in :attr:`record` (a
    :class:`~dlotk.logs.curriculum_record.CurriculumRecord`) for the run's log.

    Args:
        config: The curriculum's parameters; its ``variant`` names the generator.
    """

    def __init__(self, config: CurriculumConfig) -> None:
        self.config = config
        self.name = config.variant
        self.goals = np.zeros((0, N_KEYPOINTS, 2))
        self.record: CurriculumRecord | None = None

    def begin_epoch(self, context: Any) -> dict[str, float]:
        """Choose this epoch's goals by imagined evaluation; returns the selection's statistics."""
        if context.model is None:
            raise DlotkError(
                f"curriculum {self.name!r} evaluates goals with the dynamics model: use it with "
                "`dlotk train mbpo`, or train model-free SAC with the uniform goals (--curriculum none)"
            )
        shapes = reached_shapes(context.real)
        if context.epoch < 0 or len(shapes) == 0:
            self.goals, self.record = np.zeros((0, N_KEYPOINTS, 2)), None
            return {"curriculum_candidates": 0.0}
        cfg, rng = self.config, context.rng
        M = min(cfg.n_candidates, len(shapes))
        idx = np.sort(rng.choice(len(shapes), size=M, replace=False))
        cands = np.array(shapes[idx], dtype=np.float64)
        X0, r0 = context.initial_states(M * cfg.n_rollouts, rng)
        e_min, sigma2, retries = evaluate_candidates(
            context.model,
            context.agent,
            context.env_config,
            cands,
            X0,
            r0,
            cfg.n_rollouts,
            cfg.horizon,
            noise_seed=int(rng.integers(2**63 - 1)),
            backend=context.backend,
            address=context.address,
            num_cpus=context.num_cpus,
            candidates_per_task=context.task_candidates,
        )
        sel = select_goals(cands, e_min, sigma2, cfg, rng)
        self.goals = cands[sel.chosen]
        self.record = CurriculumRecord(
            epoch=context.epoch,
            variant=cfg.variant,
            n_rollouts=cfg.n_rollouts,
            horizon=cfg.horizon,
            eps_rl=cfg.eps_rl,
            eps_upper=cfg.eps_upper,
            alpha=cfg.alpha,
            candidates=cands,
            e_min=e_min,
            sigma2=sigma2,
            pool=sel.pool,
            chosen=sel.chosen,
            init_X=X0[:: cfg.n_rollouts],
        )
        stats = {"curriculum_candidates": float(M)} | sel.stats(e_min, sigma2)
        if context.backend == "ray":
            stats["curriculum_retries"] = float(len(retries))
        return stats

    def sample(self, real: Any, rng: np.random.Generator) -> np.ndarray | None:
        """A goal drawn uniformly from the epoch's chosen set (uniform from ``real`` if none)."""
        if len(self.goals) == 0:
            return UniformBufferGoals().sample(real, rng)
        return np.array(self.goals[int(rng.integers(len(self.goals)))], dtype=np.float64)

    def state_dict(self) -> dict[str, Any]:
        """The chosen goals, so that a run resumed mid-epoch keeps the epoch's curriculum."""
        return {"name": self.name, "goals": self.goals.tolist()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (refusing one written by another kind of generator)."""
        if state.get("name") != self.name:
            raise DlotkError(f"checkpoint holds goal generator {state.get('name')!r}, not {self.name!r}")
        self.goals = np.asarray(state["goals"], dtype=np.float64).reshape(-1, N_KEYPOINTS, 2)


def make_goal_generator(name: str, curriculum: CurriculumConfig | None = None) -> GoalGenerator:
    """The generator called ``name`` (one of :data:`GENERATORS`).

    Args:
        name: ``"uniform"`` or a variant of :data:`VARIANTS`.
        curriculum: The self-curriculum's parameters (paper defaults when ``None``); its
            ``variant`` is replaced by ``name``.
    """
    if name == "uniform":
        return UniformBufferGoals()
    if name in GENERATORS:
        base = curriculum or CurriculumConfig()
        return SelfCurriculumGoals(replace(base, variant=name))
    raise ValueError(f"goal generator {name!r} is not one of {', '.join(GENERATORS)}")


def curriculum_config(
    run: TrainRunConfig, env_config: EnvConfig, n_candidates: int | None = None
) -> CurriculumConfig:
    """The self-curriculum's parameters of a run: M, K, the horizon and ``eps_upper`` from ``run``, ``eps_RL`` the env's.

    ``alpha`` and ``N_g`` are the paper's (0.8, 20). The variant is the run's
    ``goal_generator`` (``"full"`` stands in for ``"uniform"``, which uses none of it).

    Args:
        run: The run's configuration.
        env_config: The run's environment.
        n_candidates: ``M`` as resolved for ``"auto"`` (the trainer measures it); ignored
            when ``run.curriculum_candidates`` is a number. Without it, ``"auto"`` gives
            the paper's 5000.
    """
    m = run.curriculum_candidates
    return CurriculumConfig(
        n_candidates=m if isinstance(m, int) else (n_candidates or PAPER_CANDIDATES),
        n_rollouts=run.curriculum_rollouts,
        horizon=run.curriculum_horizon,
        eps_rl=env_config.reward.success_threshold,
        eps_upper=run.curriculum_upper,
        variant=run.goal_generator if run.goal_generator in VARIANTS else "full",
    )
