"""Normalised DLT, free-root DLT, PnP and their refusal of degenerate input."""

import pathlib

import numpy as np
import pytest

from edge.camera_model import (
    NO_PRIOR,
    CameraModelError,
    DltAccumulator,
    DltParams,
    _k,
    decompose,
    dlt,
    dlt_free_root,
    heading_corrected,
    pinhole_free_root,
    pnp,
    pnp_free_root,
    roots_for_camera,
    spread_ratio,
)
from edge.fusion import synthetic as syn
from edge.skeleton import Skeleton


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread():
    # the solves' SVDs are small: a multi-threaded BLAS only spins on them (4x slower here)
    from edge.pipeline import single_thread_blas

    single_thread_blas()


def _cloud(n=40, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform([-1, -1, 0], [1, 1, 2], (n, 3))


def test_dlt_recovers_camera_exactly_and_with_noise():
    cam = syn.ceiling_camera(0)
    X = _cloud()
    x = cam.project(X)
    est = dlt(X, x)
    assert est.rms_px < 1e-6
    X2 = _cloud(seed=5)
    np.testing.assert_allclose(est.project(X2), cam.project(X2), atol=1e-5)
    k, r, c = decompose(est.P)
    np.testing.assert_allclose(k, cam.K, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(r, cam.R, atol=1e-7)
    noisy = dlt(X, x + np.random.default_rng(1).normal(0, 1.0, x.shape))
    assert 0.5 < noisy.rms_px < 1.5
    assert np.all(noisy.depth(X2) > 0)


def test_dlt_refuses_coplanar_and_too_few_points():
    cam = syn.ceiling_camera(1)
    X = _cloud()
    X[:, 2] = 1.0
    with pytest.raises(CameraModelError, match="coplanar"):
        dlt(X, cam.project(X))
    with pytest.raises(CameraModelError, match="at least 6"):
        dlt(X[:5], cam.project(X[:5]))
    with pytest.raises(CameraModelError, match="NaN"):
        Y = _cloud()
        Y[0, 0] = np.nan
        dlt(Y, cam.project(_cloud()))


def test_one_frame_of_joints_is_refused_many_frames_are_solved():
    m = syn.motion(60, 25.0, seed=4)
    cam = syn.ceiling_camera(4)
    sk = Skeleton(syn.SUBJECT)
    rel = sk.relative(m.q)[:, 2:]
    uv = cam.project(sk.forward(m.q, m.root)[:, 2:])
    with pytest.raises(CameraModelError):
        dlt_free_root(rel[0], uv[0], np.zeros(6, int))
    # a subject standing still in the N-pose (walking about): every frame's joints lie in one
    # plane, and the same plane (turning would tilt it and make it solvable)
    from edge.skeleton import reference_pose

    flat = np.stack([sk.relative(reference_pose(0.3))[2:] + [0.1 * a, 0.0, 0.0]
                     for a in range(10)])
    fid = np.repeat(np.arange(10), 6)
    with pytest.raises(CameraModelError, match="too alike"):
        dlt_free_root(flat.reshape(-1, 3), cam.project(flat).reshape(-1, 2), fid)
    acc = DltAccumulator(DltParams(min_frames=20))
    for f in range(60):
        acc.add(f, rel[f], uv[f])
    assert acc.ready()
    sol = acc.solve()
    assert sol.camera.rms_px < 0.5
    np.testing.assert_allclose(sol.roots, m.root - m.root[0], atol=0.01)
    J = sk.forward(m.q, m.root)[:, 2:] - m.root[0]
    err = np.linalg.norm(sol.camera.project(J) - uv, axis=-1)
    assert err.max() < 1.0


def test_accumulator_rejects_a_slipped_tracker_and_reports_too_few_frames():
    m = syn.motion(60, 25.0, seed=6)
    cam = syn.ceiling_camera(6)
    sk = Skeleton(syn.SUBJECT)
    rel = sk.relative(m.q)[:, 2:]
    noise = np.random.default_rng(0).normal(0, 1, (60, 6, 2))
    uv = cam.project(sk.forward(m.q, m.root)[:, 2:]) + noise
    uv[30:, 2] += 60.0  # the left hand's tracker slipped onto something else
    acc = DltAccumulator()
    with pytest.raises(CameraModelError, match="calibration frames"):
        acc.solve()
    for f in range(60):
        acc.add(f, rel[f], uv[f])
    sol = acc.solve()
    assert sol.camera.rms_px < 2.0
    J = sk.forward(m.q, m.root)[:, 2:] - m.root[0]
    good = cam.project(J + m.root[0])
    assert np.median(np.linalg.norm(sol.camera.project(J) - good, axis=-1)) < 3.0


def test_pnp_with_known_intrinsics_and_distortion():
    import cv2

    cam = syn.ceiling_camera(2)
    X = _cloud()
    dist = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    rvec, _ = cv2.Rodrigues(cam.R)
    x, _ = cv2.projectPoints(X, rvec, cam.t, cam.K, dist)
    est = pnp(cam.K, dist, X, x.reshape(-1, 2))
    assert est.rms_px < 1e-4
    np.testing.assert_allclose(est.project(X), x.reshape(-1, 2), atol=1e-4)
    acc = DltAccumulator(K=cam.K, dist=np.zeros(5))
    m = syn.motion(40, 25.0, seed=2)
    sk = Skeleton(syn.SUBJECT)
    rel = sk.relative(m.q)[:, 2:]
    uv = cam.project(sk.forward(m.q, m.root)[:, 2:])
    for f in range(40):
        acc.add(f, rel[f], uv[f])
    sol = acc.solve()
    assert sol.camera.rms_px < 1e-3
    np.testing.assert_allclose(sol.roots, m.root - m.root[0], atol=1e-4)


def test_spread_ratio():
    X = _cloud()
    assert spread_ratio(X) > 0.3
    X[:, 2] = 0.0
    assert spread_ratio(X) < 1e-12


def test_self_calibration_keeps_a_physical_camera_and_known_intrinsics_fix_k():
    import cv2

    m = syn.motion(40, 25.0, seed=4)
    cam = syn.ceiling_camera(4)
    sk = Skeleton(syn.SUBJECT)
    rel = sk.relative(m.q)[:, 2:]
    J = sk.forward(m.q, m.root)[:, 2:]
    dist = np.array([-0.15, 0.03, 0.0, 0.0, 0.0])
    rvec, _ = cv2.Rodrigues(cam.R)
    uv = cv2.projectPoints(J.reshape(-1, 3), rvec, cam.t, cam.K, dist)[0].reshape(40, 6, 2)
    noise = np.random.default_rng(3).normal(0, 0.5, uv.shape)
    # self-calibration (no intrinsics): zero skew, square pixels, centred principal point,
    # focal length within the field-of-view bounds, whatever the data pull towards
    acc = DltAccumulator(image_size=(720, 576))
    for f in range(40):
        acc.add(f, rel[f], uv[f] + noise[f])
    sol = acc.solve()
    k, _, _ = decompose(sol.camera.P)
    # cheirality: the body is in front of the camera (the projection alone cannot tell)
    assert np.all(sol.camera.depth(rel + sol.roots[:, None, :]) > 0.5)
    assert abs(k[0, 1]) < 1e-6 * k[0, 0] and k[1, 1] == pytest.approx(k[0, 0], rel=1e-6)
    np.testing.assert_allclose(k[:2, 2], [360.0, 288.0], atol=1e-6)
    f_lo, f_hi = (360.0 / np.tan(np.radians(h / 2)) for h in (120.0, 30.0))
    assert f_lo * 0.999 <= k[0, 0] <= f_hi * 1.001
    # known intrinsics and distortion: K is kept exactly, the distorted pixels are explained
    acc = DltAccumulator(K=cam.K, dist=dist, image_size=(720, 576))
    for f in range(40):
        acc.add(f, rel[f], uv[f] + noise[f])
    sol = acc.solve()
    assert sol.camera.method == "pinhole_known_k"
    np.testing.assert_allclose(sol.camera.K, cam.K)
    assert sol.camera.rms_px < 1.0
    np.testing.assert_allclose(sol.roots, m.root - m.root[0], atol=0.03)
    np.testing.assert_allclose(sol.camera.R, cam.R, atol=0.02)


def _synthetic_calibration(seed, n=40, noise_px=1.0, walk_mps=0.3, cam=None):
    m = syn.motion(n, 25.0, seed=seed, walk_mps=walk_mps)
    cam = cam or syn.ceiling_camera(seed)
    sk = Skeleton(syn.SUBJECT)
    rel = sk.relative(m.q)[:, 2:]
    uv = cam.project(sk.forward(m.q, m.root)[:, 2:])
    uv = uv + np.random.default_rng(seed).normal(0.0, noise_px, uv.shape)
    return m, cam, rel, uv


@pytest.mark.parametrize("seed", [0, 5, 7])
def test_self_calibration_recovers_focal_length_and_camera_centre(seed):
    # a ceiling camera (2.6-3.0 m up, 3.5-5 m away, 650-900 px) and a subject moving the arms
    # and walking at up to 0.3 m/s; 1 px tracker noise, 40 frames (1.6 s)
    m, cam, rel, uv = _synthetic_calibration(seed)
    acc = DltAccumulator(image_size=(720, 576))
    for f in range(len(rel)):
        acc.add(f, rel[f], uv[f])
    sol = acc.solve()
    assert sol.camera.focal_px == pytest.approx(cam.K[0, 0], rel=0.12)
    # the world of the solution is anchored at the first frame's root
    assert np.linalg.norm(sol.camera.centre - (cam.centre - m.root[0])) < 0.5
    assert np.all(sol.camera.depth(rel + sol.roots[:, None, :]) > 0.5)


def test_cheirality_when_the_mirror_camera_fits_as_well():
    # a distant narrow camera (8.5 m, 34 deg): perspective is weak, and the camera turned
    # 180 deg about its axis with the subject as far BEHIND it explains the pixels about as
    # well; the self-calibration must return the one with the subject in front
    eye = np.array([6.0, -6.0, 3.0])
    cam = syn.look_at(eye, np.array([0.0, 0.0, 1.1]), focal_px=1180.0)
    m, _, rel, uv = _synthetic_calibration(3, noise_px=1.0, walk_mps=0.0, cam=cam)
    assert cam.R is not None and cam.t is not None
    fid = np.repeat(np.arange(len(rel)), 6)
    J = (rel + m.root[:, None, :]).reshape(-1, 3)
    z0 = float(np.median((J @ cam.R.T + cam.t)[:, 2]))
    d = np.diag([-1.0, -1.0, 1.0])
    mirror_p = cam.K @ np.concatenate([d @ cam.R, (d @ cam.t - [0, 0, 2 * z0])[:, None]], axis=1)
    _, _, err_m = roots_for_camera(mirror_p, rel.reshape(-1, 3), uv.reshape(-1, 2), fid)
    _, _, err_t = roots_for_camera(cam.P, rel.reshape(-1, 3), uv.reshape(-1, 2), fid)
    assert np.sqrt(np.mean(err_m**2)) < np.sqrt(np.mean(err_t**2)) + 1.0  # equally good fits
    sol = pinhole_free_root(rel.reshape(-1, 3), uv.reshape(-1, 2), fid, (720, 576))
    assert np.all(sol.camera.depth(rel + sol.roots[:, None, :]) > 0.5)
    assert sol.camera.centre[2] > 1.0  # above the subject, as the real one
    assert np.linalg.norm(sol.camera.centre - (eye - m.root[0])) < 2.0
    # without the ceiling prior a solution must still have the subject in front
    free = pinhole_free_root(rel.reshape(-1, 3), uv.reshape(-1, 2), fid, (720, 576),
                             prior=NO_PRIOR)
    assert np.all(free.camera.depth(rel + free.roots[:, None, :]) > 0.5)


def test_self_calibration_refuses_degenerate_input_with_a_clear_error():
    from edge.skeleton import reference_pose

    sk = Skeleton(syn.SUBJECT)
    cam = syn.ceiling_camera(1)
    # a subject standing in the N-pose while walking: every frame's joints in one plane
    flat = np.stack([sk.relative(reference_pose(0.3))[2:] + [0.1 * a, 0.0, 0.0]
                     for a in range(40)])
    acc = DltAccumulator(image_size=(720, 576))
    for f in range(40):
        acc.add(f, flat[f], cam.project(flat[f]))
    with pytest.raises(CameraModelError, match="too alike"):
        acc.solve()
    fid = np.repeat(np.arange(2), 6)
    with pytest.raises(CameraModelError, match="at least 3 frames"):
        pinhole_free_root(flat[:2].reshape(-1, 3), cam.project(flat[:2]).reshape(-1, 2), fid,
                          (720, 576))


def test_demo_calibration_frames_give_a_camera_in_front_and_above():
    # the 30 calibration frames of the short demo (`kinefuse demo --seconds 2`, short_test:
    # the LSST trackers' 2D joints and the live IMU pose, arm bones for the heading search),
    # saved from the pipeline. The linear free-root DLT starts put the camera inside the body
    # with part of it behind (median error ~200 px), which is why a cheirality check on them
    # refused every solve and the demo never calibrated
    z = np.load(pathlib.Path(__file__).parent / "data" / "demo_calibration_frames.npz")
    X, uv, fid = z["xyz_rel"], z["uv"], z["frame"].astype(np.int64)
    lin = pnp_free_root(_k(469.0, 1.0, 360.0, 288.0), None, X, uv, fid)
    fmap = {f: i for i, f in enumerate(lin.frames)}
    assert lin.camera.depth(X + lin.roots[[fmap[int(f)] for f in fid]]).min() < 0.0
    sol = pinhole_free_root(X, uv, fid, (720, 576), z["bones"], z["bone_seg"].astype(np.int64))
    assert sol.heading_rad is not None
    fmap = {f: i for i, f in enumerate(sol.frames)}
    on = np.array([int(f) in fmap for f in fid])
    Xw = heading_corrected(X, z["bones"], z["bone_seg"].astype(np.int64), sol.heading_rad)[on] \
        + sol.roots[[fmap[int(f)] for f in fid[on]]]
    assert sol.camera.depth(Xw).min() > 0.45
    assert sol.camera.centre[2] > Xw[:, 2].max() - 0.05
    assert sol.camera.rms_px < 12.0


def test_known_intrinsics_rms_leaves_out_a_slipped_tracker():
    m, cam, rel, uv = _synthetic_calibration(6, noise_px=1.0)
    uv = uv.copy()
    uv[25:, 2] += 60.0  # the left hand's tracker slipped onto something else
    acc = DltAccumulator(K=cam.K, dist=np.zeros(5), image_size=(720, 576))
    for f in range(len(rel)):
        acc.add(f, rel[f], uv[f])
    sol = acc.solve()
    np.testing.assert_allclose(sol.camera.K, cam.K)
    # the RMS the pipeline compares with max_rms_px is over the inliers (as self-calibrated)
    assert sol.camera.rms_px < 2.0
    assert np.median(sol.per_point_error_px[2::6][25:]) > 30.0  # the slipped points stay out


def test_select_frames_spread_and_variety_keep_the_anchor():
    from edge.camera_model import select_frames

    rng = np.random.default_rng(0)
    # 20 frames of one pose (small jitter) and 5 of another: variety picks both poses
    a = rng.normal(size=(6, 3))
    b = a + np.array([0.0, 0.0, 0.8]) * np.arange(6)[:, None] / 6
    poses = [a + rng.normal(0, 0.01, (6, 3)) for _ in range(20)]
    poses += [b + rng.normal(0, 0.01, (6, 3)) for _ in range(5)]
    sp = select_frames(poses, 5, "spread")
    assert sp.tolist() == [0, 6, 12, 18, 24]
    va = select_frames(poses, 4, "variety")
    assert va[0] == 0 and len(va) == 4
    assert np.sum(va >= 20) >= 1 and np.sum(va < 20) >= 1
    assert select_frames(poses, 40, "spread").tolist() == list(range(25))
    with pytest.raises(ValueError):
        select_frames(poses, 0)
    with pytest.raises(ValueError):
        DltParams(select="random")


def test_solve_frames_bounds_the_solve_and_refuse_at_bound_refuses_a_telephoto():
    # a 20 deg lens 9 m away: beyond the 30 deg bound, the self-calibration ends at the bound
    eye = np.array([7.0, -5.5, 3.0])
    cam = syn.look_at(eye, np.array([0.0, 0.0, 1.1]), focal_px=0.5 * 720 / np.tan(np.radians(10)))
    m, _, rel, uv = _synthetic_calibration(2, n=40, noise_px=0.5, cam=cam)
    sk = Skeleton(syn.SUBJECT)
    bones, seg = sk.arm_bones(m.q)

    def acc_for(**kw):
        acc = DltAccumulator(DltParams(**kw), image_size=(720, 576))
        for f in range(len(rel)):
            acc.add(f, rel[f], uv[f], None, bones[f], seg)
        return acc

    sol = acc_for(solve_frames=20).solve()
    assert len(sol.frames) == 20 and sol.frames[0] == 0  # the anchor frame is kept
    f_hi = 360.0 / np.tan(np.radians(15.0))
    assert sol.camera.focal_px == pytest.approx(f_hi, rel=0.01)
    with pytest.raises(CameraModelError, match="field-of-view bound"):
        acc_for(solve_frames=20, refuse_at_bound=True).solve()
