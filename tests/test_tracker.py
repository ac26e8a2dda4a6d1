"""The twin camera and the marker tracker on MuJoCo-rendered frames, against the simulator's keypoints."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import cv2
import mujoco
import numpy as np
import pytest

from dlotk.constants import N_KEYPOINTS
from dlotk.eval.suites import resolve_suite
from dlotk.hw.base import Camera, Frame, HardwareError, StaleFrameError
from dlotk.hw.calibration import Calibration
from dlotk.hw.config import RigConfigError, replace_table_keys
from dlotk.hw.sim_camera import SimCamera, SimCameraConfig
from dlotk.hw.tracker import BlobDetector, Blobs, MarkerTracker, TrackerConfig, Tracking, find_blobs
from dlotk.hw.tune import MarkerFitError, fit_markers
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import DLOShapeEnv

LENGTH = EnvConfig().material.length


class Twin:
    """An env and a camera drawing its simulation."""

    def __init__(self, config: SimCameraConfig | None = None) -> None:
        self.env = DLOShapeEnv(EnvConfig(terminate_on_success=False, max_steps=10**6))
        self._data = mujoco.MjData(self.env.sim.model)
        self.camera = SimCamera(self.env.sim.model, self.data, config)
        self.calibration = self.camera.calibration()

    def data(self) -> mujoco.MjData:
        self.env.sim.load(0, self._data)
        return self._data

    def ends(self) -> np.ndarray:
        return self.env.r[:, :2]

    def tracker(self, **overrides: object) -> MarkerTracker:
        return MarkerTracker(replace(TrackerConfig(), **overrides), self.calibration, LENGTH)


@pytest.fixture(scope="module")
def twin() -> Iterator[Twin]:
    t = Twin()
    with t.camera:
        yield t


def _errors(result: Tracking, X: np.ndarray) -> np.ndarray:
    return np.linalg.norm(result.X - X, axis=1)


def _bend(X: np.ndarray) -> float:
    """Signed area between the shape and its chord (m^2): the sign is the side it bends to."""
    d = X[-1] - X[0]
    rel = X - X[0]
    return float(np.trapezoid(d[0] * rel[:, 1] - d[1] * rel[:, 0], dx=1.0)) / float(np.linalg.norm(d))


def test_sim_camera_is_a_camera(twin: Twin) -> None:
    assert isinstance(twin.camera, Camera)
    frame = twin.camera.read()
    assert frame.image.shape == (480, 640, 3) and frame.image.dtype == np.uint8
    assert frame.stamp <= twin.camera.read().stamp


def test_markers_are_where_the_camera_model_projects_them(twin: Twin) -> None:
    twin.env.reset(seed=0, options={"init": "diverse"})
    image = twin.camera.read().image
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    for u, v in np.rint(twin.camera.marker_pixels()).astype(int):
        h, s, _ = hsv[v, u]
        assert (h <= 10 or h >= 170) and s > 120, "no red marker at its projected pixel"
    # The end markers are not under the grippers' boxes: all 13 blobs are found.
    pix, _ = twin.tracker().detect(image)
    assert len(pix) == N_KEYPOINTS


@pytest.mark.parametrize("with_ends", [True, False])
def test_tracking_accuracy_and_order_over_varied_shapes(twin: Twin, with_ends: bool) -> None:
    suite = resolve_suite("diverse")
    rng = np.random.default_rng(0)
    errors, bends = [], []
    tracker = twin.tracker()
    starts: list[tuple[np.ndarray, np.ndarray] | None] = [None]
    starts += [(case.init_X, case.init_r) for case in suite.cases[:8]]
    for start in starts:
        options = {"init": "straight"} if start is None else {"state": start}
        twin.env.reset(seed=0, options=options)
        tracker.reset()
        for step in range(4):
            result = tracker.track(twin.camera.read(), twin.ends() if with_ends else None)
            assert not result.lost, result.reason
            assert result.visible.all()
            errors.append(_errors(result, twin.env.X))
            bends.append(_bend(twin.env.X))
            if step < 3:
                twin.env.step(rng.uniform(-0.5, 0.5, 6) * twin.env.action_space.high)
    err = np.array(errors)
    # The shapes were varied: straight, and bent to both sides.
    assert min(bends) < -1e-3 and max(bends) > 1e-3 and min(np.abs(bends)) < 1e-4
    rms = float(np.sqrt(np.mean(err**2)))
    assert rms <= 2e-3, f"RMS {rms * 1e3:.2f} mm"
    # Marker i is keypoint i: a marker swapped with a neighbour would be 40 mm off.
    assert err.max() < 1.5e-3


def test_ordering_without_ends_starts_from_the_left_side(twin: Twin) -> None:
    # The same shape turned by 180 degrees: the left end is now the right gripper's.
    twin.env.reset(seed=0, options={"init": "straight"})
    for _ in range(6):
        twin.env.step(np.array([0.0, 0.0, 0.05, 0.0, 0.0, -0.05]))
    frame = twin.camera.read()
    flipped = Frame(frame.image[::-1, ::-1].copy(), frame.stamp, frame.wall_time, frame.index)
    result = twin.tracker().track(flipped)
    # A point rotated by 180 degrees about the image centre is at -x, -y.
    expected = -twin.env.X[::-1]
    assert _errors(result, expected).max() < 1.5e-3


def test_image_noise() -> None:
    noisy = Twin(SimCameraConfig(noise_std=8.0, seed=3))
    with noisy.camera:
        noisy.env.reset(seed=1, options={"init": "diverse"})
        tracker = noisy.tracker()
        errors = []
        for _ in range(5):
            frame = noisy.camera.read()
            result = tracker.track(frame, noisy.ends())
            assert result.visible.all() and not result.lost
            errors.append(_errors(result, noisy.env.X))
            noisy.env.step(np.array([0.005, 0.0, 0.02, -0.005, 0.0, 0.0]))
        frame = noisy.camera.read()
        again = noisy.camera.read().image
    # The noise reached the pixels: two frames of the same state differ by sqrt(2) x 8 levels
    # (in a patch of bare table, grey there, so not clipped at 255).
    diff = frame.image[20:60, 20:60].astype(float) - again[20:60, 20:60]
    assert 7 < float(np.std(diff)) / np.sqrt(2) < 9
    assert float(np.sqrt(np.mean(np.square(errors)))) <= 2e-3


def test_occluded_marker_is_flagged_estimated_and_recovered() -> None:
    t = Twin(SimCameraConfig(occlude=(6,), occlude_from=2, occlude_until=9))
    with t.camera:
        t.env.reset(seed=1, options={"init": "diverse"})
        tracker = t.tracker(lost_after=5)
        rng = np.random.default_rng(0)
        results = []
        for _ in range(11):
            results.append(tracker.track(t.camera.read(), t.ends()))
            assert _errors(results[-1], t.env.X)[6] < 3e-3, "the hidden marker's estimate is off"
            t.env.step(rng.uniform(-0.5, 0.5, 6) * t.env.action_space.high)
    visible6 = [bool(r.visible[6]) for r in results]
    assert visible6 == [True, True] + [False] * 7 + [True, True]
    assert [int(r.age[6]) for r in results] == [0, 0, 1, 2, 3, 4, 5, 6, 7, 0, 0]
    # Lost once it was unseen for lost_after = 5 frames; tracked again when it reappears.
    assert [r.lost for r in results] == [False] * 6 + [True] * 3 + [False] * 2
    assert "marker 6 unseen for 5 frames" in results[6].reason
    assert all(r.visible[[i for i in range(N_KEYPOINTS) if i != 6]].all() for r in results)


@pytest.mark.parametrize("with_ends", [True, False])
def test_hidden_end_marker(with_ends: bool) -> None:
    t = Twin(SimCameraConfig(occlude=(0,), occlude_from=1))
    with t.camera:
        t.env.reset(seed=2, options={"init": "diverse"})
        tracker = t.tracker(lost_after=3)
        results = [tracker.track(t.camera.read(), t.ends() if with_ends else None) for _ in range(6)]
    assert results[0].visible[0] and not any(r.visible[0] for r in results[1:])
    for r in results[1:]:
        assert _errors(r, t.env.X)[0] < 1e-3
    if with_ends:
        # Filled from the left gripper's grasp point, which a gripper may always hide: not lost.
        assert all(r.from_ends[0] for r in results[1:]) and not any(r.lost for r in results)
    else:
        assert [r.lost for r in results] == [False, False, False, True, True, True]


def test_a_jump_is_rejected_and_a_moved_scene_is_reacquired(twin: Twin) -> None:
    twin.env.reset(seed=3, options={"init": "diverse"})
    tracker = twin.tracker(max_jump=0.02)
    frame = twin.camera.read()
    first = tracker.track(frame, twin.ends())
    assert first.visible.all()
    # Marker 6 jumps 30 mm sideways, away from its neighbours' midpoint (out of the bend), which
    # would stretch the cable: its blob is moved in the image.
    image = frame.image.copy()
    u, v = np.rint(first.pixels[6]).astype(int)
    patch = image[v - 6 : v + 7, u - 6 : u + 7].copy()
    image[v - 6 : v + 7, u - 6 : u + 7] = image[v - 6 : v + 7, u + 40 : u + 53]  # background beside it
    out = first.X[6] - (first.X[5] + first.X[7]) / 2
    assert np.linalg.norm(out) > 2e-3  # bent there, so "out of the bend" is defined
    target = twin.calibration.table_to_pixel(first.X[6] + 0.03 * out / np.linalg.norm(out))
    tu, tv = np.rint(target).astype(int)
    image[tv - 6 : tv + 7, tu - 6 : tu + 7] = patch
    jumped = tracker.track(Frame(image, frame.stamp, frame.wall_time, frame.index + 1), twin.ends())
    assert not jumped.visible[6] and jumped.visible[np.arange(N_KEYPOINTS) != 6].all()
    assert jumped.n_blobs == N_KEYPOINTS
    assert np.linalg.norm(jumped.X[6] - first.X[6]) < 1e-3  # kept where it was
    # The whole scene shifted by 40 px (about 7 cm) across the cable's chord: no marker lands
    # within max_jump of any marker -> lost ...
    chord = (first.X[-1] - first.X[0]) / np.linalg.norm(first.X[-1] - first.X[0])
    shift_px = 40 * np.array([chord[1], chord[0]])  # table (x, y) -> image (u, -v), turned 90 deg
    expected = twin.calibration.pixel_to_table(twin.calibration.table_to_pixel(twin.env.X) + shift_px)
    gaps = np.linalg.norm(expected[:, None] - first.X[None], axis=2)
    assert gaps.min() > 0.02
    M = np.array([[1, 0, shift_px[0]], [0, 1, shift_px[1]]], dtype=np.float32)
    shifted = cv2.warpAffine(frame.image, M, (640, 480), borderMode=cv2.BORDER_REPLICATE)
    lost = tracker.track(Frame(shifted, frame.stamp, frame.wall_time, frame.index + 2))
    assert lost.lost and "max_jump" in lost.reason and not lost.visible.any()
    # ... and the next frame orders the markers from scratch.
    again = tracker.track(Frame(shifted, frame.stamp, frame.wall_time, frame.index + 3))
    assert not again.lost and again.visible.all()
    assert _errors(again, expected).max() < 1.5e-3


def test_a_red_object_beside_the_cable_is_an_outlier(twin: Twin) -> None:
    twin.env.reset(seed=4, options={"init": "diverse"})
    frame = twin.camera.read()
    image = frame.image.copy()
    # A red blob of a marker's size 60 mm from the middle of the cable, off the chain.
    mid = twin.env.X[6]
    normal = np.array([-(twin.env.X[7] - twin.env.X[5])[1], (twin.env.X[7] - twin.env.X[5])[0]])
    u, v = np.rint(twin.calibration.table_to_pixel(mid + 0.06 * normal / np.linalg.norm(normal))).astype(int)
    cv2.circle(image, (int(u), int(v)), 4, (0, 0, 230), -1)
    for ends in (twin.ends(), None):
        result = twin.tracker().track(Frame(image, frame.stamp, frame.wall_time, 0), ends)
        assert result.n_blobs == N_KEYPOINTS + 1
        assert not result.lost and result.visible.all()
        assert _errors(result, twin.env.X).max() < 1.5e-3


def test_no_markers_is_lost_with_a_reason(twin: Twin) -> None:
    blank = Frame(np.full((480, 640, 3), 200, np.uint8), 0.0, 0.0, 0)
    result = twin.tracker().track(blank, twin.ends())
    assert result.lost and "no marker" in result.reason
    assert result.n_blobs == 0 and not result.visible.any()
    np.testing.assert_array_equal(result.X[[0, -1]], twin.ends())
    assert np.isnan(result.X[1:-1]).all()  # nothing to estimate from
    result = twin.tracker().track(blank)
    assert result.lost and np.isnan(result.X).all()


def test_dropped_frames_leave_index_gaps_and_tracking_goes_on() -> None:
    t = Twin(SimCameraConfig(drop_every=3))
    with t.camera:
        t.env.reset(seed=5, options={"init": "diverse"})
        tracker = t.tracker()
        indices = []
        for _ in range(6):
            frame = t.camera.read()
            indices.append(frame.index)
            result = tracker.track(frame, t.ends())
            assert result.index == frame.index and result.visible.all()
            t.env.step(np.array([0.003, 0.0, 0.0, -0.003, 0.0, 0.0]))
        assert indices == [0, 1, 3, 4, 6, 7]
        assert t.camera.dropped == 2
        # read_latest: a dropped slot leaves the previous frame as the newest.
        latest = t.camera.read_latest(max_age=5.0)  # slot 8 is dropped
        assert latest.index == 7
        with pytest.raises(StaleFrameError, match="ms old"):
            t.camera.read_latest(max_age=0.0)


def test_all_frames_dropped_raise_stale_frame_error() -> None:
    t = Twin(SimCameraConfig(drop_prob=1.0, fps=30.0))
    with t.camera:
        with pytest.raises(StaleFrameError, match=r"no frame within 0\.1 s"):
            t.camera.read(timeout=0.1)
        assert t.camera.dropped == 3  # 0.1 s at 30 fps
        with pytest.raises(StaleFrameError, match="no frame yet"):
            t.camera.read_latest(max_age=1.0)
    with pytest.raises(HardwareError, match="not connected"):
        t.camera.read()


class _VirtualClock:
    """``time.monotonic``/``sleep``/``time`` on a clock that moves only when slept on (or told to)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now

    def time(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += max(seconds, 0.0)


def test_realtime_camera_paces_frames(monkeypatch: pytest.MonkeyPatch) -> None:
    # On a virtual clock, so the pacing is checked exactly and no scheduler can make it flaky.
    import dlotk.hw.sim_camera as sim_camera

    clock = _VirtualClock()
    monkeypatch.setattr(sim_camera, "time", clock)
    t = Twin(SimCameraConfig(fps=50.0, realtime=True))
    with t.camera:
        stamps = [t.camera.read().stamp for _ in range(6)]
        clock.now += 0.1  # the caller is late by five periods
        late = [t.camera.read().stamp for _ in range(4)]
    assert np.allclose(np.diff(stamps), 0.02)
    # The late read gets a frame at once, and so does the next (the slots fall at most half a
    # period behind the clock, so one has passed too); then the pace of 20 ms again.
    assert np.allclose(np.array(late) - stamps[-1], [0.1, 0.1, 0.11, 0.13])


def test_tracker_reports_its_compute_time(twin: Twin) -> None:
    # How long tracking takes is the benchmark's to measure (bench_rig.py, about 1.5 ms);
    # here only that every result carries its own, positive, finite compute time.
    twin.env.reset(seed=6, options={"init": "diverse"})
    tracker = twin.tracker()
    frame = twin.camera.read()
    times = np.array([tracker.track(frame, twin.ends()).compute_s for _ in range(5)])
    assert np.all(np.isfinite(times)) and np.all(times > 0)


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        ({"min_area_px": 0}, "min_area_px"),
        ({"max_area_px": 4, "min_area_px": 8}, "max_area_px"),
        ({"max_jump": -1.0}, "max_jump"),
        ({"max_jump": float("nan")}, "max_jump"),
        ({"lost_after": 0}, "lost_after"),
        ({"kernel_px": 2.5}, "kernel_px"),
        ({"min_fill": 1.5}, "min_fill"),
        ({"hsv_ranges": ()}, "hsv_ranges"),
        ({"hsv_ranges": (((0, 0, 0), (200, 255, 255)),)}, r"hsv_ranges\[0\]"),
        ({"hsv_ranges": (((0, 90, 60), (10, 255, 255)), ((20, 0, 0), (10, 255, 255)))}, r"hsv_ranges\[1\]"),
    ],
)
def test_bad_tracker_config_names_the_field(overrides: dict[str, object], needle: str) -> None:
    with pytest.raises(HardwareError, match=needle) as err:
        replace(TrackerConfig(), **overrides)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        ({"drop_prob": 1.5}, "drop_prob"),
        ({"drop_every": 1}, "drop_every"),
        ({"occlude": (13,)}, "occlude"),
        ({"occlude_from": 5, "occlude_until": 5}, "occlude_until"),
        ({"noise_std": -1.0}, "noise_std"),
        ({"fps": 0.0}, "fps"),
        ({"width": 10}, "width"),
        ({"marker_rgba": (1.5, 0.0, 0.0, 1.0)}, "marker_rgba"),
        ({"light_diffuse": (0.5, 0.5)}, "light_diffuse"),
        ({"headlight_ambient": (0.1, float("nan"), 0.1)}, "headlight_ambient"),
    ],
)
def test_bad_sim_camera_config_names_the_field(overrides: dict[str, object], needle: str) -> None:
    with pytest.raises(HardwareError, match=needle) as err:
        replace(SimCameraConfig(), **overrides)
    assert "\n" not in str(err.value)


