"""Self-curriculum pieces: weighted FPS, the difficulty band, variants, batched imagined evaluation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import TINY_MBPO, TINY_TRAIN, train_args
from torch import Tensor

from dlotk.errors import DlotkError
from dlotk.rl.curriculum import (
    CurriculumConfig,
    band_distance,
    candidate_noise,
    imagined_evaluation,
    intermediate_pool,
    select_goals,
    weighted_fps,
)
from dlotk.sim.config import EnvConfig
from dlotk.sim.shapes import straight_shape


class FirstPick:
    """Stands in for a generator whose first draw is known: ``integers`` returns ``i``."""

    def __init__(self, i: int) -> None:
        self.i = i

    def integers(self, n: int) -> int:
        assert 0 <= self.i < n
        return self.i


def fps(points: list[float], u: list[float], n: int, alpha: float, first: int = 0) -> list[int]:
    pts = np.array(points, dtype=float).reshape(-1, 1)
    return weighted_fps(pts, np.array(u, dtype=float), n, alpha, FirstPick(first)).tolist()  # type: ignore[arg-type]


# -- weighted farthest point sampling ------------------------------------------------------------


def test_alpha_one_is_plain_farthest_point_sampling() -> None:
    # From 0: the farthest is 11; then 2 (distance 2 to both picks); then 1 and 10 tie at
    # distance 1 and the lower index wins. Uncertainties play no part at alpha = 1.
    pts = [0, 1, 2, 10, 11]
    assert fps(pts, [5, 0, 0, 9, 0], 4, alpha=1.0) == [0, 4, 2, 1]
    assert fps(pts, [5, 0, 0, 9, 0], 5, alpha=1.0, first=3) == [3, 0, 2, 1, 4]


def test_alpha_zero_picks_by_weight() -> None:
    assert fps([0, 1, 2, 3, 4], [0.1, 0.5, 0.2, 0.9, 0.3], 5, alpha=0.0) == [0, 3, 1, 4, 2]


def test_scores_mix_normalised_distance_and_weight_as_in_algorithm_1() -> None:
    # After picking 0: d_min = [0, 1, 10] / 10, w = [0, 1, 0]. alpha = 0.5: 1 scores 0.55 and
    # 2 scores 0.5 (uncertainty wins); alpha = 0.8: 0.28 against 0.8 (distance wins).
    assert fps([0, 1, 10], [0, 2, 0], 2, alpha=0.5) == [0, 1]
    assert fps([0, 1, 10], [0, 2, 0], 2, alpha=0.8) == [0, 2]
    # Weights are uncertainties over their maximum: scaling them changes nothing.
    assert fps([0, 1, 10], [0, 2e-9, 0], 2, alpha=0.5) == [0, 1]


def test_fps_sizes_and_bad_input() -> None:
    rng = np.random.default_rng(0)
    assert weighted_fps(np.zeros((0, 26)), np.zeros(0), 5, 0.8, rng).shape == (0,)
    got = weighted_fps(np.random.default_rng(1).normal(size=(3, 13, 2)), np.ones(3), 20, 0.8, rng)
    assert sorted(got.tolist()) == [0, 1, 2]  # fewer points than asked: all of them, once
    # Coincident points: the distance term vanishes and the weights decide, without NaN.
    assert sorted(weighted_fps(np.zeros((4, 2)), np.array([0, 3, 2, 1.0]), 4, 0.8, rng).tolist()) == [
        0,
        1,
        2,
        3,
    ]
    with pytest.raises(DlotkError, match="finite"):
        weighted_fps(np.array([[0.0], [np.nan]]), np.ones(2), 2, 0.8, rng)
    with pytest.raises(DlotkError, match="uncertainties"):
        weighted_fps(np.zeros((2, 1)), np.ones(3), 2, 0.8, rng)


def test_fps_is_reproducible_with_a_seed() -> None:
    pts = np.random.default_rng(2).normal(size=(200, 26))
    u = np.random.default_rng(3).random(200)
    a = weighted_fps(pts, u, 20, 0.8, np.random.default_rng(7))
    b = weighted_fps(pts, u, 20, 0.8, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    assert len(set(a.tolist())) == 20


# -- the difficulty band ---------------------------------------------------------------------------


def test_band_bounds_are_exclusive() -> None:
    e = np.array([0.02, 0.0200001, 0.0299999, 0.03, 0.025])
    pool, n_in = intermediate_pool(e, 0.02, 0.03, n_goals=2)
    assert pool.tolist() == [1, 2, 4] and n_in == 3
    np.testing.assert_allclose(band_distance(e, 0.02, 0.03), [0, 0, 0, 0, 0], atol=1e-12)
    assert band_distance(np.array([0.01, 0.05]), 0.02, 0.03).tolist() == pytest.approx([0.01, 0.02])


def test_short_and_empty_bands_are_topped_up_with_the_nearest_candidates() -> None:
    e = np.array([0.02, 0.0200001, 0.0299999, 0.03, 0.025])
    pool, n_in = intermediate_pool(e, 0.02, 0.03, n_goals=5)
    assert pool.tolist() == [1, 2, 4, 0, 3] and n_in == 3
    # Nothing in the band (an early epoch): the candidates nearest to it, nearest first.
    pool, n_in = intermediate_pool(np.array([0.1, 0.05, 0.2, 0.001]), 0.02, 0.03, n_goals=2)
    assert pool.tolist() == [3, 1] and n_in == 0
    # Fewer candidates than goals: all of them.
    pool, n_in = intermediate_pool(np.array([0.5, 0.01]), 0.02, 0.03, n_goals=20)
    assert sorted(pool.tolist()) == [0, 1] and n_in == 0
    with pytest.raises(DlotkError, match="NaN"):
        intermediate_pool(np.array([np.nan]), 0.02, 0.03, 1)


def test_variants_choose_from_the_sets_the_paper_describes() -> None:
    rng = np.random.default_rng(0)
    M = 300
    cands = rng.normal(0, 0.05, (M, 13, 2))
    e_min = rng.uniform(0.0, 0.08, M)
    sigma2 = rng.random(M) * 1e-6
    in_band = set(np.flatnonzero((e_min > 0.02) & (e_min < 0.03)).tolist())
    assert len(in_band) > 20
    full = select_goals(cands, e_min, sigma2, CurriculumConfig(variant="full"), np.random.default_rng(1))
    assert len(full.chosen) == 20 and set(full.chosen.tolist()) <= in_band and full.n_in_band == len(in_band)
    nodiv = select_goals(
        cands, e_min, sigma2, CurriculumConfig(variant="no-diversity"), np.random.default_rng(1)
    )
    assert set(nodiv.chosen.tolist()) == in_band
    nodiff = select_goals(
        cands, e_min, sigma2, CurriculumConfig(variant="no-difficulty"), np.random.default_rng(1)
    )
    assert len(nodiff.pool) == M and len(nodiff.chosen) == 20
    assert not set(nodiff.chosen.tolist()) <= in_band  # FPS over everything reaches outside the band
    again = select_goals(cands, e_min, sigma2, CurriculumConfig(variant="full"), np.random.default_rng(1))
    np.testing.assert_array_equal(full.chosen, again.chosen)
    stats = full.stats(e_min, sigma2)
    assert stats["curriculum_goals"] == 20 and 20 < stats["curriculum_goal_e_min_mm"] < 30


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="variant"):
        CurriculumConfig(variant="none")
    with pytest.raises(ValueError, match="eps_rl"):
        CurriculumConfig(eps_rl=0.03, eps_upper=0.02)
    with pytest.raises(ValueError, match="alpha"):
        CurriculumConfig(alpha=1.5)
    with pytest.raises(ValueError, match="horizon"):
        CurriculumConfig(horizon=0)


# -- imagined evaluation -------------------------------------------------------------------------------


class TranslatingElites:
    """Five elites that translate the whole shape by the left gripper's (dx, dy).

    Elite ``e`` adds ``(e - 2) * 1e-4`` to the x increments: their mean is the exact
    translation, and the variance across them is 2e-8 m^2 on the 13 x coordinates and 0 on the
    y ones, so ``info["variance"]`` (the mean over the 26 coordinates) is 1e-8 every step.
    """

    device = torch.device("cpu")

    def predict_elites(self, X: Tensor, dr: Tensor) -> tuple[Tensor, Tensor]:
        n = X.shape[0]
        d = dr.reshape(n, 6)[:, None, 0:2].expand(n, 13, 2)
        offs = (torch.arange(5, dtype=X.dtype) - 2) * 1e-4
        mean = d.unsqueeze(0).repeat(5, 1, 1, 1)
        mean[..., 0] += offs[:, None, None]
        return mean, torch.full_like(mean, 1e-8)


def toward_goal(obs: Tensor, noise: Tensor) -> Tensor:
    """Both grippers translate by the goal's offset from the shape (clipped later to 10 mm)."""
    X, goal = obs[:, :26].reshape(-1, 13, 2), obs[:, 32:].reshape(-1, 13, 2)
    d = (goal - X).mean(1)
    return torch.cat([d, torch.zeros(len(d), 1), d, torch.zeros(len(d), 1)], 1)


