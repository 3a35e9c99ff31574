"""Foreground mask from a Mixture-of-Gaussians background model (paper Sec. II.C; Zivkovic &
van der Heijden, Pattern Recogn. Lett. 27(7), 2006), through OpenCV's MOG2.

A low learning rate keeps a slowly moving or briefly still person in the foreground (the paper:
"a low learning rate ... to capture slow movements"). The first ``warmup_frames`` frames learn at
``1 / (k + 1)`` so the model starts as the running mean of the opening frames.

Camera gain (``gain_compensation``; off, see below): a ward camera's automatic gain and
exposure drift (the simulated rig's AGC drifts by up to 20% over a run and re-adapts after a lamp
switch) and MOG2, with its slow learning rate, then calls most of the picture foreground for
hundreds of frames. Each frame is therefore scaled by one gain before the model sees it: the
median, over the pixels the previous mask called background, of a running background image
(updated at 5% a frame on those pixels) divided by the frame. The subject is left out (the
previous mask), the median ignores the rest of what moved, and a scene whose brightness changes
evenly gives a ratio of one everywhere. Measured as the pipeline runs it (1/4-size frames; whole
runs; frames with more than 30% foreground without / with): punch_walking 103 / 0 of 386,
v_punch2 107 / 0, wash_self 18 / 0, and 0 on six more of the ten fusion runs of
edge/fusion/README.md; bend_scoop_lift 202 / 110 and alt_bend_scoop_lift 160 / 110 (their lamp
lights the room unevenly, which one gain cannot undo). It is off because the fused error did not
follow: ten-run mean px ours / IMU-only without / with, tracker seed 0 28.0 / 27.1 against
30.4 / 30.4, seed 1 27.2 / 27.3 against 29.8 / 29.3 (better on bend_scoop_lift, 52 -> 34 on seed
0, and punch_walking, 35 -> 26 on seed 1; worse on alt_bend_scoop_lift, 29 -> 66 and 29 -> 56; the
held-out dribble no longer calibrated on seed 0 and went 275 -> 77 px on seed 1): a cleaner mask
changes which trackers lock on where, and over these runs not for the better on average.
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
    gain_compensation: bool = False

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
        self._ref: NDArray[np.float32] | None = None  # running background image (grey)
        self._prev_bg: NDArray[np.bool_] | None = None  # previous mask's background pixels
        self.gain = 1.0  # the last frame's gain estimate (diagnostics)

    # a gain is estimated only from this many background pixels or more (a nearly all-foreground
    # previous mask keeps the last gain), from pixels brighter than _DARK (a ratio of near-black
    # pixels is noise), and kept within _GAIN_RANGE (a camera's AGC moves a few stops at most)
    _MIN_PIXELS = 200
    _DARK = 8.0
    _GAIN_RANGE = (0.25, 4.0)
    _REF_RATE = 0.05

    def _compensate(self, small: NDArray[np.uint8]) -> NDArray[np.uint8]:
        grey = (small.astype(np.float32).mean(axis=2) if small.ndim == 3
                else small.astype(np.float32))
        if self._ref is None or self._ref.shape != grey.shape:
            self._ref = grey
            self.gain = 1.0
            return small
        sel = self._prev_bg if self._prev_bg is not None else np.ones(grey.shape, bool)
        sel = sel & (grey > self._DARK)
        if int(sel.sum()) >= self._MIN_PIXELS:
            self.gain = float(np.clip(np.median(self._ref[sel] / grey[sel]), *self._GAIN_RANGE))
        g = self.gain
        self._ref[sel] += self._REF_RATE * (grey[sel] * g - self._ref[sel])
        if g == 1.0:
            return small
        return np.asarray(np.clip(small.astype(np.float32) * g, 0, 255), np.uint8)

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
        if p.gain_compensation:
            small = self._compensate(small)
        raw = self._mog.apply(small, learningRate=rate)
        mask = np.where(raw == 255, np.uint8(255), np.uint8(0))
        if self._kernel is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)
        if p.gain_compensation:
            self._prev_bg = mask == 0
        if p.downscale > 1:
            mask = cv2.resize(mask, (frame.shape[1], frame.shape[0]),
                              interpolation=cv2.INTER_NEAREST)
        return np.asarray(mask, np.uint8)
