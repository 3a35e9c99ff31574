"""The root model: the ground cue's feet measurement and the height prior that gives way."""

import numpy as np
import pytest

from edge.fusion import synthetic as syn
from edge.fusion.ukf import PoseUKF, UkfParams
from edge.skeleton import Skeleton
from edge.types import JOINTS

# the height held at the calibration root's whatever the lean (root_drop_m off)
BASE = UkfParams(sigma_px_min=2.5, sigma_px_max=20.0, root_drop_m=None)


def _feet_px(cam, root):
    return cam.project(np.array([root[0], root[1], 0.0]))


def _squat(params, with_feet, seed=4, n=100):
    """Root 1.0 m -> 0.55 m -> 1.0 m (a squat) in place; all six joints seen with 1 px noise."""
    m = syn.motion(n, 25.0, seed=seed, walk_mps=0.0, amplitude=0.3)
    depth = 0.45 * np.sin(np.pi * np.arange(n) / (n - 1)) ** 2
    root = m.root.copy()
    root[:, 2] = 1.0 - depth
    cam = syn.ceiling_camera(seed)
    sk = Skeleton(syn.SUBJECT)
    uv = cam.project(sk.tracked(m.q, root))
    rng = np.random.default_rng(seed)
    f = PoseUKF(syn.SUBJECT, cam, root[0], m.q[0], params=params, floor_z_m=1.0,
                feet_z_m=0.0 if with_feet else None)
    err = []
    for k in range(1, n):
        f.predict(0.04, m.q[k])
        obs = {j: (*(uv[k, i] + rng.normal(0, 1.0, 2)), 0.9) for i, j in enumerate(JOINTS)}
        feet = (*(_feet_px(cam, root[k]) + rng.normal(0, 2.0, 2)), 8.0) if with_feet else None
        f.update(obs, feet=feet)
        err.append(np.linalg.norm(f.root - root[k]))
    return np.array(err), f


def test_a_squat_is_followed_with_the_feet_and_a_height_prior_that_gives_way():
    # the old model: the height held at the calibration root by the 5 cm pseudo-measurement,
    # so a squat is explained by moving the root along the viewing ray (a 3D error of decimetres)
    old, _ = _squat(BASE, with_feet=False)
    new, f = _squat(UkfParams(sigma_px_min=2.5, sigma_px_max=20.0, floor_sigma_feet_m=0.3),
                    with_feet=True)
    mid = slice(40, 60)  # the bottom of the squat
    assert old[mid].mean() > 0.2
    assert new[mid].mean() < 0.12
    assert abs(f.feet_z) < 0.1  # the floor state stays on the floor


def test_the_root_stays_with_the_subject_when_the_gate_rejects_every_part():
    # a subject walking at 0.6 m/s; from frame 40 no tracked part is accepted (a gate lock-out)
    # but the feet are still seen: the root follows them instead of stopping where it was
    n = 120
    m = syn.motion(n, 25.0, seed=6, walk_mps=0.0)
    root = m.root.copy()
    root[:, 0] += 0.6 * np.arange(n) / 25.0
    cam = syn.ceiling_camera(6)
    sk = Skeleton(syn.SUBJECT)
    uv = cam.project(sk.tracked(m.q, root))

    def run(with_feet):
        f = PoseUKF(syn.SUBJECT, cam, root[0], m.q[0], params=BASE, floor_z_m=1.0,
                    feet_z_m=0.0 if with_feet else None)
        used = 0
        for k in range(1, n):
            f.predict(0.04, m.q[k])
            obs = {j: (*uv[k, i], 0.9) for i, j in enumerate(JOINTS)} if k < 40 else {}
            r = f.update(obs, feet=(*_feet_px(cam, root[k]), 8.0))
            used += r.feet_used
        return np.linalg.norm(f.root - root[-1]), used

    err_old, used_old = run(False)
    err_new, used_new = run(True)
    assert used_old == 0  # a filter made without the floor state ignores the cue
    assert used_new > 100
    assert err_old > 1.0  # 3.2 s at 0.6 m/s, the velocity decayed within 0.4 s
    assert err_new < 0.15


def test_a_wild_feet_measurement_is_dropped_by_the_innovation_check():
    m = syn.motion(10, 25.0, seed=7, walk_mps=0.0)
    cam = syn.ceiling_camera(7)
    f = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0], params=BASE, floor_z_m=1.0, feet_z_m=0.0)
    f.predict(0.04, m.q[1])
    uf = _feet_px(cam, m.root[1])
    r = f.update({}, feet=(uf[0] + 250.0, uf[1], 8.0))
    assert not r.feet_used
    before = f.root.copy()
    f.predict(0.04, m.q[2])
    r = f.update({}, feet=(uf[0] + 3.0, uf[1], 8.0))
    assert r.feet_used
    assert np.linalg.norm(f.root - before) < 0.05
    assert f.dim == PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0], params=BASE).dim + 1


