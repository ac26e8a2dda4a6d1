"""The marker tracker: 13 coloured markers on the DLO, found, ordered and followed frame to frame.

The rig tracks the DLO as the paper does: coloured markers at the 13 keypoints, the two end
ones at the gripping points, seen by an overhead camera and found by colour segmentation. One
:meth:`MarkerTracker.track` call per frame:

1. **Segment**: HSV threshold (red wraps round hue 0, so up to four ranges are OR-ed), a
   morphological opening against speckle, connected components with their statistics.
2. **Filter** the blobs by area and shape (fill of the bounding box, aspect ratio); each kept
   blob's position is its mask centroid (sub-pixel), mapped to the table plane through the
   :class:`~dlotk.hw.calibration.Calibration`.
3. **Assign** blobs to markers. While tracking, each marker's position is predicted from the
   previous frame (moved with the grippers when their grasp points ``ends`` are given) and the
   nearest blobs are assigned greedily, closest pairs first; a blob further than ``max_jump``
   from its marker's prediction is rejected. With no previous frame (or once lost) the blobs
   are **ordered along the cable**: a minimum spanning tree over them (and the grasp points),
   the path through it from one end to the other, and each blob's index from its arc length
   along the path. Blobs off the path (a red object beside the cable) are outliers. While
   tracking, the ordering also places a marker that moved farther than ``max_jump`` (a
   buckling snap), if it agrees with every match and keeps the cable's length.
4. **Fill** markers not seen: an end marker from its grasp point when ``ends`` are given (a
   gripper may hide it), others from their prediction corrected by how their seen neighbours
   moved (for a still cable: where they were last seen), or, with no history, interpolated
   between their neighbours.

The result (:class:`Tracking`) says which markers were seen, how many frames ago each was
last seen, and whether the tracking is **lost**: a marker unseen for ``lost_after`` frames
(an end marker filled from its gripper does not count), or no usable detection in the frame.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from dlotk.hw.base import Frame, HardwareError
from dlotk.hw.calibration import Calibration
from dlotk.hw.config import HSVRange, TrackerConfig

LINK_RANGE = (0.6, 1.04)
"""Distances between neighbouring markers, in spacings, that :meth:`MarkerTracker.track`
accepts for a marker found only by ordering. The DLO is inextensible, so a chord is at most one
spacing (0.78-1.0 over the diverse suite's shapes and random moves from them); the 4 % above
is room for the centroids' error (below 0.5 mm each)."""


@dataclass(frozen=True, eq=False)
class Tracking:
    """What the tracker made of one frame.

    Attributes:
        X: ``(n, 2)`` marker positions in the table frame (m), in order along the DLO from the
            left gripper; an unseen marker holds its estimate (see the module docstring), or NaN
            when there is nothing to estimate from.
        visible: ``(n,)`` whether each marker was measured in this frame.
        age: ``(n,)`` frames since each marker was last measured (0 when visible).
        pixels: ``(n, 2)`` image positions (px): the measured centroid, or the estimate's pixel.
        from_ends: ``(n,)`` which unseen end markers were filled from the grasp points.
        lost: The tracking cannot be trusted: see ``reason``.
        reason: Why it is lost, ``""`` when it is not.
        latency_s: From the frame's capture to this result (s), ``time.monotonic`` clock.
        compute_s: The tracker's own processing time (s).
        index: The frame's index.
        n_blobs: Marker-coloured blobs that passed the area and shape filters.
        areas: ``(n,)`` area (px) of the blob measured for each marker, NaN where unseen.
    """

    X: np.ndarray
    visible: np.ndarray
    age: np.ndarray
    pixels: np.ndarray
    from_ends: np.ndarray
    lost: bool
    reason: str
    latency_s: float
    compute_s: float
    index: int
    n_blobs: int
    areas: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True, eq=False)
