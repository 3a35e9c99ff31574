"""MIL through OpenCV's ``cv2.TrackerMIL`` (Babenko, Yang & Belongie, CVPR 2009): the peer.

OpenCV's MIL learns inside its own ``update``, so ``track`` already changes its appearance
model and ``learn`` is a no-op: the gate cannot keep MIL's old model. MIL searches in a fixed
radius around its last box; a :class:`~edge.vision.base.Prior` and a mask are not used.
The result's template is the box's grey patch resized to 32x32 and the confidence the
normalised cross-correlation of that patch with the previous one (clipped to [0, 1]; 0 when
OpenCV reports a failure).

Determinism (measured): a fresh process given the same seed (``cv2.setRNGSeed`` at ``init``)
repeats OpenCV MIL's run exactly, but a second MIL run inside the same process does not repeat
the first: OpenCV keeps random state that ``setRNGSeed`` does not reset. Our IVT and LSST repeat
within a process too.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.vision.base import (
    Box,
    Prior,
    TrackerStateError,
    TrackResult,
    VisionInputError,
    check_box,
    histogram,
    to_gray_float,
)

TEMPLATE = 32


def _patch(gray: NDArray[np.float32], box: Box) -> NDArray[np.float32]:
    x, y, w, h = box
    m = np.array([[w / TEMPLATE, 0, x + (w / TEMPLATE - 1) / 2],
                  [0, h / TEMPLATE, y + (h / TEMPLATE - 1) / 2]], np.float64)
    out = cv2.warpAffine(
        gray, m, (TEMPLATE, TEMPLATE), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, np.float32)


def _ncc(a: NDArray[np.float32], b: NDArray[np.float32]) -> float:
    a0, b0 = a - a.mean(), b - b.mean()
    den = float(np.sqrt((a0 * a0).sum() * (b0 * b0).sum()))
    return float((a0 * b0).sum() / den) if den > 0 else 0.0


class MilTracker:
    """OpenCV MIL behind the :class:`~edge.vision.base.Tracker` interface."""

    name = "mil"

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self._cv: cv2.Tracker | None = None
        self._box: Box | None = None
        self._last: NDArray[np.float32] | None = None

    def init(self, frame: NDArray[np.uint8], box: Box) -> None:
        b = check_box(box)
        gray = to_gray_float(frame)
        cv2.setRNGSeed(self.seed)
        self._cv = cv2.TrackerMIL.create()
        self._cv.init(_as_bgr(frame), tuple(int(round(v)) for v in b))
        self._box = b
        self._last = _patch(gray, b)

    def relocate(self, box: Box) -> None:
        raise TrackerStateError("OpenCV MIL cannot be moved without re-learning; call init()")

    def track(self, frame: NDArray[np.uint8], prior: Prior | None = None,
              mask: NDArray[np.uint8] | None = None) -> TrackResult:
        if self._cv is None or self._box is None or self._last is None:
            raise TrackerStateError("mil: call init(frame, box) first")
        gray = to_gray_float(frame)
        ok, rect = self._cv.update(_as_bgr(frame))
        if ok:
            self._box = tuple(float(v) for v in rect)  # type: ignore[assignment]
        assert self._box is not None
        patch = _patch(gray, self._box)
        conf = max(0.0, _ncc(patch, self._last)) if ok else 0.0
        self._last = patch
        x, y, w, h = self._box
        return TrackResult(box=self._box, center=(x + w / 2, y + h / 2), confidence=conf,
                           template=patch, histogram=histogram(patch), tracker=self.name)

    def learn(self, frame: NDArray[np.uint8], result: TrackResult) -> None:
        """No-op: OpenCV MIL learned already inside ``track``."""

    def update(self, frame: NDArray[np.uint8], prior: Prior | None = None,
               mask: NDArray[np.uint8] | None = None) -> TrackResult:
        return self.track(frame, prior, mask)

    @property
    def appearance(self) -> NDArray[np.float32]:
        if self._last is None:
            raise TrackerStateError("mil: call init(frame, box) first")
        return self._last


def _as_bgr(frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
    if frame.dtype != np.uint8:
        raise VisionInputError("OpenCV MIL needs a uint8 frame (HxW grey or HxWx3 BGR)")
    if frame.ndim == 2:
        return np.asarray(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR), np.uint8)
    if frame.ndim == 3 and frame.shape[2] == 3:
        return frame
    raise VisionInputError(f"frame shape {frame.shape} is neither HxW nor HxWx3")
