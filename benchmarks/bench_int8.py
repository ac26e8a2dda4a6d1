"""Is int8 worth it for the self-curriculum's imagined evaluation on this CPU? (issue 20 item 2)

Run: ``python benchmarks/bench_int8.py [--candidates 1000] [--threads 1]``.

The question is whether the curriculum's inference-only ensemble passes could use int8 where
the CPU has no bf16 units (Zen 3: AVX2 and FMA). PyTorch's one fast int8 CPU matmul is
fbgemm's dynamic quantized linear (``torch.ops.quantized.linear_dynamic``; ``torch._int_mm``
falls back to a reference loop on the CPU, about 60x slower than an fp32 matmul here). The
variant measured is the one that keeps the most accuracy: only the recurrence ``h @ W_hh^T``
(256 of the 265 contraction rows) in int8, its weights quantized per output channel, ``h``
quantized per tensor at each step (``reduce_range``: 7-bit activations, which fbgemm needs on
CPUs without VNNI so that its int16 pair sums cannot saturate); the input projection, the bias,
the cell and the head stay fp32. Both runs evaluate the same candidates with the shipped
policy and dynamics model (``datasets/policies/``), so trajectories end as they would in
training.

Printed, the last line JSON: both evaluations' seconds (best of ``--repeats``), the speed-up,
the kernel ceiling (int8 ``linear_dynamic`` against an fp32 ``bmm`` at one step's shape: the
most int8 could give the recurrence) and ``efficiency`` (the speed-up achieved over that kernel
speed-up: how much of what int8 offers the whole evaluation keeps), and the accuracy issue 20 asks of a precision: the goals chosen (the
same as fp32's on a fixed seed?) and ``e_min`` within 0.5 mm. ``torch.ao``'s quantized tensor
creation is deprecated in PyTorch 2.13, a further reason not to build on it unless it pays.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ceilings import best_rate, bmm_rate, efficiency, machine
from dlotk.models import Ensemble, lstm
from dlotk.rl.curriculum import CurriculumConfig, imagined_evaluation, sac_policy, select_goals
from dlotk.rl.sac import load_policy
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import straight_pose
from dlotk.sim.shapes import straight_shape

ROOT = Path(__file__).resolve().parent.parent
POLICIES = ROOT / "datasets" / "policies"


def _pack(W: torch.Tensor) -> list[Any]:
    """fbgemm's packed int8 ``W_hh`` of each direction, quantized per output channel."""
    D, _, H4 = W.shape
    H = H4 // 4
    packs = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the deprecation notice of quantized tensors
        for d in range(D):
            w = W[d, :H].t().contiguous()  # (4H, H)
            scale = (w.abs().amax(1).clamp(min=1e-12) / 127.0).double()
            q = torch.quantize_per_channel(w, scale, torch.zeros(H4, dtype=torch.long), 0, torch.qint8)
            packs.append(torch.ops.quantized.linear_prepack(q, None))
    return packs


class Int8Recurrence:
    """A drop-in for :func:`dlotk.models.lstm._infer` (head outputs) with ``h @ W_hh^T`` in int8."""

    def __init__(self) -> None:
        self._packs: dict[int, list[Any]] = {}  # packed once per stacked weight, not per chunk

    def __call__(
        self, x: torch.Tensor, W: torch.Tensor, H: int, dtype: torch.dtype, kernels: Any, head_w: Any
    ) -> torch.Tensor:
        key = W.data_ptr()
        if key not in self._packs:
            self._packs = {key: _pack(W)}
        packs = self._packs[key]
        D = W.shape[0]
        _, T, n, _ = x.shape
        acc = torch.float32
        A = lstm._infer_operand(x, D, H, dtype, acc)
        g = torch.empty(D, n, 4 * H)
        c = torch.zeros(D, n, H)
        h32 = torch.zeros(D, n, H)
        hwT = head_w.detach().to(acc).transpose(1, 2).contiguous()
        Wx = W[:, H:].contiguous()  # input features, bias and padding rows: fp32
        yT = x.new_empty(T, D, head_w.shape[-1], n, dtype=acc)
        for t in range(T):
            torch.bmm(A[:, t, :, H:], Wx, out=g)
            if t > 0:  # h_{-1} = 0
                for d in range(D):
                    g[d] += torch.ops.quantized.linear_dynamic(h32[d], packs[d], True)
            kernels("infer_h32", g, c, A[:, t + 1, :, :H], h32)
            torch.bmm(hwT, h32.transpose(1, 2), out=yT[t])
        return yT.transpose(-1, -2)


def _candidates(M: int, length: float, rng: np.random.Generator) -> np.ndarray:
    """Straight shapes bent by a random parabola and shifted (as bench_curriculum's)."""
    X = straight_shape(length)
    s = np.linspace(-1.0, 1.0, len(X))
    out = np.repeat(X[None], M, axis=0)
    out[..., 1] += rng.uniform(-0.12, 0.12, (M, 1)) * (1 - s**2)[None]
    return out + rng.uniform(-0.06, 0.06, (M, 1, 2))


