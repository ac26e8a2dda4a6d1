"""Hardware drivers against fakes: the UR arm over RTDE, the OpenCV and RealSense cameras.

The fakes record every vendor call; the calls the drivers make are then checked against the
real installed ``ur_rtde``, ``pyrealsense2`` and ``cv2`` classes (names, and the arity the
pybind signatures give), so a fake cannot drift from the SDK it stands for.
"""

from __future__ import annotations

import logging
import math
import queue
import re
import sys
import time
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest

from dlotk.hw.base import Arm, Camera, HardwareError, StaleFrameError, require
from dlotk.hw.cameras import CameraConfig, OpenCVCamera, RealSenseCamera, make_camera
from dlotk.hw.limits import ArmLimits
from dlotk.hw.ur import (
    URArm,
    URArmConfig,
    matrix_to_rotvec,
    rotvec_to_matrix,
    table_to_tcp_pose,
    table_velocity_to_base,
    tcp_pose_to_table,
    tool_yaw_and_tilt_error,
    wrap_angle,
    yaw_matrix,
)
from dlotk.sim.config import WorkspaceBox

PERIOD = 1.0 / 30.0
BOX = WorkspaceBox(x=(-0.40, -0.05), y=(-0.20, 0.20))
LIMITS = ArmLimits(BOX, max_speed=0.05, max_yaw_rate=0.25)
BASE = (0.5, -0.1, math.pi / 2)
CFG = URArmConfig(host="10.0.0.2", base_pose=BASE, tool_z=0.25)
START = np.array([-0.2, 0.0, 0.1])


# --- a fake UR robot ----------------------------------------------------------------------------


class FakeRobot:
    """The state the fake control and receive interfaces share, and one log of every call."""

    def __init__(self, tcp: np.ndarray) -> None:
        self.tcp = [float(v) for v in tcp]
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.running = True
        self.accept = True
        self.safety_mode = 1
        self.watchdog_ok = True
        self.teach_ok = True
        self.robot_mode = 7  # RUNNING
        self.stamp = 1000.0  # the controller's clock (s since it started)
        self.fail: dict[str, Exception] = {}

    def record(self, name: str, *args: Any) -> None:
        self.calls.append((name, args))
        if name in self.fail:
            raise self.fail[name]

    def names(self) -> list[str]:
        return [name for name, _ in self.calls]


class FakeControl:
    def __init__(self, robot: FakeRobot, host: str, frequency: float) -> None:
        self.robot = robot
        robot.record("control.__init__", host, frequency)

    def servoL(
        self, pose: list[float], speed: float, acc: float, t: float, lookahead: float, gain: float
    ) -> bool:
        self.robot.record("control.servoL", pose, speed, acc, t, lookahead, gain)
        if self.robot.accept:
            self.robot.tcp = list(pose)  # a perfect servo: the next read finds the tool there
        return self.robot.accept

    def speedL(self, xd: list[float], acc: float, t: float) -> bool:
        self.robot.record("control.speedL", xd, acc, t)
        return self.robot.accept

    def servoStop(self, a: float) -> bool:
        self.robot.record("control.servoStop", a)
        return True

    def speedStop(self, a: float) -> bool:
        self.robot.record("control.speedStop", a)
        return True

    def isProgramRunning(self) -> bool:
        self.robot.record("control.isProgramRunning")
        return self.robot.running

    def setWatchdog(self, min_frequency: float) -> bool:
        self.robot.record("control.setWatchdog", min_frequency)
        return self.robot.watchdog_ok

    def kickWatchdog(self) -> bool:
        self.robot.record("control.kickWatchdog")
        return True

    def teachMode(self) -> bool:
        self.robot.record("control.teachMode")
        return self.robot.teach_ok

    def endTeachMode(self) -> bool:
        self.robot.record("control.endTeachMode")
        return True

    def stopScript(self) -> None:
        self.robot.record("control.stopScript")

    def disconnect(self) -> None:
        self.robot.record("control.disconnect")


class FakeReceive:
    def __init__(self, robot: FakeRobot, host: str, frequency: float) -> None:
        self.robot = robot
        robot.record("receive.__init__", host, frequency)

    def getActualTCPPose(self) -> list[float]:
        self.robot.record("receive.getActualTCPPose")
        return list(self.robot.tcp)

    def getSafetyMode(self) -> int:
        self.robot.record("receive.getSafetyMode")
        return self.robot.safety_mode

    def getRobotMode(self) -> int:
        self.robot.record("receive.getRobotMode")
        return self.robot.robot_mode

    def getTimestamp(self) -> float:
        self.robot.record("receive.getTimestamp")
        return self.robot.stamp

    def disconnect(self) -> None:
        self.robot.record("receive.disconnect")


def make_arm(
    config: URArmConfig = CFG, start: np.ndarray = START, limits: ArmLimits = LIMITS
) -> tuple[URArm, FakeRobot]:
    tcp = table_to_tcp_pose(start, np.array(config.base_pose), config.tool_z, np.array(config.tool_tilt))
    robot = FakeRobot(tcp)
    arm = URArm(
        "left",
        config,
        limits,
        PERIOD,
        control_factory=lambda host, f: FakeControl(robot, host, f),
        receive_factory=lambda host, f: FakeReceive(robot, host, f),
    )
    return arm, robot


def sent(robot: FakeRobot, name: str = "control.servoL") -> list[tuple[Any, ...]]:
    return [args for n, args in robot.calls if n == name]


# --- frame maps ---------------------------------------------------------------------------------


