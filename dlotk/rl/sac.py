"""Goal-conditioned Soft Actor-Critic (paper, Section IV-B), written for speed on small batches.

The update follows CleanRL's ``sac_continuous_action.py`` (twin Q, target networks with Polyak
averaging, automatic entropy tuning, tanh-squashed Gaussian policy), with these choices:

* **Fused twin Q.** Both critics are one :class:`EnsembleMLP` whose weights carry a leading
  member axis, so one ``baddbmm`` per layer evaluates both, and one fused Adam steps both.
* **Entropy in the normalised action space.** The policy samples ``u ~ N``, squashes
  ``a = tanh(u)`` in ``[-1, 1]`` and only then scales to the env's bounds. The log-probability
  (and so the entropy that alpha tunes towards ``-act_dim``) is that of the ``[-1, 1]`` action,
  as in SB3. Including the scale's Jacobian (CleanRL does) would shift the entropy by
  ``sum(log scale)`` = -27.6 nats for the DLO's 10 mm / 0.05 rad bounds, below even the
  uniform distribution's, and alpha would grow without limit.
* **Hand-written gradients.** In float32 an update computes its gradients without autograd
  (:mod:`dlotk.rl.sac_grad`: the same matmuls, about a quarter fewer operations around them, and
  autograd's result up to float rounding), and steps the fused Adam kernel directly
  (:func:`fused_adam_step`). At batch 256 a third to a half of an update is spent around its
  matmuls rather than in them (`benchmarks/bench_sac.py`: `efficiency`).
  Under bf16 autocast the update stays on autograd.
* **Observation normalisation** with running statistics (see :class:`ObsNormalizer`).
* **Truncation.** The target uses ``(1 - terminated)``; batches carry no ``done`` or
  ``truncated`` (see :mod:`dlotk.rl.buffers`), so a time limit always bootstraps.
* **Concurrent halves.** :meth:`SAC.update_many`, the trainer's block of updates, runs each
  update's critic half and actor half on two worker threads (on a CPU with two or more torch
  threads), with the same result as :meth:`SAC.update` (``benchmarks/bench_sac.py``).
* **Own random generator.** Policy noise comes from a ``torch.Generator`` saved in the
  checkpoint, so a loaded agent acts and updates exactly as the saved one would have.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812  (the universal torch idiom)

from dlotk.constants import ACTION_DIM, N_KEYPOINTS, OBS_DIM
from dlotk.errors import DlotkError
from dlotk.rl import sac_grad
from dlotk.rl.buffers import TransitionBatch

DEFAULT_ACTION_HIGH = (0.01, 0.01, 0.05, 0.01, 0.01, 0.05)
"""The DLO env's per-step bounds (``EnvConfig`` defaults): 10 mm and 0.05 rad per gripper."""

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
CHECKPOINT_VERSION = 1
_METRICS = ("q_loss", "policy_loss", "alpha", "alpha_loss", "entropy", "q_mean")


