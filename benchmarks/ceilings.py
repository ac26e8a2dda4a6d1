"""The ceilings the benchmarks measure themselves against, on the machine they run on.

A speed-up over a naive baseline says little when both sit near what the hardware can do (on a
CPU without bf16 units naive torch is already near the fp32 matmul rate), so each benchmark
also measures, in the same run, the rate that bounds its workload and prints ``efficiency`` =
achieved / ceiling:

* :func:`bmm_rate`: GFLOP/s of ``torch.bmm`` on the exact operand shapes and dtype a workload
  multiplies (the Bi-LSTM's per-step ``(D, n, K) @ (D, K, 4H)``, an MLP layer's ``(n, k) @ (k,
  m)``), best of several rounds. A workload's FLOPs divided by its time, over this rate, is the
  share of the matmul's own speed it reaches; elementwise kernels, Python and data movement
  are what lowers it.
* :func:`read_bandwidth`: GB/s of one summing pass over a large array in memory, the ceiling
  of workloads that stream data rather than compute on it (loading a dataset).

:func:`machine` is the CPU record every benchmark's JSON carries: model, cores, the matrix
features that decide these rates (AMX, AVX512-BF16, AVX-512, AVX2, FMA), torch's own view of
the vector ISA, and the thread count.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from dlotk.provenance import cpu


def machine() -> dict[str, Any]:
    """The CPU (model, cores, matrix features), torch's vector ISA and thread count."""
    info = cpu()
    return {
        "cpu_model": info["model"],
        "cpu_cores": info["cores"],
        "cpu_features": info["features"],
        "torch_cpu_capability": str(torch.backends.cpu.get_cpu_capability()),
        "torch_threads": torch.get_num_threads(),
    }


def best_rate(fn: Callable[[], None], seconds: float, rounds: int) -> float:
    """The best calls per second of ``fn`` over ``rounds`` rounds of at least ``seconds`` each."""
    best = 0.0
    for _ in range(rounds):
        n, t0 = 0, time.perf_counter()
        while n < 2 or time.perf_counter() - t0 < seconds:
            fn()
            n += 1
        best = max(best, n / (time.perf_counter() - t0))
    return best


def bmm_rate(
    batch: int,
    m: int,
    k: int,
    n: int,
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
    seconds: float = 0.5,
    rounds: int = 3,
) -> float:
    """GFLOP/s of ``torch.bmm`` of ``(batch, m, k) @ (batch, k, n)`` in ``dtype``, output preallocated.

    ``batch = 0`` times a plain ``torch.mm`` of ``(m, k) @ (k, n)``. The operands are random and
    reused, as a workload's weights are; the output is written in place, as the Bi-LSTM's is.
    """
    dev = torch.device(device)
    g = torch.Generator().manual_seed(0)
    lead = (batch,) if batch else ()
    a = torch.randn(*lead, m, k, generator=g).to(dev, dtype)
    b = torch.randn(*lead, k, n, generator=g).to(dev, dtype)
    out = torch.empty(*lead, m, n, dtype=dtype, device=dev)
    op = torch.bmm if batch else torch.mm

    def call() -> None:
        op(a, b, out=out)
        if dev.type == "cuda":
            torch.cuda.synchronize()

    call()
    flops = 2.0 * max(batch, 1) * m * k * n
    rate = best_rate(call, seconds, rounds) * flops / 1e9
    if 1 in (k, n):
        # A product with a width-1 side is a dot product per row (n = 1) or an outer product
        # (k = 1), where the matmul kernels are slow (2-3 GFLOP/s at 2 x 256 x 256 -> 1 on Zen 3)
        # and dlotk's SAC uses the elementwise form; the ceiling is the faster of the two.
        bt = b.transpose(-1, -2)

        def elementwise() -> None:
            torch.linalg.vecdot(a, bt) if n == 1 else torch.mul(a, b, out=out)
            if dev.type == "cuda":
                torch.cuda.synchronize()

        elementwise()
        rate = max(rate, best_rate(elementwise, seconds, rounds) * flops / 1e9)
    return rate