def test_rotvec_matrix_known_values() -> None:
    np.testing.assert_allclose(rotvec_to_matrix([math.pi, 0, 0]), np.diag([1.0, -1.0, -1.0]), atol=1e-15)
    np.testing.assert_allclose(rotvec_to_matrix([0, 0, math.pi / 2]), yaw_matrix(math.pi / 2), atol=1e-15)
    np.testing.assert_allclose(rotvec_to_matrix([0, 0, 0]), np.eye(3))
    np.testing.assert_allclose(matrix_to_rotvec(np.diag([1.0, -1.0, -1.0])), [math.pi, 0, 0], atol=1e-15)
    np.testing.assert_allclose(matrix_to_rotvec(np.eye(3)), [0, 0, 0])
    # Rz(t) Rx(pi) is a half turn about the horizontal axis at t / 2.
    for t in (-1.4, 0.0, 0.3, 2.0):
        want = math.pi * np.array([math.cos(t / 2), math.sin(t / 2), 0.0])
        np.testing.assert_allclose(matrix_to_rotvec(yaw_matrix(t) @ np.diag([1.0, -1, -1])), want, atol=1e-12)


def test_rotvec_matrix_round_trip_at_every_angle() -> None:
    rng = np.random.default_rng(0)
    angles = [
        0.0,
        1e-14,
        1e-9,
        1e-6,
        1e-3,
        0.5,
        2.0,
        math.pi - 1e-3,
        math.pi - 1e-6,
        math.pi - 1e-12,
        math.pi,
    ]
    angles += list(rng.uniform(0, math.pi, 200))
    for angle in angles:
        axis = rng.normal(size=3)
        r = axis / np.linalg.norm(axis) * angle
        R = rotvec_to_matrix(r)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
        back = matrix_to_rotvec(R)
        # The same rotation always; the same vector below pi (at pi, -r is the same rotation).
        np.testing.assert_allclose(rotvec_to_matrix(back), R, atol=1e-12)
        if angle < math.pi - 1e-6:
            np.testing.assert_allclose(back, r, atol=1e-9)
        assert np.linalg.norm(back) <= math.pi + 1e-12


def test_table_and_tcp_maps_invert_each_other() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        base = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-math.pi, math.pi)])
        tilt = np.array([math.pi, 0, 0]) if rng.random() < 0.5 else rng.normal(size=3)
        pose = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-math.pi, math.pi)])
        z = rng.uniform(-0.5, 0.5)
        tcp = table_to_tcp_pose(pose, base, z, tilt)
        assert tcp[2] == z
        back = tcp_pose_to_table(tcp, base, tilt)
        np.testing.assert_allclose(back[:2], pose[:2], atol=1e-12)
        assert wrap_angle(back[2] - pose[2]) == pytest.approx(0.0, abs=1e-9)
        yaw, tilt_error = tool_yaw_and_tilt_error(tcp[3:], tilt)
        assert tilt_error < 1e-7
        assert wrap_angle(yaw - (pose[2] - base[2])) == pytest.approx(0.0, abs=1e-9)
        np.testing.assert_allclose(table_to_tcp_pose(back, base, z, tilt)[:3], tcp[:3], atol=1e-12)


def test_table_to_tcp_pose_exact_numbers() -> None:
    # Base at (0.5, -0.1) turned +90 degrees: the table's -x is the base's +y.
    tcp = table_to_tcp_pose(np.array([-0.2, 0.0, 0.1]), np.array(BASE), 0.25, np.array([math.pi, 0, 0]))
    t = 0.1 - math.pi / 2
    np.testing.assert_allclose(
        tcp, [0.1, 0.7, 0.25, math.pi * math.cos(t / 2), math.pi * math.sin(t / 2), 0.0], atol=1e-12
    )


def test_tilt_error_and_yaw_of_a_tilted_tool() -> None:
    tilt = np.array([math.pi, 0, 0])
    R = yaw_matrix(0.4) @ rotvec_to_matrix([0.03, 0.0, 0.0]) @ rotvec_to_matrix(tilt)
    yaw, err = tool_yaw_and_tilt_error(matrix_to_rotvec(R), tilt)
    assert err == pytest.approx(0.03, abs=1e-9)
    assert yaw == pytest.approx(0.4, abs=1e-3)


def test_wrap_angle_and_velocity_map() -> None:
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-math.pi) == pytest.approx(-math.pi)
    assert wrap_angle(3.5, centre=3.0) == pytest.approx(3.5)
    np.testing.assert_allclose(
        table_velocity_to_base(np.array([0.01, 0.02, 0.3]), np.array(BASE)),
        [0.02, -0.01, 0, 0, 0, 0.3],
        atol=1e-15,
    )


# --- configuration ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"host": ""}, "host"),
        ({"base_pose": (0.0, math.nan, 0.0)}, "base_pose"),
        ({"base_pose": (0.0, 0.0)}, "base_pose"),
        ({"tool_z": 5.0}, "tool_z"),
        ({"tool_tilt": (math.inf, 0, 0)}, "tool_tilt"),
        ({"mode": "moveL"}, "mode"),
        ({"lookahead_time": 0.5}, "lookahead_time"),
        ({"gain": 50.0}, "gain"),
        ({"acceleration": 0.0}, "acceleration"),
        ({"stop_deceleration": -1.0}, "stop_deceleration"),
        ({"frequency": 1000.0}, "frequency"),
        ({"z_tolerance": 0.0}, "z_tolerance"),
        ({"tilt_tolerance": 1.0}, "tilt_tolerance"),
        ({"watchdog_hz": 0.0}, "watchdog_hz"),
    ],
)
def test_ur_config_names_the_bad_field(kwargs: dict[str, Any], field: str) -> None:
    args = {"host": "10.0.0.2", **kwargs}
    with pytest.raises(ValueError, match=field):
        URArmConfig(**args)


