"""The later re-solve of the self-calibrated camera and its held-out adoption criterion."""

import numpy as np
import pytest

from edge.camera_model import CameraModel, DltAccumulator, DltParams
from edge.fusion import synthetic as syn
from edge.fusion.recalib import (
    Recalibrator,
    ResolveParams,
    floor_roots,
    held_out_score,
    root_for_pixels,
)
from edge.pipeline import single_thread_blas
from edge.skeleton import Skeleton

SK = Skeleton(syn.SUBJECT)


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread():
    # a multi-threaded BLAS spins on the solve's small SVDs (seconds instead of milliseconds)
    single_thread_blas()


def _session(seed, static_frames=30, live_frames=200, noise_px=2.0):
    """A nearly static start (the calibration window: small arm motion, standing) followed by
    lively arm motion and walking, seen by a ceiling camera with tracker noise."""
    cam = syn.ceiling_camera(seed)
    ml = syn.motion(live_frames, 25.0, seed=seed + 50, walk_mps=0.4, amplitude=1.0)
    q, root = ml.q, ml.root
    if static_frames:
        ms = syn.motion(static_frames, 25.0, seed=seed, walk_mps=0.0, amplitude=0.12)
        q = np.concatenate([ms.q, ml.q])
        root = np.concatenate([ms.root, ml.root + ms.root[-1] - ml.root[0]])
    rel = SK.relative(q)[:, 2:]
    bones, seg = SK.arm_bones(q)
    uv = cam.project(SK.forward(q, root)[:, 2:])
    uv = uv + np.random.default_rng(seed).normal(0.0, noise_px, uv.shape)
    return cam, root, rel, bones, seg, uv


def _first_solve(rel, bones, seg, uv, n=30):
    acc = DltAccumulator(DltParams(min_spread=0.05), image_size=(720, 576))
    for f in range(n):
        acc.add(f, rel[f], uv[f], None, bones[f], seg)
    return acc, acc.solve()


def _centre_err(cam_est, cam_true, root0):
    # both worlds have their origin at the first calibration frame's root
    return float(np.linalg.norm(cam_est.centre - (cam_true.centre - root0)))


def _run(rc, rel, bones, seg, uv, start, bias=None):
    for f in range(start, len(rel)):
        px = uv[f] if bias is None else uv[f] + bias(f)
        rc.record(f, rel[f], px, np.ones(6, bool), bones[f], seg)
        if rc.due(f):
            rc.start(f)
            break
    dec = rc.result(rc.ready_at)
    assert dec is not None
    return dec


def test_late_resolve_recovers_the_camera_the_short_window_cannot():
    cam, root, rel, bones, seg, uv = _session(0)
    acc, old = _first_solve(rel, bones, seg, uv)
    # 1.2 s of a nearly static body: the focal length and the distance are poorly pinned
    assert _centre_err(old.camera, cam, root[0]) > 0.6
    rc = Recalibrator(ResolveParams(after_frames=150, background=False, lag_frames=0), acc,
                      old, 30)
    dec = _run(rc, rel, bones, seg, uv, 31)
    assert dec.adopted, dec.reason
    assert dec.solution is not None
    assert _centre_err(dec.solution.camera, cam, root[0]) < 0.4
    assert dec.new_score < 0.9 * dec.old_score
    # the world keeps its origin (the first calibration frame's root)
    assert dec.solution.frames[0] == 0


def test_background_solve_gives_the_same_decision_at_the_lag_frame():
    cam, root, rel, bones, seg, uv = _session(0)
    acc, old = _first_solve(rel, bones, seg, uv)
    rc = Recalibrator(ResolveParams(after_frames=150, background=True, lag_frames=20), acc,
                      old, 30)
    for f in range(31, len(rel)):
        rc.record(f, rel[f], uv[f], np.ones(6, bool), bones[f], seg)
        if rc.due(f):
            rc.start(f)
            break
    assert rc.result(rc.ready_at - 1) is None  # not before the lag frame, whatever the timing
    dec = rc.result(rc.ready_at)
    assert dec is not None and dec.adopted
    assert _centre_err(dec.solution.camera, cam, root[0]) < 0.4


