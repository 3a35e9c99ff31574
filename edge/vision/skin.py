"""The hands by their skin: a colour cue for the two hand parts (session 12).

The LSST/IVT/MIL hand trackers are the worst of the six parts on the rig: the gate-accepted hand
answers were a median 15-19 px from the truth on short_test and punch_walking (tracker seed 0),
further than the IMU prediction they were searched around (12-16 px), so fusing them could not
pay. A hand is fast, turns, blurs and changes its outline, and an appearance template learnt on
it drifts. What does not change is its colour: below a sleeve the hand is the one skin-coloured
blob near the predicted wrist. Skin-colour hand detection is a classic (a fixed chroma box in
YCrCb: Chai & Ngan 1999, IEEE Trans. CSVT 9(4), Cr 133-173, Cb 77-127).

:func:`find_hands` takes, per hand, the predicted wrist and hand-centre pixels and a search
radius, and returns the centroid of the skin blob nearest the predicted hand centre, or why
there is none. The centroid is the hand's middle, not the wrist the skeleton ends at: the
pipeline turns it into a wrist measurement by the offset the predicted pose gives between the
two (hand centre = wrist + half a hand length along the forearm: hand length 0.108 x stature,
Drillis & Contini via Winter, *Biomechanics and Motor Control of Human Movement*, Fig. 4.1; a
wrist bent away from the forearm's line is the model's error). Refused, so nothing is measured:

* no skin pixel in the window, or the nearest blob further than the radius, or than
  ``max_distance_px`` (12 px), or smaller than ``min_area_hands`` (0.15) projected hand areas;
* a blob larger than ``max_area_hands`` projected hand areas (an arm in short sleeves, the
  face, the hands together with the face): its centroid is not the hand's;
* both hands picking the same blob (hands together): neither is measured;
* the blob touching the face's disc (the head, predicted above the neck).

Measured offline before it was wired in (truth-centred windows jittered by 10 px, every third
of 400 frames; median |centroid - projected hand centre|, px): short_test 3.3 / 6.8 (left /
right), punch_walking 5.6 / 9.1, wash_self 4.1 / 7.9, the held-out h_short_a 5.7 / 9.6; the
90th percentiles are 14-29 px (the other hand, the face): what the UKF's innovation check is
for. Frames without colour (grey cameras), a first frame showing no skin in a hand's box
(gloves) and one showing skin colour at the hand's elbow (short sleeves, a skin-coloured shirt:
the blob would be the arm) switch the cue off for that hand; the pipeline says so once.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

#: hand length as a fraction of stature (Drillis & Contini, in Winter's Fig. 4.1)
HAND_FRACTION_OF_STATURE = 0.108


class SkinError(ValueError):
    """A bad skin-cue parameter."""


@dataclass(frozen=True)
class SkinParams:
    """The skin chroma box (YCrCb, OpenCV's 8-bit scale), the search and the refusals.

    ``sd_px``: the measurement sd per axis handed to the UKF (the offline median radius above is
    4-9 px: sd 4-8 for a circular Gaussian; 8 covers the right hand's motion blur). ``radius_px``:
    the search radius is ``radius_sd`` times the predicted spread of the hand, within these
    bounds. ``min_area_px``: smaller blobs are noise. ``max_area_hands``: refusal of a blob
    larger than this many projected hand areas (a hand ~ hand length x 0.45 of it)."""

    cr: tuple[int, int] = (133, 173)
    cb: tuple[int, int] = (77, 127)
    sd_px: float = 8.0
    radius_sd: float = 2.5
    radius_px: tuple[float, float] = (20.0, 60.0)
    min_area_px: int = 4
    max_area_hands: float = 3.0
    face_radius_m: float = 0.12
    face_above_neck_m: float = 0.12
    # at the start (first-frame boxes): a hand is measured when its box shows at least
    # min_hand_share skin and its elbow's box (the sleeve) at most max_sleeve_share. The rig's
    # first frames (ten scenarios): hands 0.16-0.28, elbows 0.00-0.07; a beige shirt (BGR 120,
    # 170, 210, inside the chroma box) 0.55-0.83 at the elbows, where the cue took the whole arm
    # (punch_walking 23.0 -> 46.0 px with it)
    # refusals of the nearest blob: fewer pixels than min_area_hands projected hand areas (a
    # fragment: a shaded hand's edge, a face's rim), or its nearest pixel farther than
    # max_distance_px from the predicted hand centre (None: off). On the rig's punch_walking
    # with a light skin the wrong blobs the UKF took were a median 8.4 px from the prediction
    # (the right ones 0.8, 90 % within 7.4) and a median 0.28 hand areas (right ones 0.42):
    # with 12 px and 0.15 its three tracker seeds went 25.0 / 23.7 / 24.2 -> 10.1 / 9.8 /
    # 13.5 px and the ten-run harness improved too (fusion README)
    min_area_hands: float = 0.15
    max_distance_px: float | None = 12.0
    min_hand_share: float = 0.02
    max_sleeve_share: float = 0.25
    # how the centroid reaches the UKF. True: as the hand's middle, a point half a hand past
    # the wrist along the forearm that each sigma point projects itself (PoseUKF.update's
    # extend_m), so the measurement speaks of the forearm's direction too, and each filter
    # (ours, the IMU-only ablation) uses its own pose. False (session 12): converted once to a
    # wrist measurement by the fused prediction's wrist -> middle offset, which the IMU-only
    # filter then took with ours' offset, off by the difference of the two poses
    measure_middle: bool = True
    # the blob's long axis as a measurement of the forearm's image direction (PoseUKF.update's
    # ``axes``): its sd, rad, for a blob at least axis_min_elongation long for its width
    # (None: off). A hand continues its forearm only up to the wrist's flexion: on the rig the
    # axis is a median 19 deg (left hand) and 39 deg (right) off the projected forearm on
    # short_test, so the sd is wide. 0.3 (chosen before measuring; 0.5 was no better) over
    # eighty runs of the ten-scenario harness: ours -0.41 +- 0.37 px paired and short_test's
    # right elbow below IMU-only on all eight tracker seeds, but as many joints below IMU-only
    # as without (420 / 421 of 480), fewer on the held-out scenarios (253 / 262): off by
    # default (fusion README)
    axis_sd_rad: float | None = None
    axis_min_elongation: float = 1.6

    def __post_init__(self) -> None:
        for name in ("cr", "cb"):
            lo, hi = getattr(self, name)
            if not (0 <= lo < hi <= 255):
                raise SkinError(f"{name} must be 0 <= low < high <= 255, got {(lo, hi)}")
        if not (self.sd_px > 0 and np.isfinite(self.sd_px)):
            raise SkinError(f"sd_px must be positive, got {self.sd_px}")
        lo, hi = self.radius_px
        if not (0 < lo <= hi):
            raise SkinError(f"radius_px must be 0 < low <= high, got {self.radius_px}")
        if not (0.0 <= self.min_hand_share <= 1.0 and 0.0 <= self.max_sleeve_share <= 1.0):
            raise SkinError("min_hand_share and max_sleeve_share are shares, 0..1")
        if self.radius_sd <= 0 or self.min_area_px < 1 or self.max_area_hands <= 0:
            raise SkinError("radius_sd and max_area_hands must be positive, min_area_px >= 1")


@dataclass(frozen=True)
class HandCue:
    """One hand: ``uv`` the skin blob's centroid (None when refused), its ``area_px``, the
    distance of the blob from the predicted hand centre (px) and ``reason`` (or "")."""

    uv: F64 | None
    area_px: int
    distance_px: float
    reason: str
    # the blob's long axis: its image angle (rad, modulo pi, from the pixels' second moments)
    # and elongation (the square root of the moments' eigenvalue ratio, 1 for a round blob)
    axis_rad: float = float("nan")
    elongation: float = float("nan")


def skin_mask(bgr: NDArray[np.uint8], params: SkinParams) -> NDArray[np.bool_]:
    """Pixels inside the chroma box of a BGR image (any size)."""
    ycc = cv2.cvtColor(np.ascontiguousarray(bgr), cv2.COLOR_BGR2YCrCb)
    cr, cb = ycc[..., 1], ycc[..., 2]
    return np.asarray((cr >= params.cr[0]) & (cr <= params.cr[1])
                      & (cb >= params.cb[0]) & (cb <= params.cb[1]))


def skin_share(bgr: NDArray[np.uint8], box: tuple[float, float, float, float],
               params: SkinParams) -> float:
    """The share of skin pixels in a box (x, y, w, h) of a BGR image (0 when off the image)."""
    h, w = bgr.shape[:2]
    x0, y0 = max(0, int(box[0])), max(0, int(box[1]))
    x1, y1 = min(w, int(np.ceil(box[0] + box[2]))), min(h, int(np.ceil(box[1] + box[3])))
    if x1 <= x0 or y1 <= y0:
        return 0.0
    return float(np.mean(skin_mask(bgr[y0:y1, x0:x1], params)))


def find_hands(bgr: NDArray[np.uint8], centres: F64, radii: F64, hand_area_px: F64,
               face: tuple[F64, float] | None, params: SkinParams) -> list[HandCue]:
    """The skin blob of each hand.

    ``centres`` (H, 2): the predicted hand centres (px); ``radii`` (H,): search radii (px);
    ``hand_area_px`` (H,): a projected hand's area (px^2, for the size refusal); ``face``:
    (centre px, radius px) of the head's disc, or None. Blobs are taken in the union of the
    windows, so a blob reaching out of one window is measured whole.
    """
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    h, w = bgr.shape[:2]
    n = centres.shape[0]
    out: list[HandCue] = [HandCue(None, 0, float("nan"), "")] * n
    if not np.all(np.isfinite(centres)) or not np.all(np.isfinite(radii)):
        return [HandCue(None, 0, float("nan"), "no prediction")] * n
    r_all = float(np.max(radii))
    x0 = int(max(0, np.floor(np.min(centres[:, 0]) - 2 * r_all)))
    y0 = int(max(0, np.floor(np.min(centres[:, 1]) - 2 * r_all)))
    x1 = int(min(w, np.ceil(np.max(centres[:, 0]) + 2 * r_all)))
    y1 = int(min(h, np.ceil(np.max(centres[:, 1]) + 2 * r_all)))
    if x1 <= x0 or y1 <= y0:
        return [HandCue(None, 0, float("nan"), "off the image")] * n
    mask = skin_mask(bgr[y0:y1, x0:x1], params).astype(np.uint8)
    _, lab, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
    ys, xs = np.nonzero(lab)
    labels = lab[ys, xs]
    picked: list[int] = []
    for i in range(n):
        c, r = centres[i], float(radii[i])
        dist = np.hypot(xs + x0 - c[0], ys + y0 - c[1])  # of every skin pixel
        best, best_d = -1, np.inf
        for b in np.unique(labels[dist <= r]):
            if stats[b, cv2.CC_STAT_AREA] < params.min_area_px:
                continue
            d = float(np.min(dist[labels == b]))
            if d < best_d:
                best, best_d = int(b), d
        picked.append(best)
        if best < 0:
            out[i] = HandCue(None, 0, float("nan"), "no skin near the predicted hand")
            continue
        area = int(stats[best, cv2.CC_STAT_AREA])
        if params.max_distance_px is not None and best_d > params.max_distance_px:
            out[i] = HandCue(None, area, best_d, "skin blob too far from the predicted hand")
            continue
        if area < params.min_area_hands * float(hand_area_px[i]):
            out[i] = HandCue(None, area, best_d, "skin blob too small for a hand")
            continue
        if area > params.max_area_hands * max(float(hand_area_px[i]), 1.0):
            out[i] = HandCue(None, area, best_d, "skin blob too large for a hand (bare arm, "
                             "face)")
            continue
        if face is not None:
            fc, fr = face
            sel = labels == best
            if np.any(np.hypot(xs[sel] + x0 - fc[0], ys[sel] + y0 - fc[1]) <= fr):
                out[i] = HandCue(None, area, best_d, "skin blob touches the face")
                continue
        uv = np.asarray(cents[best], dtype=np.float64) + (x0, y0)
        sel = labels == best
        cov = np.cov(np.stack([xs[sel], ys[sel]]).astype(np.float64))
        lam = np.linalg.eigvalsh(cov)
        out[i] = HandCue(uv, area, best_d, "",
                         0.5 * float(np.arctan2(2.0 * cov[0, 1], cov[0, 0] - cov[1, 1])),
                         float(np.sqrt(lam[1] / max(lam[0], 1e-9))))
    for i in range(n):
        for k in range(i + 1, n):
            if picked[i] >= 0 and picked[i] == picked[k]:
                out[i] = HandCue(None, out[i].area_px, out[i].distance_px, "hands together")
                out[k] = HandCue(None, out[k].area_px, out[k].distance_px, "hands together")
    return out
