"""``dlotk eval`` as a library call: controllers over suites, logged, tabulated, plotted, replayed.

Everything goes into one output folder:

* ``episodes/``: every episode (MCAP, one file each; a dataset ``dlotk replay`` and
  ``dlotk dataset`` read), with the controller, the case and its tags in each file's config;
* ``results.md`` / ``results.csv``: the comparison table (Table I's columns, one row per
  controller, suite and stiffness), ``results.jsonl``: one line per episode;
* ``curves/<suite>/<case>.png``: each case's error against time for every controller (Fig. 7);
* ``replay.rrd``: the rerun recording of all episodes;
* ``eval.json``: the configuration and provenance.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dlotk.constants import EPS_SUCCESS
from dlotk.errors import DlotkError
from dlotk.eval.episode_settings import (
    eps_setting,
    live_any_host_setting,
    live_setting,
    live_url_setting,
    max_steps_setting,
    plots_setting,
    replay_setting,
    stall_steps_setting,
    workers_setting,
)
from dlotk.eval.metrics import CaseResult
from dlotk.eval.report import plot_case, table_rows, write_tables
from dlotk.eval.runner import CONTROLLERS, ControllerSpec, RunConfig, run_suite, stiffer
from dlotk.eval.suites import EvalSuite, resolve_suite
from dlotk.logs import SKIP_BAD_HELP, VISUALS_HELP
from dlotk.outputs import claim_folder
from dlotk.progress import Progress, ProgressFn
from dlotk.provenance import provenance
from dlotk.scale import BACKENDS, check_backend, ray_session, require_ray
from dlotk.settings import check_settings, setting
from dlotk.sim.config import EnvConfig

if TYPE_CHECKING:
    from dlotk.viz.live import LiveView

PROTOCOLS = {"toolkit": (True, 20), "paper": (False, 0)}
"""Named protocols, ``--protocol NAME``: (safety layer on every command, two-stage stall
handover steps). ``toolkit``: dlotk's defaults; ``paper``: the paper's raw commands and its
switching rule alone."""


def protocol_label(shield: bool, stall_steps: int) -> str:
    """The protocol's name in :data:`PROTOCOLS`, or its two settings spelled out."""
    for name, settings in PROTOCOLS.items():
        if settings == (shield, stall_steps):
            return name
    return f"{'shield' if shield else 'raw commands'}, stall {stall_steps}"


