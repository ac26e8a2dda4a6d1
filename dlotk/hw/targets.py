"""``dlotk rig record-targets``: target shapes recorded on the rig itself, reachable by construction.

The paper's real targets were "pre-collected and guaranteed to be achievable": shapes the
DLO was actually in on the rig. This records them. The user brings the grippers to a shape,
by hand in free-drive (UR teach mode) or by jogging them with keys through the rig's safety
layer, and records it; the tracker's 13 keypoints (from the camera frame, never the twin's
truth) and the measured gripper poses become one target. On the twin a scripted walk takes
the user's place (:func:`scripted_walk`).

Keys (one line each, read through a :class:`~dlotk.hw.prompt.Prompter`; see :data:`KEYS`):
Enter or ``r`` records, ``u`` undoes the last target, ``f`` starts free-drive (the next line
ends it), ``q`` finishes, and a line of jog keys moves the chosen gripper(s) one step per key.
On a real rig nothing moves and no arm goes into teach mode before the user types ``yes``
(:func:`~dlotk.hw.prompt.confirm_motion`): jogging once per session, free-drive every time;
anything else ends the session with nothing moved (the targets recorded before are kept).

A frame is recorded only if the tracking holds (not lost), every one of the 13 markers was
measured in it (an end marker filled from its gripper's measured pose counts) and the grippers
can hold the shape (:func:`~dlotk.sim.shapes.check_reachable`); otherwise the user is told why
in one line and goes on.

What is written (every file atomically, rewritten at each record and undo, so a crash keeps
every target recorded before it):

* ``OUT`` (``targets.csv``): one target a line, 26 numbers ``x0,y0,...,x12,y12`` (m, table
  frame), the format ``dlotk run --target`` and ``dlotk eval --suite`` read (each target
  from the straight start there);
* ``OUT`` with ``.json`` (``targets.json``): the sidecar, :data:`SIDECAR_FORMAT`: per target
  its keypoints, the gripper poses ``left``/``right`` ``(x, y, yaw)`` (m, rad, table frame),
  its episode, frame index, wall-clock time and markers seen (on the twin also the tracking
  error against the simulator); the undone targets; the command, rig and dataset;
* the dataset (``--dataset``, default ``OUT`` without its suffix): one MCAP episode per
  recorded target, written like ``dlotk run``'s (``/dlotk/step``, ``/rig/frame`` per camera
  frame, ``/camera/image`` JPEGs, the calibration and rig attached). An episode holds what
  happened since the previous record (or the session's start): its first observation is the
  state it started from, each jog step is a step, and its last step ends at the recorded
  frame (stage ``record``; after free-drive its increment is the motion the hands made), so
  its final shape is the target and ``dlotk replay`` and ``dlotk dataset check/info`` work on
  it. The folder is also an evaluation suite (``suite.json``): case ``j`` starts from its
  episode's first observation, so on the twin ``dlotk run --target DATASET`` puts the DLO
  where the recording left it and asks for the next target, a state the DLO reached from
  there. An undone target's episode stays in the dataset (nothing recorded is deleted); the
  CSV, the sidecar and the suite list only the kept ones;
* ``OUT`` with ``.png``, when the session ends: the targets and grippers seen from above.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np

from dlotk.constants import N_KEYPOINTS
from dlotk.errors import DlotkError, GoalError
from dlotk.eval.suites import EvalCase, EvalSuite
from dlotk.hw.base import HardwareError
from dlotk.hw.config import SIM_TWIN, RigConfig, TwinFaults, load_rig_config, plain
from dlotk.hw.prompt import Prompter, PromptError, confirm_motion
from dlotk.logs import schema
from dlotk.logs.types import REWARD_TERMS
from dlotk.outputs import check_parents, claim_folder, write_atomic
from dlotk.progress import Progress, ProgressFn
from dlotk.provenance import provenance
from dlotk.settings import check_settings, setting
from dlotk.sim.config import EnvConfig
from dlotk.sim.explore import Explorer
from dlotk.sim.shapes import check_reachable, shape_error

if TYPE_CHECKING:
    from dlotk.hw.rig import Rig, RigObservation
    from dlotk.hw.tracker import Tracking
    from dlotk.hw.twin import TwinWorld
    from dlotk.logs.dataset import Dataset

COMMAND = "dlotk rig record-targets"
SIDECAR_FORMAT = "dlotk-recorded-targets"
"""The ``format`` of the sidecar JSON beside the target file."""

WALK_YAW = 0.5
"""Farthest (rad) the scripted walk turns a gripper from its starting yaw."""
WALK_MIN_CHANGE = 0.015
"""Least shape error (m) of a walk's target from the previous one and from the start: a target
the DLO is already at, or one the run starts within 10 mm of, would prove nothing."""
WALK_PATIENCE = 10
"""The walk gives up after this many times ``walk_every`` steps per target."""
MAX_KEYS = 60
"""Most jog keys on one line: a held-down key is a mistake, not a plan."""
SETTLE_FRAMES = 3
"""Frames observed before a record after free-drive (the tracker orders the cable from scratch)."""

JOG_KEYS: dict[str, tuple[int, float]] = {
    "a": (0, -1.0),
    "d": (0, 1.0),
    "s": (1, -1.0),
    "w": (1, 1.0),
    "z": (2, 1.0),
    "x": (2, -1.0),
}
"""Jog key -> (axis of the pose ``(x, y, yaw)``, sign)."""
SELECT_KEYS: dict[str, tuple[int, ...]] = {"1": (0,), "2": (1,), "3": (0, 1)}
"""Key -> the grippers it chooses for the jog keys after it (left, right, both)."""
GRIPPERS = ("left", "right", "both")

KEYS = """Keys (type them, then Enter):
  Enter or r  record the shape now as a target
  u           undo the last target
  f           free-drive: both arms in teach mode, move the grippers by hand;
              the next line ends it (Enter records, free-drive ending first)
  q           finish
  h or ?      this list
  jog keys    1 / 2 / 3 choose the left / right / both grippers, then a step
              a key: a / d -x / +x, s / w -y / +y, z / x yaw + / -
              (1ddw: the left gripper two steps in +x and one in +y)"""
"""The key map, shown by ``h`` and in the command's help."""

