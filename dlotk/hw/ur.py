"""A Universal Robots arm over RTDE (``ur_rtde``), commanded by planar increments in the table frame.

Frames. The **table frame** is the one the simulator, the controllers and the tracker share
(z up). Each robot's **base frame** is assumed upright on the table (its z axis parallel
to the table's), so it is placed by a planar pose ``(x, y, yaw)`` in the table frame. The
tool moves in a plane: its height ``tool_z`` in the base frame and its tilt (the tool's
orientation when its yaw is 0, pointing down by default) are fixed, and its yaw is a
rotation about the vertical composed on the left of the tilt, ``R = Rz(yaw) @ R_tilt``.
A gripper yaw in the table frame is the base's yaw plus the tool's yaw in the base frame.
The pure maps between the two (:func:`table_to_tcp_pose`, :func:`tcp_pose_to_table`,
:func:`rotvec_to_matrix`, :func:`matrix_to_rotvec`) are what the tests check numerically.

Streaming. ``servoL`` (the default) sends the next target pose; the controller's script
keeps servoing to the last target it got, so an arm whose loop stalls stays where it was
last sent. ``speedL`` sends a velocity, which the script keeps applying until the next
command or :meth:`URArm.stop`: an arm in that mode whose loop stalls keeps moving, so use it
only with a watchdog (``URArmConfig.watchdog_hz`` or the rig's own).

Pacing. The rig's loop is paced by the camera (about 30 Hz): it reads a frame, computes a
command and sends it. :meth:`URArm.send_action` therefore returns as soon as the command is
written and does not use ``initPeriod`` / ``waitPeriod``, which would pace the loop a second
time against the robot's clock and add up to a period of latency to every frame; ``servoL``'s
``time`` is the control period, the time over which the controller moves to each target.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from dlotk.hw.base import Device, HardwareError, require
from dlotk.hw.config import URArmConfig
from dlotk.hw.limits import ArmLimits

logger = logging.getLogger(__name__)

ControlFactory = Callable[[str, float], Any]
"""``(host, frequency) -> RTDEControlInterface``-like object; ``frequency = -1`` is the robot's default."""

ReceiveFactory = Callable[[str, float], Any]
"""``(host, frequency) -> RTDEReceiveInterface``-like object."""

_SAFETY_MODES = {
    1: "normal",
    2: "reduced",
    3: "protective stop",
    4: "recovery",
    5: "safeguard stop",
    6: "system emergency stop",
    7: "robot emergency stop",
    8: "violation",
    9: "fault",
    12: "automatic mode safeguard stop",
    13: "three-position enabling stop",
}

_ROBOT_MODES = {
    -1: "no controller",
    0: "disconnected",
    1: "confirm safety",
    2: "booting",
    3: "power off",
    4: "power on",
    5: "idle",
    6: "backdrive",
    7: "running",
    8: "updating firmware",
}
"""RTDE's robot modes (``getRobotMode``)."""


def _one_line(exc: BaseException) -> str:
    """An exception's message on one line (vendor messages often span several)."""
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def _mode_name(read: Callable[[], Any], names: dict[int, str]) -> str:
    """The name of the mode ``read()`` returns, for reports and messages.

    A failure to read it gives ``"unknown"``: it must not hide the error being reported.
    """
    try:
        mode = int(read())
    except Exception:
        return "unknown"
    return names.get(mode, f"mode {mode}")


def wrap_angle(angle: float, centre: float = 0.0) -> float:
    """``angle`` plus a multiple of 2 pi, in ``[centre - pi, centre + pi)``."""
    return float((angle - centre + math.pi) % (2 * math.pi) - math.pi + centre)


def yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation ``(3, 3)`` by ``yaw`` about +z."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotvec_to_matrix(rotvec: npt.ArrayLike) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` of a rotation vector (axis times angle, UR's ``rx, ry, rz``).

    Args:
        rotvec: ``(3,)`` rotation vector (rad).

    Returns:
        The orthonormal matrix, by Rodrigues' formula.
    """
    r = np.asarray(rotvec, dtype=np.float64).reshape(3)
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        # First order: I + [r]x; exact to rounding at this size.
        return np.eye(3) + _skew(r)
    k = _skew(r / angle)
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def matrix_to_rotvec(matrix: npt.ArrayLike) -> np.ndarray:
    """Rotation vector ``(3,)`` of a rotation matrix, with angle in ``[0, pi]``.

    At an angle of pi the axis's sign is arbitrary (both vectors are the same rotation);
    this returns the one whose largest component is positive.

    Args:
        matrix: ``(3, 3)`` rotation matrix.
    """
    R = np.asarray(matrix, dtype=np.float64).reshape(3, 3)
    # The skew part is 2 sin(angle) * axis: accurate unless the angle is near pi.
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    cos_angle = (float(np.trace(R)) - 1.0) / 2.0
    # atan2 of sine and cosine is well conditioned at every angle (acos alone is not near 0).
    angle = math.atan2(float(np.linalg.norm(skew)) / 2.0, cos_angle)
    if angle < 1e-6:
        return skew / 2.0  # sin(angle) ~ angle
    if angle < math.pi - 1e-3:
        return skew * (angle / (2.0 * math.sin(angle)))
    # Near pi, sin(angle) vanishes: read the axis from the symmetric part, R + R^T = 2 cos I + 2 (1 - cos) a a^T.
    sym = (R + R.T) / 2.0 - cos_angle * np.eye(3)
    col = int(np.argmax(np.diag(sym)))
    axis = sym[:, col] / math.sqrt(max(sym[col, col], 1e-300))
    axis /= np.linalg.norm(axis)
    # The skew part still gives the sign; at exactly pi (no skew part) either sign is the same rotation.
    along = float(axis @ skew)
    if along < 0 or (along == 0 and axis[np.argmax(np.abs(axis))] < 0):
        axis = -axis
    return axis * angle


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def table_to_tcp_pose(
    pose: npt.ArrayLike, base_pose: npt.ArrayLike, tool_z: float, tool_tilt: npt.ArrayLike
) -> np.ndarray:
    """The 6-D tool pose in the base frame for a planar gripper pose in the table frame.

    Args:
        pose: ``(3,)`` ``(x, y, yaw)`` of the gripper in the table frame.
        base_pose: ``(3,)`` ``(x, y, yaw)`` of the robot's base in the table frame.
        tool_z: Fixed tool height in the base frame (m).
        tool_tilt: Fixed tilt, rotation vector ``(3,)`` in the base frame (the tool at yaw 0).

    Returns:
        ``(6,)`` ``[x, y, z, rx, ry, rz]`` in the base frame (UR's TCP pose convention).
    """
    p = np.asarray(pose, dtype=np.float64).reshape(3)
    b = np.asarray(base_pose, dtype=np.float64).reshape(3)
    xy = yaw_matrix(-b[2])[:2, :2] @ (p[:2] - b[:2])
    rot = yaw_matrix(p[2] - b[2]) @ rotvec_to_matrix(tool_tilt)
    return np.concatenate([xy, [tool_z], matrix_to_rotvec(rot)])


def tool_yaw_and_tilt_error(tcp_rotvec: npt.ArrayLike, tool_tilt: npt.ArrayLike) -> tuple[float, float]:
    """The tool's yaw about the base's z axis relative to the tilt, and how far it is off the tilt.

    The yaw is the rotation about z closest (least squares) to ``R @ R_tilt^T``; the tilt
    error is the angle of the rotation left over, 0 when the tool is exactly at the tilt.

    Args:
        tcp_rotvec: ``(3,)`` the tool's rotation vector in the base frame.
        tool_tilt: ``(3,)`` the fixed tilt's rotation vector.

    Returns:
        ``(yaw, tilt_error)`` in radians, ``yaw`` in ``[-pi, pi)``.
    """
    M = rotvec_to_matrix(tcp_rotvec) @ rotvec_to_matrix(tool_tilt).T
    yaw = math.atan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1])
    rest = yaw_matrix(yaw).T @ M
    return wrap_angle(yaw), float(np.linalg.norm(matrix_to_rotvec(rest)))


def tcp_pose_to_table(tcp: npt.ArrayLike, base_pose: npt.ArrayLike, tool_tilt: npt.ArrayLike) -> np.ndarray:
    """The planar gripper pose in the table frame of a measured 6-D tool pose in the base frame.

    The inverse of :func:`table_to_tcp_pose` on its image; the tool's height and any tilt
    error are dropped (see :func:`tool_yaw_and_tilt_error`).

    Args:
        tcp: ``(6,)`` ``[x, y, z, rx, ry, rz]`` in the base frame.
        base_pose: ``(3,)`` ``(x, y, yaw)`` of the robot's base in the table frame.
        tool_tilt: ``(3,)`` the fixed tilt's rotation vector.

    Returns:
        ``(3,)`` ``(x, y, yaw)``, yaw in ``[-pi, pi)``.
    """
    t = np.asarray(tcp, dtype=np.float64).reshape(6)
    b = np.asarray(base_pose, dtype=np.float64).reshape(3)
    xy = b[:2] + yaw_matrix(b[2])[:2, :2] @ t[:2]
    yaw, _ = tool_yaw_and_tilt_error(t[3:], tool_tilt)
    return np.array([xy[0], xy[1], wrap_angle(b[2] + yaw)])


def table_velocity_to_base(velocity: npt.ArrayLike, base_pose: npt.ArrayLike) -> np.ndarray:
    """The 6-D tool velocity for speedL, in the base frame, of a planar velocity in the table frame.

    Args:
        velocity: ``(3,)`` ``(vx, vy, yaw rate)`` in the table frame (m/s, rad/s).
        base_pose: ``(3,)`` ``(x, y, yaw)`` of the robot's base in the table frame.

    Returns:
        ``(6,)`` ``[vx, vy, 0, 0, 0, wz]`` in the base frame: the yaw rate is a rotation about
        the vertical, the same axis in both frames.
    """
    v = np.asarray(velocity, dtype=np.float64).reshape(3)
    b = np.asarray(base_pose, dtype=np.float64).reshape(3)
    vxy = yaw_matrix(-b[2])[:2, :2] @ v[:2]
    return np.array([vxy[0], vxy[1], 0.0, 0.0, 0.0, v[2]])


# --- the driver -------------------------------------------------------------------------------


def _default_control(host: str, frequency: float) -> Any:
    rtde_control = require("rtde_control", "the UR driver")
    return rtde_control.RTDEControlInterface(host, frequency)


def _default_receive(host: str, frequency: float) -> Any:
    rtde_receive = require("rtde_receive", "the UR driver")
    return rtde_receive.RTDEReceiveInterface(host, frequency)


class URArm(Device):
    """One UR arm holding one end of the DLO, streamed over RTDE.

    Implements :class:`dlotk.hw.base.Arm`. Every command goes through
    :meth:`ArmLimits.clip` from the measured pose, so what is sent never leaves the
    workspace box or exceeds a speed limit, whatever the controller asked.

    Args:
        name: The arm's name in logs and messages (``"left"``, ``"right"``).
        config: Where the robot is and how it is streamed to.
        limits: Workspace box and speed limits in the table frame.
        period: Control period (s): the time one command covers.
        control_factory: Builds the control interface from ``(host, frequency)``; the
            default is ``rtde_control.RTDEControlInterface`` (tests inject fakes).
        receive_factory: The same for ``rtde_receive.RTDEReceiveInterface``.
    """

    def __init__(
        self,
        name: str,
        config: URArmConfig,
        limits: ArmLimits,
        period: float,
        control_factory: ControlFactory | None = None,
        receive_factory: ReceiveFactory | None = None,
    ) -> None:
        if not (math.isfinite(period) and 0 < period <= 1.0):
            raise ValueError(f"period={period!r} s is out of range (0, 1]")
        self.name = name
        self.config = config
        self.limits = limits
        self.period = float(period)
        self._control_factory = control_factory or _default_control
        self._receive_factory = receive_factory or _default_receive
        self._base = np.asarray(config.base_pose, dtype=np.float64)
        self._tilt = np.asarray(config.tool_tilt, dtype=np.float64)
        # Measured yaws are wrapped to within pi of the box's centre, so a box that straddles
        # +-pi still sees a continuous yaw and "back towards the box" means the short way.
        self._yaw_centre = (limits.box.yaw[0] + limits.box.yaw[1]) / 2.0
        self._control: Any = None
        self._receive: Any = None
        # The watchdog may call stop() from another thread while send_action is writing;
        # ur_rtde's interface is not documented as thread-safe, so calls into it are serialised.
        self._lock = threading.RLock()
        self._teaching = False
        # Host monotonic clock minus the controller's RTDE clock at connect (None: unread).
        self._clock_zero: float | None = None

    @property
    def is_connected(self) -> bool:
        """Whether :meth:`connect` succeeded and :meth:`disconnect` has not been called."""
        return self._control is not None

    def connect(self) -> None:
        """Open the RTDE control and receive interfaces (idempotent).

        Raises:
            HardwareError: ``ur_rtde`` is not installed or cannot load (the message says
                why, see :func:`~dlotk.hw.base.require`), or the robot cannot be reached or
                refuses the control script.
        """
        if self.is_connected:
            return
        host = self.config.host
        frequency = -1.0 if self.config.frequency is None else float(self.config.frequency)
        try:
            control = self._control_factory(host, frequency)
        except HardwareError:
            raise
        except Exception as exc:
            raise HardwareError(
                f"UR arm {self.name!r}: cannot open RTDE control on {host}: {_one_line(exc)}"
            ) from exc
        try:
            receive = self._receive_factory(host, frequency)
        except Exception as exc:
            self._close(control, None)
            if isinstance(exc, HardwareError):
                raise
            raise HardwareError(
                f"UR arm {self.name!r}: cannot open RTDE receive on {host}: {_one_line(exc)}"
            ) from exc
        if self.config.watchdog_hz is not None:
            try:
                ok, why = bool(control.setWatchdog(float(self.config.watchdog_hz))), "refused"
            except Exception as exc:
                ok, why = False, _one_line(exc)
            if not ok:
                self._close(control, receive)
                raise HardwareError(
                    f"UR arm {self.name!r}: cannot set a {self.config.watchdog_hz:g} Hz watchdog: {why}"
                )
        with self._lock:
            self._control, self._receive = control, receive
            self._teaching = False
            self._clock_zero = self._clock_offset(receive)

    def _clock_offset(self, receive: Any) -> float | None:
        """Host ``time.monotonic()`` minus the controller's RTDE timestamp (s), or ``None`` if unread."""
        # Only for reports: a controller that gives no timestamp must not fail the connection.
        try:
            stamp = float(receive.getTimestamp())
        except Exception as exc:
            logger.warning("UR arm %r: cannot read the controller's clock: %s", self.name, _one_line(exc))
            return None
        return time.monotonic() - stamp if math.isfinite(stamp) else None

    def disconnect(self) -> None:
        """Leave teach mode, stop the arm, end the control script and close both interfaces.

        Idempotent and safe after a failure: every step is tried, errors are logged.
        """
        with self._lock:
            if self._control is None and self._receive is None:
                return
            if self._teaching:
                # Never leave a robot in free-drive behind a closed connection.
                try:
                    self._control.endTeachMode()
                except Exception as exc:
                    logger.warning("UR arm %r: endTeachMode failed: %s", self.name, _one_line(exc))
                self._teaching = False
            self.stop()
            control, receive = self._control, self._receive
            self._control = self._receive = None
        self._close(control, receive)

    def _close(self, control: Any, receive: Any) -> None:
        steps: list[tuple[str, Callable[[], Any]]] = []
        if control is not None:
            steps += [("stopScript", control.stopScript), ("control disconnect", control.disconnect)]
        if receive is not None:
            steps.append(("receive disconnect", receive.disconnect))
        for what, call in steps:
            try:
                call()
            except Exception as exc:
                logger.warning("UR arm %r: %s failed: %s", self.name, what, _one_line(exc))

    def _interfaces(self) -> tuple[Any, Any]:
        if self._control is None or self._receive is None:
            raise HardwareError(f"UR arm {self.name!r} is not connected; call connect() first")
        return self._control, self._receive

    def get_tcp_pose(self) -> np.ndarray:
        """The measured tool pose ``(6,)`` ``[x, y, z, rx, ry, rz]`` in the base frame.

        Raises:
            HardwareError: Not connected, or the robot gives no valid pose.
        """
        _, receive = self._interfaces()
        try:
            tcp = np.asarray(receive.getActualTCPPose(), dtype=np.float64).reshape(-1)
        except Exception as exc:
            raise HardwareError(f"UR arm {self.name!r}: cannot read the tool pose: {_one_line(exc)}") from exc
        if tcp.shape != (6,) or not np.all(np.isfinite(tcp)):
            raise HardwareError(
                f"UR arm {self.name!r}: the robot reported an invalid tool pose {tcp.tolist()}"
            )
        return tcp

    def _planar(self, tcp: np.ndarray) -> np.ndarray:
        pose = tcp_pose_to_table(tcp, self._base, self._tilt)
        pose[2] = wrap_angle(pose[2], self._yaw_centre)
        return pose

    def get_pose(self) -> np.ndarray:
        """The gripper's measured pose ``(3,)`` = ``(x, y, yaw)`` in the table frame.

        The yaw is wrapped to within pi of the centre of the box's yaw range.

        Raises:
            HardwareError: Not connected, or the robot gives no valid pose.
        """
        return self._planar(self.get_tcp_pose())

    def get_observation(self) -> dict[str, Any]:
        """``{"pose": (3,) table frame, "tcp_pose": (6,) base frame, "stamp": monotonic s}``, one read."""
        tcp = self.get_tcp_pose()
        return {"pose": self._planar(tcp), "tcp_pose": tcp, "stamp": time.monotonic()}

    # -- bringing the rig up (dlotk.hw.base.ArmBringUp) -------------------------------------

    def status(self) -> dict[str, Any]:
        """What the robot reports, without moving it (see :class:`~dlotk.hw.base.ArmBringUp`).

        Returns:
            ``"mode"`` (robot and safety mode, ``"RUNNING, NORMAL"``), ``"pose"`` (table frame)
            and ``"tcp_pose"`` (base frame), ``"clock_offset_s"`` (host monotonic clock minus the
            controller's RTDE timestamp, minus the same at connect: 0 at connect, and its change
            is the clocks' drift plus the age of the last RTDE packet; ``None`` if the controller
            gives no timestamp), ``"model"``, ``"teach_mode"``, ``"program_running"``.

        Raises:
            HardwareError: Not connected, or the robot gives no valid pose.
        """
        with self._lock:
            control, receive = self._interfaces()
            tcp = self.get_tcp_pose()
            zero = self._clock_zero
            offset = self._clock_offset(receive) if zero is not None else None
            try:
                running: bool | None = bool(control.isProgramRunning())
            except Exception:
                running = None
            return {
                "mode": f"{self._robot_mode(receive).upper()}, {self._safety_mode(receive).upper()}",
                "pose": self._planar(tcp),
                "tcp_pose": tcp,
                "clock_offset_s": None if offset is None or zero is None else offset - zero,
                "model": f"UR at {self.config.host}",
                "teach_mode": self._teaching,
                "program_running": running,
            }

    def teach_mode(self, on: bool) -> None:
        """Enter or leave free-drive (``teachMode`` / ``endTeachMode``): the arm is moved by hand.

        This asks for no confirmation: callers do (:func:`dlotk.hw.prompt.confirm_motion`).
        While it is on, :meth:`send_action` refuses to stream; :meth:`disconnect` leaves it.

        Raises:
            HardwareError: Not connected, or the robot refused (one line, with its safety mode).
        """
        with self._lock:
            control, receive = self._interfaces()
            what = "teachMode" if on else "endTeachMode"
            try:
                ok = control.teachMode() if on else control.endTeachMode()
            except Exception as exc:
                raise HardwareError(f"UR arm {self.name!r}: {what} failed: {_one_line(exc)}") from exc
            if ok is False:
                raise HardwareError(
                    f"UR arm {self.name!r}: the robot refused {what} (safety mode: {self._safety_mode(receive)})"
                )
            self._teaching = bool(on)

    def tool_point_in_base(self) -> np.ndarray:
        """The tool centre point's ``(x, y)`` ``(2,)`` in the robot's base frame (``getActualTCPPose``).

        Raises:
            HardwareError: Not connected, or the robot gives no valid pose.
        """
        return self.get_tcp_pose()[:2].copy()

    def send_action(self, dr: np.ndarray) -> np.ndarray:
        """Move by ``dr`` ``(3,)`` (table frame) over one period; returns the increment sent.

        The increment is clipped from the measured pose by :meth:`ArmLimits.clip`, the
        target is mapped to a full tool pose at the fixed height and tilt, and streamed with
        ``servoL`` (or, in ``speedL`` mode, the velocity ``clipped / period``).

        Raises:
            HardwareError: Not connected; in teach mode; ``dr`` is not finite; the tool is off
                its fixed height or tilt (the first target would jump it there); the control
                script is not running (protective stop, emergency stop, watchdog); or the robot
                refused the command. Nothing is sent in the first four cases.
        """
        with self._lock:
            control, receive = self._interfaces()
            if self._teaching:
                raise HardwareError(
                    f"UR arm {self.name!r} is in teach (free-drive) mode; leave it before streaming, "
                    "nothing was sent"
                )
            tcp = self.get_tcp_pose()
            self._check_plane(tcp)
            pose = self._planar(tcp)
            step = self.limits.clip(pose, dr, self.period)
            try:
                if not control.isProgramRunning():
                    raise HardwareError(
                        f"UR arm {self.name!r}: the control script is not running "
                        f"(safety mode: {self._safety_mode(receive)}); nothing was sent"
                    )
                if self.config.mode == "servoL":
                    target = table_to_tcp_pose(pose + step, self._base, self.config.tool_z, self._tilt)
                    ok = control.servoL(
                        target.tolist(),
                        float(self.config.speed),
                        float(self.config.acceleration),
                        self.period,
                        float(self.config.lookahead_time),
                        float(self.config.gain),
                    )
                else:
                    xd = table_velocity_to_base(step / self.period, self._base)
                    ok = control.speedL(xd.tolist(), float(self.config.acceleration), self.period)
                if ok and self.config.watchdog_hz is not None:
                    control.kickWatchdog()
            except HardwareError:
                raise
            except Exception as exc:
                raise HardwareError(
                    f"UR arm {self.name!r}: {self.config.mode} failed: {_one_line(exc)}"
                ) from exc
            if not ok:
                raise HardwareError(
                    f"UR arm {self.name!r}: the robot refused the {self.config.mode} command "
                    f"(safety mode: {self._safety_mode(receive)})"
                )
        return step

    def _check_plane(self, tcp: np.ndarray) -> None:
        dz = float(tcp[2]) - self.config.tool_z
        if abs(dz) > self.config.z_tolerance:
            raise HardwareError(
                f"UR arm {self.name!r}: the tool is {dz * 1000:+.1f} mm off its fixed height "
                f"z={self.config.tool_z:.3f} m (tolerance {self.config.z_tolerance * 1000:.1f} mm); "
                "move it there before streaming, nothing was sent"
            )
        _, tilt_error = tool_yaw_and_tilt_error(tcp[3:], self._tilt)
        if tilt_error > self.config.tilt_tolerance:
            raise HardwareError(
                f"UR arm {self.name!r}: the tool is tilted {tilt_error:.3f} rad off its fixed tilt "
                f"(tolerance {self.config.tilt_tolerance:.3f} rad); move it there before streaming, "
                "nothing was sent"
            )

    def _robot_mode(self, receive: Any) -> str:
        return _mode_name(lambda: receive.getRobotMode(), _ROBOT_MODES)

    def _safety_mode(self, receive: Any) -> str:
        return _mode_name(lambda: receive.getSafetyMode(), _SAFETY_MODES)

    def stop(self) -> None:
        """Decelerate to rest now (servoStop or speedStop); never raises, errors are logged."""
        with self._lock:
            control = self._control
            if control is None:
                return
            try:
                if self.config.mode == "servoL":
                    ok = control.servoStop(float(self.config.stop_deceleration))
                else:
                    ok = control.speedStop(float(self.config.stop_deceleration))
                if ok is False:
                    logger.warning("UR arm %r: the robot refused %sStop", self.name, self.config.mode[:-1])
            except Exception as exc:
                logger.warning("UR arm %r: stop failed: %s", self.name, _one_line(exc))