@dataclass(frozen=True)
class EvalConfig:
    """Configuration of ``dlotk eval``; validated on creation.

    Attributes:
        out: Output folder (created; must be new or empty, or hold an earlier demo for ``dlotk demo``).
        controllers: Controllers to compare (see :data:`~dlotk.eval.runner.CONTROLLERS`).
        suites: ``"straight"``, ``"diverse"``, a suite folder or a target file, one or more.
        stiffness_scales: Bending-stiffness multipliers to run each suite at.
        policy: Policy of ``two-stage`` (and of ``rl`` unless ``rl_policy``); default: shipped.
        rl_policy: Policy of ``rl``; default: ``policy``, else the shipped RL-only policy.
        model: Ensemble for ``mpc``; default: the shipped one.
        workers: Processes the cases are spread over.
        cases: Run only the first this many cases of each suite (``None``: all).
        max_steps: Step limit per episode.
        threshold: Success threshold (m).
        eps: Two-stage switching threshold (m).
        stall_steps: Two-stage stall handover (0: off, the paper's rule alone).
        shield: Pass every command through the rig's safety layer (``False``: raw commands,
            the paper's protocol).
        protocols: Named protocols (:data:`PROTOCOLS`) to run every controller, suite and
            stiffness under, each a condition of its own in one table; empty: the one
            protocol ``shield`` and ``stall_steps`` give.
        plots: Write the per-case error-curve PNGs.
        replay: Write the rerun recording.
        seed: Seed of the env resets (the settling of the initial state).
        backend: ``"local"`` (processes on this machine) or ``"ray"`` (Ray tasks, see
            :mod:`dlotk.scale`); the results are the same.
        address: The Ray cluster's address (``None``: a local cluster of ``workers`` CPUs).
        command: The command recorded in ``eval.json`` and in every episode.
        visuals: Also log the Foxglove topics, so that an episode file draws in rerun/Foxglove.
        skip_bad: A dataset given as ``--suite``: leave its unreadable episode files out.
        strict: A target file given as ``--suite``: refuse it if any target cannot be held
            (otherwise those are skipped, with a warning each).
        live: Stream every episode to a rerun viewer as it runs (:mod:`dlotk.viz.live`);
            needs ``workers=1`` and the local backend. Set by ``live_url`` too.
        live_url: The viewer to stream to (``rerun+http://HOST:PORT/proxy``); ``None``: spawn one.
        live_any_host: Take a ``live_url`` whose host is not loopback.
    """

    out: Path
    controllers: tuple[str, ...] = setting(
        ("two-stage",),
        "--controller",
        "two-stage | mpc | servo | rl; repeat to compare.",
        short="-c",
        choices=CONTROLLERS,
    )
    suites: tuple[str, ...] = setting(
        ("straight",),
        "--suite",
        "straight | diverse | straight-large | straight-curled | straight-s-shape | diverse-opposite | a suite "
        "folder | a target file; repeatable.",
        short="-s",
    )
    stiffness_scales: tuple[float, ...] = setting(
        (1.0,),
        "--stiffness-scale",
        "Bending-stiffness multiplier; repeat for several (e.g. 1 and 10).",
        lo=1e-3,
        hi=1e3,
    )
    policy: Path | None = setting(None, "--policy", "Policy of two-stage (and rl); default: shipped.")
    rl_policy: Path | None = setting(None, "--rl-policy", "Policy of rl; default: the shipped RL-only one.")
    model: Path | None = setting(None, "--model", "Ensemble of mpc; default: the shipped one.")
    workers: int = workers_setting()
    cases: int | None = setting(None, "--cases", "Only the first N cases of each suite.", lo=1, hi=10**9)
    max_steps: int = max_steps_setting()
    threshold: float = EPS_SUCCESS
    eps: float = eps_setting()
    stall_steps: int = stall_steps_setting()
    shield: bool = setting(
        True,
        "--shield",
        "The rig's safety layer on every command (--no-shield: the paper's raw commands).",
        off="--no-shield",
    )
    protocols: tuple[str, ...] = setting(
        (),
        "--protocol",
        "toolkit (safety layer, stall handover) | paper (raw commands, the paper's rule alone); "
        "repeat to run both in one table (instead of --shield/--stall-steps).",
        choices=tuple(PROTOCOLS),
    )
    plots: bool = plots_setting()
    replay: bool = replay_setting()
    seed: int = 0
    backend: str = setting(
        "local",
        "--backend",
        "local (processes here) | ray (Ray tasks; pip install 'dlotk\\[ray]').",
        choices=BACKENDS,
    )
    address: str | None = setting(
        None, "--address", "Ray cluster address (default: a local cluster of --workers CPUs)."
    )
    command: str = "dlotk eval"
    visuals: bool = setting(True, "--visuals", VISUALS_HELP, off="--no-visuals")
    skip_bad: bool = setting(False, "--skip-bad", SKIP_BAD_HELP)
    strict: bool = setting(
        False,
        "--strict",
        "A target file as --suite: refuse it if any target cannot be held (default: skip those, with a warning each).",
        commands=("eval",),
    )
    live: bool = live_setting()
    live_url: str | None = live_url_setting()
    live_any_host: bool = live_any_host_setting()

    def __post_init__(self) -> None:
        from dlotk.viz.live import check_live_settings  # no rerun import: only the URL is parsed

        if not self.controllers:
            raise ValueError("no controllers given; give at least one")
        if not self.suites:
            raise ValueError("no suites given; give at least one")
        check_backend(self.backend, self.address)
        check_settings(self)  # ranges, and the controllers' and protocols' names
        if len(set(self.controllers)) != len(self.controllers):
            raise ValueError(f"controllers= lists a controller twice: {', '.join(self.controllers)}")
        if not (math.isfinite(self.threshold) and 0 < self.threshold < 1):
            raise ValueError(f"threshold={self.threshold} is out of range (0, 1) m")
        if len(set(self.protocols)) != len(self.protocols):
            raise ValueError(f"protocols= lists a protocol twice: {', '.join(self.protocols)}")
        if self.protocols and (not self.shield or self.stall_steps != PROTOCOLS["toolkit"][1]):
            raise ValueError(
                "--protocol sets the safety layer and the stall handover itself; leave out --no-shield and --stall-steps"
            )
        object.__setattr__(self, "live", check_live_settings(self.live, self.live_url, self.live_any_host))
        if self.live and (self.workers != 1 or self.backend != "local"):
            # Episodes in other processes (or Ray tasks) cannot stream to this process's viewer.
            raise ValueError(
                f"live=True shows the episodes of one local process; give workers=1 (not {self.workers})"
                + (f" and backend=local (not {self.backend})" if self.backend != "local" else "")
            )

    def conditions(self) -> list[tuple[str, bool, int]]:
        """Each protocol to run, as ``(name, shield, stall_steps)``."""
        if self.protocols:
            return [(p, *PROTOCOLS[p]) for p in self.protocols]
        return [(protocol_label(self.shield, self.stall_steps), self.shield, self.stall_steps)]

    def spec(self, controller: str, init: str, stall_steps: int | None = None) -> ControllerSpec:
        """The controller's recipe for a suite of initial condition ``init``.

        Args:
            controller: One of :data:`~dlotk.eval.runner.CONTROLLERS`.
            init: The suite's initial condition.
            stall_steps: The protocol's stall handover (default: ``self.stall_steps``).
        """
        policy = {"two-stage": self.policy, "rl": self.rl_policy or self.policy, "mpc": self.model}.get(
            controller
        )
        stall = self.stall_steps if stall_steps is None else stall_steps
        return ControllerSpec(controller, policy, self.eps, stall).resolved(init)


