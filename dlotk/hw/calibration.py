"""Where the camera's pixels and the arms' base frames lie in the table frame.

A :class:`Calibration` holds two things:

* the **homography** from image pixels to the table frame, valid on one plane parallel to
  the table (the markers' top faces, ``plane_height`` above it). The markers all lie on that
  plane, so the tracker needs no depth: a 3x3 matrix maps a marker's pixel to its ``(x, y)``;
* each arm's **base pose** ``(x, y, yaw)`` in the table frame: a planar rigid transform (the
  arms' bases are level and the grippers move parallel to the table), with which a driver turns
  table-frame poses into its robot's frame and back.

The homography is fitted from matched pixels and table points (:func:`fit_homography`), for
example the inner corners of a printed chessboard laid on the table (a :class:`Chessboard`,
:func:`find_chessboard`, :func:`fit_chessboard`); a base pose from points touched by the
gripper, known in both frames (:func:`fit_rigid_2d`, :func:`base_to_table`).
``dlotk rig calibrate`` (:mod:`dlotk.hw.calibrate`) does both on a rig or its twin.
The twin computes both from its camera model (:meth:`dlotk.hw.sim_camera.SimCamera.calibration`).

Files are versioned JSON (:meth:`Calibration.save`, :meth:`Calibration.load`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dlotk.constants import N_GRIPPERS
from dlotk.hw.base import HardwareError
from dlotk.outputs import write_atomic

CALIBRATION_FORMAT = "dlotk-calibration"
CALIBRATION_VERSION = 1
"""Version of the calibration file layout; :meth:`Calibration.load` refuses newer files."""


@dataclass(frozen=True, eq=False)
class Calibration:
    """The camera-to-table homography and the arms' base poses in the table frame.

    Attributes:
        homography: ``(3, 3)`` map from pixels ``(u, v, 1)`` (OpenCV's convention: ``u`` to
            the right, ``v`` down, pixel centres at integers) to table points ``(x, y, 1)``
            in metres, up to scale.
        plane_height: Height (m) above the table of the plane the homography is valid on.
        arm_bases: ``(2, 3)`` pose ``(x, y, yaw)`` of each arm's base frame in the table frame,
            left arm first; zeros when the arms already work in the table frame (the twin).
        image_size: ``(width, height)`` of the images the homography was fitted on, if known.
        rms_px: Reprojection RMS (px) of the homography fit, if it was fitted.
        source: Free-form note on how it was made (``"chessboard 9x6, 25 mm"``, ``"twin"``).
    """

    homography: np.ndarray
    plane_height: float = 0.0
    arm_bases: np.ndarray = field(default_factory=lambda: np.zeros((N_GRIPPERS, 3)))
    image_size: tuple[int, int] | None = None
    rms_px: float | None = None
    source: str = ""

    def __post_init__(self) -> None:
        H = np.asarray(self.homography, dtype=np.float64)
        if H.shape != (3, 3):
            raise HardwareError(f"calibration homography must be 3x3, got shape {H.shape}")
        if not np.all(np.isfinite(H)):
            raise HardwareError("calibration homography holds NaN or infinite values")
        # A homography must be invertible: a singular one maps the image onto a line.
        if abs(np.linalg.det(H)) < 1e-12 * max(1.0, float(np.abs(H).max())) ** 3:
            raise HardwareError("calibration homography is singular (not invertible)")
        bases = np.asarray(self.arm_bases, dtype=np.float64)
        if bases.shape != (N_GRIPPERS, 3):
            raise HardwareError(
                f"calibration arm_bases must be {N_GRIPPERS} rows of (x, y, yaw), got shape {bases.shape}"
            )
        if not np.all(np.isfinite(bases)):
            raise HardwareError("calibration arm_bases holds NaN or infinite values")
        if not (isinstance(self.plane_height, (int, float)) and math.isfinite(self.plane_height)):
            raise HardwareError(f"calibration plane_height={self.plane_height!r} is not a finite number")
        if self.image_size is not None:
            size = tuple(self.image_size)
            if len(size) != 2 or not all(isinstance(n, int) and n > 0 for n in size):
                raise HardwareError(f"calibration image_size={self.image_size!r} must be (width, height) > 0")
            object.__setattr__(self, "image_size", (int(size[0]), int(size[1])))
        if self.rms_px is not None and not (math.isfinite(self.rms_px) and self.rms_px >= 0):
            raise HardwareError(f"calibration rms_px={self.rms_px!r} must be a finite number >= 0")
        object.__setattr__(self, "homography", H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H)
        object.__setattr__(self, "arm_bases", bases)
        object.__setattr__(self, "_inverse", np.linalg.inv(self.homography))

    # -- camera <-> table ------------------------------------------------------------------
    def pixel_to_table(self, pixels: np.ndarray) -> np.ndarray:
        """Table points ``(..., 2)`` (m) on the calibrated plane seen at ``pixels`` ``(..., 2)``."""
        return _apply(self.homography, pixels)

    def table_to_pixel(self, points: np.ndarray) -> np.ndarray:
        """Pixels ``(..., 2)`` at which table points ``(..., 2)`` on the calibrated plane appear."""
        inverse: np.ndarray = self.__dict__["_inverse"]
        return _apply(inverse, points)

    # -- table <-> robot bases -------------------------------------------------------------
    def base_to_table(self, arm: int, pose: np.ndarray) -> np.ndarray:
        """Poses ``(..., 3)`` or points ``(..., 2)`` in arm ``arm``'s base frame, in the table frame."""
        return base_to_table(self._base(arm), pose)

    def table_to_base(self, arm: int, pose: np.ndarray) -> np.ndarray:
        """Poses ``(..., 3)`` or points ``(..., 2)`` in the table frame, in arm ``arm``'s base frame."""
        return table_to_base(self._base(arm), pose)

    def _base(self, arm: int) -> tuple[float, float, float]:
        if not (isinstance(arm, (int, np.integer)) and 0 <= arm < N_GRIPPERS):
            raise HardwareError(f"arm index {arm!r} is not 0 (left) or 1 (right)")
        x, y, yaw = (float(v) for v in self.arm_bases[arm])
        return x, y, yaw

    # -- files -----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The JSON document :meth:`save` writes."""
        return {
            "format": CALIBRATION_FORMAT,
            "version": CALIBRATION_VERSION,
            "homography": self.homography.tolist(),
            "plane_height": float(self.plane_height),
            "arm_bases": self.arm_bases.tolist(),
            "image_size": list(self.image_size) if self.image_size is not None else None,
            "rms_px": self.rms_px,
            "source": self.source,
        }

    def save(self, path: Path | str) -> Path:
        """Write the calibration as JSON to ``path`` (atomically: a partial file never replaces it)."""
        return write_atomic(path, (json.dumps(self.to_dict(), indent=2) + "\n").encode())

    @classmethod
    def load(cls, path: Path | str) -> Calibration:
        """Read a calibration written by :meth:`save`.

        Raises:
            HardwareError: The file is missing, not JSON, not a calibration, of a newer version,
                or a field is missing, of the wrong shape or not finite; the message names the
                file and the field.
        """
        p = Path(path)
        try:
            doc = json.loads(p.read_text())
        except FileNotFoundError:
            raise HardwareError(f"{p}: no such calibration file; calibrate the rig first") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise HardwareError(f"{p}: unreadable calibration file ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
            raise HardwareError(f'{p}: not a dlotk calibration file (no "format": "{CALIBRATION_FORMAT}")')
        version = doc.get("version")
        if not isinstance(version, int):
            raise HardwareError(f'{p}: calibration field "version" is missing or not an integer')
        if version > CALIBRATION_VERSION:
            raise HardwareError(
                f"{p}: calibration version {version} is newer than this dlotk reads "
                f"(up to {CALIBRATION_VERSION}); upgrade dlotk"
            )
        for name in ("homography", "plane_height", "arm_bases"):
            if name not in doc:
                raise HardwareError(f"{p}: calibration field {name!r} is missing")
        try:
            H = np.asarray(doc["homography"], dtype=np.float64)
            bases = np.asarray(doc["arm_bases"], dtype=np.float64)
            height = float(doc["plane_height"])
        except (TypeError, ValueError) as exc:
            raise HardwareError(f"{p}: calibration field is not numeric ({exc})") from None
        size = doc.get("image_size")
        rms = doc.get("rms_px")
        try:
            return cls(
                homography=H,
                plane_height=height,
                arm_bases=bases,
                image_size=tuple(size) if isinstance(size, list) else size,
                rms_px=float(rms) if isinstance(rms, (int, float)) else rms,
                source=str(doc.get("source", "")),
            )
        except HardwareError as exc:
            raise HardwareError(f"{p}: {exc}") from None


def base_to_table(base_pose: np.ndarray | tuple[float, float, float], pose: np.ndarray) -> np.ndarray:
    """Poses ``(..., 3)`` or points ``(..., 2)`` in a base frame at ``base_pose`` ``(x, y, yaw)``, in the table frame."""
    bx, by, byaw = (float(v) for v in np.asarray(base_pose, dtype=np.float64).reshape(3))
    p = _pose_array(pose)
    c, s = math.cos(byaw), math.sin(byaw)
    out = p.copy()
    out[..., 0] = c * p[..., 0] - s * p[..., 1] + bx
    out[..., 1] = s * p[..., 0] + c * p[..., 1] + by
    if p.shape[-1] == 3:
        out[..., 2] = p[..., 2] + byaw
    return out


def table_to_base(base_pose: np.ndarray | tuple[float, float, float], pose: np.ndarray) -> np.ndarray:
    """Poses ``(..., 3)`` or points ``(..., 2)`` in the table frame, in a base frame at ``base_pose``."""
    bx, by, byaw = (float(v) for v in np.asarray(base_pose, dtype=np.float64).reshape(3))
    p = _pose_array(pose)
    c, s = math.cos(byaw), math.sin(byaw)
    dx, dy = p[..., 0] - bx, p[..., 1] - by
    out = p.copy()
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    if p.shape[-1] == 3:
        out[..., 2] = p[..., 2] - byaw
    return out


def _pose_array(pose: np.ndarray) -> np.ndarray:
    p = np.asarray(pose, dtype=np.float64)
    if p.ndim == 0 or p.shape[-1] not in (2, 3):
        raise HardwareError(f"a planar pose is (x, y, yaw) or a point (x, y); got shape {p.shape}")
    return p


def _apply(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 0 or p.shape[-1] != 2:
        raise HardwareError(f"points must have shape (..., 2), got {p.shape}")
    q = p @ H[:, :2].T + H[:, 2]
    return q[..., :2] / q[..., 2:3]


def _check_pairs(a: np.ndarray, b: np.ndarray, what: str, n_min: int) -> tuple[np.ndarray, np.ndarray]:
    """Both as ``(n, 2)`` float arrays of equal length, finite, at least ``n_min`` and not all on a line."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or b.shape != a.shape:
        raise HardwareError(
            f"{what} needs two (n, 2) arrays of matching points, got shapes {a.shape} and {b.shape}"
        )
    if len(a) < n_min:
        raise HardwareError(f"{what} needs at least {n_min} point pairs, got {len(a)}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise HardwareError(f"{what}: the points hold NaN or infinite values")
    for pts, name in ((a, "first"), (b, "second")):
        centred = pts - pts.mean(axis=0)
        sv = np.linalg.svd(centred, compute_uv=False)
        # Collinear (or coincident) points leave a direction unconstrained.
        if sv[-1] <= 1e-9 * max(1.0, float(sv[0])):
            raise HardwareError(f"{what}: the {name} set of points is degenerate (all on one line)")
    return a, b


def fit_homography(
    pixels: np.ndarray, table_points: np.ndarray, ransac_px: float | None = None
) -> tuple[np.ndarray, float]:
    """Fit the pixel -> table homography to matched points.

    Args:
        pixels: ``(n, 2)`` pixel coordinates, ``n >= 4``.
        table_points: ``(n, 2)`` the same points in the table frame (m), on one plane.
        ransac_px: Reject outliers further than this (px) with RANSAC; ``None`` fits all points
            by least squares.

    Returns:
        The ``(3, 3)`` homography and its reprojection RMS in pixels (over the inliers).

    Raises:
        HardwareError: Fewer than 4 pairs, mismatched shapes, non-finite values, points all on
            one line, or no homography found.
    """
    px, tp = _check_pairs(pixels, table_points, "fit_homography", 4)
    # Fitted table -> pixel, so that the error minimised (and RANSAC's threshold) is in pixels,
    # where a detector's noise is; the inverse is the pixel -> table map.
    method = cv2.RANSAC if ransac_px is not None else 0
    G, mask = cv2.findHomography(tp, px, method, ransac_px if ransac_px is not None else 3.0)
    if G is None or not np.all(np.isfinite(G)) or abs(np.linalg.det(G)) < 1e-300:
        raise HardwareError(
            f"fit_homography: no homography fits the {len(px)} point pairs (degenerate layout)"
        )
    inliers = mask.ravel().astype(bool) if mask is not None else np.ones(len(px), dtype=bool)
    back = _apply(G, tp[inliers])
    rms = float(np.sqrt(np.mean(np.sum((back - px[inliers]) ** 2, axis=1))))
    H = np.linalg.inv(G)
    return H / H[2, 2], rms


def chessboard_points(
    pattern: tuple[int, int], square: float, origin: tuple[float, float] = (0.0, 0.0), yaw: float = 0.0
) -> np.ndarray:
    """Table coordinates ``(cols * rows, 2)`` of a chessboard's inner corners, in reading order.

    Corner ``k`` is column ``k % cols`` and row ``k // cols``, read as text is when the board is
    seen from above: along a row in the direction ``yaw``, and the next row on the right of the
    last (at ``yaw - 90`` degrees). It lies at ``origin + col * square * (cos yaw, sin yaw) +
    row * square * (sin yaw, -cos yaw)``; :func:`find_chessboard` returns the corners in the
    same order.

    Args:
        pattern: Inner corners ``(cols, rows)``, as for ``cv2.findChessboardCorners``.
        square: Side of one square (m).
        origin: Table position of the first corner (m).
        yaw: Direction of the rows in the table frame (rad).
    """
    cols, rows = pattern
    row, col = np.mgrid[0:rows, 0:cols]
    c, s = math.cos(yaw), math.sin(yaw)
    along = np.array([c, s]) * square
    across = np.array([s, -c]) * square
    pts = col.reshape(-1, 1) * along + row.reshape(-1, 1) * across
    return pts + np.asarray(origin, dtype=np.float64)


@dataclass(frozen=True)
class Chessboard:
    """A printed chessboard lying flat on the table, and where its inner corners are.

    The first corner in reading order (see :func:`chessboard_points`) is the inner corner at
    the board's black corner square: on a board of odd by even inner corners (9x6, 7x4) one
    end has black corner squares and the other white ones, which tells the two ends apart
    however the board lies (see :func:`find_chessboard`).

    Attributes:
        pattern: Inner corners ``(cols, rows)``, ``cols`` along a row; they must differ.
        square: Side of one square (m).
        origin: Table position of the first corner (m); ``None`` centres the board on the
            table frame's origin.
        yaw: Direction of the rows in the table frame (rad).
        height: Height (m) of the board's top face: the plane the homography is valid on,
            which should be the markers' top faces.
    """

    pattern: tuple[int, int] = (9, 6)
    square: float = 0.04
    origin: tuple[float, float] | None = None
    yaw: float = 0.0
    height: float = 0.0

    def __post_init__(self) -> None:
        cols, rows = self.pattern
        if not (isinstance(cols, int) and isinstance(rows, int) and cols >= 2 and rows >= 2 and cols != rows):
            raise HardwareError(
                f"chessboard pattern {self.pattern} must be (cols, rows) >= 2 inner corners with cols != rows"
            )
        if not (math.isfinite(self.square) and 1e-3 <= self.square <= 0.5):
            raise HardwareError(f"chessboard square={self.square!r} m is out of range [0.001, 0.5]")
        for name, value in (("yaw", self.yaw), ("height", self.height)):
            if not math.isfinite(value):
                raise HardwareError(f"chessboard {name}={value!r} is not a finite number")
        if self.origin is not None and not (
            len(self.origin) == 2 and all(math.isfinite(float(v)) for v in self.origin)
        ):
            raise HardwareError(f"chessboard origin={self.origin!r} must be two finite numbers (x, y)")

    @property
    def first_corner(self) -> tuple[float, float]:
        """Table position (m) of the first inner corner: :attr:`origin`, or the centred board's."""
        if self.origin is not None:
            return float(self.origin[0]), float(self.origin[1])
        cols, rows = self.pattern
        half = chessboard_points(self.pattern, self.square, (0.0, 0.0), self.yaw)[[0, cols * rows - 1]].mean(
            axis=0
        )
        return float(-half[0]), float(-half[1])

    def points(self) -> np.ndarray:
        """Table coordinates ``(cols * rows, 2)`` of the inner corners in reading order."""
        return chessboard_points(self.pattern, self.square, self.first_corner, self.yaw)

    def squares(self) -> list[tuple[np.ndarray, bool]]:
        """Every square's centre ``(2,)`` in the table frame and whether it is black.

        Square ``(i, j)``, ``i`` in ``[0, cols]`` along a row and ``j`` in ``[0, rows]`` across,
        lies diagonally outside corner ``(i - 1, j - 1)`` ... ``(i, j)``; square ``(0, 0)``, the
        one outside the first corner, is black.
        """
        cols, rows = self.pattern
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        along, across = np.array([c, s]) * self.square, np.array([s, -c]) * self.square
        first = np.asarray(self.first_corner)
        return [
            (first + (i - 0.5) * along + (j - 0.5) * across, (i + j) % 2 == 0)
            for j in range(rows + 1)
            for i in range(cols + 1)
        ]

    def describe(self) -> str:
        """``"chessboard 9x6, 40 mm"``."""
        return f"chessboard {self.pattern[0]}x{self.pattern[1]}, {self.square * 1000:g} mm"


def find_chessboard(image: np.ndarray, pattern: tuple[int, int]) -> np.ndarray:
    """Sub-pixel inner corners ``(cols * rows, 2)`` of a chessboard in a BGR or grey image.

    The corners come in reading order as seen from above (see :func:`chessboard_points`),
    starting from the inner corner at the board's black corner square (see
    :class:`Chessboard`). OpenCV may list them from any corner and either way round; fixing the
    order here makes the board's first corner the same however it was found and however it
    lies. (A camera above the table never sees it mirrored, so the order is the same in the
    image and on the table. ``cols`` and ``rows`` must differ: a square pattern could also be
    found turned by 90 degrees.) A board whose two ends look alike (both counts odd, or both
    even) starts from the end nearer the image's top-left corner instead.

    Raises:
        HardwareError: The pattern is square or too small, or the board is not found.
    """
    cols, rows = pattern
    if cols < 2 or rows < 2 or cols == rows:
        raise HardwareError(
            f"chessboard pattern {pattern} must be (cols, rows) >= 2 inner corners with cols != rows"
        )
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(grey, (cols, rows), flags=flags)
    if not found:
        raise HardwareError(
            f"chessboard with {cols}x{rows} inner corners not found in the image; check the pattern "
            "size, the lighting and that the whole board is in view"
        )
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), criteria)
    grid = corners.reshape(rows, cols, 2).astype(np.float64)
    # Reading order in the image (u right, v down) has the next row clockwise of the row
    # direction, i.e. a positive cross product; reversing every row flips a mirrored listing.
    along, across = grid[0, 1] - grid[0, 0], grid[1, 0] - grid[0, 0]
    if along[0] * across[1] - along[1] * across[0] < 0:
        grid = grid[:, ::-1]
    pts = grid.reshape(-1, 2)
    first = _corner_square_grey(grey, grid[0, 0], grid[1, 1])
    last = _corner_square_grey(grey, grid[-1, -1], grid[-2, -2])
    # A black and a white square differ by far more than the light's gradient across a board;
    # two squares of one colour (a board alike at both ends) do not.
    if first is not None and last is not None and abs(first - last) > max(20.0, 0.3 * max(first, last)):
        if first > last:  # the listing starts at the white end
            pts = pts[::-1]
    elif np.sum(pts[-1]) < np.sum(pts[0]):
        pts = pts[::-1]
    return np.ascontiguousarray(pts)


