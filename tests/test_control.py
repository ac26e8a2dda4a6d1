"""Controllers: the online Jacobian, the visual servo, the two-stage switch, gradient MPC."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from dlotk.control import (
    GradientMPC,
    JacobianConfig,
    MPCConfig,
    OnlineJacobian,
    ServoConfig,
    TwoStage,
    TwoStageConfig,
    VisualServo,
)
from dlotk.control.base import step_bound
from dlotk.control.servo import servo_step
from dlotk.errors import DlotkError
from dlotk.models import Ensemble, EnsembleConfig
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import DLOShapeEnv, make_observation, straight_pose
from dlotk.sim.explore import Explorer
from dlotk.sim.shapes import straight_shape

CFG = EnvConfig(terminate_on_success=False)
BOUND = step_bound(CFG)


def test_jacobian_recovers_a_known_linear_map() -> None:
    rng = np.random.default_rng(0)
    J = rng.normal(size=(26, 6)) * 0.5
    est = OnlineJacobian(BOUND)
    assert not est.ready
    for k in range(80):
        dr = rng.uniform(-1, 1, 6) * BOUND
        assert est.update(dr, J @ dr)
        if k == 4:
            assert not est.ready  # fewer pairs than directions
        if k == 15:
            assert est.ready
    # The exact map is the fixed point of the ridge-regularised update (noise-free pairs).
    np.testing.assert_allclose(est.jacobian(), J, atol=1e-6)
    dr = rng.uniform(-1, 1, 6) * BOUND
    np.testing.assert_allclose(est.predict(dr).reshape(-1), J @ dr, atol=1e-6)


def test_jacobian_forgets_an_old_map_and_keeps_unexcited_directions() -> None:
    rng = np.random.default_rng(1)
    J1, J2 = rng.normal(size=(26, 6)), rng.normal(size=(26, 6))
    est = OnlineJacobian(BOUND, JacobianConfig(window=30, forgetting=0.8, ridge=0.01))
    for _ in range(30):
        dr = rng.uniform(-1, 1, 6) * BOUND
        est.update(dr, J1 @ dr)
    for _ in range(40):  # the map changes: the window and the forgetting follow it
        dr = rng.uniform(-1, 1, 6) * BOUND
        est.update(dr, J2 @ dr)
    assert np.abs(est.jacobian() - J2).max() < 1e-3 * np.abs(J2).max()
    # Then motions along axis 0 only, for longer than the window: the five columns they no
    # longer excite keep their estimate (the ridge) instead of decaying to noise or zero.
    for _ in range(60):
        dr = np.zeros(6)
        dr[0] = rng.uniform(0.5, 1) * BOUND[0]
        est.update(dr, J2[:, 0] * dr[0])
    assert est.n_pairs == 30
    assert np.abs(est.jacobian() - J2).max() < 1e-3 * np.abs(J2).max()


def test_jacobian_skips_tiny_and_non_finite_motions() -> None:
    est = OnlineJacobian(BOUND)
    assert not est.update(BOUND * 0.001, np.ones(26))
    assert not est.update(BOUND * np.nan, np.ones(26))
    assert est.n_pairs == 0
    with pytest.raises(ValueError, match="forgetting"):
        JacobianConfig(forgetting=1.5)


def test_servo_law_is_the_damped_pseudo_inverse() -> None:
    rng = np.random.default_rng(2)
    J = rng.normal(size=(26, 6)) * 0.01
    e = rng.normal(size=26) * 0.01
    u = servo_step(J, e, gain=0.05, damping=0.0)
    np.testing.assert_allclose(u, np.clip(0.05 * np.linalg.pinv(J) @ e, -1, 1), atol=1e-9)
    big = servo_step(J, 100 * e, gain=1.0, damping=0.0)
    assert np.abs(big).max() == pytest.approx(1.0)  # clipped to the step bounds


def _small_deformation_target(env: DLOShapeEnv, steps: int, seed: int) -> np.ndarray:
    obs, _ = env.reset(seed=1)
    ex = Explorer(CFG, "scripted", np.random.default_rng(seed))
    for _ in range(steps):
        obs, *_ = env.step(ex.act(obs)[0])
    return env.X.copy()


def test_servo_converges_on_a_small_deformation_in_the_simulator() -> None:
    env = DLOShapeEnv(CFG)
    target = _small_deformation_target(env, 3, seed=3)
    servo = VisualServo(CFG)
    obs, info = env.reset(seed=1, options={"goal": target})
    servo.reset(target)
    assert 0.015 < info["error"] < 0.04
    errors, stages = [], []
    for _ in range(150):
        dr, ainfo = servo.act(obs)
        assert np.all(np.abs(dr.reshape(-1)) <= BOUND + 1e-12)
        obs, _, term, _, info = env.step(dr.reshape(-1))
        servo.executed(info["dr"])
        errors.append(info["error"])
        stages.append(ainfo["stage"])
        assert not term, info["end_reason"]
    assert stages[0] == "probe" and stages[-1] == "servo"
    assert min(errors) < 0.002 and errors[-1] < 0.003


class _ScriptedPolicy:
    """A stand-in for the RL policy: a fixed increment, recording what it was asked."""

    name = "rl"

    def __init__(self) -> None:
        self.calls = 0
        self.goal: Any = None

    def reset(self, goal: Any = None) -> None:
        self.goal = goal

    def act(self, observation: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        self.calls += 1
        return np.full((2, 3), 1e-3), {"stage": "rl"}


def test_two_stage_switches_at_eps_with_hysteresis_and_feeds_the_jacobian() -> None:
    L = CFG.material.length
    goal, r = straight_shape(L), straight_pose(L)
    policy = _ScriptedPolicy()
    ctrl = TwoStage(policy, CFG, TwoStageConfig(eps=0.03, hysteresis=0.01))
    ctrl.reset(goal)

    def obs_at(error: float) -> np.ndarray:
        # A uniform shift of every keypoint by `error` gives exactly that RMS error.
        return make_observation(goal + np.array([0.0, error]), r, goal)

    stages = [ctrl.act(obs_at(e))[1]["stage"] for e in (0.05, 0.031, 0.0301)]
    assert stages == ["rl", "rl", "rl"] and policy.calls == 3
    assert ctrl.servo.jacobian.n_pairs == 2  # every RL transition reached the estimator
    assert ctrl.act(obs_at(0.0299))[1]["stage"] in ("servo", "probe")  # below eps: the servo
    assert ctrl.act(obs_at(0.035))[1]["stage"] != "rl"  # inside the hysteresis band
    assert ctrl.act(obs_at(0.041))[1]["stage"] == "rl"  # above eps + hysteresis: back to RL
    assert ctrl.switches == 2 and policy.calls == 4


def test_controllers_reject_bad_observations() -> None:
    servo = VisualServo(CFG)
    servo.reset()
    with pytest.raises(DlotkError, match="58"):
        servo.act(np.zeros(10))
    bad = make_observation(straight_shape(0.5), straight_pose(0.5), straight_shape(0.5))
    bad[3] = np.nan
    with pytest.raises(DlotkError, match="NaN"):
        servo.act(bad)
    with pytest.raises(ValueError, match="gain"):
        ServoConfig(gain=0.0)
    with pytest.raises(ValueError, match="eps"):
        TwoStageConfig(eps=-1.0)


def _tiny_model() -> Ensemble:
    torch.manual_seed(0)
    m = Ensemble(EnsembleConfig(n_members=2, n_elites=1, hidden=16, compile=False, device="cpu"))
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 13, 2)) * 0.1
    dr = rng.uniform(-1, 1, (200, 6)) * BOUND
    m.fit_normalizer(X, dr, rng.normal(size=(200, 13, 2)) * 0.005)
    return m


def test_mpc_reduces_its_cost_within_the_bounds() -> None:
    model = _tiny_model()
    mpc = GradientMPC(model, CFG, MPCConfig(horizon=5, iterations=25, lr=0.3))
    L = CFG.material.length
    X = straight_shape(L)
    goal = X + np.array([0.0, 0.03])
    mpc.reset(goal)
    dr, info = mpc.act(make_observation(X, straight_pose(L), goal))
    assert info["stage"] == "mpc" and np.all(np.abs(dr.reshape(-1)) <= BOUND + 1e-9)
    costs = mpc.last_costs
    assert len(costs) == 25 and min(costs) < costs[0] - 1e-4
    assert info["predicted_cost"] == pytest.approx(min(costs))
    # The model's own parameters collect no gradient from the optimisation.
    assert all(p.grad is None for p in model.parameters())
    # Warm start: the next step starts from the shifted solution, not from zero.
    assert np.abs(mpc._z).sum() > 0
    with pytest.raises(DlotkError, match="member"):
        GradientMPC(model, CFG, MPCConfig(member=5))


def test_mpc_in_lockstep_decides_as_each_episode_would_alone() -> None:
    model = _tiny_model()
    L = CFG.material.length
    X = straight_shape(L)
    goals = [X + np.array([0.0, d]) for d in (0.03, -0.02, 0.05)]
    obs = [make_observation(X, straight_pose(L), g) for g in goals]
    together = GradientMPC(model, CFG, MPCConfig(iterations=10))
    together.reset_batch(list(goals))
    first, _ = together.act_batch(obs, [0, 1, 2])
    # A later step for rows 0 and 2 only (row 1 ended) uses their own warm starts.
    second, infos = together.act_batch([obs[0], obs[2]], [0, 2])
    for row, g in enumerate(goals):
        alone = GradientMPC(model, CFG, MPCConfig(iterations=10))
        alone.reset(g)
        dr1, _ = alone.act(obs[row])
        np.testing.assert_allclose(first[row], dr1, atol=1e-5)
        if row != 1:
            dr2, info = alone.act(obs[row])
            k = [0, 2].index(row)
            np.testing.assert_allclose(second[k], dr2, atol=1e-5)
            assert infos[k]["predicted_cost"] == pytest.approx(info["predicted_cost"], abs=1e-5)
    with pytest.raises(ValueError, match="observations"):
        together.act_batch(obs[:2], [0])


def test_runner_runs_mpc_cases_side_by_side_with_the_same_results() -> None:
    from dataclasses import replace

    from dlotk.eval.runner import RunConfig, run_lockstep
    from dlotk.eval.suites import resolve_suite

    cases = resolve_suite("diverse").cases[:2]
    env_cfg = replace(CFG, max_steps=4)
    cfg = RunConfig(env=env_cfg, max_steps=4)
    mpc = GradientMPC(_tiny_model(), env_cfg, MPCConfig(iterations=3))
    both = run_lockstep(mpc, "mpc", cases, cfg, [DLOShapeEnv(env_cfg), DLOShapeEnv(env_cfg)], [None, None])
    for case, r in zip(cases, both, strict=True):
        (alone,) = run_lockstep(mpc, "mpc", [case], cfg, [DLOShapeEnv(env_cfg)], [None])
        assert r.case_id == case.case_id and len(r.errors) == 5
        np.testing.assert_allclose(r.errors, alone.errors, atol=1e-6)


def test_ensemble_members_predict_like_the_selected_members() -> None:
    model = _tiny_model()
    one = model.members([1])
    rng = np.random.default_rng(3)
    X, dr = rng.normal(size=(7, 13, 2)) * 0.1, rng.uniform(-1, 1, (7, 6)) * BOUND
    a = model.predict(X, dr, torch.tensor([1]))
    b = one.predict(X, dr)
    torch.testing.assert_close(a[0], b[0], rtol=0, atol=0)
    torch.testing.assert_close(a[1], b[1], rtol=0, atol=0)
    assert one.n_members == 1 and one.elites.tolist() == [0]
    with pytest.raises(DlotkError, match="members"):
        model.members([0, 0])


def test_two_stage_hands_a_stalled_policy_over_to_the_servo() -> None:
    L = CFG.material.length
    goal, r = straight_shape(L), straight_pose(L)
    policy = _ScriptedPolicy()
    ctrl = TwoStage(
        policy, CFG, TwoStageConfig(eps=0.03, hysteresis=0.01, stall_steps=5, stall_improvement=0.002)
    )
    ctrl.reset(goal)
    obs = make_observation(goal + np.array([0.0, 0.06]), r, goal)  # parked at 60 mm
    stages = [ctrl.act(obs)[1]["stage"] for _ in range(8)]
    assert stages[:5] == ["rl"] * 5 and stages[5] != "rl" and policy.calls == 5
    # Back to the policy only if the error rises more than the hysteresis above 60 mm.
    assert ctrl.act(make_observation(goal + np.array([0.0, 0.065]), r, goal))[1]["stage"] != "rl"
    assert ctrl.act(make_observation(goal + np.array([0.0, 0.075]), r, goal))[1]["stage"] == "rl"
    # stall_steps = 0: the paper's rule alone, the policy keeps control above eps.
    paper = TwoStage(_ScriptedPolicy(), CFG, TwoStageConfig(stall_steps=0))
    paper.reset(goal)
    assert {paper.act(obs)[1]["stage"] for _ in range(40)} == {"rl"}


def test_safety_layer_keeps_every_command_inside_the_boxes_and_the_stretch_limit() -> None:
    from dlotk.sim.safety import safe_increment

    rng = np.random.default_rng(7)
    L = CFG.material.length
    limit = CFG.stretch_limit * L
    checked = 0
    while checked < 2000:
        # Poses anywhere inside the boxes' one-step margins with the DLO not overstretched,
        # requests up to 3x the step bound in any direction.
        r = np.array(
            [
                [
                    rng.uniform(b.x[0] + 0.01, b.x[1] - 0.01),
                    rng.uniform(b.y[0] + 0.01, b.y[1] - 0.01),
                    rng.uniform(b.yaw[0] + 0.05, b.yaw[1] - 0.05),
                ]
                for b in CFG.boxes
            ]
        )
        span = np.linalg.norm(r[1, :2] - r[0, :2])
        if span > 0.95 * L:
            continue
        checked += 1
        safe = safe_increment(CFG, r, rng.uniform(-3, 3, (2, 3)) * BOUND.reshape(2, 3))
        assert np.all(np.abs(safe) <= BOUND.reshape(2, 3) + 1e-12)
        nxt = r + safe
        for m, b in enumerate(CFG.boxes):
            assert b.x[0] <= nxt[m, 0] <= b.x[1] and b.y[0] <= nxt[m, 1] <= b.y[1]
            assert b.yaw[0] <= nxt[m, 2] <= b.yaw[1]
        # Never past 0.95 L by more than the second-order effect of sideways motion (< 1 mm),
        # far inside the stretch limit (1.01 L).
        assert np.linalg.norm(nxt[1, :2] - nxt[0, :2]) < 0.95 * L + 1e-3 < limit


def test_safety_layer_stops_turning_the_ends_of_a_nearly_taut_dlo() -> None:
    from dlotk.sim.safety import safe_increment

    L = CFG.material.length
    r = np.array([[-0.49 * L, 0.0, 0.1], [0.49 * L, 0.0, -0.1]])  # 0.98 L apart, ends turned
    away = np.array([[0.0, 0.0, 0.04], [0.0, 0.0, -0.04]])  # turning further from the line
    back = -away
    assert np.allclose(safe_increment(CFG, r, away)[:, 2], 0.0)
    assert np.allclose(safe_increment(CFG, r, back)[:, 2], back[:, 2])
    # Far from the limit, and in exploration's mode, turns pass untouched.
    near = np.array([[-0.3 * L, 0.0, 0.1], [0.3 * L, 0.0, -0.1]])
    assert np.allclose(safe_increment(CFG, near, away)[:, 2], away[:, 2])
    assert np.allclose(safe_increment(CFG, r, away, mode="reflect")[:, 2], away[:, 2])


def test_input_gradients_through_a_frozen_model_equal_those_of_a_trainable_one() -> None:
    model = _tiny_model()
    frozen = model.members([0, 1]).requires_grad_(False)
    rng = np.random.default_rng(4)
    X0 = torch.tensor(rng.normal(size=(3, 13, 2)) * 0.1, dtype=torch.float32)
    dr = torch.tensor(rng.uniform(-1, 1, (3, 6)) * BOUND, dtype=torch.float32)
    grads = []
    for m in (model, frozen):
        X = X0.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(m(X, dr)[0].square().sum(), [X])
        grads.append(g)
    torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=0)
    assert all(p.grad is None for p in model.parameters())
