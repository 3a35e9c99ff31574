"""Drift correction of an adaptive-appearance tracker against its first template.

Matthews, Ishikawa & Baker, "The template update problem", IEEE TPAMI 26(6), 2004, Sec. 2.3
(strategy 3, "template update with drift correction"): after tracking frame n with the updated
appearance to the warp ``p_n``, align the FIRST template starting from ``p_n`` to get ``p*_n``;
if ``||p*_n - p_n|| <= eps`` take ``p*_n`` and update the appearance there, otherwise keep the old
appearance (the tracker has moved onto something the first template does not confirm).

Ours, the alignment: the first template (the tracker's ``T x T`` patch at its first-frame box)
is matched by normalised cross-correlation (``cv2.matchTemplate``, ``TM_CCOEFF_NORMED``: immune
to the camera's gain and offset drift) over a window of ``+-search`` template pixels sampled
with the tracker's CURRENT affine warp (its scale, rotation, aspect: the part's size changes as
the subject moves), with a parabolic sub-pixel peak. The shift found, in template pixels, is
mapped back through the warp's linear part to image pixels. A peak below ``min_score`` (the
part no longer looks like its first frame: a limb rotated, an occluder) says nothing and counts
as a disagreement, like a shift beyond ``eps``. Thresholds are in template pixels (fractions of
the box), so one set serves every box size.

``DriftCorrector(params).start(gray, state, t)`` stores the first template;
``correct(gray, state, t) -> DriftCheck``. The particle trackers apply an agreed correction with
:meth:`edge.vision.particles.AffineParticleTracker.shift_to`. The fusion loop
(:mod:`edge.pipeline`, ``PipelineParams.drift``) wires it; the trackers "alone" of the
evaluation never use it (they are the published methods). Session 4 measured it off: it
lowered the trackers' own error on most runs but not the fused ten-run means. Since session 9
it is on after calibration (``in_calibration=False``), with the templates put back to the
first frame's when the camera is solved (``PipelineParams.reset_appearance``): the first
template the check re-aligns is then also the one the tracker searches with, and the fused
forty-run mean improved (every variant's numbers: edge/fusion/README.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.vision.base import VisionInputError
from edge.vision.particles import affine_matrices, warp_batch

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class DriftParams:
    """search_tpx: half-width of the searched window, template pixels (the box is ``template``
    pixels wide; 8 of 32 = a quarter box either way). eps_tpx: the largest shift taken as an
    agreement (Matthews et al.'s epsilon), template pixels. min_score: the least NCC peak that
    counts as the first template being found. reject_disagree: a disagreeing part is also left
    out of the fusion's measurement (not only of the appearance update). core: the side of the
    first template kept, as a fraction of the template (its centre; 1 = the whole box: the box
    around a joint holds much static background, which a smaller core holds less of).
    in_calibration: the fusion loop corrects also while the camera is being calibrated.
    hold_on_disagree: a disagreement keeps the old appearance (Matthews et al.); False: the
    answer is learnt anyway (only the correction is conditional; a limb that turns away from
    its first view then keeps adapting)."""

    search_tpx: int = 8
    eps_tpx: float = 4.0
    min_score: float = 0.5
    reject_disagree: bool = False
    core: float = 1.0
    in_calibration: bool = True
    hold_on_disagree: bool = True

    def __post_init__(self) -> None:
        if not (self.search_tpx >= 1 and 0 < self.eps_tpx <= self.search_tpx
                and -1.0 <= self.min_score < 1.0 and 0.2 <= self.core <= 1.0):
            raise VisionInputError(f"bad drift-correction parameters {self}")


@dataclass(frozen=True)
class DriftCheck:
    """One check: ``center`` the first template's position (image px; the tracker's own when
    nothing was found), ``shift_px`` its distance from the tracker's answer (image px),
    ``shift_tpx`` the same in template pixels, ``score`` the NCC peak, ``agreed`` whether the
    correction is taken (score >= min_score and shift_tpx <= eps_tpx)."""

    center: tuple[float, float]
    shift_px: float
    shift_tpx: float
    score: float
    agreed: bool


def _subpixel(r: F32, i: int, j: int) -> tuple[float, float]:
    """Parabolic refinement of a peak at row i, column j of a correlation map: (dy, dx)."""
    def fit(a: float, b: float, c: float) -> float:
        d = a - 2.0 * b + c
        return 0.0 if d >= 0 else float(np.clip(0.5 * (a - c) / d, -0.5, 0.5))

    h, w = r.shape
    dy = fit(r[i - 1, j], r[i, j], r[i + 1, j]) if 0 < i < h - 1 else 0.0
    dx = fit(r[i, j - 1], r[i, j], r[i, j + 1]) if 0 < j < w - 1 else 0.0
    return dy, dx


class DriftCorrector:
    """The first template of one part and its re-alignment (see the module docstring)."""

    def __init__(self, params: DriftParams | None = None) -> None:
        self.params = params if params is not None else DriftParams()
        self._first: F32 | None = None
        self._t = 0

    @property
    def first(self) -> F32:
        """The stored first template (T x T float32)."""
        if self._first is None:
            raise VisionInputError("DriftCorrector: call start() first")
        return self._first

    def start(self, gray: F32, state: tuple[float, ...] | F64, template: int) -> None:
        """Store the first template: the ``template``-sided patch of float grey ``gray`` at the
        affine ``state`` ``[cx, cy, scale, theta, aspect, skew]``.

        Raises:
            VisionInputError: a template too flat to correlate (constant patch).
        """
        s = np.asarray(state, dtype=np.float64)[None, :]
        tc = max(4, int(round(self.params.core * template)))
        patch = warp_batch(gray, s, tc)[0].reshape(tc, tc)
        if float(patch.std()) < 1e-4:
            raise VisionInputError("the first template is flat: nothing to align")
        self._first = np.ascontiguousarray(patch, dtype=np.float32)
        self._t = tc

    def correct(self, gray: F32, state: tuple[float, ...] | F64) -> DriftCheck:
        """Align the first template around the tracker's answer ``state`` in float grey ``gray``."""
        first = self.first
        p = self.params
        t, r = self._t, p.search_tpx
        st = np.asarray(state, dtype=np.float64)
        # the window is the tracker's warp over a (t + 2r)-sided grid: the same scale and
        # rotation, r template pixels more on every side
        win = warp_batch(gray, st[None, :], t + 2 * r)[0].reshape(t + 2 * r, t + 2 * r)
        if float(win.std()) < 1e-6:
            c = (float(st[0]), float(st[1]))
            return DriftCheck(c, 0.0, 0.0, -1.0, False)
        res = cv2.matchTemplate(win, first, cv2.TM_CCOEFF_NORMED)
        _, score, _, (jx, iy) = cv2.minMaxLoc(res)
        dy, dx = _subpixel(np.asarray(res, np.float32), iy, jx)
        d = np.array([jx + dx - r, iy + dy - r])
        a = affine_matrices(st[None, :])[0]
        shift = a @ d
        center = (float(st[0] + shift[0]), float(st[1] + shift[1]))
        dt = float(np.hypot(*d))
        ok = bool(score >= p.min_score and dt <= p.eps_tpx)
        return DriftCheck(center, float(np.hypot(*shift)), dt, float(score), ok)


def track_corrected(tracker: object, corrector: DriftCorrector, frame: NDArray[np.uint8] | F32,
                    prior: object = None, mask: object = None) -> tuple[object, DriftCheck]:
    """One search of an IVT/LSST ``tracker`` with drift correction, learning left to the caller:
    ``track``, then ``corrector.correct`` at its answer; an agreed check moves the answer (and the
    particles) to the first template's position (``shift_to``). Returns ``(result, check)``; the
    caller learns ``result`` only when ``check.agreed`` (Matthews et al.'s strategy 3).

    Raises:
        VisionInputError, TrackerStateError: as the tracker's ``track`` and ``shift_to``.
    """
    from edge.vision.base import to_gray_float

    r = tracker.track(frame, prior=prior, mask=mask)  # type: ignore[attr-defined]
    chk = corrector.correct(to_gray_float(frame), r.state)
    if chk.agreed:
        r = tracker.shift_to(frame, r, chk.center)  # type: ignore[attr-defined]
    return r, chk
