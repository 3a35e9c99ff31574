"""Where the subject stands, from the foreground mask: the ground-plane cue of surveillance cameras.

The IMUs measure no position, and one camera cannot tell a step towards it from a rise: the
root's depth along the viewing ray is what the shoulders pin worst. The background subtractor's
foreground mask (MOG2, computed every frame for the trackers anyway: the paper's background
segmentation) holds an independent, tracker-free cue: a standing or squatting person's
silhouette ends at the feet, and the feet are on the floor. The lowest point of the subject's
blob is therefore the image of a floor point under the body; its viewing ray meets the floor
plane at the subject's floor position. As a measurement of the root filter
(:meth:`edge.fusion.ukf.PoseUKF.update`'s ``feet``) it is the projection of the floor point
straight under the root, ``(x_root, y_root, feet_z)``: it fixes the root's horizontal position
and depth and leaves its height free (a squat moves the root down, not the feet).

:func:`find_feet` (pure: mask, camera, predicted root in, :class:`FeetCue` out):

1. the mask at 1/``scale`` size (the pipeline's MOG2 runs at 1/4), its foreground share checked:
   refused when under ``min_foreground`` (nobody moved) or over ``max_foreground`` (a lamp
   switching or the camera's gain changing turns most of the image foreground for seconds; the
   pipeline then searches a brightness-normalised frame-difference mask instead,
   :class:`MotionMask`: a walking subject's legs and feet move);
2. a window around the predicted feet (the floor point under the predicted root): ``band_m``
   either side (plus two sd of the root's horizontal position), from ``above_m`` above to
   ``below_m`` below; blobs under ``min_area_m2`` there are speckle;
3. refused when nothing is left (a subject who stood still is learnt into the background from
   the legs up: only the arms move), when over ``max_window_share`` of the window is foreground
   (a trolley, a scene change), when the foreground goes on below the window (someone nearer
   the camera), when the lowest 15 cm of foreground spread wider than ``max_feet_spread_m`` (two
   people's feet), or when the answer is farther than ``max_offset_m`` from the predicted feet
   (on ``punch_walking`` a nurse walking in front of the subject had the lowest feet under the
   body, 0.7 m lower in the image, and without this limit the fused pose followed her);
4. the feet: the lowest foreground row, at the median column of the lowest ``foot_band_m``,
   moved up by ``near_edge_m`` (the lowest point is the near edge of the feet and their contact
   shadow, not the point under the root).

The answer's ``sd_px`` is ``sd_m`` at the feet's image scale; the filter still checks the
innovation. Measured against the rig's truth (true camera, true root as the prediction, first
400 frames, before the last two refusals were added; error of the answer in metres at the feet,
5/50/95th percentiles, horizontal and vertical in the image): ``punch_walking`` cue on 254
frames of 400 (111 refused as saturated), u -0.25/0.02/0.15, v -0.10/0.10/0.66;
``bend_scoop_lift`` 153 (198 saturated), u -0.28/0.16/0.49, v -0.64/0.20/0.67; ``wash_self``
165 (the legs of a subject standing still are mostly background: v -0.64/-0.19/-0.08);
held-out ``v_punch`` 191, u -0.23/0.09/0.21, v -0.16/0.27/0.66. On ``v_punch2``, whose mask is
saturated on 150 of 300 frames, the motion-mask fallback answered on 140 of them
(u -0.32/-0.14/0.14, v -0.34/0.16/0.23).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.camera_model import CameraModel
from edge.types import SubjectMeasurements

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]

#: Stature fractions (Winter, *Biomechanics and Motor Control of Human Movement*, 4th ed.,
#: Fig. 4.1, after Drillis and Contini): upper arm 0.186 H, forearm 0.146 H.
ARM_FRACTION_OF_STATURE = 0.186 + 0.146
#: Height of the hip joint above the floor, standing: 0.530 H (greater trochanter, same figure).
#: The root here is the base of the spine / pelvis, a few cm above it; the filter's measurement
#: sd (``sd_m``) and the height's freedom cover the difference.
HIP_FRACTION_OF_STATURE = 0.530


class GroundError(ValueError):
    """Unusable input to the feet search (a mask of the wrong shape or type, a bad parameter)."""


def stature_m(subject: SubjectMeasurements) -> float:
    """The subject's stature (m) from the arm lengths (Winter's stature fractions: stature =
    (upper arm + forearm) / 0.332)."""
    return (subject.upper_arm_m + subject.forearm_m) / ARM_FRACTION_OF_STATURE


def standing_root_height_m(subject: SubjectMeasurements) -> float:
    """The standing root's height above the floor (m): hip = 0.530 stature (:func:`stature_m`)."""
    return HIP_FRACTION_OF_STATURE * stature_m(subject)