@dataclass(frozen=True)
class DemoConfig:
    """Configuration of ``dlotk demo``; validated on creation.

    The demo is an evaluation of the two-stage controller against the servo alone on the
    first ``cases`` straight-start cases and the first ``cases`` opposite-curvature cases of
    the shipped suites, with the shipped policies and the toolkit's defaults.

    Attributes:
        out: Output folder (created; replaced if it holds an earlier demo).
        cases: Cases of each kind.
        workers: Processes the cases run in.
    """

    out: Path = Path("runs/demo")
    cases: int = setting(3, "--cases", "Cases of each kind (straight, opposite-curvature).", lo=1, hi=50)
    workers: int = workers_setting()

    def __post_init__(self) -> None:
        check_settings(self)

    def eval_config(self) -> EvalConfig:
        """The evaluation the demo runs."""
        return EvalConfig(
            out=self.out,
            controllers=("two-stage", "servo"),
            suites=("straight", "diverse"),
            workers=self.workers,
            command="dlotk demo",
        )

    def suites(self) -> list[EvalSuite]:
        """Its cases: straight-start targets, then opposite-curvature cases of the diverse suite."""
        straight = resolve_suite("straight").subset(self.cases)
        diverse = resolve_suite("diverse")
        opposite = [c for c in diverse.cases if "opposite_curvature" in c.tags][: self.cases]
        return [straight, EvalSuite("diverse-opposite", "diverse", opposite, diverse.meta, diverse.source)]


@dataclass
class EvalReport:
    """What an evaluation produced.

    Attributes:
        out: The output folder.
        rows: The comparison table's rows.
        results: Per (suite, controller, stiffness, protocol), the case results.
        markdown: The table as Markdown.
        files: The files written, by kind.
        retried: Case ids rerun because their Ray worker died (``"suite/controller/case"``).
    """

    out: Path
    rows: list[list[str]]
    results: dict[tuple[str, str, float, str], list[CaseResult]]
    markdown: str
    files: dict[str, Any] = field(default_factory=dict)
    retried: list[str] = field(default_factory=list)


@dataclass
class EvalPlan:
    """An evaluation checked and ready to run: its suites and controller recipes.

    Attributes:
        config: The configuration.
        suites: The suites, already loaded (and cut to ``config.cases``).
        specs: The recipe of each (controller, suite name, protocol name).
        replaces: The output folder holds an earlier demo, to be replaced (only the demo's is).
    """

    config: EvalConfig
    suites: list[EvalSuite]
    specs: dict[tuple[str, str, str], ControllerSpec]
    replaces: bool = False

    @property
    def n_episodes(self) -> int:
        """Episodes the evaluation will run."""
        return (
            sum(len(s) for s in self.suites)
            * len(self.config.controllers)
            * len(self.config.stiffness_scales)
            * len(self.config.conditions())
        )