def noisy_toward_goal(obs: Tensor, noise: Tensor) -> Tensor:
    """:func:`toward_goal` plus 2 mm of the given noise: a stochastic policy with known noise."""
    return toward_goal(obs, noise) + 2e-3 * noise.double()


START = straight_shape(0.5)
POSE = np.array([[-0.25, 0.0, 0.0], [0.25, 0.0, 0.0]])


def test_imagined_evaluation_known_answers_and_termination() -> None:
    goals = np.stack([START + np.array([0.045, 0.0]), START + np.array([0.2, 0.0]), START])
    e_min, sigma2 = imagined_evaluation(
        TranslatingElites(), toward_goal, EnvConfig(), goals, START, POSE, 3, 5, noise_seed=0
    )
    # Goal 0: errors 35, 25, 15 mm; 15 < eps_RL ends the trajectory, so the statistics freeze
    # there (stepping on would reach 0). Goal 1: 190 ... 150 mm over the 5 steps. Goal 2 is
    # the start itself: the initial error 0 counts.
    np.testing.assert_allclose(e_min, [0.015, 0.15, 0.0], atol=1e-9)
    np.testing.assert_allclose(sigma2, [1e-8, 1e-8, 1e-8], rtol=1e-4)  # the model sees float32 states


def test_batched_evaluation_equals_one_candidate_at_a_time() -> None:
    rng = np.random.default_rng(4)
    goals = START[None] + rng.uniform(-0.06, 0.06, (6, 1, 2))
    init_X = np.repeat(START[None], 6 * 2, axis=0) + rng.uniform(-0.01, 0.01, (12, 1, 2))  # diverse X_ini
    init_r = np.repeat(POSE[None], 12, axis=0)
    e_all, s_all = imagined_evaluation(
        TranslatingElites(), noisy_toward_goal, EnvConfig(), goals, init_X, init_r, 2, 8, noise_seed=9
    )
    for m in range(6):
        rows = slice(2 * m, 2 * m + 2)
        e, s = imagined_evaluation(
            TranslatingElites(),
            noisy_toward_goal,
            EnvConfig(),
            goals[m : m + 1],
            init_X[rows],
            init_r[rows],
            2,
            8,
            noise_seed=9,
            candidate_ids=np.array([m]),
        )
        assert e[0] == pytest.approx(e_all[m], abs=1e-12) and s[0] == pytest.approx(s_all[m], rel=1e-9)
    # The noise matters: another seed, or candidate 0's stream for every goal, changes e_min.
    e_other, _ = imagined_evaluation(
        TranslatingElites(), noisy_toward_goal, EnvConfig(), goals, init_X, init_r, 2, 8, noise_seed=10
    )
    e_same, _ = imagined_evaluation(
        TranslatingElites(),
        noisy_toward_goal,
        EnvConfig(),
        goals,
        init_X,
        init_r,
        2,
        8,
        noise_seed=9,
        candidate_ids=np.zeros(6, dtype=np.int64),
    )
    assert np.abs(e_other - e_all).max() > 1e-5 and np.abs(e_same[1:] - e_all[1:]).max() > 1e-5


