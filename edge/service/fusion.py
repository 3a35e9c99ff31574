"""The live fusion engine the service (and ``kinefuse replay``) drives: IMU samples in time order,
camera frames when there is time for them.

Stages, all from the layers below (nothing of the method is re-implemented here):

* per IMU sample: that node's orientation filter, through :class:`edge.fusion.imu_front.ImuFront`
  (orientations slerped to each frame's capture time);
* sensor-to-segment mounting (:func:`edge.skeleton.calibrate_mounting`): the subject stands in the
  N-pose (DESIGN.md reference pose) for the first ``mount_s`` seconds of camera frames; their
  mean sensor orientations give the mounting, as every IMU suit does at start-up;
* per camera frame: :class:`edge.pipeline.FusionPipeline` (background, IMU prediction, trackers,
  gate, UKF). It starts, as in the paper, from first-frame boxes given by a ``bootstrap``
  callable, as in the paper ("for the first frame, the position and size of each tracked body
  part is given"): ``fusion.init_file`` names an .npz with the first-frame joints (and the
  mounting, which then replaces the N-pose step); the simulated rig's truth file is one. Without
  it the engine outputs the IMU-only pose (orientations and joints about a fixed root) and says
  so once in the log.
* automatic start (:mod:`edge.service.camera_store`, :mod:`edge.fusion.autostart`): without an
  init file, a camera saved by an earlier session (``fusion.camera_file``) lets the engine find
  the subject's root in the foreground and start the trackers from the projected IMU pose; a
  camera the pipeline calibrates itself is saved there for the next session.

Deterministic for a given input order: replay (time order) gives the same poses on the same log
every time. Live, the service hands a frame over before the last few ms of IMU samples measured
before it have arrived; the engine then carries those nodes forward by their gyro rates
(:meth:`LiveFusion.orientations_at`), so such a frame's pose differs from replay's by that
extrapolation (the frames and nodes concerned are logged as ``fusion`` INFO events).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edge import quat
from edge.config import Config
from edge.types import JOINTS, MODEL_JOINTS, SEGMENTS, Frame, ImuSample, SubjectMeasurements

F64 = NDArray[np.float64]
Box = tuple[float, float, float, float]
#: (frame) -> first-frame boxes per joint, or None when this frame cannot start the tracking.
Bootstrap = Callable[[Frame], "Mapping[str, Box] | None"]

log = logging.getLogger("kinefuse.fusion")


@dataclass(frozen=True)
class ImuOnlyResult:
    """The engine's output before (or without) the vision start: segment orientations (5, 4)
    and the model joints (8, 3) about a root at the origin."""

    seq: int
    t_ns: int
    orientations: F64
    joints_3d: F64


class LiveFusion:
    """IMU samples -> segment orientations; frames -> fused pose. Not thread-safe (one fusion
    thread). ``mount_s``: length of the N-pose at start-up when no ``mounting`` is given."""

    def __init__(self, subject: SubjectMeasurements, *, tracker: str = "lsst",
                 gate: Any = None, camera_fps: float = 25.0,
                 mount_s: float = 1.0, bootstrap: Bootstrap | None = None,
                 mounting: Any = None, pipeline_params: Any = None,
                 max_extrapolation_ms: float = 25.0, camera_session: Any = None) -> None:
        from edge.fusion.imu_front import ImuFront
        from edge.pipeline import FusionPipeline, PipelineParams
        from edge.skeleton import Skeleton

        params = pipeline_params or PipelineParams()
        params = replace(params, tracker=tracker, **({"gate": gate} if gate is not None else {}))
        self.subject = subject
        # without the IMU-only baseline UKF (an evaluation baseline, FrameResult.imu_only_*):
        # the service publishes only the fused pose, and the second filter cost ~2 ms a frame
        self.pipeline = FusionPipeline(subject, params, with_imu_only=False)
        self.skeleton = Skeleton(subject)
        self.front = ImuFront()
        self._mount_frames = max(1, int(round(mount_s * camera_fps)))
        self._mount_buf: list[F64] = []
        self._mounting: Any = mounting  # edge.skeleton.Mounting; None: N-pose at start-up
        self._bootstrap = bootstrap
        #: edge.service.camera_store.CameraSession: saved camera, automatic start (or None)
        self.camera_session = camera_session
        self._started = False
        self._warned_no_bootstrap = False
        self.frames_seen = 0
        if max_extrapolation_ms < 0:
            raise ValueError(f"max_extrapolation_ms must be >= 0, got {max_extrapolation_ms}")
        self.max_extrapolation_ns = int(round(max_extrapolation_ms * 1e6))
        #: per node: (t_sample_ns, gyro rad/s (3,), ns since the sample before) of the newest
        self._newest: dict[str, tuple[int, F64, int]] = {}
        #: the nodes whose orientation the last frame carried forward over samples that were
        #: measured before it but had not arrived (more than 1.5 sample periods past the
        #: newest), and how far (ns); see orientations_at
        self.last_extrapolation_ns: dict[str, int] = {}

    @classmethod
    def from_config(cls, cfg: Config, bootstrap: Bootstrap | None = None) -> LiveFusion:
        from edge.fusion.gating import GateParams

        gate = GateParams(appearance_threshold=cfg.fusion.appearance_threshold,
                          position_threshold=cfg.fusion.position_threshold,
                          distance_threshold=cfg.fusion.distance_threshold)
        fps = cfg.camera.fps if cfg.camera is not None else 25.0
        mounting = None
        if bootstrap is None and cfg.fusion.init_file is not None:
            bootstrap, mounting = file_bootstrap(cfg.fusion.init_file, cfg.subject.measurements())
        from edge.service.camera_store import CameraSession, default_path
        from edge.skeleton import Skeleton

        path = default_path(cfg.fusion.camera_file)
        session = None if path is None else CameraSession(
            path, Skeleton(cfg.subject.measurements()),
            cfg.camera.uri if cfg.camera is not None else "", load=bootstrap is None)
        from edge.pipeline import PipelineParams

        params = PipelineParams(solve_lag_frames=cfg.fusion.background_solve_frames,
                                learn_after_calibration=cfg.fusion.learn_after_calibration)
        if not cfg.fusion.skin_hands:
            params = replace(params, skin=None)
        if not cfg.fusion.arm_lines:
            params = replace(params, arm_lines=None)
        if cfg.camera is not None:
            # the lens's field of view (load_config checked it is 0 or 30-120 deg)
            hfov = cfg.camera.hfov_deg
            prior = replace(params.dlt.prior, hfov_deg=hfov if hfov else None)
            params = replace(params, dlt=replace(params.dlt, prior=prior))
        return cls(cfg.subject.measurements(), tracker=cfg.fusion.tracker, gate=gate,
                   camera_fps=fps, bootstrap=bootstrap, mounting=mounting,
                   pipeline_params=params, camera_session=session)

    # -- FusionEngine --------------------------------------------------------------------------
    def on_imu(self, s: ImuSample) -> None:
        self.front.push(s)
        prev = self._newest.get(s.node)
        if prev is None or s.t_sample_ns > prev[0]:
            period = s.t_sample_ns - prev[0] if prev is not None else 0
            self._newest[s.node] = (s.t_sample_ns, np.asarray(s.gyro_rps, dtype=np.float64),
                                    period)

    def orientations_at(self, t_ns: int, sensor: bool = False) -> F64:
        """Segment (or, ``sensor``: sensor) orientations (5, 4) at ``t_ns``.

        Between a node's samples: the front's slerp. Past a node's newest sample: the newest
        orientation carried forward by the newest bias-corrected gyro rate,
        ``q(t) = q_n exp((w_n - b) (t - t_n))`` (the filters' own propagation step,
        edge.orientation.kalman), for at most ``max_extrapolation_ns``; beyond that it is
        held (a node that stopped sending). In time order (replay) that is less than one
        sample period (the front held the newest before); live, the service hands a frame
        to the fusion before the samples measured just before it have arrived (a 3-sample
        SAMPLE frame reaches the host ~14 ms after its first sample is measured): the nodes
        carried over such missing samples are left in :attr:`last_extrapolation_ns` (the
        service logs them)."""
        q = self.front.sensor_orientations_at(t_ns)
        extra: dict[str, int] = {}
        limit = self.max_extrapolation_ns
        for i, seg in enumerate(SEGMENTS):
            newest = self._newest.get(seg)
            if newest is None or t_ns <= newest[0] or limit <= 0:
                continue
            rate = newest[1] - self._gyro_bias(seg)
            if not np.all(np.isfinite(rate)):
                continue  # a clipped or missing reading: hold, as without extrapolation
            dt_ns = min(t_ns - newest[0], limit)
            if newest[2] > 0 and t_ns - newest[0] > 1.5 * newest[2]:
                extra[seg] = dt_ns  # samples before the frame have not arrived (live)
            q[i] = quat.mul(q[i], quat.from_rotvec(rate * (dt_ns * 1e-9)))
        self.last_extrapolation_ns = extra
        return q if sensor else self.front.mounting.segment_orientations(q)

    def _gyro_bias(self, seg: str) -> F64:
        """The node filter's current gyro bias estimate (rad/s), zeros when the front's stage
        has none to offer (BodyOrientation)."""
        bias = self.front.gyro_bias(seg)
        return np.zeros(3) if bias is None else bias

    def on_frame(self, frame: Frame) -> Any:
        """The pipeline's FrameResult, an :class:`ImuOnlyResult`, or None while calibrating."""
        from edge.skeleton import calibrate_mounting

        self.frames_seen += 1
        if not self.front.ready():
            return None  # not every node has reported yet
        t = frame.t_sample_ns
        if self._mounting is None:
            self._mount_buf.append(self.orientations_at(t, sensor=True))
            if len(self._mount_buf) < self._mount_frames:
                return None
            self._mounting = calibrate_mounting(np.stack(self._mount_buf))
            self._mount_buf = []
        self.front.mounting = self._mounting
        q = self.orientations_at(t)
        if not self._started:
            boxes = self._bootstrap(frame) if self._bootstrap is not None else None
            session = self.camera_session
            if boxes is None and self._bootstrap is None and session is not None:
                found = session.offer(self.pipeline, frame, q)
                if found is not None:
                    self._started = True
                    return self.pipeline.start(frame.image, frame.t_sample_ns, q,
                                               root=found.root, e0=found.e0)
            if boxes is None:
                if (self._bootstrap is None and not self._warned_no_bootstrap
                        and (session is None or session.camera is None)):
                    self._warned_no_bootstrap = True
                    log.warning("no first-frame boxes for the trackers on this camera: "
                                "publishing the IMU-only pose")
                return ImuOnlyResult(frame.seq, frame.t_sample_ns, q,
                                     self.skeleton.forward(q, np.zeros(3)))
            self._started = True
            return self.pipeline.start(frame.image, frame.t_sample_ns, q, boxes=boxes)
        result = self.pipeline.step(frame.image, frame.t_sample_ns, q)
        if self.camera_session is not None:
            self.camera_session.after(self.pipeline, frame)
        return result

    def drain_events(self) -> list[Any]:
        """The ``fusion`` DriverEvents queued since the last call (automatic start, saved or
        refused camera), for the service to write to /events."""
        return self.camera_session.drain_events() if self.camera_session is not None else []


