"""Cameras above the table: any OpenCV capture device, and Intel RealSense colour streams.

Both run a background capture thread that keeps only the newest :class:`Frame`, so the
rig's loop never works on a frame that waited in a driver queue, and a slow loop shows up
as gaps in the frame index rather than as growing latency. The thread that dies (a device
unplugged, a stream that stalls, a frame of the wrong size) leaves its error behind, and the
next read raises it as a :class:`HardwareError` instead of waiting for a frame that will not
come.

Clocks: a frame's ``stamp`` is ``time.monotonic()`` when the capture thread received it, so
the driver's and the bus's latency before that point is not included.

Frame index: the RealSense index is the device's frame counter (from the first frame
received), so a gap counts frames the device produced and nobody read; the OpenCV index
counts frames the capture thread received, so a gap counts frames the loop did not read
(frames the OpenCV driver itself dropped are not visible).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Literal

import cv2
import numpy as np

from dlotk.hw.base import Camera, Device, Frame, HardwareError, StaleFrameError, fresh_frame, require
from dlotk.hw.config import CameraConfig

logger = logging.getLogger(__name__)

CameraKind = Literal["opencv", "realsense"]


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


_Grab = tuple[np.ndarray, int | None]
"""An image and the device's frame number (``None`` where the device has none)."""


