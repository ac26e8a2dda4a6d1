"""``dlotk rig calibrate``: the camera's homography from a chessboard, the arms' bases from touched points."""

from __future__ import annotations

import sys
from typing import Any

import typer
from rich.console import Console
from rich.live import Live
from rich.text import Text

from dlotk.cli.common import config_command
from dlotk.hw.calibrate import CalibrateConfig
from dlotk.progress import Progress

HELP = """Calibrate a rig: the pixel-to-table homography from a chessboard seen by its camera, and each arm's base pose from table points touched with its tool. Writes the calibration JSON the rig file's `calibration` names (or --calibration), with a report beside it: STEM_report.md and STEM_report.json (the fits, each touched point's residual) and STEM_overlay.png (the frame with the corners found, the corners the fit puts back, the table axes and the workspace boxes: check it by eye).

Camera. Lay a printed chessboard flat on the table with its top face at the markers' height (--plane-height, m), the whole board in view and the cable off the table. --board is its inner corners (9x6 for OpenCV's 10 x 7 squares pattern; they must differ, and one odd and one even tells the board's two ends apart), --square the side of a square (m); its first corner, the inner corner at the black corner square, lies at --board-origin X,Y (default: the board centred on the table origin), and its rows run along --board-yaw degrees from the table's +x. The corners of --frames frames are averaged, and a fit above --max-rms-px (default 1 px, about 1.7 mm on the table with a 640x480 camera 1 m up: a sub-pixel corner finder gives 0.1-0.3 px on a flat, sharp board) is refused.

Arms. Each arm touches table points marked on the table: by default four inside its workspace box (printed with their coordinates), or those of --points FILE (lines arm,x,y; at least 3 per arm). Before an arm goes into free-drive (UR teach mode) you type yes; then, for each point, you move the tool tip onto the mark by hand and press Enter (q stops). Free-drive is always left at the end, also on an error or Ctrl-C. A base whose worst point is further than --max-residual-mm off the fit (default 3 mm: a tool tip put on a pencil mark by hand is good to about 1 mm; more means a mistouched or misordered point) is refused.

Nothing is written when a fit is refused, and no file is replaced without --force. --only camera or --only arms redoes one part and keeps the other from the existing file. --rig sim-twin renders the chessboard on the twin's table and lets a scripted hand touch the points (the simulated robots stand where the example rig's do; each reading is off by --touch-noise, default 0.5 mm); no confirmation is asked, and the report compares the fit with the twin's truth.

Examples:

  dlotk rig calibrate --rig sim-twin -o runs/twin_calibration.json

  dlotk rig calibrate --rig sim-twin -o runs/twin_board.json --board 8x5 --square 0.05 --board-yaw 30 --touch-noise 0.001

  dlotk rig calibrate --rig lab.toml --plane-height 0.012 --board 9x6 --square 0.04

  dlotk rig calibrate --rig lab.toml --only arms --points lab_points.csv --force
"""


def _calibrate(quiet: bool, **settings: Any) -> None:
    """Calibrate the rig or its twin (see HELP)."""
    from dlotk.hw.calibrate import calibrate_rig  # OpenCV, MuJoCo: only when it runs
    from dlotk.hw.prompt import TerminalPrompter

    cfg = CalibrateConfig(command=" ".join(["dlotk", *sys.argv[1:]]), **settings)
    console = Console(stderr=True)
    with Live(Text(""), console=console, transient=True, auto_refresh=False) as live:

        def status(p: Progress) -> None:
            if p.phase == "board":
                shown = f"camera: frame {p.done}/{p.total}, board found in {p.live['found']}"
            else:
                shown = f"{p.phase} arm: point {p.done}/{p.total} read"
            live.update(Text(shown), refresh=True)

        def ask(message: str) -> str:
            live.update(Text(""), refresh=True)  # the question, not a stale status line, is what shows
            return console.input(message)

        report = calibrate_rig(
            cfg,
            TerminalPrompter(ask),
            None if quiet else status,
            echo=lambda m: console.print(m, highlight=False),
        )
        live.update(Text(""), refresh=True)
    typer.echo(report.markdown)
    typer.echo("wrote " + ", ".join(str(p) for p in report.files))


calibrate_command = config_command(
    CalibrateConfig, "calibrate", _calibrate, [], "Calibrate the rig or its twin (see HELP)."
)