def test_sim_camera_refuses_what_it_cannot_render(twin: Twin) -> None:
    model = twin.env.sim.model
    with pytest.raises(HardwareError, match="no camera named 'side'"):
        SimCamera(model, twin.data, SimCameraConfig(camera="side"))
    with pytest.raises(HardwareError, match="offscreen buffer"):
        SimCamera(model, twin.data, SimCameraConfig(width=1280, height=960))
    with pytest.raises(HardwareError, match="ends must be two finite grasp points"):
        twin.tracker().track(twin.camera.read(), np.zeros(3))
    with pytest.raises(HardwareError, match="DLO length"):
        MarkerTracker(TrackerConfig(), Calibration(np.eye(3)), 0.0)


# -- the twin's appearance, and fitting the tracker to it --------------------------------------------

GREEN = (0.1, 0.75, 0.2, 1.0)
DIM_WARM: dict[str, Any] = {"light_diffuse": (0.35, 0.3, 0.22), "headlight_diffuse": (0.2, 0.2, 0.25)}


def _marker_hsv(t: Twin) -> np.ndarray:
    hsv = cv2.cvtColor(t.camera.read().image, cv2.COLOR_BGR2HSV)
    return np.array([hsv[v, u] for u, v in np.rint(t.camera.marker_pixels()).astype(int)])