class _ThreadedCamera(Device):
    """A camera whose capture thread keeps the newest frame; subclasses open, grab and close."""

    kind = "camera"

    def __init__(self, name: str, config: CameraConfig) -> None:
        self.name = name
        self.config = config
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._returned = -1  # index of the last frame handed out
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._connected = False
        self._first_number: int | None = None
        self._problem = ""  # the last transient failure, for the stall message
        self._device: dict[str, Any] = {}  # what the device said about itself on open

    # -- the device, per subclass --------------------------------------------------------------

    def _open(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def _grab(self) -> _Grab | None:  # pragma: no cover - overridden
        """One frame, or ``None`` if none came this time (the thread retries until the stall timeout)."""
        raise NotImplementedError

    def _close(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    # -- lifecycle ------------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        """Whether the camera is streaming (its capture thread may since have failed; reads say so)."""
        return self._connected

    def _where(self) -> str:
        return f"{self.kind} camera {self.name!r}"

    def describe(self) -> dict[str, Any]:
        """What the camera is and how it streams, for ``dlotk rig check``.

        The configured mode, overridden by what the device reported when it was opened
        (its serial number, product name, reported rate and exposure), where it did.
        """
        cfg = self.config
        return {
            "kind": self.kind,
            "name": self.name,
            "serial": cfg.serial,
            "width": cfg.width,
            "height": cfg.height,
            "fps": cfg.fps,
            "exposure": cfg.exposure,
            "auto_exposure": cfg.auto_exposure,
            **self._device,
        }

    def connect(self) -> None:
        """Open the device, check the first frame's size and start the capture thread (idempotent).

        Raises:
            HardwareError: The device cannot be opened, delivers no frame within the stall
                timeout, or delivers frames of another size than configured.
        """
        if self._connected:
            return
        self._open()
        try:
            first = self._first_grab()
            self._check_image(first[0])
        except BaseException:
            self._safe_close()
            raise
        with self._cond:
            self._latest, self._returned, self._error = None, -1, None
            self._first_number = None
            self._publish(first, time.monotonic(), time.time())
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
        self._connected = True
        self._thread.start()

    def _first_grab(self) -> _Grab:
        deadline = time.monotonic() + self.config.stall_timeout
        while True:
            got = self._grab()
            if got is not None:
                return got
            if time.monotonic() > deadline:
                detail = f": {self._problem}" if self._problem else ""
                raise HardwareError(
                    f"{self._where()}: no frame within {self.config.stall_timeout:g} s of opening{detail}"
                )
            time.sleep(0.005)

    def disconnect(self) -> None:
        """Stop the capture thread and the device (idempotent)."""
        if not self._connected and self._thread is None:
            return
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            # A grab returns within the stall timeout at the latest.
            thread.join(timeout=self.config.stall_timeout + 1.0)
            if thread.is_alive():
                logger.warning("%s: capture thread did not stop; closing the device anyway", self._where())
        self._safe_close()
        with self._cond:
            self._connected = False
            self._cond.notify_all()

    def _safe_close(self) -> None:
        try:
            self._close()
        except Exception as exc:
            logger.warning("%s: closing the device failed: %s", self._where(), _one_line(exc))

    # -- the capture thread ---------------------------------------------------------------------

    def _run(self) -> None:
        last = time.monotonic()
        try:
            while not self._stop.is_set():
                got = self._grab()
                now = time.monotonic()
                if got is None:
                    if now - last > self.config.stall_timeout:
                        detail = f" (last error: {self._problem})" if self._problem else ""
                        raise HardwareError(f"no frame for {now - last:.1f} s{detail}")
                    time.sleep(0.002)  # a device that fails fast must not spin a core
                    continue
                self._check_image(got[0])
                last = now
                with self._cond:
                    self._publish(got, now, time.time())
        except Exception as exc:
            with self._cond:
                self._error = exc
                self._cond.notify_all()

    def _check_image(self, image: np.ndarray) -> None:
        want = (self.config.height, self.config.width, 3)
        if image.shape != want or image.dtype != np.uint8:
            raise HardwareError(
                f"{self._where()} delivers {image.dtype} images of shape {image.shape}, "
                f"not the configured {want} uint8 (width {self.config.width}, height {self.config.height})"
            )

    def _publish(self, got: _Grab, stamp: float, wall_time: float) -> None:
        """Make ``got`` the newest frame; the caller holds the condition."""
        image, number = got
        prev = -1 if self._latest is None else self._latest.index
        if number is None:
            index = prev + 1
        else:
            if self._first_number is None:
                self._first_number = number
            # The device's counter shows its drops; one that goes backwards (a restarted
            # stream) must still give increasing indices, or read() would skip frames.
            index = max(prev + 1, number - self._first_number)
        self._latest = Frame(image=image, stamp=stamp, wall_time=wall_time, index=index)
        self._cond.notify_all()

    # -- reads ----------------------------------------------------------------------------------

    def _check_alive(self) -> None:
        """Raise the capture thread's error, or that the camera is closed; the caller holds the condition."""
        if self._error is not None:
            detail = _one_line(self._error).removeprefix(self._where()).lstrip(": ")
            raise HardwareError(f"{self._where()}: capture stopped: {detail}") from self._error
        if not self._connected:
            raise HardwareError(f"{self._where()} is not connected; call connect() first")

    def read(self, timeout: float = 1.0) -> Frame:
        """The next frame not returned before, waiting up to ``timeout`` seconds.

        Frames that arrived while nobody read are skipped: this is the newest one, and its
        index tells how many were missed.

        Raises:
            StaleFrameError: No new frame arrived in time.
            HardwareError: The camera is not connected, or its capture thread failed.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                self._check_alive()
                frame = self._latest
                if frame is not None and frame.index > self._returned:
                    self._returned = frame.index
                    return frame
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise StaleFrameError(f"{self._where()}: no new frame within {timeout:.3f} s")
                self._cond.wait(remaining)

    def read_latest(self, max_age: float) -> Frame:
        """The newest frame, if it was captured at most ``max_age`` seconds ago.

        It may be a frame returned before; :meth:`read` after it waits for a newer one.

        Raises:
            StaleFrameError: The newest frame is older, or there is none.
            HardwareError: The camera is not connected, or its capture thread failed.
        """
        with self._cond:
            self._check_alive()
            frame = fresh_frame(self._latest, max_age, self._where())
            self._returned = max(self._returned, frame.index)
            return frame


# --- OpenCV -----------------------------------------------------------------------------------

CaptureFactory = Callable[[int | str], Any]
"""``device -> cv2.VideoCapture``-like object."""


def _default_capture(device: int | str) -> Any:
    return cv2.VideoCapture(device)


class OpenCVCamera(_ThreadedCamera):
    """A camera read through ``cv2.VideoCapture`` (USB webcams, V4L2 devices, video files, streams).

    Args:
        name: The camera's name in logs and messages.
        config: Size, rate, device and exposure.
        capture_factory: Builds the capture from ``config.device``; the default is
            ``cv2.VideoCapture`` (tests inject fakes).
    """

    kind = "OpenCV"

    def __init__(
        self, name: str, config: CameraConfig, capture_factory: CaptureFactory | None = None
    ) -> None:
        super().__init__(name, config)
        self._factory = capture_factory or _default_capture
        self._cap: Any = None

    def _open(self) -> None:
        cfg = self.config
        try:
            cap = self._factory(cfg.device)
        except Exception as exc:
            raise HardwareError(
                f"{self._where()}: cannot open device {cfg.device!r}: {_one_line(exc)}"
            ) from exc
        if not cap.isOpened():
            cap.release()
            raise HardwareError(f"{self._where()}: cannot open device {cfg.device!r}")
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, float(cfg.width))
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, float(cfg.height))
        cap.set(cv2.CAP_PROP_FPS, float(cfg.fps))
        # One buffered frame at most: the capture thread drains the device anyway, and a deep
        # driver queue would only add latency. Not every backend supports it, hence no check.
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1.0)
        manual = cfg.manual_exposure
        # V4L2's convention (the rig's Linux machines): 1 is manual, 3 is aperture priority.
        if manual is not None and not cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1.0 if manual else 3.0):
            logger.warning("%s: the device did not accept the auto-exposure setting", self._where())
        if cfg.exposure is not None and not cap.set(cv2.CAP_PROP_EXPOSURE, float(cfg.exposure)):
            logger.warning("%s: the device did not accept exposure %g", self._where(), cfg.exposure)
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if (width, height) != (cfg.width, cfg.height):
            cap.release()
            raise HardwareError(
                f"{self._where()}: device {cfg.device!r} gives {width}x{height}, "
                f"not the configured {cfg.width}x{cfg.height}"
            )
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        # Many drivers report 0 or the nominal rate whatever they deliver; the stamps tell the truth.
        if fps > 0 and abs(fps - cfg.fps) > 0.5:
            logger.warning(
                "%s: the device reports %.1f fps, not the configured %d", self._where(), fps, cfg.fps
            )
        self._device = {"device": cfg.device, "reported_fps": fps if fps > 0 else None}
        exposure = float(cap.get(cv2.CAP_PROP_EXPOSURE))
        if exposure:  # 0 is what a backend without the property says
            self._device["exposure"] = exposure
        with contextlib.suppress(Exception):  # not every capture (nor a test's fake) names its backend
            self._device["backend"] = str(cap.getBackendName())
        self._cap = cap

    def _grab(self) -> _Grab | None:
        ok, image = self._cap.read()
        if not ok or image is None:
            self._problem = "the device returned no image"
            return None
        return np.asarray(image), None

    def _close(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()


# --- RealSense --------------------------------------------------------------------------------


class RealSenseCamera(_ThreadedCamera):
    """The colour stream of an Intel RealSense camera, through ``pyrealsense2``.

    Args:
        name: The camera's name in logs and messages.
        config: Size, rate, serial number and exposure.
        rs: The ``pyrealsense2`` module or a stand-in (tests); imported on connect if ``None``.
    """

    kind = "RealSense"

    # A short wait per grab keeps disconnect() prompt; the stall timeout decides when to give up.
    _WAIT_MS = 200

    def __init__(self, name: str, config: CameraConfig, rs: Any = None) -> None:
        super().__init__(name, config)
        self._rs = rs
        self._pipeline: Any = None

    def _open(self) -> None:
        rs = self._rs if self._rs is not None else require("pyrealsense2", "the RealSense camera")
        self._rs = rs  # describe() reads the exposure options through it
        cfg = self.config
        serial = f" (serial {cfg.serial})" if cfg.serial else ""
        pipeline = rs.pipeline()
        rs_config = rs.config()
        if cfg.serial:
            rs_config.enable_device(cfg.serial)
        rs_config.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.bgr8, cfg.fps)
        try:
            profile = pipeline.start(rs_config)
        except Exception as exc:
            raise HardwareError(
                f"{self._where()}{serial}: cannot start a {cfg.width}x{cfg.height} bgr8 stream "
                f"at {cfg.fps} fps: {_one_line(exc)}"
            ) from exc
        self._pipeline = pipeline
        self._device = self._device_info(rs, profile)
        try:
            manual = cfg.manual_exposure
            if manual is not None or cfg.exposure is not None:
                sensor = profile.get_device().first_color_sensor()
                if manual is not None:
                    sensor.set_option(rs.option.enable_auto_exposure, 0.0 if manual else 1.0)
                if cfg.exposure is not None:
                    sensor.set_option(rs.option.exposure, float(cfg.exposure))
        except Exception as exc:
            self._safe_close()
            raise HardwareError(
                f"{self._where()}{serial}: cannot set the exposure: {_one_line(exc)}"
            ) from exc

    def _device_info(self, rs: Any, profile: Any) -> dict[str, Any]:
        """Serial number, product and firmware of the device streaming (what it reports of them)."""
        info: dict[str, Any] = {}
        try:
            device = profile.get_device()
            for key, field in (
                ("serial", "serial_number"),
                ("product", "name"),
                ("firmware", "firmware_version"),
            ):
                info[key] = str(device.get_info(getattr(rs.camera_info, field)))
        except Exception as exc:  # a device (or stand-in) that cannot say is still a camera
            logger.debug("%s: no device info: %s", self._where(), _one_line(exc))
        return info

    def _read_exposure(self) -> None:
        """The colour sensor's exposure and auto-exposure as the device has them now."""
        rs = self._rs
        try:
            sensor = self._pipeline.get_active_profile().get_device().first_color_sensor()
            self._device["exposure"] = float(sensor.get_option(rs.option.exposure))
            self._device["auto_exposure"] = bool(sensor.get_option(rs.option.enable_auto_exposure))
        except Exception as exc:
            logger.debug("%s: exposure not readable: %s", self._where(), _one_line(exc))

    def describe(self) -> dict[str, Any]:
        """As :meth:`_ThreadedCamera.describe`, with the exposure read from the device now."""
        if self._pipeline is not None:
            self._read_exposure()
        return super().describe()

    def _grab(self) -> _Grab | None:
        try:
            frames = self._pipeline.wait_for_frames(self._WAIT_MS)
        except RuntimeError as exc:  # librealsense's timeout ("Frame didn't arrive within ...")
            self._problem = _one_line(exc)
            return None
        color = frames.get_color_frame()
        if not color:
            self._problem = "a frame set without a colour frame"
            return None
        # A copy: the frame's buffer belongs to librealsense's small pool, which stalls the
        # stream if frames are held, and the Frame must outlive it.
        image = np.asanyarray(color.get_data()).copy()
        return image, int(color.get_frame_number())

    def _close(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            pipeline.stop()


def make_camera(kind: CameraKind, name: str, config: CameraConfig) -> Camera:
    """A camera of the given kind (not yet connected).

    Args:
        kind: ``"opencv"`` or ``"realsense"``.
        name: The camera's name in logs and messages.
        config: What it is asked to deliver.

    Raises:
        ValueError: An unknown kind.
    """
    if kind == "opencv":
        return OpenCVCamera(name, config)
    if kind == "realsense":
        return RealSenseCamera(name, config)
    raise ValueError(f"camera kind {kind!r} is not one of 'opencv', 'realsense'")
