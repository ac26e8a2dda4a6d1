"""The configuration of a training run (``dlotk train mbpo`` / ``dlotk train sac``) and its profiles.

Kept apart from the trainer so that the command line builds its options from the fields
without importing torch (``dlotk --help`` stays fast), and so that a run's record can be read
and checked anywhere.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

from dlotk.constants import EPS_HANDOVER, EPS_RL, GAMMA
from dlotk.errors import DlotkError
from dlotk.logs import VISUALS_HELP
from dlotk.rl.goals import GENERATORS, VARIANTS
from dlotk.scale import BACKENDS, check_backend
from dlotk.settings import check_settings, flags_of, setting
from dlotk.sim.config import UNSAFE_COSTS, EnvConfig, InitMode, RewardConfig

Algo = Literal["mbpo", "sac"]
Profile = Literal["cpu", "paper"]
PROFILE_NAMES: tuple[Profile, ...] = ("cpu", "paper")
"""The profiles (:data:`PROFILES`): ``cpu``, sized for two CPU cores and the dataclass's own
defaults, and ``paper``, the paper's and MBPO's settings."""

CANDIDATES_PER_TASK = 250
"""Candidate goals per Ray task (1,250 trajectories at K = 5): 20 tasks for the paper's
M = 5000, enough to balance a few machines' CPUs, each large enough that the per-task cost
(scheduling, the model rebuilt once per worker and epoch) stays small against its work."""


def _curriculum_from_flag(value: str) -> str:
    """``--curriculum``: a self-curriculum variant, or ``none`` (uniform goals)."""
    choices = ("full", "no-difficulty", "no-diversity", "none")
    if value not in choices:
        raise DlotkError(f"--curriculum {value!r} is not one of {', '.join(choices)}")
    return "uniform" if value == "none" else value


def _curriculum_flag(value: str) -> str:
    return "none" if value == "uniform" else value


def _candidates_from_flag(value: str) -> int | str:
    """``--curriculum-candidates``: a count, or ``auto``."""
    if value == "auto":
        return value
    try:
        return int(value)
    except ValueError:
        raise DlotkError(f"--curriculum-candidates {value!r} is not a number or 'auto'") from None


RESUMABLE_CHANGES = (
    "epochs",
    "device",
    "threads",
    "checkpoint_every_s",
    "eval_envs",
    "backend",
    "address",
    "task_candidates",
    "visuals",
    "run_dir",  # a run folder moved or copied elsewhere resumes where it is
)
"""Settings a resumed run may change; any other difference means another run."""


@dataclass(frozen=True)
class TrainRunConfig:
    """Configuration of ``dlotk train mbpo`` / ``dlotk train sac``; validated on creation.

    Build it with :meth:`from_profile`, which fills in a profile's settings. The fields a user
    sets carry their flag, help and range (:func:`~dlotk.settings.setting`): the command line,
    the checks and the export record's reproduce command are built from them.

    Attributes:
        algo: ``"mbpo"`` or ``"sac"`` (model-free: real transitions only).
        run_dir: The run directory (created; an existing run in it is resumed).
        profile: ``"cpu"`` or ``"paper"`` (see :data:`PROFILES`).
        init: Initial condition of every training and evaluation episode.
        epochs: Epochs to train (a resumed run may raise it).
        seed: Seed of everything: networks, episodes, goals, rollouts, batches.
        device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``.
        threads: Torch threads and evaluation physics threads.
        epoch_steps: Environment steps per epoch.
        random_steps: Random-policy steps before the first epoch (skipped with ``init_dataset``).
        init_dataset: A dataset (e.g. from ``dlotk collect --explorer random``) loaded into the
            real buffer instead of the random-policy phase.
        updates_per_step: SAC gradient updates per environment step (G).
        batch_size: SAC batch size.
        hidden: SAC hidden layer widths.
        synthetic_fraction: Share of synthetic transitions in each SAC batch (MBPO).
        rollout_every: Environment steps between rollout rounds (MBPO).
        rollout_batch: Rollouts started per round (MBPO).
        rollout_length: Model steps per rollout (MBPO).
        retain_epochs: Epochs of rollouts the synthetic buffer keeps (MBPO).
        model_members: Ensemble size B.
        model_elites: Elites B'.
        model_hidden: LSTM hidden units.
        model_max_epochs: Cap on the passes over the data per model round.
        model_time_limit_s: Cap on a model round's time (``None``: none).
        goal_generator: Where training goals come from: ``"uniform"`` (states of the real
            buffer, the paper's "no curriculum") or a self-curriculum variant, ``"full"``,
            ``"no-difficulty"``, ``"no-diversity"`` (MBPO only; :mod:`dlotk.rl.curriculum`).
        curriculum_candidates: The self-curriculum's M (candidate goals per epoch), or
            ``"auto"``: as many as fit ``curriculum_budget_s`` at this machine's measured rate
            (:func:`~dlotk.rl.curriculum.affordable_candidates`), chosen when the run starts
            and kept on resume (``config.json``'s ``curriculum_auto``).
        curriculum_budget_s: Seconds of goal selection an epoch that ``"auto"`` aims for.
        curriculum_rollouts: Its K (imagined trajectories per candidate).
        curriculum_horizon: Imagined steps per trajectory.
        curriculum_upper: Upper end ``eps_upper`` of the self-curriculum's difficulty band (m);
            the band is ``(eps_RL, curriculum_upper)``. The paper's 30 mm by default; a wider
            band is an ablation (issue 19).
        eval_every: Evaluate every this many epochs (and before the first); 0 disables it.
        eval_targets: Size of the periodic evaluation set.
        eval_envs: Evaluation episodes in flight.
        max_episode_steps: Step limit of an episode.
        eps_rl: The task's success threshold eps_RL (m): an episode succeeds and ends below it,
            and the self-curriculum's difficulty band starts there. 20 mm (the paper's
            policy for the two-stage controller); the paper's RL-only baseline uses 3 mm.
        unsafe_cost: What an unsafe end costs (:class:`~dlotk.sim.config.RewardConfig`):
            ``"none"``, the paper's reward, ``"hold"``, the discounted cost of holding the
            error to the time limit, or ``"forever"``, of holding it for ever (what the critic
            values staying at; deviations from the paper, issue 19), with SAC's gamma.
        unsafe_scale: Multiplier of that cost (1: quitting costs exactly holding the error;
            above 1: strictly more). Not with ``unsafe_cost="none"``.
        train_shield: Send every training command (random phase and policy) through the
            safety layer (:func:`~dlotk.sim.safety.safe_increment`), the executed increment
            being what the buffers and logs hold: shielded exploration, an ablation (issue 19).
            Periodic evaluation always sends the policy's raw commands (the paper's protocol).
        checkpoint_every_s: Least time between checkpoints at episode ends.
        visuals: Also log the Foxglove topics in training and evaluation episodes, so that an
            episode file draws in rerun or Foxglove by itself (about 2.3x the size; ``dlotk
            replay`` draws either). It does not change what is learned, so a resumed run may
            change it.
        backend: Where the self-curriculum's imagined evaluation runs: ``"local"`` (this
            process, one batch) or ``"ray"`` (tasks on a Ray cluster; the same goals up to
            float rounding, :func:`dlotk.rl.curriculum.evaluate_candidates`).
        address: The Ray cluster's address (``None``: a local cluster of ``threads`` CPUs).
        task_candidates: Candidate goals per Ray task (the statistics do not depend on it).
    """

    # The defaults are the cpu profile (two CPU cores): against the paper's, a third of the
    # epoch, 4x fewer updates per step, 40x fewer but 5x longer rollouts (20k imagined steps per
    # epoch instead of 1.2M), the model's training capped at 30 s a round (it continues from the
    # previous round's weights), evaluation every 2 epochs (an evaluation is up to 50 x 250
    # simulated steps, about 40 s on one core). The self-curriculum: ahead of every ablation
    # under both initial conditions on the two-seed mean of the 21k-step ablation
    # (docs/results/learning.md; from the straight start within the seeds' spread). K = 5 as in
    # the paper; M as many as fit 60 s of goal selection an epoch at this machine's measured rate
    # (affordable_candidates, recorded in config.json), against about 130 s for the rest of the
    # epoch: the paper's 5000 on the AMX Xeon (about 60 s on two threads), about 1000 on Zen 3,
    # where fp32 is the floor and 5000 would cost about 280 s an epoch
    # (benchmarks/bench_curriculum.py).
    algo: Algo
    run_dir: Path
    profile: Profile = setting("cpu", "--profile", "cpu (two cores) | paper.", choices=PROFILE_NAMES)
    init: InitMode = setting(
        "straight",
        "--init",
        "Initial condition: straight | diverse.",
        choices=("straight", "diverse"),
        always=True,
    )
    epochs: int = setting(30, "--epochs", "Epochs (default: the profile's).", lo=1, hi=1_000_000, always=True)
    seed: int = setting(0, "--seed", "Seed of everything in the run.", lo=0, hi=2**31 - 1, always=True)
    device: str = setting(
        "auto",
        "--device",
        "auto (CUDA when present) | cpu | cuda.",
        always=True,
    )
    threads: int = setting(2, "--threads", "Torch and physics threads.", lo=1, hi=256, always=True)
    epoch_steps: int = setting(1000, "--epoch-steps", "Environment steps per epoch.", lo=1, hi=10_000_000)
    random_steps: int = setting(
        1000, "--random-steps", "Random-policy steps before the first epoch.", lo=0, hi=10_000_000
    )
    init_dataset: Path | None = setting(
        None, "--init-dataset", "Dataset loaded into the real buffer instead of the random phase."
    )
    updates_per_step: int = setting(
        5, "--updates-per-step", "SAC updates per environment step (G).", lo=0, hi=1000
    )
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256)
    synthetic_fraction: float = 0.99
    rollout_every: int = setting(
        250, "--rollout-every", "Env steps between rollout rounds.", lo=1, hi=10_000_000, commands=("mbpo",)
    )
    rollout_batch: int = setting(
        1000, "--rollout-batch", "Rollouts per rollout round.", lo=1, hi=10_000_000, commands=("mbpo",)
    )
    rollout_length: int = setting(
        5, "--rollout-length", "Model steps per rollout.", lo=1, hi=1000, commands=("mbpo",)
    )
    retain_epochs: int = 5
    model_members: int = 7
    model_elites: int = 5
    model_hidden: int = 256
    model_max_epochs: int = setting(
        50, "--model-max-epochs", "Cap on model epochs a round.", lo=1, hi=100_000, commands=("mbpo",)
    )
    model_time_limit_s: float | None = setting(
        30.0,
        "--model-time-limit",
        "Cap per model round (s); a process's first round also compiles kernels first (not counted).",
        lo=1e-3,
        hi=1e9,
        commands=("mbpo",),
    )
    goal_generator: str = setting(
        "full",
        "--curriculum",
        "Interaction goals: full (self-curriculum, the profiles' default) | no-difficulty | no-diversity | "
        "none (uniform from the buffer).",
        choices=("full", "no-difficulty", "no-diversity", "none"),
        parse=_curriculum_from_flag,
        show=_curriculum_flag,
        commands=("mbpo",),
        always=True,
    )
    curriculum_candidates: int | Literal["auto"] = setting(
        "auto",
        "--curriculum-candidates",
        "Self-curriculum M: candidate goals per epoch, or 'auto' (the cpu profile's): as many as fit "
        "--curriculum-budget at this machine's measured rate, chosen at the start and kept on resume.",
        lo=1,
        hi=10_000_000,
        parse=_candidates_from_flag,
        commands=("mbpo",),
    )
    curriculum_budget_s: float = setting(
        60.0,
        "--curriculum-budget",
        "Seconds of goal selection an epoch that --curriculum-candidates auto aims for (60).",
        lo=1.0,
        hi=36_000.0,
        commands=("mbpo",),
    )
    curriculum_rollouts: int = setting(
        5,
        "--curriculum-rollouts",
        "Self-curriculum K: imagined trajectories per candidate.",
        lo=1,
        hi=1000,
        commands=("mbpo",),
    )
    curriculum_horizon: int = setting(
        20, "--curriculum-horizon", "Imagined steps per trajectory.", lo=1, hi=100_000, commands=("mbpo",)
    )
    curriculum_upper: float = setting(
        EPS_HANDOVER,
        "--curriculum-upper",
        f"Upper end of the difficulty band in m (the paper's {EPS_HANDOVER:g}; above --eps-rl).",
        lo=1e-3,
        hi=0.5,
        commands=("mbpo",),
    )
    eval_every: int = setting(2, "--eval-every", "Evaluate every N epochs (0: never).", lo=0, hi=1_000_000)
    eval_targets: int = 50
    eval_envs: int = 16
    max_episode_steps: int = setting(
        250, "--max-episode-steps", "Step limit per episode (default 250).", lo=1, hi=100_000
    )
    eps_rl: float = setting(
        EPS_RL,
        "--eps-rl",
        f"Success threshold eps_RL in m (default {EPS_RL:g}; the paper's RL-only baseline: 0.003).",
        lo=1e-4,
        hi=0.5,
    )
    unsafe_cost: str = setting(
        "none",
        "--unsafe-cost",
        "What an unsafe end costs: none (the paper) | hold (holding the error to the time limit, discounted) | "
        "forever (holding it for ever, as the critic values staying).",
        choices=UNSAFE_COSTS,
    )
    unsafe_scale: float = setting(
        1.0,
        "--unsafe-scale",
        "Multiply the unsafe-end cost (1: quitting costs exactly holding the error; 2: twice that). "
        "Needs --unsafe-cost hold or forever.",
        lo=1.0,
        hi=100.0,
    )
    train_shield: bool = setting(
        False,
        "--train-shield",
        "Send every training command through the safety layer (shielded exploration; evaluation stays raw).",
        off="--no-train-shield",
    )
    checkpoint_every_s: float = setting(
        60.0,
        "--checkpoint-every",
        "Least seconds between checkpoints at episode ends (default 60).",
        lo=1e-3,
        hi=1e9,
    )
    visuals: bool = setting(True, "--visuals", VISUALS_HELP, off="--no-visuals")
    backend: str = setting(
        "local",
        "--backend",
        "Where the curriculum's imagined evaluation runs: local (this process) | ray (Ray tasks; "
        "pip install 'dlotk\\[ray]').",
        choices=BACKENDS,
        commands=("mbpo",),
        learned=False,
    )
    address: str | None = setting(
        None,
        "--address",
        "Ray cluster address (default: a local cluster of --threads CPUs).",
        commands=("mbpo",),
        learned=False,
    )
    task_candidates: int = setting(
        CANDIDATES_PER_TASK,
        "--task-candidates",
        f"Candidate goals per Ray task ({CANDIDATES_PER_TASK}; the goals do not depend on it).",
        lo=1,
        hi=10_000_000,
        commands=("mbpo",),
        learned=False,
    )

    def __post_init__(self) -> None:
        if self.algo not in ("mbpo", "sac"):
            raise ValueError(f"algo={self.algo!r} is not one of mbpo, sac")
        if self.goal_generator not in GENERATORS:
            raise ValueError(f"goal_generator={self.goal_generator!r} is not one of {', '.join(GENERATORS)}")
        if self.algo == "sac" and self.goal_generator != "uniform":
            raise ValueError(
                f"the {self.goal_generator!r} curriculum evaluates goals with the dynamics model, which "
                "model-free SAC does not have: use `dlotk train mbpo`, or uniform goals with sac"
            )
        check_backend(self.backend, self.address)
        if self.backend == "ray" and self.goal_generator not in VARIANTS:
            raise ValueError(
                "backend='ray' runs the self-curriculum's imagined evaluation on Ray, and "
                f"{self.goal_generator!r} goals have none: drop backend=, or train mbpo with a curriculum"
            )
        if self.curriculum_candidates != "auto" and not isinstance(self.curriculum_candidates, int):
            raise ValueError(
                f"curriculum_candidates={self.curriculum_candidates!r} must be a count or 'auto'"
            )
        check_settings(self)
        # The settings no flag sets (Python API only) have their ranges here.
        ranges: tuple[tuple[str, int, int, int], ...] = (
            ("batch_size", self.batch_size, 1, 1_000_000),
            ("retain_epochs", self.retain_epochs, 1, 1000),
            ("model_members", self.model_members, 1, 1024),
            ("model_elites", self.model_elites, 1, self.model_members),
            ("model_hidden", self.model_hidden, 1, 8192),
            ("eval_targets", self.eval_targets, 1, 100_000),
            ("eval_envs", self.eval_envs, 1, 1024),
        )
        for name, v, lo, hi in ranges:
            if not lo <= v <= hi:
                raise ValueError(f"{name}={v} is out of range [{lo}, {hi}]")
        if self.eps_rl >= self.curriculum_upper:
            raise ValueError(
                f"eps_rl={self.eps_rl} must stay below the curriculum band's upper end, "
                f"curriculum_upper={self.curriculum_upper:g}"
            )
        if self.unsafe_scale != 1.0 and self.unsafe_cost == "none":
            raise ValueError(
                f"unsafe_scale={self.unsafe_scale} scales an unsafe-end cost; add unsafe_cost=hold or forever"
            )
        if not 0.0 <= self.synthetic_fraction <= 1.0:
            raise ValueError(f"synthetic_fraction={self.synthetic_fraction} must be in [0, 1]")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden={self.hidden} must be positive layer widths")

    @classmethod
    def from_profile(cls, algo: Algo, profile: Profile, run_dir: Path, **overrides: Any) -> TrainRunConfig:
        """A profile's configuration (:data:`PROFILES`) with ``overrides`` (``None`` values are ignored)."""
        if (algo, profile) not in PROFILES:
            raise ValueError(f"profile={profile!r} is not one of {', '.join(PROFILE_NAMES)}")
        changes = {k: v for k, v in overrides.items() if v is not None}
        return replace(PROFILES[(algo, profile)], run_dir=Path(run_dir), **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        d = asdict(self)
        d["run_dir"] = str(self.run_dir)
        d["init_dataset"] = str(self.init_dataset) if self.init_dataset is not None else None
        d["hidden"] = list(self.hidden)
        return d

    def env_config(self) -> EnvConfig:
        """The environment every training and evaluation episode runs in."""
        return EnvConfig(
            init=self.init,
            max_steps=self.max_episode_steps,
            terminate_on_success=True,
            reward=RewardConfig(
                success_threshold=self.eps_rl,
                unsafe_cost=self.unsafe_cost,
                unsafe_discount=GAMMA,
                unsafe_scale=self.unsafe_scale,
            ),
        )


FLAGS = flags_of(TrainRunConfig)
"""Field -> its :class:`~dlotk.settings.Flag`, for every setting a ``dlotk train`` flag sets."""

_NOWHERE = Path("run")
"""The run directory of a profile (a profile is a configuration, not a run)."""
_CPU = TrainRunConfig(algo="mbpo", run_dir=_NOWHERE)
"""The cpu profile: the dataclass defaults themselves (see the comments at the fields)."""
_PAPER = replace(
    _CPU,
    profile="paper",
    # The paper's settings where it states them (B=7, B'=5, hidden 256, 99 % synthetic, 3000
    # steps per epoch), MBPO's defaults (Janner et al. 2019) where it does not: 5000 random
    # steps, 20 updates per env step, 400 rollouts per env step in rounds of 250 steps,
    # rollout length 1, one epoch of rollouts retained, the model trained to convergence.
    epochs=100,
    epoch_steps=3000,
    random_steps=5000,
    updates_per_step=20,
    rollout_every=250,
    rollout_batch=100_000,
    rollout_length=1,
    retain_epochs=1,
    model_max_epochs=200,
    model_time_limit_s=None,
    eval_every=1,
    goal_generator="full",  # the paper's self-curriculum (MBPO; model-free SAC: uniform)
    curriculum_candidates=5000,  # the paper's M = 5000, K = 5
)


def _model_free(profile: TrainRunConfig) -> TrainRunConfig:
    # Model-free SAC keeps the usual one update per environment step in both profiles, and
    # uniform goals (the self-curriculum needs the dynamics model).
    return replace(profile, algo="sac", updates_per_step=1, goal_generator="uniform")


PROFILES: dict[tuple[Algo, Profile], TrainRunConfig] = {
    ("mbpo", "cpu"): _CPU,
    ("mbpo", "paper"): _PAPER,
    ("sac", "cpu"): _model_free(_CPU),
    ("sac", "paper"): _model_free(_PAPER),
}
"""Every (algorithm, profile) as a whole, checked configuration; a run is one with its run
directory and the user's overrides (:meth:`TrainRunConfig.from_profile`)."""


def profile_fields() -> set[str]:
    """The settings some profile sets to other than the cpu MBPO default (their options default to the profile's)."""
    base = _CPU.to_dict()
    return {k for p in PROFILES.values() for k, v in p.to_dict().items() if v != base[k]} - {
        "algo",
        "profile",
    }
