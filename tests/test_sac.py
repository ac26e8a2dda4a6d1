"""SAC and its replay buffers: Bellman targets, target networks, entropy tuning, checkpoints,
buffer layout and mixing, and learning a small goal-reaching task."""

from __future__ import annotations

import itertools
import math
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from dlotk.constants import N_KEYPOINTS, OBS_DIM
from dlotk.errors import DlotkError
from dlotk.logs.dataset import Dataset
from dlotk.logs.types import REWARD_TERMS, EpisodeData
from dlotk.logs.writer import write_episode
from dlotk.rl import SAC, ReplayBuffer, SACConfig, SACPolicyController, TransitionBatch, sample_mixed
from dlotk.rl.sac import ObsNormalizer
from dlotk.sim.env import make_observation

SMALL = {"hidden": (32, 32), "obs_dim": 4, "act_dim": 2, "action_high": (0.1, 0.1)}


def random_buffer(n: int, obs_dim: int, act_dim: int, seed: int = 0, high: float = 0.1) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(n, obs_dim, act_dim)
    buf.add(
        rng.normal(size=(n, obs_dim)),
        rng.uniform(-high, high, (n, act_dim)),
        rng.normal(size=n),
        rng.normal(size=(n, obs_dim)),
        rng.random(n) < 0.1,
        False,
    )
    return buf


def trained(config: SACConfig, updates: int = 5, seed: int = 0) -> tuple[SAC, ReplayBuffer]:
    agent = SAC(config)
    buf = random_buffer(500, config.obs_dim, config.act_dim, seed, high=config.action_high[0])
    rng = np.random.default_rng(seed)
    for _ in range(updates):
        agent.update(buf.sample(64, rng))
    return agent, buf


# -- Bellman target, target networks, entropy --------------------------------------------------


def _mlp(ws: list[np.ndarray], bs: list[np.ndarray], x: np.ndarray) -> np.ndarray:
    for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
        x = x @ w + b
        if i < len(ws) - 1:
            x = np.maximum(x, 0.0)
    return x


def test_td_target_bootstraps_on_truncation_but_not_on_termination() -> None:
    cfg = SACConfig(**SMALL, obs_norm="none", gamma=0.9)
    agent, _ = trained(cfg, updates=20)  # online and target critics now differ
    rng = np.random.default_rng(1)
    obs, next_obs = rng.normal(size=(3, 4)), rng.normal(size=(3, 4))
    buf = ReplayBuffer(3, 4, 2)
    # Rows: terminated, truncated (time limit), neither; rewards tell them apart after sampling.
    buf.add(obs, np.zeros((3, 2)), [1.0, 2.0, 3.0], next_obs, [True, False, False], [False, True, False])
    batch = buf.sample(64, rng)
    assert set(TransitionBatch._fields) == {"obs", "action", "reward", "next_obs", "terminated"}

    agent.generator.manual_seed(123)
    target = agent.td_target(batch).numpy().astype(np.float64)

    # By hand: the same policy noise, then numpy through the *target* critics' weights.
    agent.generator.manual_seed(123)
    with torch.no_grad():
        a, logp = agent.actor.sample(batch.next_obs, agent.generator)
    x = np.concatenate([batch.next_obs.numpy(), a.numpy()], 1).astype(np.float64)

    def q_min(net: torch.nn.Module) -> np.ndarray:
        ws = [w.detach().numpy().astype(np.float64) for w in net.weights]  # type: ignore[attr-defined]
        bs = [b.detach().numpy().astype(np.float64) for b in net.biases]  # type: ignore[attr-defined]
        return np.minimum(*(_mlp([w[m] for w in ws], [b[m] for b in bs], x)[:, 0] for m in range(2)))

    r, term = batch.reward.numpy(), batch.terminated.numpy()
    v_next = q_min(agent.critic_target) - agent.alpha * logp.numpy()
    expected = r + 0.9 * (1.0 - term) * v_next
    np.testing.assert_allclose(target, expected, rtol=1e-5, atol=1e-5)
    assert np.array_equal(term, (r == 1.0).astype(np.float32))  # only the terminated row has the flag
    np.testing.assert_allclose(target[r == 1.0], 1.0, atol=1e-6)  # terminal: no bootstrap
    trunc = r == 2.0
    np.testing.assert_allclose(target[trunc], 2.0 + 0.9 * v_next[trunc], rtol=1e-5, atol=1e-5)
    assert np.all(np.abs(0.9 * v_next[trunc]) > 1e-3)  # the bootstrap term is really there
    # The online critics would give another target: the test sees which network is used.
    v_online = q_min(agent.critic) - agent.alpha * logp.numpy()
    assert np.max(np.abs(v_online - v_next)) > 1e-4


