"""``dlotk plot``: pictures of runs (the self-curriculum's evolution, learning curves)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from dlotk.cli.common import config_command, reflow
from dlotk.errors import DlotkError
from dlotk.outputs import claim_stem
from dlotk.viz.config import CurriculumPlotConfig, CurvesPlotConfig

app = typer.Typer(
    help="Plots of training runs: curriculum (Fig. 6), learning curves (Fig. 5).", no_args_is_help=True
)

CURRICULUM_HELP = """The self-curriculum of a run, like the paper's Fig. 6 (PNG), and its table (Markdown, CSV).

Reads RUN/curriculum/epoch-*.mcap (written by `dlotk train mbpo --curriculum full|no-difficulty|
no-diversity`): the chosen goals over the initial shape at a few epochs, and per epoch the
goals' mean distance from the initial shape, their imagined e_min and the number of candidates
in the difficulty band. Writes OUT.png, OUT.md and OUT.csv (default RUN/curriculum).

Examples:

  dlotk plot curriculum runs/mbpo-s0

  dlotk plot curriculum runs/mbpo-s0 --panels 6 --out docs/curriculum_straight
"""

CURVES_HELP = """Compare runs at one step budget (Fig. 5): PNG, Markdown and CSV.

Runs are grouped by initial condition and method (model-free SAC, or MBPO with its
--curriculum); seeds of a group are averaged, their range shaded. Every curve is read at one
environment-step budget (--budget; default, the most every run has reached). The table gives
each group's success rate (eps_RL = 20 mm), best success, mean minimum error and training
wall-clock at the budget, and the steps it needs to reach the success of the first run's
method (the baseline) under the same initial condition. Also writes OUT-runs.csv (per run) and
OUT-curves.csv (each group's mean curve).

Examples:

  dlotk plot curves runs/sac-s0 runs/mbpo-s0 runs/mbpo-uniform-s0 --out runs/fig5

  dlotk plot curves runs/*-s0 runs/*-s1 --budget 20000 --out docs/ablation
"""


def _curriculum(run: Path, out: Path | None, **settings: Any) -> None:
    """Plot a run's curriculum (see CURRICULUM_HELP)."""
    cfg = CurriculumPlotConfig(run, out, **settings)
    # Imported here: the records pull in MCAP and protobuf, which `dlotk --help` need not load.
    from dlotk.logs.curriculum_record import curriculum_rows, read_curriculum_epoch
    from dlotk.rl.curves import plot_curriculum, write_curriculum_table

    stem = cfg.stem
    claim_stem(stem, "dlotk plot curriculum", [stem.with_suffix(s) for s in (".png", ".csv", ".md")])
    files = sorted((run / "curriculum").glob("epoch-*.mcap"))
    if not files:
        raise DlotkError(
            f"{run}: no curriculum records in {run / 'curriculum'}; train with "
            "`dlotk train mbpo --curriculum full` (or another curriculum variant) first"
        )
    records = [read_curriculum_epoch(f) for f in files]
    png = plot_curriculum(records, stem.with_suffix(".png"), panels=cfg.panels, title=cfg.title)
    csv_path, md_path = write_curriculum_table(curriculum_rows(records), stem)
    print(md_path.read_text(), end="")
    print(f"wrote {png}, {md_path}, {csv_path}")


curriculum = config_command(
    CurriculumPlotConfig,
    "curriculum",
    _curriculum,
    [
        ("run", typer.Argument(..., help="Run directory of a curriculum run."), Path),
        ("out", typer.Option(None, "--out", "-o", help="Output stem (default RUN/curriculum)."), Path | None),
    ],
    "Plot a run's curriculum (see CURRICULUM_HELP).",
    quiet=False,
)


def _curves(runs: list[Path], out: Path, **settings: Any) -> None:
    """Compare learning curves (see CURVES_HELP)."""
    cfg = CurvesPlotConfig(tuple(runs), out, **settings)
    # Imported here: the run logs pull in MCAP and protobuf, which `dlotk --help` need not load.
    from dlotk.rl.compare import compare_runs, comparison_paths, load_run_curve, write_comparison

    claim_stem(out, "dlotk plot curves", comparison_paths(out))
    comp = compare_runs([load_run_curve(r) for r in cfg.runs], cfg.budget)
    paths = write_comparison(comp, out, cfg.title)
    typer.echo(paths[1].read_text(), nl=False)
    typer.echo("wrote " + ", ".join(str(p) for p in paths))


curves = config_command(
    CurvesPlotConfig,
    "curves",
    _curves,
    [
        (
            "runs",
            typer.Argument(..., help="Run directories; the first names the baseline method."),
            list[Path],
        ),
        (
            "out",
            typer.Option(..., "--out", "-o", help="Output stem: OUT.png, OUT.md, OUT.csv, OUT-*.csv."),
            Path,
        ),
    ],
    "Compare learning curves (see CURVES_HELP).",
    quiet=False,
)


app.command("curriculum", help=reflow(CURRICULUM_HELP))(curriculum)
app.command("curves", help=reflow(CURVES_HELP))(curves)
