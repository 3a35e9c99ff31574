"""Five-segment body orientation: per-IMU filters, sensor-to-segment calibration, joint constraints.

Segment frames follow ``edge.types``: at the N-pose all segment frames are parallel to the torso
frame (x forward, y left, z up), so with the sensor-to-segment mounting ``q_m`` measured there
(:func:`edge.orientation.calibration.mounting_from_pose`) ``q_segment = q_sensor * q_m``.

Geometrical information (the paper fuses it into the filter): the elbow has 2 degrees of freedom,
flexion about the upper arm's y axis and pronation about the forearm's long (z) axis, with a fixed
carrying angle. So the forearm's long axis keeps a fixed angle to the upper arm's flexion axis:
``(R_ua e_y) . (R_fa e_z) = sin(carrying angle)`` (0 in our frames, which are parallel at the
N-pose). After every filter update the violation of that one scalar constraint is removed by a
small rotation of both segments about the common normal, split by their attitude variances (the
less certain segment moves more) and applied with a gain (a soft constraint), and written back
into both filters so they keep the constrained attitude. A 1-DOF hinge (``Joint(kind="hinge")``,
the same axis in both segments) removes two components the same way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edge import quat
from edge.orientation.calibration import facing_yaw, mounting_from_pose
from edge.orientation.kalman import FilterParams, OrientationError, OrientationFilter
from edge.types import SEGMENTS, ImuSample, SampleFlags

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Joint:
    """A joint constraint between a parent and a child segment (axes in the segment frames).

    ``kind="elbow"``: 2 DOF, ``(R_p parent_axis) . (R_c child_axis) = dot``.
    ``kind="hinge"``: 1 DOF, ``R_p parent_axis = R_c child_axis``.
    ``tau_s`` is the time constant with which a violation is removed (soft constraint).
    """

    parent: str
    child: str
    kind: str = "elbow"
    parent_axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    child_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    dot: float = 0.0
    tau_s: float = 0.2

    def __post_init__(self) -> None:
        if self.kind not in ("elbow", "hinge"):
            raise OrientationError(f"Joint.kind must be 'elbow' or 'hinge', got {self.kind!r}")
        if not self.tau_s > 0.0:
            raise OrientationError(f"Joint.tau_s must be > 0, got {self.tau_s!r}")


#: The two elbows of the kinefuse body model (carrying angle folded into the N-pose frames).
ARM_JOINTS: tuple[Joint, ...] = (
    Joint("left_upper_arm", "left_forearm"),
    Joint("right_upper_arm", "right_forearm"),
)


def _axis_angle_quat(axis: F64, ang: float) -> F64:
    h = 0.5 * ang
    return np.array([math.cos(h), *(math.sin(h) * axis)])


def constrain_pair(q_parent: F64, q_child: F64, joint: Joint, var_parent: float,
                   var_child: float, gain: float) -> tuple[F64, F64]:
    """Move two segment orientations (world, scalar first) towards satisfying ``joint``.

    ``gain`` in [0, 1] is the fraction of the violation removed now; the parent takes the share
    ``var_parent / (var_parent + var_child)`` of it. Returns the new (q_parent, q_child).
    """
    a = quat.rotate(q_parent, np.asarray(joint.parent_axis, dtype=float))
    b = quat.rotate(q_child, np.asarray(joint.child_axis, dtype=float))
    tot = var_parent + var_child
    wp = 0.5 if tot <= 0.0 else var_parent / tot
    if joint.kind == "elbow":
        d = float(np.clip(a @ b, -1.0, 1.0))
        n = np.cross(b, a)
        nn = float(np.linalg.norm(n))
        if nn < 1e-9:
            return q_parent, q_child
        n /= nn
        delta = (math.asin(d) - math.asin(max(-1.0, min(1.0, joint.dot)))) * gain
        # rotating b about n = b x a by +e raises a.b; rotating a by +e lowers it
        qp = quat.mul(_axis_angle_quat(n, wp * delta), q_parent)
        qc = quat.mul(_axis_angle_quat(n, -(1.0 - wp) * delta), q_child)
    else:
        n = np.cross(a, b)  # rotating a about a x b moves it towards b
        nn = float(np.linalg.norm(n))
        if nn < 1e-12:
            return q_parent, q_child
        ang = math.atan2(nn, float(a @ b)) * gain
        n /= nn
        qp = quat.mul(_axis_angle_quat(n, wp * ang), q_parent)
        qc = quat.mul(_axis_angle_quat(n, -(1.0 - wp) * ang), q_child)
    return quat.normalize(qp), quat.normalize(qc)


class BodyOrientation:
    """The five nodes' filters, their sensor-to-segment mountings and the joint constraints.

    ``update_imu(segment, ImuSample)`` takes one node's sample (its own time step from
    ``t_sample_ns``, clip/stale flags honoured). ``update(samples, dt_s)`` takes
    ``{segment: (gyro_rps, acc_mps2, mag_ut or None)}`` for any subset of the segments (nodes
    arrive asynchronously) and returns the five segment orientations (``edge.types.SEGMENTS``
    order, (5, 4), segment -> ENU, scalar first). Before
    :meth:`calibrate_n_pose` the mounting is the identity (segment = sensor).
    """

    def __init__(self, params: FilterParams | None = None, segments: tuple[str, ...] = SEGMENTS,
                 joints: tuple[Joint, ...] = ARM_JOINTS, constrain: bool = True,
                 mag_calibration: Mapping[str, tuple[ArrayLike, ArrayLike]] | None = None,
                 nominal_dt_s: float = 1.0 / 225.0) -> None:
        self.segments = tuple(segments)
        cal = dict(mag_calibration or {})
        if constrain:
            # The joint constraints were designed and measured on the Kalman state; with the
            # output tilt correction on top they lost accuracy (ring rigid chain, elbow form:
            # 5.13 -> 5.41 deg; simulated wash_self left elbow angle 0.63 -> 0.99 deg), so a
            # constrained body runs its filters without it until the two are designed together.
            params = replace(params if params is not None else FilterParams(),
                             output_tilt_correction=False)
        self.filters = {s: OrientationFilter(params, *(cal[s] if s in cal else (None, None)))
                        for s in self.segments}
        self.mounting = {s: quat.IDENTITY.copy() for s in self.segments}
        for j in joints:
            if j.parent not in self.filters or j.child not in self.filters:
                raise OrientationError(f"joint {j.parent}->{j.child}: unknown segment "
                                       f"(segments: {', '.join(self.segments)})")
        self.joints = tuple(joints)
        self.constrain = constrain
        self.nominal_dt_s = nominal_dt_s
        self._last_t_ns: dict[str, int] = {}

    def segment_quat(self, name: str) -> F64:
        return quat.mul(self.filters[name].quat, self.mounting[name])

    def _set_segment_quat(self, name: str, q_seg: F64) -> None:
        f = self.filters[name]
        q_s = quat.canonical(quat.normalize(quat.mul(q_seg, quat.conj(self.mounting[name]))))
        # The filter's output (``f.quat``) is its Kalman state turned by the output tilt
        # correction c (world frame, q_out = c q): the new state is the new output less c.
        c = quat.mul(np.asarray(f.state.q_out), quat.conj(np.asarray(f.state.q)))
        q_k = quat.canonical(quat.normalize(quat.mul(quat.conj(c), q_s)))
        w, x, y, z = (float(v) for v in q_s)
        kw, kx, ky, kz = (float(v) for v in q_k)
        f.state = f.state._replace(q=(kw, kx, ky, kz), q_out=(w, x, y, z))

    def _var(self, name: str) -> float:
        P = self.filters[name].state.P
        return float(P[0] + P[7] + P[14])

    def calibrate_n_pose(self, facing_rad: float | None = None,
                         torso_forward_axis: ArrayLike = (0.0, 0.0, 1.0)) -> dict[str, F64]:
        """Sensor-to-segment mountings from the current (static N-pose) filter orientations.

        The facing direction defaults to the torso sensor's ``torso_forward_axis`` projected on
        the horizontal. Returns and stores ``{segment: q_m}``.
        """
        if facing_rad is None:
            if "torso" not in self.filters:
                raise OrientationError("no torso segment: give facing_rad explicitly")
            facing_rad = facing_yaw(self.filters["torso"].quat, torso_forward_axis)
        for s in self.segments:
            self.mounting[s] = mounting_from_pose(self.filters[s].quat, facing_rad)
        return dict(self.mounting)

    def update_imu(self, segment: str, sample: ImuSample) -> F64:
        """Feed one node's :class:`edge.types.ImuSample`; returns that segment's orientation (4,).

        The step is the time since this node's previous sample (``t_sample_ns``), or
        ``nominal_dt_s`` for its first one or after a time step backwards or a gap over 1 s. Clipped
        axes are not trusted: a clipped accelerometer or a stale/overflowed magnetometer sample is
        skipped, a clipped gyro turns into uncertainty (NaN gyro, see ``kalman.step``).
        """
        last = self._last_t_ns.get(segment)
        dt = self.nominal_dt_s
        if last is not None and 0 < sample.t_sample_ns - last < 1_000_000_000:
            dt = (sample.t_sample_ns - last) * 1e-9
        self._last_t_ns[segment] = sample.t_sample_ns
        nan3 = (float("nan"),) * 3
        flags = SampleFlags(sample.flags)
        gyro: ArrayLike = nan3 if SampleFlags.GYRO_CLIPPED in flags else sample.gyro_rps
        acc: ArrayLike = nan3 if SampleFlags.ACC_CLIPPED in flags else sample.acc_mps2
        mag: ArrayLike | None = sample.mag_ut
        if flags & (SampleFlags.MAG_OVERFLOW | SampleFlags.MAG_STALE):
            mag = None
        out = self.update({segment: (gyro, acc, mag)}, dt)
        return out[self.segments.index(segment)]

    def update(self, samples: Mapping[str, tuple[ArrayLike, ArrayLike, ArrayLike | None]],
               dt_s: float) -> F64:
        """Feed one sample per listed segment; returns (len(segments), 4) segment orientations."""
        for name, (g, a, m) in samples.items():
            if name not in self.filters:
                raise OrientationError(f"unknown segment {name!r} "
                                       f"(segments: {', '.join(self.segments)})")
            self.filters[name].update(g, a, m, dt_s)
        if self.constrain:
            for j in self.joints:
                if j.parent in samples or j.child in samples:
                    gain = min(1.0, dt_s / j.tau_s)
                    qp, qc = constrain_pair(self.segment_quat(j.parent),
                                            self.segment_quat(j.child), j,
                                            self._var(j.parent), self._var(j.child), gain)
                    self._set_segment_quat(j.parent, qp)
                    self._set_segment_quat(j.child, qc)
        return np.stack([self.segment_quat(s) for s in self.segments])
