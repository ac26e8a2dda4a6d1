"""``dlotk train``: the dynamics ensemble, MBPO and model-free SAC, and their learning curves."""

from __future__ import annotations

import time
from collections.abc import Callable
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

from dlotk.cli.common import config_command, progress_bar, reflow
from dlotk.models.config import FitDatasetConfig
from dlotk.progress import Progress as ProgressReport
from dlotk.rl.export import RunExportConfig, export_run
from dlotk.rl.run_config import Algo, TrainRunConfig, profile_fields

app = typer.Typer(
    help="Train the dynamics ensemble (model), MBPO policies (mbpo), model-free SAC (sac); export a policy (export).",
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


def _model(datasets: list[Path], out: Path, quiet: bool, **settings: Any) -> None:
    """Fit the dynamics ensemble (see MODEL_HELP)."""
    from dlotk.models.fit_dataset import fit_dataset, load_fit_data, member_rows  # torch: only to train

    cfg = FitDatasetConfig(datasets=tuple(datasets), out=out, **settings)
    data = load_fit_data(cfg)  # datasets and output folder checked before the bar opens
    console = Console(stderr=True)
    with progress_bar(console, quiet) as bar:
        task = bar.add_task("model", total=cfg.max_epochs, live="")

        def on_epoch(epoch: int, _model: Any) -> None:
            bar.update(task, completed=epoch, live=f"epoch {epoch}")

        _, report = fit_dataset(cfg, on_epoch, data)
    typer.echo(
        f"trained {cfg.members} members on {report.n_train} transitions ({report.n_holdout} held out): "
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


model = config_command(
    FitDatasetConfig,
    "model",
    _model,
    [
        ("datasets", typer.Argument(..., help="Dataset folders (their transitions are pooled)."), list[Path]),
        (
            "out",
            typer.Option(
                ...,
                "--out",
                "-o",
                help="Output folder for model.pt and the report (new, empty or an earlier model's).",
            ),
            Path,
        ),
    ],
    "Fit the dynamics ensemble (see MODEL_HELP).",
)


def _run(algo: str, run_dir: Path, quiet: bool, **options: Any) -> None:
    from dlotk.rl.trainer import Trainer  # torch: only to train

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
        TextColumn("[bold]{task.fields[phase]}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[live]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=quiet,
    ) as bar:
        task = bar.add_task("train", total=total, phase=f"{algo} starting", live="")

        def progress(p: ProgressReport) -> None:
            phase, st, live = p.phase, p.item, p.live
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


def train_command(algo: Algo) -> Callable[..., None]:
    """``dlotk train ALGO``: one option per :class:`~dlotk.rl.run_config.TrainRunConfig` setting it has.

    The options are built from the config's field declarations (flag, help, switch form), so a
    setting is declared once; a setting a profile sets defaults to the profile's value.
    """
    profile_set = profile_fields()
    return config_command(
        TrainRunConfig,
        algo,
        lambda run_dir, quiet, **settings: _run(algo, run_dir, quiet, **settings),
        [("run_dir", _RUN_DIR, Path)],
        f"Train with {algo} (see RUN_HELP).",
        profile_set,
    )


mbpo = train_command("mbpo")
sac = train_command("sac")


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


def _export(run: Path, out: Path, **settings: Any) -> None:
    """Export a policy or model (see EXPORT_HELP)."""
    cfg = RunExportConfig(run, out, **settings)
    path, side = export_run(cfg.run, cfg.out, cfg.model)
    typer.echo(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB) and {side}")


export = config_command(
    RunExportConfig,
    "export",
    _export,
    [
        ("run", typer.Argument(..., help="Run directory of `dlotk train`."), Path),
        (
            "out",
            typer.Option(..., "--out", "-o", help="Output file (.pt); FILE.json is written beside it."),
            Path,
        ),
    ],
    "Export a policy or model (see EXPORT_HELP).",
    quiet=False,
)


HELP = {
    "model": MODEL_HELP,
    "mbpo": RUN_HELP.format(how="with MBPO: model rollouts from the Bi-LSTM ensemble", algo="mbpo")
    + MBPO_EXTRA,
    "sac": RUN_HELP.format(how="model-free, on real transitions only (the baseline)", algo="sac"),
}
app.command("model", help=reflow(HELP["model"]))(model)
app.command("mbpo", help=reflow(HELP["mbpo"]))(mbpo)
app.command("sac", help=reflow(HELP["sac"]))(sac)
app.command("export", help=reflow(EXPORT_HELP))(export)