@dataclass(frozen=True)
class GroundParams:
    """Parameters of the feet search (metres at the subject unless named; fractions of the
    image). See the module docstring for what each refusal is for."""

    scale: int = 4  # the mask is searched at 1/scale size
    min_foreground: float = 0.002
    max_foreground: float = 0.15
    band_m: float = 0.3  # half-width of the column band around the predicted feet
    below_m: float = 0.5  # the window reaches this far below the predicted feet
    # ... and this far above them: under a hanging hand (fingertips 0.38 x stature up, Winter),
    # above the feet of a squat
    above_m: float = 0.45
    min_area_m2: float = 0.004  # smaller blobs are speckle
    max_window_share: float = 0.5
    foot_band_m: float = 0.15  # the feet's column from the lowest 15 cm of foreground
    max_feet_spread_m: float = 0.8
    # farthest the feet may be from the predicted feet, m at the feet (None: no limit). The cue
    # follows the subject from a roughly right estimate; it cannot re-acquire one far off:
    # another person walking in front of the subject has the lowest feet under the body
    # (punch_walking's nurse: 0.7 m lower in the image, and the fused pose followed her)
    max_offset_m: float | None = 0.5
    # ... widened by this many sd of the root's horizontal position (0: a fixed limit): after a
    # lock-out the estimate is uncertain and the feet are the way back
    offset_sd_factor: float = 0.0
    # the lowest foreground is the near edge of the feet and their contact shadow, not the floor
    # point under the root: about half a foot's length nearer (foot 0.15 x stature, Winter)
    near_edge_m: float = 0.1
    sd_m: float = 0.2  # measurement sd of the feet point, m at the feet (a foot ahead, a shadow)
    # when the background model's mask is saturated (over max_foreground: after a lamp switch
    # or a gain change MOG2 marks most of the image for seconds), search instead the mask of
    # what moved between frames ``motion_gap`` apart (each frame's brightness divided by its
    # mean, so a gain change does not show): a walking subject's legs and feet move
    # (:class:`MotionMask`; 0: no fallback). ``motion_threshold``: least change, as a fraction
    # of the mean brightness (set, not tuned: one value tried)
    motion_gap: int = 3
    motion_threshold: float = 0.12

    def __post_init__(self) -> None:
        if self.scale < 1:
            raise GroundError("scale must be >= 1")
        if not 0.0 <= self.min_foreground < self.max_foreground <= 1.0:
            raise GroundError("need 0 <= min_foreground < max_foreground <= 1")
        if self.motion_gap < 0 or self.motion_threshold <= 0.0:
            raise GroundError("motion_gap must be >= 0 and motion_threshold positive")
        if self.sd_m <= 0.0 or self.band_m <= 0.0:
            raise GroundError("sd_m and band_m must be positive")


@dataclass(frozen=True)
class FeetCue:
    """One search's answer: ``uv`` (2,) full-frame pixels of the feet and ``sd_px``, or ``uv``
    None with ``reason``. ``foreground``: the mask's foreground share."""

    uv: F64 | None
    sd_px: float
    foreground: float
    reason: str = ""

    @property
    def found(self) -> bool:
        return self.uv is not None


