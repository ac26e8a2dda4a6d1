"""Shapes: the shape error, goal validation and goal files, and chain angles from keypoints.

Goal file formats (a goal is 13 keypoints ``(x, y)`` in metres, table frame, ordered from
the left grasp point to the right one):

* ``.npy``: an array of shape ``(13, 2)`` (one goal) or ``(N, 13, 2)`` (several).
* ``.csv`` / ``.txt``: one goal per line as 26 numbers ``x0,y0,x1,y1,...,x12,y12``;
  blank lines and lines starting with ``#`` are ignored.
* a dlotk dataset folder: the final shape reached in each of its episodes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dlotk.constants import N_KEYPOINTS
from dlotk.errors import GoalError
from dlotk.sim.config import EnvConfig


def shape_error(X: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """RMS distance between corresponding keypoints (paper eq. 1), over the last two axes.

    Args:
        X: Shapes ``(..., 13, 2)``.
        goal: Targets broadcastable to ``X``.

    Returns:
        e with shape ``X.shape[:-2]``, in metres.
    """
    d = np.asarray(X) - np.asarray(goal)
    return np.sqrt(np.mean(np.sum(d * d, axis=-1), axis=-1))


def straight_shape(length: float, center: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Keypoints of a straight DLO along +x centred at ``center``."""
    x = np.linspace(-length / 2, length / 2, N_KEYPOINTS) + center[0]
    return np.stack([x, np.full(N_KEYPOINTS, center[1])], axis=1)


