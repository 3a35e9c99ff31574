"""The pose UKF: Eq. 5 equivalence, quaternion-aware algebra, drift correction on synthetic data."""

import numpy as np

from edge import quat
from edge.fusion import synthetic as syn
from edge.fusion.ukf import PoseUKF, UkfParams, apply_eq5, rotvec_mean, rotvec_residual
from edge.skeleton import Skeleton, elbow_angles
from edge.types import JOINTS


def test_eq5_on_the_error_state_is_the_identity():
    rng = np.random.default_rng(0)
    e = rng.normal(0, 0.5, 15)
    q0 = quat.normalize(rng.normal(size=(5, 4)))
    q1 = quat.normalize(rng.normal(size=(5, 4)))
    np.testing.assert_allclose(apply_eq5(e, q0, q1), e, atol=1e-10)


def test_rotation_mean_and_residual_are_quaternion_aware():
    # two rotations of +-170 deg about z average to 180 deg, not to 0 (a plain mean's answer)
    a = np.array([0.0, 0.0, np.radians(170)])
    b = np.array([0.0, 0.0, np.radians(-170)])
    r = rotvec_residual(a[None], b[None])[0]
    assert np.allclose(np.abs(r), [0, 0, np.radians(20)], atol=1e-9)
    m = rotvec_mean(np.stack([a, b]), np.array([0.5, 0.5]))
    assert abs(abs(m[2]) - np.pi) < 1e-6
    # negative weights (Merwe sigma points) still give the right mean of a symmetric set
    c = np.array([0.3, -0.2, 0.1])
    d = np.array([0.05, 0.0, 0.0])
    pts = np.stack([c, c + d, c - d])
    m = rotvec_mean(pts, np.array([-2.0, 1.5, 1.5]))
    assert np.allclose(m, c, atol=1e-3)


def _run(n, drift, seed, noise_px=2.0, params=None):
    m = syn.motion(n, 25.0, seed=seed)
    cam = syn.ceiling_camera(seed)
    sk = Skeleton(syn.SUBJECT)
    rng = np.random.default_rng(seed)
    qd = quat.from_axis_angle([0, 0, 1], drift[None, :] * m.t_s[:, None])
    q_imu = quat.mul(qd, m.q)
    uv = cam.project(sk.tracked(m.q, m.root))
    # measurement sd matched to the 2 px noise of these synthetic observations
    params = params or UkfParams(sigma_px_min=2.5, sigma_px_max=20.0)
    f = PoseUKF(syn.SUBJECT, cam, m.root[0], q_imu[0], params=params)
    err_f, err_i = [], []
    for k in range(1, n):
        f.predict(0.04, q_imu[k])
        obs = {j: (*(uv[k, i] + rng.normal(0, noise_px, 2)), 0.9) for i, j in enumerate(JOINTS)}
        f.update(obs)
        err_f.append(np.linalg.norm(f.predicted_pixels() - uv[k], axis=1))
        err_i.append(np.linalg.norm(cam.project(sk.tracked(q_imu[k], m.root[k])) - uv[k], axis=1))
    return np.array(err_f), np.array(err_i), f, m, q_imu


def test_ukf_removes_heading_drift_and_tracks_the_walking_root():
    drift = np.radians([3.0, -4.0, 5.0, 4.0, -3.0])  # deg/s of heading drift per segment
    ef, ei, f, m, q_imu = _run(200, drift, seed=1)
    # the IMU pose, even at the TRUE root, is off by many pixels after a few seconds
    assert ei[-50:].mean() > 15.0
    assert ef[-50:].mean() < 3.0
    assert np.linalg.norm(f.root - m.root[-1]) < 0.05
    # the fused bone directions are near the truth, the IMU's are not (a bone's twist about its
    # own axis moves no joint, so only the direction is observable)
    def bone_err(q):
        a = quat.rotate(q[1:], [0.0, 0.0, 1.0])
        b = quat.rotate(m.q[-1][1:], [0.0, 0.0, 1.0])
        return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1, 1)))
    assert bone_err(f.orientations()).max() < 5.0
    assert bone_err(q_imu[-1]).max() > 10.0


