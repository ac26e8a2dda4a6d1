"""``dlotk rig calibrate``: the camera's homography from a chessboard, the arms' bases from touched points.

Two measurements, one calibration file (:class:`~dlotk.hw.calibration.Calibration`):

* **Camera.** A printed chessboard lies on the table at a known pose, its top face on the
  markers' plane. A few frames of the configured camera are read, the inner corners found in
  each (:func:`~dlotk.hw.calibration.find_chessboard`) and averaged, and the pixel-to-table
  homography fitted to them (:func:`~dlotk.hw.calibration.fit_homography`). Its reprojection
  error is reported in pixels and, mapped through the fitted homography onto the table, in
  millimetres; a PNG overlay shows the detected and the reprojected corners, the table axes
  and the arms' workspace boxes.
* **Arms.** For each arm, a few table points are marked (by default four inside its workspace
  box). After a typed confirmation the arm goes into free-drive (UR teach mode); the person
  moves the tool onto each mark and presses Enter, and the tool's point in the robot's own base
  frame is read. The base pose in the table frame is the rigid fit of the two point sets
  (:func:`~dlotk.hw.calibration.fit_rigid_2d`), with the residual of each point. Free-drive
  is always left, on an error or Ctrl-C too.

A fit whose error is above its stated threshold is refused, and nothing is written. The
calibration goes where the rig file's ``calibration`` names (or ``--calibration``), with a
report beside it (``<stem>_report.md`` / ``.json``, ``<stem>_overlay.png``); none of them
replaces an existing file without ``--force``.

On the twin (``--rig sim-twin``) the chessboard is rendered on the table
(:func:`~dlotk.hw.twin.board_model`), the simulated robots' bases stand where the example
rig's do (:data:`~dlotk.hw.twin.TWIN_ARM_BASES`) and a scripted hand touches each point, the
reading noisy by ``--touch-noise``; the report compares what was fitted with the truth.
"""

from __future__ import annotations

import csv
import json
import math
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from dlotk.errors import DlotkError
from dlotk.hw.base import HardwareError
from dlotk.hw.calibration import (
    Calibration,
    Chessboard,
    base_to_table,
    find_chessboard,
    fit_homography,
    fit_rigid_2d,
    table_to_base,
)
from dlotk.hw.cameras import make_camera
from dlotk.hw.config import SIM_TWIN, CameraConfig, RigConfig, load_rig_config
from dlotk.hw.prompt import Prompter, PromptError, confirm_motion
from dlotk.hw.session import sim_twin_config, twin_arms, ur_arms
from dlotk.hw.sim_camera import SimCamera, SimCameraConfig
from dlotk.hw.twin import TWIN_ARM_BASES, TwinWorld, board_model
from dlotk.outputs import check_parents, write_atomic
from dlotk.progress import Progress, ProgressFn
from dlotk.provenance import provenance
from dlotk.settings import check_settings, setting
from dlotk.sim.config import WorkspaceBox
from dlotk.sim.model import marker_height

Part = Literal["all", "camera", "arms"]
ARMS = ("left", "right")

DEFAULT_TOUCH_NOISE = 0.0005
"""The twin's default touch error (m, standard deviation in x and in y): a tool tip put on a
pencil mark by hand is good to about half a millimetre."""

POINTS_INSET = 0.2
"""The default touch points are the corners of each arm's box inset by this fraction of its
sides: far enough apart to pin the base's yaw (4 points 0.2 m apart give about 0.1 degree
from 0.5 mm touches), inside the box the arm is known to reach."""

MIN_COVERAGE = 0.15
"""Below this share of the workspace covered by the board's corners a note says the homography is
extrapolated: on the twin, a 9x6 board of 40 mm squares in the middle covers 20 % and is 0.25 mm
off at worst over the boxes; an 8x5 board of 35 mm squares off to one side, 11 % and 1.7 mm."""

MIN_POINTS = 3
"""Points per arm: a base pose has 3 unknowns, and 2 points would fit it with no residual left
to judge the fit by."""


def parse_board(text: str) -> tuple[int, int]:
    """``"9x6"`` -> ``(9, 6)``: a chessboard's inner corners, columns by rows.

    Raises:
        ValueError: Not two whole numbers >= 2 separated by ``x``, or they are equal.
    """
    m = re.fullmatch(r"\s*(\d+)\s*[xX*]\s*(\d+)\s*", text)
    if not m:
        raise ValueError(f"board={text!r} must be COLSxROWS inner corners, such as 9x6")
    cols, rows = int(m.group(1)), int(m.group(2))
    if cols < 2 or rows < 2 or cols == rows or max(cols, rows) > 100:
        raise ValueError(
            f"board={text!r} must have 2 to 100 inner corners each way, and cols != rows "
            "(a square pattern is found turned by 90 degrees as well)"
        )
    return cols, rows


def parse_xy(text: str) -> tuple[float, float]:
    """``"-0.16,0.10"`` -> ``(-0.16, 0.1)``: a table point (m).

    Raises:
        ValueError: Not two finite numbers separated by a comma.
    """
    parts = text.split(",")
    try:
        x, y = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"board_origin={text!r} must be X,Y in metres, such as -0.16,0.10") from None
    if not (math.isfinite(x) and math.isfinite(y) and abs(x) <= 10 and abs(y) <= 10):
        raise ValueError(f"board_origin={text!r} must be two finite numbers within 10 m of the origin")
    return x, y


