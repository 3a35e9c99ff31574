"""Keeping the trackers on their parts before the camera is known (the calibration window).

The camera is self-calibrated from the first frames' tracked 2D joints and the IMU pose
(:class:`edge.camera_model.DltAccumulator`), so whatever the trackers do in those ~1.2 s decides
the camera for the rest of the run: with the true 2D joints the rig's cameras come out within
0.5-0.7 m, with the trackers' drift (shoulders 20-37 px off by frame 30 on four of ten runs)
1-4 m off, and both the fused and the IMU-only pose inherit it. Until now the trackers searched
with no prior and the gate could not use condition 2 while calibrating.

No perspective camera is needed to tell a drifting tracker from a moving body: a scaled-
orthographic camera shared by all frames (:func:`edge.camera_model.weak_perspective_headings`:
one rotation, one image scale, the four arm IMUs' heading offsets, each frame's root image free)
is linear, insensitive to the root's motion and to the focal length, and is fitted here to the
calibration points accepted so far. Each new frame's IMU pose, projected by it and placed by the
median offset of the parts (a robust root image: one or two lost parts do not move it), predicts
where every part is. A part farther from its prediction than ``reject_rel`` of the body's
projected size is taken as drifted: it is left out of the calibration accumulation, learns no
appearance and its tracker is moved onto the prediction (the same re-acquisition the fused loop
does with the fused pose). The trackers also search around the prediction (a ``Prior``) as they
do after calibration.

The trackers start exactly on their parts (first-frame boxes), so the first frames are the most
trustworthy: the model only starts after ``start_frames`` accepted frames and is refitted as
frames accumulate.

Measured offline on the captured calibration points of ten runs (four shipped scenarios, six
held-out seeds/camera placements), the same check made causally frame by frame kept points 2.4-
9.5 px from the truth and dropped points 19-50 px off (all points 6.6-26 px); left out only,
without moving the trackers back, the camera got better on five runs and worse on four (fewer,
less varied points). In the loop (first 400 frames, ours mean px without / with the guide,
the UKF of the time): short_test 16.1 / 22.2, wash_self 29.4 / 23.2, bend_scoop_lift
88.8 / 71.9, punch_walking 27.3 / 27.6, held-out alt_wash_self 142.1 / 45.4, alt_bend_scoop_lift
86.3 / 104.9, v_wash 30.1 / 31.4, v_punch 116.3 / 25.7, v_wash2 40.6 / 32.1, v_punch2
22.3 / 22.0 (mean 59.9 / 40.6, IMU-only 56.8 / 39.8). Single runs are chaotic, so only the
mean is claimed, and the camera itself did not get better: its centre error over the ten runs
went 1.83 -> 2.20 m mean (1.46 -> 1.56 median; better on five, worse on five, and with another
tracker seed 3.35 m mean, three runs at the 30 deg field-of-view bound 6.9-8.3 m off). What the
guide buys is trackers that are still on their parts when the fused loop takes over.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from edge import camera_model as cm

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class GuideParams:
    """``start_frames``: accepted calibration frames before the first fit; ``reject_rel``: a
    part's distance from its prediction, over the body's projected RMS radius, beyond which it
    is taken as drifted; ``prior_rel``: the trackers' prior sd as the same fraction (clipped by
    the pipeline's prior bounds); ``refit_every``: frames between fits of the heading offsets
    (the 36-step searches cost ~40 ms; the rotation and scale are refitted every frame)."""

    start_frames: int = 5
    reject_rel: float = 0.3
    prior_rel: float = 0.25
    refit_every: int = 3

    def __post_init__(self) -> None:
        if self.start_frames < 3:
            raise ValueError(f"start_frames must be >= 3 (a weak camera needs 3 frames), "
                             f"got {self.start_frames}")
        for name in ("reject_rel", "prior_rel"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.refit_every < 1:
            raise ValueError(f"refit_every must be >= 1, got {self.refit_every}")


@dataclass(frozen=True)
class GuideFit:
    """A weak-perspective camera: rotation (3, 3) world->camera, scale px/m, the arm IMUs'
    heading offsets (4,) rad (zeros without bones)."""

    rot: F64
    scale: float
    heading_rad: F64

    def project(self, xyz_rel: F64, bones: F64 | None, bone_seg: NDArray[np.int64] | None
                ) -> F64:
        """Image offsets (J, 2) px of root-relative joints (J, 3) from the root's image."""
        xh = cm.heading_corrected(np.asarray(xyz_rel, dtype=np.float64), bones, bone_seg,
                                  self.heading_rad)
        return np.asarray(self.scale * xh @ self.rot[:2].T)