def test_without_measurements_the_filter_follows_the_imu_and_root_only_mode():
    ef, _, f, m, q_imu = _run(3, np.zeros(5), seed=2)
    f.predict(0.04, q_imu[-1])
    res = f.update({})
    assert res.used == ()
    p = UkfParams(correct_orientation=False)
    g = PoseUKF(syn.SUBJECT, syn.ceiling_camera(2), m.root[0], q_imu[0], params=p)
    g.predict(0.04, q_imu[1])
    assert np.allclose(g.orientations(), q_imu[1])
    assert g.error_rotations().shape == (5, 3)


def test_innovation_gate_drops_a_wild_measurement():
    ef, _, f, m, q_imu = _run(20, np.zeros(5), seed=3)
    f.predict(0.04, q_imu[-1])
    pred = f.predicted_pixels()
    obs = {j: (float(pred[i, 0]), float(pred[i, 1]), 0.9) for i, j in enumerate(JOINTS)}
    obs["left_hand"] = (pred[2, 0] + 300.0, pred[2, 1], 0.9)
    r = f.update(obs)
    assert "left_hand" in r.rejected_innovation and "left_hand" not in r.used
    assert len(r.used) == 5


def test_reacquires_after_the_estimate_slid_off():
    # a root 1.2 m off with a confident covariance: every part is dropped by the innovation check
    # at first; after reacquire_frames the covariance is inflated and the parts pull it back
    m = syn.motion(60, 25.0, seed=5, walk_mps=0.0)
    cam = syn.ceiling_camera(5)
    sk = Skeleton(syn.SUBJECT)
    uv = cam.project(sk.tracked(m.q, m.root))
    p = UkfParams(sigma_px_min=2.5, sigma_px_max=20.0, root_init_m=0.01, vel_init_mps=0.01,
                  rot_init_rad=0.01, arm_heading_init_rad=0.01)
    ray = m.root[0] - cam.centre
    side = np.cross(ray, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)  # across the view, so the offset shows in the image
    f = PoseUKF(syn.SUBJECT, cam, m.root[0] + 1.2 * side, m.q[0], params=p)
    for k in range(1, 60):
        f.predict(0.04, m.q[k])
        f.update({j: (*uv[k, i], 0.9) for i, j in enumerate(JOINTS)})
    assert f.reacquisitions >= 1
    assert np.linalg.norm(f.root - m.root[-1]) < 0.05


def test_measurement_noise_adapts_to_a_tracker_that_is_worse_than_its_confidence_says():
    # one part's tracker is 25 px noisy while claiming confidence 0.9 (sd ~8 px): covariance
    # matching raises that part's R and leaves the honest parts near their floor, and the fused
    # pose is closer to the truth than with R from the confidence alone
    def run(rate):
        m = syn.motion(150, 25.0, seed=7)
        cam = syn.ceiling_camera(7)
        sk = Skeleton(syn.SUBJECT)
        uv = cam.project(sk.tracked(m.q, m.root))
        rng = np.random.default_rng(7)
        drift = quat.from_axis_angle([0, 0, 1], np.radians([3.0, -4.0, 5.0, 4.0, -3.0])[None]
                                     * m.t_s[:, None])
        q_imu = quat.mul(drift, m.q)
        f = PoseUKF(syn.SUBJECT, cam, m.root[0], q_imu[0],
                    params=UkfParams(sigma_px_min=2.5, sigma_px_max=20.0, adapt_r_rate=rate))
        err = []
        for k in range(1, 150):
            f.predict(0.04, q_imu[k])
            noise = {j: 2.0 for j in JOINTS}
            noise["left_hand"] = 25.0
            f.update({j: (*(uv[k, i] + rng.normal(0, noise[j], 2)), 0.9)
                      for i, j in enumerate(JOINTS)})
            err.append(np.linalg.norm(f.predicted_pixels() - uv[k], axis=1))
        return f, np.array(err)[50:].mean(axis=0)

    f, e_adapt = run(0.05)
    _, e_fixed = run(None)
    sd = np.sqrt(f.r_adapt_px2)
    hand = JOINTS.index("left_hand")
    assert 15.0 < sd[hand] < 40.0
    assert np.all(np.delete(sd, hand) < 6.0)
    assert f.measurement_sd_px(hand, 0.9) == sd[hand]
    assert e_adapt[hand] < 0.8 * e_fixed[hand]
    assert e_adapt.mean() < e_fixed.mean()