def _kernel_ceiling(n: int, H: int) -> dict[str, float]:
    """GFLOP/s of one step's recurrent matmul ``(n, H) @ (H, 4H)``: fp32 ``bmm`` and int8 ``linear_dynamic``."""
    W = torch.randn(1, H + 32, 4 * H) / H**0.5
    packs = _pack(W)
    h = torch.rand(n, H) * 2 - 1
    flops = 2.0 * n * H * 4 * H
    int8 = best_rate(lambda: torch.ops.quantized.linear_dynamic(h, packs[0], True), 0.3, 5) * flops / 1e9
    fp32 = bmm_rate(0, n, H, 4 * H, torch.float32, "cpu")
    return {"int8_gflops": int8, "fp32_gflops": fp32}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--candidates", type=int, default=1000, help="M (the long runs' 1000)")
    p.add_argument("--rollouts", type=int, default=5, help="K")
    p.add_argument("--horizon", type=int, default=20, help="imagined steps")
    p.add_argument("--band-upper", type=float, default=0.03, help="the band's upper end (m)")
    p.add_argument("--repeats", type=int, default=2, help="timed evaluations of each precision")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if "fbgemm" not in torch.backends.quantized.supported_engines:
        raise SystemExit("this torch build has no fbgemm engine: int8 is not available here")
    torch.manual_seed(0)
    env = EnvConfig()
    model = Ensemble.load(POLICIES / "mpc_model.pt", device="cpu")
    agent, _ = load_policy(POLICIES / "two_stage_straight.pt")
    policy = sac_policy(agent)
    length = env.material.length
    cands = _candidates(args.candidates, length, np.random.default_rng(0))
    X0, r0 = straight_shape(length), straight_pose(length)
    cfg = CurriculumConfig(
        n_candidates=args.candidates,
        n_rollouts=args.rollouts,
        horizon=args.horizon,
        eps_upper=args.band_upper,
    )

    def evaluate() -> tuple[np.ndarray, np.ndarray, float]:
        best, out = np.inf, None
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            out = imagined_evaluation(
                model, policy, env, cands, X0, r0, args.rollouts, args.horizon, noise_seed=1
            )
            best = min(best, time.perf_counter() - t0)
        assert out is not None
        return out[0], out[1], best

    imagined_evaluation(model, policy, env, cands[:64], X0, r0, args.rollouts, 3, noise_seed=0)  # warm-up
    e32, s32, t32 = evaluate()
    fp32_infer, int8 = lstm._infer, Int8Recurrence()
    lstm._infer = int8  # type: ignore[assignment]
    try:
        imagined_evaluation(model, policy, env, cands[:64], X0, r0, args.rollouts, 3, noise_seed=0)
        e8, s8, t8 = evaluate()
    finally:
        lstm._infer = fp32_infer
    diff = np.abs(e8 - e32) * 1e3
    above = e32 > cfg.eps_rl
    band32 = (e32 > cfg.eps_rl) & (e32 < cfg.eps_upper)
    band8 = (e8 > cfg.eps_rl) & (e8 < cfg.eps_upper)
    chosen32 = select_goals(cands, e32, s32, cfg, np.random.default_rng(0)).chosen
    chosen8 = select_goals(cands, e8, s8, cfg, np.random.default_rng(0)).chosen

    H = model.config.hidden
    chunk = model.config.predict_chunk
    kern = _kernel_ceiling(chunk, H)
    result = {
        "fp32_s": round(t32, 2),
        "int8_s": round(t8, 2),
        "int8_speedup": round(t32 / t8, 2),
        "kernel_int8_gflops": round(kern["int8_gflops"], 1),
        "kernel_fp32_gflops": round(kern["fp32_gflops"], 1),
        "kernel_speedup": round(kern["int8_gflops"] / kern["fp32_gflops"], 2),
        "efficiency": efficiency(t32 / t8, kern["int8_gflops"] / kern["fp32_gflops"]),
        "e_min_max_diff_mm": round(float(diff.max()), 3),
        "e_min_p99_diff_mm": round(float(np.quantile(diff, 0.99)), 3),
        "e_min_mean_diff_mm": round(float(diff.mean()), 4),
        "e_min_max_diff_above_eps_rl_mm": round(float(diff[above].max()), 3) if above.any() else None,
        "in_band_fp32": int(band32.sum()),
        "in_band_disagree": int((band32 != band8).sum()),
        "chosen_equal": bool(np.array_equal(np.sort(chosen32), np.sort(chosen8))),
        "accuracy_ok": bool(diff.max() <= 0.5 and np.array_equal(np.sort(chosen32), np.sort(chosen8))),
        "candidates": args.candidates,
        "rollouts": args.rollouts,
        "horizon": args.horizon,
        "band_upper_m": args.band_upper,
        "threads": torch.get_num_threads(),
        **machine(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
