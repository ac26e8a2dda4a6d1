"""The simulator: physics against beam theory, the gymnasium API, safety rules, vector env."""

from __future__ import annotations

import json
import math
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dlotk.sim  # noqa: F401  (registers the env id)
from dlotk.constants import ENV_ID, N_KEYPOINTS
from dlotk.errors import DlotkError, GoalError
from dlotk.logs.dataset import Dataset
from dlotk.sim.config import EnvConfig, RewardConfig, WorkspaceBox
from dlotk.sim.env import DLOShapeEnv, VecDLOEnv, straight_pose
from dlotk.sim.explore import Explorer
from dlotk.sim.model import MaterialParams, build_model
from dlotk.sim.physics import BatchSim
from dlotk.sim.rules import EpisodeRules
from dlotk.sim.shapes import load_goals, shape_error, straight_shape, validate_goal


def _tip_deflection(material: MaterialParams, load: float) -> float:
    """Static tip deflection of the chain clamped at the left end under a transverse tip load."""
    m = build_model(material, right_end="free")
    d = mujoco.MjData(m)
    last = m.body(f"link_{material.n_links - 1}").id
    mujoco.mj_forward(m, d)
    # xfrc_applied acts at the body's centre of mass; add the moment that moves it to the tip.
    lever = material.segment / 2
    d.xfrc_applied[last] = [0.0, load, 0.0, 0.0, 0.0, load * lever]
    mujoco.mj_step(m, d, nstep=int(15.0 / m.opt.timestep))  # 15 s >> the 1 s relaxation time
    tip = d.site_xpos[m.site("cable_end").id]
    assert np.abs(d.qvel).max() < 1e-6, "not at rest"
    return float(tip[1])


def test_bending_matches_euler_bernoulli_cantilever() -> None:
    # delta = P L^3 / (3 EI) for small deflection (here 0.5 % of L). The discrete chain with
    # k = EI/l at the 39 link joints is stiffer by the factor sum(m^2)/(n^3/3) = 0.963
    # for n = 40, so 5 % is the stated tolerance.
    material = MaterialParams()
    ei = material.flexural_rigidity
    assert ei == pytest.approx(5e6 * math.pi * 0.005**4 / 4)
    assert material.joint_stiffness == pytest.approx(0.196, rel=0.01)
    delta_target = 0.0025
    load = 3 * ei * delta_target / material.length**3
    delta = _tip_deflection(material, load)
    assert delta == pytest.approx(delta_target, rel=0.05)


def test_stiffness_scale_scales_deflection() -> None:
    base = MaterialParams()
    load = 3 * base.flexural_rigidity * 0.0025 / base.length**3
    d1 = _tip_deflection(base, load)
    d10 = _tip_deflection(MaterialParams(stiffness_scale=10.0), load)
    assert d1 / d10 == pytest.approx(10.0, rel=0.02)


def test_check_env_passes() -> None:
    env = DLOShapeEnv()
    check_env(env, skip_render_check=True)


def test_registered_id_makes_the_env() -> None:
    env = gym.make(ENV_ID)
    obs, info = env.reset(seed=3)
    assert obs.shape == (58,)
    assert "error" in info
    env.close()


def _run(env: DLOShapeEnv, seed: int, steps: int) -> list[np.ndarray]:
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(steps):
        obs, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 6) * env.action_space.high)
        out.append(obs)
        if term or trunc:
            break
    return out


