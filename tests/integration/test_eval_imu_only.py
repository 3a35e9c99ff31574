"""The evaluation's IMU-only baseline: its own pipeline ("own") or ours' gated parts ("shared").

The synthetic rendered body of test_pipeline (drifting IMU headings, a walking root, the
pipeline's own camera solve). "own" must be an ablation of the orientation correction: nothing
ours does may reach it, so changing ours' orientation noise leaves it bit-identical, while the
older "shared" baseline moves with it (its parts were tracked around ours' prediction).
"""

from dataclasses import replace

import numpy as np
import pytest

from edge.fusion import evaluate as ev
from edge.fusion import synthetic as syn
from edge.fusion.ukf import UkfParams
from edge.pipeline import PipelineParams
from edge.skeleton import Skeleton


def _scene(n=75, seed=3):
    _, cam, q_imu, J, uv = syn.drifting_scene(n, seed)
    rng = np.random.default_rng(0)
    bg = syn.background(seed=1)
    images = [syn.render(cam, J[k], bg, rng) for k in range(n)]
    return q_imu, J, uv, images


@pytest.fixture(scope="module")
def scene():
    return _scene()


def _run(scene, mode, rot_walk):
    q_imu, J, uv, images = scene
    frames = ((k, int(k * 40e6), images[k], q_imu[k]) for k in range(len(images)))
    params = PipelineParams(n_particles=80, ukf=replace(UkfParams(), rot_walk_rps=rot_walk))
    return ev.run("syn", frames, syn.SUBJECT, uv, J, np.ones(uv.shape[:2], dtype=bool),
                  params=params, baselines=(), imu_only_trackers=mode)


def test_own_baseline_is_independent_of_ours_and_uncorrected(scene):
    q_imu = scene[0]
    a = _run(scene, "own", 0.1)
    b = _run(scene, "own", 0.4)
    k0 = a.calibrated_from
    assert k0 < len(q_imu) - 20
    # ours changed with its orientation noise ...
    assert not np.allclose(a.px["ours"][k0:], b.px["ours"][k0:], equal_nan=True)
    # ... and the own baseline did not move by a bit
    np.testing.assert_array_equal(a.px["imu_only"], b.px["imu_only"])
    assert np.all(np.isfinite(a.px["imu_only"][k0:]))
    # it is the IMU pose, uncorrected, at its own root (MODEL_JOINTS row 0 is the root)
    sk = Skeleton(syn.SUBJECT)
    est = a.est_3d["imu_only"][k0:]
    rel = sk.forward(q_imu[k0:], np.zeros((len(est), 3)))
    np.testing.assert_allclose(est - est[:, :1], rel - rel[:, :1], atol=1e-9)
    # the run says what its recovery mechanisms did, per filter
    assert set(a.recovery) == {"ours", "imu_only"}
    for v in a.recovery.values():
        assert set(v) == {"checks", "reacquired", "off_body_refused"}
        assert 0 <= v["reacquired"] <= v["checks"] and v["off_body_refused"] >= 0


def test_shared_baseline_moves_with_ours(scene):
    a = _run(scene, "shared", 0.1)
    b = _run(scene, "shared", 0.4)
    k0 = a.calibrated_from
    assert not np.allclose(a.px["imu_only"][k0:], b.px["imu_only"][k0:], equal_nan=True)
    # ours is the same whichever baseline runs beside it
    own = _run(scene, "own", 0.1)
    np.testing.assert_array_equal(a.px["ours"], own.px["ours"])
    # the shared baseline is fed ours' parts: the same refusals
    assert a.recovery["imu_only"]["off_body_refused"] == a.recovery["ours"]["off_body_refused"]
    assert a.recovery["ours"] == own.recovery["ours"]


def test_unknown_mode_is_refused(scene):
    with pytest.raises(ValueError, match="imu_only_trackers"):
        _run(scene, "borrowed", 0.1)