def test_candidate_noise_streams_are_per_candidate() -> None:
    both = candidate_noise(3, np.array([4, 7]), 2, 5)
    assert both.shape == (5, 4, 6) and both.dtype == np.float32
    np.testing.assert_array_equal(both[:, 2:], candidate_noise(3, np.array([7]), 2, 5))
    assert abs(float(both.std()) - 1.0) < 0.5 and not np.allclose(both[:, :2], both[:, 2:])


def test_imagined_evaluation_rejects_bad_goals() -> None:
    with pytest.raises(DlotkError, match="shape"):
        imagined_evaluation(
            TranslatingElites(),
            toward_goal,
            EnvConfig(),
            np.zeros((3, 12, 2)),
            START,
            POSE,
            1,
            2,
            noise_seed=0,
        )
    bad = np.stack([START, START])
    bad[1, 3, 0] = np.nan
    with pytest.raises(DlotkError, match="NaN"):
        imagined_evaluation(
            TranslatingElites(), toward_goal, EnvConfig(), bad, START, POSE, 1, 2, noise_seed=0
        )


# -- the generator behind the trainer's interface ---------------------------------------------------


def _context(epoch: int, model: object, seed: int = 0) -> object:
    from dlotk.rl.buffers import ReplayBuffer
    from dlotk.rl.goals import GoalContext
    from dlotk.rl.sac import SAC, SACConfig
    from dlotk.sim.env import Scenario, make_observation

    rng = np.random.default_rng(5)
    n = 120
    X = START[None] + rng.uniform(-0.08, 0.08, (n, 1, 2))
    r = np.repeat(POSE[None], n, axis=0)
    obs = make_observation(np.repeat(START[None], n, 0), r, X)
    nxt = make_observation(X, r, X)
    real = ReplayBuffer(1000)
    real.add(obs, np.zeros((n, 6)), np.zeros(n), nxt, np.zeros(n, bool), np.zeros(n, bool))
    cfg = EnvConfig()
    scenario = Scenario(cfg)
    agent = SAC(SACConfig(hidden=(8, 8), seed=seed))
    return GoalContext(
        epoch,
        real,
        agent,
        model,
        cfg,
        np.random.default_rng(seed),  # type: ignore[arg-type]
        lambda k, g: scenario.initial_states("straight", k, g),
    )