def file_bootstrap(path: Path, subject: SubjectMeasurements) -> tuple[Bootstrap, Any]:
    """(bootstrap, mounting or None) from an init file: ``joints_2d`` (F, 6, 2) px per frame
    index (the first frame the fusion sees, seq modulo F, starts the trackers) and optionally
    ``mount_quat`` (5, 4). The simulated rig's truth file (``Rig.save_truth``) is one.
    Raises ValueError naming the file and the missing or malformed array."""
    from edge.pipeline import boxes_from_points
    from edge.skeleton import Mounting

    try:
        with np.load(path) as z:
            uv = np.asarray(z["joints_2d"], dtype=np.float64)
            mount = np.asarray(z["mount_quat"], dtype=np.float64) if "mount_quat" in z else None
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"fusion.init_file {path}: {exc} (needs joints_2d (F, 6, 2), "
                         "optionally mount_quat (5, 4))") from exc
    if uv.ndim == 2:
        uv = uv[None]
    if uv.ndim != 3 or uv.shape[1:] != (len(JOINTS), 2):
        raise ValueError(f"fusion.init_file {path}: joints_2d has shape {uv.shape}, "
                         f"expected (F, {len(JOINTS)}, 2)")
    if mount is not None and mount.shape != (len(SEGMENTS), 4):
        raise ValueError(f"fusion.init_file {path}: mount_quat has shape {mount.shape}, "
                         f"expected ({len(SEGMENTS)}, 4)")

    def boot(frame: Frame) -> Mapping[str, Box] | None:
        p = uv[frame.seq % uv.shape[0]]
        return boxes_from_points(p, subject) if np.all(np.isfinite(p)) else None

    return boot, (Mounting(mount) if mount is not None else None)


