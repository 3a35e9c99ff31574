"""BVH loading and the mapping onto the 7-link model (drivers/sim/bvh.py, motion.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.sim import bvh, motion
from edge import quat

DATA = Path(__file__).resolve().parents[2] / "drivers" / "sim" / "data"
SHIPPED = DATA / "cmu_02_10_wash_self.bvh.gz"


def _bones(b: motion.MocapBody) -> dict[str, np.ndarray]:
    ix = motion.POINTS.index
    pairs = {
        "l_ua": ("left_shoulder", "left_elbow"), "l_fa": ("left_elbow", "left_hand"),
        "r_ua": ("right_shoulder", "right_elbow"), "r_fa": ("right_elbow", "right_hand"),
        "l_thigh": ("left_hip", "left_knee"), "r_shin": ("right_knee", "right_ankle"),
    }
    return {k: np.linalg.norm(b.points[:, ix(a)] - b.points[:, ix(c)], axis=-1)
            for k, (a, c) in pairs.items()}


def _check_body(b: motion.MocapBody) -> None:
    for name, length in _bones(b).items():
        assert 0.15 < length.mean() < 0.6, (name, length.mean())
        assert length.std() < 1e-6, f"{name} changes length over time: std {length.std()} m"
    r = b.seg_rot
    assert np.allclose(r @ np.swapaxes(r, -1, -2), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(r), 1.0)
    # arm segment z axes are exactly minus the bone directions
    ix = motion.POINTS.index
    for si, (a, c) in enumerate([("left_shoulder", "left_elbow"), ("left_elbow", "left_hand"),
                                 ("right_shoulder", "right_elbow"),
                                 ("right_elbow", "right_hand")], start=1):
        d = b.points[:, ix(c)] - b.points[:, ix(a)]
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        assert np.allclose(r[:, si, :, 2], -d, atol=1e-9)
    # standing upright on the floor, facing +x at the start
    assert 0.8 < b.points[0, 0, 2] < 1.2
    assert np.abs(b.points[0, 0, :2]).max() < 1e-9
    assert r[0, 0, 0, 0] > 0.7 and abs(r[0, 0, 1, 0]) < 1e-9  # forward = +x (may lean)
    assert b.info["feet_forward_m"] > 0.03  # toes point the way the chest faces (handedness)
    s = b.subject
    assert 0.28 < s.shoulder_width_m < 0.45 and 0.2 < s.upper_arm_m < 0.36
    assert 0.17 < s.forearm_m < 0.32 and 0.3 < s.torso_m < 0.6


def _fk(b: motion.MocapBody) -> dict[str, float]:
    q = quat.from_matrix(b.seg_rot.reshape(-1, 3, 3)).reshape(-1, 5, 4)
    return motion.model_fk_error(b.points[:, :8], q, b.subject)


def test_shipped_clip_maps_onto_the_model() -> None:
    b = motion.from_clip(bvh.load(SHIPPED), duration_s=6.0)
    assert b.info["unit"] == "cm" and b.info["up_axis"] == "Y"
    _check_body(b)
    err = _fk(b)
    # documented model differences: shrug/tilt of the shoulder line, one length per arm part
    assert err["max_m"] < 0.05 and err["rms_m"] < 0.02, err
    assert set(b.info["twist_from"].values()) <= {"elbow flexion plane", "thumb direction"}


def test_cmu_original_skeleton(shared) -> None:  # type: ignore[no-untyped-def]
    p = shared.path("mocap", "cmu", "cmu_01_01_playground_jumps_turn.bvh")
    clip = bvh.load(p)
    b = motion.from_clip(clip, duration_s=5.0)
    assert b.info["unit"] == "cmu" and b.info["up_axis"] == "Y"
    assert b.info["dropped_first_frame"] is True  # the rest pose prepended to this file
    assert abs(b.fps - 120.0) < 0.1
    _check_body(b)
    assert _fk(b)["max_m"] < 0.05


def test_cc_rig_with_z_up_root(shared) -> None:  # type: ignore[no-untyped-def]
    # RL_BoneRoot turns a Z-up body into Y up; the CC root adds its channels to a 105 cm OFFSET
    b = motion.from_clip(bvh.load(shared.path("mocap", "cmu", "cmu_002_01_ccrig.bvh")))
    _check_body(b)
    b2 = motion.from_clip(bvh.load(shared.path("mocap", "cmu",
                                               "cmu_02_05_punch_strike_ccrig60.bvh")),
                          duration_s=5.0)
    _check_body(b2)


def test_rotation_order_matters_and_is_read() -> None:
    text = """HIERARCHY
ROOT Hips
{
 OFFSET 0 0 0
 CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
 JOINT Spine
 {
  OFFSET 0 10 0
  CHANNELS 3 Xrotation Zrotation Yrotation
  End Site
  {
   OFFSET 0 5 0
  }
 }
}
MOTION
Frames: 1
Frame Time: 0.01
1 2 3 90 90 0 90 0 0
"""
    clip = bvh.parse(text)
    pos, rot = bvh.forward_kinematics(clip)
    # root: Rz(90) @ Rx(90) (intrinsic Z then X); spine at root + R_root @ (0,10,0)
    rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    rx = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])
    assert np.allclose(rot[0, 0], rz @ rx, atol=1e-12)
    assert np.allclose(pos[0, 1], np.array([1, 2, 3]) + rz @ rx @ np.array([0, 10, 0]))


def test_parse_errors_name_the_line() -> None:
    with pytest.raises(bvh.BvhError, match=":3:"):
        bvh.parse("HIERARCHY\nROOT Hips\nOFFSET 0 0\n")
    with pytest.raises(bvh.BvhError, match="no MOTION"):
        bvh.parse("HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\n}\n")


def test_pingpong_fills_a_long_duration_smoothly() -> None:
    clip = bvh.load(SHIPPED)
    b = motion.from_clip(clip, start_s=15.0, duration_s=20.0, repeat="pingpong")
    assert b.t_s[-1] == pytest.approx(20.0, abs=0.02)
    _check_body(b)
    # no jumps at the turns: the largest frame-to-frame step stays a human one (< 8 cm at 60 Hz)
    steps = np.linalg.norm(np.diff(b.points[:, :8], axis=0), axis=-1)
    assert steps.max() < 0.08
    short = motion.from_clip(clip, start_s=15.0, duration_s=20.0)
    assert short.t_s[-1] < 8.0  # without repeat the clip ends
