"""A bidirectional LSTM whose weights carry a member dimension: every member and both directions in one pass.

Layout: the ``D = 2 E`` (member, direction) pairs are the batch dimension of every matmul, pair
``2 e`` the forward and ``2 e + 1`` the backward direction of member ``e``. The backward
direction reads its inputs time-reversed, so both directions run the same 13-step loop.

**One matmul per step.** The input projection, the bias and the recurrence are one ``bmm`` per
step, ``[h_{t-1}, a(x_t)] @ W``, with ``W = [W_hh^T; W_ih^T; b]`` stacked along the contraction
(``K = H + 2I + 2`` rounded up to 32, AMX's bf16 tile depth; the extra rows cost nothing on a
tile that would be padded anyway). The operand rows live in one buffer ``A`` of shape
``(D, T + 1, n, K)``: ``A[:, t, :, H:]`` holds the step's input features, written once for
all steps, and the cell kernel of step ``t`` writes ``h_t`` straight into ``A[:, t + 1, :, :H]``.
Nothing of size ``(T, n, 4H)`` is materialised in fp32 (the earlier separate fp32 input
projection wrote and re-read 20 MB per step, more than the recurrent matmul itself).

In the compute dtype bf16 (CPUs with AMX, CUDA) the input part is split so that it keeps
about 16 bits of mantissa: ``x = x_hi + x_lo`` and ``W_ih = W_hi + W_lo`` (each part bf16), and
``a(x) = [x_hi, x_lo, x_hi, 1, 1]`` against ``[W_hi; W_hi; W_lo; b_hi; b_lo]`` (dropping only
``x_lo W_lo``, relative 2^-16); products accumulate in fp32 inside the matmul. What bf16 does
lose is the rounding of the step's gate pre-activations (matmul output, relative 2^-9) and of
``h`` as the next step's operand, as before. In fp32 (and float64, for gradient checks) ``a(x)
= [x, 1]`` and everything is exact to the dtype.

The gate nonlinearities and the cell update run in fp32 (float64 for float64 inputs) in one
elementwise kernel per step that reads the matmul's output and writes ``h``, ``c`` (and for
training the activations) directly into their buffers (fused by ``torch.compile`` when enabled:
5 to 15 separate eager elementwise passes over ``(D, n, 4H)`` would cost several times the
bf16 matmul).

Training goes through :class:`_Recurrence`, a custom autograd function with a hand-written
backward pass through time: one ``bmm`` per step for ``dh``, then one ``bmm`` over all steps at
once for the gradient of the stacked ``W`` (``W_hh``, ``W_ih`` and the bias together) instead of
autograd's graph of about 15 small ops per step. The gate gradients are stored in the compute
dtype (they are the bf16 operand of both matmuls anyway), so in bf16 the gradients of ``W_ih``
and the bias are rounded to bf16 like ``W_hh``'s (relative 2^-9; Adam normalises per element).
bf16 is applied by explicit casts rather than by ``torch.autocast``: autocast does not reach
into a custom function's backward, and explicit casts treat both passes alike.

Gate order is PyTorch's ``(i, f, g, o)`` and the bias is ``b_ih + b_hh``, so weights copy one to
one from and to ``torch.nn.LSTM``.
"""

from __future__ import annotations

import logging
import shutil
import weakref
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

logger = logging.getLogger(__name__)

_K_ALIGN = 32
"""Contraction depth of an AMX bf16 tile: the stacked operand is padded to a multiple of it."""


