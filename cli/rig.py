"""``dlotk rig ...``: bring up a real rig (or its twin): calibrate, check and tune, record targets."""

from __future__ import annotations

import typer

from dlotk.cli import rig_calibrate, rig_check, rig_targets

HELP = """Bring up a rig in one sitting: calibrate the camera and the arms' bases, check every device and tune the marker tracker, record reachable target shapes.

Every command takes --rig RIG.toml (a rig file, see datasets/rigs/) or --rig sim-twin, the simulated twin, which needs no hardware. Nothing moves a real arm without an explicit confirmation step.

Examples:

  dlotk rig calibrate --rig sim-twin -o runs/twin_calibration.json

  dlotk rig check --rig sim-twin --no-view

  dlotk rig check --rig lab.toml --tune-markers --write

  dlotk rig record-targets --rig lab.toml --out my_lab_targets.csv
"""

app = typer.Typer(help=HELP, no_args_is_help=True, add_completion=False)
app.command("calibrate", help=rig_calibrate.HELP)(rig_calibrate.calibrate_command)
app.command("check", help=rig_check.HELP)(rig_check.check_command)
app.command("record-targets", help=rig_targets.HELP)(rig_targets.record_targets_command)