@dataclass(frozen=True)
class CalibrateConfig:
    """Configuration of ``dlotk rig calibrate``; validated on creation.

    Attributes:
        rig: ``"sim-twin"`` or a rig TOML file.
        calibration: Where the calibration JSON goes; the rig file's ``calibration`` by
            default (required with the twin, which has no file).
        only: ``"all"``, or ``"camera"`` / ``"arms"`` alone, keeping the other part from the
            existing calibration file (which is then replaced: needs ``force``).
        board: The chessboard's inner corners, ``"COLSxROWS"`` (:attr:`pattern`).
        square: Side of one square (m).
        board_origin: Table position of the first inner corner (m), the one at the black
            corner square; ``None``: the board centred on the table frame's origin.
        board_yaw: Direction of the board's rows in the table frame (degrees).
        plane_height: Height (m) of the board's top face, which must be the markers' top
            faces; the twin's markers' by default, required on a hardware rig.
        frames: Camera frames whose corners are averaged.
        points: CSV of ``arm,x,y`` lines: the table points each arm touches; ``None``: four
            per arm inside its box (:data:`POINTS_INSET`).
        touch_noise: Twin: standard deviation of each touch reading (m); ``None``:
            :data:`DEFAULT_TOUCH_NOISE`.
        seed: Twin: seed of the touch noise.
        max_rms_px: The largest reprojection RMS (px) of the homography accepted.
        max_residual_mm: The largest residual (mm) of any touched point accepted.
        force: Replace an existing calibration and its report files.
        command: The command line, recorded in the report.
    """

    rig: str = setting(SIM_TWIN, "--rig", "sim-twin, or a rig TOML file.")
    calibration: Path | None = setting(
        None,
        "--calibration",
        "Where to write the calibration JSON; default: the rig file's `calibration` (required with sim-twin).",
        short="-o",
    )
    only: Part = setting(
        "all",
        "--only",
        "all, camera or arms: calibrate one part, keeping the other from the existing file (with --force).",
        choices=("all", "camera", "arms"),
    )
    board: str = setting("9x6", "--board", "Chessboard inner corners COLSxROWS (not squares; cols != rows).")
    square: float = setting(0.04, "--square", "Side of one square (m).", lo=0.001, hi=0.5)
    board_origin: tuple[float, float] | None = setting(
        None,
        "--board-origin",
        "X,Y table position (m) of the first inner corner, the one at the black corner square; "
        "default: the board centred on the table origin.",
        parse=parse_xy,
        show=lambda p: f"{p[0]:g},{p[1]:g}",
    )
    board_yaw: float = setting(
        0.0, "--board-yaw", "Direction of the board's rows in the table frame (degrees).", lo=-360.0, hi=360.0
    )
    plane_height: float | None = setting(
        None,
        "--plane-height",
        "Height (m) of the board's top face = the markers' top faces; default on the twin: its markers'.",
        lo=-1.0,
        hi=1.0,
    )
    frames: int = setting(5, "--frames", "Camera frames to average the corners over.", lo=1, hi=100)
    points: Path | None = setting(
        None, "--points", "CSV of arm,x,y lines: the table points to touch; default: 4 per arm in its box."
    )
    touch_noise: float | None = setting(
        None, "--touch-noise", "Twin: std of each touch reading (m); default 0.0005.", lo=0.0, hi=0.01
    )
    seed: int = setting(0, "--seed", "Twin: seed of the touch noise.", lo=0, hi=2**31 - 1)
    max_rms_px: float = setting(
        1.0,
        "--max-rms-px",
        "Refuse a homography whose reprojection RMS is above this (px).",
        lo=0.01,
        hi=50.0,
    )
    max_residual_mm: float = setting(
        3.0,
        "--max-residual-mm",
        "Refuse a base pose whose worst touched point is further off than this (mm).",
        lo=0.01,
        hi=100.0,
    )
    force: bool = setting(False, "--force", "Replace an existing calibration and its report files.")
    command: str = "dlotk rig calibrate"

    def __post_init__(self) -> None:
        check_settings(self)
        self.pattern  # noqa: B018 - validates the board now
        if self.rig == SIM_TWIN and self.calibration is None:
            raise ValueError(
                f"rig={SIM_TWIN} has no rig file to name the calibration: give calibration=PATH for it"
            )
        if self.only != "all" and not self.force:
            raise ValueError(
                f"only={self.only} replaces the existing calibration file (keeping its other part): "
                "add force=True to say so"
            )

    @property
    def pattern(self) -> tuple[int, int]:
        """The board's inner corners ``(cols, rows)``."""
        return parse_board(self.board)

    @property
    def chessboard_yaw(self) -> float:
        """The board's yaw in radians."""
        return math.radians(self.board_yaw)


# -- inputs -------------------------------------------------------------------------------------


def default_points(rig_cfg: RigConfig) -> dict[str, np.ndarray]:
    """Four table points ``(4, 2)`` per arm: its box's corners inset by :data:`POINTS_INSET`."""
    out = {}
    for name, spec in zip(ARMS, rig_cfg.arms, strict=True):
        (x0, x1), (y0, y1) = spec.box.x, spec.box.y
        dx, dy = (x1 - x0) * POINTS_INSET, (y1 - y0) * POINTS_INSET
        xs, ys = (x0 + dx, x1 - dx), (y0 + dy, y1 - dy)
        out[name] = np.array([[xs[0], ys[0]], [xs[1], ys[0]], [xs[1], ys[1]], [xs[0], ys[1]]])
    return out