def test_log_prob_is_that_of_the_squashed_gaussian() -> None:
    agent = SAC(SACConfig(**SMALL, obs_norm="none"))
    obs = torch.randn(256, 4)
    agent.generator.manual_seed(5)
    a, logp = agent.actor.sample(obs, agent.generator)
    mean, log_std = agent.actor(obs)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()), [torch.distributions.TanhTransform(cache_size=1)]
    )
    # Recover u from the same noise to avoid atanh at saturation.
    agent.generator.manual_seed(5)
    noise = torch.randn(mean.shape, generator=agent.generator)
    u = mean + log_std.exp() * noise
    ref = dist.base_dist.log_prob(u).sum(-1) - dist.transforms[0].log_abs_det_jacobian(u, torch.tanh(u)).sum(
        -1
    )
    torch.testing.assert_close(logp, ref, rtol=1e-4, atol=1e-4)
    assert torch.all(a.abs() <= 1.0)


def test_target_networks_move_by_tau() -> None:
    agent, buf = trained(SACConfig(**SMALL, tau=0.1), updates=3)
    before = [p.detach().clone() for p in agent.critic_target.parameters()]
    agent.update(buf.sample(64, np.random.default_rng(2)))
    online = [p.detach() for p in agent.critic.parameters()]
    for old, new, on in zip(before, agent.critic_target.parameters(), online, strict=True):
        torch.testing.assert_close(new, old + 0.1 * (on - old), rtol=1e-6, atol=1e-7)
        assert not torch.equal(new, old)
    assert not any(p.requires_grad for p in agent.critic_target.parameters())


@pytest.mark.parametrize("target_entropy, direction", [(-6.0, -1), (5.0, +1)])
def test_alpha_moves_toward_the_target_entropy(target_entropy: float, direction: int) -> None:
    # The initial 2-D policy has an entropy of about 0 nats: above -6 (alpha must fall), below
    # +5 (more than the 2 log 2 = 1.39 a [-1, 1]^2 action can have: alpha must rise).
    agent, _ = trained(SACConfig(**SMALL, target_entropy=target_entropy, alpha_lr=1e-2), updates=0)
    buf = random_buffer(500, 4, 2)
    rng = np.random.default_rng(0)
    alphas = [agent.alpha]
    for _ in range(30):
        m = agent.update(buf.sample(64, rng))
        assert m["alpha"] == pytest.approx(alphas[-1])  # the metric is the alpha the step used
        alphas.append(agent.alpha)
    assert direction * (alphas[-1] - alphas[0]) > 0.2 * alphas[0]
    assert all(direction * (b - a) > 0 for a, b in itertools.pairwise(alphas))
    assert SACConfig(**SMALL).entropy_target == -2.0


def test_fixed_alpha_stays_put() -> None:
    agent, _ = trained(SACConfig(**SMALL, autotune_alpha=False, init_alpha=0.3), updates=10)
    assert agent.alpha == pytest.approx(0.3)


# -- checkpoints, acting, controller ------------------------------------------------------------


