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
bf16 matmul). Compiled kernels evaluate sigmoid and tanh with a rational approximation
(:func:`fast_tanh`, within 4e-7): Inductor's vectorised Sleef functions took two thirds of a
prediction.

The linear head (``C = 4`` outputs per keypoint and direction) runs per step on the fp32 ``h``,
in training and inference alike, so the ``(T, D, n, H)`` states are never copied, converted or
fed to a matmul with a contraction of 4. Training goes through :class:`_RecurrenceHead`, a
custom autograd function with a hand-written backward pass through time: the head's gradient
inside the backward cell kernel, one ``bmm`` per step for ``dh``, then one ``bmm`` over all
steps at once for the gradients of the stacked ``W`` (``W_hh``, ``W_ih`` and the bias) and of
the head together, instead of autograd's graph of about 15 small ops per step. The gate
gradients are stored in the compute dtype (they are the bf16 operand of both matmuls anyway),
so in bf16 the gradients of ``W_ih``, the bias and the head are rounded to bf16 like
``W_hh``'s (relative 2^-9; Adam normalises per element). bf16 is applied by explicit casts
rather than by ``torch.autocast``: autocast does not reach into a custom function's backward,
and explicit casts treat both passes alike.

Gate order is PyTorch's ``(i, f, g, o)`` and the bias is ``b_ih + b_hh``, so weights copy one to
one from and to ``torch.nn.LSTM``.
"""

from __future__ import annotations

import functools
import logging
import shutil
import weakref
from collections.abc import Callable
from typing import Any, ClassVar

import torch
from torch import Tensor

logger = logging.getLogger(__name__)

_K_ALIGN = 32
"""Contraction depth of an AMX bf16 tile: the stacked operand is padded to a multiple of it."""


# tanh(x) ~= x P(x^2) / Q(x^2) on |x| <= _TANH_CLAMP (tanh(9.5) is 1 - 1.1e-8). Fitted for this
# project by weighted least squares on [0, 9.5], reweighted toward minimax (Lawson); evaluated in
# fp32 it is within 3.7e-7 of tanh over all reals (tests/test_models.py checks it), about 6 ulp
# of 1. Inductor's Sleef exp/tanh cost most of a step; this is 9 FMAs, a divide and a clamp.
_TANH_P = (1.0, 0.13347260099292088, 0.0034556455234592883, 1.9959838714741304e-05, 1.2473628613532248e-08)
_TANH_Q = (1.0, 0.4668056817605234, 0.02572459141780024, 0.00032206389677858323, 7.411837010227787e-07)
_TANH_CLAMP = 9.5


def fast_tanh(x: Tensor) -> Tensor:
    """A rational approximation of ``tanh`` (within 3.7e-7 in fp32), pure multiply-adds and one divide."""
    x = x.clamp(-_TANH_CLAMP, _TANH_CLAMP)
    z = x * x
    p = (((_TANH_P[4] * z + _TANH_P[3]) * z + _TANH_P[2]) * z + _TANH_P[1]) * z + _TANH_P[0]
    q = (((_TANH_Q[4] * z + _TANH_Q[3]) * z + _TANH_Q[2]) * z + _TANH_Q[1]) * z + _TANH_Q[0]
    return x * p / q


def fast_sigmoid(x: Tensor) -> Tensor:
    """``sigmoid(x) = (1 + tanh(x / 2)) / 2`` through :func:`fast_tanh` (within 2.5e-7)."""
    return 0.5 + 0.5 * fast_tanh(0.5 * x)


def _activations(fast: bool, t: Tensor) -> tuple[Callable[[Tensor], Tensor], Callable[[Tensor], Tensor]]:
    """``(sigmoid, tanh)``: the rational ones for fp32 gate math when ``fast``, else torch's."""
    if fast and t.dtype == torch.float32:
        return fast_sigmoid, fast_tanh
    return torch.sigmoid, torch.tanh