def test_error_rotation_reverts_to_the_imu_with_its_time_constant_and_tilt_walks_slower():
    m = syn.motion(3, 25.0, seed=4)
    cam = syn.ceiling_camera(4)
    e0 = np.zeros((5, 3))
    e0[2] = [0.0, 0.0, 0.4]  # a 23 deg heading correction on the left forearm
    p = UkfParams(rot_tau_s=2.0, rot_walk_tilt_rps=0.01, floor_sigma_m=None)
    f = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0], params=p, e0=e0)
    for _ in range(50):  # 2 s without measurements
        f.predict(0.04, m.q[0])
    assert abs(f.error_rotations()[2, 2] - 0.4 * np.exp(-1.0)) < 0.01
    # the random walk: heading components grow at rot_walk_rps, tilt ones at rot_walk_tilt_rps
    q = np.diag(f.ukf.Q)[:15].reshape(5, 3)
    assert np.allclose(q[:, 2], 0.1**2 * 0.04) and np.allclose(q[:, :2], 0.01**2 * 0.04)
    # without a time constant the correction is kept (a pure random walk)
    g = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0],
                params=UkfParams(floor_sigma_m=None, rot_tau_s=None), e0=e0)
    for _ in range(50):
        g.predict(0.04, m.q[0])
    assert abs(g.error_rotations()[2, 2] - 0.4) < 1e-6


def test_correlated_arm_walk_corrects_the_whole_arm_and_keeps_the_imu_elbow():
    # a hand measured off its prediction: with correlated upper-arm/forearm walks the correction
    # turns the whole arm (the elbow angle between the two IMUs stays), independent walks bend
    # the elbow instead
    m = syn.motion(3, 25.0, seed=6)
    cam = syn.ceiling_camera(6)

    def elbow_change(rho):
        p = UkfParams(arm_walk_correlation=rho, rot_init_rad=1e-3, arm_heading_init_rad=1e-3,
                      floor_sigma_m=None, root_init_m=1e-3, vel_init_mps=1e-3)
        f = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0], params=p)
        for _ in range(25):  # 1 s of walk: the covariance is the process noise's
            f.predict(0.04, m.q[0])
        q0 = f.orientations()
        pred = f.predicted_pixels()
        i = JOINTS.index("left_hand")
        f.update({"left_hand": (pred[i, 0] + 25.0, pred[i, 1] - 15.0, 1.0)})
        q1 = f.orientations()
        moved = np.linalg.norm(f.predicted_pixels()[i] - pred[i])
        rel0 = quat.mul(quat.conj(q0[1]), q0[2])
        rel1 = quat.mul(quat.conj(q1[1]), q1[2])
        return float(np.degrees(quat.angle(quat.mul(rel1, quat.conj(rel0))))), moved

    bend_c, moved_c = elbow_change(0.9)
    bend_i, moved_i = elbow_change(0.0)
    assert moved_c > 5.0 and moved_i > 5.0  # both follow the hand
    assert bend_c < 0.5 * bend_i
    f = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0], params=UkfParams(arm_walk_correlation=0.9))
    f.predict(0.04, m.q[0])
    q = f.ukf.Q
    assert np.allclose(np.diag(q[3:6, 6:9]), 0.9 * np.diag(q[3:6, 3:6]))
    assert np.allclose(q[0:3, 3:6], 0.0)  # the torso's walk is its own


def test_elbow_pseudo_measurement_keeps_the_imu_elbow_angle():
    # a hand measured off its prediction: with the elbow-angle pseudo-measurement the fused
    # flexion stays near the angle the two arm IMUs measure; without it the update bends it
    m = syn.motion(3, 25.0, seed=6)
    cam = syn.ceiling_camera(6)

    def flexion_change(sigma):
        # independent, isotropic walks: the elbow term alone is what keeps the flexion
        p = UkfParams(elbow_sigma_rad=sigma, sigma_px_min=6.0, rot_init_rad=1e-3,
                      arm_heading_init_rad=1e-3,
                      accel_mps2=1e-3, arm_walk_correlation=0.0, rot_walk_tilt_rps=None,
                      floor_sigma_m=None, root_init_m=1e-3, vel_init_mps=1e-3)
        f = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0], params=p)
        for _ in range(25):
            f.predict(0.04, m.q[0])
        sk = f.skeleton
        a0 = elbow_angles(sk.forward(m.q[0], np.zeros(3)))[0]
        pred = f.predicted_pixels()
        i = JOINTS.index("left_hand")
        # towards the shoulder: reachable by bending the elbow or by turning the whole arm
        d = pred[JOINTS.index("left_shoulder")] - pred[i]
        u, v = pred[i] + 25.0 * d / np.linalg.norm(d)
        f.update({"left_hand": (u, v, 1.0)})
        a1 = elbow_angles(f.predicted_joints())[0]
        return float(np.degrees(abs(a1 - a0))), float(np.linalg.norm(f.predicted_pixels()[i]
                                                                      - pred[i]))

    bend_e, moved_e = flexion_change(0.02)
    bend_n, moved_n = flexion_change(None)
    assert moved_e > 5.0 and moved_n > 5.0  # both still follow the hand (the arm turns)
    assert bend_n > 1.0
    assert bend_e < 0.3 * bend_n