def test_save_load_round_trip_is_exact(tmp_path: Path) -> None:
    agent, buf = trained(SACConfig(**SMALL, seed=3), updates=10)
    agent.save(tmp_path / "ckpt" / "sac.pt")
    loaded = SAC.load(tmp_path / "ckpt" / "sac.pt")
    assert loaded.config == agent.config and loaded.n_updates == 10
    obs = np.random.default_rng(0).normal(size=(7, 4))
    assert np.array_equal(agent.act(obs, deterministic=True), loaded.act(obs, deterministic=True))
    assert np.array_equal(agent.act(obs), loaded.act(obs))  # same policy-noise stream
    batch = buf.sample(64, np.random.default_rng(9))
    m1, m2 = agent.update(batch), loaded.update(batch)
    assert m1 == m2
    for a, b in zip(agent.state_dict()["actor"].values(), loaded.state_dict()["actor"].values(), strict=True):
        assert torch.equal(a, b)
    for a, b in zip(agent.critic_target.parameters(), loaded.critic_target.parameters(), strict=True):
        assert torch.equal(a, b)


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(DlotkError, match="does not exist"):
        SAC.load(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DlotkError, match="could not be read"):
        SAC.load(tmp_path / "bad.pt")
    agent = SAC(SACConfig(**SMALL))
    with pytest.raises(DlotkError, match="another config"):
        SAC(SACConfig(**{**SMALL, "gamma": 0.5})).load_state_dict(agent.state_dict())


def test_act_is_batched_and_within_bounds() -> None:
    agent = SAC(SACConfig(action_low=(-0.01, 0.0, -0.05, -0.01, -0.01, -0.05)))
    obs = np.random.default_rng(0).normal(size=(100, OBS_DIM))
    for det in (True, False):
        a = agent.act(obs, deterministic=det)
        assert a.shape == (100, 6) and a.dtype == np.float64
        assert np.all(a >= np.array(agent.config.low) - 1e-9)
        assert np.all(a <= np.array(agent.config.action_high) + 1e-9)
    assert agent.act(obs[0]).shape == (6,)
    # A row acts the same alone or in a batch (up to the matmul kernel's rounding).
    np.testing.assert_allclose(
        agent.act(obs[:3], deterministic=True)[1], agent.act(obs[1], deterministic=True), rtol=1e-5, atol=1e-9
    )


def test_controller_interface() -> None:
    ctrl = SACPolicyController(SAC(SACConfig()))
    obs = np.random.default_rng(0).normal(size=OBS_DIM) * 0.1
    ctrl.reset(None)
    dr, info = ctrl.act(obs)
    assert dr.shape == (2, 3) and info == {"stage": "rl"}
    assert np.array_equal(dr.reshape(-1), ctrl.agent.act(obs, deterministic=True))
    goal = np.random.default_rng(1).normal(size=(N_KEYPOINTS, 2)) * 0.1
    ctrl.reset(goal)
    dr_goal, _ = ctrl.act(obs)
    expected = ctrl.agent.act(np.concatenate([obs[: -2 * N_KEYPOINTS], goal.reshape(-1)]), deterministic=True)
    assert np.array_equal(dr_goal.reshape(-1), expected) and not np.array_equal(dr_goal, dr)
    with pytest.raises(DlotkError, match="expected"):
        ctrl.act(obs[:10])


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"gamma": 1.0}, "gamma"),
        ({"tau": 0.0}, "tau"),
        ({"batch_size": 0}, "batch_size"),
        ({"hidden": ()}, "hidden"),
        ({"critic_lr": -1.0}, "critic_lr"),
        ({"action_high": (0.1,)}, "action_high"),
        ({"action_low": (0.2,) * 6}, "action_low"),
        ({"obs_norm": "batch"}, "obs_norm"),
        ({"device": "tpu"}, "device"),
    ],
)
def test_config_validation_names_the_field(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field) as e:
        SACConfig(**kwargs)
    assert "\n" not in str(e.value)


