"""The DLO shape-control environment: a gymnasium env and a batched vector env.

Both are thin views of :class:`~dlotk.sim.physics.BatchSim`; the rules (action clipping,
workspace boxes, overstretch, reward, time limit) live in :class:`~dlotk.sim.rules.EpisodeRules`
so the two can never disagree.

Observation: ``concat(X.flatten(), r.flatten(), X_goal.flatten())`` = 26 + 6 + 26 = 58 values
(paper, Section IV-B). Action: ``dr.flatten()``, the increment of both gripper poses
``[[dx, dy, dyaw], [dx, dy, dyaw]]``, bounded per step (see :mod:`dlotk.sim.config`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from dlotk.constants import ACTION_DIM, N_KEYPOINTS
from dlotk.errors import DlotkError
from dlotk.gl import open_renderer
from dlotk.sim.bank import ShapeBank, load_shape_bank
from dlotk.sim.config import EnvConfig
from dlotk.sim.physics import BatchSim
from dlotk.sim.rules import EpisodeRules
from dlotk.sim.shapes import chain_angles_from_keypoints, shape_error, straight_shape, validate_goal

if TYPE_CHECKING:
    from dlotk.logs.writer import EpisodeWriter


def straight_pose(length: float) -> np.ndarray:
    """Gripper poses holding a straight DLO of ``length`` at the workspace centre."""
    return np.array([[-length / 2, 0.0, 0.0], [length / 2, 0.0, 0.0]])


def make_observation(X: np.ndarray, r: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Flat observation(s) ``(..., 58)`` from shapes ``(..., 13, 2)``, poses and goals."""
    lead = X.shape[:-2]
    return np.concatenate(
        [X.reshape(*lead, -1), r.reshape(*lead, -1), np.broadcast_to(goal, X.shape).reshape(*lead, -1)],
        axis=-1,
    )


def observation_space(dtype: type[np.floating[Any]] = np.float64) -> gym.spaces.Box:
    """Box of the flat observation: positions within 1 m of the centre, yaws within 2 pi.

    The bounds are loose on purpose (the workspace boxes are far inside them); they only
    exist so that checkers and normalisers see finite limits.

    Args:
        dtype: ``np.float64`` (dlotk's own env), or ``np.float32`` (SB3's convention).
    """
    n_pos = 2 * N_KEYPOINTS
    high = np.concatenate([np.full(n_pos, 1.0), np.tile([1.0, 1.0, 2 * np.pi], 2), np.full(n_pos, 1.0)])
    high = high.astype(dtype)  # cast here, so that Box does not warn of lowered precision
    return gym.spaces.Box(-high, high, dtype=dtype)


