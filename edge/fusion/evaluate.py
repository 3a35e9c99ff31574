"""Run the fusion and the trackers-alone baselines on one simulated scenario, frame by frame.

Methods (paper Table I, plus the IMU-only projection):

* ``ours``: :class:`edge.pipeline.FusionPipeline` (LSST trackers around the IMU prediction,
  the three-condition gate, the UKF); the output is the projection of the fused pose;
* ``lsst``, ``ivt``, ``mil``: six trackers of that kind, each alone (no prior, no gate), started
  from the same first-frame boxes and given the same foreground mask;
* ``imu_only``: the orientation filter's segment orientations without any vision correction,
  placed at a root estimated by vision and projected through the same camera. IMUs give no
  position, so some root is needed. By default (``imu_only_trackers="own"``, from session 5) it
  is the whole pipeline run a second time with the orientation correction switched off (a
  root-only UKF, no heading offsets): its own six trackers, searching around its own
  prediction, its own gate, the same camera solve (the calibration window does not involve the
  UKF, so both pipelines calibrate identically). That is the ablation of the orientation
  correction. ``"shared"`` is the older baseline: a root-only filter inside ours' pipeline fed
  ours' gated parts; those parts were tracked around ours' vision-corrected prediction and gated
  against it, so the baseline got part of the correction it is meant to leave out (ten
  400-frame runs, two tracker seeds, ours / IMU-only mean px: shared 28.0 / 27.1 and
  27.2 / 27.3, own 28.0 / 33.7 and 27.2 / 34.2; ours is the same in both).

The camera is found by the pipeline's own DLT (nothing of the true camera is used). Errors are
counted over the frames after the camera is calibrated, the same frames for every method.
3D errors: our world is anchored to the subject's root at the first calibration frame, so the
estimated joints are aligned to the truth by one rigid motion (rotation about the vertical and a
translation, least squares over the run) before the mm error is taken; elbow angles need no
alignment.

Sensor-to-segment calibration: the shipped scenarios contain no static calibration pose, so the
mounting rotations a static N-pose calibration would find are taken from the rig's node
description (``truth["mount_quat"]``); the IMU-only baseline uses the same ones.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edge.camera_model import CameraModelError, DltAccumulator
from edge.pipeline import (
    FrameResult,
    FusionPipeline,
    PipelineParams,
    boxes_from_points,
    make_tracker,
)
from edge.skeleton import TRACKED_ROWS, Skeleton, elbow_angles
from edge.types import JOINTS, MODEL_JOINTS, SubjectMeasurements

F64 = NDArray[np.float64]
METHODS: tuple[str, ...] = ("ours", "lsst", "ivt", "mil", "imu_only")
TRACKER_METHODS: tuple[str, ...] = ("lsst", "ivt", "mil")
#: the segments whose direction RunResult.bone_errors_deg scores: name -> (from, to) joints
BONES: dict[str, tuple[str, str]] = {
    "left_upper_arm": ("left_shoulder", "left_elbow"),
    "left_forearm": ("left_elbow", "left_hand"),
    "right_upper_arm": ("right_shoulder", "right_elbow"),
    "right_forearm": ("right_elbow", "right_hand"),
    "shoulders": ("left_shoulder", "right_shoulder"),
}


@dataclass
class RunResult:
    """Per-frame outputs of every method on one scenario (pixels, metres, radians)."""

    name: str
    n_frames: int
    px: dict[str, F64]  # method -> (F, 6, 2) estimated pixels (NaN before calibration for some)
    truth_px: F64  # (F, 6, 2)
    visible: NDArray[np.bool_]  # (F, 6)
    truth_3d: F64  # (F, 8, 3)
    est_3d: dict[str, F64]  # "ours"/"imu_only" -> (F, 8, 3)
    calibrated_from: int
    calibration: dict[str, Any]
    gate_accept: F64  # (F, 6) 1 accepted, 0 rejected, NaN before calibration
    gates: list[list[dict[str, object]]] = field(default_factory=list)
    wall_s: float = 0.0
    fusion_s: float = 0.0
    frames_seen: list[int] = field(default_factory=list)
    #: per filter ("ours", "imu_only"): lock-out re-acquisitions from the silhouette
    #: ("reacquired"), silhouette checks made ("checks") and gate-accepted parts refused off the
    #: subject's colours ("off_body_refused")
    recovery: dict[str, dict[str, int]] = field(default_factory=dict)
    #: ours' per-frame tracker answers and the UKF's prediction they were searched around
    #: (F, 6, 2) each, NaN where a frame has none (before calibration): see measurement_echo
    measured_px: F64 | None = None
    predicted_px: F64 | None = None

    @property
    def evaluated(self) -> bool:
        """Whether any frame was evaluated (the camera calibrated before the run ended)."""
        return self.calibrated_from < self.n_frames

    def status(self) -> str:
        """One line saying which frames count, or why none do."""
        if self.evaluated:
            return f"evaluated frames {self.calibrated_from}..{self.n_frames - 1}"
        reason = self.calibration.get("reason")
        return (f"camera never calibrated in {self.n_frames} frames: no evaluated frames, every "
                "error is NaN" + (f" (last refusal: {reason})" if reason else ""))

    def errors_px(self, method: str) -> F64:
        """(F', 6) pixel errors over the evaluated frames (after calibration); F' may be 0."""
        s = slice(self.calibrated_from, self.n_frames)
        return np.asarray(np.linalg.norm(self.px[method][s] - self.truth_px[s], axis=-1))

    def table(self) -> dict[str, dict[str, dict[str, float]]]:
        """``{method: {joint: {"mean_px", "sd_px"}}}`` over the evaluated frames.

        NaN entries (never an exception or a warning) when no frame was evaluated, e.g. the
        camera never calibrated (:meth:`status` says so), or a method has no finite estimate.
        """
        out: dict[str, dict[str, dict[str, float]]] = {}
        for m in METHODS:
            if m not in self.px:
                continue
            e = self.errors_px(m)
            out[m] = {}
            for i, j in enumerate(JOINTS):
                mean, sd = nan_stats(e[:, i])
                out[m][j] = {"mean_px": mean, "sd_px": sd}
        return out

    def errors_mm(self, method: str) -> F64:
        """(F', 6) 3D joint errors (mm) after the rigid alignment; all NaN without estimates."""
        s = slice(self.calibrated_from, self.n_frames)
        est = self.est_3d[method][s]
        tru = self.truth_3d[s]
        ok = np.all(np.isfinite(est), axis=-1) & np.all(np.isfinite(tru), axis=-1)
        if not ok.any():
            return np.full((est.shape[0], len(TRACKED_ROWS)), np.nan)
        al = align_yaw_translation(est.reshape(-1, 3), tru.reshape(-1, 3))
        return np.asarray(1000.0 * np.linalg.norm(al.reshape(est.shape) - tru, axis=-1)[
            :, list(TRACKED_ROWS)])

    def bone_errors_deg(self, method: str) -> F64:
        """(F', 5) direction errors (deg) of the segments in :data:`BONES` order (upper arms,
        forearms, the shoulder line), after the same yaw + translation alignment as
        :meth:`errors_mm`. A direction, not a joint position: it says whether the orientation
        the fusion reports is the limb's, which a joint error in px or mm mixes with the root's
        and the camera's. All NaN without estimates."""
        s = slice(self.calibrated_from, self.n_frames)
        est = self.est_3d[method][s]
        tru = self.truth_3d[s]
        out = np.full((est.shape[0], len(BONES)), np.nan)
        ok = np.all(np.isfinite(est), axis=-1) & np.all(np.isfinite(tru), axis=-1)
        if not ok.any():
            return out
        al = align_yaw_translation(est.reshape(-1, 3), tru.reshape(-1, 3)).reshape(est.shape)
        for k, (a, b) in enumerate(BONES.values()):
            ia, ib = MODEL_JOINTS.index(a), MODEL_JOINTS.index(b)
            d_est = al[:, ib] - al[:, ia]
            d_tru = tru[:, ib] - tru[:, ia]
            with np.errstate(invalid="ignore", divide="ignore"):
                c = np.sum(d_est * d_tru, axis=-1) / (np.linalg.norm(d_est, axis=-1)
                                                      * np.linalg.norm(d_tru, axis=-1))
            out[:, k] = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
        return out

    def measurement_echo(self) -> dict[str, dict[str, float]]:
        """What the parts the UKF fused said that its prediction did not, per joint (and
        "all"): over the evaluated part-frames the gate accepted and the filter used,
        ``slope``: the least-squares slope of the tracker answer's error on the prediction's
        error (pixel vectors about the truth, both axes pooled; 0: independent of it, as a
        Kalman update assumes; 1: the answer carries the prediction's error whole, so the
        innovation is uncorrelated with that error and says nothing about it, however it arose:
        trackers pulled onto the prediction, or a filter that has absorbed a lasting bias of
        the answers),
        ``corr`` their correlation, ``tracker_px`` / ``prediction_px`` the median distances to
        the truth, ``nearer`` the share of part-frames where the answer was nearer the truth than
        the prediction, ``n`` part-frames. NaN without such part-frames. With slope near 1 a
        correction moves the pose by the answer's own noise (the fusion README measures it)."""
        keys = ("slope", "corr", "tracker_px", "prediction_px", "nearer", "n")
        out = {j: dict.fromkeys(keys, float("nan")) for j in (*JOINTS, "all")}
        if self.measured_px is None or self.predicted_px is None or not self.evaluated:
            return out
        s = slice(self.calibrated_from, self.n_frames)
        et = self.measured_px[s] - self.truth_px[s]
        ep = self.predicted_px[s] - self.truth_px[s]
        used = (self.gate_accept[s] == 1.0) & np.all(np.isfinite(et), -1) & np.all(
            np.isfinite(ep), -1)
        for key, cols in [*((j, [i]) for i, j in enumerate(JOINTS)), ("all", list(range(6)))]:
            m = used[:, cols]
            a, b = et[:, cols][m], ep[:, cols][m]  # (n, 2)
            d = out[key]
            d["n"] = float(len(a))
            if len(a) < 2:
                continue
            x, y = b.ravel(), a.ravel()
            xx = float(np.dot(x, x))
            d["slope"] = float(np.dot(x, y) / xx) if xx > 0 else float("nan")
            if np.std(x) > 0 and np.std(y) > 0:
                d["corr"] = float(np.corrcoef(x, y)[0, 1])
            rt, rp = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
            d["tracker_px"], d["prediction_px"] = float(np.median(rt)), float(np.median(rp))
            d["nearer"] = float(np.mean(rt < rp))
        return out

    def elbow_errors_deg(self, method: str) -> F64:
        s = slice(self.calibrated_from, self.n_frames)
        return np.asarray(np.degrees(np.abs(elbow_angles(self.est_3d[method][s])
                                            - elbow_angles(self.truth_3d[s]))))


def nan_stats(values: F64) -> tuple[float, float]:
    """(mean, sd) of the finite values; (NaN, NaN) when there are none (no warning)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    return float(np.mean(v)), float(np.std(v))


def nan_mean(values: F64) -> float:
    """Mean of the finite values, NaN when there are none (no 'mean of empty slice' warning)."""
    return nan_stats(values)[0]


def align_yaw_translation(est: F64, truth: F64) -> F64:
    """``est`` (N, 3) moved by the rotation about z and translation that best fit ``truth``."""
    ok = np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(truth), axis=1)
    a, b = est[ok], truth[ok]
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    da, db = a - ca, b - cb
    # 2D Procrustes in the horizontal plane: angle maximising sum of cross/dot terms
    s = np.sum(da[:, 0] * db[:, 1] - da[:, 1] * db[:, 0])
    c = np.sum(da[:, 0] * db[:, 0] + da[:, 1] * db[:, 1])
    th = np.arctan2(s, c)
    r = np.array([[np.cos(th), -np.sin(th), 0.0], [np.sin(th), np.cos(th), 0.0], [0, 0, 1.0]])
    return np.asarray((est - ca) @ r.T + cb)


class _SharedSolves:
    """A camera solver for two pipelines on the same frames: the calibration window does not
    involve the UKF, so ours and the IMU-only pipeline accumulate identical points and would
    solve the same camera twice (0.3-1.1 s each here: back to back they stalled the demo's
    fusion output for over 2 s). Each accumulator's content (points, parameters, intrinsics,
    image size) is hashed; a repeated one gets the same solution, or the same CameraModelError,
    without solving again."""

    def __init__(self) -> None:
        self._done: dict[str, tuple[Any, CameraModelError | None]] = {}

    @staticmethod
    def _key(acc: DltAccumulator) -> str:
        h = hashlib.sha1()
        for a in acc.points():
            if a is not None:
                h.update(np.ascontiguousarray(a).tobytes())
        for a in (acc.K, acc.dist):
            if a is not None:
                h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        h.update(repr((acc.params, acc.image_size)).encode())
        return h.hexdigest()

    def __call__(self, acc: DltAccumulator) -> Any:
        key = self._key(acc)
        if key not in self._done:
            try:
                self._done[key] = (acc.solve(), None)
            except CameraModelError as exc:
                self._done[key] = (None, exc)
        sol, err = self._done[key]
        if err is not None:
            raise err
        return sol


FrameSource = Iterable[tuple[int, int, NDArray[np.uint8], F64]]
"""(index, t_ns, image, segment orientations (5, 4)) per frame, in order."""


def run(name: str, frames: FrameSource, subject: SubjectMeasurements, truth_px: F64,
        truth_3d: F64, visible: NDArray[np.bool_], params: PipelineParams | None = None,
        baselines: Iterable[str] = TRACKER_METHODS,
        progress: Callable[[int, int], None] | None = None,
        on_result: Callable[[int, NDArray[np.uint8], FrameResult], None] | None = None,
        K: F64 | None = None, dist: F64 | None = None,
        imu_only_trackers: str = "own") -> RunResult:
    """Run ours (+ IMU-only) and the tracker baselines over ``frames``; truth arrays (F, ...).

    ``K``/``dist``: known intrinsics (a checkerboard calibration) for the pipeline's camera.
    ``imu_only_trackers``: "own" or "shared", how the IMU-only baseline is run (module doc).

    Raises:
        ValueError: an unknown ``imu_only_trackers``.
    """
    if imu_only_trackers not in ("own", "shared"):
        raise ValueError(f"imu_only_trackers must be 'own' or 'shared', got {imu_only_trackers!r}")
    params = params or PipelineParams()
    n = truth_px.shape[0]
    base = list(baselines)
    px = {m: np.full((n, len(JOINTS), 2), np.nan) for m in ("ours", "imu_only", *base)}
    est3 = {m: np.full((n, 8, 3), np.nan) for m in ("ours", "imu_only")}
    gate_acc = np.full((n, len(JOINTS)), np.nan)
    measured = np.full((n, len(JOINTS), 2), np.nan)
    predicted = np.full((n, len(JOINTS), 2), np.nan)
    own = imu_only_trackers == "own"
    solves = _SharedSolves()
    # ours keeps its in-loop root-only filter either way: its FrameResult.imu_only_px is what
    # the live service logs (the demo's MCAP log); the table's IMU-only comes from pipe_io
    pipe = FusionPipeline(subject, params, K=K, dist=dist, solver=solves)
    pipe_io = None
    if own:
        pipe_io = FusionPipeline(subject, replace(params, ukf=replace(
            params.ukf, correct_orientation=False, heading_learn_tau_s=None)), K=K, dist=dist,
            with_imu_only=False, solver=solves)
    trackers: dict[str, list[Any]] = {}
    calibrated_from = n
    gates: list[list[dict[str, object]]] = []
    t_start = time.perf_counter()
    fusion_s = 0.0
    seen = []
    for k, t_ns, image, q in frames:
        seen.append(k)
        if not pipe._trackers:
            boxes = boxes_from_points(truth_px[k], subject, params.box_m)
            t0 = time.perf_counter()
            res = pipe.start(image, t_ns, q, boxes)
            fusion_s += time.perf_counter() - t0
            res_io = pipe_io.start(image, t_ns, q, boxes) if pipe_io is not None else None
            for m in base:
                trackers[m] = []
                for i, j in enumerate(JOINTS):
                    tr = make_tracker(m, params.n_particles, params.seed + 17 * i)
                    tr.init(image, boxes[j])  # type: ignore[attr-defined]
                    trackers[m].append(tr)
                px[m][k] = res.tracked_px
        else:
            t0 = time.perf_counter()
            res = pipe.step(image, t_ns, q)
            fusion_s += time.perf_counter() - t0
            res_io = pipe_io.step(image, t_ns, q) if pipe_io is not None else None
            mask = pipe.last_mask
            for m in base:
                for i, tr in enumerate(trackers[m]):
                    px[m][k, i] = tr.update(image, None, mask).center  # type: ignore[attr-defined]
        px["ours"][k] = res.fused_px
        if res.calibrated and calibrated_from == n:
            calibrated_from = k
        if res_io is not None:
            if res_io.calibrated and res.calibrated:
                px["imu_only"][k] = res_io.fused_px
                if res_io.fused_3d is not None:
                    est3["imu_only"][k] = res_io.fused_3d
        elif res.imu_only_px is not None:
            px["imu_only"][k] = res.imu_only_px
        if res.fused_3d is not None:
            est3["ours"][k] = res.fused_3d
        if res_io is None and res.imu_only_3d is not None:
            est3["imu_only"][k] = res.imu_only_3d
        if res.calibrated and res.gates:
            gate_acc[k] = [1.0 if (g.accepted and g.joint in res.used) else 0.0 for g in res.gates]
            if res.predicted_px is not None:
                measured[k], predicted[k] = res.tracked_px, res.predicted_px
        gates.append([g.as_dict() for g in res.gates])
        if on_result is not None:
            on_result(k, image, res)
        if progress is not None:
            progress(k, n)
    return RunResult(name, n, px, truth_px, visible, truth_3d, est3, calibrated_from,
                     dict(pipe.calibration_info), gate_acc, gates,
                     time.perf_counter() - t_start, fusion_s, seen,
                     _recovery(pipe, pipe_io), measured, predicted)


def _recovery(pipe: FusionPipeline, pipe_io: FusionPipeline | None) -> dict[str, dict[str, int]]:
    """What the two recovery mechanisms did in a run, per filter (see RunResult.recovery)."""
    def count(p: FusionPipeline, filt: str) -> dict[str, int]:
        checks, placed = p.silhouette_counts[filt]
        return {"checks": int(checks), "reacquired": int(placed),
                "off_body_refused": int(p.off_body_rejected)}
    out = {"ours": count(pipe, "ours")}
    # the own baseline's filter is its pipeline's "ours"; the shared one is ours' second filter
    # (fed ours' parts: the same refusals)
    out["imu_only"] = count(pipe_io, "ours") if pipe_io is not None else count(pipe, "imu_only")
    return out


def rig_frames(rig: Any, q_frames: F64, stop: int | None = None
               ) -> Iterator[tuple[int, int, NDArray[np.uint8], F64]]:
    """Frames of a :class:`drivers.sim.rig.Rig` with precomputed orientations (F, 5, 4)."""
    for frame, tr in rig.frames(0, stop):
        yield tr.index, int(frame.t_sample_ns), frame.image, q_frames[tr.index]


def scenario_inputs(rig: Any, stop: int | None = None, body: bool = False,
                    mag_calibration: bool = False) -> dict[str, Any]:
    """Truth arrays and IMU segment orientations at the frames' stamp times for a rig.

    ``body``: the elbow-constrained :class:`edge.orientation.body.BodyOrientation` (True) or
    five independent orientation filters (False). ``mag_calibration``: each node's magnetometer
    corrected by the rig's hidden hard and soft iron, standing in for an installation
    figure-of-eight calibration (``fit_mag_calibration``); off: the raw field, as before."""
    from edge.fusion.imu_front import offline_orientations
    from edge.skeleton import Mounting

    tru = rig.truth
    n = rig.n_frames if stop is None else min(stop, rig.n_frames)
    mount = Mounting(np.asarray(tru["mount_quat"], dtype=np.float64))
    t_stamp = np.asarray(tru["t_stamp_ns"], dtype=np.int64)[:n]
    # the camera stamps frames late by its latency; the IMU blocks carry true times. A live
    # system sees both on the synchronised host clock; here the frame's stamp is what we know.
    cal = None
    if mag_calibration:
        from edge.types import SEGMENTS

        cal = {s: (np.asarray(rig.nodes[s].hard_iron_ut, dtype=np.float64),
                   np.linalg.inv(np.asarray(rig.nodes[s].soft_iron, dtype=np.float64)))
               for s in SEGMENTS}
    q_seg, _ = offline_orientations(rig.imu_blocks(), rig.imu_scales, t_stamp, mount, body=body,
                                    mag_calibration=cal)
    return {"q": q_seg, "truth_px": np.asarray(tru["joints_2d"])[:n],
            "truth_3d": np.asarray(tru["joints_3d"])[:n], "visible": np.asarray(tru["visible"])[:n],
            "n": n}


def skeleton_for(subject: SubjectMeasurements) -> Skeleton:
    return Skeleton(subject)