def test_config_round_trips_through_dict() -> None:
    cfg = SACConfig(hidden=(64, 32), gamma=0.95, obs_norm="fixed")
    assert SACConfig.from_dict(cfg.to_dict()) == cfg


def test_fixed_obs_stats_are_required_and_used() -> None:
    agent = SAC(SACConfig(**SMALL, obs_norm="fixed"))
    buf = random_buffer(100, 4, 2)
    with pytest.raises(DlotkError, match="set_obs_stats"):
        agent.update(buf.sample(8, np.random.default_rng(0)))
    agent.set_obs_stats(np.ones(4), np.full(4, 2.0))
    agent.update(buf.sample(8, np.random.default_rng(0)))
    torch.testing.assert_close(agent.normalizer(torch.full((1, 4), 5.0)), torch.full((1, 4), 2.0))


def test_running_obs_normalizer_matches_numpy() -> None:
    rng = np.random.default_rng(0)
    data = rng.normal(loc=[0.25, -0.1, 1.0], scale=[0.01, 0.2, 1.5], size=(1000, 3))
    norm = ObsNormalizer(3, clip=100.0, min_std=1e-6)
    for chunk in np.array_split(data, 7):
        norm.update(torch.from_numpy(chunk.astype(np.float32)))
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(0), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(norm.var.numpy(), data.var(0), rtol=1e-4)
    z = norm(torch.from_numpy(data.astype(np.float32))).numpy()
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-3)
    np.testing.assert_allclose(z.std(0), 1.0, rtol=1e-3)


# -- buffers -------------------------------------------------------------------------------------


def _rows(n: int, start: int = 0) -> tuple[np.ndarray, ...]:
    k = np.arange(start, start + n, dtype=np.float64)
    return np.repeat(k[:, None], 3, 1), np.repeat(k[:, None], 2, 1), k, -np.repeat(k[:, None], 3, 1)


def test_ring_buffer_wraps_around() -> None:
    buf = ReplayBuffer(5, 3, 2)
    o, a, r, n = _rows(3)
    buf.add(o, a, r, n, False, False)
    assert len(buf) == 3 and buf.ptr == 3
    o, a, r, n = _rows(4, start=3)
    buf.add(o, a, r, n, [False, True, False, False], [True, False, False, False])
    assert len(buf) == 5 and buf.ptr == 2
    # Rows 0 and 1 (the oldest) were overwritten by 5 and 6.
    assert buf.reward.tolist() == [5, 6, 2, 3, 4]
    assert buf.obs[:, 0].tolist() == [5, 6, 2, 3, 4] and buf.next_obs[:, 0].tolist() == [-5, -6, -2, -3, -4]
    assert buf.terminated.tolist() == [0, 0, 0, 0, 1] and buf.truncated.tolist() == [0, 0, 0, True, 0]
    o, a, r, n = _rows(12, start=10)  # more than the capacity: only the newest 5 stay
    buf.add(o, a, r, n, False, False)
    assert sorted(buf.reward.tolist()) == [17, 18, 19, 20, 21] and buf.reward[buf.ptr - 1] == 21
    buf.add(*_rows(1, start=30), False, False)
    assert 17 not in buf.reward.tolist()  # the oldest goes first
    batch = buf.sample(100, np.random.default_rng(0))
    assert set(batch.reward.tolist()) <= {18, 19, 20, 21, 30}
    assert batch.obs.dtype == torch.float32 and tuple(batch.obs.shape) == (100, 3)


def test_growing_buffer_keeps_everything() -> None:
    buf = ReplayBuffer(2, 3, 2, grow=True)
    for s in range(0, 20, 4):
        buf.add(*_rows(4, start=s), False, False)
    assert len(buf) == 20 and buf.capacity >= 20 and buf.reward[:20].tolist() == list(range(20))


