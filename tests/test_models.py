"""The Bi-LSTM ensemble, its training round and the model env (dlotk.models)."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import torch

from dlotk.errors import DlotkError
from dlotk.models import Ensemble, EnsembleConfig, FitConfig, ModelEnv, fit
from dlotk.models.lstm import CellKernels, bilstm, bilstm_head, compile_available, fast_sigmoid, fast_tanh
from dlotk.sim.config import EnvConfig
from dlotk.sim.rules import EpisodeRules
from dlotk.sim.shapes import shape_error, straight_shape

SIGMA = 1e-3
A = np.array([[0.8, 0.1, 0.02, 0.3, -0.2, 0.01], [-0.1, 0.6, -0.03, 0.2, 0.5, -0.02]])
"""Toy dynamics: every keypoint moves by A @ dr plus N(0, SIGMA^2) noise per coordinate."""


@pytest.fixture(autouse=True)
def one_thread():
    # These models are tiny: with two threads every op pays a thread hand-off, which costs
    # milliseconds when the other core is busy (another job, a parallel test run).
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def small(**kw: object) -> EnsembleConfig:
    base: dict[str, object] = {"hidden": 16, "device": "cpu", "precision": "fp32", "compile": False}
    base.update(kw)
    return EnsembleConfig(**base)  # type: ignore[arg-type]


def toy_data(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = straight_shape(0.5)[None] + rng.normal(0, 0.05, (n, 13, 2))
    dr = rng.uniform(-1, 1, (n, 2, 3)) * np.array([0.01, 0.01, 0.05])
    dX = np.broadcast_to((dr.reshape(n, 6) @ A.T)[:, None, :], (n, 13, 2)) + rng.normal(0, SIGMA, (n, 13, 2))
    return X, dr, X + dX


def reference_lstm(model: Ensemble, e: int) -> torch.nn.LSTM:
    """A torch.nn.LSTM(bidirectional=True) holding member e's weights."""
    H = model.config.hidden
    ref = torch.nn.LSTM(8, H, bidirectional=True)
    with torch.no_grad():
        for suffix, d in (("", 2 * e), ("_reverse", 2 * e + 1)):
            getattr(ref, "weight_ih_l0" + suffix).copy_(model.w_ih[d])
            getattr(ref, "weight_hh_l0" + suffix).copy_(model.w_hh[d])
            getattr(ref, "bias_ih_l0" + suffix).copy_(model.bias[d])
            getattr(ref, "bias_hh_l0" + suffix).zero_()
    return ref


