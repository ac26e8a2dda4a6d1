"""The probabilistic Bi-LSTM ensemble of Section IV-B: ``(X_t, dr_t) -> N(mu, sigma^2)`` over ``dX_t``.

Each member reads the 13 keypoints as a sequence with a bidirectional LSTM; every keypoint's
input is its normalised ``(x, y)`` and the normalised action (6 values), 8 features. A linear
head on the two directions' hidden states gives, per keypoint, the mean and the log-variance of
``dX = X_{t+1} - X_t`` in normalised units. The log-variance is soft-bounded between learnable
per-output limits (PETS, Chua et al. 2018; mbrl-lib's ``GaussianMLP``):
``logvar = max - softplus(max - raw)``, then ``logvar = min + softplus(logvar - min)``, and the
loss adds ``logvar_bound_weight * (sum(max) - sum(min))`` so the bounds close in on the data
instead of drifting apart.

All members run together (:mod:`dlotk.models.lstm`); members are selected by index, so the
elites are computed in one pass too.

Normalisation (fitted by :meth:`Ensemble.fit_normalizer`, statistics in float64):

* keypoints: one mean and std per axis (x, y) over all keypoints, not one per keypoint, so an
  affine map per axis keeps the shape's geometry (neighbour differences keep their ratios) for
  a network whose weights are shared along the DLO;
* actions: one mean and std per component (6);
* targets ``dX``: one mean and std per axis over all keypoints, for the same reason.

A constant feature (std below 1e-8, e.g. yaw never used) gets std 1.
"""

from __future__ import annotations

import math
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional

from dlotk.constants import ACTION_DIM, N_KEYPOINTS
from dlotk.errors import DlotkError
from dlotk.models.config import EnsembleConfig, Precision
from dlotk.models.lstm import CellKernels, bilstm_head, compile_available, stacked_weight
from dlotk.provenance import cpu

FORMAT = "dlotk.ensemble"
FORMAT_VERSION = 1
N_FEATURES = 2 + ACTION_DIM
"""Inputs per keypoint: its (x, y) and the action (6)."""

ArrayLike = Tensor | np.ndarray


BF16_UNITS = ("amx_bf16", "avx512_bf16")
"""CPU features with bf16 matmul units: AMX tiles (Sapphire Rapids on), AVX512-BF16 dot products (Cooper Lake, Zen 4)."""


def cpu_bf16_unit() -> str | None:
    """The first of :data:`BF16_UNITS` this CPU has, or ``None`` (bf16 would be emulated, slower than fp32)."""
    cap = str(torch.backends.cpu.get_cpu_capability()).upper()
    if "AMX" in cap:
        return "amx_bf16"
    # torch reports only its vector ISA level (e.g. "AVX512") on some builds; ask the kernel.
    features = cpu()["features"] or []
    return next((f for f in BF16_UNITS if f in features), None)


def cpu_has_amx() -> bool:
    """Whether this CPU has AMX bf16 tiles (oneDNN then runs bf16 matmuls several times faster than fp32)."""
    return cpu_bf16_unit() == "amx_bf16"