def find_feet(mask: U8, camera: CameraModel, root: F64, feet_z_m: float,
              root_sd_m: float = 0.0, params: GroundParams | None = None) -> FeetCue:
    """The image point of the subject's feet in foreground ``mask`` (H, W; nonzero foreground).

    ``root`` (3,) the predicted root (world m), ``feet_z_m`` the floor's
    height in the camera's world, ``root_sd_m`` the root's horizontal sd (widens the search).
    Never raises for a mask without a usable subject: ``uv`` is then None with a reason.

    Raises:
        GroundError: ``mask`` not a 2-D uint8 array, ``root`` not (3,).
    """
    p = params or GroundParams()
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.dtype != np.uint8:
        raise GroundError(f"mask must be a 2-D uint8 image, got {mask.dtype} {mask.shape}")
    root = np.asarray(root, dtype=np.float64)
    if root.shape != (3,):
        raise GroundError(f"root must be a 3-vector, got shape {root.shape}")
    s = p.scale
    h, w = mask.shape
    small = mask if s == 1 else cv2.resize(mask, (max(1, w // s), max(1, h // s)),
                                           interpolation=cv2.INTER_NEAREST)
    fg = np.asarray(small > 127, dtype=np.uint8)
    frac = float(np.count_nonzero(fg)) / fg.size
    if frac < p.min_foreground:
        return FeetCue(None, 0.0, frac, f"too little foreground ({100 * frac:.2f}%)")
    if frac > p.max_foreground:
        return FeetCue(None, 0.0, frac, f"too much foreground ({100 * frac:.0f}%): the scene "
                       "changed (lamp, camera gain) or the background model is learning")
    feet = np.array([root[0], root[1], feet_z_m])
    if camera.depth(np.stack([root, feet])).min() < 0.3:
        return FeetCue(None, 0.0, frac, "the predicted body is behind the camera")
    uv_root, uv_feet = camera.project(np.stack([root, feet])) / s
    ppm_feet = float(camera.jacobian_scale(feet))  # full-frame px per m at the feet
    ppm = ppm_feet / s
    if not (np.all(np.isfinite([uv_root, uv_feet])) and np.isfinite(ppm) and ppm > 0):
        return FeetCue(None, 0.0, frac, "the predicted body does not project")
    sd_px = 2.0 * max(root_sd_m, 0.0) * ppm
    half = p.band_m * ppm + sd_px
    x0 = int(max(0, np.floor(uv_feet[0] - half)))
    x1 = int(min(fg.shape[1], np.ceil(uv_feet[0] + half) + 1))
    y0 = int(max(0, np.floor(uv_feet[1] - p.above_m * ppm - sd_px)))
    y1 = int(min(fg.shape[0], np.ceil(uv_feet[1] + p.below_m * ppm + sd_px) + 1))
    if x1 - x0 < 2 or y1 - y0 < 2:
        return FeetCue(None, 0.0, frac, "the predicted feet are outside the image")
    win = fg[y0:y1, x0:x1]
    # speckle (single noisy pixels of the background model) is not a foot
    n, labels, stats, _ = cv2.connectedComponentsWithStats(win, connectivity=8)
    keep = np.zeros(n, dtype=bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= max(2.0, p.min_area_m2 * ppm**2)
    win = keep[np.asarray(labels, dtype=np.intp)]
    share = float(np.count_nonzero(win)) / win.size
    if not np.any(win):
        return FeetCue(None, 0.0, frac, "no foreground under the predicted body")
    if share > p.max_window_share:
        return FeetCue(None, 0.0, frac, f"{100 * share:.0f}% of the window under the body is "
                       "foreground (a large object or a scene change)")
    rows = np.nonzero(win.any(axis=1))[0]
    bottom = int(rows[-1])
    if bottom >= win.shape[0] - 1:
        return FeetCue(None, 0.0, frac, "the foreground goes on below the window (someone "
                       "nearer the camera, or the feet are out of the image)")
    band = max(1, int(round(p.foot_band_m * ppm)))
    cols = np.nonzero(win[max(0, bottom - band + 1):bottom + 1])[1]
    if (cols.max() - cols.min() + 1) / ppm > p.max_feet_spread_m:
        return FeetCue(None, 0.0, frac, "two separate things at the bottom of the window "
                       "(another person's feet, furniture)")
    u = (x0 + float(np.median(cols)) + 0.5) * s - 0.5
    # the lower edge of the lowest foreground row, moved up by the near edge's offset
    v = (y0 + bottom + 1.0) * s - 0.5 - p.near_edge_m * ppm_feet
    if (p.max_offset_m is not None
            and np.hypot(u - s * uv_feet[0], v - s * uv_feet[1])
            > (p.max_offset_m + p.offset_sd_factor * max(root_sd_m, 0.0)) * ppm_feet):
        return FeetCue(None, 0.0, frac, "the lowest foreground is far from the predicted feet "
                       "(someone in front of the subject, or the estimate is off)")
    return FeetCue(np.array([u, v]), float(p.sd_m * ppm_feet), frac)


class MotionMask:
    """What moved over the last ``params.motion_gap`` frames, at 1/``params.scale`` size.

    :meth:`push` one frame (BGR uint8 or grey, full size) per camera frame; :meth:`mask` is
    then the full-size uint8 mask (255 = moved) of the newest frame against the one
    ``motion_gap`` frames before, each divided by its mean brightness (a camera's gain change
    scales the whole frame), or None until enough frames were seen.
    """

    def __init__(self, params: GroundParams | None = None) -> None:
        self.params = p = params or GroundParams()
        self._frames: deque[NDArray[np.float32]] = deque(maxlen=max(1, p.motion_gap) + 1)
        self._size: tuple[int, int] = (0, 0)

    def push(self, image: NDArray[np.generic]) -> None:
        """Add the newest frame (H, W, 3) BGR or (H, W) grey, any numeric type."""
        img = np.asarray(image)
        if img.ndim == 3:
            img = cv2.cvtColor(img.astype(np.uint8, copy=False), cv2.COLOR_BGR2GRAY)
        h, w = img.shape[:2]
        s = self.params.scale
        if (w, h) != self._size:
            self._frames.clear()
            self._size = (w, h)
        g = np.asarray(cv2.resize(img.astype(np.float32, copy=False),
                                  (max(1, w // s), max(1, h // s)),
                                  interpolation=cv2.INTER_AREA), dtype=np.float32)
        g /= max(float(g.mean()), 1e-3)
        self._frames.append(g)

    def mask(self) -> U8 | None:
        """The full-size motion mask of the newest frame, None before enough frames."""
        if self.params.motion_gap < 1 or len(self._frames) < (self._frames.maxlen or 0):
            return None
        d = np.abs(self._frames[-1] - self._frames[0]) > self.params.motion_threshold
        small = np.asarray(d, dtype=np.uint8) * np.uint8(255)
        return np.asarray(cv2.resize(small, self._size, interpolation=cv2.INTER_NEAREST))
