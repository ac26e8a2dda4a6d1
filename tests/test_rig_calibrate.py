"""``dlotk rig calibrate``: on the twin end to end (truth recovered), refusals, and the hardware path on fakes.

The twin renders a chessboard on its table and its robots stand where the example rig's do
(TWIN_ARM_BASES, not zero), so a calibration that ignored the bases or the board's pose
would be centimetres off. The hardware path runs the UR driver on the RTDE fakes of
test_hw_drivers (every call recorded) with the twin's rendered board as the overhead camera.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import sys
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
from helpers import command_options, invoke, one_line_error
from test_hw_drivers import FakeControl, FakeReceive, FakeRobot

from dlotk.hw.calibrate import (
    CalibrateConfig,
    CalibrationDevices,
    box_grid,
    calibrate_rig,
    default_points,
    open_devices,
    report_paths,
    workspace_grid,
)
from dlotk.hw.calibration import Calibration, Chessboard, base_to_table, table_to_base
from dlotk.hw.config import load_rig_config
from dlotk.hw.prompt import PromptError, ScriptedPrompter, TerminalPrompter, choose, confirm_motion
from dlotk.hw.session import sim_twin_config
from dlotk.hw.sim_camera import SimCamera, SimCameraConfig
from dlotk.hw.twin import TWIN_ARM_BASES, TwinWorld, board_model
from dlotk.hw.ur import URArm, table_to_tcp_pose
from dlotk.sim.model import MaterialParams, build_model, marker_height

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "datasets" / "rigs" / "example.toml"

HOMOGRAPHY_MM = 1.0
"""Tolerance (mm) of the twin's fitted homography against its camera model, anywhere in the two
workspace boxes: the board's corners are found to about 0.1 px (0.2 mm) and the fit extrapolates
from a 0.32 x 0.2 m board to the 0.8 x 0.4 m workspace (0.25 mm measured at the defaults)."""

BOX_MM, BASE_DEG, BASE_MM = 1.5, 0.4, 3.0
"""Tolerances of a base pose fitted to 4 touches with 0.5 mm of noise each way, about 4
standard errors each: where the fitted base puts the points of the arm's own box (1.5 mm; the
centroid is good to 0.25 mm per axis and the yaw to 0.09 degrees, 0.3 mm at the box's far
corner); the yaw (0.4 degrees); the base's origin (3 mm: 0.5 m from the points, the yaw error
moves it 0.8 mm per standard error). Measured: 0.3-0.5 mm at the origin, 0.01-0.06 degrees."""


def _twin_truth() -> Calibration:
    """The twin camera's exact homography on the markers' plane (the chessboard's)."""
    model = build_model()
    data = mujoco.MjData(model)
    return SimCamera(model, lambda: data).calibration(plane_height=marker_height(MaterialParams()))


def _homography_error_mm(fitted: Calibration, truth: Calibration) -> float:
    grid = workspace_grid(sim_twin_config())
    return float(np.abs(fitted.pixel_to_table(truth.table_to_pixel(grid)) - grid).max() * 1e3)


def _base_errors(arm: int, fitted: np.ndarray) -> tuple[float, float, float]:
    """How far a fitted base is from the twin's true one: (its box's points, mm; yaw, degrees; origin, mm)."""
    true = np.array(TWIN_ARM_BASES[arm])
    box = box_grid(sim_twin_config().arms[arm].box)
    moved = np.linalg.norm(base_to_table(fitted, table_to_base(true, box)) - box, axis=1).max()
    dyaw = (fitted[2] - true[2] + math.pi) % (2 * math.pi) - math.pi
    return float(moved * 1e3), abs(math.degrees(dyaw)), float(np.linalg.norm(fitted[:2] - true[:2]) * 1e3)


def _calibrate(*args: str) -> Any:
    return invoke("rig", "calibrate", *args, "--quiet")


# -- the twin, end to end -------------------------------------------------------------------------


def test_twin_calibration_recovers_the_true_homography_and_bases(tmp_path: Path) -> None:
    out = tmp_path / "twin_calibration.json"
    result = _calibrate("--rig", "sim-twin", "-o", str(out))
    assert result.exit_code == 0, result.output
    cal = Calibration.load(out)
    assert cal.plane_height == pytest.approx(marker_height(MaterialParams()))
    assert cal.image_size == (640, 480) and 0 < (cal.rms_px or 0) < 0.3
    assert _homography_error_mm(cal, _twin_truth()) < HOMOGRAPHY_MM
    for i in (0, 1):
        box_mm, deg, origin_mm = _base_errors(i, cal.arm_bases[i])
        assert box_mm < BOX_MM and deg < BASE_DEG and origin_mm < BASE_MM, (i, box_mm, deg, origin_mm)
    # The report beside it: residuals per point, the twin's comparison, a PNG to look at.
    md, js, png, _ = report_paths(out)
    record = json.loads(js.read_text())
    assert [len(record["arms"][a]["points"]) for a in ("left", "right")] == [4, 4]
    assert record["twin"]["left_box_error_max_mm"] == pytest.approx(
        _base_errors(0, cal.arm_bases[0])[0], abs=1e-3
    )
    assert all(0 <= p["residual_mm"] < 3 for a in record["arms"].values() for p in a["points"])
    assert record["twin"]["homography_workspace_max_mm"] < HOMOGRAPHY_MM
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| point | table x (m)" in md.read_text() and "Against the twin's truth" in result.output
    assert f"wrote {md}" in result.output


def test_a_twin_rig_file_calibrates_like_sim_twin(tmp_path: Path) -> None:
    out = tmp_path / "cal.json"
    result = _calibrate("--rig", str(REPO / "datasets" / "rigs" / "twin.toml"), "-o", str(out))
    assert result.exit_code == 0, result.output
    cal = Calibration.load(out)
    assert _homography_error_mm(cal, _twin_truth()) < HOMOGRAPHY_MM
    for i in (0, 1):
        box_mm, deg, origin_mm = _base_errors(i, cal.arm_bases[i])
        assert box_mm < BOX_MM and deg < BASE_DEG and origin_mm < BASE_MM, (i, box_mm, deg, origin_mm)


def test_twin_board_pose_options_and_noiseless_touches(tmp_path: Path) -> None:
    # A board turned by 120 degrees (past the point where "nearer the top-left" would pick the
    # wrong end), other squares; touches without noise fit the bases exactly.
    out = tmp_path / "cal.json"
    result = _calibrate(
        "--rig", "sim-twin", "-o", str(out), "--board", "8x5", "--square", "0.05",
        "--board-origin", "0.02,-0.2", "--board-yaw", "120", "--frames", "2", "--touch-noise", "0",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    cal = Calibration.load(out)
    assert _homography_error_mm(cal, _twin_truth()) < HOMOGRAPHY_MM
    np.testing.assert_allclose(cal.arm_bases, np.array(TWIN_ARM_BASES), atol=1e-9)
    record = json.loads(report_paths(out)[1].read_text())
    assert record["camera"]["board"]["first_corner_m"] == [0.02, -0.2]
    assert record["camera"]["frames_used"] == 2
    assert "both ways round" not in result.output and "extrapolated" not in result.output
    # A small board off to one side is extrapolated further, and the command says so.
    small = tmp_path / "small.json"
    result = _calibrate(
        "--rig", "sim-twin", "-o", str(small), "--board", "8x5", "--square", "0.035", "--board-origin", "0.12,0.05",
    )  # fmt: skip
    assert result.exit_code == 0 and "cover 11% of the workspace" in result.output, result.output
    assert _homography_error_mm(Calibration.load(small), _twin_truth()) < 5.0


def test_points_file_and_one_part_at_a_time(tmp_path: Path) -> None:
    points = tmp_path / "points.csv"
    points.write_text(
        "arm,x,y\n# three marks per arm, on the boxes' edges\n"
        "left,-0.35,-0.15\nleft,-0.10,-0.15\nleft,-0.20,0.15\n\n"
        "right,0.10,0.0\nright,0.35,-0.15\nright,0.35,0.15\n"
    )
    out = tmp_path / "cal.json"
    result = _calibrate("--rig", "sim-twin", "-o", str(out), "--points", str(points), "--seed", "3")
    assert result.exit_code == 0, result.output
    first = Calibration.load(out)
    record = json.loads(report_paths(out)[1].read_text())
    assert [p["table_m"] for p in record["arms"]["right"]["points"]] == [
        [0.1, 0.0],
        [0.35, -0.15],
        [0.35, 0.15],
    ]
    for i in (0, 1):
        box_mm, deg, _ = _base_errors(i, first.arm_bases[i])
        assert box_mm < 2 * BOX_MM and deg < 2 * BASE_DEG  # three points: wider errors
    # The camera again, the bases kept; then the bases again (another seed), the camera kept.
    result = _calibrate(
        "--rig", "sim-twin", "-o", str(out), "--only", "camera", "--square", "0.03", "--force"
    )
    assert result.exit_code == 0, result.output
    camera = Calibration.load(out)
    np.testing.assert_array_equal(camera.arm_bases, first.arm_bases)
    assert not np.array_equal(camera.homography, first.homography)
    assert "bases kept" in camera.source and "30 mm" in camera.source
    assert "left" not in json.loads(report_paths(out)[1].read_text())["arms"]
    result = _calibrate("--rig", "sim-twin", "-o", str(out), "--only", "arms", "--seed", "9", "--force")
    assert result.exit_code == 0, result.output
    arms = Calibration.load(out)
    np.testing.assert_array_equal(arms.homography, camera.homography)
    assert not np.array_equal(arms.arm_bases, camera.arm_bases)
    assert "camera" not in json.loads(report_paths(out)[1].read_text())


# -- refusals: one line, nothing written ----------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--board", "9-6"], "--board '9-6' must be COLSxROWS"),
        (["--board", "6x6"], "cols != rows"),
        (["--board-origin", "2,2"], "no chessboard with 9x6 inner corners in any of the 5 frame(s)"),
        (["--board-origin", "0.1"], "--board-origin '0.1' must be X,Y"),
        (["--square", "0"], "--square 0.0 is out of range"),
        (["--frames", "0"], "--frames 0 is out of range"),
        (["--max-rms-px", "0.05"], "above --max-rms-px 0.05"),
        (["--max-residual-mm", "0.2"], "above --max-residual-mm 0.2"),
        (["--touch-noise", "0.004", "--max-residual-mm", "2"], "above --max-residual-mm 2"),
        (["--only", "camera"], "add --force to say so"),
        (["--only", "arms", "--force"], "which does not exist; calibrate with --only all first"),
    ],
)
def test_bad_input_and_bad_fits_are_refused_in_one_line(tmp_path: Path, args: list[str], needle: str) -> None:
    out = tmp_path / "cal.json"
    result = _calibrate("--rig", "sim-twin", "-o", str(out), *args)
    one_line_error(result, needle)
    assert not any(p.exists() for p in report_paths(out))