class Blobs:
    """Connected components of a marker mask, with the statistics the filters use.

    Attributes:
        centroids: ``(m, 2)`` mask centroids (px, sub-pixel).
        area: ``(m,)`` pixel counts.
        width: ``(m,)`` bounding-box widths (px).
        height: ``(m,)`` bounding-box heights (px).
    """

    centroids: np.ndarray
    area: np.ndarray
    width: np.ndarray
    height: np.ndarray

    def __len__(self) -> int:
        return len(self.area)

    @property
    def fill(self) -> np.ndarray:
        """Area over bounding-box area (a disc is 0.79)."""
        return self.area / np.maximum(self.width * self.height, 1.0)

    @property
    def aspect(self) -> np.ndarray:
        """Long over short side of the bounding box."""
        return np.maximum(self.width, self.height) / np.maximum(np.minimum(self.width, self.height), 1.0)

    def kept(self, config: TrackerConfig) -> np.ndarray:
        """Which blobs pass ``config``'s area and shape filters."""
        w, h, area = self.width, self.height, self.area
        return (
            (area >= config.min_area_px)
            & (area <= config.max_area_px)
            & (area >= config.min_fill * w * h)
            & (np.maximum(w, h) <= config.max_aspect * np.minimum(w, h))
        )

    def subset(self, keep: np.ndarray) -> Blobs:
        """The blobs where ``keep`` is true."""
        return Blobs(self.centroids[keep], self.area[keep], self.width[keep], self.height[keep])


