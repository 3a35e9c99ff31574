"""edge.fusion.error_floor: the IMU pose's projection error with the true camera and root."""
from __future__ import annotations

import numpy as np
import pytest

from edge import quat
from edge.fusion.error_floor import error_floor, main
from edge.skeleton import TRACKED_ROWS, Skeleton
from edge.types import SubjectMeasurements


def _camera() -> np.ndarray:
    # a ceiling camera 3 m in front of the subject, 2.5 m up, looking at the root
    K = np.array([[450.0, 0, 360], [0, 450.0, 288], [0, 0, 1]])
    c = np.array([0.0, -3.0, 2.5])
    fwd = -c / np.linalg.norm(c)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    return K @ np.hstack([R, -R @ c[:, None]])


def test_constant_heading_offsets_are_the_whole_imu_error_when_removed() -> None:
    rng = np.random.default_rng(3)
    sk = Skeleton(SubjectMeasurements(0.38, 0.30, 0.27, 0.50))
    n = 60
    # a moving truth: each segment turning about a random axis, the root swaying
    axes = rng.normal(size=(5, 3))
    q_true = np.stack([[quat.from_rotvec(axes[s] * 0.4 * np.sin(0.1 * k + s)) for s in range(5)]
                       for k in range(n)])
    root = np.stack([[0.1 * np.sin(0.05 * k), 0.0, 1.0] for k in range(n)])
    P = _camera()
    X = sk.forward(q_true, root)[:, list(TRACKED_ROWS)]
    Xh = np.concatenate([X, np.ones(X.shape[:-1] + (1,))], -1) @ P.T
    truth_px = Xh[..., :2] / Xh[..., 2:3]
    visible = np.ones((n, 6), bool)
    offsets = np.radians([-40.0, 25.0, -10.0, 15.0, 30.0])
    rz = np.stack([quat.from_rotvec(np.array([0.0, 0.0, o])) for o in offsets])
    q_imu = quat.mul(rz[None], q_true)
    f = error_floor(sk, P, q_true, q_imu, root, truth_px, visible)
    assert f.model_px < 1e-6
    assert f.heading_offset_deg == pytest.approx(np.degrees(offsets), abs=0.5)
    assert f.imu_segment_offsets_px < 0.5  # exact up to the yaw extraction of tilted segments
    assert f.imu_px > 20.0
    # the torso's offset removed from all leaves each arm segment's own offset relative to it
    assert f.imu_segment_offsets_px < f.imu_torso_offset_px < f.imu_px


def test_cli_refuses_a_missing_scenario(tmp_path, capsys) -> None:
    assert main([str(tmp_path / "nope.toml")]) == 2
    assert "cannot evaluate" in capsys.readouterr().err