def test_sim_twin_needs_a_calibration_path() -> None:
    one_line_error(_calibrate("--rig", "sim-twin"), "give --calibration PATH", alone=True)


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        (
            "left,-0.3,nan\nleft,-0.1,0\nleft,-0.2,0.1\nright,0.1,0\nright,0.3,0\nright,0.2,0.1\n",
            "line 1: x and y must be finite",
        ),
        (
            "left,-0.3,0\nleft,-0.1,0\nright,0.1,0\nright,0.3,0\nright,0.2,0.1\n",
            "the left arm has 2 point(s)",
        ),
        ("left,-0.3,0\nleft,-0.3,0\nleft,-0.3,0\nright,0.1,0\nright,0.3,0\nright,0.2,0.1\n", "(1 distinct)"),
        ("middle,0,0\n", "line 1 is 'middle,0,0'; each line is arm,x,y"),
        ("left,a,0\n", "line 1: x and y must be numbers"),
    ],
)
def test_bad_points_files_are_refused_in_one_line(tmp_path: Path, body: str, needle: str) -> None:
    points = tmp_path / "points.csv"
    points.write_text(body)
    out = tmp_path / "cal.json"
    result = _calibrate("--rig", "sim-twin", "-o", str(out), "--points", str(points))
    one_line_error(result, needle, alone=True)
    assert not out.exists()
    one_line_error(
        _calibrate("--rig", "sim-twin", "-o", str(out), "--points", str(tmp_path / "none.csv")),
        "no such file",
    )