def load_points(path: Path) -> dict[str, np.ndarray]:
    """The touch points of a CSV file: one ``arm,x,y`` line per point (m, table frame).

    ``arm`` is ``left`` or ``right``; a header line ``arm,x,y``, blank lines and lines
    starting with ``#`` are skipped. Each arm needs at least :data:`MIN_POINTS` distinct points.

    Raises:
        DlotkError: The file is missing or unreadable, a line is malformed or not finite, or an
            arm has too few points (one line naming the file and the line).
    """
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DlotkError(f"points={path}: no such file; give a CSV of arm,x,y lines") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DlotkError(f"points={path}: unreadable ({exc})") from None
    got: dict[str, list[tuple[float, float]]] = {name: [] for name in ARMS}
    for n, row in enumerate(csv.reader(text.splitlines()), start=1):
        cells = [c.strip() for c in row]
        if (
            not cells
            or not any(cells)
            or cells[0].startswith("#")
            or [c.lower() for c in cells] == ["arm", "x", "y"]
        ):
            continue
        if len(cells) != 3 or cells[0].lower() not in got:
            raise DlotkError(
                f"points={path}: line {n} is {','.join(cells)!r}; each line is arm,x,y with arm left or right"
            )
        try:
            x, y = float(cells[1]), float(cells[2])
        except ValueError:
            raise DlotkError(
                f"points={path}: line {n}: x and y must be numbers (m), got {cells[1]!r}, {cells[2]!r}"
            ) from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise DlotkError(f"points={path}: line {n}: x and y must be finite, got {cells[1]}, {cells[2]}")
        got[cells[0].lower()].append((x, y))
    out = {}
    for name, pts in got.items():
        arr = np.array(pts, dtype=np.float64).reshape(-1, 2)
        if len(np.unique(arr.round(4), axis=0)) < MIN_POINTS:
            raise DlotkError(
                f"points={path}: the {name} arm has {len(arr)} point(s) ({len(np.unique(arr.round(4), axis=0))} "
                f"distinct); give at least {MIN_POINTS}, so that the fit leaves a residual to check"
            )
        out[name] = arr
    return out


# -- results ------------------------------------------------------------------------------------


@dataclass
class BoardFit:
    """The homography fitted to the chessboard.

    Attributes:
        homography: ``(3, 3)`` pixel -> table map.
        rms_px: Reprojection RMS of the known corners in the image (px).
        rms_mm: RMS distance between the detected corners mapped onto the table and the known
            corners (mm).
        max_mm: The largest such distance (mm).
        pixels: ``(n, 2)`` the detected corners, averaged over the frames.
        jitter_px: RMS spread of each corner over the frames (px); 0 with one frame.
        frames_used: Frames in which the board was found.
        frames_read: Frames read.
        image: The last frame in which the board was found (for the overlay).
    """

    homography: np.ndarray
    rms_px: float
    rms_mm: float
    max_mm: float
    pixels: np.ndarray
    jitter_px: float
    frames_used: int
    frames_read: int
    image: np.ndarray


@dataclass
class BaseFit:
    """One arm's base pose fitted to its touched points.

    Attributes:
        arm: ``"left"`` or ``"right"``.
        pose: ``(3,)`` ``(x, y, yaw)`` of the base in the table frame.
        table_points: ``(n, 2)`` the marked points (table frame).
        base_points: ``(n, 2)`` the tool's readings on them (the robot's base frame).
        residuals_mm: ``(n,)`` distance (mm) between each mark and its reading mapped to the table.
    """

    arm: str
    pose: np.ndarray
    table_points: np.ndarray
    base_points: np.ndarray
    residuals_mm: np.ndarray

    @property
    def rms_mm(self) -> float:
        """RMS residual (mm)."""
        return float(np.sqrt(np.mean(self.residuals_mm**2)))


@dataclass
class CalibrateReport:
    """What ``dlotk rig calibrate`` produced.

    Attributes:
        calibration: The calibration written.
        path: Where it was written.
        board: The homography fit (``None`` with ``only="arms"``).
        bases: The base fits (empty with ``only="camera"``).
        record: The JSON report (also written beside the calibration).
        markdown: The markdown report.
        files: Every file written, the calibration last.
    """

    calibration: Calibration
    path: Path
    board: BoardFit | None
    bases: list[BaseFit]
    record: dict[str, Any]
    markdown: str
    files: list[Path]


def report_paths(calibration: Path) -> list[Path]:
    """The files written for ``calibration``: the report (markdown, JSON), the overlay, the calibration."""
    stem = calibration.with_suffix("")
    return [
        stem.with_name(stem.name + "_report.md"),
        stem.with_name(stem.name + "_report.json"),
        stem.with_name(stem.name + "_overlay.png"),
        calibration,
    ]


# -- the devices --------------------------------------------------------------------------------


@dataclass
class CalibrationDevices:
    """What the calibration reads from (not yet connected).

    Attributes:
        camera: The overhead camera (``None`` when only the arms are calibrated).
        arms: The arms to calibrate, left first (empty when only the camera is).
        is_twin: Whether they are the twin's (no confirmation is asked).
        truth: The twin's true calibration (homography on the board's plane, the robots'
            bases), for the report; ``None`` on hardware.
    """

    camera: Any
    arms: tuple[Any, ...]
    is_twin: bool
    truth: Calibration | None = None