def test_ur_arm_rejects_a_bad_period() -> None:
    with pytest.raises(ValueError, match="period"):
        URArm("left", CFG, LIMITS, 0.0)


# --- the UR driver ------------------------------------------------------------------------------


def test_connect_builds_both_interfaces_once() -> None:
    arm, robot = make_arm()
    assert isinstance(arm, Arm)
    assert not arm.is_connected
    arm.connect()
    arm.connect()
    assert arm.is_connected
    assert robot.calls == [
        ("control.__init__", ("10.0.0.2", -1.0)),
        ("receive.__init__", ("10.0.0.2", -1.0)),
        ("receive.getTimestamp", ()),  # the clocks' offset at connect, to which status() is re-based
    ]
    arm2, robot2 = make_arm(URArmConfig(host="10.0.0.3", base_pose=BASE, tool_z=0.25, frequency=125))
    arm2.connect()
    assert robot2.calls[0] == ("control.__init__", ("10.0.0.3", 125.0))


def test_get_pose_maps_the_tcp_to_the_table_frame() -> None:
    arm, _ = make_arm()
    with pytest.raises(HardwareError, match="not connected"):
        arm.get_pose()
    with arm:
        np.testing.assert_allclose(arm.get_pose(), START, atol=1e-12)
        obs = arm.get_observation()
        np.testing.assert_allclose(obs["pose"], START, atol=1e-12)
        assert obs["tcp_pose"].shape == (6,) and obs["stamp"] > 0


def test_send_action_streams_the_exact_servol_pose() -> None:
    arm, robot = make_arm()
    arm.connect()
    step = arm.send_action(np.array([0.001, 0.0005, 0.002]))
    np.testing.assert_array_equal(step, [0.001, 0.0005, 0.002])
    (args,) = sent(robot)
    pose, speed, acc, t, lookahead, gain = args
    yaw = 0.102 - math.pi / 2
    want = [0.1005, 0.699, 0.25, math.pi * math.cos(yaw / 2), math.pi * math.sin(yaw / 2), 0.0]
    np.testing.assert_allclose(pose, want, atol=1e-12)
    assert isinstance(pose, list) and all(isinstance(v, float) for v in pose)
    assert (speed, acc, t, lookahead, gain) == (0.25, 0.5, PERIOD, 0.1, 300.0)
    # The script was checked before the command went out; the pose was read first.
    names = robot.names()
    assert (
        names.index("receive.getActualTCPPose")
        < names.index("control.isProgramRunning")
        < names.index("control.servoL")
    )
    np.testing.assert_allclose(arm.get_pose(), START + step, atol=1e-12)


def test_send_action_clips_speed_and_box() -> None:
    arm, robot = make_arm()
    arm.connect()
    step = arm.send_action(np.array([1.0, 0.0, -5.0]))
    np.testing.assert_allclose(step, [0.05 * PERIOD, 0.0, -0.25 * PERIOD], atol=1e-15)
    back = tcp_pose_to_table(np.array(sent(robot)[-1][0]), np.array(BASE), np.array(CFG.tool_tilt))
    np.testing.assert_allclose(back, START + step, atol=1e-12)
    # Next to the wall at x = -0.05 only the room that is left is commanded.
    arm2, robot2 = make_arm(start=np.array([-0.0505, 0.0, 0.0]))
    arm2.connect()
    step = arm2.send_action(np.array([0.01, 0.0, 0.0]))
    assert step[0] == pytest.approx(0.0005, abs=1e-12)
    back = tcp_pose_to_table(np.array(sent(robot2)[-1][0]), np.array(BASE), np.array(CFG.tool_tilt))
    assert back[0] <= -0.05 + 1e-12


def test_send_action_refuses_non_finite_input_and_sends_nothing() -> None:
    arm, robot = make_arm()
    arm.connect()
    with pytest.raises(HardwareError, match="not finite"):
        arm.send_action(np.array([math.nan, 0.0, 0.0]))
    assert not sent(robot)


def test_refused_command_raises_one_line() -> None:
    arm, robot = make_arm()
    arm.connect()
    robot.accept = False
    with pytest.raises(HardwareError, match="refused the servoL command") as info:
        arm.send_action(np.zeros(3))
    assert "\n" not in str(info.value) and "normal" in str(info.value)


def test_script_not_running_raises_and_sends_nothing() -> None:
    arm, robot = make_arm()
    arm.connect()
    robot.running, robot.safety_mode = False, 3
    with pytest.raises(HardwareError, match=r"not running \(safety mode: protective stop\)"):
        arm.send_action(np.zeros(3))
    assert not sent(robot)


def test_vendor_exception_becomes_one_line_hardware_error() -> None:
    arm, robot = make_arm()
    arm.connect()
    robot.fail["control.servoL"] = RuntimeError("RTDE control\nconnection lost")
    with pytest.raises(HardwareError, match=r"servoL failed: RTDE control connection lost$"):
        arm.send_action(np.zeros(3))


def test_tool_off_its_plane_is_refused_before_any_command() -> None:
    arm, robot = make_arm()
    arm.connect()
    robot.tcp[2] += 0.03
    with pytest.raises(HardwareError, match=r"\+30.0 mm off its fixed height"):
        arm.send_action(np.zeros(3))
    robot.tcp[2] -= 0.03
    R = rotvec_to_matrix([0.1, 0.0, 0.0]) @ rotvec_to_matrix(robot.tcp[3:])
    robot.tcp[3:] = list(matrix_to_rotvec(R))
    with pytest.raises(HardwareError, match=r"tilted 0\.100 rad"):
        arm.send_action(np.zeros(3))
    assert not sent(robot)


