"""The SAC update's gradients written out by hand (float32), for :class:`dlotk.rl.sac.SAC`.

Why not autograd: at batch 256 with 256 x 256 networks an update is about 600 MFLOP of
matmuls (about 4 ms on two Zen 3 cores) and a few hundred small operations around them, and on
a CPU each of those costs PyTorch's per-operation overhead: recording the graph, the backward
engine's bookkeeping, a fresh output for every gradient. The networks here are plain ReLU MLPs
and the losses are short, so their gradients are a few lines each, computed with exactly the
matmuls autograd would run (no FLOP added or removed) and about a quarter fewer operations
around them (234 against 316 dispatched operations an update at the default sizes). The
functions mirror the forward code of :class:`~dlotk.rl.sac.Actor` and
:class:`~dlotk.rl.sac.EnsembleMLP` and are checked against autograd on the same batches
(``tests/test_sac_grad.py``: every gradient and metric, over several steps, for each option
that changes the losses).

Shapes: ``B`` rows, ``M`` critic members, weights ``(M, in, out)`` (the actor is a one-member
stack), biases ``(M, 1, out)``. Everything here runs under ``torch.no_grad``; gradients are
written to the parameters' ``.grad``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch.nn import functional as F  # noqa: N812  (the universal torch idiom)

# The ReLU's backward: the gradient where the ReLU's output is positive, else 0, in one pass
# (what autograd itself runs for relu).
_relu_backward = torch.ops.aten.threshold_backward

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


class ActorPass(NamedTuple):
    """What the actor's forward pass keeps for its backward.

    Attributes:
        hidden: The input and every hidden activation (after its ReLU), ``(B, width)`` each.
        action: ``tanh(u)`` in ``[-1, 1]``, ``(B, act_dim)``.
        log_prob: Log-probability of ``action``, ``(B,)``.
        std: Standard deviation of the pre-tanh Gaussian, ``(B, act_dim)``.
        tanh_z: ``tanh`` of the raw log-std output (the soft clamp's), ``(B, act_dim)``.
        noise: The standard normal draws, ``(B, act_dim)``.
    """

    hidden: list[torch.Tensor]
    action: torch.Tensor
    log_prob: torch.Tensor
    std: torch.Tensor
    tanh_z: torch.Tensor
    noise: torch.Tensor

    def rows(self, start: int, stop: int) -> ActorPass:
        """The same pass restricted to rows ``start:stop`` (views, no copies)."""
        return ActorPass(
            [h[start:stop] for h in self.hidden],
            self.action[start:stop],
            self.log_prob[start:stop],
            self.std[start:stop],
            self.tanh_z[start:stop],
            self.noise[start:stop],
        )


def actor_forward(
    weights: list[torch.Tensor],
    biases: list[torch.Tensor],
    x: torch.Tensor,
    noise: torch.Tensor,
    log_std_min: float,
    log_std_max: float,
) -> ActorPass:
    """The tanh-Gaussian policy's reparameterised sample, as :meth:`dlotk.rl.sac.Actor.sample`.

    Args:
        weights: The actor's one-member weights ``(1, in, out)`` per layer.
        biases: Its biases ``(1, 1, out)``.
        x: Normalised observations ``(B, obs_dim)``.
        noise: Standard normal draws ``(B, act_dim)``.
        log_std_min: Lower bound of the soft-clamped log-std.
        log_std_max: Upper bound.
    """
    d = noise.shape[1]
    hidden = [x]
    h = x
    for w, b in zip(weights[:-1], biases[:-1], strict=True):
        h = torch.mm(h, w[0]).add_(b[0]).relu_()  # as EnsembleMLP: the bias after the product
        hidden.append(h)
    out = torch.addmm(biases[-1][0], h, weights[-1][0])
    mean, z = out[:, :d], out[:, d:]
    tanh_z = torch.tanh(z)
    log_std = (tanh_z + 1).mul_(0.5 * (log_std_max - log_std_min)).add_(log_std_min)
    std = log_std.exp()
    u = torch.addcmul(mean, std, noise)
    # log N(u) - log|d tanh(u)/du|, with log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)).
    gauss = noise.square().mul_(0.5).add_(log_std).sum(-1)
    squash = (u + F.softplus(-2 * u)).sum(-1)
    log_prob = squash.mul_(2.0).sub_(gauss).sub_(d * (_LOG_SQRT_2PI + 2 * math.log(2.0)))
    return ActorPass(hidden, torch.tanh(u), log_prob, std, tanh_z, noise)


def actor_backward(
    weights: list[torch.Tensor],
    biases: list[torch.Tensor],
    p: ActorPass,
    d_action: torch.Tensor,
    d_log_prob: torch.Tensor | float,
    log_std_min: float,
    log_std_max: float,
) -> None:
    """Gradients of ``sum(d_action * action) + sum(d_log_prob * log_prob)`` into the actor's ``.grad``.

    Args:
        weights: The actor's weight parameters (their ``.grad`` is set).
        biases: Its bias parameters.
        p: The forward pass of the rows that carry the loss.
        d_action: The loss's gradient with respect to ``action``, ``(B, act_dim)``.
        d_log_prob: Its gradient with respect to ``log_prob``: ``(B,)``, or one value for every row.
        log_std_min: As in :func:`actor_forward`.
        log_std_max: As in :func:`actor_forward`.
    """
    a = p.action
    if isinstance(d_log_prob, torch.Tensor) and d_log_prob.dim() == 1:
        d_log_prob = d_log_prob.unsqueeze(1)
    # log_prob = sum(-noise^2 / 2 - log_std) - sum(log(1 - tanh(u)^2)) + const, u = mean + std noise:
    # d log_prob / du = 2 tanh(u) = 2 a, d log_prob / d log_std = -1 (plus the path through u),
    # d a / du = 1 - a^2.
    g_u = (1 - a.square()).mul_(d_action).add_(a * (2 * d_log_prob))
    g_log_std = (g_u * p.std).mul_(p.noise).sub_(d_log_prob)
    g_z = (1 - p.tanh_z.square()).mul_(g_log_std).mul_(0.5 * (log_std_max - log_std_min))
    g = torch.cat([g_u, g_z], 1)
    for i in range(len(weights) - 1, -1, -1):
        h_in = p.hidden[i]
        weights[i].grad = torch.mm(h_in.T, g).unsqueeze(0)
        biases[i].grad = g.sum(0, keepdim=True).unsqueeze(0)
        if i > 0:
            g = _relu_backward(torch.mm(g, weights[i][0].T), h_in, 0)


def critic_forward(
    weights: list[torch.Tensor], biases: list[torch.Tensor], shared: torch.Tensor, action: torch.Tensor
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Every member's Q of ``(obs, action)``, given the observations' part of the first layer.

    ``shared`` is ``EnsembleMLP.first_product(obs)``, ``(M, B, hidden)``.

    Returns:
        ``(q, hidden)``: ``q`` is ``(M, B)``; ``hidden`` every hidden activation (after its
        ReLU), ``(M, B, width)`` each, for the backward.
    """
    m, b = shared.shape[0], shared.shape[1]
    dx = weights[0].shape[1] - action.shape[1]
    h = (
        torch.baddbmm(shared, action.expand(m, b, action.shape[1]), weights[0][:, dx:])
        .add_(biases[0])
        .relu_()
    )
    hidden = [h]
    for w, bias in zip(weights[1:-1], biases[1:-1], strict=True):
        h = torch.bmm(h, w).add_(bias).relu_()
        hidden.append(h)
    # The width-1 output as a dot product per row (see dlotk.rl.sac._output_layer).
    q = torch.linalg.vecdot(h, weights[-1].transpose(1, 2)).add_(biases[-1].view(m, 1))
    return q, hidden


def _to_last_hidden(
    weights: list[torch.Tensor], hidden: list[torch.Tensor], d_q: torch.Tensor
) -> torch.Tensor:
    """The gradient at the last hidden layer's pre-activation, from ``d_q`` ``(M, B)``."""
    return _relu_backward(d_q.unsqueeze(-1) * weights[-1].transpose(1, 2), hidden[-1], 0)


def critic_action_grad(
    weights: list[torch.Tensor], hidden: list[torch.Tensor], d_q: torch.Tensor, act_dim: int
) -> torch.Tensor:
    """The gradient of ``sum(d_q * q)`` with respect to the action ``(B, act_dim)``, weights held fixed."""
    g = _to_last_hidden(weights, hidden, d_q)
    for i in range(len(weights) - 2, 0, -1):
        g = _relu_backward(torch.bmm(g, weights[i].transpose(1, 2)), hidden[i - 1], 0)
    return torch.bmm(g, weights[0][:, -act_dim:].transpose(1, 2)).sum(0)


def critic_backward(
    weights: list[torch.Tensor],
    biases: list[torch.Tensor],
    inputs: torch.Tensor,
    hidden: list[torch.Tensor],
    d_q: torch.Tensor,
) -> None:
    """Gradients of ``sum(d_q * q)`` into every member's weights' and biases' ``.grad``.

    Args:
        weights: The critics' weight parameters.
        biases: Their bias parameters.
        inputs: The first layer's input, ``cat[obs, action]`` ``(B, in)``, shared by the members.
        hidden: :func:`critic_forward`'s activations.
        d_q: The loss's gradient with respect to ``q``, ``(M, B)``.
    """
    m = d_q.shape[0]
    weights[-1].grad = torch.bmm(d_q.unsqueeze(1), hidden[-1]).transpose(1, 2).contiguous()
    biases[-1].grad = d_q.sum(1).view(m, 1, 1)
    g = _to_last_hidden(weights, hidden, d_q)
    for i in range(len(weights) - 2, 0, -1):
        weights[i].grad = torch.bmm(hidden[i - 1].transpose(1, 2), g)
        biases[i].grad = g.sum(1, keepdim=True)
        g = _relu_backward(torch.bmm(g, weights[i].transpose(1, 2)), hidden[i - 1], 0)
    weights[0].grad = torch.bmm(inputs.T.expand(m, *inputs.T.shape), g)
    biases[0].grad = g.sum(1, keepdim=True)


def min_member_grad(q: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``min`` over the members of ``q`` ``(M, B)`` and the gradient of ``scale * sum(min)`` w.r.t. ``q``.

    The gradient goes to the member ``torch.min`` returns (ties: its choice), as autograd's.
    """
    values, index = q.min(0)
    members = torch.arange(q.shape[0], device=q.device).unsqueeze(1)
    return values, (members == index).to(q.dtype).mul_(scale)
