"""Target shapes from other tools: polylines of any point count, 2D or 3D, in another frame or length.

Another simulator, a motion-capture system or a tracked real cable gives shapes as polylines
with their own number of points, their own units and frame, sometimes in 3D. This module turns
such a file into dlotk targets (13 keypoints ``(x, y)`` in metres, table frame, left grasp
point first), and says of each shape whether the grippers can hold it:

1. read: :func:`read_polylines` (the formats below);
2. the planar part: a 3D shape keeps ``(x, y)``; where its ``z`` varies by more than
   :data:`PLANAR_TOLERANCE_M`, that is reported (the DLO lies on the table);
3. units: ``m``, ``cm`` or ``mm`` to metres;
4. :func:`resample` by arc length to the 13 keypoints (equal arc spacing, as the DLO's own);
5. optionally scaled about its ends' midpoint to the DLO's length (``scale_to_length``);
6. placed: ``align="ends-on-x"`` turns it so that its first end is left of its last on a
   line parallel to x (the straight start's direction), and ``center`` moves its ends'
   midpoint there (default: the straight start's, the origin);
7. checked with :func:`~dlotk.sim.shapes.check_reachable` (length, workspace boxes, stretch);
   a target that fails is skipped with its reason, or with ``strict`` refuses the whole file.

File formats (coordinates in ``units``):

* ``.npy``: ``(P, D)`` (one shape) or ``(N, P, D)``, ``D`` 2 or 3, ``P >= 2``.
* ``.csv`` / ``.txt`` with a header naming the columns ``shape`` (or ``id``), ``x``, ``y`` and
  optionally ``z``: one point per row, the rows of a shape in order along it (a "long" table,
  as motion-capture and tracking tools export).
* ``.csv`` / ``.txt`` without a header: one shape per line, ``x0, y0, x1, y1, ...`` (``dims``
  2) or ``x0, y0, z0, ...`` (``dims`` 3); lines may differ in point count; blank lines and
  ``#`` comments are ignored.
"""

from __future__ import annotations

import csv
import hashlib
import io
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dlotk.constants import N_KEYPOINTS
from dlotk.errors import GoalError
from dlotk.sim.config import EnvConfig
from dlotk.sim.shapes import check_reachable, load_npy

PLANAR_TOLERANCE_M = 0.003
"""Most variation (m) of a 3D shape's third coordinate that passes without a warning."""

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
"""Unit of the file's coordinates -> metres per unit."""

ALIGNS = ("none", "ends-on-x")
"""How an imported shape is turned: not at all, or its ends onto a line parallel to x."""


