"""Calibration: homography and rigid fits, round trips, the twin's camera model, files and their errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from dlotk.hw.base import HardwareError
from dlotk.hw.calibration import (
    CALIBRATION_VERSION,
    Calibration,
    Chessboard,
    chessboard_points,
    find_chessboard,
    fit_chessboard,
    fit_homography,
    fit_rigid_2d,
)
from dlotk.hw.sim_camera import SimCamera, SimCameraConfig
from dlotk.hw.twin import HIDDEN_GROUP, board_model
from dlotk.sim.config import EnvConfig
from dlotk.sim.model import MaterialParams, build_model, marker_height


@pytest.fixture(scope="module")
def twin() -> Calibration:
    model = build_model()
    data = mujoco.MjData(model)
    return SimCamera(model, lambda: data).calibration()


def _grid_pixels() -> np.ndarray:
    u, v = np.meshgrid(np.linspace(20, 620, 7), np.linspace(20, 460, 5))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def test_twin_calibration_is_the_pinhole_model(twin: Calibration) -> None:
    # fovy 45 at 1 m: f = 240 / tan(22.5 deg) px; the plane is at the markers' top (6 mm), so a
    # point 0.2 m right of the centre appears f * 0.2 / (1 - 0.006) px right of the image centre.
    f = 240 / math.tan(math.radians(22.5))
    assert twin.plane_height == pytest.approx(marker_height(MaterialParams()))
    px = twin.table_to_pixel(np.array([[0.0, 0.0], [0.2, 0.0], [0.0, 0.1]]))
    np.testing.assert_allclose(px[0], [319.5, 239.5], atol=1e-9)
    np.testing.assert_allclose(px[1], [319.5 + f * 0.2 / 0.994, 239.5], atol=1e-6)
    # Table +y is up in the image (v decreases).
    np.testing.assert_allclose(px[2], [319.5, 239.5 - f * 0.1 / 0.994], atol=1e-6)


def test_pixel_table_round_trip(twin: Calibration) -> None:
    px = _grid_pixels()
    back = twin.table_to_pixel(twin.pixel_to_table(px))
    np.testing.assert_allclose(back, px, atol=1e-9)
    # Batched shapes are kept.
    assert twin.pixel_to_table(px.reshape(5, 7, 2)).shape == (5, 7, 2)


def test_table_base_round_trip_and_known_values() -> None:
    cal = Calibration(np.eye(3), arm_bases=np.array([[1.0, 0.0, math.pi / 2], [-0.3, 0.2, -0.4]]))
    # Base 0 sits at (1, 0), turned by 90 degrees: the table point (1, 1) is 1 m along its +x.
    np.testing.assert_allclose(cal.table_to_base(0, np.array([1.0, 1.0])), [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(
        cal.table_to_base(0, np.array([1.0, 1.0, 0.5])), [1.0, 0.0, 0.5 - math.pi / 2], atol=1e-12
    )
    rng = np.random.default_rng(0)
    poses = rng.uniform(-1, 1, (10, 3))
    for arm in (0, 1):
        np.testing.assert_allclose(cal.base_to_table(arm, cal.table_to_base(arm, poses)), poses, atol=1e-12)
    # The two arms' frames differ, so using the wrong one is visible.
    assert not np.allclose(cal.table_to_base(0, poses), cal.table_to_base(1, poses))
    with pytest.raises(HardwareError, match="arm index 2"):
        cal.table_to_base(2, poses)


def test_fit_rigid_2d_recovers_a_transform() -> None:
    rng = np.random.default_rng(1)
    base = rng.uniform(-0.3, 0.3, (8, 2))
    truth = np.array([0.4, -0.25, 2.5])
    cal = Calibration(np.eye(3), arm_bases=np.array([truth, np.zeros(3)]))
    table = cal.base_to_table(0, base) + rng.normal(0, 1e-4, base.shape)
    pose, rms = fit_rigid_2d(table, base)
    np.testing.assert_allclose(pose, truth, atol=5e-4)
    assert 0 < rms < 3e-4
    with pytest.raises(HardwareError, match="at least 2"):
        fit_rigid_2d(table[:1], base[:1])
    with pytest.raises(HardwareError, match="one place"):
        fit_rigid_2d(np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(HardwareError, match="matching"):
        fit_rigid_2d(table, base[:5])


def test_fitted_homography_matches_the_camera_model(twin: Calibration) -> None:
    rng = np.random.default_rng(2)
    table = rng.uniform([-0.5, -0.37], [0.5, 0.37], (30, 2))  # spread over the whole image
    # Pixels as a detector would give them: the model's, with 0.2 px of noise.
    pixels = twin.table_to_pixel(table) + rng.normal(0, 0.2, table.shape)
    H, rms = fit_homography(pixels, table)
    assert 0.1 < rms < 0.4
    fitted = Calibration(H)
    err = np.linalg.norm(fitted.pixel_to_table(_grid_pixels()) - twin.pixel_to_table(_grid_pixels()), axis=1)
    assert err.max() < 1e-3  # m, over the whole image
    # A gross outlier is rejected by RANSAC but spoils the plain least-squares fit.
    pixels[0] += 40
    H_all, rms_all = fit_homography(pixels, table)
    H_ransac, rms_ransac = fit_homography(pixels, table, ransac_px=2.0)
    assert rms_all > 1.0 and rms_ransac < 0.4

    def worst(H: np.ndarray) -> float:
        return float(
            np.abs(Calibration(H).pixel_to_table(_grid_pixels()) - twin.pixel_to_table(_grid_pixels())).max()
        )

    assert worst(H_ransac) < 1e-3 < worst(H_all)


@pytest.mark.parametrize(
    ("pixels", "table", "needle"),
    [
        (np.zeros((3, 2)), np.zeros((3, 2)), "at least 4"),
        (np.ones((5, 2)), np.ones((4, 2)), "matching"),
        (np.c_[np.arange(6.0), np.arange(6.0)], np.c_[np.arange(6.0), np.zeros(6)], "one line"),
        (np.array([[0, 0], [1, 0], [0, 1], [np.nan, 1]]), np.eye(4)[:, :2], "NaN"),
    ],
)
def test_fit_homography_rejects_degenerate_input(pixels: np.ndarray, table: np.ndarray, needle: str) -> None:
    with pytest.raises(HardwareError, match=needle) as err:
        fit_homography(pixels, table)
    assert "\n" not in str(err.value)


def _board_image(board: Chessboard, multisamples: int = 0) -> tuple[np.ndarray, SimCamera]:
    """One frame of the twin's camera with ``board`` rendered on the table (the cable hidden)."""
    env = EnvConfig()
    model = board_model(env, board)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = SimCamera(model, lambda: data, SimCameraConfig(multisamples=multisamples))
    with cam:
        return cam.read().image, cam


