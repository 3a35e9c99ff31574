"""The per-frame loop end to end on a synthetic rendered body with drifting IMUs.

The frames are drawn by edge.fusion.synthetic (limbs and joint blobs over a textured background,
a known ceiling camera); the IMU orientations drift in heading by a few degrees per second.
The pipeline must calibrate its own camera by the free-root DLT, then track, gate and fuse.
"""

import numpy as np
import pytest

from edge import quat
from edge.fusion import synthetic as syn
from edge.pipeline import FusionPipeline, PipelineError, PipelineParams, boxes_from_points
from edge.skeleton import Skeleton
from edge.types import JOINTS


def _scene(n=90, seed=3):
    m = syn.motion(n, 25.0, seed=seed, walk_mps=0.2)
    cam = syn.ceiling_camera(seed)
    sk = Skeleton(syn.SUBJECT)
    drift = np.radians([0.5, 10.0, -10.0, 10.0, -10.0])
    q_imu = quat.mul(quat.from_axis_angle([0, 0, 1], drift[None] * m.t_s[:, None]), m.q)
    J = sk.forward(m.q, m.root)
    return m, cam, q_imu, J, cam.project(J[:, 2:])


@pytest.fixture(scope="module")
def run():
    m, cam, q_imu, J, uv = _scene()
    rng = np.random.default_rng(0)
    bg = syn.background(seed=1)
    pipe = FusionPipeline(syn.SUBJECT, PipelineParams(n_particles=100))
    res = [pipe.start(syn.render(cam, J[0], bg, rng), 0, q_imu[0],
                      boxes_from_points(uv[0], syn.SUBJECT))]
    for k in range(1, len(uv)):
        res.append(pipe.step(syn.render(cam, J[k], bg, rng), int(k * 40e6), q_imu[k]))
    return pipe, res, uv, q_imu


def test_calibrates_and_records_every_gate_decision(run):
    pipe, res, uv, _ = run
    assert pipe.calibrated
    info = pipe.calibration_info
    assert info["status"] == "calibrated" and info["rms_px"] < 5.0
    first = next(i for i, r in enumerate(res) if r.calibrated)
    assert first <= 40
    for r in res[1:]:
        assert [g.joint for g in r.gates] == list(JOINTS)
        for g in r.gates:
            assert g.accepted == (g.appearance_ok and g.position_ok and g.distance_ok)
    fused = [r for r in res if r.calibrated]
    assert all(r.fused_3d is not None and r.fused_3d.shape == (8, 3) for r in fused)
    assert all(r.predicted_px is not None for r in fused)
    assert sum(len(r.used) for r in fused) > 0


def test_fused_joints_beat_the_drifting_imu_and_the_trackers(run):
    _, res, uv, _ = run
    last = res[-30:]

    def err(attr):
        return np.mean([np.linalg.norm(getattr(r, attr) - uv[r.seq], axis=1) for r in last], 0)

    fused, imu, trk = err("fused_px"), err("imu_only_px"), err("tracked_px")
    upper = [0, 1, 3, 4]  # shoulders and elbows, where the trackers mostly hold here
    assert fused[upper].mean() < imu[upper].mean()
    # the hands' trackers lose their blobs in this scene; the fused pose must not follow them
    assert fused.mean() < trk.mean()


def test_errors_out_of_order():
    pipe = FusionPipeline(syn.SUBJECT)
    img = np.zeros((576, 720, 3), np.uint8)
    with pytest.raises(PipelineError, match="before start"):
        pipe.step(img, 0, np.tile(quat.IDENTITY, (5, 1)))
    with pytest.raises(PipelineError, match="first-frame boxes"):
        pipe.start(img, 0, np.tile(quat.IDENTITY, (5, 1)))
