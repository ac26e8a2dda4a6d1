"""Training of the ensemble: bootstrap per member, 20 % holdout, per-member early stopping, elites.

One round (``fit``) does, in this order:

1. split the transitions at random into training (80 %) and holdout (20 %) rows;
2. refit the normalisation on the training rows (float64 statistics);
3. draw one bootstrap sample (with replacement, the size of the training split) per member;
4. run epochs: every member sees its own bootstrap sample, shuffled, in batches of
   ``batch_size``, all members in one batched forward/backward pass;
5. after each epoch score every member on the holdout (NLL and MSE); a member whose holdout
   score improved has its weights copied aside; a member that has not improved for
   ``patience`` epochs is done (it keeps training while others are not, harmlessly, since
   its best weights are restored at the end); the round stops when all members are done, at
   ``max_epochs``, or before a batch that would take the round past ``time_limit_s``
   (the last batch's time and the holdout scoring still to come are counted ahead);
6. restore each member's own best weights and make the ``n_elites`` members with the best
   holdout score the elites.

**Holdout metric (elites and early stopping): the Gaussian NLL by default.** It is the
paper's validation loss (the MLE loss of Section IV-B on unseen data), and it is a proper
scoring rule: it rewards an accurate mean *and* a calibrated variance. Both matter here: MBPO
rollouts sample from the chosen elite's Gaussian, so an elite with a miscalibrated variance
would inject the wrong noise, which an MSE ranking cannot see. ``holdout_metric="mse"`` (what
mbrl-lib uses) ranks by the mean alone, which is what the curriculum's elite-mean imagined
evaluation consumes. Both metrics are reported for every member either way.

Reproducibility: the split, the bootstraps and the shuffles come from one
``numpy.random.Generator(seed)``; weights come from ``EnsembleConfig.seed``. Same data, seed,
thread count and device give the same weights (a time-limited round stops at a wall-clock
dependent batch, so it is reproducible only up to where it stopped).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from dlotk.errors import DlotkError
from dlotk.models.config import FitConfig
from dlotk.models.ensemble import Ensemble

# The clock of the time cap; a module attribute so a test can drive the cap with a fake clock.
_clock = time.perf_counter


class TransitionLike(Protocol):
    """Anything with ``X``, ``dr`` and ``X_next`` arrays, e.g. :class:`dlotk.logs.cache.Transitions`."""

    X: Any
    dr: Any
    X_next: Any


@dataclass
class FitReport:
    """What a training round did.

    Attributes:
        holdout_nll: Each member's holdout NLL per output at its restored (best) weights.
        holdout_mse: Each member's holdout MSE (normalised units) at its restored weights.
        elites: Elite member indices, best first.
        best_epoch: Per member, the epoch (1-based) whose weights were kept; 0 means the
            weights before training (no epoch improved on them).
        epochs: Epochs run (the last one possibly cut short by the time cap).
        stopped_by: ``"patience"``, ``"max_epochs"`` or ``"time_limit"``.
        wall_time_s: Seconds the round took, setup included.
        setup_time_s: Seconds before the time cap's clock started: normalisation, the initial
            holdout score and the first batch (where a process compiles its kernels).
        n_train: Training rows (before bootstrapping).
        n_holdout: Holdout rows.
        history: Per epoch, every member's holdout score (the configured metric).
        train_nll: Per epoch, every member's mean training NLL.
    """

    holdout_nll: list[float]
    holdout_mse: list[float]
    elites: list[int]
    best_epoch: list[int]
    epochs: int
    stopped_by: str
    wall_time_s: float
    n_train: int
    n_holdout: int
    history: list[list[float]] = field(default_factory=list)
    train_nll: list[list[float]] = field(default_factory=list)
    setup_time_s: float = 0.0


def _arrays(data: TransitionLike | tuple[Any, Any, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if isinstance(data, tuple):
        if len(data) != 3:
            raise DlotkError("training data as a tuple must be (X, dr, X_next)")
        X, dr, X_next = data
    else:
        X, dr, X_next = data.X, data.dr, data.X_next
    X, dr, X_next = (
        np.asarray(a.detach().cpu().numpy() if isinstance(a, Tensor) else a, dtype=np.float64)
        for a in (X, dr, X_next)
    )
    n = len(X)
    if X.shape != (n, 13, 2) or X_next.shape != (n, 13, 2) or dr.reshape(n, -1).shape != (n, 6):
        raise DlotkError(
            f"training data shapes X {X.shape}, dr {dr.shape}, X_next {X_next.shape}; "
            "expected (N, 13, 2), (N, 2, 3) and (N, 13, 2)"
        )
    if not (np.isfinite(X).all() and np.isfinite(dr).all() and np.isfinite(X_next).all()):
        raise DlotkError("training data contains NaN or infinite values")
    return X, dr.reshape(n, 6), X_next


def split_holdout(n: int, fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random row indices ``(train, holdout)``; the holdout has ``round(fraction n)`` rows, at least one."""
    perm = rng.permutation(n)
    n_hold = max(1, round(fraction * n))
    return np.sort(perm[n_hold:]), np.sort(perm[:n_hold])