def test_invalid_tcp_reading_is_an_error() -> None:
    arm, robot = make_arm()
    arm.connect()
    robot.tcp = [0.0, math.nan, 0.0, 0.0, 0.0, 0.0]
    with pytest.raises(HardwareError, match="invalid tool pose"):
        arm.get_pose()


def test_speedl_mode_streams_base_frame_velocity() -> None:
    arm, robot = make_arm(URArmConfig(host="10.0.0.2", base_pose=BASE, tool_z=0.25, mode="speedL"))
    arm.connect()
    step = arm.send_action(np.array([0.001, 0.0005, 0.002]))
    (args,) = sent(robot, "control.speedL")
    xd, acc, t = args
    np.testing.assert_allclose(xd, np.array([0.0005, -0.001, 0, 0, 0, 0.002]) / PERIOD, atol=1e-12)
    assert (acc, t) == (0.5, PERIOD)
    np.testing.assert_array_equal(step, [0.001, 0.0005, 0.002])
    assert not sent(robot)  # no servoL
    robot.calls.clear()
    arm.disconnect()
    assert robot.names() == [
        "control.speedStop",
        "control.stopScript",
        "control.disconnect",
        "receive.disconnect",
    ]


def test_stop_and_disconnect_order_and_idempotence() -> None:
    arm, robot = make_arm()
    arm.stop()  # not connected: nothing to do, no error
    arm.disconnect()
    assert robot.calls == []
    arm.connect()
    arm.send_action(np.zeros(3))
    robot.calls.clear()
    arm.stop()
    assert robot.calls == [("control.servoStop", (2.0,))]
    robot.calls.clear()
    arm.disconnect()
    assert robot.names() == [
        "control.servoStop",
        "control.stopScript",
        "control.disconnect",
        "receive.disconnect",
    ]
    assert not arm.is_connected
    robot.calls.clear()
    arm.disconnect()
    arm.stop()
    assert robot.calls == []
    with pytest.raises(HardwareError, match="not connected"):
        arm.send_action(np.zeros(3))


def test_stop_never_raises_and_disconnect_survives_failures(caplog: pytest.LogCaptureFixture) -> None:
    arm, robot = make_arm()
    arm.connect()
    robot.fail["control.servoStop"] = RuntimeError("no connection")
    with caplog.at_level(logging.WARNING, logger="dlotk.hw.ur"):
        arm.stop()
        assert "stop failed: no connection" in caplog.text
        robot.fail["control.stopScript"] = RuntimeError("socket closed")
        robot.calls.clear()
        arm.disconnect()
    assert robot.names() == [
        "control.servoStop",
        "control.stopScript",
        "control.disconnect",
        "receive.disconnect",
    ]
    assert "stopScript failed: socket closed" in caplog.text
    assert not arm.is_connected


def test_context_manager_disconnects_on_error() -> None:
    arm, robot = make_arm()
    with pytest.raises(KeyError), arm:
        raise KeyError("boom")
    assert robot.names()[-1] == "receive.disconnect"
    assert not arm.is_connected


def test_connect_failures_are_one_line_and_leave_nothing_open() -> None:
    robot = FakeRobot(np.zeros(6))

    def refuse(host: str, f: float) -> Any:
        raise RuntimeError("Could not connect to robot\nat 10.0.0.2")

    arm = URArm("left", CFG, LIMITS, PERIOD, control_factory=refuse, receive_factory=refuse)
    with pytest.raises(
        HardwareError,
        match=r"cannot open RTDE control on 10\.0\.0\.2: Could not connect to robot at 10\.0\.0\.2$",
    ):
        arm.connect()
    assert not arm.is_connected

    arm = URArm(
        "left",
        CFG,
        LIMITS,
        PERIOD,
        control_factory=lambda h, f: FakeControl(robot, h, f),
        receive_factory=refuse,
    )
    with pytest.raises(HardwareError, match="cannot open RTDE receive"):
        arm.connect()
    assert robot.names() == ["control.__init__", "control.stopScript", "control.disconnect"]
    assert not arm.is_connected


def test_watchdog_is_set_on_connect_and_kicked_per_command() -> None:
    arm, robot = make_arm(URArmConfig(host="10.0.0.2", base_pose=BASE, tool_z=0.25, watchdog_hz=10.0))
    arm.connect()
    assert ("control.setWatchdog", (10.0,)) in robot.calls
    arm.send_action(np.zeros(3))
    arm.send_action(np.zeros(3))
    assert robot.names().count("control.kickWatchdog") == 2
    arm2, robot2 = make_arm(URArmConfig(host="10.0.0.2", base_pose=BASE, tool_z=0.25, watchdog_hz=10.0))
    robot2.watchdog_ok = False
    with pytest.raises(HardwareError, match="watchdog"):
        arm2.connect()
    assert robot2.names()[-3:] == ["control.stopScript", "control.disconnect", "receive.disconnect"]


def test_missing_sdk_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(HardwareError) as info:
        require("dlotk_no_such_sdk", "the test")
    msg = str(info.value)
    assert "\n" not in msg and "dlotk[hardware]" in msg and "'dlotk_no_such_sdk'" in msg
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # as if ur_rtde were not installed
    with pytest.raises(
        HardwareError, match=r"the UR driver needs the Python module 'rtde_control'.*dlotk\[hardware\]"
    ):
        URArm("left", CFG, LIMITS, PERIOD).connect()
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(
        HardwareError, match=r"the RealSense camera needs .*'pyrealsense2'.*dlotk\[hardware\]"
    ):
        RealSenseCamera("top", CameraConfig()).connect()


# --- bringing the rig up: status, teach mode, the tool in the base frame ------------------------


