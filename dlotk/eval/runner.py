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
finished episode.

Controllers are named by :class:`ControllerSpec` (a picklable recipe, built in each worker):

* ``two-stage``: the shipped (or given) policy of the suite's initial condition plus the servo;
* ``rl``: a policy alone (the shipped RL-only policy trained at eps_RL = 3 mm, or ``--rl-policy``);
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
from typing import Any

import numpy as np

from dlotk.errors import DlotkError
from dlotk.eval.metrics import CaseResult
from dlotk.eval.suites import EvalCase, EvalSuite
from dlotk.sim.config import EnvConfig
from dlotk.sim.safety import safe_increment

CONTROLLERS = ("two-stage", "rl", "servo", "mpc")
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
    from dlotk.sim.bank import datasets_dir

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
    eps: float = 0.03
    stall_steps: int = 20

    def __post_init__(self) -> None:
        if self.name not in CONTROLLERS:
            raise ValueError(f"--controller {self.name!r} is not one of {', '.join(CONTROLLERS)}")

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

    def build(self, env_config: EnvConfig) -> Any:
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
    """What one worker needs: env, step limit, threshold, where to log."""

    env: EnvConfig
    max_steps: int = 250
    threshold: float = 0.01
    dataset: Path | None = None
    seed: int = 0
    meta: dict[str, Any] = field(default_factory=dict)
    shield: bool = True


def run_case(
    controller: Any, spec_name: str, case: EvalCase, cfg: RunConfig, env: Any, writer: Any = None
) -> CaseResult:
    """One episode of ``controller`` on ``case`` (logged through ``writer`` when given)."""
    obs, info = env.reset(seed=cfg.seed, options={"state": (case.init_X, case.init_r), "goal": case.goal})
    controller.reset(case.goal)
    errors, stages, decide = [info["error"]], [], []
    if writer is not None:
        writer.reset(env.time, env.X, env.r, env.goal, info["error"])
    end = "time_limit"
    executed = getattr(controller, "executed", None)
    for _ in range(cfg.max_steps):
        t0 = time.perf_counter()
        dr, ainfo = controller.act(obs)
        decide.append(time.perf_counter() - t0)
        if cfg.shield:  # the rig's drivers apply the same layer (workspace boxes, stretch limit)
            dr = safe_increment(env.config, env.r, dr, env.X)
        obs, reward, term, trunc, info = env.step(np.asarray(dr, dtype=np.float64).reshape(-1))
        if executed is not None:
            executed(info["dr"])
        stage = str(ainfo.get("stage", spec_name))
        errors.append(info["error"])
        stages.append(stage)
        if writer is not None:
            writer.step(env.time, env.X, env.r, env.goal, info["error"], info["dr"], reward,
                        info["reward_terms"], term, trunc, stage)  # fmt: skip
        if term or trunc:
            end = info["end_reason"] or "time_limit"
            break
    if writer is not None:
        writer.close(end)
    return CaseResult(
        case.case_id, spec_name, np.asarray(errors), stages, end, cfg.env.control_period, cfg.threshold,
        case.tags, np.asarray(decide), writer.episode_id if writer is not None else "",
    )  # fmt: skip


_BUILT: dict[tuple[ControllerSpec, EnvConfig], tuple[Any, Any]] = {}
"""This process's envs and controllers by (recipe, env), reused across cases."""


def _worker(
    spec: ControllerSpec, cases: list[tuple[EvalCase, str | None]], cfg: RunConfig, threads: int = 1
) -> list[CaseResult]:
    """Run ``cases`` (each with its episode id) in this process, in order."""
    import torch

    from dlotk.logs.dataset import Dataset
    from dlotk.sim.env import DLOShapeEnv

    torch.set_num_threads(threads)
    env_cfg = replace(cfg.env, max_steps=cfg.max_steps, terminate_on_success=False)
    # Built once per process and recipe, not once per case: every case resets both.
    key = (spec, env_cfg)
    if key not in _BUILT:
        _BUILT[key] = (DLOShapeEnv(env_cfg), spec.build(env_cfg))
    env, controller = _BUILT[key]
    ds = Dataset.open(cfg.dataset) if cfg.dataset is not None else None
    out = []
    for case, eid in cases:
        writer = None
        if ds is not None and eid is not None:
            meta = {**cfg.meta, "controller": spec.name, "policy": str(spec.policy) if spec.policy else None,
                    "case_id": case.case_id, "tags": list(case.tags), "env": env_cfg.to_dict()}  # fmt: skip
            writer = ds.writer(eid, meta, visuals=False)
        try:
            out.append(run_case(controller, spec.name, case, replace(cfg, env=env_cfg), env, writer))
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
    return out


ProgressFn = Callable[[CaseResult], None]


def run_suite(
    spec: ControllerSpec,
    suite: EvalSuite,
    cfg: RunConfig,
    workers: int = 2,
    progress: ProgressFn | None = None,
) -> list[CaseResult]:
    """Every case of ``suite`` with one controller, over ``workers`` processes; results in case order."""
    from dlotk.logs.dataset import Dataset

    ids: list[str | None] = [None] * len(suite)
    if cfg.dataset is not None:
        ids = list(Dataset.open(cfg.dataset).allocate_ids(len(suite)))
    jobs = list(zip(suite.cases, ids, strict=True))
    workers = max(1, min(workers, len(jobs)))
    if workers == 1:
        results = []
        for job in jobs:  # one at a time, so the progress bar moves with every case
            (r,) = _worker(spec, [job], cfg, threads=1)
            results.append(r)
            if progress is not None:
                progress(r)
        return results
    # One task per case: a free worker takes the next case, so slow cases do not queue behind each other.
    ctx = mp.get_context("spawn")  # fork after torch's threads start can deadlock
    by_case: dict[str, CaseResult] = {}
    with ctx.Pool(workers) as pool:
        pending = [pool.apply_async(_worker, (spec, [job], cfg)) for job in jobs]
        for p in pending:
            (r,) = p.get()
            by_case[r.case_id] = r
            if progress is not None:
                progress(r)
    return [by_case[c.case_id] for c in suite.cases]


def stiffer(env: EnvConfig, scale: float) -> EnvConfig:
    """``env`` with the bending stiffness multiplied by ``scale``."""
    if not (math.isfinite(scale) and 1e-3 <= scale <= 1e3):
        raise ValueError(f"--stiffness-scale {scale} is out of range [0.001, 1000]")
    return replace(env, material=replace(env.material, stiffness_scale=scale))