def open_devices(
    rig_cfg: RigConfig, board: Chessboard, part: Part, touch_noise: float, seed: int
) -> CalibrationDevices:
    """Build the camera and arms ``part`` needs from ``rig_cfg`` (nothing is connected).

    On the twin the camera renders ``board`` on the table (with 4x anti-aliasing: a real
    lens blurs the squares' edges, which sub-pixel corners need; an aliased render is 0.5 px
    off), and the arms' bases stand at :data:`~dlotk.hw.twin.TWIN_ARM_BASES`.

    Raises:
        DlotkError: A missing vendor SDK, an arm that is not a UR on a hardware rig.
    """
    want_camera, want_arms = part in ("all", "camera"), part in ("all", "arms")
    if rig_cfg.is_twin:
        env = rig_cfg.env()
        world = TwinWorld(env, rig_cfg.loop.frame_period)
        assert isinstance(rig_cfg.camera, SimCameraConfig)  # a twin rig has one
        camera = SimCamera(
            board_model(env, board),
            world.render_data,
            replace(rig_cfg.camera, multisamples=max(4, rig_cfg.camera.multisamples)),
            name="twin_overhead",
        )
        truth = camera.calibration(plane_height=board.height, arm_bases=np.array(TWIN_ARM_BASES))
        arms = twin_arms(rig_cfg, world, bases=TWIN_ARM_BASES, touch_noise=touch_noise, seed=seed)
        return CalibrationDevices(camera if want_camera else None, arms if want_arms else (), True, truth)
    assert isinstance(rig_cfg.camera, CameraConfig)  # a hardware rig file's [camera] table
    hw_camera = (
        make_camera(rig_cfg.camera_kind, "overhead", rig_cfg.camera)  # type: ignore[arg-type]
        if want_camera
        else None
    )
    # The rig file's base poses (usually zeros) are only used for table-frame poses in the
    # status lines; the fit reads the tool in the base frame. No command is streamed, so a
    # watchdog would stop the control script while the arm is free-driven.
    return CalibrationDevices(hw_camera, ur_arms(rig_cfg, watchdog=False) if want_arms else (), False)


# -- measuring ----------------------------------------------------------------------------------


def measure_board(camera: Any, board: Chessboard, frames: int, status: ProgressFn | None = None) -> BoardFit:
    """Read ``frames`` frames, find the board's corners in each, average them and fit the homography.

    Raises:
        HardwareError: The board is found in no frame, or the fit is degenerate; a camera
            that delivers no frame.
    """
    found: list[np.ndarray] = []
    image: np.ndarray | None = None
    for k in range(frames):
        frame = camera.read(timeout=2.0)
        try:
            found.append(find_chessboard(frame.image, board.pattern))
            image = frame.image
        except HardwareError:
            pass  # counted: a person's hand or a reflection may hide the board in one frame
        if status is not None:
            status(Progress(k + 1, frames, "board", {"found": len(found)}))
    if not found or image is None:
        cols, rows = board.pattern
        raise HardwareError(
            f"no chessboard with {cols}x{rows} inner corners in any of the {frames} frame(s); check "
            "board= (inner corners, one fewer than the squares each way), the lighting, and that the "
            "whole board is in view"
        )
    stack = np.stack(found)
    pixels = stack.mean(axis=0)
    jitter = float(np.sqrt(np.mean(np.sum(stack.var(axis=0), axis=1))))
    table = board.points()
    H, rms_px = fit_homography(pixels, table)
    off = np.linalg.norm(Calibration(H).pixel_to_table(pixels) - table, axis=1) * 1e3
    return BoardFit(
        homography=H,
        rms_px=rms_px,
        rms_mm=float(np.sqrt(np.mean(off**2))),
        max_mm=float(off.max()),
        pixels=pixels,
        jitter_px=jitter,
        frames_used=len(found),
        frames_read=frames,
        image=image,
    )


def touch_points(
    arm: Any,
    points: np.ndarray,
    prompter: Prompter,
    is_twin: bool,
    status: ProgressFn | None = None,
    echo: Callable[[str], Any] = print,
) -> np.ndarray:
    """Free-drive ``arm`` onto each table point and read the tool in its base frame: ``(n, 2)``.

    On hardware a person confirms (types ``yes``) before the arm goes into free-drive, then
    presses Enter with the tool on each point (``q`` stops); on the twin a scripted hand puts
    the tool on each point. Free-drive is left however this ends.

    Raises:
        PromptError: Not confirmed, stopped, or the input ended (free-drive was never entered,
            or has been left).
        HardwareError: The robot refused free-drive or gave no valid reading.
    """
    name = arm.name
    state = arm.status()
    echo(f"{name} arm: {state['model']}, {state['mode']}")
    confirm_motion(
        prompter,
        f"the {name} arm ({state['model']}) goes into free-drive: it can be moved by hand, and "
        "holds its pose only while it is held; keep clear of the other arm",
        is_twin,
    )
    readings = []
    arm.teach_mode(True)
    try:
        for k, (x, y) in enumerate(points):
            if is_twin:
                arm.free_drive((x, y))
            else:
                answer = prompter.ask(
                    f"{name} arm, point {k + 1}/{len(points)}: free-drive the tool onto the mark at "
                    f"table (x, y) = ({x:+.3f}, {y:+.3f}) m, then press Enter (q stops)"
                )
                if answer.strip().lower() == "q":
                    raise PromptError(
                        f"stopped at the {name} arm's point {k + 1}/{len(points)}; nothing was written"
                    )
            readings.append(np.asarray(arm.tool_point_in_base(), dtype=np.float64).reshape(2))
            if status is not None:
                status(Progress(k + 1, len(points), name))
    finally:
        _leave_teach_mode(arm, echo)
    return np.array(readings)


