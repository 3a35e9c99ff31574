"""Virtual ICM-20948 nodes: what a strapped-on IMU would measure, as raw int16 chip counts.

Physics, per node (segment s, sensor frame S, world ENU):

* mounting: the sensor sits at ``offset_m`` from the segment's proximal joint (root, shoulder or
  elbow), in segment axes, rotated by ``mount`` (sensor -> segment, random up to
  ``misalignment_deg``), optionally slipping slowly about the segment's long axis;
* accelerometer: specific force ``R_S^T (p_S'' - g)`` with ``g = (0, 0, -9.81)`` m/s^2, so at
  rest a z-up sensor reads about +9.81 on z (DESIGN.md); ``p_S'' = p_joint'' + R_s (a x r +
  w x (w x r))`` from the spline derivatives (w, a: segment rate and angular acceleration, body);
* gyroscope: the sensor's body-frame angular rate;
* magnetometer: the room's field (earth + furniture dipoles) at the sensor, in sensor axes, with
  hard iron (offset) and soft iron (a symmetric matrix near identity), in the accel/gyro axes
  (the AK09916's own axis flip is the fake chip's business).

Errors (ICM-20948 datasheet DS-000189 values as given in the issue: accel noise 230 ug/sqrt(Hz),
offset up to +-25 mg; gyro noise 0.015 dps/sqrt(Hz), offset up to +-5 dps; AK09916 0.15 uT/LSB):
white noise with a ~120 Hz noise bandwidth (the DLPF setting, an assumption), constant offsets
drawn per node, a slow gyro bias random walk, small scale errors, int16 quantisation at the
configured full scales with clipping flags, the magnetometer sampled at its own 100 Hz rate (the
AK09916's fastest continuous mode) and held in between (MAG_STALE), a temperature that warms up
towards body heat, and each node's own sample clock (offset and drift in ppm).

Not simulated: cross-axis sensitivity, the DLPF's phase lag, vibration rectification, the FIFO.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from drivers.sim.room import Room
from drivers.sim.trajectory import BodyTrajectory
from edge import quat
from edge.types import GRAVITY_MPS2, SEGMENTS, ImuScales, RawImuBlock, SampleFlags

F64 = NDArray[np.float64]
STANDARD_G = 9.80665  # the chip's "g" (LSB/g sensitivities)
MAG_UT_PER_LSB = 0.15  # AK09916 sensitivity
MAG_RANGE_UT = 4912.0  # AK09916 measurement range (HOFL beyond)

#: which model point each segment's sensor offset is measured from
PROXIMAL = {"torso": "root", "left_upper_arm": "left_shoulder", "left_forearm": "left_elbow",
            "right_upper_arm": "right_shoulder", "right_forearm": "right_elbow"}


@dataclass(frozen=True)
class ImuParams:
    """Chip configuration and error magnitudes (per-node values are drawn from these)."""

    odr_hz: float = 225.0
    acc_fs_g: float = 8.0
    gyro_fs_dps: float = 2000.0
    acc_noise_ug_rthz: float = 230.0
    gyro_noise_dps_rthz: float = 0.015
    noise_bandwidth_hz: float = 120.0
    acc_offset_mg: float = 25.0
    gyro_offset_dps: float = 5.0
    gyro_bias_walk_dps_rts: float = 0.005  # random walk of the gyro bias, dps/sqrt(s)
    acc_scale_error: float = 0.005
    gyro_scale_error: float = 0.01
    mag_noise_ut: float = 0.3
    mag_hard_iron_ut: float = 15.0
    mag_soft_iron: float = 0.04
    mag_odr_hz: float = 100.0  # 0: a fresh magnetometer value with every sample
    misalignment_deg: float = 20.0
    slip_deg: float = 0.0  # amplitude of slow strap slip about the segment's long axis
    clock_ppm: float = 50.0  # each node's crystal error is uniform in +-clock_ppm
    noise: bool = True  # False: perfect sensors (still quantised), for tests and debugging

    def scales(self) -> ImuScales:
        """The LSB-to-SI scales a node with this configuration announces."""
        acc_lsb_per_g = 32768.0 / self.acc_fs_g
        gyro_lsb_per_dps = {250.0: 131.0, 500.0: 65.5, 1000.0: 32.8, 2000.0: 16.4}.get(
            self.gyro_fs_dps, 32768.0 / self.gyro_fs_dps)  # datasheet sensitivities
        return ImuScales(chip="ICM-20948", acc_fs_g=self.acc_fs_g, gyro_fs_dps=self.gyro_fs_dps,
                         acc_mps2_per_lsb=STANDARD_G / acc_lsb_per_g,
                         gyro_rps_per_lsb=float(np.radians(1.0 / gyro_lsb_per_dps)),
                         mag_ut_per_lsb=MAG_UT_PER_LSB, odr_hz=self.odr_hz)


@dataclass(frozen=True)
class NodeTruth:
    """The hidden per-node values drawn from the seed (what a calibration would try to find)."""

    segment: str
    offset_m: tuple[float, float, float]  # sensor position from the proximal joint, segment axes
    mount_quat: tuple[float, float, float, float]  # sensor -> segment (v_seg = q v_sensor q*)
    acc_offset_mps2: tuple[float, float, float]
    gyro_offset_rps: tuple[float, float, float]
    acc_scale: tuple[float, float, float]
    gyro_scale: tuple[float, float, float]
    hard_iron_ut: tuple[float, float, float]
    soft_iron: tuple[tuple[float, float, float], ...]
    clock_ppm: float
    clock_phase_s: float
    slip_freq_hz: float
    slip_phase: float


def default_offset(segment: str, upper_arm_m: float, forearm_m: float,
                   torso_m: float) -> tuple[float, float, float]:
    """Where a strap puts the node: sternum; lateral mid upper arm; dorsal forearm by the wrist."""
    if segment == "torso":
        return (0.11, 0.0, 0.75 * torso_m)
    side = 1.0 if segment.startswith("left") else -1.0
    if segment.endswith("upper_arm"):
        return (0.0, side * 0.05, -0.5 * upper_arm_m)
    return (0.0, side * 0.035, -0.8 * forearm_m)


def _t3(v: F64) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def draw_node(rng: np.random.Generator, segment: str, p: ImuParams,
              offset_m: tuple[float, float, float]) -> NodeTruth:
    """Draw one node's hidden errors from ``p``."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.radians(p.misalignment_deg) * rng.uniform(0.0, 1.0)
    mount = quat.canonical(quat.from_axis_angle(axis, ang))
    a = rng.uniform(-1, 1, 3) * p.acc_offset_mg * 1e-3 * STANDARD_G
    g = np.radians(rng.uniform(-1, 1, 3) * p.gyro_offset_dps)
    sa = 1.0 + rng.uniform(-1, 1, 3) * p.acc_scale_error
    sg = 1.0 + rng.uniform(-1, 1, 3) * p.gyro_scale_error
    hi = rng.uniform(-1, 1, 3) * p.mag_hard_iron_ut
    m = rng.uniform(-1, 1, (3, 3)) * p.mag_soft_iron
    si = np.eye(3) + 0.5 * (m + m.T)
    return NodeTruth(
        segment=segment, offset_m=offset_m, mount_quat=tuple(float(x) for x in mount),  # type: ignore[arg-type]
        acc_offset_mps2=_t3(a), gyro_offset_rps=_t3(g), acc_scale=_t3(sa),
        gyro_scale=_t3(sg), hard_iron_ut=_t3(hi),
        soft_iron=tuple(_t3(r) for r in si),
        clock_ppm=float(rng.uniform(-1, 1) * p.clock_ppm),
        clock_phase_s=float(rng.uniform(0, 1) / p.odr_hz),
        slip_freq_hz=float(rng.uniform(0.01, 0.04)), slip_phase=float(rng.uniform(0, 2 * np.pi)),
    )