CommandKind = Literal["record", "undo", "free", "quit", "help", "jog"]


@dataclass(frozen=True)
class KeyCommand:
    """One input line, parsed (:func:`parse_keys`).

    Attributes:
        kind: What the line asks for.
        moves: For ``jog``: one ``(grippers, axis, sign)`` per jog key, in order.
        select: The grippers chosen after the line (jog keys move these).
    """

    kind: CommandKind
    moves: tuple[tuple[tuple[int, ...], int, float], ...] = ()
    select: tuple[int, ...] = (0,)


def parse_keys(line: str, select: tuple[int, ...] = (0,)) -> KeyCommand:
    """Parse one input line (see :data:`KEYS`); nothing moves for a line that does not parse.

    Args:
        line: What the user typed.
        select: The grippers chosen before the line.

    Raises:
        ValueError: An unknown key, or more than :data:`MAX_KEYS` jog keys (the message
            says which and how to see the keys).
    """
    text = line.strip().lower()
    whole: dict[str, CommandKind] = {
        "": "record",
        "r": "record",
        "u": "undo",
        "f": "free",
        "q": "quit",
        "h": "help",
        "?": "help",
    }
    if text in whole:
        return KeyCommand(whole[text], select=select)
    moves = []
    for ch in text.replace(" ", ""):
        if ch in SELECT_KEYS:
            select = SELECT_KEYS[ch]
        elif ch in JOG_KEYS:
            moves.append((select, *JOG_KEYS[ch]))
        else:
            raise ValueError(f"unknown key {ch!r} in {line.strip()!r}; nothing moved (h lists the keys)")
    if len(moves) > MAX_KEYS:
        raise ValueError(f"{len(moves)} jog keys on one line (at most {MAX_KEYS}); nothing moved")
    return KeyCommand("jog", tuple(moves), select)


@dataclass(frozen=True)
class RecordTargetsConfig:
    """Configuration of ``dlotk rig record-targets``; validated on creation.

    Attributes:
        out: The target file to write (``.csv``); its sidecar is the same name with ``.json``.
        rig: ``"sim-twin"`` or a rig TOML file.
        dataset: Dataset (and suite) folder of the recorded episodes; ``None``: ``out``
            without its suffix, beside it.
        force: Replace an existing ``out``, its sidecar and PNG, and a dataset this command wrote.
        script_walk: Twin only: a scripted walk records this many targets instead of a user.
        seed: The walk's seed.
        walk_every: Walk steps (one decision period each) between two recorded targets.
        walk_radius: Farthest (m) the walk takes each gripper from where it started, in x and y.
        jog_step: How far (m) one jog key moves a gripper.
        jog_yaw: How far (rad) one turn key turns a gripper.
        image_every: Log every n-th camera frame as JPEG (0: none).
        occlude: Twin: markers hidden under an opaque blob.
        occlude_from: Twin: first frame of the occlusion.
        occlude_until: Twin: first frame after it (``None``: to the end).
        command: The command line, recorded with every episode.
    """

    out: Path
    rig: str = setting(SIM_TWIN, "--rig", "sim-twin, or a rig TOML file.")
    dataset: Path | None = setting(
        None,
        "--dataset",
        "Dataset (and suite) folder for the recorded episodes; default: --out without its suffix.",
    )
    force: bool = setting(
        False, "--force", "Replace an existing --out, its .json and .png, and a dataset this command wrote."
    )
    script_walk: int | None = setting(
        None,
        "--script-walk",
        "Twin only: a scripted random walk of the grippers records N targets instead of a user.",
        lo=1,
        hi=1000,
    )
    seed: int = setting(0, "--seed", "Seed of the scripted walk.", lo=0, hi=2**63 - 1)
    walk_every: int = setting(
        8, "--walk-every", "Walk steps (0.2 s each) between two recorded targets.", lo=1, hi=1000
    )
    walk_radius: float = setting(
        0.05,
        "--walk-radius",
        "Farthest (m) the walk takes each gripper from its start, in x and in y.",
        lo=0.005,
        hi=0.5,
    )
    jog_step: float = setting(0.005, "--jog-step", "How far (m) one jog key moves.", lo=0.0005, hi=0.01)
    jog_yaw: float = setting(0.05, "--jog-yaw", "How far (rad) one turn key turns.", lo=0.001, hi=0.05)
    image_every: int = setting(
        1, "--image-every", "Log every N-th camera frame as JPEG (0: none).", lo=0, hi=10**6
    )
    occlude: tuple[int, ...] = setting(
        (), "--occlude", "Twin: hide this marker (repeatable).", lo=0, hi=N_KEYPOINTS - 1
    )
    occlude_from: int = setting(0, "--occlude-from", "Twin: first frame of the occlusion.", lo=0, hi=10**9)
    occlude_until: int | None = setting(
        None, "--occlude-until", "Twin: first frame after it.", lo=0, hi=10**9
    )
    command: str = COMMAND

    def __post_init__(self) -> None:
        check_settings(self)
        if Path(self.out).suffix != ".csv":
            raise ValueError(
                f"out={self.out} must be a .csv file (26 numbers a line, what dlotk run --target reads)"
            )
        if self.rig != SIM_TWIN and self.occlude:
            # A twin rig file sets its faults in its own [camera] table.
            shown = " ".join(map(str, self.occlude))
            raise ValueError(
                f"occlude={shown} is a twin fault: it works only with rig={SIM_TWIN} "
                "(a twin rig file sets occlude in its [camera] table)"
            )
        if self.dataset is not None and Path(self.dataset).resolve() == Path(self.out).resolve():
            raise ValueError(f"dataset={self.dataset} is the target file itself; give a folder")

    @property
    def is_twin(self) -> bool:
        """Whether the targets are recorded on the simulated twin."""
        return self.rig == SIM_TWIN

    @property
    def sidecar(self) -> Path:
        """The JSON beside the target file: gripper poses and where each target came from."""
        return Path(self.out).with_suffix(".json")

    @property
    def plot(self) -> Path:
        """The PNG of the recorded targets beside the target file."""
        return Path(self.out).with_suffix(".png")

    @property
    def dataset_dir(self) -> Path:
        """The dataset folder of the recorded episodes."""
        return Path(self.dataset) if self.dataset is not None else Path(self.out).with_suffix("")

    @property
    def faults(self) -> TwinFaults:
        """The faults these settings inject into the twin."""
        return TwinFaults(
            occlude=self.occlude,
            occlude_from=self.occlude_from,
            occlude_until=self.occlude_until,
        )


