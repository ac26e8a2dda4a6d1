"""Ensemble speed: dlotk's batched Bi-LSTM ensemble against a loop over torch.nn.LSTM members.

Run: ``python benchmarks/bench_ensemble.py [--rounds 3] [--threads 0] [--compile auto]``.

* predict: states per second through the 5 elites of a 7-member ensemble (hidden 256), one
  batch of 4096 states: ``Ensemble.predict_elites`` (normalisation, all elites in one pass,
  log-variance bounds, de-normalisation), against 5 fp32 ``nn.LSTM(8, 256, bidirectional)``
  + ``nn.Linear(512, 4)`` members called one after the other under ``no_grad`` on the same
  (already built) per-keypoint features.
* train: samples per second of one optimisation step of all 7 members (each its own batch of
  256): ``Ensemble.loss`` (Gaussian NLL, bound penalty), backward, AdamW step, against the
  same for 7 fp32 ``nn.LSTM`` + ``nn.Linear`` members in a loop (NLL, backward, one Adam step
  over all of them). The baseline uses PyTorch's fused CPU LSTM kernels (oneDNN).

This machine's speed drifts (shared cores), so the four are measured interleaved, round after
round, and each keeps its best round. The last line printed is a JSON object with
``predict_speedup`` (target >= 5) and ``train_speedup`` (target >= 3).

Against the machine's own ceiling (:mod:`ceilings`): the same run times ``torch.bmm`` on every
matmul shape the ensemble multiplies, in its compute dtype, and prints ``predict_efficiency``
and ``train_efficiency`` (the time those matmuls alone would take at their measured rates, over
the measured time; target >= 0.7) with the CPU model and matrix features.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import replace

import torch
from torch import nn

from ceilings import bilstm_predict_shapes, bilstm_train_shapes, efficiency, machine, matmul_ceiling
from dlotk.models import Ensemble, EnsembleConfig, gaussian_nll
from dlotk.models.lstm import stacked_weight


def _rate(fn: Callable[[], None], seconds: float) -> float:
    """Calls per second of ``fn`` over at least ``seconds`` (and at least two calls)."""
    n, t0 = 0, time.perf_counter()
    while n < 2 or time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


class Member(nn.Module):
    """One naive member: ``nn.LSTM`` over the 13 keypoints and a linear head (mean, raw log-variance)."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.lstm = nn.LSTM(8, hidden, bidirectional=True, batch_first=True)
        self.head = nn.Linear(2 * hidden, 4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.lstm(x)[0])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=3, help="interleaved measurement rounds")
    p.add_argument("--seconds", type=float, default=2.0, help="time per measurement per round")
    p.add_argument("--batch", type=int, default=4096, help="states per prediction batch")
    p.add_argument("--train-batch", type=int, default=256, help="samples per member per training step")
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: leave torch's default)")
    p.add_argument("--compile", choices=["auto", "true", "false"], default="auto")
    p.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto")
    p.add_argument("--device", default="auto")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    compile_opt = "auto" if args.compile == "auto" else args.compile == "true"
    model = Ensemble(
        EnsembleConfig(
            hidden=args.hidden,
            device=args.device,
            precision=args.precision,
            compile=compile_opt,  # type: ignore[arg-type]
        )
    )
    dev = model.device
    E, n_el, N, Bt = model.n_members, model.config.n_elites, args.batch, args.train_batch
    X = torch.randn(N, 13, 2, device=dev) * 0.1
    dr = torch.randn(N, 6, device=dev) * 0.01
    feats = torch.randn(N, 13, 8, device=dev)
    Xt = torch.randn(E, Bt, 13, 2, device=dev) * 0.1
    drt = torch.randn(E, Bt, 6, device=dev) * 0.01
    dXt = torch.randn(E, Bt, 13, 2, device=dev) * 0.01
    ft = torch.randn(E, Bt, 13, 8, device=dev)
    yt = torch.randn(E, Bt, 13, 2, device=dev)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    members = [Member(args.hidden).to(dev) for _ in range(E)]
    naive_opt = torch.optim.Adam([q for m in members for q in m.parameters()], lr=1e-4)

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize()

    def ours_predict() -> None:
        model.predict_elites(X, dr)
        sync()

    def naive_predict() -> None:
        with torch.no_grad():
            for m in members[:n_el]:
                m(feats)
        sync()

    def ours_train() -> None:
        loss, _ = model.loss(Xt, drt, dXt)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sync()

    def naive_train() -> None:
        naive_opt.zero_grad(set_to_none=True)
        for e, m in enumerate(members):
            out = m(ft[e])
            gaussian_nll(out[..., :2], out[..., 2:], yt[e]).mean().backward()
        naive_opt.step()
        sync()

    t0 = time.perf_counter()
    for fn in (ours_predict, ours_train):  # compiles the cell kernels (once per process)
        fn()
        fn()
    warmup_s = time.perf_counter() - t0
    best = {"ours_predict": 0.0, "naive_predict": 0.0, "ours_train": 0.0, "naive_train": 0.0}
    fns = {
        "ours_predict": ours_predict,
        "naive_predict": naive_predict,
        "ours_train": ours_train,
        "naive_train": naive_train,
    }
    for r in range(args.rounds):
        for name, fn in fns.items():
            rate = _rate(fn, args.seconds)
            best[name] = max(best[name], rate)
            print(f"round {r}: {name} {rate:.3f} calls/s", flush=True)
    # The ceiling: every matmul shape of one prediction and one training step, at its own rate.
    K = stacked_weight(model.w_ih, model.w_hh, model.bias, model.compute_dtype).shape[1]
    H = args.hidden
    pred = matmul_ceiling(
        bilstm_predict_shapes(N, model.config.predict_chunk, 2 * n_el, K, H), model.compute_dtype, dev
    )
    train = matmul_ceiling(bilstm_train_shapes(Bt, 2 * E, K, H), model.compute_dtype, dev)
    result: dict[str, object] = {
        "predict_efficiency": efficiency(pred["seconds"] * best["ours_predict"], 1.0),
        "train_efficiency": efficiency(train["seconds"] * best["ours_train"], 1.0),
        "predict_gflops": round(pred["flops"] * best["ours_predict"] / 1e9, 1),
        "predict_ceiling_gflops": round(pred["gflops"], 1),
        "train_gflops": round(train["flops"] * best["ours_train"] / 1e9, 1),
        "train_ceiling_gflops": round(train["gflops"], 1),
        "contraction_K": K,
        "predict_speedup": round(best["ours_predict"] / best["naive_predict"], 3),
        "train_speedup": round(best["ours_train"] / best["naive_train"], 3),
        "predict_states_per_s": round(best["ours_predict"] * N),
        "naive_predict_states_per_s": round(best["naive_predict"] * N),
        "train_samples_per_s": round(best["ours_train"] * E * Bt),
        "naive_train_samples_per_s": round(best["naive_train"] * E * Bt),
        "predict_batch": N,
        "elites": n_el,
        "members": E,
        "train_batch_per_member": Bt,
        "hidden": args.hidden,
        "dtype": str(model.compute_dtype).replace("torch.", ""),
        "compiled_cell": model.kernels.compile,
        "threads": torch.get_num_threads(),
        "device": str(dev),
        "warmup_s": round(warmup_s, 1),
        "rounds": args.rounds,
        "load_avg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else math.nan,
        "torch": torch.__version__,
        "python": platform.python_version(),
        **machine(),
    }
    if model.compute_dtype != torch.float32:
        result.update(_accuracy(model))
    print(json.dumps(result))


