"""The per-frame fusion loop (paper Fig. 1 and Sec. II.C), the same code live and offline.

Per IMU sample the orientation stage (:class:`ImuFront`) updates the segment orientations. Per
camera frame (:meth:`FusionPipeline.step`):

1. background mask (MOG2, on a downscaled copy of the frame for speed; the trackers' mask
   weighting only needs the foreground share of each particle's box);
2. the UKF predicts with the IMU's new orientations (Eqs. 3, 5) and gives the predicted 2D joints;
3. each part's tracker searches around that prediction (``Prior``); once the camera is solved
   (``PipelineParams.drift``, on; the templates were put back to the first frame's then,
   ``PipelineParams.reset_appearance``) its answer is re-aligned with the part's first-frame
   template and only an agreeing answer is corrected and learnt (:mod:`edge.vision.drift`);
4. the gate (three conditions, :mod:`edge.fusion.gating`) decides per part whether the new
   appearance is learnt and its position measured (once the camera is calibrated, the
   appearance learns from one accepted answer in ``PipelineParams.learn_after_calibration``,
   ten by default: see there); rejected parts keep their old template and
   fall back to the IMU-predicted position (their tracker is moved there); an accepted part whose
   answer is off the subject's colours (:mod:`edge.vision.colour`, learnt on the first frame) is
   treated as rejected too (``FrameResult.off_body_rejected``);
5. the UKF updates with the accepted parts (Eqs. 4, 6) and outputs the fused 3D pose and 2D joints;
6. during a gate lock-out the silhouette check (:mod:`edge.fusion.silhouette`) places the IMU
   pose on the subject's colours and moves a root that is more than a shoulder width off.

Start-up. Tracking is initialised from first-frame boxes (given, from ground truth in an
evaluation, as in the paper) or, with a known camera, from the projected IMU pose
(:func:`boxes_from_pose`). The camera: as in the paper, the projection matrix comes from the first
frames' tracked 2D joints and the IMU's 3D pose by DLT. The IMUs do not say where the subject
stands, so the DLT is the free-root variant (:func:`edge.camera_model.dlt_free_root`), and the
world origin is the root at the first calibration frame. Until the camera is solved the output is
the trackers' positions (gated by conditions 1 and 3 only: condition 2 needs a projection), kept
on their parts by :mod:`edge.fusion.calib_guide` (a weak-perspective camera fitted on the
accepted calibration points predicts each part from the IMU pose; the trackers search around it
and a part far from it is left out of the calibration and moved back onto it). Optionally
(``PipelineParams.resolve``, off) the camera is solved again over a longer window once the fused
loop runs and adopted only when held-out frames say it is better (:mod:`edge.fusion.recalib`).
Live, the first solve runs beside the loop and is taken when it is ready
(``PipelineParams.solve_lag_frames``), so the loop keeps publishing while it solves.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from edge import quat
from edge.camera_model import (
    CameraModel,
    CameraModelError,
    DltAccumulator,
    DltParams,
    FreeRootSolution,
)
from edge.fusion import gating
from edge.fusion.arm_silhouette import (
    ArmLineParams,
    SegmentLine,
    elbow_from_lines,
    segment_line,
)
from edge.fusion.calib_guide import CalibrationGuide, GuideParams
from edge.fusion.gating import GateDecision, GateParams
from edge.fusion.ground import (
    GroundParams,
    MotionMask,
    find_feet,
    standing_root_height_m,
    stature_m,
)
from edge.fusion.recalib import Recalibrator, ResolveDecision, ResolveParams, root_for_pixels
from edge.fusion.silhouette import SilhouetteParams, check_root
from edge.fusion.structure import StructureParams, noise_shape, scene_reference, structure_tensor
from edge.fusion.ukf import PoseUKF, UkfParams, lean_drop_m
from edge.skeleton import TRACKED_ROWS, Skeleton
from edge.types import JOINTS, SEGMENTS, SubjectMeasurements
from edge.vision.background import BackgroundParams
from edge.vision.colour import ColourModel, ColourParams
from edge.vision.drift import DriftCorrector, DriftParams, track_corrected
from edge.vision.skin import HAND_FRACTION_OF_STATURE, SkinParams, find_hands, skin_share

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]
Box = tuple[float, float, float, float]


class PipelineError(RuntimeError):
    """The loop was used out of order (a frame before start) or given unusable input."""


#: PipelineParams.learn_after_calibration's default (see there)
LEARN_AFTER_CALIBRATION = 10


@dataclass(frozen=True)
class PipelineParams:
    """Everything the loop needs besides the subject. Pixel values are for the full frame.

    ``tracker``: "lsst" (the paper's choice), "ivt" or "mil". ``n_particles``: per tracker.
    ``prior_sigma_min_px``/``prior_sigma_max_px``: bounds of the prior sd handed to the trackers
    (the UKF's predicted spread in pixels otherwise). ``relocate_after_frames``: a part not used
    for this many frames in a row is taken as lost and its tracker is moved to the fused
    (IMU-predicted) position (re-acquisition); until then it keeps tracking from its own
    position. 0 (default): moved on the first rejection. A later move avoids a lock-out (a
    tracker moved onto a fused pose that is off reads as jumping when it re-finds its part, so
    condition 2 rejects it again), but on the rig it kept drifting trackers and measured worse
    (first 400 frames, ours mean px, 5 against 0: short_test 21.6 / 17.8, wash_self 38.0 / 35.4,
    punch_walking 41.5 / 49.8, bend_scoop_lift 89.5 / 59.1, v_wash 50.4 / 37.4).
    ``lockout_frames``: after this many frames in a row with fewer than two parts used, the
    gate is taken as locked out (conditions 2 and 3 compare with a fused pose that is off; see
    :meth:`FusionPipeline._step_fused`): for one frame it judges the trackers by their own
    motion (conditions 1 and 3 against their previous raw answers, 2 vacuous, as while
    calibrating) and the UKF's covariance is re-inflated. None (default): never; with 25 it
    fired on bend_scoop_lift and v_wash, whose trackers were really lost, and made them worse
    (first 400 frames, ours 143.8 -> 196.5 and 42.7 -> 52.7 px; the other four never fired).
    ``calib_guide``: the calibration-window guide's parameters (None: off, the trackers then
    search with no prior until the camera is solved and nothing is left out but the gate's
    rejections); see :mod:`edge.fusion.calib_guide` for what it changed on the rig.
    ``ground``: the ground cue (:mod:`edge.fusion.ground`: the image of the feet, the lowest
    foreground under the body, measures the root's floor position; None: off). It feeds the
    fused filter and the IMU-only baseline's root filter alike, each searching around its own
    predicted root.
    ``background``: the MOG2 background model's parameters (its camera-gain compensation:
    :mod:`edge.vision.background`).
    ``resolve``: a later re-solve of the self-calibrated camera over a longer window, adopted
    only when held-out frames say it is better (:mod:`edge.fusion.recalib`; None: off).
    ``solve_lag_frames``: 0 (offline, the evaluation: deterministic): the first camera solve
    runs in the loop on the frame it is due. N > 0 (live: the service's
    ``fusion.background_solve_frames``, 250): it runs in a background thread on a copy of the
    accumulated frames while the calibration guide goes on, and is taken on the first frame it
    is ready on, at the latest N frames after it started (joined then); the filter starts at
    that frame's root, placed on its accepted parts through the new camera. A solve takes 1-4 s
    here and several times that on a small board: in the loop, the fusion published nothing
    meanwhile. Live, when it is taken depends on the machine's speed (as which frames the
    service has time to fuse already does).
    ``drift``: drift correction of the IVT/LSST trackers against their first-frame templates
    (:mod:`edge.vision.drift`, Matthews et al. 2004): after each search the first template is
    re-aligned around the answer; when the two agree the corrected position is the part's
    measurement and the appearance learns there, otherwise the appearance is not updated (and,
    with ``DriftParams.reject_disagree``, the part is not used). On by default since session 9,
    once the camera is solved (``DriftParams(in_calibration=False)``: while calibrating the
    trackers must follow the subject with nothing to hold them), together with
    ``reset_appearance``; None: off. The trackers alone of the evaluation never use it.
    ``silhouette``: re-acquisition of a locked-out body from its silhouette
    (:mod:`edge.fusion.silhouette`; on by default since session 6, None: off): after a run of
    frames with fewer than two parts used, the root is moved to where the silhouette search puts
    the IMU pose when that is more than a shoulder width away, for the fused and the IMU-only
    filters alike. ``colour``: the subject's colour model (:mod:`edge.vision.colour`; on by
    default, None: off; not made for grey frames), learnt on the first frame's boxes; it gives
    the silhouette check its mask (else the MOG2 mask), refuses accepted parts off the subject
    (``ColourParams.on_body_widths``) and, with
    ``ColourParams.combine`` "or" / "replace", the trackers' foreground prior too (measured
    worse: it pulls the part boxes into the shirt).
    ``box_m``: side
    of a part's box in metres at
    the subject when boxes are derived from the pose. ``mog_downscale``: MOG2 runs on the frame
    shrunk by this factor (1: full size). ``seed_headings``: start the UKF's arm error rotations
    from the heading offsets the calibration estimated (else from zero); with the two-timescale
    error model (``UkfParams.heading_learn_tau_s``) they seed its slow offsets instead, as does a
    known-camera start's ``e0``. Off: re-measured with offsets that persist it was worse (mean px
    over ten runs, elbow-angle error doubled; edge/fusion/README.md).
    ``learn_after_calibration``: once the camera is calibrated (the UKF runs), a part's
    appearance learns from one accepted answer in this many (10; 1: every one, the paper's; 0:
    none: the templates stay as calibrated, see ``reset_appearance``). While calibrating every
    accepted answer is learnt (the trackers must follow the subject there with no IMU prediction
    to fall back on). Learning at every answer the gate accepts lets the templates drift with
    what the gate lets through (answers that move like the prediction they are searched around):
    on the training scenario (short_test, 400 frames, tracker seed 0) the fused answers were a
    median 15.6 px from the truth with it and 9.9 px with one in ten (wash_self 23.0 / 17.5),
    and over forty runs the mean error fell from 22.2 to 19.4 px (measured in
    edge/fusion/README.md, session 8; a departure from the paper). Either way the fused answers'
    error follows the prediction's (slope 0.7-1.0, :meth:`edge.fusion.evaluate.RunResult
    .measurement_echo`): they still say little about the prediction's own error.
    ``reset_appearance`` (on by default since session 9): when the camera is solved, every
    tracker's appearance model (and the gate's condition-1 histogram) is put back to the one
    made on the first frame's boxes, so the fused loop starts from templates centred on their
    parts rather than from what the calibration window's learning drifted them to (IVT/LSST:
    ``appearance_snapshot`` / ``restore_appearance``; a tracker without them is left alone).
    Both it and ``drift`` apply only after a start from given boxes
    (:meth:`FusionPipeline.start` says why). With ``drift`` the appearance then learns only
    answers the first template confirms (one in ``learn_after_calibration`` of those). Forty
    runs (edge/fusion/README.md, session 9): the fused mean error 24.2 -> 23.0 px, ours below
    IMU-only on 154 of 240 joints against 132; without the drift check (learning one in ten
    unconfirmed) a run blew up to 114 px, and with no learning at all after the reset the first
    frame's look of a subject bent over could not be left (133 px).
    ``structure``: the measurement noise of each used part shaped by its answer patch's
    structure tensor (:mod:`edge.fusion.structure`; None: off): raised along the directions in
    which the patch localises less than the scene's first-frame parts typically do, in the
    fused and the IMU-only filters alike.
    ``agreed_variance`` / ``disagreed_variance``: with ``drift``, a used part's measurement
    variance is multiplied by the first while its first-template check agreed on this frame
    and by the second while it disagreed (None: unchanged; a part with no check made keeps its
    variance), in both filters. The agreeing answers the gate passes are the better ones (the
    four shipped scenarios, tracker seed 0: median 3.4-8.8 px from the truth against 9.1-17.1
    px for the disagreeing ones, the prediction 5.3-9.3 and 9.7-19.7 px there). Off: forty runs
    did not settle it (edge/fusion/README.md, session 10: 0.25 gave 21.8 px against 23.0, but
    0.5 gave 25.4 and 0.1 22.6, fewer joints below IMU-only each time).
    ``skin``: the hands measured by their skin colour (:mod:`edge.vision.skin`; on by default
    since session 12, None: off): on a colour camera, each hand whose first-frame box shows
    skin is measured as the skin blob nearest its predicted centre, and that measurement (the
    centroid less the predicted wrist-to-hand-centre offset, sd ``SkinParams.sd_px``) replaces
    the hand tracker's answer in the update of both filters; the hand trackers still run (the
    gate's third condition and the logs use them). Eighty 400-frame runs (ten scenarios,
    tracker seeds 0-7): ours 22.4 -> 15.9 px, IMU-only 22.5 -> 20.6, joints below IMU-only
    291 -> 408 of 480; worse on other skin tones in one scenario of two (fusion README).
    ``arm_lines``: the elbows from the arms' silhouettes on the subject colour mask
    (:mod:`edge.fusion.arm_silhouette`; on by default since session 15, None: off; needs
    ``colour``): where a forearm is seen against the room, its centre line measures the elbow
    across that line, and the measurement replaces the elbow tracker's answer in both filters'
    updates. Eighty 400-frame runs (ten scenarios, tracker seeds 0-7), paired against the same
    code without it: ours -1.07 +- 0.41 px (better on 54), joints below IMU-only 450 against
    421 of 480 (fusion README).
    """

    tracker: str = "lsst"
    n_particles: int = 120
    gate: GateParams = field(default_factory=GateParams)
    ukf: UkfParams = field(default_factory=UkfParams)
    dlt: DltParams = field(default_factory=DltParams)
    prior_sigma_min_px: float = 5.0
    prior_sigma_max_px: float = 25.0
    box_m: float = 0.2
    mog_downscale: int = 4
    seed: int = 0
    seed_headings: bool = False
    relocate_after_frames: int = 0
    lockout_frames: int | None = None
    calib_guide: GuideParams | None = field(default_factory=GuideParams)
    ground: GroundParams | None = None
    resolve: ResolveParams | None = None
    background: BackgroundParams = field(default_factory=BackgroundParams)
    drift: DriftParams | None = field(default_factory=lambda: DriftParams(in_calibration=False))
    colour: ColourParams | None = field(default_factory=ColourParams)
    silhouette: SilhouetteParams | None = field(default_factory=SilhouetteParams)
    solve_lag_frames: int = 0
    learn_after_calibration: int = LEARN_AFTER_CALIBRATION
    structure: StructureParams | None = None
    reset_appearance: bool = True
    agreed_variance: float | None = None
    disagreed_variance: float | None = None
    skin: SkinParams | None = field(default_factory=SkinParams)
    arm_lines: ArmLineParams | None = field(default_factory=ArmLineParams)

    def __post_init__(self) -> None:
        if self.solve_lag_frames < 0:
            raise ValueError(f"solve_lag_frames must be >= 0, got {self.solve_lag_frames}")
        for name in ("agreed_variance", "disagreed_variance"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive variance factor or None, got {v}")
        if self.learn_after_calibration < 0:
            raise ValueError(f"learn_after_calibration must be >= 0 (0: never, 1: every "
                             f"accepted answer), got {self.learn_after_calibration}")


_FRAME_S = 0.04  # s, the nominal frame period (25 fps) the start-up velocity is taken at
_WALK_MPS = 2.0  # m/s, a brisk walk: how far a root may have moved during a background solve
_REACH_M = 0.3  # m, plus the solve's own uncertainty of that root


class _BackgroundSolve:
    """One camera solve on a copy of the accumulator in a daemon thread.

    Taken on the first frame it is ``done`` on, at the latest on frame ``take_at`` (``result``
    then blocks until it is). The result is the solution or the CameraModelError."""

    def __init__(self, acc: DltAccumulator,
                 solve: Callable[[DltAccumulator], FreeRootSolution], take_at: int) -> None:
        import copy
        import threading

        self.take_at = take_at
        self._acc = copy.deepcopy(acc)
        self._out: FreeRootSolution | CameraModelError | None = None
        self._thread = threading.Thread(target=self._run, args=(solve,), daemon=True,
                                        name="kinefuse-camera-solve")
        self._thread.start()

    def _run(self, solve: Callable[[DltAccumulator], FreeRootSolution]) -> None:
        try:
            self._out = solve(self._acc)
        except CameraModelError as exc:
            self._out = exc
        except Exception as exc:  # noqa: BLE001 - reported in the loop as a refused solve
            self._out = CameraModelError(f"the camera solve failed: {exc!r}")

    def done(self) -> bool:
        return not self._thread.is_alive()

    def result(self) -> FreeRootSolution | CameraModelError:
        self._thread.join()
        assert self._out is not None
        return self._out


@dataclass(frozen=True)
class FrameResult:
    """The loop's output for one frame (pixels full-frame, metres in the camera's world frame).

    ``fused_px`` (6, 2) JOINTS order; ``fused_3d`` (8, 3) MODEL_JOINTS order (None while
    calibrating); ``tracked_px`` the trackers' raw answers; ``predicted_px`` the IMU prediction
    before the update (None while calibrating); ``imu_only_px``/``imu_only_3d``: the IMU
    orientations without vision correction, placed at a root estimated from the same gated parts
    (the baseline); ``gates`` one decision per part (the paper's three conditions);
    ``orientations`` fused (5, 4); ``used`` the parts the UKF took; ``innovation_rejected`` and
    ``off_body_rejected`` the parts the gate accepted but the UKF's innovation check or the
    subject colour check (``ColourParams.on_body_widths``) refused. ``skin_measured``: the hands
    the UKF was given the skin cue's measurement for instead of their tracker's answer
    (``PipelineParams.skin``; ``used`` and ``innovation_rejected`` then say what became of it).
    ``lines_measured``: the elbows measured by the arm line cue (``PipelineParams.arm_lines``)
    instead of their tracker's answer, likewise.
    """

    seq: int
    t_ns: int
    calibrated: bool
    fused_px: F64
    tracked_px: F64
    confidence: F64
    gates: tuple[GateDecision, ...]
    fused_3d: F64 | None = None
    predicted_px: F64 | None = None
    imu_only_px: F64 | None = None
    imu_only_3d: F64 | None = None
    orientations: F64 | None = None
    used: tuple[str, ...] = ()
    innovation_rejected: tuple[str, ...] = ()
    off_body_rejected: tuple[str, ...] = ()
    skin_measured: tuple[str, ...] = ()
    lines_measured: tuple[str, ...] = ()


TrackerFactory = Callable[[str, int], object]


def single_thread_blas() -> None:
    """One BLAS thread for numpy's and scipy's bundled OpenBLAS (and OpenCV).

    The loop's matrices are small; a multi-threaded BLAS only spins on them, and on a loaded
    2-core machine one 263x71 SVD in the calibration took 0.3 s instead of 3 ms (measured here).
    """
    import ctypes
    import glob
    import os

    from edge.vision import single_thread

    single_thread()
    try:
        import scipy
    except ImportError:  # pragma: no cover - scipy is a runtime dependency
        return
    libs = os.path.join(os.path.dirname(os.path.dirname(scipy.__file__)), "scipy.libs")
    for path in glob.glob(os.path.join(libs, "*openblas*.so*")):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                    "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn(ctypes.c_int(1))
                break


def make_tracker(kind: str, n_particles: int = 200, seed: int = 0) -> object:
    """A tracker of the vision layer by name ("lsst", "ivt", "mil")."""
    from edge import vision

    if kind == "lsst":
        return vision.lsst(n_particles=n_particles, seed=seed)
    if kind == "ivt":
        return vision.ivt(n_particles=n_particles, seed=seed)
    if kind == "mil":
        return vision.MilTracker(seed=seed)
    raise PipelineError(f"unknown tracker {kind!r}; choose lsst, ivt or mil")


def box_around(center: tuple[float, float] | F64, side_px: float) -> Box:
    s = float(max(side_px, 12.0))
    return (float(center[0]) - s / 2, float(center[1]) - s / 2, s, s)


def pixels_per_metre_from_2d(uv: F64, subject: SubjectMeasurements) -> float:
    """A rough image scale from one frame's six joints (no camera yet): the longest limb in pixels
    over its length in metres (the least foreshortened one says the most)."""
    j = {n: uv[i] for i, n in enumerate(JOINTS)}
    pairs = [("left_shoulder", "right_shoulder", subject.shoulder_width_m)]
    for side in ("left", "right"):
        pairs += [(f"{side}_shoulder", f"{side}_elbow", subject.upper_arm_m),
                  (f"{side}_elbow", f"{side}_hand", subject.forearm_m)]
    return float(max(np.linalg.norm(j[a] - j[b]) / m for a, b, m in pairs))


def boxes_from_points(uv: F64, subject: SubjectMeasurements, box_m: float = 0.2) -> dict[str, Box]:
    """First-frame boxes centred on given joint pixels (6, 2), sized from the body's image scale."""
    side = box_m * pixels_per_metre_from_2d(uv, subject)
    return {n: box_around(uv[i], side) for i, n in enumerate(JOINTS)}


def boxes_from_pose(camera: CameraModel, skeleton: Skeleton, q: F64, root: F64,
                    box_m: float = 0.2) -> dict[str, Box]:
    """Boxes for the six parts from the projected IMU pose (automatic initialisation)."""
    joints = skeleton.forward(q, root)
    uv = camera.project(joints[list(TRACKED_ROWS)])
    scale = camera.jacobian_scale(joints[list(TRACKED_ROWS)])
    return {n: box_around(uv[i], box_m * float(scale[i])) for i, n in enumerate(JOINTS)}


class FusionPipeline:
    """The loop. ``start(frame, q, boxes)`` once, then ``step(frame, q)`` per frame.

    ``q`` (5, 4) are the segment orientations (after sensor-to-segment calibration) at the frame's
    capture time. ``camera``: a known camera (skips the DLT); ``K``/``dist``: known intrinsics
    (the DLT becomes a PnP). ``tracker_factory(joint, seed)`` overrides the tracker choice.
    ``solver(accumulator)``: solves the camera instead of ``accumulator.solve()`` (same result,
    raising CameraModelError alike; the evaluation shares one solve between two pipelines).
    Constructing one limits the process's BLAS and OpenCV to one thread
    (:func:`single_thread_blas`).
    """

    def __init__(self, subject: SubjectMeasurements, params: PipelineParams | None = None,
                 camera: CameraModel | None = None, K: F64 | None = None,
                 dist: F64 | None = None, tracker_factory: TrackerFactory | None = None,
                 with_imu_only: bool = True,
                 solver: Callable[[DltAccumulator], FreeRootSolution] | None = None) -> None:
        from edge.vision import BackgroundModel

        single_thread_blas()
        self.subject = subject
        self.params = params or PipelineParams()
        self.skeleton = Skeleton(subject)
        self.camera = camera
        self._acc = DltAccumulator(self.params.dlt, K=K, dist=dist)
        self._guide: CalibrationGuide | None = None
        self.guide_drifted = np.zeros(len(JOINTS), dtype=np.int64)  # parts judged drifted
        self._next_solve_frame = 0  # a refused solve waits dlt.retry_frames before the next
        # the first solve in a background thread (PipelineParams.solve_lag_frames), until taken
        self._pending_solve: _BackgroundSolve | None = None
        # the camera solve (DltAccumulator.solve unless given: the evaluation's two pipelines
        # on the same frames share one, edge.fusion.evaluate)
        self._solver = solver
        self._factory = tracker_factory or (
            lambda joint, seed: make_tracker(self.params.tracker, self.params.n_particles, seed))
        # the built-in IVT/LSST trackers take one float32 grey frame and one mask integral
        # image shared by all six (each would make its own from the 720x576 frame and mask:
        # ~0.5 and ~0.6 ms, six times a frame)
        self._share_grey = tracker_factory is None and self.params.tracker in ("lsst", "ivt")
        self._bg = BackgroundModel(self.params.background)
        self._trackers: dict[str, object] = {}
        self._hist: dict[str, NDArray[np.float32]] = {}
        self._ukf: PoseUKF | None = None
        self._imu_only: PoseUKF | None = None
        self._with_imu_only = with_imu_only
        self._prev_px: F64 | None = None  # previous position estimates (the output)
        self._prev_track: F64 | None = None  # the trackers' previous positions (gate input)
        self._prev_proj: F64 | None = None  # previous projected pose
        self._unused_run = np.zeros(len(JOINTS), dtype=np.int64)  # frames in a row not used
        self._drift: dict[str, DriftCorrector] = {}  # per part, with PipelineParams.drift
        self._drift_ok = np.ones(len(JOINTS), dtype=bool)  # this frame's answer may be learnt
        self._drift_agree = np.ones(len(JOINTS), dtype=bool)  # its check agreed (or none made)
        self._drift_made = np.zeros(len(JOINTS), dtype=bool)  # a check was made this frame
        #: answers offered for learning per part since calibration (learn_after_calibration)
        self._offered = np.zeros(len(JOINTS), dtype=np.int64)
        #: drift checks made / agreed per part since start (PipelineParams.drift)
        self.drift_checked = np.zeros(len(JOINTS), dtype=np.int64)
        self.drift_agreed = np.zeros(len(JOINTS), dtype=np.int64)
        self._prev_raw: F64 | None = None  # the trackers' raw answers on the previous frame
        self._lock_run = 0  # frames in a row with fewer than two parts used
        self.lockout_breaks = 0  # how often the gate lock-out was broken (diagnostics)
        self._t_prev: int | None = None
        self._frame_index = 0
        self.calibration_info: dict[str, object] = {}
        self._first_app: dict[str, tuple[object, NDArray[np.float32]]] = {}
        #: whether the first-frame templates anchor the trackers (given boxes; see start)
        self.anchored = False
        self._structure_ref = float("nan")  # PipelineParams.structure: the first frame's reference
        self._recal: Recalibrator | None = None
        self.resolve_log: list[dict[str, object]] = []  # the re-solves' decisions
        self.last_mask: NDArray[np.uint8] | None = None
        self.feet_found = 0  # frames x filters with a ground cue (diagnostics)
        self._motion = MotionMask(self.params.ground) if self.params.ground is not None else None
        self._motion_mask: NDArray[np.uint8] | None = None
        self._colour = ColourModel(self.params.colour) if self.params.colour is not None else None
        self._frame_bgr: NDArray[np.uint8] | None = None  # this frame in colour (the check)
        self.off_body_rejected = 0  # parts refused as off the body since start (diagnostics)
        #: PipelineParams.skin: per hand whether the skin cue is on (a colour first frame
        #: showing skin in the hand's box), its measurements fused and its refusals by reason
        self.skin_hands = np.zeros(2, dtype=bool)
        self.skin_used = np.zeros(2, dtype=np.int64)
        self.skin_refused: dict[str, int] = {}
        #: the skin-measured wrists of this frame (pixels), for the arm silhouette cue
        self._skin_wrists: dict[str, F64] = {}
        #: PipelineParams.arm_lines: per elbow the measurements made, per segment line not
        #: found the reason (edge.fusion.arm_silhouette.segment_line)
        self.arm_lines_used = np.zeros(2, dtype=np.int64)
        self.arm_lines_refused: dict[str, int] = {}
        #: this frame's forearm lines per elbow they measured (the IMU-only filter's update)
        self._elbow_lines: dict[str, list[SegmentLine]] = {}
        #: the parts the subject colour check applies to (ColourParams.on_body_widths): those
        #: on the subject's colours on the first frame
        self.on_body_parts = np.ones(len(JOINTS), dtype=bool)
        self._sil_last = -(10**9)  # frame of the last silhouette check (PipelineParams.silhouette)
        #: the last silhouette checks' decisions (SilhouetteDecision.as_dict plus the filter
        #: name), bounded for a long session; the counts below are not
        self.silhouette_log: deque[dict[str, object]] = deque(maxlen=1000)
        #: per filter ("ours", "imu_only"): [checks made, roots moved] since start
        self.silhouette_counts: dict[str, list[int]] = {"ours": [0, 0], "imu_only": [0, 0]}
        self._sil_mask: tuple[int, NDArray[np.uint8]] | None = None  # (frame, colour mask)

    # --- helpers --------------------------------------------------------------------------------
    @property
    def calibrated(self) -> bool:
        return self._ukf is not None

    @property
    def ukf(self) -> PoseUKF | None:
        return self._ukf

    def _mask(self, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        k = self.params.mog_downscale
        if k <= 1:
            self.last_mask = self._bg.apply(image)
            return self.last_mask
        h, w = image.shape[:2]
        small = np.asarray(cv2.resize(image, (w // k, h // k), interpolation=cv2.INTER_AREA),
                           dtype=np.uint8)
        m = self._bg.apply(small)
        self.last_mask = np.asarray(cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST))
        return self.last_mask

    def learn_background(self, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """Feed a frame to the background model before :meth:`start` and return its foreground
        mask (full size, 255 foreground): the automatic start (:mod:`edge.fusion.autostart`)
        looks for the subject in it, and the model the trackers use has then learnt the
        background already."""
        return self._mask(image)

    def _appearance_hist(self, joint: str) -> NDArray[np.float32]:
        from edge.vision import histogram

        tr = self._trackers[joint]
        return histogram(tr.appearance)  # type: ignore[attr-defined]

    # --- start ----------------------------------------------------------------------------------
    def start(self, image: NDArray[np.uint8], t_ns: int, q: F64,
              boxes: Mapping[str, Box] | None = None, root: F64 | None = None,
              e0: F64 | None = None) -> FrameResult:
        """Initialise the trackers on the first frame.

        ``boxes`` per joint (x, y, w, h); without them the camera must be known and ``root`` given
        (boxes from the projected IMU pose). Raises PipelineError otherwise. ``e0`` (5, 3): with
        a known camera, the UKF's starting world-frame error rotations (the pose is
        ``exp(e0) q``; the automatic start's heading offsets), zeros when None.

        The first-template anchor (``PipelineParams.drift``, ``reset_appearance``) is taken only
        from given boxes: boxes projected from the IMU pose are off their joints by the pose's
        and root's error (9-35 px in ``edge.fusion.autostart_eval``), and holding the trackers
        to them measured worse (the automatic start's live test: 37.1 -> 40.5 px).
        """
        self.anchored = boxes is not None
        if boxes is None:
            if self.camera is None or root is None:
                raise PipelineError(
                    "first-frame boxes are needed until the camera is calibrated (or pass a "
                    "known camera and the root position)")
            qb = q if e0 is None else quat.mul(
                quat.from_rotvec(np.asarray(e0, dtype=np.float64)), q)
            boxes = boxes_from_pose(self.camera, self.skeleton, qb, root, self.params.box_m)
        missing = [j for j in JOINTS if j not in boxes]
        if missing:
            raise PipelineError(f"first-frame boxes missing for {missing}")
        self._mask(image)
        if self._colour is not None and image.ndim == 3:
            c0 = np.array([[b[0] + b[2] / 2, b[1] + b[3] / 2] for b in (boxes[j] for j in JOINTS)])
            self._colour.learn(image, c0)
            cp = self._colour.params
            if cp.on_body_widths is not None:
                # a part the first frame does not show on the subject's colours is not checked
                width = float(np.linalg.norm(c0[JOINTS.index("left_shoulder")]
                                             - c0[JOINTS.index("right_shoulder")]))
                tol = cp.on_body_widths * max(width, 1.0)
                self.on_body_parts = self._colour.off_body_px(image, c0, tol) <= tol
        self.skin_hands[:] = False
        if self.params.skin is not None:
            self._skin_start(image, boxes)
        if self._acc.image_size is None:
            self._acc.image_size = (int(image.shape[1]), int(image.shape[0]))
        self._drift = {}
        self._first_app = {}
        for i, j in enumerate(JOINTS):
            tr = self._factory(j, self.params.seed + 17 * i)
            tr.init(image, tuple(float(v) for v in boxes[j]))  # type: ignore[attr-defined]
            self._trackers[j] = tr
            self._hist[j] = self._appearance_hist(j)
            if (self.params.reset_appearance and self.anchored
                    and hasattr(tr, "appearance_snapshot")):
                self._first_app[j] = (tr.appearance_snapshot(), self._hist[j].copy())
            if self.params.drift is not None and self.anchored and hasattr(tr, "shift_to"):
                from edge.vision.base import to_gray_float
                from edge.vision.particles import state_from_box

                t = int(tr.params.template)  # type: ignore[attr-defined]
                dc = DriftCorrector(self.params.drift)
                dc.start(to_gray_float(image), state_from_box(boxes[j], t), t)
                self._drift[j] = dc
        if self.params.structure is not None:
            from edge.vision.base import to_gray_float

            g0 = to_gray_float(image)
            self._structure_ref = scene_reference(
                [structure_tensor(g0, boxes[j]) for j in JOINTS])
        self._drift_ok[:] = True
        self._drift_agree[:] = True
        self.drift_agreed[:] = 0
        self.drift_checked[:] = 0
        centers = np.array([[b[0] + b[2] / 2, b[1] + b[3] / 2] for b in (boxes[j] for j in JOINTS)])
        self._prev_px = centers
        self._prev_track = centers.copy()
        self._t_prev = int(t_ns)
        self._frame_index = 0
        self._next_solve_frame = 0
        self._pending_solve = None  # an earlier session's background solve is dropped
        self._unused_run[:] = 0
        self._prev_raw = centers.copy()
        self._lock_run = 0
        self._guide = (CalibrationGuide(self.params.calib_guide)
                       if self.params.calib_guide is not None else None)
        self.guide_drifted[:] = 0
        if self.camera is not None:
            self._start_filter(self.camera, q, root if root is not None else np.zeros(3),
                               np.zeros(3), floor_z=None,
                               e0=None if e0 is None else np.asarray(e0, dtype=np.float64),
                               known_camera=True)
        else:
            self._acc.add(0, self._standing_relative(q), centers, None,
                          *self.skeleton.arm_bones(q))
        return FrameResult(0, int(t_ns), self.calibrated, centers.copy(), centers.copy(),
                           np.ones(len(JOINTS)), ())

    def _relative(self, q: F64) -> F64:
        return self.skeleton.relative(q)[list(TRACKED_ROWS)]

    def _drop(self, q: F64) -> F64:
        """The root's expected drop below a standing root at the lean of ``q``, as a vector
        (0, 0, drop) m (zero unless ``UkfParams.root_drop_m``; :func:`lean_drop_m`)."""
        k = self.params.ukf.root_drop_m
        d = 0.0 if k is None else lean_drop_m(self.skeleton, q, k)
        return np.array([0.0, 0.0, d])

    def _standing_relative(self, q: F64) -> F64:
        """The tracked joints relative to the *standing* root, the root raised by its expected
        drop (:meth:`_drop`; the joints are that much lower relative to it). The camera solve,
        the calibration guide and the re-solve take these, so their per-frame roots are
        standing roots, which the solve's floor prior ties to one height whatever the subject's
        lean while calibrating (wash_self bends 87 deg there, the root 0.19 m down); the UKF's
        height prior is then relative to a standing root too (``PoseUKF(floor_drop_m=0)``).
        Without ``root_drop_m`` the same as :meth:`_relative`."""
        return self._relative(q) - self._drop(q)

    def _start_filter(self, camera: CameraModel, q: F64, root: F64, vel: F64,
                      floor_z: float | None, e0: F64 | None = None,
                      known_camera: bool = False) -> None:
        self.camera = camera
        feet_z = None
        if self.params.ground is not None:
            # the floor is a standing root's height below the calibration root (anthropometry;
            # the filters refine it as a state)
            z0 = float(np.asarray(root)[2]) if floor_z is None else float(floor_z)
            feet_z = z0 - standing_root_height_m(self.subject)
        up = self.params.ukf
        if up.heading_learn_torso is None:
            # the torso learns a heading offset only against a known camera: a self-calibrated
            # one has absorbed the torso IMU's offset into its rotation (see UkfParams)
            up = replace(up, heading_learn_torso=known_camera)
        heading0 = None
        if e0 is not None and self.params.ukf.heading_learn_tau_s is not None:
            # a starting heading offset (the camera solve's arm headings, the automatic start's
            # torso and arm headings) is a persistent one: with the two-timescale error model it
            # seeds the slow offsets, which do not revert to the IMU, and only the tilt part (none
            # today) starts the fast error
            e0 = np.asarray(e0, dtype=np.float64).reshape(len(SEGMENTS), 3).copy()
            heading0 = e0[:, 2].copy()
            e0[:, 2] = 0.0
        # the floor height given is a standing root's (the solve's world, _standing_relative);
        # a root given without one (known camera) is at this frame's lean
        ref_drop = 0.0 if floor_z is not None else None
        self._ukf = PoseUKF(self.subject, camera, root, q, up, floor_z_m=floor_z,
                            vel0=vel, e0=e0, heading0=heading0, feet_z_m=feet_z,
                            floor_drop_m=ref_drop)
        if self._with_imu_only:
            # the baseline's root filter gets the same root model (height prior, ground cue) and
            # camera but no heading offsets: the IMU orientations without vision's correction,
            # so the comparison isolates that correction (see edge.fusion.evaluate)
            self._imu_only = PoseUKF(self.subject, camera, root, q,
                                     replace(self.params.ukf, correct_orientation=False),
                                     floor_z_m=floor_z, vel0=vel, feet_z_m=feet_z,
                                     floor_drop_m=ref_drop)
        self._prev_proj = self._ukf.predicted_pixels()

    # --- per frame ------------------------------------------------------------------------------
    def step(self, image: NDArray[np.uint8], t_ns: int, q: F64) -> FrameResult:
        """One camera frame at ``t_ns`` with segment orientations ``q`` (5, 4) at that time."""
        if not self._trackers or self._prev_px is None or self._t_prev is None:
            raise PipelineError("step() before start()")
        q = quat.normalize(np.asarray(q, dtype=np.float64))
        if q.shape != (len(SEGMENTS), 4):
            raise PipelineError(f"segment orientations must be (5, 4), got {q.shape}")
        self._frame_index += 1
        dt = max((int(t_ns) - self._t_prev) * 1e-9, 1e-3)
        self._t_prev = int(t_ns)
        mask = self._mask(image)
        self._frame_bgr = image if image.ndim == 3 else None
        if self._colour is not None and self._colour.ready and self._frame_bgr is not None:
            cp = self._colour.params
            if cp.relearn_every and self._frame_index % cp.relearn_every == 0:
                self._colour.relearn(image, self._prev_px)
            if cp.combine != "none":
                cmask = self._colour.mask(image)
                mask = cmask if cp.combine == "replace" else np.maximum(mask, cmask)
        if self._share_grey:
            from edge.vision.base import MaskIntegral, to_gray_float

            # what each tracker's own to_gray_float(image) and mask integral give: identical
            # results, made once for the six
            image = to_gray_float(image)  # type: ignore[assignment]
            mask = MaskIntegral(mask)  # type: ignore[assignment]
        if self._ukf is None:
            return self._step_calibrating(image, int(t_ns), q, mask)
        return self._step_fused(image, int(t_ns), q, mask, dt)

    def _track_all(self, image: NDArray[np.uint8], mask: NDArray[np.uint8],
                   pred: F64 | None, sigma: F64 | None) -> tuple[list[object], F64, F64, F64]:
        from edge.vision import Prior, compare_histograms

        results = []
        centers = np.full((len(JOINTS), 2), np.nan)
        conf = np.zeros(len(JOINTS))
        app = np.full(len(JOINTS), np.inf)
        for i, j in enumerate(JOINTS):
            tr = self._trackers[j]
            prior = None
            if pred is not None and sigma is not None and np.all(np.isfinite(pred[i])):
                prior = Prior((float(pred[i, 0]), float(pred[i, 1])), float(sigma[i]))
            dc = self._drift.get(j)
            if dc is not None and self._ukf is None and not dc.params.in_calibration:
                dc = None  # DriftParams.in_calibration off: plain tracking until calibrated
            if dc is None:
                r = tr.track(image, prior=prior, mask=mask)  # type: ignore[attr-defined]
                self._drift_ok[i] = self._drift_agree[i] = True
                self._drift_made[i] = False
            else:
                # Matthews et al.'s strategy 3: re-align the first template from the answer;
                # agreement -> the corrected position (and learning there), else no update
                r, chk = track_corrected(tr, dc, image, prior, mask)
                self._drift_agree[i] = chk.agreed
                self._drift_made[i] = True
                self._drift_ok[i] = chk.agreed or not dc.params.hold_on_disagree
                self.drift_checked[i] += 1
                self.drift_agreed[i] += int(chk.agreed)
            results.append(r)
            centers[i] = r.center
            conf[i] = r.confidence
            app[i] = compare_histograms(r.histogram, self._hist[j])
        return results, centers, conf, app

    def _learn(self, image: NDArray[np.uint8], joint: str, result: object) -> None:
        i = JOINTS.index(joint)
        if not self._drift_ok[i]:
            # the first template disagreed with this answer: keep the old appearance
            return
        every = self.params.learn_after_calibration
        if self.calibrated and every != 1:
            self._offered[i] += 1
            if every == 0 or self._offered[i] % every:
                return
        self._trackers[joint].learn(image, result)  # type: ignore[attr-defined]
        # the existing dictionary template of Eq. 2 is the last template that was kept: the
        # trackers' PCA mean is a blurred average whose histogram is narrower than any real
        # patch's, so comparing against it would call every new patch a large change
        self._hist[joint] = np.asarray(result.histogram, dtype=np.float32)  # type: ignore[attr-defined]

    def _step_calibrating(self, image: NDArray[np.uint8], t_ns: int, q: F64,
                          mask: NDArray[np.uint8]) -> FrameResult:
        assert self._prev_px is not None
        p = self.params
        g = self._guide
        rel = self._standing_relative(q)
        bones, seg = self.skeleton.arm_bones(q)
        pred = sigma = None
        if g is not None:
            # the weak-perspective guide fitted on the calibration points so far (module
            # edge.fusion.calib_guide): the trackers search around its prediction
            pred = g.predict(rel, bones, seg)
            sd = g.prior_sd_px(rel)
            if pred is not None and sd is not None:
                sigma = np.full(len(JOINTS), np.clip(sd, p.prior_sigma_min_px,
                                                     p.prior_sigma_max_px))
        results, centers, conf, app = self._track_all(image, mask, pred, sigma)
        # conditions 1 and 3 only (2 needs a projection); the IMU motion is unknown in pixels,
        # so condition 2 is made vacuous by giving it the tracker's own motion.
        scale = (pixels_per_metre_from_2d(self._prev_px, self.subject)
                 * self.subject.shoulder_width_m)
        gates = gating.evaluate(self.params.gate, centers, self._prev_px, self._prev_px,
                                centers, app, body_scale_px=scale)
        ok = np.array([d.accepted for d in gates])
        if p.drift is not None and p.drift.reject_disagree:
            ok &= self._drift_agree
        out = np.where(np.isfinite(centers), centers, self._prev_px)
        chk = g.check(rel, centers, bones, seg) if g is not None else None
        if chk is not None:
            # a part far from where the IMU pose puts it has drifted: it stays out of the
            # calibration, learns nothing, and its tracker is moved back onto the prediction
            ok &= ~chk.drifted
            for i, j in enumerate(JOINTS):
                if chk.drifted[i]:
                    b = results[i].box  # type: ignore[attr-defined]
                    self._trackers[j].relocate(  # type: ignore[attr-defined]
                        box_around(chk.predicted_px[i], max(b[2], b[3])))
                    out[i] = chk.predicted_px[i]
            self.guide_drifted += chk.drifted
        for i, j in enumerate(JOINTS):
            if ok[i]:
                self._learn(image, j, results[i])
        self._prev_track = out.copy()
        self._acc.add(self._frame_index, rel, centers, ok, bones, seg)
        if g is not None and self._acc.n_frames:
            g.fit(*self._acc.points())
        self._prev_px = out
        solver = self._solver or DltAccumulator.solve
        taken: FreeRootSolution | CameraModelError | None = None
        lagged = False
        if self._pending_solve is not None:
            if self._pending_solve.done() or self._frame_index >= self._pending_solve.take_at:
                taken = self._pending_solve.result()
                self._pending_solve = None
                lagged = True
        elif (self._acc.n_frames >= self.params.dlt.min_frames and self._acc.ready()
                and self._frame_index >= self._next_solve_frame):
            if p.solve_lag_frames > 0:
                # live: the solve takes seconds on a small board, and the loop would publish
                # nothing meanwhile; the calibration guide goes on and the camera is taken when
                # it is ready (at most solve_lag_frames later), the root placed on that frame's
                # accepted parts
                self._pending_solve = _BackgroundSolve(self._acc, solver,
                                                       self._frame_index + p.solve_lag_frames)
            else:
                try:
                    taken = solver(self._acc)
                except CameraModelError as exc:
                    taken = exc
        if isinstance(taken, CameraModelError):
            self.calibration_info = {"status": "retrying", "reason": str(taken),
                                     "frames": self._acc.n_frames}
            self._next_solve_frame = self._frame_index + self.params.dlt.retry_frames
            if self._acc.n_frames >= self.params.dlt.max_frames:
                self._acc = _slide(self._acc)
        elif taken is not None:
            sol = taken
            roots = sol.roots
            vel = (roots[-1] - roots[max(0, len(roots) - 6)]) / max(
                1e-3, _FRAME_S * min(5, len(roots) - 1)) if len(roots) > 1 else np.zeros(3)
            root = roots[-1]
            if lagged:
                # taken after the frames it was solved on: the root of this frame, from the
                # parts accepted on it (those the guide did not call drifted), when there are
                # enough of them and the answer is one a walking subject can have reached
                # (two parts leave the depth along the viewing ray free: on short_test a root
                # placed from two was 6 m off); otherwise the solve's last root
                use = ok & np.all(np.isfinite(out), axis=1)
                elapsed_s = _FRAME_S * max(0, self._frame_index - (sol.frames[-1] if sol.frames
                                                                   else self._frame_index))
                try:
                    if use.sum() >= 4:
                        placed = root_for_pixels(sol.camera, rel[use], out[use], start=roots[-1])
                        if np.linalg.norm(placed - roots[-1]) <= (
                                _REACH_M + _WALK_MPS * elapsed_s):
                            root = placed
                except CameraModelError:
                    pass
            e0 = np.zeros((len(SEGMENTS), 3))
            if sol.heading_rad is not None and self.params.seed_headings:
                # each arm IMU's heading offset to the torso's, wrapped to +-pi (into the
                # slow heading offsets when the UKF learns them, see _start_filter)
                e0[1:, 2] = np.angle(np.exp(1j * sol.heading_rad))
            # the solve's roots are standing roots (_standing_relative): this frame's is lower
            self._start_filter(sol.camera, q, root - self._drop(q), vel, floor_z=0.0, e0=e0)
            for j, (snap, hist) in self._first_app.items():
                self._trackers[j].restore_appearance(snap)  # type: ignore[attr-defined]
                self._hist[j] = hist.copy()
            if self.params.resolve is not None and self._acc.K is None:
                self._recal = Recalibrator(self.params.resolve, self._acc, sol,
                                           self._frame_index)
            self.calibration_info = {
                "status": "calibrated", "method": sol.camera.method,
                "rms_px": sol.camera.rms_px, "frames": len(sol.frames),
                "points": sol.camera.n_points, "spread": self._acc.spread(),
                "at_frame": self._frame_index,
                "arm_heading_deg": None if sol.heading_rad is None else
                [float(np.degrees(h)) for h in sol.heading_rad],
            }
        return FrameResult(self._frame_index, t_ns, False, out.copy(), centers, conf,
                           tuple(gates))

    _HANDS = (("left_hand", 3, 4), ("right_hand", 6, 7))  # joint, elbow and wrist model rows

    def _skin_start(self, image: NDArray[np.uint8], boxes: Mapping[str, Box]) -> None:
        """Which hands the skin cue (``PipelineParams.skin``) measures: those whose first-frame
        box shows skin and whose elbow's box (the sleeve) hardly does (a grey camera, gloves,
        bare or skin-coloured sleeves: none, said once in the log). Boxes projected
        from the IMU pose (the automatic start) are 9-35 px off their joints, so there the box
        looked in is twice the size (on short_test's automatic start the left hand's own box
        showed no skin)."""
        sp = self.params.skin
        assert sp is not None
        if image.ndim != 3:
            log.warning("skin hand cue off: the camera gives no colour")
            return
        grow = 1.0 if self.anchored else 2.0

        def share(joint: str, scale: float) -> float:
            x, y, w, ht = (float(v) for v in boxes[joint])
            return skin_share(image, (x - 0.5 * (scale - 1.0) * w, y - 0.5 * (scale - 1.0) * ht,
                                      scale * w, scale * ht), sp)

        for h, (j, _, _) in enumerate(self._HANDS):
            side = j.split("_")[0]
            hand, sleeve = share(j, grow), share(f"{side}_elbow", 1.0)
            self.skin_hands[h] = hand >= sp.min_hand_share and sleeve <= sp.max_sleeve_share
            if hand < sp.min_hand_share:
                log.warning("skin hand cue off for the %s hand: its first-frame box shows %.1f %% "
                            "skin (gloves, a sleeve over it?)", side, 100.0 * hand)
            elif sleeve > sp.max_sleeve_share:
                log.warning("skin hand cue off for the %s hand: the %s elbow's first-frame box "
                            "shows %.0f %% skin colour (short or skin-coloured sleeves: the "
                            "blob would not be the hand's)", side, side, 100.0 * sleeve)

    def _skin_observe(self, joints: F64, sig: F64, obs: dict[str, tuple[float, float, float]],
                      shapes: dict[str, F64], sp: SkinParams, sigma_min_px: float,
                      extend: dict[str, float] | None = None,
                      axes: dict[str, tuple[float, float]] | None = None) -> tuple[str, ...]:
        """Replace the hands' observations by the skin cue where it finds them.

        The blob's centroid is the hand's middle, half a hand length past the wrist along the
        forearm: with ``SkinParams.measure_middle`` it is the measurement, and ``extend`` gets
        that length per measured hand for the filters' updates (``PoseUKF.update``'s
        ``extend_m``); otherwise the wrist measurement is the centroid less the predicted pose's
        image offset from the wrist to the hand's middle. Its sd is ``sp.sd_px`` (a variance
        shape against the part's base sd, so the UKF's covariance matching still raises it when
        the innovations say so). Both hands are searched even when one is off, so a hand that
        took the other's blob is refused ("hands together") rather than measured there.
        ``axes`` (when ``SkinParams.axis_sd_rad`` is set) gets the measured hands' blob axes,
        those elongated enough (``PoseUKF.update``'s ``axes``)."""
        assert self.camera is not None and self._frame_bgr is not None
        hand_m = HAND_FRACTION_OF_STATURE * stature_m(self.subject)
        centres, wrists, radii, areas = [], [], [], []
        for j, er, wr in self._HANDS:
            d = joints[wr] - joints[er]
            c3 = joints[wr] + 0.5 * hand_m * d / max(float(np.linalg.norm(d)), 1e-9)
            uv = self.camera.project(np.stack([joints[wr], c3]))
            ppm = float(self.camera.jacobian_scale(c3))
            wrists.append(uv[0])
            centres.append(uv[1])
            radii.append(float(np.clip(sp.radius_sd * sig[JOINTS.index(j)], *sp.radius_px)))
            areas.append(0.45 * (hand_m * ppm) ** 2)
        up = joints[1] - joints[0]
        fc3 = joints[1] + sp.face_above_neck_m * up / max(float(np.linalg.norm(up)), 1e-9)
        face = (self.camera.project(fc3[None])[0],
                sp.face_radius_m * float(self.camera.jacobian_scale(fc3)))
        cues = find_hands(self._frame_bgr, np.array(centres), np.array(radii), np.array(areas),
                          face, sp)
        shape = (sp.sd_px / sigma_min_px) ** 2 * np.eye(2)
        measured: list[str] = []
        for h, (cue, (j, _, _)) in enumerate(zip(cues, self._HANDS, strict=True)):
            if not self.skin_hands[h]:
                continue
            if cue.uv is None:
                self.skin_refused[cue.reason] = self.skin_refused.get(cue.reason, 0) + 1
                continue
            # the wrist this centroid means by the predicted pose's wrist -> middle offset
            wrist = cue.uv - (centres[h] - wrists[h])
            self._skin_wrists[j] = wrist  # where the arm line cue's forearm ends
            if extend is not None:
                # the centroid itself, half a hand past the wrist: each filter projects its own
                obs[j] = (float(cue.uv[0]), float(cue.uv[1]), 1.0)
                extend[j] = 0.5 * hand_m
            else:
                obs[j] = (float(wrist[0]), float(wrist[1]), 1.0)
            shapes[j] = shape
            if axes is not None and sp.axis_sd_rad is not None and \
                    cue.elongation >= sp.axis_min_elongation:
                axes[j] = (cue.axis_rad, sp.axis_sd_rad)
            self.skin_used[h] += 1
            measured.append(j)
        return tuple(measured)

    _ARMS = (("left_shoulder", "left_elbow", "left_hand", 2, 3, 4),
             ("right_shoulder", "right_elbow", "right_hand", 5, 6, 7))

    def _colour_mask(self) -> NDArray[np.uint8]:
        """This frame's subject colour mask, made once a frame (the silhouette check's too)."""
        assert self._colour is not None and self._frame_bgr is not None
        if self._sil_mask is None or self._sil_mask[0] != self._frame_index:
            self._sil_mask = (self._frame_index, self._colour.mask(self._frame_bgr))
        return self._sil_mask[1]

    def _elbow_observe(self, joints: F64, pred: F64, obs: dict[str, tuple[float, float, float]],
                       shapes: dict[str, F64], ap: ArmLineParams,
                       sigma_min_px: float) -> tuple[str, ...]:
        """Replace the elbows' observations by the arm line cue where it finds a line
        (:mod:`edge.fusion.arm_silhouette`). The forearm is searched about the predicted elbow
        and the skin-measured wrist (else the predicted one), the upper arm about the shoulder's
        accepted tracker answer (else its prediction) and the predicted elbow. The measurement's
        covariance is the cue's (a variance shape against the part's base sd, as the skin
        cue's)."""
        assert self.camera is not None
        m = self._colour_mask()
        measured: list[str] = []
        for a, (sj, ej, hj, sr, er, wr) in enumerate(self._ARMS):
            e_uv = pred[JOINTS.index(ej)]
            lines = []
            for seg in ap.segments:
                if seg == "forearm":
                    a_uv, b_uv = e_uv, self._skin_wrists.get(hj, pred[JOINTS.index(hj)])
                    mid = 0.5 * (joints[er] + joints[wr])
                else:
                    a_uv = np.array(obs[sj][:2]) if sj in obs else pred[JOINTS.index(sj)]
                    b_uv = e_uv
                    mid = 0.5 * (joints[sr] + joints[er])
                width = ap.width_m * float(self.camera.jacobian_scale(mid))
                line, why = segment_line(m, a_uv, b_uv, width, ap)
                if line is None:
                    key = f"{seg}: {why}"
                    self.arm_lines_refused[key] = self.arm_lines_refused.get(key, 0) + 1
                    continue
                lines.append(line)
            if not lines:
                continue
            z, cov = elbow_from_lines(e_uv, lines, ap)
            self._elbow_lines[ej] = lines
            obs[ej] = (float(z[0]), float(z[1]), 1.0)
            shapes[ej] = cov / sigma_min_px ** 2
            self.arm_lines_used[a] += 1
            measured.append(ej)
        return tuple(measured)

    def _step_fused(self, image: NDArray[np.uint8], t_ns: int, q: F64,
                    mask: NDArray[np.uint8], dt: float) -> FrameResult:
        ukf = self._ukf
        assert ukf is not None and self._prev_px is not None and self._prev_proj is not None
        assert self._prev_track is not None
        assert self.camera is not None
        p = self.params
        if self._motion is not None:
            # the ground cue's fallback mask (what moved), for frames whose MOG2 mask is saturated
            self._motion.push(image)
            self._motion_mask = None
        ukf.predict(dt, q)
        self._skin_wrists = {}
        self._elbow_lines = {}
        joints = ukf.predicted_joints()
        pred = self.camera.project(joints[list(TRACKED_ROWS)])
        sig = np.array([ukf._prior_px_sd(i, joints) for i in range(len(JOINTS))])
        sigma = np.clip(2.0 * sig, p.prior_sigma_min_px, p.prior_sigma_max_px)
        results, centers, conf, app = self._track_all(image, mask, pred, sigma)
        neck = joints[1]
        scale = float(self.camera.jacobian_scale(neck)) * self.subject.shoulder_width_m
        prev_raw = self._prev_raw if self._prev_raw is not None else self._prev_track
        self._prev_raw = centers.copy()
        if p.lockout_frames is not None and self._lock_run >= p.lockout_frames:
            # locked out: rejected trackers were moved onto a fused pose that is off, so every
            # one that re-finds its part seems to jump (condition 2) and to stretch its links
            # (condition 3). Judge them once by their own motion, and let the filter move
            gates = gating.evaluate(p.gate, centers, prev_raw, prev_raw, centers, app,
                                    body_scale_px=scale)
            ukf.reacquire()
            self.lockout_breaks += 1
            self._lock_run = 0
        else:
            gates = gating.evaluate(p.gate, centers, self._prev_track, self._prev_proj, pred,
                                    app, body_scale_px=scale)
        obs: dict[str, tuple[float, float, float]] = {}
        rej = p.drift is not None and p.drift.reject_disagree
        off_ok = np.ones(len(JOINTS), dtype=bool)
        cp = p.colour
        if (cp is not None and cp.on_body_widths is not None and self._colour is not None
                and self._colour.ready and self._frame_bgr is not None):
            tol = cp.on_body_widths * scale
            off_ok = ((self._colour.off_body_px(self._frame_bgr, centers, tol) <= tol)
                      | ~self.on_body_parts)
        off_body = tuple(j for i, j in enumerate(JOINTS) if gates[i].accepted and not off_ok[i])
        self.off_body_rejected += len(off_body)
        shapes: dict[str, F64] | None = None
        if p.structure is not None:
            from edge.vision.base import to_gray_float

            shapes, gray = {}, to_gray_float(image)  # the shared conversion: no copy
        for i, j in enumerate(JOINTS):
            if gates[i].accepted and off_ok[i] and not (rej and not self._drift_agree[i]):
                self._learn(image, j, results[i])
                obs[j] = (float(centers[i, 0]), float(centers[i, 1]), float(conf[i]))
                if shapes is not None and p.structure is not None:
                    shapes[j] = noise_shape(structure_tensor(gray, results[i].box),  # type: ignore[attr-defined]
                                            self._structure_ref, p.structure)
        if p.agreed_variance is not None or p.disagreed_variance is not None:
            shapes = {} if shapes is None else shapes
            for i, j in enumerate(JOINTS):
                if j not in obs or not self._drift_made[i]:
                    continue
                f = p.agreed_variance if self._drift_agree[i] else p.disagreed_variance
                if f is not None:
                    shapes[j] = f * shapes.get(j, np.eye(2))
        skin_measured: tuple[str, ...] = ()
        lines_measured: tuple[str, ...] = ()
        extend: dict[str, float] | None = None
        axes: dict[str, tuple[float, float]] | None = None
        if p.skin is not None and self._frame_bgr is not None and self.skin_hands.any():
            shapes = {} if shapes is None else shapes
            extend = {} if p.skin.measure_middle else None
            axes = {} if p.skin.axis_sd_rad is not None else None
            skin_measured = self._skin_observe(joints, sig, obs, shapes, p.skin,
                                               ukf.params.sigma_px_min, extend, axes)
        if (p.arm_lines is not None and self._colour is not None and self._colour.ready
                and self._frame_bgr is not None):
            shapes = {} if shapes is None else shapes
            lines_measured = self._elbow_observe(joints, pred, obs, shapes, p.arm_lines,
                                                 ukf.params.sigma_px_min)
        upd = ukf.update(obs, feet=self._feet_cue(ukf), shapes=shapes, extend_m=extend,
                         axes=axes or None)
        fused3 = ukf.predicted_joints()
        fused = self.camera.project(fused3[list(TRACKED_ROWS)])
        # parts not used fall back to the (now corrected) IMU-predicted position in the output;
        # their trackers are re-acquired from the fused position after relocate_after_frames
        # (see PipelineParams: later avoids a gate lock-out, sooner stops drifting trackers)
        used = np.array([j in upd.used for j in JOINTS])
        self._unused_run = np.where(used, 0, self._unused_run + 1)
        self._lock_run = self._lock_run + 1 if used.sum() < 2 else 0
        moved = np.zeros(len(JOINTS), dtype=bool)
        for i, j in enumerate(JOINTS):
            lost = not np.all(np.isfinite(centers[i]))
            if not used[i] and (self._unused_run[i] > p.relocate_after_frames or lost):
                tr = self._trackers[j]
                b = results[i].box  # type: ignore[attr-defined]
                tr.relocate(box_around(fused[i], max(b[2], b[3])))  # type: ignore[attr-defined]
                self._unused_run[i] = 0
                moved[i] = True
        io_px = io_3d = None
        check = (p.silhouette is not None
                 and (self._lock_run >= p.silhouette.after_frames
                      or not p.silhouette.lockout_only)
                 and self._frame_index - self._sil_last >= p.silhouette.every_frames
                 and self.last_mask is not None)
        if check:
            self._sil_last = self._frame_index
            if self._silhouette(ukf, "ours"):
                fused3 = ukf.predicted_joints()
                fused = self.camera.project(fused3[list(TRACKED_ROWS)])
                for i, j in enumerate(JOINTS):
                    tr = self._trackers[j]
                    b = results[i].box  # type: ignore[attr-defined]
                    tr.relocate(box_around(fused[i], max(b[2], b[3])))  # type: ignore[attr-defined]
                moved[:] = True
                self._unused_run[:] = 0
                self._lock_run = 0
        if self._imu_only is not None:
            self._imu_only.predict(dt, q)
            io_obs = {j: obs[j] for j in upd.used if j in obs}
            if self._elbow_lines and p.arm_lines is not None:
                # an elbow measured by its forearm's line: this filter's own elbow moved onto
                # the line (ours' point would hold it to ours' elbow along the line)
                io_pred = self.camera.project(self._imu_only.predicted_joints()[list(TRACKED_ROWS)])
                for j, lines in self._elbow_lines.items():
                    if j in io_obs:
                        z, _ = elbow_from_lines(io_pred[JOINTS.index(j)], lines, p.arm_lines)
                        io_obs[j] = (float(z[0]), float(z[1]), 1.0)
            self._imu_only.update(io_obs, feet=self._feet_cue(self._imu_only), shapes=shapes,
                                  extend_m=extend)
            if check:
                self._silhouette(self._imu_only, "imu_only")
            io_3d = self._imu_only.predicted_joints()
            io_px = self.camera.project(io_3d[list(TRACKED_ROWS)])
        if self._recal is not None:
            self._resolve_hook(q, centers, used, fused3, fused, io_3d, io_px)
            ukf = self._ukf
            assert ukf is not None
        self._prev_px = fused.copy()
        self._prev_proj = fused.copy()
        # the trackers' own previous estimates: where each tracker now stands (relocated ones
        # were moved to the fused position)
        self._prev_track = np.where(moved[:, None], fused, centers)
        return FrameResult(self._frame_index, t_ns, True, fused, centers, conf, tuple(gates),
                           fused_3d=fused3, predicted_px=pred, imu_only_px=io_px,
                           imu_only_3d=io_3d, orientations=ukf.orientations(),
                           used=upd.used, innovation_rejected=upd.rejected_innovation,
                           off_body_rejected=off_body, skin_measured=skin_measured,
                           lines_measured=lines_measured)

    def _silhouette(self, f: PoseUKF, name: str) -> bool:
        """Ask the silhouette where filter ``f``'s pose stands; move its root there when the
        answer is far from it (:mod:`edge.fusion.silhouette`). True when it was moved."""
        sp = self.params.silhouette
        assert sp is not None and self.last_mask is not None and self.camera is not None
        # the subject's colours when the colour model is on (made only for a check: ~1 ms),
        # else the MOG2 mask (session 5: mid-session it no longer shows the subject)
        m = self.last_mask
        if self._colour is not None and self._colour.ready and self._frame_bgr is not None:
            m = self._colour_mask()  # one mask for both filters' checks on a frame
        dec = check_root(self._frame_index, self.camera, self.skeleton, f.orientations(),
                         f.root, m, f.floor_z, sp)
        entry = dec.as_dict()
        entry["filter"] = name
        self.silhouette_log.append(entry)
        counts = self.silhouette_counts[name]
        counts[0] += 1
        if dec.place and dec.root is not None:
            f.place_root(dec.root, sp.root_sd_m)
            counts[1] += 1
            return True
        return False

    def _feet_cue(self, f: PoseUKF) -> tuple[float, float, float] | None:
        """The ground cue around filter ``f``'s predicted root: (u, v, sd_px) or None."""
        g = self.params.ground
        if g is None or self.last_mask is None or f.feet_z is None or self.camera is None:
            return None
        cue = find_feet(self.last_mask, self.camera, f.root, f.feet_z, f.root_sd_m(), g)
        if not cue.found and cue.foreground > g.max_foreground and self._motion is not None:
            if self._motion_mask is None:
                self._motion_mask = self._motion.mask()
            if self._motion_mask is not None:
                cue = find_feet(self._motion_mask, self.camera, f.root, f.feet_z,
                                f.root_sd_m(), g)
        self.feet_found += int(cue.found)
        if cue.uv is None:
            return None
        return float(cue.uv[0]), float(cue.uv[1]), cue.sd_px
    def _resolve_hook(self, q: F64, centers: F64, used: NDArray[np.bool_], fused3: F64,
                      fused: F64, io_3d: F64 | None, io_px: F64 | None) -> None:
        """Record this fused frame for the later re-solve and, when it is due, decide and
        possibly adopt the new camera (:mod:`edge.fusion.recalib`)."""
        rc = self._recal
        assert rc is not None and self._ukf is not None
        if not rc.done:
            bones, seg = self.skeleton.arm_bones(q)
            rc.record(self._frame_index, self._standing_relative(q), centers, used, bones, seg)
            if rc.due(self._frame_index):
                rc.start(self._frame_index)
        dec = rc.result(self._frame_index)
        if dec is None:
            return
        self._recal = None
        entry: dict[str, object] = {"frame": self._frame_index, "adopted": dec.adopted,
                                    "cpu_s": rc.cpu_s,
                                    "reason": dec.reason, "old_score": dec.old_score,
                                    "new_score": dec.new_score, "fit_frames": dec.n_fit_frames,
                                    "held_out_frames": dec.n_held_out_frames}
        if dec.adopted and dec.solution is not None:
            try:
                self._adopt_camera(dec, q, fused3, fused, io_3d, io_px)
            except CameraModelError as exc:
                entry["adopted"] = False
                entry["reason"] = f"{dec.reason}; not adopted: {exc}"
        if entry["adopted"] and dec.solution is not None:
            entry["focal_px"] = dec.solution.camera.focal_px
        self.resolve_log.append(entry)

    def _adopt_camera(self, dec: ResolveDecision, q: F64, fused3: F64, fused: F64,
                      io_3d: F64 | None, io_px: F64 | None) -> None:
        """Switch to the re-solved camera. Both cameras share the IMU world's rotation and its
        origin (the first calibration frame's root), so each filter's root is re-placed where
        its current pose projects through the new camera as it did through the old one, and its
        error rotations are kept. IMU-only gets the same treatment from its own pose, so the
        comparison still isolates the vision correction of the orientations."""
        assert dec.solution is not None and self._ukf is not None
        cam = dec.solution.camera
        rows = list(TRACKED_ROWS)
        ukf = self._ukf
        root = root_for_pixels(cam, fused3[rows] - ukf.root, fused)
        e0 = ukf.error_rotations()
        if self.params.ukf.heading_learn_tau_s is not None:
            # _start_filter seeds the slow heading offsets from e0's heading: carry the learnt
            # ones over (exp(e) exp(b z) ~ exp(e + b z) for the small fast error e)
            e0[:, 2] += ukf.heading_offsets()
        r_adapt = ukf.r_adapt_px2.copy()
        io_root = io_r_adapt = None
        if self._imu_only is not None and io_3d is not None and io_px is not None:
            io_root = root_for_pixels(cam, io_3d[rows] - self._imu_only.root, io_px)
            io_r_adapt = self._imu_only.r_adapt_px2.copy()
        self._start_filter(cam, q, root, np.zeros(3), floor_z=0.0, e0=e0)
        self._ukf.r_adapt_px2[:] = r_adapt  # type: ignore[union-attr]
        if io_root is not None and io_r_adapt is not None:
            self._imu_only = PoseUKF(self.subject, cam, io_root, q,
                                     replace(self.params.ukf, correct_orientation=False),
                                     floor_z_m=0.0, vel0=np.zeros(3), floor_drop_m=0.0)
            self._imu_only.r_adapt_px2[:] = io_r_adapt
        self.calibration_info = {**self.calibration_info, "resolved_at": self._frame_index,
                                 "resolved_focal_px": cam.focal_px,
                                 "resolved_rms_px": cam.rms_px}


def _slide(acc: DltAccumulator) -> DltAccumulator:
    """A fresh accumulator holding the newer half of ``acc``'s frames (a sliding window)."""
    new = DltAccumulator(acc.params, K=acc.K, dist=acc.dist, image_size=acc.image_size)
    half = acc.n_frames // 2
    with_bones = len(acc._b) == len(acc._X)
    for k in range(half, acc.n_frames):
        new.add(acc._frames[k], acc._X[k], acc._x[k], None,
                acc._b[k] if with_bones else None, acc._bs[k] if with_bones else None)
    return new


def angle_deg(a: float) -> float:
    return math.degrees(a)