def resolve_device(device: str | torch.device) -> torch.device:
    """``"auto"`` is CUDA when available, else the CPU; anything else is passed to ``torch.device``."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError as exc:
        raise DlotkError(f"device={device!r} is not a torch device: {exc}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise DlotkError(
            f"device={device!r} asked for CUDA but torch sees no CUDA device; use 'cpu' or 'auto'"
        )
    return dev


def resolve_precision(precision: Precision, device: torch.device) -> torch.dtype:
    """The recurrent matmul's dtype: bf16 on CUDA with bf16 support or on a CPU with bf16 units, else fp32.

    The CPU's units are :data:`BF16_UNITS` (AMX, or AVX512-BF16), through oneDNN. On a CPU with
    neither (AVX2 and plain AVX-512 machines, e.g. Zen 3) bf16 is emulated and slower than fp32.
    """
    if precision == "fp32":
        return torch.float32
    if precision == "bf16":
        return torch.bfloat16
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float32
    if device.type == "cpu":
        has_units = cpu_bf16_unit() is not None
        return torch.bfloat16 if has_units and torch.backends.mkldnn.is_available() else torch.float32
    return torch.float32


def _as_tensor(a: ArrayLike, device: torch.device, dtype: torch.dtype = torch.float32) -> Tensor:
    if isinstance(a, np.ndarray):
        a = torch.from_numpy(np.ascontiguousarray(a))
    return a.to(device=device, dtype=dtype)


class Ensemble(nn.Module):
    """B probabilistic Bi-LSTM dynamics models with shared batched weights (mbrl-lib style interface).

    Shapes: ``X`` is ``(n, 13, 2)`` (one batch for every selected member) or ``(m, n, 13, 2)``
    (each of ``m`` selected members its own batch, as in bootstrapped training); ``dr`` is
    ``(n, 2, 3)`` / ``(n, 6)`` or ``(m, n, 2, 3)`` / ``(m, n, 6)``. Inputs may be numpy or torch.

    Args:
        config: The ensemble's configuration.
        device: Overrides ``config.device`` (e.g. when loading a CUDA checkpoint on a CPU).
    """

    x_mean: Tensor
    x_std: Tensor
    dr_mean: Tensor
    dr_std: Tensor
    dx_mean: Tensor
    dx_std: Tensor
    normalizer_fitted: Tensor
    elites: Tensor

    def __init__(
        self, config: EnsembleConfig | None = None, device: str | torch.device | None = None
    ) -> None:
        super().__init__()
        self.config = config = config or EnsembleConfig()
        dev = resolve_device(device if device is not None else config.device)
        E, H = config.n_members, config.hidden
        gen = torch.Generator().manual_seed(config.seed)

        def uniform(*shape: int, bound: float) -> nn.Parameter:
            # Drawn on the CPU from a seeded generator: the same seed gives the same weights on any device.
            return nn.Parameter(((torch.rand(*shape, generator=gen) * 2 - 1) * bound).to(dev))

        # torch.nn.LSTM's initialisation, U(-1/sqrt(H), 1/sqrt(H)) for every weight and both biases
        # (so the bias, b_ih + b_hh, is a sum of two); the head is initialised like nn.Linear.
        k = 1.0 / math.sqrt(H)
        self.w_ih = uniform(2 * E, 4 * H, N_FEATURES, bound=k)
        self.w_hh = uniform(2 * E, 4 * H, H, bound=k)
        self.bias = nn.Parameter(uniform(2 * E, 4 * H, bound=k).data + uniform(2 * E, 4 * H, bound=k).data)
        kh = 1.0 / math.sqrt(2 * H)
        self.head_w = uniform(2 * E, H, 4, bound=kh)  # per direction: out = h_fwd W_f + h_bwd W_b + b
        self.head_b = uniform(E, 4, bound=kh)
        self.max_logvar = nn.Parameter(torch.full((E, N_KEYPOINTS, 2), config.max_logvar_init, device=dev))
        self.min_logvar = nn.Parameter(torch.full((E, N_KEYPOINTS, 2), config.min_logvar_init, device=dev))
        for name, size in (("x", 2), ("dr", ACTION_DIM), ("dx", 2)):
            self.register_buffer(f"{name}_mean", torch.zeros(size, dtype=torch.float64, device=dev))
            self.register_buffer(f"{name}_std", torch.ones(size, dtype=torch.float64, device=dev))
        self.register_buffer("normalizer_fitted", torch.zeros((), dtype=torch.bool, device=dev))
        self.register_buffer("elites", torch.arange(config.n_elites, device=dev))
        self.compute_dtype = resolve_precision(config.precision, dev)
        use_compile = compile_available(dev) if config.compile == "auto" else bool(config.compile)
        self.kernels = CellKernels(use_compile)

    # -- properties -----------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        """The device the weights live on."""
        return self.w_ih.device

    @property
    def n_members(self) -> int:
        """Ensemble size B."""
        return self.config.n_members

    def set_elites(self, elites: ArrayLike | list[int]) -> None:
        """Set the elite members (indices, ``n_elites`` distinct values in ``[0, n_members)``)."""
        idx = torch.as_tensor(np.asarray(elites), dtype=torch.long).reshape(-1)
        if len(idx) != self.config.n_elites or len(set(idx.tolist())) != len(idx):
            raise DlotkError(f"elites {idx.tolist()} must be {self.config.n_elites} distinct member indices")
        if idx.min() < 0 or idx.max() >= self.n_members:
            raise DlotkError(f"elites {idx.tolist()} must lie in [0, {self.n_members})")
        self.elites.copy_(idx.to(self.device))

    def members(self, members: list[int]) -> Ensemble:
        """A new ensemble of the given members only (all of them its elites), e.g. one member for MPC.

        Predictions of the new ensemble equal those of the selected members here.
        """
        idx = [int(m) for m in members]
        if not idx or len(set(idx)) != len(idx) or min(idx) < 0 or max(idx) >= self.n_members:
            raise DlotkError(f"members {idx} must be distinct indices in [0, {self.n_members})")
        cfg = replace(self.config, n_members=len(idx), n_elites=len(idx))
        out = Ensemble(cfg, device=self.device)
        pairs = [d for m in idx for d in (2 * m, 2 * m + 1)]
        state = self.state_dict()
        new = {}
        for k, v in state.items():
            if k in ("w_ih", "w_hh", "bias", "head_w"):
                new[k] = v[pairs].clone()
            elif k in ("head_b", "min_logvar", "max_logvar"):
                new[k] = v[idx].clone()
            elif k == "elites":
                new[k] = torch.arange(len(idx), device=v.device)
            else:
                new[k] = v.clone()
        out.load_state_dict(new)
        return out

    # -- normalisation --------------------------------------------------------------------
    def fit_normalizer(self, X: ArrayLike, dr: ArrayLike, dX: ArrayLike) -> None:
        """Fit input and target normalisation on training data; statistics are computed in float64.

        Args:
            X: Keypoints ``(N, 13, 2)``.
            dr: Actions ``(N, 2, 3)`` or ``(N, 6)``.
            dX: Targets ``X_next - X``, ``(N, 13, 2)``.
        """
        cpu = torch.device("cpu")
        X64 = _as_tensor(X, cpu, torch.float64).reshape(-1, 2)
        dr64 = _as_tensor(dr, cpu, torch.float64).reshape(-1, ACTION_DIM)
        dX64 = _as_tensor(dX, cpu, torch.float64).reshape(-1, 2)
        if len(dr64) < 2:
            raise DlotkError("fitting the normaliser needs at least 2 transitions")
        for mean, std, data in (
            (self.x_mean, self.x_std, X64),
            (self.dr_mean, self.dr_std, dr64),
            (self.dx_mean, self.dx_std, dX64),
        ):
            m, s = data.mean(dim=0), data.std(dim=0, unbiased=False)
            mean.copy_(m)
            std.copy_(torch.where(s < 1e-8, torch.ones_like(s), s))
        self.normalizer_fitted.fill_(True)

    def normalize_target(self, dX: Tensor) -> Tensor:
        """``dX`` (physical, ``(..., 13, 2)``) in the normalised units the model predicts."""
        return (dX - self.dx_mean.float()) / self.dx_std.float()

    def _inputs(self, X: ArrayLike, dr: ArrayLike) -> Tensor:
        """Per-keypoint features, time-major ``(m or 1, 13, n, 8)``."""
        X = _as_tensor(X, self.device)
        dr = _as_tensor(dr, self.device)
        if X.dim() == 3:
            X = X.unsqueeze(0)
        if X.dim() != 4 or X.shape[-2:] != (N_KEYPOINTS, 2):
            raise DlotkError(f"X has shape {tuple(X.shape)}; expected (n, 13, 2) or (members, n, 13, 2)")
        dr = (
            dr.reshape(*X.shape[:2], ACTION_DIM) if dr.numel() == X.shape[0] * X.shape[1] * ACTION_DIM else dr
        )
        if dr.shape != (*X.shape[:2], ACTION_DIM):
            raise DlotkError(
                f"dr has shape {tuple(dr.shape)}; expected one action (2, 3) or (6,) per shape in X {tuple(X.shape)}"
            )
        Xn = (X - self.x_mean.float()) / self.x_std.float()
        drn = ((dr - self.dr_mean.float()) / self.dr_std.float()).unsqueeze(2).expand(-1, -1, N_KEYPOINTS, -1)
        return torch.cat([Xn, drn], dim=-1).transpose(1, 2)

    # -- model interface ------------------------------------------------------------------
    def forward(self, X: ArrayLike, dr: ArrayLike, members: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Mean and log-variance of the normalised ``dX`` for the selected members.

        Args:
            X: Keypoints, shared ``(n, 13, 2)`` or per member ``(m, n, 13, 2)``.
            dr: Actions matching ``X``.
            members: Member indices ``(m,)``; ``None`` means all members.

        Returns:
            ``(mean, logvar)``, each ``(m, n, 13, 2)`` float32, normalised units.
        """
        return self._forward(self._inputs(X, dr), self._select(members))

    def _select(self, members: Tensor | None) -> tuple[Tensor, ...]:
        """``(w_ih, w_hh, bias, head_w, head_b, min_logvar, max_logvar)`` of the selected members."""
        if members is None:
            return (
                self.w_ih,
                self.w_hh,
                self.bias,
                self.head_w,
                self.head_b,
                self.min_logvar,
                self.max_logvar,
            )
        members = members.to(self.device)
        pairs = torch.stack([2 * members, 2 * members + 1], dim=1).reshape(-1)
        per_dir = tuple(p.index_select(0, pairs) for p in (self.w_ih, self.w_hh, self.bias, self.head_w))
        per_member = tuple(
            p.index_select(0, members) for p in (self.head_b, self.min_logvar, self.max_logvar)
        )
        return per_dir + per_member

    def _forward(self, x: Tensor, sel: tuple[Tensor, ...], W: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """:meth:`forward` on built inputs ``x`` and selected weights (``W``: their stacked weight)."""
        w_ih, w_hh, bias, head_w, head_b, lo, hi = sel
        m = head_b.shape[0]
        if x.shape[0] not in (1, m):
            raise DlotkError(f"inputs for {x.shape[0]} members given to {m} selected members")
        T, n = x.shape[1], x.shape[2]
        # Head outputs in processing order: the backward direction's step t is keypoint T-1-t;
        # only the 4-channel output is flipped back. With gradients the head runs inside the
        # recurrence's autograd function; at inference per step on the fp32 states.
        out = bilstm_head(x, w_ih, w_hh, bias, head_w, self.compute_dtype, self.kernels, W=W)
        out = out.reshape(m, 2, T, n, 4)
        out = out[:, 0] + out[:, 1].flip(1) + head_b[:, None, None, :]
        out = out.transpose(1, 2)  # (m, n, 13, 4)
        mean, raw = out[..., :2], out[..., 2:]
        hi, lo = hi.unsqueeze(1), lo.unsqueeze(1)
        logvar = hi - functional.softplus(hi - raw)
        logvar = lo + functional.softplus(logvar - lo)
        return mean, logvar

    def loss(self, X: ArrayLike, dr: ArrayLike, dX: ArrayLike) -> tuple[Tensor, Tensor]:
        """Training loss: Gaussian NLL of each member on its own batch, plus the bound penalty.

        The members' mean NLLs are summed, not averaged, so each member's gradient is the one it
        would get trained alone (and Adam, being elementwise, updates each member independently).

        Args:
            X: ``(B, n, 13, 2)``, one batch per member.
            dr: ``(B, n, 2, 3)`` or ``(B, n, 6)``.
            dX: Physical targets ``(B, n, 13, 2)``.

        Returns:
            ``(loss, nll)``: the scalar to minimise and each member's mean NLL per output ``(B,)``.
        """
        mean, logvar = self(X, dr)
        target = self.normalize_target(_as_tensor(dX, self.device))
        nll = gaussian_nll(mean, logvar, target).mean(dim=(1, 2, 3))
        bounds = self.max_logvar.sum() - self.min_logvar.sum()
        return nll.sum() + self.config.logvar_bound_weight * bounds, nll.detach()

    @torch.no_grad()
    def eval_score(
        self, X: ArrayLike, dr: ArrayLike, dX: ArrayLike, batch_size: int = 4096
    ) -> dict[str, Tensor]:
        """Holdout scores of every member on one shared data set, in normalised target units.

        Args:
            X: ``(N, 13, 2)``.
            dr: ``(N, 2, 3)`` or ``(N, 6)``.
            dX: Physical targets ``(N, 13, 2)``.
            batch_size: Samples per forward pass.

        Returns:
            ``{"nll": (B,), "mse": (B,)}``, float64 on the CPU, means over samples and outputs.
        """
        X, dr, dX = (_as_tensor(a, self.device) for a in (X, dr, dX))
        N = X.shape[0]
        if N == 0:
            raise DlotkError("eval_score needs at least one transition")
        nll = torch.zeros(self.n_members, dtype=torch.float64)
        mse = torch.zeros(self.n_members, dtype=torch.float64)
        for s in range(0, N, batch_size):
            mean, logvar = self(X[s : s + batch_size], dr[s : s + batch_size])
            target = self.normalize_target(dX[s : s + batch_size])
            nll += gaussian_nll(mean, logvar, target).sum(dim=(1, 2, 3)).double().cpu()
            mse += (mean - target).square().sum(dim=(1, 2, 3)).double().cpu()
        per = N * N_KEYPOINTS * 2
        return {"nll": nll / per, "mse": mse / per}

    @torch.no_grad()
    def predict(self, X: ArrayLike, dr: ArrayLike, members: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Gaussian over the physical ``dX`` (metres) for the selected members.

        Args:
            X: ``(n, 13, 2)`` keypoints, shared by all selected members.
            dr: ``(n, 2, 3)`` or ``(n, 6)`` actions.
            members: Member indices; ``None`` means all members.

        Returns:
            ``(mean, var)``, each ``(m, n, 13, 2)`` float32 on :attr:`device`.
        """
        X, dr = _as_tensor(X, self.device), _as_tensor(dr, self.device)
        n, step = X.shape[0], self.config.predict_chunk
        means, variances = [], []
        scale, shift = self.dx_std.float(), self.dx_mean.float()
        sel = self._select(members)
        W = stacked_weight(sel[0], sel[1], sel[2], self.compute_dtype)  # once, not per chunk
        for s in range(0, max(n, 1), step):
            mean, logvar = self._forward(self._inputs(X[s : s + step], dr[s : s + step]), sel, W)
            means.append(mean * scale + shift)
            variances.append(logvar.exp() * scale.square())
        return torch.cat(means, dim=1), torch.cat(variances, dim=1)

    def predict_elites(self, X: ArrayLike, dr: ArrayLike) -> tuple[Tensor, Tensor]:
        """:meth:`predict` for the elite members, in the order of :attr:`elites`."""
        return self.predict(X, dr, self.elites)

    # -- checkpoints ----------------------------------------------------------------------
    def checkpoint(self) -> dict[str, Any]:
        """Weights, normalisation, elites and configuration as a plain dict of CPU tensors.

        What :meth:`save` writes and :meth:`from_checkpoint` reads (also how the model is
        shipped to Ray workers).
        """
        state = {k: v.detach().cpu() for k, v in self.state_dict().items()}
        return {"format": FORMAT, "version": FORMAT_VERSION, "config": self.config.to_dict(), "state": state}

    def save(self, path: str | Path) -> None:
        """Write :meth:`checkpoint` with ``torch.save``."""
        torch.save(self.checkpoint(), Path(path))

    @classmethod
    def from_checkpoint(
        cls, blob: dict[str, Any], device: str | torch.device | None = None, **config_changes: Any
    ) -> Ensemble:
        """The model of a :meth:`checkpoint` dict, optionally with some config fields replaced.

        Raises:
            DlotkError: Not an ensemble checkpoint, or a newer format.
        """
        if not isinstance(blob, dict) or blob.get("format") != FORMAT:
            raise DlotkError("not a dlotk ensemble checkpoint (written by Ensemble.save)")
        if int(blob.get("version", 0)) > FORMAT_VERSION:
            raise DlotkError(
                f"the ensemble checkpoint has format version {blob['version']}; this dlotk reads up "
                f"to {FORMAT_VERSION}: upgrade dlotk"
            )
        known = {f.name for f in fields(EnsembleConfig)}
        config = EnsembleConfig(**({k: v for k, v in blob["config"].items() if k in known} | config_changes))
        model = cls(config, device=device)
        model.load_state_dict(blob["state"])
        return model

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device | None = None) -> Ensemble:
        """Read a checkpoint written by :meth:`save`.

        Args:
            path: The checkpoint file.
            device: Where to put the model; default: the saved ``config.device`` resolved here.

        Raises:
            DlotkError: Missing file, not an ensemble checkpoint, or a newer format.
        """
        p = Path(path)
        if not p.is_file():
            raise DlotkError(f"ensemble checkpoint {p} does not exist")
        try:
            blob = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise DlotkError(f"ensemble checkpoint {p} cannot be read: {exc}") from None
        try:
            return cls.from_checkpoint(blob, device)
        except DlotkError as exc:
            raise DlotkError(f"{p}: {exc}") from None


def gaussian_nll(mean: Tensor, logvar: Tensor, target: Tensor) -> Tensor:
    """Elementwise Gaussian negative log-likelihood, ``0.5 (log 2 pi + logvar + (y - mu)^2 / var)``."""
    return 0.5 * (math.log(2 * math.pi) + logvar + (target - mean).square() * torch.exp(-logvar))