@dataclass
class RecordedTarget:
    """One recorded target.

    Attributes:
        keypoints: The tracked keypoints ``(13, 2)`` (m, table frame).
        grippers: The measured gripper poses ``(2, 3)`` (left, right; m, m, rad).
        episode_id: Its episode in the dataset.
        frame_index: The camera frame it was recorded from.
        wall_time: When (s since the epoch).
        seen: Markers measured in the frame.
        init_X: The shape its episode started from ``(13, 2)``.
        init_r: The gripper poses its episode started from ``(2, 3)``.
        tracking_error: On the twin, the largest distance (m) of a tracked keypoint from the
            simulator's; ``None`` on hardware.
    """

    keypoints: np.ndarray
    grippers: np.ndarray
    episode_id: str
    frame_index: int
    wall_time: float
    seen: int
    init_X: np.ndarray
    init_r: np.ndarray
    tracking_error: float | None = None

    def to_json(self, index: int, case_id: str) -> dict[str, Any]:
        """The sidecar's entry (coordinates rounded to the micrometre)."""
        out: dict[str, Any] = {
            "index": index,
            "case_id": case_id,
            "keypoints": np.round(self.keypoints, 6).tolist(),
            "grippers": {
                "left": np.round(self.grippers[0], 6).tolist(),
                "right": np.round(self.grippers[1], 6).tolist(),
            },
            "episode_id": self.episode_id,
            "frame_index": self.frame_index,
            "wall_time": round(self.wall_time, 3),
            "markers_seen": self.seen,
        }
        if self.tracking_error is not None:
            out["tracking_error_mm"] = round(self.tracking_error * 1e3, 3)
        return out


@dataclass
class TargetsReport:
    """What a recording session produced.

    Attributes:
        out: The target file.
        sidecar: Its JSON sidecar.
        dataset: The dataset (and suite) folder.
        targets: The kept targets, in order.
        undone: Targets undone (their episodes stay in the dataset).
        refused: Record attempts refused, with the reason of each.
        plot: The PNG of the targets (written when the session ends).
    """

    out: Path
    sidecar: Path
    dataset: Path
    targets: list[RecordedTarget]
    undone: list[RecordedTarget] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)
    plot: Path | None = None


def _measured(tracking: Tracking) -> np.ndarray:
    """Which markers were measured in a frame: seen, or an end filled from its gripper's measured pose."""
    return np.asarray(tracking.visible, dtype=bool) | np.asarray(tracking.from_ends, dtype=bool)


class _Buffer:
    """What ``dlotk run``'s frame recorder writes, kept until the segment's target is known.

    It stands in for the episode writer of :class:`dlotk.hw.run.FrameRecorder` (its ``rig_frame``
    and ``image``), so a recorded target's frames are logged exactly as a run's are; the
    episode is written once a record gives the segment its goal.
    """

    def __init__(self) -> None:
        self.events: list[tuple[float, str, Any]] = []

    def rig_frame(self, t: float, fields: dict[str, Any]) -> None:
        self.events.append((t, "rig_frame", dict(fields)))

    def image(self, t: float, jpeg: bytes) -> None:
        self.events.append((t, "image", jpeg))