def _gate_dict(g: Any, result: Any) -> dict[str, Any]:
    # a hand measured by its skin (PipelineParams.skin) or an elbow by its forearm's line
    # (PipelineParams.arm_lines): the gate judged its tracker, whose answer the UKF was not
    # given, so only the innovation check can have refused the part
    lines = g.joint in getattr(result, "lines_measured", ())
    skin = lines or g.joint in getattr(result, "skin_measured", ())
    refused = ("innovation" if g.joint in getattr(result, "innovation_rejected", ()) else
               "off_body" if (not skin and g.joint in getattr(result, "off_body_rejected", ()))
               else "")
    # while calibrating there is no UKF: an accepted part goes to the camera's points
    used = (g.joint in result.used) if result.calibrated else bool(g.accepted)
    return {"accepted": bool(g.accepted), "appearance_ok": bool(g.appearance_ok),
            "position_ok": bool(g.position_ok), "distances_ok": bool(g.distance_ok),
            "appearance_change": float(g.appearance_change),
            "position_diff_px": float(abs(g.position_change - g.imu_position_change)),
            "distances_change_px": float(g.distance_change), "used": used,
            "refused_by": refused,
            "measured_by": "lines" if lines else "skin" if skin else "tracker"}


def publish_result(rec: Any, frame: Frame, result: Any) -> None:
    """Write one engine result: /fusion/pose, /tf, /skeleton and (with tracking) the 2D joints."""
    t = frame.t_sample_ns
    if isinstance(result, ImuOnlyResult):
        rec.write_pose(t, {s: result.orientations[i] for i, s in enumerate(SEGMENTS)},
                       {j: result.joints_3d[i] for i, j in enumerate(MODEL_JOINTS)})
        return
    segments = ({s: result.orientations[i] for i, s in enumerate(SEGMENTS)}
                if result.orientations is not None else {})
    joints3d = ({j: result.fused_3d[i] for i, j in enumerate(MODEL_JOINTS)}
                if result.fused_3d is not None else {})
    gates = {g.joint: _gate_dict(g, result) for g in result.gates}
    joints2d = {j: result.fused_px[i] for i, j in enumerate(JOINTS)}
    conf = {j: float(result.confidence[i]) for i, j in enumerate(JOINTS)}
    pred = ({j: result.predicted_px[i] for i, j in enumerate(JOINTS)}
            if result.predicted_px is not None else None)
    rec.write_pose(t, segments, joints3d, gates or None, joints2d, conf, pred,
                   camera=frame.camera)