def sample_times_ns(node: NodeTruth, p: ImuParams, duration_s: float) -> NDArray[np.int64]:
    """True measurement times of a node's samples: uniform on its own (drifting) crystal."""
    period = 1.0 / (p.odr_hz * (1.0 + node.clock_ppm * 1e-6))
    n = int(np.floor((duration_s - node.clock_phase_s) / period)) + 1
    return np.round((node.clock_phase_s + np.arange(n) * period) * 1e9).astype(np.int64)


@dataclass(frozen=True)
class ImuTruth:
    """Noise-free values at a node's sample times (sensor frame unless named)."""

    t_ns: NDArray[np.int64]
    sensor_quat: F64  # (N, 4) sensor -> world
    seg_quat: F64  # (N, 4) segment -> world
    sensor_pos_m: F64  # (N, 3) world
    acc_mps2: F64  # specific force, sensor frame
    gyro_rps: F64
    mag_ut: F64  # field at the sensor, sensor frame, before hard/soft iron


def _slip(node: NodeTruth, p: ImuParams, t: F64) -> tuple[F64, F64]:
    """Slip angle (rad) about the segment z axis and its rate (rad/s)."""
    if p.slip_deg <= 0:
        z = np.zeros_like(t)
        return z, z
    w = 2 * np.pi * node.slip_freq_hz
    amp = np.radians(p.slip_deg)
    return amp * np.sin(w * t + node.slip_phase) - amp * np.sin(node.slip_phase), \
        amp * w * np.cos(w * t + node.slip_phase)