def test_an_existing_calibration_is_kept_without_force(tmp_path: Path) -> None:
    out = tmp_path / "runs" / "cal.json"  # the folder is made
    assert _calibrate("--rig", "sim-twin", "-o", str(out), "--touch-noise", "0").exit_code == 0
    before = {p: p.read_bytes() for p in report_paths(out)}
    one_line_error(
        _calibrate("--rig", "sim-twin", "-o", str(out)), "exists; add --force to replace it", alone=True
    )
    assert {p: p.read_bytes() for p in report_paths(out)} == before
    # A lone report file left behind counts too: nothing of a calibration is overwritten silently.
    other = tmp_path / "other.json"
    report_paths(other)[2].write_bytes(b"mine")
    one_line_error(_calibrate("--rig", "sim-twin", "-o", str(other)), "other_overlay.png exists")
    assert not other.exists()
    # A refused fit with --force leaves the old files as they were.
    one_line_error(
        _calibrate("--rig", "sim-twin", "-o", str(out), "--force", "--max-rms-px", "0.01"), "above"
    )
    assert {p: p.read_bytes() for p in report_paths(out)} == before
    assert _calibrate("--rig", "sim-twin", "-o", str(out), "--force").exit_code == 0
    assert report_paths(out)[-1].read_bytes() != before[out]