def test_a_single_gated_part_is_not_fused_with_min_parts_two():
    m = syn.motion(3, 25.0, seed=2)
    cam = syn.ceiling_camera(2)
    out = {}
    for k in (1, 2):
        f = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0], params=UkfParams(min_parts=k))
        f.predict(0.04, m.q[0])
        pred = f.predicted_pixels()
        i = JOINTS.index("right_shoulder")
        r = f.update({"right_shoulder": (pred[i, 0] + 20.0, pred[i, 1], 1.0)})
        out[k] = (r.used, float(np.linalg.norm(f.predicted_pixels()[i] - pred[i])))
    assert out[1][0] == ("right_shoulder",) and out[1][1] > 3.0
    assert out[2][0] == () and out[2][1] < 0.5


# a faster learning than the default, so that the synthetic runs stay short
FAST_LEARN = dict(heading_learn_tau_s=2.0, heading_learn_max_rps=0.1, heading_learn_min_parts=3)


def _offset_run(params, offsets_deg, n_seen, n_gap, seed=3, parts=JOINTS, shift_px=None):
    """IMU orientations with constant per-segment heading offsets; the parts in ``parts`` are
    measured (2 px noise, plus ``shift_px`` {joint: (du, dv)}) for ``n_seen`` frames, then
    nothing for ``n_gap`` frames. Returns the fused-minus-true heading per frame (deg) and f."""
    n = n_seen + n_gap
    m = syn.motion(n, 25.0, seed=seed)
    cam = syn.ceiling_camera(seed)
    uv = cam.project(Skeleton(syn.SUBJECT).tracked(m.q, m.root))
    rng = np.random.default_rng(seed)
    qo = quat.from_axis_angle([0, 0, 1], np.radians(offsets_deg))
    q_imu = quat.mul(qo[None], m.q)
    f = PoseUKF(syn.SUBJECT, cam, m.root[0], q_imu[0], params=params)
    shift = shift_px or {}
    out = []
    for k in range(1, n):
        f.predict(0.04, q_imu[k])
        obs = {}
        if k < n_seen:
            for i, j in enumerate(JOINTS):
                if j in parts:
                    du, dv = shift.get(j, (0.0, 0.0))
                    u, v = uv[k, i] + rng.normal(0, 2.0, 2)
                    obs[j] = (u + du, v + dv, 0.9)
        f.update(obs)
        out.append(np.degrees(quat.yaw(quat.mul(f.orientations(), quat.conj(m.q[k])))))
    return np.array(out), f


def test_two_timescale_model_learns_a_constant_arm_heading_offset_and_keeps_it():
    # a 30 deg hard-iron heading offset on both left-arm IMUs: 8 s seen by the camera, then 5 s
    # without any part (an occlusion). The Gauss-Markov error alone pulls the pose back to the
    # IMU's offset (1 - exp(-1) of it); the learnt slow offset keeps it
    offs = [0.0, 30.0, 30.0, 0.0, 0.0]
    base = dict(sigma_px_min=2.5, sigma_px_max=20.0)
    old, f_old = _offset_run(UkfParams(**base, heading_learn_tau_s=None), offs, 200, 125)
    new, f_new = _offset_run(UkfParams(**base, **FAST_LEARN), offs, 200, 125)
    assert np.abs(old[-1, 1:3]).min() > 15.0  # the old model reverted
    assert np.abs(new[-1, 1:3]).max() < 3.0  # the learnt offset persists
    np.testing.assert_allclose(np.degrees(f_new.heading_offsets())[1:3], -30.0, atol=3.0)
    assert np.abs(np.degrees(f_new.heading_offsets())[[0, 3, 4]]).max() < 2.0
    assert not np.any(f_old.heading_offsets())
    # learnt within seconds: within 3 deg after the 8 s seen (above), two thirds of it by 5 s
    mid, f_mid = _offset_run(UkfParams(**base, **FAST_LEARN), offs, 125, 0)
    assert np.degrees(f_mid.heading_offsets())[1:3].max() < -20.0