def _leave_teach_mode(arm: Any, echo: Callable[[str], Any]) -> None:
    try:
        arm.teach_mode(False)
    except HardwareError as exc:
        # The arm's disconnect tries again; say so rather than hide the first error.
        echo(f"warning: {exc}; end free-drive on the teach pendant if the arm is still free")


def fit_base(arm: str, table_points: np.ndarray, base_points: np.ndarray) -> BaseFit:
    """The base pose of ``arm`` from its marks and readings, with each point's residual."""
    pose, _ = fit_rigid_2d(table_points, base_points)
    resid = np.linalg.norm(base_to_table(pose, base_points) - table_points, axis=1) * 1e3
    return BaseFit(arm, pose, table_points, base_points, resid)


# -- the command --------------------------------------------------------------------------------


def calibrate_rig(
    config: CalibrateConfig,
    prompter: Prompter,
    status: ProgressFn | None = None,
    echo: Callable[[str], Any] = print,
    devices: CalibrationDevices | None = None,
) -> CalibrateReport:
    """Calibrate the rig (see the module docstring) and write the calibration and its report.

    Args:
        config: What to calibrate and how.
        prompter: Who confirms and presses Enter (unused on the twin).
        status: Progress: ``phase="board"`` per frame, then the arm's name per touched point.
        echo: Status lines.
        devices: The devices to read (tests); built from the rig by default.

    Raises:
        DlotkError: Bad input (rig file, points file, an existing output without ``force``,
            a hardware rig without ``plane_height``), a device that cannot be reached, a
            refused confirmation, or a fit above its threshold; checked before anything is
            written, and nothing is written.
    """
    rig_cfg = (
        sim_twin_config() if config.rig == SIM_TWIN else load_rig_config(config.rig, need_calibration=False)
    )
    path = config.calibration or rig_cfg.calibration
    if path is None:  # a twin rig file, which needs no calibration to run
        raise ValueError(f"rig={config.rig} names no calibration file: give calibration=PATH for it")
    paths = report_paths(Path(path))
    _claim(paths, config.force)
    prior = _prior(paths[-1], config.only)
    if not rig_cfg.is_twin and config.touch_noise is not None:
        raise ValueError(
            f"touch_noise={config.touch_noise} is the twin's touch error: it works only with rig={SIM_TWIN}"
        )
    height = config.plane_height
    if height is None and config.only != "arms":
        if not rig_cfg.is_twin:
            raise ValueError(
                "plane_height=HEIGHT is needed on a hardware rig: the height (m) of the board's top face, "
                "raised to the markers' top faces"
            )
        height = marker_height(rig_cfg.env().material)
    board = Chessboard(
        config.pattern, config.square, config.board_origin, config.chessboard_yaw, height or 0.0
    )
    points = default_points(rig_cfg)
    if config.points is not None and config.only != "camera":
        points = load_points(config.points)
    noise = DEFAULT_TOUCH_NOISE if config.touch_noise is None else config.touch_noise
    devices = devices or open_devices(rig_cfg, board, config.only, noise, config.seed)

    fit: BoardFit | None = None
    if devices.camera is not None:
        if sum(board.pattern) % 2 == 0:
            echo(
                f"note: a {config.board} board looks the same both ways round (odd by odd or even by even "
                "inner corners); its first corner is taken at the end nearer the image's top-left"
            )
        echo(
            f"camera: reading {config.frames} frame(s) of the {board.describe()} at {_xy(board.first_corner)}"
        )
        with devices.camera:
            fit = measure_board(devices.camera, board, config.frames, status)
        echo(
            f"camera: {fit.rms_px:.3f} px RMS, {fit.rms_mm:.2f} mm RMS on the table (worst corner "
            f"{fit.max_mm:.2f} mm), board found in {fit.frames_used}/{fit.frames_read} frames"
        )
        cover = board_coverage(board, rig_cfg)
        if cover < MIN_COVERAGE:
            echo(
                f"note: the board's corners cover {cover:.0%} of the workspace boxes' extent; the homography "
                "is extrapolated beyond them (a bigger board, or one nearer the middle, does better)"
            )
        if fit.rms_px > config.max_rms_px:
            raise HardwareError(
                f"the board's corners fit the homography to {fit.rms_px:.2f} px RMS ({fit.rms_mm:.1f} mm), "
                f"above max_rms_px={config.max_rms_px:g}; check square= and board=, that the board is flat "
                "and in focus; nothing was written"
            )
    bases: list[BaseFit] = []
    if devices.arms:
        echo("touch points (mark them on the table; table frame, m):")
        for arm in devices.arms:
            echo(f"  {arm.name}: " + ", ".join(f"{k + 1} {_xy(p)}" for k, p in enumerate(points[arm.name])))
    for arm in devices.arms:
        with arm:
            readings = touch_points(arm, points[arm.name], prompter, devices.is_twin, status, echo)
        bf = fit_base(arm.name, points[arm.name], readings)
        worst = int(np.argmax(bf.residuals_mm))
        echo(
            f"{arm.name} arm: base at {_pose(bf.pose)}; residual {bf.rms_mm:.2f} mm RMS, worst "
            f"{bf.residuals_mm[worst]:.2f} mm (point {worst + 1})"
        )
        if bf.residuals_mm[worst] > config.max_residual_mm:
            raise HardwareError(
                f"{arm.name} arm: point {worst + 1} is {bf.residuals_mm[worst]:.1f} mm off the fitted base pose "
                f"(RMS {bf.rms_mm:.1f} mm), above max_residual_mm={config.max_residual_mm:g}; touch the points "
                "again, in the listed order, with the tool tip on each mark; nothing was written"
            )
        bases.append(bf)

    calibration = _combine(rig_cfg, board, fit, bases, prior)
    record = _record(config, rig_cfg, board, fit, bases, calibration, devices.truth, paths[-1])
    markdown = _markdown(record)
    written = [
        write_atomic(paths[0], markdown.encode()),
        write_atomic(paths[1], (json.dumps(record, indent=1) + "\n").encode()),
    ]
    if fit is not None:
        png = cv2.imencode(".png", overlay(fit, calibration, board, rig_cfg, bases))[1].tobytes()
        written.append(write_atomic(paths[2], png))
    # The calibration last: a run that stops before it leaves no new calibration at all.
    written.append(calibration.save(paths[-1]))
    return CalibrateReport(calibration, paths[-1], fit, bases, record, markdown, written)