class Scenario:
    """Initial conditions and goals of episodes.

    Initial conditions: straight, diverse (from the shape bank), or an explicit state.
    Goals: given, the initial shape, or a shape from the bank.

    Shared by the gymnasium env and the vector env so that both start episodes alike.

    Args:
        config: The env configuration (``init``, ``shape_bank``, material).
        bank: A preloaded shape bank; otherwise ``config.shape_bank`` (or the shipped
            set) is loaded the first time it is needed.
    """

    def __init__(self, config: EnvConfig, bank: ShapeBank | None = None) -> None:
        self.config = config
        self._bank = bank

    @property
    def bank(self) -> ShapeBank:
        """The bank of diverse states, loaded on first use."""
        if self._bank is None:
            self._bank = load_shape_bank(self.config.shape_bank, self.config)
        return self._bank

    def place(
        self, sim: BatchSim, i: int, init: str, rng: np.random.Generator, state: tuple[Any, Any] | None = None
    ) -> int:
        """Put simulation ``i`` in its initial state; returns the bank index (-1 if none)."""
        length = self.config.material.length
        if state is not None:
            X0, r0 = (np.asarray(a, dtype=np.float64) for a in state)
            place_state(sim, i, X0, r0, self.config)
            return -1
        if init == "straight":
            sim.set_pose(i, straight_pose(length))
            return -1
        if init == "diverse":
            X0, r0, index = self.bank.sample(rng)
            place_state(sim, i, X0, r0, self.config)
            return index
        raise DlotkError(f"init={init!r} is not one of 'straight', 'diverse'")

    def initial_states(self, init: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``n`` initial states ``(X (n, 13, 2), r (n, 2, 3))`` as :meth:`place` would start them.

        Straight: the straight shape and pose, repeated. Diverse: ``n`` independent draws from
        the bank (the self-curriculum's ``X_ini`` per imagined trajectory).
        """
        length = self.config.material.length
        if init == "straight":
            X = np.repeat(straight_shape(length)[None], n, axis=0)
            return X, np.repeat(straight_pose(length)[None], n, axis=0)
        if init == "diverse":
            idx = rng.integers(len(self.bank), size=n)
            return np.array(self.bank.X[idx], dtype=np.float64), np.array(self.bank.r[idx], dtype=np.float64)
        raise DlotkError(f"init={init!r} is not one of 'straight', 'diverse'")

    def goal(
        self, goal: np.ndarray | str | None, init: str, X: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """The episode's target: given, ``"initial"`` (the start shape), or from the bank.

        With no goal given: a shape from the bank when one is configured or in use, else the
        initial shape (a straight DLO with no bank has nothing else to aim at).
        """
        if isinstance(goal, str):
            if goal != "initial":
                raise DlotkError(f"goal={goal!r}: give a (13, 2) array, 'initial' or None")
            return X.copy()
        if goal is not None:
            return validate_goal(goal, self.config.material.length)
        if self._bank is not None or init == "diverse" or self.config.shape_bank is not None:
            return self.bank.sample(rng)[0].copy()
        return X.copy()


class DLOShapeEnv(gym.Env[np.ndarray, np.ndarray]):
    """Goal-conditioned planar DLO shape control with two 3-DOF grippers (gymnasium API).

    ``reset(options=...)`` accepts ``goal`` (a (13, 2) target; default: a shape from the
    shape bank, or the initial shape when there is none), ``init`` (``"straight"`` or
    ``"diverse"``, overriding the config) and ``state`` (an explicit ``(X, r)`` initial
    state). ``info`` carries ``error`` (m), ``reward_terms``, ``is_success``, ``failure``
    and ``end_reason``. Success and safety failures terminate; the time limit truncates.

    Args:
        config: Environment configuration.
        shape_bank: Diverse initial states and default goals; loaded from
            ``config.shape_bank`` (or the shipped set) when needed and not given.
        render_mode: ``"rgb_array"`` renders the overhead camera (needs an OpenGL context:
            without a display ``import dlotk`` sets ``MUJOCO_GL=egl`` or ``osmesa``, see
            :mod:`dlotk.gl`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}  # noqa: RUF012

    def __init__(
        self,
        config: EnvConfig | None = None,
        shape_bank: ShapeBank | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.config = config or EnvConfig()
        self.sim = BatchSim(self.config, n=1, nthread=1)
        self.rules = EpisodeRules(self.config)
        self.scenario = Scenario(self.config, shape_bank)
        self.render_mode = render_mode
        self._renderer: Any = None
        self.observation_space = observation_space()
        b = self.rules.bound.reshape(-1)
        self.action_space = gym.spaces.Box(-b, b, shape=(ACTION_DIM,), dtype=np.float64)
        self._ep = self.rules.new_episode(straight_shape(self.config.material.length))
        self.X = straight_shape(self.config.material.length)

    # -- properties a controller or logger reads -------------------------------------------
    @property
    def r(self) -> np.ndarray:
        """Current gripper poses ``(2, 3)``."""
        return self.sim.pose[0].copy()

    @property
    def goal(self) -> np.ndarray:
        """Current target shape ``(13, 2)``."""
        return self._ep.goal

    @property
    def time(self) -> float:
        """Episode clock (s)."""
        return self.sim.time(0)

    # -- gymnasium API ---------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; see the class docstring for ``options``."""
        super().reset(seed=seed)
        options = options or {}
        init = options.get("init", self.config.init)
        bank_index = self.scenario.place(self.sim, 0, init, self.np_random, options.get("state"))
        self.X = self.sim.keypoints()[0]
        goal = self.scenario.goal(options.get("goal"), init, self.X, self.np_random)
        self._ep = self.rules.new_episode(goal)
        error = float(shape_error(self.X, goal))
        info = {"error": error, "init": init, "bank_index": bank_index, "is_success": False}
        return make_observation(self.X, self.r, goal), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply one (clipped) gripper increment; returns the gymnasium 5-tuple."""
        if self._ep.done:
            raise DlotkError("step() called on a finished episode; call reset() first")
        dr = self.rules.clip(np.asarray(action, dtype=np.float64).reshape(2, 3))
        if not np.all(np.isfinite(dr)):
            raise DlotkError(f"action contains NaN or infinite values: {np.asarray(action).tolist()}")
        self.X = self.sim.step(dr[None])[0]
        error = float(shape_error(self.X, self._ep.goal))
        rewards, term, trunc, infos = self.rules.outcomes(
            np.array([error]), self.sim.pose[:1], self.X[None], [self._ep], self.sim.unstable[:1]
        )
        reward, terminated, truncated, info = float(rewards[0]), bool(term[0]), bool(trunc[0]), infos[0]
        info["dr"] = dr
        return make_observation(self.X, self.r, self._ep.goal), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        """Overhead camera image (H, W, 3) uint8 in ``rgb_array`` mode."""
        if self.render_mode != "rgb_array":
            return None
        import mujoco

        if self._renderer is None:
            self._renderer = open_renderer(self.sim.model, 480, 640, "DLOShapeEnv.render")
            self._render_data = mujoco.MjData(self.sim.model)
        self.sim.load(0, self._render_data)
        mujoco.mj_forward(self.sim.model, self._render_data)
        self._renderer.update_scene(self._render_data, camera="overhead")
        return np.asarray(self._renderer.render())

    def close(self) -> None:
        """Release the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class DLOShapeNormalizedEnv(DLOShapeEnv):
    """:class:`DLOShapeEnv` in the convention of Stable-Baselines3 and most RL libraries.

    The same simulation, rules, rewards and ``info`` (``info["dr"]`` is the increment sent,
    in metres and radians), with float32 spaces and a normalised action: ``a`` in
    ``[-1, 1]^6`` is the increment ``a * bound``, ``bound`` being the per-step bounds
    (10 mm and 0.05 rad per gripper by default), and values beyond +-1 are clipped like
    increments beyond the bounds. Observations are the base env's, cast to float32.
    Registered as ``dlotk/DLOShapeNormalized-v0``; dlotk's own trainer uses
    :class:`DLOShapeEnv`, whose action space is the metric one.

    Args:
        config: Environment configuration.
        shape_bank: As for :class:`DLOShapeEnv`.
        render_mode: As for :class:`DLOShapeEnv`.
    """

    def __init__(
        self,
        config: EnvConfig | None = None,
        shape_bank: ShapeBank | None = None,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(config, shape_bank, render_mode)
        self.action_scale = self.rules.bound.reshape(-1).copy()
        """Increment per unit of action, ``(6,)`` (float64, so that a full action is the bound exactly)."""
        self.observation_space = observation_space(np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; the options are :class:`DLOShapeEnv`'s."""
        obs, info = super().reset(seed=seed, options=options)
        return obs.astype(np.float32), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply the normalised increment ``action`` (6 values in [-1, 1]); the gymnasium 5-tuple."""
        scaled = np.asarray(action, dtype=np.float64).reshape(-1) * self.action_scale
        obs, reward, terminated, truncated, info = super().step(scaled)
        return obs.astype(np.float32), reward, terminated, truncated, info


def place_state(sim: BatchSim, i: int, X: np.ndarray, r: np.ndarray, config: EnvConfig) -> None:
    """Put simulation ``i`` into (approximately) the state ``(X, r)`` and let it settle."""
    X = validate_goal(X, config.material.length, name="initial shape")
    r = np.asarray(r, dtype=np.float64).reshape(2, 3)
    hinge = chain_angles_from_keypoints(X, r, config.material.length, config.material.n_links)
    sim.set_pose(i, r, hinge, settle=config.settle_time)


class VecDLOEnv:
    """``n`` DLO envs stepped together over ``nthread`` threads, for collection and evaluation.

    Unlike a gymnasium vector env it never auto-resets: finished envs are reset explicitly
    with :meth:`reset_one` and stepping a finished env is an error, so a logger sees every
    episode boundary.

    Args:
        n: Number of envs.
        config: Shared configuration.
        nthread: Physics threads (both cores: 2).
        shape_bank: Diverse initial states; loaded on first use when needed.
    """

    def __init__(
        self, n: int, config: EnvConfig | None = None, nthread: int = 2, shape_bank: ShapeBank | None = None
    ) -> None:
        self.config = config or EnvConfig()
        self.n = n
        self.sim = BatchSim(self.config, n=n, nthread=nthread)
        self.rules = EpisodeRules(self.config)
        self.scenario = Scenario(self.config, shape_bank)
        length = self.config.material.length
        self.X = np.tile(straight_shape(length), (n, 1, 1))
        self.episodes = [self.rules.new_episode(self.X[i].copy(), done=True) for i in range(n)]
        self.rngs = [np.random.default_rng(i) for i in range(n)]

    def reset_one(
        self,
        i: int,
        seed: int,
        goal: np.ndarray | str | None = None,
        init: str | None = None,
        state: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset env ``i`` with its own seed; same semantics as :meth:`DLOShapeEnv.reset`.

        ``state`` is an explicit initial state ``(X (13, 2), r (2, 3))``, as the ``"state"``
        reset option of :class:`DLOShapeEnv`.
        """
        rng = self.rngs[i] = np.random.default_rng(seed)
        init = init or self.config.init
        bank_index = self.scenario.place(self.sim, i, init, rng, state)
        self.X[i] = self.sim.keypoints(np.array([i]))[0]
        g = self.scenario.goal(goal, init, self.X[i], rng)
        self.episodes[i] = self.rules.new_episode(g)
        error = float(shape_error(self.X[i], g))
        return make_observation(self.X[i], self.sim.pose[i], g), {
            "error": error,
            "init": init,
            "bank_index": bank_index,
        }

    def step(
        self, actions: np.ndarray, idx: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Step envs ``idx`` (all by default) with actions ``(k, 6)`` or ``(k, 2, 3)``.

        Returns:
            observations ``(k, 58)``, rewards, terminated, truncated, infos.
        """
        ids = np.arange(self.n) if idx is None else np.asarray(idx)
        if any(self.episodes[i].done for i in ids):
            raise DlotkError("step() on a finished env; call reset_one() for it first")
        dr = self.rules.clip(np.asarray(actions, dtype=np.float64).reshape(len(ids), 2, 3))
        X = self.sim.step(dr, ids)
        self.X[ids] = X
        goals = np.stack([self.episodes[i].goal for i in ids])
        errors = shape_error(X, goals)
        rewards, term, trunc, infos = self.rules.outcomes(
            errors, self.sim.pose[ids], X, [self.episodes[i] for i in ids], self.sim.unstable[ids]
        )
        for j, info in enumerate(infos):
            info["dr"] = dr[j]
        obs = make_observation(X, self.sim.pose[ids], goals)
        return obs, rewards, term, trunc, infos

    def log_reset(self, writer: EpisodeWriter, i: int, error: float) -> None:
        """Log env ``i``'s initial observation to ``writer`` (after ``reset_one``; ``error`` its info's)."""
        writer.reset(self.sim.time(i), self.X[i], self.sim.pose[i], self.episodes[i].goal, error)

    def log_step(
        self,
        writer: EpisodeWriter,
        i: int,
        info: dict[str, Any],
        reward: float,
        terminated: bool,
        truncated: bool,
        stage: str,
    ) -> None:
        """Log env ``i``'s last step to ``writer``: its state now and the step's ``info`` and outcome."""
        writer.step(
            self.sim.time(i),
            self.X[i],
            self.sim.pose[i],
            self.episodes[i].goal,
            info["error"],
            info["dr"],
            float(reward),
            info["reward_terms"],
            bool(terminated),
            bool(truncated),
            stage,
        )
