"""The rig configuration file: robots, frames, limits, camera, markers, calibration, loop.

A rig is described by one TOML file (see ``datasets/rigs/example.toml``), validated on load:
every unknown key, wrong type or out-of-range value is reported with the file and the
field's path, e.g. ``rig.toml: arms.right: max_speed=2.0 m/s is out of range (0, 1]``.

Layout::

    name = "ur5-ur5e-d415"
    dlo_length = 0.5                 # m; the controllers' DLO
    stretch_limit = 1.01             # gripper distance / DLO length
    calibration = "calibration.json" # relative to this file

    [loop]                           # LoopConfig: decision_period, max_lost_frames, ...
    [camera]                         # kind = "realsense" | "opencv", then CameraConfig
    [tracker]                        # TrackerConfig: marker colours, blob sizes, ...
    [arms.left]                      # driver = "ur", box, max_speed, max_yaw_rate, then URArmConfig
    [arms.right]

``--rig sim-twin`` needs no file: :func:`sim_twin_config` builds the twin's configuration.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from dlotk.constants import CONTROLLERS, EPS_SUCCESS, N_KEYPOINTS
from dlotk.errors import DlotkError
from dlotk.eval.episode_settings import (
    eps_setting,
    live_any_host_setting,
    live_setting,
    live_url_setting,
    max_steps_setting,
    plots_setting,
    replay_setting,
    stall_steps_setting,
)
from dlotk.hw.base import HardwareError
from dlotk.hw.limits import ArmLimits
from dlotk.settings import check_settings, setting
from dlotk.sim.config import EnvConfig, WorkspaceBox

if TYPE_CHECKING:
    from dlotk.hw.sim_camera import SimCameraConfig

SIM_TWIN = "sim-twin"
"""The ``--rig`` value that selects the simulated twin."""

ArmDriver = Literal["ur", "sim"]
CameraKind = Literal["realsense", "opencv", "sim"]


HSVRange = tuple[tuple[int, int, int], tuple[int, int, int]]

RED_HSV: tuple[HSVRange, ...] = (((0, 90, 60), (10, 255, 255)), ((170, 90, 60), (179, 255, 255)))
"""OpenCV HSV ranges (H in [0, 179], S and V in [0, 255]) of the red markers, both sides of
hue 0. Rendered markers have S of 100-255 and V of 110-255; the twin's grey gripper, white
table and blue cable have S below 60 or H near 110."""

StreamMode = Literal["servoL", "speedL"]


def _finite_vector(name: str, value: Any, size: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (size,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}={value!r} must be {size} finite numbers")
    return arr


def _check_range(name: str, value: float, lo: float, hi: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
        raise ValueError(f"{name}={value!r} is out of range [{lo:g}, {hi:g}]")


@dataclass(frozen=True)
class LoopConfig:
    """How one episode on the rig runs.

    Attributes:
        decision_period: Seconds between controller decisions (the simulator's control period).
        frame_period: Seconds per camera frame.
        max_steps: Decisions before the episode ends (``time_limit``).
        threshold: Success threshold on the tracked error (m).
        stop_on_success: End the episode at the first decision below the threshold.
        max_lost_frames: Frames in a row without usable tracking before a safety stop.
        frame_timeout: Seconds to wait for a frame before a safety stop.
        image_every: Log every n-th camera frame as JPEG (0: none).
        jpeg_quality: JPEG quality of logged frames (1-100).
    """

    decision_period: float = 0.2
    frame_period: float = 1.0 / 30.0
    max_steps: int = 250
    threshold: float = EPS_SUCCESS
    stop_on_success: bool = True
    max_lost_frames: int = 5
    frame_timeout: float = 1.0
    image_every: int = 1
    jpeg_quality: int = 80

    def __post_init__(self) -> None:
        for name, lo, hi in (
            ("decision_period", 1e-3, 10.0),
            ("frame_period", 1e-3, 1.0),
            ("threshold", 1e-5, 1.0),
            ("frame_timeout", 1e-3, 60.0),
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{name}={v!r} is out of range [{lo:g}, {hi:g}]")
        if self.frame_period > self.decision_period + 1e-9:
            raise ValueError(
                f"frame_period {self.frame_period:g} s is longer than decision_period {self.decision_period:g} s"
            )
        if not 1 <= self.max_steps <= 1_000_000:
            raise ValueError(f"max_steps={self.max_steps} is out of range [1, 1000000]")
        if not 0 <= self.max_lost_frames <= 10_000:
            raise ValueError(f"max_lost_frames={self.max_lost_frames} is out of range [0, 10000]")
        if not 0 <= self.image_every <= 10_000:
            raise ValueError(f"image_every={self.image_every} is out of range [0, 10000]")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality={self.jpeg_quality} is out of range [1, 100]")

    @property
    def frames_per_decision(self) -> int:
        """Camera frames per decision (at least one)."""
        return max(1, round(self.decision_period / self.frame_period))


@dataclass(frozen=True)
class URArmConfig:
    """How one UR arm is reached, where it stands and how it is streamed to.

    Attributes:
        host: The robot's IP address or host name.
        base_pose: Planar pose ``(x, y, yaw)`` of the robot's base frame in the table frame
            (m, m, rad); the base is assumed upright on the table.
        tool_z: Fixed height of the tool centre point in the base frame (m).
        tool_tilt: Fixed tilt as a rotation vector in the base frame: the tool's orientation
            when its yaw is 0. The default ``(pi, 0, 0)`` points the tool straight down.
        mode: ``"servoL"`` (stream target poses) or ``"speedL"`` (stream tool velocities).
        lookahead_time: servoL's lookahead time (s), UR's range [0.03, 0.2]; longer is
            smoother and lags more.
        gain: servoL's proportional gain, UR's range [100, 2000].
        speed: Tool speed passed to servoL (m/s); current ur_rtde ignores it.
        acceleration: Tool acceleration (m/s^2) of speedL (servoL ignores it).
        stop_deceleration: Deceleration of :meth:`URArm.stop` (m/s^2).
        frequency: RTDE frequency (Hz); ``None`` takes the robot's default (500 on e-Series,
            125 on CB3).
        z_tolerance: Largest distance (m) between the measured tool height and ``tool_z``
            before streaming is refused: the first target would jump the tool there.
        tilt_tolerance: The same for the tool's tilt (rad).
        watchdog_hz: If set, the control script stops the arm when no command arrives for
            ``1 / watchdog_hz`` seconds (ur_rtde's ``setWatchdog``); every
            :meth:`URArm.send_action` kicks it. Set it below the loop rate; a pause in the
            commands longer than that (a reset between episodes) stops the script, and the
            next command fails until the arm is reconnected.
    """

    host: str
    base_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tool_z: float = 0.2
    tool_tilt: tuple[float, float, float] = (math.pi, 0.0, 0.0)
    mode: StreamMode = "servoL"
    lookahead_time: float = 0.1
    gain: float = 300.0
    speed: float = 0.25
    acceleration: float = 0.5
    stop_deceleration: float = 2.0
    frequency: float | None = None
    z_tolerance: float = 0.01
    tilt_tolerance: float = 0.05
    watchdog_hz: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.host, str) and self.host.strip()):
            raise ValueError(f"host={self.host!r} must be a non-empty IP address or host name")
        _finite_vector("base_pose", self.base_pose, 3)
        _check_range("tool_z", self.tool_z, -2.0, 2.0)
        _finite_vector("tool_tilt", self.tool_tilt, 3)
        if self.mode not in ("servoL", "speedL"):
            raise ValueError(f"mode={self.mode!r} is not one of 'servoL', 'speedL'")
        _check_range("lookahead_time", self.lookahead_time, 0.03, 0.2)
        _check_range("gain", self.gain, 100.0, 2000.0)
        _check_range("speed", self.speed, 1e-3, 3.0)
        _check_range("acceleration", self.acceleration, 1e-3, 15.0)
        _check_range("stop_deceleration", self.stop_deceleration, 1e-2, 15.0)
        if self.frequency is not None:
            _check_range("frequency", self.frequency, 1.0, 500.0)
        _check_range("z_tolerance", self.z_tolerance, 1e-4, 0.1)
        _check_range("tilt_tolerance", self.tilt_tolerance, 1e-4, 0.5)
        if self.watchdog_hz is not None:
            _check_range("watchdog_hz", self.watchdog_hz, 0.1, 500.0)


# --- frame maps -------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraConfig:
    """What a camera is asked to deliver.

    Attributes:
        width: Image width (px).
        height: Image height (px).
        fps: Frame rate requested (Hz).
        device: OpenCV's device: a camera index (``0``) or a path or URL (``"/dev/video2"``).
        serial: RealSense serial number; ``None`` takes the first camera found.
        auto_exposure: Turn auto-exposure on or off; ``None`` leaves the device's setting.
        exposure: Manual exposure in the device's own units (the RealSense colour sensor's
            ``exposure`` option; OpenCV's ``CAP_PROP_EXPOSURE``, 100 microseconds on V4L2);
            setting it turns auto-exposure off.
        stall_timeout: Seconds without a frame after which the capture thread gives up and
            the next read raises; also the longest wait for the first frame on connect.
    """

    width: int = 640
    height: int = 480
    fps: int = 30
    device: int | str = 0
    serial: str | None = None
    auto_exposure: bool | None = None
    exposure: float | None = None
    stall_timeout: float = 2.0

    def __post_init__(self) -> None:
        for name, value, hi in (
            ("width", self.width, 8192),
            ("height", self.height, 8192),
            ("fps", self.fps, 1000),
        ):
            if not (isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= hi):
                raise ValueError(f"camera {name}={value!r} must be an integer in [1, {hi}]")
        if isinstance(self.device, bool) or not (
            (isinstance(self.device, int) and self.device >= 0)
            or (isinstance(self.device, str) and self.device)
        ):
            raise ValueError(f"camera device={self.device!r} must be an index >= 0 or a non-empty path")
        if self.serial is not None and not (isinstance(self.serial, str) and self.serial.strip()):
            raise ValueError(f"camera serial={self.serial!r} must be a non-empty string or None")
        if self.auto_exposure not in (None, True, False):
            raise ValueError(f"camera auto_exposure={self.auto_exposure!r} must be True, False or None")
        if self.exposure is not None:
            if not (
                isinstance(self.exposure, int | float) and math.isfinite(self.exposure) and self.exposure > 0
            ):
                raise ValueError(f"camera exposure={self.exposure!r} must be a positive number or None")
            if self.auto_exposure is True:
                raise ValueError("camera exposure is set, so auto_exposure must be False or None, not True")
        if not (
            isinstance(self.stall_timeout, int | float)
            and math.isfinite(self.stall_timeout)
            and 0.05 <= self.stall_timeout <= 60
        ):
            raise ValueError(f"camera stall_timeout={self.stall_timeout!r} s is out of range [0.05, 60]")

    @property
    def manual_exposure(self) -> bool | None:
        """Whether auto-exposure is to be turned off (True), on (False), or left alone (None)."""
        if self.exposure is not None:
            return True
        return None if self.auto_exposure is None else not self.auto_exposure


@dataclass(frozen=True)
class TrackerConfig:
    """Segmentation thresholds, blob filters and tracking limits of :class:`MarkerTracker`.

    Attributes:
        hsv_ranges: One to four ``((h, s, v) low, (h, s, v) high)`` ranges, inclusive, in
            OpenCV's HSV (H in [0, 179]); a pixel in any range is marker-coloured.
        min_area_px: Smallest blob kept (px), after the opening.
        max_area_px: Largest blob kept (px).
        min_fill: Smallest ratio of a blob's area to its bounding box's (a disc is 0.79; a
            thin streak, such as a red reflection along the cable, is lower).
        max_aspect: Largest ratio of the bounding box's long side to its short side.
        kernel_px: Side of the square opening kernel (px); 1 disables the opening.
        max_jump: Farthest a marker may move from its predicted position between two frames (m).
        lost_after: A marker unseen in this many consecutive frames makes the tracking lost.
        n_markers: Markers on the DLO, both ends included.
        max_gap: Longest link (in marker spacings) of the chain when ordering from scratch; a
            blob farther than that from all others is not part of the cable.
    """

    hsv_ranges: tuple[HSVRange, ...] = RED_HSV
    min_area_px: int = 8
    max_area_px: int = 600
    min_fill: float = 0.35
    max_aspect: float = 3.0
    kernel_px: int = 3
    max_jump: float = 0.02
    lost_after: int = 5
    n_markers: int = N_KEYPOINTS
    max_gap: float = 2.6

    def __post_init__(self) -> None:
        ranges = self.hsv_ranges
        if not (isinstance(ranges, tuple) and 1 <= len(ranges) <= 4):
            raise HardwareError(
                f"tracker hsv_ranges must be a tuple of 1 to 4 (low, high) ranges, got {ranges!r}"
            )
        for k, pair in enumerate(ranges):
            ok = isinstance(pair, tuple) and len(pair) == 2 and all(len(t) == 3 for t in pair)
            if not ok:
                raise HardwareError(f"tracker hsv_ranges[{k}]={pair!r} must be ((h, s, v), (h, s, v))")
            for t in pair:
                h, s, v = t
                if not (
                    all(isinstance(c, int) for c in t) and 0 <= h <= 179 and 0 <= s <= 255 and 0 <= v <= 255
                ):
                    raise HardwareError(
                        f"tracker hsv_ranges[{k}]={pair!r}: H must be in [0, 179], S and V in [0, 255] (integers)"
                    )
            if any(lo > hi for lo, hi in zip(pair[0], pair[1], strict=True)):
                raise HardwareError(f"tracker hsv_ranges[{k}]={pair!r}: each low must be <= its high")
        ints = {
            "min_area_px": (self.min_area_px, 1, 10**6),
            "max_area_px": (self.max_area_px, 1, 10**7),
            "kernel_px": (self.kernel_px, 1, 31),
            "lost_after": (self.lost_after, 1, 10**6),
            "n_markers": (self.n_markers, 3, 1000),
        }
        for name, (value, lo, hi) in ints.items():
            if not (isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi):
                raise HardwareError(f"tracker {name}={value!r} must be an integer in [{lo}, {hi}]")
        if self.max_area_px < self.min_area_px:
            raise HardwareError(
                f"tracker max_area_px={self.max_area_px} must be >= min_area_px={self.min_area_px}"
            )
        floats = {
            "min_fill": (self.min_fill, 0.0, 1.0),
            "max_aspect": (self.max_aspect, 1.0, 100.0),
            "max_jump": (self.max_jump, 1e-4, 1.0),
            "max_gap": (self.max_gap, 1.0, 10.0),
        }
        for name, (number, low, high) in floats.items():
            if not (isinstance(number, (int, float)) and math.isfinite(number) and low <= number <= high):
                raise HardwareError(f"tracker {name}={number!r} must be in [{low:g}, {high:g}]")


class RigConfigError(DlotkError):
    """A rig file that cannot be read or holds a bad value (the message names the field)."""


@dataclass(frozen=True)
class ArmSpec:
    """One arm of the rig.

    Attributes:
        driver: ``"ur"`` (RTDE) or ``"sim"`` (the twin).
        box: Workspace box of the gripper in the table frame.
        max_speed: Planar speed limit (m/s).
        max_yaw_rate: Yaw rate limit (rad/s).
        ur: The UR driver's settings (``driver = "ur"`` only).
    """

    driver: ArmDriver
    box: WorkspaceBox
    max_speed: float = 0.05
    max_yaw_rate: float = 0.25
    ur: URArmConfig | None = None

    def __post_init__(self) -> None:
        if self.driver not in ("ur", "sim"):
            raise ValueError(f"driver={self.driver!r} is not one of 'ur', 'sim'")
        if self.driver == "ur" and self.ur is None:
            raise ValueError("driver = 'ur' needs the robot's settings (host, base, ...) in the same table")
        self.limits  # noqa: B018 - validates the limits now, not at the first command

    @property
    def limits(self) -> ArmLimits:
        """The arm's command limits."""
        return ArmLimits(self.box, self.max_speed, self.max_yaw_rate)


@dataclass(frozen=True)
class RigConfig:
    """A whole rig (see the module docstring).

    Attributes:
        name: Rig name, recorded in every episode.
        arms: ``(left, right)``.
        camera_kind: ``"realsense"``, ``"opencv"`` or ``"sim"``.
        camera: The camera's settings (``CameraConfig``, or ``SimCameraConfig`` for the twin).
        tracker: Marker tracker settings.
        calibration: Calibration file (``None``: the twin's, computed from its camera model).
        loop: Control-loop settings.
        dlo_length: Length of the DLO (m).
        stretch_limit: Largest gripper distance as a multiple of the DLO length.
        source: The file it was read from.
    """

    name: str
    arms: tuple[ArmSpec, ArmSpec]
    camera_kind: CameraKind
    camera: CameraConfig | SimCameraConfig
    tracker: TrackerConfig
    calibration: Path | None = None
    loop: LoopConfig = field(default_factory=LoopConfig)
    dlo_length: float = 0.5
    stretch_limit: float = 1.01
    source: str = ""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dlo_length) and 0.05 <= self.dlo_length <= 5.0):
            raise ValueError(f"dlo_length={self.dlo_length!r} m is out of range [0.05, 5]")
        if not (math.isfinite(self.stretch_limit) and 1.0 <= self.stretch_limit <= 1.5):
            raise ValueError(f"stretch_limit={self.stretch_limit!r} is out of range [1, 1.5]")
        if self.camera_kind not in ("realsense", "opencv", "sim"):
            raise ValueError(f"camera kind={self.camera_kind!r} is not one of 'realsense', 'opencv', 'sim'")
        if self.camera_kind != "sim" and self.calibration is None:
            raise ValueError('a hardware rig needs a calibration file (calibration = "...")')

    @property
    def is_twin(self) -> bool:
        """Whether this is the simulated twin."""
        return self.camera_kind == "sim"

    def env(self, base: EnvConfig | None = None) -> EnvConfig:
        """The simulator settings the controllers assume, with this rig's boxes and stretch limit."""
        base = base or EnvConfig()
        material = dataclasses.replace(base.material, length=self.dlo_length)
        return dataclasses.replace(
            base,
            material=material,
            boxes=(self.arms[0].box, self.arms[1].box),
            stretch_limit=self.stretch_limit,
        )

    def to_json(self) -> dict[str, Any]:
        """Plain dict for the episode log."""
        return plain(self)


