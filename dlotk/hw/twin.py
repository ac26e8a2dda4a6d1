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

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

from dlotk.hw.base import Device, HardwareError
from dlotk.hw.calibration import Chessboard, table_to_base
from dlotk.hw.limits import ArmLimits
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import DLOShapeEnv
from dlotk.sim.model import build_mjcf

TWIN_ARM_BASES = ((-0.75, 0.0, 0.0), (0.75, 0.0, math.pi))
"""Where the twin's robots stand in the table frame when ``dlotk rig calibrate`` measures them:
the example rig's bases (``datasets/rigs/example_calibration.json``), facing each other across
the table. Elsewhere the twin's arms report in the table frame itself (bases at zero)."""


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
    """One simulated arm of the twin (:class:`~dlotk.hw.base.Arm` and :class:`~dlotk.hw.base.ArmBringUp`).

    Poses and commands are in the table frame, as the simulator's; where the simulated robot's
    base stands (``base_pose``) only matters to :meth:`tool_point_in_base`, what a robot reports
    in its own frame, which ``dlotk rig calibrate`` fits the base pose from.

    Teach (free-drive) mode is the twin's stand-in for a hand on the arm: :meth:`free_drive`
    puts the tool where a hand would, and the simulated DLO is not moved (on a rig the cable is
    off the grippers while they touch calibration points). Leaving teach mode puts the tool back
    at the simulated gripper. Commands are refused in teach mode, as a UR refuses them.

    Args:
        name: ``"left"`` or ``"right"``.
        index: 0 for the left gripper, 1 for the right.
        world: The shared simulation.
        limits: Workspace box and speed limits, applied to every command.
        period: Seconds per command (the camera period).
        faults: Injected faults.
        base_pose: ``(x, y, yaw)`` of the simulated robot's base in the table frame.
        touch_noise: Standard deviation (m) of the Gaussian noise on each
            :meth:`tool_point_in_base` reading, in x and in y: a touch's placement error.
        seed: Seed of that noise.
    """

    def __init__(
        self,
        name: str,
        index: int,
        world: TwinWorld,
        limits: ArmLimits,
        period: float,
        faults: ArmFaults | None = None,
        base_pose: npt.ArrayLike = (0.0, 0.0, 0.0),
        touch_noise: float = 0.0,
        seed: int = 0,
    ) -> None:
        self.name = name
        self.index = index
        self.world = world
        self.limits = limits
        self.period = period
        self.faults = faults or ArmFaults()
        base = np.asarray(base_pose, dtype=np.float64).reshape(-1)
        if base.shape != (3,) or not np.all(np.isfinite(base)):
            raise HardwareError(f"{name} arm: base_pose={base_pose!r} must be 3 finite numbers (x, y, yaw)")
        if not (math.isfinite(touch_noise) and 0.0 <= touch_noise <= 0.1):
            raise HardwareError(f"{name} arm: touch_noise={touch_noise!r} m is out of range [0, 0.1]")
        self.base_pose = base
        """Where the simulated robot's base stands in the table frame (the truth a calibration recovers)."""
        self.touch_noise = float(touch_noise)
        self._rng = np.random.default_rng(seed)
        self.sent: list[np.ndarray] = []
        """Every increment commanded (after clipping), for tests and reports."""
        self._connected = False
        self._n = 0
        self._teaching = False
        self._hand: np.ndarray | None = None  # where a hand put the tool in teach mode (table frame)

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
        if self._teaching:
            raise HardwareError(f"{self.name} arm is in teach (free-drive) mode; leave it before streaming")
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

    # -- bringing the rig up (dlotk.hw.base.ArmBringUp) -------------------------------------

    def status(self) -> dict[str, Any]:
        """``{"mode": "twin", "pose", "clock_offset_s": None, "model": "twin NAME", "teach_mode"}``."""
        return {
            "mode": "twin",
            "pose": self.get_pose(),
            "clock_offset_s": None,  # one clock: the simulation's
            "model": f"twin {self.name}",
            "teach_mode": self._teaching,
        }

    def teach_mode(self, on: bool) -> None:
        """Enter or leave the twin's free-drive (nothing moves; see the class docstring)."""
        self._check()
        self._teaching = bool(on)
        self._hand = None

    def free_drive(self, point: npt.ArrayLike) -> None:
        """What a hand does in teach mode: put the tool at table point ``(x, y)`` (twin only).

        Raises:
            HardwareError: Not in teach mode, or ``point`` is not 2 finite numbers.
        """
        self._check()
        if not self._teaching:
            raise HardwareError(f"{self.name} arm is not in teach mode; a hand cannot move it")
        p = np.asarray(point, dtype=np.float64).reshape(-1)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise HardwareError(f"{self.name} arm: free_drive point {point!r} must be 2 finite numbers")
        self._hand = p

    def tool_point_in_base(self) -> np.ndarray:
        """The tool's ``(x, y)`` in the simulated robot's base frame, with the touch noise.

        The tool is where a hand put it in teach mode (:meth:`free_drive`), else at the
        simulated gripper.
        """
        self._check()
        point = self._hand if self._hand is not None else self.world.r[self.index, :2]
        reading = table_to_base(self.base_pose, point)
        if self.touch_noise > 0:
            reading += self._rng.normal(0.0, self.touch_noise, 2)
        return reading

    def _check(self) -> None:
        if not self._connected:
            raise HardwareError(f"{self.name} arm is not connected; call connect() first")


