"""Pure conversions between kinefuse values and the protobuf messages of the log.

No I/O, no clocks: every function takes the session's ``utc_offset_ns`` (UTC = monotonic + offset,
DESIGN.md "Time") explicitly and returns messages or bytes. The replay backend uses the ``decode_*``
functions to rebuild exactly the :class:`edge.types.ImuSample` / :class:`edge.types.Frame` values
the live drivers yielded.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from numpy.typing import NDArray

from edge.recorder import schemas as S
from edge.types import DriverEvent, Frame, ImuSample

#: Where each segment frame's origin sits in the model (DESIGN.md body frame convention).
SEGMENT_ORIGIN: dict[str, str] = {
    "torso": "root",
    "left_upper_arm": "left_shoulder",
    "left_forearm": "left_elbow",
    "right_upper_arm": "right_shoulder",
    "right_forearm": "right_elbow",
}
#: Lines of the drawn skeleton (the model's 7 links; the paper's Fig. 2 pairs are a subset).
SKELETON_LINKS: tuple[tuple[str, str], ...] = (
    ("root", "neck"),
    ("neck", "left_shoulder"),
    ("neck", "right_shoulder"),
    ("left_shoulder", "left_elbow"),
    ("left_elbow", "left_hand"),
    ("right_shoulder", "right_elbow"),
    ("right_elbow", "right_hand"),
)
LOG_LEVELS: dict[str, int] = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
GATE_KEYS: tuple[str, ...] = (
    "accepted", "appearance_ok", "position_ok", "distances_ok",
    "appearance_change", "position_diff_px", "distances_change_px", "used", "refused_by",
    "measured_by",
)


def _ts(msg: Any, utc_ns: int) -> None:
    msg.seconds, msg.nanos = divmod(int(utc_ns), 1_000_000_000)


# --- IMU ------------------------------------------------------------------------------------------
def imu_message(s: ImuSample, utc_offset_ns: int) -> Any:
    """``kinefuse.ImuSample`` for one sample (timestamp = t_sample_ns mapped to UTC)."""
    return fill_imu_message(S.ImuSampleMsg(), s, utc_offset_ns)


def fill_imu_message(m: Any, s: ImuSample, utc_offset_ns: int) -> Any:
    """Set every field of the ``kinefuse.ImuSample`` ``m`` from ``s`` and return it. Reusing
    one message per node (the recorder's writer thread does) serialises to exactly the bytes of
    a fresh :func:`imu_message` (every field is assigned, so nothing of the previous sample
    stays) at about three quarters of the cost."""
    m.node = s.node
    m.seq = s.seq
    m.t_device_us = s.t_device_us & 0xFFFFFFFF
    m.t_sample_ns = s.t_sample_ns
    m.t_recv_ns = s.t_recv_ns
    m.temp_c = s.temp_c
    m.flags = int(s.flags)
    m.timestamp.seconds, m.timestamp.nanos = divmod(s.t_sample_ns + utc_offset_ns, 1_000_000_000)
    r = m.acc_raw
    r.x, r.y, r.z = s.acc_raw
    r = m.gyro_raw
    r.x, r.y, r.z = s.gyro_raw
    r = m.mag_raw
    r.x, r.y, r.z = s.mag_raw
    v = m.acc_mps2
    v.x, v.y, v.z = s.acc_mps2.tolist()
    v = m.gyro_rps
    v.x, v.y, v.z = s.gyro_rps.tolist()
    v = m.mag_ut
    v.x, v.y, v.z = s.mag_ut.tolist()
    return m


def decode_imu(data: bytes) -> ImuSample:
    """The :class:`ImuSample` a ``kinefuse.ImuSample`` message was made from (bit-exact)."""
    m = S.ImuSampleMsg.FromString(data)
    a, g, mg = m.acc_mps2, m.gyro_rps, m.mag_ut
    return ImuSample(
        node=m.node, seq=m.seq, t_device_us=m.t_device_us,
        t_sample_ns=m.t_sample_ns, t_recv_ns=m.t_recv_ns,
        acc_raw=(m.acc_raw.x, m.acc_raw.y, m.acc_raw.z),
        gyro_raw=(m.gyro_raw.x, m.gyro_raw.y, m.gyro_raw.z),
        mag_raw=(m.mag_raw.x, m.mag_raw.y, m.mag_raw.z),
        acc_mps2=np.array((a.x, a.y, a.z)), gyro_rps=np.array((g.x, g.y, g.z)),
        mag_ut=np.array((mg.x, mg.y, mg.z)), temp_c=m.temp_c, flags=m.flags,
    )


# --- camera ---------------------------------------------------------------------------------------
def compressed_image(frame: Frame, jpeg: bytes, utc_offset_ns: int,
                     frame_id: str | None = None) -> Any:
    """foxglove.CompressedImage; ``frame_id`` defaults to the camera name."""
    m = CompressedImage(frame_id=frame_id or frame.camera, data=jpeg, format="jpeg")
    _ts(m.timestamp, frame.t_sample_ns + utc_offset_ns)
    return m


def raw_image(frame: Frame, utc_offset_ns: int, frame_id: str | None = None) -> Any:
    img = np.ascontiguousarray(frame.image)
    h, w = img.shape[:2]
    m = RawImage(frame_id=frame_id or frame.camera, width=w, height=h, encoding="bgr8", step=w * 3,
                 data=img.tobytes())
    _ts(m.timestamp, frame.t_sample_ns + utc_offset_ns)
    return m


def frame_size(frame: Frame) -> tuple[int, int]:
    """(height, width) px of a frame without decoding it: a lazily decoded JPEG frame
    (:class:`drivers.camera.common.JpegFrame`) knows them from its header."""
    hw = getattr(frame, "height_width", None)
    if hw is not None:
        return int(hw[0]), int(hw[1])
    h, w = frame.image.shape[:2]
    return int(h), int(w)


def frame_info(frame: Frame, fmt: str, utc_offset_ns: int) -> Any:
    h, w = frame_size(frame)
    m = S.FrameInfoMsg(camera=frame.camera, seq=frame.seq, t_sample_ns=frame.t_sample_ns,
                       t_recv_ns=frame.t_recv_ns, t_device_ns=frame.t_device_ns,
                       field=frame.field, width=w, height=h, format=fmt)
    _ts(m.timestamp, frame.t_sample_ns + utc_offset_ns)
    return m


def decode_frame(info_data: bytes, image_schema: str, image_data: bytes) -> Frame:
    """Rebuild a :class:`Frame` from its FrameInfo and its CompressedImage/RawImage.

    Raises ValueError when the image cannot be decoded.
    """
    import cv2

    info = S.FrameInfoMsg.FromString(info_data)
    if image_schema == "foxglove.CompressedImage":
        ci = CompressedImage.FromString(image_data)
        img = cv2.imdecode(np.frombuffer(ci.data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(
                f"frame {info.seq} of {info.camera!r}: undecodable {ci.format!r} image")
    elif image_schema == "foxglove.RawImage":
        ri = RawImage.FromString(image_data)
        if ri.encoding != "bgr8":
            raise ValueError(f"frame {info.seq}: raw encoding {ri.encoding!r} is not bgr8")
        img = np.frombuffer(ri.data, np.uint8).reshape(ri.height, ri.width, 3).copy()
    else:
        raise ValueError(f"not an image schema: {image_schema!r}")
    pixels: NDArray[np.uint8] = np.asarray(img, dtype=np.uint8)
    return Frame(camera=info.camera, seq=info.seq, t_sample_ns=info.t_sample_ns,
                 t_recv_ns=info.t_recv_ns, t_device_ns=info.t_device_ns, image=pixels,
                 field=info.field or "frame")


def camera_calibration(cal: Mapping[str, Any], t_ns: int, utc_offset_ns: int,
                       frame_id: str = "camera") -> Any:
    """foxglove.CameraCalibration from ``{"frame_id", "width", "height", "K" (9), "D", "P" (12)}``.

    ``P`` defaults to ``[K | 0]``, ``R`` to the identity, distortion model to ``plumb_bob``.
    """
    k = [float(x) for x in np.asarray(cal["K"], dtype=float).ravel()]
    if len(k) != 9:
        raise ValueError(f"camera calibration K must have 9 values, got {len(k)}")
    p = cal.get("P")
    pl = ([float(x) for x in np.asarray(p, dtype=float).ravel()] if p is not None
          else [k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0])
    m = CameraCalibration(frame_id=str(cal.get("frame_id", frame_id)),
                          width=int(cal["width"]), height=int(cal["height"]),
                          distortion_model=str(cal.get("distortion_model", "plumb_bob")),
                          D=[float(x) for x in cal.get("D", ())], K=k,
                          R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], P=pl)
    _ts(m.timestamp, t_ns + utc_offset_ns)
    return m


def static_transforms(tfs: Mapping[str, tuple[str, Sequence[float], Sequence[float]]],
                      t_ns: int, utc_offset_ns: int) -> Any:
    """/tf_static from ``{child: (parent, translation_m xyz, rotation wxyz)}``."""
    m = FrameTransforms()
    for child, (parent, t, q) in tfs.items():
        tf = m.transforms.add(parent_frame_id=parent, child_frame_id=child)
        _ts(tf.timestamp, t_ns + utc_offset_ns)
        tf.translation.x, tf.translation.y, tf.translation.z = (float(x) for x in t)
        w, x, y, z = (float(c) for c in q)
        tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z = w, x, y, z
    return m


# --- fused pose -----------------------------------------------------------------------------------
def _gate(msg: Any, joint: str, g: Mapping[str, Any]) -> None:
    unknown = set(g) - set(GATE_KEYS)
    if unknown:
        raise ValueError(f"unknown gate keys {sorted(unknown)}; accepted: {', '.join(GATE_KEYS)}")
    msg.joint = joint
    msg.accepted = bool(g.get("accepted", False))
    msg.appearance_ok = bool(g.get("appearance_ok", False))
    msg.position_ok = bool(g.get("position_ok", False))
    msg.distances_ok = bool(g.get("distances_ok", False))
    msg.appearance_change = float(g.get("appearance_change", math.nan))
    msg.position_diff_px = float(g.get("position_diff_px", math.nan))
    msg.distances_change_px = float(g.get("distances_change_px", math.nan))
    msg.used = bool(g.get("used", msg.accepted))  # (a caller that does not say: as accepted)
    msg.refused_by = str(g.get("refused_by", ""))
    msg.measured_by = str(g.get("measured_by", "tracker"))


def pose_messages(t_ns: int, segments: Mapping[str, Sequence[float]],
                  joints3d: Mapping[str, Sequence[float]],
                  gates: Mapping[str, Mapping[str, Any]] | None,
                  utc_offset_ns: int) -> tuple[Any, Any, Any]:
    """(/tf FrameTransforms, /skeleton SceneUpdate, /fusion/pose FusedPose) for one fused pose.

    ``segments``: segment -> quaternion wxyz (segment -> world); ``joints3d``: joint -> xyz metres.
    """
    utc = t_ns + utc_offset_ns
    tfs = FrameTransforms()
    fused = S.FusedPoseMsg(t_ns=t_ns)
    _ts(fused.timestamp, utc)
    for seg, q in segments.items():
        w, x, y, z = (float(c) for c in q)
        tf = tfs.transforms.add(parent_frame_id="world", child_frame_id=seg)
        _ts(tf.timestamp, utc)
        origin = joints3d.get(SEGMENT_ORIGIN.get(seg, ""))
        if origin is not None:
            tf.translation.x, tf.translation.y, tf.translation.z = (float(c) for c in origin)
        tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z = w, x, y, z
        so = fused.segments.add(segment=seg)
        so.orientation.w, so.orientation.x, so.orientation.y, so.orientation.z = w, x, y, z
    for j, p in joints3d.items():
        jm = fused.joints.add(joint=j)
        jm.position.x, jm.position.y, jm.position.z = (float(c) for c in p)
    for j, g in (gates or {}).items():
        _gate(fused.gates.add(), j, g)

    scene = SceneUpdate()
    ent = scene.entities.add(frame_id="world", id="skeleton")
    _ts(ent.timestamp, utc)
    for p in joints3d.values():
        sp = ent.spheres.add()
        sp.pose.position.x, sp.pose.position.y, sp.pose.position.z = (float(c) for c in p)
        sp.pose.orientation.w = 1.0
        sp.size.x = sp.size.y = sp.size.z = 0.06
        sp.color.r, sp.color.g, sp.color.b, sp.color.a = 0.2, 0.6, 1.0, 1.0
    line = ent.lines.add(type=LinePrimitive.LINE_LIST, thickness=0.02)
    line.pose.orientation.w = 1.0
    line.color.r, line.color.g, line.color.b, line.color.a = 1.0, 1.0, 1.0, 1.0
    for a, b in SKELETON_LINKS:
        if a in joints3d and b in joints3d:
            for name in (a, b):
                pt = line.points.add()
                pt.x, pt.y, pt.z = (float(c) for c in joints3d[name])
    return tfs, scene, fused


def joints2d_messages(t_ns: int, camera: str, joints2d: Mapping[str, Sequence[float]],
                      confidence: Mapping[str, float] | None,
                      predicted: Mapping[str, Sequence[float]] | None,
                      gates: Mapping[str, Mapping[str, Any]] | None,
                      utc_offset_ns: int) -> tuple[Any, Any]:
    """(/camera/annotations ImageAnnotations, /vision/joints2d Joints2D) for one frame.

    Tracked points are green when their gate accepted the update, red when it did not, orange
    when it did but the part was refused after it (``refused_by``), cyan for a hand the UKF
    took from its skin or an elbow from its forearm's line (``measured_by`` "skin" or "lines",
    whatever its tracker's gate said), grey when no
    gate decision was given; IMU predictions are blue.
    """
    utc = t_ns + utc_offset_ns
    conf = confidence or {}
    pred = predicted or {}
    gts = gates or {}
    msg = S.Joints2DMsg(t_ns=t_ns, camera=camera)
    _ts(msg.timestamp, utc)
    ann = ImageAnnotations()
    _ts(ann.timestamp, utc)
    tracked = ann.points.add(type=PointsAnnotation.POINTS, thickness=8.0)
    _ts(tracked.timestamp, utc)
    for j, (u, v) in joints2d.items():
        jm = msg.joints.add(joint=j, u=float(u), v=float(v),
                            confidence=float(conf.get(j, math.nan)))
        pu, pv = pred.get(j, (math.nan, math.nan))
        jm.predicted_u, jm.predicted_v = float(pu), float(pv)
        if j in gts:
            _gate(jm.gate, j, gts[j])
        pt = tracked.points.add()
        pt.x, pt.y = float(u), float(v)
        c = tracked.outline_colors.add(a=1.0)
        if j not in gts:
            c.r = c.g = c.b = 0.7
        elif gts[j].get("measured_by") in ("skin", "lines") and gts[j].get("used", True):
            c.g = c.b = 1.0  # measured by the hand's skin or the forearm's line: cyan
        elif gts[j].get("accepted", False) and gts[j].get("used", True):
            c.g = 1.0
        elif gts[j].get("accepted", False):
            c.r, c.g = 1.0, 0.6  # accepted by the gate, refused after it (refused_by): orange
        else:
            c.r = 1.0
    if pred:
        pa = ann.points.add(type=PointsAnnotation.POINTS, thickness=5.0)
        _ts(pa.timestamp, utc)
        pa.outline_color.b, pa.outline_color.a = 1.0, 1.0
        for _j, (u, v) in pred.items():
            if math.isfinite(u) and math.isfinite(v):
                pt = pa.points.add()
                pt.x, pt.y = float(u), float(v)
    links = ann.points.add(type=PointsAnnotation.LINE_LIST, thickness=2.0)
    _ts(links.timestamp, utc)
    links.outline_color.r = links.outline_color.g = links.outline_color.a = 1.0
    for a, b in SKELETON_LINKS:
        if a in joints2d and b in joints2d:
            for name in (a, b):
                pt = links.points.add()
                pt.x, pt.y = (float(c) for c in joints2d[name])
    return ann, msg


# --- records --------------------------------------------------------------------------------------
def clock_fit(source: str, t_ns: int, offset_ns: int, drift_ppm: float, residual_ns: float,
              n_points: int, ok: bool, utc_offset_ns: int) -> Any:
    m = S.ClockFitMsg(source=source, t_ns=t_ns, offset_ns=int(offset_ns),
                      drift_ppm=float(drift_ppm), residual_ns=float(residual_ns),
                      n_points=int(n_points), ok=bool(ok))
    _ts(m.timestamp, t_ns + utc_offset_ns)
    return m


def sync_exchange(source: str, boot: int, host_t1_ns: int, node_t2_us: int, node_t3_us: int,
                  host_t4_ns: int, utc_offset_ns: int) -> Any:
    """kinefuse.SyncExchange; node times are raw u32 (ValueError outside 0..2**32-1)."""
    m = S.SyncExchangeMsg(source=source, boot=int(boot), host_t1_ns=int(host_t1_ns),
                          node_t2_us=int(node_t2_us), node_t3_us=int(node_t3_us),
                          host_t4_ns=int(host_t4_ns))
    _ts(m.timestamp, host_t4_ns + utc_offset_ns)
    return m


def dropout(topic: str, source: str, count: int, t_first_ns: int, t_last_ns: int, reason: str,
            t_ns: int, utc_offset_ns: int) -> Any:
    m = S.DropoutMsg(topic=topic, source=source, count=count, t_first_ns=t_first_ns,
                     t_last_ns=t_last_ns, reason=reason)
    _ts(m.timestamp, t_ns + utc_offset_ns)
    return m


def driver_event(ev: DriverEvent, utc_offset_ns: int) -> Any:
    m = S.DriverEventMsg(source=ev.source, kind=ev.kind.value, message=ev.message,
                         data_json=json.dumps(ev.data, default=str, sort_keys=True), t_ns=ev.t_ns)
    _ts(m.timestamp, ev.t_ns + utc_offset_ns)
    return m


def log_line(level: str, text: str, name: str, t_ns: int, utc_offset_ns: int) -> Any:
    """foxglove.Log; ``level`` is debug|info|warning|error|fatal (ValueError otherwise)."""
    lv = LOG_LEVELS.get(level.lower())
    if lv is None:
        raise ValueError(f"unknown log level {level!r}; accepted: {', '.join(LOG_LEVELS)}")
    m = Log(level=lv, message=text, name=name)  # type: ignore[arg-type]
    _ts(m.timestamp, t_ns + utc_offset_ns)
    return m
