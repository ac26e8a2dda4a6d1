"""Exploration episodes into a dataset, every step logged to MCAP as it happens.

Episodes run in a :class:`~dlotk.sim.env.VecDLOEnv` whose physics is spread over the worker
threads. Episode ``j`` draws all its randomness from ``(seed, j)`` and the physics does
not depend on how episodes are batched, so a collection is identical for any ``workers``,
and on Ray (``backend="ray"``, see :mod:`dlotk.scale`), where every episode is one Ray task
(:func:`run_episode`) that writes its file straight into the dataset.
"""

from __future__ import annotations

import signal
import threading
from collections import Counter
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from dlotk.constants import OBS_DIM
from dlotk.errors import DataError
from dlotk.logs import VISUALS_HELP
from dlotk.outputs import claim_folder
from dlotk.progress import Progress, ProgressFn
from dlotk.provenance import provenance
from dlotk.scale import BACKENDS, check_backend, ray_session, remove_partials, run_ray
from dlotk.settings import check_settings, flags_of, setting
from dlotk.sim.bank import load_shape_bank
from dlotk.sim.config import EnvConfig, InitMode
from dlotk.sim.env import VecDLOEnv
from dlotk.sim.explore import ExploreMode, Explorer
from dlotk.sim.shapes import load_goals

_COMMAND_ORDER = (
    "episodes",
    "steps",
    "init",
    "explorer",
    "seed",
    "stiffness_scale",
    "shape_bank",
    "goals",
    "visuals",
)
"""The settings in a collection's recorded command, in the order it has always written them."""


@dataclass(frozen=True)
class CollectConfig:
    """Configuration of ``dlotk collect``, validated on creation.

    Attributes:
        out: Dataset folder (created if missing or empty, appended to if ``dlotk collect`` made it).
        episodes: Number of episodes to collect.
        steps: Step limit per episode (the env truncates there).
        init: Initial condition.
        seed: Base seed; episode ``j`` uses ``(seed, j)``.
        workers: Physics threads (at most the machine's cores).
        explorer: ``"random"`` (uniform increments) or ``"scripted"`` (safe random walk).
        stiffness_scale: Multiplies the DLO's bending stiffness.
        shape_bank: Dataset of diverse shapes for ``init="diverse"``.
        goals: File of target shapes (see :mod:`dlotk.sim.shapes`); episode ``j`` logs
            goal ``j mod N`` as its target, so its error and reward measure progress
            towards it. Without it the initial shape is the nominal target.
        visuals: Also log the Foxglove topics that viewers draw (about 2.3x the size).
        backend: ``"local"`` (threads here) or ``"ray"`` (one Ray task per episode).
        address: The Ray cluster's address (``None``: a local cluster of ``workers`` CPUs).
        allow_mixed: Append to a dataset whose episodes have another setup (material, boxes,
            step bounds, sim step) or initial condition; without it that is refused.
        env: Remaining environment settings.
    """

    out: Path
    episodes: int = setting(
        10, "--episodes", "Number of episodes.", short="-n", lo=1, hi=1_000_000, always=True
    )
    steps: int = setting(
        100, "--steps", "Step limit per episode (0.2 s each).", lo=1, hi=100_000, always=True
    )
    init: InitMode = setting(
        "straight",
        "--init",
        "Initial condition: straight | diverse.",
        choices=("straight", "diverse"),
        always=True,
    )
    seed: int = setting(0, "--seed", "Base seed; episode j uses (seed, j).", lo=0, hi=2**63 - 1, always=True)
    workers: int = setting(
        2, "--workers", "Physics threads (cores).", short="-w", lo=1, hi=256, learned=False
    )
    explorer: ExploreMode = setting(
        "scripted",
        "--explorer",
        "random | scripted (safe smooth random walk).",
        choices=("random", "scripted"),
        always=True,
    )
    stiffness_scale: float = setting(
        1.0, "--stiffness-scale", "Multiply the bending stiffness.", lo=1e-3, hi=1e3, show=lambda v: f"{v:g}"
    )
    shape_bank: str | None = setting(
        None, "--shape-bank", "Dataset of diverse shapes for --init diverse (default: the shipped one)."
    )
    goals: Path | None = setting(
        None,
        "--goals",
        "Target shapes (.npy (N,13,2) or .csv, 26 numbers a line); episode j logs goal j mod N.",
    )
    visuals: bool = setting(True, "--visuals", VISUALS_HELP, off="--no-visuals")
    backend: str = setting(
        "local",
        "--backend",
        "local (threads here) | ray (one Ray task per episode; pip install 'dlotk\\[ray]').",
        choices=BACKENDS,
        learned=False,
    )
    address: str | None = setting(
        None, "--address", "Ray cluster address (default: a local cluster of --workers CPUs).", learned=False
    )
    allow_mixed: bool = setting(
        False,
        "--allow-mixed",
        "Append to a dataset whose episodes have another setup (material, boxes, step bounds) or --init.",
        learned=False,
    )
    env: EnvConfig = field(default_factory=lambda: EnvConfig(terminate_on_success=False))

    def __post_init__(self) -> None:
        check_backend(self.backend, self.address)
        check_settings(self)

    def command_line(self) -> str:
        """The ``dlotk collect`` command that makes these episodes again (the card shows it).

        Every setting that changes the episodes gets its flag (the declared ones always, the
        rest where they differ from the default); workers, backend and the mixing permission
        are left out: the episodes do not depend on them.
        """
        defaults = {f.name: f.default for f in fields(CollectConfig)}
        flags = flags_of(CollectConfig)
        parts = ["dlotk collect"]
        for name in _COMMAND_ORDER:
            value, flag = getattr(self, name), flags[name]
            if flag.always or (value is not None and value != defaults[name]):
                parts.append(flag.argument(value))
        return " ".join([*parts, f"--out {self.out}"])

    def env_config(self) -> EnvConfig:
        """The env configuration this collection runs with."""
        material = replace(self.env.material, stiffness_scale=self.stiffness_scale)
        return replace(
            self.env, material=material, max_steps=self.steps, init=self.init, shape_bank=self.shape_bank
        )