def file_sha256(path: Path) -> str:
    """The hex SHA-256 of a file's bytes (recorded with what was imported from it)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _numbers(text: str) -> list[float]:
    return [float(v) for v in text.replace(",", " ").replace(";", " ").split()]


def read_polylines(path: Path | str, dims: int = 2) -> list[np.ndarray]:
    """Every shape of a file as a ``(P, D)`` float64 array (see the module docstring for formats).

    Args:
        path: A ``.npy``, ``.csv`` or ``.txt`` file.
        dims: Coordinates per point of a header-less text file (2 or 3).

    Raises:
        GoalError: A missing or unreadable file, an unknown format, a shape with fewer than two
            points, a line whose count is not a multiple of ``dims``, or non-numeric values.
    """
    p = Path(path)
    if dims not in (2, 3):
        raise GoalError(f"dims={dims}: a point has 2 or 3 coordinates")
    if not p.is_file():
        raise GoalError(f"shape file {p} does not exist")
    if p.suffix == ".npy":
        arr = np.asarray(load_npy(p), dtype=np.float64)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3 or arr.shape[-1] not in (2, 3) or arr.shape[1] < 2 or arr.shape[0] == 0:
            raise GoalError(
                f"shape file {p} holds an array of shape {arr.shape}; expected (P, D) or (N, P, D) "
                "with P >= 2 points of D = 2 or 3 coordinates"
            )
        return list(arr)
    if p.suffix not in (".csv", ".txt"):
        raise GoalError(f"shape file {p}: unknown format {p.suffix!r}; use .npy, .csv or .txt")
    try:
        text = p.read_text(encoding="utf-8-sig")  # a spreadsheet export may start with a BOM
    except (OSError, UnicodeDecodeError) as exc:
        raise GoalError(f"shape file {p} cannot be read: {exc}") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise GoalError(f"shape file {p} holds no shapes")
    header = [h.strip().lower() for h in lines[0].replace(";", ",").split(",")]
    try:
        if {"x", "y"} <= set(header):
            return _read_long(p, header, lines[1:])
        shapes = []
        for i, line in enumerate(lines):
            nums = _numbers(line)
            if len(nums) % dims or len(nums) < 2 * dims:
                raise GoalError(
                    f"shape file {p}: shape {i} has {len(nums)} numbers, not a multiple of {dims} "
                    f"coordinates per point with at least two points (dims={dims})"
                )
            shapes.append(np.asarray(nums, dtype=np.float64).reshape(-1, dims))
        return shapes
    except ValueError as exc:
        raise GoalError(f"shape file {p} holds a value that is not a number: {exc}") from None


def _read_long(p: Path, header: list[str], rows: Sequence[str]) -> list[np.ndarray]:
    """The rows of a long table (one point per row) grouped by their shape column."""
    key = next((k for k in ("shape", "id", "shape_id") if k in header), None)
    cols = [header.index(c) for c in ("x", "y", "z") if c in header]
    groups: dict[str, list[list[float]]] = {}
    for row in csv.reader(io.StringIO("\n".join(r.replace(";", ",") for r in rows))):
        if len(row) != len(header):
            raise GoalError(f"shape file {p}: a row has {len(row)} columns, the header {len(header)}")
        groups.setdefault(row[header.index(key)].strip() if key else "0", []).append(
            [float(row[c]) for c in cols]
        )
    shapes = [np.asarray(v, dtype=np.float64) for v in groups.values()]
    short = next((name for name, v in groups.items() if len(v) < 2), None)
    if short is not None:
        raise GoalError(f"shape file {p}: shape {short!r} has fewer than two points")
    return shapes


def arc_length(P: np.ndarray) -> float:
    """Length of the polyline through the rows of ``P``."""
    return float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())


def resample(P: np.ndarray, n: int = N_KEYPOINTS) -> np.ndarray:
    """``n`` points at equal arc-length spacing along the polyline ``P`` ``(M, D)``, ends kept.

    Points of zero spacing (repeated samples) are dropped first.

    Raises:
        GoalError: A polyline of zero length.
    """
    P = np.asarray(P, dtype=np.float64)
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 0])
    P, seg = P[keep], seg[seg > 0]
    if len(P) < 2:
        raise GoalError("the shape has zero length (all its points coincide)")
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, P[:, d]) for d in range(P.shape[1])], axis=1)


@dataclass(frozen=True)
class ShapeTransform:
    """How foreign shapes become targets (see the module docstring for the order).

    Attributes:
        units: The file's unit (:data:`UNITS`).
        dims: Coordinates per point of a header-less text file.
        scale_to_length: Scale each shape about its ends' midpoint to the DLO's length.
        align: ``"none"`` or ``"ends-on-x"`` (:data:`ALIGNS`).
        center: Where the ends' midpoint goes (m); ``None`` keeps it where it is, except that
            ``align="ends-on-x"`` centres it at the origin (the straight start's midpoint).
        keep_keypoints: Take a shape of exactly 13 ``(x, y)`` points, dlotk's own target
            format, as the keypoints it already is (no resampling).
    """

    units: str = "m"
    dims: int = 2
    scale_to_length: bool = False
    align: str = "none"
    center: tuple[float, float] | None = None
    keep_keypoints: bool = False

    def __post_init__(self) -> None:
        if self.units not in UNITS:
            raise ValueError(f"units={self.units!r} is not one of {', '.join(UNITS)}")
        if self.align not in ALIGNS:
            raise ValueError(f"align={self.align!r} is not one of {', '.join(ALIGNS)}")
        if self.dims not in (2, 3):
            raise ValueError(f"dims={self.dims} is not 2 or 3")
        if self.center is not None and not (len(self.center) == 2 and np.all(np.isfinite(self.center))):
            raise ValueError(f"center={self.center} must be two finite numbers (x, y) in metres")

    def to_dict(self) -> dict[str, Any]:
        """The transform as recorded in a suite's manifest and card."""
        return {
            "units": self.units,
            "dims": self.dims,
            "scale_to_length": self.scale_to_length,
            "align": self.align,
            "center": None if self.center is None else [float(c) for c in self.center],
            "keep_keypoints": self.keep_keypoints,
        }

    def apply(self, P: np.ndarray, length: float) -> tuple[np.ndarray, list[str]]:
        """``P`` ``(M, D)`` as a ``(13, 2)`` target in metres, and notes on what was changed.

        Args:
            P: One polyline as read.
            length: The DLO's length (m), for ``scale_to_length`` and the length note.
        """
        notes = []
        P = np.asarray(P, dtype=np.float64) * UNITS[self.units]
        if not np.all(np.isfinite(P)):
            raise GoalError("the shape contains NaN or infinite values")
        if P.shape[1] == 3:
            spread = float(np.ptp(P[:, 2]))
            if spread > PLANAR_TOLERANCE_M:
                notes.append(
                    f"z varies by {spread * 1e3:.1f} mm (> {PLANAR_TOLERANCE_M * 1e3:.0f} mm); its (x, y) projection is used"
                )
            P = P[:, :2]
        X = P.copy() if self.keep_keypoints and P.shape == (N_KEYPOINTS, 2) else resample(P)
        arc = arc_length(P)
        if self.scale_to_length:
            mid = 0.5 * (X[0] + X[-1])
            X = mid + (X - mid) * (length / arc)
        elif abs(arc - length) > 0.05 * length:
            notes.append(
                f"its length is {arc * 1e3:.0f} mm, the DLO's {length * 1e3:.0f} mm (scale_to_length=True fits it)"
            )
        if self.align == "ends-on-x":
            d = X[-1] - X[0]
            c, s = (d / np.linalg.norm(d)) if np.linalg.norm(d) > 0 else (1.0, 0.0)
            mid = 0.5 * (X[0] + X[-1])
            rot = np.array([[c, s], [-s, c]])  # turns d onto +x
            X = (X - mid) @ rot.T
            X = X + np.asarray(self.center if self.center is not None else (0.0, 0.0))
        elif self.center is not None:
            X = X - 0.5 * (X[0] + X[-1]) + np.asarray(self.center)
        return X, notes


@dataclass
class ImportedShapes:
    """What :func:`import_shapes` made of a file.

    Attributes:
        source: The file.
        sha256: Its hash.
        transform: How the shapes were turned into targets.
        targets: ``(K, 13, 2)`` the targets the grippers can hold, in file order.
        indices: Each target's index in the file.
        skipped: ``(index, reason)`` of every shape left out.
        notes: ``(index, note)`` of every kept shape that something was said about.
    """

    source: Path
    sha256: str
    transform: ShapeTransform
    targets: np.ndarray
    indices: list[int]
    skipped: list[tuple[int, str]] = field(default_factory=list)
    notes: list[tuple[int, str]] = field(default_factory=list)

    @property
    def total(self) -> int:
        """Shapes in the file."""
        return len(self.indices) + len(self.skipped)

    def record(self) -> dict[str, Any]:
        """Source, hash, transform and counts, for a manifest or card."""
        return {
            "source": str(self.source),
            "sha256": self.sha256,
            "transform": self.transform.to_dict(),
            "shapes": self.total,
            "kept": len(self.indices),
            "skipped": [{"index": i, "reason": r} for i, r in self.skipped],
        }


def import_shapes(
    path: Path | str,
    config: EnvConfig | None = None,
    transform: ShapeTransform | None = None,
    strict: bool = False,
    label: str = "shape",
) -> ImportedShapes:
    """Read a file of foreign shapes and turn each into a target the grippers can hold, or skip it.

    Args:
        path: The shape file (see the module docstring).
        config: The env the targets must be reachable in (its DLO length, boxes, stretch limit).
        transform: Units, resampling, scaling and placement.
        strict: Refuse the whole file at its first target that cannot be held.
        label: What a shape is called in messages (``"shape 3 of FILE"``, ``"target 3 of FILE"``).

    Raises:
        GoalError: The file cannot be read; with ``strict``, a target the grippers cannot hold;
            without it, a file in which no target can be held (each reason is in the message
            of the first).
    """
    config = config or EnvConfig()
    transform = transform or ShapeTransform()
    p = Path(path)
    shapes = read_polylines(p, transform.dims)
    length = config.material.length
    targets: list[np.ndarray] = []
    indices: list[int] = []
    skipped: list[tuple[int, str]] = []
    notes: list[tuple[int, str]] = []
    for i, P in enumerate(shapes):
        try:
            X, said = transform.apply(P, length)
            X = check_reachable(X, config, name=f"{label} {i} of {p.name}")
        except GoalError as exc:
            if strict:
                raise
            skipped.append((i, str(exc).removeprefix(f"{label} {i} of {p.name} ")))
            continue
        targets.append(X)
        indices.append(i)
        notes.extend((i, n) for n in said)
    if not targets:
        first = skipped[0][1] if skipped else "it holds none"
        raise GoalError(f"no {label} of {p} can be held ({len(shapes)} {label}s); {label} 0: {first}")
    return ImportedShapes(p, file_sha256(p), transform, np.stack(targets), indices, skipped, notes)
