"""Forward kinematics of the 7-link model against hand-computed poses and the types' convention."""

import numpy as np
import pytest

from edge import quat
from edge.skeleton import (
    JOINT_INDEX,
    Mounting,
    Skeleton,
    SkeletonError,
    calibrate_mounting,
    elbow_angles,
    quat_mean,
    reference_pose,
    stack_orientations,
)
from edge.types import MODEL_JOINTS, SEGMENTS, SubjectMeasurements

SUBJ = SubjectMeasurements(shoulder_width_m=0.4, upper_arm_m=0.3, forearm_m=0.25, torso_m=0.5)


def test_n_pose_facing_east_matches_the_convention():
    j = Skeleton(SUBJ).forward(reference_pose(0.0), np.array([1.0, 2.0, 1.0]))
    assert j.shape == (8, 3)
    exp = {
        "root": (1.0, 2.0, 1.0), "neck": (1.0, 2.0, 1.5),
        "left_shoulder": (1.0, 2.2, 1.5), "right_shoulder": (1.0, 1.8, 1.5),
        "left_elbow": (1.0, 2.2, 1.2), "left_hand": (1.0, 2.2, 0.95),
        "right_elbow": (1.0, 1.8, 1.2), "right_hand": (1.0, 1.8, 0.95),
    }
    for name, p in exp.items():
        np.testing.assert_allclose(j[MODEL_JOINTS.index(name)], p, atol=1e-12)


def test_arm_raised_forward_and_torso_turned():
    q = reference_pose(np.pi / 2)  # facing north: the left shoulder is to the west (-x)
    # left upper arm raised forward: rotate the segment -90 deg about its y axis -> bone along x
    raise_fwd = quat.from_axis_angle([0, 1, 0], -np.pi / 2)
    q[SEGMENTS.index("left_upper_arm")] = quat.mul(q[0], raise_fwd)
    j = Skeleton(SUBJ).forward(q, np.zeros(3))
    ls = j[JOINT_INDEX["left_shoulder"]]
    np.testing.assert_allclose(ls, [-0.2, 0.0, 0.5], atol=1e-12)
    # forward for a subject facing north is +y
    np.testing.assert_allclose(j[JOINT_INDEX["left_elbow"]] - ls, [0.0, 0.3, 0.0], atol=1e-12)


def test_bone_lengths_constant_for_random_orientations():
    rng = np.random.default_rng(3)
    q = quat.normalize(rng.normal(size=(50, 5, 4)))
    j = Skeleton(SUBJ).forward(q, rng.normal(size=(50, 3)))
    def d(a, b):
        return np.linalg.norm(j[:, JOINT_INDEX[a]] - j[:, JOINT_INDEX[b]], axis=-1)
    np.testing.assert_allclose(d("root", "neck"), 0.5)
    np.testing.assert_allclose(d("left_shoulder", "right_shoulder"), 0.4)
    np.testing.assert_allclose(d("left_shoulder", "left_elbow"), 0.3)
    np.testing.assert_allclose(d("right_elbow", "right_hand"), 0.25)
    # the batched FK equals the generic rotate() formulation of edge.types
    k = 7
    up = quat.rotate(q[k, 0], [0, 0, 0.5])
    np.testing.assert_allclose(j[k, 1] - j[k, 0], up, atol=1e-12)
    np.testing.assert_allclose(j[k, 4] - j[k, 3], quat.rotate(q[k, 2], [0, 0, -0.25]), atol=1e-12)


def test_mounting_calibration_recovers_segment_orientations():
    rng = np.random.default_rng(0)
    mount = quat.from_rotvec(rng.normal(0, 0.2, (5, 3)))
    seg_ref = reference_pose(0.7)
    sensor_ref = quat.mul(seg_ref, mount)
    m = calibrate_mounting(sensor_ref, seg_ref)
    q_seg = quat.normalize(rng.normal(size=(20, 5, 4)))
    got = m.segment_orientations(quat.mul(q_seg, mount))
    assert np.max(quat.angle_between(got, q_seg)) < 1e-9
    ident = Mounting.identity().segment_orientations(q_seg)
    assert np.max(quat.angle_between(ident, q_seg)) < 1e-12


def test_errors_and_helpers():
    with pytest.raises(SkeletonError, match="positive"):
        Skeleton(SubjectMeasurements(0.4, -0.3, 0.25, 0.5))
    with pytest.raises(SkeletonError, match="missing"):
        stack_orientations({"torso": quat.IDENTITY})
    with pytest.raises(SkeletonError, match=r"\(\.\.\., 5, 4\)"):
        Skeleton(SUBJ).forward(np.zeros((4, 4)), np.zeros(3))
    q = quat.from_axis_angle([0, 0, 1], np.array([0.1, 0.2, 0.3]))
    assert abs(quat.yaw(quat_mean(q)) - 0.2) < 1e-6
    pose = reference_pose()
    pose[2] = quat.mul(pose[1], quat.from_axis_angle([0, 1, 0], -1.0))
    ang = elbow_angles(Skeleton(SUBJ).forward(pose, np.zeros(3)))
    np.testing.assert_allclose(ang, [1.0, 0.0], atol=1e-9)