def _accuracy(model: Ensemble) -> dict[str, object]:
    """The benchmarked model against an fp32 copy with exact (eager) activations, same weights.

    Predictions on 1024 random states (normalised mean and log-variance), and the relative
    error of each weight's gradient for one training batch of 256 per member.
    """
    ref = Ensemble(replace(model.config, precision="fp32", compile=False))
    ref.load_state_dict(model.state_dict())
    g = torch.Generator().manual_seed(1)
    X = (torch.randn(1024, 13, 2, generator=g) * 0.1).to(model.device)
    dr = (torch.randn(1024, 6, generator=g) * 0.01).to(model.device)
    with torch.no_grad():
        diff = torch.cat(
            [(a - b).flatten().cpu() for a, b in zip(model(X, dr), ref(X, dr), strict=True)]
        ).abs()
    E = model.n_members
    batch = [
        torch.randn(E, 256, *s, generator=g) * k for s, k in (((13, 2), 0.1), ((6,), 0.01), ((13, 2), 0.01))
    ]
    for m in (model, ref):
        m.zero_grad()
        m.loss(*(b.to(m.device) for b in batch))[0].backward()
    grads = {}
    for (name, p), (_, q) in zip(model.named_parameters(), ref.named_parameters(), strict=True):
        if name in ("w_ih", "w_hh", "bias", "head_w") and p.grad is not None and q.grad is not None:
            grads[name] = float((p.grad - q.grad).norm() / q.grad.norm())
    return {
        "pred_max_abs_err_vs_fp32": float(f"{diff.max():.3g}"),
        "pred_median_abs_err_vs_fp32": float(f"{diff.median():.3g}"),
        "grad_rel_err_vs_fp32": {k: float(f"{v:.3g}") for k, v in grads.items()},
    }


if __name__ == "__main__":
    main()