# -- hardware rig files ----------------------------------------------------------------------------


@pytest.fixture
def lab(tmp_path: Path) -> Path:
    """The example rig file, copied, naming a calibration that does not exist yet."""
    text = EXAMPLE.read_text().replace(
        'calibration = "example_calibration.json"', 'calibration = "lab_calibration.json"'
    )
    path = tmp_path / "lab.toml"
    path.write_text(text)
    return path


def test_a_rig_file_is_checked_before_its_calibration_exists(lab: Path) -> None:
    # The calibration it names need not exist (this command writes it); every other field is checked.
    lab.write_text(lab.read_text().replace("max_speed = 0.05", "max_speed = 2.0", 1))
    one_line_error(_calibrate("--rig", str(lab), "--plane-height", "0.012"), "lab.toml: arms.left: max_speed")
    one_line_error(_calibrate("--rig", str(lab.parent / "missing.toml")), "no such rig file")


def test_free_drive_arms_are_built_without_the_watchdog(lab: Path) -> None:
    # Calibrating streams no command: a watchdog would stop the script under the person's hand.
    lab.write_text(lab.read_text().replace("# watchdog_hz = 10.0", "watchdog_hz = 10.0", 1))
    rig_cfg = load_rig_config(lab, need_calibration=False)
    assert rig_cfg.arms[0].ur is not None and rig_cfg.arms[0].ur.watchdog_hz == 10.0
    devices = open_devices(rig_cfg, Chessboard(), "arms", 0.0, 0)
    assert devices.camera is None and not devices.is_twin
    assert [a.config.watchdog_hz for a in devices.arms] == [None, None]
    assert [a.config.host for a in devices.arms] == ["192.168.1.101", "192.168.1.102"]


