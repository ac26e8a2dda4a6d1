"""What the rig's loop talks to: arms, cameras and frames, the same for hardware and the twin.

The shapes follow LeRobot's robot and camera interfaces (``connect`` / ``disconnect``, a
command call that returns what was actually sent after safety clipping, frames that carry
their own capture time so freshness is explicit), cut down to what planar DLO shape control
needs:

* An :class:`Arm` holds one end of the DLO. Its pose and commands are planar
  ``(x, y, yaw)`` in the **table frame** (metres, radians), the frame the simulator, the
  controllers and the tracker share; a driver maps them to its robot's base frame.
* A :class:`Camera` yields :class:`Frame` objects: a BGR image and two clocks (monotonic for
  freshness and latency, wall-clock for the log).
* :class:`ArmBringUp` is what ``dlotk rig`` (calibrate, check, record-targets) asks of an arm
  besides: its status, free-drive (teach) mode, and the tool's point in its own base frame.

Hardware SDKs (``ur_rtde``, ``pyrealsense2``) are imported only inside the drivers that need
them; see :func:`require`.
"""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass
from types import ModuleType, TracebackType
from typing import Any, Protocol, Self, runtime_checkable

import numpy as np

from dlotk.errors import DlotkError


class HardwareError(DlotkError):
    """A device that cannot be reached, refuses a command, or is misconfigured."""


class StaleFrameError(HardwareError):
    """The newest camera frame is older than the caller allows (or there is none yet)."""


class SafetyStopError(HardwareError):
    """The rig stopped both arms: tracking lost, a refused command, an exception or Ctrl-C."""


@dataclass(frozen=True)
class Frame:
    """One camera image and when it was taken.

    Attributes:
        image: ``(H, W, 3)`` uint8, BGR (OpenCV's order).
        stamp: ``time.monotonic()`` at capture (s): freshness and latency.
        wall_time: ``time.time()`` at capture (s): the log's clock.
        index: Frame counter of the camera, from 0; a gap means dropped frames.
    """

    image: np.ndarray
    stamp: float
    wall_time: float
    index: int


def fresh_frame(frame: Frame | None, max_age: float, where: str) -> Frame:
    """``frame`` if it is at most ``max_age`` seconds old (``read_latest`` of every camera).

    Raises:
        StaleFrameError: There is no frame yet, or it is older (one line naming ``where``).
    """
    import time

    if frame is None:
        raise StaleFrameError(f"{where}: no frame yet")
    age = time.monotonic() - frame.stamp
    if age > max_age:
        raise StaleFrameError(
            f"{where}: the newest frame ({frame.index}) is {age * 1000:.0f} ms old "
            f"(at most {max_age * 1000:.0f} ms allowed)"
        )
    return frame


@runtime_checkable
class Arm(Protocol):
    """One arm holding one end of the DLO, commanded by planar increments in the table frame."""

    name: str

    @property
    def is_connected(self) -> bool:
        """Whether :meth:`connect` succeeded and :meth:`disconnect` has not been called."""
        ...

    def connect(self) -> None:
        """Open the connection (idempotent)."""
        ...

    def disconnect(self) -> None:
        """Stop the arm and close the connection (idempotent, safe after a failure)."""
        ...

    def get_pose(self) -> np.ndarray:
        """The gripper's measured pose ``(3,)`` = ``(x, y, yaw)`` in the table frame."""
        ...

    def get_observation(self) -> dict[str, Any]:
        """What the arm reports in one read: at least ``"pose"`` (as :meth:`get_pose`) and ``"stamp"``."""
        ...

    def send_action(self, dr: np.ndarray) -> np.ndarray:
        """Move by ``dr`` ``(3,)``; returns the increment actually commanded after clipping."""
        ...

    def stop(self) -> None:
        """Stop moving now (the watchdog's call; must not raise)."""
        ...


class ArmBringUp(Protocol):
    """What bringing a rig up asks of an arm besides :class:`Arm`: ``dlotk rig ...``.

    An optional capability, kept out of :class:`Arm` (which code checks with ``isinstance``)
    so that an arm that streams commands need not have it. Both drivers have it:
    :class:`dlotk.hw.ur.URArm` and the twin's :class:`dlotk.hw.twin.SimArm`.

    Nothing here moves an arm by itself; :meth:`teach_mode` lets a person move it by hand,
    so callers ask for an explicit confirmation first (:func:`dlotk.hw.prompt.confirm_motion`).
    """

    name: str

    def status(self) -> dict[str, Any]:
        """What the arm reports about itself, without moving it.

        Returns:
            At least ``"mode"`` (``str``: the UR's robot and safety mode, ``"RUNNING, NORMAL"``;
            ``"twin"``), ``"pose"`` (``(3,)`` table-frame ``(x, y, yaw)``), ``"clock_offset_s"``
            (host clock minus the controller's, re-based at connect so that its drift shows;
            ``None`` where there is no second clock), ``"model"`` (``"UR at 192.168.1.102"``,
            ``"twin left"``) and ``"teach_mode"`` (``bool``).
        """
        ...

    def teach_mode(self, on: bool) -> None:
        """Enter (``True``) or leave (``False``) free-drive, where the arm is moved by hand.

        Streaming commands is refused while it is on. Asks for no confirmation itself.
        """
        ...

    def tool_point_in_base(self) -> np.ndarray:
        """The tool centre point's ``(x, y)`` ``(2,)`` in the robot's own base frame, as it reports it."""
        ...


