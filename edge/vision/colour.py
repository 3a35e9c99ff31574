"""The subject's own colours: where the body is, without the trackers (session 6).

The trackers see grey levels only, and the MOG2 mask fades where the subject stands still (it is
learnt into the background) and floods when the lamp or the camera's gain changes, so neither can
re-find a body the fused estimate has lost. The subject's clothes and skin do not change during a
session: a colour model learnt once at the start says where the body is on any later frame. A
hue-saturation histogram (pixel counts) of the first frame's body (the six first-frame boxes'
centres joined by thick links, and a torso below the shoulders) against one of the pixels well
away from it (``bg_margin`` shoulder widths), the share ``n_body / (n_body + n_room)`` of each
colour's pixels that are the body's, back-projected on a frame and thresholded (histogram
back-projection, Swain & Ballard, IJCV 7(1), 1991, with the room's histogram as the
alternative). Counts rather than densities: the body's small area is then the prior, so a colour
the room has more of than the shirt is called room (with densities the rig's window, lit bluish
by the lamp, was called body). Hue and saturation, not brightness: the lamp and the gain change
the brightness of both.

On the simulated rig (first frame from the truth, the mask looked at on ``bend_scoop_lift``,
its held-out variant and ``punch_walking``, frames 0-380): the shirt, sleeves and trousers on
every frame, not the passing nurse (another shirt), the lamp's changes or the furniture (a few
speckles on a window). Two uses: :mod:`edge.fusion.silhouette` (re-finding a locked-out body)
and the check of accepted parts (``on_body_widths``, :meth:`ColourModel.off_body_px`): a tracker
answer the paper's gate accepted is still not used when no pixel of the subject's colours lies
within 0.15 projected shoulder widths of it (a tracker that slid onto the floor or a wall).
Handing it to the trackers as their foreground prior (``combine`` "or" / "replace") was worse
(ten runs, seeds 0 / 1, ours px 36.9 / 34.2 against 28.0 / 27.2): a part box inside the shirt
gets a higher foreground share than one on the shoulder's edge, so the boxes were pulled inwards.

``relearn_every`` (0: never, the default): re-learn the room's histogram every so many frames
from the pixels away from the current estimate. Off because an estimate that is off then teaches
the room the subject's colours (the frames above needed none).

``ColourModel(params).learn(image, points)`` on the first frame (``points`` (6, 2): the part
centres), ``.relearn(image, points)``, ``.mask(image) -> uint8`` (full size, 255 = the subject's
colours), ``.probability(image)`` (downscaled), ``.off_body_px(image, points, max_px)``.
Raises :class:`ColourError` for bad parameters or input. Cost here: ~1.2 ms a mask at 720x576
(run at half size), ~0.1 ms for six ``off_body_px`` windows.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]

#: (a, b) pairs of the six tracked parts (LS LE LH RS RE RH) drawn as the body's limbs
_LINKS = ((0, 1), (1, 2), (3, 4), (4, 5), (0, 3))


class ColourError(ValueError):
    """A bad colour-model parameter or input (the message says which)."""


@dataclass(frozen=True)
class ColourParams:
    """Histogram bins (hue, saturation), the body probability above which a pixel is called the
    subject's, the downscale the model runs at, the drawn body (link width and torso length in
    projected shoulder widths), the margin (shoulder widths) kept clear of the body when the
    background is learnt, and how often (frames) and how fast the background is re-learnt.
    ``on_body_widths``: refuse a part the gate accepted when its tracker's answer is farther
    than this many projected shoulder widths from the nearest pixel of the subject's colours
    (None: off). A part that is not on those colours on the first frame itself (bare forearms
    in a room of skin-like walls: the hand) is never checked (``FusionPipeline.on_body_parts``).
    ``combine``: what the trackers get as their foreground prior: "none" (the MOG2 mask, the
    default; the colour mask is then made only for a silhouette check), "or" (MOG2 or colour)
    or "replace" (colour alone)."""

    bins_h: int = 30
    bins_s: int = 32
    threshold: float = 0.7
    downscale: int = 2
    link_width: float = 0.3
    torso_length: float = 1.3
    bg_margin: float = 1.0
    relearn_every: int = 0
    relearn_rate: float = 0.3
    combine: str = "none"
    on_body_widths: float | None = 0.15

    def __post_init__(self) -> None:
        if self.bins_h < 2 or self.bins_s < 2:
            raise ColourError("bins_h and bins_s must be >= 2")
        if not 0.0 < self.threshold < 1.0:
            raise ColourError(f"threshold must be in (0, 1), got {self.threshold}")
        if self.downscale < 1:
            raise ColourError("downscale must be >= 1")
        if self.relearn_every < 0:
            raise ColourError("relearn_every must be >= 0 (0: never)")
        if not 0.0 <= self.relearn_rate <= 1.0:
            raise ColourError(f"relearn_rate must be in [0, 1], got {self.relearn_rate}")
        if self.on_body_widths is not None and not (self.on_body_widths > 0
                                                     and np.isfinite(self.on_body_widths)):
            raise ColourError(f"on_body_widths must be positive or None, got "
                              f"{self.on_body_widths}")
        if self.combine not in ("or", "replace", "none"):
            raise ColourError(f"combine must be 'or', 'replace' or 'none', got {self.combine!r}")


def body_region(points: F64, shape: tuple[int, int], params: ColourParams,
                margin_widths: float = 0.0) -> U8:
    """The drawn body (uint8, 255 inside) of the six part centres ``points`` (6, 2) on an image
    of ``shape`` (h, w), grown by ``margin_widths`` projected shoulder widths."""
    p = np.asarray(points, dtype=np.float64)
    if p.shape != (6, 2) or not np.all(np.isfinite(p)):
        raise ColourError(f"points must be six finite (u, v) pairs, got shape {p.shape}")
    m = np.zeros(shape, np.uint8)
    sw = max(float(np.linalg.norm(p[0] - p[3])), 4.0)
    t = max(int(round((params.link_width + 2 * margin_widths) * sw)), 2)
    ip = np.round(p).astype(np.int32)
    for a, b in _LINKS:
        cv2.line(m, (int(ip[a, 0]), int(ip[a, 1])), (int(ip[b, 0]), int(ip[b, 1])), 255, t)
    down = np.array([0.0, params.torso_length * sw])
    quad = np.round(np.array([p[0], p[3], p[3] + down, p[0] + down])).astype(np.int32)
    cv2.fillConvexPoly(m, quad, 255)
    if margin_widths > 0:
        k = max(int(round(margin_widths * sw)) | 1, 3)
        m = np.asarray(cv2.dilate(m, np.ones((k, k), np.uint8)), np.uint8)
    return m


class ColourModel:
    """The subject's colours against the room's (see the module docstring)."""

    def __init__(self, params: ColourParams | None = None) -> None:
        self.params = params or ColourParams()
        self._fg: NDArray[np.float32] | None = None
        self._bg: NDArray[np.float32] | None = None
        self._lut: NDArray[np.float32] | None = None
        self._lut255: NDArray[np.float32] | None = None
        self._thr255 = float(np.floor(self.params.threshold * 255.0))

    @property
    def ready(self) -> bool:
        return self._lut is not None

    @staticmethod
    def _bgr(image: U8) -> U8:
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ColourError(f"the colour model needs a BGR uint8 frame, got {img.dtype} "
                              f"{img.shape}")
        return img

    def _hsv(self, image: U8) -> U8:
        img = self._bgr(image)
        k = self.params.downscale
        if k > 1:
            img = np.asarray(cv2.resize(img, (img.shape[1] // k, img.shape[0] // k),
                                        interpolation=cv2.INTER_AREA), np.uint8)
        return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2HSV), np.uint8)

    def _hist(self, hsv: U8, m: U8) -> NDArray[np.float32]:
        p = self.params
        # pixel counts, not densities: the ratio is then the share of this colour's pixels
        # that are the body's (the body's small area is the prior), so a patch of the room in
        # the shirt's colour larger than the shirt is called room once it is learnt
        return np.asarray(cv2.calcHist([hsv], [0, 1], m, [p.bins_h, p.bins_s],
                                       [0, 180, 0, 256]), np.float32)

    def _masks(self, hsv: U8, points: F64) -> tuple[U8, U8]:
        k = self.params.downscale
        pts = np.asarray(points, dtype=np.float64) / k
        shape = hsv.shape[:2]
        fg = body_region(pts, shape, self.params)
        bg = 255 - body_region(pts, shape, self.params, self.params.bg_margin)
        return fg, bg

    def _update_lut(self) -> None:
        assert self._fg is not None and self._bg is not None
        eps = 0.5
        self._lut = np.asarray((self._fg + eps) / (self._fg + self._bg + 2 * eps), np.float32)
        # the back-projection as bytes (calcBackProject saturates to uint8)
        self._lut255 = np.asarray(np.round(self._lut * 255.0), np.float32)

    def _lut_bytes(self) -> NDArray[np.float32]:
        if self._lut255 is None:
            raise ColourError("the colour model is used before learn()")
        return self._lut255

    def learn(self, image: U8, points: F64) -> None:
        """Learn the body's and the room's colours from ``image`` with the parts at ``points``."""
        hsv = self._hsv(image)
        fg, bg = self._masks(hsv, points)
        if not np.any(fg) or not np.any(bg):
            raise ColourError("the first frame's body region is empty or fills the image")
        self._fg = self._hist(hsv, fg)
        self._bg = self._hist(hsv, bg)
        self._update_lut()

    def relearn(self, image: U8, points: F64) -> None:
        """Blend the room's colours away from ``points`` into the background histogram."""
        if self._bg is None:
            raise ColourError("relearn() before learn()")
        hsv = self._hsv(image)
        _, bg = self._masks(hsv, points)
        if not np.any(bg):
            return
        a = self.params.relearn_rate
        self._bg = (1 - a) * self._bg + a * self._hist(hsv, bg)
        self._update_lut()

    def probability(self, image: U8) -> NDArray[np.float32]:
        """P(body | colour) per pixel of the downscaled frame."""
        if self._lut is None:
            raise ColourError("probability() before learn()")
        back = cv2.calcBackProject([self._hsv(image)], [0, 1], self._lut_bytes(), [0, 180, 0, 256],
                                   1.0)
        return np.asarray(back, np.float32) / np.float32(255.0)

    def off_body_px(self, image: U8, points: F64, max_px: float) -> F64:
        """Distance (full-frame px) from each of ``points`` (n, 2) to the nearest pixel of the
        subject's colours on ``image``, looked for within ``max_px`` only (inf beyond, and for
        a point outside the frame or a non-finite one). Only a window around each point is
        converted (at the model's downscale, as :meth:`mask` sees it): ~0.1 ms for six."""
        if self._lut is None:
            raise ColourError("off_body_px() before learn()")
        img = self._bgr(image)
        k = self.params.downscale
        r = max(int(np.ceil(max_px / k)), 1)  # window half-size, model pixels
        h, w = img.shape[0] // k, img.shape[1] // k
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(pts), np.inf)
        for i, (u, v) in enumerate(pts / k):
            if not (np.isfinite(u) and np.isfinite(v) and 0 <= u < w and 0 <= v < h):
                continue
            x0, y0 = max(int(u) - r, 0), max(int(v) - r, 0)
            x1, y1 = min(int(u) + r + 1, w), min(int(v) + r + 1, h)
            crop = img[y0 * k:y1 * k, x0 * k:x1 * k]
            if k > 1:
                crop = np.asarray(cv2.resize(crop, (x1 - x0, y1 - y0),
                                             interpolation=cv2.INTER_AREA), np.uint8)
            hsv = cv2.cvtColor(np.ascontiguousarray(crop), cv2.COLOR_BGR2HSV)
            back = cv2.calcBackProject([hsv], [0, 1], self._lut_bytes(), [0, 180, 0, 256], 1.0)
            ys, xs = np.nonzero(back > self._thr255)
            if len(xs):
                d = float(np.min(np.hypot(xs + x0 - int(u), ys + y0 - int(v)))) * k
                if d <= max_px:
                    out[i] = d
        return out

    def mask(self, image: U8) -> U8:
        """The subject's colours on ``image`` (full size, uint8, 255 = body)."""
        if self._lut is None:
            raise ColourError("mask() before learn()")
        back = cv2.calcBackProject([self._hsv(image)], [0, 1], self._lut_bytes(), [0, 180, 0, 256],
                                   1.0)
        _, m = cv2.threshold(back, self._thr255, 255, cv2.THRESH_BINARY)
        k = self.params.downscale
        if k > 1:
            m = cv2.resize(m, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
        return np.asarray(m, np.uint8)
