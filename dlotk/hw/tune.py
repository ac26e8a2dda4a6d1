"""Fitting the marker tracker's colour ranges and blob filters to a camera: ``dlotk rig check --tune-markers``.

The tracker's defaults are tuned on rendered red markers; a real camera under a real lamp
sees other colours, and another cable may carry markers of another colour altogether. The
fit starts from nothing but the number of markers (``TrackerConfig.n_markers``) and a few
frames in which all of them are visible, and uses what is known about them: the markers are
``n`` compact blobs of one hue, more saturated than what surrounds them, and all of a size.

1. **Hues to try**: the peaks of the hue histogram of the saturated pixels (circular: red
   wraps round hue 0), each with a few band widths.
2. **A band's saturation plateau**: for each candidate band, the saturation thresholds at
   which every frame holds exactly ``n`` compact blobs (the opening and connected components
   of :class:`~dlotk.hw.tracker.MarkerTracker`, loose shape filters). Too low a threshold
   lets the background in (more blobs, or blobs merged with the cable); too high a one eats
   the markers. The band with the widest plateau wins, and its threshold is the plateau's
   middle: the largest margin both ways.
3. **Ranges from the markers' own pixels**: the hue band is refitted to the hue spread of
   the pixels of the ``n`` blobs found (a margin each side), the value floor to half their
   darkest (room for a dimmer light), and the saturation plateau is measured again on it.
4. **Blob filters from the blobs' measured areas, fills and aspects**, with margins (a third
   of the smallest area to three times the largest; 0.6 of the lowest fill; 1.6 times the
   largest aspect).
5. **Checked through the tracker itself**: the fitted configuration must find exactly ``n``
   blobs in every frame with :class:`~dlotk.hw.tracker.BlobDetector`, or the fit is
   refused (:class:`MarkerFitError`, one line saying what was found instead).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from dlotk.errors import DlotkError
from dlotk.hw.config import HSVRange, TrackerConfig
from dlotk.hw.tracker import BlobDetector, Blobs, find_blobs, marker_mask, opening_kernel, range_bounds

HUE_BINS = 180
"""OpenCV's hue scale: H in [0, 179]."""

SATURATED = 40
"""Saturation (of 255) below which a pixel's hue is too uncertain to vote in the histogram."""

DARK = 30
"""Value (of 255) below which a pixel's hue is too uncertain to vote, and the lowest value floor fitted."""

HALF_WIDTHS = (4, 7, 11, 16)
"""Half-widths (hue units) of the bands tried around each hue peak."""

S_LADDER = tuple(range(30, 251, 10))
"""Saturation thresholds tried for each band."""

MAX_PEAKS = 8
"""Hue peaks tried, highest first."""

LOOSE_AREA_PX = 3
"""Smallest blob counted while searching (the opening already removes single-pixel speckle)."""

LOOSE_FILL = 0.3
"""Lowest fill counted while searching: a marker merged with a cable is a long, thin blob."""

LOOSE_ASPECT = 2.5
"""Largest aspect counted while searching: a marker is a disc or a ring (1 to 1.5 seen from
above), a stretch of cable between two markers is a bar (3 and more on the twin)."""

AREA_SPREAD = 3.0
"""The markers are all of a size: a setting whose blobs in a frame differ from their median
area by more than this factor (a hand, a patch of table) has not found the markers."""

HUE_MARGIN = 4
"""Hue units added each side of the markers' measured hue spread."""

AREA_MARGIN = (1 / 3, 3.0)
"""The area filter as factors of the smallest and the largest blob measured."""

FILL_MARGIN = 0.6
"""The fill filter as a factor of the lowest fill measured."""

ASPECT_MARGIN = 1.6
"""The aspect filter as a factor of the largest aspect measured."""


class MarkerFitError(DlotkError):
    """No colour range and blob filter find the markers in every frame (the message says what was found)."""