@dataclass
class CollectSummary:
    """What a collection produced."""

    dataset: Path
    episode_ids: list[str]
    steps: int
    end_reasons: Counter[str]
    interrupted: bool = False
    retried: list[str] = field(default_factory=list)
    """Episodes rerun (same id) because their Ray worker died mid-episode."""


def episode_seed(seed: int, index: int) -> int:
    """The seed of episode ``index`` of a collection with base ``seed``."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0] >> 1)


@dataclass
class CollectPlan:
    """A collection checked and ready to run (see :func:`prepare`).

    Attributes:
        config: The configuration.
        goals: The target shapes of ``config.goals`` (``None``: none given).
        bank: The shape bank of ``init="diverse"`` (``None`` for straight).
        appends: ``config.out`` is a dataset of ``dlotk collect`` that the episodes are added to.
    """

    config: CollectConfig
    goals: np.ndarray | None
    bank: Any
    appends: bool


def prepare(config: CollectConfig) -> CollectPlan:
    """Check every input and the output folder, before anything is written or simulated.

    Raises:
        DlotkError: Bad goals or shape bank; an output that is a file or a folder of anything
            but ``dlotk collect``'s datasets; a dataset to append to whose episodes have
            another setup or initial condition (and not ``allow_mixed``).
    """
    env_cfg = config.env_config()
    goals = load_goals(config.goals, env_cfg.material.length) if config.goals is not None else None
    bank = None
    if config.init == "diverse":
        bank = load_shape_bank(config.shape_bank, env_cfg)
    appends = claim_folder(config.out, "dlotk collect", own="reuse")
    if appends and not config.allow_mixed:
        _check_appendable(config, env_cfg)
    return CollectPlan(config, goals, bank, appends)


def _check_appendable(config: CollectConfig, env_cfg: EnvConfig) -> None:
    """Refuse episodes unlike the dataset's: the check of ``dlotk dataset merge``, and the init."""
    import json

    # pyarrow (with the dataset): loaded only when episodes are logged, here and below.
    from dlotk.logs.dataset import Dataset
    from dlotk.logs.ops import dataset_setups, first_difference, setup_of

    ds = Dataset.open(config.out)
    # Through JSON, as the episodes' files hold it (tuples become lists).
    env = json.loads(json.dumps(env_cfg.to_dict(), default=str))
    ours = setup_of(env)
    theirs = dataset_setups(ds)
    diff = ""
    if theirs and ours not in theirs:
        diff = first_difference(theirs[0], ours)
    inits = sorted({str(e["config"]["init"]) for e in ds.entries().values() if "init" in e.get("config", {})})
    if not diff and inits and config.init not in inits:
        diff = f"init is {json.dumps(inits[0])} vs {json.dumps(config.init)}"
    if diff:
        raise DataError(
            f"cannot append to {config.out}: {diff}; collect into a new output folder (and `dlotk dataset merge "
            "--allow-mixed` if you want them together), or set allow_mixed=True to append anyway"
        )


