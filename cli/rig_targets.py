"""``dlotk rig record-targets``: record target shapes on the rig itself (or a scripted walk on its twin)."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.live import Live
from rich.text import Text

from dlotk.cli.common import config_command
from dlotk.hw.targets import KEYS, RecordTargetsConfig
from dlotk.progress import Progress as ProgressReport

HELP = f"""Record target shapes on the rig: bring the grippers to a shape, press Enter, and the 13 tracked keypoints and both gripper poses become a target that dlotk run --target and dlotk eval --suite accept. Every target is a shape the DLO was really in, so it is reachable.

Move the grippers by hand in free-drive (f: UR teach mode on both arms) or jog them with keys, each key one small step (--jog-step, --jog-yaw) through the rig's safety layer: the workspace boxes, the stretch limit across both grippers and each arm's speed limits. On a real rig nothing moves and no arm goes into free-drive until you type yes; anything else stops the command with nothing moved. A frame is recorded only if the tracking holds and all 13 markers are measured in it (else you are told why, and go on).

{KEYS}

Written, each file atomically at every record and undo (a crash keeps what was recorded): OUT (a .csv, one target a line, 26 numbers x0,y0,...,x12,y12 in metres), OUT with .json (the gripper poses left / right (x, y, yaw) of each target, its episode, frame and markers seen), OUT with .png (the targets and grippers seen from above, at the end), and the dataset (--dataset, default OUT without its suffix): one MCAP episode per target, from the previous record (or the start) to the recorded frame, with the camera frames, tracking, gripper poses and calibration, for dlotk replay and dlotk dataset check. The dataset folder is also a suite (suite.json) whose cases start where their episodes started: dlotk run --target OUT starts every target from the straight DLO, --target DATASET from where the recording was. An existing OUT, its .json and .png or a dataset of this command is replaced only with --force.

On the twin (--rig sim-twin, or a twin rig file such as datasets/rigs/twin.toml) --script-walk N replaces the user: the twin's grippers jog along a bounded random walk (--walk-every steps between targets, within --walk-radius of the start, --seed) and record N targets. --occlude hides markers from the camera of --rig sim-twin.

Examples:

  dlotk rig record-targets --rig sim-twin --script-walk 3 --seed 0 --out runs/targets.csv

  dlotk rig record-targets --rig sim-twin --script-walk 5 --walk-every 12 --walk-radius 0.08 --out runs/targets_far.csv

  dlotk rig record-targets --rig sim-twin --jog-step 0.01 --out runs/jogged_targets.csv

  dlotk rig record-targets --rig lab.toml --out my_targets.csv
"""


def _run(out: Path, quiet: bool, **settings: Any) -> None:
    """Record target shapes on the rig or its twin (see HELP)."""
    from dlotk.hw.prompt import TerminalPrompter
    from dlotk.hw.targets import record_targets, tracking_summary

    cfg = RecordTargetsConfig(out=out, command=" ".join(["dlotk", *sys.argv[1:]]), **settings)
    console = Console(stderr=True)
    t0 = time.perf_counter()

    def echo(message: str) -> None:
        console.print(message, highlight=False, markup=False)

    if cfg.script_walk is None:
        report = record_targets(cfg, TerminalPrompter(), echo=echo)
    else:
        line = Text("")
        with Live(line, console=console, transient=True, auto_refresh=False) as live:

            def status(p: ProgressReport) -> None:
                lost = "  tracking lost" if p.live["lost"] else ""
                live.update(
                    Text(f"walk step {p.live['step']:>4}  targets {p.done}/{p.total}{lost}"), refresh=True
                )

            report = record_targets(cfg, None, None if quiet else status, echo)
            live.update(Text(""), refresh=True)
    n = len(report.targets)
    extra = f"; {tracking_summary(report)}" if tracking_summary(report) else ""
    undone = f" ({len(report.undone)} undone)" if report.undone else ""
    typer.echo(
        f"recorded {n} target{'s' if n > 1 else ''}{undone} in {time.perf_counter() - t0:.0f} s{extra}"
    )
    typer.echo(f"wrote {report.out}, {report.sidecar}, {report.plot} and the dataset {report.dataset}/")


record_targets_command = config_command(
    RecordTargetsConfig,
    "record-targets",
    _run,
    [("out", typer.Option(..., "--out", "-o", help="Target file to write (.csv)."), Path)],
    "Record target shapes on the rig or its twin (see HELP).",
)
