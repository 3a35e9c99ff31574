"""Foreground mask from a Mixture-of-Gaussians background model (paper Sec. II.C; Zivkovic &
van der Heijden, Pattern Recogn. Lett. 27(7), 2006), through OpenCV's MOG2.

A low learning rate keeps a slowly moving or briefly still person in the foreground (the paper:
"a low learning rate ... to capture slow movements"). The first ``warmup_frames`` frames learn at
``1 / (k + 1)`` so the model starts as the running mean of the opening frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.vision.base import VisionInputError


@dataclass(frozen=True)
class BackgroundParams:
    """learning_rate: MOG2's alpha per frame after warm-up (0.001: a pixel takes ~1000 frames,
    40 s at 25 fps, to become background). var_threshold: squared Mahalanobis distance to count
    as background (MOG2's default 16). history: MOG2 history length, frames. detect_shadows:
    let MOG2 find shadows and count them as background (off by default: it costs 4x, measured
    124 against 35 ms on a loaded core at 720x576; a shadow in the mask only widens the
    trackers' soft foreground prior). downscale: the model runs on the frame shrunk by this
    factor (area-averaged) and the mask is scaled back (nearest), 4x cheaper at 2. open_px:
    side of the morphological opening, at the model's resolution, that removes speckle (0:
    none). warmup_frames: frames learnt at 1/(k+1)."""

    learning_rate: float = 0.001
    var_threshold: float = 16.0
    history: int = 1000
    detect_shadows: bool = False
    downscale: int = 2
    open_px: int = 3
    warmup_frames: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.learning_rate <= 1:
            raise VisionInputError(f"learning_rate must be in [0, 1], got {self.learning_rate}")
        if self.var_threshold <= 0 or self.history < 1 or self.open_px < 0 or \
                self.warmup_frames < 0 or self.downscale < 1:
            raise VisionInputError(f"bad background parameters {self}")


class BackgroundModel:
    """``BackgroundModel(params).apply(frame) -> mask`` (uint8, 255 foreground, 0 background)."""

    def __init__(self, params: BackgroundParams | None = None) -> None:
        self.params = params if params is not None else BackgroundParams()
        p = self.params
        self._mog = cv2.createBackgroundSubtractorMOG2(p.history, p.var_threshold,
                                                       p.detect_shadows)
        self._kernel = (cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (p.open_px, p.open_px))
                        if p.open_px > 1 else None)
        self._count = 0

    def apply(self, frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """Update the model with ``frame`` (HxW or HxWx3 uint8) and return its foreground mask.

        Raises:
            VisionInputError: not a uint8 image.
        """
        if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim not in (2, 3):
            raise VisionInputError("frame must be an HxW or HxWx3 uint8 image")
        p = self.params
        rate = 1.0 / (self._count + 1) if self._count < p.warmup_frames else p.learning_rate
        if self._count == 0:
            rate = 1.0  # the first frame initialises the model whatever the rate
        self._count += 1
        small: NDArray[np.uint8] = frame
        if p.downscale > 1:
            size = (max(1, frame.shape[1] // p.downscale), max(1, frame.shape[0] // p.downscale))
            small = np.asarray(cv2.resize(frame, size, interpolation=cv2.INTER_AREA), np.uint8)
        raw = self._mog.apply(small, learningRate=rate)
        mask = np.where(raw == 255, np.uint8(255), np.uint8(0))
        if self._kernel is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)
        if p.downscale > 1:
            mask = cv2.resize(mask, (frame.shape[1], frame.shape[0]),
                              interpolation=cv2.INTER_NEAREST)
        return np.asarray(mask, np.uint8)
