"""Run controllers over an evaluation suite, every episode logged to MCAP as it happens.

Each case runs as one episode of :class:`~dlotk.sim.env.DLOShapeEnv` from the case's initial
state, for up to ``max_steps`` steps (250). It does not stop at the success threshold: Table I
reports the minimum error an episode reaches, so the controller keeps going; only a safety
failure (overstretch, a gripper out of its box) ends it early. Every command passes the
safety layer the rig's drivers apply (:func:`~dlotk.sim.safety.safe_increment`: a one-step
margin inside the workspace boxes, no further separation near the stretch limit) unless
``shield`` is off, which is the paper's protocol: the controllers' raw commands. Cases are spread over
``workers`` processes (one torch thread each), and each worker writes its episodes straight
into the evaluation's dataset (the dataset's lock makes that safe), so a crash keeps every
finished episode. Gradient MPC's cases run side by side instead (:func:`run_lockstep`): each
worker takes an equal share of the suite and decides for all of its running episodes in one
batched optimisation per step, which costs little more than one episode's.

Controllers are named by :class:`ControllerSpec` (a picklable recipe, built in each worker):

* ``two-stage``: the shipped (or given) policy of the suite's initial condition plus the servo;
* ``rl``: a policy alone (the shipped RL-only policy of the suite's initial condition, or ``--rl-policy``;
  ``datasets/README.md`` says which policy each is and why);
* ``servo``: the visual servo alone, probing for its Jacobian first;
* ``mpc``: gradient MPC through one member of the shipped (or given) ensemble.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dlotk.constants import CONTROLLERS, EPS_HANDOVER, EPS_SUCCESS
from dlotk.control.base import BatchController, Controller
from dlotk.errors import DlotkError
from dlotk.eval.metrics import CaseResult
from dlotk.eval.suites import EvalCase, EvalSuite
from dlotk.progress import Progress, ProgressFn
from dlotk.scale import remove_partials, run_ray
from dlotk.sim.bank import datasets_dir
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import DLOShapeEnv
from dlotk.sim.safety import safe_increment

if TYPE_CHECKING:
    from dlotk.logs.writer import EpisodeWriter
    from dlotk.viz.live import LiveEpisode, LiveView

BATCHED = ("mpc",)
"""Controllers whose cases run side by side in one process (one batched decision per step)."""
POLICIES_DIR = "policies"
DEFAULT_FILES = {
    ("two-stage", "straight"): "two_stage_straight.pt",
    ("two-stage", "diverse"): "two_stage_diverse.pt",
    ("rl", "straight"): "rl_only_straight.pt",
    ("rl", "diverse"): "rl_only_diverse.pt",
    ("mpc", "straight"): "mpc_model.pt",
    ("mpc", "diverse"): "mpc_model.pt",
}
"""Shipped files under ``datasets/policies/`` by (controller, initial condition)."""


def shipped_file(controller: str, init: str) -> Path:
    """The shipped policy (or model) a controller uses on suites of ``init`` (custom suites: straight's)."""
    key = (controller, init if init in ("straight", "diverse") else "straight")
    return datasets_dir() / POLICIES_DIR / DEFAULT_FILES[key]


@dataclass(frozen=True)
class ControllerSpec:
    """How to build one controller in a worker.

    Attributes:
        name: One of :data:`CONTROLLERS`.
        policy: Policy file (``two-stage``, ``rl``) or ensemble checkpoint (``mpc``).
        eps: Two-stage switching threshold (m).
        stall_steps: Two-stage stall handover after this many steps without progress (0: off,
            the paper's rule alone).
    """

    name: str
    policy: Path | None = None
    eps: float = EPS_HANDOVER
    stall_steps: int = 20

    def __post_init__(self) -> None:
        if self.name not in CONTROLLERS:
            raise ValueError(f"controller {self.name!r} is not one of {', '.join(CONTROLLERS)}")

    @property
    def batched(self) -> bool:
        """Whether this controller's cases run side by side with one batched decision per step."""
        return self.name in BATCHED

    def resolved(self, init: str) -> ControllerSpec:
        """This spec with the shipped file filled in where none was given."""
        if self.name == "servo" or self.policy is not None:
            return self
        return replace(self, policy=shipped_file(self.name, init))

    def check(self) -> None:
        """Fail early (before any episode runs) if the file is missing."""
        if self.policy is not None and not Path(self.policy).is_file():
            raise DlotkError(
                f"{self.name}: {self.policy} does not exist; pass --policy (or --rl-policy / --model) "
                "or restore datasets/policies/ (see datasets/README.md)"
            )

    def build(self, env_config: EnvConfig) -> Controller:
        """The controller (on the CPU)."""
        from dlotk.control import GradientMPC, TwoStage, TwoStageConfig, VisualServo
        from dlotk.rl.sac import SACPolicyController, load_policy

        if self.name == "servo":
            return VisualServo(env_config)
        assert self.policy is not None
        if self.name == "mpc":
            from dlotk.models import Ensemble

            return GradientMPC(Ensemble.load(self.policy, device="cpu"), env_config)
        agent, _ = load_policy(self.policy, device="cpu")
        rl = SACPolicyController(agent, deterministic=True)
        if self.name == "rl":
            return rl
        return TwoStage(rl, env_config, TwoStageConfig(eps=self.eps, stall_steps=self.stall_steps))


@dataclass(frozen=True)
class RunConfig:
    """What one worker needs: env, step limit, threshold, where to log.

    ``visuals`` also logs the Foxglove topics (cable, target, grippers), so that an episode
    file opened in rerun or Foxglove draws the scene; off (``--no-visuals``), the files hold
    only the training record and are about 2.3x smaller.
    """

    env: EnvConfig
    max_steps: int = 250
    threshold: float = EPS_SUCCESS
    dataset: Path | None = None
    seed: int = 0
    meta: dict[str, Any] = field(default_factory=dict)
    shield: bool = True
    visuals: bool = True


def run_case(
    controller: Controller,
    spec_name: str,
    case: EvalCase,
    cfg: RunConfig,
    env: DLOShapeEnv,
    writer: EpisodeWriter | None = None,
) -> CaseResult:
    """One episode of ``controller`` on ``case`` (logged through ``writer`` when given)."""
    (r,) = run_lockstep(controller, spec_name, [case], cfg, [env], [writer])
    return r


def run_lockstep(
    controller: Controller,
    spec_name: str,
    cases: list[EvalCase],
    cfg: RunConfig,
    envs: list[DLOShapeEnv],
    writers: list[EpisodeWriter | None],
    live: LiveView | None = None,
) -> list[CaseResult]:
    """Episodes of ``cases`` side by side, one env (and writer or ``None``) each.

    With ``live`` every episode is also streamed to that live view (:mod:`dlotk.viz.live`),
    under its writer's episode id (or ``controller-case`` without one).

    A controller with ``act_batch`` (gradient MPC) decides for every running episode in one
    call; any other acts on them one after another, which is the same as running them apart.
    An episode that ends (a safety failure) drops out; the rest go on. Each decision's time
    is the wall-clock of the call that made it, so a batched decision reports the whole
    batch's time.
    """
    n = len(cases)
    batched = isinstance(controller, BatchController)
    if isinstance(controller, BatchController):
        controller.reset_batch([c.goal for c in cases])
    executed = getattr(controller, "executed", None)
    if n > 1 and not batched and executed is not None:
        raise ValueError(f"{spec_name} keeps per-episode state; run its cases one at a time")
    obs: list[Any] = [None] * n
    errors: list[list[float]] = [[] for _ in range(n)]
    stages: list[list[str]] = [[] for _ in range(n)]
    decide: list[list[float]] = [[] for _ in range(n)]
    ends = ["time_limit"] * n
    shown: list[LiveEpisode | None] = [None] * n
    for i, (case, env, writer) in enumerate(zip(cases, envs, writers, strict=True)):
        obs[i], info = env.reset(
            seed=cfg.seed, options={"state": (case.init_X, case.init_r), "goal": case.goal}
        )
        errors[i].append(info["error"])
        if writer is not None:
            writer.reset(env.time, env.X, env.r, env.goal, info["error"])
        if live is not None:
            eid = writer.episode_id if writer is not None else f"{spec_name}-{case.case_id}"
            corners = [[(b.x[0], b.y[0]), (b.x[1], b.y[1])] for b in env.config.boxes]
            started = live.episode(eid, [env.goal, env.X, np.asarray(corners)])
            started.reset(env.time, env.X, env.r, env.goal, info["error"])
            shown[i] = started
    if not batched:
        controller.reset(cases[0].goal)
    running = list(range(n))
    for _ in range(cfg.max_steps):
        t0 = time.perf_counter()
        if isinstance(controller, BatchController):
            drs, ainfos = controller.act_batch([obs[i] for i in running], running)
        else:
            dr, ainfo = controller.act(obs[running[0]])
            drs, ainfos = [dr], [ainfo]
        elapsed = time.perf_counter() - t0
        still = []
        for i, dr, ainfo in zip(running, drs, ainfos, strict=True):
            env, writer = envs[i], writers[i]
            decide[i].append(elapsed)
            if cfg.shield:  # the rig's drivers apply the same layer (workspace boxes, stretch limit)
                dr = safe_increment(env.config, env.r, dr, env.X)
            obs[i], reward, term, trunc, info = env.step(np.asarray(dr, dtype=np.float64).reshape(-1))
            if executed is not None:
                executed(info["dr"])
            stage = str(ainfo.get("stage", spec_name))
            errors[i].append(info["error"])
            stages[i].append(stage)
            if writer is not None:
                writer.step(
                    env.time,
                    env.X,
                    env.r,
                    env.goal,
                    info["error"],
                    info["dr"],
                    reward,
                    info["reward_terms"],
                    term,
                    trunc,
                    stage,
                )
            if (view := shown[i]) is not None:
                view.step(env.time, env.X, env.r, info["error"], info["dr"], stage)
            if term or trunc:
                ends[i] = info["end_reason"] or "time_limit"
            else:
                still.append(i)
        running = still
        if not running:
            break
    out = []
    for i, case in enumerate(cases):
        w = writers[i]
        if w is not None:
            w.close(ends[i])
        if (ended := shown[i]) is not None:
            ended.end(ends[i], errors[i][-1])
        out.append(
            CaseResult(
                case.case_id,
                spec_name,
                np.asarray(errors[i]),
                stages[i],
                ends[i],
                cfg.env.control_period,
                cfg.threshold,
                case.tags,
                np.asarray(decide[i]),
                w.episode_id if w is not None else "",
            )
        )
    return out


_BUILT: dict[tuple[ControllerSpec, EnvConfig], tuple[list[Any], Any]] = {}
"""This process's envs and controller by (recipe, env), reused across cases."""


def _worker(
    spec: ControllerSpec,
    cases: list[tuple[EvalCase, str | None]],
    cfg: RunConfig,
    threads: int = 1,
    live: LiveView | None = None,
) -> list[CaseResult]:
    """Run ``cases`` (each with its episode id) in this process: side by side for a batched controller, else in order.

    ``live`` (only in the evaluation's own process) streams every episode to a live view.
    """
    import torch

    from dlotk.logs.dataset import Dataset  # pyarrow: only where episodes are logged

    torch.set_num_threads(threads)
    env_cfg = replace(cfg.env, max_steps=cfg.max_steps, terminate_on_success=False)
    # Built once per process and recipe, not once per case: every case resets them.
    key = (spec, env_cfg)
    if key not in _BUILT:
        _BUILT[key] = ([], spec.build(env_cfg))
    envs, controller = _BUILT[key]
    groups = [cases] if spec.batched else [[job] for job in cases]
    while len(envs) < max(len(g) for g in groups):
        envs.append(DLOShapeEnv(env_cfg))
    ds = Dataset.open(cfg.dataset) if cfg.dataset is not None else None
    out: list[CaseResult] = []
    for group in groups:
        writers = []
        for case, eid in group:
            writer = None
            if ds is not None and eid is not None:
                meta = {
                    **cfg.meta,
                    "controller": spec.name,
                    "policy": str(spec.policy) if spec.policy else None,
                    "case_id": case.case_id,
                    "tags": list(case.tags),
                    "env": env_cfg.to_dict(),
                }
                writer = ds.writer(eid, meta, visuals=cfg.visuals)
            writers.append(writer)
        try:
            out.extend(
                run_lockstep(
                    controller,
                    spec.name,
                    [c for c, _ in group],
                    replace(cfg, env=env_cfg),
                    envs[: len(group)],
                    writers,
                    live,
                )
            )
        except BaseException:
            for writer in writers:  # finished groups are already published; this one's are dropped whole
                if writer is not None:
                    writer.abort()
            raise
    return out


def _split(jobs: list[Any], parts: int) -> list[list[Any]]:
    """``jobs`` in ``parts`` contiguous chunks of nearly equal size."""
    k, extra = divmod(len(jobs), parts)
    out, at = [], 0
    for i in range(parts):
        n = k + (1 if i < extra else 0)
        out.append(jobs[at : at + n])
        at += n
    return [c for c in out if c]


def run_suite(
    spec: ControllerSpec,
    suite: EvalSuite,
    cfg: RunConfig,
    workers: int = 2,
    progress: ProgressFn | None = None,
    backend: str = "local",
    address: str | None = None,
    retried: list[str] | None = None,
    live: LiveView | None = None,
) -> list[CaseResult]:
    """Every case of ``suite`` with one controller, over ``workers`` processes; results in case order.

    With ``backend="ray"`` the same tasks run as Ray tasks (see :mod:`dlotk.scale`), at
    ``address`` or on a local cluster of ``workers`` CPUs; the case ids of tasks rerun after
    their worker died are appended to ``retried``. ``live`` streams every episode to a live
    view (:mod:`dlotk.viz.live`); it needs one local worker, which runs in this process.

    Raises:
        ValueError: ``live`` with more than one worker or another backend.
    """
    if live is not None and (workers != 1 or backend != "local"):
        raise ValueError(
            f"a live view needs workers=1 and backend=local, got workers={workers} backend={backend}"
        )
    from dlotk.logs.dataset import Dataset

    ids: list[str | None] = [None] * len(suite)
    if cfg.dataset is not None:
        ids = list(Dataset.open(cfg.dataset).allocate_ids(len(suite)))
    jobs = list(zip(suite.cases, ids, strict=True))
    workers = max(1, min(workers, len(jobs)))
    # A batched controller runs its share of the cases side by side: one task per worker.
    # Any other gets one task per case, so a free worker takes the next and slow cases do not queue.
    tasks = _split(jobs, workers) if spec.batched else [[job] for job in jobs]
    finished = [0]

    def report(r: CaseResult) -> None:
        finished[0] += 1
        if progress is not None:
            progress(Progress(finished[0], len(suite), spec.name, item=r))

    if backend == "ray":
        return _run_ray(spec, suite, cfg, tasks, workers, report, address, retried)
    if workers == 1:
        results = []
        for task in tasks:  # in this process, so the progress bar moves with every task
            for r in _worker(spec, task, cfg, threads=1, live=live):
                results.append(r)
                report(r)
        return results
    ctx = mp.get_context("spawn")  # fork after torch's threads start can deadlock
    by_case: dict[str, CaseResult] = {}
    with ctx.Pool(workers) as pool:
        pending = [pool.apply_async(_worker, (spec, task, cfg)) for task in tasks]
        for p in pending:
            for r in p.get():
                by_case[r.case_id] = r
                report(r)
    return [by_case[c.case_id] for c in suite.cases]


def _run_ray(
    spec: ControllerSpec,
    suite: EvalSuite,
    cfg: RunConfig,
    tasks: list[list[tuple[EvalCase, str | None]]],
    workers: int,
    report: Callable[[CaseResult], None],
    address: str | None,
    retried: list[str] | None,
) -> list[CaseResult]:
    """:func:`run_suite`'s tasks on Ray; a task whose worker died is rerun whole.

    The rerun logs the task's episodes that the dead worker had not published (under their
    ids, its ``.partial`` files removed first) and recomputes the published ones' results
    without logging them again (the same seeds give the same episodes).
    """
    from dlotk.logs.dataset import Dataset  # pyarrow: only where episodes are logged

    ds = Dataset.open(cfg.dataset) if cfg.dataset is not None else None
    ids = {c.case_id: eid for task in tasks for c, eid in task}
    args: list[tuple[Any, ...]] = [(spec, task, cfg) for task in tasks]

    def before_retry(i: int) -> None:
        task = args[i][1]
        if retried is not None:
            retried.extend(c.case_id for c, _ in task)
        if ds is None:
            return
        remove_partials(ds, [eid for _, eid in task])
        rerun = [(c, eid if eid is None or not ds.episode_path(eid).exists() else None) for c, eid in task]
        args[i] = (spec, rerun, cfg)

    def on_result(i: int, res: list[CaseResult]) -> None:
        for r in res:
            report(r)

    results, _ = run_ray(
        _worker, args, address=address, num_cpus=workers, on_result=on_result, before_retry=before_retry
    )
    by_case = {r.case_id: replace(r, episode_id=ids[r.case_id] or "") for res in results for r in res}
    return [by_case[c.case_id] for c in suite.cases]


def stiffer(env: EnvConfig, scale: float) -> EnvConfig:
    """``env`` with the bending stiffness multiplied by ``scale``."""
    if not (math.isfinite(scale) and 1e-3 <= scale <= 1e3):
        raise ValueError(f"stiffness scale {scale} is out of range [0.001, 1000]")
    return replace(env, material=replace(env.material, stiffness_scale=scale))
