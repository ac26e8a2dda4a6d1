"""MBPO and model-free SAC training runs, logged to MCAP and resumable (paper, Section IV-B).

One :class:`Trainer` runs either algorithm in a run directory that explains itself::

    RUN/
      config.json          resolved configuration (profile, env, SAC, ensemble) and provenance
      episodes/            dlotk dataset: one MCAP file per environment episode of training
      eval/                dlotk dataset: every periodic-evaluation episode
      eval_targets.npz     the fixed periodic-evaluation set the curves are measured on
      checkpoints/         latest.pt (everything to resume), agent.pt (SAC.load), model.pt (Ensemble.load)
      metrics.jsonl        one line per epoch: losses, model report, rollouts, timings
      curves.csv/.md/.png  learning curves: success rate, mean minimum error and unsafe-end
                           rate (evaluation, and training episodes of the epoch before)
                           against environment steps and against training wall-clock

**The loop.** A random-policy phase fills the real buffer (``random_steps``, or an initial
dataset from ``dlotk collect``). Each epoch then: the goal generator is refreshed; (MBPO) the
ensemble is trained on all real data and becomes the model of ``rollout_batch`` short branched
rollouts from real states every ``rollout_every`` environment steps, through random elites
with the current policy; ``epoch_steps`` environment steps with the stochastic policy towards
goals from the generator, each followed by ``updates_per_step`` SAC updates on batches mixed
``synthetic_fraction`` synthetic / rest real (model-free SAC: real only); a periodic
evaluation every ``eval_every`` epochs.

**Resuming.** Finished episodes are on disk (fsynced) the moment they end, and a checkpoint is
written at every epoch end and at episode ends at most every ``checkpoint_every_s``. Running the
same command again loads the checkpoint, rebuilds the real buffer from the run's own MCAP
episodes (so episodes that ended after the checkpoint are kept and counted), moves the
unfinished episode of a killed process to ``RUN/lost/``, regenerates the synthetic buffer with
a rollout round, and carries on: a SIGKILL costs at most the episode in flight (and the
gradient updates since the checkpoint). Ctrl-C stops cleanly: the episode in flight is closed
as ``"stopped"`` and a checkpoint is written.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dlotk.constants import N_KEYPOINTS
from dlotk.errors import DlotkError
from dlotk.logs.curriculum_record import epoch_path, write_curriculum_epoch
from dlotk.logs.dataset import Dataset
from dlotk.logs.ops import first_difference, setup_of
from dlotk.logs.writer import PARTIAL_SUFFIX
from dlotk.models.ensemble import Ensemble, EnsembleConfig
from dlotk.models.fitting import FitConfig, fit
from dlotk.models.model_env import ModelEnv
from dlotk.outputs import claim_folder, write_atomic
from dlotk.progress import Progress, ProgressFn
from dlotk.provenance import cpu, provenance
from dlotk.rl.buffers import ReplayBuffer, TransitionBatch, sample_mixed
from dlotk.rl.curriculum import affordable_candidates, curriculum_config, make_goal_generator
from dlotk.rl.curves import plot_curves, write_curve_table
from dlotk.rl.goals import VARIANTS, GoalContext
from dlotk.rl.periodic import (
    PeriodicResult,
    PeriodicTargets,
    evaluate_policy,
    initial_errors,
    periodic_targets,
)
from dlotk.rl.run_config import PROFILES, RESUMABLE_CHANGES, TrainRunConfig
from dlotk.rl.sac import SAC, SACConfig
from dlotk.scale import ray_session
from dlotk.sim.bank import load_shape_bank
from dlotk.sim.collect import StopOnCtrlC, episode_seed
from dlotk.sim.env import VecDLOEnv
from dlotk.sim.explore import Explorer
from dlotk.sim.rules import FAILURES
from dlotk.sim.safety import safe_increment

CHECKPOINT_VERSION = 1


def sac_config(run: TrainRunConfig) -> SACConfig:
    """The agent's configuration for a run.

    Two guards against a critic divergence (seen in MBPO runs on the CPU profile, where
    Q grew to 5e4 within two epochs, or to 1e3 against a looser bound): the Bellman
    target is clamped to the values the reward allows, and the critics' gradient norm is
    clipped at 20 (on this task it is 4.5 at the median and below 9 in 200 updates of a
    healthy run).

    The bounds: per step at worst ``-error_weight x 1 m`` (no shape in the workspace is
    1 m RMS from another), discounted forever; at best every milestone and the success
    bonus, which an episode pays once each, so that no return exceeds their sum (SAC adds
    the entropy bonus's share, see :class:`~dlotk.rl.sac.SACConfig`). An unsafe end's
    ``"hold"`` cost is at most ``unsafe_scale`` times holding 1 m for the steps left, and
    its ``"forever"`` cost that times holding it for ever after this step, so the lower
    bound is that scale times the per-step worst, discounted forever. The first bound
    used here, the per-step best over ``1 - gamma``, was 100 times looser: two runs'
    critics drifted to Q = 1000 under it, against a true value below 14 + the entropy
    term.
    """
    env = run.env_config()
    rc = env.reward
    gamma = SACConfig.gamma
    r_min = -rc.error_weight * 1.0 * rc.unsafe_scale
    episode_max = rc.milestone_bonus * len(rc.milestones) + rc.success_bonus
    high = (env.max_step_pos, env.max_step_pos, env.max_step_yaw) * 2
    return SACConfig(
        action_high=high,
        hidden=run.hidden,
        batch_size=run.batch_size,
        device=run.device,
        seed=run.seed,
        q_bounds=(r_min / (1 - gamma), episode_max),
        max_grad_norm=20.0,
    )


@dataclass
class RunState:
    """Progress of a run; checkpointed.

    Attributes:
        epoch: The epoch in progress (0-based); ``epochs`` when done.
        epoch_step: Environment steps done in the epoch in progress.
        env_steps: Environment steps of this run (random phase included).
        episodes: Episodes started (seeds are numbered by it).
        episodes_done: Episodes finished and logged.
        updates: SAC gradient updates.
        wall_s: Training time in seconds over all sessions, evaluation excluded.
        eval_s: Time spent in periodic evaluations.
        random_done: The random-policy phase is over.
        model_epoch: Last epoch whose model round ran (-1: none).
        curve: The learning curve: one row per periodic evaluation (``curves.csv``'s columns).
        sessions: Times the run was started or resumed.
    """

    epoch: int = 0
    epoch_step: int = 0
    env_steps: int = 0
    episodes: int = 0
    episodes_done: int = 0
    updates: int = 0
    wall_s: float = 0.0
    eval_s: float = 0.0
    random_done: bool = False
    model_epoch: int = -1
    curve: list[dict[str, float]] = field(default_factory=list)
    sessions: int = 0


@dataclass
class TrainSummary:
    """What a :meth:`Trainer.run` call did."""

    run_dir: Path
    state: RunState
    resumed: bool
    interrupted: bool
    lost_episodes: list[str]
    complete: bool = False
    """The run was already complete: nothing was trained or written."""


def _atomic_json(path: Path, obj: Any) -> None:
    write_atomic(path, json.dumps(obj, indent=2) + "\n")


def _read_checkpoint(path: Path) -> dict[str, Any]:
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise DlotkError(f"checkpoint {path} cannot be read ({exc}); delete it to restart the run") from None
    if blob.get("version") != CHECKPOINT_VERSION:
        raise DlotkError(f"checkpoint {path} has version {blob.get('version')}, not {CHECKPOINT_VERSION}")
    return dict(blob)


def _run_state(blob: dict[str, Any]) -> RunState:
    known = {f.name for f in fields(RunState)}
    return RunState(**{k: v for k, v in blob["state"].items() if k in known})


class Trainer:
    """One MBPO or SAC run in its run directory (see the module docstring).

    Args:
        config: The run's configuration.
        progress: Optional callback for a live display.
    """

    def __init__(self, config: TrainRunConfig, progress: ProgressFn | None = None) -> None:
        self.config = config
        self.progress = progress
        self.root = Path(config.run_dir)
        self.env_config = config.env_config()
        self.state = RunState()
        self.rng = np.random.default_rng([config.seed, 7])
        self._live: dict[str, float] = {}
        self._writer: Any = None
        self._obs = np.zeros(0)
        self._ep_return = 0.0
        self._ep_stage = "random"
        self._last_ckpt = 0.0
        self._mark = 0.0
        self._epoch_log: dict[str, Any] = {}
        self._resumed: bool | None = None
        self.complete = False
        """The run directory holds this run with its ``epochs`` all done (found by :meth:`check`)."""

    # ------------------------------------------------------------------ set-up
    def check(self) -> bool:
        """Check the run directory and every input before anything is written.

        A run directory is resumed only if this command created it as a run (its
        ``config.json``) with the same settings (bar :data:`RESUMABLE_CHANGES`); a file, or a
        folder holding anything else, is refused (:func:`dlotk.outputs.claim_folder`). The
        initial dataset is read here, so a missing or truncated one fails before the run starts.

        Returns:
            Whether an existing run is to be resumed (:attr:`complete` says if it is done).

        Raises:
            DlotkError: A run directory that may not be used, or a bad ``init_dataset``.
        """
        if self._resumed is not None:
            return self._resumed

        cfg = self.config
        command = f"dlotk train {cfg.algo}"
        resumed = claim_folder(self.root, command, field="run_dir", own="reuse")
        cfg_path = self.root / "config.json"
        self._previous: dict[str, Any] = {}
        if resumed:
            try:
                self._previous = json.loads(cfg_path.read_text())
                old = self._previous["run"]
            except (OSError, ValueError, KeyError) as exc:
                raise DlotkError(f"{cfg_path} cannot be read ({exc}); use a new --run-dir") from None
            new = cfg.to_dict()
            # A setting added after the run was written counts at its default.
            defaults = {f.name: f.default for f in fields(TrainRunConfig)}
            old = {k: old.get(k, defaults.get(k)) for k in new}
            diff = sorted(k for k in new if k not in RESUMABLE_CHANGES and old.get(k) != new[k])
            if diff:
                shown = ", ".join(f"{k}: {old.get(k)!r} -> {new[k]!r}" for k in diff[:4])
                raise DlotkError(
                    f"{self.root} holds another run ({shown}); resume it with the same settings or use a new --run-dir"
                )
            # The simulated setup itself may have changed with dlotk (e.g. the DLO's imperfection):
            # a run continued on other physics would mix two setups in one buffer and one model.
            # The rule is dataset merge's (setup_of); a record without an env cannot be checked.
            logged = self._previous.get("env")
            if isinstance(logged, dict) and logged:
                now = json.loads(json.dumps(self.env_config.to_dict(), default=str))  # as the record holds it
                changed = first_difference(setup_of(logged), setup_of(now))
                if changed:
                    raise DlotkError(
                        f"{self.root} was trained on another simulated setup ({changed}; a newer dlotk); use a new --run-dir"
                    )
            ckpt = self.root / "checkpoints" / "latest.pt"
            if ckpt.exists():
                self._load_state(ckpt)
                self.complete = self.state.epoch >= cfg.epochs
        self._init_transitions: Any = None
        if cfg.init_dataset is not None and not self.complete:
            try:
                self._init_transitions = Dataset.open(cfg.init_dataset).transitions()
            except DlotkError as exc:
                raise DlotkError(f"--init-dataset: {exc}") from None
        self._resumed = resumed
        return resumed

    def _load_state(self, ckpt: Path) -> None:
        """Only the run's progress (:class:`RunState`) from its checkpoint."""
        self.state = _run_state(_read_checkpoint(ckpt))

    def _prepare(self) -> bool:
        """Create or reopen the run directory; returns whether a run was resumed."""
        resumed = self.check()
        cfg = self.config
        torch.set_num_threads(cfg.threads)
        cfg_path = self.root / "config.json"
        resolved = {
            "command": f"dlotk train {cfg.algo}",
            "run": cfg.to_dict(),
            "env": self.env_config.to_dict(),
            "sac": sac_config(cfg).to_dict(),
            "ensemble": self._ensemble_config().to_dict() if cfg.algo == "mbpo" else None,
            "provenance": provenance(),
        }
        ckpt = self.root / "checkpoints" / "latest.pt"
        if resumed:
            # The code that started the run stays on record; each resume adds its own.
            previous = self._previous
            resolved["provenance"] = previous.get("provenance", resolved["provenance"])
            resolved["resumed_with"] = [*previous.get("resumed_with", []), provenance()]
        targets_path = self.root / "eval_targets.npz"
        if targets_path.exists():
            self.targets = PeriodicTargets.load(targets_path)
        else:
            bank = load_shape_bank(None, self.env_config)
            self.targets = periodic_targets(cfg.init, bank, cfg.eval_targets)
        e0 = initial_errors(self.targets, self.env_config.material.length) * 1e3
        resolved["eval_targets"] = {
            "n": len(self.targets),
            "source": self.targets.source,
            "initial_error_mm": {
                "median": float(np.median(e0)),
                "min": float(e0.min()),
                "max": float(e0.max()),
            },
        }
        # config.json first: it is what marks the folder as this run's (dlotk.outputs), so a
        # run killed right after it is resumed rather than refused as someone else's folder.
        self.root.mkdir(parents=True, exist_ok=True)
        _atomic_json(cfg_path, resolved)
        self.episodes = Dataset.create(
            self.root / "episodes", meta={"created_by": resolved["command"]}, exist_ok=True
        )
        self.eval_ds = Dataset.create(
            self.root / "eval", meta={"created_by": resolved["command"]}, exist_ok=True
        )
        if not targets_path.exists():
            self.targets.save(targets_path)

        self.agent = SAC(sac_config(cfg))
        self.curriculum_auto: dict[str, Any] = {}
        self.model: Any = None
        self.synthetic: ReplayBuffer | None = None
        if cfg.algo == "mbpo":
            self.model = Ensemble(self._ensemble_config())
            rounds = math.ceil(cfg.epoch_steps / cfg.rollout_every)
            self.synthetic = ReplayBuffer.for_model_rollouts(
                cfg.rollout_length, cfg.rollout_batch * rounds, cfg.retain_epochs, device=self.agent.device
            )
            self.model_gen = torch.Generator(device=self.model.device).manual_seed(cfg.seed)
        self.curriculum_auto = self._curriculum_auto(resumed)
        if self.curriculum_auto:
            resolved["curriculum_auto"] = self.curriculum_auto
            _atomic_json(cfg_path, resolved)
        self.goals = make_goal_generator(
            cfg.goal_generator,
            curriculum_config(cfg, self.env_config, self.curriculum_auto.get("candidates")),
        )
        self.real = ReplayBuffer(
            max(4096, cfg.random_steps + cfg.epoch_steps), grow=True, device=self.agent.device
        )
        if self._init_transitions is not None:
            self.real.add_transitions(self._init_transitions)
            self.state.random_done = True

        self.lost: list[str] = []
        if resumed and ckpt.exists():
            self._load_checkpoint(ckpt)
        # (Killed before the first checkpoint: the run starts over, keeping its logged episodes.)
        self.lost = self._move_partials()
        logged = self.real.add_transitions(self.episodes.transitions()) if len(self.episodes) else 0
        if logged > self.state.env_steps:
            # Episodes that ended after the checkpoint: kept, and counted where they belong.
            extra = logged - self.state.env_steps
            if self.state.random_done:
                self.state.epoch_step += extra
            self.state.env_steps = logged
        self.state.episodes_done = len(self.episodes)
        self.state.episodes = max(self.state.episodes, self.state.episodes_done + len(self.lost))
        self.state.sessions += 1
        return resumed

    def _curriculum_auto(self, resumed: bool) -> dict[str, Any]:
        """``M`` for ``--curriculum-candidates auto``: the resumed run's, else measured now ({} if unused).

        A resumed run keeps the ``M`` it started with, whatever machine it continues on, so
        that its epochs stay comparable; the machine it was measured on is on record with it.
        """
        cfg = self.config
        if cfg.curriculum_candidates != "auto" or cfg.algo != "mbpo" or cfg.goal_generator not in VARIANTS:
            return {}
        previous = self._previous.get("curriculum_auto") if resumed else None
        if isinstance(previous, dict) and isinstance(previous.get("candidates"), int):
            return previous

        _, record = affordable_candidates(
            self.model, cfg.curriculum_rollouts, cfg.curriculum_horizon, cfg.curriculum_budget_s
        )
        return record | {"threads": cfg.threads, "cpu": cpu()}

    def _ensemble_config(self) -> Any:
        cfg = self.config
        return EnsembleConfig(
            n_members=cfg.model_members,
            n_elites=cfg.model_elites,
            hidden=cfg.model_hidden,
            device=cfg.device,
            seed=cfg.seed,
        )

    def _move_partials(self) -> list[str]:
        """Unfinished episodes of a killed process go to ``RUN/lost/`` (kept as evidence)."""
        folder = self.root / "episodes" / "episodes"
        lost = sorted(folder.glob(f"*{PARTIAL_SUFFIX}")) if folder.exists() else []
        if lost:
            (self.root / "lost").mkdir(exist_ok=True)
            for p in lost:
                shutil.move(str(p), self.root / "lost" / p.name)
        return [p.name.removesuffix(PARTIAL_SUFFIX) for p in lost]

    # ------------------------------------------------------------------ checkpoints
    def _checkpoint(self) -> None:
        self._tick()
        folder = self.root / "checkpoints"
        folder.mkdir(exist_ok=True)
        blob: dict[str, Any] = {
            "version": CHECKPOINT_VERSION,
            "state": asdict(self.state),
            "rng": self.rng.bit_generator.state,
            "agent": self.agent.state_dict(),
            "goals": self.goals.state_dict(),
            "model": None,
        }
        if self.model is not None:
            blob["model"] = {k: v.detach().cpu() for k, v in self.model.state_dict().items()}
            blob["model_gen"] = self.model_gen.get_state()
        tmp = folder / "latest.pt.tmp"
        torch.save(blob, tmp)
        os.replace(tmp, folder / "latest.pt")
        self.agent.save(folder / "agent.pt")
        if self.model is not None and self.state.model_epoch >= 0:
            self.model.save(folder / "model.pt.tmp")
            os.replace(folder / "model.pt.tmp", folder / "model.pt")
        self._last_ckpt = time.perf_counter()

    def _load_checkpoint(self, path: Path) -> None:
        blob = _read_checkpoint(path)
        self.state = _run_state(blob)
        self.rng.bit_generator.state = blob["rng"]
        self.agent.load_state_dict(blob["agent"])
        self.goals.load_state_dict(blob["goals"])
        if self.model is not None and blob.get("model") is not None:
            self.model.load_state_dict(blob["model"])
            if self.model.device.type == "cpu":
                self.model_gen.set_state(blob["model_gen"])

    # ------------------------------------------------------------------ time
    def _tick(self) -> None:
        now = time.perf_counter()
        self.state.wall_s += now - self._mark
        self._mark = now

    def _report(self, phase: str) -> None:
        # phase: random, train, model, rollout, eval or done; done counts environment steps.
        if self.progress is not None:
            cfg = self.config
            total = (0 if cfg.init_dataset is not None else cfg.random_steps) + cfg.epochs * cfg.epoch_steps
            self.progress(Progress(self.state.env_steps, total, phase, dict(self._live), item=self.state))

    # ------------------------------------------------------------------ environment
    def _episode_meta(self) -> dict[str, Any]:
        return {
            "command": f"dlotk train {self.config.algo}",
            "run_dir": str(self.root),
            "algo": self.config.algo,
            "profile": self.config.profile,
            "epoch": self.state.epoch,
            "updates": self.state.updates,
            "goal_generator": self.goals.name,
            "env": self.env_config.to_dict(),
        }

    def _start_episode(self) -> None:
        j = self.state.episodes
        seed = episode_seed(self.config.seed, j)
        goal = self.goals.sample(self.real, self.rng)
        obs, info = self.venv.reset_one(0, seed=seed, goal="initial" if goal is None else goal)
        ep_id = self.episodes.allocate_ids(1)[0]
        meta = {
            **self._episode_meta(),
            "episode_index": j,
            "seed": seed,
            "stage": self._ep_stage,
            "shield": self.config.train_shield,
        }
        w = self.episodes.writer(ep_id, meta, visuals=self.config.visuals)
        self.venv.log_reset(w, 0, info["error"])
        self._writer, self._obs, self._ep_return = w, obs, 0.0
        self.state.episodes += 1

    def _env_step(self, action: np.ndarray, stage: str) -> None:
        if self._writer is None:
            self._start_episode()
        if self.config.train_shield:
            # What the safety layer lets through is what the grippers do, so the buffers (and the
            # dynamics model) learn from the executed increment.
            v = self.venv
            action = np.ravel(safe_increment(self.env_config, v.sim.pose[0], action, v.X[0]))
        o, rew, term, trunc, infos = self.venv.step(action.reshape(1, -1), np.array([0]))
        info = infos[0]
        self.venv.log_step(self._writer, 0, info, rew[0], term[0], trunc[0], stage)
        self.real.add(self._obs, info["dr"], rew[0], o[0], term[0], trunc[0])
        self.state.env_steps += 1
        self._ep_return += float(rew[0])
        self._obs = o[0]
        if term[0] or trunc[0]:
            self._writer.close(info["end_reason"])
            self._writer = None
            self.state.episodes_done += 1
            log = self._epoch_log
            log["episodes"] = log.get("episodes", 0) + 1
            log["return_sum"] = log.get("return_sum", 0.0) + self._ep_return
            log["successes"] = log.get("successes", 0) + int(info["is_success"])
            # Unsafe ends (out of bounds, overstretch, sim_unstable) terminate without a cost in
            # the paper's reward; their rate over training shows whether quitting pays.
            log["unsafe"] = log.get("unsafe", 0) + int(bool(info["failure"]))
            reasons = log.setdefault("end_reasons", {})
            reasons[info["end_reason"]] = reasons.get(info["end_reason"], 0) + 1
            self._live["return"] = self._ep_return
            self._live["train_success"] = log["successes"] / log["episodes"]
            self._live["train_unsafe"] = log["unsafe"] / log["episodes"]

    def _maybe_checkpoint(self) -> None:
        """The periodic checkpoint, taken between episodes once a whole step is accounted for.

        Called after a step's counters (``epoch_step``) and updates, never from inside
        :meth:`_env_step`: a checkpoint taken there recorded the step in ``env_steps`` but not
        yet in ``epoch_step``, and each resume then ran one step more than the epoch's budget.
        """
        between_episodes = self._writer is None  # the step just taken ended its episode
        if between_episodes and time.perf_counter() - self._last_ckpt > self.config.checkpoint_every_s:
            self._checkpoint()

    def _close_in_flight(self, keep: bool) -> None:
        """End the episode in flight.

        Closed as ``"stopped"`` when ``keep`` (its rows are already in the real buffer, so the
        log must have them too); after a failure it is left as a ``.partial`` file.
        """
        if self._writer is not None:
            if self._writer.n_steps == 0:
                self._writer.abort(keep=False)
            elif keep:
                self._writer.close("stopped")
                self.state.episodes_done += 1
            else:
                self._writer.abort()
            self._writer = None

    # ------------------------------------------------------------------ learning
    def _updates(self, n: int) -> None:
        cfg = self.config
        if n == 0 or len(self.real) < min(cfg.batch_size, 64):
            return

        def draw() -> TransitionBatch:
            if self.synthetic is not None:
                return sample_mixed(
                    self.real, self.synthetic, cfg.batch_size, cfg.synthetic_fraction, self.rng
                )
            return self.real.sample(cfg.batch_size, self.rng)

        # One block: on a multi-threaded CPU, SAC runs each update as two concurrent halves.
        sums = {k: mean * n for k, mean in self.agent.update_many(draw, n).items()}
        self.state.updates += n
        for k, val in sums.items():
            self._live[k] = val / n
            acc = self._epoch_log.setdefault("sac", {})
            acc[k] = acc.get(k, 0.0) + val
        self._epoch_log["sac_updates"] = self._epoch_log.get("sac_updates", 0) + n

    def _train_model(self) -> None:
        cfg = self.config
        self._report("model")
        n = len(self.real)
        X = self.real.obs[:n, : 2 * N_KEYPOINTS].reshape(n, N_KEYPOINTS, 2)
        X_next = self.real.next_obs[:n, : 2 * N_KEYPOINTS].reshape(n, N_KEYPOINTS, 2)
        dr = self.real.action[:n].reshape(n, 2, 3)
        tc = FitConfig(
            max_epochs=cfg.model_max_epochs,
            time_limit_s=cfg.model_time_limit_s,
            seed=int(self.rng.integers(2**31)),
        )
        report = fit(self.model, (X, dr, X_next), tc)
        self.state.model_epoch = self.state.epoch
        elites = report.elites
        self._live["model_nll"] = float(np.mean([report.holdout_nll[i] for i in elites]))
        self._live["model_mse"] = float(np.mean([report.holdout_mse[i] for i in elites]))
        self._epoch_log["model"] = {
            "holdout_nll": report.holdout_nll,
            "holdout_mse": report.holdout_mse,
            "elites": elites,
            "epochs": report.epochs,
            "stopped_by": report.stopped_by,
            "wall_time_s": report.wall_time_s,
            "setup_time_s": report.setup_time_s,
            "n_train": report.n_train,
        }

    def _rollout(self) -> None:
        """Branch ``rollout_batch`` model rollouts from real states with the current policy."""
        cfg = self.config
        assert self.synthetic is not None
        if len(self.real) == 0 or self.state.model_epoch < 0:
            return
        self._report("rollout")
        t0 = time.perf_counter()
        menv = ModelEnv(self.model, self.env_config, "random_elite", self.model_gen)
        idx = self.real.indices(cfg.rollout_batch, self.rng)
        obs = self.real.obs[idx]
        # Milestones below the start state's error count as paid: the real episode got there.
        X, goal = obs[:, : 2 * N_KEYPOINTS], obs[:, -2 * N_KEYPOINTS :]
        err = np.sqrt(((X - goal).reshape(-1, N_KEYPOINTS, 2) ** 2).sum(-1).mean(-1))
        passed = err[:, None] < np.asarray(self.env_config.reward.milestones)[None, :]
        o = menv.reset(obs, passed=passed)
        added, var_sum = 0, 0.0
        for _ in range(cfg.rollout_length):
            o_np = o.cpu().numpy()
            a = self.agent.act(o_np)
            o2, rew, term, trunc, info = menv.step(a)
            term_np, trunc_np = term.cpu().numpy(), trunc.cpu().numpy()
            self.synthetic.add(
                o_np, info["dr"].cpu().numpy(), rew.cpu().numpy(), o2.cpu().numpy(), term_np, trunc_np
            )
            added += len(o_np)
            var_sum += float(info["variance"].sum())
            alive = ~(term_np | trunc_np)
            if not alive.any():
                break
            # Only the rollouts that go on are stepped again (a terminal state has no successor).
            o = menv.reset(o2[torch.from_numpy(alive).to(o2.device)], passed=menv.passed[alive])
        log = self._epoch_log.setdefault(
            "rollouts", {"rounds": 0, "transitions": 0, "variance_sum": 0.0, "time_s": 0.0}
        )
        log["rounds"] += 1
        log["transitions"] += added
        log["variance_sum"] += var_sum
        log["time_s"] += time.perf_counter() - t0
        self._live["model_var_mm2"] = var_sum / max(added, 1) * 1e6

    # ------------------------------------------------------------------ evaluation
    def _evaluate(self, epochs_done: int) -> PeriodicResult:
        self._tick()
        self._report("eval")
        t0 = time.perf_counter()
        meta = {**self._episode_meta(), "purpose": "periodic evaluation", "env_steps": self.state.env_steps}
        result = evaluate_policy(
            lambda o: self.agent.act(o, deterministic=True),
            self.targets,
            self.env_config,
            n_envs=self.config.eval_envs,
            nthread=self.config.threads,
            dataset=self.eval_ds,
            meta=meta,
            visuals=self.config.visuals,
        )
        dt = time.perf_counter() - t0
        self.state.eval_s += dt
        self._mark = time.perf_counter()  # evaluation time is not training time
        row = {
            "epoch": float(epochs_done),
            "env_steps": float(self.state.env_steps),
            "wall_s": round(self.state.wall_s, 2),
            "updates": float(self.state.updates),
            "success_rate": result.success_rate,
            "mean_min_error_mm": result.mean_min_error * 1e3,
            "mean_final_error_mm": result.mean_final_error * 1e3,
            "eval_s": round(dt, 2),
            # Unsafe ends of the deterministic policy's evaluation episodes, and of the training
            # episodes of the epoch just done (NaN before any): whether the policy learns to stay.
            "eval_unsafe_rate": sum(result.end_reasons.get(f, 0) for f in FAILURES[1:]) / len(self.targets),
            "train_unsafe_rate": (
                self._epoch_log.get("unsafe", 0) / self._epoch_log["episodes"]
                if self._epoch_log.get("episodes")
                else float("nan")
            ),
        }
        self.state.curve.append(row)
        self._live["eval_success"] = result.success_rate
        self._live["eval_min_err_mm"] = result.mean_min_error * 1e3
        self._write_curves()
        return result

    def _write_curves(self) -> None:
        label = f"{self.config.algo} seed {self.config.seed}"
        write_curve_table(self.state.curve, self.root / "curves")
        plot_curves(
            {label: self.state.curve},
            self.root / "curves.png",
            title=f"{self.root.name} ({self.config.init})",
        )

    def _end_epoch(self) -> None:
        log = self._epoch_log
        n_up = log.pop("sac_updates", 0)
        sac = {k: v / max(n_up, 1) for k, v in log.pop("sac", {}).items()}
        eps = log.get("episodes", 0)
        line = {
            "epoch": self.state.epoch,
            "env_steps": self.state.env_steps,
            "updates": self.state.updates,
            "wall_s": round(self.state.wall_s, 2),
            "episodes": eps,
            "mean_return": log.get("return_sum", 0.0) / eps if eps else None,
            "train_success_rate": log.get("successes", 0) / eps if eps else None,
            "train_unsafe_rate": log.get("unsafe", 0) / eps if eps else None,
            "train_end_reasons": log.get("end_reasons", {}),
            "sac": sac,
            **{
                k: v
                for k, v in log.items()
                if k not in ("episodes", "return_sum", "successes", "unsafe", "end_reasons")
            },
        }
        with open(self.root / "metrics.jsonl", "a") as f:
            f.write(json.dumps(line) + "\n")
        self._epoch_log = {}

    # ------------------------------------------------------------------ main loop
    def run(self) -> TrainSummary:
        """Train (or resume) until ``epochs`` epochs are done or Ctrl-C."""
        # With --backend ray, one cluster connection for the whole run (a local cluster starts in
        # seconds, too slow to repeat every epoch), made before anything is written.
        if self.check() and self.complete:
            # Nothing to train: the directory is left as it is.
            return TrainSummary(self.root, self.state, True, False, [], complete=True)
        with ray_session(self.config.backend, self.config.address, self.config.threads):
            return self._run()

    def _run(self) -> TrainSummary:
        resumed = self._prepare()
        cfg = self.config
        self.venv = VecDLOEnv(1, self.env_config, nthread=1)
        self._mark = self._last_ckpt = time.perf_counter()
        stop = StopOnCtrlC()
        ok = False
        try:
            if not self.state.random_done:
                self.goals.begin_epoch(self._context(-1))
                explorer = Explorer(self.env_config, "random", self.rng)
                self._ep_stage = "random"
                while self.state.env_steps < cfg.random_steps and not stop.requested:
                    if self._writer is None:
                        self._start_episode()
                    a, _ = explorer.act(self._obs)
                    self._env_step(np.asarray(a), "random")
                    self._maybe_checkpoint()
                    if self.state.env_steps % 50 == 0:
                        self._report("random")
                if not stop.requested:
                    # The random phase's last episode ends with it, so every policy episode is the policy's.
                    self._close_in_flight(keep=True)
                    self.state.random_done = True
                    self._checkpoint()
            self._ep_stage = "rl"
            if not stop.requested and not self.state.curve and cfg.eval_every:
                self._evaluate(0)
                self._checkpoint()
            while self.state.epoch < cfg.epochs and not stop.requested:
                self._run_epoch(stop)
            ok = True
        finally:
            stop.restore()
            # Done or Ctrl-C: the episode in flight is closed as "stopped". An exception leaves
            # it as a .partial file, moved to lost/ when the run is resumed.
            self._close_in_flight(keep=ok)
        interrupted = stop.requested
        self._checkpoint()
        self._report("done")
        return TrainSummary(self.root, self.state, resumed, interrupted, self.lost)

    def _context(self, epoch: int) -> GoalContext:
        scenario, init = self.venv.scenario, self.env_config.init
        return GoalContext(
            epoch,
            self.real,
            self.agent,
            self.model,
            self.env_config,
            self.rng,
            lambda n, rng: scenario.initial_states(init, n, rng),
            backend=self.config.backend,
            address=self.config.address,
            num_cpus=self.config.threads,
            task_candidates=self.config.task_candidates,
        )

    def _run_epoch(self, stop: Any) -> None:
        cfg, st = self.config, self.state
        if self.model is not None and st.model_epoch < st.epoch:
            self._train_model()
        if st.epoch_step == 0:
            # After the model round: the self-curriculum judges goals with this epoch's model.
            if self.goals.name != "uniform":
                self._report("curriculum")
            t0 = time.perf_counter()
            stats = self.goals.begin_epoch(self._context(st.epoch))
            self._epoch_log |= {"goals": stats | {"goal_selection_s": time.perf_counter() - t0}}
            if "curriculum_in_band" in stats:
                self._live["goals_in_band"] = stats["curriculum_in_band"]
            if stats.get("curriculum_retries"):  # dead Ray workers' tasks, rerun
                self._live["curriculum_retries"] = (
                    self._live.get("curriculum_retries", 0.0) + stats["curriculum_retries"]
                )
            record = getattr(self.goals, "record", None)
            if record is not None:
                write_curriculum_epoch(epoch_path(self.root, st.epoch), record)
        if self.synthetic is not None and len(self.synthetic) == 0:
            self._rollout()
        while st.epoch_step < cfg.epoch_steps and not stop.requested:
            if self.synthetic is not None and st.epoch_step % cfg.rollout_every == 0 and st.epoch_step > 0:
                self._rollout()
            if self._writer is None:
                self._start_episode()
            self._env_step(self.agent.act(self._obs), "rl")
            self._updates(cfg.updates_per_step)
            st.epoch_step += 1
            self._maybe_checkpoint()
            if st.epoch_step % 25 == 0:
                self._tick()
                self._live["steps_per_s"] = st.env_steps / max(st.wall_s, 1e-9)
                self._report("train")
        if stop.requested:
            return
        self._tick()
        if cfg.eval_every and (st.epoch + 1) % cfg.eval_every == 0:
            self._evaluate(st.epoch + 1)
        self._end_epoch()
        st.epoch += 1
        st.epoch_step = 0
        self._checkpoint()


def load_run_config(run_dir: Path) -> dict[str, Any]:
    """The resolved ``config.json`` of a run directory."""
    p = Path(run_dir) / "config.json"
    try:
        return dict(json.loads(p.read_text()))
    except FileNotFoundError:
        raise DlotkError(
            f"{run_dir} is not a training run (no config.json); give the --run-dir of dlotk train"
        ) from None
    except ValueError as exc:
        raise DlotkError(f"{p} is not valid JSON ({exc})") from None


def read_curve(run_dir: Path) -> list[dict[str, float]]:
    """A run's learning curve from its ``curves.csv``."""
    p = Path(run_dir) / "curves.csv"
    if not p.exists():
        raise DlotkError(f"{run_dir} has no curves.csv yet; it is written after the first evaluation")
    with open(p, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


__all__ = [
    "PROFILES",
    "RunState",
    "TrainRunConfig",
    "TrainSummary",
    "Trainer",
    "load_run_config",
    "read_curve",
]