def test_buffer_input_errors() -> None:
    buf = ReplayBuffer(4, 3, 2)
    with pytest.raises(DlotkError, match="empty"):
        buf.sample(2, np.random.default_rng(0))
    with pytest.raises(DlotkError, match="both terminated and truncated"):
        buf.add(*_rows(1), True, True)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(0)
    with pytest.raises(ValueError, match="retain_epochs"):
        ReplayBuffer.for_model_rollouts(5, 100, 0)
    assert ReplayBuffer.for_model_rollouts(5, 400, 3).capacity == 6000


def _episode(rng: np.random.Generator, eid: str, T: int, end: str) -> EpisodeData:
    n = T + 1
    return EpisodeData(
        episode_id=eid,
        t=np.arange(n) * 0.2,
        X=rng.normal(size=(n, 13, 2)),
        r=rng.normal(size=(n, 2, 3)),
        goal=np.repeat(rng.normal(size=(1, 13, 2)), n, axis=0),
        error=rng.uniform(0, 0.1, size=n),
        dr=rng.normal(size=(T, 2, 3)),
        reward=rng.normal(size=T),
        terms={name: rng.normal(size=T) for name in REWARD_TERMS},
        terminated=np.eye(1, T, T - 1, dtype=bool)[0] if end == "success" else np.zeros(T, dtype=bool),
        truncated=np.eye(1, T, T - 1, dtype=bool)[0] if end == "time_limit" else np.zeros(T, dtype=bool),
        stage=["random"] * T,
        config={"seed": 0},
        end_reason=end,
    )


def _log(ds: Dataset, rng: np.random.Generator, ends: list[str], T: int = 6) -> None:
    for eid, end in zip(ds.allocate_ids(len(ends)), ends, strict=True):
        write_episode(ds.writer(eid, {"seed": 0}), _episode(rng, eid, T, end))


def test_from_transitions_layout_matches_the_env_observation(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    ds = Dataset.create(tmp_path / "d")
    _log(ds, rng, ["success", "time_limit"])
    t = ds.transitions()
    buf = ReplayBuffer.from_transitions(t)
    assert len(buf) == 12 and buf.obs_dim == OBS_DIM and buf.act_dim == 6
    np.testing.assert_array_equal(buf.obs[:12], make_observation(t.X, t.r, t.goal).astype(np.float32))
    np.testing.assert_array_equal(
        buf.next_obs[:12], make_observation(t.X_next, t.r_next, t.goal_next).astype(np.float32)
    )
    np.testing.assert_array_equal(buf.action[:12], t.dr.reshape(12, 6).astype(np.float32))
    np.testing.assert_array_equal(buf.reward[:12], t.reward.astype(np.float32))
    assert buf.terminated[:12].tolist() == t.terminated.astype(np.float32).tolist()
    assert buf.truncated[:12].tolist() == t.truncated.tolist() and t.truncated.sum() == 1

    # More episodes logged: the same buffer takes only the new ones.
    _log(ds, rng, ["time_limit", "success", "success"], T=4)
    assert buf.add_transitions(ds.transitions()) == 12
    assert len(buf) == 24
    assert buf.add_transitions(ds.transitions()) == 0


def test_mixed_sampling_fractions() -> None:
    real, syn = ReplayBuffer(100, 3, 2), ReplayBuffer(100, 3, 2)
    rng = np.random.default_rng(0)
    o, a, _, n = _rows(50)
    real.add(o, a, 0.0, n, False, False)
    # Empty synthetic buffer (before the first model rollouts): everything comes from the real one.
    b = sample_mixed(real, syn, 256, 0.99, rng)
    assert tuple(b.reward.shape) == (256,) and b.reward.eq(0).all()
    syn.add(o, a, 1.0, n, False, False)
    for frac, n_syn in [(0.99, 253), (0.01, 3), (0.5, 128), (1.0, 256), (0.0, 0)]:
        b = sample_mixed(real, syn, 256, frac, rng)
        assert int(b.reward.sum()) == n_syn, frac
    assert int(sample_mixed(real, syn, 1000, 0.99, rng).reward.sum()) == 990
    empty = ReplayBuffer(10, 3, 2)
    assert sample_mixed(empty, syn, 16, 0.5, rng).reward.eq(1).all()
    with pytest.raises(DlotkError, match="both replay buffers are empty"):
        sample_mixed(empty, ReplayBuffer(10, 3, 2), 16, 0.5, rng)
    with pytest.raises(ValueError, match="synthetic_fraction"):
        sample_mixed(real, syn, 16, 1.5, rng)


# -- learning ------------------------------------------------------------------------------------


class PointGoalEnv(gym.Env[np.ndarray, np.ndarray]):
    """A 2-D point that must come within 0.05 of a random goal; steps of at most 0.1 per axis.

    Start and goal are uniform in [-1, 1]^2. Reward: minus the distance per step, +10 on
    success (terminates); 50 steps (truncates): enough for the 2.8 diagonal at 0.14 a step.
    """

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-0.1, 0.1, shape=(2,), dtype=np.float64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-1.0, 1.0, 2)
        self.goal = self.np_random.uniform(-1.0, 1.0, 2)
        self.t = 0
        return np.concatenate([self.pos, self.goal]), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.pos = np.clip(self.pos + np.clip(action, -0.1, 0.1), -1.0, 1.0)
        self.t += 1
        dist = float(np.linalg.norm(self.pos - self.goal))
        success = dist < 0.05
        reward = -dist + (10.0 if success else 0.0)
        return (
            np.concatenate([self.pos, self.goal]),
            reward,
            success,
            self.t >= 50 and not success,
            {"is_success": success},
        )