def collect(config: CollectConfig | CollectPlan, progress: ProgressFn | None = None) -> CollectSummary:
    """Run ``config.episodes`` exploration episodes and log each one into the dataset.

    Every input is checked first (:func:`prepare`, unless given a plan). With
    ``backend="ray"`` the cluster is joined (or a local one started) before anything is
    written, so an unreachable ``address`` leaves no dataset behind.

    Args:
        config: What to collect, or a :func:`prepare`'d plan.
        progress: Optional callback for a progress display.

    Returns:
        A summary with the new episode ids.
    """
    plan = config if isinstance(config, CollectPlan) else prepare(config)
    with ray_session(plan.config.backend, plan.config.address, plan.config.workers):
        return _collect(plan, progress)


def _collect(plan: CollectPlan, progress: ProgressFn | None) -> CollectSummary:
    from dlotk.logs.dataset import Dataset

    config, goals = plan.config, plan.goals
    env_cfg = config.env_config()
    # Eight envs per thread: batches that large keep both cores busy (bench_sim: 1.8x on
    # two cores with 16 envs, 1.65x with 8).
    n_slots = min(config.episodes, 8 * config.workers)
    venv = VecDLOEnv(n_slots, env_cfg, nthread=config.workers, shape_bank=plan.bank)
    ds = Dataset.create(config.out, meta={"created_by": "dlotk collect"}, exist_ok=True)
    ids = ds.allocate_ids(config.episodes)
    base_meta: dict[str, Any] = {
        "env": env_cfg.to_dict(),
        "explorer": config.explorer,
        "collection_seed": config.seed,
        "init": config.init,
        "goals_file": str(config.goals) if config.goals is not None else None,
        "command": "dlotk collect",
        "command_line": config.command_line(),
        **provenance(),
    }
    if config.backend == "ray":
        return _collect_ray(config, ds, ids, base_meta, progress)
    pending = list(range(config.episodes))[::-1]
    slot_ep: list[int | None] = [None] * n_slots
    writers: list[Any] = [None] * n_slots
    explorers: list[Explorer | None] = [None] * n_slots
    obs = np.zeros((n_slots, OBS_DIM))
    reasons: Counter[str] = Counter()
    steps_done = 0
    done = 0

    def start(slot: int) -> None:
        j = pending.pop()
        seed = episode_seed(config.seed, j)
        # Exploration has no target of its own: unless goals are given, the initial shape
        # is logged as the nominal goal, so the error column reads "distance moved".
        o, info = venv.reset_one(slot, seed=seed, goal="initial" if goals is None else goals[j % len(goals)])
        obs[slot] = o
        explorers[slot] = Explorer(env_cfg, config.explorer, np.random.default_rng([config.seed, j, 1]))
        meta = {**base_meta, "episode_index": j, "seed": seed, "bank_index": info["bank_index"]}
        w = ds.writer(ids[j], meta, visuals=config.visuals)
        venv.log_reset(w, slot, info["error"])
        slot_ep[slot], writers[slot] = j, w

    stop = StopOnCtrlC()
    try:
        for slot in range(n_slots):
            start(slot)
        while any(e is not None for e in slot_ep) and not stop.requested:
            active = np.array([s for s in range(n_slots) if slot_ep[s] is not None])
            actions, stages = [], []
            for s in active:
                ex = explorers[s]
                assert ex is not None
                a, ainfo = ex.act(obs[s])
                actions.append(a)
                stages.append(ainfo["stage"])
            o, rew, term, trunc, infos = venv.step(np.stack(actions), active)
            for k, s in enumerate(active):
                obs[s] = o[k]
                info = infos[k]
                venv.log_step(writers[s], s, info, rew[k], term[k], trunc[k], stages[k])
                steps_done += 1
                if term[k] or trunc[k]:
                    writers[s].close(info["end_reason"])
                    writers[s] = None
                    reasons[info["end_reason"]] += 1
                    done += 1
                    slot_ep[s] = None
                    if progress is not None:
                        progress(
                            Progress(
                                done, config.episodes, "collect", {"steps": steps_done, "ends": dict(reasons)}
                            )
                        )
                    if pending:
                        start(int(s))
        if stop.requested:
            # Ctrl-C: the episodes in flight are closed as complete episodes ending "stopped"
            # (their last step is a truncation, not a terminal state), so nothing is lost and
            # the dataset stays valid. Only a hard kill leaves .partial files behind.
            for s, w in enumerate(writers):
                if w is not None:
                    w.close("stopped")
                    reasons["stopped"] += 1
                    writers[s] = None
            written = [i for i in ids if ds.episode_path(i).exists()]
            return CollectSummary(config.out, written, steps_done, reasons, interrupted=True)
    finally:
        stop.restore()
        # Any other failure keeps every finished episode; the unfinished ones stay as
        # .partial files that `dlotk dataset check` reports.
        for w in writers:
            if w is not None:
                w.abort()
    return CollectSummary(dataset=config.out, episode_ids=ids, steps=steps_done, end_reasons=reasons)