def plain(obj: Any) -> Any:
    """A dataclass (nested) as JSON-ready dicts and lists, paths as strings."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


# -- loading -----------------------------------------------------------------------------------


def _convert(tp: Any, value: Any, where: str) -> Any:
    """``value`` from TOML as type ``tp``: nested dataclasses, tuples, optionals, paths."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(args[0], value, where) if len(args) == 1 else value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise RigConfigError(f"{where}: expected a table, got {value!r}")
        return from_table(tp, value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise RigConfigError(f"{where}: expected a list, got {value!r}")
        items = typing.get_args(tp)
        if len(items) == 2 and items[1] is Ellipsis:
            return tuple(_convert(items[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(items) != len(value):
            raise RigConfigError(f"{where}: expected {len(items)} values, got {len(value)}")
        return tuple(
            _convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(items, value, strict=True))
        )
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise RigConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise RigConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool and not isinstance(value, bool):
        raise RigConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is str and not isinstance(value, str):
        raise RigConfigError(f"{where}: expected a string, got {value!r}")
    if tp is Path:
        return Path(value)
    return value


def from_table(cls: type, table: dict[str, Any], where: str) -> Any:
    """Build the dataclass ``cls`` from a TOML table, naming ``where`` in every error.

    Raises:
        RigConfigError: An unknown key, a missing required one, a wrong type or a value the
            dataclass's own validation refuses.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise RigConfigError(f"{where}: unknown key {unknown[0]!r}; valid keys: {', '.join(sorted(fields))}")
    kwargs = {k: _convert(hints[k], v, f"{where}.{k}" if where else k) for k, v in table.items()}
    missing = [
        n
        for n, f in fields.items()
        if n not in kwargs and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise RigConfigError(f"{where}: missing required key {missing[0]!r}")
    try:
        return cls(**kwargs)
    except (ValueError, TypeError, DlotkError) as exc:
        raise RigConfigError(f"{where}: {exc}") from None


def _arm(name: str, table: dict[str, Any], where: str) -> ArmSpec:
    table = dict(table)
    driver = table.pop("driver", None)
    if driver not in ("ur", "sim"):
        raise RigConfigError(f"{where}.driver: expected 'ur' or 'sim', got {driver!r}")
    own = {k: table.pop(k) for k in ("box", "max_speed", "max_yaw_rate") if k in table}
    if "box" not in own:
        raise RigConfigError(f"{where}: missing required key 'box' (x, y, yaw bounds in the table frame)")
    box = _convert(WorkspaceBox, own.pop("box"), f"{where}.box")
    ur = None
    if driver == "ur":
        # Checked here, not by from_table: its list of valid keys would leave out the arm's
        # own (driver, box, max_speed, max_yaw_rate) and so mislead whoever mistyped one.
        valid = sorted(
            {f.name for f in dataclasses.fields(URArmConfig)} | {"driver", "box", "max_speed", "max_yaw_rate"}
        )
        unknown = sorted(set(table) - set(valid))
        if unknown:
            raise RigConfigError(f"{where}: unknown key {unknown[0]!r}; valid keys: {', '.join(valid)}")
        ur = from_table(URArmConfig, table, where)
    elif table:
        raise RigConfigError(f"{where}: unknown key {sorted(table)[0]!r} for a simulated arm")
    try:
        return ArmSpec(driver, box, ur=ur, **{k: _convert(float, v, f"{where}.{k}") for k, v in own.items()})
    except (ValueError, TypeError) as exc:
        raise RigConfigError(f"{where}: {exc}") from None


def load_rig_config(path: Path | str, need_calibration: bool = True) -> RigConfig:
    """Read and validate a rig file: a hardware rig, or the twin described as one.

    A twin's file (``camera.kind = "sim"``, both arms ``driver = "sim"``) needs no
    calibration: the twin's is computed from its camera model. Its ``[camera]`` table holds
    :class:`~dlotk.hw.sim_camera.SimCameraConfig`'s settings (the markers' colour and the
    light among them).

    Args:
        path: The rig file.
        need_calibration: Refuse a hardware rig whose calibration file does not exist yet
            (``dlotk rig calibrate``, which writes it, passes ``False``).

    Raises:
        RigConfigError: The file is missing, is not TOML, or holds a bad value (named).
    """
    path = Path(path)
    if not path.is_file():
        raise RigConfigError(
            f"{path}: no such rig file; pass --rig sim-twin or a TOML file (see datasets/rigs/)"
        )
    try:
        body = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise RigConfigError(f"{path}: not a valid TOML file ({exc})") from None
    name = path.name
    top = dict(body)
    allowed = {"name", "dlo_length", "stretch_limit", "calibration", "loop", "camera", "tracker", "arms"}
    unknown = sorted(set(top) - allowed)
    if unknown:
        raise RigConfigError(f"{name}: unknown key {unknown[0]!r}; valid keys: {', '.join(sorted(allowed))}")
    for key in ("loop", "camera", "tracker"):
        if not isinstance(top.get(key, {}), dict):
            raise RigConfigError(f"{name}: {key}: expected a table [{key}], got {top[key]!r}")
    arms = top.get("arms")
    if not isinstance(arms, dict) or set(arms) != {"left", "right"}:
        raise RigConfigError(f"{name}: arms: needs exactly two tables, [arms.left] and [arms.right]")
    left = _arm("left", arms["left"], f"{name}: arms.left")
    right = _arm("right", arms["right"], f"{name}: arms.right")
    cam = dict(top.get("camera", {}))
    kind = cam.pop("kind", None)
    if kind not in ("realsense", "opencv", "sim"):
        raise RigConfigError(f"{name}: camera.kind: expected 'realsense', 'opencv' or 'sim', got {kind!r}")
    twin = kind == "sim"
    for side, spec in (("left", left), ("right", right)):
        if (spec.driver == "sim") != twin:
            need = "'sim' (the twin's camera is simulated)" if twin else "'ur' (the camera is real)"
            raise RigConfigError(
                f"{name}: arms.{side}.driver: {spec.driver!r} does not go with camera.kind = {kind!r}; "
                f"use {need}"
            )
    camera: CameraConfig | SimCameraConfig
    if twin:
        from dlotk.hw.sim_camera import SimCameraConfig  # MuJoCo: only for a twin's file

        camera = from_table(SimCameraConfig, cam, f"{name}: camera")
    else:
        camera = from_table(CameraConfig, cam, f"{name}: camera")
    tracker = from_table(TrackerConfig, dict(top.get("tracker", {})), f"{name}: tracker")
    loop_table = dict(top.get("loop", {}))
    # The arms' speed limits are enforced per command as max_speed * frame_period, and a
    # command goes out every camera frame: a frame period longer than the camera's (the
    # default 1/30 s with a 60 Hz camera) would let the arms move at twice their limit.
    # So the frame period is the camera's unless given, and must then agree with it.
    camera_period = 1.0 / camera.fps
    loop_table.setdefault("frame_period", camera_period)
    loop = from_table(LoopConfig, loop_table, f"{name}: loop")
    if abs(loop.frame_period - camera_period) > 1e-3 * camera_period:
        raise RigConfigError(
            f"{name}: loop.frame_period: {loop.frame_period:g} s does not match camera.fps = {camera.fps:g} "
            f"({camera_period:g} s); leave it out to take the camera's"
        )
    calib = top.get("calibration")
    calib_path: Path | None = None
    if twin:
        # The twin's calibration is its camera model's; a path given is where
        # `dlotk rig calibrate` writes the one it measures (to compare), not what is used.
        if calib is not None and not isinstance(calib, str):
            raise RigConfigError(f"{name}: calibration: expected a file's path or nothing, got {calib!r}")
        calib_path = (path.parent / calib).resolve() if calib else None
    else:
        if not isinstance(calib, str):
            raise RigConfigError(f"{name}: calibration: expected the calibration file's path, got {calib!r}")
        calib_path = (path.parent / calib).resolve()
        # Checked on load, with the field named, rather than when the rig is opened.
        if need_calibration and not calib_path.is_file():
            raise RigConfigError(
                f"{name}: calibration: no such file {calib_path} (relative to the rig file); "
                f"calibrate the rig first (dlotk rig calibrate --rig {path})"
            )
    try:
        return RigConfig(
            name=str(top.get("name", path.stem)),
            arms=(left, right),
            camera_kind=kind,
            camera=camera,
            tracker=tracker,
            calibration=calib_path,
            loop=loop,
            dlo_length=_convert(float, top.get("dlo_length", 0.5), f"{name}: dlo_length"),
            stretch_limit=_convert(float, top.get("stretch_limit", 1.01), f"{name}: stretch_limit"),
            source=str(path),
        )
    except (ValueError, TypeError) as exc:
        raise RigConfigError(f"{name}: {exc}") from None


# -- writing -----------------------------------------------------------------------------------


def toml_value(value: Any) -> str:
    """``value`` (a number, bool, string, list, tuple, dict or dataclass) as a TOML value.

    Raises:
        ValueError: ``None`` (TOML has no null: leave the key out), or a non-finite float.
    """
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = plain(value)
    if value is None:
        raise ValueError("TOML has no null; leave the key out")
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            raise ValueError(f"{value!r} is not a finite number")
        return repr(float(value))
    if isinstance(value, (str, Path)):
        # JSON's string escapes are TOML's basic-string escapes.
        return json.dumps(str(value), ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + " }"
    raise ValueError(f"{value!r} has no TOML form")


def _toml_lines(table: dict[str, Any]) -> list[str]:
    return [f"{k} = {toml_value(v)}" for k, v in table.items() if v is not None]


def twin_rig_toml(rig: RigConfig, header: str = "") -> str:
    """A twin's rig (``camera_kind == "sim"``) as a rig file that :func:`load_rig_config` reads back.

    Every setting is written, defaults included, so the file shows what can be changed;
    ``loop.frame_period`` is left out (it is the camera's), and so are settings that are
    ``None`` (TOML has no null; left out, they take their default, ``None``).

    Args:
        rig: The twin's configuration (e.g. :func:`dlotk.hw.session.sim_twin_config`).
        header: Comment lines for the top of the file (without the ``#``).

    Raises:
        ValueError: ``rig`` is not a twin's.
    """
    if not rig.is_twin:
        raise ValueError(f"rig {rig.name!r} is not the twin (camera kind {rig.camera_kind!r})")
    lines = [f"# {ln}".rstrip() for ln in header.splitlines()]
    top = {"name": rig.name, "dlo_length": rig.dlo_length, "stretch_limit": rig.stretch_limit}
    if rig.calibration is not None:
        top["calibration"] = str(rig.calibration)
    lines += [*([""] if lines else []), *_toml_lines(top)]
    loop = {k: v for k, v in plain(rig.loop).items() if k != "frame_period"}
    lines += ["", "[loop]", *_toml_lines(loop)]
    lines += ["", "[camera]", 'kind = "sim"', *_toml_lines(plain(rig.camera))]
    lines += ["", "[tracker]", *_toml_lines(plain(rig.tracker))]
    for side, arm in zip(("left", "right"), rig.arms, strict=True):
        own = {"driver": arm.driver, "box": plain(arm.box), "max_speed": arm.max_speed}
        lines += ["", f"[arms.{side}]", *_toml_lines({**own, "max_yaw_rate": arm.max_yaw_rate})]
    return "\n".join(lines) + "\n"


_HEADER = re.compile(r"\s*\[")
_KEY = re.compile(r"\s*([A-Za-z0-9_-]+)\s*=")
_TRIPLE = ('"""', "'" * 3)


def _scan(text: str) -> list[tuple[int, int]]:
    """For each line of a TOML document: the bracket depth at its start, and its comment's column (-1: none).

    Strings (basic, literal and multi-line) are skipped, so a ``#`` or a bracket in one
    counts for nothing. A line that starts inside a multi-line value has a depth above 0;
    one that starts inside a multi-line string has -1.
    """
    out: list[tuple[int, int]] = []
    depth, quote, i = 0, "", 0
    line_start, comment, line_depth = 0, -1, 0
    while i <= len(text):
        ch = text[i] if i < len(text) else "\n"
        if quote:
            if ch == "\\" and quote[0] == '"':
                i += 2
                continue
            if text.startswith(quote, i):
                i += len(quote)
                quote = ""
                continue
            if ch == "\n" and len(quote) == 1:
                quote = ""  # an unterminated one-line string: an error tomllib reports
        elif comment < 0:
            if text.startswith(_TRIPLE, i):
                quote = text[i : i + 3]
                i += 3
                continue
            if ch in "\"'":
                quote = ch
            elif ch == "#":
                comment = i - line_start
            elif ch in "[{":
                depth += 1
            elif ch in "]}":
                depth -= 1
        if ch == "\n":
            out.append((line_depth, comment))
            line_start, comment = i + 1, -1
            line_depth = -1 if quote else depth
        i += 1
    return out


def replace_table_keys(text: str, table: str, values: dict[str, Any]) -> str:
    """A TOML document with keys of one top-level table set to ``values``, every other line kept.

    Each key's value (over as many lines as it spans) is replaced in place, its trailing
    comment kept; a key the table lacks is added after its last key, and a table the document
    lacks is added at its end. The result is parsed again and must equal the original with
    those keys changed, or it is refused.

    Args:
        text: The document.
        table: The table's name (``"tracker"``); ``""`` for the keys before the first table.
        values: Key -> new value (see :func:`toml_value`).

    Raises:
        RigConfigError: The document is not TOML, or the table cannot be rewritten this way
            (an inline table, dotted keys of it elsewhere).
    """
    try:
        before = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigConfigError(f"not a valid TOML file ({exc})") from None
    lines = text.splitlines(keepends=True)
    info = _scan(text)[: len(lines)]
    start: int | None = -1  # the table's header line (-1: the root table, before any header)
    if table:
        header = re.compile(rf"\s*\[\s*{re.escape(table)}\s*\]\s*(#.*)?$")
        start = next(
            (k for k, ln in enumerate(lines) if info[k][0] == 0 and header.match(ln.rstrip("\r\n"))), None
        )
    pending = dict(values)
    if start is None:
        sep = "" if not lines or lines[-1].endswith("\n") else "\n"
        new = text + sep + f"\n[{table}]\n" + "".join(f"{k} = {toml_value(v)}\n" for k, v in pending.items())
    else:
        end = next(
            (k for k in range(start + 1, len(lines)) if info[k][0] == 0 and _HEADER.match(lines[k])),
            len(lines),
        )
        out = lines[: start + 1]
        last_key = start  # the line of ``out`` after which missing keys go
        k = start + 1
        while k < end:
            m = _KEY.match(lines[k]) if info[k][0] == 0 else None
            if m is None:
                out.append(lines[k])
                k += 1
                continue
            stop = k  # a value runs on while the next line starts inside it
            while stop + 1 < end and info[stop + 1][0] != 0:
                stop += 1
            if m.group(1) in pending:
                last, cut = lines[stop], info[stop][1]
                eol = "\r\n" if last.endswith("\r\n") else "\n"
                line = f"{lines[k][: m.end()].rstrip('= ')} = {toml_value(pending.pop(m.group(1)))}"
                if cut >= 0:  # the comment stays where it was, if the new value leaves room
                    col = cut if stop == k else len(line) + 2
                    line = line.ljust(col) if len(line) + 2 <= col else line + "  "
                    line += last[cut:].rstrip("\r\n")
                out.append(line + eol)
            else:
                out.extend(lines[k : stop + 1])
            last_key = len(out) - 1
            k = stop + 1
        if pending and last_key >= 0 and not out[last_key].endswith("\n"):
            out[last_key] += "\n"
        out[last_key + 1 : last_key + 1] = [f"{k} = {toml_value(v)}\n" for k, v in pending.items()]
        new = "".join(out + lines[end:])
    try:
        after: dict[str, Any] | None = tomllib.loads(new)
    except tomllib.TOMLDecodeError:
        after = None
    if table:
        old_table = before.get(table, {})
        want = {**before, table: {**(old_table if isinstance(old_table, dict) else {}), **values}}
    else:
        want = {**before, **values}
    if after != _as_parsed(want):
        shown = f"[{table}] table" if table else "top-level keys"
        raise RigConfigError(
            f"cannot rewrite the {shown} in place (an inline table, or its keys set elsewhere?); "
            f"write its keys as one {shown}"
        )
    return new


def _as_parsed(obj: Any) -> Any:
    """``obj`` as :mod:`tomllib` reads back what :func:`toml_value` writes: tuples as lists."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = plain(obj)
    if isinstance(obj, dict):
        return {k: _as_parsed(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_as_parsed(v) for v in obj]
    return obj


TUNED_KEYS = ("hsv_ranges", "min_area_px", "max_area_px", "min_fill", "max_aspect")
"""The ``[tracker]`` keys that ``dlotk rig check --tune-markers`` fits and writes."""


def tracker_values(tracker: TrackerConfig, keys: tuple[str, ...] = TUNED_KEYS) -> dict[str, Any]:
    """The ``[tracker]`` keys ``keys`` of ``tracker``, as a rig file holds them."""
    return {k: plain(getattr(tracker, k)) for k in keys}


@dataclass(frozen=True)
class TwinFaults:
    """Faults injected into the twin (``--rig sim-twin`` only).

    Attributes:
        drop_prob: Probability that a camera frame is dropped.
        occlude: Markers hidden under an opaque blob.
        occlude_from: First frame of the occlusion.
        occlude_until: First frame after it (``None``: to the end).
        noise_std: Gaussian image noise (grey levels).
        refuse_at: Command numbers the left arm refuses (a protective stop).
    """

    drop_prob: float = 0.0
    occlude: tuple[int, ...] = ()
    occlude_from: int = 0
    occlude_until: int | None = None
    noise_std: float = 0.0
    refuse_at: tuple[int, ...] = ()

    @property
    def any(self) -> bool:
        """Whether any fault is set."""
        return bool(self.drop_prob or self.occlude or self.noise_std or self.refuse_at)


@dataclass(frozen=True)
class RigRunConfig:
    """Configuration of ``dlotk run``; validated on creation.

    The settings are flat, one per option of the command (declared with
    :func:`~dlotk.settings.setting`, so the command line is built from them); the twin's
    faults are gathered in :attr:`faults`.

    Attributes:
        out: Output folder (new or empty; see :func:`dlotk.outputs.claim_folder`).
        target: A target file, a suite folder, ``"straight"`` or ``"diverse"``. On hardware each
            target starts from wherever the DLO is; in the twin from the case's initial state.
        rig: ``"sim-twin"`` or a rig TOML file.
        controller: One of :data:`~dlotk.constants.CONTROLLERS`.
        policy: Policy (or MPC model) file; default: the shipped one for the targets' initial condition.
        cases: Only the first this many targets.
        max_steps: Decisions per target.
        stop_on_success: End a target at the first decision below 10 mm.
        dry_run: Print commands instead of sending them.
        eps: Two-stage switching threshold (m).
        stall_steps: Two-stage stall handover (0: off).
        image_every: Log every n-th camera frame (0: none).
        drop_prob: Twin: probability that a camera frame is dropped.
        occlude: Twin: markers hidden under an opaque blob.
        occlude_from: Twin: first frame of the occlusion.
        occlude_until: Twin: first frame after it (``None``: to the end).
        noise_std: Twin: Gaussian image noise (grey levels).
        refuse_at: Twin: command numbers the left arm refuses (a protective stop).
        plots: Write the error-curve PNGs.
        replay: Write the rerun recording.
        live: Stream every frame and decision to a rerun viewer as the run goes
            (:mod:`dlotk.viz.live`), besides the MCAP files. Set by ``live_url`` too.
        live_url: The viewer to stream to (``rerun+http://HOST:PORT/proxy``); ``None``: spawn one.
        live_any_host: Take a ``live_url`` whose host is not loopback.
        command: The command line, recorded with every episode.
    """

    out: Path
    target: str = "straight"
    rig: str = setting(SIM_TWIN, "--rig", "sim-twin, or a rig TOML file.")
    controller: str = setting(
        "two-stage", "--controller", "two-stage, servo, rl or mpc.", short="-c", choices=CONTROLLERS
    )
    policy: Path | None = setting(None, "--policy", "Policy (or MPC model) file; default: the shipped one.")
    cases: int | None = setting(None, "--cases", "Only the first N targets.", lo=1, hi=10**9)
    max_steps: int = max_steps_setting()
    stop_on_success: bool = setting(
        True,
        "--stop-on-success",
        "End a target at the first decision below 10 mm.",
        off="--no-stop-on-success",
    )
    dry_run: bool = setting(False, "--dry-run", "Print the commands instead of sending them.")
    eps: float = eps_setting()
    stall_steps: int = stall_steps_setting()
    image_every: int = setting(
        1, "--image-every", "Log every N-th camera frame as JPEG (0: none).", lo=0, hi=10**6
    )
    drop_prob: float = setting(
        0.0, "--drop", "Twin: probability that a camera frame is dropped.", lo=0.0, hi=1.0
    )
    occlude: tuple[int, ...] = setting(
        (), "--occlude", "Twin: hide this marker (repeatable).", lo=0, hi=N_KEYPOINTS - 1
    )
    occlude_from: int = setting(0, "--occlude-from", "Twin: first frame of the occlusion.", lo=0, hi=10**9)
    occlude_until: int | None = setting(
        None, "--occlude-until", "Twin: first frame after it.", lo=0, hi=10**9
    )
    noise_std: float = setting(0.0, "--noise", "Twin: Gaussian image noise (grey levels).", lo=0.0, hi=255.0)
    refuse_at: tuple[int, ...] = setting(
        (), "--refuse", "Twin: the left arm refuses command N (repeatable).", lo=0, hi=10**9
    )
    plots: bool = plots_setting()
    replay: bool = replay_setting()
    live: bool = live_setting()
    live_url: str | None = live_url_setting()
    live_any_host: bool = live_any_host_setting()
    command: str = "dlotk run"

    def __post_init__(self) -> None:
        from dlotk.viz.live import check_live_settings  # no rerun import: only the URL is parsed

        check_settings(self)
        object.__setattr__(self, "live", check_live_settings(self.live, self.live_url, self.live_any_host))
        if self.controller == "mpc" and self.rig != SIM_TWIN:
            # About 0.75 s a decision (benchmarks/bench_control.py) against a 0.2 s decision
            # period: the camera's frames would pile up unread and the watchdog would stop the arms.
            raise ValueError(
                f"controller=mpc is too slow for a hardware rig (about 0.75 s a decision); use rig={SIM_TWIN}"
            )
        if self.rig != SIM_TWIN:
            for name in ("drop_prob", "occlude", "noise_std", "refuse_at"):
                if value := getattr(self, name):
                    shown = " ".join(map(str, value)) if isinstance(value, tuple) else value
                    raise ValueError(f"{name}={shown} is a twin fault: it works only with rig={SIM_TWIN}")

    @property
    def is_twin(self) -> bool:
        """Whether the run is on the simulated twin."""
        return self.rig == SIM_TWIN

    @property
    def faults(self) -> TwinFaults:
        """The faults these settings inject into the twin."""
        return TwinFaults(**{f.name: getattr(self, f.name) for f in dataclasses.fields(TwinFaults)})

    def record(self) -> dict[str, Any]:
        """The configuration as ``run.json`` records it: JSON-ready, the twin's faults under ``faults``."""
        faults = {f.name for f in dataclasses.fields(TwinFaults)}
        out = {k: v for k, v in plain(self).items() if k not in faults}
        return {**out, "faults": plain(self.faults)}
