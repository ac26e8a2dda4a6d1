"""SAC gradient updates per second: dlotk's SAC against stable-baselines3's, in the same run.

Run: ``python benchmarks/bench_sac.py [--rounds 5] [--steps 200] [--threads 2] [--bf16]``
(needs ``pip install -e ".[bench]"`` for stable-baselines3).

All agents get the same problem: observation 58, action 6 (the DLO env's bounds), 256x256
actor and twin critics, batch 256, automatic entropy tuning, one actor, critic, alpha and
target update per gradient step, on the CPU with the same torch thread count. All sample
their batches from a replay buffer pre-filled with the same random transitions (100k rows),
and the sampling is part of what is timed:

* sb3: ``model.train(gradient_steps=steps, batch_size=256)``.
* dlotk: what the trainer runs, blocks of ``--block`` (its ``updates_per_step``, 20) updates,
  ``agent.update_many(lambda: buffer.sample(256, rng), block)``: on two or more threads each
  update as two concurrent halves; in float32 with the hand-written gradients
  (:mod:`dlotk.rl.sac_grad`), under ``--bf16`` with autograd's in bf16 autocast.
* dlotk_sequential: ``steps`` times ``agent.update(buffer.sample(256, rng))``, one update at
  a time on all threads (the form before the halves, kept as an in-run baseline).
* dlotk_autograd: the same one at a time with autograd's gradients (``SAC._update_autograd``,
  the update before the hand-written ones, kept as the in-run baseline of those).

This machine's speed drifts (shared cores), so the three are measured interleaved, round after
round, and each keeps its best round (the median is printed too). The last line is a JSON
object with ``updates_vs_sb3`` (dlotk updates/s / sb3 updates/s, target >= 1.5),
``sequential_vs_sb3``, ``autograd_vs_sb3`` and ``by_hand_vs_autograd`` (one at a time, the
hand-written gradients over autograd's).

Against the machine's own ceiling (:mod:`ceilings`): every matmul one dlotk update executes
(:func:`update_shapes`) is timed alone at its shape in the same run, on all threads, and
``efficiency`` is the time they would take over the measured time of an update (and
``sequential_efficiency`` the same for one update at a time), with the CPU model and features.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
import warnings
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch

from ceilings import MatmulShape, best_rate, efficiency, machine, matmul_ceiling
from dlotk.constants import ACTION_DIM, OBS_DIM
from dlotk.rl import SAC, ReplayBuffer, SACConfig, TransitionBatch
from dlotk.rl.sac import DEFAULT_ACTION_HIGH


class _Spaces(gym.Env[np.ndarray, np.ndarray]):
    """An env with the DLO env's spaces; SB3 only reads them (it is never stepped)."""

    def __init__(self) -> None:
        high = np.asarray(DEFAULT_ACTION_HIGH, dtype=np.float32)
        self.action_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(OBS_DIM,), dtype=np.float32)


