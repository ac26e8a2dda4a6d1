"""SAC's hand-written gradients (dlotk.rl.sac_grad) against autograd's, and the direct fused Adam step."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest
import torch

from dlotk.constants import OBS_DIM
from dlotk.rl import SAC, ReplayBuffer, SACConfig, TransitionBatch, sac_grad
from dlotk.rl.sac import LOG_STD_MAX, LOG_STD_MIN, fused_adam_step


def _buffer(n: int = 400, seed: int = 0) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(n, OBS_DIM, 6)
    buf.add(
        rng.normal(size=(n, OBS_DIM)) * 0.3,
        rng.uniform(-0.01, 0.01, (n, 6)),
        rng.normal(-1.0, 0.5, n),
        rng.normal(size=(n, OBS_DIM)) * 0.3,
        rng.random(n) < 0.1,
        False,
    )
    return buf


def _gradients(
    agent: SAC, update: Any, batch: TransitionBatch
) -> tuple[dict[str, float], dict[str, torch.Tensor]]:
    """One update's metrics and the gradients it computed, caught before its optimiser step."""
    grads: dict[str, torch.Tensor] = {}
    named = [("critic." + n, p) for n, p in agent.critic.named_parameters()]
    named += [("actor." + n, p) for n, p in agent.actor.named_parameters()] + [("log_alpha", agent.log_alpha)]

    def catch() -> None:
        grads.update({n: p.grad.clone() for n, p in named if p.grad is not None})

    agent._step = catch  # type: ignore[method-assign]
    metrics = update(batch)
    del agent._step
    return metrics, grads


CONFIGS = [
    {},
    {"hidden": (48,)},
    {"hidden": (32, 40, 24)},
    {"autotune_alpha": False, "init_alpha": 0.3},
    {"q_bounds": (-20.0, -5.0), "max_grad_norm": 0.5, "target_entropy": -2.0},
    {"obs_norm": "none", "gamma": 0.9},
]