def success_rate(policy: Any, episodes: int = 50, seed: int = 1000) -> float:
    env, wins = PointGoalEnv(), 0
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        while True:
            obs, _, term, trunc, info = env.step(policy(obs))
            if term or trunc:
                wins += bool(info["is_success"])
                break
    return wins / episodes


@pytest.fixture
def one_thread() -> Any:
    # 64-wide networks gain nothing from a second thread, and on a loaded machine OpenMP's
    # barriers between tiny kernels cost far more than they save.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_sac_learns_to_reach_goals(one_thread: None) -> None:
    # Seeded: 0.84 success at 5000 steps (seeds 0-7 give 0.64-0.90); a random policy gets 0.08.
    env = PointGoalEnv()
    agent = SAC(SACConfig.for_env(env, hidden=(64, 64), batch_size=128, seed=0))
    buf = ReplayBuffer(10_000, 4, 2)
    rng = np.random.default_rng(0)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    for step in range(5000):
        action = env.action_space.sample() if step < 500 else agent.act(obs)
        nxt, reward, term, trunc, _ = env.step(action)
        buf.add(obs, action, reward, nxt, term, trunc)
        obs = nxt if not (term or trunc) else env.reset()[0]
        if step >= 256:
            agent.update(buf.sample(agent.config.batch_size, rng))
    env.action_space.seed(0)
    random_rate = success_rate(lambda o: env.action_space.sample())
    sac_rate = success_rate(lambda o: agent.act(o, deterministic=True))
    assert random_rate < 0.2
    assert sac_rate >= 0.6, (sac_rate, random_rate)


