"""Properties of the per-arm command limits, alone and through the UR driver.

Whatever the pose (inside the box or outside it) and whatever the increment asked (huge,
tiny, any direction): a pose inside the box stays inside, a pose outside never moves
further out, the planar speed and the yaw rate stay within their limits, a command already
within every limit passes unchanged, and non-finite input is refused.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dlotk.hw.base import HardwareError
from dlotk.hw.limits import ArmLimits
from dlotk.hw.ur import (
    URArm,
    URArmConfig,
    table_to_tcp_pose,
    tcp_pose_to_table,
    tool_yaw_and_tilt_error,
    wrap_angle,
)
from dlotk.sim.config import WorkspaceBox


@st.composite
def boxes(draw: st.DrawFn) -> WorkspaceBox:
    def interval(lo: float, hi: float, max_width: float) -> tuple[float, float]:
        a = draw(st.floats(lo, hi))
        w = draw(st.floats(1e-3, max_width))
        return (a, a + w)

    return WorkspaceBox(x=interval(-1.0, 1.0, 1.0), y=interval(-1.0, 1.0, 1.0), yaw=interval(-3.0, 3.0, 3.0))


@st.composite
def limits(draw: st.DrawFn) -> ArmLimits:
    return ArmLimits(
        draw(boxes()), max_speed=draw(st.floats(1e-3, 1.0)), max_yaw_rate=draw(st.floats(1e-3, 3.2))
    )


def _bounds(box: WorkspaceBox) -> list[tuple[float, float]]:
    return [box.x, box.y, box.yaw]


@st.composite
def inside(draw: st.DrawFn, box: WorkspaceBox) -> np.ndarray:
    out = []
    for lo, hi in _bounds(box):
        f = draw(st.one_of(st.just(0.0), st.just(1.0), st.floats(0.0, 1.0)))
        out.append(min(max(lo + f * (hi - lo), lo), hi))  # the walls themselves included
    return np.array(out)


anywhere = st.one_of(st.floats(-10.0, 10.0), st.floats(-1e6, 1e6), st.floats(-1e15, 1e15))
increment = st.one_of(
    st.floats(-1e-9, 1e-9),
    st.floats(-0.02, 0.02),
    st.floats(-1e6, 1e6),
    st.floats(allow_nan=False, allow_infinity=False),  # up to the largest doubles
)
drs = st.tuples(increment, increment, increment).map(np.array)
periods = st.floats(1e-3, 1.0)


def _distance_out(v: float, lo: float, hi: float) -> float:
    return max(lo - v, 0.0, v - hi)


def _check_rates(lim: ArmLimits, out: np.ndarray, dt: float, tol: float = 0.0) -> None:
    step = lim.max_speed * dt
    assert math.hypot(out[0], out[1]) <= step + tol
    assert abs(out[2]) <= lim.max_yaw_rate * dt + tol


@settings(deadline=None, max_examples=300)
@given(data=st.data(), lim=limits(), dt=periods, dr=drs)
def test_a_pose_inside_the_box_stays_inside(
    data: st.DataObject, lim: ArmLimits, dt: float, dr: np.ndarray
) -> None:
    pose = data.draw(inside(lim.box))
    out = lim.clip(pose, dr, dt)
    assert lim.box.contains(pose + out), (pose, out)
    _check_rates(lim, out, dt)


@settings(deadline=None, max_examples=300)
@given(lim=limits(), dt=periods, dr=drs, pose=st.tuples(anywhere, anywhere, anywhere).map(np.array))
def test_a_pose_outside_never_moves_further_out(
    lim: ArmLimits, dt: float, dr: np.ndarray, pose: np.ndarray
) -> None:
    out = lim.clip(pose, dr, dt)
    nxt = pose + out
    for k, (lo, hi) in enumerate(_bounds(lim.box)):
        assert _distance_out(nxt[k], lo, hi) <= _distance_out(pose[k], lo, hi), (k, pose, out)
    _check_rates(lim, out, dt)


@settings(deadline=None, max_examples=200)
@given(data=st.data(), lim=limits(), dt=periods)
def test_a_command_within_every_limit_passes_unchanged(
    data: st.DataObject, lim: ArmLimits, dt: float
) -> None:
    pose = data.draw(inside(lim.box))
    # An increment that keeps the pose inside and is below both rates.
    dr = []
    for k, (lo, hi) in enumerate(_bounds(lim.box)):
        rate = lim.max_speed / 2 if k < 2 else lim.max_yaw_rate
        room_lo, room_hi = max(lo - pose[k], -rate * dt), min(hi - pose[k], rate * dt)
        dr.append(data.draw(st.floats(room_lo, room_hi)) if room_lo < room_hi else 0.0)
    dr_arr = np.array(dr)
    if not lim.box.contains(pose + dr_arr):  # the sum rounds across a wall: not this property's case
        return
    np.testing.assert_array_equal(lim.clip(pose, dr_arr, dt), dr_arr)


@settings(deadline=None, max_examples=200)
@given(lim=limits(), dt=periods, dr=drs)
def test_the_direction_is_kept_away_from_the_walls(lim: ArmLimits, dt: float, dr: np.ndarray) -> None:
    centre = np.array([(lo + hi) / 2 for lo, hi in _bounds(lim.box)])
    half = min(hi - lo for lo, hi in _bounds(lim.box)[:2]) / 2
    if lim.max_speed * dt >= half:
        return  # a step could reach a wall
    out = lim.clip(centre, dr, dt)
    step = lim.max_speed * dt
    big = float(max(abs(dr[0]), abs(dr[1])))
    length = big * math.hypot(dr[0] / big, dr[1] / big) if big > 0 else 0.0  # inf, not an overflow error
    if length <= step:
        np.testing.assert_array_equal(out[:2], dr[:2])  # below the limit: exactly what was asked
        return
    u = dr[:2] / big  # no overflow, whatever the size of dr
    u /= np.linalg.norm(u)
    norm = math.hypot(out[0], out[1])
    np.testing.assert_allclose(out[:2] / norm, u, atol=1e-9)
    assert norm == pytest.approx(step, rel=1e-9)  # above it: the limit's length, same direction


bad = st.sampled_from([math.nan, math.inf, -math.inf])


@settings(deadline=None, max_examples=100)
@given(lim=limits(), where=st.integers(0, 5), value=bad, dr=drs)
def test_non_finite_input_is_refused(lim: ArmLimits, where: int, value: float, dr: np.ndarray) -> None:
    pose = np.array([np.mean(b) for b in _bounds(lim.box)])
    dr = dr.copy()
    (pose if where < 3 else dr)[where % 3] = value
    with pytest.raises(HardwareError, match="not finite"):
        lim.clip(pose, dr, 0.1)


@pytest.mark.parametrize("dt", [0.0, -0.1, math.nan, math.inf])
def test_a_bad_period_is_refused(dt: float) -> None:
    lim = ArmLimits(WorkspaceBox(x=(0.0, 1.0), y=(0.0, 1.0)))
    with pytest.raises(HardwareError, match="period"):
        lim.clip(np.zeros(3), np.zeros(3), dt)


def test_a_bad_shape_is_refused() -> None:
    lim = ArmLimits(WorkspaceBox(x=(0.0, 1.0), y=(0.0, 1.0)))
    with pytest.raises(HardwareError, match="got 2 and 3 values"):
        lim.clip(np.zeros(2), np.zeros(3), 0.1)


# --- through the UR driver ----------------------------------------------------------------------


class _Robot:
    """A perfect servo: the tool is wherever servoL last sent it."""

    def __init__(self, tcp: np.ndarray) -> None:
        self.tcp = [float(v) for v in tcp]
        self.sent: list[list[float]] = []

    def control(self, host: str, f: float) -> Any:
        robot = self

        class Control:
            def servoL(self, pose: list[float], *args: float) -> bool:
                robot.sent.append(list(pose))
                robot.tcp = list(pose)
                return True

            def isProgramRunning(self) -> bool:
                return True

            def servoStop(self, a: float) -> bool:
                return True

            def stopScript(self) -> None:
                pass

            def disconnect(self) -> None:
                pass

        return Control()

    def receive(self, host: str, f: float) -> Any:
        robot = self

        class Receive:
            def getActualTCPPose(self) -> list[float]:
                return list(robot.tcp)

            def getSafetyMode(self) -> int:
                return 1

            def disconnect(self) -> None:
                pass

        return Receive()


PERIOD = 1.0 / 30.0
TOL = 1e-9  # the base-frame round trip costs a few ulps of the poses (metres, radians)

base_poses = st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-math.pi, math.pi))


def _run_arm(
    lim: ArmLimits, base: tuple[float, float, float], start: np.ndarray, steps: list[np.ndarray]
) -> None:
    config = URArmConfig(host="sim", base_pose=base, tool_z=0.3)
    b, tilt = np.array(base), np.array(config.tool_tilt)
    robot = _Robot(table_to_tcp_pose(start, b, config.tool_z, tilt))
    centre = sum(lim.box.yaw) / 2
    with URArm(
        "arm", config, lim, PERIOD, control_factory=robot.control, receive_factory=robot.receive
    ) as arm:
        prev = start.copy()
        for dr in steps:
            out = arm.send_action(dr)
            tcp = np.array(robot.sent[-1])
            assert tcp[2] == config.tool_z
            assert tool_yaw_and_tilt_error(tcp[3:], tilt)[1] < 1e-6
            now = tcp_pose_to_table(tcp, b, tilt)
            now[2] = wrap_angle(now[2], centre)
            np.testing.assert_allclose(now, prev + out, atol=TOL)
            for k, (lo, hi) in enumerate(_bounds(lim.box)):
                assert _distance_out(now[k], lo, hi) <= _distance_out(prev[k], lo, hi) + TOL, (k, prev, now)
            assert math.hypot(*(now[:2] - prev[:2])) <= lim.max_speed * PERIOD + TOL
            assert abs(now[2] - prev[2]) <= lim.max_yaw_rate * PERIOD + TOL
            prev = now


@settings(deadline=None, max_examples=60)
@given(data=st.data(), lim=limits(), base=base_poses, steps=st.lists(drs, min_size=1, max_size=6))
def test_the_pose_sent_by_the_ur_driver_stays_in_the_box(
    data: st.DataObject, lim: ArmLimits, base: tuple[float, float, float], steps: list[np.ndarray]
) -> None:
    _run_arm(lim, base, data.draw(inside(lim.box)), steps)


@settings(deadline=None, max_examples=40)
@given(
    lim=limits(),
    base=base_poses,
    start=st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)).map(np.array),
    steps=st.lists(drs, min_size=1, max_size=6),
)
def test_the_ur_driver_never_moves_a_pose_further_out(
    lim: ArmLimits, base: tuple[float, float, float], start: np.ndarray, steps: list[np.ndarray]
) -> None:
    centre = sum(lim.box.yaw) / 2
    start = start.copy()
    start[2] = wrap_angle(start[2], centre)  # the driver reads yaws within pi of the box's centre
    _run_arm(lim, base, start, steps)