def _gates(g: Tensor, c: Tensor, fast: bool) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Input, forget, cell and output gate activations from the pre-activations ``g``."""
    H = c.shape[-1]
    g = g.to(c.dtype)
    sig, tanh = _activations(fast, c)
    return sig(g[..., :H]), sig(g[..., H : 2 * H]), tanh(g[..., 2 * H : 3 * H]), sig(g[..., 3 * H :])


# The kernels write every result with one store per output: results that share a buffer (the
# four gates of ``act`` and ``dg_out``) are stacked, not copied into slices one by one; Inductor
# turns slice-by-slice copies into masked loops over the whole buffer, 2-3x slower per step.


def _cell_forward(
    g: Tensor, c: Tensor, h_out: Tensor, c_out: Tensor, act_out: Tensor, h32_out: Tensor, fast: bool = False
) -> None:
    """One LSTM step from gate pre-activations ``g``; writes ``h`` (also in fp32), ``c`` and the activations."""
    i, f, gg, o = _gates(g, c, fast)
    c_new = f * c + i * gg
    h = o * _activations(fast, c)[1](c_new)
    h_out.copy_(h)
    h32_out.copy_(h)
    c_out.copy_(c_new)
    act_out.copy_(torch.stack([i, f, gg, o], dim=-2).flatten(-2))


def _cell_infer(g: Tensor, c: Tensor, h_out: Tensor, fast: bool = False) -> None:
    """:func:`_cell_forward` without the activations; ``c`` is updated in place."""
    i, f, gg, o = _gates(g, c, fast)
    c_new = f * c + i * gg
    h_out.copy_(o * _activations(fast, c)[1](c_new))
    c.copy_(c_new)


def _cell_infer_h32(g: Tensor, c: Tensor, h_out: Tensor, h32_out: Tensor, fast: bool = False) -> None:
    """:func:`_cell_infer` that also writes the fp32 ``h`` (which the linear head reads)."""
    i, f, gg, o = _gates(g, c, fast)
    c_new = f * c + i * gg
    h = o * _activations(fast, c)[1](c_new)
    h_out.copy_(h)
    h32_out.copy_(h)
    c.copy_(c_new)


def _cell_backward(
    dy: Tensor,
    head_wT: Tensor,
    dh_rec: Tensor,
    dc: Tensor,
    act: Tensor,
    c: Tensor,
    c_prev: Tensor,
    dg_out: Tensor,
    dg_copy: Tensor,
    fast: bool = False,
) -> None:
    """Gradients of one step from the head's output gradient ``dy``, ``dh_rec`` and ``dc_t``.

    ``dh_t = dy_t @ head_wT + dh_rec`` (``C`` multiply-adds per element). Writes ``d(gate
    pre-activations)`` into ``dg_out`` and ``dg_copy`` (compute dtype) and ``dc_{t-1}`` into
    ``dc``. The derivatives use the identities of the exact functions (``sigmoid' = s (1 - s)``,
    ``tanh' = 1 - tanh^2``) on the stored activations, which the approximations meet to 1e-6.
    """
    H = c.shape[-1]
    a = act.to(c.dtype)
    i, f, g, o = a[..., :H], a[..., H : 2 * H], a[..., 2 * H : 3 * H], a[..., 3 * H :]
    dh = dh_rec.to(c.dtype)
    for k in range(dy.shape[-1]):
        dh = dh + dy[..., k : k + 1] * head_wT[:, k : k + 1, :]
    tc = _activations(fast, c)[1](c)
    dcc = dc + dh * o * (1.0 - tc * tc)
    dg = [
        dcc * g * i * (1.0 - i),
        dcc * c_prev * f * (1.0 - f),
        dcc * i * (1.0 - g * g),
        dh * tc * o * (1.0 - o),
    ]
    dg_all = torch.stack(dg, dim=-2).flatten(-2)
    dg_out.copy_(dg_all)
    dg_copy.copy_(dg_all)
    dc.copy_(dcc * f)


class CellKernels:
    """The elementwise cell kernels, eager or compiled with ``torch.compile``.

    Each kernel writes its results into buffers given by the caller (views of the recurrence's
    buffers), so a compiled kernel stores straight into them, with no copy after it.
    Compiled kernels are built once per process and shared by every ensemble. If compilation
    fails (no C++ compiler, an unsupported back end) the kernels fall back to eager with one
    warning, so a model always runs.

    Args:
        compile: Compile the kernels with ``torch.compile``.
        fast_math: In compiled kernels with fp32 gate math, use :func:`fast_sigmoid` and
            :func:`fast_tanh` (within 4e-7 of torch's, about 3x cheaper per step than the
            Sleef functions Inductor calls). Eager kernels always use torch's functions: a
            rational function as separate eager ops would be slower than one ``torch.tanh``.
    """

    _compiled: ClassVar[dict[tuple[str, bool], Callable[..., Any]]] = {}
    _failed = False
    _eager: ClassVar[dict[str, Callable[..., Any]]] = {
        "forward": _cell_forward,
        "infer": _cell_infer,
        "infer_h32": _cell_infer_h32,
        "backward": _cell_backward,
    }

    def __init__(self, compile: bool, fast_math: bool = True) -> None:
        self.compile = compile and not CellKernels._failed
        self.fast_math = fast_math

    def _get(self, name: str) -> Callable[..., Any]:
        if not self.compile or CellKernels._failed:
            return self._eager[name]
        key = (name, self.fast_math)
        if key not in CellKernels._compiled:  # compiled on first use: a few seconds each
            # dynamic=None: compiled for the first shapes seen, recompiled once with the batch
            # dimension symbolic when it changes. The hidden size stays a constant: with it
            # symbolic (dynamic=True) Inductor no longer fuses the step into one loop.
            # The kernel function itself is compiled, with ``fast`` bound after: a compiled
            # ``functools.partial`` runs through one wrapper shared by every kernel, whose
            # recompilation budget (8) the four kernels' shape variants then exhausted, and
            # past it Dynamo silently runs the kernel eagerly (seen in training runs).
            compiled = torch.compile(self._eager[name], dynamic=None)
            CellKernels._compiled[key] = functools.partial(compiled, fast=self.fast_math)
        return CellKernels._compiled[key]

    def __call__(self, name: str, *args: Tensor) -> Any:
        """Run kernel ``name`` (``"forward"``, ``"infer"``, ``"infer_h32"`` or ``"backward"``)."""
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
    """Reused scratch buffers: flat storages by dtype and device, viewed in any smaller shape.

    The recurrence's buffers are tens to hundreds of MB (training: the activations of all
    steps). Allocations that large are fresh ``mmap`` pages every time, and first-touch page
    faults cost more than the arithmetic that fills them (measured: a 68 MB fp32 copy at
    2 GB/s). A buffer is taken with :meth:`get` and handed back with :meth:`put` once nothing
    reads it any more (after the backward pass for training buffers); a buffer never handed
    back is simply freed by Python, so reuse is an optimisation, never a requirement.

    Any free storage large enough serves a request (the smallest such): batches whose size
    changes from call to call (the last chunk of a prediction, the curriculum's batch as
    trajectories end) reuse the buffers of the full-size chunks instead of faulting in fresh
    pages for every new size.
    """

    def __init__(self, keep: int = 8) -> None:
        self.keep = keep
        self._free: dict[tuple[torch.dtype, torch.device], list[Tensor]] = {}

    def get(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
        n = 1
        for d in shape:
            n *= d
        free = self._free.get((dtype, torch.device(device)))
        if free:
            fits = [k for k, f in enumerate(free) if f.numel() >= n]
            if fits:
                flat = free.pop(min(fits, key=lambda k: free[k].numel()))
                return flat[:n].view(shape)
        return torch.empty(n, dtype=dtype, device=device).view(shape)

    def put(self, *tensors: Tensor) -> None:
        for t in tensors:
            flat = t if t._base is None else t._base  # the storage a get() viewed
            if flat.dim() != 1 or not flat.is_contiguous():
                continue  # not one of ours: let Python free it
            free = self._free.setdefault((flat.dtype, flat.device), [])
            if any(f.data_ptr() == flat.data_ptr() for f in free):
                continue
            free.append(flat)
            if len(free) > self.keep:
                del free[min(range(len(free)), key=lambda k: free[k].numel())]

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


def _operand_buffer(xx: Tensor, H: int, dtype: torch.dtype, acc: torch.dtype) -> Tensor:
    """The stacked operand ``A`` ``(D, T + 1, n, K)`` for training: input features of every step, ``h_{-1} = 0``.

    A pooled buffer, member-major, so that the backward pass reads all ``T + 1`` blocks of a
    member as one contiguous ``((T + 1) n, K)`` matrix. Inference builds its own, time-major
    (:func:`_infer_operand`), so that each step's operand ``A[:, t]`` is contiguous.
    """
    D, T, n, n_in = xx.shape
    split = _split(dtype, acc)
    K = _width(H, n_in, split)
    A = POOL.get((D, T + 1, n, K), dtype, xx.device)
    A[:, 0, :, :H] = 0
    A[:, T, :, H:] = 0  # only read by the weight gradient, against zero gradients
    A[:, :T, :, H:] = _input_columns(xx, K - H, dtype, acc)
    return A


def _input_columns(x: Tensor, width: int, dtype: torch.dtype, acc: torch.dtype) -> Tensor:
    """The input part ``[x, 1]`` of the stacked operand (hi/lo split in bf16), zero-padded to ``width``.

    ``x`` is ``(..., I)``; the result ``(..., width)`` in ``dtype``.
    """
    xa = x.detach().to(acc)
    one = torch.ones((), dtype=dtype, device=x.device).expand(*x.shape[:-1], 1)
    if _split(dtype, acc):
        x_hi, x_lo = _hi_lo(xa, dtype)
        parts = [x_hi, x_lo, x_hi, one, one]
    else:
        parts = [xa.to(dtype), one]
    used = sum(p.shape[-1] for p in parts)
    if used < width:
        parts.append(one.new_zeros(*x.shape[:-1], width - used))
    return torch.cat(parts, dim=-1)


def _infer_operand(x: Tensor, D: int, H: int, dtype: torch.dtype, acc: torch.dtype) -> Tensor:
    """:func:`_operand_buffer` (time-major) for inference, straight from the inputs ``x``.

    The input features of a direction are the same for every member when ``x`` is shared
    (``(1, T, n, I)``, as in prediction): they are converted once per direction and broadcast
    into the members' blocks of ``A``, instead of being expanded to all ``D`` directions first
    (one copy of ``D`` blocks, then the casts and the concatenation over all of them). The
    last step's input block, which only the weight gradient reads, is left unset.
    """
    _, T, n, n_in = x.shape
    K = _width(H, n_in, _split(dtype, acc))
    A = POOL.get((T + 1, D, n, K), dtype, x.device).transpose(0, 1)
    A[:, 0, :, :H] = 0
    pairs = torch.stack([x, x.flip(1)], dim=1)  # (E_in, 2, T, n, I), E_in = 1 or E
    columns = _input_columns(pairs, K - H, dtype, acc)
    A.unflatten(0, (D // 2, 2))[:, :, :T, :, H:] = columns  # broadcast over the members
    return A


def _directions(x: Tensor, D: int) -> Tensor:
    """``(D, T, n, I)`` inputs of the ``D = 2 E`` directions: the backward ones time-reversed."""
    E = D // 2
    _, T, n, n_in = x.shape
    xx = torch.stack([x, x.flip(1)], dim=1)  # (E or 1, 2, T, n, I)
    return xx.expand(E, 2, T, n, n_in).reshape(D, T, n, n_in)


def stacked_weight(w_ih: Tensor, w_hh: Tensor, bias: Tensor, dtype: torch.dtype) -> Tensor:
    """The stacked matmul weight ``[W_hh^T; W_ih^T; b]`` ``(D, K, 4H)`` (computed once per prediction)."""
    return _stacked_weight(w_ih, w_hh, bias, dtype, _acc_dtype(w_ih))


def _infer(
    x: Tensor, W: Tensor, H: int, dtype: torch.dtype, kernels: CellKernels, head_w: Tensor | None
) -> Tensor:
    """Inference over the inputs ``x`` (as in :func:`bilstm_head`): the head's outputs, or the states.

    Returns ``(T, D, n, C)`` fp32 head outputs when ``head_w`` is given (the head reads the fp32
    ``h`` before it is rounded to ``dtype``; no states are stored), else the states ``(T, D, n,
    H)`` in ``dtype``.
    """
    D = W.shape[0]
    _, T, n, _ = x.shape
    acc = _acc_dtype(x)
    A = _infer_operand(x, D, H, dtype, acc)
    g = POOL.get((D, n, 4 * H), dtype, x.device)
    c = POOL.get((D, n, H), acc, x.device).zero_()
    if head_w is None:
        for t in range(T):
            torch.bmm(A[:, t], W, out=g)
            kernels("infer", g, c, A[:, t + 1, :, :H])
        POOL.put(g, c)
        return A[:, 1:, :, :H].transpose(0, 1)  # a view of a buffer never handed back
    h32 = POOL.get((D, n, H), acc, x.device)
    yT = x.new_empty(T, D, head_w.shape[-1], n, dtype=acc)
    hwT = head_w.detach().to(acc).transpose(1, 2).contiguous()  # (D, C, H)
    for t in range(T):
        torch.bmm(A[:, t], W, out=g)
        kernels("infer_h32", g, c, A[:, t + 1, :, :H], h32)
        # The head as its own small fp32 bmm: fused into the compiled cell kernel, it made
        # Inductor split the step into several loops, costing more than this extra pass.
        # Computed transposed, (C, H) @ h^T, so that the n samples are the matmul's wide
        # output dimension: h @ (H, C), with an output only C = 4 wide, ran about 1.5x slower.
        torch.bmm(hwT, h32.transpose(1, 2), out=yT[t])
    POOL.put(A, g, h32, c)
    return yT.transpose(-1, -2)


class _RecurrenceHead(torch.autograd.Function):
    """The recurrence and the per-direction linear head, with a hand-written backward through time.

    Forward: per step one ``bmm`` for the gates, the fused cell kernel (which also writes the
    fp32 ``h``) and the head's small fp32 ``bmm``; the states are never returned, only the
    head's ``C`` outputs, so no ``(T, D, n, H)`` tensor is copied or converted for the head.

    Backward: the head's gradient ``dh_t = dy_t W_head^T`` is ``C`` multiply-adds per element
    inside the backward cell kernel (as a ``bmm`` with contraction 4 it cost more than all the
    other matmuls together). One ``bmm`` per step gives ``dh_{t-1}``, and one ``bmm`` over all
    steps gives the gradients of the stacked weight and of the head together: ``dGY`` holds the
    gate gradients of step ``t`` in row block ``t`` and ``dy_{t-1}`` in the extra columns of row
    block ``t``, so ``A^T dGY`` pairs ``[h_{t-1}, x_t, 1]`` with the gates of step ``t`` and
    ``h_{t-1}`` with its head output.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        xx: Tensor,
        w_ih: Tensor,
        w_hh: Tensor,
        bias: Tensor,
        head_w: Tensor,
        dtype: torch.dtype,
        kernels: CellKernels,
    ) -> Tensor:
        D, T, n, _ = xx.shape
        H = w_hh.shape[-1]
        acc = _acc_dtype(xx)
        W = stacked_weight(w_ih, w_hh, bias, dtype)
        A = _operand_buffer(xx, H, dtype, acc)
        g = POOL.get((D, n, 4 * H), dtype, xx.device)
        h32 = POOL.get((D, n, H), acc, xx.device)
        # Activations in [-1, 1] kept for the backward pass: in the compute dtype when that is
        # bf16 (they are read once, by a backward whose matmuls are bf16 anyway).
        act = POOL.get((T, D, n, 4 * H), dtype if _split(dtype, acc) else acc, xx.device)
        cbuf = POOL.get((T + 1, D, n, H), acc, xx.device)
        cbuf[0] = 0
        y = xx.new_empty(T, D, n, head_w.shape[-1], dtype=acc)
        hw = head_w.detach().to(acc)
        for t in range(T):
            torch.bmm(A[:, t], W, out=g)
            kernels("forward", g, cbuf[t], A[:, t + 1, :, :H], cbuf[t + 1], act[t], h32)
            torch.bmm(h32, hw, out=y[t])
        POOL.put(g, h32)
        ctx.save_for_backward(w_ih, w_hh, head_w)
        ctx.A, ctx.act, ctx.cbuf = A, act, cbuf
        # The buffers go back to the pool when the graph is freed (not after backward:
        # retain_graph, and gradcheck, run backward more than once).
        weakref.finalize(ctx, POOL.put, A, act, cbuf)
        ctx.dtype, ctx.kernels, ctx.x_dtype = dtype, kernels, xx.dtype
        return y

    @staticmethod
    def backward(ctx: Any, dy: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        w_ih, w_hh, head_w = ctx.saved_tensors
        A, act, cbuf, dtype, kernels = ctx.A, ctx.act, ctx.cbuf, ctx.dtype, ctx.kernels
        T, D, n, H4 = act.shape
        H, C, n_in, K = H4 // 4, head_w.shape[-1], w_ih.shape[-1], A.shape[-1]
        acc = cbuf.dtype
        dy = dy.to(acc).contiguous()
        N = -(-(H4 + C) // _K_ALIGN) * _K_ALIGN
        dGY = POOL.get((D, T + 1, n, N), dtype, act.device)
        dGY[:, T, :, :H4] = 0
        dGY[:, 0, :, H4:] = 0
        dGY[:, 1:, :, H4 : H4 + C] = dy.transpose(0, 1)
        dGY[:, 1:, :, H4 + C :] = 0
        hwT = head_w.detach().to(acc).transpose(1, 2).contiguous()  # (D, C, H)
        Wh = w_hh.detach().to(dtype)  # (D, 4H, H): dgates @ W_hh gives dh_{t-1}
        dg = POOL.get((D, n, H4), dtype, act.device)  # contiguous copy of the step's gates for the bmm
        dh_rec = act.new_zeros(D, n, H, dtype=dtype)
        dc = cbuf.new_zeros(D, n, H)
        for t in reversed(range(T)):
            kernels("backward", dy[t], hwT, dh_rec, dc, act[t], cbuf[t + 1], cbuf[t], dGY[:, t, :, :H4], dg)
            if t > 0:
                torch.bmm(dg, Wh, out=dh_rec)
        dx = None
        if ctx.needs_input_grad[0]:
            dG = dGY[:, :T, :, :H4].reshape(D, T * n, H4).to(w_ih.dtype)
            dx = torch.bmm(dG, w_ih).view(D, T, n, n_in).to(ctx.x_dtype)
        if not any(ctx.needs_input_grad[1:5]):
            # Gradients of the inputs only (MPC through a frozen model): no weight gradient.
            POOL.put(dGY, dg)
            return dx, None, None, None, None, None, None
        # A^T copied into a contiguous buffer first: the matmul on the transposed view ran 1.4x
        # slower than copy plus matmul (oneDNN, bf16, this shape).
        At = POOL.get((D, K, (T + 1) * n), dtype, act.device)
        At.copy_(A.view(D, (T + 1) * n, K).transpose(1, 2))
        dWY = torch.bmm(At, dGY.view(D, (T + 1) * n, N)).to(w_hh.dtype)
        d_whh = dWY[:, :H, :H4].transpose(1, 2)
        if _split(dtype, acc):
            d_wih = dWY[:, H : H + n_in, :H4] + dWY[:, H + n_in : H + 2 * n_in, :H4]
            d_b = dWY[:, H + 3 * n_in, :H4]
        else:
            d_wih = dWY[:, H : H + n_in, :H4]
            d_b = dWY[:, H + n_in, :H4]
        d_head = dWY[:, :H, H4 : H4 + C].to(head_w.dtype)
        POOL.put(dGY, dg, At)
        return dx, d_wih.transpose(1, 2).to(w_ih.dtype), d_whh, d_b, d_head, None, None


def bilstm_head(
    x: Tensor,
    w_ih: Tensor,
    w_hh: Tensor,
    bias: Tensor,
    head_w: Tensor,
    dtype: torch.dtype,
    kernels: CellKernels,
    W: Tensor | None = None,
) -> Tensor:
    """Bidirectional LSTMs of ``E`` members over ``T`` steps and a per-direction linear head, in one pass.

    Differentiable (through :class:`_RecurrenceHead`) when gradients are enabled and any weight or
    input requires them; otherwise the inference loop, which stores no states.

    Args:
        x: Inputs ``(E, T, n, I)`` (each member its own batch) or ``(1, T, n, I)`` (one batch
            shared by all members), time-major.
        w_ih: ``(2E, 4H, I)``: pair ``2e`` forward, ``2e + 1`` backward direction of member ``e``.
        w_hh: ``(2E, 4H, H)``.
        bias: ``(2E, 4H)``, PyTorch's ``b_ih + b_hh``.
        head_w: ``(2E, H, C)``: ``y = h @ head_w`` per direction (no bias).
        dtype: Compute dtype of the stacked matmul (``torch.bfloat16`` or ``torch.float32``).
        kernels: The elementwise cell kernels.
        W: :func:`stacked_weight` of the weights, if already built (inference only).

    Returns:
        ``(2E, T, n, C)`` fp32 (float64 for float64 inputs) in processing order: ``out[2e + 1, t]``
        belongs to keypoint ``T - 1 - t``. The head reads the fp32 ``h``, before it is rounded
        to ``dtype``.
    """
    D = w_ih.shape[0]
    if torch.is_grad_enabled() and any(t.requires_grad for t in (x, w_ih, w_hh, bias, head_w)):
        y = _RecurrenceHead.apply(_directions(x, D), w_ih, w_hh, bias, head_w, dtype, kernels)
    else:
        if W is None:
            W = stacked_weight(w_ih, w_hh, bias, dtype)
        y = _infer(x, W, w_hh.shape[-1], dtype, kernels, head_w)
    return y.transpose(0, 1)


@torch.no_grad()
def bilstm(
    x: Tensor, w_ih: Tensor, w_hh: Tensor, bias: Tensor, dtype: torch.dtype, kernels: CellKernels
) -> Tensor:
    """The hidden states of :func:`bilstm_head`'s LSTMs, in keypoint order (inference only, no gradient).

    Args:
        x: Inputs, as in :func:`bilstm_head`.
        w_ih: As in :func:`bilstm_head`.
        w_hh: As in :func:`bilstm_head`.
        bias: As in :func:`bilstm_head`.
        dtype: Compute dtype of the stacked matmul.
        kernels: The elementwise cell kernels.

    Returns:
        ``(T, 2E, n, H)`` in ``dtype``: ``out[t, 2e + 1]`` is the backward direction's state at
        keypoint ``t``.
    """
    D = w_ih.shape[0]
    E = D // 2
    T = x.shape[1]
    Hs = _infer(x, stacked_weight(w_ih, w_hh, bias, dtype), w_hh.shape[-1], dtype, kernels, None)
    Hs = Hs.reshape(T, E, 2, Hs.shape[2], -1)
    return torch.stack([Hs[:, :, 0], Hs[:, :, 1].flip(0)], dim=2).view(T, D, Hs.shape[3], -1)