def test_same_seed_is_deterministic() -> None:
    a = _run(DLOShapeEnv(EnvConfig(terminate_on_success=False)), seed=7, steps=15)
    b = _run(DLOShapeEnv(EnvConfig(terminate_on_success=False)), seed=7, steps=15)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_observation_layout_and_reward_terms() -> None:
    env = DLOShapeEnv()
    goal = straight_shape(0.5) + np.array([0.0, 0.02])
    obs, info = env.reset(seed=0, options={"goal": goal})
    np.testing.assert_allclose(obs[:26].reshape(13, 2), env.X)
    np.testing.assert_allclose(obs[26:32].reshape(2, 3), env.r)
    np.testing.assert_allclose(obs[32:].reshape(13, 2), goal)
    assert info["error"] == pytest.approx(0.02, abs=1e-6)
    dr = np.array([0.0, 0.01, 0.0, 0.0, 0.01, 0.0])
    obs, reward, term, trunc, info = env.step(dr)
    terms = info["reward_terms"]
    assert set(terms) == {"error", "milestone", "success", "unsafe"} and terms["unsafe"] == 0.0
    assert reward == pytest.approx(sum(terms.values()))
    assert terms["error"] == pytest.approx(-10.0 * info["error"])
    # Moving both grippers 1 cm up brings the straight DLO close to the raised goal.
    assert info["error"] < 0.02 and info["is_success"] and term and not trunc
    assert terms["success"] == 10.0


def test_milestones_pay_once() -> None:
    cfg = EnvConfig(reward=RewardConfig(milestones=(0.035, 0.025), success_threshold=0.001))
    env = DLOShapeEnv(cfg)
    goal = straight_shape(0.5) + np.array([0.0, 0.04])
    env.reset(seed=0, options={"goal": goal})
    paid = []
    for dy in (0.01, 0.01, -0.01, 0.01):  # error 30, 20, 30, 20 mm
        _, _, _, _, info = env.step(np.array([0.0, dy, 0.0, 0.0, dy, 0.0]))
        paid.append(info["reward_terms"]["milestone"])
    # 40 -> 30 mm passes 35 mm; 30 -> 20 mm passes 25 mm; going back and forth pays nothing.
    assert paid == [1.0, 1.0, 0.0, 0.0]


def test_actions_are_clipped_to_the_step_bounds() -> None:
    env = DLOShapeEnv()
    env.reset(seed=0)
    r0 = env.r
    _, _, _, _, info = env.step(np.array([1.0, -1.0, 1.0, 0.0, 0.0, -1.0]))
    np.testing.assert_allclose(info["dr"], [[0.01, -0.01, 0.05], [0.0, 0.0, -0.05]])
    np.testing.assert_allclose(env.r - r0, info["dr"])


def test_leaving_the_box_terminates() -> None:
    boxes = (WorkspaceBox(x=(-0.40, -0.05), y=(-0.015, 0.2)), WorkspaceBox(x=(0.05, 0.40), y=(-0.2, 0.2)))
    env = DLOShapeEnv(EnvConfig(boxes=boxes, terminate_on_success=False))
    env.reset(seed=0)
    _, _, term, trunc, info = env.step(np.array([0.0, -0.01, 0.0, 0.0, 0.0, 0.0]))
    assert not term
    _, _, term, trunc, info = env.step(np.array([0.0, -0.01, 0.0, 0.0, 0.0, 0.0]))
    assert term and not trunc and info["end_reason"] == "out_of_bounds"
    with pytest.raises(DlotkError):
        env.step(np.zeros(6))


def test_pulling_apart_overstretches() -> None:
    env = DLOShapeEnv(EnvConfig(terminate_on_success=False))
    env.reset(seed=0)
    _, _, term, _, info = env.step(np.array([-0.0005, 0.0, 0.0, 0.0, 0.0, 0.0]))
    assert not term  # the weld gives 0.5 mm: within the 2 mm clamp-gap limit
    _, _, term, _, info = env.step(np.array([-0.003, 0.0, 0.0, 0.0, 0.0, 0.0]))
    assert term and info["end_reason"] == "overstretch"