def _corner_square_grey(grey: np.ndarray, corner: np.ndarray, inner: np.ndarray) -> float | None:
    """Mean grey level of the corner square diagonally outside ``corner`` (away from ``inner``), if in view."""
    centre = corner + (corner - inner) / 2.0
    r = max(1, int(0.15 * float(np.linalg.norm(corner - inner))))
    u, v = round(float(centre[0])), round(float(centre[1]))
    if not (r <= u < grey.shape[1] - r and r <= v < grey.shape[0] - r):
        return None
    return float(grey[v - r : v + r + 1, u - r : u + r + 1].mean())


def fit_chessboard(
    image: np.ndarray,
    pattern: tuple[int, int],
    square: float,
    origin: tuple[float, float] = (0.0, 0.0),
    yaw: float = 0.0,
) -> tuple[np.ndarray, float]:
    """Homography ``(3, 3)`` and reprojection RMS (px) from one image of a printed chessboard.

    The board lies flat on the plane to calibrate (raise it to the markers' height, or record
    its thickness as ``plane_height``); its first corner (see :func:`find_chessboard`) is at
    ``origin`` and its rows run along ``yaw`` (see :func:`chessboard_points`).

    Raises:
        HardwareError: The board is not found or the fit is degenerate.
    """
    pixels = find_chessboard(image, pattern)
    return fit_homography(pixels, chessboard_points(pattern, square, origin, yaw))