def true_motion(traj: BodyTrajectory, room: Room, node: NodeTruth, p: ImuParams,
                t_ns: NDArray[np.int64]) -> ImuTruth:
    """Exact (noise-free, unquantised) sensor readings and poses at times ``t_ns``."""
    si = SEGMENTS.index(node.segment)
    t = t_ns.astype(np.float64) * 1e-9
    rot = traj.seg_rotation(si, t)
    w_b = traj.seg_rate(si, t, 1)
    a_b = traj.seg_rate(si, t, 2)
    r = np.asarray(node.offset_m)
    joint = PROXIMAL[node.segment]
    p_j = traj.point(joint, t)
    acc_j = traj.point(joint, t, 2)
    # p_S'' = p_j'' + R (a x r + w x (w x r)): rigid-body acceleration of the mounting point
    lever_b = np.cross(a_b, r) + np.cross(w_b, np.cross(w_b, r))
    acc_s_world = acc_j + rot.apply(lever_b)
    pos = p_j + rot.apply(r)
    theta, theta_dot = _slip(node, p, t)
    q_mount = np.asarray(node.mount_quat)
    q_slip = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), theta)
    q_seg = rot.as_quat()[:, [3, 0, 1, 2]]
    q_seg = quat.canonical(q_seg)
    q_sensor = quat.canonical(quat.mul(quat.mul(q_seg, q_slip), q_mount))
    # w_S = M^T (Rz(theta)^T w_seg + theta' z)   (derivation in drivers/sim/README.md)
    w_in_slip = quat.rotate_inv(q_slip, w_b)
    w_in_slip[:, 2] += theta_dot
    gyro = quat.rotate_inv(q_mount, w_in_slip)
    f_world = acc_s_world - np.array([0.0, 0.0, -GRAVITY_MPS2])
    acc = quat.rotate_inv(q_sensor, f_world)
    mag = quat.rotate_inv(q_sensor, room.field_ut(pos))
    return ImuTruth(t_ns=t_ns, sensor_quat=q_sensor, seg_quat=q_seg, sensor_pos_m=pos,
                    acc_mps2=acc, gyro_rps=gyro, mag_ut=mag)


def measure(truth: ImuTruth, node: NodeTruth, p: ImuParams,
            rng: np.random.Generator) -> RawImuBlock:
    """Add the chip's errors to ``truth`` and quantise to int16 counts (RawImuBlock)."""
    sc = p.scales()
    n = truth.t_ns.shape[0]
    t = truth.t_ns.astype(np.float64) * 1e-9
    dt = 1.0 / p.odr_hz
    acc = truth.acc_mps2.copy()
    gyro = truth.gyro_rps.copy()
    mag = truth.mag_ut.copy()
    temp = 24.0 + 8.0 * (1.0 - np.exp(-t / 600.0))  # warming up on the body
    if p.noise:
        sig_a = p.acc_noise_ug_rthz * 1e-6 * STANDARD_G * np.sqrt(p.noise_bandwidth_hz)
        sig_g = np.radians(p.gyro_noise_dps_rthz) * np.sqrt(p.noise_bandwidth_hz)
        walk = np.cumsum(rng.normal(size=(n, 3)), axis=0) * np.radians(
            p.gyro_bias_walk_dps_rts) * np.sqrt(dt)
        acc = acc * np.asarray(node.acc_scale) + np.asarray(node.acc_offset_mps2) \
            + rng.normal(size=(n, 3)) * sig_a
        gyro = gyro * np.asarray(node.gyro_scale) + np.asarray(node.gyro_offset_rps) + walk \
            + rng.normal(size=(n, 3)) * sig_g
        mag = mag @ np.asarray(node.soft_iron).T + np.asarray(node.hard_iron_ut) \
            + rng.normal(size=(n, 3)) * p.mag_noise_ut
        temp = temp + rng.normal(size=n) * 0.05
    flags = np.zeros(n, dtype=np.uint8)
    if p.mag_odr_hz > 0:
        # the AK09916 measures on its own clock; the node re-sends the latest value
        k = np.floor(t * p.mag_odr_hz).astype(np.int64)
        first = np.searchsorted(k, k, side="left")
        mag = mag[first]
        stale = np.zeros(n, dtype=bool)
        stale[1:] = k[1:] == k[:-1]
        flags[stale] |= np.uint8(SampleFlags.MAG_STALE)

    def q16(x: F64, lsb: float) -> tuple[NDArray[np.int16], NDArray[np.bool_]]:
        c = np.round(x / lsb)
        clipped = np.any((c > 32767) | (c < -32768), axis=1)
        return np.clip(c, -32768, 32767).astype(np.int16), clipped

    a16, ac = q16(acc, sc.acc_mps2_per_lsb)
    g16, gc = q16(gyro, sc.gyro_rps_per_lsb)
    over = np.any(np.abs(mag) > MAG_RANGE_UT, axis=1)
    m16, _ = q16(np.clip(mag, -MAG_RANGE_UT, MAG_RANGE_UT), sc.mag_ut_per_lsb)
    flags[ac] |= np.uint8(SampleFlags.ACC_CLIPPED)
    flags[gc] |= np.uint8(SampleFlags.GYRO_CLIPPED)
    flags[over] |= np.uint8(SampleFlags.MAG_OVERFLOW)
    return RawImuBlock(t_true_ns=truth.t_ns.copy(), acc=a16, gyro=g16, mag=m16, temp_c=temp,
                       flags=flags)


def rotation_of(q: F64) -> Rotation:
    """scipy Rotation from scalar-first quaternions."""
    return Rotation.from_quat(np.asarray(q)[..., [1, 2, 3, 0]])