def test_generator_chooses_reached_shapes_and_resumes_with_them() -> None:
    from dlotk.rl.curriculum import make_goal_generator
    from dlotk.rl.goals import reached_shapes

    cfg = CurriculumConfig(n_candidates=50, n_rollouts=2, horizon=3, n_goals=5)
    ctx = _context(0, TranslatingElites())
    gen = make_goal_generator("full", cfg)
    stats = gen.begin_epoch(ctx)  # type: ignore[arg-type]
    assert stats["curriculum_candidates"] == 50 and stats["curriculum_goals"] == 5
    goals = gen.goals  # type: ignore[attr-defined]
    reached = reached_shapes(ctx.real)  # type: ignore[attr-defined]
    assert goals.shape == (5, 13, 2)
    assert all(np.isclose(reached, g).all(axis=(1, 2)).any() for g in goals)  # every goal was reached
    record = gen.record  # type: ignore[attr-defined]
    assert record.e_min.shape == (50,) and record.init_X.shape == (50, 13, 2) and record.epoch == 0
    drawn = gen.sample(ctx.real, np.random.default_rng(0))  # type: ignore[attr-defined]
    assert np.isclose(goals, drawn).all(axis=(1, 2)).any()
    # Same seeds, same curriculum.
    gen2 = make_goal_generator("full", cfg)
    gen2.begin_epoch(_context(0, TranslatingElites()))  # type: ignore[arg-type]
    np.testing.assert_array_equal(gen2.goals, goals)  # type: ignore[attr-defined]
    # A resumed run keeps the epoch's goals; another generator's checkpoint is refused.
    fresh = make_goal_generator("full", cfg)
    fresh.load_state_dict(gen.state_dict())
    np.testing.assert_array_equal(fresh.goals, goals)  # type: ignore[attr-defined]
    with pytest.raises(DlotkError, match="no-diversity"):
        make_goal_generator("no-diversity", cfg).load_state_dict(gen.state_dict())


def test_generator_before_the_first_epoch_and_without_a_model() -> None:
    from dlotk.rl.curriculum import make_goal_generator
    from dlotk.rl.goals import reached_shapes

    gen = make_goal_generator("full", CurriculumConfig(n_candidates=10, n_rollouts=1, horizon=2))
    ctx = _context(-1, TranslatingElites())
    assert gen.begin_epoch(ctx) == {"curriculum_candidates": 0.0}  # type: ignore[arg-type]
    g = gen.sample(ctx.real, np.random.default_rng(0))  # type: ignore[attr-defined]
    assert np.isclose(reached_shapes(ctx.real), g).all(axis=(1, 2)).any()  # type: ignore[attr-defined]
    with pytest.raises(DlotkError, match="dynamics model"):
        gen.begin_epoch(_context(0, None))  # type: ignore[arg-type]