def test_a_single_wrong_part_teaches_no_heading_offset():
    # the IMUs are right and the left hand's tracker alone is 30 px off for 10 s: the fused pose
    # follows it (the fast error), but one part never teaches a persistent offset (the
    # heading_learn_min_parts guard), so nothing is left once it stops
    p = UkfParams(sigma_px_min=2.5, sigma_px_max=20.0, **FAST_LEARN)
    _, f = _offset_run(p, [0.0] * 5, 250, 0, parts=("left_hand",),
                       shift_px={"left_hand": (30.0, 0.0)})
    assert np.abs(np.degrees(f.heading_offsets())).max() < 0.5
    # the guard, not a lack of signal: with min_parts 1 and its arm's elbow seen too, the
    # same wrong hand is learnt as a forearm offset
    p1 = UkfParams(sigma_px_min=2.5, sigma_px_max=20.0,
                   **{**FAST_LEARN, "heading_learn_min_parts": 1})
    _, g = _offset_run(p1, [0.0] * 5, 250, 0, parts=("left_elbow", "left_hand"),
                       shift_px={"left_hand": (30.0, 0.0)})
    assert abs(np.degrees(g.heading_offsets())[2]) > 10.0
    _, h = _offset_run(p, [0.0] * 5, 250, 0, parts=("left_elbow", "left_hand"),
                       shift_px={"left_hand": (30.0, 0.0)})
    assert np.abs(np.degrees(h.heading_offsets())).max() < 0.5


def test_heading_transfer_leaves_the_fused_pose_unchanged_and_seeds_are_kept():
    m = syn.motion(3, 25.0, seed=4)
    cam = syn.ceiling_camera(4)
    e0 = np.zeros((5, 3))
    e0[1] = [0.05, -0.02, 0.6]
    p = UkfParams(heading_learn_tau_s=0.5, heading_learn_max_rps=10.0, floor_sigma_m=None)
    f = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0], params=p, e0=e0,
                heading0=[0.0, 0.0, 0.0, 0.4, 0.0])
    f.predict(0.04, m.q[1])
    before = f.orientations()
    f._learn_headings(tuple(JOINTS), 0.04)
    np.testing.assert_allclose(quat.angle_between(before, f.orientations()), 0.0, atol=1e-9)
    b = f.heading_offsets()
    assert b[1] > 0.0 and abs(b[3] - 0.4) < 1e-12  # moved towards e's heading; seed kept
    assert f.error_rotations()[1, 2] < 0.6
    # without measurements the seed does not revert (the fast error's reversion does)
    for _ in range(50):
        f.predict(0.04, m.q[1])
    assert abs(f.heading_offsets()[3] - 0.4) < 1e-12
    yaw = quat.yaw(quat.mul(f.orientations(), quat.conj(m.q[1])))
    assert abs(yaw[3] - 0.4) < 1e-6


def test_torso_heading_walk_sets_only_the_torso_heading_noise():
    m = syn.motion(3, 25.0, seed=4)
    f = PoseUKF(syn.SUBJECT, syn.ceiling_camera(4), m.root[0], m.q[0],
                params=UkfParams(torso_heading_walk_rps=0.02))
    f.predict(0.04, m.q[1])
    q = np.diag(f.ukf.Q)[:15].reshape(5, 3)
    assert np.isclose(q[0, 2], 0.02**2 * 0.04)
    assert np.allclose(q[1:, 2], 0.1**2 * 0.04) and np.allclose(q[:, :2], 0.02**2 * 0.04)