def test_status_reports_modes_pose_and_the_clock_drift_since_connect(monkeypatch: pytest.MonkeyPatch) -> None:
    host_clock = iter([50.0, 80.0, 80.0])  # host monotonic at connect, then at two status reads
    arm, robot = make_arm()
    monkeypatch.setattr("dlotk.hw.ur.time.monotonic", lambda: next(host_clock))
    robot.stamp = 1000.0
    arm.connect()  # host - controller = -950 s, the zero of the offset
    robot.stamp = 1029.75  # the controller's clock ran 29.75 s while the host's ran 30 s
    robot.calls.clear()
    status = arm.status()
    assert status["mode"] == "RUNNING, NORMAL"
    assert status["clock_offset_s"] == pytest.approx(0.25, abs=1e-9)
    np.testing.assert_allclose(status["pose"], START, atol=1e-12)
    assert status["model"] == "UR at 10.0.0.2" and status["teach_mode"] is False
    # Reading the status sends nothing that moves.
    assert not {"control.servoL", "control.speedL", "control.teachMode"} & set(robot.names())
    robot.safety_mode, robot.robot_mode = 3, 5
    assert arm.status()["mode"] == "IDLE, PROTECTIVE STOP"


def test_status_without_a_controller_clock_has_no_offset(caplog: pytest.LogCaptureFixture) -> None:
    arm, robot = make_arm()
    robot.fail["receive.getTimestamp"] = RuntimeError("no such field")
    with caplog.at_level(logging.WARNING, logger="dlotk.hw.ur"):
        arm.connect()  # a missing clock does not fail the connection
    assert arm.is_connected and "cannot read the controller's clock" in caplog.text
    assert arm.status()["clock_offset_s"] is None
    arm.disconnect()
    with pytest.raises(HardwareError, match="not connected"):
        arm.status()


def test_teach_mode_blocks_streaming_and_disconnect_leaves_it() -> None:
    arm, robot = make_arm()
    arm.connect()
    arm.teach_mode(True)
    assert arm.status()["teach_mode"] is True
    robot.calls.clear()
    with pytest.raises(HardwareError, match="teach") as err:
        arm.send_action(np.array([0.001, 0.0, 0.0]))
    assert "\n" not in str(err.value)
    assert sent(robot) == [] and "control.isProgramRunning" not in robot.names()
    robot.calls.clear()
    arm.disconnect()
    # Free-drive ends before the script stops and the connection closes.
    assert robot.names() == [
        "control.endTeachMode",
        "control.servoStop",
        "control.stopScript",
        "control.disconnect",
        "receive.disconnect",
    ]
    arm.connect()
    arm.teach_mode(True)
    arm.teach_mode(False)
    arm.send_action(np.zeros(3))  # streaming again once teach mode is left
    assert len(sent(robot)) == 1


def test_refused_teach_mode_is_one_line_and_leaves_it_off() -> None:
    arm, robot = make_arm()
    arm.connect()
    robot.teach_ok, robot.safety_mode = False, 5
    with pytest.raises(HardwareError, match=r"refused teachMode.*safeguard stop") as err:
        arm.teach_mode(True)
    assert "\n" not in str(err.value) and arm.status()["teach_mode"] is False
    robot.fail["control.teachMode"] = RuntimeError("RTDE control script is not running\nreconnect")
    with pytest.raises(HardwareError, match="teachMode failed: RTDE control script is not running reconnect"):
        arm.teach_mode(True)
    with pytest.raises(HardwareError, match="not connected"):
        make_arm()[0].teach_mode(True)


def test_tool_point_in_base_is_what_the_robot_reports() -> None:
    arm, robot = make_arm()
    arm.connect()
    robot.tcp = [0.31, -0.42, 0.05, 3.1, 0.0, 0.0]  # the tool pressed on the table, by hand
    np.testing.assert_array_equal(arm.tool_point_in_base(), [0.31, -0.42])
    robot.tcp = [float("nan")] * 6
    with pytest.raises(HardwareError, match="invalid tool pose"):
        arm.tool_point_in_base()


# --- the calls the fakes saw exist on the real SDKs ----------------------------------------------


def _split_params(text: str) -> list[str]:
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch in "[(<":
            depth += 1
        elif ch in "])>":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    if cur.strip():
        parts.append(cur.strip())
    return parts


def pybind_arities(func: Any, name: str) -> list[tuple[int, int]]:
    """(required, total) positional parameters, self excluded, of each overload in a pybind docstring."""
    out = []
    for line in (func.__doc__ or "").splitlines():
        m = re.match(rf"^(?:\d+\. )?{re.escape(name)}\((.*)\) -> ", line)
        if m:
            params = _split_params(m.group(1))[1:]
            out.append((sum(1 for p in params if "=" not in p), len(params)))
    return out


def _exercise_ur_driver() -> list[tuple[str, tuple[Any, ...]]]:
    calls: list[tuple[str, tuple[Any, ...]]] = []
    for mode in ("servoL", "speedL"):
        arm, robot = make_arm(
            URArmConfig(host="10.0.0.2", base_pose=BASE, tool_z=0.25, mode=mode, watchdog_hz=10.0)
        )  # type: ignore[arg-type]
        arm.connect()
        arm.get_pose()
        arm.send_action(np.array([0.001, 0.0, 0.001]))
        robot.running = False
        with pytest.raises(HardwareError):
            arm.send_action(np.zeros(3))
        robot.running, robot.accept = True, False
        with pytest.raises(HardwareError):
            arm.send_action(np.zeros(3))
        arm.stop()
        arm.status()
        arm.teach_mode(True)
        arm.tool_point_in_base()
        arm.teach_mode(False)
        arm.teach_mode(True)
        arm.disconnect()  # leaves teach mode first
        calls += robot.calls
    return calls