def range_bounds(ranges: Sequence[HSVRange]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The low and high bounds of HSV ranges as the uint8 arrays ``cv2.inRange`` takes."""
    lows = [np.array(lo, dtype=np.uint8) for lo, _ in ranges]
    highs = [np.array(hi, dtype=np.uint8) for _, hi in ranges]
    return lows, highs


def opening_kernel(kernel_px: int) -> np.ndarray | None:
    """The square opening kernel of side ``kernel_px`` (``None`` for 1: no opening)."""
    return cv2.getStructuringElement(cv2.MORPH_RECT, (kernel_px, kernel_px)) if kernel_px > 1 else None


def marker_mask(
    hsv: np.ndarray, lows: Sequence[np.ndarray], highs: Sequence[np.ndarray], kernel: np.ndarray | None
) -> np.ndarray:
    """The pixels of an HSV image inside any of the ranges, after the opening (uint8, 0 or 255)."""
    mask = cv2.inRange(hsv, lows[0], highs[0])
    for lo, hi in zip(lows[1:], highs[1:], strict=True):
        mask = cv2.bitwise_or(mask, cv2.inRange(hsv, lo, hi))
    if kernel is not None:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
    return mask


def find_blobs(mask: np.ndarray) -> Blobs:
    """The 8-connected components of a mask and their statistics."""
    # Labelling only the box around the marker pixels is 20x faster than the whole frame
    # (0.07 against 1.5 ms at 640x480), whose cost is per pixel however empty it is.
    x0, y0, bw, bh = cv2.boundingRect(mask)
    if bw == 0 or bh == 0:
        empty = np.zeros(0)
        return Blobs(np.zeros((0, 2)), empty, empty, empty)
    _, _, stats, centroids = cv2.connectedComponentsWithStats(
        mask[y0 : y0 + bh, x0 : x0 + bw], connectivity=8
    )
    stats, centroids = stats[1:], centroids[1:] + np.array([x0, y0])  # label 0 is the background
    return Blobs(
        centroids.astype(np.float64),
        stats[:, cv2.CC_STAT_AREA].astype(np.float64),
        stats[:, cv2.CC_STAT_WIDTH].astype(np.float64),
        stats[:, cv2.CC_STAT_HEIGHT].astype(np.float64),
    )


class BlobDetector:
    """Step 1 and 2 of the tracker (see the module docstring): segment a frame and filter its blobs.

    Args:
        config: The colour ranges, opening kernel and blob filters (the rest is not used).
    """

    def __init__(self, config: TrackerConfig) -> None:
        self.config = config
        self._lows, self._highs = range_bounds(config.hsv_ranges)
        self._kernel = opening_kernel(config.kernel_px)

    def detect_blobs(self, image: np.ndarray) -> Blobs:
        """Marker-coloured blobs of a BGR image that pass the area and shape filters.

        Raises:
            HardwareError: The image is not ``(H, W, 3)`` uint8.
        """
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise HardwareError(f"tracker needs a (H, W, 3) uint8 BGR image, got {image.shape} {image.dtype}")
        hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
        blobs = find_blobs(marker_mask(hsv, self._lows, self._highs, self._kernel))
        return blobs.subset(blobs.kept(self.config))


class MarkerTracker:
    """Finds and follows the DLO's markers in camera frames (see the module docstring).

    Args:
        config: Thresholds and limits.
        calibration: Pixel -> table homography on the markers' plane.
        length: Length of the DLO (m); the markers are ``length / (n - 1)`` apart along it.
    """

    def __init__(self, config: TrackerConfig, calibration: Calibration, length: float) -> None:
        if not (isinstance(length, (int, float)) and math.isfinite(length) and length > 0):
            raise HardwareError(f"tracker DLO length={length!r} must be a positive number of metres")
        self.config = config
        self.calibration = calibration
        self.length = float(length)
        n = config.n_markers
        self.spacing = self.length / (n - 1)
        self.detector = BlobDetector(config)
        self._s = np.arange(n) / (n - 1)
        self.reset()

    def reset(self) -> None:
        """Forget the previous frames: the next frame is ordered from scratch."""
        n = self.config.n_markers
        self._X: np.ndarray | None = None
        self._ends: np.ndarray | None = None
        self._age = np.zeros(n, dtype=np.int64)
        self._lost = False

    # -- one frame -------------------------------------------------------------------------
    def detect_blobs(self, image: np.ndarray) -> Blobs:
        """Marker-coloured blobs of a BGR image that pass the area and shape filters."""
        return self.detector.detect_blobs(image)

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Marker-coloured blobs of a BGR image: centroids ``(m, 2)`` (px) and areas ``(m,)`` (px)."""
        blobs = self.detect_blobs(image)
        return blobs.centroids, blobs.area

    def track(self, frame: Frame, ends: np.ndarray | None = None) -> Tracking:
        """Markers of one frame.

        Args:
            frame: The camera frame.
            ends: ``(2, 2)`` grasp points of the left and right gripper in the table frame,
                from the arms' poses, when known. They anchor the ordering and fill end markers
                hidden by a gripper.

        Raises:
            HardwareError: ``ends`` is not two finite points, or the image is not BGR uint8.
        """
        t0 = time.perf_counter()
        cfg = self.config
        n = cfg.n_markers
        if ends is not None:
            ends = np.asarray(ends, dtype=np.float64)
            if ends.shape != (2, 2) or not np.all(np.isfinite(ends)):
                raise HardwareError(
                    f"tracker ends must be two finite grasp points (2, 2), got shape {ends.shape}"
                )
        pix, blob_area = self.detect(frame.image)
        pts = self.calibration.pixel_to_table(pix) if len(pix) else np.zeros((0, 2))
        assign = np.full(len(pts), -1)
        reason = ""  # why this frame has no usable detection
        unordered = ""  # why the ordering from scratch failed, if it was tried and failed
        prev = self._X
        pred = self._predict(ends) if prev is not None else None
        if len(pts) == 0:
            reason = "no marker-coloured blob in the image"
        elif pred is not None and not self._lost:
            assign = self._match(pts, pred)
            if not np.any(assign >= 0):
                reason = f"no blob within max_jump={cfg.max_jump:g} m of any marker's predicted position"
            elif np.count_nonzero(assign >= 0) < min(n, len(pts)):
                assign = self._extend(pts, assign, ends)
        else:
            assign, unordered = self._order(pts, ends)
            if unordered and pred is not None:
                # Lost and not re-acquired from scratch: keep following what can be matched;
                # the tracking recovers once every marker is matched again.
                matched = self._match(pts, pred)
                if np.any(matched >= 0):
                    assign = matched
                    if np.count_nonzero(matched >= 0) == n:
                        unordered = ""
            if unordered and not np.any(assign >= 0):
                reason, unordered = unordered, ""

        visible = np.zeros(n, dtype=bool)
        X = np.full((n, 2), np.nan)
        pixels = np.full((n, 2), np.nan)
        seen = assign >= 0
        X[assign[seen]] = pts[seen]
        pixels[assign[seen]] = pix[seen]
        visible[assign[seen]] = True
        areas = np.full(n, np.nan)
        areas[assign[seen]] = blob_area[seen]
        from_ends = np.zeros(n, dtype=bool)
        if ends is not None:
            for k, i in enumerate((0, n - 1)):
                if not visible[i]:
                    X[i] = ends[k]
                    from_ends[i] = True
        if pred is not None or np.any(visible):
            # With no history and nothing seen there is nothing to estimate from: NaN.
            X = self._fill(X, visible | from_ends, pred)
        age = np.where(visible, 0, (self._age + 1) if prev is not None else 1)
        unseen = ~visible & ~from_ends
        if not reason:
            stale = np.flatnonzero(unseen & (age >= cfg.lost_after))
            if len(stale):
                i = int(stale[np.argmax(age[stale])])
                reason = f"marker {i} unseen for {int(age[i])} frames (lost_after={cfg.lost_after})"
            else:
                reason = unordered
        lost = bool(reason)
        if np.all(np.isfinite(X)):
            self._X, self._ends = X, ends
        self._age = age
        self._lost = lost
        bad = ~np.isfinite(pixels[:, 0])
        if np.any(bad) and np.all(np.isfinite(X[bad])):
            pixels[bad] = self.calibration.table_to_pixel(X[bad])
        done = time.perf_counter()
        return Tracking(
            X=X,
            visible=visible,
            age=age,
            pixels=pixels,
            from_ends=from_ends,
            lost=lost,
            reason=reason,
            latency_s=time.monotonic() - frame.stamp,
            compute_s=done - t0,
            index=frame.index,
            n_blobs=len(pts),
            areas=areas,
        )

    # -- steps -----------------------------------------------------------------------------
    def _predict(self, ends: np.ndarray | None) -> np.ndarray:
        """Where the markers should be now: last estimate, moved with the grasp points."""
        assert self._X is not None
        pred = self._X.copy()
        if ends is not None and self._ends is not None:
            # Each marker follows the two grippers' displacements, weighted by its place along
            # the cable: exact for a translation, first order for the rest.
            d = ends - self._ends
            pred += (1 - self._s)[:, None] * d[0] + self._s[:, None] * d[1]
        return pred

    def _match(self, pts: np.ndarray, pred: np.ndarray) -> np.ndarray:
        """Blob -> marker index (-1: none), closest pairs first, none farther than max_jump."""
        dist = np.linalg.norm(pred[:, None, :] - pts[None, :, :], axis=2)  # (n, m)
        assign = np.full(len(pts), -1)
        taken = np.zeros(len(pred), dtype=bool)
        flat = np.argsort(dist, axis=None)
        for k in flat[: np.count_nonzero(dist <= self.config.max_jump)]:
            i, j = divmod(int(k), len(pts))
            if not taken[i] and assign[j] < 0:
                taken[i] = True
                assign[j] = i
        return assign

    def _extend(self, pts: np.ndarray, assign: np.ndarray, ends: np.ndarray | None) -> np.ndarray:
        """``assign`` plus the blobs that the chain ordering places at unmatched markers.

        A DLO can move farther than ``max_jump`` between two frames (a buckling snap, or frames
        at the control rate rather than the camera's). Such a blob is accepted if ordering all
        blobs along the cable agrees with every match made and puts it at a marker left
        unmatched, and if it is no farther from its known neighbours than the cable allows
        (the DLO is inextensible: neighbouring markers are at most one spacing apart; see
        :data:`LINK_RANGE`).
        """
        order, why = self._order(pts, ends)
        matched = assign >= 0
        if why or np.any(order[matched] != assign[matched]):
            return assign
        n = self.config.n_markers
        X = np.full((n, 2), np.nan)
        X[assign[matched]] = pts[matched]
        new = np.flatnonzero(~matched & (order >= 0))
        X[order[new]] = pts[new]
        out = assign.copy()
        lo, hi = (f * self.spacing for f in LINK_RANGE)
        for j in new:
            i = order[j]
            near = [X[k] for k in (i - 1, i + 1) if 0 <= k < n and np.isfinite(X[k, 0])]
            if all(lo <= np.linalg.norm(pts[j] - q) <= hi for q in near):
                out[j] = i
        return out

    def _order(self, pts: np.ndarray, ends: np.ndarray | None) -> tuple[np.ndarray, str]:
        """Blob -> marker index from the blobs' layout alone (and the grasp points), or a reason."""
        cfg = self.config
        n = cfg.n_markers
        assign = np.full(len(pts), -1)
        if len(pts) > 4 * n:
            return assign, f"{len(pts)} marker-coloured blobs for {n} markers; check the colour thresholds"
        nodes = pts
        blob_of = np.arange(len(pts))  # node -> blob (-1: a grasp point standing in for a marker)
        if ends is not None:
            # An end marker seen at its grasp point is the chain's end node; a hidden one is
            # replaced by the grasp point itself. (Both as nodes, the tree may hang the marker
            # off the grasp point as a side branch, and the path would miss it.)
            terminals = []
            for e in ends:
                near = np.linalg.norm(pts - e, axis=1)
                j = int(np.argmin(near))
                if near[j] <= min(cfg.max_jump, 0.3 * self.spacing) and j not in terminals:
                    terminals.append(j)
                else:
                    nodes = np.vstack([nodes, e[None]])
                    blob_of = np.append(blob_of, -1)
                    terminals.append(len(nodes) - 1)
        parent, weight = _spanning_tree(nodes)
        adjacency = _adjacency(parent, weight, cfg.max_gap * self.spacing)
        if ends is not None:
            path = _tree_path(adjacency, terminals[0], terminals[1])
            if path is None:
                return assign, "the markers do not form a chain from one gripper to the other"
        else:
            path = _longest_path(adjacency)
            if nodes[path[-1], 0] < nodes[path[0], 0]:
                path = path[::-1]  # marker 0 is the end nearer the table's left side
        seg = np.linalg.norm(np.diff(nodes[path], axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        total = float(s[-1])
        if not (0.8 * self.length <= total <= 1.15 * self.length):
            return assign, (
                f"the chain of markers found is {total * 1e3:.0f} mm long, not the DLO's "
                f"{self.length * 1e3:.0f} mm; markers are missing or the ordering failed"
            )
        if ends is None:
            if len(path) != n:
                return assign, (
                    f"found a chain of {len(path)} markers, not {n}, and no grasp points to anchor it"
                )
            assign[path] = np.arange(n)
            return assign, ""
        # Index by the fraction of the path's length: chords of a bent DLO are a little shorter
        # than its arc, and the fraction is insensitive to that.
        idx = np.rint(s / total * (n - 1)).astype(int)
        err = np.abs(s / total * (n - 1) - idx)
        best: dict[int, tuple[float, int]] = {}
        for k, node in enumerate(path):
            i, blob = int(idx[k]), int(blob_of[node])
            if blob >= 0 and (i not in best or err[k] < best[i][0]):
                best[i] = (float(err[k]), blob)
        for i, (e, blob) in best.items():
            # A blob halfway between two indices belongs to neither with any confidence.
            if e < 0.35:
                assign[blob] = i
        return assign, ""

    def _fill(self, X: np.ndarray, known: np.ndarray, pred: np.ndarray | None) -> np.ndarray:
        """``X`` with its unknown rows estimated (see the module docstring)."""
        if np.all(known) or not np.any(known):
            return X if np.any(known) or pred is None else pred.copy()
        idx = np.arange(len(X))
        k = np.flatnonzero(known)
        out = X.copy()
        unknown = ~known
        if pred is not None:
            # The prediction, corrected by the residuals of the nearest known markers on each
            # side (interpolated by index): a still cable keeps its last estimate.
            res = X[k] - pred[k]
            for c in range(2):
                out[unknown, c] = pred[unknown, c] + np.interp(idx[unknown], k, res[:, c])
        else:
            for c in range(2):
                out[unknown, c] = np.interp(idx[unknown], k, X[k, c])
        return out


def _spanning_tree(nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Prim's minimum spanning tree: each node's parent (-1 for node 0) and edge length."""
    m = len(nodes)
    dist = np.linalg.norm(nodes[:, None, :] - nodes[None, :, :], axis=2)
    parent = np.full(m, -1)
    weight = np.zeros(m)
    in_tree = np.zeros(m, dtype=bool)
    in_tree[0] = True
    best = dist[0].copy()
    via = np.zeros(m, dtype=int)
    for _ in range(m - 1):
        cand = np.where(in_tree, np.inf, best)
        j = int(np.argmin(cand))
        in_tree[j] = True
        parent[j], weight[j] = via[j], best[j]
        closer = dist[j] < best
        best = np.where(closer, dist[j], best)
        via = np.where(closer, j, via)
    return parent, weight


def _adjacency(parent: np.ndarray, weight: np.ndarray, max_edge: float) -> list[list[tuple[int, float]]]:
    """Neighbour lists of the tree with edges longer than ``max_edge`` cut."""
    adj: list[list[tuple[int, float]]] = [[] for _ in parent]
    for j, (p, w) in enumerate(zip(parent, weight, strict=True)):
        if p >= 0 and w <= max_edge:
            adj[j].append((int(p), float(w)))
            adj[int(p)].append((j, float(w)))
    return adj


def _distances(adj: list[list[tuple[int, float]]], start: int) -> tuple[np.ndarray, np.ndarray]:
    """Path lengths from ``start`` through the tree (inf where unreachable) and predecessors."""
    dist = np.full(len(adj), np.inf)
    prev = np.full(len(adj), -1)
    dist[start] = 0.0
    stack = [start]
    while stack:
        u = stack.pop()
        for v, w in adj[u]:
            if not np.isfinite(dist[v]):
                dist[v] = dist[u] + w
                prev[v] = u
                stack.append(v)
    return dist, prev


def _walk(prev: np.ndarray, end: int) -> np.ndarray:
    path = [end]
    while prev[path[-1]] >= 0:
        path.append(int(prev[path[-1]]))
    return np.array(path[::-1])


def _tree_path(adj: list[list[tuple[int, float]]], a: int, b: int) -> np.ndarray | None:
    """The nodes from ``a`` to ``b`` through the tree, or ``None`` if they are not connected."""
    dist, prev = _distances(adj, a)
    return _walk(prev, b) if np.isfinite(dist[b]) else None


def _longest_path(adj: list[list[tuple[int, float]]]) -> np.ndarray:
    """The longest path of the largest connected tree (a tree's diameter: two sweeps)."""
    best: np.ndarray | None = None
    seen = np.zeros(len(adj), dtype=bool)
    for start in range(len(adj)):
        if seen[start]:
            continue
        dist, _ = _distances(adj, start)
        reach = np.isfinite(dist)
        seen |= reach
        far = int(np.argmax(np.where(reach, dist, -1.0)))
        dist2, prev2 = _distances(adj, far)
        other = int(np.argmax(np.where(np.isfinite(dist2), dist2, -1.0)))
        path = _walk(prev2, other)
        if best is None or len(path) > len(best):
            best = path
    assert best is not None
    return best
