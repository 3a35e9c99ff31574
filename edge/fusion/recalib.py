"""A later re-solve of the self-calibrated camera, adopted only when held-out frames say so.

The first camera (:class:`edge.camera_model.DltAccumulator`) comes from ~1.2 s of a nearly
static body: its focal length and its distance along the viewing ray are poorly pinned (on the
rig 0.4-8 m off, often at a field-of-view bound). After the fused loop starts, the IMU pose and
the gate-accepted parts keep coming, so the same free-root solve can be repeated over a longer
window with more pose variety. Whether the new camera is better cannot be judged on the points
it was fitted to (it always fits them at least as well), so:

* the recorded fused-loop frames are split alternately into a fit half and a held-out half; the
  new camera is solved on the calibration frames plus the fit half (at most
  ``solve_frames`` of them, spread over the window, the first calibration frame always in it,
  so the world's origin stays the same root);
* the arm IMUs' heading offsets drift over seconds, so each camera (the old and the new) gets
  them searched for it on the held-out frames (:func:`edge.camera_model.search_headings`, four
  angles profiled out the same way for both; the camera itself is not fitted there), so
  neither is favoured by headings fitted at another time;
* on the held-out half each camera places each frame's root itself (robust free-root least
  squares) and is scored by the mean capped squared reprojection error
  (:func:`held_out_score`); the new camera is adopted only if its score is below ``adopt_ratio``
  of the old one's.

On adoption the pipeline re-expresses its filters' roots in the new camera's world: the IMU
world's rotation is shared by both cameras (the IMUs define it), and both worlds have their
origin at the root of the first calibration frame, so only where the current root is differs.
It is chosen so that the current fused pose projects through the new camera where it did
through the old one (:func:`root_for_pixels`), so the output does not jump at the switch.

Measured on the rig (ten 400-frame runs, tracker seeds 0 / 1, ours px; edge/fusion/README.md,
"Conditioning of the self-calibrated camera"): baseline 40.5 / 29.7; with this default
(``ResolveParams()``) 38.1 / 29.7, one adoption in twenty runs (alt_bend_scoop_lift 98.6 ->
74.5). The held-out frames' pixels are the trackers' (12-18 px RMS after calibration), so the
criterion is dominated by them more than by the camera; off by default
(``PipelineParams.resolve`` None). The decision costs 1-3 s of CPU here, run in a background
thread over ``lag_frames``.

Pure maths plus a small frame buffer and the worker thread; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from edge import camera_model as cm

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class ResolveParams:
    """``after_frames``: fused frames after calibration before the re-solve; ``record_every``:
    record one fused frame in this many (with ``min_parts`` or more accepted parts);
    ``solve_frames``: at most this many frames in the new solve (spread evenly, the first
    calibration frame kept); ``adopt_ratio``: the new camera's held-out score must be below
    this fraction of the old one's; ``cap_px``: the score's per-point cap (a lost tracker
    counts at most this much); ``floor_score``: held-out roots on the calibration floor
    (:func:`floor_roots`) rather than free in 3-D; ``headings_on``: where each camera's arm
    heading offsets are searched before scoring, "held_out" or "fit" (the fit half plus the
    calibration frames); ``lag_frames``: the decision is taken
    this many frames after the recording stops (the solve runs meanwhile, in a background
    thread when ``background``, so the loop does not stall for the 1-5 s it costs here; the
    pipeline waits for it at that frame if it is not done, which keeps offline runs
    deterministic); ``dlt``: the solve's parameters (the floor prior of the first
    solve holds a 1.2 s window; over seconds the subject may bend, so it is looser here)."""

    after_frames: int = 150
    record_every: int = 3
    min_parts: int = 3
    solve_frames: int = 40
    adopt_ratio: float = 0.9
    cap_px: float = 20.0
    floor_score: bool = True
    headings_on: str = "held_out"
    lag_frames: int = 50
    background: bool = True
    dlt: cm.DltParams = field(default_factory=lambda: cm.DltParams(floor_sigma_m=0.25))

    def __post_init__(self) -> None:
        if self.after_frames < 1 or self.record_every < 1 or self.solve_frames < 3:
            raise ValueError("after_frames, record_every must be >= 1 and solve_frames >= 3")
        if not 0.0 < self.adopt_ratio <= 1.0:
            raise ValueError(f"adopt_ratio must be in (0, 1], got {self.adopt_ratio}")
        if self.headings_on not in ("held_out", "fit"):
            raise ValueError(f"headings_on must be 'held_out' or 'fit', got {self.headings_on!r}")
        if self.lag_frames < 0:
            raise ValueError(f"lag_frames must be >= 0, got {self.lag_frames}")
        if self.min_parts < 3:
            raise ValueError(f"min_parts must be >= 3 (a free root takes 3), got {self.min_parts}")


@dataclass(frozen=True)
class ResolveDecision:
    """The outcome: the new solution (None when the solve was refused), both held-out scores
    (px^2, mean capped squared error), whether it is adopted, and why."""

    solution: cm.FreeRootSolution | None
    old_score: float
    new_score: float
    adopted: bool
    reason: str
    n_fit_frames: int = 0
    n_held_out_frames: int = 0


Points = tuple[F64, F64, NDArray[np.int64], F64, NDArray[np.int64]]


def _cat(frames: list[tuple[int, F64, F64, F64, NDArray[np.int64]]]) -> Points:
    X = np.concatenate([f[1] for f in frames])
    x = np.concatenate([f[2] for f in frames])
    fid = np.concatenate([np.full(f[1].shape[0], f[0], dtype=np.int64) for f in frames])
    B = np.concatenate([f[3] for f in frames])
    S = np.concatenate([f[4] for f in frames])
    return X, x, fid, B, S


def floor_roots(P: F64, xyz_rel: F64, uv: F64, frame_ids: NDArray[np.int64],
                floor_z: float = 0.0, robust_px: float = 10.0) -> F64:
    """Per-point reprojection errors (px) with each frame's root on the floor plane
    ``z = floor_z`` and only its horizontal position free (robust least squares, Huber at
    ``robust_px``, the same linear system as :func:`edge.camera_model.roots_for_camera`).

    With the root's height held, a camera at the wrong distance along the viewing ray (the
    dolly-zoom ambiguity a free 3-D root absorbs) can no longer explain the pixels."""
    p = np.asarray(P, dtype=np.float64)
    frames, inv = np.unique(frame_ids, return_inverse=True)
    Xh = np.concatenate([xyz_rel, np.ones((xyz_rel.shape[0], 1))], axis=1)
    u, v = uv[:, 0], uv[:, 1]
    au = u[:, None] * p[2, :3] - p[0, :3]
    av = v[:, None] * p[2, :3] - p[1, :3]
    bu = Xh @ p[0] - u * (Xh @ p[2]) - au[:, 2] * floor_z
    bv = Xh @ p[1] - v * (Xh @ p[2]) - av[:, 2] * floor_z
    a2u, a2v = au[:, :2], av[:, :2]
    aa = a2u[:, :, None] * a2u[:, None, :] + a2v[:, :, None] * a2v[:, None, :]
    ab = a2u * bu[:, None] + a2v * bv[:, None]
    cam = cm.CameraModel(P=p)
    w = np.ones(xyz_rel.shape[0])
    err = np.zeros(xyz_rel.shape[0])
    for _ in range(4):
        ata = np.zeros((frames.size, 2, 2))
        atb = np.zeros((frames.size, 2))
        np.add.at(ata, inv, w[:, None, None] * aa)
        np.add.at(atb, inv, w[:, None] * ab)
        ata += 1e-12 * np.trace(ata, axis1=1, axis2=2)[:, None, None] * np.eye(2)
        rxy = np.linalg.solve(ata, atb[..., None])[..., 0]
        roots = np.column_stack([rxy, np.full(frames.size, floor_z)])
        err = cam.reprojection_errors(xyz_rel + roots[inv], uv)
        w = np.minimum(1.0, robust_px / np.maximum(err, 1e-9))
    return np.asarray(err, dtype=np.float64)


def held_out_score(P: F64, pts: Points, heading_rad: F64 | None, cap_px: float = 20.0,
                   floor_z: float | None = 0.0) -> float:
    """Mean of min(err, cap)^2 (px^2) over held-out points, each frame's root placed by the
    camera ``P`` itself (robust least squares, Huber at cap/2): on the floor plane
    ``floor_z`` (:func:`floor_roots`; the UKF holds the root there too) or free in 3-D
    (None). The arm bones are turned by ``heading_rad`` (4,) (None: uncorrected)."""
    X, x, fid, B, S = pts
    Xc = cm.heading_corrected(X, B, S, heading_rad) if heading_rad is not None else X
    if floor_z is None:
        err = cm.roots_for_camera(P, Xc, x, fid, robust_px=cap_px / 2.0)[2]
    else:
        err = floor_roots(P, Xc, x, fid, floor_z, robust_px=cap_px / 2.0)
    return float(np.mean(np.minimum(err, cap_px) ** 2))


def root_for_pixels(camera: cm.CameraModel, joints_rel: F64, uv: F64,
                    start: F64 | None = None) -> F64:
    """The root (3,) m that puts root-relative joints ``joints_rel`` (J, 3) at pixels ``uv``
    (J, 2) through ``camera`` (least squares; the pose and the pixels are the caller's, e.g.
    the fused pose and its projection through the previous camera). Raises CameraModelError
    with fewer than two finite joints."""
    ok = np.all(np.isfinite(uv), axis=1) & np.all(np.isfinite(joints_rel), axis=1)
    if ok.sum() < 2:
        raise CameraModelError("a root needs at least two joints with pixels")
    roots, _, _ = cm.roots_for_camera(camera.P, joints_rel[ok], uv[ok],
                                      np.zeros(int(ok.sum()), dtype=np.int64))
    return np.asarray(roots[0], dtype=np.float64)


CameraModelError = cm.CameraModelError


class Recalibrator:
    """Holds the calibration frames and the recorded fused frames; :meth:`decide` re-solves.

    ``calib``: the first solve's accumulator (its frames and points are copied); ``old``: its
    solution. :meth:`record` takes one fused frame's root-relative IMU joints (J, 3), pixels
    (J, 2), accepted mask (J,), arm bones (J, 2, 3) and segment ids (J, 2);
    :meth:`due` says when to decide.
    """

    def __init__(self, params: ResolveParams, calib: cm.DltAccumulator,
                 old: cm.FreeRootSolution, calibrated_at: int) -> None:
        self.params = params
        self.old = old
        self.image_size = calib.image_size
        self.calibrated_at = calibrated_at
        X, x, f, B, S = calib.points()
        self._calib: list[tuple[int, F64, F64, F64, NDArray[np.int64]]] = []
        if B is None or S is None:
            B = np.zeros((X.shape[0], 2, 3))
            S = np.zeros((X.shape[0], 2), dtype=np.int64)
        for fr in calib.frames:
            sel = f == fr
            self._calib.append((int(fr), X[sel], x[sel], B[sel], S[sel]))
        self._rec: list[tuple[int, F64, F64, F64, NDArray[np.int64]]] = []
        self.done = False

    def record(self, frame: int, rel: F64, uv: F64, ok: NDArray[np.bool_], bones: F64,
               seg: NDArray[np.int64]) -> None:
        if self.done or (frame - self.calibrated_at) % self.params.record_every:
            return
        ok = np.asarray(ok, bool) & np.all(np.isfinite(uv), axis=1)
        if ok.sum() < self.params.min_parts:
            return
        self._rec.append((int(frame), rel[ok].copy(), uv[ok].copy(), bones[ok].copy(),
                          seg[ok].copy()))

    def due(self, frame: int) -> bool:
        return not self.done and frame - self.calibrated_at >= self.params.after_frames

    def start(self, frame: int) -> None:
        """Stop recording and start the decision (in a background thread when the params say
        so); :meth:`result` at ``frame + lag_frames`` returns it."""
        import concurrent.futures

        self.done = True
        self.ready_at = frame + self.params.lag_frames
        if self.params.background:
            self._pool = concurrent.futures.ThreadPoolExecutor(
                max_workers=1, thread_name_prefix="kinefuse-resolve")
            self._future: concurrent.futures.Future[ResolveDecision] | None = \
                self._pool.submit(self._timed_decide)
        else:
            self._future = None
            self._decision = self._timed_decide()

    def result(self, frame: int) -> ResolveDecision | None:
        """The decision once ``frame`` reaches the start frame plus ``lag_frames`` (waiting for
        the background solve if it is still running), else None."""
        if not self.done or frame < getattr(self, "ready_at", frame + 1):
            return None
        if self._future is not None:
            self._decision = self._future.result()
            self._pool.shutdown(wait=False)
            self._future = None
        return self._decision

    def _timed_decide(self) -> ResolveDecision:
        import time

        t0 = time.thread_time()
        dec = self.decide()
        self.cpu_s = time.thread_time() - t0
        return dec

    def decide(self) -> ResolveDecision:
        """Re-solve and compare on the held-out frames (marks the recalibrator done)."""
        p = self.params
        self.done = True
        self.cpu_s = float("nan")
        fit = self._rec[0::2]
        held = self._rec[1::2]
        if len(held) < 5:
            return ResolveDecision(None, float("nan"), float("nan"), False,
                                   f"too few recorded frames ({len(self._rec)})")
        acc = cm.DltAccumulator(
            replace(p.dlt, min_frames=3, solve_frames=p.solve_frames),
            image_size=self.image_size)
        for fr, X, x, B, S in self._calib + fit:
            acc.add(fr, X, x, None, B, S)
        try:
            new = acc.solve()
        except cm.CameraModelError as exc:
            return ResolveDecision(None, float("nan"), float("nan"), False,
                                   f"re-solve refused: {exc}", acc.n_frames, len(held))
        held_pts = _cat(held)
        h_pts = held_pts if p.headings_on == "held_out" else _cat(self._calib + fit)
        scores = []
        for P in (self.old.camera.P, new.camera.P):
            # each camera with the arm headings that suit it best (on the held-out frames by
            # default: a nuisance of 4 angles, profiled out the same way for both; the camera
            # itself is not fitted there)
            h = cm.search_headings(P, *h_pts)
            scores.append(held_out_score(P, held_pts, h, p.cap_px,
                                         0.0 if p.floor_score else None))
        adopt = bool(scores[1] < p.adopt_ratio * scores[0])
        why = (f"held-out score {scores[1]:.1f} vs {scores[0]:.1f} px^2 "
               f"({'adopted' if adopt else 'kept the old camera'}, ratio {p.adopt_ratio})")
        return ResolveDecision(new, scores[0], scores[1], adopt, why, acc.n_frames, len(held))