def fit_rigid_2d(table_points: np.ndarray, base_points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares planar rigid transform (rotation and translation, no scale) between frames.

    Args:
        table_points: ``(n, 2)`` points in the table frame, ``n >= 2``.
        base_points: ``(n, 2)`` the same points in an arm's base frame.

    Returns:
        The base pose ``(x, y, yaw)`` in the table frame (so that ``table = R(yaw) base + (x, y)``,
        what :attr:`Calibration.arm_bases` holds) and the fit's RMS residual (m).

    Raises:
        HardwareError: Fewer than 2 pairs, mismatched shapes, non-finite values, or all points
            at one place.
    """
    t = np.asarray(table_points, dtype=np.float64)
    b = np.asarray(base_points, dtype=np.float64)
    if t.ndim != 2 or t.shape[1] != 2 or b.shape != t.shape:
        raise HardwareError(
            f"fit_rigid_2d needs two (n, 2) arrays of matching points, got shapes {t.shape} and {b.shape}"
        )
    if len(t) < 2:
        raise HardwareError(f"fit_rigid_2d needs at least 2 point pairs, got {len(t)}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(b))):
        raise HardwareError("fit_rigid_2d: the points hold NaN or infinite values")
    tc, bc = t.mean(axis=0), b.mean(axis=0)
    dt, db = t - tc, b - bc
    if np.abs(db).max() < 1e-9 or np.abs(dt).max() < 1e-9:
        raise HardwareError("fit_rigid_2d: the points are all at one place; the rotation is undetermined")
    # Planar Kabsch: the angle maximising sum(dt . R db) has a closed form.
    num = float(np.sum(db[:, 0] * dt[:, 1] - db[:, 1] * dt[:, 0]))
    den = float(np.sum(db[:, 0] * dt[:, 0] + db[:, 1] * dt[:, 1]))
    yaw = math.atan2(num, den)
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    trans = tc - R @ bc
    resid = t - (b @ R.T + trans)
    rms = float(np.sqrt(np.mean(np.sum(resid**2, axis=1))))
    return np.array([trans[0], trans[1], yaw]), rms
