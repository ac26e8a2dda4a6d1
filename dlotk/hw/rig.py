"""The dual-arm rig: two arms, the overhead camera and the tracker, behind one safety layer.

:class:`Rig` is what the run loop talks to. It composes two :class:`~dlotk.hw.base.Arm`
objects (UR arms or the twin's simulated ones), a :class:`~dlotk.hw.base.Camera` and the
marker tracker, and adds what neither arm can know alone:

* **The stretch limit** across both grippers: every decision passes
  :func:`~dlotk.sim.safety.safe_increment` (box margins, no further separation near the
  limit, no turning the ends of a nearly taut DLO), the same layer ``dlotk eval`` applies in
  simulation. The simulator's clamp-gap test is not used: on the rig the end markers sit in
  the grippers, so that gap is tracking noise, not tension.
* **The watchdog** (:class:`Watchdog`): tracking lost for more than a set number of frames
  stops both arms.
* **Dry runs**: commands are printed and logged, never sent.

Each arm's own driver clips its command to its workspace box and speed limits
(:class:`~dlotk.hw.limits.ArmLimits`); what the arms return is what the rig reports as sent.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from dlotk.constants import N_KEYPOINTS
from dlotk.hw.base import Arm, Camera, Frame, HardwareError, SafetyStopError
from dlotk.hw.tracker import MarkerTracker, Tracking
from dlotk.sim.config import EnvConfig
from dlotk.sim.safety import safe_increment


@dataclass
class RigObservation:
    """What the rig saw at one camera frame.

    Attributes:
        frame: The camera frame.
        tracking: The tracker's result on it (keypoints in the table frame).
        r: Measured gripper poses ``(2, 3)``, read right after the frame.
        capture_s: Time spent waiting for the frame (s).
        track_s: Time the tracker took (s).
    """

    frame: Frame
    tracking: Tracking
    r: np.ndarray
    capture_s: float
    track_s: float


class Watchdog:
    """Judges every frame usable or not, and stops the rig after too many unusable ones in a row.

    A frame is unusable when the tracker calls it lost, or when fewer than ``min_visible``
    markers were measured in it (an end marker filled from its gripper counts as measured):
    with most markers unseen the estimates are guesses, and a controller must not act on
    them. Frames the camera dropped (a jump in its counter) count as unusable too.

    Args:
        max_lost_frames: Unusable frames in a row before the safety stop.
        min_visible: Markers that must be measured for a frame to be usable.
    """

    def __init__(self, max_lost_frames: int, min_visible: int = N_KEYPOINTS - 3) -> None:
        if max_lost_frames < 0:
            raise ValueError(f"max_lost_frames={max_lost_frames} must be >= 0")
        if not 1 <= min_visible <= N_KEYPOINTS:
            raise ValueError(f"min_visible={min_visible} is out of range [1, {N_KEYPOINTS}]")
        self.max_lost_frames = max_lost_frames
        self.min_visible = min_visible
        self.lost = 0
        self._last_index: int | None = None

    def check(self, obs: RigObservation) -> bool:
        """Count this frame; whether it is usable.

        Raises:
            SafetyStopError: More than ``max_lost_frames`` unusable frames in a row.
        """
        tr = obs.tracking
        dropped = 0 if self._last_index is None else max(0, obs.frame.index - self._last_index - 1)
        self._last_index = obs.frame.index
        seen = int(np.sum(np.asarray(tr.visible, dtype=bool) | np.asarray(tr.from_ends, dtype=bool)))
        why = tr.reason if tr.lost else (f"only {seen} markers seen" if seen < self.min_visible else "")
        usable = not why
        self.lost = (self.lost if not usable else 0) + (0 if usable else 1) + dropped
        if self.lost > self.max_lost_frames:
            raise SafetyStopError(
                f"tracking lost for {self.lost} frames (limit {self.max_lost_frames}): "
                f"{why or f'{dropped} frames dropped'}; both arms stopped"
            )
        return usable


class Rig:
    """Two arms, a camera and a tracker (see the module docstring).

    Args:
        arms: ``(left, right)``.
        camera: The overhead camera.
        tracker: The marker tracker (with the rig's calibration).
        env: The simulator settings the controller was trained with: step bounds, workspace
            boxes, DLO length and stretch limit.
        dry_run: Print commands instead of sending them.
        echo: Where dry-run commands are printed.
    """

    def __init__(
        self,
        arms: tuple[Arm, Arm],
        camera: Camera,
        tracker: MarkerTracker,
        env: EnvConfig,
        dry_run: bool = False,
        echo: Callable[[str], Any] = print,
    ) -> None:
        self.arms = arms
        self.camera = camera
        self.tracker = tracker
        self.env = env
        self.dry_run = dry_run
        self.echo = echo

    def connect(self) -> None:
        """Connect the camera and both arms; on any failure, close what was opened."""
        try:
            self.camera.connect()
            for arm in self.arms:
                arm.connect()
        except BaseException:
            self.disconnect()
            raise

    def disconnect(self) -> None:
        """Stop both arms and close everything; never raises half-way."""
        self.stop()
        for dev in (*self.arms, self.camera):
            with contextlib.suppress(Exception):
                dev.disconnect()

    def __enter__(self) -> Rig:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def stop(self) -> None:
        """Stop both arms now (each arm's ``stop`` never raises)."""
        for arm in self.arms:
            with contextlib.suppress(Exception):
                arm.stop()

    def poses(self) -> np.ndarray:
        """Measured gripper poses ``(2, 3)`` in the table frame."""
        return np.stack([np.asarray(a.get_pose(), dtype=np.float64).reshape(3) for a in self.arms])

    def observe(self, timeout: float = 1.0) -> RigObservation:
        """Wait for the next frame, track it, and read the arms' poses.

        Raises:
            StaleFrameError: No frame within ``timeout``.
        """
        t0 = time.perf_counter()
        frame = self.camera.read(timeout)
        t1 = time.perf_counter()
        r = self.poses()
        tracking = self.tracker.track(frame, ends=r[:, :2])
        t2 = time.perf_counter()
        return RigObservation(frame, tracking, r, t1 - t0, t2 - t1)

    def shield(self, r: np.ndarray, dr: np.ndarray) -> np.ndarray:
        """One decision's increment ``(2, 3)`` made safe for both grippers together."""
        dr = np.asarray(dr, dtype=np.float64).reshape(2, 3)
        if not np.all(np.isfinite(dr)):
            raise HardwareError(f"the controller asked for a non-finite command {dr.reshape(-1).tolist()}")
        return safe_increment(self.env, r, dr, None)

    def within_speed(self, dr: np.ndarray) -> np.ndarray:
        """One frame's increment ``(2, 3)`` scaled by one factor until both arms' speed limits admit it.

        Each arm clips its own command to its speed limits, which on its own would scale the
        two grippers' motions by different factors and so change their relative motion: an
        arm held back while it closes in, beside one moving away at full speed, separates the
        grippers although :meth:`shield` allowed no separation. With arms at 0.05 m/s (the
        example rig's) a DLO at its stretch limit was pulled past it. One factor for both keeps
        the relative motion's direction, and with it the stretch-limit rule.
        """
        factor = 1.0
        for i, arm in enumerate(self.arms):
            limits, period = getattr(arm, "limits", None), getattr(arm, "period", None)
            if limits is None or period is None:
                continue
            planar, yaw = float(np.hypot(dr[i, 0], dr[i, 1])), abs(float(dr[i, 2]))
            if planar > limits.max_speed * period:
                factor = min(factor, limits.max_speed * period / planar)
            if yaw > limits.max_yaw_rate * period:
                factor = min(factor, limits.max_yaw_rate * period / yaw)
        # Within rounding of the limits (the twin's yaw share is exactly its limit) the arms'
        # own clipping takes care of the last ulp; a real cut stays a hair inside the limits,
        # so that no measure of the length (hypot, or the arm's own) finds it an ulp long.
        return dr * (factor * (1.0 - 1e-12)) if factor < 1.0 - 1e-9 else dr

    def send(self, dr: np.ndarray) -> np.ndarray:
        """Send one frame's increment ``(2, 3)`` to both arms; returns what each actually commanded.

        Both arms' shares are first scaled by one factor so that neither arm's speed limits
        cut its own (see :meth:`within_speed`). In a dry run nothing is sent: the command is
        printed and returned as the one that would have been (after each arm's limits are
        applied to the current pose).
        """
        dr = self.within_speed(np.asarray(dr, dtype=np.float64).reshape(2, 3))
        if self.dry_run:
            out = np.stack(
                [
                    a.limits.clip(a.get_pose(), dr[i], a.period) if hasattr(a, "limits") else dr[i]  # type: ignore[attr-defined]
                    for i, a in enumerate(self.arms)
                ]
            )
            self.echo(
                "dry-run: "
                + "  ".join(f"{a.name} {np.round(out[i] * 1e3, 2).tolist()}" for i, a in enumerate(self.arms))
            )
            return out
        return np.stack(
            [np.asarray(a.send_action(dr[i]), dtype=np.float64).reshape(3) for i, a in enumerate(self.arms)]
        )
