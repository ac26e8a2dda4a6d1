"""Per-arm command limits applied inside every driver: the workspace box and the speed limits.

:meth:`ArmLimits.clip` is the last thing a command passes before it reaches an arm, real or
simulated, and what it returns is what is sent and logged. It never lets a command leave
the box or exceed a speed, whatever the controller asked: the translation is scaled down as
a vector (the direction is kept), the yaw rate is cut, and the result is then cut to the
box. A pose already outside the box (after a collision, or a box edited mid-run) may only
move back towards it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dlotk.hw.base import HardwareError
from dlotk.sim.config import WorkspaceBox


@dataclass(frozen=True)
class ArmLimits:
    """Limits of one arm in the table frame.

    Attributes:
        box: Workspace box of the gripper (x, y in m, yaw in rad).
        max_speed: Largest planar speed of the gripper (m/s).
        max_yaw_rate: Largest yaw rate (rad/s).
    """

    box: WorkspaceBox
    max_speed: float = 0.05
    max_yaw_rate: float = 0.25

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_speed) and 0 < self.max_speed <= 1.0):
            raise ValueError(f"max_speed={self.max_speed!r} m/s is out of range (0, 1]")
        if not (math.isfinite(self.max_yaw_rate) and 0 < self.max_yaw_rate <= 3.2):
            raise ValueError(f"max_yaw_rate={self.max_yaw_rate!r} rad/s is out of range (0, 3.2]")

    def clip(self, pose: np.ndarray, dr: np.ndarray, dt: float) -> np.ndarray:
        """The increment ``(3,)`` safe to command from ``pose`` ``(3,)`` over ``dt`` seconds.

        Raises:
            HardwareError: ``pose`` or ``dr`` is not three finite numbers, or ``dt`` is not positive.
        """
        pose = np.asarray(pose, dtype=np.float64).reshape(-1)
        dr = np.asarray(dr, dtype=np.float64).reshape(-1)
        if pose.shape != (3,) or dr.shape != (3,):
            raise HardwareError(
                f"arm pose and command must be (x, y, yaw); got {pose.size} and {dr.size} values"
            )
        if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(dr))):
            raise HardwareError("arm pose or command is not finite (NaN or inf); nothing was sent")
        if not (math.isfinite(dt) and dt > 0):
            raise HardwareError(f"control period {dt!r} s must be positive")
        out = dr.copy()
        step = self.max_speed * dt
        # The length through the larger component: hypot of two doubles near the largest
        # double overflows to inf, which would turn a huge request into no motion at all.
        big = float(max(abs(out[0]), abs(out[1])))
        if big > 0:
            unit = out[:2] / big
            length = float(np.hypot(unit[0], unit[1]))  # in [1, sqrt(2)]
            if length > step / big:
                out[:2] = unit * (step / length)
                while float(np.hypot(out[0], out[1])) > step:  # rounding can leave it an ulp long
                    out[:2] *= 1.0 - 2.0**-52
        out[2] = float(np.clip(out[2], -self.max_yaw_rate * dt, self.max_yaw_rate * dt))
        for k, (lo, hi) in enumerate((self.box.x, self.box.y, self.box.yaw)):
            cur, nxt = pose[k], pose[k] + out[k]
            # Inside: cut at the wall. Outside: only motion back towards the box (never further out).
            lo_k, hi_k = min(lo, cur), max(hi, cur)
            # Only a command that crosses a wall is changed: recomputing every one as
            # (cur + d) - cur rounds, which altered commands within every limit and let the yaw
            # rate exceed its limit by an ulp.
            if nxt > hi_k:
                out[k] = hi_k - cur
                while pose[k] + out[k] > hi_k:  # (cur + (hi - cur)) may round past hi
                    out[k] = np.nextafter(out[k], -np.inf)
            elif nxt < lo_k:
                out[k] = lo_k - cur
                while pose[k] + out[k] < lo_k:
                    out[k] = np.nextafter(out[k], np.inf)
        return out