def test_model_free_training_refuses_a_curriculum(tmp_path: object) -> None:
    from dlotk.rl.run_config import TrainRunConfig

    with pytest.raises(ValueError, match="model-free"):
        TrainRunConfig.from_profile("sac", "cpu", tmp_path, goal_generator="full")  # type: ignore[arg-type]
    assert (
        TrainRunConfig.from_profile("mbpo", "cpu", tmp_path, goal_generator="no-diversity").goal_generator
        == "no-diversity"
    )  # type: ignore[arg-type]


@pytest.mark.parametrize("variant", ["full", "no-difficulty", "no-diversity"])
def test_each_variant_trains_end_to_end_through_the_cli(tmp_path: object, variant: str) -> None:
    import json
    from pathlib import Path

    from typer.testing import CliRunner

    from cli.main import app

    run = Path(str(tmp_path)) / variant
    args = train_args(
        "mbpo",
        run,
        **TINY_TRAIN,
        **TINY_MBPO,
        goal_generator=variant,
        curriculum_candidates=30,
        curriculum_rollouts=2,
        curriculum_horizon=3,
        curriculum_upper=0.06,
    )
    result = CliRunner().invoke(app, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    lines = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    goals = lines[-1]["goals"]
    assert goals["curriculum_candidates"] == 30 and goals["goal_selection_s"] > 0
    assert goals["curriculum_goals"] == (goals["curriculum_pool"] if variant == "no-diversity" else 20)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["run"]["goal_generator"] == variant and cfg["run"]["curriculum_horizon"] == 3
    # One record per epoch, with what was chosen.
    from dlotk.logs.curriculum_record import read_curriculum_epoch

    files = sorted((run / "curriculum").glob("epoch-*.mcap"))
    assert [f.name for f in files] == ["epoch-0000.mcap", "epoch-0001.mcap"]
    rec = read_curriculum_epoch(files[-1])
    assert rec.epoch == 1 and rec.variant == variant and len(rec.e_min) == 30
    assert len(rec.chosen) == goals["curriculum_goals"]
    # --curriculum-upper moves the band's upper end (an ablation): recorded, and the band counted by it.
    assert cfg["run"]["curriculum_upper"] == 0.06 and rec.eps_upper == 0.06
    if variant != "no-difficulty":
        assert goals["curriculum_in_band"] == int(((rec.e_min > 0.02) & (rec.e_min < 0.06)).sum())


def test_curriculum_band_is_checked(tmp_path: object) -> None:
    from dlotk.rl.curriculum import curriculum_config
    from dlotk.rl.run_config import TrainRunConfig

    with pytest.raises(ValueError, match=r"below the curriculum band's upper end, curriculum_upper=0\.015"):
        TrainRunConfig.from_profile("mbpo", "cpu", tmp_path, curriculum_upper=0.015)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"curriculum_upper=0\.9 is out of range"):
        TrainRunConfig.from_profile("mbpo", "cpu", tmp_path, curriculum_upper=0.9)  # type: ignore[arg-type]
    cfg = TrainRunConfig.from_profile("mbpo", "cpu", tmp_path, curriculum_upper=0.06)  # type: ignore[arg-type]
    assert curriculum_config(cfg, cfg.env_config()).eps_upper == 0.06


def test_curriculum_option_is_checked() -> None:
    from typer.testing import CliRunner

    from cli.main import app

    result = CliRunner().invoke(app, ["train", "mbpo", "--run-dir", "x", "--curriculum", "easy", "--quiet"])
    assert result.exit_code == 2 and "--curriculum 'easy' is not one of" in result.output