def test_a_torso_left_to_its_imu_is_never_corrected_and_the_arms_still_are():
    # the torso IMU 30 deg off in heading and both left-arm IMUs 40 deg off, the camera seeing
    # the truth. Corrected (PoseUKF's default, the paper's), the torso's error follows the
    # shoulders; left to its IMU (correct_torso=False, an option) it stays zero with its pinned
    # covariance through every step, a re-acquisition included, and the left arm is corrected
    # all the same
    offs = [30.0, 40.0, 40.0, 0.0, 0.0]
    base = dict(sigma_px_min=2.5, sigma_px_max=20.0, heading_learn_tau_s=None,
                rot_init_rad=0.6, arm_heading_init_rad=0.6)

    def run(params):
        m = syn.motion(150, 25.0, seed=3)
        cam = syn.ceiling_camera(3)
        uv = cam.project(Skeleton(syn.SUBJECT).tracked(m.q, m.root))
        rng = np.random.default_rng(3)
        q_imu = quat.mul(quat.from_axis_angle([0, 0, 1], np.radians(offs))[None], m.q)
        f = PoseUKF(syn.SUBJECT, cam, m.root[0], q_imu[0], params=params)
        torso, blocks = [], []
        for k in range(1, len(m.q)):
            f.predict(0.04, q_imu[k])
            if k == 100:
                f.reacquire()
            f.update({j: (*(uv[k, i] + rng.normal(0, 2.0, 2)), 0.9)
                      for i, j in enumerate(JOINTS)})
            torso.append(np.linalg.norm(f.error_rotations()[0]))
            blocks.append(f.ukf.P[:3].copy())
        yaw = np.degrees(quat.yaw(quat.mul(f.orientations(), quat.conj(m.q[-1]))))
        return np.array(torso), np.array(blocks), yaw, f

    free, _, yaw_free, f_free = run(UkfParams(**base))
    pinned, blocks, yaw_pinned, f_pinned = run(UkfParams(**base, correct_torso=False))
    assert f_free.corrects_torso and not f_pinned.corrects_torso
    assert free.max() > 0.3 and abs(yaw_free[0]) < 10.0  # corrected towards the truth
    assert np.all(pinned == 0.0)
    expect = np.zeros((3, f_pinned.dim))
    expect[:, :3] = np.eye(3) * 1e-8
    np.testing.assert_array_equal(blocks, np.broadcast_to(expect, blocks.shape))
    assert abs(abs(yaw_pinned[0]) - 30.0) < 1e-6  # the torso is the IMU's, offset and all
    # the left arm's 40 deg is corrected in both
    assert np.abs(yaw_pinned[1:3]).max() < 15.0 and np.abs(yaw_free[1:3]).max() < 15.0


def _middle_run(extend: bool | None, n: int = 120, seed: int = 5):
    """Both hands measured by their middles (half a hand past the wrist along the forearm) on a
    pose whose forearm IMUs are 35 deg off in heading; shoulders and elbows measured too.
    ``extend``: True, the middles handed over as such (``extend_m``); False, each converted to
    a wrist measurement by the predicted pose's wrist -> middle offset (the pipeline's old
    way); None: the middles handed over as if they were wrists (wrong by half a hand)."""
    m = syn.motion(n, 25.0, seed=seed)
    cam = syn.ceiling_camera(seed)
    sk = Skeleton(syn.SUBJECT)
    rng = np.random.default_rng(seed)
    off = np.radians([0.0, 0.0, 35.0, 0.0, -35.0])  # the two forearms' heading offsets
    q_imu = quat.mul(quat.from_axis_angle([0, 0, 1], off), m.q)
    half = 0.09  # m, half a hand
    f = PoseUKF(syn.SUBJECT, cam, m.root[0], q_imu[0],
                params=UkfParams(sigma_px_min=3.0, sigma_px_max=20.0))
    hands = {"left_hand": (4, 3), "right_hand": (7, 6)}  # model rows: wrist, elbow
    err = []
    for k in range(1, n):
        f.predict(0.04, q_imu[k])
        j3 = sk.forward(m.q[k], m.root[k])
        uv = cam.project(j3[[2, 3, 4, 5, 6, 7]])
        obs = {j: (*(uv[i] + rng.normal(0, 1.5, 2)), 1.0) for i, j in enumerate(JOINTS)}
        ext = {}
        pj = f.predicted_joints()
        for j, (w, e) in hands.items():
            d = j3[w] - j3[e]
            mid = cam.project((j3[w] + half * d / np.linalg.norm(d))[None])[0]
            mid = mid + rng.normal(0, 1.5, 2)
            if extend:
                ext[j] = half
            elif extend is False:
                dp = pj[w] - pj[e]
                pm = cam.project(np.stack([pj[w], pj[w] + half * dp / np.linalg.norm(dp)]))
                mid = mid - (pm[1] - pm[0])
            obs[j] = (float(mid[0]), float(mid[1]), 1.0)
        f.update(obs, extend_m=ext or None)
        err.append(np.linalg.norm(f.predicted_pixels() - uv, axis=1))
    return np.array(err)


