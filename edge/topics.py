"""THE topic table: every topic kinefuse publishes, its schema, expected rate, whether it is logged.

One table drives MCAP channel registration (:mod:`edge.recorder`), the health monitor's expected
rates (the service) and the tests (as openpilot's service list does, DESIGN.md). It is a plain tuple
of frozen dataclasses so that any layer can read it without importing the recorder.

Rates are in Hz; ``0.0`` means "event-driven" (no expected rate: dropouts, events, log lines) and
``latched`` topics are written once per segment (and again whenever they change), so every MCAP
segment is self-contained.

IMU topics are per node: ``/imu/<node>``. The five body segments are listed explicitly (the health
monitor expects exactly those); :func:`lookup` also resolves ``/imu/<any other node>`` to the IMU
spec so a sixth or renamed node is still recorded.
"""

from __future__ import annotations

from dataclasses import dataclass

from edge.types import SEGMENTS


@dataclass(frozen=True, slots=True)
class TopicSpec:
    """One row of the topic table.

    ``schema`` is the protobuf full name of the message (``foxglove.*`` or ``kinefuse.*``);
    ``rate_hz`` the nominal rate (0.0: event-driven); ``logged`` whether the recorder writes it;
    ``kind`` the family the recorder and the health monitor group by (``imu``, ``video``, ...);
    ``latched`` topics are repeated at the start of every segment.
    """

    topic: str
    schema: str
    rate_hz: float
    logged: bool
    kind: str
    description: str
    latched: bool = False


IMU_PREFIX = "/imu/"
IMU_SCHEMA = "kinefuse.ImuSample"
IMU_RATE_HZ = 225.0
CAMERA_RATE_HZ = 25.0


def imu_topic(node: str) -> str:
    """The topic IMU samples of ``node`` are logged on (``/imu/left_forearm``)."""
    return IMU_PREFIX + node


TOPICS: tuple[TopicSpec, ...] = tuple(
    TopicSpec(imu_topic(seg), IMU_SCHEMA, IMU_RATE_HZ, True, "imu",
              f"9-axis samples of the {seg} node: raw counts, SI values, device and host time")
    for seg in SEGMENTS
) + (
    TopicSpec("/camera/image", "foxglove.CompressedImage", CAMERA_RATE_HZ, True, "video",
              "ceiling camera frames, JPEG"),
    TopicSpec("/camera/image_raw", "foxglove.RawImage", CAMERA_RATE_HZ, True, "video",
              "ceiling camera frames, uncompressed bgr8: logged INSTEAD of /camera/image when "
              "the recorder's video_format is 'raw'"),
    TopicSpec("/camera/frame_info", "kinefuse.FrameInfo", CAMERA_RATE_HZ, True, "video_info",
              "per-frame device time, sequence and field, so replay rebuilds edge.types.Frame"),
    TopicSpec("/camera/calibration", "foxglove.CameraCalibration", 0.0, True, "static",
              "camera intrinsics and projection (Foxglove overlays annotations with it)",
              latched=True),
    TopicSpec("/tf_static", "foxglove.FrameTransforms", 0.0, True, "static",
              "static transforms: world -> camera", latched=True),
    TopicSpec("/tf", "foxglove.FrameTransforms", CAMERA_RATE_HZ, True, "pose",
              "fused segment orientations as transforms (world -> segment)"),
    TopicSpec("/skeleton", "foxglove.SceneUpdate", CAMERA_RATE_HZ, True, "pose",
              "fused 3D skeleton: joint spheres and link lines"),
    TopicSpec("/fusion/pose", "kinefuse.FusedPose", CAMERA_RATE_HZ, True, "pose",
              "fused pose: segment quaternions, 3D joints, gate decisions (machine-readable)"),
    TopicSpec("/camera/annotations", "foxglove.ImageAnnotations", CAMERA_RATE_HZ, True, "joints2d",
              "tracked and predicted 2D joints drawn over /camera/image"),
    TopicSpec("/vision/joints2d", "kinefuse.Joints2D", CAMERA_RATE_HZ, True, "joints2d",
              "tracked 2D joints with confidence, IMU prediction and the 3 gate conditions"),
    TopicSpec("/clock/fit", "kinefuse.ClockFit", 0.0, True, "clock",
              "node clock -> host clock fits (offset, drift, residual)"),
    TopicSpec("/clock/sync", "kinefuse.SyncExchange", 0.0, True, "clock",
              "raw clock-sync round trips (host t1/t4, node t2/t3): edge.clock.refit redoes "
              "the fits offline from them"),
    TopicSpec("/dropouts", "kinefuse.Dropout", 0.0, True, "dropout",
              "what was lost, where and why (queue overflow, full disk, device gaps)"),
    TopicSpec("/events", "kinefuse.DriverEvent", 0.0, True, "event",
              "driver events: connects, disconnects, reboots, drops, status"),
    TopicSpec("/diagnostics", "foxglove.Log", 0.0, True, "diagnostic",
              "the recorder's own diagnostics (disk, retention, salvage, silent topics)"),
    TopicSpec("/log", "foxglove.Log", 0.0, True, "log", "application log lines"),
)

#: The fusion's results (what :func:`edge.service.fusion.publish_result` writes per frame).
FUSION_TOPICS: tuple[str, ...] = tuple(t.topic for t in TOPICS if t.kind in ("pose", "joints2d"))

_BY_TOPIC: dict[str, TopicSpec] = {t.topic: t for t in TOPICS}
_IMU_TEMPLATE: TopicSpec = _BY_TOPIC[imu_topic(SEGMENTS[0])]


def lookup(topic: str) -> TopicSpec:
    """The spec of ``topic``; ``/imu/<node>`` for a node outside SEGMENTS gets the IMU spec.

    Raises KeyError naming the known topics.
    """
    spec = _BY_TOPIC.get(topic)
    if spec is not None:
        return spec
    if topic.startswith(IMU_PREFIX) and len(topic) > len(IMU_PREFIX) and "/" not in topic[5:]:
        return TopicSpec(topic, _IMU_TEMPLATE.schema, _IMU_TEMPLATE.rate_hz, True, "imu",
                         f"9-axis samples of node {topic[len(IMU_PREFIX):]}")
    known = ", ".join(t.topic for t in TOPICS)
    raise KeyError(f"unknown topic {topic!r}; known: {known} (and /imu/<node>)")


def by_kind(kind: str) -> tuple[TopicSpec, ...]:
    """All table rows of one family (``imu``, ``video``, ``pose``, ...)."""
    return tuple(t for t in TOPICS if t.kind == kind)


def logged_topics() -> tuple[TopicSpec, ...]:
    """The rows the recorder writes (the ones with ``logged=True``)."""
    return tuple(t for t in TOPICS if t.logged)