def test_every_rtde_call_exists_on_the_real_ur_rtde_with_that_arity() -> None:
    import rtde_control  # the hardware extra is installed for the tests (.ci/run)
    import rtde_receive

    classes = {"control": rtde_control.RTDEControlInterface, "receive": rtde_receive.RTDEReceiveInterface}
    calls = _exercise_ur_driver()
    seen = {name for name, _ in calls}
    assert {"control.servoL", "control.speedL", "receive.getActualTCPPose", "control.servoStop"} <= seen
    assert {
        "control.teachMode",
        "control.endTeachMode",
        "receive.getTimestamp",
        "receive.getRobotMode",
    } <= seen
    for qualified, args in calls:
        owner, method = qualified.split(".")
        real = getattr(classes[owner], method, None)
        assert real is not None, f"{qualified} is not a method of the installed ur_rtde"
        arities = pybind_arities(real, method)
        assert arities, f"no signature in the docstring of {qualified}"
        assert any(lo <= len(args) <= hi for lo, hi in arities), f"{qualified}{args}: arity {arities}"


class FakeRSFrame:
    def __init__(self, number: int, image: np.ndarray, log: list[str]) -> None:
        self.number, self.image, self.log = number, image, log

    def __bool__(self) -> bool:
        return True

    def get_data(self) -> np.ndarray:
        self.log.append("video_frame.get_data")
        return self.image

    def get_frame_number(self) -> int:
        self.log.append("video_frame.get_frame_number")
        return self.number


class FakeRSFrameset:
    def __init__(self, color: FakeRSFrame, log: list[str]) -> None:
        self.color, self.log = color, log

    def get_color_frame(self) -> FakeRSFrame:
        self.log.append("composite_frame.get_color_frame")
        return self.color


class FakeRS:
    """A stand-in for the ``pyrealsense2`` module: a pipeline fed from a queue, every call logged."""

    def __init__(self, start_error: Exception | None = None) -> None:
        self.log: list[str] = []
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.frames: queue.Queue[Any] = queue.Queue()
        self.start_error = start_error
        self.stream = SimpleNamespace(color="stream.color")
        self.format = SimpleNamespace(bgr8="format.bgr8")
        self.option = SimpleNamespace(
            enable_auto_exposure="option.enable_auto_exposure", exposure="option.exposure"
        )
        self.stopped = 0
        rs = self

        class Sensor:
            def set_option(self, option: str, value: float) -> None:
                rs._call("color_sensor.set_option", option, value)

        class Device:
            def first_color_sensor(self) -> Sensor:
                rs._call("device.first_color_sensor")
                return Sensor()

        class Profile:
            def get_device(self) -> Device:
                rs._call("pipeline_profile.get_device")
                return Device()

        class Config:
            def enable_device(self, serial: str) -> None:
                rs._call("config.enable_device", serial)

            def enable_stream(self, *args: Any) -> None:
                rs._call("config.enable_stream", *args)

        class Pipeline:
            def start(self, config: Any) -> Profile:
                rs._call("pipeline.start", config)
                if rs.start_error is not None:
                    raise rs.start_error
                return Profile()

            def wait_for_frames(self, timeout_ms: int) -> FakeRSFrameset:
                rs._call("pipeline.wait_for_frames", timeout_ms)
                try:
                    item = rs.frames.get(timeout=0.02)
                except queue.Empty:
                    raise RuntimeError(f"Frame didn't arrive within {timeout_ms}") from None
                if isinstance(item, Exception):
                    raise item
                number, image = item
                return FakeRSFrameset(FakeRSFrame(number, image, rs.log), rs.log)

            def stop(self) -> None:
                rs._call("pipeline.stop")
                rs.stopped += 1

        self._pipeline_cls, self._config_cls = Pipeline, Config

    def _call(self, name: str, *args: Any) -> None:
        self.calls.append((name, args))
        self.log.append(name)

    def pipeline(self) -> Any:
        self.log.append("pyrealsense2.pipeline")
        return self._pipeline_cls()

    def config(self) -> Any:
        self.log.append("pyrealsense2.config")
        return self._config_cls()

    def push(self, number: int, shape: tuple[int, int, int] = (480, 640, 3)) -> None:
        self.frames.put((number, np.full(shape, number % 256, dtype=np.uint8)))


def test_every_pyrealsense2_name_used_exists_on_the_real_module() -> None:
    import pyrealsense2 as rs

    fake = FakeRS()
    fake.push(7)
    cam = RealSenseCamera("top", CameraConfig(serial="123", auto_exposure=False, exposure=150.0), rs=fake)
    cam.connect()
    cam.read()
    cam.disconnect()
    for attr in ("stream.color", "format.bgr8", "option.enable_auto_exposure", "option.exposure"):
        owner, name = attr.split(".")
        assert hasattr(getattr(rs, owner), name), attr
    arity_of = dict(fake.calls)
    for used in set(fake.log):
        owner, name = used.split(".")
        real = getattr(rs, name) if owner == "pyrealsense2" else getattr(getattr(rs, owner), name, None)
        assert real is not None, f"pyrealsense2 has no {used}"
        if used in arity_of and owner != "pyrealsense2":
            arities = pybind_arities(real, name)
            assert arities, used
            assert any(lo <= len(arity_of[used]) <= hi for lo, hi in arities), f"{used}: {arities}"