def test_a_hand_measured_by_its_middle_is_projected_through_each_sigma_points_forearm():
    # the predicted measurement of an extended part is the projection of the point beyond the
    # joint (innovation = the distance from it)
    m = syn.motion(3, 25.0, seed=2)
    cam = syn.ceiling_camera(2)
    f = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0],
                params=UkfParams(rot_init_rad=1e-4, arm_heading_init_rad=1e-4,
                                 root_init_m=1e-4, vel_init_mps=1e-4))
    f.predict(1e-4, m.q[0])
    j3 = f.predicted_joints()
    d = j3[4] - j3[3]
    mid = cam.project((j3[4] + 0.09 * d / np.linalg.norm(d))[None])[0]
    r = f.update({"left_hand": (float(mid[0]) + 3.0, float(mid[1]), 1.0)},
                 extend_m={"left_hand": 0.09})
    assert abs(r.innovation_px["left_hand"] - 3.0) < 0.05
    # the hands' middles of a moving pose with 35 deg forearm errors: the wrists end at the
    # truth, as with the old conversion through the predicted forearm (the same fixed point:
    # it differs in what the update may change, not in where it ends); the middles taken for
    # wrists leave the wrists half a hand off
    e_ext = np.median(_middle_run(True)[50:, [2, 5]])
    e_old = np.median(_middle_run(False)[50:, [2, 5]])
    e_raw = np.median(_middle_run(None)[50:, [2, 5]])
    assert e_ext < 1.5 and e_old < 1.5
    assert e_raw > 4.0 * e_ext


def test_hand_upper_arm_gain_keeps_a_hands_correction_off_its_upper_arm():
    m = syn.motion(3, 25.0, seed=4)
    cam = syn.ceiling_camera(4)
    i = JOINTS.index("right_hand")
    res = {}
    for g in (1.0, 0.0):
        f = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0],
                    params=UkfParams(min_parts=1, hand_upper_arm_gain=g))
        f.predict(0.04, m.q[0])
        x0, pred = f.ukf.x.copy(), f.predicted_pixels()
        r = f.update({"right_hand": (pred[i, 0] + 15.0, pred[i, 1] - 6.0, 1.0)})
        assert r.used == ("right_hand",)
        dx = f.ukf.x - x0
        res[g] = (np.linalg.norm(dx[9:12]), np.linalg.norm(dx[12:15]),
                  float(np.linalg.norm(f.predicted_pixels()[i] - pred[i])), f.ukf.P)
    # the plain gain turns the right upper arm too; with 0 only the forearm (and the root) move
    assert res[1.0][0] > 1e-3 and res[0.0][0] < 1e-12 and res[0.0][1] > 1e-3
    assert res[0.0][2] > 3.0  # the hand still moves towards its measurement
    p0 = res[0.0][3]
    assert np.allclose(p0, p0.T) and np.linalg.eigvalsh(p0).min() > 0
    # a suboptimal gain leaves more uncertainty than the optimal one (general covariance form)
    assert np.trace(p0) > np.trace(res[1.0][3])
    # the general form with an all-ones mask is the plain update
    f1 = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0], params=UkfParams(min_parts=1))
    f2 = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0], params=UkfParams(min_parts=1))
    for f in (f1, f2):
        f.predict(0.04, m.q[0])
    obs = {j: (*(f1.predicted_pixels()[k] + 5.0), 0.8) for k, j in enumerate(JOINTS)}
    f1.update(obs)
    f2._gain_mask = lambda names, nz: np.ones((f2.dim, nz))  # type: ignore[method-assign]
    f2.update(obs)
    assert np.allclose(f1.ukf.x, f2.ukf.x) and np.allclose(f1.ukf.P, f2.ukf.P, atol=1e-12)