@dataclass
class _Step:
    """One step of a segment: what was sent over it and the observation it led to."""

    t: float
    X: np.ndarray
    r: np.ndarray
    dr: np.ndarray
    stage: str


class TargetSession:
    """A connected rig and the targets recorded on it (see the module docstring).

    Outputs are created at the first record, not before: a session that records nothing
    leaves an existing ``--out`` (even with ``force``) as it was.

    Args:
        config: The command's settings.
        rig_cfg: The rig's configuration.
        rig: The connected rig.
        world: The twin's world, or ``None`` on hardware.
        calibration: The rig's calibration (attached to every episode).
        prompter: Asks the user (confirmations); ``None`` only for the scripted walk.
        echo: Where one-line messages go.
    """

    def __init__(
        self,
        config: RecordTargetsConfig,
        rig_cfg: RigConfig,
        rig: Rig,
        world: TwinWorld | None,
        calibration: Any,
        prompter: Prompter | None,
        echo: Callable[[str], Any] = print,
    ) -> None:
        from dlotk.hw.run import calibration_bytes  # OpenCV and the run loop: only once a rig is up

        self.config = config
        self.rig_cfg = rig_cfg
        self.rig = rig
        self.world = world
        self.calibration = calibration
        self.prompter = prompter
        self.echo = echo
        self.env = rig_cfg.env()
        self.loop = rig_cfg.loop
        self.targets: list[RecordedTarget] = []
        self.undone: list[RecordedTarget] = []
        self.refused: list[str] = []
        self.jog_confirmed = False
        self.free_drive = False
        self.select: tuple[int, ...] = (0,)
        self._ds: Dataset | None = None
        self._meta = {"command": config.command, **provenance()}
        self._calib_json = calibration_bytes(calibration)
        self._rig_json = json.dumps(rig_cfg.to_json(), indent=1, default=str).encode()
        self.rig.tracker.reset()
        self.last = self.rig.observe(self.loop.frame_timeout)
        self.first_X = self.last.tracking.X.copy()
        """The shape the session started from."""
        self._begin(self.last)

    # -- the segment since the last record -------------------------------------------------
    def _begin(self, obs: RigObservation) -> None:
        """Start a segment at ``obs``: the next episode's first observation."""
        from dlotk.hw.run import FrameRecorder  # OpenCV and the run loop: only once a rig is up

        self._start = obs
        self._buffer = _Buffer()
        self._steps: list[_Step] = []
        # The run's own recorder logs every frame (tracking, commands, timings, the twin's true
        # shape, the JPEGs); its goal plays no part in a frame. Its clock starts at this frame.
        loop = replace(self.loop, image_every=self.config.image_every)
        self._rec = FrameRecorder(self.rig, loop, obs.tracking.X, cast(Any, self._buffer), self.world, None)
        self._frame(obs, np.zeros((2, 3)), np.zeros((2, 3)), 0.0, "start")

    def _frame(
        self, obs: RigObservation, requested: np.ndarray, sent: np.ndarray, send_s: float, stage: str
    ) -> None:
        self._rec.frame(len(self._steps), obs, requested, sent, 0.0, send_s, stage)

    def _step(self, obs: RigObservation, dr: np.ndarray, stage: str) -> None:
        self._steps.append(_Step(self._rec.clock(obs), obs.tracking.X, obs.r, dr, stage))

    # -- moving ------------------------------------------------------------------------------
    def _confirm(self, what: str) -> None:
        """Ask the person to confirm ``what`` on a real rig (the twin needs no confirmation).

        Raises:
            PromptError: Not confirmed: the session ends with nothing moved.
        """
        if self.world is not None:
            return
        if self.prompter is None:
            raise HardwareError(f"cannot {what} on a real rig without a person to confirm it")
        confirm_motion(self.prompter, what, is_twin=False)

    def jog(self, dr: np.ndarray, stage: str = "jog") -> np.ndarray:
        """One step of the grippers by ``dr`` ``(2, 3)`` through the rig's safety layer.

        The increment is made safe for both grippers (:meth:`Rig.shield`: boxes, stretch
        limit) and streamed over one decision period's frames, each share within both arms'
        speed limits, as ``dlotk run`` sends a controller's step; every frame is observed and
        logged. Returns what was actually sent over the step.
        """
        k = self.loop.frames_per_decision
        safe = self.rig.shield(self.last.r, dr)
        share = safe / k
        total = np.zeros((2, 3))
        for _ in range(k):
            t0 = time.perf_counter()
            sent = self.rig.send(share)
            send_s = time.perf_counter() - t0
            total += sent
            self.last = self.rig.observe(self.loop.frame_timeout)
            self._frame(self.last, share, sent, send_s, stage)
        self._step(self.last, total, stage)
        return total

    def jog_keys(self, cmd: KeyCommand) -> None:
        """The jog keys of one line, one step each (confirmed first on a real rig)."""
        self.select = cmd.select
        if not cmd.moves:
            self.echo(f"jog keys now move the {self.selected} gripper(s)")
            return
        if not self.jog_confirmed:
            what = (
                f"the grippers move as you type jog keys ({self.config.jog_step * 1e3:g} mm or "
                f"{self.config.jog_yaw:g} rad a key, within the workspace boxes and the stretch limit)"
            )
            self._confirm(what)
            self.jog_confirmed = True
        asked = np.zeros((2, 3))
        moved = np.zeros((2, 3))
        try:
            for grippers, axis, sign in cmd.moves:
                dr = np.zeros((2, 3))
                size = self.config.jog_step if axis < 2 else self.config.jog_yaw
                for g in grippers:
                    dr[g, axis] = sign * size
                asked += dr
                moved += self.jog(dr)
        finally:
            self.rig.stop()  # a line of keys is one move: the arms hold still until the next
        self.echo(self._moved_line(asked, moved))

    @property
    def selected(self) -> str:
        """The grippers the jog keys move: ``"left"``, ``"right"`` or ``"both"``."""
        return GRIPPERS[2 if len(self.select) == 2 else self.select[0]]

    def _moved_line(self, asked: np.ndarray, moved: np.ndarray) -> str:
        parts = []
        for i, name in enumerate(("left", "right")):
            if np.any(np.abs(asked[i]) > 0) or np.any(np.abs(moved[i]) > 1e-6):
                x, y, yaw = moved[i]
                parts.append(f"{name} moved {x * 1e3:+.1f} {y * 1e3:+.1f} mm {yaw:+.3f} rad")
        off = np.abs(moved - asked)
        changed = off[:, :2].max() > 0.2 * self.config.jog_step or off[:, 2].max() > 0.2 * self.config.jog_yaw
        note = (
            "; the safety layer changed it (box margins; near the stretch limit it takes out "
            "separation and brings the grippers closer)"
            if changed
            else ""
        )
        return "; ".join(parts) + note + f"; {self.status_line()}"

    def set_free_drive(self, on: bool) -> None:
        """Teach mode on or off on both arms (turning it on is confirmed first on a real rig)."""
        if on == self.free_drive:
            return
        if on:
            self._confirm(
                "both arms go into free-drive (teach mode) so that you can move the grippers by hand"
            )
        for arm in self.rig.arms:
            teach = getattr(arm, "teach_mode", None)
            if teach is None:
                raise HardwareError(f"{arm.name} arm has no free-drive (teach mode); jog it with the keys")
            teach(on)
            self.free_drive = on  # one arm in teach mode is enough for close() to end it

    # -- recording ---------------------------------------------------------------------------
    def _fresh(self) -> RigObservation:
        """The frame to record from: after free-drive the cable is found again from scratch."""
        if self.free_drive:
            self.set_free_drive(False)
        moved = bool(np.abs(self.rig.poses() - self.last.r).max() > 1e-4)
        if moved:
            # Moved by hand: the last frame's markers are no prediction of where they are now.
            self.rig.tracker.reset()
        obs = self.rig.observe(self.loop.frame_timeout)
        for _ in range(SETTLE_FRAMES - 1 if moved else 0):
            obs = self.rig.observe(self.loop.frame_timeout)
        return obs

    def why_not(self, obs: RigObservation) -> str:
        """Why ``obs`` cannot be recorded as a target (``""``: it can)."""
        tr = obs.tracking
        if tr.lost:
            return f"tracking lost ({tr.reason})"
        measured = _measured(tr)
        if not measured.all():
            missing = ", ".join(str(i) for i in np.flatnonzero(~measured))
            return f"only {int(measured.sum())} of {len(measured)} markers measured (not seen: {missing})"
        try:
            check_reachable(tr.X, self.env, name="the shape")
        except GoalError as exc:
            return str(exc)
        return ""

    def record(self) -> RecordedTarget | None:
        """Record the current shape as a target, or say in one line why not (``None``)."""
        obs = self._fresh()
        why = self.why_not(obs)
        if why:
            self.refused.append(why)
            self.last = obs
            self._frame(obs, np.zeros((2, 3)), np.zeros((2, 3)), 0.0, "refused")
            self.echo(f"not recorded: {why}; move the DLO or fix the view, then record again")
            return None
        dr = obs.r - self.last.r  # zero after jogging; the hands' motion after free-drive
        self.last = obs
        self._frame(obs, np.zeros((2, 3)), np.zeros((2, 3)), 0.0, "record")
        self._step(obs, dr, "record")
        target = self._write_episode(obs)
        self.targets.append(target)
        self._write_outputs()
        self._begin(obs)
        return target

    def undo(self) -> RecordedTarget | None:
        """Drop the last kept target from the target file (its episode stays in the dataset)."""
        if not self.targets:
            self.echo("nothing to undo")
            return None
        gone = self.targets.pop()
        self.undone.append(gone)
        self._write_outputs()
        self.echo(f"undid target {len(self.targets)} (episode {gone.episode_id} stays in the dataset)")
        return gone

    def describe(self, target: RecordedTarget) -> str:
        """A recorded target in a few words: markers, episode, how far from the previous one and the start."""
        before = self.targets[-2].keypoints if len(self.targets) > 1 else target.init_X
        gap = float(shape_error(target.keypoints, before)) * 1e3
        start = float(shape_error(target.keypoints, self.first_X)) * 1e3
        return (
            f"{target.seen} markers, episode {target.episode_id}, {gap:.0f} mm from the "
            f"{'previous target' if len(self.targets) > 1 else 'start'}"
            + (f", {start:.0f} mm from the start" if len(self.targets) > 1 else "")
        )

    def kept(self) -> str:
        """What is on disk now, for a last message: ``3 targets kept in OUT``."""
        if self.targets:
            n = len(self.targets)
            return f"{n} target{'s' if n > 1 else ''} kept in {self.config.out}"
        if self.undone:
            return f"{self.config.out} lists none; the dataset keeps the {len(self.undone)} undone"
        return "nothing was written"

    def status_line(self) -> str:
        """Targets kept, markers measured in the last frame, the jog selection."""
        tr = self.last.tracking
        seen = int(_measured(tr).sum())
        lost = " (tracking lost)" if tr.lost else ""
        n = len(self.targets)
        return f"{n} target{'' if n == 1 else 's'}, markers {seen}/{len(tr.visible)}{lost}"

    # -- outputs -----------------------------------------------------------------------------
    def _dataset(self) -> Dataset:
        from dlotk.logs.dataset import Dataset  # pyarrow: only once something is recorded

        if self._ds is None:
            root = self.config.dataset_dir
            if self.config.force and claim_folder(
                root, "dlotk rig record-targets", field="dataset", own="reuse"
            ):
                shutil.rmtree(root)  # --force: this command's own earlier dataset, checked on start
            self._ds = Dataset.create(root, meta={"created_by": COMMAND, "rig": self.rig_cfg.name})
        return self._ds

    def _write_episode(self, obs: RigObservation) -> RecordedTarget:
        ds = self._dataset()
        (eid,) = ds.allocate_ids(1)
        goal = obs.tracking.X
        start = self._start
        meta = {
            **self._meta,
            "created_by": COMMAND,
            "rig": self.rig_cfg.name,
            "twin": self.world is not None,
            "target_index": len(self.targets),
            "env": self.env.to_dict(),
        }
        writer = ds.writer(eid, meta, visuals=True)
        try:
            writer.attach(schema.CALIBRATION_ATTACHMENT, "application/json", self._calib_json)
            writer.attach("rig.json", "application/json", self._rig_json)
            writer.reset(0.0, start.tracking.X, start.r, goal, float(shape_error(start.tracking.X, goal)))
            events = iter(self._buffer.events)
            pending = next(events, None)
            zero = dict.fromkeys(REWARD_TERMS, 0.0)
            for k, st in enumerate(self._steps):
                # Frames up to a step's observation go before it, so the file is in time order.
                while pending is not None and pending[0] <= st.t:
                    getattr(writer, pending[1])(pending[0], pending[2])
                    pending = next(events, None)
                last = k == len(self._steps) - 1
                e = float(shape_error(st.X, goal))
                writer.step(st.t, st.X, st.r, goal, e, st.dr, 0.0, zero, False, last, st.stage)
            while pending is not None:
                getattr(writer, pending[1])(pending[0], pending[2])
                pending = next(events, None)
            writer.close("recorded")
        except BaseException:
            writer.abort(keep=True)
            raise
        tracking_error = None
        if self.world is not None:
            tracking_error = float(np.max(np.linalg.norm(goal - self.world.X, axis=1)))
        return RecordedTarget(
            goal.copy(),
            obs.r.copy(),
            eid,
            obs.frame.index,
            obs.frame.wall_time,
            int(_measured(obs.tracking).sum()),
            start.tracking.X.copy(),
            start.r.copy(),
            tracking_error,
        )

    def case_ids(self) -> list[str]:
        """The targets' case ids, as ``dlotk run --target OUT`` names them (``STEM-00``)."""
        stem = Path(self.config.out).stem
        width = max(2, len(str(len(self.targets) - 1)))
        return [f"{stem}-{j:0{width}d}" for j in range(len(self.targets))]

    def _write_outputs(self) -> None:
        """Rewrite the target file, its sidecar and the suite manifest from the kept targets."""
        cfg = self.config
        out = Path(cfg.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        lines = [
            f"# {COMMAND} on {self.rig_cfg.name}: one target a line, keypoints x0,y0,...,x12,y12 (m, table "
            f"frame); gripper poses in {cfg.sidecar.name}, episodes in {cfg.dataset_dir}",
            *(",".join(f"{v:.6f}" for v in t.keypoints.reshape(-1)) for t in self.targets),
        ]
        write_atomic(out, "\n".join(lines) + "\n")
        ids = self.case_ids()
        body = {
            "format": SIDECAR_FORMAT,
            "version": 1,
            "targets_file": out.name,
            "dataset": str(cfg.dataset_dir),
            "rig": self.rig_cfg.name,
            "twin": self.world is not None,
            "config": plain(cfg),
            **self._meta,
            "n_targets": len(self.targets),
            "targets": [t.to_json(j, ids[j]) for j, t in enumerate(self.targets)],
            "undone": [t.to_json(j, "") for j, t in enumerate(self.undone)],
        }
        write_atomic(cfg.sidecar, json.dumps(body, indent=1) + "\n")
        cases = [
            EvalCase(cid, t.init_X, t.init_r, t.keypoints, (), t.episode_id, 0)
            for cid, t in zip(ids, self.targets, strict=True)
        ]
        meta = {"command": cfg.command, "targets_file": str(out), "rig": self.rig_cfg.name, **provenance()}
        EvalSuite(out.stem, "custom", cases, meta, str(cfg.dataset_dir)).save_manifest(cfg.dataset_dir)

    def close(self) -> None:
        """End free-drive and stop both arms (never raises)."""
        if self.free_drive:
            with contextlib.suppress(Exception):
                self.set_free_drive(False)
        self.rig.stop()


def check_outputs(config: RecordTargetsConfig) -> None:
    """Refuse outputs that would overwrite anything, before any device is touched.

    Raises:
        DlotkError: ``out``, its sidecar or its PNG exists (without ``force``), or is a folder or inside
            a file; the dataset folder holds anything but this command's earlier dataset, or
            that without ``force``.
    """
    for name, path in (("out", Path(config.out)), ("out", config.sidecar), ("out", config.plot)):
        check_parents(path, name)
        if path.is_dir():
            raise DlotkError(f"out={config.out}: {path} is a folder; give a file name for the targets")
        if path.exists() and not config.force:
            raise DlotkError(f"out={config.out}: {path} exists; choose another --out or pass force=True")
    if (
        claim_folder(config.dataset_dir, "dlotk rig record-targets", field="dataset", own="reuse")
        and not config.force
    ):
        raise DlotkError(
            f"dataset={config.dataset_dir} already holds recorded targets; choose another folder or pass force=True"
        )


def interactive(session: TargetSession, prompter: Prompter) -> None:
    """Read key lines until ``q`` (or the end of the input) and do what each says (:data:`KEYS`)."""
    session.echo(KEYS)
    while True:
        where = " [free-drive]" if session.free_drive else ""
        prompt = f"{session.status_line()}, jog {session.selected}{where} >"
        try:
            line = prompter.ask(prompt)
        except PromptError:  # the input ended (Ctrl-D): as q
            return
        try:
            cmd = parse_keys(line, session.select)
        except ValueError as exc:
            session.echo(str(exc))
            continue
        if cmd.kind == "free":
            session.set_free_drive(not session.free_drive)
            if session.free_drive:
                session.echo(
                    "free-drive on: move the grippers by hand, then Enter records (free-drive ends first)"
                )
            else:
                session.echo("free-drive off: the arms hold where they are")
            continue
        if session.free_drive and cmd.kind != "record":
            session.set_free_drive(False)
            session.echo("free-drive off: the arms hold where they are")
        if cmd.kind == "quit":
            return
        if cmd.kind == "help":
            session.echo(KEYS)
        elif cmd.kind == "undo":
            session.undo()
        elif cmd.kind == "record":
            got = session.record()
            if got is not None:
                session.echo(f"recorded target {len(session.targets) - 1}: {session.describe(got)}")
        else:
            session.jog_keys(cmd)


def scripted_walk(session: TargetSession, progress: ProgressFn | None = None) -> None:
    """The twin's stand-in for a user: a bounded random walk that records ``script_walk`` targets.

    Each step is a smooth random increment (the scripted explorer of :mod:`dlotk.sim.explore`,
    on the tracked shape), turned back where it would take a gripper more than
    ``walk_radius`` from where it started (or turn it more than :data:`WALK_YAW`), and sent
    through :meth:`TargetSession.jog`, the path a user's jog keys take. A target is recorded
    every ``walk_every`` steps once the shape differs by :data:`WALK_MIN_CHANGE` from the
    start and the previous target; a refused record is tried again at the next step.

    Raises:
        DlotkError: Not all targets recorded within :data:`WALK_PATIENCE` times the steps
            they should take (the last reason is named).
    """
    from dlotk.sim.env import make_observation  # gymnasium: only for the walk

    cfg = session.config
    n = int(cfg.script_walk or 0)
    rng = np.random.default_rng(cfg.seed)
    explorer = Explorer(session.env, "scripted", rng)
    explorer.reset()
    r0 = session.last.r.copy()
    X0 = session.last.tracking.X.copy()
    limit = np.array([cfg.walk_radius, cfg.walk_radius, WALK_YAW])
    since = 0
    why = "the walk stayed too close to the start and the previous target"
    for step in range(n * cfg.walk_every * WALK_PATIENCE):
        X, r = session.last.tracking.X, session.last.r
        dr, _ = explorer.act(make_observation(X, r, X))
        off = r + dr - r0
        # Turned back towards the start where it would leave the walk's box, as the box shield does.
        dr = np.where(off > limit, -np.abs(dr), np.where(off < -limit, np.abs(dr), dr))
        session.jog(dr, "walk")
        since += 1
        if progress is not None:
            tr = session.last.tracking
            progress(Progress(len(session.targets), n, "walk", {"step": step + 1, "lost": bool(tr.lost)}))
        if since < cfg.walk_every:
            continue
        X = session.last.tracking.X
        previous = session.targets[-1].keypoints if session.targets else X0
        if min(shape_error(X, previous), shape_error(X, X0)) < WALK_MIN_CHANGE:
            continue
        got = session.record()
        if got is None:
            why = session.refused[-1]
            continue
        since = 0
        if len(session.targets) == n:
            return
    raise DlotkError(
        f"the scripted walk recorded {len(session.targets)} of {n} targets in "
        f"{n * cfg.walk_every * WALK_PATIENCE} steps ({why}); {session.kept()}"
    )


def record_targets(
    config: RecordTargetsConfig,
    prompter: Prompter | None = None,
    progress: ProgressFn | None = None,
    echo: Callable[[str], Any] = print,
    devices: tuple[Rig, TwinWorld | None, Any] | None = None,
) -> TargetsReport:
    """Record targets on the rig or its twin (see the module docstring and :data:`KEYS`).

    Args:
        config: The command's settings.
        prompter: Where the key lines and confirmations come from (the user's terminal);
            not needed by the scripted walk.
        progress: Called after every step of the scripted walk.
        echo: Where one-line messages go.
        devices: ``(rig, twin world or None, calibration)`` already built (tests); default:
            built from the rig file like ``dlotk run`` builds them.

    Raises:
        DlotkError: Bad input (rig file, outputs), checked before any device is touched; no
            target recorded; a device failure or Ctrl-C (both arms stopped, free-drive ended,
            every target recorded before kept).
    """
    from dlotk.hw.session import open_rig, sim_twin_config

    rig_cfg = sim_twin_config(config.faults) if config.is_twin else load_rig_config(config.rig)
    if config.script_walk is not None and not rig_cfg.is_twin:  # a twin rig file is a twin too
        raise DlotkError(
            f"script_walk={config.script_walk} replaces the user on the twin only ({SIM_TWIN} or a twin "
            "rig file); on a real rig free-drive or jog the grippers yourself"
        )
    check_outputs(config)
    if config.script_walk is None and prompter is None:
        raise DlotkError("recording targets needs a person at the keys (or, on the twin, script_walk=N)")
    rig, world, calibration = devices if devices is not None else open_rig(rig_cfg, config.faults, echo=echo)
    rig.connect()
    try:
        session = TargetSession(config, rig_cfg, rig, world, calibration, prompter, echo)
        try:
            if config.script_walk is not None:
                scripted_walk(session, progress)
            else:
                assert prompter is not None
                interactive(session, prompter)
        except KeyboardInterrupt:
            raise DlotkError(f"interrupted by Ctrl-C; both arms stopped; {session.kept()}") from None
        except (HardwareError, PromptError) as exc:
            raise type(exc)(f"{exc}; both arms stopped; {session.kept()}") from None
        finally:
            session.close()
    finally:
        rig.disconnect()
    if not session.targets:
        why = f" ({len(session.refused)} refused, the last: {session.refused[-1]})" if session.refused else ""
        raise DlotkError(f"no target was recorded{why}; {session.kept()}")
    n = len(session.targets)
    title = f"{n} target{'s' if n > 1 else ''} recorded on {rig_cfg.name} ({Path(config.out).name})"
    plot_targets(session.targets, session.first_X, session.env, config.plot, title)
    return TargetsReport(
        Path(config.out),
        config.sidecar,
        config.dataset_dir,
        session.targets,
        session.undone,
        session.refused,
        config.plot,
    )


def plot_targets(
    targets: list[RecordedTarget], start: np.ndarray, env: EnvConfig, path: Path, title: str
) -> Path:
    """The recorded targets seen from above, as a PNG: what a person checks before running them.

    Each target's keypoints as a line (the legend numbers the first 12) and both grippers as
    arrows along their yaw; the shape the session started from dashed; the grippers'
    workspace boxes dotted.
    """
    import matplotlib

    matplotlib.use("Agg")  # files only; never a window
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from dlotk.rl.curves import save_figure

    fig, ax = plt.subplots(figsize=(7.0, 5.0))
    for box in env.boxes:
        ax.add_patch(
            Rectangle(
                (box.x[0], box.y[0]),
                box.x[1] - box.x[0],
                box.y[1] - box.y[0],
                fill=False,
                ls=":",
                color="0.6",
            )
        )
    ax.plot(start[:, 0], start[:, 1], "--", color="0.5", label="start")
    colours = plt.get_cmap("viridis")(np.linspace(0.0, 0.9, max(len(targets), 1)))
    arrow = 0.03  # m: long enough to read a yaw, short against the DLO
    for j, (t, c) in enumerate(zip(targets, colours, strict=False)):
        ax.plot(
            t.keypoints[:, 0], t.keypoints[:, 1], "o-", ms=3, color=c, label=f"{j:02d}" if j < 12 else None
        )
        g = t.grippers
        ax.quiver(
            g[:, 0], g[:, 1], np.cos(g[:, 2]), np.sin(g[:, 2]), color=c, angles="xy", scale_units="xy",
            scale=1.0 / arrow, width=0.004,
        )  # fmt: skip
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, table frame)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7, ncol=2)
    fig.tight_layout()
    return save_figure(fig, path)


def tracking_summary(report: TargetsReport) -> str:
    """One line on the twin's tracking error of the recorded targets (``""`` on hardware)."""
    errs = [t.tracking_error for t in report.targets if t.tracking_error is not None]
    if not errs:
        return ""
    return f"tracked keypoints within {max(errs) * 1e3:.2f} mm of the simulator's (largest over {len(errs)} targets)"


__all__ = [
    "KEYS",
    "KeyCommand",
    "RecordTargetsConfig",
    "RecordedTarget",
    "TargetSession",
    "TargetsReport",
    "check_outputs",
    "interactive",
    "parse_keys",
    "record_targets",
    "scripted_walk",
    "tracking_summary",
]