@pytest.mark.parametrize(
    "push",
    [
        [0.0, 0.0, 0.0, -0.01, 0.0, 0.0],  # the right gripper 10 mm towards the left
        [0.01, 0.0, 0.0, -0.01, 0.0, 0.0],  # both 10 mm inwards
        [0.0, 0.0, 0.0, -0.002, 0.0, 0.0],  # a 2 mm push
    ],
)
def test_pushing_the_straight_dlo_together_buckles_it(push: list[float]) -> None:
    # Pure axial compression of the straight start: the cable must bow sideways and stay in
    # both clamps (the right end within 0.1 mm of its gripper), not have the weld give way.
    env = DLOShapeEnv(EnvConfig(terminate_on_success=False))
    env.reset(seed=0)
    for _ in range(3):
        _, _, term, _, info = env.step(np.array(push))
        assert not term, info["end_reason"]
        X, r = env.X, env.sim.pose[0]
        assert np.linalg.norm(X[-1] - r[1, :2]) < 1e-4
        assert np.abs(X[:, 1]).max() > 0.01


def test_without_the_imperfection_the_straight_dlo_cannot_buckle() -> None:
    # Why MaterialParams.imperfection exists: the perfectly straight chain has no sideways
    # force to grow from, so pushing its ends together pulls the right end out of its clamp.
    cfg = EnvConfig(material=MaterialParams(imperfection=0.0), terminate_on_success=False)
    env = DLOShapeEnv(cfg)
    env.reset(seed=0)
    _, _, term, _, info = env.step(np.array([0.0, 0.0, 0.0, -0.01, 0.0, 0.0]))
    assert term and info["end_reason"] == "overstretch"
    assert np.abs(env.X[:, 1]).max() < 1e-9


def test_the_imperfection_is_invisible_in_the_straight_start() -> None:
    material = MaterialParams()
    # The stress-free bow: both clamped links along the chord, the far end on it, 10 um high.
    heading = np.concatenate([[0.0], np.cumsum(material.rest_angles())])
    y = np.cumsum(material.segment * np.sin(heading))
    assert heading[-1] == pytest.approx(0.0, abs=1e-15)
    assert y[-1] == pytest.approx(0.0, abs=1e-15)
    assert np.abs(y).max() == pytest.approx(material.imperfection)
    # Held straight for 2 s, the DLO stays within 10 um of the line: far below any tracker.
    env = DLOShapeEnv(EnvConfig(terminate_on_success=False))
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.zeros(6))
    X = env.X
    assert np.abs(X - straight_shape(material.length)).max() < 1e-5


def test_gripper_distance_limit() -> None:
    env = DLOShapeEnv(EnvConfig(terminate_on_success=False, max_clamp_gap=0.1))
    env.reset(seed=0)
    _, _, term, _, info = env.step(np.array([-0.004, 0.0, 0.0, 0.0, 0.0, 0.0]))
    assert not term  # 4 mm past full length is within the 1.01 L limit
    _, _, term, _, info = env.step(np.array([-0.002, 0.0, 0.0, 0.0, 0.0, 0.0]))
    assert term and info["end_reason"] == "overstretch"