def test_hardware_rig_refusals_before_any_device(lab: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    one_line_error(_calibrate("--rig", str(lab)), "--plane-height HEIGHT is needed on a hardware rig")
    one_line_error(
        _calibrate("--rig", str(lab), "--plane-height", "0.012", "--touch-noise", "0.001"),
        "--touch-noise 0.001 is the twin's touch error",
    )
    # The RealSense SDK missing: one line naming the extra, nothing written.
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    result = _calibrate("--rig", str(lab), "--plane-height", "0.012")
    one_line_error(result, "needs the Python module 'pyrealsense2'")
    assert "dlotk[hardware]" in result.output
    # ur_rtde missing, calibrating the arms only (the camera's part kept from the file).
    shutil.copy(EXAMPLE.parent / "example_calibration.json", lab.parent / "lab_calibration.json")
    before = (lab.parent / "lab_calibration.json").read_bytes()
    monkeypatch.setitem(sys.modules, "rtde_control", None)
    result = _calibrate("--rig", str(lab), "--only", "arms", "--force")
    one_line_error(result, "the UR driver needs the Python module 'rtde_control'")
    assert (lab.parent / "lab_calibration.json").read_bytes() == before
    assert not report_paths(lab.parent / "lab_calibration.json")[0].exists()


LEFT_TRUE = np.array([-0.74, 0.02, 0.05])
RIGHT_TRUE = np.array([0.76, -0.01, math.pi - 0.03])
MARK = re.compile(r"table \(x, y\) = \(([-+.\d]+), ([-+.\d]+)\) m")


class Hand:
    """A person at the rig: moves the named fake robot's tool onto each mark the prompt names."""

    def __init__(self, robots: dict[str, tuple[FakeRobot, np.ndarray]]) -> None:
        self.robots = robots
        self.interrupt_at: int | None = None

    def __call__(self, message: str, n: int) -> None:
        if n == self.interrupt_at:
            raise KeyboardInterrupt
        found = MARK.search(message)
        if found is None:
            return
        robot, base = self.robots[message.split(" arm")[0]]
        x, y = table_to_base(base, np.array([float(found.group(1)), float(found.group(2))]))
        robot.tcp = [x, y, 0.02, math.pi, 0.0, 0.0]


def _fake_hardware(
    lab: Path, prompts: list[str]
) -> tuple[CalibrateConfig, CalibrationDevices, ScriptedPrompter, Hand, list[FakeRobot]]:
    """The lab rig's UR arms on RTDE fakes, its camera the twin's rendered board; a scripted person."""
    rig_cfg = load_rig_config(lab, need_calibration=False)
    cfg = CalibrateConfig(rig=str(lab), plane_height=0.006, frames=2)
    board = Chessboard(cfg.pattern, cfg.square, None, 0.0, 0.006)
    sim = sim_twin_config()
    world = TwinWorld(sim.env(), sim.loop.frame_period)
    camera = SimCamera(board_model(sim.env(), board), world.render_data, SimCameraConfig(multisamples=4))
    robots, arms = [], []
    for spec, name in zip(rig_cfg.arms, ("left", "right"), strict=True):
        assert spec.ur is not None
        robot = FakeRobot(
            table_to_tcp_pose(np.zeros(3), np.zeros(3), spec.ur.tool_z, np.array(spec.ur.tool_tilt))
        )
        robots.append(robot)
        arms.append(
            URArm(
                name,
                spec.ur,
                spec.limits,
                rig_cfg.loop.frame_period,
                control_factory=lambda host, f, robot=robot: FakeControl(robot, host, f),
                receive_factory=lambda host, f, robot=robot: FakeReceive(robot, host, f),
            )
        )
    hand = Hand({"left": (robots[0], LEFT_TRUE), "right": (robots[1], RIGHT_TRUE)})
    prompter = ScriptedPrompter(prompts, on_ask=hand)
    return cfg, CalibrationDevices(camera, tuple(arms), is_twin=False), prompter, hand, robots


def test_hardware_path_touches_each_point_in_free_drive_and_fits_the_bases(lab: Path) -> None:
    cfg, devices, prompter, _, robots = _fake_hardware(lab, ["yes", "", "", "", "", "yes", "", "", "", ""])
    echoed: list[str] = []
    report = calibrate_rig(cfg, prompter, echo=echoed.append, devices=devices)
    np.testing.assert_allclose(report.calibration.arm_bases, [LEFT_TRUE, RIGHT_TRUE], atol=1e-6)
    assert Calibration.load(report.path).source == report.calibration.source
    # Two confirmations (typed yes), each before its arm's free-drive; four marks per arm, named.
    asked = prompter.asked
    assert len(asked) == 10 and "left arm (UR at 192.168.1.101) goes into free-drive" in asked[0]
    assert "Type yes" in asked[0] and "point 1/4" in asked[1] and "(-0.330, -0.120)" in asked[1]
    for robot in robots:
        names = robot.names()
        teach = [n for n in names if "TeachMode" in n or n.endswith("teachMode")]
        assert teach == ["control.teachMode", "control.endTeachMode"]
        # Nothing was streamed: the arm only moved by hand.
        assert not {"control.servoL", "control.speedL"} & set(names)
        assert names.index("control.endTeachMode") < names.index("control.stopScript")
    assert any("touch points" in line for line in echoed)
    assert report.record["arms"]["left"]["max_mm"] < 1e-3


def test_no_confirmation_means_no_free_drive_and_nothing_written(lab: Path) -> None:
    cfg, devices, prompter, _, robots = _fake_hardware(lab, ["no"])
    with pytest.raises(PromptError, match=r"not confirmed .*'no'.*nothing moved") as err:
        calibrate_rig(cfg, prompter, echo=lambda m: None, devices=devices)
    assert "\n" not in str(err.value)
    assert not any("teachMode" in n for r in robots for n in r.names())
    assert not any(p.exists() for p in report_paths(lab.parent / "lab_calibration.json"))


@pytest.mark.parametrize("stop", ["q", "input ends", "ctrl-c"])
def test_free_drive_is_left_however_touching_stops(lab: Path, stop: str) -> None:
    answers = ["yes", "", "q"] if stop == "q" else ["yes", "", ""]
    cfg, devices, prompter, hand, robots = _fake_hardware(lab, answers)
    if stop == "ctrl-c":
        hand.interrupt_at = 2
    expected: Any = KeyboardInterrupt if stop == "ctrl-c" else PromptError
    with pytest.raises(expected):
        calibrate_rig(cfg, prompter, echo=lambda m: None, devices=devices)
    names = robots[0].names()
    assert names.count("control.teachMode") == 1 and names.count("control.endTeachMode") == 1
    assert names[-1] == "receive.disconnect" and not robots[1].calls
    assert not (lab.parent / "lab_calibration.json").exists()


def test_a_refused_free_drive_is_one_line(lab: Path) -> None:
    cfg, devices, prompter, _, robots = _fake_hardware(lab, ["yes"])
    robots[0].teach_ok, robots[0].safety_mode = False, 3
    with pytest.raises(Exception, match=r"refused teachMode .*protective stop") as err:
        calibrate_rig(cfg, prompter, echo=lambda m: None, devices=devices)
    assert "\n" not in str(err.value) and not (lab.parent / "lab_calibration.json").exists()


def test_default_points_are_inside_each_box() -> None:
    cfg = sim_twin_config()
    for (name, pts), spec in zip(default_points(cfg).items(), cfg.arms, strict=True):
        assert pts.shape == (4, 2), name
        assert np.all((pts[:, 0] > spec.box.x[0]) & (pts[:, 0] < spec.box.x[1]))
        assert np.all((pts[:, 1] > spec.box.y[0]) & (pts[:, 1] < spec.box.y[1]))


# -- the prompt helpers ---------------------------------------------------------------------------


def test_confirm_motion_needs_yes_on_hardware_and_nothing_on_the_twin() -> None:
    confirm_motion(ScriptedPrompter([]), "the arm moves", is_twin=True)  # nothing asked
    for answer in ("yes", " YES "):
        confirm_motion(ScriptedPrompter([answer]), "the arm moves", is_twin=False)
    for answer in ("y", "", "no", "yes please"):
        with pytest.raises(PromptError, match="not confirmed"):
            confirm_motion(ScriptedPrompter([answer]), "the arm moves", is_twin=False)
    with pytest.raises(PromptError, match="ran out"):
        confirm_motion(ScriptedPrompter([]), "the arm moves", is_twin=False)


def test_terminal_prompter_and_choose() -> None:
    def ended(_: str) -> str:
        raise EOFError

    with pytest.raises(PromptError, match="the input ended; run the command in a terminal"):
        TerminalPrompter(ended).ask("Ready?")
    seen: list[str] = []
    assert TerminalPrompter(lambda m: seen.append(m) or "ok").ask("Ready?") == "ok" and seen == ["Ready? "]
    keys = {"": "record", "u": "undo", "q": "finish"}
    prompter = ScriptedPrompter(["x", " U "])
    assert choose(prompter, "Next?", keys) == "u" and len(prompter.asked) == 2
    assert "[Enter = record, u = undo, q = finish]" in prompter.asked[0]
    assert choose(ScriptedPrompter([""]), "Next?", {"r": "record"}, default="r") == "r"


def test_command_has_the_documented_options() -> None:
    opts = command_options("rig", "calibrate")
    assert {"--rig", "--calibration", "-o", "--board", "--square", "--board-origin", "--board-yaw"} <= opts
    assert {
        "--plane-height",
        "--frames",
        "--points",
        "--touch-noise",
        "--max-rms-px",
        "--max-residual-mm",
    } <= opts
    assert {"--force", "--only", "--quiet"} <= opts
    result = invoke("rig", "calibrate", "--help")
    assert result.exit_code == 0 and "Examples:" in result.output
