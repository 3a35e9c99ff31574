"""kinefuse's own protobuf messages, defined once in Python and built without protoc.

There is no ``protoc`` on the board, so the messages are declared here as data (:data:`MESSAGES`),
turned into a ``FileDescriptorProto`` (:func:`file_descriptor_proto`) from which
``message_factory`` makes the classes, and rendered as ``kinefuse.proto`` text
(:func:`proto_text`) which is kept beside this module as documentation; a test checks that the
file on disk is the rendering of this definition, so the two never drift.

Foxglove's own messages (Vector3, Quaternion, Timestamp via google.protobuf) are reused as field
types so that Foxglove's plot and 3D panels understand the fields.

Every message has ``timestamp`` as field 1 (UTC sample time, equal to the MCAP ``publish_time``),
which is what Foxglove uses for message time when "Message header time" is chosen.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from foxglove_schemas_protobuf import Quaternion_pb2, Vector3_pb2
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from mcap_protobuf.schema import build_file_descriptor_set

PACKAGE = "kinefuse"
FILE_NAME = "kinefuse/kinefuse.proto"
PROTO_PATH = Path(__file__).with_name("kinefuse.proto")

_DEPS: tuple[str, ...] = (
    timestamp_pb2.DESCRIPTOR.name,  # google/protobuf/timestamp.proto
    Vector3_pb2.DESCRIPTOR.name,  # foxglove/Vector3.proto
    Quaternion_pb2.DESCRIPTOR.name,  # foxglove/Quaternion.proto
)

_SCALARS: dict[str, int] = {
    "double": descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
    "float": descriptor_pb2.FieldDescriptorProto.TYPE_FLOAT,
    "int64": descriptor_pb2.FieldDescriptorProto.TYPE_INT64,
    "uint64": descriptor_pb2.FieldDescriptorProto.TYPE_UINT64,
    "sint32": descriptor_pb2.FieldDescriptorProto.TYPE_SINT32,
    "uint32": descriptor_pb2.FieldDescriptorProto.TYPE_UINT32,
    "bool": descriptor_pb2.FieldDescriptorProto.TYPE_BOOL,
    "string": descriptor_pb2.FieldDescriptorProto.TYPE_STRING,
    "bytes": descriptor_pb2.FieldDescriptorProto.TYPE_BYTES,
}


@dataclass(frozen=True, slots=True)
class Field:
    """One field: protobuf type (scalar name or a full message name), number, comment."""

    name: str
    type: str
    number: int
    comment: str = ""
    repeated: bool = False


@dataclass(frozen=True, slots=True)
class Message:
    name: str
    comment: str
    fields: tuple[Field, ...]


_TS = "google.protobuf.Timestamp"
_V3 = "foxglove.Vector3"
_Q = "foxglove.Quaternion"

MESSAGES: tuple[Message, ...] = (
    Message("Int16Vector3",
            "Raw chip counts of one 3-axis sensor (int16 range; sint32 on the wire).", (
        Field("x", "sint32", 1), Field("y", "sint32", 2), Field("z", "sint32", 3),
    )),
    Message("ImuSample", "One 9-axis sample of one IMU node (edge.types.ImuSample).", (
        Field("timestamp", _TS, 1, "sample time, UTC (t_sample_ns mapped by the session anchor)"),
        Field("node", "string", 2, "node name, normally the body segment"),
        Field("seq", "uint64", 3, "node sequence number"),
        Field("t_device_us", "uint32", 4, "raw node clock, microseconds, wraps at 2^32"),
        Field("t_sample_ns", "int64", 5, "host monotonic estimate of the measurement time"),
        Field("t_recv_ns", "int64", 6, "host monotonic time the host received it"),
        Field("acc_raw", "kinefuse.Int16Vector3", 7, "accelerometer counts"),
        Field("gyro_raw", "kinefuse.Int16Vector3", 8, "gyroscope counts"),
        Field("mag_raw", "kinefuse.Int16Vector3", 9, "magnetometer counts"),
        Field("acc_mps2", _V3, 10, "acceleration, m/s^2, sensor frame"),
        Field("gyro_rps", _V3, 11, "angular rate, rad/s, sensor frame"),
        Field("mag_ut", _V3, 12, "magnetic field, uT, sensor frame"),
        Field("temp_c", "double", 13, "chip temperature, degC (NaN when unknown)"),
        Field("flags", "uint32", 14, "edge.types.SampleFlags bits"),
    )),
    Message("FrameInfo",
            "What a CompressedImage cannot carry about a camera frame (edge.types.Frame).", (
        Field("timestamp", _TS, 1, "capture time, UTC"),
        Field("camera", "string", 2),
        Field("seq", "uint64", 3, "frame sequence number"),
        Field("t_sample_ns", "int64", 4, "host monotonic capture time"),
        Field("t_recv_ns", "int64", 5, "host monotonic receive time"),
        Field("t_device_ns", "int64", 6, "the driver's own timestamp"),
        Field("field", "string", 7, "'frame', or 'top'/'bottom' for a bob-deinterlaced field"),
        Field("width", "uint32", 8), Field("height", "uint32", 9),
        Field("format", "string", 10, "'jpeg' or 'bgr8': which image topic holds the pixels"),
    )),
    Message("SegmentOrientation", "Orientation of one body segment, segment -> world (ENU).", (
        Field("segment", "string", 1), Field("orientation", _Q, 2),
    )),
    Message("Joint3D", "Position of one model joint in the world frame, metres.", (
        Field("joint", "string", 1), Field("position", _V3, 2),
    )),
    Message("GateDecision", "The paper's three update conditions for one tracked part.", (
        Field("joint", "string", 1),
        Field("accepted", "bool", 2, "all three held: the tracker's model update was kept"),
        Field("appearance_ok", "bool", 3, "appearanceChange < appearanceThreshold"),
        Field("position_ok", "bool", 4, "|positionChange - 3dPositionChange| < positionThreshold"),
        Field("distances_ok", "bool", 5, "distancesChange < distanceThreshold"),
        Field("appearance_change", "double", 6, "Eq. 2 histogram distance"),
        Field("position_diff_px", "double", 7, "|positionChange - 3dPositionChange|, pixels"),
        Field("distances_change_px", "double", 8, "largest change of a linked-part distance, px"),
        Field("used", "bool", 9, "the UKF measured the part (false although accepted: refused_by)"),
        Field("refused_by", "string", 10,
              "after the gate: 'innovation' (UKF innovation check) or 'off_body' (not on the "
              "subject's colours); empty otherwise"),
        Field("measured_by", "string", 11,
              "what the UKF was given for the part: 'tracker' (its answer), 'skin' (a hand's "
              "skin-colour blob) or 'lines' (an elbow across its forearm's silhouette line); "
              "for the last two the gate fields judge its tracker"),
    )),
    Message("FusedPose", "The fused upper-body pose at one camera frame.", (
        Field("timestamp", _TS, 1, "pose time, UTC"),
        Field("t_ns", "int64", 2, "host monotonic pose time"),
        Field("segments", "kinefuse.SegmentOrientation", 3, repeated=True),
        Field("joints", "kinefuse.Joint3D", 4, repeated=True),
        Field("gates", "kinefuse.GateDecision", 5, repeated=True),
    )),
    Message("Joint2D", "One tracked joint in the image, pixels (origin top-left).", (
        Field("joint", "string", 1),
        Field("u", "double", 2), Field("v", "double", 3),
        Field("confidence", "double", 4, "tracker confidence, 0..1"),
        Field("predicted_u", "double", 5, "IMU-predicted position (NaN if none)"),
        Field("predicted_v", "double", 6),
        Field("gate", "kinefuse.GateDecision", 7),
    )),
    Message("Joints2D", "All tracked joints of one camera frame.", (
        Field("timestamp", _TS, 1, "frame time, UTC"),
        Field("t_ns", "int64", 2, "host monotonic frame time"),
        Field("camera", "string", 3),
        Field("joints", "kinefuse.Joint2D", 4, repeated=True),
    )),
    Message("ClockFit",
            "A node clock -> host clock fit: t_host = t_device * (1 + drift) + offset.", (
        Field("timestamp", _TS, 1, "fit time, UTC"),
        Field("source", "string", 2, "node or camera name"),
        Field("t_ns", "int64", 3, "host monotonic fit time"),
        Field("offset_ns", "int64", 4),
        Field("drift_ppm", "double", 5),
        Field("residual_ns", "double", 6, "RMS residual of the fit"),
        Field("n_points", "uint32", 7),
        Field("ok", "bool", 8, "the fit is trusted"),
    )),
    Message("SyncExchange",
            "One raw clock-sync round trip (edge.clock.SyncExchange), for offline refits.", (
        Field("timestamp", _TS, 1, "response receive time (host_t4_ns), UTC"),
        Field("source", "string", 2, "node name"),
        Field("boot", "uint32", 3, "the node's boot count"),
        Field("host_t1_ns", "int64", 4, "host monotonic time the request was written"),
        Field("node_t2_us", "uint32", 5, "node's raw u32 clock at the request's arrival"),
        Field("node_t3_us", "uint32", 6, "node's raw u32 clock when it sent the response"),
        Field("host_t4_ns", "int64", 7, "host monotonic time the response was read"),
    )),
    Message("Dropout", "A record of data that was lost; nothing is lost silently.", (
        Field("timestamp", _TS, 1, "when the loss was noticed, UTC"),
        Field("topic", "string", 2, "topic whose messages were lost"),
        Field("source", "string", 3, "node or camera, when known"),
        Field("count", "uint64", 4, "messages lost"),
        Field("t_first_ns", "int64", 5, "host monotonic time of the first lost message"),
        Field("t_last_ns", "int64", 6, "host monotonic time of the last lost message"),
        Field("reason", "string", 7, "queue_full | disk_full | recorder_stopped | device"),
    )),
    Message("DriverEvent", "A driver event (edge.types.DriverEvent).", (
        Field("timestamp", _TS, 1, "event time, UTC"),
        Field("source", "string", 2),
        Field("kind", "string", 3, "edge.types.EventKind value"),
        Field("message", "string", 4),
        Field("data_json", "string", 5, "the event's data dict as JSON"),
        Field("t_ns", "int64", 6, "host monotonic event time"),
    )),
)


def file_descriptor_proto() -> descriptor_pb2.FileDescriptorProto:
    """The FileDescriptorProto of :data:`MESSAGES` (what protoc would have produced)."""
    fdp = descriptor_pb2.FileDescriptorProto(
        name=FILE_NAME, package=PACKAGE, syntax="proto3", dependency=list(_DEPS)
    )
    for m in MESSAGES:
        dp = fdp.message_type.add(name=m.name)
        for f in m.fields:
            fp = dp.field.add(name=f.name, number=f.number, json_name=_json_name(f.name))
            fp.label = (descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED if f.repeated
                        else descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL)
            if f.type in _SCALARS:
                fp.type = _SCALARS[f.type]  # type: ignore[assignment]
            else:
                fp.type = descriptor_pb2.FieldDescriptorProto.TYPE_MESSAGE
                fp.type_name = "." + f.type
    return fdp


def _json_name(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(p[:1].upper() + p[1:] for p in rest)


def proto_text() -> str:
    """``kinefuse.proto`` as text, rendered from :data:`MESSAGES` (documentation only)."""
    lines = [
        "// GENERATED from edge/recorder/schemas.py (MESSAGES); do not edit by hand.",
        "// The recorder builds these classes at run time from the same definition (no protoc).",
        'syntax = "proto3";',
        "",
        f"package {PACKAGE};",
        "",
    ]
    lines += [f'import "{d}";' for d in _DEPS]
    for m in MESSAGES:
        lines += ["", f"// {m.comment}", f"message {m.name} {{"]
        for f in m.fields:
            label = "repeated " if f.repeated else ""
            comment = f"  // {f.comment}" if f.comment else ""
            lines.append(f"  {label}{f.type} {f.name} = {f.number};{comment}")
        lines.append("}")
    return "\n".join(lines) + "\n"


def _build_classes() -> dict[str, Any]:
    pool = descriptor_pool.Default()
    try:
        pool.FindFileByName(FILE_NAME)
    except KeyError:
        pool.Add(file_descriptor_proto())
    return {m.name: message_factory.GetMessageClass(
        pool.FindMessageTypeByName(f"{PACKAGE}.{m.name}")) for m in MESSAGES}


_CLASSES = _build_classes()
Int16Vector3: Any = _CLASSES["Int16Vector3"]
ImuSampleMsg: Any = _CLASSES["ImuSample"]
FrameInfoMsg: Any = _CLASSES["FrameInfo"]
SegmentOrientationMsg: Any = _CLASSES["SegmentOrientation"]
Joint3DMsg: Any = _CLASSES["Joint3D"]
GateDecisionMsg: Any = _CLASSES["GateDecision"]
FusedPoseMsg: Any = _CLASSES["FusedPose"]
Joint2DMsg: Any = _CLASSES["Joint2D"]
Joints2DMsg: Any = _CLASSES["Joints2D"]
ClockFitMsg: Any = _CLASSES["ClockFit"]
SyncExchangeMsg: Any = _CLASSES["SyncExchange"]
DropoutMsg: Any = _CLASSES["Dropout"]
DriverEventMsg: Any = _CLASSES["DriverEvent"]


def message_class(full_name: str) -> Any:
    """The protobuf class of ``kinefuse.X`` or ``foxglove.X`` (for the topic table's schemas).

    Raises KeyError for an unknown name.
    """
    pkg, _, name = full_name.partition(".")
    if pkg == PACKAGE:
        return _CLASSES[name]
    if pkg == "foxglove":
        import importlib

        try:
            mod = importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2")
        except ModuleNotFoundError as exc:
            raise KeyError(f"no Foxglove schema {full_name!r}") from exc
        return getattr(mod, name)
    raise KeyError(f"unknown schema package in {full_name!r}")


def schema_data(full_name: str) -> bytes:
    """Serialized FileDescriptorSet (the message's file and all its imports) for an MCAP Schema."""
    return bytes(build_file_descriptor_set(message_class(full_name)).SerializeToString())