def test_q_bounds_clamp_the_target_and_grad_norm_is_clipped() -> None:
    from dlotk.rl.buffers import TransitionBatch

    n = 64
    g = torch.Generator().manual_seed(0)
    batch = TransitionBatch(
        torch.randn(n, 58, generator=g),
        torch.zeros(n, 6),
        torch.full((n,), 1e6),
        torch.randn(n, 58, generator=g),
        torch.zeros(n),
    )
    agent = SAC(SACConfig(q_bounds=(-100.0, 50.0), max_grad_norm=1e-3, obs_norm="none", init_alpha=0.01))
    # The upper bound leaves room for the entropy bonus: alpha 6 log 2 per future step.
    allowance = 0.01 * 6 * math.log(2.0) * 0.99 / 0.01
    torch.testing.assert_close(agent.td_target(batch), torch.full((n,), 50.0 + allowance))
    low = TransitionBatch(batch.obs, batch.action, torch.full((n,), -1e6), batch.next_obs, batch.terminated)
    assert torch.all(agent.td_target(low) == -100.0)
    before = [p.detach().clone() for p in agent.critic.parameters()]
    agent.update(batch)
    # Adam's first step moves each weight by about lr whatever the gradient's size, so the
    # clipping shows in the gradient, not the step: check the norm Adam was given.
    norm = torch.nn.utils.get_total_norm([p.grad for p in agent.critic.parameters()])
    assert float(norm) <= 1e-3 * 1.0001
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.critic.parameters(), strict=True))
    with pytest.raises(ValueError, match="q_bounds"):
        SACConfig(q_bounds=(1.0, -1.0))
    with pytest.raises(ValueError, match="max_grad_norm"):
        SACConfig(max_grad_norm=0.0)


def test_bf16_autocast_keeps_the_losses_and_q_of_float32() -> None:
    # Same seed, same weights, same batch: under bf16 autocast (hidden layers in bf16, output
    # layers and losses in float32) the first update's losses, which are computed before any
    # weight moves, and the critics' Q stay within about 1 % of float32's. (Later updates drift
    # apart by design: Adam's first steps are sign-like, and bf16 noise flips the sign of
    # near-zero gradient elements.)
    rng = np.random.default_rng(0)
    n = 512
    buf = ReplayBuffer(n)
    buf.add(
        rng.normal(size=(n, OBS_DIM)),
        rng.uniform(-0.01, 0.01, (n, 6)),
        rng.normal(size=n),
        rng.normal(size=(n, OBS_DIM)),
        np.zeros(n, bool),
        np.zeros(n, bool),
    )
    first = []
    for bf16 in (False, True):
        agent = SAC(SACConfig(hidden=(64, 64), bf16=bf16, seed=0))
        first.append(agent.update(buf.sample(128, np.random.default_rng(1))))
    for key in ("q_loss", "policy_loss", "q_mean", "entropy"):
        assert first[1][key] == pytest.approx(first[0][key], rel=1e-2, abs=1e-3), key
    x = torch.as_tensor(rng.normal(size=(64, OBS_DIM + 6)), dtype=torch.float32)
    with torch.no_grad():
        q32 = agent.critic(x).float()
        with agent._autocast():
            q16 = agent.critic(x).float()
    assert (q16 - q32).abs().median() <= 1e-2 * q32.abs().median()


