"""``dlotk rig check``: connect to every device, stream and track the camera, say whether the rig is ready."""

from __future__ import annotations

import sys
import time
from typing import Any

import typer
from rich.console import Console

from dlotk.cli.common import config_command, progress_bar
from dlotk.hw.check import RigCheckConfig
from dlotk.progress import Progress as ProgressReport

HELP = """Check a rig (or its simulated twin) before a run: every device connected, the 13 markers tracked, the loop on time; one line says whether the rig is ready.

It connects to the camera and both arms as `dlotk run` does and uses them read-only (nothing is sent to an arm), reports what it found (the camera's serial number, resolution, rate and exposure; each arm's mode, gripper pose and clock offset), then reads the camera for --seconds (or --frames), tracks every frame with the rig's marker tracker and streams it, the tracked markers drawn on it, to a rerun viewer: one is spawned bound to 127.0.0.1 (one already open on port 9876 is reused), --live-url names one already open (on this machine unless --live-any-host), --no-view streams nothing. It reports the markers found per frame (fewest, median, most), their blob sizes, dropped frames and frames whose tracking is lost, and the latency budget (waiting for the frame, tracking it, against the camera period); on the twin also the tracking error against the simulator's true markers. --out writes check.md, check.json, check.png (the frame with the fewest markers, annotated) and frames.png.

Ready means: both arms running and out of free-drive, the grippers inside their boxes and within the stretch limit, all markers found in 95 % of the frames, tracking lost in at most 5 % and never long enough for the run's watchdog to stop the arms, at most 5 % of the frames dropped, the camera at 90 % of its rate and tracking within half a frame period. Exit code 0: ready; 1: not ready (the line says the first reason); 2: bad input or a device that cannot be reached.

--tune-markers first fits the tracker's colour ranges and blob filters to this camera and light, from --tune-frames frames in which every marker is in view (only the number of markers is taken from the rig file; wrong colour ranges are fine), shows the markers found per frame with the old and the new settings, and writes the tuned \\[tracker] keys to a copy of the rig file, RIG.tuned.toml beside it (or --tuned-out), or with --write into the rig file itself; every other line, comments included, stays as it was. The check then runs with the new settings. With --rig sim-twin it writes a new twin rig file (--tuned-out). No setting that shows every marker is refused in one line.

A twin rig file (camera kind = "sim", arms driver = "sim"; see datasets/rigs/twin.toml) sets the twin's marker colour and light, so the tuning can be tried with no hardware.

Examples:

  dlotk rig check --rig sim-twin

  dlotk rig check --rig sim-twin --frames 60 --no-view --out runs/twin-check

  dlotk rig check --rig datasets/rigs/twin.toml --no-view

  dlotk rig check --rig sim-twin --tune-markers --tuned-out twin_tuned.toml --no-view

  dlotk rig check --rig lab.toml --tune-markers

  dlotk rig check --rig lab.toml --tune-markers --write --seconds 10 --out runs/lab-check
"""


def _check(quiet: bool, **settings: Any) -> None:
    """Check a rig or its twin (see HELP)."""
    from dlotk.hw.check import check_rig  # OpenCV, MuJoCo, the drivers: only when the check runs

    cfg = RigCheckConfig(command=" ".join(["dlotk", *sys.argv[1:]]), **settings)
    console = Console(stderr=True)
    t0 = time.perf_counter()
    with progress_bar(console, quiet) as bar:
        tasks: dict[str, Any] = {}

        def status(p: ProgressReport) -> None:
            if p.phase not in tasks:
                tasks[p.phase] = bar.add_task(p.phase, total=p.total, live="")
            live = ""
            if p.live:
                live = f"{p.live['found']}/{p.live['n']} markers  {p.live['lost']} lost"
            bar.update(tasks[p.phase], completed=p.done, total=p.total, live=live)

        report = check_rig(
            cfg, status, echo=lambda m: console.print(m, highlight=False, markup=False, soft_wrap=True)
        )
    if report.files:
        console.print(
            f"wrote {', '.join(str(f) for f in report.files)}", highlight=False, markup=False, soft_wrap=True
        )
    if not quiet:
        console.print(f"checked in {time.perf_counter() - t0:.0f} s", highlight=False)
    typer.echo(report.verdict)  # the one line a script (or a person) reads
    if not report.ready:
        raise typer.Exit(1)


check_command = config_command(RigCheckConfig, "check", _check, [], "Check a rig or its twin (see HELP).")
