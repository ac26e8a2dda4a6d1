"""``dlotk run``: a controller on the real rig, or on its simulated twin."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.live import Live
from rich.text import Text

from dlotk.cli.common import config_command
from dlotk.hw.config import RigRunConfig
from dlotk.progress import Progress as ProgressReport

HELP = """Run a controller on the rig (two UR arms, overhead camera) or on its simulated twin, logging every frame to MCAP.

The loop runs at the camera's rate: every frame is tracked (13 coloured markers), checked by the watchdog and logged; the controller decides every 0.2 s (the simulator's control period) and its increment, made safe for both grippers (workspace boxes, stretch limit), is streamed to the arms over the frames of that period, each share clipped to the arm's box and speed limits. A target ends on success (10 mm), the step limit, an unsafe pose, or a safety stop (tracking lost, a refused command, Ctrl-C), and every way out stops both arms and saves the episode.

--rig sim-twin drives the whole pipeline with no hardware: MuJoCo renders the overhead camera, the real tracker reads the image, and simulated arms move the simulated DLO; --drop, --occlude, --noise and --refuse inject faults. A rig file (TOML, see datasets/rigs/example.toml) names the robots, base frames, workspace boxes, speed limits, camera, marker colours and calibration; the UR driver and the RealSense camera need `pip install 'dlotk\\[hardware]'`.

Targets: a target file (.npy (N,13,2) or .csv, 26 numbers a line), a suite folder, or straight / diverse (the shipped suites; in the twin each case starts from its initial state, on hardware from wherever the DLO is). OUT gets episodes/ (MCAP with camera frames, tracking, commands, timings, calibration), results.md/.csv/.jsonl, curves/ (PNG), replay.rrd and run.json (accuracy and latency budget).

--live also streams the run to a rerun viewer while it goes: the camera frames (those --image-every logs), the tracked and target shapes, the grippers, the commands and the error curve, besides the MCAP files. A viewer is spawned on 127.0.0.1:9876 (one already open there is reused); --live-url rerun+http://HOST:PORT/proxy streams to one already open instead, on this machine unless --live-any-host is given (the stream is not encrypted; an ssh tunnel keeps it on loopback). A viewer that cannot open or be reached fails the command before anything is written; one that goes away during the run does not stop it.

Examples:

  dlotk run --rig sim-twin --controller two-stage --target straight --cases 3 --out runs/twin

  dlotk run --rig sim-twin --target diverse --cases 2 --occlude 6 --occlude-from 30 --occlude-until 60 --out runs/twin-occl

  dlotk run --rig sim-twin --target straight --cases 2 --live --out runs/twin-live

  dlotk run --rig sim-twin --target straight --cases 2 --live-url rerun+http://127.0.0.1:9876/proxy --out runs/twin-live-url

  dlotk run --rig lab.toml --controller two-stage --policy datasets/policies/two_stage_straight.pt --target my_targets.csv --dry-run --out runs/dry

  dlotk run --rig lab.toml --controller servo --target my_targets.csv --out runs/rig-servo
"""


def _run(out: Path, target: str, quiet: bool, **settings: Any) -> None:
    """Run a controller on the rig or its twin (see HELP)."""
    from dlotk.hw.session import run_rig  # OpenCV, gymnasium, MCAP: only when the rig runs

    cfg = RigRunConfig(out=out, target=target, command=" ".join(["dlotk", *sys.argv[1:]]), **settings)
    console = Console(stderr=True)
    t0 = time.perf_counter()
    line = Text("")
    with Live(line, console=console, transient=True, auto_refresh=False) as live:

        def status(p: ProgressReport) -> None:
            e = p.live["error"]
            err = f"{float(e) * 1e3:6.1f} mm" if isinstance(e, float) and math.isfinite(e) else "   -   "
            lost = "  [red]tracking lost[/red]" if p.live["lost"] else ""
            live.update(
                Text.from_markup(
                    f"step {p.done:>4}  stage {p.phase or '-':<6}  error {err}  frame {p.live['frame']}{lost}"
                ),
                refresh=True,
            )

        report = run_rig(cfg, None if quiet else status, echo=lambda m: console.print(m, highlight=False))
        live.update(Text(""), refresh=True)
    typer.echo(report.markdown)
    lat = report.summary["latency"]
    extra = ""
    if "tracking_rms_mm" in report.summary:
        extra = f"; tracking RMS {report.summary['tracking_rms_mm']} mm against the simulator"
    typer.echo(
        f"{report.summary['successes']}/{report.summary['targets']} targets reached; ends {report.summary['ends']}; "
        f"per-frame work p99 {lat.get('work_p99_ms', '-')} ms of a {lat['frame_period_ms']} ms frame{extra}"
    )
    typer.echo(f"wrote {out}/episodes/, results.md, run.json in {time.perf_counter() - t0:.0f} s")


run_command = config_command(
    RigRunConfig,
    "run",
    _run,
    [
        ("out", typer.Option(..., "--out", "-o", help="Output folder (new or empty; created)."), Path),
        (
            "target",
            typer.Option(..., "--target", "-t", help="Target file, suite folder, straight or diverse."),
            str,
        ),
    ],
    "Run a controller on the rig or its twin (see HELP).",
)