def test_time_limit_truncates_and_does_not_terminate() -> None:
    env = DLOShapeEnv(EnvConfig(max_steps=3, terminate_on_success=False))
    env.reset(seed=0)
    flags = [env.step(np.zeros(6))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


@pytest.mark.parametrize("mode", ["random", "scripted"])
def test_long_random_runs_stay_finite_and_inextensible(mode: str) -> None:
    cfg = EnvConfig(max_steps=300, terminate_on_success=False)
    venv = VecDLOEnv(4, cfg, nthread=2)
    explorers = [Explorer(cfg, mode, np.random.default_rng(i)) for i in range(4)]
    obs = np.stack([venv.reset_one(i, seed=i)[0] for i in range(4)])
    spacing = 0.5 / (N_KEYPOINTS - 1)
    steps = 0
    alive = np.ones(4, dtype=bool)
    while alive.any() and steps < 1200:
        ids = np.flatnonzero(alive)
        acts = np.stack([explorers[i].act(obs[i])[0] for i in ids])
        o, _, term, trunc, _ = venv.step(acts, ids)
        obs[ids] = o
        steps += len(ids)
        assert np.all(np.isfinite(o))
        gaps = np.linalg.norm(np.diff(venv.X[ids], axis=1), axis=2)
        # A chord is never longer than its arc (no stretching), most keypoint gaps stay
        # within 1 % of L/12, and only tight bends (radius down to about 15 mm, where a
        # gripper's yaw bends the DLO right at the clamp) shorten one by up to 25 %.
        assert gaps.max() <= spacing * 1.002
        assert np.median(gaps) >= spacing * 0.99
        assert gaps.min() >= spacing * 0.75
        # The welded right end follows its gripper (MuJoCo's weld is soft, and gives most
        # when the DLO is pulled taut; past the stretch limit the episode has failed).
        end_gap = np.linalg.norm(venv.X[ids, -1] - venv.sim.pose[ids, 1, :2], axis=1)
        sep = np.linalg.norm(venv.sim.pose[ids, 1, :2] - venv.sim.pose[ids, 0, :2], axis=1) / 0.5
        running = ~term
        assert np.all(end_gap[running & (sep < 0.97)] < 5e-4)
        assert np.all(end_gap[running] <= cfg.max_clamp_gap)
        alive[ids[term | trunc]] = False
    if mode == "scripted":
        assert steps > 900  # the shield keeps the walk safe most of the time


def test_vector_env_matches_single_env_and_thread_count() -> None:
    cfg = EnvConfig(terminate_on_success=False)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (12, 3, 6)) * np.tile([0.01, 0.01, 0.05], 2)
    # Push the grippers together so that no episode ends by overstretching.
    actions[..., 0] = np.abs(actions[..., 0])
    actions[..., 3] = -np.abs(actions[..., 3])
    results = []
    for nthread in (1, 2):
        venv = VecDLOEnv(3, cfg, nthread=nthread)
        for i in range(3):
            venv.reset_one(i, seed=i)
        for a in actions:
            venv.step(a)
        results.append(venv.X.copy())
    np.testing.assert_array_equal(results[0], results[1])
    env = DLOShapeEnv(cfg)
    env.reset(seed=1)
    for a in actions:
        env.step(a[1])
    np.testing.assert_array_equal(env.X, results[0][1])


def test_goal_validation_errors() -> None:
    with pytest.raises(GoalError, match="shape"):
        validate_goal(np.zeros((12, 2)), 0.5)
    bad = straight_shape(0.5)
    bad[3, 0] = np.nan
    with pytest.raises(GoalError, match="NaN"):
        validate_goal(bad, 0.5)
    with pytest.raises(GoalError, match="cannot be reached"):
        validate_goal(straight_shape(0.6), 0.5)
    assert validate_goal(straight_shape(0.5).reshape(-1), 0.5).shape == (13, 2)
    env = DLOShapeEnv()
    with pytest.raises(GoalError):
        env.reset(options={"goal": straight_shape(0.7)})


def test_goal_files(tmp_path) -> None:  # type: ignore[no-untyped-def]
    goals = np.stack([straight_shape(0.5), straight_shape(0.5) + 0.01])
    np.save(tmp_path / "g.npy", goals)
    np.testing.assert_array_equal(load_goals(tmp_path / "g.npy", 0.5), goals)
    (tmp_path / "g.csv").write_text(
        "# two goals\n" + "\n".join(",".join(map(str, g.reshape(-1))) for g in goals)
    )
    np.testing.assert_allclose(load_goals(tmp_path / "g.csv", 0.5), goals)
    (tmp_path / "short.csv").write_text("0,0,1,1\n")
    with pytest.raises(GoalError, match="26"):
        load_goals(tmp_path / "short.csv", 0.5)
    with pytest.raises(GoalError, match="does not exist"):
        load_goals(tmp_path / "missing.npy", 0.5)