def reference_forward(model: Ensemble, X: np.ndarray, dr: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and log-variance of every member through per-member torch.nn.LSTM references."""
    x = model._inputs(X, dr)[0]  # (13, n, 8)
    means, logvars = [], []
    for e in range(model.n_members):
        hs = reference_lstm(model, e)(x)[0]  # (13, n, 2H)
        w = torch.cat([model.head_w[2 * e], model.head_w[2 * e + 1]], dim=0)
        out = (hs @ w + model.head_b[e]).transpose(0, 1)
        hi, lo = model.max_logvar[e], model.min_logvar[e]
        logvar = hi - torch.nn.functional.softplus(hi - out[..., 2:])
        means.append(out[..., :2])
        logvars.append(lo + torch.nn.functional.softplus(logvar - lo))
    return torch.stack(means), torch.stack(logvars)


# -- batched Bi-LSTM against torch.nn.LSTM -----------------------------------------------------


@pytest.mark.parametrize(("precision", "atol"), [("fp32", 1e-5), ("bf16", 3e-2)])
def test_batched_members_match_torch_lstm(precision: str, atol: float) -> None:
    # fp32: same math, different summation order: 1e-5. bf16: the stacked matmul's operands
    # (h, and the hi/lo halves of x and W_ih) and its output, the gate pre-activations, are
    # rounded to 8 bits of mantissa (relative 4e-3) and errors compound over 13 steps; states
    # and outputs are O(1), so 3e-2 absolute is the stated bound for the states (measured
    # here: outputs within 2e-4, states within ~1e-2).
    model = Ensemble(small(n_members=3, n_elites=2, hidden=32, precision=precision, seed=1))
    X, dr, _ = toy_data(64, seed=0)
    with torch.no_grad():
        mean, logvar = model(X, dr)
        ref_mean, ref_logvar = reference_forward(model, X, dr)
    assert mean.shape == (3, 64, 13, 2)
    torch.testing.assert_close(mean, ref_mean, atol=atol, rtol=0)
    torch.testing.assert_close(logvar, ref_logvar, atol=atol, rtol=0)
    # And the raw hidden states of every member and direction.
    x = model._inputs(X, dr)
    with torch.no_grad():
        hs = bilstm(x, model.w_ih, model.w_hh, model.bias, model.compute_dtype, model.kernels).float()
        for e in range(3):
            ref = reference_lstm(model, e)(x[0])[0]
            torch.testing.assert_close(hs[:, 2 * e], ref[..., :32], atol=atol, rtol=0)
            torch.testing.assert_close(hs[:, 2 * e + 1], ref[..., 32:], atol=atol, rtol=0)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_training_and_inference_paths_agree(precision: str) -> None:
    # Inference keeps no states and reuses pooled buffers; training keeps the activations for
    # its backward pass. Two training graphs alive at once keep their own buffers.
    model = Ensemble(small(n_members=2, n_elites=1, hidden=24, precision=precision, seed=4))
    X, dr, _ = toy_data(30, seed=3)
    X2, dr2, _ = toy_data(30, seed=4)
    with torch.no_grad():
        ref, ref2 = model(X, dr)[0], model(X2, dr2)[0]
    mean, _ = model(X, dr)
    mean2, _ = model(X2, dr2)
    # The same matmuls on the same operands, the head on the same fp32 h (measured: equal).
    torch.testing.assert_close(mean.detach(), ref, atol=1e-6, rtol=0)
    torch.testing.assert_close(mean2.detach(), ref2, atol=1e-6, rtol=0)
    (mean.sum() + 0 * mean2.sum()).backward()
    g = model.w_hh.grad.clone()
    model.zero_grad()
    model(X, dr)[0].sum().backward()
    torch.testing.assert_close(model.w_hh.grad, g, atol=1e-6, rtol=1e-5)


def test_member_subset_matches_full_pass() -> None:
    model = Ensemble(small(n_members=4, n_elites=2, seed=3))
    X, dr, _ = toy_data(10, seed=1)
    with torch.no_grad():
        full = model(X, dr)[0]
        sub = model(X, dr, torch.tensor([3, 1]))[0]
    torch.testing.assert_close(sub, full[[3, 1]], atol=1e-6, rtol=0)


def test_handwritten_backward_matches_gradcheck_and_reference() -> None:
    torch.manual_seed(0)
    E, H, T, n, C = 2, 5, 13, 3, 4
    w_ih = (torch.randn(2 * E, 4 * H, 8, dtype=torch.float64) * 0.5).requires_grad_()
    w_hh = (torch.randn(2 * E, 4 * H, H, dtype=torch.float64) * 0.5).requires_grad_()
    b = (torch.randn(2 * E, 4 * H, dtype=torch.float64) * 0.5).requires_grad_()
    hw = (torch.randn(2 * E, H, C, dtype=torch.float64) * 0.5).requires_grad_()
    x = torch.randn(E, T, n, 8, dtype=torch.float64, requires_grad=True)
    k = CellKernels(False)
    # Numerical gradients on a 5-step sequence (fewer inputs to perturb), in float64.
    assert torch.autograd.gradcheck(
        lambda *a: bilstm_head(*a, torch.float64, k),
        (x[:, :5, :2].detach().requires_grad_(), w_ih, w_hh, b, hw),
    )
    # Same gradients as autograd through torch.nn.LSTM and the head, member 1, fp32.
    w = torch.randn(2 * E, T, n, C)
    p = [t.detach().float().requires_grad_() for t in (x, w_ih, w_hh, b, hw)]
    (bilstm_head(*p, torch.float32, k) * w).sum().backward()
    ref = torch.nn.LSTM(8, H, bidirectional=True)
    with torch.no_grad():
        for suffix, d in (("", 2), ("_reverse", 3)):
            getattr(ref, "weight_ih_l0" + suffix).copy_(p[1][d])
            getattr(ref, "weight_hh_l0" + suffix).copy_(p[2][d])
            getattr(ref, "bias_ih_l0" + suffix).copy_(p[3][d])
            getattr(ref, "bias_hh_l0" + suffix).zero_()
    xr = p[0][1].detach().requires_grad_()
    hr = p[4].detach().clone().requires_grad_()
    out = ref(xr)[0]
    # The backward direction's outputs come in processing order: step t is keypoint T-1-t.
    y_fwd, y_bwd = out[..., :H] @ hr[2], out[..., H:] @ hr[3]
    ((y_fwd * w[2]).sum() + (y_bwd * w[3].flip(0)).sum()).backward()
    torch.testing.assert_close(p[2].grad[2], ref.weight_hh_l0.grad, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(p[2].grad[3], ref.weight_hh_l0_reverse.grad, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(p[1].grad[3], ref.weight_ih_l0_reverse.grad, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(p[3].grad[2], ref.bias_ih_l0.grad, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(p[4].grad[2:4], hr.grad[2:4], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(p[0].grad[1], xr.grad, atol=1e-5, rtol=1e-4)


@pytest.mark.skipif(not compile_available(torch.device("cpu")), reason="torch.compile needs a C++ compiler")
def test_compiled_cell_matches_eager() -> None:
    X, dr, X_next = toy_data(40, seed=2)
    eager = Ensemble(small(n_members=2, n_elites=1, precision="bf16"))
    comp = Ensemble(small(n_members=2, n_elites=1, precision="bf16", compile=True))
    assert comp.kernels.compile
    for m in (eager, comp):
        loss, _ = m.loss(np.stack([X, X]), np.stack([dr, dr]), np.stack([X_next - X] * 2))
        loss.backward()
    with torch.no_grad():
        torch.testing.assert_close(comp(X, dr)[0], eager(X, dr)[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(comp.w_hh.grad, eager.w_hh.grad, atol=1e-5, rtol=1e-3)


def test_fast_activations_are_within_their_stated_error() -> None:
    x = torch.cat([torch.linspace(-30, 30, 600_001), torch.tensor([0.0, -0.0, float("inf"), -float("inf")])])
    t, s = fast_tanh(x).double(), fast_sigmoid(x).double()
    assert (t - torch.tanh(x.double())).abs().max() < 4e-7
    assert (s - torch.sigmoid(x.double())).abs().max() < 3e-7
    assert fast_tanh(torch.tensor(0.0)).item() == 0.0 and torch.isnan(fast_tanh(torch.tensor(float("nan"))))
    # Odd like tanh, so the backward direction of a mirrored input is mirrored exactly.
    torch.testing.assert_close(fast_tanh(-x), -fast_tanh(x), atol=0, rtol=0)


@pytest.mark.skipif(not compile_available(torch.device("cpu")), reason="torch.compile needs a C++ compiler")
def test_compiled_exact_and_fast_math_agree_in_fp32() -> None:
    # In fp32 no bf16 rounding amplifies the 4e-7 activation differences: outputs within 1e-5.
    X, dr, _ = toy_data(40, seed=5)
    exact = Ensemble(small(n_members=2, n_elites=1, compile=True))
    fast = Ensemble(small(n_members=2, n_elites=1, compile=True))
    exact.kernels = CellKernels(True, fast_math=False)
    assert fast.kernels.fast_math and fast.kernels.compile
    with torch.no_grad():
        torch.testing.assert_close(fast(X, dr)[0], exact(X, dr)[0], atol=1e-5, rtol=0)


# -- training ---------------------------------------------------------------------------------


def test_learns_toy_dynamics_mean_and_noise() -> None:
    model = Ensemble(small(n_members=3, n_elites=2, hidden=32))
    report = fit(model, toy_data(3000, seed=0), FitConfig(lr=3e-3, batch_size=128, max_epochs=40, patience=8))
    assert report.n_train == 2400 and report.n_holdout == 600
    first, best = np.array(report.history[0]), np.array(report.holdout_nll)
    assert np.all(best < first - 1.0), (first, best)
    X, dr, _ = toy_data(500, seed=9)
    mean, var = model.predict_elites(X, dr)
    truth = torch.as_tensor((dr.reshape(-1, 6) @ A.T)[None, :, None, :], dtype=torch.float32)
    rms = (mean - truth).square().mean().sqrt().item()
    assert rms < 0.3 * SIGMA, rms  # the signal's RMS is about 7 SIGMA
    std = var.sqrt().mean().item()
    assert abs(std / SIGMA - 1) < 0.2, std


def test_elites_are_the_best_holdout_members() -> None:
    sabotaged = [1, 3]

    def sabotage(epoch: int, m: Ensemble) -> None:
        with torch.no_grad():
            for e in sabotaged:
                m.head_b[e, :2] += 3.0  # a constant bias of 3 target std in the mean

    model = Ensemble(small(n_members=5, n_elites=3, seed=2))
    report = fit(
        model, toy_data(600, seed=3), FitConfig(max_epochs=4, batch_size=64), epoch_callback=sabotage
    )
    assert not set(sabotaged) & set(report.elites)
    order = np.argsort(report.holdout_nll, kind="stable")[:3]
    assert report.elites == order.tolist() == model.elites.tolist()
    assert len(report.holdout_mse) == 5


def test_early_stopping_restores_each_members_best_weights() -> None:
    snapshots: dict[int, list[torch.Tensor]] = {}
    model = Ensemble(small(n_members=3, n_elites=2, seed=4))
    snapshots[0] = [p.detach().clone() for p in model.parameters()]

    def perturb(epoch: int, m: Ensemble) -> None:
        if epoch == 3:  # ruin member 0 only, right before its holdout evaluation
            with torch.no_grad():
                m.w_hh[0:2] += 5.0 * torch.randn_like(m.w_hh[0:2])
                m.head_w[0:2] += 5.0 * torch.randn_like(m.head_w[0:2])
        snapshots[epoch] = [p.detach().clone() for p in m.parameters()]

    report = fit(
        model,
        toy_data(800, seed=5),
        FitConfig(max_epochs=6, patience=10, batch_size=64),
        epoch_callback=perturb,
    )
    assert report.stopped_by == "max_epochs" and report.epochs == 6
    assert report.best_epoch[0] != 3
    E = model.n_members
    for e in range(E):
        for p, snap in zip(model.parameters(), snapshots[report.best_epoch[e]], strict=True):
            rows = p.shape[0] // E
            assert torch.equal(p[e * rows : (e + 1) * rows], snap[e * rows : (e + 1) * rows]), e
    # Member 0's restored weights differ from its ruined epoch-3 weights.
    assert not torch.equal(model.w_hh[0], snapshots[3][1][0])


def test_time_cap_stops_early() -> None:
    model = Ensemble(small(n_members=2, n_elites=1))
    report = fit(model, toy_data(2000, seed=6), FitConfig(max_epochs=50, batch_size=32, time_limit_s=1e-3))
    assert report.stopped_by == "time_limit"
    assert report.epochs < 50


def test_time_cap_counts_the_scoring_ahead_and_reports_setup(monkeypatch: pytest.MonkeyPatch) -> None:
    # A fake clock that moves only when the model works: the first batch "compiles" for 50 s,
    # every later batch takes 1 s and every holdout scoring 3 s. `--model-time-limit 10` gave a
    # 28.9 s round: the cap was checked after a batch, and the scoring after it was not counted.
    import dlotk.models.fitting as train_mod

    now = [0.0]
    monkeypatch.setattr(train_mod, "_clock", lambda: now[0])
    model = Ensemble(small(n_members=2, n_elites=1, hidden=8))
    loss, eval_score = model.loss, model.eval_score

    def timed_loss(*args: object, **kw: object) -> object:
        now[0] += 50.0 if now[0] < 50.0 else 1.0
        return loss(*args, **kw)

    def timed_score(*args: object, **kw: object) -> object:
        now[0] += 3.0
        return eval_score(*args, **kw)

    monkeypatch.setattr(model, "loss", timed_loss)
    monkeypatch.setattr(model, "eval_score", timed_score)
    # 1600 training rows in batches of 400: 4 batches an epoch.
    report = fit(model, toy_data(2000, seed=6), FitConfig(max_epochs=50, batch_size=400, time_limit_s=10.0))
    assert report.stopped_by == "time_limit"
    assert report.setup_time_s == pytest.approx(53.0)  # the initial scoring and the compiling batch
    assert report.wall_time_s - report.setup_time_s <= 10.0
    assert report.epochs == 2 and len(report.train_nll) == 2


def test_training_is_reproducible_per_seed() -> None:
    data = toy_data(400, seed=7)
    runs = []
    for seed in (0, 0, 1):
        model = Ensemble(small(n_members=2, n_elites=1, hidden=8))
        report = fit(model, data, FitConfig(max_epochs=3, batch_size=64, seed=seed))
        runs.append((torch.cat([p.detach().reshape(-1) for p in model.parameters()]), report.history))
    assert torch.equal(runs[0][0], runs[1][0]) and runs[0][1] == runs[1][1]
    assert not torch.equal(runs[0][0], runs[2][0])


def test_normaliser_statistics_in_float64() -> None:
    model = Ensemble(small(n_members=1, n_elites=1))
    rng = np.random.default_rng(0)
    # A large offset with a small spread: float32 statistics would lose the spread's digits.
    X = 1000.0 + rng.normal(0, 1e-3, (500, 13, 2))
    dr = rng.normal(0, 1e-2, (500, 2, 3))
    dr[:, :, 2] = 0.0  # a constant feature gets std 1
    dX = rng.normal(0, 1e-3, (500, 13, 2))
    model.fit_normalizer(X, dr, dX)
    for buf in (model.x_mean, model.x_std, model.dr_mean, model.dr_std, model.dx_mean, model.dx_std):
        assert buf.dtype == torch.float64
    np.testing.assert_allclose(model.x_mean.numpy(), X.reshape(-1, 2).mean(0), rtol=1e-14)
    np.testing.assert_allclose(model.x_std.numpy(), X.reshape(-1, 2).std(0), rtol=1e-9)
    np.testing.assert_allclose(model.dr_std.numpy()[[2, 5]], [1.0, 1.0])


def test_save_load_predicts_bit_identically(tmp_path) -> None:
    model = Ensemble(small(n_members=3, n_elites=2, precision="bf16", seed=5))
    fit(model, toy_data(300, seed=8), FitConfig(max_epochs=2, batch_size=64))
    path = tmp_path / "ens.pt"
    model.save(path)
    loaded = Ensemble.load(path)
    assert loaded.config == model.config
    assert torch.equal(loaded.elites, model.elites)
    assert torch.equal(loaded.dx_std, model.dx_std) and loaded.dx_std.dtype == torch.float64
    X, dr, _ = toy_data(50, seed=10)
    for a, b in zip(model.predict_elites(X, dr), loaded.predict_elites(X, dr), strict=True):
        assert torch.equal(a, b)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DlotkError, match="cannot be read"):
        Ensemble.load(tmp_path / "junk.pt")


def test_configs_refuse_bad_values() -> None:
    with pytest.raises(ValueError, match="n_elites"):
        EnsembleConfig(n_members=3, n_elites=4)
    with pytest.raises(ValueError, match="holdout_fraction"):
        FitConfig(holdout_fraction=1.0)
    with pytest.raises(ValueError, match="time_limit_s"):
        FitConfig(time_limit_s=0)


# -- model env ----------------------------------------------------------------------------------


def constant_ensemble(consts: np.ndarray, var: float, elites: list[int]) -> Ensemble:
    """A real ensemble whose member e predicts dX = consts[e] (per axis, every keypoint) with variance var.

    All LSTM and head weights are zero, so the head returns its bias; the normaliser is the
    identity and the log-variance bounds are far from log(var), so they leave it unchanged.
    """
    E = len(consts)
    m = Ensemble(
        small(n_members=E, n_elites=len(elites), hidden=4, max_logvar_init=20.0, min_logvar_init=-40.0)
    )
    with torch.no_grad():
        for p in (m.w_ih, m.w_hh, m.bias, m.head_w):
            p.zero_()
        m.head_b[:, :2] = torch.as_tensor(consts, dtype=torch.float32)
        m.head_b[:, 2:] = math.log(var)
    m.set_elites(elites)
    return m


# Elites 0, 2, 3 move every keypoint by (12, 9) mm on average (15 mm); members 1 and 4 are far off.
CONSTS = np.array([[0.018, 0.006], [0.5, 0.5], [0.012, 0.012], [0.006, 0.009], [0.5, -0.5]], dtype=np.float32)
ELITES = [0, 2, 3]


def start_obs(B: int) -> np.ndarray:
    X = np.broadcast_to(straight_shape(0.5), (B, 13, 2))
    r = np.broadcast_to(np.array([[-0.25, 0.0, 0.0], [0.25, 0.0, 0.0]]), (B, 2, 3))
    goal = X + 0.2
    return np.concatenate([X.reshape(B, -1), r.reshape(B, -1), goal.reshape(B, -1)], axis=1)


def test_random_elite_picks_only_elites_and_samples_their_gaussian() -> None:
    B = 3000
    model = constant_ensemble(CONSTS, var=1e-14, elites=ELITES)
    env = ModelEnv(model, EnvConfig(), mode="random_elite", generator=torch.Generator().manual_seed(0))
    obs0 = env.reset(start_obs(B))
    obs, _, _, _, info = env.step(np.zeros((B, 6)))
    dX = (obs[:, :26] - obs0[:, :26]).double().reshape(B, 13, 2).numpy()
    member = info["member"].numpy()
    assert set(member.tolist()) == {0, 1, 2}  # positions in the elite list, all drawn
    chosen = CONSTS[np.asarray(ELITES)[member]]
    np.testing.assert_allclose(dX, np.broadcast_to(chosen[:, None, :], dX.shape), atol=1e-6)
    counts = np.bincount(member, minlength=3) / B
    np.testing.assert_allclose(counts, 1 / 3, atol=0.05)
    # Gaussian noise with the member's variance.
    sigma = 2e-3
    env = ModelEnv(
        constant_ensemble(CONSTS, sigma**2, ELITES),
        mode="random_elite",
        generator=torch.Generator().manual_seed(1),
    )
    obs0 = env.reset(start_obs(B))
    obs, _, _, _, info = env.step(np.zeros((B, 6)))
    noise = (obs[:, :26] - obs0[:, :26]).double().reshape(B, 13, 2).numpy()
    noise -= CONSTS[np.asarray(ELITES)[info["member"].numpy()]][:, None, :]
    assert abs(noise.std() / sigma - 1) < 0.02 and abs(noise.mean()) < 1e-4


def test_elite_mean_variance_and_rules_match_the_simulator_rules() -> None:
    config = EnvConfig(max_steps=4)
    rules = EpisodeRules(config)
    model = constant_ensemble(CONSTS, var=1e-6, elites=ELITES)
    env = ModelEnv(model, config, mode="elite_mean")
    step_dX = CONSTS[ELITES].astype(np.float64).mean(0)
    B = 4
    obs = start_obs(B)
    X0 = obs[:, :26].reshape(B, 13, 2).copy()
    # 0: far goal (truncated at max_steps); 1: pushed out of its box; 2: 43.5 mm from its goal,
    # 28.5 mm after one step (all four milestones), 13.5 mm after two (success); 3: overstretched.
    obs[2, 32:] = (X0[2] + 2.9 * step_dX).reshape(-1)
    obs[1, 26:32] = [-0.25, 0.195, 0, 0.25, 0, 0]
    obs[3, 26:32] = [-0.252, 0, 0, 0.252, 0, 0]
    env.reset(obs)
    actions = np.zeros((B, 6))
    actions[1] = [0, 0.02, 0, 0, 0, 0]  # clipped to 0.01: out of the box (y > 0.2) at step 1
    actions[3] = [-0.01, 0, 0, 0.01, 0, 0]  # span 0.504 + 0.02 per step > 1.01 * 0.5 at step 1
    X, r = X0.copy(), obs[:, 26:32].reshape(B, 2, 3).copy()
    goal = obs[:, 32:].reshape(B, 13, 2)
    passed = np.zeros((B, 4), dtype=bool)
    expected_var = CONSTS[ELITES].astype(np.float64).var(0).mean()
    for t in range(1, 5):
        o, reward, term, trunc, info = env.step(actions)
        X = X + step_dX
        r = r + rules.clip(actions.reshape(B, 2, 3))
        error = shape_error(X, goal)
        codes = rules.safety_codes(r, None)
        exp_reward, terms, success, passed = rules.rewards(error, passed, codes, np.full(B, t))
        exp_term = (codes > 0) | success
        np.testing.assert_allclose(o[:, :26].double().numpy(), X.reshape(B, -1), atol=1e-6)
        np.testing.assert_allclose(o[:, 26:32].double().numpy(), r.reshape(B, -1), atol=1e-6)
        np.testing.assert_allclose(info["error"].numpy(), error, atol=1e-6)
        np.testing.assert_allclose(reward.numpy(), exp_reward, atol=1e-4)
        np.testing.assert_allclose(info["reward_terms"]["milestone"].numpy(), terms["milestone"])
        np.testing.assert_array_equal(term.numpy(), exp_term)
        np.testing.assert_array_equal(trunc.numpy(), ~exp_term & (t >= 4))
        np.testing.assert_array_equal(info["failure_code"].numpy(), codes)
        np.testing.assert_allclose(info["variance"].numpy(), expected_var, rtol=1e-5)
        if t == 1:
            assert codes.tolist() == [0, 1, 0, 2]
        if t == 1:
            assert float(info["reward_terms"]["milestone"][2]) == 4.0 and not bool(term[2])
        if t == 2:
            assert (
                bool(term[2])
                and bool(info["is_success"][2])
                and float(info["reward_terms"]["success"][2]) == 10.0
            )
        if t == 4:
            assert bool(trunc[0]) and not bool(term[0])
    assert info["done"].tolist() == [False, True, True, True]


def test_scratch_pool_reuses_storage_across_shapes_and_stays_bounded() -> None:
    from dlotk.models.lstm import _Pool

    pool = _Pool(keep=3)
    a = pool.get((4, 100), torch.float32, torch.device("cpu"))
    ptr = a.data_ptr()
    pool.put(a.transpose(0, 1))  # a view of the storage goes back whole
    b = pool.get((7, 50), torch.float32, torch.device("cpu"))  # smaller, another shape: reused
    assert b.shape == (7, 50) and b.is_contiguous() and b.data_ptr() == ptr
    assert pool.get((4, 100), torch.float32, torch.device("cpu")).data_ptr() != ptr  # b is still out
    pool.put(b, b)  # handed back twice: kept once
    # Batches that shrink call after call (the curriculum, MBPO rollouts) once kept one buffer
    # per size, without bound (10+ GB in a run); now at most `keep` storages per dtype.
    for n in range(1, 40):
        pool.put(pool.get((n, 10), torch.float32, torch.device("cpu")), torch.empty(n * 10 + 1000))
    free = pool._free[(torch.float32, torch.device("cpu"))]
    assert len(free) == 3
    assert pool.get((2, 3), torch.float64, torch.device("cpu")).dtype == torch.float64
    pool.put(torch.empty(3, 3))  # not a flat storage: not kept
    assert len(pool._free[(torch.float32, torch.device("cpu"))]) == 3


@pytest.mark.skipif(not compile_available(torch.device("cpu")), reason="torch.compile needs a C++ compiler")
def test_compiled_kernels_never_exhaust_the_recompilation_budget(caplog: pytest.LogCaptureFixture) -> None:
    # Training rounds and predictions of many batch sizes: every kernel's shape variants
    # (static, then a symbolic batch, offset and 0/1 specialisations). A compiled partial
    # shared one budget among all kernels, and past it Dynamo ran them eagerly, silently.
    # One model's life from a clean Dynamo cache: earlier tests in this process compiled the
    # same kernels for other model sizes, and their variants count against the same limit.
    torch._dynamo.reset()
    model = Ensemble(small(n_members=3, n_elites=2, compile=True))
    rng = np.random.default_rng(0)
    with caplog.at_level(logging.WARNING, logger="torch._dynamo"):
        for n in (200, 330):
            X, dr = rng.normal(size=(n, 13, 2)) * 0.1, rng.normal(size=(n, 2, 3)) * 0.01
            fit(model, (X, dr, X + 1e-3), FitConfig(max_epochs=2, batch_size=64))
            for b in (1, 2, 7, 100, 333):
                model.predict_elites(X[: min(b, n)], dr[: min(b, n)])
    assert not [r for r in caplog.records if "recompile_limit" in r.getMessage()]


@pytest.mark.parametrize(
    ("features", "capability", "want"),
    [
        (["avx2", "fma"], "AVX2", torch.float32),  # Zen 3: bf16 emulated
        (["avx512f", "avx2", "fma"], "AVX512", torch.float32),  # Skylake-SP: no bf16 units
        (["avx512_bf16", "avx512f", "avx2", "fma"], "AVX512", torch.bfloat16),  # Zen 4, Cooper Lake
        (["amx_bf16", "avx512_bf16", "avx512f", "avx2", "fma"], "AVX512", torch.bfloat16),  # Sapphire Rapids
        (None, "AVX2", torch.float32),  # features unknown (not Linux)
    ],
)
def test_auto_precision_follows_the_cpus_bf16_units(
    monkeypatch: pytest.MonkeyPatch, features: list[str] | None, capability: str, want: torch.dtype
) -> None:
    import dlotk.models.ensemble as ens

    monkeypatch.setattr(ens, "cpu", lambda: {"model": "test", "cores": 2, "features": features})
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
    monkeypatch.setattr(torch.backends.mkldnn, "is_available", lambda: True)
    assert ens.resolve_precision("auto", torch.device("cpu")) == want
    assert ens.resolve_precision("fp32", torch.device("cpu")) == torch.float32
    assert ens.cpu_has_amx() == (features is not None and "amx_bf16" in features)