def test_marker_colour_and_light_reach_the_render_not_the_model() -> None:
    plain, green = Twin(), Twin(SimCameraConfig(marker_rgba=GREEN, **DIM_WARM))
    with plain.camera, green.camera:
        red_px, green_px = _marker_hsv(plain), _marker_hsv(green)
        table = [cv2.cvtColor(t.camera.read().image, cv2.COLOR_BGR2HSV)[40, 40] for t in (plain, green)]
    assert np.all((red_px[:, 0] <= 10) | (red_px[:, 0] >= 170))
    assert np.all(np.abs(green_px[:, 0].astype(int) - 64) <= 4)  # OpenCV hue 64: 128 degrees
    assert table[1][2] < 0.7 * table[0][2]  # the dimmer lamp darkens the table
    # The caller's model keeps its red markers and its lamp: only the renderer's copy is dressed.
    model = green.env.sim.model
    assert np.allclose(model.geom_rgba[green.camera._markers], (1, 0, 0, 1))
    assert np.allclose(model.light_diffuse, 0.7) and np.allclose(model.vis.headlight.diffuse, 0.4)
    assert green.camera.describe()["marker_rgba"] == GREEN


WRONG = TrackerConfig(hsv_ranges=(((90, 200, 200), (100, 255, 255)),), min_area_px=500, max_area_px=600)
"""Settings that find nothing on any twin: cyan, large blobs."""