def test_goals_from_a_dataset_are_its_final_shapes() -> None:
    from dlotk.logs.dataset import Dataset
    from dlotk.sim.bank import datasets_dir

    root = datasets_dir() / "diverse_shapes"
    goals = load_goals(root, 0.5)
    ds = Dataset.open(root)
    assert goals.shape == (len(ds), 13, 2)
    np.testing.assert_array_equal(goals[0], ds.read(ds.episode_ids()[0]).X[-1])


def test_diverse_reset_from_a_shape_settles_close_to_it() -> None:
    env = DLOShapeEnv(EnvConfig(terminate_on_success=False))
    env.reset(seed=0)
    for _ in range(15):
        env.step(np.array([0.01, 0.004, -0.05, -0.01, 0.0, 0.05]))
    X, r = env.X.copy(), env.r.copy()
    env.reset(seed=0, options={"state": (X, r), "goal": X})
    assert shape_error(env.X, X) < 0.004
    np.testing.assert_allclose(env.r, r)


def test_material_validation() -> None:
    with pytest.raises(ValueError, match="stiffness_scale"):
        MaterialParams(stiffness_scale=-1.0)
    with pytest.raises(ValueError, match="max_step_pos"):
        EnvConfig(max_step_pos=1.0)


def test_diverse_init_samples_the_shipped_bank() -> None:
    from dlotk.sim.bank import load_shape_bank

    bank = load_shape_bank()
    assert len(bank) >= 1000
    env = DLOShapeEnv(EnvConfig(init="diverse"), shape_bank=bank)
    _, info = env.reset(seed=4)
    i = info["bank_index"]
    assert 0 <= i < len(bank)
    # Rebuilt from its keypoints and let settle, the DLO lands within a few mm of the logged state.
    assert shape_error(env.X, bank.X[i]) < 0.006
    np.testing.assert_allclose(env.r, bank.r[i])
    _, info2 = env.reset(seed=4)
    assert info2["bank_index"] == i


def test_overhead_camera_renders_the_dlo() -> None:
    env = DLOShapeEnv(render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.array([0.01, 0.005, -0.05, -0.01, 0.0, 0.05]))
    img = env.render()
    env.close()
    assert img is not None and img.shape == (480, 640, 3) and img.dtype == np.uint8
    # The blue cable is in the picture: pixels where blue clearly dominates.
    blue = (img[..., 2].astype(int) - img[..., 0].astype(int)) > 60
    assert 500 < blue.sum() < 20000


def test_batched_rules_agree_with_one_state_at_a_time() -> None:
    from dlotk.sim.rules import FAILURES, EpisodeRules

    rules = EpisodeRules(EnvConfig())
    rng = np.random.default_rng(0)
    r = np.tile(np.array([[-0.2, 0.0, 0.0], [0.2, 0.0, 0.0]]), (200, 1, 1)) + rng.normal(0, 0.12, (200, 2, 3))
    X = np.tile(straight_shape(0.5), (200, 1, 1))
    X[:, -1] = r[:, 1, :2] + rng.normal(0, 0.002, (200, 2))
    codes = rules.safety_codes(r, X)
    assert set(codes.tolist()) == {0, 1, 2}
    assert [FAILURES[c] for c in codes] == [rules.safety(r[k], X[k]) for k in range(200)]
    errors = np.array([0.2, 0.06, 0.025, 0.01])
    safe, steps = np.zeros(4, dtype=int), np.full(4, 10)
    reward, terms, success, passed = rules.rewards(errors, np.zeros((4, 4), dtype=bool), safe, steps)
    np.testing.assert_array_equal(terms["milestone"], [0, 2, 4, 4])
    np.testing.assert_array_equal(success, [False, False, False, True])
    np.testing.assert_allclose(reward, -10 * errors + terms["milestone"] + terms["success"])
    _, terms2, _, _ = rules.rewards(errors, passed, safe, steps)
    assert terms2["milestone"].sum() == 0
    # The paper's reward charges nothing for an unsafe end.
    unsafe = np.array([1, 2, 3, 0])
    _, paper, _, _ = rules.rewards(errors, passed, unsafe, steps)
    np.testing.assert_array_equal(paper["unsafe"], 0.0)


