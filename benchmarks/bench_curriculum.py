"""Self-curriculum speed: one epoch's goal selection at the paper's M = 5000, K = 5.

Run: ``python benchmarks/bench_curriculum.py [--candidates 5000] [--rollouts 5] [--horizon 20]``.

* batched: :func:`dlotk.rl.curriculum.imagined_evaluation` over all ``M K`` trajectories at
  once (one policy call and one elite-mean ensemble pass per step), then
  :func:`~dlotk.rl.curriculum.select_goals` (difficulty band and weighted FPS, ``N_g = 20``).
* one at a time: the same evaluation called for one candidate (its ``K`` trajectories) after
  another, timed on ``--baseline-candidates`` candidates (after four untimed ones) and scaled to ``M``.

The ensemble (7 members, 5 elites, hidden 256) and the SAC policy (256 x 256) have random
weights: the cost does not depend on what they learned, except through trajectories that end
early, which leave the batch. A random policy's full-size actions overstretch the cable or leave
the boxes within a few steps, which a trained policy rarely does, so by default its actions are
scaled by ``--action-scale 0.1``: then (almost) every trajectory runs the whole horizon, the
worst case, as in a real run. ``steps_run_fraction`` reports the share of the ``M K H``
trajectory-steps that ran. Candidates are reached-looking shapes (the straight shape bent and
shifted at random), ``X_ini`` the straight start. The last line printed is a JSON object with
``seconds_per_epoch`` (target <= 60 on two cores) and ``batched_speedup``.

Against the machine's own ceiling (:mod:`ceilings`): the evaluation's matmuls (the elites'
gate and head ``bmm`` per step, the policy's three layers) are timed alone at their shapes and
dtype in the same run, and ``efficiency`` is the time they would take over the evaluation's
measured time (target >= 0.6), printed with the CPU model and matrix features.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch

from ceilings import bilstm_predict_shapes, efficiency, machine, matmul_ceiling, mlp_shapes, scaled
from dlotk.models import Ensemble, EnsembleConfig
from dlotk.models.lstm import stacked_weight
from dlotk.rl import SAC, SACConfig
from dlotk.rl.curriculum import CurriculumConfig, imagined_evaluation, sac_policy, select_goals
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import straight_pose
from dlotk.sim.shapes import straight_shape


def _candidates(M: int, length: float, rng: np.random.Generator) -> np.ndarray:
    """Straight shapes bent by a random parabola and shifted: plausible reached states."""
    X = straight_shape(length)
    s = np.linspace(-1.0, 1.0, len(X))
    bend = rng.uniform(-0.1, 0.1, (M, 1)) * (1 - s**2)[None]
    out = np.repeat(X[None], M, axis=0)
    out[..., 1] += bend
    return out + rng.uniform(-0.05, 0.05, (M, 1, 2))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--candidates", type=int, default=5000, help="M")
    p.add_argument("--rollouts", type=int, default=5, help="K")
    p.add_argument("--horizon", type=int, default=CurriculumConfig().horizon, help="imagined steps")
    p.add_argument("--baseline-candidates", type=int, default=20, help="candidates timed one at a time")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--device", default="auto")
    p.add_argument(
        "--action-scale", type=float, default=0.1, help="scale on the random policy's actions (1: unscaled)"
    )
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    env = EnvConfig()
    model = Ensemble(EnsembleConfig(device=args.device))
    agent = SAC(SACConfig(hidden=(256, 256), device=str(model.device), seed=0))
    acting = sac_policy(agent)
    steps_run = [0]

    def policy(obs: torch.Tensor, noise: torch.Tensor) -> np.ndarray:
        steps_run[0] += len(obs)  # one row per trajectory still running, one call per step
        return acting(obs, noise) * args.action_scale

    cfg = CurriculumConfig(n_candidates=args.candidates, n_rollouts=args.rollouts, horizon=args.horizon)
    rng = np.random.default_rng(0)
    length = env.material.length
    cands = _candidates(cfg.n_candidates, length, rng)
    X0, r0 = straight_shape(length), straight_pose(length)

    # Warm-up: the cell kernels compile for the first batch sizes they see (then once more
    # with the batch dimension symbolic); small batches as the one-at-a-time loop makes them.
    t_w = time.perf_counter()
    imagined_evaluation(model, policy, env, cands[:64], X0, r0, cfg.n_rollouts, 3, noise_seed=0)
    for m in range(4):
        imagined_evaluation(
            model, policy, env, cands[m : m + 1], X0, r0, cfg.n_rollouts, cfg.horizon, noise_seed=0
        )
    warmup_s = time.perf_counter() - t_w

    steps_run[0] = 0
    t0 = time.perf_counter()
    e_min, sigma2 = imagined_evaluation(
        model, policy, env, cands, X0, r0, cfg.n_rollouts, cfg.horizon, noise_seed=0
    )
    t_eval = time.perf_counter() - t0
    steps_fraction = steps_run[0] / (cfg.n_candidates * cfg.n_rollouts * cfg.horizon)
    t1 = time.perf_counter()
    sel = select_goals(cands, e_min, sigma2, cfg, rng)
    t_select = time.perf_counter() - t1
    batched = t_eval + t_select

    n_base = min(args.baseline_candidates, cfg.n_candidates - 4)
    t2 = time.perf_counter()
    for m in range(4, 4 + n_base):
        imagined_evaluation(
            model, policy, env, cands[m : m + 1], X0, r0, cfg.n_rollouts, cfg.horizon, noise_seed=0
        )
    one_at_a_time = (time.perf_counter() - t2) / n_base * cfg.n_candidates + t_select

    # The ceiling: the matmuls of every trajectory-step that ran, at the full batch's shapes.
    B, chunk = cfg.n_candidates * cfg.n_rollouts, model.config.predict_chunk
    K = stacked_weight(model.w_ih, model.w_hh, model.bias, model.compute_dtype).shape[1]
    H, n_el = model.config.hidden, model.config.n_elites
    ens = scaled(bilstm_predict_shapes(chunk, chunk, 2 * n_el, K, H), steps_run[0] / chunk)
    obs_dim = 2 * (2 * len(X0)) + 6
    pol = scaled(mlp_shapes(B, [obs_dim, 256, 256, 12], backward=False), steps_run[0] / B)
    ceil_ens = matmul_ceiling(ens, model.compute_dtype, model.device)
    ceil_pol = matmul_ceiling(pol, torch.float32, model.device)
    ideal = ceil_ens["seconds"] + ceil_pol["seconds"]
    result = {
        "seconds_per_epoch": round(batched, 2),
        "efficiency": efficiency(ideal, t_eval),
        "matmul_floor_s": round(ideal, 2),
        "ensemble_ceiling_gflops": round(ceil_ens["gflops"], 1),
        "achieved_gflops": round((ceil_ens["flops"] + ceil_pol["flops"]) / t_eval / 1e9, 1),
        "batched_speedup": round(one_at_a_time / batched, 1),
        "evaluation_s": round(t_eval, 2),
        "selection_s": round(t_select, 3),
        "one_at_a_time_s_extrapolated": round(one_at_a_time, 1),
        "baseline_candidates_timed": n_base,
        "candidates": cfg.n_candidates,
        "rollouts": cfg.n_rollouts,
        "horizon": cfg.horizon,
        "trajectories": cfg.n_candidates * cfg.n_rollouts,
        "steps_run_fraction": round(steps_fraction, 3),
        "action_scale": args.action_scale,
        "warmup_s": round(warmup_s, 1),
        "in_band": sel.n_in_band,
        "dtype": str(model.compute_dtype).replace("torch.", ""),
        "threads": torch.get_num_threads(),
        "device": str(model.device),
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "torch": torch.__version__,
        "python": platform.python_version(),
        **machine(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