def prepare(config: EvalConfig, suites: list[EvalSuite] | None = None) -> EvalPlan:
    """Load the suites and check every input, before anything is written or simulated.

    Raises:
        DlotkError: A missing suite, a policy or model file that is missing or not one, an
            unreachable target, an output folder that is a file, holds an evaluation already or
            anything else (see :func:`dlotk.outputs.claim_folder`).
    """
    if config.backend == "ray":
        require_ray()
    if suites is None:
        suites = [
            resolve_suite(s, EnvConfig(), config.skip_bad, config.strict).subset(config.cases)
            for s in config.suites
        ]
    specs = {
        (c, s.name, name): config.spec(c, s.init, stall)
        for s in suites
        for c in config.controllers
        for name, _, stall in config.conditions()
    }
    for spec in dict.fromkeys(specs.values()):
        check_controller_file(spec, "--rl-policy" if spec.name == "rl" and config.rl_policy else None)
    # Only the demo replaces its own earlier output; an evaluation is never written over.
    replaces = claim_folder(
        config.out, config.command, own="reuse" if config.command == "dlotk demo" else "refuse"
    )
    return EvalPlan(config, suites, specs, replaces)


def check_controller_file(spec: ControllerSpec, flag: str | None = None) -> None:
    """Load ``spec``'s policy or model once, so that a file that is not one fails now, in one line.

    Args:
        spec: A resolved controller recipe.
        flag: The option that named the file (default ``--model`` for mpc, else ``--policy``).

    Raises:
        DlotkError: The file is missing, or is not a dlotk policy (dynamics model for mpc).
    """
    if spec.policy is None:
        return
    spec.check()
    flag = flag or ("--model" if spec.name == "mpc" else "--policy")
    # torch: loaded only when a controller file is checked.
    if spec.name != "mpc":
        from dlotk.rl.sac import load_policy

        try:
            load_policy(spec.policy, device="cpu")
        except DlotkError as exc:
            raise DlotkError(f"{flag}: {exc}") from None
        return
    from dlotk.models import Ensemble

    try:
        Ensemble.load(spec.policy, device="cpu")
    except DlotkError:
        # Ensemble.load quotes torch's reason, a paragraph about weights_only.
        raise DlotkError(
            f"{flag} {spec.policy} is not a dlotk dynamics model; pass model.pt from `dlotk train model` "
            "or a file of `dlotk train export --model`"
        ) from None


def evaluate(
    config: EvalConfig | EvalPlan, progress: ProgressFn | None = None, suites: list[EvalSuite] | None = None
) -> EvalReport:
    """Run every controller on every suite (and stiffness) of ``config``; write the outputs.

    Args:
        config: What to run and where to write, or a :func:`prepare`'d plan.
        progress: Called after every episode: the episodes done of all, the group's label as
            the phase and the episode's :class:`~dlotk.eval.metrics.CaseResult` as the item.
        suites: Suites already built (e.g. the demo's selection), instead of ``config.suites``.

    With ``backend="ray"`` the cluster is joined (or a local one started) after the inputs
    are checked and before anything is written.

    With ``live`` set, the live view opens (a viewer spawned or connected to) after the inputs
    are checked and before anything is written, and is closed at the end; the viewer stays.

    Raises:
        DlotkError: Bad input (see :func:`prepare`), or a live view that cannot open.
    """
    plan = config if isinstance(config, EvalPlan) else prepare(config, suites)
    cfg = plan.config
    from dlotk.viz.live import open_live

    live = open_live(
        cfg.live, cfg.live_url, cfg.live_any_host, camera=False, recording_name=cfg.command, echo=_echo
    )
    try:
        with ray_session(cfg.backend, cfg.address, cfg.workers):
            return _evaluate(plan, progress, live)
    finally:
        if live is not None:
            live.close()


def _echo(message: str) -> None:
    import sys

    print(message, file=sys.stderr)