def test_hold_charges_an_unsafe_end_what_holding_its_error_would_cost() -> None:
    # Issue 19: with -10 e a step and nothing charged for an unsafe end, quitting paid.
    cfg = EnvConfig(max_steps=250, reward=RewardConfig(unsafe_cost="hold", unsafe_discount=0.99))
    rules = EpisodeRules(cfg)
    errors = np.array([0.1, 0.1, 0.1, 0.05])
    codes, steps = np.array([2, 1, 0, 2]), np.array([10, 250, 10, 249])
    reward, terms, _, _ = rules.rewards(errors, np.ones((4, 4), dtype=bool), codes, steps)
    hold = [-10 * 0.1 * sum(0.99**k for k in range(1, 241)), 0.0, 0.0, -10 * 0.05 * 0.99]
    np.testing.assert_allclose(terms["unsafe"], hold, rtol=1e-12)
    np.testing.assert_allclose(reward, terms["error"] + terms["unsafe"] + terms["success"])
    # The discounted return of quitting now equals that of holding e to the time limit.
    stay = sum(-10 * 0.1 * 0.99**k for k in range(0, 241))
    assert reward[0] == pytest.approx(stay)
    # Through the env: an overstretching step ends with the cost as its own logged term.
    env = DLOShapeEnv(cfg)
    env.reset(seed=0)
    act = np.array([-0.01, 0, 0, 0.01, 0, 0])
    for _ in range(10):
        _, rew, term, _, info = env.step(act)
        if term:
            break
    assert term and info["failure"] == "overstretch"
    assert info["reward_terms"]["unsafe"] < -10 * info["error"] * 50
    assert rew == pytest.approx(sum(info["reward_terms"].values()))
    with pytest.raises(ValueError, match="unsafe_cost"):
        RewardConfig(unsafe_cost="always")


def test_forever_charges_holding_the_error_for_ever_at_any_step() -> None:
    # What SAC's critic, bootstrapping through the time limit, values staying at e: the same at
    # every step, and above "hold", which shrinks as the time limit nears.
    errors, codes = np.array([0.1, 0.1, 0.1]), np.array([2, 1, 0])
    passed = np.ones((3, 4), dtype=bool)
    forever = EpisodeRules(EnvConfig(max_steps=250, reward=RewardConfig(unsafe_cost="forever")))
    hold = EpisodeRules(EnvConfig(max_steps=250, reward=RewardConfig(unsafe_cost="hold")))
    for t in (1, 120, 240):
        steps = np.full(3, t)
        terms = forever.rewards(errors, passed, codes, steps)[1]["unsafe"]
        np.testing.assert_allclose(terms, [-10 * 0.1 * 99, -10 * 0.1 * 99, 0.0], rtol=1e-12)
        assert terms[0] < hold.rewards(errors, passed, codes, steps)[1]["unsafe"][0]
    # Staying at e for ever from now returns what quitting now does.
    reward = forever.rewards(errors, passed, codes, np.full(3, 10))[0]
    assert reward[0] == pytest.approx(-10 * 0.1 / (1 - 0.99))
    scaled = EpisodeRules(EnvConfig(reward=RewardConfig(unsafe_cost="forever", unsafe_scale=2.0)))
    assert scaled.rewards(errors, passed, codes, np.full(3, 10))[1]["unsafe"][0] == pytest.approx(-2 * 99)


