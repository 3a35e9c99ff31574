"""The topic table, the protobuf definitions built without protoc, and the pure encoders."""

from __future__ import annotations

import math

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from edge import topics as T
from edge.recorder import encode as E
from edge.recorder import schemas as S
from edge.recorder.synthetic import imu_sample
from edge.types import SEGMENTS, DriverEvent, EventKind, ImuSample


def test_proto_file_is_the_rendering_of_the_definition() -> None:
    assert S.PROTO_PATH.read_text() == S.proto_text(), (
        "edge/recorder/kinefuse.proto is stale: regenerate it from schemas.proto_text()")


def test_topic_table_is_consistent() -> None:
    names = [t.topic for t in T.TOPICS]
    assert len(names) == len(set(names))
    for seg in SEGMENTS:
        spec = T.lookup(T.imu_topic(seg))
        assert spec.rate_hz == 225.0 and spec.logged and spec.kind == "imu"
    for spec in T.TOPICS:
        cls = S.message_class(spec.schema)
        assert cls.DESCRIPTOR.full_name == spec.schema
        assert spec.rate_hz >= 0
    assert T.lookup("/imu/node7").schema == "kinefuse.ImuSample"
    with pytest.raises(KeyError, match="known: /imu/torso"):
        T.lookup("/nope")
    with pytest.raises(KeyError):
        T.lookup("/imu/a/b")
    assert {t.topic for t in T.by_kind("video")} == {"/camera/image", "/camera/image_raw"}


def test_schema_data_is_self_contained_for_a_fresh_pool() -> None:
    """A reader with none of our code (a fresh descriptor pool) can build every class."""
    for spec in T.TOPICS:
        fds = descriptor_pb2.FileDescriptorSet.FromString(S.schema_data(spec.schema))
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            pool.Add(f)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(spec.schema))
        assert cls.DESCRIPTOR.full_name == spec.schema


def test_imu_round_trip_is_bit_exact() -> None:
    s = imu_sample("left_forearm", 123456, 10**12)
    s2 = E.decode_imu(E.imu_message(s, 17).SerializeToString())
    for f in ("node", "seq", "t_device_us", "t_sample_ns", "t_recv_ns", "acc_raw", "gyro_raw",
              "mag_raw", "temp_c", "flags"):
        assert getattr(s2, f) == getattr(s, f), f
    for f in ("acc_mps2", "gyro_rps", "mag_ut"):
        assert np.array_equal(getattr(s2, f), getattr(s, f))
    nan = ImuSample("x", 0, 2**32 - 1, -5, 3, (-32768, 32767, 0), (0, 0, 0), (0, 0, 0),
                    np.zeros(3), np.zeros(3), np.zeros(3))
    back = E.decode_imu(E.imu_message(nan, 0).SerializeToString())
    assert math.isnan(back.temp_c) and back.acc_raw == (-32768, 32767, 0)
    assert back.t_device_us == 2**32 - 1 and back.t_sample_ns == -5


def test_imu_timestamp_is_sample_time_mapped_to_utc() -> None:
    s = imu_sample("torso", 1, 5_000_000_123)
    m = E.imu_message(s, 1_700_000_000_000_000_000)
    assert m.timestamp.ToNanoseconds() == s.t_sample_ns + 1_700_000_000_000_000_000


