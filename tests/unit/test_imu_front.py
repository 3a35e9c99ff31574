"""The fusion's IMU stage: independent filters or BodyOrientation (elbow constraint)."""

import numpy as np
import pytest

from edge import quat
from edge.fusion.imu_front import ImuFront, offline_orientations
from edge.skeleton import Mounting
from edge.types import SEGMENTS


@pytest.fixture(scope="module")
def rig():
    sim = pytest.importorskip("drivers.sim.rig", reason="the simulated rig is needed")
    return sim.Rig.from_scenario("drivers/sim/scenarios/short_test.toml")


def _violation(q):
    """|(R_ua e_y) . (R_fa e_z)| per side: 0 when the elbow is a 2-DOF joint (edge.orientation)."""
    out = []
    for ua, fa in ((1, 2), (3, 4)):
        a = quat.rotate(q[..., ua, :], np.array([0.0, 1.0, 0.0]))
        b = quat.rotate(q[..., fa, :], np.array([0.0, 0.0, 1.0]))
        out.append(np.abs(np.sum(a * b, axis=-1)))
    return np.stack(out, axis=-1)


def _elbow_error_deg(q, qt):
    rel = quat.mul(quat.conj(q[:, 1::2]), q[:, 2::2])
    relt = quat.mul(quat.conj(qt[:, 1::2]), qt[:, 2::2])
    return np.degrees(quat.angle(quat.mul(rel, quat.conj(relt))))


def test_offline_body_stage_keeps_the_elbow_a_2dof_joint_and_is_closer_to_the_truth(rig):
    tru = rig.truth
    n = 60  # 2.4 s of frames
    t = np.asarray(tru["t_stamp_ns"], dtype=np.int64)[:n]
    m = Mounting(np.asarray(tru["mount_quat"], dtype=np.float64))
    q0, s0 = offline_orientations(rig.imu_blocks(), rig.imu_scales, t, m, body=False)
    q1, s1 = offline_orientations(rig.imu_blocks(), rig.imu_scales, t, m, body=True)
    assert q1.shape == (n, 5, 4) and np.allclose(m.segment_orientations(s1), q1, atol=1e-9)
    v0, v1 = _violation(q0)[20:], _violation(q1)[20:]
    assert v1.mean() < 0.5 * v0.mean()
    qt = np.asarray(tru["seg_quat"])[:n]
    assert _elbow_error_deg(q1, qt)[20:].mean() < _elbow_error_deg(q0, qt)[20:].mean() - 3.0


def test_live_front_with_the_body_stage_constrains_the_elbows(rig):
    tru = rig.truth
    m = Mounting(np.asarray(tru["mount_quat"], dtype=np.float64))
    stop = int(2.0e9)
    samples = sorted((s for seg in SEGMENTS for s in rig.imu_samples(seg, transport_ns=0)
                      if s.t_sample_ns < stop), key=lambda s: s.t_sample_ns)
    live = {False: ImuFront(m, body=False), True: ImuFront(m, body=True)}
    viol = {False: [], True: []}
    for k, s in enumerate(samples):
        for body, f in live.items():
            f.push(s)
            if k > len(samples) // 2 and k % 25 == 0:
                viol[body].append(_violation(f.orientations_at(s.t_sample_ns)))
    assert np.mean(viol[True]) < 0.5 * np.mean(viol[False])


def test_a_magnetometer_calibration_removes_the_hard_iron_heading_error(rig):
    from edge.fusion.evaluate import scenario_inputs

    qt = np.asarray(rig.truth["seg_quat"])[:60]
    raw = scenario_inputs(rig, 60)["q"]
    cal = scenario_inputs(rig, 60, mag_calibration=True)["q"]
    err = {k: np.degrees(quat.angle(quat.mul(v, quat.conj(qt))))[20:].mean(axis=0)
           for k, v in (("raw", raw), ("cal", cal))}
    # the rig's nodes carry tens of uT of hard iron: uncalibrated, headings are tens of degrees off
    assert err["raw"].max() > 30.0
    assert err["cal"].mean() < 0.5 * err["raw"].mean()