def test_unsafe_scale_makes_quitting_strictly_worse_than_holding() -> None:
    # At scale 1 a policy that expects its error to grow gains by quitting; at 2 it never does
    # unless its error more than doubles.
    errors, codes, steps = np.array([0.1, 0.1]), np.array([2, 0]), np.array([10, 10])
    passed = np.ones((2, 4), dtype=bool)
    terms = {}
    for k in (1.0, 2.0):
        rules = EpisodeRules(
            EnvConfig(max_steps=250, reward=RewardConfig(unsafe_cost="hold", unsafe_scale=k))
        )
        terms[k] = rules.rewards(errors, passed, codes, steps)[1]["unsafe"]
    np.testing.assert_allclose(terms[2.0], 2 * terms[1.0], rtol=1e-12)
    assert terms[2.0][0] < terms[1.0][0] < 0 and terms[2.0][1] == 0.0
    with pytest.raises(ValueError, match=r"unsafe_scale=0\.5 is out of range"):
        RewardConfig(unsafe_cost="hold", unsafe_scale=0.5)
    with pytest.raises(ValueError, match="use unsafe_cost 'hold'"):
        RewardConfig(unsafe_scale=2.0)


def test_a_diverging_step_is_resimulated_finer_and_never_corrupts_the_clock(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    # Both grippers pulling a straight DLO apart: near that singular configuration the coarse
    # step diverges (MuJoCo resets it and warns); the env re-simulates it at dt/4.
    from dlotk.sim.env import VecDLOEnv

    monkeypatch.chdir(tmp_path)
    venv = VecDLOEnv(1, EnvConfig(), nthread=1)
    venv.reset_one(0, seed=0, goal="initial")
    t0 = venv.sim.time(0)
    # Which pulls diverge is chaotic (a neighbouring one of 0.1 mm more or less may not); this
    # one does with the default material, and the step is deterministic.
    dr = np.array([[[-0.01, 0.002, 0.0], [0.01, -0.002, 0.0]]])
    before = mujoco.MjLogConfig.get()
    _, _, term, _, infos = venv.step(dr, np.array([0]))
    assert venv.sim.retries == 1 and not venv.sim.unstable[0]
    # MuJoCo's own warning is muted while dlotk steps (no console line, no MUJOCO_LOG.TXT),
    # and its log settings are restored afterwards.
    assert "unstable" not in capfd.readouterr().out and not (tmp_path / "MUJOCO_LOG.TXT").exists()
    after = mujoco.MjLogConfig.get()
    assert (after.logto_console, after.logto_file) == (before.logto_console, before.logto_file)
    assert venv.sim.time(0) == pytest.approx(t0 + 0.2)
    assert np.isfinite(venv.sim.state).all() and np.isfinite(venv.X).all()
    assert term[0] and infos[0]["end_reason"] == "overstretch"


def test_an_unstable_step_terminates_as_sim_unstable() -> None:
    from dlotk.sim.rules import EpisodeRules

    rules = EpisodeRules(EnvConfig())
    ep = rules.new_episode(straight_shape(0.5))
    r = np.array([[[-0.25, 0.0, 0.0], [0.25, 0.0, 0.0]]])
    _, term, _, infos = rules.outcomes(np.array([0.05]), r, None, [ep], unstable=np.array([True]))
    assert term[0] and infos[0]["end_reason"] == "sim_unstable"


@pytest.mark.parametrize("suite", ["eval_straight", "eval_diverse"])
def test_the_shipped_suites_walks_still_reach_their_targets(suite: str) -> None:
    # Each shipped case is the end of a logged walk from the straight start (made before the DLO
    # had its imperfection). Re-simulated open-loop on today's DLO, the walk must still reach the
    # case's initial state and target: the suites stay reachable by construction.
    root = Path(__file__).resolve().parents[1] / "datasets" / suite
    manifest = json.loads((root / "suite.json").read_text())
    ds = Dataset.open(root)
    cfg = EnvConfig()
    for case in manifest["cases"][:4]:
        ep = ds.read(case["episode_id"])
        sim = BatchSim(cfg, 1)
        sim.set_pose(0, straight_pose(cfg.material.length))
        shapes = [sim.keypoints()[0]] + [sim.step(dr[None])[0] for dr in ep.dr]
        assert shape_error(shapes[case["init_step"]], np.array(case["init_X"])) < 1e-4
        assert shape_error(shapes[-1], np.array(case["goal"])) < 1e-4