def _bend(params, seed=4, n=100, k_true=0.3, start=0, ref=None):
    """The torso leans 0 -> 70 deg -> 0 while the root drops k_true (1 - cos lean), as the rig's
    motion capture does; all six joints seen with 1 px noise. Root error (m) per frame. The
    filter starts at frame ``start`` with the upright height 1.0 as its floor; ``ref``: tell it
    that height is a standing root's (None: not told)."""
    from edge import quat

    m = syn.motion(n, 25.0, seed=seed, walk_mps=0.0, amplitude=0.2)
    lean = np.radians(70.0) * np.sin(np.pi * np.arange(n) / (n - 1)) ** 2
    q = m.q.copy()
    about_x = np.stack([lean, np.zeros(n), np.zeros(n)], axis=1)  # a forward bend
    q[:, 0] = quat.mul(quat.from_rotvec(about_x), m.q[:, 0])
    root = m.root.copy()
    root[:, 2] = 1.0 - k_true * (1.0 - np.cos(lean))
    cam = syn.ceiling_camera(seed)
    uv = cam.project(Skeleton(syn.SUBJECT).tracked(q, root))
    rng = np.random.default_rng(seed)
    f = PoseUKF(syn.SUBJECT, cam, root[start], q[start], params=params, floor_z_m=1.0,
                floor_drop_m=None if ref is None else 0.0)
    err = []
    for k in range(start + 1, n):
        f.predict(0.04, q[k])
        f.update({j: (*(uv[k, i] + rng.normal(0, 1.0, 2)), 0.9) for i, j in enumerate(JOINTS)})
        err.append(np.linalg.norm(f.root - root[k]))
    return np.array(err), f, lean


def test_the_height_prior_follows_the_torso_lean_with_root_drop():
    # UkfParams.root_drop_m: the height pseudo-measurement's target drops with the torso IMU's
    # lean; without it the drop is explained by moving the root along the viewing ray
    old, _, lean = _bend(BASE)
    new, f, _ = _bend(UkfParams(sigma_px_min=2.5, sigma_px_max=20.0, root_drop_m=0.3))
    mid = slice(40, 60)  # the deepest lean, ~0.2 m of drop
    assert np.degrees(lean[mid]).min() > 60
    assert old[mid].mean() > 0.1
    assert new[mid].mean() < 0.5 * old[mid].mean() and new[mid].mean() < 0.05
    assert f.root_drop() < 0.01  # upright again at the end


def test_the_lean_following_height_prior_is_relative_to_the_floors_lean():
    # the pipeline's self-calibrated camera solves for standing roots, so its floor height is a
    # standing root's; a filter started mid-bend (as after a calibration window in which the
    # subject bent) must take the drop relative to standing, not to its own start's lean: else,
    # upright again, the prior holds the root ~0.2 m above its floor (wash_self)
    params = UkfParams(sigma_px_min=2.5, sigma_px_max=20.0, root_drop_m=0.3)
    own, _, lean = _bend(params, start=45)
    anchored, f, _ = _bend(params, start=45, ref=True)
    assert np.degrees(lean[45]) > 60
    end = slice(-15, None)  # upright again
    assert own[end].mean() > 0.1
    assert anchored[end].mean() < 0.05 and anchored[end].mean() < 0.3 * own[end].mean()


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_bend_while_calibrating_does_not_bend_the_camera_with_standing_roots(seed):
    # with root_drop_m the pipeline gives the camera solve the joints relative to the standing
    # root (FusionPipeline._standing_relative), so the solve's floor prior, which ties every
    # calibration frame's root to the first one's height, holds while the subject bends 80 deg
    # and the root drops 0.3 (1 - cos lean) m (wash_self bends 87 deg while calibrating)
    from edge import quat
    from edge.camera_model import DltAccumulator, DltParams
    from edge.pipeline import FusionPipeline, PipelineParams

    n = 40
    m = syn.motion(n, 25.0, seed=seed, walk_mps=0.0, amplitude=0.3)
    lean = np.radians(80.0) * np.sin(np.pi * np.arange(n) / (n - 1)) ** 2
    q = m.q.copy()
    q[:, 0] = quat.mul(quat.from_rotvec(np.stack([lean, 0 * lean, 0 * lean], 1)), m.q[:, 0])
    root = m.root.copy()
    root[:, 2] -= 0.3 * (1.0 - np.cos(lean))
    cam = syn.ceiling_camera(seed)
    sk = Skeleton(syn.SUBJECT)
    uv = cam.project(sk.forward(q, root)[:, 2:])
    uv = uv + np.random.default_rng(seed).normal(0.0, 1.0, uv.shape)
    bones, seg = sk.arm_bones(q)
    pipe = FusionPipeline(syn.SUBJECT, PipelineParams(ukf=UkfParams(root_drop_m=0.3)))

    def centre_error(rel_of):
        acc = DltAccumulator(DltParams(min_spread=0.05), image_size=(720, 576))
        for f in range(n):
            acc.add(f, rel_of(q[f]), uv[f], None, bones[f], seg)
        sol = acc.solve()
        # the solve's world has its origin at the first frame's root (standing there)
        return float(np.linalg.norm(sol.camera.centre - (cam.centre - root[0])))

    plain, standing = centre_error(pipe._relative), centre_error(pipe._standing_relative)
    assert plain > 0.4  # the camera moved to explain the drop
    assert standing < 0.2 and standing < 0.3 * plain
