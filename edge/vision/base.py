"""The tracker interface shared by every tracker, its value types and the appearance histogram.

See the package docstring (:mod:`edge.vision`) for how the pieces fit together.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray

#: A box ``(x, y, w, h)`` in float pixels: ``(x, y)`` the top-left corner, 0-based OpenCV image
#: coordinates (pixel centres at integers); the centre is ``(x + w/2, y + h/2)``.
Box = tuple[float, float, float, float]

#: Number of intensity bins of the template histogram (paper Eq. 2).
HIST_BINS = 32


class VisionError(Exception):
    """Root of the vision layer's exceptions."""


class TrackerStateError(VisionError):
    """A tracker was used before ``init`` or given a result from another tracker."""


class VisionInputError(VisionError, ValueError):
    """A frame, box, mask or prior that the vision layer cannot use (the message says why)."""


@dataclass(frozen=True)
class Prior:
    """A predicted target centre with an isotropic 1-sigma uncertainty, both in pixels.

    The trackers draw part of their particles from ``N(center_xy, sigma_px^2)`` (the IMU
    prediction in the fusion loop), which focuses the search where the body part should be.
    """

    center_xy: tuple[float, float]
    sigma_px: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.center_xy[0]) and np.isfinite(self.center_xy[1])):
            raise VisionInputError(f"prior centre must be finite, got {self.center_xy}")
        if not (np.isfinite(self.sigma_px) and self.sigma_px > 0):
            raise VisionInputError(f"prior sigma_px must be > 0, got {self.sigma_px}")


@dataclass(frozen=True, eq=False)
class TrackResult:
    """What one search step found.

    box: ``(x, y, w, h)`` float pixels. center: ``(cx, cy)`` pixels. confidence: in [0, 1]
    (1 = the appearance model explains the patch perfectly). template: the appearance patch at the
    box, float32 grey in [0, 1], ``template_size`` (32x32 by default). histogram: float32,
    :data:`HIST_BINS` bins of ``template``, summing to 1 (paper Eq. 2 compares these).
    occlusion: fraction of template pixels the tracker judged occluded (LSST; 0 for others).
    state: the tracker's own pose parameters of the estimate (IVT/LSST: affine
    ``[cx, cy, scale, theta, aspect, skew]``), used by ``learn``.
    sample: the vector ``learn`` would add to the appearance model (LSST: occluded pixels replaced
    by the reconstruction), flattened float32; ``None`` where the tracker learns internally (MIL).
    """

    box: Box
    center: tuple[float, float]
    confidence: float
    template: NDArray[np.float32]
    histogram: NDArray[np.float32]
    occlusion: float = 0.0
    state: tuple[float, ...] = ()
    sample: NDArray[np.float32] | None = field(default=None, repr=False)
    tracker: str = ""


@runtime_checkable
class Tracker(Protocol):
    """The protocol every tracker follows (IVT, LSST, MIL)."""

    name: str

    def init(self, frame: NDArray[np.uint8], box: Box) -> None:
        """Start tracking ``box`` in ``frame``; resets the random generator to the seed."""
        ...

    def track(self, frame: NDArray[np.uint8], prior: Prior | None = None,
              mask: NDArray[np.uint8] | None = None) -> TrackResult:
        """Search the frame; moves the motion state but leaves the appearance model alone."""
        ...

    def learn(self, frame: NDArray[np.uint8], result: TrackResult) -> None:
        """Add ``result`` (from the last ``track``) to the appearance model."""
        ...

    def update(self, frame: NDArray[np.uint8], prior: Prior | None = None,
               mask: NDArray[np.uint8] | None = None) -> TrackResult:
        """``track`` then ``learn``."""
        ...

    def relocate(self, box: Box) -> None:
        """Move the motion state to ``box`` (e.g. to the fused position) keeping the appearance."""
        ...

    @property
    def appearance(self) -> NDArray[np.float32]:
        """The appearance model's current template (float32 grey [0, 1]), e.g. the PCA mean."""
        ...


def check_box(box: Box) -> Box:
    """Validate a box and return it as floats.

    Raises:
        VisionInputError: not four finite numbers with positive width and height.
    """
    try:
        x, y, w, h = (float(v) for v in box)
    except (TypeError, ValueError) as exc:
        raise VisionInputError(f"box must be (x, y, w, h), got {box!r}") from exc
    if not all(np.isfinite(v) for v in (x, y, w, h)) or w <= 1 or h <= 1:
        raise VisionInputError(f"box must be finite with w, h > 1 px, got {box!r}")
    return (x, y, w, h)