@dataclass(frozen=True)
class Candidate:
    """One HSV setting the search tried, and what it found.

    Attributes:
        hue: ``(low, high)`` hue band (inclusive; ``low > high`` wraps round 0).
        s_min: Saturation floor.
        v_min: Value floor.
        counts: Compact blobs of a size (:data:`AREA_SPREAD`) found per frame, up to the
            first frame without ``n`` of them and nothing else.
    """

    hue: tuple[int, int]
    s_min: int
    v_min: int
    counts: tuple[int, ...]


@dataclass(frozen=True)
class MarkerFit:
    """The fitted tracker settings and what they rest on.

    Attributes:
        tracker: The starting configuration with the fitted ``hsv_ranges``, ``min_area_px``,
            ``max_area_px``, ``min_fill`` and ``max_aspect`` (everything else unchanged).
        hue: The fitted hue band ``(low, high)`` (``low > high`` wraps round 0).
        s_min: The fitted saturation floor.
        s_plateau: The saturation floors that find every marker in every frame, ``(lo, hi)``.
        v_min: The fitted value floor.
        areas: ``(frames, n)`` area of each blob found with the fitted settings (px).
        fills: ``(frames, n)`` their fills.
        aspects: ``(frames, n)`` their aspects.
        tried: How many settings the search tried.
    """

    tracker: TrackerConfig
    hue: tuple[int, int]
    s_min: int
    s_plateau: tuple[int, int]
    v_min: int
    areas: np.ndarray
    fills: np.ndarray
    aspects: np.ndarray
    tried: int

    def summary(self) -> str:
        """One line: the hue band, the floors and the blob sizes."""
        lo, hi = self.hue
        return (
            f"hue {lo}-{hi}, S >= {self.s_min} (plateau {self.s_plateau[0]}-{self.s_plateau[1]}), "
            f"V >= {self.v_min}; blobs {np.min(self.areas):.0f}-{np.max(self.areas):.0f} px, "
            f"fill >= {np.min(self.fills):.2f}, aspect <= {np.max(self.aspects):.2f}"
        )


def hue_ranges(hue: tuple[int, int], s_min: int, v_min: int) -> tuple[HSVRange, ...]:
    """OpenCV ranges of a hue band (two when it wraps round 0) above the floors."""
    lo, hi = hue
    if lo <= hi:
        return (((lo, s_min, v_min), (hi, 255, 255)),)
    return (((0, s_min, v_min), (hi, 255, 255)), ((lo, s_min, v_min), (HUE_BINS - 1, 255, 255)))


def _band(centre: int, half: int) -> tuple[int, int]:
    if 2 * half + 1 >= HUE_BINS:
        return 0, HUE_BINS - 1
    return (centre - half) % HUE_BINS, (centre + half) % HUE_BINS


def _hue_peaks(hsvs: Sequence[np.ndarray], min_pixels: int) -> list[int]:
    """Hue peaks of the saturated pixels, highest first (circular smoothing over 5 bins)."""
    hist = np.zeros(HUE_BINS)
    for hsv in hsvs:
        h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
        hist += np.bincount(h[(s >= SATURATED) & (v >= DARK)].ravel(), minlength=HUE_BINS)[:HUE_BINS]
    smooth = np.sum([np.roll(hist, k) for k in range(-2, 3)], axis=0) / 5.0
    left, right = np.roll(smooth, 1), np.roll(smooth, -1)
    peaks = np.flatnonzero((smooth >= left) & (smooth > right) & (smooth >= min_pixels))
    return [int(p) for p in peaks[np.argsort(-smooth[peaks])][:MAX_PEAKS]]