def test_adoption_refuses_a_worse_camera():
    # a first camera from lively calibration frames; afterwards the frames the new solve is
    # fitted on carry a slipped hand tracker (40 px) and the held-out ones do not: the new
    # camera fits its own points, and only a criterion on other points can tell it is worse
    cam, root, rel, bones, seg, uv = _session(1, static_frames=0, live_frames=260)
    acc, old = _first_solve(rel, bones, seg, uv, n=40)
    assert _centre_err(old.camera, cam, root[0]) < 1.0
    p = ResolveParams(after_frames=150, background=False, lag_frames=0)

    def slipped(f):
        k = (f - 40) // p.record_every  # the recorded frame's index: even ones are fitted on
        b = np.zeros((6, 2))
        if k % 2 == 0:
            b[[2, 5]] = [40.0, -25.0]
        return b

    dec = _run(Recalibrator(p, acc, old, 40), rel, bones, seg, uv, 43, slipped)
    assert dec.solution is not None
    assert not dec.adopted, dec.reason
    assert dec.new_score > dec.old_score


def test_floor_held_roots_tell_a_camera_at_the_wrong_distance():
    # the same viewing direction, focal length 1.5x and the camera 1.5x as far from the
    # subject: with the root free in 3-D it explains the pixels nearly as well as the true
    # one; with the root held on the floor much less so
    cam, root, rel, bones, seg, uv = _session(2, static_frames=0, live_frames=120,
                                              noise_px=1.0)
    assert cam.K is not None and cam.R is not None
    target = root.mean(axis=0)
    far_eye = target + 1.5 * (cam.centre - target)
    # along the true optical axis, 1.5x as far, with a 1.5x longer lens
    far = syn.look_at(far_eye, far_eye + cam.R[2], focal_px=1.5 * cam.K[0, 0])
    # both cameras in the world whose origin is the first root (floor z = 0 there)
    shift = np.eye(4)
    shift[:3, 3] = root[0]
    pts = (rel.reshape(-1, 3), uv.reshape(-1, 2), np.repeat(np.arange(len(rel)), 6),
           bones.reshape(-1, 2, 3), np.tile(seg, (len(rel), 1)))
    scores = {}
    for name, c in (("true", cam), ("far", far)):
        P = c.P @ shift
        scores[name] = (held_out_score(P, pts, None, floor_z=None),
                        held_out_score(P, pts, None, floor_z=0.0))
    free_true, floor_true = scores["true"]
    free_far, floor_far = scores["far"]
    assert floor_true < 4.0  # ~ 2 x (1 px)^2 of noise plus the root's 1 cm sway
    assert floor_far > 2.5 * floor_true
    # the free root absorbs much of the wrong distance (measured: 1.8x against 2.9x)
    assert floor_far / floor_true > 1.4 * (free_far / free_true)
    # floor_roots itself: exact pixels of bodies whose roots are on the floor give ~0 error
    shifted = CameraModel(P=cam.P @ shift)
    xy = np.array([[0.3 * k, -0.2 * k, 0.0] for k in range(5)])
    px = shifted.project(rel[:5] + xy[:, None, :])
    e = floor_roots(shifted.P, rel[:5].reshape(-1, 3), px.reshape(-1, 2),
                    np.repeat(np.arange(5), 6))
    assert np.max(e) < 1e-6


def test_root_for_pixels_recovers_the_root():
    cam = syn.ceiling_camera(3)
    m = syn.motion(1, 25.0, seed=3)
    rel = SK.relative(m.q[0])[2:]
    root = np.array([0.4, -0.3, 1.02])
    uv = cam.project(rel + root)
    np.testing.assert_allclose(root_for_pixels(cam, rel, uv), root, atol=1e-6)
    uv[[1, 4]] = np.nan  # two lost parts: still solved from the other four
    np.testing.assert_allclose(root_for_pixels(cam, rel, uv), root, atol=1e-6)
    from edge.camera_model import CameraModelError

    uv[[0, 2, 3]] = np.nan
    with pytest.raises(CameraModelError, match="at least two"):
        root_for_pixels(cam, rel, uv)


def test_params_are_checked():
    with pytest.raises(ValueError):
        ResolveParams(adopt_ratio=1.5)
    with pytest.raises(ValueError):
        ResolveParams(min_parts=2)
    with pytest.raises(ValueError):
        ResolveParams(lag_frames=-1)


def test_too_few_recorded_frames_keep_the_old_camera():
    cam, root, rel, bones, seg, uv = _session(0)
    acc, old = _first_solve(rel, bones, seg, uv)
    rc = Recalibrator(ResolveParams(after_frames=20, background=False, lag_frames=0), acc,
                      old, 30)
    for f in range(31, 60):
        ok = np.zeros(6, bool)  # nothing accepted: nothing recorded
        rc.record(f, rel[f], uv[f], ok, bones[f], seg)
        if rc.due(f):
            rc.start(f)
            break
    dec = rc.result(rc.ready_at)
    assert dec is not None and not dec.adopted and dec.solution is None
    assert "too few" in dec.reason
