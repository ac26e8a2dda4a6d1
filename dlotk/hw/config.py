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
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from dlotk.errors import DlotkError
from dlotk.hw.limits import ArmLimits
from dlotk.hw.run import LoopConfig
from dlotk.sim.config import EnvConfig, WorkspaceBox

SIM_TWIN = "sim-twin"
"""The ``--rig`` value that selects the simulated twin."""

ArmDriver = Literal["ur", "sim"]
CameraKind = Literal["realsense", "opencv", "sim"]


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
    ur: Any = None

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
    camera: Any
    tracker: Any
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
        n for n, f in fields.items()
        if n not in kwargs and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]  # fmt: skip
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
        from dlotk.hw.ur import URArmConfig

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


def load_rig_config(path: Path | str) -> RigConfig:
    """Read and validate a rig file.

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
    arms = top.get("arms")
    if not isinstance(arms, dict) or set(arms) != {"left", "right"}:
        raise RigConfigError(f"{name}: arms: needs exactly two tables, [arms.left] and [arms.right]")
    left = _arm("left", arms["left"], f"{name}: arms.left")
    right = _arm("right", arms["right"], f"{name}: arms.right")
    cam = dict(top.get("camera", {}))
    kind = cam.pop("kind", None)
    if kind not in ("realsense", "opencv"):
        raise RigConfigError(f"{name}: camera.kind: expected 'realsense' or 'opencv', got {kind!r}")
    from dlotk.hw.cameras import CameraConfig
    from dlotk.hw.tracker import TrackerConfig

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
            f"{name}: loop.frame_period: {loop.frame_period:g} s does not match camera.fps = {camera.fps} "
            f"({camera_period:g} s); leave it out to take the camera's"
        )
    calib = top.get("calibration")
    if not isinstance(calib, str):
        raise RigConfigError(f"{name}: calibration: expected the calibration file's path, got {calib!r}")
    calib_path = (path.parent / calib).resolve()
    # Checked on load, with the field named, rather than when the rig is opened.
    if not calib_path.is_file():
        raise RigConfigError(
            f"{name}: calibration: no such file {calib_path} (relative to the rig file); "
            "calibrate the rig first (see datasets/rigs/README.md)"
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