class _Search:
    """Counts compact blobs per frame for HSV settings (the tracker's own mask and components)."""

    def __init__(self, hsvs: Sequence[np.ndarray], n: int, kernel_px: int) -> None:
        self.hsvs = hsvs
        self.n = n
        self.kernel = opening_kernel(kernel_px)
        self.tried = 0
        self.best: Candidate | None = None

    def blobs(self, ranges: tuple[HSVRange, ...], hsv: np.ndarray) -> Blobs:
        lows, highs = range_bounds(ranges)
        blobs = find_blobs(marker_mask(hsv, lows, highs, self.kernel))
        compact = (blobs.area >= LOOSE_AREA_PX) & (blobs.fill >= LOOSE_FILL) & (blobs.aspect <= LOOSE_ASPECT)
        return blobs.subset(compact)

    def exact(self, hue: tuple[int, int], s_min: int, v_min: int) -> bool:
        """Whether every frame holds exactly ``n`` compact blobs of a size (stops at the first that does not)."""
        self.tried += 1
        ranges = hue_ranges(hue, s_min, v_min)
        counts = []
        ok = True
        for hsv in self.hsvs:
            area = self.blobs(ranges, hsv).area
            median = float(np.median(area)) if len(area) else 0.0
            alike = int(np.count_nonzero((area <= AREA_SPREAD * median) & (area >= median / AREA_SPREAD)))
            counts.append(alike)
            if len(area) != self.n or alike != self.n:
                ok = False
                break
        cand = Candidate(hue, s_min, v_min, tuple(counts))
        if self.best is None or _closeness(cand, self.n) < _closeness(self.best, self.n):
            self.best = cand
        return ok

    def plateau(self, hue: tuple[int, int], v_min: int) -> tuple[int, int] | None:
        """The longest run of saturation floors on :data:`S_LADDER` that find ``n`` blobs everywhere."""
        ok = [self.exact(hue, s, v_min) for s in S_LADDER]
        best: tuple[int, int] | None = None
        start = None
        for i, good in enumerate([*ok, False]):
            if good and start is None:
                start = i
            elif not good and start is not None:
                if best is None or i - start > best[1] - best[0] + 1:
                    best = (start, i - 1)
                start = None
        return None if best is None else (S_LADDER[best[0]], S_LADDER[best[1]])


def _closeness(c: Candidate, n: int) -> tuple[int, int]:
    """Sort key of the nearest miss: frames passed (more is better), then how far the count was."""
    return (-sum(k == n for k in c.counts), abs(c.counts[-1] - n) if c.counts else n)


def _middle(plateau: tuple[int, int]) -> int:
    return round((plateau[0] + plateau[1]) / 2)