@pytest.mark.parametrize(
    "camera",
    [
        SimCameraConfig(marker_rgba=GREEN, **DIM_WARM),
        SimCameraConfig(marker_rgba=(0.9, 0.1, 0.8, 1.0), light_diffuse=(0.3, 0.3, 0.45), noise_std=5.0),
        SimCameraConfig(marker_rgba=(0.95, 0.85, 0.1, 1.0), light_ambient=(0.1, 0.1, 0.0)),
        SimCameraConfig(light_diffuse=(0.3, 0.3, 0.3), noise_std=4.0),
    ],
    ids=["green-dim", "magenta-bluish-noisy", "yellow-ambient", "red-dim-noisy"],
)
def test_fit_from_wrong_settings_tracks_other_shapes(camera: SimCameraConfig) -> None:
    t = Twin(camera)
    suite = resolve_suite("diverse")
    with t.camera:
        # Fitted on two shapes, ...
        images = []
        for case in suite.cases[:2]:
            t.env.reset(seed=0, options={"state": (case.init_X, case.init_r)})
            images.append(t.camera.read().image)
        assert len(BlobDetector(WRONG).detect_blobs(images[0])) == 0
        fit = fit_markers(images, WRONG)
        # ... tracked on four others, each to the accuracy of the default settings on red markers.
        tracker = MarkerTracker(fit.tracker, t.calibration, LENGTH)
        errors = []
        for case in suite.cases[2:6]:
            t.env.reset(seed=0, options={"state": (case.init_X, case.init_r)})
            tracker.reset()
            result = tracker.track(t.camera.read(), t.ends())
            assert result.visible.all() and not result.lost, result.reason
            errors.append(_errors(result, t.env.X))
    assert float(np.sqrt(np.mean(np.square(errors)))) < 0.5e-3
    # Only the fitted keys changed; a red fit wraps round hue 0 in two ranges.
    assert (
        replace(
            fit.tracker,
            **{
                k: getattr(WRONG, k)
                for k in ("hsv_ranges", "min_area_px", "max_area_px", "min_fill", "max_aspect")
            },
        )
        == WRONG
    )
    assert len(fit.tracker.hsv_ranges) == (2 if camera.marker_rgba is None else 1)
    assert fit.s_plateau[0] <= fit.s_min <= fit.s_plateau[1]