@pytest.mark.parametrize(
    "kwargs", CONFIGS, ids=["defaults", "one-layer", "three-layers", "fixed-alpha", "bounds-clip", "no-norm"]
)
def test_hand_written_gradients_are_autograds(kwargs: dict[str, Any]) -> None:
    # Two agents with the same seed draw the same noise in the same order; every gradient and
    # every metric of the hand-written update must be autograd's, for each option that changes
    # the losses (depth, fixed temperature, clamped targets, no normalisation).
    buf = _buffer()
    config = SACConfig(**({"hidden": (64, 64)} | kwargs), seed=3)
    hand, ref = SAC(config), SAC(config)
    rng = np.random.default_rng(1)
    for step in range(3):  # a few steps, so that Adam's state and the targets move too
        batch = buf.sample(128, rng)
        m_hand, g_hand = _gradients(hand, hand.update, batch)
        m_ref, g_ref = _gradients(ref, ref._update_autograd, batch)
        assert g_hand.keys() == g_ref.keys()
        assert ("log_alpha" in g_hand) == config.autotune_alpha
        for name in g_ref:
            scale = g_ref[name].abs().max().item()
            torch.testing.assert_close(
                g_hand[name], g_ref[name], rtol=1e-5, atol=1e-6 * max(scale, 1e-3), msg=name
            )
        assert m_hand == pytest.approx(m_ref, rel=1e-5, abs=1e-6)
        for agent in (hand, ref):  # the same step for both, from their own (equal) gradients
            agent._step()
        for a, b in zip(hand.critic.parameters(), ref.critic.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
        assert hand.n_updates == ref.n_updates == step + 1


def test_the_gradients_are_real_finite_differences() -> None:
    # Autograd can be wrong only where both are; a finite difference of the critics' loss in
    # float64 along a random direction checks the hand-written critic gradient independently.
    torch.manual_seed(0)
    members, n, obs_dim, act_dim, hidden = 2, 16, 5, 3, (7, 6)
    sizes = [obs_dim + act_dim, *hidden, 1]
    ws = [torch.randn(members, i, o, dtype=torch.float64) * 0.5 for i, o in itertools.pairwise(sizes)]
    bs = [torch.randn(members, 1, o, dtype=torch.float64) * 0.1 for o in sizes[1:]]
    obs = torch.randn(n, obs_dim, dtype=torch.float64)
    act = torch.randn(n, act_dim, dtype=torch.float64)
    target = torch.randn(n, dtype=torch.float64)

    def first_product(ws: list[torch.Tensor]) -> torch.Tensor:  # as EnsembleMLP.first_product
        return torch.bmm(obs.expand(members, *obs.shape), ws[0][:, :obs_dim])

    def loss(ws: list[torch.Tensor], bs: list[torch.Tensor]) -> torch.Tensor:
        q, _ = sac_grad.critic_forward(ws, bs, first_product(ws), act)
        return (q - target).square().mean(1).sum()

    params = [torch.nn.Parameter(t.clone()) for t in ws + bs]
    with torch.no_grad():
        q, hidden_acts = sac_grad.critic_forward(params[:3], params[3:], first_product(params[:3]), act)
        sac_grad.critic_backward(
            params[:3], params[3:], torch.cat([obs, act], 1), hidden_acts, (q - target) * (2.0 / n)
        )
    grads = [p.grad for p in params]
    assert all(g is not None for g in grads)
    direction = [torch.randn_like(t) for t in ws + bs]
    eps = 1e-6

    def moved(sign: float) -> torch.Tensor:
        shifted = [t + sign * eps * d for t, d in zip(ws + bs, direction, strict=True)]
        return loss(shifted[:3], shifted[3:])

    plus, minus = moved(1.0), moved(-1.0)
    numeric = float((plus - minus) / (2 * eps))
    analytic = sum(float((g * d).sum()) for g, d in zip(grads, direction, strict=True))  # type: ignore[operator]
    assert analytic == pytest.approx(numeric, rel=1e-6)


def test_actor_forward_is_the_actors_sample() -> None:
    # The hand-written forward keeps what its backward needs; its action and log-probability
    # must be Actor.sample's for the same noise.
    agent = SAC(SACConfig(hidden=(32, 32), seed=2))
    obs = torch.randn(50, OBS_DIM)
    noise = torch.randn(50, 6)
    a_ref, logp_ref = agent.actor.sample(obs, agent.generator, noise)
    with torch.no_grad():
        p = sac_grad.actor_forward(
            list(agent.actor.net.weights), list(agent.actor.net.biases), obs, noise, LOG_STD_MIN, LOG_STD_MAX
        )
    torch.testing.assert_close(p.action, a_ref.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(p.log_prob, logp_ref.detach(), rtol=1e-5, atol=1e-5)
    rows = p.rows(10, 20)
    assert torch.equal(rows.action, p.action[10:20]) and len(rows.hidden) == len(p.hidden)
    assert all(torch.equal(h, full[10:20]) for h, full in zip(rows.hidden, p.hidden, strict=True))


def test_the_policy_gradient_goes_to_the_smaller_critic_only() -> None:
    q = torch.tensor([[1.0, 5.0, -2.0], [2.0, 3.0, -2.5]])
    values, grad = sac_grad.min_member_grad(q, -0.5)
    assert values.tolist() == [1.0, 3.0, -2.5]
    assert grad.tolist() == [[-0.5, 0.0, 0.0], [0.0, -0.5, -0.5]]
    qa = q.clone().requires_grad_(True)
    (qa.min(0).values.sum() * -0.5).backward()
    assert torch.equal(qa.grad, grad)  # type: ignore[arg-type]


def test_bf16_updates_stay_on_autograd() -> None:
    # Under bf16 autocast the casts are autograd's to define; the hand-written form is float32 only.
    assert SAC(SACConfig(hidden=(16, 16)))._by_hand
    agent = SAC(SACConfig(hidden=(16, 16), bf16=True))
    assert not agent._by_hand
    metrics = agent.update(_buffer(100).sample(32, np.random.default_rng(0)))
    assert all(math.isfinite(v) for v in metrics.values())


def _adam_pair() -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    torch.manual_seed(0)
    shapes = [(5, 3), (4,), ()]
    a = [torch.randn(s, requires_grad=True) for s in shapes]
    b = [t.detach().clone().requires_grad_(True) for t in a]
    return a, b


@pytest.mark.parametrize("lrs", [(3e-4, 3e-4, 3e-4), (1e-3, 3e-4, 1e-2)], ids=["one-lr", "three-lrs"])
def test_fused_adam_step_is_optimizer_step_bit_for_bit(lrs: tuple[float, ...]) -> None:
    a, b = _adam_pair()
    opt_a = torch.optim.Adam([{"params": [p], "lr": lr} for p, lr in zip(a, lrs, strict=True)], fused=True)
    opt_b = torch.optim.Adam([{"params": [p], "lr": lr} for p, lr in zip(b, lrs, strict=True)], fused=True)
    taken = []
    for k in range(5):
        for x, y in zip(a, b, strict=True):
            x.grad = torch.randn_like(x)
            y.grad = x.grad.clone()
        if k == 3:  # a parameter without a gradient is skipped, as by Adam.step
            a[2].grad = b[2].grad = None
        opt_a.step()
        taken.append(fused_adam_step(opt_b))
        if not taken[-1]:
            opt_b.step()
    assert taken == [False, True, True, True, True]  # the first step initialises the state
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
        for key in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(opt_a.state[x][key], opt_b.state[y][key])


def test_fused_adam_step_declines_what_it_does_not_compute() -> None:
    p = torch.zeros(3, requires_grad=True)
    for opt in (
        torch.optim.Adam([p], amsgrad=True, fused=True),
        torch.optim.Adam([p], fused=False),
        torch.optim.SGD([p], lr=0.1),
    ):
        p.grad = torch.ones(3)
        opt.step()  # state initialised: only the option itself can refuse
        before = p.detach().clone()
        assert not fused_adam_step(opt)
        assert torch.equal(p, before)
