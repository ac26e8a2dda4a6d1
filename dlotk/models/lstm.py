"""A bidirectional LSTM whose weights carry a member dimension: every member and both directions in one pass.

Layout: the ``D = 2 E`` (member, direction) pairs are the batch dimension of every matmul, pair
``2 e`` the forward and ``2 e + 1`` the backward direction of member ``e``. The backward
direction reads its inputs time-reversed, so both directions run the same 13-step loop:

* the input projections of all 13 steps are one ``baddbmm`` (fp32: the input has 8 features, so
  it costs nothing next to the recurrence and stays exact);
* the recurrence is one ``bmm`` per step, ``h_{t-1} @ W_hh^T``, in the compute dtype (bf16 where
  the hardware has bf16 matmul units, else fp32);
* the gate nonlinearities and the cell update run in fp32 in one elementwise kernel per step
  (fused by ``torch.compile`` when enabled, since 5 to 15 separate eager elementwise passes over
  ``(D, n, 4H)`` would cost more than the bf16 matmul itself).

Training goes through :class:`_Recurrence`, a custom autograd function with a hand-written
backward pass through time: one ``bmm`` per step for ``dh``, then one ``bmm`` over all steps at
once for ``dW_hh``, instead of autograd's graph of about 15 small ops per step. bf16 is applied by
explicit casts of the recurrent matmul's operands rather than by ``torch.autocast``: autocast does
not reach into a custom function's backward, and explicit casts treat both passes alike.

Gate order is PyTorch's ``(i, f, g, o)`` and the bias is ``b_ih + b_hh``, so weights copy one to
one from and to ``torch.nn.LSTM``.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

logger = logging.getLogger(__name__)


def _gates(gx: Tensor, gh: Tensor, c: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Input, forget, cell and output gate activations from the pre-activations ``gx + gh``."""
    H = c.shape[-1]
    g = gx.to(c.dtype) + gh.to(c.dtype)
    return (
        torch.sigmoid(g[..., :H]),
        torch.sigmoid(g[..., H : 2 * H]),
        torch.tanh(g[..., 2 * H : 3 * H]),
        torch.sigmoid(g[..., 3 * H :]),
    )