def _random_data(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    high = np.asarray(DEFAULT_ACTION_HIGH)
    return {
        "obs": rng.uniform(-0.4, 0.4, (n, OBS_DIM)).astype(np.float32),
        "next_obs": rng.uniform(-0.4, 0.4, (n, OBS_DIM)).astype(np.float32),
        "action": rng.uniform(-high, high, (n, ACTION_DIM)).astype(np.float32),
        "reward": rng.normal(-1.0, 0.5, n).astype(np.float32),
        "terminated": rng.random(n) < 0.01,
    }


def _sb3_model(data: dict[str, np.ndarray], seed: int) -> Callable[[int], None]:
    from stable_baselines3 import SAC as SB3SAC
    from stable_baselines3.common.logger import configure

    n = len(data["reward"])
    model = SB3SAC(
        "MlpPolicy",
        _Spaces(),
        buffer_size=n,
        batch_size=256,
        learning_starts=0,
        policy_kwargs={"net_arch": [256, 256]},
        device="cpu",
        seed=seed,
    )
    model.set_logger(configure(None, []))
    rb = model.replay_buffer
    assert rb is not None
    # Fill SB3's own buffer arrays directly (its add() is one row at a time); layout (n, n_envs, dim).
    rb.observations[:, 0] = data["obs"]
    rb.next_observations[:, 0] = data["next_obs"]
    rb.actions[:, 0] = data["action"]
    rb.rewards[:, 0] = data["reward"]
    rb.dones[:, 0] = data["terminated"]
    rb.timeouts[:, 0] = False
    rb.full, rb.pos = True, 0

    def run(steps: int) -> None:
        model.train(gradient_steps=steps, batch_size=256)

    return run


def _dlotk_agent(
    data: dict[str, np.ndarray], seed: int, bf16: bool, block: int | None, autograd: bool = False
) -> Callable[[int], None]:
    """dlotk's SAC on ``data``: blocks of ``block`` updates through ``update_many``, or one at a time.

    With ``autograd`` (one at a time only), the update with autograd's gradients instead.
    """
    n = len(data["reward"])
    buf = ReplayBuffer(n)
    buf.add(data["obs"], data["action"], data["reward"], data["next_obs"], data["terminated"], False)
    agent = SAC(SACConfig(hidden=(256, 256), batch_size=256, bf16=bf16, seed=seed))
    rng = np.random.default_rng(seed)

    def sample() -> TransitionBatch:
        return buf.sample(256, rng)

    update = agent._update_autograd if autograd else agent.update

    def run(steps: int) -> None:
        if block is None:
            for _ in range(steps):
                update(sample())
            return
        for start in range(0, steps, block):
            agent.update_many(sample, min(block, steps - start))

    return run


def update_shapes(n: int = 256, hidden: int = 256) -> list[MatmulShape]:
    """The matmuls of one float32 :meth:`dlotk.rl.SAC.update` at batch ``n`` (:mod:`dlotk.rl.sac_grad`'s).

    The actor is a 1-member stack, the critics a 2-member one. Forward: the actor once on the
    next observations and the observations (``2n`` rows), the target critics (TD target), the
    observations' first-layer product shared by the critics' two passes, the buffer's actions'
    pass and the policy's. Backward: the critics' weight and input gradients along the buffer's
    pass, input gradients only along the policy's, the actor's weight and input gradients.
    The width-1 products are counted as matmuls; :func:`ceilings.bmm_rate` times them at the
    faster of that and the elementwise form the code uses.
    """
    o, a, h = OBS_DIM, ACTION_DIM, hidden
    actor = [(1.0, 1, 2 * n, o, h), (1.0, 1, 2 * n, h, h), (1.0, 1, 2 * n, h, 2 * a)]
    critic = [(1.0, 2, n, o + a, h), (1.0, 2, n, h, h), (1.0, 2, n, h, 1)]
    pair = [(1.0, 2, n, o, h), (2.0, 2, n, a, h), (2.0, 2, n, h, h), (2.0, 2, n, h, 1)]
    critic_back = [
        (1.0, 2, 1, n, h),
        (1.0, 2, n, 1, h),
        (1.0, 2, h, n, h),
        (1.0, 2, n, h, h),
        (1.0, 2, o + a, n, h),
    ]
    pi_back = [(1.0, 2, n, 1, h), (1.0, 2, n, h, h), (1.0, 2, n, h, a)]
    actor_back = [
        (1.0, 1, h, n, 2 * a),
        (1.0, 1, n, 2 * a, h),
        (1.0, 1, h, n, h),
        (1.0, 1, n, h, h),
        (1.0, 1, o, n, h),
    ]
    return actor + critic + pair + critic_back + pi_back + actor_back


def output_layer_us(members: int = 2, n: int = 256, hidden: int = 256, rounds: int = 5) -> dict[str, float]:
    """Microseconds of the critics' width-1 output layer as ``baddbmm`` (the form before) and as dlotk's.

    dlotk's :func:`dlotk.rl.sac._output_layer` computes a one-column output as a dot product per
    row (``torch.linalg.vecdot``); the batched matmul is the baseline, timed in the same run at
    the same shape, forward alone and forward with backward (the weights' and the input's
    gradients, as the critics' loss needs them). Best of ``rounds``.
    """
    from dlotk.rl.sac import _output_layer

    g = torch.Generator().manual_seed(0)
    h0 = torch.randn(members, n, hidden, generator=g)
    w = torch.randn(members, hidden, 1, generator=g, requires_grad=True)
    b = torch.randn(members, 1, 1, generator=g, requires_grad=True)
    forms: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
        "baddbmm": lambda h: torch.baddbmm(b, h, w),
        "dlotk": lambda h: _output_layer(h, w, b),
    }
    out: dict[str, float] = {}
    for name, form in forms.items():
        forward, both = _layer_calls(form, h0)
        with torch.no_grad():
            out[f"{name}_forward_us"] = 1e6 / best_rate(forward, 0.2, rounds)
        out[f"{name}_forward_backward_us"] = 1e6 / best_rate(both, 0.2, rounds)
    return {k: round(v, 1) for k, v in out.items()}


