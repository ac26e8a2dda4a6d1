"""An experiment kept for the record (issue 20): SAC's update as two concurrent halves, against SB3.

Run: ``python benchmarks/bench_sac_halves.py [--rounds 6] [--steps 200]`` (needs the ``bench``
extra for stable-baselines3).

The halves: the critics' (TD target, Q of the buffer's actions, loss, backward) on a worker
thread while the calling thread runs the actor's and the temperature's (policy actions, Q with
detached critic weights, both losses, backward), one intra-op thread each. Their parameters are
disjoint, so are their gradients, and one Adam step follows; the policy noise is drawn first in
:meth:`dlotk.rl.SAC.update`'s order, so the result is that update's up to float rounding
(``--check``). It is not in the package: it pays only where torch is held at one thread around
a whole loop of updates, as here, while ``SAC.update`` must give the process back its thread
count, and switching it twice an update cost more than the overlap gains (benchmarks/README.md).

Three agents, measured interleaved round after round on the same pre-filled buffer (as
``bench_sac.py``): SB3, dlotk's ``SAC.update`` (two threads), and the halves (one thread each,
held for the round). The last line is a JSON object with ``halves_vs_sb3`` and
``sequential_vs_sb3`` (best rounds) and the machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import torch
from bench_sac import _random_data, _sb3_model

from ceilings import machine
from dlotk.rl import SAC, ReplayBuffer, SACConfig, TransitionBatch

POOL = ThreadPoolExecutor(1, thread_name_prefix="critic-half")


def update_halves(agent: SAC, batch: TransitionBatch) -> list[float]:
    """One update of ``agent`` as two concurrent halves (torch held at one thread by the caller)."""
    cfg = agent.config
    if cfg.obs_norm == "running":
        agent.normalizer.update(batch.obs)
    n = batch.obs.shape[0]
    noise_next = torch.randn((n, cfg.act_dim), generator=agent.generator)  # SAC.update's order
    noise = torch.randn((n, cfg.act_dim), generator=agent.generator)
    obs = agent._norm_obs(batch.obs)
    act = agent._norm_act(batch.action)
    alpha = agent.log_alpha.exp().detach()
    agent.optimizer.zero_grad(set_to_none=True)

    def critic_half() -> tuple[torch.Tensor, torch.Tensor]:
        target = _target(agent, batch, noise_next, alpha)
        q = agent.critic(torch.cat([obs, act], 1)).squeeze(-1)
        q_loss = (q - target).square().mean(1).sum()
        q_loss.backward()
        return q_loss.detach(), q.detach().mean()

    critic = POOL.submit(critic_half)
    a, logp = agent.actor.sample(obs, agent.generator, noise)
    q_pi = agent.critic(torch.cat([obs, a], 1), detach=True)
    policy_loss = (alpha * logp - q_pi.min(0).values.squeeze(-1)).mean()
    alpha_loss = -(agent.log_alpha * (logp.detach() + agent.target_entropy)).mean()
    (policy_loss + alpha_loss).backward()
    q_loss, q_mean = critic.result()
    agent.optimizer.step()
    with torch.no_grad():
        torch._foreach_lerp_(agent._target, agent._online, cfg.tau)
    agent.n_updates += 1
    stats = [q_loss, policy_loss.detach(), alpha, alpha_loss.detach(), -logp.mean().detach(), q_mean]
    return torch.stack(stats).tolist()


@torch.no_grad()
def _target(agent: SAC, batch: TransitionBatch, noise: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """``SAC.td_target`` with given policy noise (no ``q_bounds``: the benchmark's agent has none)."""
    next_obs = agent._norm_obs(batch.next_obs)
    next_a, next_logp = agent.actor.sample(next_obs, agent.generator, noise)
    q_next = agent.critic_target(torch.cat([next_obs, next_a], 1))
    v_next = q_next.min(0).values.squeeze(-1) - alpha * next_logp
    return batch.reward + agent.config.gamma * (1.0 - batch.terminated) * v_next


def _agent(data: dict[str, np.ndarray], halves: bool) -> tuple[Callable[[int], None], SAC, ReplayBuffer]:
    n = len(data["reward"])
    buf = ReplayBuffer(n)
    buf.add(data["obs"], data["action"], data["reward"], data["next_obs"], data["terminated"], False)
    agent = SAC(SACConfig(hidden=(256, 256), batch_size=256, seed=0))
    rng = np.random.default_rng(0)

    def run(steps: int) -> None:
        if not halves:
            for _ in range(steps):
                agent.update(buf.sample(256, rng))
            return
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            for _ in range(steps):
                update_halves(agent, buf.sample(256, rng))
        finally:
            torch.set_num_threads(threads)

    return run, agent, buf


def check() -> float:
    """Largest parameter difference between the halves and ``SAC.update`` after 20 updates."""
    data = _random_data(5_000, seed=0)
    _, seq, buf = _agent(data, False)
    _, par, _ = _agent(data, True)
    for k in range(20):
        batch = buf.sample(256, np.random.default_rng(k))
        seq.update(batch)
        update_halves(par, batch)
    return max(
        float((p - q).abs().max())
        for p, q in zip(
            [*seq.critic.parameters(), *seq.actor.parameters()],
            [*par.critic.parameters(), *par.actor.parameters()],
            strict=True,
        )
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=6, help="interleaved measurement rounds")
    p.add_argument("--steps", type=int, default=200, help="gradient steps per agent per round")
    p.add_argument("--check", action="store_true", help="only compare with SAC.update and exit")
    args = p.parse_args()
    torch.set_num_threads(2)
    warnings.filterwarnings("ignore", category=UserWarning)
    if args.check:
        print(json.dumps({"max_param_difference_after_20_updates": check()}))
        return
    data = _random_data(100_000, seed=0)
    agents: dict[str, Callable[[int], None]] = {
        "sb3": _sb3_model(data, seed=0),
        "sequential": _agent(data, False)[0],
        "halves": _agent(data, True)[0],
    }
    for run in agents.values():
        run(20)
    rates: dict[str, list[float]] = {k: [] for k in agents}
    for r in range(args.rounds):
        order = list(agents) if r % 2 == 0 else list(agents)[::-1]
        for name in order:
            t0 = time.perf_counter()
            agents[name](args.steps)
            rates[name].append(args.steps / (time.perf_counter() - t0))
        print(f"round {r}: " + ", ".join(f"{k} {v[-1]:.1f}/s" for k, v in rates.items()), flush=True)
    best = {k: max(v) for k, v in rates.items()}
    result: dict[str, Any] = {
        "halves_vs_sb3": round(best["halves"] / best["sb3"], 3),
        "sequential_vs_sb3": round(best["sequential"] / best["sb3"], 3),
        "halves_vs_sequential": round(best["halves"] / best["sequential"], 3),
        "updates_per_s": {k: round(v, 1) for k, v in best.items()},
        "median_updates_per_s": {k: round(statistics.median(v), 1) for k, v in rates.items()},
        "rounds": args.rounds,
        "steps_per_round": args.steps,
        "torch": torch.__version__,
        **machine(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