_EPISODE_ENVS: dict[EnvConfig, VecDLOEnv] = {}
"""This process's one-slot env per configuration, reused across :func:`run_episode` calls."""


def run_episode(config: CollectConfig, j: int, episode_id: str, base_meta: dict[str, Any]) -> tuple[int, str]:
    """Episode ``j`` of a collection, alone (one Ray task), logged under ``episode_id``.

    The same episode as :func:`collect`'s local loop writes: its randomness comes from
    ``(seed, j)`` and the physics does not depend on the batch.

    Returns:
        Steps taken and the end reason.
    """
    from dlotk.logs.dataset import Dataset

    env_cfg = config.env_config()
    if env_cfg not in _EPISODE_ENVS:
        _EPISODE_ENVS[env_cfg] = VecDLOEnv(1, env_cfg, nthread=1)
    venv = _EPISODE_ENVS[env_cfg]
    goals = load_goals(config.goals, env_cfg.material.length) if config.goals is not None else None
    seed = episode_seed(config.seed, j)
    o, info = venv.reset_one(0, seed=seed, goal="initial" if goals is None else goals[j % len(goals)])
    explorer = Explorer(env_cfg, config.explorer, np.random.default_rng([config.seed, j, 1]))
    meta = {**base_meta, "episode_index": j, "seed": seed, "bank_index": info["bank_index"]}
    w = Dataset.open(config.out).writer(episode_id, meta, visuals=config.visuals)
    try:
        venv.log_reset(w, 0, info["error"])
        obs, active, steps = o, np.array([0]), 0
        while True:
            a, ainfo = explorer.act(obs)
            out, rew, term, trunc, infos = venv.step(a[None], active)
            obs, info, steps = out[0], infos[0], steps + 1
            venv.log_step(w, 0, info, rew[0], term[0], trunc[0], ainfo["stage"])
            if term[0] or trunc[0]:
                w.close(info["end_reason"])
                return steps, str(info["end_reason"])
    except BaseException:
        w.abort()
        raise


def _collect_ray(
    config: CollectConfig, ds: Any, ids: list[str], base_meta: dict[str, Any], progress: ProgressFn | None
) -> CollectSummary:
    """:func:`collect` with one Ray task per episode; a dead worker's episode is rerun under its id."""
    reasons: Counter[str] = Counter()
    count = {"done": 0, "steps": 0}
    retried: list[str] = []

    def on_result(i: int, res: tuple[int, str]) -> None:
        count["done"] += 1
        count["steps"] += res[0]
        reasons[res[1]] += 1
        if progress is not None:
            progress(
                Progress(count["done"], len(ids), "collect", {"steps": count["steps"], "ends": dict(reasons)})
            )

    def before_retry(i: int) -> None:
        retried.append(ids[i])
        remove_partials(ds, [ids[i]])

    tasks: list[tuple[Any, ...]] = [(config, j, ids[j], base_meta) for j in range(config.episodes)]
    run_ray(
        run_episode,
        tasks,
        address=config.address,
        num_cpus=config.workers,
        on_result=on_result,
        before_retry=before_retry,
    )
    return CollectSummary(config.out, ids, count["steps"], reasons, retried=retried)


class StopOnCtrlC:
    """Turns SIGINT into a flag that the collection loop checks between steps.

    A KeyboardInterrupt raised at an arbitrary point could land between creating a writer
    and recording it, or inside ``close()``; a flag stops the loop only where every writer
    is in a known state. A second Ctrl-C raises KeyboardInterrupt as usual. Outside the main
    thread (where signal handlers cannot be set) nothing changes.
    """

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def restore(self) -> None:
        """Put the previous SIGINT handler back."""
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