def _evaluate(plan: EvalPlan, progress: ProgressFn | None, live: LiveView | None = None) -> EvalReport:
    config, suites, specs = plan.config, plan.suites, plan.specs
    from dlotk.logs.dataset import Dataset  # pyarrow (and rerun below): loaded only when an evaluation runs

    base_env = EnvConfig()
    if plan.replaces:
        import shutil

        shutil.rmtree(config.out)  # an earlier demo's folder, checked by prepare()
    config.out.mkdir(parents=True, exist_ok=True)
    ds = Dataset.create(config.out / "episodes", meta={"created_by": "dlotk eval"}, exist_ok=True)
    meta = {"command": config.command, **provenance()}
    finished = [0]  # episodes of the whole evaluation, for one progress count over every group
    record = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in config.__dict__.items()},
        "suites": [
            {"name": s.name, "init": s.init, "cases": len(s), "source": s.source, "meta": s.meta}
            for s in suites
        ],
        "controllers": {
            f"{c}@{s}": str(spec.policy) if spec.policy else None for (c, s, _), spec in specs.items()
        },
        "protocols": {
            name: {"shield": shield, "stall_steps": stall} for name, shield, stall in config.conditions()
        },
        **meta,
    }
    (config.out / "eval.json").write_text(json.dumps(record, indent=1, default=str) + "\n")
    retried: list[str] = []
    groups: list[tuple[str, str, float, str, list[CaseResult], float]] = []
    results: dict[tuple[str, str, float, str], list[CaseResult]] = {}
    conditions = config.conditions()
    # One protocol needs no name in labels and folders (as before protocols were named).
    named = {name: f", {name}" if len(conditions) > 1 else "" for name, _, _ in conditions}
    with (config.out / "results.jsonl").open("a") as jl:
        for suite in suites:
            for scale in config.stiffness_scales:
                env = stiffer(base_env, scale)
                for name, shield, _ in conditions:
                    for c in config.controllers:
                        label = f"{c} on {suite.name} at {scale:g}x{named[name]}"
                        where = {"suite": suite.name, "stiffness_scale": scale, "protocol": name}
                        run_cfg = RunConfig(
                            env,
                            config.max_steps,
                            config.threshold,
                            ds.root,
                            config.seed,
                            {**meta, **where},
                            shield,
                            config.visuals,
                        )

                        def report(event: Progress, label: str = label) -> None:
                            finished[0] += 1
                            if progress is not None:
                                progress(Progress(finished[0], plan.n_episodes, label, item=event.item))

                        t0 = time.perf_counter()
                        again: list[str] = []
                        res = run_suite(
                            specs[(c, suite.name, name)],
                            suite,
                            run_cfg,
                            config.workers,
                            report,
                            config.backend,
                            config.address,
                            again,
                            live,
                        )
                        retried.extend(f"{suite.name}/{c}/{name}/{case}" for case in again)
                        wall = time.perf_counter() - t0
                        for r in res:
                            jl.write(json.dumps({**where, **r.to_json()}) + "\n")
                        jl.flush()
                        results[(suite.name, c, scale, name)] = res
                        groups.append((suite.name, c, scale, name, res, wall))
    ds.write_card(quiet=True)  # the workers' own card updates are rate limited
    rows = table_rows(groups)
    md, csv_path = write_tables(rows, config.out)
    files: dict[str, Any] = {"table_md": md, "table_csv": csv_path, "episodes": ds.root, "plots": []}
    if config.plots:
        for suite in suites:
            for scale in config.stiffness_scales:
                for name, _, _ in conditions:
                    tag = ("" if scale == 1.0 else f"-stiff{scale:g}x") + named[name].replace(", ", "-")
                    for k, case in enumerate(suite.cases):
                        per = [results[(suite.name, c, scale, name)][k] for c in config.controllers]
                        files["plots"].append(
                            plot_case(
                                case.case_id,
                                per,
                                config.out / "curves" / f"{suite.name}{tag}" / f"{case.case_id}.png",
                                config.eps,
                            )
                        )
    if config.replay:
        from dlotk.viz.replay import episodes_to_recording

        logged = Dataset.open(ds.root)  # reopened once: the workers appended to its index
        episodes = [logged.read(e) for e in logged.episode_ids()]
        files["replay"] = episodes_to_recording(
            episodes, out=config.out / "replay.rrd", recording_name=config.command
        )
    return EvalReport(config.out, rows, results, md.read_text(), files, retried)