def test_every_cv2_name_used_exists() -> None:
    for name in ("isOpened", "set", "get", "read", "release"):
        assert hasattr(cv2.VideoCapture, name)
    for prop in ("CAP_PROP_FRAME_WIDTH", "CAP_PROP_FRAME_HEIGHT", "CAP_PROP_FPS", "CAP_PROP_BUFFERSIZE"):
        assert hasattr(cv2, prop)
    assert hasattr(cv2, "CAP_PROP_AUTO_EXPOSURE") and hasattr(cv2, "CAP_PROP_EXPOSURE")


# --- cameras ------------------------------------------------------------------------------------


class FakeCapture:
    """A ``cv2.VideoCapture`` stand-in fed from a queue; ``native`` is the size the device insists on."""

    def __init__(self, opened: bool = True, native: tuple[int, int] | None = None) -> None:
        self.opened, self.native = opened, native
        self.props: dict[int, float] = {}
        self.frames: queue.Queue[Any] = queue.Queue()
        self.released = 0

    def isOpened(self) -> bool:
        return self.opened

    def set(self, prop: int, value: float) -> bool:
        self.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        if self.native is not None and prop == cv2.CAP_PROP_FRAME_WIDTH:
            return float(self.native[0])
        if self.native is not None and prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return float(self.native[1])
        return self.props.get(prop, 0.0)

    def read(self) -> tuple[bool, np.ndarray | None]:
        try:
            item = self.frames.get(timeout=0.02)
        except queue.Empty:
            return False, None
        if isinstance(item, Exception):
            raise item
        return True, item

    def release(self) -> None:
        self.released += 1

    def push(self, value: int, shape: tuple[int, int, int] = (480, 640, 3)) -> None:
        self.frames.put(np.full(shape, value, dtype=np.uint8))


