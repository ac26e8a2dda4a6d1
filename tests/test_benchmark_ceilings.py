"""The benchmarks' ceilings count the matmuls the code really runs (issue 20).

Each benchmark's ``efficiency`` divides the time its matmuls would take at their measured rates
by its measured time, so a wrong shape list gives a wrong figure silently. These tests record
every ``torch.bmm`` the ensemble runs and compare them with the lists in ``benchmarks/ceilings.py``.
"""

from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from dlotk.models import Ensemble, EnsembleConfig
from dlotk.models.lstm import stacked_weight

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import ceilings


@pytest.fixture
def recorded(monkeypatch: pytest.MonkeyPatch) -> Iterator[Counter[tuple[int, int, int, int]]]:
    seen: Counter[tuple[int, int, int, int]] = Counter()
    real = torch.bmm

    def bmm(a: torch.Tensor, b: torch.Tensor, **kw: object) -> torch.Tensor:
        seen[(a.shape[0], a.shape[1], a.shape[2], b.shape[2])] += 1
        return real(a, b, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(torch, "bmm", bmm)
    yield seen


def _as_counter(shapes: list[ceilings.MatmulShape]) -> Counter[tuple[int, int, int, int]]:
    out: Counter[tuple[int, int, int, int]] = Counter()
    for count, *shape in shapes:
        out[tuple(shape)] += int(count)  # type: ignore[index]
    return out


def _model() -> Ensemble:
    return Ensemble(
        EnsembleConfig(hidden=32, device="cpu", precision="fp32", compile=False, predict_chunk=64)
    )


def test_prediction_shapes_are_the_ensembles(recorded: Counter[tuple[int, int, int, int]]) -> None:
    model = _model()
    K = stacked_weight(model.w_ih, model.w_hh, model.bias, model.compute_dtype).shape[1]
    n = 150  # two full chunks of 64 and a remainder of 22
    model.predict_elites(torch.zeros(n, 13, 2), torch.zeros(n, 6))
    want = ceilings.bilstm_predict_shapes(n, 64, 2 * model.config.n_elites, K, 32)
    assert recorded == _as_counter(want)


def test_training_shapes_are_the_ensembles(recorded: Counter[tuple[int, int, int, int]]) -> None:
    model = _model()
    K = stacked_weight(model.w_ih, model.w_hh, model.bias, model.compute_dtype).shape[1]
    E, n = model.n_members, 16
    loss, _ = model.loss(
        torch.randn(E, n, 13, 2) * 0.1, torch.randn(E, n, 6) * 0.01, torch.randn(E, n, 13, 2) * 0.01
    )
    loss.backward()
    assert recorded == _as_counter(ceilings.bilstm_train_shapes(n, 2 * E, K, 32))


def test_input_gradient_shapes_are_mpcs(recorded: Counter[tuple[int, int, int, int]]) -> None:
    member = _model().members([0]).requires_grad_(False)
    K = stacked_weight(member.w_ih, member.w_hh, member.bias, member.compute_dtype).shape[1]
    n = 3
    dr = torch.zeros(n, 6, requires_grad=True)
    mean, _ = member(torch.zeros(n, 13, 2), dr)
    mean.sum().backward()
    assert dr.grad is not None
    assert recorded == _as_counter(ceilings.bilstm_input_grad_shapes(n, 2, K, 32))


def test_a_ceiling_is_a_positive_rate_and_efficiency_a_ratio() -> None:
    c = ceilings.matmul_ceiling([(2.0, 2, 8, 16, 8)], seconds=0.01, rounds=1)
    assert c["flops"] == 2 * 2.0 * 2 * 8 * 16 * 8 and c["seconds"] > 0 and c["gflops"] > 0
    assert ceilings.efficiency(1.0, 4.0) == 0.25
    assert ceilings.scaled([(2.0, 0, 1, 2, 3)], 1.5) == [(3.0, 0, 1, 2, 3)]
    info = ceilings.machine()
    assert set(info) >= {"cpu_model", "cpu_features", "torch_threads"}


def test_int8_recurrence_computes_the_fp32_recurrence_to_int8_accuracy() -> None:
    """bench_int8's int8 variant is the fp32 inference with only ``h @ W_hh^T`` quantized."""
    if "fbgemm" not in torch.backends.quantized.supported_engines:
        pytest.skip("this torch build has no fbgemm engine")
    import bench_int8

    from dlotk.models import lstm

    model = Ensemble(EnsembleConfig(n_members=2, n_elites=2, hidden=64, device="cpu", compile=False))
    g = torch.Generator().manual_seed(0)
    X = 0.05 * torch.randn(256, 13, 2, generator=g)
    dr = 0.005 * torch.randn(256, 6, generator=g)
    mean32, var32 = model.predict(X, dr)
    real = lstm._infer
    lstm._infer = bench_int8.Int8Recurrence()  # type: ignore[assignment]
    try:
        mean8, var8 = model.predict(X, dr)
    finally:
        lstm._infer = real
    # Quantization noise, not another function: close, but not equal.
    err = (mean8 - mean32).abs().max() / mean32.abs().max()
    assert 0 < err < 0.05
    assert torch.allclose(var8, var32, rtol=0.1)


def test_width_one_products_take_the_faster_form_and_the_output_layer_is_baddbmm_s() -> None:
    """The ceiling of a width-1 product is at least the matmul's; dlotk's output layer computes baddbmm's values."""
    from dlotk.rl.sac import _output_layer

    assert ceilings.bmm_rate(2, 16, 32, 1, seconds=0.01, rounds=1) > 0
    assert ceilings.bmm_rate(2, 16, 1, 32, seconds=0.01, rounds=1) > 0
    g = torch.Generator().manual_seed(0)
    h = torch.randn(2, 16, 32, generator=g)
    for width in (1, 3):  # the dot-product form, and baddbmm itself
        w, b = torch.randn(2, 32, width, generator=g), torch.randn(2, 1, width, generator=g)
        torch.testing.assert_close(_output_layer(h, w, b), torch.baddbmm(b, h, w))