def _member_params(model: Ensemble) -> list[tuple[torch.nn.Parameter, int]]:
    """Every parameter with the number of its leading rows per member (2 for (member, direction) pairs)."""
    E = model.n_members
    return [(p, p.shape[0] // E) for p in model.parameters()]


def _copy_members(model: Ensemble, store: list[Tensor], members: Tensor, to_store: bool) -> None:
    """Copy the selected members' slices between the model and ``store`` (one tensor per parameter)."""
    with torch.no_grad():
        for (p, rows), s in zip(_member_params(model), store, strict=True):
            idx = (members[:, None] * rows + torch.arange(rows, device=members.device)).reshape(-1)
            if to_store:
                s[idx] = p[idx]
            else:
                p[idx] = s[idx]


def fit(
    model: Ensemble,
    data: TransitionLike | tuple[Any, Any, Any],
    config: FitConfig | None = None,
    epoch_callback: Any = None,
) -> FitReport:
    """Train every member on its own bootstrap sample; restore each one's best weights; pick elites.

    Args:
        model: The ensemble; trained in place (a later round continues from its weights).
        data: :class:`~dlotk.logs.cache.Transitions` (or anything with ``X``, ``dr``,
            ``X_next``), or a tuple ``(X (N, 13, 2), dr (N, 2, 3), X_next (N, 13, 2))``.
        config: The round's settings.
        epoch_callback: Called as ``epoch_callback(epoch, model)`` after each epoch's training
            and before its holdout evaluation (for logging; tests use it to perturb weights).

    Returns:
        A :class:`FitReport`.

    Raises:
        DlotkError: Data of the wrong shape, non-finite, or too little of it to split.
    """
    config = config or FitConfig()
    t0 = t_limit = _clock()
    X, dr, X_next = _arrays(data)
    n = len(X)
    if n < 2:
        raise DlotkError(f"training needs at least 2 transitions, got {n}")
    rng = np.random.default_rng(config.seed)
    train_idx, hold_idx = split_holdout(n, config.holdout_fraction, rng)
    dX = X_next - X
    model.fit_normalizer(X[train_idx], dr[train_idx], dX[train_idx])

    dev, E, B = model.device, model.n_members, config.batch_size
    Xt, drt, dXt = (torch.as_tensor(a, dtype=torch.float32, device=dev) for a in (X, dr, dX))
    tr = torch.as_tensor(train_idx, device=dev)
    hold = torch.as_tensor(hold_idx, device=dev)
    # One bootstrap sample per member, drawn from the training rows.
    boot = tr[torch.as_tensor(rng.integers(0, len(train_idx), size=(E, len(train_idx))), device=dev)]

    score_s: list[float] = []  # durations of the holdout scorings after the first (compiled) one

    def score() -> dict[str, Tensor]:
        ts = _clock()
        model.eval()
        s = model.eval_score(Xt[hold], drt[hold], dXt[hold], batch_size=config.eval_batch_size)
        model.train()
        score_s.append(_clock() - ts)
        return s

    decay = [p for name, p in model.named_parameters() if "logvar" not in name]
    bounds = [p for name, p in model.named_parameters() if "logvar" in name]
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": config.weight_decay}, {"params": bounds, "weight_decay": 0.0}],
        lr=config.lr,
    )
    store = [p.detach().clone() for p in model.parameters()]
    s0 = score()
    best = s0[config.holdout_metric].clone()
    best_nll, best_mse = s0["nll"].clone(), s0["mse"].clone()
    best_epoch = torch.zeros(E, dtype=torch.long)
    since = torch.zeros(E, dtype=torch.long)
    history: list[list[float]] = []
    train_hist: list[list[float]] = []
    stopped_by, epoch = "max_epochs", 0
    n_batches = math.ceil(len(train_idx) / B)
    batch_s = 0.0  # the last batch's duration (0 until one has run after the first)
    limit = config.time_limit_s
    model.train()
    for epoch in range(1, config.max_epochs + 1):
        order = torch.as_tensor(np.argsort(rng.random((E, len(train_idx))), axis=1), device=dev)
        rows = torch.gather(boot, 1, order)
        nll_sum = torch.zeros(E, dtype=torch.float64)
        timed_out, done = False, 0
        for b in range(n_batches):
            if limit is not None and not (epoch == 1 and b == 0):
                # What is still to come if this batch runs: the batch and the scoring after it.
                # Before a scoring has been timed, it is estimated from the batch: a forward pass
                # (a third of a training step) over the holdout rows.
                ahead = score_s[-1] if len(score_s) > 1 else batch_s * len(hold_idx) / (3 * B)
                if _clock() - t_limit + batch_s + ahead > limit:
                    timed_out = True
                    break
            tb = _clock()
            idx = rows[:, b * B : (b + 1) * B]
            loss, nll = model.loss(Xt[idx], drt[idx], dXt[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            nll_sum += nll.double().cpu()
            done += 1
            if epoch == 1 and b == 0:
                t_limit = _clock()  # compilation done (see FitConfig.time_limit_s)
            else:
                batch_s = _clock() - tb
        if done == 0:
            # Cut before this epoch's first batch: the weights are those scored last epoch.
            epoch -= 1
            stopped_by = "time_limit"
            break
        train_hist.append((nll_sum / done).tolist())
        if epoch_callback is not None:
            epoch_callback(epoch, model)
        s = score()
        cur = s[config.holdout_metric]
        history.append(cur.tolist())
        improved = cur < best * (1 - config.min_improvement) if config.min_improvement else cur < best
        # A NaN score (a diverged member) never counts as an improvement.
        improved &= torch.isfinite(cur)
        if improved.any():
            members = torch.nonzero(improved).reshape(-1).to(dev)
            _copy_members(model, store, members, to_store=True)
            best = torch.where(improved, cur, best)
            best_nll = torch.where(improved, s["nll"], best_nll)
            best_mse = torch.where(improved, s["mse"], best_mse)
            best_epoch = torch.where(improved, epoch, best_epoch)
        since = torch.where(improved, 0, since + 1)
        if timed_out:
            stopped_by = "time_limit"
            break
        if bool((since >= config.patience).all()):
            stopped_by = "patience"
            break
    # Every member goes back to its own best weights; members that never improved go back to
    # the weights they started the round with (the store's initial copy).
    _copy_members(model, store, torch.arange(E, device=dev), to_store=False)
    model.eval()
    elites = torch.argsort(best, stable=True)[: model.config.n_elites]
    model.set_elites(elites)
    return FitReport(
        holdout_nll=best_nll.tolist(),
        holdout_mse=best_mse.tolist(),
        elites=elites.tolist(),
        best_epoch=best_epoch.tolist(),
        epochs=epoch,
        stopped_by=stopped_by,
        wall_time_s=_clock() - t0,
        n_train=len(train_idx),
        n_holdout=len(hold_idx),
        history=history,
        train_nll=train_hist,
        setup_time_s=t_limit - t0,
    )
