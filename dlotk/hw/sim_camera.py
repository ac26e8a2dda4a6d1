"""The twin's overhead camera: MuJoCo renders the simulated rig as the RealSense would see it.

:class:`SimCamera` implements :class:`~dlotk.hw.base.Camera` on top of ``mujoco.Renderer``,
so that the real tracker (:mod:`dlotk.hw.tracker`) and the rig loop run unchanged on the
twin. It owns no simulation: it is given a callable returning the ``mujoco.MjData`` of the
twin's robot side and draws whatever state that is in when a frame is read (the state is
copied first; the caller's data is never modified).

Faults of a real camera can be injected (:class:`SimCameraConfig`): dropped frames (the frame
index still advances, so the gap is visible), a "hand" over chosen markers from a chosen
frame on, and Gaussian pixel noise. So can what a real rig changes under the tracker: the
markers' colour and the light (the lamp's and the headlight's diffuse and ambient colours),
set on the renderer's own copy of the model, so that ``dlotk rig check --tune-markers`` has
something to recover from.

It also knows its own pinhole model, for ground truth: :meth:`SimCamera.project` maps world
points to pixels, and :meth:`SimCamera.calibration` gives the twin's exact
:class:`~dlotk.hw.calibration.Calibration` at the markers' height.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import mujoco
import numpy as np

from dlotk.constants import MARKER_GEOM, N_KEYPOINTS
from dlotk.gl import open_renderer
from dlotk.hw.base import Device, Frame, HardwareError, StaleFrameError, fresh_frame
from dlotk.hw.calibration import Calibration

OCCLUDER_BGR = (170, 180, 200)
"""Colour of the injected occluder, a pale work glove. Its hue is near the markers' red, but
its saturation (0.15) is far below theirs (0.4-0.8 as rendered), so a tracker must not take
the hand for a marker."""


APPEARANCE = {
    "marker_rgba": 4,
    "light_diffuse": 3,
    "light_ambient": 3,
    "headlight_diffuse": 3,
    "headlight_ambient": 3,
}
"""The appearance settings of :class:`SimCameraConfig` and how many channels each has."""


@dataclass(frozen=True)
class SimCameraConfig:
    """Image size, rate and injected faults of the twin's camera.

    Attributes:
        width: Image width (px); at most the model's offscreen buffer (640 for dlotk's model).
        height: Image height (px); at most the model's offscreen buffer (480).
        fps: Frame rate (Hz). Sets the frame period that ``read``'s timeout is counted in and,
            with ``realtime``, how often a new frame exists.
        camera: Name of the MuJoCo camera to render.
        realtime: Pace frames to ``fps`` on the wall clock (``read`` waits for the next frame);
            ``False`` renders each read at once, the next frame in sequence, for tests and fast twins.
        drop_every: Drop every ``drop_every``-th frame (frame indices ``drop_every - 1``,
            ``2 drop_every - 1``, ...); 0 drops none.
        drop_prob: Probability that a frame is dropped (independently, from ``seed``).
        occlude: Marker indices to hide under an opaque blob (a hand).
        occlude_from: First frame index at which they are hidden.
        occlude_until: First frame index at which they are visible again; ``None`` means never.
        occlude_radius_px: Radius of the blob over each hidden marker (px).
        noise_std: Standard deviation of Gaussian noise added to every pixel (uint8 levels).
        seed: Seed of the drops and the noise.
        shadows: Render shadows. Off by default: the lamp is straight above, so they fall under
            the geoms anyway, and in software OpenGL (Mesa llvmpipe) they cost about 90 ms of a
            130 ms frame.
        multisamples: Multisample anti-aliasing samples (0 = none), overriding the model's
            (4). Off by default: 24 ms a frame in software OpenGL, and the marker centroids are
            as accurate without it (0.18 against 0.22 mm RMS over 40 twin frames).
        marker_rgba: The markers' colour ``(r, g, b, a)`` in [0, 1]; ``None``: the model's red.
        light_diffuse: The lamp's diffuse colour ``(r, g, b)`` in [0, 1] (its intensity and
            tint); ``None``: the model's (0.7 grey).
        light_ambient: The lamp's ambient colour; ``None``: the model's (none).
        headlight_diffuse: The viewer's headlight's diffuse colour; ``None``: the model's (0.4).
        headlight_ambient: The headlight's ambient colour; ``None``: the model's (0.1).
    """

    width: int = 640
    height: int = 480
    fps: float = 30.0
    camera: str = "overhead"
    realtime: bool = False
    drop_every: int = 0
    drop_prob: float = 0.0
    occlude: tuple[int, ...] = ()
    occlude_from: int = 0
    occlude_until: int | None = None
    occlude_radius_px: float = 10.0
    noise_std: float = 0.0
    seed: int = 0
    shadows: bool = False
    multisamples: int = 0
    marker_rgba: tuple[float, float, float, float] | None = None
    light_diffuse: tuple[float, float, float] | None = None
    light_ambient: tuple[float, float, float] | None = None
    headlight_diffuse: tuple[float, float, float] | None = None
    headlight_ambient: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if not (isinstance(value, int) and 16 <= value <= 8192):
                raise HardwareError(f"sim camera {name}={value!r} must be an integer in [16, 8192]")
        if not (isinstance(self.fps, (int, float)) and math.isfinite(self.fps) and 0 < self.fps <= 1000):
            raise HardwareError(f"sim camera fps={self.fps!r} must be in (0, 1000]")
        if not (isinstance(self.camera, str) and self.camera):
            raise HardwareError(f"sim camera camera={self.camera!r} must name a camera of the model")
        if not (isinstance(self.drop_every, int) and self.drop_every >= 0 and self.drop_every != 1):
            raise HardwareError(
                f"sim camera drop_every={self.drop_every!r} must be 0 (no drops) or an integer >= 2"
            )
        if not (isinstance(self.drop_prob, (int, float)) and 0.0 <= self.drop_prob <= 1.0):
            raise HardwareError(f"sim camera drop_prob={self.drop_prob!r} must be in [0, 1]")
        occlude = tuple(self.occlude)
        bad = [i for i in occlude if not (isinstance(i, (int, np.integer)) and 0 <= i < N_KEYPOINTS)]
        if bad:
            raise HardwareError(
                f"sim camera occlude={occlude!r}: marker indices must be in [0, {N_KEYPOINTS - 1}]"
            )
        object.__setattr__(self, "occlude", tuple(int(i) for i in occlude))
        if not (isinstance(self.occlude_from, int) and self.occlude_from >= 0):
            raise HardwareError(f"sim camera occlude_from={self.occlude_from!r} must be a frame index >= 0")
        if self.occlude_until is not None and not (
            isinstance(self.occlude_until, int) and self.occlude_until > self.occlude_from
        ):
            raise HardwareError(
                f"sim camera occlude_until={self.occlude_until!r} must be None or a frame index "
                f"> occlude_from={self.occlude_from}"
            )
        if not (math.isfinite(self.occlude_radius_px) and 0 < self.occlude_radius_px <= 500):
            raise HardwareError(
                f"sim camera occlude_radius_px={self.occlude_radius_px!r} must be in (0, 500]"
            )
        if not (
            isinstance(self.noise_std, (int, float))
            and math.isfinite(self.noise_std)
            and 0 <= self.noise_std <= 100
        ):
            raise HardwareError(f"sim camera noise_std={self.noise_std!r} must be in [0, 100] grey levels")
        if not (isinstance(self.multisamples, int) and 0 <= self.multisamples <= 16):
            raise HardwareError(
                f"sim camera multisamples={self.multisamples!r} must be an integer in [0, 16]"
            )
        for name, size in APPEARANCE.items():
            value = getattr(self, name)
            if value is None:
                continue
            ok = isinstance(value, tuple) and len(value) == size
            if not (ok and all(isinstance(c, (int, float)) and 0.0 <= c <= 1.0 for c in value)):
                raise HardwareError(
                    f"sim camera {name}={value!r} must be {size} numbers in [0, 1], or left out"
                )
            object.__setattr__(self, name, tuple(float(c) for c in value))

    def occluded(self, index: int) -> bool:
        """Whether frame ``index`` hides the ``occlude`` markers."""
        return (
            bool(self.occlude)
            and index >= self.occlude_from
            and (self.occlude_until is None or index < self.occlude_until)
        )


class SimCamera(Device):
    """A :class:`~dlotk.hw.base.Camera` that renders a MuJoCo model from one of its cameras.

    Args:
        model: The twin's compiled model (with a fixed camera named ``config.camera``).
        data: Zero-argument callable returning the ``mujoco.MjData`` to draw; called at every
            frame, so it may hand out a new data object each time. Only its positions
            (``qpos``, mocap poses) are read; the kinematics are recomputed on a private copy.
        config: Size, rate and faults.
        name: The camera's name in logs.

    Raises:
        HardwareError: The model has no such camera, the camera is not fixed in the world or not
            a plain perspective camera, or the image exceeds the model's offscreen buffer.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: Callable[[], mujoco.MjData],
        config: SimCameraConfig | None = None,
        name: str = "sim_overhead",
    ) -> None:
        self.name = name
        self.config = config or SimCameraConfig()
        self.model = model
        self._source = data
        cfg = self.config
        cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cfg.camera)
        if cam < 0:
            raise HardwareError(f"sim camera: the model has no camera named {cfg.camera!r}")
        if model.cam_bodyid[cam] != 0 or model.cam_mode[cam] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
            raise HardwareError(
                f"sim camera: camera {cfg.camera!r} must be fixed in the world body (mode fixed)"
            )
        if model.cam_projection[cam] != 0 or np.any(model.cam_sensorsize[cam] > 0):
            raise HardwareError(
                f"sim camera: camera {cfg.camera!r} must be a perspective camera defined by fovy "
                "(no orthographic projection, no sensorsize/focal intrinsics)"
            )
        if cfg.width > model.vis.global_.offwidth or cfg.height > model.vis.global_.offheight:
            raise HardwareError(
                f"sim camera: {cfg.width}x{cfg.height} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight} (<visual><global offwidth offheight>)"
            )
        self._cam = cam
        self._data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, self._data)
        mujoco.mj_camlight(model, self._data)
        # Pinhole model of MuJoCo's camera: square pixels, focal length from the vertical field
        # of view, principal point at the image centre (pixel centres at integers, as OpenCV).
        f = 0.5 * cfg.height / math.tan(math.radians(float(model.cam_fovy[cam])) / 2)
        self.intrinsics = np.array(
            [[f, 0.0, (cfg.width - 1) / 2], [0.0, f, (cfg.height - 1) / 2], [0.0, 0.0, 1.0]]
        )
        """``(3, 3)`` camera matrix K (OpenCV's convention)."""
        # MuJoCo's camera looks along its -z with +y up; OpenCV's looks along +z with +y down.
        R_world_cam = self._data.cam_xmat[cam].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        self.rotation = R_world_cam.T
        """``(3, 3)`` world -> camera rotation (OpenCV's camera frame)."""
        self.translation = -self.rotation @ self._data.cam_xpos[cam]
        """``(3,)`` world -> camera translation (m)."""
        self._markers = np.array(
            [
                mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, MARKER_GEOM.format(i))
                for i in range(N_KEYPOINTS)
            ]
        )
        self._renderer: mujoco.Renderer | None = None
        drops, noise = np.random.SeedSequence(cfg.seed).spawn(2)
        # Separate streams, so that the drops do not depend on the noise setting or vice versa.
        self._drop_rng = np.random.default_rng(drops)
        self._noise_rng = np.random.default_rng(noise)
        self._index = 0
        self._last: Frame | None = None
        self._next_slot = 0.0
        self.dropped = 0
        """Frames dropped so far."""

    # -- Camera protocol -------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        """Whether the renderer is open."""
        return self._renderer is not None

    def connect(self) -> None:
        """Open the offscreen renderer (needs an OpenGL context, e.g. ``MUJOCO_GL=egl``).

        Raises:
            HardwareError: No renderer opens with the OpenGL backend in use (one line naming
                it, see :func:`dlotk.gl.open_renderer`).
        """
        if self._renderer is not None:
            return
        # The renderer gets a copy of the model, so that its quality setting stays out of the
        # caller's model (the copy is the same model, so the caller's data fits it).
        render_model = copy.copy(self.model)
        render_model.vis.quality.offsamples = self.config.multisamples
        self._dress(render_model)
        self._renderer = open_renderer(
            render_model, self.config.height, self.config.width, "sim camera", HardwareError
        )
        self._next_slot = time.monotonic()

    def disconnect(self) -> None:
        """Close the renderer (idempotent)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def read(self, timeout: float = 1.0) -> Frame:
        """The next frame, skipping dropped ones, within ``timeout`` seconds of frame periods.

        Raises:
            StaleFrameError: Every frame in ``timeout`` was dropped.
            HardwareError: The camera is not connected.
        """
        slots = max(1, math.floor(timeout * self.config.fps + 1e-9))
        for _ in range(slots):
            if self.config.realtime:
                self._wait_for_slot()
            frame = self._capture()
            if frame is not None:
                return frame
        raise StaleFrameError(
            f"camera {self.name}: no frame within {timeout:g} s ({slots} frame(s) dropped in a row)"
        )

    def read_latest(self, max_age: float) -> Frame:
        """The newest frame, if captured at most ``max_age`` seconds ago.

        Without ``realtime`` a call captures a new frame (the next in sequence); with it, only
        once a frame period has passed since the last one. A dropped frame leaves the previous
        one as the newest.

        Raises:
            StaleFrameError: The newest frame is older than ``max_age``, or there is none.
            HardwareError: The camera is not connected.
        """
        now = time.monotonic()
        if not self.config.realtime or now >= self._next_slot:
            if self.config.realtime:
                self._next_slot = max(self._next_slot + 1 / self.config.fps, now)
            self._capture()
        return fresh_frame(self._last, max_age, f"camera {self.name}")

    # -- geometry --------------------------------------------------------------------------
    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels ``(..., 2)`` (``u`` right, ``v`` down) of world points ``(..., 3)`` (m)."""
        p = np.asarray(points, dtype=np.float64)
        cam = p @ self.rotation.T + self.translation
        uvw = cam @ self.intrinsics.T
        return uvw[..., :2] / uvw[..., 2:3]

    def marker_height(self) -> float:
        """Height (m) of the markers' top faces in the model's reference pose."""
        ids = self._markers
        if np.any(ids < 0):
            raise HardwareError(f"sim camera: the model has no marker geoms ({MARKER_GEOM.format(0)!r}, ...)")
        top = self._data.geom_xpos[ids, 2] + self.model.geom_size[ids, 1]
        return float(np.mean(top))

    def calibration(
        self, plane_height: float | None = None, arm_bases: np.ndarray | None = None
    ) -> Calibration:
        """The exact pixel -> table homography of this camera on the plane ``z = plane_height``.

        Args:
            plane_height: Height of the plane (m); the markers' top faces by default.
            arm_bases: The arms' base poses in the table frame; zeros (the twin's arms are
                commanded in the table frame) by default.
        """
        h = self.marker_height() if plane_height is None else float(plane_height)
        # Table point (x, y) at height h -> camera: R [x, y, h] + t = R[:, :2] [x, y] + (R[:, 2] h + t).
        table_to_pixel = self.intrinsics @ np.column_stack(
            [self.rotation[:, 0], self.rotation[:, 1], self.rotation[:, 2] * h + self.translation]
        )
        return Calibration(
            homography=np.linalg.inv(table_to_pixel),
            plane_height=h,
            arm_bases=np.zeros((2, 3)) if arm_bases is None else np.asarray(arm_bases, dtype=np.float64),
            image_size=(self.config.width, self.config.height),
            rms_px=0.0,
            source=f"twin camera {self.config.camera!r} model",
        )

    def marker_pixels(self, data: mujoco.MjData | None = None) -> np.ndarray:
        """Pixels ``(13, 2)`` of the markers' top-face centres in ``data`` (the source's state by default)."""
        return self._marker_pixels(self._sync(data if data is not None else self._source()))

    def describe(self) -> dict[str, Any]:
        """What this camera is, for ``dlotk rig check``: kind, mode and appearance."""
        cfg = self.config
        return {
            "kind": "twin (MuJoCo render)",
            "name": self.name,
            "serial": None,
            "width": cfg.width,
            "height": cfg.height,
            "fps": cfg.fps,
            "exposure": None,
            "auto_exposure": None,
            **{name: getattr(cfg, name) for name in APPEARANCE if getattr(cfg, name) is not None},
        }

    # -- internals -------------------------------------------------------------------------
    def _dress(self, model: mujoco.MjModel) -> None:
        """Apply the configured marker colour and light to ``model`` (the renderer's copy)."""
        cfg = self.config
        if cfg.marker_rgba is not None:
            if np.any(self._markers < 0):
                raise HardwareError(
                    f"sim camera: the model has no marker geoms ({MARKER_GEOM.format(0)!r}, ...) to colour"
                )
            model.geom_rgba[self._markers] = cfg.marker_rgba
        # Every lamp of the model (dlotk's has one, straight above the table).
        if cfg.light_diffuse is not None:
            model.light_diffuse[:] = cfg.light_diffuse
        if cfg.light_ambient is not None:
            model.light_ambient[:] = cfg.light_ambient
        if cfg.headlight_diffuse is not None:
            model.vis.headlight.diffuse[:] = cfg.headlight_diffuse
        if cfg.headlight_ambient is not None:
            model.vis.headlight.ambient[:] = cfg.headlight_ambient

    def _marker_pixels(self, d: mujoco.MjData) -> np.ndarray:
        ids = self._markers
        if np.any(ids < 0):
            raise HardwareError(f"sim camera: the model has no marker geoms ({MARKER_GEOM.format(0)!r}, ...)")
        # A cylinder's half-height is its size[1], along its local z.
        top = d.geom_xpos[ids] + d.geom_xmat[ids].reshape(-1, 3, 3)[:, :, 2] * self.model.geom_size[ids, 1:2]
        return self.project(top)

    def _sync(self, src: mujoco.MjData) -> mujoco.MjData:
        """The private data at ``src``'s positions, with kinematics and camera poses computed."""
        d = self._data
        d.qpos[:] = src.qpos
        d.mocap_pos[:] = src.mocap_pos
        d.mocap_quat[:] = src.mocap_quat
        d.time = src.time
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)
        return d

    def _wait_for_slot(self) -> None:
        now = time.monotonic()
        if self._next_slot > now:
            time.sleep(self._next_slot - now)
        self._next_slot = max(self._next_slot + 1 / self.config.fps, time.monotonic() - 0.5 / self.config.fps)

    def _dropped(self, index: int) -> bool:
        cfg = self.config
        by_period = cfg.drop_every > 0 and (index + 1) % cfg.drop_every == 0
        by_chance = bool(self._drop_rng.random() < cfg.drop_prob)
        return by_period or by_chance

    def _capture(self) -> Frame | None:
        """Render the next frame; ``None`` (and the index advanced) if it is dropped."""
        if self._renderer is None:
            raise HardwareError(f"camera {self.name} is not connected; call connect() first")
        index = self._index
        self._index += 1
        if self._dropped(index):
            self.dropped += 1
            # The source is called once per frame slot, dropped or not: the twin advances its
            # physics on every call, so the scene moves on while a frame is lost, as a real one does.
            self._source()
            return None
        stamp, wall = time.monotonic(), time.time()
        d = self._sync(self._source())
        self._renderer.update_scene(d, camera=self._cam)
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.config.shadows
        rgb = self._renderer.render()
        image = np.ascontiguousarray(rgb[:, :, ::-1])
        cfg = self.config
        if cfg.occluded(index):
            pixels = self._marker_pixels(d)
            for i in cfg.occlude:
                u, v = pixels[i]
                cv2.circle(
                    image, (round(u), round(v)), round(cfg.occlude_radius_px), OCCLUDER_BGR, -1, cv2.LINE_AA
                )
        if cfg.noise_std > 0:
            # In float32 and in place: half the time of float64 (about 10 ms a frame here).
            noisy = self._noise_rng.standard_normal(image.shape, dtype=np.float32)
            noisy *= cfg.noise_std
            noisy += image
            np.rint(noisy, out=noisy)
            np.clip(noisy, 0, 255, out=noisy)
            image = noisy.astype(np.uint8)
        frame = Frame(image=image, stamp=stamp, wall_time=wall, index=index)
        self._last = frame
        return frame
