"""``dlotk collect``: exploration episodes into an MCAP dataset."""

from __future__ import annotations

import time
from pathlib import Path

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

from dlotk.cli.common import address_option, backend_option, one_line_errors, visuals_option
from dlotk.progress import Progress as ProgressReport

HELP = """Collect random or scripted exploration episodes into a dataset (one MCAP file per episode).

Every step is logged as it happens; an interrupted run keeps every finished episode.

Examples:

  dlotk collect --episodes 20 --steps 100 --out runs/explore

  dlotk collect --init diverse --explorer random --episodes 100 --seed 3 --workers 2 --out runs/diverse

  dlotk collect --stiffness-scale 10 --episodes 10 --out runs/stiff

An existing --out is appended to only if it is a dataset of dlotk collect with the same setup and --init (the check of `dlotk dataset merge`; --allow-mixed appends anyway).

  dlotk collect --goals my_targets.csv --episodes 10 --out runs/towards

  dlotk collect --episodes 100 --backend ray --address HEAD:6379 --out /shared/explore
"""


@one_line_errors
def collect(
    out: Path = typer.Option(
        ..., "--out", "-o", help="Dataset folder (created, or a dataset of dlotk collect appended to)."
    ),
    episodes: int = typer.Option(10, "--episodes", "-n", help="Number of episodes."),
    steps: int = typer.Option(100, "--steps", help="Step limit per episode (0.2 s each)."),
    init: str = typer.Option("straight", "--init", help="Initial condition: straight | diverse."),
    seed: int = typer.Option(0, "--seed", help="Base seed; episode j uses (seed, j)."),
    workers: int = typer.Option(2, "--workers", "-w", help="Physics threads (cores)."),
    explorer: str = typer.Option(
        "scripted", "--explorer", help="random | scripted (safe smooth random walk)."
    ),
    stiffness_scale: float = typer.Option(1.0, "--stiffness-scale", help="Multiply the bending stiffness."),
    shape_bank: Path | None = typer.Option(
        None, "--shape-bank", help="Dataset of diverse shapes for --init diverse (default: the shipped one)."
    ),
    goals: Path | None = typer.Option(
        None,
        "--goals",
        help="Target shapes (.npy (N,13,2) or .csv, 26 numbers a line); episode j logs goal j mod N.",
    ),
    visuals: bool = visuals_option(),
    allow_mixed: bool = typer.Option(
        False,
        "--allow-mixed",
        help="Append to a dataset whose episodes have another setup (material, boxes, step bounds) or --init.",
    ),
    backend: str = backend_option("threads here", "one Ray task per episode"),
    address: str | None = address_option("--workers"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Collect exploration episodes (see HELP)."""
    from dlotk.sim.collect import CollectConfig, prepare
    from dlotk.sim.collect import collect as run_collect

    cfg = CollectConfig(
        out=out,
        episodes=episodes,
        steps=steps,
        init=init,  # type: ignore[arg-type]  # validated by CollectConfig
        seed=seed,
        workers=workers,
        explorer=explorer,  # type: ignore[arg-type]
        stiffness_scale=stiffness_scale,
        shape_bank=str(shape_bank) if shape_bank is not None else None,
        goals=goals,
        visuals=visuals,
        backend=backend,
        address=address,
        allow_mixed=allow_mixed,
    )
    plan = prepare(cfg)  # every input and the output folder are checked before the bar opens
    console = Console(stderr=True)
    t0 = time.perf_counter()
    with Progress(
        TextColumn("[bold]collect"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[live]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=quiet,
        transient=False,
    ) as bar:
        task = bar.add_task("collect", total=cfg.episodes, live="")

        def progress(p: ProgressReport) -> None:
            steps_done = p.live["steps"]
            rate = steps_done / max(time.perf_counter() - t0, 1e-9)
            ends = " ".join(f"{k}={v}" for k, v in sorted(p.live["ends"].items()))
            bar.update(task, completed=p.done, live=f"{steps_done} steps  {rate:.0f} steps/s  {ends}")

        summary = run_collect(plan, progress)
    ends = ", ".join(f"{v} {k}" for k, v in sorted(summary.end_reasons.items()))
    if summary.interrupted:
        typer.echo(
            f"interrupted: wrote {len(summary.episode_ids)} complete episodes ({summary.steps} steps; {ends}) "
            f"to {summary.dataset}; episodes in flight were closed as 'stopped'",
            err=True,
        )
        raise typer.Exit(130)
    if summary.retried:
        typer.echo(
            f"retried {len(summary.retried)} episodes whose Ray worker died: {', '.join(summary.retried)}"
        )
    typer.echo(
        f"wrote {len(summary.episode_ids)} episodes ({summary.steps} steps; {ends}) to {summary.dataset} "
        f"in {time.perf_counter() - t0:.1f} s"
    )