def _axis_run(with_axes: bool, n: int = 150, seed: int = 6):
    """Hands measured by their middles on a pose whose upper-arm and forearm IMUs are off in
    heading by opposite amounts (+25 / -30 deg); shoulders measured, no elbows. ``with_axes``:
    the hands' image axes (the forearms' continuation past the wrists) measured too."""
    from edge.fusion.ukf import TRACKED_ROWS

    m = syn.motion(n, 25.0, seed=seed)
    cam = syn.ceiling_camera(seed)
    sk = Skeleton(syn.SUBJECT)
    rng = np.random.default_rng(seed)
    off = np.radians([0.0, 25.0, -30.0, -25.0, 30.0])
    q_imu = quat.mul(quat.from_axis_angle([0, 0, 1], off), m.q)
    half = 0.09
    f = PoseUKF(syn.SUBJECT, cam, m.root[0], q_imu[0],
                params=UkfParams(sigma_px_min=3.0, sigma_px_max=20.0))
    err = []
    for k in range(1, n):
        f.predict(0.04, q_imu[k])
        j3 = sk.forward(m.q[k], m.root[k])
        uv = cam.project(j3[list(TRACKED_ROWS)])
        obs = {j: (*(uv[i] + rng.normal(0, 1.5, 2)), 1.0)
               for i, j in enumerate(JOINTS) if j.endswith("shoulder")}
        ext, axes = {}, {}
        for j in ("left_hand", "right_hand"):
            w, e = TRACKED_ROWS[JOINTS.index(j)], TRACKED_ROWS[JOINTS.index(j) - 1]
            d = j3[w] - j3[e]
            a, b = cam.project(np.stack([j3[w], j3[w] + half * d / np.linalg.norm(d)]))
            obs[j] = (*(b + rng.normal(0, 1.5, 2)), 1.0)
            ext[j] = half
            v = b - a
            # the blob's axis: modulo pi, so hand it over turned half a turn now and then
            axes[j] = (float(np.arctan2(v[1], v[0]) + rng.normal(0, 0.05) + np.pi * (k % 2)),
                       0.1)
        r = f.update(obs, extend_m=ext, axes=axes if with_axes else None)
        if with_axes and k > 5:
            assert set(r.axes_used) == {"left_hand", "right_hand"}
        err.append(np.linalg.norm(f.predicted_pixels() - uv, axis=1))
    return np.array(err)


def test_a_hands_image_axis_tells_the_forearm_from_the_upper_arm():
    from edge.fusion.ukf import _wrap_axial

    assert np.allclose(_wrap_axial(np.array([0.1, np.pi + 0.1, -np.pi + 0.1, 1.5 * np.pi])),
                       [0.1, 0.1, 0.1, -0.5 * np.pi])
    # the hands' positions alone leave the elbows where the split between the two segments
    # puts them; their axes (modulo pi, each taken the nearer way) pin it
    e_pos = np.median([_axis_run(False, seed=s)[20:, [1, 4]] for s in (6, 7)])
    e_axis = np.median([_axis_run(True, seed=s)[20:, [1, 4]] for s in (6, 7)])
    assert e_axis < 0.75 * e_pos, (e_axis, e_pos)  # 1.5 against 2.6 px when written
    # an axis across the predicted one (a hand seen end-on, a blob that is not the hand) is
    # not used
    m = syn.motion(3, 25.0, seed=2)
    cam = syn.ceiling_camera(2)
    f = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0], params=UkfParams(min_parts=1))
    f.predict(0.04, m.q[0])
    pred = f.predicted_pixels()
    i = JOINTS.index("left_hand")
    j3 = f.predicted_joints()
    d = j3[4] - j3[3]
    a, b = cam.project(np.stack([j3[4], j3[4] + 0.09 * d / np.linalg.norm(d)]))
    across = float(np.arctan2(b[1] - a[1], b[0] - a[0]) + 0.5 * np.pi)
    r = f.update({"left_hand": (float(pred[i, 0]), float(pred[i, 1]), 1.0)},
                 extend_m={"left_hand": 0.09}, axes={"left_hand": (across, 0.1)})
    assert r.used == ("left_hand",) and r.axes_used == ()
