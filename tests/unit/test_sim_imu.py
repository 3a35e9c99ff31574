"""Virtual IMU physics and chip errors (drivers/sim/imu.py, rig.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.sim import imu, motion, scenario
from drivers.sim.rig import Rig
from drivers.sim.room import Dipole, Room
from drivers.sim.trajectory import BodyTrajectory, Placement
from edge import quat
from edge.types import GRAVITY_MPS2, SEGMENTS, SampleFlags, SubjectMeasurements

SCEN = Path(__file__).resolve().parents[2] / "drivers" / "sim" / "scenarios" / "short_test.toml"
QUIET = imu.ImuParams(noise=False, mag_odr_hz=0.0, misalignment_deg=0.0)


def _static_body(tilt: Rotation) -> motion.MocapBody:
    n = 200
    pts = np.tile(np.linspace(0.0, 1.5, len(motion.POINTS) * 3).reshape(1, -1, 3), (n, 1, 1))
    rot = np.tile(tilt.as_matrix()[None, None], (n, 5, 1, 1))
    sub = SubjectMeasurements(0.36, 0.28, 0.25, 0.45)
    return motion.MocapBody("static", np.arange(n) / 100.0, pts, rot, sub)


def _node(seg: str, p: imu.ImuParams, seed: int = 3) -> imu.NodeTruth:
    return imu.draw_node(np.random.default_rng(seed), seg, p, (0.02, 0.05, -0.12))


def test_accelerometer_at_rest_reads_gravity() -> None:
    tilt = Rotation.from_euler("xyz", [20, -35, 110], degrees=True)
    traj = BodyTrajectory(_static_body(tilt), Placement(1.0, 2.0, 40.0))
    for p in (QUIET, imu.ImuParams()):
        node = _node("left_forearm", p)
        t = imu.sample_times_ns(node, p, 1.5)
        tr = imu.true_motion(traj, Room(), node, p, t)
        # exact physics: the specific force is +g along world up, seen in the sensor frame
        up_in_sensor = quat.rotate_inv(tr.sensor_quat, [0.0, 0.0, GRAVITY_MPS2])
        assert np.allclose(tr.acc_mps2, up_in_sensor, atol=1e-9)
        assert np.allclose(np.linalg.norm(tr.acc_mps2, axis=1), GRAVITY_MPS2)
        assert np.allclose(tr.gyro_rps, 0.0, atol=1e-12)
        blk = imu.measure(tr, node, p, np.random.default_rng(0))
        acc = blk.acc.astype(float) * p.scales().acc_mps2_per_lsb
        err = np.abs(acc.mean(axis=0) - up_in_sensor[0])
        # quantisation only, or within the datasheet offset (25 mg) and scale error per axis
        bound = 0.0013 if not p.noise else 25e-3 * 9.80665 + 0.005 * GRAVITY_MPS2 + 0.01
        assert np.all(err < bound), err
        gyro = blk.gyro.astype(float) * p.scales().gyro_rps_per_lsb
        assert np.all(np.abs(gyro.mean(axis=0)) < (np.radians(5.2) if p.noise else 1e-3))
        if p.noise:  # white noise near the datasheet density x sqrt(bandwidth)
            sd = acc.std(axis=0)
            expect = 230e-6 * 9.80665 * np.sqrt(p.noise_bandwidth_hz)
            assert np.all((0.7 * expect < sd) & (sd < 1.3 * expect)), (sd, expect)


@pytest.mark.parametrize("slip_deg", [0.0, 8.0])
def test_integrated_gyro_follows_true_orientation(slip_deg: float) -> None:
    rig = Rig.from_scenario(SCEN)
    p = dataclasses.replace(QUIET, slip_deg=slip_deg, misalignment_deg=20.0)
    for seg in ("torso", "right_forearm"):
        node = imu.draw_node(np.random.default_rng(4), seg, p, rig.nodes[seg].offset_m)
        node = dataclasses.replace(node, slip_freq_hz=0.5)  # fast slip: its rate must show
        t = imu.sample_times_ns(node, p, rig.duration_s)
        tr = imu.true_motion(rig.trajectory, rig.room, node, p, t)
        blk = imu.measure(tr, node, p, np.random.default_rng(0))
        # the sensor orientation is the segment's, slipped and misaligned
        mis = quat.angle_between(tr.sensor_quat, tr.seg_quat)
        assert np.degrees(mis.max()) < 20.0 + slip_deg * 2 + 1e-6
        if slip_deg:
            assert np.ptp(np.degrees(mis)) > 1.0
        for gyro in (tr.gyro_rps, blk.gyro * p.scales().gyro_rps_per_lsb):
            q = tr.sensor_quat[0]
            dt = np.diff(t) * 1e-9
            worst = 0.0
            for k in range(len(dt)):
                w = 0.5 * (gyro[k] + gyro[k + 1])  # body-frame rate: q <- q * exp(w dt)
                q = quat.normalize(quat.mul(q, quat.from_rotvec(w * dt[k])))
                worst = max(worst, float(quat.angle_between(q, tr.sensor_quat[k + 1])))
            assert np.degrees(worst) < 0.5, (seg, np.degrees(worst))
        assert np.degrees(np.abs(tr.gyro_rps).max()) > 30  # it did move


def test_magnetometer_norm_is_the_field_norm_away_from_disturbances() -> None:
    rig = Rig.from_scenario(SCEN)
    far = Room(furniture=(), extra_dipoles=(Dipole((50.0, 50.0, 0.0), (0.0, 0.0, 5.0)),))
    node = rig.nodes["left_upper_arm"]
    t = imu.sample_times_ns(node, QUIET, 2.0)
    tr = imu.true_motion(rig.trajectory, far, node, QUIET, t)
    assert np.allclose(np.linalg.norm(tr.mag_ut, axis=1), 49.0, atol=1e-3)
    # the sensor-frame field is the earth field rotated into the sensor frame
    world = quat.rotate(tr.sensor_quat, tr.mag_ut)
    assert np.allclose(world, far.earth_ut, atol=1e-3)
    quiet = dataclasses.replace(node, hard_iron_ut=(0.0, 0.0, 0.0),
                                soft_iron=((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)))
    blk = imu.measure(tr, quiet, QUIET, np.random.default_rng(0))
    m = blk.mag * QUIET.scales().mag_ut_per_lsb
    assert np.allclose(np.linalg.norm(m, axis=1), 49.0, atol=0.15)
    # near the steel bed of the scenario the field is disturbed
    assert rig.room.disturbance_ut(np.array([[4.0, 1.2, 0.75]]))[0] > 5.0


def test_clipping_sets_flags_and_saturates() -> None:
    sc = scenario.load(SCEN)
    punch = SCEN.parents[1] / "data" / "cmu_02_05_punch_strike.bvh.gz"
    sc = sc.replace(imu=dataclasses.replace(sc.imu, gyro_fs_dps=250.0, acc_fs_g=2.0),
                    motion=scenario.MotionSpec(file=str(punch)), duration_s=None)
    blk = Rig.from_scenario(sc).imu_blocks()["right_forearm"]
    clipped = (blk.flags & SampleFlags.GYRO_CLIPPED) != 0
    assert clipped.any()
    assert np.all(np.abs(blk.gyro[clipped].astype(int)).max(axis=1) >= 32767)
    assert np.all(np.abs(blk.gyro[~clipped].astype(int)).max(axis=1) < 32767)


def test_mag_held_between_its_own_samples() -> None:
    blk = Rig.from_scenario(SCEN).imu_blocks()["torso"]
    stale = (blk.flags & SampleFlags.MAG_STALE) != 0
    assert 0.5 < stale.mean() < 0.6  # 100 Hz magnetometer in a 225 Hz stream
    assert np.all(blk.mag[1:][stale[1:]] == blk.mag[:-1][stale[1:]])


def test_same_seed_same_output_and_seed_changes_it() -> None:
    a = Rig.from_scenario(SCEN).imu_blocks()
    b = Rig.from_scenario(SCEN).imu_blocks()
    c = Rig.from_scenario(SCEN, seed=99).imu_blocks()
    for s in SEGMENTS:
        for f in ("t_true_ns", "acc", "gyro", "mag", "flags"):
            assert np.array_equal(getattr(a[s], f), getattr(b[s], f))
        assert not np.array_equal(a[s].gyro, c[s].gyro)
        assert a[s].acc.dtype == np.int16 and a[s].flags.dtype == np.uint8


def test_node_clocks_differ_and_rate_is_225_hz() -> None:
    rig = Rig.from_scenario(SCEN)
    blocks = rig.imu_blocks()
    periods = [np.median(np.diff(b.t_true_ns)) for b in blocks.values()]
    assert all(abs(p - 1e9 / 225) < 1e9 / 225 * 1e-4 for p in periods)
    assert len({int(b.t_true_ns[0]) for b in blocks.values()}) == 5
    dev = rig.device_time_us("torso", blocks["torso"].t_true_ns)
    d = np.diff(dev)
    assert np.all((d >= 4443) & (d <= 4446))  # exactly 1/225 s on the node's own clock


def test_bad_scenario_key_is_named() -> None:
    with pytest.raises(scenario.ScenarioError, match="hfov"):
        scenario.from_dict({"name": "x", "motion": {"file": "a.bvh"},
                            "camera": {"hfov": 80}})


def test_specific_force_is_the_mount_point_acceleration_minus_gravity() -> None:
    rig = Rig.from_scenario(SCEN)
    for seg in ("left_forearm", "torso"):
        node = rig.nodes[seg]
        t = imu.sample_times_ns(node, QUIET, rig.duration_s)
        tr = imu.true_motion(rig.trajectory, rig.room, node, QUIET, t)
        dt = np.diff(t) * 1e-9
        p = tr.sensor_pos_m
        a_fd = 2 * ((p[2:] - p[1:-1]) / dt[1:, None] - (p[1:-1] - p[:-2]) / dt[:-1, None]) / (
            dt[1:, None] + dt[:-1, None])
        f = quat.rotate_inv(tr.sensor_quat[1:-1], a_fd + np.array([0.0, 0.0, GRAVITY_MPS2]))
        err = np.abs(f - tr.acc_mps2[1:-1])
        assert np.percentile(err, 99) < 0.05 and err.max() < 0.5, (seg, err.max())
        # and the mounting point really is off the joint: the lever arm matters
        assert np.linalg.norm(node.offset_m) > 0.03