def validate_goal(goal: object, length: float, name: str = "goal", tolerance: float = 0.02) -> np.ndarray:
    """Check that a goal is a finite ``(13, 2)`` shape that an inextensible DLO can take.

    Consecutive keypoints lie ``L/12`` apart along the DLO, so their straight-line distance
    can never exceed ``L/12``; ``tolerance`` (a fraction) allows for measurement noise.

    Returns:
        The goal as a float64 ``(13, 2)`` array (a ``(26,)`` input is reshaped).

    Raises:
        GoalError: With a one-line reason.
    """
    try:
        arr = np.asarray(goal, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GoalError(f"{name} is not numeric: {exc}") from None
    if arr.shape == (2 * N_KEYPOINTS,):
        arr = arr.reshape(N_KEYPOINTS, 2)
    if arr.shape != (N_KEYPOINTS, 2):
        raise GoalError(
            f"{name} has shape {arr.shape}; a goal is {N_KEYPOINTS} keypoints (x, y), shape (13, 2)"
        )
    if not np.all(np.isfinite(arr)):
        raise GoalError(f"{name} contains NaN or infinite values; give finite coordinates in metres")
    spacing = length / (N_KEYPOINTS - 1)
    gaps = np.linalg.norm(np.diff(arr, axis=0), axis=1)
    worst = int(np.argmax(gaps))
    if gaps[worst] > spacing * (1 + tolerance):
        raise GoalError(
            f"{name} cannot be reached: keypoints {worst} and {worst + 1} are {gaps[worst] * 1000:.1f} mm apart "
            f"but the DLO ({length * 1000:.0f} mm) puts them at most {spacing * 1000:.1f} mm apart "
            "(coordinates are metres; is the goal longer than the DLO?)"
        )
    return arr


def check_reachable(goal: np.ndarray, config: EnvConfig, name: str = "target") -> np.ndarray:
    """Validate a target and check that the two grippers can hold it.

    Beyond :func:`validate_goal` (finite, ``(13, 2)``, no longer than the
    DLO), the gripped ends (keypoints 0 and 12) must lie inside their grippers' workspace
    boxes and no farther apart than the stretch limit allows.

    Raises:
        GoalError: With a one-line reason naming the target.
    """
    g = validate_goal(goal, config.material.length, name=name)
    for k, (end, box, side) in enumerate(
        ((g[0], config.boxes[0], "left"), (g[-1], config.boxes[1], "right"))
    ):
        if not (box.x[0] <= end[0] <= box.x[1] and box.y[0] <= end[1] <= box.y[1]):
            raise GoalError(
                f"{name} cannot be reached: its {side} end ({end[0]:.3f}, {end[1]:.3f}) m lies outside the {side} "
                f"gripper's workspace box x in [{box.x[0]:g}, {box.x[1]:g}], y in [{box.y[0]:g}, {box.y[1]:g}]"
                + (" (keypoint 0 is the left grasp point)" if k == 0 else "")
            )
    span = float(np.linalg.norm(g[-1] - g[0]))
    if span > config.stretch_limit * config.material.length:
        raise GoalError(
            f"{name} cannot be reached: its ends are {span * 1e3:.0f} mm apart, beyond the stretch limit"
        )
    return g


def load_goals(path: str | Path, length: float, skip_bad: bool | None = None) -> np.ndarray:
    """Read and validate goals from a file (see the module docstring for the formats).

    Args:
        path: Goal file or dataset folder.
        length: DLO length (m), to check the goals can be reached.
        skip_bad: For a dataset: ``True`` leaves unreadable episode files out (a warning each);
            ``False`` refuses them, suggesting ``--skip-bad``; ``None`` (a command without that
            option) refuses them.

    Returns:
        ``(N, 13, 2)`` float64 array.

    Raises:
        GoalError: Missing file, unknown format, wrong shape, NaN or an unreachable goal.
        DataError: A dataset with unreadable episode files.
    """
    p = Path(path)
    if p.is_dir():
        from dlotk.logs.dataset import Dataset  # pyarrow, MCAP: only for goals from a dataset

        ds = Dataset.find(p)
        ids = ds.readable_ids(bool(skip_bad), offer_skip=skip_bad is not None)
        arr = np.stack([ds.read(eid).X[-1] for eid in ids]) if ids else np.zeros((0, 13, 2))
        if len(arr) == 0:
            raise GoalError(f"goal dataset {ds.root} has no episodes")
        return np.stack(
            [
                validate_goal(g, length, name=f"final shape of episode {i} in {p.name}")
                for i, g in enumerate(arr)
            ]
        )
    if not p.is_file():
        raise GoalError(f"goal file {p} does not exist")
    try:
        if p.suffix == ".npy":
            arr = load_npy(p)
        elif p.suffix in (".csv", ".txt"):
            rows = []
            for line in p.read_text().splitlines():
                line = line.strip()
                if line and not line.startswith("#"):
                    rows.append([float(v) for v in line.replace(",", " ").split()])
            if any(len(row) != 2 * N_KEYPOINTS for row in rows):
                bad = next(i for i, row in enumerate(rows) if len(row) != 2 * N_KEYPOINTS)
                raise GoalError(
                    f"goal file {p}: goal {bad} has {len(rows[bad])} numbers; each line needs 26 (x0,y0,...,x12,y12)"
                )
            arr = np.asarray(rows, dtype=np.float64)
        else:
            raise GoalError(
                f"goal file {p}: unknown format {p.suffix!r}; use .npy or .csv (26 numbers per line)"
            )
    except (ValueError, OSError) as exc:
        raise GoalError(f"goal file {p} cannot be read: {exc}") from None
    if arr.ndim == 2 and arr.shape[-1] == 2 * N_KEYPOINTS:
        arr = arr.reshape(-1, N_KEYPOINTS, 2)
    elif arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[0] == 0:
        raise GoalError(f"goal file {p} holds an array of shape {arr.shape}; expected (13, 2) or (N, 13, 2)")
    return np.stack([validate_goal(g, length, name=f"goal {i} in {p.name}") for i, g in enumerate(arr)])


def load_npy(p: Path) -> np.ndarray:
    """``np.load`` of a goal file, every way it can fail as one :class:`GoalError` naming the file."""
    try:
        # np.load raises EOFError (empty file), ValueError (pickled objects, bad header, too few
        # bytes), OSError and zipfile errors (an .npz named .npy); Click would turn the first
        # into a bare "Aborted.", so nothing of it may escape.
        arr = np.load(p, allow_pickle=False)
    except Exception as exc:
        why = "the file is empty" if p.stat().st_size == 0 else f"{type(exc).__name__}: {exc}"
        raise GoalError(
            f"goal file {p} is not a readable .npy array ({why}); save the goals with "
            "numpy.save(path, goals) as a float array of shape (13, 2) or (N, 13, 2)"
        ) from None
    if not isinstance(arr, np.ndarray):  # an .npz archive (a dict of arrays) under a .npy name
        raise GoalError(
            f"goal file {p} is an .npz archive, not one .npy array; save one array with numpy.save"
        )
    if arr.dtype.kind not in "iuf":
        raise GoalError(
            f"goal file {p} holds values of type {arr.dtype}; goals are real numbers (metres), "
            "e.g. a float64 array of shape (N, 13, 2)"
        )
    return arr


def chain_angles_from_keypoints(X: np.ndarray, r: np.ndarray, length: float, n_links: int) -> np.ndarray:
    """Hinge angles of the chain that approximately passes through keypoints ``X``.

    The absolute heading of each link is interpolated along the arc length from the
    headings of the keypoint segments, pinned to the gripper yaws at the two ends; the
    hinge angles are the differences of consecutive headings. The result is only a start:
    the env lets the chain settle with the grippers held, which removes the remaining error.

    Args:
        X: ``(13, 2)`` keypoints.
        r: ``(2, 3)`` gripper poses; ``r[0, 2]`` is the heading of the first link.
        length: DLO length.
        n_links: Number of links.

    Returns:
        ``(n_links - 1,)`` hinge angles (rad).
    """
    seg_dir = np.diff(X, axis=0)
    heading = np.unwrap(np.arctan2(seg_dir[:, 1], seg_dir[:, 0]))
    # Put the unwrapped headings on the same branch as the left gripper's yaw.
    heading += 2 * np.pi * np.round((r[0, 2] - heading[0]) / (2 * np.pi))
    yaw_right = r[1, 2] + 2 * np.pi * np.round((heading[-1] - r[1, 2]) / (2 * np.pi))
    spacing = length / (N_KEYPOINTS - 1)
    s_nodes = np.concatenate([[0.0], (np.arange(N_KEYPOINTS - 1) + 0.5) * spacing, [length]])
    h_nodes = np.concatenate([[r[0, 2]], heading, [yaw_right]])
    seg = length / n_links
    link_heading = np.interp((np.arange(n_links) + 0.5) * seg, s_nodes, h_nodes)
    link_heading[0] = r[0, 2]  # the first link is clamped in the left gripper
    return np.diff(link_heading)