def test_affordable_candidates_follow_the_measured_rate() -> None:
    from dlotk.models import Ensemble, EnsembleConfig
    from dlotk.rl.curriculum import affordable_candidates

    model = Ensemble(EnsembleConfig(n_members=3, n_elites=2, hidden=16, device="cpu", compile=False))
    M, rec = affordable_candidates(model, 5, 20, 1e-6, floor=200, probe_states=64)
    assert M == 200 and rec["candidates"] == 200 and rec["states_per_s"] > 0  # however fast: the floor
    M, rec = affordable_candidates(model, 5, 20, 1e6, probe_states=64)
    assert M == 5000 and rec["cap"] == 5000  # never more than the paper's M
    # In between: a multiple of 100, within the budget by the rate it measured.
    budget = 2000 * 100 / rec["states_per_s"]
    M, rec = affordable_candidates(model, 5, 20, budget, floor=100, probe_states=64)
    assert M % 100 == 0 and 100 <= M <= 5000 and rec["budget_s"] == budget
    assert rec["estimated_s"] <= budget or M == 100
    with pytest.raises(DlotkError, match="must be positive"):
        affordable_candidates(model, 5, 20, float("nan"))


def test_auto_candidates_are_measured_recorded_and_kept_on_resume(tmp_path: object) -> None:
    import json
    from pathlib import Path

    from typer.testing import CliRunner

    from cli.main import app

    run = Path(str(tmp_path)) / "auto"
    untimed = {k: v for k, v in TINY_TRAIN.items() if k != "epochs"}  # each call below gives its own
    args = train_args(
        "mbpo",
        run,
        **untimed,
        **TINY_MBPO,
        curriculum_rollouts=2,
        curriculum_horizon=3,
        curriculum_budget_s=5,
    )
    result = CliRunner().invoke(app, [*args, "--epochs", "1"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    cfg = json.loads((run / "config.json").read_text())
    auto = cfg["curriculum_auto"]
    assert cfg["run"]["curriculum_candidates"] == "auto" and cfg["run"]["curriculum_budget_s"] == 5.0
    assert 200 <= auto["candidates"] <= 5000 and auto["states_per_s"] > 0 and auto["cpu"]["cores"]
    # A resumed run keeps the M it started with (here set by hand to tell it from a new measure).
    cfg["curriculum_auto"]["candidates"] = 7
    (run / "config.json").write_text(json.dumps(cfg))
    result = CliRunner().invoke(app, [*args, "--epochs", "2"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    lines = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["goals"]["curriculum_candidates"] == 7
    assert json.loads((run / "config.json").read_text())["curriculum_auto"]["candidates"] == 7
    bad = CliRunner().invoke(app, ["train", "mbpo", "--run-dir", str(run), "--curriculum-candidates", "lots"])
    assert bad.exit_code != 0 and "--curriculum-candidates 'lots' is not a number or 'auto'" in bad.output
    bad = CliRunner().invoke(app, [*args, "--curriculum-budget", "0"])
    assert bad.exit_code != 0 and "--curriculum-budget 0.0 is out of range" in bad.output


# -- the record: one MCAP file per epoch -------------------------------------------------------------


def _record(M: int = 40, seed: int = 0) -> object:
    from dlotk.logs.curriculum_record import CurriculumRecord

    rng = np.random.default_rng(seed)
    cands = START[None] + rng.normal(0, 0.03, (M, 13, 2))
    return CurriculumRecord(
        epoch=3,
        variant="full",
        n_rollouts=5,
        horizon=20,
        eps_rl=0.02,
        eps_upper=0.03,
        alpha=0.8,
        candidates=cands,
        e_min=rng.uniform(0, 0.06, M),
        sigma2=rng.random(M) * 1e-6,
        pool=np.arange(0, M, 2),
        chosen=np.array([4, 0, 10]),
        init_X=np.repeat(START[None], M, 0),
    )


def test_curriculum_record_round_trips_bit_exactly_and_rerun_reads_it(tmp_path: object) -> None:
    import os
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    from dlotk.logs.curriculum_record import epoch_path, read_curriculum_epoch, write_curriculum_epoch

    rec = _record()
    path = write_curriculum_epoch(epoch_path(Path(str(tmp_path)), 3), rec)
    assert path.name == "epoch-0003.mcap" and not list(path.parent.glob("*.partial"))
    back = read_curriculum_epoch(path)
    for name in ("candidates", "e_min", "sigma2", "pool", "chosen", "init_X"):
        np.testing.assert_array_equal(getattr(back, name), getattr(rec, name))
    assert (back.epoch, back.variant, back.horizon, back.alpha) == (3, "full", 20, 0.8)
    exe = Path(sys.executable).parent / "rerun"
    rerun = str(exe) if exe.exists() else shutil.which("rerun")
    if rerun is None:
        pytest.skip("rerun executable not installed")
    chk = subprocess.run(
        [rerun, "mcap", "check", str(path)],
        capture_output=True,
        text=True,
        check=False,
        env=dict(os.environ, RERUN_ANALYTICS="off"),
    )
    assert chk.returncode == 0, chk.stderr
    rows = {
        ln.split()[-2]: ln.split()[0]
        for ln in chk.stdout.splitlines()
        if ln.startswith(("ok", "warn", "err"))
    }
    assert {"/dlotk/curriculum", "/curriculum/candidates", "/curriculum/chosen"} <= set(rows), chk.stdout
    assert all(status == "ok" for status in rows.values()), chk.stdout


def test_bad_curriculum_files_give_one_line_errors(tmp_path: object) -> None:
    from pathlib import Path

    from dlotk.logs.curriculum_record import read_curriculum_epoch, write_curriculum_epoch

    root = Path(str(tmp_path))
    path = write_curriculum_epoch(root / "epoch-0001.mcap", _record())
    data = path.read_bytes()
    (root / "cut.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(DlotkError, match=r"cut\.mcap: truncated"):
        read_curriculum_epoch(root / "cut.mcap")
    (root / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(DlotkError, match=r"junk\.mcap: not an MCAP file"):
        read_curriculum_epoch(root / "junk.mcap")
    with pytest.raises(DlotkError, match="no such curriculum file"):
        read_curriculum_epoch(root / "missing.mcap")


def test_plot_curriculum_draws_the_epochs_and_tabulates_them(tmp_path: object) -> None:
    from pathlib import Path

    from typer.testing import CliRunner

    from cli.main import app
    from dlotk.logs.curriculum_record import epoch_path, write_curriculum_epoch

    run = Path(str(tmp_path)) / "run"
    for epoch in range(5):
        rec = _record(seed=epoch)
        rec.epoch = epoch  # type: ignore[attr-defined]
        write_curriculum_epoch(epoch_path(run, epoch), rec)  # type: ignore[arg-type]
    result = CliRunner().invoke(
        app, ["plot", "curriculum", str(run), "--panels", "3"], catch_exceptions=False
    )
    assert result.exit_code == 0, result.output
    png = run / "curriculum.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    rows = (run / "curriculum.csv").read_text().splitlines()
    assert rows[0].startswith("epoch,candidates,in_band,goals,goal_distance_mm") and len(rows) == 6
    assert "| epoch | candidates |" in result.output
    # Nothing to plot: one line saying what to run.
    empty = Path(str(tmp_path)) / "empty"
    empty.mkdir()
    bad = CliRunner().invoke(app, ["plot", "curriculum", str(empty)])
    assert bad.exit_code == 2 and "--curriculum full" in bad.output and "Traceback" not in bad.output
    bad = CliRunner().invoke(app, ["plot", "curriculum", str(run), "--panels", "0"])
    assert bad.exit_code == 2 and "--panels 0" in bad.output


@pytest.mark.parametrize("command", [["plot", "curriculum"], ["plot", "curves"]])
def test_plot_commands_have_help_with_examples(command: list[str]) -> None:
    from typer.testing import CliRunner

    from cli.main import app

    result = CliRunner().invoke(app, [*command, "--help"])
    assert (
        result.exit_code == 0
        and "Examples" in result.output
        and f"dlotk {' '.join(command)}" in result.output
    )


def test_replay_of_a_curriculum_folder_is_a_valid_rerun_recording(tmp_path: object) -> None:
    import os
    import subprocess
    import sys
    from pathlib import Path

    from typer.testing import CliRunner

    from cli.main import app
    from dlotk.logs.curriculum_record import epoch_path, write_curriculum_epoch

    run = Path(str(tmp_path)) / "run"
    for epoch in range(3):
        rec = _record(seed=epoch)
        rec.epoch = epoch  # type: ignore[attr-defined]
        write_curriculum_epoch(epoch_path(run, epoch), rec)  # type: ignore[arg-type]
    result = CliRunner().invoke(app, ["replay", str(run / "curriculum")], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    rrd = run / "curriculum.rrd"
    assert "3 curriculum epochs" in result.output and rrd.stat().st_size > 1000
    chk = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        check=False,
        env=dict(os.environ, RERUN_ANALYTICS="off"),
    )
    assert chk.returncode == 0, chk.stdout + chk.stderr
