"""Vision: the background model and the adaptive-appearance trackers (paper Sec. II.C).

Background
    :class:`~edge.vision.background.BackgroundModel` (OpenCV MOG2 at a low learning rate):
    ``mask = bg.apply(frame)`` -> HxW uint8, 255 = foreground.

Trackers (all follow :class:`~edge.vision.base.Tracker`)
    ``IvtTracker`` (:mod:`edge.vision.ivt`, Ross et al. IJCV 2008), ``LsstTracker``
    (:mod:`edge.vision.lsst`, Wang, Lu & Yang CVPR 2013), ``MilTracker`` (:mod:`edge.vision.mil`,
    OpenCV's ``TrackerMIL``, the peer). Factories ``ivt(n_particles=300, seed=0)``,
    ``lsst(...)``, ``MilTracker(seed=0)``; parameters in
    :class:`~edge.vision.particles.ParticleParams`.

The interface (frames are HxWx3 BGR or HxW grey uint8, or for IVT/LSST an HxW float32 grey
image in [0, 1] that several trackers can share; every coordinate is float pixels, 0-based,
OpenCV's image axes)::

    tracker.init(frame, box)                  # box = (x, y, w, h), top-left corner and size
    result = tracker.track(frame, prior=None, mask=None)   # search only
    tracker.learn(frame, result)              # appearance update with that result
    result = tracker.update(frame, prior, mask)            # = track + learn
    tracker.relocate(box)                     # move the search state, keep the appearance
    tracker.appearance                        # the model's current template (e.g. PCA mean)

``TrackResult`` (frozen): ``box`` (x, y, w, h); ``center`` (cx, cy) = (x + w/2, y + h/2);
``confidence`` in [0, 1]; ``template`` the patch at the box (32x32 float32 grey in [0, 1]);
``histogram`` (32 bins of the template, sum 1) for paper Eq. 2; ``occlusion`` share of occluded
template pixels (LSST); ``state`` the affine pose; ``sample`` what ``learn`` would add.

``prior`` = ``Prior(center_xy=(u, v), sigma_px=s)``: a predicted centre (the IMU projection) with
its 1-sigma uncertainty. ``ParticleParams.prior_fraction`` (0.5) of the particles are drawn from
``N(center_xy, sigma_px^2)``, the rest follow the tracker's own motion model, so a wrong prior
cannot pull the tracker off a target it sees well. ``mask``: a foreground mask (HxW, >0 =
foreground); a particle's weight is multiplied by ``mask_floor + (1 - mask_floor) * fg`` with
``fg`` the foreground share of its box.

The gate (the fusion's) keeps the old appearance when it rejects an update: call ``track``,
compare ``appearance_change(tracker, result)`` (Eq. 2, i.e.
``compare_histograms(result.histogram, histogram(tracker.appearance))``) and the position with
its thresholds, then call ``learn`` or not. ``track`` moves only the search state (particles and
weights); ``learn`` alone changes the appearance. IVT and LSST learn in batches of 5 samples, so
the model changes on every 5th accepted ``learn``; LSST itself also skips samples more than half
occluded. OpenCV MIL learns inside its own search: its ``learn`` is a no-op, it ignores
``prior`` and ``mask``, and ``relocate`` raises (it is the comparison peer, not the product).

Drift correction (:mod:`edge.vision.drift`, Matthews, Ishikawa & Baker, TPAMI 2004): a
``DriftCorrector(DriftParams())`` keeps a part's first template; ``track_corrected(tracker,
corrector, frame, prior, mask) -> (result, check)`` re-aligns it (NCC at the tracker's warp)
around the IVT/LSST answer and, when ``check.agreed``, moves the answer there
(``AffineParticleTracker.shift_to``); the caller learns only agreed results. The fusion loop
uses it (``PipelineParams.drift``); the trackers alone stay the published methods.

Determinism: a tracker's random generator is reset from its ``seed`` by ``init``; the same seed,
frames and calls give bit-identical results. For speed call
:func:`edge.vision.threads.single_thread` once per process (multi-threaded BLAS is 5x slower
on these small products on a loaded board).

Errors: :class:`~edge.vision.base.VisionError` (bad input: ``VisionInputError``; use before
``init``: ``TrackerStateError``; unreadable sequences: ``SequenceError``).
"""

from edge.vision.background import BackgroundModel, BackgroundParams
from edge.vision.base import (
    HIST_BINS,
    Box,
    Prior,
    Tracker,
    TrackerStateError,
    TrackResult,
    VisionError,
    VisionInputError,
    appearance_change,
    compare_histograms,
    histogram,
)
from edge.vision.drift import DriftCheck, DriftCorrector, DriftParams, track_corrected
from edge.vision.ivt import IvtTracker, ivt
from edge.vision.lsst import LsstParams, LsstTracker, lsst
from edge.vision.mil import MilTracker
from edge.vision.particles import ParticleParams
from edge.vision.threads import single_thread

__all__ = [
    "HIST_BINS", "BackgroundModel", "BackgroundParams", "Box", "DriftCheck", "DriftCorrector",
    "DriftParams", "IvtTracker", "LsstParams",
    "LsstTracker", "MilTracker", "ParticleParams", "Prior", "TrackResult", "Tracker",
    "TrackerStateError", "VisionError", "VisionInputError", "appearance_change",
    "compare_histograms", "histogram", "ivt", "lsst", "single_thread", "track_corrected",
]
