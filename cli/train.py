"""``dlotk train``: the dynamics ensemble, MBPO and model-free SAC, and their learning curves."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from dlotk.cli.common import address_option, backend_option, one_line_errors, reflow, visuals_option
from dlotk.constants import EPS_HANDOVER, EPS_RL
from dlotk.errors import DlotkError
from dlotk.logs import SKIP_BAD_HELP

app = typer.Typer(
    help="Train the dynamics ensemble (model), MBPO policies (mbpo), model-free SAC (sac); plot curves (plot).",
    no_args_is_help=True,
)

MODEL_HELP = """Fit the probabilistic Bi-LSTM ensemble on one or more datasets and report each member.

Prints holdout NLL and MSE per member and which are the elites; writes OUT/model.pt
(Ensemble.load), OUT/report.json and OUT/members.md/.csv.

Examples:

  dlotk train model datasets/diverse_shapes --out runs/model

  dlotk train model runs/explore runs/diverse --members 7 --elites 5 --time-limit 120 --out runs/model
"""

RUN_HELP = """Train a goal-conditioned SAC policy {how}.

Every environment episode is logged to RUN/episodes (MCAP), periodic evaluations on a fixed set
of 50 targets per initial condition to RUN/eval, learning curves to RUN/curves.csv/.md/.png,
checkpoints to RUN/checkpoints. Running the same command again resumes the run (after Ctrl-C or
a kill, losing at most the episode in flight); --epochs may be raised to train on; a finished run
says so and trains nothing. RUN must be new, empty or this kind of run: a folder holding anything
else (an evaluation, a dataset, another algorithm's run) is refused.

Profiles: --profile cpu (default; sized for two CPU cores) or --profile paper (the paper's and
MBPO's settings). Options given explicitly override the profile.

Examples:

  dlotk train {algo} --run-dir runs/{algo}-s0

  dlotk train {algo} --profile paper --init diverse --seed 1 --device cuda --run-dir runs/{algo}-paper

  dlotk train {algo} --epochs 2 --epoch-steps 200 --random-steps 200 --run-dir runs/tiny
"""

PLOT_HELP = """Compare runs at one step budget (Fig. 5): PNG, Markdown and CSV.

Runs are grouped by initial condition and method (model-free SAC, or MBPO with its
--curriculum); seeds of a group are averaged, their range shaded. Every curve is read at one
environment-step budget (--budget; default, the most every run has reached). The table gives
each group's success rate (eps_RL = 20 mm), best success, mean minimum error and training
wall-clock at the budget, and the steps it needs to reach the success of the first run's
method (the baseline) under the same initial condition. Also writes OUT-runs.csv (per run) and
OUT-curves.csv (each group's mean curve).

Examples:

  dlotk train plot runs/sac-s0 runs/mbpo-s0 --out runs/compare

  dlotk train plot runs/sac-s* runs/mbpo-s* runs/mbpo-full-s* --budget 20000 --out runs/fig5
"""


@one_line_errors
def model(
    datasets: list[Path] = typer.Argument(..., help="Dataset folders (their transitions are pooled)."),
    out: Path = typer.Option(
        ...,
        "--out",
        "-o",
        help="Output folder for model.pt and the report (new, empty or an earlier model's).",
    ),
    members: int = typer.Option(7, "--members", help="Ensemble size B."),
    elites: int = typer.Option(5, "--elites", help="Elites B' (best holdout NLL)."),
    hidden: int = typer.Option(256, "--hidden", help="LSTM hidden units per direction."),
    max_epochs: int = typer.Option(200, "--max-epochs", help="Cap on passes over the data."),
    patience: int = typer.Option(
        5, "--patience", help="Epochs without holdout improvement before a member stops."
    ),
    time_limit: float | None = typer.Option(
        None, "--time-limit", help="Cap on training time (s), after the first batch (kernel compilation)."
    ),
    holdout: float = typer.Option(0.2, "--holdout", help="Holdout fraction."),
    seed: int = typer.Option(0, "--seed", help="Seed of weights, split and bootstraps."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda."),
    precision: str = typer.Option("auto", "--precision", help="auto (bf16 on AMX/CUDA) | fp32 | bf16."),
    skip_bad: bool = typer.Option(False, "--skip-bad", help=SKIP_BAD_HELP),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Fit the dynamics ensemble (see MODEL_HELP)."""
    from dlotk.models.ensemble import EnsembleConfig
    from dlotk.models.fit_dataset import FitDatasetConfig, fit_dataset, load_fit_data, member_rows
    from dlotk.models.train import TrainConfig

    cfg = FitDatasetConfig(
        datasets=tuple(datasets),
        out=out,
        ensemble=EnsembleConfig(
            n_members=members, n_elites=elites, hidden=hidden, device=device, seed=seed,
            precision=precision,  # type: ignore[arg-type]  # validated by EnsembleConfig
        ),
        train=TrainConfig(
            max_epochs=max_epochs, patience=patience, time_limit_s=time_limit, holdout_fraction=holdout, seed=seed
        ),
        skip_bad=skip_bad,
    )  # fmt: skip
    data = load_fit_data(cfg)  # datasets and output folder checked before the bar opens
    console = Console(stderr=True)
    with Progress(
        TextColumn("[bold]model"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[live]}"),
        TimeElapsedColumn(), console=console, disable=quiet,
    ) as bar:  # fmt: skip
        task = bar.add_task("fit", total=max_epochs, live="")

        def on_epoch(epoch: int, _model: Any) -> None:
            bar.update(task, completed=epoch, live=f"epoch {epoch}")

        _, report = fit_dataset(cfg, on_epoch, data)
    typer.echo(
        f"trained {members} members on {report.n_train} transitions ({report.n_holdout} held out): "
        f"{report.epochs} epochs, stopped by {report.stopped_by}, {report.wall_time_s:.1f} s "
        f"({report.setup_time_s:.1f} s of it setup and kernel compilation, outside --time-limit)"
    )
    typer.echo("| member | holdout NLL | holdout MSE | best epoch | elite |")
    typer.echo("| --- | --- | --- | --- | --- |")
    for r in member_rows(report):
        elite = f"yes (#{r['elite_rank'] + 1})" if r["elite"] else "no"
        typer.echo(
            f"| {r['member']} | {r['holdout_nll']:.4f} | {r['holdout_mse']:.4f} | {r['best_epoch']} | {elite} |"
        )
    typer.echo(f"elites {report.elites}; wrote {out / 'model.pt'}, report.json, members.md/.csv")


def _candidates(value: str | None) -> int | str | None:
    """``--curriculum-candidates``: a count, or ``auto``."""
    if value is None or value == "auto":
        return value
    try:
        return int(value)
    except ValueError:
        raise DlotkError(f"--curriculum-candidates {value!r} is not a number or 'auto'") from None


def _run(algo: str, run_dir: Path, quiet: bool, **options: Any) -> None:
    from dlotk.rl.trainer import RunState, Trainer, TrainRunConfig

    profile = options.pop("profile")
    cfg = TrainRunConfig.from_profile(algo, profile, run_dir, **options)  # type: ignore[arg-type]
    trainer = Trainer(cfg)
    trainer.check()  # run directory and initial dataset, before the bar opens
    if trainer.complete:
        st = trainer.state
        typer.echo(
            f"{algo} run {run_dir} is already complete ({st.epoch}/{cfg.epochs} epochs, {st.env_steps} env steps); "
            "nothing to do (pass a larger --epochs to train on)"
        )
        return
    console = Console(stderr=True)
    total = (
        cfg.random_steps + cfg.epochs * cfg.epoch_steps
        if cfg.init_dataset is None
        else cfg.epochs * cfg.epoch_steps
    )
    t0 = time.perf_counter()
    with Progress(
        TextColumn("[bold]{task.fields[phase]}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[live]}"), TimeElapsedColumn(), TimeRemainingColumn(),
        console=console, disable=quiet,
    ) as bar:  # fmt: skip
        task = bar.add_task("train", total=total, phase=f"{algo} starting", live="")

        def progress(phase: str, st: RunState, live: dict[str, float]) -> None:
            shown = [f"epoch {min(st.epoch + 1, cfg.epochs)}/{cfg.epochs}"]
            for key, fmt in (
                ("eval_success", "eval {:.0%}"),
                ("eval_min_err_mm", "min err {:.0f} mm"),
                ("train_success", "train succ {:.0%}"),
                ("train_unsafe", "unsafe ends {:.0%}"),
                ("return", "ret {:.1f}"),
                ("q_loss", "q {:.3g}"),
                ("alpha", "alpha {:.3g}"),
                ("model_nll", "model nll {:.3f}"),
                ("goals_in_band", "{:.0f} goals in band"),
                ("curriculum_retries", "{:.0f} Ray tasks retried"),
            ):
                if key in live:
                    shown.append(fmt.format(live[key]))
            rate = st.env_steps / max(time.perf_counter() - t0, 1e-9)
            shown.append(f"{rate:.1f} steps/s")
            bar.update(
                task, completed=min(st.env_steps, total), phase=f"{algo} {phase}", live="  ".join(shown)
            )

        trainer.progress = progress
        summary = trainer.run()
    st = summary.state
    last = st.curve[-1] if st.curve else None
    what = "resumed" if summary.resumed else "trained"
    lost = (
        f"; {len(summary.lost_episodes)} unfinished episode(s) of a killed run moved to lost/"
        if summary.lost_episodes
        else ""
    )
    result = (
        f"; last eval: success {last['success_rate']:.0%}, mean min error {last['mean_min_error_mm']:.1f} mm"
        if last
        else ""
    )
    msg = (
        f"{what} {algo} to epoch {st.epoch}/{cfg.epochs}: {st.env_steps} env steps, {st.updates} updates, "
        f"{st.wall_s / 60:.1f} min training + {st.eval_s / 60:.1f} min evaluation{result}{lost}; run in {summary.run_dir}"
    )
    if summary.interrupted:
        typer.echo(f"interrupted: {msg}; run the same command again to resume", err=True)
        raise typer.Exit(130)
    typer.echo(msg)


_RUN_DIR = typer.Option(
    ...,
    "--run-dir",
    "-r",
    help="Run directory (new or empty; an existing run of this command in it is resumed).",
)
_PROFILE = typer.Option("cpu", "--profile", help="cpu (two cores) | paper.")
_INIT = typer.Option("straight", "--init", help="Initial condition: straight | diverse.")
_EPOCHS = typer.Option(None, "--epochs", help="Epochs (default: the profile's).")
_SEED = typer.Option(0, "--seed", help="Seed of everything in the run.")
_DEVICE = typer.Option("auto", "--device", help="auto (CUDA when present) | cpu | cuda.")
_THREADS = typer.Option(2, "--threads", help="Torch and physics threads.")
_EPOCH_STEPS = typer.Option(None, "--epoch-steps", help="Environment steps per epoch.")
_RANDOM_STEPS = typer.Option(None, "--random-steps", help="Random-policy steps before the first epoch.")
_UNSAFE_COST = typer.Option(
    None,
    "--unsafe-cost",
    help="What an unsafe end costs: none (the paper) | hold (holding the error to the time limit, discounted) | forever (holding it for ever, as the critic values staying).",
)
_UNSAFE_SCALE = typer.Option(
    None,
    "--unsafe-scale",
    help="Multiply the unsafe-end cost (1: quitting costs exactly holding the error; 2: twice that). Needs --unsafe-cost hold or forever.",
)
_TRAIN_SHIELD = typer.Option(
    None,
    "--train-shield/--no-train-shield",
    help="Send every training command through the safety layer (shielded exploration; evaluation stays raw).",
)
_VISUALS = visuals_option()
_INIT_DATASET = typer.Option(
    None, "--init-dataset", help="Dataset loaded into the real buffer instead of the random phase."
)
_UPDATES = typer.Option(None, "--updates-per-step", help="SAC updates per environment step (G).")
_EVAL_EVERY = typer.Option(None, "--eval-every", help="Evaluate every N epochs (0: never).")
_MAX_EP = typer.Option(None, "--max-episode-steps", help="Step limit per episode (default 250).")
_EPS_RL = typer.Option(
    None,
    "--eps-rl",
    help=f"Success threshold eps_RL in m (default {EPS_RL:g}; the paper's RL-only baseline: 0.003).",
)
_QUIET = typer.Option(False, "--quiet", "-q", help="No progress bar.")
_CKPT_EVERY = typer.Option(
    None, "--checkpoint-every", help="Least seconds between checkpoints at episode ends (default 60)."
)


@one_line_errors
def mbpo(
    run_dir: Path = _RUN_DIR,
    profile: str = _PROFILE,
    init: str = _INIT,
    epochs: int | None = _EPOCHS,
    seed: int = _SEED,
    device: str = _DEVICE,
    threads: int = _THREADS,
    epoch_steps: int | None = _EPOCH_STEPS,
    random_steps: int | None = _RANDOM_STEPS,
    init_dataset: Path | None = _INIT_DATASET,
    updates_per_step: int | None = _UPDATES,
    rollout_batch: int | None = typer.Option(None, "--rollout-batch", help="Rollouts per rollout round."),
    rollout_length: int | None = typer.Option(None, "--rollout-length", help="Model steps per rollout."),
    rollout_every: int | None = typer.Option(
        None, "--rollout-every", help="Env steps between rollout rounds."
    ),
    model_time_limit: float | None = typer.Option(
        None,
        "--model-time-limit",
        help="Cap per model round (s); a process's first round also compiles kernels first (not counted).",
    ),
    model_max_epochs: int | None = typer.Option(
        None, "--model-max-epochs", help="Cap on model epochs a round."
    ),
    curriculum: str | None = typer.Option(
        None,
        "--curriculum",
        help="Interaction goals: full (self-curriculum, the profiles' default) | no-difficulty | no-diversity | none (uniform from the buffer).",
    ),
    curriculum_candidates: str | None = typer.Option(
        None,
        "--curriculum-candidates",
        help="Self-curriculum M: candidate goals per epoch, or 'auto' (the cpu profile's): as many as fit "
        "--curriculum-budget at this machine's measured rate, chosen at the start and kept on resume.",
    ),
    curriculum_budget: float | None = typer.Option(
        None,
        "--curriculum-budget",
        help="Seconds of goal selection an epoch that --curriculum-candidates auto aims for (60).",
    ),
    curriculum_rollouts: int | None = typer.Option(
        None, "--curriculum-rollouts", help="Self-curriculum K: imagined trajectories per candidate."
    ),
    curriculum_horizon: int | None = typer.Option(
        None, "--curriculum-horizon", help="Imagined steps per trajectory."
    ),
    curriculum_upper: float | None = typer.Option(
        None,
        "--curriculum-upper",
        help=f"Upper end of the difficulty band in m (the paper's {EPS_HANDOVER:g}; above --eps-rl).",
    ),
    backend: str = backend_option(
        "this process", "Ray tasks", "Where the curriculum's imagined evaluation runs: "
    ),
    address: str | None = address_option("--threads"),
    task_candidates: int | None = typer.Option(
        None, "--task-candidates", help="Candidate goals per Ray task (250; the goals do not depend on it)."
    ),
    eval_every: int | None = _EVAL_EVERY,
    max_episode_steps: int | None = _MAX_EP,
    eps_rl: float | None = _EPS_RL,
    unsafe_cost: str | None = _UNSAFE_COST,
    unsafe_scale: float | None = _UNSAFE_SCALE,
    train_shield: bool | None = _TRAIN_SHIELD,
    checkpoint_every: float | None = _CKPT_EVERY,
    visuals: bool = _VISUALS,
    quiet: bool = _QUIET,
) -> None:
    """Train with MBPO (see RUN_HELP)."""
    if curriculum not in (None, "full", "no-difficulty", "no-diversity", "none"):
        raise DlotkError(f"--curriculum {curriculum!r} is not one of full, no-difficulty, no-diversity, none")
    _run(
        "mbpo", run_dir, quiet, profile=profile, init=init, epochs=epochs, seed=seed, device=device,
        threads=threads, epoch_steps=epoch_steps, random_steps=random_steps, init_dataset=init_dataset,
        updates_per_step=updates_per_step, rollout_batch=rollout_batch, rollout_length=rollout_length,
        rollout_every=rollout_every, model_time_limit_s=model_time_limit, model_max_epochs=model_max_epochs,
        eval_every=eval_every, max_episode_steps=max_episode_steps, checkpoint_every_s=checkpoint_every,
        eps_rl=eps_rl, goal_generator="uniform" if curriculum == "none" else curriculum,  # None: the profile's
        curriculum_candidates=_candidates(curriculum_candidates), curriculum_budget_s=curriculum_budget,
        curriculum_rollouts=curriculum_rollouts,
        curriculum_horizon=curriculum_horizon, curriculum_upper=curriculum_upper, backend=backend, address=address,
        task_candidates=task_candidates, visuals=visuals, unsafe_cost=unsafe_cost, unsafe_scale=unsafe_scale,
        train_shield=train_shield,
    )  # fmt: skip


@one_line_errors
def sac(
    run_dir: Path = _RUN_DIR,
    profile: str = _PROFILE,
    init: str = _INIT,
    epochs: int | None = _EPOCHS,
    seed: int = _SEED,
    device: str = _DEVICE,
    threads: int = _THREADS,
    epoch_steps: int | None = _EPOCH_STEPS,
    random_steps: int | None = _RANDOM_STEPS,
    init_dataset: Path | None = _INIT_DATASET,
    updates_per_step: int | None = _UPDATES,
    eval_every: int | None = _EVAL_EVERY,
    max_episode_steps: int | None = _MAX_EP,
    eps_rl: float | None = _EPS_RL,
    unsafe_cost: str | None = _UNSAFE_COST,
    unsafe_scale: float | None = _UNSAFE_SCALE,
    train_shield: bool | None = _TRAIN_SHIELD,
    checkpoint_every: float | None = _CKPT_EVERY,
    visuals: bool = _VISUALS,
    quiet: bool = _QUIET,
) -> None:
    """Train model-free SAC on real transitions only (see RUN_HELP)."""
    _run(
        "sac", run_dir, quiet, profile=profile, init=init, epochs=epochs, seed=seed, device=device,
        threads=threads, epoch_steps=epoch_steps, random_steps=random_steps, init_dataset=init_dataset,
        updates_per_step=updates_per_step, eval_every=eval_every, max_episode_steps=max_episode_steps,
        checkpoint_every_s=checkpoint_every, eps_rl=eps_rl, visuals=visuals, unsafe_cost=unsafe_cost,
        unsafe_scale=unsafe_scale, train_shield=train_shield,
    )  # fmt: skip


@one_line_errors
def plot(
    runs: list[Path] = typer.Argument(..., help="Run directories; the first names the baseline method."),
    out: Path = typer.Option(..., "--out", "-o", help="Output stem: OUT.png, OUT.md, OUT.csv, OUT-*.csv."),
    budget: int | None = typer.Option(
        None, "--budget", help="Environment steps to compare at (default: the most every run has reached)."
    ),
    title: str = typer.Option("", "--title", help="Figure title."),
) -> None:
    """Compare learning curves (see PLOT_HELP)."""
    from dlotk.outputs import claim_stem
    from dlotk.rl.compare import compare_runs, comparison_paths, load_run_curve, write_comparison

    claim_stem(out, "dlotk train plot", comparison_paths(out))
    comp = compare_runs([load_run_curve(r) for r in runs], budget)
    paths = write_comparison(comp, out, title)
    typer.echo(paths[1].read_text(), nl=False)
    typer.echo("wrote " + ", ".join(str(p) for p in paths))


MBPO_EXTRA = """
  dlotk train mbpo --curriculum none --run-dir runs/mbpo-uniform-s0

Interaction goals (--curriculum): full, the self-curriculum and the default (M candidates from the real buffer, K imagined trajectories each through the elite-mean model, the difficulty band from eps_RL to --curriculum-upper (20-30 mm), weighted farthest point sampling of 20 goals); no-difficulty and no-diversity, its ablations; none, uniform from the buffer. M is 'auto' in the cpu profile: as many candidates as fit --curriculum-budget (60 s) of selection an epoch at the rate this machine measures when the run starts (the paper's 5000 on a CPU with bf16 units, about 1000 on an AVX2-only one), recorded in RUN/config.json and kept on resume; a number fixes it:

  dlotk train mbpo --curriculum-candidates 5000 --run-dir runs/mbpo-m5000-s0

With --backend ray the curriculum's imagined evaluation runs as Ray tasks (250 candidates a task, the epoch's model and policy sent once through the object store); every candidate has its own noise stream, so the goals are those of a local run up to float rounding:

  dlotk train mbpo --backend ray --address HEAD:6379 --run-dir runs/mbpo-s0
"""

EXPORT_HELP = """Export a run's policy (or, with --model, the best member of its dynamics model) as a small file to share or ship.

Beside FILE it writes FILE.json: the command that trains the run again, its configuration, seed, environment steps, wall-clock, final evaluation and code revision. `dlotk eval --policy FILE` (or --model FILE for mpc) uses it.

Examples:

  dlotk train export runs/mbpo-s0 --out policies/mbpo-s0.pt

  dlotk train export runs/mbpo-s0 --model --out policies/mbpo-s0-model.pt
"""


@one_line_errors
def export(
    run: Path = typer.Argument(..., help="Run directory of `dlotk train`."),
    out: Path = typer.Option(..., "--out", "-o", help="Output file (.pt); FILE.json is written beside it."),
    model: bool = typer.Option(
        False, "--model", help="Export the best ensemble member (for mpc) instead of the policy."
    ),
) -> None:
    """Export a policy or model (see EXPORT_HELP)."""
    from dlotk.rl.export import export_run

    path, side = export_run(run, out, model)
    typer.echo(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB) and {side}")


HELP = {"model": MODEL_HELP, "mbpo": RUN_HELP.format(how="with MBPO: model rollouts from the Bi-LSTM ensemble", algo="mbpo") + MBPO_EXTRA,
        "sac": RUN_HELP.format(how="model-free, on real transitions only (the baseline)", algo="sac"), "plot": PLOT_HELP}  # fmt: skip
app.command("model", help=reflow(HELP["model"]))(model)
app.command("mbpo", help=reflow(HELP["mbpo"]))(mbpo)
app.command("sac", help=reflow(HELP["sac"]))(sac)
app.command("plot", help=reflow(HELP["plot"]))(plot)
app.command("export", help=reflow(EXPORT_HELP))(export)