def test_fit_refuses_a_hidden_marker_and_the_wrong_count() -> None:
    hidden = Twin(SimCameraConfig(occlude=(6,)))
    with hidden.camera:
        image = hidden.camera.read().image
    with pytest.raises(MarkerFitError, match="12 blobs of a size in frame 1") as err:
        fit_markers([image], TrackerConfig())
    assert "\n" not in str(err.value)
    t = Twin()
    with t.camera:
        image = t.camera.read().image
    with pytest.raises(MarkerFitError, match="exactly 14 compact blobs"):
        fit_markers([image], TrackerConfig(n_markers=14))
    with pytest.raises(MarkerFitError, match="at least one frame"):
        fit_markers([], TrackerConfig())
    with pytest.raises(MarkerFitError, match="uint8 BGR"):
        fit_markers([np.zeros((4, 4), np.uint8)], TrackerConfig())


def test_blob_statistics() -> None:
    mask = np.zeros((60, 80), np.uint8)
    cv2.circle(mask, (20, 20), 6, 255, -1)
    cv2.rectangle(mask, (40, 30), (69, 35), 255, -1)  # a 30 x 6 bar
    blobs = find_blobs(mask)
    disc, bar = np.argsort(blobs.centroids[:, 0])
    # A digital disc of radius 6 fills 113 of its 13 x 13 box (pi / 4 = 0.79 in the limit).
    assert blobs.width[disc] == blobs.height[disc] == 13 and blobs.fill[disc] == pytest.approx(113 / 169)
    assert blobs.aspect[bar] == 5.0 and blobs.fill[bar] == 1.0 and blobs.area[bar] == 180
    assert blobs.kept(TrackerConfig()).tolist() == [i == disc for i in range(2)]
    assert len(find_blobs(np.zeros((5, 5), np.uint8))) == 0 and isinstance(
        blobs.subset(blobs.area > 0), Blobs
    )