def _layer_calls(
    form: Callable[[torch.Tensor], torch.Tensor], h0: torch.Tensor
) -> tuple[Callable[[], None], Callable[[], None]]:
    """A layer form's forward call and its forward-and-backward call, for :func:`output_layer_us`."""

    def forward() -> None:
        form(h0)

    def both() -> None:
        form(h0.detach().requires_grad_(True)).sum().backward()

    return forward, both


def _rate(fn: Callable[[int], None], steps: int) -> float:
    t0 = time.perf_counter()
    fn(steps)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=5, help="interleaved measurement rounds")
    p.add_argument("--steps", type=int, default=200, help="gradient steps per agent per round")
    p.add_argument("--threads", type=int, default=2, help="torch threads (both agents)")
    p.add_argument("--bf16", action="store_true", help="dlotk under bfloat16 autocast")
    p.add_argument("--rows", type=int, default=100_000, help="rows of the pre-filled buffers")
    p.add_argument("--block", type=int, default=20, help="updates per update_many call (the trainer's G)")
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", category=UserWarning)
    data = _random_data(args.rows, seed=0)
    agents = {
        "sb3": _sb3_model(data, seed=0),
        "dlotk": _dlotk_agent(data, seed=0, bf16=args.bf16, block=args.block),
        "dlotk_sequential": _dlotk_agent(data, seed=0, bf16=args.bf16, block=None),
        "dlotk_autograd": _dlotk_agent(data, seed=0, bf16=args.bf16, block=None, autograd=True),
    }
    for run in agents.values():  # warm-up: allocator, oneDNN kernels, optimiser state
        run(20)
    rates: dict[str, list[float]] = {k: [] for k in agents}
    for r in range(args.rounds):
        # Alternate who goes first, so a drift inside a round does not favour one side.
        order = list(agents) if r % 2 == 0 else list(agents)[::-1]
        for name in order:
            rates[name].append(_rate(agents[name], args.steps))
        print(f"round {r}: " + ", ".join(f"{k} {v[-1]:.1f}/s" for k, v in rates.items()), flush=True)

    best = {k: max(v) for k, v in rates.items()}
    ceil = matmul_ceiling(update_shapes(), torch.float32, "cpu", seconds=0.2)
    layer = output_layer_us()
    result = {
        "updates_vs_sb3": round(best["dlotk"] / best["sb3"], 3),
        "sequential_vs_sb3": round(best["dlotk_sequential"] / best["sb3"], 3),
        "autograd_vs_sb3": round(best["dlotk_autograd"] / best["sb3"], 3),
        # Both one update at a time, in this run: what the hand-written gradients gain.
        "by_hand_vs_autograd": round(best["dlotk_sequential"] / best["dlotk_autograd"], 3),
        "efficiency": efficiency(ceil["seconds"] * best["dlotk"], 1.0),
        "sequential_efficiency": efficiency(ceil["seconds"] * best["dlotk_sequential"], 1.0),
        "update_matmul_floor_ms": round(ceil["seconds"] * 1e3, 3),
        "update_gflop": round(ceil["flops"] / 1e9, 4),
        # The critics' width-1 output layer, dlotk's form against baddbmm's, in this run.
        "output_layer_us": layer,
        "output_layer_forward_vs_baddbmm": round(layer["baddbmm_forward_us"] / layer["dlotk_forward_us"], 2),
        "dlotk_updates_per_s": round(best["dlotk"], 1),
        "dlotk_sequential_updates_per_s": round(best["dlotk_sequential"], 1),
        "dlotk_autograd_updates_per_s": round(best["dlotk_autograd"], 1),
        "sb3_updates_per_s": round(best["sb3"], 1),
        "median_ratio": round(
            statistics.median(d / s for d, s in zip(rates["dlotk"], rates["sb3"], strict=True)), 3
        ),
        "sequential_median_ratio": round(
            statistics.median(d / s for d, s in zip(rates["dlotk_sequential"], rates["sb3"], strict=True)), 3
        ),
        "block": args.block,
        "dtype": "bfloat16-autocast" if args.bf16 else "float32",
        "threads": torch.get_num_threads(),
        "batch_size": 256,
        "hidden": [256, 256],
        "obs_dim": OBS_DIM,
        "act_dim": ACTION_DIM,
        "steps_per_round": args.steps,
        "rounds": args.rounds,
        "torch": torch.__version__,
        "machine": platform.machine(),
        # Another busy process on this 2-core machine stalls torch's OpenMP barriers and makes
        # both rates meaningless; the 1-minute load average says whether that happened.
        "loadavg_1min": round(os.getloadavg()[0], 2),
        **machine(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