def _claim(paths: Sequence[Path], force: bool) -> None:
    """Refuse to write over any existing output unless ``force``; create the folder when all is well."""
    for p in paths:
        check_parents(p, "calibration")
        if p.is_dir():
            raise DlotkError(f"calibration={paths[-1]}: {p} is a folder; give another calibration path")
        if p.exists() and not force:
            raise DlotkError(f"calibration={paths[-1]}: {p} exists; add force=True to replace it")
    paths[-1].parent.mkdir(parents=True, exist_ok=True)


def _prior(path: Path, only: Part) -> Calibration | None:
    """The existing calibration whose other part ``only`` keeps (``None`` with ``only="all"``)."""
    if only == "all":
        return None
    if not path.exists():
        raise DlotkError(
            f"only={only} keeps the {'arms' if only == 'camera' else 'camera'} from the existing calibration "
            f"{path}, which does not exist; calibrate with only=all first"
        )
    return Calibration.load(path)


def _combine(
    rig_cfg: RigConfig,
    board: Chessboard,
    fit: BoardFit | None,
    bases: list[BaseFit],
    prior: Calibration | None,
) -> Calibration:
    today = time.strftime("%Y-%m-%d")
    if fit is not None:
        camera = f"{board.describe()}, {fit.frames_used} frame(s), {fit.rms_px:.2f} px"
        rms: float | None
        H, height, rms = fit.homography, board.height, fit.rms_px
        size: tuple[int, int] | None = (int(fit.image.shape[1]), int(fit.image.shape[0]))
    else:
        assert prior is not None  # only="arms" keeps the camera part
        camera = f"camera kept from: {prior.source or 'the earlier calibration'}"
        H, height, rms, size = prior.homography, prior.plane_height, prior.rms_px, prior.image_size
    if bases:
        arm_bases = np.stack([b.pose for b in bases])
        arms = "bases from " + "+".join(str(len(b.table_points)) for b in bases) + " touched points"
    else:
        assert prior is not None  # only="camera" keeps the arms part
        arm_bases, arms = prior.arm_bases, "bases kept from the earlier calibration"
    return Calibration(
        homography=H,
        plane_height=height,
        arm_bases=arm_bases,
        image_size=size,
        rms_px=rms,
        source=f"dlotk rig calibrate on {rig_cfg.name}, {today}: {camera}; {arms}",
    )


def _xy(p: Sequence[float] | np.ndarray) -> str:
    return f"({float(p[0]):+.3f}, {float(p[1]):+.3f}) m"


def _pose(p: np.ndarray) -> str:
    return f"({p[0]:+.4f}, {p[1]:+.4f}) m, yaw {math.degrees(p[2]):+.2f} deg"


def _yaw_error_deg(a: float, b: float) -> float:
    return abs(math.degrees((a - b + math.pi) % (2 * math.pi) - math.pi))


def board_coverage(board: Chessboard, rig_cfg: RigConfig) -> float:
    """The area of the board's corners' hull over that of the rectangle spanning both workspace boxes."""
    hull = cv2.convexHull(board.points().astype(np.float32))
    xs = [v for a in rig_cfg.arms for v in a.box.x]
    ys = [v for a in rig_cfg.arms for v in a.box.y]
    return float(cv2.contourArea(hull)) / ((max(xs) - min(xs)) * (max(ys) - min(ys)))


