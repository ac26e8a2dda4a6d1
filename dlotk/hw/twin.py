"""The simulated twin of the rig: two simulated arms on the MuJoCo DLO, seen by a rendered camera.

``dlotk run --rig sim-twin`` drives the whole hardware pipeline with no hardware: the
:class:`~dlotk.hw.sim_camera.SimCamera` renders the scene from overhead with the coloured
markers on the cable, the real tracker turns the image into keypoints, the controller
decides from those, and the commands go through the same limits and safety layer to a
:class:`SimArm`, which moves the simulated gripper like a streamed ``servoL`` target.

Time. The twin's physics advance one camera period per frame, with the increments the arms
were sent during that period (grippers move over the whole period, as a streamed servo
target does). The camera renders the state after the advance, so what a controller sees is
always one period behind its last command, as on the rig. The twin is not paced by a wall
clock: it runs as fast as the CPU allows, and its episode clock is the simulation's.

Failures. The physics state is judged by the simulator's own rules after every frame: a
DLO pulled past the stretch limit or a gripper outside its box is reported by the next
:meth:`SimArm.send_action` as a protective stop (:class:`~dlotk.hw.base.HardwareError`),
which is what a UR controller does when it hits its own limits.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import mujoco
import numpy as np

from dlotk.hw.base import Device, HardwareError
from dlotk.hw.limits import ArmLimits
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import DLOShapeEnv


def twin_env_config(env: EnvConfig, frame_period: float) -> EnvConfig:
    """The simulator settings for the twin: one control step per camera frame.

    The physics timestep and the DLO are those of ``env``; the step is one frame period
    long and the grippers move over all of it (``move_fraction = 1``), like a servo target
    updated every frame. The per-step bounds stay the env's: the rig's limits cut the
    per-frame increments long before.
    """
    substeps = max(1, round(frame_period / env.timestep))
    return replace(env, substeps=substeps, move_fraction=1.0, max_steps=1_000_000, terminate_on_success=False)


class TwinWorld:
    """The simulated DLO and grippers shared by the twin's two arms and its camera.

    Args:
        env: The simulator settings the policy was trained in (DLO, boxes, stretch limit).
        frame_period: Seconds per camera frame (1 / fps).
    """

    def __init__(self, env: EnvConfig, frame_period: float) -> None:
        self.config = twin_env_config(env, frame_period)
        self.env = DLOShapeEnv(self.config)
        self.env.reset(seed=0, options={"init": "straight", "goal": "initial"})
        self._pending = np.zeros((2, 3))
        self._data = mujoco.MjData(self.env.sim.model)
        self.failure = ""
        """The simulator's safety verdict after the last frame (``""``: safe)."""
        self.frames = 0

    @property
    def model(self) -> mujoco.MjModel:
        """The MuJoCo model (with its markers and overhead camera)."""
        return self.env.sim.model

    @property
    def time(self) -> float:
        """The twin's clock (s): simulated time since the last :meth:`place`."""
        return self.env.time

    @property
    def X(self) -> np.ndarray:
        """True keypoints ``(13, 2)`` (the tracker never sees these; tests and reports do)."""
        return self.env.X.copy()

    @property
    def r(self) -> np.ndarray:
        """True gripper poses ``(2, 3)``."""
        return self.env.r

    def place(self, X: np.ndarray | None = None, r: np.ndarray | None = None) -> None:
        """Put the DLO at rest in a given state (``None``: straight at the centre) and clear commands."""
        options: dict[str, object] = {
            "init": "straight",
            "goal": "initial",
        }  # the rig, not the twin, holds the goal
        if X is not None and r is not None:
            options["state"] = (np.asarray(X), np.asarray(r))
        self.env.reset(seed=0, options=options)
        self._pending[:] = 0.0
        self.failure = ""

    def command(self, index: int, dr: np.ndarray) -> None:
        """Add an increment for arm ``index`` to this frame period's motion."""
        self._pending[index] += np.asarray(dr, dtype=np.float64).reshape(3)

    def advance(self) -> None:
        """One frame period of physics with the increments sent since the last one."""
        dr, self._pending = self._pending, np.zeros((2, 3))
        if self.failure:  # a failed DLO stays where it failed; the arms report the stop
            return
        _, _, term, _, info = self.env.step(dr.reshape(-1))
        self.frames += 1
        if term and info.get("end_reason") not in ("", "success", None):
            self.failure = str(info["end_reason"])

    def render_data(self) -> mujoco.MjData:
        """Advance one frame period and return the state to draw (the camera's data source)."""
        self.advance()
        self.env.sim.load(0, self._data)
        mujoco.mj_forward(self.model, self._data)
        return self._data


@dataclass(frozen=True)
class ArmFaults:
    """Faults a :class:`SimArm` can inject, for testing the rig's reactions.

    Attributes:
        refuse_at: Command numbers (from 0) the arm refuses, like a UR in protective stop.
    """

    refuse_at: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if any(k < 0 for k in self.refuse_at):
            raise ValueError(f"refuse_at={self.refuse_at} must hold command numbers >= 0")


class SimArm(Device):
    """One simulated arm of the twin (the :class:`~dlotk.hw.base.Arm` protocol).

    Args:
        name: ``"left"`` or ``"right"``.
        index: 0 for the left gripper, 1 for the right.
        world: The shared simulation.
        limits: Workspace box and speed limits, applied to every command.
        period: Seconds per command (the camera period).
        faults: Injected faults.
    """

    def __init__(
        self,
        name: str,
        index: int,
        world: TwinWorld,
        limits: ArmLimits,
        period: float,
        faults: ArmFaults | None = None,
    ) -> None:
        self.name = name
        self.index = index
        self.world = world
        self.limits = limits
        self.period = period
        self.faults = faults or ArmFaults()
        self.sent: list[np.ndarray] = []
        """Every increment commanded (after clipping), for tests and reports."""
        self._connected = False
        self._n = 0

    @property
    def is_connected(self) -> bool:
        """Whether the arm is connected."""
        return self._connected

    def connect(self) -> None:
        """Connect (nothing to open in simulation)."""
        self._connected = True

    def disconnect(self) -> None:
        """Stop and disconnect."""
        self.stop()
        self._connected = False

    def get_pose(self) -> np.ndarray:
        """The simulated gripper's pose ``(3,)`` in the table frame."""
        self._check()
        return self.world.r[self.index].copy()

    def get_observation(self) -> dict[str, Any]:
        """``{"pose": (3,) table frame, "stamp": monotonic s}``."""
        return {"pose": self.get_pose(), "stamp": time.monotonic()}

    def send_action(self, dr: np.ndarray) -> np.ndarray:
        """Clip ``dr`` to the limits and move the simulated gripper by it over the next period.

        Raises:
            HardwareError: Not connected, a refused command (injected), or the simulator's
                safety rules were broken (the twin's protective stop).
        """
        self._check()
        n, self._n = self._n, self._n + 1
        if self.world.failure:
            raise HardwareError(
                f"{self.name} arm: protective stop, the simulated DLO failed ({self.world.failure})"
            )
        if n in self.faults.refuse_at:
            raise HardwareError(f"{self.name} arm refused command {n} (injected fault)")
        sent = self.limits.clip(self.get_pose(), dr, self.period)
        self.world.command(self.index, sent)
        self.sent.append(sent)
        return sent

    def stop(self) -> None:
        """Nothing moves between commands in the twin; kept for the protocol."""

    def _check(self) -> None:
        if not self._connected:
            raise HardwareError(f"{self.name} arm is not connected; call connect() first")