HIDDEN_GROUP = 5
"""A geom and site group that MuJoCo's default scene options (the twin camera's) do not draw."""


def board_model(env: EnvConfig, board: Chessboard) -> mujoco.MjModel:
    """The twin's scene for calibration: a chessboard on the table, the cable and grippers hidden.

    The board's squares are thin boxes whose top faces lie at ``board.height``, on a white
    margin one square wide, as a printed board raised to the markers' plane. The board is
    drawn only: its geoms neither collide nor have mass, and it is added to the world body
    alone, so the model has the twin's joints and mocap bodies and the twin's
    ``mujoco.MjData`` draws in it (``SimCamera(board_model(...), world.render_data)``). The
    cable and the grippers are hidden (moved to a geom group the renderer does not draw,
    whatever colour a camera gives the markers), as they would be taken off the table while
    the board is down.

    Args:
        env: The twin's simulator settings (the DLO's material and timestep).
        board: The chessboard and its pose.
    """
    cols, rows = board.pattern
    sq, z = board.square, board.height
    centre = board.points()[[0, cols * rows - 1]].mean(axis=0)
    geoms = [
        # The margin sits a little lower than the squares, so that they do not flicker against it.
        f'<geom type="box" size="{(cols / 2 + 1.5) * sq} {(rows / 2 + 1.5) * sq} 0.0005" '
        f'pos="{centre[0]} {centre[1]} {z - 0.003}" euler="0 0 {board.yaw}" rgba="1 1 1 1" '
        'contype="0" conaffinity="0" mass="0"/>'
    ]
    for point, black in board.squares():
        if black:  # the white squares are the margin's
            geoms.append(
                f'<geom type="box" size="{sq / 2} {sq / 2} 0.0005" pos="{point[0]} {point[1]} {z - 0.0005}" '
                f'euler="0 0 {board.yaw}" rgba="0 0 0 1" contype="0" conaffinity="0" mass="0"/>'
            )
    xml = build_mjcf(env.material, env.timestep).replace("</worldbody>", "".join(geoms) + "</worldbody>")
    model = mujoco.MjModel.from_xml_string(xml)
    # Everything on a body (the cable's links and markers, the grippers) is hidden; the table
    # and the board, on the world body, stay. Group 5 is off in MuJoCo's default scene options.
    model.geom_group[model.geom_bodyid != 0] = HIDDEN_GROUP
    model.site_group[model.site_bodyid != 0] = HIDDEN_GROUP
    return model