def box_grid(box: WorkspaceBox, n: int = 9) -> np.ndarray:
    """``(n * n, 2)`` table points spanning ``box``'s x and y ranges."""
    gx, gy = np.meshgrid(np.linspace(*box.x, n), np.linspace(*box.y, n))
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def workspace_grid(rig_cfg: RigConfig, n: int = 9) -> np.ndarray:
    """``(n * n, 2)`` table points spanning both arms' boxes (where the tracker must be right)."""
    xs = [v for a in rig_cfg.arms for v in a.box.x]
    ys = [v for a in rig_cfg.arms for v in a.box.y]
    return box_grid(WorkspaceBox(x=(min(xs), max(xs)), y=(min(ys), max(ys))), n)


def _record(
    config: CalibrateConfig,
    rig_cfg: RigConfig,
    board: Chessboard,
    fit: BoardFit | None,
    bases: list[BaseFit],
    calibration: Calibration,
    truth: Calibration | None,
    path: Path,
) -> dict[str, Any]:
    """The JSON report: settings, the fits and their residuals, the thresholds, the twin's truth."""
    record: dict[str, Any] = {
        "command": config.command,
        "rig": rig_cfg.name,
        "calibration": str(path),
        "only": config.only,
        "thresholds": {"max_rms_px": config.max_rms_px, "max_residual_mm": config.max_residual_mm},
    }
    if fit is not None:
        record["camera"] = {
            "board": {
                "inner_corners": list(board.pattern),
                "square_m": board.square,
                "first_corner_m": list(board.first_corner),
                "yaw_deg": config.board_yaw,
                "plane_height_m": board.height,
            },
            "frames_read": fit.frames_read,
            "frames_used": fit.frames_used,
            "rms_px": round(fit.rms_px, 4),
            "rms_mm": round(fit.rms_mm, 4),
            "max_mm": round(fit.max_mm, 4),
            "jitter_px": round(fit.jitter_px, 4),
            "workspace_covered": round(board_coverage(board, rig_cfg), 4),
            "image_size": list(calibration.image_size or ()),
        }
    record["arms"] = {
        b.arm: {
            "base_pose": [round(float(v), 6) for v in b.pose],
            "yaw_deg": round(math.degrees(float(b.pose[2])), 4),
            "rms_mm": round(b.rms_mm, 4),
            "max_mm": round(float(b.residuals_mm.max()), 4),
            "points": [
                {
                    "table_m": [float(t[0]), float(t[1])],
                    "base_m": [float(r[0]), float(r[1])],
                    "residual_mm": round(float(e), 4),
                }
                for t, r, e in zip(b.table_points, b.base_points, b.residuals_mm, strict=True)
            ],
        }
        for b in bases
    }
    if truth is not None:
        twin: dict[str, Any] = {
            "touch_noise_m": DEFAULT_TOUCH_NOISE if config.touch_noise is None else config.touch_noise
        }
        if fit is not None:
            grid = workspace_grid(rig_cfg)
            err = np.linalg.norm(calibration.pixel_to_table(truth.table_to_pixel(grid)) - grid, axis=1) * 1e3
            twin["homography_workspace_max_mm"] = round(float(err.max()), 4)
            twin["homography_workspace_rms_mm"] = round(float(np.sqrt(np.mean(err**2))), 4)
        for b in bases:
            i = ARMS.index(b.arm)
            # Where it matters: how far the fitted base puts the points of the arm's own box
            # (the base's origin, 0.5 m and more away, is off by the yaw error times that lever).
            box = box_grid(rig_cfg.arms[i].box)
            moved = base_to_table(b.pose, table_to_base(truth.arm_bases[i], box)) - box
            twin[f"{b.arm}_box_error_max_mm"] = round(float(np.linalg.norm(moved, axis=1).max()) * 1e3, 4)
            twin[f"{b.arm}_base_true"] = [round(float(v), 6) for v in truth.arm_bases[i]]
            twin[f"{b.arm}_base_error_mm"] = round(
                float(np.linalg.norm(b.pose[:2] - truth.arm_bases[i, :2])) * 1e3, 4
            )
            twin[f"{b.arm}_base_error_deg"] = round(
                _yaw_error_deg(float(b.pose[2]), float(truth.arm_bases[i, 2])), 4
            )
        record["twin"] = twin
    record.update(provenance())
    return record


