"""The env as the RL ecosystem expects it: registered ids, SB3's conventions, an SB3 agent that trains.

Registration is checked in fresh interpreters, since this process has long imported
``dlotk.sim`` (which registers the ids too).
"""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from dlotk.constants import ENV_ID
from dlotk.registry import NORMALIZED_ENV_ID
from dlotk.rl.sac import SACConfig
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import DLOShapeEnv, DLOShapeNormalizedEnv

ROOT = Path(__file__).resolve().parents[1]


def _fresh(code: str) -> str:
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip()


@pytest.mark.parametrize(
    "imports",
    ["import dlotk, gymnasium", "import gymnasium, dlotk"],
)
def test_import_dlotk_registers_both_ids_in_a_fresh_interpreter(imports: str) -> None:
    out = _fresh(
        f"{imports}\n"
        "import sys\n"
        "heavy = sorted(m for m in ('dlotk.sim.env', 'mujoco', 'torch') if m in sys.modules)\n"
        f"for env_id in ({ENV_ID!r}, {NORMALIZED_ENV_ID!r}):\n"
        "    env = gymnasium.make(env_id)\n"
        "    obs, _ = env.reset(seed=0)\n"
        "    print(env_id, type(env.unwrapped).__name__, obs.dtype)\n"
        "print('heavy before make:', heavy)\n"
    )
    assert out.splitlines() == [
        f"{ENV_ID} DLOShapeEnv float64",
        f"{NORMALIZED_ENV_ID} DLOShapeNormalizedEnv float32",
        "heavy before make: []",
    ]


def test_the_module_prefixed_id_needs_no_import_of_dlotk() -> None:
    out = _fresh(
        "import gymnasium\n"
        f"env = gymnasium.make('dlotk:{NORMALIZED_ENV_ID}')\n"
        "print(type(env.unwrapped).__name__)\n"
    )
    assert out == "DLOShapeNormalizedEnv"


def test_the_normalized_env_scales_actions_to_the_step_bounds_inside() -> None:
    cfg = EnvConfig()
    plain, normal = DLOShapeEnv(cfg), DLOShapeNormalizedEnv(cfg)
    assert normal.action_space == gym.spaces.Box(-1.0, 1.0, shape=(6,), dtype=np.float32)
    assert normal.observation_space.dtype == np.float32
    assert normal.observation_space.shape == plain.observation_space.shape
    bound = cfg.step_bounds().reshape(-1)
    obs_p, _ = plain.reset(seed=3)
    obs_n, _ = normal.reset(seed=3)
    assert obs_n.dtype == np.float32 and np.array_equal(obs_n, obs_p.astype(np.float32))
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1.2, 1.2, size=6).astype(np.float32)  # beyond +-1 clips like beyond the bound
        obs_p, r_p, term_p, trunc_p, info_p = plain.step(a.astype(np.float64) * bound)
        obs_n, r_n, term_n, trunc_n, info_n = normal.step(a)
        assert np.array_equal(info_n["dr"], info_p["dr"])
        assert np.all(np.abs(info_n["dr"].reshape(-1)) <= bound)
        assert np.array_equal(obs_n, obs_p.astype(np.float32)) and obs_n in normal.observation_space
        assert (r_n, term_n, trunc_n) == (r_p, term_p, trunc_p)
        if term_p or trunc_p:
            plain.reset(seed=4)
            normal.reset(seed=4)
    # A full-scale action is the full step bound, exactly.
    normal.reset(seed=0)
    assert np.array_equal(normal.step(np.ones(6, dtype=np.float32))[4]["dr"].reshape(-1), bound)


def test_dlotk_own_trainer_still_sees_the_metric_action_space() -> None:
    env = gym.make(ENV_ID)
    bound = EnvConfig().step_bounds().reshape(-1)
    assert env.action_space == gym.spaces.Box(-bound, bound, dtype=np.float64)
    cfg = SACConfig.for_env(env)
    assert cfg.action_high == tuple(float(b) for b in bound) and cfg.action_low == tuple(
        -float(b) for b in bound
    )


def test_stable_baselines3_check_env_is_silent_on_the_normalized_id() -> None:
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make(NORMALIZED_ENV_ID))
        check_env(DLOShapeNormalizedEnv(EnvConfig(init="diverse")))
    # ... where the metric id is not SB3's convention, and check_env says so.
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        check_env(gym.make(ENV_ID))
    said = " ".join(str(w.message) for w in seen)
    assert "symmetric and normalized Box action space" in said and "dtype float64" in said


def test_an_sb3_sac_trains_a_few_hundred_steps_on_the_registered_id() -> None:
    import torch
    from stable_baselines3 import SAC

    env = gym.make(NORMALIZED_ENV_ID)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = SAC(
            "MlpPolicy",
            env,
            learning_starts=100,
            batch_size=64,
            buffer_size=1000,
            policy_kwargs={"net_arch": [64, 64]},
            seed=0,
            device="cpu",
        )
        before = [p.detach().clone() for p in model.policy.parameters()]
        model.learn(total_timesteps=300)
    assert model.num_timesteps == 300
    after = list(model.policy.parameters())
    assert all(torch.isfinite(p).all() for p in after)
    assert sum(not torch.equal(b, a) for b, a in zip(before, after, strict=True)) >= len(after) // 2
    action, _ = model.predict(env.reset(seed=1)[0], deterministic=True)
    assert action.dtype == np.float32 and action in env.action_space