def _pixels(hsv: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return hsv[mask > 0].reshape(-1, 3)


def _spread(hues: np.ndarray, centre: int) -> tuple[int, int]:
    """The hue band ``(low, high)`` holding 99 % of ``hues`` (circular, measured around ``centre``)."""
    offset = (hues.astype(np.int64) - centre + HUE_BINS // 2) % HUE_BINS - HUE_BINS // 2
    lo, hi = np.percentile(offset, [0.5, 99.5])
    return _band_of(centre + math.floor(lo) - HUE_MARGIN, centre + math.ceil(hi) + HUE_MARGIN)


def _band_of(lo: int, hi: int) -> tuple[int, int]:
    if hi - lo + 1 >= HUE_BINS:
        return 0, HUE_BINS - 1
    return lo % HUE_BINS, hi % HUE_BINS


def fit_markers(images: Sequence[np.ndarray], start: TrackerConfig) -> MarkerFit:
    """Fit the colour ranges and blob filters that find ``start.n_markers`` blobs in every image.

    Only ``start.n_markers`` and ``start.kernel_px`` are used from ``start`` (its colour
    ranges and filters may be anything, wrong ones included); the rest is kept in the result.

    Args:
        images: BGR uint8 frames in which every marker is visible (a few are enough).
        start: The tracker's current settings.

    Raises:
        MarkerFitError: No images, images that are not BGR uint8, or no setting that finds
            exactly ``n_markers`` blobs in every image (the message gives the nearest miss).
    """
    if not images:
        raise MarkerFitError("tune-markers needs at least one frame")
    for img in images:
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise MarkerFitError(
                f"tune-markers needs (H, W, 3) uint8 BGR frames, got {img.shape} {img.dtype}"
            )
    n = start.n_markers
    hsvs = [cv2.cvtColor(img, cv2.COLOR_BGR2HSV) for img in images]
    search = _Search(hsvs, n, start.kernel_px)
    # A hue must have at least a few pixels per marker in every frame to be the markers'.
    peaks = _hue_peaks(hsvs, min_pixels=2 * n * len(hsvs))
    found: list[tuple[int, tuple[int, int], tuple[int, int]]] = []  # (plateau width, band, plateau)
    for centre in peaks:
        for half in HALF_WIDTHS:
            band = _band(centre, half)
            plateau = search.plateau(band, DARK)
            if plateau is not None:
                found.append((plateau[1] - plateau[0], band, plateau))
    if not found:
        raise MarkerFitError(_no_fit_message(search, n, len(hsvs), peaks))
    _, band, plateau = max(found, key=lambda f: f[0])
    # Refit the band to the markers' own pixels at the plateau's middle, then measure again.
    s_min = _middle(plateau)
    ranges = hue_ranges(band, s_min, DARK)
    lows, highs = range_bounds(ranges)
    pixels = np.concatenate([_pixels(hsv, marker_mask(hsv, lows, highs, None)) for hsv in hsvs])
    centre = _band_centre(band)
    hue = _spread(pixels[:, 0], centre)
    v_min = max(DARK, int(np.percentile(pixels[:, 2], 1) // 2))
    refit = search.plateau(hue, v_min)
    if refit is None:  # the refitted band lets something in: keep what the search found
        hue, v_min, refit = band, DARK, plateau
    s_min = _middle(refit)
    return _with_filters(start, images, hsvs, hue, s_min, refit, v_min, search)


def _band_centre(band: tuple[int, int]) -> int:
    lo, hi = band
    width = (hi - lo) % HUE_BINS
    return (lo + width // 2) % HUE_BINS


def _with_filters(
    start: TrackerConfig,
    images: Sequence[np.ndarray],
    hsvs: Sequence[np.ndarray],
    hue: tuple[int, int],
    s_min: int,
    plateau: tuple[int, int],
    v_min: int,
    search: _Search,
) -> MarkerFit:
    """The fit with blob filters from the blobs measured at ``hue``, ``s_min``, ``v_min``, checked."""
    n = start.n_markers
    ranges = hue_ranges(hue, s_min, v_min)
    found = [search.blobs(ranges, hsv) for hsv in hsvs]
    areas = np.stack([b.area for b in found])
    fills = np.stack([b.fill for b in found])
    aspects = np.stack([b.aspect for b in found])
    min_area = max(1, math.floor(AREA_MARGIN[0] * float(np.min(areas))))
    tracker = replace(
        start,
        hsv_ranges=ranges,
        min_area_px=min_area,
        max_area_px=max(min_area, math.ceil(AREA_MARGIN[1] * float(np.max(areas)))),
        min_fill=round(max(0.05, FILL_MARGIN * float(np.min(fills))), 2),
        max_aspect=round(min(100.0, max(2.0, ASPECT_MARGIN * float(np.max(aspects)))), 1),
    )
    # The tracker's own detection, filters and all, must agree with the search.
    detector = BlobDetector(tracker)
    counts = [len(detector.detect_blobs(img)) for img in images]
    if any(c != n for c in counts):
        raise MarkerFitError(
            f"the fitted settings find {counts} blobs in the frames, not {n} in each; "
            "check that every marker is in view and nothing else of their colour is"
        )
    return MarkerFit(tracker, hue, s_min, plateau, v_min, areas, fills, aspects, search.tried)


def _no_fit_message(search: _Search, n: int, frames: int, peaks: list[int]) -> str:
    if not peaks:
        return (
            f"tune-markers: no saturated colour in the {frames} frame(s) to fit the {n} markers to; "
            "check that the markers are in view, lit and coloured"
        )
    best = search.best
    shown = ""
    if best is not None:
        shown = (
            f"; nearest: {', '.join(map(str, best.counts))} blobs of a size in "
            f"{'frame 1' if len(best.counts) == 1 else f'frames 1-{len(best.counts)}'} "
            f"at hue {best.hue[0]}-{best.hue[1]}, S >= {best.s_min}"
        )
    return (
        f"tune-markers: no colour range finds exactly {n} compact blobs in every one of the {frames} "
        f"frame(s) (hue peaks tried: {', '.join(map(str, peaks))}{shown}); check that all {n} markers "
        "are in view and nothing else of their colour is"
    )