@dataclass(frozen=True)
class GuideCheck:
    """One frame's check: predicted pixels (J, 2), each part's distance from them (J,) px, the
    drift threshold px, the parts taken as drifted (J,) and the root image (2,)."""

    predicted_px: F64
    residual_px: F64
    threshold_px: float
    drifted: NDArray[np.bool_]
    root_px: F64


def body_radius_px(fit: GuideFit, xyz_rel: F64) -> float:
    """The body's projected size: the scale times the RMS distance of the joints from their
    mean (m), so thresholds follow the subject's distance from the camera."""
    x = np.asarray(xyz_rel, dtype=np.float64)
    return float(fit.scale * np.sqrt(np.mean(np.sum((x - x.mean(axis=0)) ** 2, axis=1))))


class CalibrationGuide:
    """Fit on the accepted calibration points, predict and check each new frame.

    ``fit(X, x, fid, bones, bone_seg)`` takes the accumulator's points (root-relative 3D (N, 3),
    pixels (N, 2), frame ids (N,), optional arm bones (N, 2, 3) and segment ids (N, 2));
    ``predict`` gives a frame's parts before tracking (root image extrapolated from the last
    checked frames), ``check`` judges the tracked parts. Pure maths, no I/O.
    """

    def __init__(self, params: GuideParams | None = None) -> None:
        self.params = params or GuideParams()
        self.fit_result: GuideFit | None = None
        self._fits = 0
        self._roots: list[F64] = []

    @property
    def ready(self) -> bool:
        return self.fit_result is not None

    def fit(self, X: F64, x: F64, fid: NDArray[np.int64], bones: F64 | None = None,
            bone_seg: NDArray[np.int64] | None = None) -> GuideFit | None:
        """Refit on the points so far; returns the fit (None, and the previous one is kept,
        while there are fewer than ``start_frames`` frames or the fit is degenerate)."""
        if np.unique(fid).size < self.params.start_frames:
            return self.fit_result
        prev = self.fit_result
        try:
            if bones is not None and bone_seg is not None and (
                    prev is None or self._fits % self.params.refit_every == 0):
                rot, s, _, _, h = cm.weak_perspective_headings(X, x, fid, bones, bone_seg,
                                                               look_down=True)
                h = np.zeros(4) if h is None else h
            else:
                h = prev.heading_rad if prev is not None else np.zeros(4)
                xh = cm.heading_corrected(X, bones, bone_seg, h)
                rot, s, _, _ = cm.weak_perspective_rotation(xh, x, fid)
                if prev is not None and rot[2, 2] * prev.rot[2, 2] < 0:
                    rot = cm._flip_pitch(rot)  # keep the looking-down branch of the first fit
        except cm.CameraModelError:
            return self.fit_result
        self._fits += 1
        self.fit_result = GuideFit(np.asarray(rot), float(s), np.asarray(h, dtype=np.float64))
        return self.fit_result

    def predict(self, xyz_rel: F64, bones: F64 | None = None,
                bone_seg: NDArray[np.int64] | None = None) -> F64 | None:
        """Predicted pixels (J, 2) before tracking (None until fitted and a frame was checked):
        the root image moves on at the velocity of the last two checked frames."""
        f = self.fit_result
        if f is None or not self._roots:
            return None
        b = self._roots[-1]
        if len(self._roots) >= 2:
            b = b + (self._roots[-1] - self._roots[-2])
        return f.project(xyz_rel, bones, bone_seg) + b

    def prior_sd_px(self, xyz_rel: F64) -> float | None:
        f = self.fit_result
        return None if f is None else self.params.prior_rel * body_radius_px(f, xyz_rel)

    def check(self, xyz_rel: F64, uv: F64, bones: F64 | None = None,
              bone_seg: NDArray[np.int64] | None = None,
              trusted: NDArray[np.bool_] | None = None) -> GuideCheck | None:
        """Judge one frame's tracked parts ``uv`` (J, 2; NaN for none). The root image is the
        median offset of the ``trusted`` parts (all finite ones when fewer than two are)."""
        f = self.fit_result
        if f is None:
            return None
        p = f.project(xyz_rel, bones, bone_seg)
        d = np.asarray(uv, dtype=np.float64) - p
        fin = np.all(np.isfinite(d), axis=1)
        use = fin if trusted is None else fin & np.asarray(trusted, bool)
        if use.sum() < 2:
            use = fin
        if use.sum() < 2:
            return None
        b = np.median(d[use], axis=0)
        r = np.linalg.norm(d - b, axis=1)
        thr = self.params.reject_rel * body_radius_px(f, xyz_rel)
        drifted = ~fin | (r > thr)
        self._roots.append(b)
        return GuideCheck(p + b, np.where(fin, r, np.inf), float(thr), drifted, b)