def _markdown(record: dict[str, Any]) -> str:
    lines = [
        f"# Calibration of {record['rig']}",
        "",
        f"`{record['command']}` wrote `{record['calibration']}`.",
        "",
    ]
    th = record["thresholds"]
    if "camera" in record:
        cam = record["camera"]
        b = cam["board"]
        lines += [
            "## Camera",
            "",
            f"Chessboard {b['inner_corners'][0]}x{b['inner_corners'][1]} inner corners, {b['square_m'] * 1000:g} mm "
            f"squares, first corner at ({b['first_corner_m'][0]:+.3f}, {b['first_corner_m'][1]:+.3f}) m, rows at "
            f"{b['yaw_deg']:g} deg, top face {b['plane_height_m'] * 1000:.1f} mm above the table; found in "
            f"{cam['frames_used']}/{cam['frames_read']} frames; its corners cover "
            f"{cam['workspace_covered']:.0%} of the workspace boxes' extent.",
            "",
            "| reprojection RMS (px) | on the table, RMS (mm) | worst corner (mm) | corner jitter (px) | limit (px) |",
            "| --- | --- | --- | --- | --- |",
            f"| {cam['rms_px']:.3f} | {cam['rms_mm']:.3f} | {cam['max_mm']:.3f} | {cam['jitter_px']:.3f} | {th['max_rms_px']:g} |",
            "",
        ]
    for arm, a in record["arms"].items():
        x, y, _ = a["base_pose"]
        lines += [
            f"## {arm.capitalize()} arm",
            "",
            f"Base at ({x:+.4f}, {y:+.4f}) m, yaw {a['yaw_deg']:+.3f} deg; residual {a['rms_mm']:.2f} mm RMS, "
            f"worst {a['max_mm']:.2f} mm (limit {th['max_residual_mm']:g} mm).",
            "",
            "| point | table x (m) | table y (m) | base x (m) | base y (m) | residual (mm) |",
            "| --- | --- | --- | --- | --- | --- |",
            *(
                f"| {k + 1} | {p['table_m'][0]:+.4f} | {p['table_m'][1]:+.4f} | {p['base_m'][0]:+.4f} | "
                f"{p['base_m'][1]:+.4f} | {p['residual_mm']:.2f} |"
                for k, p in enumerate(a["points"])
            ),
            "",
        ]
    if "twin" in record:
        t = record["twin"]
        lines += ["## Against the twin's truth", ""]
        if "homography_workspace_max_mm" in t:
            lines.append(
                f"- homography over both workspace boxes: {t['homography_workspace_max_mm']:.3f} mm worst, "
                f"{t['homography_workspace_rms_mm']:.3f} mm RMS"
            )
        for arm in ARMS:
            if f"{arm}_base_error_mm" in t:
                lines.append(
                    f"- {arm} base: {t[f'{arm}_base_error_mm']:.3f} mm and {t[f'{arm}_base_error_deg']:.3f} deg off "
                    f"the true {t[f'{arm}_base_true']}, which puts its box's points up to "
                    f"{t[f'{arm}_box_error_max_mm']:.3f} mm off (touch noise {t['touch_noise_m'] * 1000:g} mm)"
                )
        lines.append("")
    return "\n".join(lines)


# -- the overlay --------------------------------------------------------------------------------


def overlay(
    fit: BoardFit, calibration: Calibration, board: Chessboard, rig_cfg: RigConfig, bases: Sequence[BaseFit]
) -> np.ndarray:
    """The camera frame with what a person checks drawn on it (BGR).

    Green circles: the corners found; red crosses: the known corners mapped into the image by
    the fitted homography (on top of the circles when the fit is good); the table axes from
    the origin (x red, y green, 0.1 m); each arm's workspace box (blue); the touched marks
    (yellow) and, when the bases were fitted, each reading mapped onto the table, its residual
    drawn 20 times longer (magenta).
    """
    img = fit.image.copy()
    aa = cv2.LINE_AA

    def at(points: np.ndarray) -> list[tuple[int, int]]:
        """Table points -> integer pixels, as OpenCV's drawing calls take them."""
        q = calibration.table_to_pixel(np.asarray(points, dtype=np.float64).reshape(-1, 2))
        return [(round(float(u)), round(float(v))) for u, v in q]

    def label(text: str, where: tuple[int, int], colour: tuple[int, int, int], scale: float = 0.45) -> None:
        cv2.putText(img, text, where, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, aa)

    for u, v in fit.pixels:
        cv2.circle(img, (round(float(u)), round(float(v))), 5, (0, 200, 0), 1, aa)
    for p in at(board.points()):
        cv2.drawMarker(img, p, (0, 0, 255), cv2.MARKER_CROSS, 7, 1, aa)
    for spec, name in zip(rig_cfg.arms, ARMS, strict=True):
        (x0, x1), (y0, y1) = spec.box.x, spec.box.y
        corners = at(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
        cv2.polylines(img, [np.array(corners, dtype=np.int32)], True, (255, 120, 0), 1, aa)
        label(name, (corners[3][0] + 3, corners[3][1] + 14), (255, 120, 0))
    origin, ex, ey = at(np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]]))
    for end, colour, axis in ((ex, (0, 0, 255), "x"), (ey, (0, 160, 0), "y")):
        cv2.arrowedLine(img, origin, end, colour, 2, aa, tipLength=0.15)
        label(axis, (end[0] + 4, end[1] - 4), colour, 0.5)
    for b in bases:
        reached = base_to_table(b.pose, b.base_points)
        marks = at(b.table_points)
        for m, g in zip(marks, at(b.table_points + 20.0 * (reached - b.table_points)), strict=True):
            cv2.circle(img, m, 4, (0, 220, 255), 1, aa)
            cv2.line(img, m, g, (255, 0, 255), 1, aa)
    text = f"homography {fit.rms_px:.2f} px / {fit.rms_mm:.2f} mm RMS"
    text += "".join(f"; {b.arm} base worst {b.residuals_mm.max():.1f} mm" for b in bases)
    legend = "green o: corners found   red +: corners the fit puts back   yellow o: touch marks"
    legend += "   magenta: residual x20" if bases else ""
    h, w = img.shape[:2]
    # Dark strips, so that the text reads on a white table as on a dark one.
    cv2.rectangle(img, (0, 0), (w, 24), (40, 40, 40), -1)
    cv2.rectangle(img, (0, h - 20), (w, h), (40, 40, 40), -1)
    label(text, (8, 17), (255, 255, 255))
    label(legend, (8, h - 6), (255, 255, 255), 0.35)
    return img