def _cell_forward(gx: Tensor, gh: Tensor, c: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """One LSTM step from gate pre-activations ``gx + gh``; returns ``h``, ``c`` and the activations."""
    i, f, gg, o = _gates(gx, gh, c)
    c_new = f * c + i * gg
    h = o * torch.tanh(c_new)
    return h, c_new, torch.cat([i, f, gg, o], dim=-1)


def _cell_infer(gx: Tensor, gh: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`_cell_forward` without the activations (nothing is kept for a backward pass)."""
    i, f, gg, o = _gates(gx, gh, c)
    c_new = f * c + i * gg
    return o * torch.tanh(c_new), c_new


def _cell_backward(dh: Tensor, dc: Tensor, act: Tensor, c: Tensor, c_prev: Tensor) -> tuple[Tensor, Tensor]:
    """Gradients of one step: ``d(gate pre-activations)`` and ``dc_{t-1}``, from ``dh_t`` and ``dc_t``."""
    H = c.shape[-1]
    i, f, g, o = act[..., :H], act[..., H : 2 * H], act[..., 2 * H : 3 * H], act[..., 3 * H :]
    tc = torch.tanh(c)
    do = dh * tc
    dc = dc + dh * o * (1.0 - tc * tc)
    dgates = torch.cat(
        [dc * g * i * (1.0 - i), dc * c_prev * f * (1.0 - f), dc * i * (1.0 - g * g), do * o * (1.0 - o)],
        dim=-1,
    )
    return dgates, dc * f


class CellKernels:
    """The three elementwise kernels, eager or compiled with ``torch.compile``.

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
            "backward": _cell_backward,
        }

    def _get(self, name: str) -> Callable[..., Any]:
        if not self.compile or CellKernels._failed:
            return self._eager[name]
        if CellKernels._compiled is None:
            # dynamic=True: one kernel for every batch size (the last batch of an epoch, any
            # prediction batch); elementwise loops lose nothing by taking sizes as arguments.
            CellKernels._compiled = {k: torch.compile(v, dynamic=True) for k, v in self._eager.items()}
        return CellKernels._compiled[name]

    def __call__(self, name: str, *args: Tensor) -> Any:
        """Run kernel ``name`` (``"forward"``, ``"infer"`` or ``"backward"``)."""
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


def _run(G: Tensor, W_hh: Tensor, dtype: torch.dtype, kernels: CellKernels, keep: bool) -> tuple[Tensor, ...]:
    """The recurrence over ``T`` steps; returns ``hbuf`` (and ``act``, ``cbuf`` when ``keep``).

    Buffers are time-major, ``(T + 1, D, n, H)``, so that each step reads and writes one
    contiguous block (a strided batch would make ``bmm`` copy its operand every step).
    ``hbuf[t + 1]`` is ``h_t`` and ``hbuf[0]`` is zero, so ``hbuf[:-1]`` is ``h_{t-1}`` for
    every step at once; the same for ``cbuf`` and ``c``.
    """
    D, T, n, H4 = G.shape
    H = H4 // 4
    # Gate math in fp32 (float64 when the inputs are: gradient checks run in float64).
    acc = torch.float64 if G.dtype == torch.float64 else torch.float32
    W = W_hh.to(dtype).transpose(1, 2).contiguous()  # (D, H, 4H): h @ W_hh^T
    hbuf = G.new_zeros(T + 1, D, n, H, dtype=dtype)
    c = G.new_zeros(D, n, H, dtype=acc)
    act = G.new_empty(T, D, n, H4, dtype=acc) if keep else None
    cbuf = G.new_zeros(T + 1, D, n, H, dtype=acc) if keep else None
    for t in range(T):
        gh = torch.bmm(hbuf[t], W)
        if keep:
            assert act is not None and cbuf is not None
            h, c, a = kernels("forward", G[:, t], gh, c)
            act[t] = a
            cbuf[t + 1] = c
        else:
            h, c = kernels("infer", G[:, t], gh, c)
        hbuf[t + 1] = h
    if keep:
        assert act is not None and cbuf is not None
        return hbuf, act, cbuf
    return (hbuf,)


class _Recurrence(torch.autograd.Function):
    """LSTM recurrence with a hand-written backward pass through time (see the module docstring)."""

    @staticmethod
    def forward(ctx: Any, G: Tensor, W_hh: Tensor, dtype: torch.dtype, kernels: CellKernels) -> Tensor:
        hbuf, act, cbuf = _run(G, W_hh, dtype, kernels, keep=True)
        ctx.save_for_backward(W_hh)
        ctx.hbuf, ctx.act, ctx.cbuf = hbuf, act, cbuf
        ctx.dtype, ctx.kernels, ctx.g_dtype = dtype, kernels, G.dtype
        # A view of the buffer, not a copy; nothing writes to it afterwards.
        return hbuf[1:]

    @staticmethod
    def backward(ctx: Any, dHs: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        (W_hh,) = ctx.saved_tensors
        hbuf, act, cbuf, dtype, kernels = ctx.hbuf, ctx.act, ctx.cbuf, ctx.dtype, ctx.kernels
        T, D, n, H4 = act.shape
        H = H4 // 4
        W = W_hh.to(dtype)  # (D, 4H, H): dgates @ W_hh gives dh_{t-1}
        dHs = dHs.to(act.dtype)
        dG = act.new_empty(D, T, n, H4)
        dh_next = dHs.new_zeros(D, n, H)
        dc = dHs.new_zeros(D, n, H)
        for t in reversed(range(T)):
            dgates, dc = kernels("backward", dHs[t] + dh_next, dc, act[t], cbuf[t + 1], cbuf[t])
            dG[:, t] = dgates
            if t > 0:
                dh_next = torch.bmm(dgates.to(dtype), W).to(act.dtype)
        # dW_hh = sum_t dgates_t^T h_{t-1}: one bmm over all T * n rows (h_{-1} = 0 adds nothing).
        h_prev = hbuf[:-1].transpose(0, 1).reshape(D, T * n, H)
        dW = torch.bmm(dG.view(D, T * n, H4).transpose(1, 2).to(dtype), h_prev).to(W_hh.dtype)
        return dG.to(ctx.g_dtype), dW, None, None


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
        dtype: Compute dtype of the recurrent matmul (``torch.bfloat16`` or ``torch.float32``).
        kernels: The elementwise cell kernels.
        natural_order: Put the backward direction's states back in keypoint order. ``False``
            leaves them in processing order (``out[t, 2e + 1]`` belongs to keypoint ``T - 1 - t``),
            which saves a copy when a caller can flip something smaller (the ensemble flips its
            4-channel head output instead).

    Returns:
        Hidden states ``(T, 2E, n, H)`` (time-major, the layout the recurrence writes) in
        ``dtype``; with ``natural_order``, ``out[t, 2e + 1]`` is the backward direction's state at
        keypoint ``t``.
    """
    D = w_ih.shape[0]
    E = D // 2
    _, T, n, n_in = x.shape
    # Backward direction: reversed inputs, so both directions share one loop.
    xx = torch.stack([x, x.flip(1)], dim=1)  # (E or 1, 2, T, n, I)
    xx = xx.expand(E, 2, T, n, n_in).reshape(D, T * n, n_in)
    acc = torch.float64 if x.dtype == torch.float64 else torch.float32
    G = torch.baddbmm(bias.to(acc).unsqueeze(1), xx.to(acc), w_ih.to(acc).transpose(1, 2)).view(D, T, n, -1)
    if torch.is_grad_enabled() and (G.requires_grad or w_hh.requires_grad):
        Hs = _Recurrence.apply(G, w_hh, dtype, kernels)
    else:
        Hs = _run(G, w_hh, dtype, kernels, keep=False)[0][1:]
    if not natural_order:
        return Hs
    Hs = Hs.reshape(T, E, 2, n, -1)
    return torch.stack([Hs[:, :, 0], Hs[:, :, 1].flip(0)], dim=2).view(T, D, n, -1)