@dataclass(frozen=True)
class SACConfig:
    """SAC hyper-parameters; validated on creation.

    Attributes:
        obs_dim: Observation size (58 for the DLO env: X, r, goal).
        act_dim: Action size (6: both grippers' ``(dx, dy, dyaw)``).
        action_low: Lower action bound per dimension, env units; ``None``: ``-action_high``.
        action_high: Upper action bound per dimension, env units.
        hidden: Hidden layer widths of the actor and of each critic.
        gamma: Discount.
        tau: Polyak factor of the target critics (``target += tau * (online - target)``).
        actor_lr: Adam learning rate of the policy.
        critic_lr: Adam learning rate of the critics.
        alpha_lr: Adam learning rate of ``log(alpha)``.
        init_alpha: Initial entropy temperature.
        autotune_alpha: Tune alpha towards ``target_entropy``; else keep ``init_alpha``.
        target_entropy: Entropy target (nats, of the ``[-1, 1]`` action); ``None``: ``-act_dim``.
        batch_size: Default batch size for callers that sample for :meth:`SAC.update`.
        obs_norm: ``"running"`` (statistics updated from every update's batch), ``"fixed"``
            (set once with :meth:`SAC.set_obs_stats`) or ``"none"``.
        obs_clip: Normalised observations are clipped to ``[-obs_clip, obs_clip]``.
        obs_min_std: Floor of the normaliser's standard deviation (units of the observation:
            m and rad), so a coordinate that barely varies is not blown up.
        q_bounds: ``(low, high)`` bounds of the discounted return of the rewards alone, e.g.
            ``r_min / (1 - gamma)`` and the most reward an episode can collect. The soft
            Bellman target is clamped to ``[low, high + alpha H_max gamma / (1 - gamma)]``, the
            second term the most the entropy bonus can add (``H_max = act_dim log 2``, the
            entropy of the uniform action on ``[-1, 1]^act_dim``): no true soft value lies
            outside, and a target outside is the start of a divergence feeding itself.
        max_grad_norm: Clip the critics' gradient norm to this (``None``: no clipping).
        bf16: Run the network matmuls under bfloat16 autocast (CPU AMX or CUDA); losses,
            log-probabilities, alpha and optimiser state stay float32.
        device: ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ... or ``"auto"`` (CUDA when available).
        seed: Seed of the agent's own generator (weight init and policy noise).
    """

    obs_dim: int = OBS_DIM
    act_dim: int = ACTION_DIM
    action_low: tuple[float, ...] | None = None
    action_high: tuple[float, ...] = DEFAULT_ACTION_HIGH
    hidden: tuple[int, ...] = (256, 256)
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    init_alpha: float = 1.0
    autotune_alpha: bool = True
    target_entropy: float | None = None
    batch_size: int = 256
    obs_norm: Literal["running", "fixed", "none"] = "running"
    obs_clip: float = 10.0
    obs_min_std: float = 1e-3
    q_bounds: tuple[float, float] | None = None
    max_grad_norm: float | None = None
    bf16: bool = False
    device: str = "cpu"
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("obs_dim", "act_dim", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if len(self.action_high) != self.act_dim:
            raise ValueError(f"action_high has {len(self.action_high)} values, act_dim={self.act_dim}")
        low = self.low
        if len(low) != self.act_dim:
            raise ValueError(f"action_low has {len(low)} values, act_dim={self.act_dim}")
        if not all(
            math.isfinite(lo) and math.isfinite(hi) and lo < hi
            for lo, hi in zip(low, self.action_high, strict=True)
        ):
            raise ValueError(
                f"action_low={low} and action_high={self.action_high} must be finite with low < high"
            )
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden={self.hidden} must be a non-empty tuple of positive widths")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma={self.gamma} must be in [0, 1)")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau={self.tau} must be in (0, 1]")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha", "obs_clip", "obs_min_std"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v} must be finite and > 0")
        if self.target_entropy is not None and not math.isfinite(self.target_entropy):
            raise ValueError(f"target_entropy={self.target_entropy} must be finite")
        if self.q_bounds is not None and not (
            len(self.q_bounds) == 2
            and all(math.isfinite(v) for v in self.q_bounds)
            and self.q_bounds[0] < self.q_bounds[1]
        ):
            raise ValueError(f"q_bounds={self.q_bounds} must be two finite values, low < high")
        if self.max_grad_norm is not None and not (
            math.isfinite(self.max_grad_norm) and self.max_grad_norm > 0
        ):
            raise ValueError(f"max_grad_norm={self.max_grad_norm} must be positive (or None)")
        if self.obs_norm not in ("running", "fixed", "none"):
            raise ValueError(f"obs_norm={self.obs_norm!r} is not one of 'running', 'fixed', 'none'")
        if not (self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda")):
            raise ValueError(f"device={self.device!r} is not 'cpu', 'cuda[:i]' or 'auto'")

    @property
    def low(self) -> tuple[float, ...]:
        """Lower action bounds (``action_low``, or ``-action_high`` when not given)."""
        return tuple(-h for h in self.action_high) if self.action_low is None else tuple(self.action_low)

    @property
    def entropy_target(self) -> float:
        """The entropy alpha is tuned towards: ``target_entropy`` or ``-act_dim``."""
        return -float(self.act_dim) if self.target_entropy is None else float(self.target_entropy)

    def to_dict(self) -> dict[str, Any]:
        """The constructor arguments as plain Python values (for checkpoints and logs)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SACConfig:
        """Inverse of :meth:`to_dict` (lists from JSON become tuples)."""
        d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**d)

    @classmethod
    def for_env(cls, env: Any, **kwargs: Any) -> SACConfig:
        """A config whose sizes and action bounds are read from a gymnasium env's spaces."""
        return cls(
            obs_dim=int(np.prod(env.observation_space.shape)),
            act_dim=int(np.prod(env.action_space.shape)),
            action_low=tuple(float(v) for v in np.ravel(env.action_space.low)),
            action_high=tuple(float(v) for v in np.ravel(env.action_space.high)),
            **kwargs,
        )


def resolve_device(device: str) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; anything else as given (checked)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise DlotkError(f"device={device!r} was asked for but torch sees no CUDA device; use 'cpu'")
    return torch.device(device)


class ObsNormalizer(nn.Module):
    """Per-dimension ``(obs - mean) / std``, clipped, with running or fixed statistics.

    Why running statistics: the observation mixes metres (keypoints of 0.5 m cables, each at
    its own mean x along the cable) and radians (yaws up to 2), and the spread of each
    coordinate depends on the data the agent has seen, which grows over MBPO epochs. Fixed
    bounds from the workspace would be stationary but leave every keypoint's coordinate
    off-centre. The batch statistics are merged with Chan's parallel formula (exact in
    float64), so after ``N`` samples a new batch of ``b`` moves them by about ``b / N``:
    they settle within a few thousand updates, and they are part of the checkpoint.

    Args:
        dim: Observation size.
        clip: Clip of the normalised values.
        min_std: Floor of the standard deviation.
    """

    mean: torch.Tensor
    var: torch.Tensor
    count: torch.Tensor
    _shift: torch.Tensor
    _scale: torch.Tensor

    def __init__(self, dim: int, clip: float = 10.0, min_std: float = 1e-3) -> None:
        super().__init__()
        self.clip, self.min_std = clip, min_std
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        # float32 copies used in forward, refreshed after every change of the statistics.
        self.register_buffer("_shift", torch.zeros(dim), persistent=False)
        self.register_buffer("_scale", torch.ones(dim), persistent=False)
        self._frozen = False  # a Python flag, so that update() needs no device sync to check it
        self._refresh()

    def _refresh(self) -> None:
        self._shift.copy_(self.mean)
        self._scale.copy_(1.0 / self.var.sqrt().clamp_min(self.min_std))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merge the statistics of a batch ``(B, dim)`` into the running ones."""
        b = x.shape[0]
        if b == 0 or self.frozen:
            return
        # Batch moments in the batch's precision (float32 is plenty for one batch), merged in float64.
        x = x.detach()
        bmean = x.mean(0)
        bvar = (x - bmean).square().mean(0).to(torch.float64)  # two-pass; 3x faster than var_mean here
        bmean = bmean.to(torch.float64)
        n = self.count + b
        delta = bmean - self.mean
        m2 = self.var * self.count + bvar * b + delta.square() * self.count * b / n
        self.mean.add_(delta * b / n)
        self.var.copy_(m2 / n)
        self.count.copy_(n)
        self._refresh()

    @torch.no_grad()
    def set(self, mean: np.ndarray | torch.Tensor, std: np.ndarray | torch.Tensor) -> None:
        """Set fixed statistics (``count`` becomes infinite so that nothing moves them)."""
        m = torch.as_tensor(np.asarray(mean, dtype=np.float64)).to(self.mean.device)
        s = torch.as_tensor(np.asarray(std, dtype=np.float64)).to(self.mean.device)
        if m.shape != self.mean.shape or s.shape != self.mean.shape:
            raise ValueError(f"mean and std must have shape {tuple(self.mean.shape)}")
        self.mean.copy_(m)
        self.var.copy_(s.square())
        self.count.fill_(math.inf)
        self._frozen = True
        self._refresh()

    @property
    def frozen(self) -> bool:
        """Whether the statistics were fixed with :meth:`set`."""
        return self._frozen

    def load_state_dict(self, state_dict: Any, strict: bool = True, assign: bool = False) -> Any:
        """Load statistics and refresh the float32 copies used by :meth:`forward`."""
        out = super().load_state_dict(state_dict, strict=strict, assign=assign)
        self._frozen = math.isinf(float(self.count))
        self._refresh()
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised and clipped observations."""
        return ((x - self._shift) * self._scale).clamp_(-self.clip, self.clip)


def _output_layer(h: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``h @ w + b`` for the last layer, ``(members, B, out)``.

    A width-1 output (each critic's Q) is a dot product per row, computed as one: a batched
    matrix product with one output column is a pathological shape for the CPU kernels. On Zen 3
    with two threads, 2 x 256 x 256 -> 1 took 92 us forward as ``baddbmm`` (2-3 GFLOP/s) against
    31 us as ``vecdot``, and 269 against 218 us forward and backward (``benchmarks/bench_sac.py``
    times both in every run: ``output_layer_us``).
    """
    if w.shape[-1] == 1:
        return torch.linalg.vecdot(h, w.transpose(1, 2)).unsqueeze(-1) + b
    return torch.baddbmm(b, h, w)


class EnsembleMLP(nn.Module):
    """``members`` independent ReLU MLPs evaluated together: weights ``(members, in, out)``.

    Every layer is one ``baddbmm`` over the members (the input is shared, so the first
    layer's is a stride-0 view, not a copy).

    Args:
        members: Number of independent networks (2 for twin Q).
        in_dim: Input size.
        hidden: Hidden widths.
        out_dim: Output size of each member.
        generator: Generator of the initial weights (``nn.Linear``'s default distribution).
    """

    def __init__(
        self,
        members: int,
        in_dim: int,
        hidden: tuple[int, ...],
        out_dim: int,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.members = members
        sizes = [in_dim, *hidden, out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default init (kaiming_uniform, a=sqrt(5))
            w = (torch.rand(members, fan_in, fan_out, generator=generator) * 2 - 1) * bound
            b = (torch.rand(members, 1, fan_out, generator=generator) * 2 - 1) * bound
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    def forward(self, x: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """Outputs ``(members, B, out)`` for a shared input ``(B, in)``.

        Args:
            x: Shared input of every member.
            detach: Use detached weights, so gradients reach ``x`` but not the parameters
                (the actor loss backpropagates through the critics without touching them).
        """
        return self._layers(x.expand(self.members, *x.shape), 0, detach)

    def _layers(self, h: torch.Tensor, start: int, detach: bool) -> torch.Tensor:
        """Layers ``start, start + 1, ...`` on ``h`` ``(members, B, width)``."""
        last = len(self.weights) - 1
        for i in range(start, last + 1):
            w, b = self.weights[i], self.biases[i]
            if detach:
                w, b = w.detach(), b.detach()
            if i < last:
                # Bias and ReLU in place on the matmul's output. baddbmm first copies the
                # broadcast bias into a fresh output, and an out-of-place ReLU writes another:
                # at batch 256 x width 256 those two passes cost 0.2-0.3 ms each inside an
                # update (cache-cold fresh memory); in place about 20 us. A/B on one thread,
                # interleaved with SB3: 1.25 -> 1.36 times SB3's updates per second.
                h = torch.bmm(h, w).add_(b).relu_()
            elif not torch.is_autocast_enabled(h.device.type):
                h = _output_layer(h, w, b)
            else:
                # The output layer (width 1 for Q, 2 act_dim for the policy) stays float32 under
                # bf16 autocast: its outputs keep float32 precision, and at these widths the
                # bf16 kernels are slower than float32 anyway (no AMX tile to fill).
                with torch.autocast(h.device.type, enabled=False):
                    h = _output_layer(h.float(), w, b)
        return h

    def forward_pair(
        self, x: torch.Tensor, y: torch.Tensor, y_pi: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``forward(cat[x, y])`` and ``forward(cat[x, y_pi], detach=True)``, sharing ``x``'s product.

        The critic loss scores the buffer's actions and the policy loss the policy's, on the same
        observations. The first layer splits into ``x W_x + y W_y``, and ``x W_x`` (58 of the 64
        input rows) is computed once for both: the policy's pass adds only ``y_pi W_y`` to its
        detached value, so that, as in :meth:`forward` with ``detach=True``, its gradient reaches
        ``y_pi`` and no weight. That saves a first-layer matmul and both concatenations.

        Args:
            x: ``(B, dx)`` shared input (observations), no gradient needed.
            y: ``(B, dy)`` second input of the weight-training pass (buffer actions).
            y_pi: ``(B, dy)`` second input of the detached pass (policy actions).

        Returns:
            ``(out, out_pi)``, each ``(members, B, out)``.
        """
        shared = self.first_product(x)
        return self.from_product(shared, y), self.from_product(shared, y_pi, detach=True)

    def first_product(self, x: torch.Tensor) -> torch.Tensor:
        """``x W_x``: the part of the first layer's product that :meth:`forward_pair` shares, ``(members, B, hidden)``."""
        if len(self.weights) < 2:
            raise ValueError("forward_pair needs a hidden layer")
        return torch.bmm(x.expand(self.members, *x.shape), self.weights[0][:, : x.shape[-1]])

    def from_product(self, shared: torch.Tensor, y: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """``forward(cat[x, y], detach)`` given ``shared`` = :meth:`first_product` ``(x)``.

        With ``detach`` the pass uses ``shared``'s detached value and detached weights, so its
        gradient reaches ``y`` only; without, it reaches the weights (and ``x`` through ``shared``).
        """
        w, b = self.weights[0], self.biases[0]
        dx = w.shape[1] - y.shape[-1]
        y = y.to(shared.dtype)
        if detach:
            shared, w, b = shared.detach(), w.detach(), b.detach()
        h = torch.baddbmm(shared, y.expand(self.members, *y.shape), w[:, dx:]).add_(b).relu_()
        return self._layers(h, 1, detach)


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy on normalised observations; actions in ``[-1, 1]``.

    Args:
        obs_dim: Observation size.
        act_dim: Action size.
        hidden: Hidden widths.
        generator: Generator of the initial weights.
    """

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], generator: torch.Generator | None = None
    ) -> None:
        super().__init__()
        self.net = EnsembleMLP(1, obs_dim, hidden, 2 * act_dim, generator)
        self.act_dim = act_dim

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log standard deviation of the pre-tanh Gaussian, both ``(B, act_dim)``."""
        out = self.net(obs)[0].float()
        mean, log_std = out[:, : self.act_dim], out[:, self.act_dim :]
        # CleanRL's soft clamp keeps gradients alive at the bounds (a hard clamp would zero them).
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        return mean, log_std

    def sample(
        self, obs: torch.Tensor, generator: torch.Generator, noise: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action in ``[-1, 1]`` and its log-probability ``(B,)``.

        Args:
            obs: Normalised observations ``(B, obs_dim)``.
            generator: Source of the standard normal noise.
            noise: ``(B, act_dim)`` standard normal draws to use instead of ``generator``'s
                (the curriculum's imagined evaluation draws them per candidate, so any split of
                its batch acts alike).
        """
        mean, log_std = self(obs)
        if noise is None:
            noise = torch.randn(mean.shape, generator=generator, device=mean.device)
        else:
            noise = noise.to(device=mean.device, dtype=mean.dtype).reshape(mean.shape)
        u = mean + log_std.exp() * noise
        # log N(u) - log|d tanh(u)/du|, with log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)),
        # exact and stable where tanh saturates (CleanRL's log(1 - a^2 + 1e-6) is biased there).
        log_prob = (-0.5 * noise.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2 * (math.log(2.0) - u - F.softplus(-2 * u))).sum(-1)
        return torch.tanh(u), log_prob


def fused_adam_step(optimizer: torch.optim.Optimizer) -> bool:
    """One step of a fused ``torch.optim.Adam``, as ``optimizer.step()`` computes it, with less Python around it.

    ``Adam.step`` took 313 us for the agent's parameters where this takes 144 us (Zen 3, two
    threads, an ad-hoc loop), the difference being Python around the same fused kernel: per-group checks, regrouping every tensor by device and dtype, the profiler's
    markers. This calls the same kernel (``torch._fused_adam_``) on the optimiser's own state,
    once per distinct set of hyper-parameters, with the same arithmetic: the result is
    ``optimizer.step()``'s bit for bit (``tests/test_sac_grad.py``). It steps nothing and
    returns ``False`` where that does not hold or cannot be checked: another optimiser, AMSGrad,
    ``maximize``, a tensor learning rate, a parameter without state yet (the first step, which
    ``optimizer.step()`` must initialise), or a torch without the kernel.

    Returns:
        Whether the step was taken.
    """
    if not (isinstance(optimizer, torch.optim.Adam) and hasattr(torch, "_fused_adam_")):
        return False
    calls: dict[tuple[float, float, float, float, float], list[list[torch.Tensor]]] = {}
    for group in optimizer.param_groups:
        if (
            not group.get("fused")
            or group["amsgrad"]
            or group["maximize"]
            or group.get("decoupled_weight_decay")
        ):
            return False
        if isinstance(group["lr"], torch.Tensor) or group.get("capturable") or group.get("differentiable"):
            return False
        params = [p for p in group["params"] if p.grad is not None]
        states = [optimizer.state.get(p) for p in params]
        if not all(states):
            return False
        if not params:
            continue
        beta1, beta2 = group["betas"]
        key = (
            float(group["lr"]),
            float(beta1),
            float(beta2),
            float(group["weight_decay"]),
            float(group["eps"]),
        )
        lists = calls.setdefault(key, [[], [], [], [], []])
        for p, st in zip(params, states, strict=True):
            assert st is not None
            for dst, t in zip(lists, (p, p.grad, st["exp_avg"], st["exp_avg_sq"], st["step"]), strict=True):
                dst.append(t)
    for (lr, beta1, beta2, weight_decay, eps), (params, grads, exp_avgs, exp_avg_sqs, steps) in calls.items():
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(
            params, grads, exp_avgs, exp_avg_sqs, [], steps,
            lr=lr, beta1=beta1, beta2=beta2, weight_decay=weight_decay, eps=eps, amsgrad=False, maximize=False,
        )  # fmt: skip
    return True


_WORKERS: dict[tuple[int, int], tuple[ThreadPoolExecutor, ThreadPoolExecutor]] = {}


def _set_worker_threads(n: int) -> None:
    """A worker's initializer: its own intra-op thread count (OpenMP and MKL counts are per thread)."""
    torch.set_num_threads(n)
    torch.ones(1 << 16).add_(1.0)  # consume the thread's lazy init, which reads the global count


def _worker_pair(threads_each: int) -> tuple[ThreadPoolExecutor, ThreadPoolExecutor]:
    """The lead and helper threads of :meth:`SAC.update_many`, each at ``threads_each`` threads.

    Two single-thread executors, not one of two threads: the lead submits to the helper, so two
    agents updating at once queue on the lead and can never hold both. Created once per process
    (a forked child makes its own) and per thread count.
    """
    key = (os.getpid(), threads_each)
    if key not in _WORKERS:
        caller = torch.get_num_threads()
        _WORKERS[key] = tuple(  # type: ignore[assignment]
            ThreadPoolExecutor(1, f"sac-{name}", initializer=_set_worker_threads, initargs=(threads_each,))
            for name in ("lead", "helper")
        )
        for pool in _WORKERS[key]:
            pool.submit(int).result()  # start the thread (and its initializer) now
        # torch.set_num_threads also stores a process-wide count that threads read on first
        # use; give it back the caller's (the caller's own count was never changed).
        torch.set_num_threads(caller)
    return _WORKERS[key]


_NextAction = Future[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
"""The TD target's ``(next_obs, a', log pi(a'))``, handed from the actor's half to the critics'."""


class _Prepared(NamedTuple):
    """One update's inputs: the batch, its normalised ``[next_obs; obs]`` and the policy noise for both.

    The next observations come first, as in :meth:`SAC.update`'s order of draws (``a'`` for the
    TD target, then ``a``), so the hand-written update runs the actor once on both (``2B`` rows).
    """

    batch: TransitionBatch
    x: torch.Tensor
    noise: torch.Tensor

    @property
    def rows(self) -> int:
        """The batch size ``B``."""
        return int(self.batch.obs.shape[0])

    @property
    def obs(self) -> torch.Tensor:
        """Normalised observations ``(B, obs_dim)``."""
        return self.x[self.rows :]

    @property
    def noise_next(self) -> torch.Tensor:
        """The draws of the TD target's ``a'``."""
        return self.noise[: self.rows]

    @property
    def noise_pi(self) -> torch.Tensor:
        """The draws of the policy's ``a``."""
        return self.noise[self.rows :]


@contextlib.contextmanager
def _handing(box: Future[Any]) -> Iterator[None]:
    """Run the block that fills ``box``; if it raises, the exception goes into ``box`` too (the other half waits on it)."""
    try:
        yield
    except BaseException as e:
        if not box.done():
            box.set_exception(e)
        raise


class SAC:
    """Soft Actor-Critic agent: networks, optimisers, entropy temperature and acting.

    Args:
        config: Hyper-parameters and device; defaults fit the DLO env.
    """

    def __init__(self, config: SACConfig | None = None) -> None:
        cfg = self.config = config or SACConfig()
        self.device = resolve_device(cfg.device)
        self.generator = torch.Generator(self.device)
        self.generator.manual_seed(cfg.seed)
        init_gen = torch.Generator().manual_seed(cfg.seed)  # CPU: same weights on any device
        self.actor = Actor(cfg.obs_dim, cfg.act_dim, cfg.hidden, init_gen).to(self.device)
        self.critic = EnsembleMLP(2, cfg.obs_dim + cfg.act_dim, cfg.hidden, 1, init_gen).to(self.device)
        self.critic_target = EnsembleMLP(2, cfg.obs_dim + cfg.act_dim, cfg.hidden, 1).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.normalizer = ObsNormalizer(cfg.obs_dim, cfg.obs_clip, cfg.obs_min_std).to(self.device)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), device=self.device, requires_grad=True)
        # One optimiser, one group per loss (see update()); fused: one kernel, no Python loop.
        groups = [
            {"params": list(self.critic.parameters()), "lr": cfg.critic_lr},
            {"params": list(self.actor.parameters()), "lr": cfg.actor_lr},
            {"params": [self.log_alpha], "lr": cfg.alpha_lr},
        ]
        self.optimizer = torch.optim.Adam(groups, fused=self.device.type in ("cpu", "cuda"))
        high = torch.tensor(cfg.action_high, dtype=torch.float32, device=self.device)
        low = torch.tensor(cfg.low, dtype=torch.float32, device=self.device)
        self.action_scale, self.action_bias = (high - low) / 2, (high + low) / 2
        self.target_entropy = cfg.entropy_target
        self.n_updates = 0
        self._online: list[torch.Tensor] = list(self.critic.parameters())
        self._target: list[torch.Tensor] = list(self.critic_target.parameters())

    # -- pieces of the update, public so that tests can check them -------------------------------
    @property
    def alpha(self) -> float:
        """Current entropy temperature."""
        return float(self.log_alpha.detach().exp())

    def _autocast(self) -> torch.autocast:
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.config.bf16)

    def _norm_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return obs if self.config.obs_norm == "none" else self.normalizer(obs)

    def _norm_act(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self.action_bias) / self.action_scale

    @torch.no_grad()
    def td_target(self, batch: TransitionBatch, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Soft Bellman target ``r + gamma (1 - terminated) (min Q'(s', a') - alpha log pi(a'|s'))``.

        Args:
            batch: Transitions (actions in env units).
            noise: The policy's standard normal draws for ``a'``; from the agent's generator
                when not given.
        """
        return self._target_from(batch, *self._next_action(batch, noise))

    @torch.no_grad()
    def _next_action(
        self, batch: TransitionBatch, noise: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The TD target's first part: normalised ``s'``, the policy's ``a'`` there and its log-probability."""
        with self._autocast():
            next_obs = self._norm_obs(batch.next_obs)
            next_a, next_logp = self.actor.sample(next_obs, self.generator, noise)
        return next_obs, next_a, next_logp

    @torch.no_grad()
    def _target_from(
        self, batch: TransitionBatch, next_obs: torch.Tensor, next_a: torch.Tensor, next_logp: torch.Tensor
    ) -> torch.Tensor:
        """The TD target's second part, from :meth:`_next_action`'s outputs."""
        with self._autocast():
            q_next = self.critic_target(torch.cat([next_obs, next_a.to(next_obs.dtype)], 1)).float()
        v_next = q_next.min(0).values.squeeze(-1) - self.log_alpha.exp() * next_logp
        # (1 - terminated), never (1 - done): a time-limit truncation is not terminal and bootstraps.
        target = batch.reward + self.config.gamma * (1.0 - batch.terminated) * v_next
        if self.config.q_bounds is not None:
            low, high = self.config.q_bounds
            gamma = self.config.gamma
            # The entropy bonus is part of the soft value: allow its most (alpha H_max per
            # future step), so that the clamp bounds the divergence and not the bonus.
            bonus = self.log_alpha.detach().exp() * (
                self.config.act_dim * math.log(2.0) * gamma / (1 - gamma)
            )
            target = torch.minimum(target.clamp(min=low), high + bonus)
        return target

    @property
    def _by_hand(self) -> bool:
        """Whether updates use the hand-written gradients (:mod:`dlotk.rl.sac_grad`): float32 always.

        Under bf16 autocast they use autograd, whose casts define what that precision means here.
        """
        return not self.config.bf16

    def update(self, batch: TransitionBatch) -> dict[str, float]:
        """One gradient step of critics, actor and alpha, then a Polyak step of the targets.

        The three losses depend on disjoint parameters (critics, actor, ``log_alpha``), so
        one backward pass and one Adam step with three parameter groups perform the three
        updates at once. The actor is therefore scored by the critics of before this step's
        critic update (as in softlearning, the authors' code); CleanRL and SB3 step the
        critics first. The difference is one step of lag; it has not been ablated here.

        In float32 the gradients are the hand-written ones of :mod:`dlotk.rl.sac_grad` (the
        same result as autograd's up to float rounding, with fewer operations); under bf16
        autocast, autograd's.

        Args:
            batch: Transitions with actions in env units (as stored in the buffers).

        Returns:
            ``q_loss``, ``policy_loss``, ``alpha``, ``alpha_loss``, ``entropy`` (of the
            ``[-1, 1]`` action, nats) and ``q_mean``.
        """
        if not self._by_hand:
            return self._update_autograd(batch)
        prep = self._prepare(lambda: batch)
        alpha = self.log_alpha.detach().exp()
        shared: Future[torch.Tensor] = Future()
        with torch.no_grad():
            shared.set_result(self.critic.first_product(prep.obs))
        nxt: _NextAction = Future()
        # The actor's half first: it makes the critics' half's a' (and needs only the shared product).
        policy_loss, alpha_loss, entropy = self._actor_half_by_hand(prep, alpha, shared, nxt)
        q_loss, q_mean, _ = self._critic_half_by_hand(prep, shared, nxt, None)
        self._step()
        stats = torch.stack([q_loss, policy_loss, alpha, alpha_loss, entropy, q_mean])
        return dict(zip(_METRICS, stats.tolist(), strict=True))

    def _update_autograd(self, batch: TransitionBatch) -> dict[str, float]:
        """:meth:`update` with autograd's gradients (the bf16 form, and the reference the hand-written one is tested against)."""
        self._observe(batch)
        target = self.td_target(batch)
        obs = self._norm_obs(batch.obs)
        alpha = self.log_alpha.exp().detach()
        with self._autocast():
            a, logp = self.actor.sample(obs, self.generator)
            # Q of the buffer's actions, and Q of the policy's with detached critic weights (the
            # policy gradient flows through Q into the actor only), sharing the observations' part.
            q, q_pi = self.critic.forward_pair(obs, self._norm_act(batch.action), a)
            q, q_pi = q.float().squeeze(-1), q_pi.float()
        q_loss = (q - target).square().mean(1).sum()  # each twin's MSE, summed
        policy_loss = (alpha * logp - q_pi.min(0).values.squeeze(-1)).mean()
        # logp detached: the temperature loss must not push the policy.
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()

        self.optimizer.zero_grad(set_to_none=True)
        (q_loss + policy_loss + (alpha_loss if self.config.autotune_alpha else 0.0)).backward()
        self._step()
        stats = torch.stack([q_loss, policy_loss, alpha, alpha_loss, -logp.mean(), q.mean()]).detach()
        return dict(zip(_METRICS, stats.tolist(), strict=True))

    def update_many(
        self, sample: Callable[[], TransitionBatch], n: int, concurrent: bool | None = None
    ) -> dict[str, float]:
        """``n`` updates on batches drawn from ``sample()``; the means of :meth:`update`'s metrics.

        This is what a trainer's block of ``G`` updates per env step calls. On a CPU with two or
        more torch threads each update runs as two concurrent halves on two worker threads,
        each at half the threads: the critics' (TD target, Q of the buffer's actions, loss,
        backward) beside the actor's and the temperature's (policy actions, Q through detached
        critic weights, both losses, backward). Their parameters are disjoint, and so are their
        gradients; one Adam step follows, and the policy noise is drawn first in
        :meth:`update`'s order, so the result is :meth:`update`'s up to float rounding (in
        float32 both use the hand-written gradients). At batch 256 a good part of an update is
        PyTorch's per-operation overhead, which one thread pays for the whole update where two
        pay for half each, and the critics' half also prepares the next update's batch and
        noise while the actor's finishes (``benchmarks/bench_sac.py``). The workers keep their
        own thread counts, so the caller's is never switched (switching it
        clears oneDNN's primitive cache: it cost more than the overlap gains).

        Args:
            sample: Draws one batch (actions in env units); called ``n`` times, in order, on
                one worker thread.
            n: Number of updates.
            concurrent: Force the halves on or off; by default on for a CPU agent when torch
                has two or more threads.

        Returns:
            The mean of each metric over the ``n`` updates (empty when ``n`` is 0).
        """
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        threads = torch.get_num_threads()
        if concurrent is None:
            concurrent = self.device.type == "cpu" and threads >= 2
        if n == 0:
            return {}
        if not concurrent:
            rows = [list(self.update(sample()).values()) for _ in range(n)]
            return dict(zip(_METRICS, np.mean(rows, axis=0).tolist(), strict=True))
        lead, helper = _worker_pair(max(1, threads // 2))
        return lead.submit(self._update_block, sample, n, helper).result()

    def _update_block(
        self, sample: Callable[[], TransitionBatch], n: int, helper: ThreadPoolExecutor
    ) -> dict[str, float]:
        """:meth:`update_many`'s loop, on the lead worker; the actor's half goes to ``helper``.

        The halves hand each other one tensor each, through a future: the critics' half computes
        the observations' first-layer product first (the actor's half needs it for ``Q(s, pi)``),
        the actor's half the TD target's ``a'`` first (the critics' half needs it last). Each
        sets its future, or its exception, before anything else, so neither can wait for ever.
        The critics' half then draws the next update's inputs (:meth:`_prepare_next`).
        """
        rows = []
        prepared: _Prepared | Exception | None = self._prepare(sample)
        critic_half, actor_half = (
            (self._critic_half_by_hand, self._actor_half_by_hand)
            if self._by_hand
            else (self._critic_half, self._actor_half)
        )
        for k in range(n):
            if isinstance(prepared, Exception):  # sample() or its checks failed
                raise prepared
            assert prepared is not None  # the critics' half prepares every update but the first
            alpha = self.log_alpha.exp().detach()
            if not self._by_hand:  # autograd accumulates; the hand-written halves assign
                self.optimizer.zero_grad(set_to_none=True)
            shared: Future[torch.Tensor] = Future()
            nxt: _NextAction = Future()
            actor_future = helper.submit(actor_half, prepared, alpha, shared, nxt)
            try:
                q_loss, q_mean, prepared = critic_half(prepared, shared, nxt, sample if k + 1 < n else None)
            finally:
                policy_loss, alpha_loss, entropy = actor_future.result()
            self._step()
            rows.append(torch.stack([q_loss, policy_loss, alpha, alpha_loss, entropy, q_mean]))
        return dict(zip(_METRICS, torch.stack(rows).mean(0).tolist(), strict=True))

    def _prepare(self, sample: Callable[[], TransitionBatch]) -> _Prepared:
        """An update's inputs: the batch (its statistics observed), its normalised observations, the noise."""
        batch = sample()
        self._observe(batch)
        b, d = batch.obs.shape[0], self.config.act_dim
        # update()'s order of draws: a' for the TD target first, then a.
        noise_next = torch.randn((b, d), generator=self.generator, device=self.device)
        noise = torch.randn((b, d), generator=self.generator, device=self.device)
        with torch.no_grad():
            x = self._norm_obs(torch.cat([batch.next_obs, batch.obs]))
        return _Prepared(batch, x, torch.cat([noise_next, noise]))

    def _prepare_next(self, sample: Callable[[], TransitionBatch] | None) -> _Prepared | Exception | None:
        """:meth:`_prepare` for the next update of a block, or the exception it raised (``None``: no next)."""
        if sample is None:
            return None
        try:
            return self._prepare(sample)
        except Exception as e:  # raised after this update's step, as update() would order it
            return e

    @torch.no_grad()
    def _critic_half_by_hand(
        self,
        prep: _Prepared,
        shared: Future[torch.Tensor],
        nxt: _NextAction,
        sample: Callable[[], TransitionBatch] | None,
    ) -> tuple[torch.Tensor, torch.Tensor, _Prepared | Exception | None]:
        """:meth:`_critic_half` with the hand-written gradients (assigned to the critics' ``.grad``)."""
        weights, biases = list(self.critic.weights), list(self.critic.biases)
        if not shared.done():  # SAC.update computes it before either half
            with _handing(shared):
                shared.set_result(self.critic.first_product(prep.obs))
        action = self._norm_act(prep.batch.action)
        q, hidden = sac_grad.critic_forward(weights, biases, shared.result(), action)
        target = self._target_from(prep.batch, *nxt.result())
        diff = q - target
        q_loss = diff.square().mean(1).sum()  # each twin's MSE, summed
        q_mean = q.mean()
        inputs = torch.cat([prep.obs, action], 1)
        sac_grad.critic_backward(weights, biases, inputs, hidden, diff.mul_(2.0 / prep.rows))
        return q_loss, q_mean, self._prepare_next(sample)

    @torch.no_grad()
    def _actor_half_by_hand(
        self,
        prep: _Prepared,
        alpha: torch.Tensor,
        shared: Future[torch.Tensor],
        nxt: _NextAction,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`_actor_half` with the hand-written gradients.

        The actor runs once on ``[next_obs; obs]``: its first ``B`` rows are the TD target's
        ``a'``, handed over at once, the rest the policy's ``a``, scored by the critics' current
        weights (the gradient reaches ``a`` only, as autograd's through detached weights).
        """
        b = prep.rows
        weights, biases = list(self.actor.net.weights), list(self.actor.net.biases)
        with _handing(nxt):
            both = sac_grad.actor_forward(weights, biases, prep.x, prep.noise, LOG_STD_MIN, LOG_STD_MAX)
            nxt.set_result((prep.x[:b], both.action[:b], both.log_prob[:b]))
        pi = both.rows(b, 2 * b)
        critic_w = list(self.critic.weights)
        q_pi, hidden = sac_grad.critic_forward(critic_w, list(self.critic.biases), shared.result(), pi.action)
        q_min, d_q = sac_grad.min_member_grad(q_pi, -1.0 / b)
        policy_loss = (alpha * pi.log_prob - q_min).mean()
        d_action = sac_grad.critic_action_grad(critic_w, hidden, d_q, self.config.act_dim)
        sac_grad.actor_backward(weights, biases, pi, d_action, alpha / b, LOG_STD_MIN, LOG_STD_MAX)
        log_prob_mean = pi.log_prob.mean()
        alpha_loss = -(self.log_alpha.detach() * (log_prob_mean + self.target_entropy))
        if self.config.autotune_alpha:
            self.log_alpha.grad = -(log_prob_mean + self.target_entropy)
        return policy_loss, alpha_loss, -log_prob_mean

    def _critic_half(
        self,
        prep: _Prepared,
        shared: Future[torch.Tensor],
        nxt: _NextAction,
        sample: Callable[[], TransitionBatch] | None,
    ) -> tuple[torch.Tensor, torch.Tensor, _Prepared | Exception | None]:
        """The critics' loss and its backward; then, with ``sample``, the next update's inputs.

        Preparing them here, once this half has the TD target's ``a'``, is safe: the actor's
        half has then used the normaliser for the last time in this update, neither half
        draws noise (it was drawn by :meth:`_prepare`), and the order of ``sample`` calls and
        draws is kept. It goes on this half because this half waits at its end otherwise.

        Returns:
            The loss and the mean Q, detached, and the next inputs (or the exception that
            preparing them raised).
        """
        batch, obs = prep.batch, prep.obs
        # autocast is per thread: each half enters its own.
        with _handing(shared), self._autocast():
            shared.set_result(self.critic.first_product(obs))
        with self._autocast():
            q = self.critic.from_product(shared.result(), self._norm_act(batch.action)).float().squeeze(-1)
        target = self._target_from(batch, *nxt.result())
        q_loss = (q - target).square().mean(1).sum()
        q_loss.backward()
        return q_loss.detach(), q.detach().mean(), self._prepare_next(sample)

    def _actor_half(
        self,
        prep: _Prepared,
        alpha: torch.Tensor,
        shared: Future[torch.Tensor],
        nxt: _NextAction,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The TD target's ``a'``, the policy's and the temperature's losses and their backward.

        Returns:
            ``policy_loss``, ``alpha_loss`` and the entropy, detached.
        """
        batch, obs = prep.batch, prep.obs
        with _handing(nxt):
            nxt.set_result(self._next_action(batch, prep.noise_next))
        with self._autocast():
            a, logp = self.actor.sample(obs, self.generator, prep.noise_pi)
            q_pi = self.critic.from_product(shared.result(), a, detach=True).float()
        policy_loss = (alpha * logp - q_pi.min(0).values.squeeze(-1)).mean()
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        (policy_loss + (alpha_loss if self.config.autotune_alpha else 0.0)).backward()
        return policy_loss.detach(), alpha_loss.detach(), -logp.detach().mean()

    def _observe(self, batch: TransitionBatch) -> None:
        """The observation statistics' part of an update (and the check that they exist)."""
        if self.config.obs_norm == "running":
            self.normalizer.update(batch.obs)
        elif self.config.obs_norm == "fixed" and not self.normalizer.frozen:
            raise DlotkError("obs_norm='fixed' needs SAC.set_obs_stats(mean, std) before the first update")

    def _step(self) -> None:
        """Clip the critics' gradients, one Adam step of all three groups, a Polyak step of the targets."""
        if self.config.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(self._online, self.config.max_grad_norm, foreach=True)
        if not fused_adam_step(self.optimizer):
            self.optimizer.step()
        with torch.no_grad():  # target <- target + tau (online - target)
            torch._foreach_lerp_(self._target, self._online, self.config.tau)
        self.n_updates += 1

    # -- acting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(
        self, obs: np.ndarray, deterministic: bool = False, noise: np.ndarray | torch.Tensor | None = None
    ) -> np.ndarray:
        """Actions in env units for observations ``(obs_dim,)`` or ``(B, obs_dim)``.

        Args:
            obs: Flat observation(s), numpy.
            deterministic: The squashed mean (evaluation) instead of a sample (exploration).
            noise: ``(B, act_dim)`` standard normal draws for the sample instead of the agent's
                generator (which then advances not at all); ignored when ``deterministic``.

        Returns:
            ``(act_dim,)`` or ``(B, act_dim)`` float64, within the action bounds.
        """
        x = np.asarray(obs, dtype=np.float32)
        single = x.ndim == 1
        t = torch.from_numpy(x.reshape(-1, self.config.obs_dim)).to(self.device)
        with self._autocast():
            t = self._norm_obs(t)
            if deterministic:
                a = torch.tanh(self.actor(t)[0])
            else:
                eps = None if noise is None else torch.as_tensor(noise)
                a = self.actor.sample(t, self.generator, eps)[0]
        out = (a.float() * self.action_scale + self.action_bias).cpu().numpy().astype(np.float64)
        return out[0] if single else out

    def set_obs_stats(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Fix the observation statistics (``obs_norm="fixed"``), e.g. from the real buffer."""
        self.normalizer.set(mean, std)

    # -- checkpoints -------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume exactly: config, weights, optimisers, statistics, RNG."""
        return {
            "version": CHECKPOINT_VERSION,
            "config": self.config.to_dict(),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "normalizer": self.normalizer.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "generator_device": self.device.type,
            "n_updates": self.n_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` taken from an agent of the same configuration."""
        if state.get("version") != CHECKPOINT_VERSION:
            raise DlotkError(f"SAC checkpoint version {state.get('version')} is not {CHECKPOINT_VERSION}")
        if SACConfig.from_dict(state["config"]) != self.config:
            raise DlotkError("SAC checkpoint was saved with another config; build the agent with SAC.load()")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.normalizer.load_state_dict(state["normalizer"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.optimizer.load_state_dict(state["optimizer"])
        if state.get("generator_device") == self.device.type:
            self.generator.set_state(state["generator"].cpu())
        else:  # CPU and CUDA generator states differ in kind; continue with a fresh stream
            self.generator.manual_seed(self.config.seed + int(state["n_updates"]))
        self.n_updates = int(state["n_updates"])

    def save(self, path: str | Path) -> None:
        """Write a checkpoint (config included) with ``torch.save``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(self.state_dict(), tmp)
        tmp.replace(path)  # never leave a half-written checkpoint under the real name

    @classmethod
    def load(cls, path: str | Path, device: str | None = None) -> SAC:
        """An agent restored from :meth:`save`, optionally on another device.

        Args:
            path: Checkpoint file.
            device: Override of the saved config's device (e.g. train on CUDA, act on CPU).
        """
        try:
            state = torch.load(Path(path), map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise DlotkError(f"SAC checkpoint {path} does not exist") from None
        except Exception as e:
            raise DlotkError(f"SAC checkpoint {path} could not be read: {e}") from None
        d = dict(state["config"])
        if device is not None:
            d["device"] = device
            state["config"] = d
        agent = cls(SACConfig.from_dict(d))
        agent.load_state_dict(state)
        return agent


class SACPolicyController:
    """The SAC policy behind dlotk's controller interface ``reset(goal)`` / ``act(observation)``.

    Args:
        agent: A trained agent.
        deterministic: Act with the policy mean (evaluation); ``False`` samples.
    """

    name = "rl"

    def __init__(self, agent: SAC, deterministic: bool = True) -> None:
        self.agent = agent
        self.deterministic = deterministic
        self.goal: np.ndarray | None = None

    def reset(self, goal: np.ndarray | None = None) -> None:
        """Start an episode towards ``goal`` ``(13, 2)``; ``None``: the observation's own goal."""
        self.goal = None if goal is None else np.asarray(goal, dtype=np.float64).reshape(N_KEYPOINTS, 2)

    def act(self, observation: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Increment ``dr`` ``(2, 3)`` for the flat env observation ``(58,)``.

        The goal given to :meth:`reset`, if any, replaces the observation's goal part, so a
        two-stage controller can aim the policy at a goal of its own.
        """
        obs = np.array(observation, dtype=np.float64).reshape(-1)
        if obs.shape != (self.agent.config.obs_dim,):
            raise DlotkError(
                f"observation has shape {np.shape(observation)}, expected ({self.agent.config.obs_dim},)"
            )
        if self.goal is not None:
            obs[-2 * N_KEYPOINTS :] = self.goal.reshape(-1)
        dr = self.agent.act(obs, deterministic=self.deterministic)
        return dr.reshape(2, 3), {"stage": "rl"}


POLICY_FORMAT = "dlotk-policy"
POLICY_VERSION = 1


def save_policy(agent: SAC, path: str | Path, meta: dict[str, Any] | None = None) -> Path:
    """Write the acting part of an agent (config, actor, observation normaliser) as a small file.

    A training checkpoint also holds the critics, their targets and the optimiser state (10 times
    the size); a shipped or shared policy needs none of them. ``meta`` (the training command,
    seed, steps, wall-clock, ...) is stored beside the weights and returned by :func:`load_policy`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = policy_state(agent, meta)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


def policy_state(agent: SAC, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """The acting part of an agent as a plain dict of CPU tensors (what :func:`save_policy` writes)."""
    return {
        "format": POLICY_FORMAT,
        "version": POLICY_VERSION,
        "config": agent.config.to_dict(),
        "actor": {k: v.detach().cpu() for k, v in agent.actor.state_dict().items()},
        "normalizer": {k: v.detach().cpu() for k, v in agent.normalizer.state_dict().items()},
        "meta": json.dumps(meta or {}, sort_keys=True, default=str),
    }


def policy_from_state(blob: dict[str, Any], device: str = "cpu") -> SAC:
    """An agent that acts like the one :func:`policy_state` was taken from (fresh critics)."""
    d = dict(blob["config"]) | {"device": device}
    agent = SAC(SACConfig.from_dict(d))
    agent.actor.load_state_dict(blob["actor"])
    agent.normalizer.load_state_dict(blob["normalizer"])
    return agent


def load_policy(path: str | Path, device: str = "cpu") -> tuple[SAC, dict[str, Any]]:
    """Read :func:`save_policy`'s file (or a full training checkpoint ``agent.pt``).

    Returns:
        ``(agent, meta)``: an agent whose actor acts like the saved one (its critics are fresh
        and unused) and the stored metadata.

    Raises:
        DlotkError: Missing, unreadable or not a dlotk policy.
    """
    p = Path(path)
    if not p.is_file():
        raise DlotkError(
            f"policy {p} does not exist; give a file from `dlotk train` (checkpoints/agent.pt) or datasets/policies/"
        )
    not_policy = (
        f"{p} is not a dlotk policy; pass a .pt file of `dlotk train export`, a run's "
        "checkpoints/agent.pt, or one of datasets/policies/"
    )
    try:
        blob = torch.load(p, map_location="cpu", weights_only=True)
    except Exception:
        # torch's own reason is a paragraph about weights_only that says nothing to a user
        # who passed, say, a .npy file.
        raise DlotkError(not_policy) from None
    if not isinstance(blob, dict):
        raise DlotkError(not_policy)
    if blob.get("format") != POLICY_FORMAT:
        if "actor" in blob and "critic" in blob:  # a training checkpoint
            return SAC.load(p, device=device), {"source": str(p)}
        raise DlotkError(not_policy)
    if int(blob.get("version", 0)) > POLICY_VERSION:
        raise DlotkError(f"policy {p} has format version {blob['version']}; upgrade dlotk to read it")
    return policy_from_state(blob, device), json.loads(blob.get("meta") or "{}")