def test_critic_pair_matches_two_passes_and_keeps_the_policy_pass_off_the_weights() -> None:
    from dlotk.rl.sac import EnsembleMLP

    gen = torch.Generator().manual_seed(0)
    net = EnsembleMLP(2, OBS_DIM + 6, (32, 16), 1, gen)
    x = torch.randn(20, OBS_DIM, generator=gen)
    y = torch.randn(20, 6, generator=gen)
    y_pi = torch.randn(20, 6, generator=gen, requires_grad=True)
    q, q_pi = net.forward_pair(x, y, y_pi)
    torch.testing.assert_close(q, net(torch.cat([x, y], 1)), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(q_pi, net(torch.cat([x, y_pi], 1)), rtol=1e-6, atol=1e-6)
    # The policy's pass: a gradient for its actions, none for any weight.
    q_pi.sum().backward()
    assert y_pi.grad is not None and y_pi.grad.abs().sum() > 0
    assert all(p.grad is None for p in net.parameters())
    y_ref = y_pi.detach().clone().requires_grad_(True)
    net(torch.cat([x, y_ref], 1), detach=True).sum().backward()
    torch.testing.assert_close(y_pi.grad, y_ref.grad, rtol=1e-5, atol=1e-6)
    # The buffer's pass trains every weight, exactly as one forward of the concatenation.
    q.sum().backward()
    grads = [torch.zeros(0) if p.grad is None else p.grad.clone() for p in net.parameters()]
    net.zero_grad(set_to_none=True)
    net(torch.cat([x, y], 1)).sum().backward()
    for g, p in zip(grads, net.parameters(), strict=True):
        torch.testing.assert_close(g, p.grad, rtol=1e-5, atol=1e-6)


def _agent_state(agent: SAC) -> list[torch.Tensor]:
    tensors = [*agent.critic.parameters(), *agent.critic_target.parameters(), *agent.actor.parameters()]
    return [t.detach() for t in [*tensors, agent.log_alpha, agent.normalizer.mean, agent.normalizer.var]]


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"q_bounds": (-5.0, 0.5), "max_grad_norm": 0.5, "obs_norm": "none"},
        {"bf16": True, "autotune_alpha": False},
    ],
    ids=["defaults", "q-bounds-and-clipping", "bf16-fixed-alpha"],
)
def test_update_many_in_concurrent_halves_is_the_sequential_update(kwargs: dict[str, Any]) -> None:
    # The halves split one update across two threads; with the same batches, the same noise
    # drawn in the same order and one Adam step, parameters, targets, temperature,
    # normaliser, generator and metrics must be update()'s (float rounding at most).
    n = 12
    buf = random_buffer(500, OBS_DIM, 6, seed=3, high=0.01)
    agents, metrics = [], []
    for concurrent in (None, False, True):
        agent = SAC(SACConfig(hidden=(64, 32), batch_size=64, seed=5, **kwargs))
        rng = np.random.default_rng(7)
        if concurrent is None:  # the reference: n calls of update(), averaged
            rows = [agent.update(buf.sample(64, rng)) for _ in range(n)]
            metrics.append({k: float(np.mean([r[k] for r in rows])) for k in rows[0]})
        else:
            metrics.append(agent.update_many(partial(buf.sample, 64, rng), n, concurrent=concurrent))
        agents.append(agent)
        assert agent.n_updates == n
    for agent, m in zip(agents[1:], metrics[1:], strict=True):
        for a, b in zip(_agent_state(agents[0]), _agent_state(agent), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        assert m == pytest.approx(metrics[0], rel=1e-5, abs=1e-6)
        assert torch.equal(agent.generator.get_state(), agents[0].generator.get_state())
    assert agents[2].update_many(lambda: buf.sample(64, np.random.default_rng(0)), 0) == {}


def test_update_many_passes_on_errors_from_either_half_and_the_sampler() -> None:
    buf = random_buffer(200, OBS_DIM, 6)
    rng = np.random.default_rng(0)
    agent = SAC(SACConfig(hidden=(32, 32), obs_norm="fixed"))
    with pytest.raises(DlotkError, match="set_obs_stats"):
        agent.update_many(lambda: buf.sample(32, rng), 3, concurrent=True)
    agent = SAC(SACConfig(hidden=(32, 32)))
    calls = []

    def failing() -> TransitionBatch:  # the second batch is drawn on the helper thread
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("sampler broke")
        return buf.sample(32, rng)

    with pytest.raises(RuntimeError, match="sampler broke"):
        agent.update_many(failing, 3, concurrent=True)
    assert agent.n_updates == 1
    # A batch of the wrong width fails inside the halves, and neither waits for the other.
    bad = buf.sample(32, rng)
    bad = TransitionBatch(bad.obs[:, :10], bad.action, bad.reward, bad.next_obs[:, :10], bad.terminated)
    with pytest.raises(RuntimeError):
        agent.update_many(lambda: bad, 2, concurrent=True)
    # The agent still updates afterwards, and the caller's thread count was never changed.
    threads = torch.get_num_threads()
    agent.update_many(lambda: buf.sample(32, rng), 2, concurrent=True)
    assert torch.get_num_threads() == threads
    with pytest.raises(ValueError, match="n must be"):
        agent.update_many(lambda: buf.sample(32, rng), -1)