def read_bandwidth(nbytes: int = 256 << 20, rounds: int = 5) -> float:
    """GB/s of one pass summing ``nbytes`` of float64 already in memory, best round (a read-only stream)."""
    a = np.ones(nbytes // 8, dtype=np.float64)
    a.sum()
    best = 0.0
    for _ in range(rounds):
        t0 = time.perf_counter()
        a.sum()
        best = max(best, a.nbytes / (time.perf_counter() - t0))
    return best / 1e9


def scaled(shapes: list[MatmulShape], factor: float) -> list[MatmulShape]:
    """``shapes`` with every count multiplied by ``factor``."""
    return [(count * factor, *rest) for count, *rest in shapes]  # type: ignore[misc]


def efficiency(achieved: float, ceiling: float) -> float:
    """``achieved / ceiling``, rounded to 3 digits (nan when the ceiling is not positive)."""
    return round(achieved / ceiling, 3) if ceiling > 0 else float("nan")


MatmulShape = tuple[float, int, int, int, int]
"""``(count, batch, m, k, n)``: ``count`` calls of ``bmm`` of ``(batch, m, k) @ (batch, k, n)`` (``batch`` 0: ``mm``).

``count`` may be fractional: a workload whose batch shrinks (trajectories that end) is counted
as that many calls of its full-size shape, at the full shape's rate (which is the higher one, so
the ceiling errs high and the efficiency low).
"""


def matmul_ceiling(
    shapes: list[MatmulShape],
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
    seconds: float = 0.5,
    rounds: int = 3,
) -> dict[str, float]:
    """The time a workload's matmuls alone would take, each shape at its own measured rate.

    Returns ``flops`` (the matmuls' total), ``seconds`` (their time at the measured rates) and
    ``gflops`` (``flops / seconds``, the workload's ceiling rate). A workload's efficiency is
    then ``seconds`` over its own measured time: the share of its time the matmuls would need
    if nothing else cost anything.
    """
    rates: dict[tuple[int, int, int, int], float] = {}
    flops = ideal = 0.0
    for count, batch, m, k, n in shapes:
        key = (batch, m, k, n)
        if key not in rates:
            rates[key] = bmm_rate(batch, m, k, n, dtype, device, seconds, rounds)
        f = count * 2.0 * max(batch, 1) * m * k * n
        flops += f
        ideal += f / (rates[key] * 1e9)
    return {"flops": flops, "seconds": ideal, "gflops": flops / ideal / 1e9 if ideal > 0 else 0.0}


def bilstm_predict_shapes(
    n: int, chunk: int, pairs: int, k: int, hidden: int, steps: int = 13, outputs: int = 4
) -> list[MatmulShape]:
    """The matmuls of one :meth:`~dlotk.models.Ensemble.predict` of ``n`` states (:mod:`dlotk.models.lstm`).

    Per chunk of ``chunk`` states and per step: the gate ``bmm`` over the ``pairs`` (member,
    direction) pairs, ``(pairs, c, K) @ (pairs, K, 4H)``, and the head's ``(pairs, C, H) @
    (pairs, H, c)``.
    """
    full, rest = divmod(n, chunk)
    out: list[MatmulShape] = []
    for count, c in ((full, chunk), (1 if rest else 0, rest)):
        if count:
            out += [(count * steps, pairs, c, k, 4 * hidden), (count * steps, pairs, outputs, hidden, c)]
    return out


def bilstm_train_shapes(
    n: int, pairs: int, k: int, hidden: int, steps: int = 13, outputs: int = 4
) -> list[MatmulShape]:
    """The matmuls of one training step (forward and backward) of ``pairs`` directions over ``n`` samples each.

    Forward per step: gates ``(n, K) @ (K, 4H)`` and head ``(n, H) @ (H, C)``; backward: per step
    but the first ``dh = dgates @ W_hh``, ``(n, 4H) @ (4H, H)``, and once the weight gradient of
    the stacked weight and the head, ``(K, (T+1) n) @ ((T+1) n, N)`` with ``N = 4H + C`` rounded
    up to 32.
    """
    n_out = -(-(4 * hidden + outputs) // 32) * 32
    return [
        (steps, pairs, n, k, 4 * hidden),
        (steps, pairs, n, hidden, outputs),
        (steps - 1, pairs, n, 4 * hidden, hidden),
        (1, pairs, k, (steps + 1) * n, n_out),
    ]


def bilstm_input_grad_shapes(
    n: int, pairs: int, k: int, hidden: int, n_in: int = 8, steps: int = 13, outputs: int = 4
) -> list[MatmulShape]:
    """The matmuls of one forward and input-gradient backward (frozen weights, as MPC's) over ``n`` samples.

    Forward as in training (gates and head per step); backward: per step but the first ``dh =
    dgates @ W_hh`` and once ``dx = dgates @ W_ih`` over all steps; no weight gradient.
    """
    return [
        (steps, pairs, n, k, 4 * hidden),
        (steps, pairs, n, hidden, outputs),
        (steps - 1, pairs, n, 4 * hidden, hidden),
        (1, pairs, steps * n, 4 * hidden, n_in),
    ]


def mlp_shapes(n: int, widths: list[int], backward: bool) -> list[MatmulShape]:
    """The matmuls of an MLP with layer ``widths`` (input first) over ``n`` rows; with ``backward``, its two gradient matmuls per layer too."""
    out: list[MatmulShape] = []
    for a, b in itertools.pairwise(widths):
        out.append((1, 0, n, a, b))
        if backward:
            out += [(1, 0, n, b, a), (1, 0, a, n, b)]
    return out