def wait_for_index(cam: Any, index: int, timeout: float = 2.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        latest = cam._latest
        if latest is not None and latest.index >= index:
            return
        time.sleep(0.002)
    raise AssertionError(f"frame {index} never arrived")


def opencv(config: CameraConfig | None = None, **kwargs: Any) -> tuple[OpenCVCamera, FakeCapture]:
    cap = FakeCapture(**kwargs)
    devices: list[Any] = []

    def factory(device: int | str) -> FakeCapture:
        devices.append(device)
        return cap

    cam = OpenCVCamera("top", config or CameraConfig(stall_timeout=0.5), capture_factory=factory)
    return cam, cap


def test_opencv_camera_freshness_staleness_and_drops() -> None:
    cam, cap = opencv()
    assert isinstance(cam, Camera)
    cap.push(10)
    t0, w0 = time.monotonic(), time.time()
    cam.connect()
    assert cam.is_connected
    assert cap.props[cv2.CAP_PROP_FRAME_WIDTH] == 640 and cap.props[cv2.CAP_PROP_FRAME_HEIGHT] == 480
    assert cap.props[cv2.CAP_PROP_FPS] == 30
    first = cam.read(timeout=0.5)
    assert first.index == 0 and first.image.shape == (480, 640, 3) and first.image[0, 0, 0] == 10
    assert t0 <= first.stamp <= time.monotonic() and abs(first.wall_time - w0) < 1.0
    with pytest.raises(StaleFrameError, match="no new frame within"):
        cam.read(timeout=0.05)  # frame 0 was returned: nothing new
    for v in (11, 12, 13):
        cap.push(v)
    wait_for_index(cam, 3)
    newest = cam.read(timeout=0.5)
    assert newest.index == 3 and newest.image[0, 0, 0] == 13  # 1 and 2 were never read: the gap shows it
    assert cam.read_latest(max_age=1.0) is newest
    time.sleep(0.06)
    with pytest.raises(StaleFrameError, match="ms old"):
        cam.read_latest(max_age=0.05)
    cam.disconnect()
    assert cap.released == 1 and not cam.is_connected
    cam.disconnect()
    assert cap.released == 1
    with pytest.raises(HardwareError, match="not connected") as info:
        cam.read(timeout=0.1)
    assert not isinstance(info.value, StaleFrameError)


def test_read_waits_for_the_next_frame() -> None:
    cam, cap = opencv()
    cap.push(1)
    with cam:
        cam.read()
        cap.push(2)
        frame = cam.read(timeout=1.0)
        assert frame.index == 1 and frame.image[0, 0, 0] == 2


def test_opencv_camera_that_cannot_open() -> None:
    cam, cap = opencv(opened=False)
    with pytest.raises(HardwareError, match=r"OpenCV camera 'top': cannot open device 0$"):
        cam.connect()
    assert cap.released == 1 and not cam.is_connected


def test_opencv_camera_of_another_size() -> None:
    cam, cap = opencv(native=(320, 240))
    with pytest.raises(HardwareError, match="gives 320x240, not the configured 640x480"):
        cam.connect()
    assert cap.released == 1
    # A device that claims the size but sends other frames is caught by the first frame.
    cam, cap = opencv()
    cap.push(0, shape=(240, 320, 3))
    with pytest.raises(HardwareError, match=r"shape \(240, 320, 3\)"):
        cam.connect()
    assert cap.released == 1 and not cam.is_connected


def test_opencv_camera_with_no_first_frame() -> None:
    cam, _ = opencv(CameraConfig(stall_timeout=0.1))
    with pytest.raises(HardwareError, match=r"no frame within 0\.1 s of opening"):
        cam.connect()


def test_exposure_settings_reach_the_device() -> None:
    cam, cap = opencv(CameraConfig(auto_exposure=False, exposure=120.0, stall_timeout=0.5))
    cap.push(0)
    with cam:
        assert cap.props[cv2.CAP_PROP_AUTO_EXPOSURE] == 1.0
        assert cap.props[cv2.CAP_PROP_EXPOSURE] == 120.0
    cam, cap = opencv()
    cap.push(0)
    with cam:
        assert cv2.CAP_PROP_AUTO_EXPOSURE not in cap.props  # None: the device's own setting


def test_a_dying_capture_thread_surfaces_its_error_without_hanging() -> None:
    cam, cap = opencv()
    cap.push(0)
    cam.connect()
    cam.read()
    cap.frames.put(cv2.error("device unplugged"))
    t0 = time.monotonic()
    with pytest.raises(HardwareError, match="capture stopped: device unplugged") as info:
        cam.read(timeout=5.0)
    assert time.monotonic() - t0 < 2.0 and not isinstance(info.value, StaleFrameError)
    with pytest.raises(HardwareError, match="capture stopped"):
        cam.read_latest(max_age=10.0)  # sticky, even for the newest frame
    cam.disconnect()
    assert cap.released == 1


def test_a_frame_of_the_wrong_size_mid_stream_stops_the_capture() -> None:
    cam, cap = opencv()
    cap.push(0)
    with cam:
        cap.push(1, shape=(480, 640, 4))
        with pytest.raises(HardwareError, match=r"capture stopped: .*shape \(480, 640, 4\)"):
            cam.read(timeout=2.0)
            cam.read(timeout=2.0)


def test_a_stalled_device_surfaces_after_the_stall_timeout() -> None:
    cam, cap = opencv(CameraConfig(stall_timeout=0.2))
    cap.push(0)
    with cam:
        cam.read()
        t0 = time.monotonic()
        with pytest.raises(HardwareError, match=r"capture stopped: no frame for 0\.[2-9] s") as info:
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                try:
                    cam.read(timeout=0.1)
                except StaleFrameError:
                    continue
        assert time.monotonic() - t0 < 1.5
        assert "the device returned no image" in str(info.value)


def test_realsense_camera_stream_setup_indices_and_stop() -> None:
    fake = FakeRS()
    fake.push(100)
    cfg = CameraConfig(
        width=640, height=480, fps=30, serial="0123", auto_exposure=False, exposure=150.0, stall_timeout=0.5
    )
    cam = RealSenseCamera("top", cfg, rs=fake)
    cam.connect()
    calls = dict(fake.calls)
    assert calls["config.enable_device"] == ("0123",)
    assert calls["config.enable_stream"] == ("stream.color", 640, 480, "format.bgr8", 30)
    assert ("color_sensor.set_option", ("option.enable_auto_exposure", 0.0)) in fake.calls
    assert ("color_sensor.set_option", ("option.exposure", 150.0)) in fake.calls
    assert cam.read().index == 0
    fake.push(101)
    wait_for_index(cam, 1)
    frame = cam.read()
    assert frame.index == 1 and frame.image.dtype == np.uint8 and frame.image[0, 0, 0] == 101
    fake.push(105)  # the device dropped 102-104
    wait_for_index(cam, 5)
    assert cam.read().index == 5
    cam.disconnect()
    cam.disconnect()
    assert fake.stopped == 1 and not cam.is_connected


def test_realsense_frame_is_a_copy() -> None:
    fake = FakeRS()
    buffer = np.full((480, 640, 3), 9, dtype=np.uint8)
    fake.frames.put((1, buffer))
    with RealSenseCamera("top", CameraConfig(stall_timeout=0.5), rs=fake) as cam:
        frame = cam.read()
    assert not np.shares_memory(frame.image, buffer)  # librealsense's buffer goes back to its pool
    np.testing.assert_array_equal(frame.image, buffer)


def test_realsense_start_failure_is_one_line() -> None:
    fake = FakeRS(start_error=RuntimeError("No device connected\n(check USB)"))
    cam = RealSenseCamera("top", CameraConfig(serial="0123"), rs=fake)
    with pytest.raises(
        HardwareError,
        match=r"\(serial 0123\): cannot start a 640x480 bgr8 stream at 30 fps: No device connected \(check USB\)$",
    ):
        cam.connect()
    assert not cam.is_connected


def test_realsense_timeouts_surface_as_a_stall() -> None:
    fake = FakeRS()
    fake.push(1)
    cam = RealSenseCamera("top", CameraConfig(stall_timeout=0.2), rs=fake)
    with cam:
        cam.read()
        with pytest.raises(
            HardwareError, match=r"no frame for .* \(last error: Frame didn't arrive within 200\)"
        ):
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                try:
                    cam.read(timeout=0.1)
                except StaleFrameError:
                    continue
    assert fake.stopped == 1


def test_make_camera_and_camera_config() -> None:
    assert isinstance(make_camera("opencv", "a", CameraConfig()), OpenCVCamera)
    assert isinstance(make_camera("realsense", "b", CameraConfig()), RealSenseCamera)
    with pytest.raises(ValueError, match="camera kind 'usb'"):
        make_camera("usb", "c", CameraConfig())  # type: ignore[arg-type]
    for kwargs, field in (
        ({"width": 0}, "width"),
        ({"height": 1.5}, "height"),
        ({"fps": -1}, "fps"),
        ({"device": -1}, "device"),
        ({"device": ""}, "device"),
        ({"serial": ""}, "serial"),
        ({"exposure": -3.0}, "exposure"),
        ({"exposure": 100.0, "auto_exposure": True}, "auto_exposure"),
        ({"stall_timeout": 0.0}, "stall_timeout"),
    ):
        with pytest.raises(ValueError, match=field):
            CameraConfig(**kwargs)  # type: ignore[arg-type]
    assert CameraConfig(device="/dev/video2").device == "/dev/video2"
    assert CameraConfig(exposure=100.0).manual_exposure is True
    assert CameraConfig(auto_exposure=True).manual_exposure is False
    assert CameraConfig().manual_exposure is None
