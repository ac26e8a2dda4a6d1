"""``dlotk eval`` and ``dlotk demo``: controllers on the evaluation suites, and the embedded main job."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer
from rich.console import Console

from dlotk.cli.common import config_command, progress_bar
from dlotk.eval.evaluate import DemoConfig, EvalConfig, evaluate, prepare
from dlotk.eval.suites import EvalSuite
from dlotk.progress import Progress as ProgressReport

if TYPE_CHECKING:
    from dlotk.eval.evaluate import EvalReport
    from dlotk.eval.metrics import CaseResult

HELP = """Evaluate controllers on the fixed evaluation suites (the paper's Table I and Fig. 7).

Each case runs up to --max-steps steps (0.2 s each) from its initial state; success is an error below 10 mm. Every episode is logged to OUT/episodes (MCAP); the comparison table (average minimum error, successes, average minimum error and time to 10 mm over the successes) is printed and saved as OUT/results.md and OUT/results.csv; OUT/curves/ holds one error-curve PNG per case and OUT/replay.rrd the rerun recording. Several --controller options give one comparison table, and so do several --protocol options: toolkit (every command through the rig's safety layer, the two-stage stall handover after 20 steps; the defaults) and paper (the controllers' raw commands, the paper's switching rule alone; the same as --no-shield --stall-steps 0). Without --policy the shipped policies in datasets/policies/ are used (the one trained from the suite's initial condition).

--live also streams every episode to a rerun viewer as it runs (the shape, the target, the grippers, the commands and the error curve), besides the MCAP files; it needs --workers 1. A viewer is spawned on 127.0.0.1:9876 (one already open there is reused), or --live-url rerun+http://HOST:PORT/proxy names one already open, on this machine unless --live-any-host is given.

Suites: straight (50 targets from the straight DLO), diverse (50 initial shapes and targets, opposite-curvature cases tagged), the harder tiers straight-large (initial error 150-300 mm), straight-curled (strong curls, ends close together), straight-s-shape (S shapes, a lobe each side) and diverse-opposite (strong arcs to their mirror image), a suite folder from `dlotk dataset suite`, or your own target file (.npy (N,13,2) or .csv, 26 numbers a line, or another tool's shapes with any point count, 2D or 3D, resampled to the 13 keypoints; each target from the straight start; a target the grippers cannot hold is skipped with the reason, or with --strict refuses the file; `dlotk dataset suite --from-shapes` also scales and places them).

Examples:

  dlotk eval --controller two-stage --controller servo --suite straight --out runs/eval-straight

  dlotk eval -c two-stage -c rl -c servo -c mpc --suite straight --suite diverse --workers 2 --out runs/table1

  dlotk eval -c two-stage -c servo -c rl --suite straight --suite diverse --protocol toolkit --protocol paper --out runs/both

  dlotk eval -c two-stage --suite diverse --stiffness-scale 10 --out runs/stiff

  dlotk eval -c servo --suite my_targets.csv --cases 5 --out runs/mine

  dlotk eval -c two-stage -c servo --suite diverse --cases 2 --workers 1 --live --out runs/eval-live

  dlotk eval -c two-stage --suite straight --backend ray --address HEAD:6379 --out runs/ray
"""


def _run(cfg: EvalConfig, quiet: bool, suites: list[EvalSuite] | None = None) -> EvalReport:
    plan = prepare(cfg, suites)  # every input is checked before the bar opens
    console = Console(stderr=True)
    counts = {"ok": 0}
    with progress_bar(console, quiet) as bar:
        task = bar.add_task("eval", total=plan.n_episodes, live="")

        def progress(p: ProgressReport) -> None:
            r: CaseResult = p.item
            counts["ok"] += int(r.success)
            bar.update(
                task,
                completed=p.done,
                live=f"{p.phase}: {r.case_id} min {r.min_error * 1e3:.1f} mm ({r.end_reason})  "
                f"{counts['ok']}/{p.done} below 10 mm",
            )

        return evaluate(plan, progress)


def _eval(out: Path, quiet: bool, **settings: Any) -> None:
    """Evaluate controllers (see HELP)."""
    cfg = EvalConfig(out=out, **settings)
    t0 = time.perf_counter()
    report = _run(cfg, quiet)
    typer.echo(report.markdown)
    if report.retried:
        typer.echo(f"retried {len(report.retried)} cases whose Ray worker died: {', '.join(report.retried)}")
    wrote = ["results.md, results.csv", "episodes/"] + ["curves/"] * cfg.plots + ["replay.rrd"] * cfg.replay
    typer.echo(f"wrote {out}/{', '.join(wrote)} in {time.perf_counter() - t0:.0f} s")


eval_command = config_command(
    EvalConfig,
    "eval",
    _eval,
    [("out", typer.Option(..., "--out", "-o", help="Output folder (new or empty; created)."), Path)],
    "Evaluate controllers (see HELP).",
)


DEMO_HELP = """The main job in one command: the two-stage controller (shipped policies) against the servo alone.

Runs both on a handful of shipped cases, straight-start targets and opposite-curvature cases of the diverse suite, prints the comparison table, and writes MCAP logs (OUT/episodes), a rerun recording (OUT/replay.rrd) and error-curve PNGs (OUT/curves/). About a minute on two cores.

Examples:

  dlotk demo

  dlotk demo --out runs/my-demo --cases 2

  rerun runs/demo/replay.rrd
"""


def _demo(out: Path, quiet: bool, **settings: Any) -> None:
    """Run the demo (see DEMO_HELP)."""
    demo_cfg = DemoConfig(out=out, **settings)
    cfg = demo_cfg.eval_config()
    t0 = time.perf_counter()
    report = _run(cfg, quiet, demo_cfg.suites())
    typer.echo(report.markdown)
    typer.echo(
        f"demo: wrote {out}/results.md, episodes/ (MCAP), curves/ (PNG) and replay.rrd in {time.perf_counter() - t0:.0f} s; "
        f"open the replay with: rerun {out}/replay.rrd"
    )


demo = config_command(
    DemoConfig,
    "demo",
    _demo,
    [
        (
            "out",
            typer.Option(
                DemoConfig.out,
                "--out",
                "-o",
                help="Output folder (created; replaced if it holds an earlier demo).",
            ),
            Path,
        )
    ],
    "Run the demo (see DEMO_HELP).",
)