def test_rendered_chessboard_calibrates_like_the_camera_model() -> None:
    square, yaw, z, centre = 0.03, 0.3, 0.004, (0.02, 0.2)
    # The first corner (at the black corner square) is the tile lattice's corner (-3, +1.5)
    # squares from the centre (7 x 4 inner corners).
    c, s = math.cos(yaw), math.sin(yaw)
    lx, ly = -3 * square, 1.5 * square
    origin = (centre[0] + c * lx - s * ly, centre[1] + s * lx + c * ly)
    board = Chessboard((7, 4), square, origin, yaw, z)
    image, cam = _board_image(board)
    H, rms = fit_chessboard(image, (7, 4), square, origin, yaw)
    assert rms < 0.3
    fitted = Calibration(H, plane_height=z)
    model_cal = cam.calibration(plane_height=z)
    # Compared over the board's neighbourhood (a homography from one board extrapolates poorly).
    pts = board.points()
    np.testing.assert_allclose(pts, chessboard_points((7, 4), square, origin, yaw))
    px = model_cal.table_to_pixel(pts)
    err = np.linalg.norm(fitted.pixel_to_table(px) - pts, axis=1)
    assert err.max() < 0.5e-3
    # The corners come in the documented order: a wrong yaw or origin would be centimetres off.
    np.testing.assert_allclose(model_cal.pixel_to_table(find_chessboard(image, (7, 4))), pts, atol=1e-3)
    with pytest.raises(HardwareError, match="not found"):
        find_chessboard(image, (9, 6))
    with pytest.raises(HardwareError, match="cols != rows"):
        find_chessboard(image, (4, 4))


@pytest.mark.parametrize("yaw_deg", [0.0, 75.0, 120.0, 180.0, -100.0])
def test_the_first_corner_is_at_the_black_corner_square_however_the_board_lies(yaw_deg: float) -> None:
    # A 9x6 board (10 x 7 squares) has black squares at one end's corners and white at the
    # other's; turned past 90 degrees, "nearer the image's top-left" would pick the wrong end.
    board = Chessboard((9, 6), 0.035, None, math.radians(yaw_deg), 0.006)
    image, cam = _board_image(board, multisamples=4)
    found = cam.calibration(plane_height=0.006).pixel_to_table(find_chessboard(image, (9, 6)))
    np.testing.assert_allclose(found, board.points(), atol=1e-3)


def test_a_board_alike_at_both_ends_starts_nearer_the_top_left() -> None:
    # 8x6 inner corners (9 x 7 squares): black at all four corners, so only the image tells the ends apart.
    for yaw_deg, flipped in ((20.0, False), (160.0, True)):
        board = Chessboard((8, 6), 0.035, None, math.radians(yaw_deg), 0.006)
        image, cam = _board_image(board, multisamples=4)
        found = cam.calibration(plane_height=0.006).pixel_to_table(find_chessboard(image, (8, 6)))
        want = board.points()[::-1] if flipped else board.points()
        np.testing.assert_allclose(found, want, atol=1e-3)