# -- rewriting a rig file's [tracker] table ------------------------------------------------------------


def test_replace_table_keys_keeps_every_other_line() -> None:
    text = (
        'name = "a # not a comment [x]"  # top\n'
        "calibration = 'c.json'\n"
        "\n"
        "[tracker]  # the tracker\n"
        "hsv_ranges = [  # spans lines\n"
        "  [[0, 90, 60], [10, 255, 255]],  # low red\n"
        "  [[170, 90, 60], [179, 255, 255]],\n"
        "]  # end\n"
        "min_fill = 0.35        # fill\n"
        "kernel_px = 3\n"
        "\n"
        "[arms.left]\n"
        'driver = "sim"\n'
    )
    new = replace_table_keys(
        text, "tracker", {"hsv_ranges": [[[60, 70, 76], [68, 255, 255]]], "min_fill": 0.5, "max_aspect": 2.0}
    )
    lines = new.splitlines()
    assert lines[:4] == text.splitlines()[:4] and lines[-3:] == text.splitlines()[-3:]
    assert "hsv_ranges = [[[60, 70, 76], [68, 255, 255]]]  # end" in lines
    # The comment stays in its column.
    assert "min_fill = 0.5         # fill" in lines and "min_fill = 0.35        # fill" in text
    assert lines[lines.index("kernel_px = 3") + 1] == "max_aspect = 2.0"
    root = replace_table_keys(new, "", {"calibration": "../c.json"})
    assert root.splitlines()[1] == 'calibration = "../c.json"' and root.splitlines()[2:] == lines[2:]
    crlf = replace_table_keys(text.replace("\n", "\r\n"), "tracker", {"min_fill": 0.5})
    assert "min_fill = 0.5         # fill\r\n" in crlf
    added = replace_table_keys('name = "x"\n', "tracker", {"min_fill": 0.5})
    assert added == 'name = "x"\n\n[tracker]\nmin_fill = 0.5\n'
    with pytest.raises(RigConfigError, match="cannot rewrite the \\[tracker\\] table in place"):
        replace_table_keys("tracker = { min_fill = 0.3 }\n", "tracker", {"min_fill": 0.5})
    with pytest.raises(RigConfigError, match="not a valid TOML file"):
        replace_table_keys("name = \n", "tracker", {"min_fill": 0.5})
