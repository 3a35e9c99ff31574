"""The calibration-window guide: a weak-perspective camera from the accepted points judges and
predicts each new frame's tracked parts without any perspective camera."""

import numpy as np
import pytest

from edge.camera_model import DltAccumulator
from edge.fusion import synthetic as syn
from edge.fusion.calib_guide import CalibrationGuide, GuideParams
from edge.skeleton import TRACKED_ROWS, Skeleton


def _frames(seed, n=40, noise_px=1.0):
    m = syn.motion(n, 25.0, seed=seed, walk_mps=0.3)
    cam = syn.ceiling_camera(seed)
    sk = Skeleton(syn.SUBJECT)
    rows = list(TRACKED_ROWS)
    rel = sk.relative(m.q)[:, rows]
    uv = cam.project(sk.forward(m.q, m.root)[:, rows])
    uv = uv + np.random.default_rng(seed).normal(0.0, noise_px, uv.shape)
    bones, seg = sk.arm_bones(m.q)
    return rel, uv, bones, seg


def _run(rel, uv, bones, seg, params=None):
    """Feed frames causally as the pipeline does: check, accumulate the accepted, refit."""
    g = CalibrationGuide(params)
    acc = DltAccumulator(image_size=(720, 576))
    flags = np.zeros(uv.shape[:2], bool)
    preds = np.full(uv.shape, np.nan)
    for f in range(len(rel)):
        p = g.predict(rel[f], bones[f], seg)
        if p is not None:
            preds[f] = p
        chk = g.check(rel[f], uv[f], bones[f], seg)
        ok = np.ones(uv.shape[1], bool) if chk is None else ~chk.drifted
        if chk is not None:
            flags[f] = chk.drifted
        acc.add(f, rel[f], uv[f], ok, bones[f], seg)
        g.fit(*acc.points())
    return g, flags, preds


@pytest.mark.parametrize("seed", [0, 5, 7])
def test_a_drifting_tracker_is_flagged_and_the_others_are_not(seed):
    rel, uv, bones, seg = _frames(seed)
    truth = uv.copy()
    # the right elbow's tracker slides off by 3 px a frame from frame 12 (a slow drift, as a
    # tracker held by the background does)
    drift = np.clip(np.arange(len(uv)) - 12, 0, None) * 3.0
    uv[:, 4, 0] += drift
    g, flags, _ = _run(rel, uv, bones, seg)
    assert g.ready
    others = np.delete(np.arange(6), 4)
    # no false alarm on the five parts that stay on their joints
    assert not flags[:, others].any()
    # the drifting part is caught once it is a few tens of px off, and never before it drifts
    first = int(np.flatnonzero(flags[:, 4])[0])
    assert 12 < first
    assert drift[first] < 40.0
    # once caught it stays caught (it is not moved back in this test)
    assert flags[first:, 4].all()
    del truth


def test_predictions_follow_the_body_before_tracking():
    rel, uv, bones, seg = _frames(3, n=40, noise_px=0.5)
    _, flags, preds = _run(rel, uv, bones, seg)
    assert not flags.any()
    have = np.all(np.isfinite(preds), axis=(1, 2))
    assert have[10:].all()
    err = np.linalg.norm(preds[have] - uv[have], axis=-1)
    # a perspective camera seen through a weak-perspective model, the root extrapolated one
    # frame: a few px, far below the 20-50 px of a tracker that lost its part
    assert float(np.median(err)) < 6.0


def test_guide_waits_for_start_frames_and_rejects_bad_params():
    rel, uv, bones, seg = _frames(1, n=8)
    g = CalibrationGuide(GuideParams(start_frames=6))
    acc = DltAccumulator(image_size=(720, 576))
    for f in range(5):
        assert g.check(rel[f], uv[f], bones[f], seg) is None
        acc.add(f, rel[f], uv[f], None, bones[f], seg)
        g.fit(*acc.points())
    assert not g.ready
    acc.add(5, rel[5], uv[5], None, bones[5], seg)
    g.fit(*acc.points())
    assert g.ready
    with pytest.raises(ValueError, match="start_frames"):
        GuideParams(start_frames=2)
    with pytest.raises(ValueError, match="reject_rel"):
        GuideParams(reject_rel=0.0)
