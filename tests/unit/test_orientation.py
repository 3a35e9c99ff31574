"""Orientation filter: known answers (static, pure rotation), conventions, bias, magnetic recovery,
calibration, joint constraints, and a BROAD slice as a regression test."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge import quat
from edge.orientation import FilterParams, OrientationError, OrientationFilter
from edge.orientation.body import BodyOrientation, Joint, constrain_pair
from edge.orientation.calibration import fit_mag_calibration, mounting_from_pose
from edge.orientation.metrics import broad_rmse, error_angles

G = 9.81
#: Berlin-like field in ENU, uT: north (+y) and down (-z), dip ~ 67 deg.
M_WORLD = np.array([0.0, 19.0, -45.0])


def _static(q_true: np.ndarray, n: int, rate: float = 200.0, bias=(0.0, 0.0, 0.0), seed: int = 1):
    rng = np.random.default_rng(seed)
    acc = quat.rotate_inv(q_true, np.array([0.0, 0.0, G])) + rng.normal(0, 0.02, (n, 3))
    mag = quat.rotate_inv(q_true, M_WORLD) + rng.normal(0, 0.2, (n, 3))
    gyr = np.asarray(bias) + rng.normal(0, 0.002, (n, 3))
    return gyr, acc, mag, rate


def _deg(q_est: np.ndarray, q_true: np.ndarray) -> float:
    return float(np.degrees(quat.angle_between(q_est, q_true)))


def test_level_and_facing_north_is_a_quarter_turn_about_up_scalar_first() -> None:
    # Sensor x pointing north: in ENU that is +90 deg about z, [cos 45, 0, 0, sin 45] scalar first.
    q_true = quat.from_axis_angle([0, 0, 1], math.pi / 2)
    gyr, acc, mag, rate = _static(q_true, 400)
    q = OrientationFilter().run(gyr, acc, mag, rate)[-1]
    assert q[0] > 0.6 and q[3] > 0.6  # scalar first, positive yaw
    assert _deg(q, q_true) < 0.5
    assert abs(math.degrees(float(quat.yaw(q))) - 90.0) < 0.5


def test_identity_when_level_with_x_east() -> None:
    gyr, acc, mag, rate = _static(quat.IDENTITY, 200)
    q = OrientationFilter().run(gyr, acc, mag, rate)[-1]
    assert _deg(q, quat.IDENTITY) < 0.5
    # v_world = q v_local q*: the sensor's z axis is world up
    assert np.allclose(quat.rotate(q, [0, 0, 1]), [0, 0, 1], atol=0.01)


@pytest.mark.parametrize("rv", [[0.4, -0.3, 2.0], [2.5, 0.2, -0.4], [-0.1, 1.4, 0.3]])
def test_static_tilted_known_orientation(rv) -> None:
    q_true = quat.from_rotvec(rv)
    gyr, acc, mag, rate = _static(q_true, 600)
    q = OrientationFilter().run(gyr, acc, mag, rate)[-1]
    assert _deg(q, q_true) < 0.5


def test_pure_rotation_follows_the_analytic_attitude() -> None:
    rate, n = 200.0, 800
    w = np.array([0.3, -0.5, 1.2])  # rad/s, body frame, constant
    q0 = quat.from_rotvec([0.2, 0.1, 0.5])
    t = np.arange(n) / rate
    q_true = quat.mul(q0, quat.from_rotvec(w[None, :] * (t[:, None] + 1.0 / rate)))
    q_true = np.concatenate([q0[None], q_true[:-1]])
    acc = quat.rotate_inv(q_true, np.array([0.0, 0.0, G]))
    mag = quat.rotate_inv(q_true, M_WORLD)
    gyr = np.tile(w, (n, 1))
    q = OrientationFilter().run(gyr, acc, mag, rate)
    err = np.degrees(quat.angle_between(q, q_true))
    assert err.max() < 0.5


def test_gyro_bias_is_estimated_at_rest() -> None:
    bias = np.array([0.01, -0.02, 0.015])
    gyr, acc, mag, rate = _static(quat.from_rotvec([0.3, 0.0, 1.0]), 3000, bias=bias)
    f = OrientationFilter()
    f.run(gyr, acc, mag, rate)
    assert np.allclose(f.bias, bias, atol=1e-3)
    assert f.state.at_rest


def test_heading_survives_and_recovers_from_a_magnetic_disturbance() -> None:
    q_true = quat.from_axis_angle([0, 0, 1], 0.7)
    rate = 100.0
    gyr, acc, mag, _ = _static(q_true, 6000, rate=rate)
    bad = slice(1500, 3000)  # 15 s next to a magnet: field doubled and turned
    mag[bad] = mag[bad] * 1.8 + np.array([30.0, -20.0, 10.0])
    q = OrientationFilter().run(gyr, acc, mag, rate)
    head_err = np.degrees(np.abs(np.angle(np.exp(1j * (quat.yaw(q) - 0.7)))))
    assert head_err[bad].max() < 2.0  # rejected: the gyro carries the heading
    assert head_err[-500:].max() < 0.5  # and it is still right afterwards


def test_heading_comes_back_after_a_long_disturbance_while_turning() -> None:
    # 20 s of garbage field while the sensor turns 90 deg about up with a biased z gyro:
    # afterwards the heading error must shrink back once the clean field returns.
    rate, n = 100.0, 7000
    t = np.arange(n) / rate
    yaw = np.where(t < 20, 0.0, np.where(t < 30, (t - 20) / 10 * math.pi / 2, math.pi / 2))
    q_true = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw)
    rate_z = np.gradient(yaw, 1 / rate)
    gyr = np.stack([np.zeros(n), np.zeros(n), rate_z + 0.01], 1)  # 0.6 dps uncalibrated bias
    acc = quat.rotate_inv(q_true, np.array([0.0, 0.0, G]))
    mag = quat.rotate_inv(q_true, M_WORLD)
    mag[1000:3000] = np.array([80.0, -30.0, 20.0])
    q = OrientationFilter().run(gyr, acc, mag, rate)
    err = np.degrees(np.abs(np.angle(np.exp(1j * (quat.yaw(q) - yaw)))))
    assert err[-100:].max() < 1.0


def test_magnetometer_never_tilts() -> None:
    # No accelerometer information after initialisation; a field whose heading disagrees by 30 deg
    # pulls the heading but must leave the inclination alone.
    n, rate = 2000, 100.0
    gyr, acc, _, _ = _static(quat.IDENTITY, n, rate=rate)
    acc[1:] = np.nan
    mag = np.tile(quat.rotate_inv(quat.from_axis_angle([0, 0, 1], -0.5), M_WORLD), (n, 1))
    mag[0] = M_WORLD
    q = OrientationFilter().run(gyr, acc, mag, rate)
    up = quat.rotate(q[-1], [0, 0, 1])
    assert math.degrees(math.acos(min(1.0, up[2]))) < 0.2
    assert abs(float(quat.yaw(q[-1])) + 0.5) < 0.05  # the field says the sensor faces -0.5 rad


def test_bad_inputs_raise() -> None:
    f = OrientationFilter()
    with pytest.raises(OrientationError):
        f.update([0, 0, 0], [0, 0, 9.81], None, 0.0)
    with pytest.raises(OrientationError):
        f.run(np.zeros((5, 3)), np.zeros((4, 3)), None, 100.0)
    with pytest.raises(OrientationError):
        FilterParams(acc_noise=-1.0)


def test_update_and_run_agree_and_6d_works() -> None:
    gyr, acc, mag, rate = _static(quat.from_rotvec([0.1, 0.2, 0.3]), 100)
    a = OrientationFilter().run(gyr, acc, None, rate)
    f = OrientationFilter()
    for i in range(100):
        b = f.update(gyr[i], acc[i], None, 1 / rate)
    assert np.allclose(a[-1], b)


def test_broad_metric_splits_heading_and_inclination() -> None:
    gt = np.tile(quat.from_rotvec([0.2, -0.1, 0.4]), (3, 1))
    est = quat.mul(quat.from_axis_angle([0, 0, 1], math.radians(10)), gt)
    tot, head, inc = error_angles(est, gt)
    assert np.allclose(np.degrees(tot), 10) and np.allclose(np.degrees(head), 10)
    assert np.allclose(inc, 0, atol=1e-7)
    est = quat.mul(quat.from_axis_angle([1, 0, 0], math.radians(5)), gt)
    r = broad_rmse(est, gt, np.ones(3, bool))
    assert abs(r.inclination - 5) < 1e-6 and r.heading < 1e-6


def test_mag_calibration_recovers_hard_and_soft_iron() -> None:
    rng = np.random.default_rng(3)
    dirs = rng.normal(size=(500, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    true = 48.0 * dirs
    soft = np.array([[1.1, 0.05, 0.0], [0.05, 0.9, 0.02], [0.0, 0.02, 1.0]])
    off = np.array([12.0, -7.0, 3.0])
    raw = true @ np.linalg.inv(soft).T + off + rng.normal(0, 0.1, (500, 3))
    cal = fit_mag_calibration(raw)
    assert np.allclose(cal.offset, off, atol=0.2)
    norms = np.linalg.norm(cal.apply(raw), axis=1)
    assert norms.std() / norms.mean() < 0.005


def test_n_pose_mounting_gives_identity_segments_facing_east() -> None:
    q_s = quat.from_rotvec([0.3, -1.2, 0.4])
    q_m = mounting_from_pose(q_s, 0.0)
    assert _deg(quat.mul(q_s, q_m), quat.IDENTITY) < 1e-6


def test_elbow_constraint_removes_the_third_dof_and_keeps_flexion() -> None:
    j = Joint("ua", "fa")
    q_ua = quat.from_axis_angle([0, 0, 1], 0.3)
    flex = quat.from_axis_angle([0, 1, 0], -1.0)  # elbow flexion
    wrong = quat.from_axis_angle([1, 0, 0], math.radians(8))  # a varus/valgus error
    q_fa = quat.mul(q_ua, quat.mul(flex, wrong))
    p2, c2 = constrain_pair(q_ua, q_fa, j, 1.0, 1.0, 1.0)
    d = quat.rotate(p2, [0, 1, 0]) @ quat.rotate(c2, [0, 0, 1])
    assert abs(d) < 1e-9
    rel = quat.mul(quat.conj(p2), c2)
    assert abs(math.degrees(2 * math.atan2(rel[2], rel[0])) + 57.3) < 1.0


def _constrain_pair_reference(q_p, q_c, joint, var_p, var_c, gain):
    """The elbow/hinge step in numpy and edge.quat (the formulas BodyOrientation used before it
    moved to plain floats)."""
    a = quat.rotate(q_p, np.asarray(joint.parent_axis, float))
    b = quat.rotate(q_c, np.asarray(joint.child_axis, float))
    wp = var_p / (var_p + var_c)
    n = np.cross(b, a) if joint.kind == "elbow" else np.cross(a, b)
    n = n / np.linalg.norm(n)
    if joint.kind == "elbow":
        ang = (math.asin(float(np.clip(a @ b, -1, 1))) - math.asin(joint.dot)) * gain
    else:
        ang = math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)) * gain
    qp = quat.mul(quat.from_axis_angle(n, wp * ang), q_p)
    qc = quat.mul(quat.from_axis_angle(n, -(1.0 - wp) * ang), q_c)
    return quat.normalize(qp), quat.normalize(qc)


@pytest.mark.parametrize("kind", ["elbow", "hinge"])
def test_constrain_pair_on_floats_matches_the_numpy_formulas(kind) -> None:
    rng = np.random.default_rng(11)
    j = Joint("p", "c", kind=kind, parent_axis=(0.0, 1.0, 0.0),
              child_axis=(0.0, 0.0, 1.0) if kind == "elbow" else (0.0, 1.0, 0.0), dot=0.1)
    for _ in range(200):
        q_p = quat.normalize(rng.normal(size=4))
        q_c = quat.normalize(rng.normal(size=4))
        v_p, v_c, gain = rng.uniform(0.1, 2.0), rng.uniform(0.1, 2.0), rng.uniform(0.0, 1.0)
        p1, c1 = constrain_pair(q_p, q_c, j, v_p, v_c, gain)
        p2, c2 = _constrain_pair_reference(q_p, q_c, j, v_p, v_c, gain)
        # the same formulas; only the 3-term dot products round differently (BLAS uses fused
        # multiply-add on this machine, plain floats do not)
        assert np.abs(p1 - p2).max() < 1e-13 and np.abs(c1 - c2).max() < 1e-13


def test_body_without_constraint_is_exactly_its_filters_times_the_mountings() -> None:
    from edge.types import ImuSample

    rng = np.random.default_rng(2)
    gyr, acc, mag, rate = _static(quat.from_axis_angle([0.2, 0.1, 1.0], 0.8), 300, rate=100.0)
    gyr = gyr + rng.normal(0, 0.3, gyr.shape)
    body = BodyOrientation(constrain=False)
    mounts = {s: quat.normalize(rng.normal(size=4)) for s in body.segments}
    body.mounting.update(mounts)
    ref = {s: OrientationFilter(body.filters[s].params) for s in body.segments}
    t = 1_000_000_000
    for i in range(300):
        for s in body.segments:
            t += 2_000_000
            smp = ImuSample(s, i, 0, t, t, (0, 0, 0), (0, 0, 0), (0, 0, 0), acc[i], gyr[i],
                            mag[i])
            dt = 0.002 * len(body.segments) if i else body.nominal_dt_s
            q_ref = quat.mul(ref[s].update(gyr[i], acc[i], mag[i], dt), mounts[s])
            assert np.array_equal(body.update_imu(s, smp), q_ref)
    assert np.array_equal(body.segment_quat("torso"), quat.mul(ref["torso"].quat, mounts["torso"]))


def test_body_orientation_returns_five_segments_in_order() -> None:
    body = BodyOrientation()
    gyr, acc, mag, rate = _static(quat.IDENTITY, 5)
    out = None
    for i in range(5):
        out = body.update({s: (gyr[i], acc[i], mag[i]) for s in body.segments}, 1 / rate)
    assert out is not None and out.shape == (5, 4)
    body.calibrate_n_pose(facing_rad=0.0)
    assert _deg(body.segment_quat("left_forearm"), quat.IDENTITY) < 1e-6


def test_broad_slice_regression(shared) -> None:
    from edge.orientation.metrics import load_broad

    t = load_broad(shared.path("broad", "07_undisturbed_fast_rotation_B.hdf5"))
    n = int(45 * t.rate_hz)  # 26 s rest, then 19 s of fast rotation
    q = OrientationFilter().run(t.gyr[:n], t.acc[:n], t.mag[:n], t.rate_hz)
    r = broad_rmse(q, t.opt_quat[:n], t.movement[:n])
    # measured 1.76 deg total (1.17 heading, 1.32 inclination) when this test was written
    assert r.total < 2.2
    assert r.inclination < 1.7


def test_peer_conventions_are_enu(shared) -> None:
    pytest.importorskip("ahrs")
    pytest.importorskip("vqf")
    pytest.importorskip("imufusion")
    from edge.orientation.peers import PEERS

    q_true = quat.from_axis_angle([0, 0, 1], 1.0)
    gyr, acc, mag, rate = _static(q_true, 3000, rate=100.0)
    for name, fn in PEERS.items():
        q = fn(gyr, acc, mag, rate)[-1]
        assert _deg(q, q_true) < 3.0, name


def test_no_lockout_after_a_long_disturbance_with_a_large_gyro_bias() -> None:
    # 60 s of rejected field while an uncorrected 1.1 dps bias turns the heading by ~70 deg: the
    # direction gate must not lock the clean field out forever afterwards.
    rate, n = 50.0, 6000
    q_true = quat.from_axis_angle([0, 0, 1], 0.3)
    gyr, acc, mag, _ = _static(q_true, n, rate=rate)
    f = OrientationFilter(FilterParams(rest_gyro_rps=1e-4))  # no rest detection: bias stays
    f.run(gyr[:500], acc[:500], mag[:500], rate)
    gyr = gyr + np.array([0.0, 0.0, 0.02])
    mag[500:3500] = np.array([60.0, 10.0, -5.0])
    q = f.run(gyr[500:], acc[500:], mag[500:], rate)
    err = np.degrees(np.abs(np.angle(np.exp(1j * (quat.yaw(q) - 0.3)))))
    assert err[2999] > 30.0  # it did drift while the field was rejected
    # back from ~70 deg to the lag that an unestimated 0.02 rad/s bias leaves behind a 6 s heading
    # time constant (about 0.02 * 6 rad = 7 deg, shrinking as the bias estimate adapts)
    assert err[-50:].max() < 8.0


def test_no_lockout_of_the_accelerometer_after_a_wrong_tilt() -> None:
    rate = 100.0
    gyr, acc, mag, _ = _static(quat.IDENTITY, 1500, rate=rate)
    f = OrientationFilter()
    f.run(gyr[:100], acc[:100], mag[:100], rate)
    bad = quat.from_axis_angle([1, 0, 0], math.radians(40))
    f.state = f.state._replace(q=tuple(float(v) for v in bad))  # e.g. after a gyro saturation
    q = f.run(gyr[100:], acc[100:], mag[100:], rate)
    up = quat.rotate(q[-1], [0, 0, 1])
    assert math.degrees(math.acos(min(1.0, up[2]))) < 1.0


def test_body_update_imu_uses_sample_times_and_flags() -> None:
    from edge.types import ImuSample, SampleFlags

    q_true = quat.from_axis_angle([0, 0, 1], 0.4)
    gyr, acc, mag, rate = _static(q_true, 400, rate=100.0)
    body = BodyOrientation(segments=("torso",), joints=())
    t0 = 10_000_000_000
    q = None
    for i in range(400):
        flags = int(SampleFlags.MAG_STALE) if i % 2 else 0
        if i == 200:
            flags |= int(SampleFlags.ACC_CLIPPED)
            acc[i] = [0.0, 0.0, 160.0]  # a clipped reading must not tilt the estimate
        t = t0 + i * 10_000_000
        s = ImuSample("torso", i, 0, t, t, (0, 0, 0), (0, 0, 0), (0, 0, 0), acc[i], gyr[i],
                      mag[i], flags=flags)
        q = body.update_imu("torso", s)
    assert q is not None and _deg(q, q_true) < 0.5
    # 10 ms steps were used; the clipped sample restarted the rest timer (199 steps since)
    assert abs(body.filters["torso"].state.rest_time - 1.99) < 1e-6


def test_a_start_in_motion_converges_and_keeps_the_magnetometer() -> None:
    # The first sample carries 8 m/s^2 of linear acceleration (the clip starts mid-movement): the
    # start is ~40 deg off, the filter must notice, converge, and not learn a wrong dip reference.
    rate, n = 100.0, 2000
    w = np.array([0.0, 0.2, 0.5])
    t = np.arange(n) / rate
    q_true = quat.mul(quat.from_rotvec([0.3, 0.0, 0.2]), quat.from_rotvec(w[None] * t[:, None]))
    acc = quat.rotate_inv(q_true, np.array([0.0, 0.0, G]))
    acc[:3] += np.array([8.0, 0.0, 0.0])
    mag = quat.rotate_inv(q_true, M_WORLD)
    gyr = np.tile(w, (n, 1))
    f = OrientationFilter()
    q = f.run(gyr, acc, mag, rate)
    assert _deg(q[0], q_true[0]) > 20.0
    assert np.degrees(quat.angle_between(q[-200:], q_true[-200:])).max() < 1.0
    assert f.state.mag_used and f.state.mag_ref_valid


def _translating(amp_mps2: float, shift_dps: float, rate: float = 200.0, rest_s: float = 20.0,
                 move_s: float = 60.0, seed: int = 3, m_world: np.ndarray = M_WORLD):
    """A still sensor, then horizontal back-and-forth linear acceleration (bounded velocity) at a
    fixed orientation, during which the gyro's bias differs from the one learnt at rest by
    ``shift_dps`` (what BROAD's translation trials show: ~0.05 dps between rest and motion)."""
    rng = np.random.default_rng(seed)
    n0, n1 = int(rest_s * rate), int(move_s * rate)
    tm = np.arange(n1) / rate
    q_true = quat.from_axis_angle([0.3, -0.2, 1.0], 0.7)
    f_w = np.tile([0.0, 0.0, G], (n0 + n1, 1))
    f_w[n0:, 0] += amp_mps2 * np.sin(2 * np.pi * 0.7 * tm)
    f_w[n0:, 1] += 0.7 * amp_mps2 * np.sin(2 * np.pi * 0.45 * tm + 1.0)
    acc = quat.rotate_inv(q_true, f_w) + rng.normal(0, 0.02, f_w.shape)
    mag = quat.rotate_inv(q_true, m_world) + rng.normal(0, 0.2, f_w.shape)
    gyr = np.array([0.01, -0.005, 0.008]) + rng.normal(0, 0.002, f_w.shape)
    gyr[n0:] += np.radians(shift_dps) * np.array([1.0, -0.6, 0.0])
    return gyr, acc, mag, rate, q_true, n0


def _incl_rmse_out_and_state(params: FilterParams, data) -> tuple[float, float]:
    gyr, acc, mag, rate, q_true, n0 = data
    f = OrientationFilter(params)
    out, state = [], []
    for i in range(gyr.shape[0]):
        out.append(f.update(gyr[i], acc[i], mag[i], 1.0 / rate))
        state.append(f.state.q)
    qt = np.tile(q_true, (gyr.shape[0] - n0, 1))

    def rmse(q) -> float:
        return float(np.degrees(np.sqrt(np.mean(error_angles(np.array(q)[n0:], qt)[2] ** 2))))

    return rmse(out), rmse(state)


def test_output_tilt_correction_removes_the_kalman_lag_from_a_motion_bias_shift() -> None:
    # The Kalman tilt is the low-passed gravity (tau) filtered again by the Kalman correction
    # (acc_noise / gyro_noise = 3 s), so a bias error b leaves b * (tau + 3 s) of tilt; the
    # output, turned onto its own two-stage low-pass of total lag tau, leaves b * tau.
    # Measured when written: output 0.71 deg, Kalman state 1.28 deg.
    data = _translating(amp_mps2=1.0, shift_dps=0.2)
    out, state = _incl_rmse_out_and_state(FilterParams(), data)
    assert out < 0.75 * state
    assert out < 0.9
    off, off_state = _incl_rmse_out_and_state(FilterParams(output_tilt_correction=False), data)
    assert off == pytest.approx(off_state) and off > 1.1  # without it the output is the state


@pytest.mark.parametrize(("m_world", "ratio"), [
    (M_WORLD, 0.65),  # dip -67 deg: measured 0.11 vs 0.22 deg
    (np.array([0.0, 19.0, 45.0]), 0.85),  # southern hemisphere, dip +67: 0.31 vs 0.41
    (np.array([0.0, 6.0, -58.0]), 0.5),  # dip -84 (tan 10): 0.23 vs 0.96
])
def test_mag_tilt_coupling_takes_back_the_heading_a_tilt_error_caused(m_world, ratio) -> None:
    # A motion bias shift tilts the Kalman state about a horizontal axis; the projected field then
    # reads tan(dip) times the part about north as heading. With the coupled measurement model
    # the later tilt corrections take that heading back (cross-covariance).
    gyr, acc, mag, rate, q_true, n0 = _translating(amp_mps2=1.0, shift_dps=0.2, m_world=m_world)

    def heading_rmse(params: FilterParams) -> float:
        q = OrientationFilter(params).run(gyr, acc, mag, rate)
        h = error_angles(q[n0:], np.tile(q_true, (len(q) - n0, 1)))[1]
        return float(np.degrees(np.sqrt(np.mean(h ** 2))))

    on, off = heading_rmse(FilterParams()), heading_rmse(FilterParams(mag_tilt_coupling=False))
    assert on < ratio * off


def test_coupled_heading_update_never_tilts_and_keeps_the_covariance_valid() -> None:
    from edge.orientation.kalman import NO_TILT, _heading_update

    rng = np.random.default_rng(4)
    a = rng.normal(size=(6, 6))
    P0 = a @ a.T * 1e-3 + np.eye(6) * 1e-4
    up = np.array([0.3, -0.2, 0.9])
    up /= np.linalg.norm(up)
    P = P0.reshape(-1).tolist()
    dx = [0.0] * 6
    _heading_update(P, 0.8, -2.4, 0.05, 1e-3, dx, NO_TILT, tuple(up))
    Pn = np.array(P).reshape(6, 6)
    assert dx[0] == 0.0 and dx[1] == 0.0 and dx[2] != 0.0  # no tilt, heading moves
    db = np.array(dx[3:])
    assert np.linalg.norm(np.cross(db, up)) < 1e-12 * max(1.0, np.linalg.norm(db))  # bias: up only
    assert np.allclose(Pn, Pn.T, atol=1e-15)
    assert np.allclose(Pn[:2, :2], P0[:2, :2])  # the tilt (a consider state) keeps its variance
    assert np.linalg.eigvalsh(Pn).min() > 0.0
    assert Pn[2, 2] < P0[2, 2]
    # the Joseph form for the gain used: (I - K H) P (I - K H)^T + K r K^T
    H = np.array([0.8, -2.4, 1.0, 0.0, 0.0, 0.0])
    c = P0 @ H
    s = H @ c + 1e-3
    K = np.zeros(6)
    K[2] = c[2] / s
    K[3:] = up * (up @ c[3:]) / s
    ikh = np.eye(6) - np.outer(K, H)
    assert np.allclose(Pn, ikh @ P0 @ ikh.T + 1e-3 * np.outer(K, K), atol=1e-15)


def test_output_tilt_correction_stays_small_under_strong_linear_acceleration() -> None:
    # Its price: a low-pass of lag tau rejects fast back-and-forth motion less than the Kalman
    # state's longer cascade (measured: Butterworth output 0.35 deg, two real stages 0.54 deg,
    # state 0.18 deg at 3 m/s^2, 0.7 Hz).
    out, state = _incl_rmse_out_and_state(FilterParams(), _translating(3.0, 0.0))
    assert out < 0.5
    assert state < 0.4


def test_butterworth_output_rejects_linear_acceleration_better_at_the_same_lag() -> None:
    # Same first-order lag tau, twice the s^2 coefficient: ~6 dB more attenuation of the linear
    # acceleration above the corner, the same tilt left by a bias shift (the lag).
    cascade = FilterParams(output_lp_butterworth=False)
    shaking = _translating(3.0, 0.0)
    bw, _ = _incl_rmse_out_and_state(FilterParams(), shaking)
    two, _ = _incl_rmse_out_and_state(cascade, shaking)
    assert bw < 0.75 * two
    shift = _translating(1.0, 0.2)
    bw_lag, _ = _incl_rmse_out_and_state(FilterParams(), shift)
    two_lag, _ = _incl_rmse_out_and_state(cascade, shift)
    assert bw_lag == pytest.approx(two_lag, rel=0.05)


def test_body_constraint_moves_the_kalman_state_with_the_output() -> None:
    gyr, acc, mag, rate, _, _ = _translating(1.0, 0.2, rest_s=5.0, move_s=5.0)
    assert not BodyOrientation().filters["torso"].params.output_tilt_correction
    body = BodyOrientation(constrain=False)  # the correction is on: q_out differs from q
    for i in range(gyr.shape[0]):
        body.update({s: (gyr[i], acc[i], mag[i]) for s in body.segments}, 1.0 / rate)
    f = body.filters["left_forearm"]
    assert _deg(np.asarray(f.state.q_out), np.asarray(f.state.q)) > 0.01
    turn_before = quat.mul(np.asarray(f.state.q_out), quat.conj(np.asarray(f.state.q)))
    q_new = quat.mul(quat.from_axis_angle([1.0, 0.0, 0.0], 0.2), f.quat)
    body._set_segment_quat("left_forearm", q_new)  # what the joint constraint does
    assert _deg(f.quat, q_new) < 1e-6
    turn_after = quat.mul(np.asarray(f.state.q_out), quat.conj(np.asarray(f.state.q)))
    assert _deg(turn_after, turn_before) < 1e-6


def _turning_with_hard_iron(offset, rate: float = 50.0, still_s: float = 5.0,
                            turn_s: float = 60.0, seed: int = 5):
    """Still, then turning through many directions (body rates: sums of sines), with a hard-iron
    offset on the magnetometer."""
    rng = np.random.default_rng(seed)
    n = int((still_s + turn_s) * rate)
    t = np.arange(n) / rate
    w = (t > still_s)[:, None] * np.stack(
        [1.2 * np.sin(0.31 * t) + 0.5 * np.sin(1.3 * t),
         1.0 * np.sin(0.23 * t + 1) + 0.4 * np.sin(0.9 * t),
         0.8 * np.sin(0.17 * t + 2) + 0.6 * np.sin(1.1 * t)], 1)
    q = np.empty((n, 4))
    q[0] = quat.IDENTITY
    for i in range(1, n):
        q[i] = quat.normalize(quat.mul(q[i - 1], quat.from_rotvec(w[i - 1] / rate)))
    acc = quat.rotate_inv(q, np.array([0.0, 0.0, G])) + rng.normal(0, 0.02, (n, 3))
    mag = quat.rotate_inv(q, M_WORLD) + np.asarray(offset) + rng.normal(0, 0.3, (n, 3))
    gyr = w + rng.normal(0, 0.002, (n, 3))
    return gyr, acc, mag, rate, q


def test_online_hard_iron_is_found_while_turning_and_the_heading_follows() -> None:
    off = np.array([10.0, -8.0, 5.0])
    gyr, acc, mag, rate, q = _turning_with_hard_iron(off)
    f = OrientationFilter(online_hard_iron=True)
    est = f.run(gyr, acc, mag, rate)
    assert f.hard_iron is not None and f.hard_iron.offset is not None
    assert np.linalg.norm(f.hard_iron.offset - off) < 0.5
    last = slice(-int(20 * rate), None)
    heading = np.degrees(error_angles(est[last], q[last])[1])
    plain = OrientationFilter().run(gyr, acc, mag, rate)
    heading_plain = np.degrees(error_angles(plain[last], q[last])[1])
    assert np.sqrt(np.mean(heading ** 2)) < 3.0
    assert np.sqrt(np.mean(heading_plain ** 2)) > 10.0  # the offset matters here


def test_online_hard_iron_stays_unknown_while_still_and_ignores_a_passing_magnet() -> None:
    from edge.orientation.calibration import OnlineHardIron

    rng = np.random.default_rng(2)
    still = OnlineHardIron()
    m0 = np.array([3.0, 20.0, -40.0])
    for _ in range(2000):  # a still sensor: its noise ball must not be fitted as a tiny sphere
        still.update(tuple(m0 + rng.normal(0, 0.3, 3)), 0.02)
    assert still.offset is None
    off = np.array([10.0, -8.0, 5.0])
    _, _, mag, rate, _ = _turning_with_hard_iron(off, still_s=0.0, turn_s=40.0)
    hi = OnlineHardIron()
    for m in mag[:1500]:
        hi.update(tuple(m), 1.0 / rate)
    assert hi.offset is not None
    for m in mag[1500:1750]:  # 5 s with a magnet's 30 uT added
        hi.update(tuple(m + np.array([30.0, 0.0, 0.0])), 1.0 / rate)
    assert np.linalg.norm(hi.offset - off) < 1.0