def test_chessboard_geometry_and_its_checks() -> None:
    board = Chessboard((9, 6), 0.04)
    # Centred on the origin: the first corner 4 squares left and 2.5 up, rows along +x.
    assert board.first_corner == pytest.approx((-0.16, 0.10))
    np.testing.assert_allclose(board.points().mean(axis=0), [0.0, 0.0], atol=1e-12)
    squares = board.squares()
    assert len(squares) == 10 * 7 and sum(black for _, black in squares) == 35
    centre, black = squares[0]  # the square outside the first corner
    assert black and centre == pytest.approx([-0.18, 0.12])
    assert board.describe() == "chessboard 9x6, 40 mm"
    turned = Chessboard((9, 6), 0.04, (0.1, 0.2), math.pi / 2)
    np.testing.assert_allclose(turned.points()[[0, 1, 9]], [[0.1, 0.2], [0.1, 0.24], [0.14, 0.2]], atol=1e-12)
    for kwargs, needle in (
        ({"pattern": (6, 6)}, "cols != rows"),
        ({"pattern": (1, 6)}, "cols != rows"),
        ({"square": 0.0}, "square"),
        ({"yaw": float("nan")}, "yaw"),
        ({"origin": (0.0, float("inf"))}, "origin"),
    ):
        with pytest.raises(HardwareError, match=needle):
            Chessboard(**kwargs)  # type: ignore[arg-type]


def test_board_scene_keeps_the_twin_state_layout_and_hides_the_cable() -> None:
    env = EnvConfig()
    plain = build_model(env.material, env.timestep)
    model = board_model(env, Chessboard((9, 6), 0.04, None, 0.0, 0.006))
    # The twin's data draws in it: the same joints and mocap bodies; the board only adds geoms.
    assert (model.nq, model.nmocap, model.nbody) == (plain.nq, plain.nmocap, plain.nbody)
    assert model.ngeom == plain.ngeom + 1 + 35
    on_bodies = model.geom_bodyid != 0
    assert np.all(model.geom_group[on_bodies] == HIDDEN_GROUP)
    assert np.all(model.geom_contype[~on_bodies] == 0) and np.all(model.geom_conaffinity[~on_bodies] == 0)


def test_save_load_round_trip(tmp_path: Path, twin: Calibration) -> None:
    cal = Calibration(
        twin.homography,
        twin.plane_height,
        np.array([[0.1, 0.2, 0.3], [-0.4, 0.5, -0.6]]),
        (640, 480),
        0.12,
        "test",
    )
    path = cal.save(tmp_path / "cal.json")
    back = Calibration.load(path)
    np.testing.assert_array_equal(back.homography, cal.homography)
    np.testing.assert_array_equal(back.arm_bases, cal.arm_bases)
    assert (back.plane_height, back.image_size, back.rms_px, back.source) == (
        cal.plane_height,
        (640, 480),
        0.12,
        "test",
    )
    assert json.loads(path.read_text())["version"] == CALIBRATION_VERSION


def _edit(doc: dict[str, object], key: str, value: object) -> dict[str, object]:
    out = dict(doc)
    if value is KeyError:
        del out[key]
    else:
        out[key] = value
    return out


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("homography", KeyError, "'homography' is missing"),
        ("arm_bases", KeyError, "'arm_bases' is missing"),
        ("homography", [[1, 0], [0, 1]], "homography must be 3x3"),
        ("homography", [[1, 0, 0], [0, 1, 0], [0, 0, float("nan")]], "homography holds NaN"),
        ("homography", [[1, 0, 0], [2, 0, 0], [0, 0, 1]], "singular"),
        ("arm_bases", [[0, 0, 0]], "arm_bases must be 2 rows"),
        ("arm_bases", [[0, 0, "x"], [0, 0, 0]], "not numeric"),
        ("plane_height", float("inf"), "plane_height"),
        ("version", CALIBRATION_VERSION + 1, "newer than this dlotk reads"),
        ("version", KeyError, '"version" is missing'),
        ("format", "something-else", "not a dlotk calibration file"),
    ],
)
def test_bad_calibration_files_name_the_file_and_the_problem(
    tmp_path: Path, key: str, value: object, needle: str
) -> None:
    doc = Calibration(np.eye(3)).to_dict()
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_edit(doc, key, value)))
    with pytest.raises(HardwareError, match=needle) as err:
        Calibration.load(path)
    message = str(err.value)
    assert str(path) in message and "\n" not in message


def test_unreadable_calibration_files(tmp_path: Path) -> None:
    with pytest.raises(HardwareError, match="no such calibration file"):
        Calibration.load(tmp_path / "missing.json")
    (tmp_path / "broken.json").write_text('{"format": "dlotk-calibration", ')
    with pytest.raises(HardwareError, match="unreadable") as err:
        Calibration.load(tmp_path / "broken.json")
    assert "broken.json" in str(err.value) and "\n" not in str(err.value)