def test_pose_and_joint_messages() -> None:
    q = {"torso": (1.0, 0.0, 0.0, 0.0), "left_upper_arm": (0.7071, 0.7071, 0.0, 0.0)}
    j = {"root": (0, 0, 1.0), "neck": (0, 0, 1.5), "left_shoulder": (0, 0.2, 1.5),
         "left_elbow": (0, 0.2, 1.2)}
    gates = {"left_elbow": {"accepted": False, "appearance_ok": True, "position_ok": False,
                            "distances_ok": True, "position_diff_px": 14.5}}
    tfs, scene, fused = E.pose_messages(10, q, j, gates, 100)
    assert [t.child_frame_id for t in tfs.transforms] == ["torso", "left_upper_arm"]
    assert tfs.transforms[1].translation.y == 0.2  # the upper arm hangs at the shoulder
    assert len(scene.entities[0].spheres) == 4
    assert len(scene.entities[0].lines[0].points) == 2 * 3  # root-neck, neck-ls, ls-le
    assert fused.gates[0].position_diff_px == 14.5 and not fused.gates[0].accepted
    ann, j2d = E.joints2d_messages(10, "cam", {"left_elbow": (100, 200), "left_hand": (90, 260)},
                                   {"left_elbow": 0.8}, {"left_elbow": (101, 199)}, gates, 0)
    assert j2d.joints[0].confidence == 0.8 and math.isnan(j2d.joints[1].confidence)
    assert j2d.joints[0].gate.appearance_ok and j2d.joints[0].predicted_u == 101
    assert ann.points[0].outline_colors[0].r == 1.0  # rejected update drawn red
    with pytest.raises(ValueError, match="unknown gate keys"):
        E.pose_messages(0, q, j, {"x": {"acepted": True}}, 0)
    # a part the gate accepted but the colour check refused: logged as such, drawn orange
    refused = {"left_elbow": {"accepted": True, "used": False, "refused_by": "off_body"},
               "left_hand": {"accepted": True}}
    _, _, fused = E.pose_messages(10, q, j, refused, 100)
    g = {x.joint: x for x in fused.gates}
    assert g["left_elbow"].accepted and not g["left_elbow"].used
    assert g["left_elbow"].refused_by == "off_body"
    assert g["left_hand"].used and g["left_hand"].refused_by == ""  # not said: as accepted
    ann, _ = E.joints2d_messages(10, "cam", {"left_elbow": (100, 200), "left_hand": (90, 260)},
                                 None, None, refused, 0)
    cols = ann.points[0].outline_colors
    assert (cols[0].r, cols[0].g) == (1.0, 0.6) and (cols[1].r, cols[1].g) == (0.0, 1.0)
    assert g["left_hand"].measured_by == "tracker"  # not said: its tracker
    # a hand measured by its skin although its tracker's gate rejected the update: cyan
    skin = {"left_hand": {"accepted": False, "used": True, "measured_by": "skin"},
            "left_elbow": {"accepted": False, "used": False}}
    _, _, fused = E.pose_messages(10, q, j, skin, 100)
    g = {x.joint: x for x in fused.gates}
    assert g["left_hand"].measured_by == "skin" and g["left_hand"].used
    ann, _ = E.joints2d_messages(10, "cam", {"left_elbow": (100, 200), "left_hand": (90, 260)},
                                 None, None, skin, 0)
    cols = ann.points[0].outline_colors
    assert (cols[0].r, cols[0].g, cols[0].b) == (1.0, 0.0, 0.0)
    assert (cols[1].r, cols[1].g, cols[1].b) == (0.0, 1.0, 1.0)
    # an elbow measured by its forearm's line: cyan too, and said so in the pose's gates
    lines = {"left_elbow": {"accepted": False, "used": True, "measured_by": "lines"}}
    _, _, fused = E.pose_messages(10, q, j, lines, 100)
    assert {x.joint: x for x in fused.gates}["left_elbow"].measured_by == "lines"
    ann, _ = E.joints2d_messages(10, "cam", {"left_elbow": (100, 200)}, None, None, lines, 0)
    c = ann.points[0].outline_colors[0]
    assert (c.r, c.g, c.b) == (0.0, 1.0, 1.0)


def test_event_and_log_encoders() -> None:
    ev = DriverEvent("torso", EventKind.REBOOT, 42, "node rebooted", {"count": 2})
    m = E.driver_event(ev, 1000)
    assert m.kind == "reboot" and m.data_json == '{"count": 2}'
    assert m.timestamp.ToNanoseconds() == 1042
    assert E.log_line("warning", "x", "n", 0, 0).level == 3
    with pytest.raises(ValueError, match="accepted: debug"):
        E.log_line("loud", "x", "n", 0, 0)
