"""The virtual camera: projection ground truth and rendered pixels (drivers/sim/camera.py,
render.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from drivers.sim import motion, scenario
from drivers.sim.camera import CameraModel
from drivers.sim.rig import Rig
from edge.types import JOINTS, MODEL_JOINTS, SubjectMeasurements

SCEN = Path(__file__).resolve().parents[2] / "drivers" / "sim" / "scenarios" / "short_test.toml"
JI = [MODEL_JOINTS.index(j) for j in JOINTS]


def _clean(**cam: object) -> scenario.Scenario:
    sc = scenario.load(SCEN)
    c = dataclasses.replace(sc.camera, noise_sigma=0.0, jpeg_quality=0, **cam)  # type: ignore[arg-type]
    return sc.replace(camera=c, duration_s=1.0)


def test_projection_matches_cv2_with_distortion() -> None:
    sc = _clean(dist=(-0.28, 0.09, 0.0015, -0.001, -0.01), hfov_deg=95.0)
    rig = Rig.from_scenario(sc)
    cam = rig.camera
    for i in (0, 12, 24):
        tr = rig.frame_truth(i)
        ref, _ = cv2.projectPoints(tr.joints_3d[JI], cam.rvec, cam.tvec, cam.K, cam.dist)
        assert np.abs(ref.reshape(-1, 2) - tr.joints_2d).max() < 1e-6
        # P is the undistorted pinhole: P X ~ K (R X + t)
        h = np.hstack([tr.joints_3d, np.ones((8, 1))]) @ cam.P.T
        und, _ = cv2.projectPoints(tr.joints_3d, cam.rvec, cam.tvec, cam.K, None)
        assert np.allclose(h[:, :2] / h[:, 2:], und.reshape(-1, 2), atol=1e-6)
    t = rig.truth
    assert t["joints_2d"].shape == (rig.n_frames, 6, 2) and t["visible"].shape == (rig.n_frames, 6)
    assert t["joints_3d"].shape == (rig.n_frames, 8, 3) and t["seg_quat"].shape[1:] == (5, 4)
    assert t["P"].shape == (3, 4) and t["sensor_quat"].shape[1:] == (5, 4)


def test_look_at_puts_the_target_in_the_image_centre() -> None:
    cam = CameraModel.look_at((0.3, 0.4, 2.8), (3.0, 2.5, 1.0), 720, 576, 80.0)
    uv, z = cam.project(np.array([[3.0, 2.5, 1.0]]))
    assert np.allclose(uv[0], [359.5, 287.5], atol=1e-9) and z[0] > 0
    # up in the world is up in the image (v decreases)
    uv2, _ = cam.project(np.array([[3.0, 2.5, 1.5]]))
    assert uv2[0, 1] < uv[0, 1]
    assert np.allclose(cam.R @ cam.R.T, np.eye(3)) and np.isclose(np.linalg.det(cam.R), 1.0)


def test_render_size_and_person_at_the_ground_truth() -> None:
    rig = Rig.from_scenario(_clean(exposure_ms=0.0))
    rd = rig.renderer
    for i in (0, 20):
        frame, tr = rig.frame(i)
        img = frame.image
        assert img.shape == (576, 720, 3) and img.dtype == np.uint8
        assert frame.t_sample_ns == tr.t_stamp_ns == tr.t_capture_ns
        # the empty room at the same gain: every visible joint has person pixels right there
        g = rd.gains[i]
        empty = cv2.LUT(rd.bg_on, np.clip(np.arange(256) * g, 0, 255).astype(np.uint8))
        diff = np.abs(img.astype(int) - empty.astype(int)).sum(axis=2) > 12
        assert diff.sum() > 3000  # a person ~150 px tall, not a stick figure
        ys, xs = np.nonzero(diff)
        for (u, v), vis in zip(tr.joints_2d, tr.visible, strict=True):
            assert xs.min() - 2 <= u <= xs.max() + 2 and ys.min() - 2 <= v <= ys.max() + 2
            if vis:
                ui, vi = int(round(u)), int(round(v))
                patch = diff[vi - 3:vi + 4, ui - 3:ui + 4]
                assert patch[2:5, 2:5].any() and patch.mean() > 0.3, (u, v)


def test_same_seed_same_frame_and_noise_differs_per_frame() -> None:
    a = Rig.from_scenario(SCEN).frame(5)[0].image
    b = Rig.from_scenario(SCEN).frame(5)[0].image
    assert np.array_equal(a, b)
    rig = Rig.from_scenario(SCEN)
    f0, f1 = rig.frame(0)[0].image, rig.frame(1)[0].image
    corner = (slice(500, 570), slice(10, 80))  # floor far from the subject
    assert not np.array_equal(f0[corner], f1[corner])


def test_interlaced_fields_are_half_a_frame_apart() -> None:
    rig = Rig.from_scenario(_clean(interlaced=True))
    img = rig.frame(10)[0].image
    rig2 = Rig.from_scenario(_clean())
    prog = rig2.frame(10)[0].image
    rd = rig2.renderer
    later = rd.bg_on.copy()
    rd._shadow(later, 0.4, 1.0)
    rd._draw(later, 21, 1.0)  # field 21 = frame 10 + 20 ms
    later = cv2.LUT(later, np.clip(np.arange(256) * rd.gains[10], 0, 255).astype(np.uint8))
    assert np.array_equal(img[0::2], prog[0::2])  # top field: the frame time
    assert np.array_equal(img[1::2], later[1::2])  # bottom field: 20 ms later
    assert not np.array_equal(img[1::2], prog[1::2])  # and the subject moved in between


def test_occluder_person_hides_joints_when_passing() -> None:
    sc = _clean()
    tr = rig_truth = None
    cam = sc.camera.position_m
    mid = (0.5 * (cam[0] + sc.subject.x_m), 0.5 * (cam[1] + sc.subject.y_m))
    occ = scenario.OccluderSpec(kind="person", path=((0.0, mid[0] - 1.5, mid[1] + 1.5),
                                                     (1.0, mid[0] + 1.5, mid[1] - 1.5)),
                                size_m=(0.5, 0.3, 1.8))
    rig = Rig.from_scenario(sc.replace(occluders=(occ,)))
    rig_truth = rig.truth
    why = [rig.frame_truth(i).occluded_by for i in range(rig.n_frames)]
    assert any("occluder" in w for w in why)
    assert not rig_truth["visible"].all()
    tr = rig.frame_truth(0)
    assert tr.occluded_by.count("occluder") == 0  # the walker starts far to the side


def _n_pose_body(n: int = 500) -> motion.MocapBody:

    sub = SubjectMeasurements(0.36, 0.28, 0.25, 0.48)
    root = np.array([0.0, 0.0, 1.0])
    q = np.tile(np.array([1.0, 0, 0, 0]), (5, 1))
    joints = motion.model_fk(root, q, sub)
    pts = np.zeros((len(motion.POINTS), 3))
    pts[:8] = joints
    ix = motion.POINTS.index
    pts[ix("head")] = joints[1] + [0.0, 0.0, 0.25]
    pts[ix("neck_joint")] = joints[1] + [0.0, 0.0, 0.1]
    for side, y in (("left", 0.09), ("right", -0.09)):
        pts[ix(f"{side}_hand_end")] = pts[ix(f"{side}_hand")] + [0.0, 0.0, -0.17]
        pts[ix(f"{side}_hip")] = [0.0, y, 0.92]
        pts[ix(f"{side}_knee")] = [0.0, y, 0.5]
        pts[ix(f"{side}_ankle")] = [0.0, y, 0.08]
        pts[ix(f"{side}_toe")] = [0.14, y, 0.03]
    return motion.MocapBody("n-pose", np.arange(n) / 100.0, np.tile(pts, (n, 1, 1)),
                            np.tile(np.eye(3), (n, 5, 1, 1)), sub)


def test_self_occlusion_of_the_far_arm_seen_from_the_side() -> None:
    from drivers.sim.trajectory import BodyTrajectory, Placement

    sc = _clean()
    # the subject at (3, 2.5) facing +x; the camera on its left side, at shoulder height-ish
    cam = dataclasses.replace(sc.camera, position_m=(3.0, 4.8, 1.9), look_at_m=(3.0, 2.5, 1.2),
                              dist=(0.0, 0.0, 0.0, 0.0, 0.0))
    rig = Rig.from_scenario(sc.replace(camera=cam, occluders=()))
    rig.trajectory = BodyTrajectory(_n_pose_body(), Placement(3.0, 2.5, 0.0, root_motion="clip"))
    tr = rig.frame_truth(0)
    by = dict(zip(JOINTS, tr.occluded_by, strict=True))
    assert by["left_shoulder"] == by["left_elbow"] == by["left_hand"] == ""
    assert by["right_shoulder"] == by["right_elbow"] == "self"
    assert not tr.visible[JOINTS.index("right_elbow")]
    # and from the front everything is visible
    cam2 = dataclasses.replace(cam, position_m=(5.5, 2.5, 1.9))
    rig2 = Rig.from_scenario(sc.replace(camera=cam2, occluders=()))
    rig2.trajectory = BodyTrajectory(_n_pose_body(), Placement(3.0, 2.5, 0.0, root_motion="clip"))
    assert rig2.frame_truth(0).visible.all()


def test_interlaced_truth_has_both_fields() -> None:
    rig = Rig.from_scenario(_clean(interlaced=True))
    tr = rig.frame_truth(10)
    assert tr.joints_2d_bottom is not None and tr.visible_bottom is not None
    later = rig.geometry.body_at(21)[0]
    uv, _ = rig.camera.project(later[JI])
    assert np.allclose(tr.joints_2d_bottom, uv)
    assert rig.truth["joints_2d_bottom"].shape == (rig.n_frames, 6, 2)
    assert Rig.from_scenario(_clean()).frame_truth(10).joints_2d_bottom is None


def test_strong_distortion_blacks_out_beyond_the_image_circle() -> None:
    rig = Rig.from_scenario(_clean(hfov_deg=110.0, dist=(-0.3, 0.09, 0.0, 0.0, -0.01)))
    frame, tr = rig.frame(5)
    rays = rig.renderer.rx
    assert np.isnan(rays).any() and not np.isnan(rays[288, 360])
    corner = frame.image[:8, :8]
    assert corner.max() < 40  # black, not a folded-over copy of the room
    cam = rig.camera
    ref, _ = cv2.projectPoints(tr.joints_3d[JI], cam.rvec, cam.tvec, cam.K, cam.dist)
    assert np.abs(ref.reshape(-1, 2) - tr.joints_2d).max() < 1e-6