def _gates(g: Tensor, c: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Input, forget, cell and output gate activations from the pre-activations ``g``."""
    H = c.shape[-1]
    g = g.to(c.dtype)
    return (
        torch.sigmoid(g[..., :H]),
        torch.sigmoid(g[..., H : 2 * H]),
        torch.tanh(g[..., 2 * H : 3 * H]),
        torch.sigmoid(g[..., 3 * H :]),
    )


def _cell_forward(g: Tensor, c: Tensor, h_out: Tensor, c_out: Tensor, act_out: Tensor) -> None:
    """One LSTM step from gate pre-activations ``g``; writes ``h``, ``c`` and the activations."""
    H = c.shape[-1]
    i, f, gg, o = _gates(g, c)
    c_new = f * c + i * gg
    h_out.copy_(o * torch.tanh(c_new))
    c_out.copy_(c_new)
    act_out[..., :H].copy_(i)
    act_out[..., H : 2 * H].copy_(f)
    act_out[..., 2 * H : 3 * H].copy_(gg)
    act_out[..., 3 * H :].copy_(o)


def _cell_infer(g: Tensor, c: Tensor, h_out: Tensor) -> None:
    """:func:`_cell_forward` without the activations; ``c`` is updated in place."""
    i, f, gg, o = _gates(g, c)
    c_new = f * c + i * gg
    h_out.copy_(o * torch.tanh(c_new))
    c.copy_(c_new)


def _cell_infer_head(g: Tensor, c: Tensor, h_out: Tensor, head_w: Tensor, y_out: Tensor) -> None:
    """:func:`_cell_infer` plus the linear head on the fp32 ``h``: ``y = h @ head_w`` ``(D, n, 4)``."""
    i, f, gg, o = _gates(g, c)
    c_new = f * c + i * gg
    h = o * torch.tanh(c_new)
    h_out.copy_(h)
    c.copy_(c_new)
    y_out.copy_(torch.bmm(h, head_w.to(h.dtype)))


def _cell_backward(
    dh_out: Tensor,
    dh_rec: Tensor,
    dc: Tensor,
    act: Tensor,
    c: Tensor,
    c_prev: Tensor,
    dg_out: Tensor,
) -> None:
    """Gradients of one step from ``dh_t`` (output's plus recurrent) and ``dc_t``.

    Writes ``d(gate pre-activations)`` into ``dg_out`` (compute dtype) and ``dc_{t-1}`` into ``dc``.
    """
    H = c.shape[-1]
    a = act.to(c.dtype)
    i, f, g, o = a[..., :H], a[..., H : 2 * H], a[..., 2 * H : 3 * H], a[..., 3 * H :]
    dh = dh_out.to(c.dtype) + dh_rec.to(c.dtype)
    tc = torch.tanh(c)
    dcc = dc + dh * o * (1.0 - tc * tc)
    dg_out[..., :H].copy_(dcc * g * i * (1.0 - i))
    dg_out[..., H : 2 * H].copy_(dcc * c_prev * f * (1.0 - f))
    dg_out[..., 2 * H : 3 * H].copy_(dcc * i * (1.0 - g * g))
    dg_out[..., 3 * H :].copy_(dh * tc * o * (1.0 - o))
    dc.copy_(dcc * f)


class CellKernels:
    """The three elementwise kernels, eager or compiled with ``torch.compile``.

    Each kernel writes its results into buffers given by the caller (views of the recurrence's
    buffers), so a compiled kernel stores straight into them, with no copy after it.
    Compiled kernels are built once per process and shared by every ensemble. If compilation
    fails (no C++ compiler, an unsupported back end) the kernels fall back to eager with one
    warning, so a model always runs.
    """

    _compiled: dict[str, Callable[..., Any]] | None = None
    _failed = False

    def __init__(self, compile: bool) -> None:
        self.compile = compile and not CellKernels._failed
        self._eager: dict[str, Callable[..., Any]] = {
            "forward": _cell_forward,
            "infer": _cell_infer,
            "infer_head": _cell_infer_head,
            "backward": _cell_backward,
        }

    def _get(self, name: str) -> Callable[..., Any]:
        if not self.compile or CellKernels._failed:
            return self._eager[name]
        if CellKernels._compiled is None:
            # dynamic=True: one kernel for every batch size (the last batch of an epoch, any
            # prediction batch); elementwise loops lose nothing by taking sizes as arguments.
            CellKernels._compiled = {}
        if name not in CellKernels._compiled:  # compiled on first use: a few seconds each
            CellKernels._compiled[name] = torch.compile(self._eager[name], dynamic=True)
        return CellKernels._compiled[name]

    def __call__(self, name: str, *args: Tensor) -> Any:
        """Run kernel ``name`` (``"forward"``, ``"infer"``, ``"infer_head"`` or ``"backward"``)."""
        fn = self._get(name)
        if fn is self._eager[name]:
            return fn(*args)
        try:
            return fn(*args)
        except Exception as exc:  # compilation problems surface at the first call
            CellKernels._failed = True
            logger.warning("torch.compile of the LSTM cell failed (%s); using eager kernels", exc)
            return self._eager[name](*args)


def compile_available(device: torch.device) -> bool:
    """Whether ``torch.compile`` can build the cell kernels here (a C++ compiler on CPU, triton on CUDA)."""
    if device.type == "cpu":
        return shutil.which("g++") is not None or shutil.which("clang++") is not None
    if device.type == "cuda":
        try:
            from torch.utils._triton import has_triton

            return bool(has_triton())
        except ImportError:
            return False
    return False


class _Pool:
    """Reused scratch buffers, keyed by shape, dtype and device.

    The recurrence's buffers are tens to hundreds of MB (training: the activations of all
    steps). Allocations that large are fresh ``mmap`` pages every time, and first-touch page
    faults cost more than the arithmetic that fills them (measured: a 68 MB fp32 copy at
    2 GB/s). A buffer is taken with :meth:`get` and handed back with :meth:`put` once nothing
    reads it any more (after the backward pass for training buffers); a buffer never handed
    back is simply freed by Python, so reuse is an optimisation, never a requirement.
    """

    def __init__(self, keep: int = 2) -> None:
        self.keep = keep
        self._free: dict[tuple[Any, ...], list[Tensor]] = {}

    def get(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
        free = self._free.get((shape, dtype, device))
        if free:
            return free.pop()
        return torch.empty(shape, dtype=dtype, device=device)

    def put(self, *tensors: Tensor) -> None:
        for t in tensors:
            free = self._free.setdefault((tuple(t.shape), t.dtype, t.device), [])
            if len(free) < self.keep:
                free.append(t)

    def clear(self) -> None:
        self._free.clear()


POOL = _Pool()
"""The process's scratch buffers (:meth:`_Pool.clear` frees them)."""


def _acc_dtype(t: Tensor) -> torch.dtype:
    """Gate math and cell state: fp32, or float64 for float64 inputs (gradient checks)."""
    return torch.float64 if t.dtype == torch.float64 else torch.float32


def _split(dtype: torch.dtype, acc: torch.dtype) -> bool:
    """Whether the input part of the stacked operand is split into high and low halves."""
    return dtype != acc and dtype in (torch.bfloat16, torch.float16)


def _width(H: int, n_in: int, split: bool) -> int:
    """Contraction depth ``K`` of the stacked operand (padded to :data:`_K_ALIGN`)."""
    k = H + (3 * n_in + 2 if split else n_in + 1)
    return -(-k // _K_ALIGN) * _K_ALIGN


def _hi_lo(a: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    hi = a.to(dtype)
    return hi, (a - hi.to(a.dtype)).to(dtype)


def _stacked_weight(w_ih: Tensor, w_hh: Tensor, bias: Tensor, dtype: torch.dtype, acc: torch.dtype) -> Tensor:
    """``W = [W_hh^T; W_ih^T; b]`` (``(D, K, 4H)`` in ``dtype``; see the module docstring)."""
    D, H4, n_in = w_ih.shape
    H = H4 // 4
    split = _split(dtype, acc)
    K = _width(H, n_in, split)
    W = w_hh.new_zeros(D, K, H4, dtype=dtype)
    W[:, :H] = w_hh.detach().transpose(1, 2)
    wi = w_ih.detach().to(acc).transpose(1, 2)
    b = bias.detach().to(acc).unsqueeze(1)
    if split:
        wi_hi, wi_lo = _hi_lo(wi, dtype)
        b_hi, b_lo = _hi_lo(b, dtype)
        W[:, H : H + n_in] = wi_hi
        W[:, H + n_in : H + 2 * n_in] = wi_hi
        W[:, H + 2 * n_in : H + 3 * n_in] = wi_lo
        W[:, H + 3 * n_in : H + 3 * n_in + 1] = b_hi
        W[:, H + 3 * n_in + 1 : H + 3 * n_in + 2] = b_lo
    else:
        W[:, H : H + n_in] = wi
        W[:, H + n_in : H + n_in + 1] = b
    return W


def _operand_buffer(xx: Tensor, H: int, dtype: torch.dtype, acc: torch.dtype, pooled: bool) -> Tensor:
    """The stacked operand ``A`` ``(D, T + 1, n, K)``: input features of every step, ``h_{-1} = 0``.

    Pooled buffers (inference) are time-major underneath (``A`` is a transposed view), so that
    each step's operand ``A[:, t]`` is contiguous; the others are member-major, so that the
    backward pass reads all steps of a member as one ``(T n, K)`` matrix.
    """
    D, T, n, n_in = xx.shape
    split = _split(dtype, acc)
    K = _width(H, n_in, split)
    if pooled:
        A = POOL.get((T + 1, D, n, K), dtype, xx.device).transpose(0, 1)
    else:
        A = xx.new_empty(D, T + 1, n, K, dtype=dtype)
    A[:, 0, :, :H] = 0
    A[:, T, :, H:] = 0  # never read by a matmul, but keeps the buffer free of garbage
    x = xx.detach().to(acc)
    one = torch.ones((), dtype=dtype, device=xx.device).expand(D, T, n, 1)
    if split:
        x_hi, x_lo = _hi_lo(x, dtype)
        parts = [x_hi, x_lo, x_hi, one, one]
    else:
        parts = [x.to(dtype), one]
    used = sum(p.shape[-1] for p in parts)
    if H + used < K:
        parts.append(one.new_zeros(D, T, n, K - H - used))
    A[:, :T, :, H:] = torch.cat(parts, dim=-1)
    return A


def _run(
    xx: Tensor,
    w_ih: Tensor,
    w_hh: Tensor,
    bias: Tensor,
    dtype: torch.dtype,
    kernels: CellKernels,
    keep: bool,
    W: Tensor | None = None,
) -> tuple[Tensor, ...]:
    """The recurrence over ``T`` steps; returns ``A`` and ``W`` (and ``act``, ``cbuf`` when ``keep``).

    ``A[:, t + 1, :, :H]`` is ``h_t`` (in ``dtype``). ``act`` ``(T, D, n, 4H)`` and ``cbuf``
    ``(T + 1, D, n, H)`` (``cbuf[t + 1] = c_t``, ``cbuf[0] = 0``) are time-major, so that each
    step reads and writes one contiguous block. With ``keep`` the buffers come from
    :data:`POOL`, and the caller hands them back.
    """
    D, T, n, _ = xx.shape
    H = w_hh.shape[-1]
    acc = _acc_dtype(xx)
    if W is None:
        W = stacked_weight(w_ih, w_hh, bias, dtype)
    A = _operand_buffer(xx, H, dtype, acc, pooled=False)  # the states returned are a view of it
    g = POOL.get((D, n, 4 * H), dtype, xx.device)
    if keep:
        # Activations in [-1, 1] kept for the backward pass: in the compute dtype when that is
        # bf16 (they are read once, by a backward whose matmuls are bf16 anyway).
        act = POOL.get((T, D, n, 4 * H), dtype if _split(dtype, acc) else acc, xx.device)
        cbuf = POOL.get((T + 1, D, n, H), acc, xx.device)
        cbuf[0] = 0
        for t in range(T):
            torch.bmm(A[:, t], W, out=g)
            kernels("forward", g, cbuf[t], A[:, t + 1, :, :H], cbuf[t + 1], act[t])
        POOL.put(g)
        return A, W, act, cbuf
    c = xx.new_zeros(D, n, H, dtype=acc)
    for t in range(T):
        torch.bmm(A[:, t], W, out=g)
        kernels("infer", g, c, A[:, t + 1, :, :H])
    POOL.put(g)
    return A, W


def stacked_weight(w_ih: Tensor, w_hh: Tensor, bias: Tensor, dtype: torch.dtype) -> Tensor:
    """The stacked matmul weight ``[W_hh^T; W_ih^T; b]`` ``(D, K, 4H)`` (computed once per prediction)."""
    return _stacked_weight(w_ih, w_hh, bias, dtype, _acc_dtype(w_ih))


def bilstm_head(
    x: Tensor,
    W: Tensor,
    head_w: Tensor,
    H: int,
    dtype: torch.dtype,
    kernels: CellKernels,
) -> Tensor:
    """Inference only: :func:`bilstm` followed by a per-direction linear head, fused per step.

    Args:
        x: Inputs ``(E or 1, T, n, I)`` as in :func:`bilstm`.
        W: :func:`stacked_weight` of the ``2E`` directions.
        head_w: ``(2E, H, C)``.
        H: Hidden size.
        dtype: Compute dtype of the stacked matmul.
        kernels: The elementwise cell kernels.

    Returns:
        ``(2E, T, n, C)`` fp32 in processing order: ``out[2e + 1, t]`` belongs to keypoint
        ``T - 1 - t``. The head reads the fp32 ``h`` before it is rounded to ``dtype``, and the
        hidden states of all steps are never stored.
    """
    D = W.shape[0]
    E = D // 2
    _, T, n, n_in = x.shape
    xx = torch.stack([x, x.flip(1)], dim=1).expand(E, 2, T, n, n_in).reshape(D, T, n, n_in)
    acc = _acc_dtype(x)
    A = _operand_buffer(xx, H, dtype, acc, pooled=True)
    g = POOL.get((D, n, 4 * H), dtype, x.device)
    c = x.new_zeros(D, n, H, dtype=acc)
    y = x.new_empty(D, T, n, head_w.shape[-1], dtype=acc)
    hw = head_w.to(acc)
    for t in range(T):
        torch.bmm(A[:, t], W, out=g)
        kernels("infer_head", g, c, A[:, t + 1, :, :H], hw, y[:, t])
    POOL.put(A.transpose(0, 1), g)
    return y


class _Recurrence(torch.autograd.Function):
    """LSTM recurrence with a hand-written backward pass through time (see the module docstring)."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        xx: Tensor,
        w_ih: Tensor,
        w_hh: Tensor,
        bias: Tensor,
        dtype: torch.dtype,
        kernels: CellKernels,
    ) -> Tensor:
        A, W, act, cbuf = _run(xx, w_ih, w_hh, bias, dtype, kernels, keep=True)
        ctx.save_for_backward(w_ih, w_hh)
        ctx.A, ctx.W, ctx.act, ctx.cbuf = A, W, act, cbuf
        # The activations go back to the pool when the graph is freed (not after backward:
        # retain_graph, and gradcheck, run backward more than once). A is not reused: the
        # states returned are a view of it.
        weakref.finalize(ctx, POOL.put, act, cbuf)
        ctx.dtype, ctx.kernels, ctx.x_dtype = dtype, kernels, xx.dtype
        H = w_hh.shape[-1]
        # A time-major view of the buffer, not a copy; nothing writes to it afterwards.
        return A[:, 1:, :, :H].transpose(0, 1)

    @staticmethod
    def backward(ctx: Any, dHs: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        w_ih, w_hh = ctx.saved_tensors
        A, act, cbuf, dtype, kernels = ctx.A, ctx.act, ctx.cbuf, ctx.dtype, ctx.kernels
        T, D, n, H4 = act.shape
        H = H4 // 4
        n_in = w_ih.shape[-1]
        Wh = w_hh.detach().to(dtype)  # (D, 4H, H): dgates @ W_hh gives dh_{t-1}
        dG = POOL.get((D, T, n, H4), dtype, act.device)  # member-major: one bmm over all steps below
        dh_rec = act.new_zeros(D, n, H, dtype=dtype)
        dc = cbuf.new_zeros(D, n, H)
        for t in reversed(range(T)):
            kernels("backward", dHs[t], dh_rec, dc, act[t], cbuf[t + 1], cbuf[t], dG[:, t])
            if t > 0:
                dh_rec = torch.bmm(dG[:, t], Wh)
        # d[W_hh^T; W_ih^T; b] = sum_t A_t^T dgates_t: one bmm over all T * n rows.
        K = A.shape[-1]
        dW = torch.bmm(A[:, :T].reshape(D, T * n, K).transpose(1, 2), dG.view(D, T * n, H4)).to(w_hh.dtype)
        d_whh = dW[:, :H].transpose(1, 2)
        if _split(dtype, cbuf.dtype):
            d_wih = dW[:, H : H + n_in] + dW[:, H + n_in : H + 2 * n_in]
            d_b = dW[:, H + 3 * n_in]
        else:
            d_wih = dW[:, H : H + n_in]
            d_b = dW[:, H + n_in]
        dx = None
        if ctx.needs_input_grad[0]:
            dx = torch.bmm(dG.view(D, T * n, H4).to(w_ih.dtype), w_ih).view(D, T, n, n_in).to(ctx.x_dtype)
        POOL.put(dG)
        return dx, d_wih.transpose(1, 2).to(w_ih.dtype), d_whh, d_b, None, None


def bilstm(
    x: Tensor,
    w_ih: Tensor,
    w_hh: Tensor,
    bias: Tensor,
    dtype: torch.dtype,
    kernels: CellKernels,
    natural_order: bool = True,
) -> Tensor:
    """Bidirectional LSTMs of ``E`` members over ``T`` steps in one pass.

    Args:
        x: Inputs ``(E, T, n, I)`` (each member its own batch) or ``(1, T, n, I)`` (one batch
            shared by all members), time-major.
        w_ih: ``(2E, 4H, I)``: pair ``2e`` forward, ``2e + 1`` backward direction of member ``e``.
        w_hh: ``(2E, 4H, H)``.
        bias: ``(2E, 4H)``, PyTorch's ``b_ih + b_hh``.
        dtype: Compute dtype of the stacked matmul (``torch.bfloat16`` or ``torch.float32``).
        kernels: The elementwise cell kernels.
        natural_order: Put the backward direction's states back in keypoint order. ``False``
            leaves them in processing order (``out[t, 2e + 1]`` belongs to keypoint ``T - 1 - t``),
            which saves a copy when a caller can flip something smaller (the ensemble flips its
            4-channel head output instead).

    Returns:
        Hidden states ``(T, 2E, n, H)`` in ``dtype``; with ``natural_order``, ``out[t, 2e + 1]``
        is the backward direction's state at keypoint ``t``. Without it the result is a
        time-major view of a member-major buffer (``out.transpose(0, 1)`` is contiguous in its
        rows), which is what the ensemble's head reads.
    """
    D = w_ih.shape[0]
    E = D // 2
    _, T, n, n_in = x.shape
    # Backward direction: reversed inputs, so both directions share one loop.
    xx = torch.stack([x, x.flip(1)], dim=1)  # (E or 1, 2, T, n, I)
    xx = xx.expand(E, 2, T, n, n_in).reshape(D, T, n, n_in)
    H = w_hh.shape[-1]
    if torch.is_grad_enabled() and any(t.requires_grad for t in (xx, w_ih, w_hh, bias)):
        Hs = _Recurrence.apply(xx, w_ih, w_hh, bias, dtype, kernels)
    else:
        Hs = _run(xx, w_ih, w_hh, bias, dtype, kernels, keep=False)[0][:, 1:, :, :H].transpose(0, 1)
    if not natural_order:
        return Hs
    Hs = Hs.reshape(T, E, 2, n, -1)
    return torch.stack([Hs[:, :, 0], Hs[:, :, 1].flip(0)], dim=2).view(T, D, n, -1)