def to_gray_float(frame: NDArray[np.uint8] | NDArray[np.float32]) -> NDArray[np.float32]:
    """A BGR or grey uint8 frame as float32 grey in [0, 1]; an HxW float32 frame is taken as
    already converted (so six trackers on one frame can share one conversion).

    Raises:
        VisionInputError: not an HxW or HxWx3 uint8 image, nor an HxW float32 one.
    """
    if isinstance(frame, np.ndarray) and frame.dtype == np.float32 and frame.ndim == 2:
        return np.asarray(frame, np.float32)
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
        raise VisionInputError("frame must be a uint8 numpy image (HxW grey or HxWx3 BGR)")
    if frame.ndim == 3 and frame.shape[2] == 3:
        gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    elif frame.ndim == 2:
        gray = frame
    else:
        raise VisionInputError(f"frame shape {frame.shape} is neither HxW nor HxWx3")
    out: NDArray[np.float32] = gray.astype(np.float32) * np.float32(1.0 / 255.0)
    return out


def histogram(template: NDArray[np.floating], bins: int = HIST_BINS) -> NDArray[np.float32]:
    """Grey-level histogram of a float template in [0, 1], normalised to sum 1 (float32)."""
    t = np.ascontiguousarray(template, dtype=np.float32)
    h = cv2.calcHist([t], [0], None, [bins], [0.0, 1.0 + 1e-6]).ravel()
    s = float(h.sum())
    out: NDArray[np.float32] = (h / s if s > 0 else h).astype(np.float32)
    return out


def compare_histograms(h_new: NDArray[np.float32], h_old: NDArray[np.float32]) -> float:
    """Paper Eq. 2: ``sum_I (H1(I) - H2(I))^2 / H1(I)`` with H1 the new template's histogram.

    This is exactly OpenCV's ``HISTCMP_CHISQR`` (bins where H1 is 0 are skipped). 0 when equal,
    growing as the templates differ.
    """
    return float(cv2.compareHist(np.asarray(h_new, np.float32), np.asarray(h_old, np.float32),
                                 cv2.HISTCMP_CHISQR))


def box_from_center(cx: float, cy: float, w: float, h: float) -> Box:
    return (cx - w / 2.0, cy - h / 2.0, w, h)


class MaskIntegral:
    """A foreground mask's integral image (pixels with mask > 0 counted), made once per frame
    and passed wherever a tracker takes ``mask``, so several trackers on one frame share it
    (each would otherwise build its own: ~0.6 ms for 720x576 here). ``shape`` and ``ndim``
    are the mask's, as the trackers' checks read them.

    Raises:
        VisionInputError: mask not 2-D.
    """

    __slots__ = ("ii", "shape")
    ndim = 2

    def __init__(self, mask: NDArray[np.uint8]) -> None:
        if mask.ndim != 2:
            raise VisionInputError(f"mask must be HxW, got shape {mask.shape}")
        self.shape: tuple[int, int] = (int(mask.shape[0]), int(mask.shape[1]))
        #: (H + 1, W + 1) float64
        self.ii: NDArray[np.float64] = cv2.integral(
            (mask > 0).astype(np.uint8), sdepth=cv2.CV_32S).astype(np.float64)


def foreground_fraction(mask: NDArray[np.uint8] | MaskIntegral,
                        boxes: NDArray[np.float64]) -> NDArray[np.float64]:
    """Fraction of foreground pixels (mask > 0) inside each of N boxes ``(x, y, w, h)``.

    Vectorised with one integral image (``mask`` may be a :class:`MaskIntegral` made
    already); boxes are clipped to the image (an empty box gives 0).

    Raises:
        VisionInputError: mask not 2-D.
    """
    if not isinstance(mask, MaskIntegral):
        mask = MaskIntegral(mask)
    hgt, wid = mask.shape
    ii = mask.ii
    x0 = np.clip(np.round(boxes[:, 0]), 0, wid).astype(np.intp)
    y0 = np.clip(np.round(boxes[:, 1]), 0, hgt).astype(np.intp)
    x1 = np.clip(np.round(boxes[:, 0] + boxes[:, 2]), 0, wid).astype(np.intp)
    y1 = np.clip(np.round(boxes[:, 1] + boxes[:, 3]), 0, hgt).astype(np.intp)
    area = (x1 - x0) * (y1 - y0)
    s = ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0]
    out: NDArray[np.float64] = np.where(area > 0, s / np.maximum(area, 1), 0.0)
    return out


def appearance_change(tracker: Tracker, result: TrackResult) -> float:
    """Paper Eq. 2 between a new result's template and the tracker's current appearance model
    (``compare_histograms(result.histogram, histogram(tracker.appearance))``): the gate's first
    condition compares this with its appearanceThreshold."""
    return compare_histograms(result.histogram, histogram(tracker.appearance))