@runtime_checkable
class Camera(Protocol):
    """A camera above the table."""

    name: str

    @property
    def is_connected(self) -> bool:
        """Whether the camera is streaming."""
        ...

    def connect(self) -> None:
        """Start streaming (idempotent)."""
        ...

    def disconnect(self) -> None:
        """Stop streaming (idempotent)."""
        ...

    def read(self, timeout: float = 1.0) -> Frame:
        """The next frame not returned before, waiting up to ``timeout`` seconds.

        Raises:
            StaleFrameError: No new frame arrived in time.
        """
        ...

    def read_latest(self, max_age: float) -> Frame:
        """The newest frame, if it was captured at most ``max_age`` seconds ago.

        Raises:
            StaleFrameError: The newest frame is older, or there is none.
        """
        ...


class Device:
    """Context-manager mix-in for anything with ``connect`` / ``disconnect``."""

    def connect(self) -> None:  # pragma: no cover - overridden
        """Open the device."""
        raise NotImplementedError

    def disconnect(self) -> None:  # pragma: no cover - overridden
        """Close the device."""
        raise NotImplementedError

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.disconnect()


EXTRA = "hardware"
"""The optional extra that installs the vendor SDKs: ``pip install 'dlotk[hardware]'``."""

SYSTEM_PACKAGES = {"libusb-1.0.so.0": "libusb-1.0-0"}
"""Debian/Ubuntu package of each system library a vendor SDK loads; ``.ci/system-deps`` installs them."""

_DISTRIBUTIONS = {"rtde_control": "ur_rtde", "rtde_receive": "ur_rtde", "rtde_io": "ur_rtde"}
"""pip distribution of an SDK module whose name differs from it."""

# What the dynamic loader says (dlerror) when a compiled module cannot load.
_NO_LIBRARY = re.compile(r"(\S+?\.so(?:\.[\w.]+)?): cannot open shared object file")
_OLD_LIBRARY = re.compile(r"(\S+?\.so(?:\.[\w.]+)?): version `([^']+)' not found")
_NO_SYMBOL = re.compile(r"undefined symbol: (\S+)")


def require(module: str, what: str) -> ModuleType:
    """Import a vendor SDK, or fail with one line saying what is missing and how to get it.

    An SDK that is not installed names the extra. One that is installed but cannot load
    names the cause: a missing system library (with its Debian package when known, such as
    ``libusb-1.0-0`` for ``pyrealsense2``), a system library older than the build needs, a
    build for another Python, or a missing Python dependency.

    Args:
        module: The import name (``"rtde_control"``, ``"pyrealsense2"``).
        what: What needs it, for the message (``"the UR driver"``).

    Raises:
        HardwareError: The module is not installed or cannot be imported.
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name is None or module == exc.name or module.startswith(exc.name + "."):
            raise HardwareError(
                f"{what} needs the Python module {module!r}, which is not installed; "
                f"install it with: pip install 'dlotk[{EXTRA}]'"
            ) from exc
        raise HardwareError(_cannot_import(module, what, exc)) from exc
    except (ImportError, OSError) as exc:  # OSError: SDKs that load their libraries through ctypes
        raise HardwareError(_cannot_import(module, what, exc)) from exc


def _cannot_import(module: str, what: str, exc: BaseException) -> str:
    """The one-line message for an SDK that is installed but fails to import."""
    head = f"{what} needs the Python module {module!r}, which is installed but"
    reinstall = f"pip install --force-reinstall {_DISTRIBUTIONS.get(module, module)}"
    text = " ".join(str(exc).split())
    if isinstance(exc, ModuleNotFoundError) and exc.name:
        return f"{head} imports {exc.name!r}, which is missing; reinstall it with: {reinstall}"
    if found := _NO_LIBRARY.search(text):
        lib = found.group(1).rsplit("/", 1)[-1]
        if lib in SYSTEM_PACKAGES:
            return f"{head} cannot load {lib}; install it with: apt-get install {SYSTEM_PACKAGES[lib]}"
        return (
            f"{head} cannot load {lib}; install the system package that provides it, "
            f"or reinstall the module if it ships {lib} itself: {reinstall}"
        )
    if found := _OLD_LIBRARY.search(text):
        lib = found.group(1).rsplit("/", 1)[-1]
        return (
            f"{head} was built against a newer {lib} than this system has ({found.group(2)} not found); "
            f"upgrade the system library or install an older release of the module"
        )
    if found := _NO_SYMBOL.search(text):
        return (
            f"{head} was built for another Python or library version (undefined symbol: {found.group(1)}); "
            f"reinstall it with: {reinstall}"
        )
    return f"{head} fails to import ({text}); reinstall it with: {reinstall}"
