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

Cost: the per-sample path (filter step, constraint, segment orientation) runs on plain Python
floats (numpy's per-call overhead on (4,) arrays cost ~10x the arithmetic): ``update_imu`` about
23 us per sample unconstrained and 36 us with the elbow constraint on the simulated rig, against
110 and 380 us before (``kinefuse bench orientation``: ``body_us_per_sample``). Results are
bit-identical without the constraint; with it the two 3-term reductions of the constraint (a dot
product and a vector norm) round without the fused multiply-add that numpy's BLAS uses on this
machine, so segment quaternions differ by at most 3.3e-15 over the four simulated scenarios
(bit-identical again when those two are computed with numpy; the plain-float rounding is the same
on every board, BLAS's is not).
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


Q4 = tuple[float, float, float, float]
V3 = tuple[float, float, float]

# Plain-float quaternion maths for the per-sample path: numpy's per-call overhead on (4,) arrays
# made BodyOrientation cost ~250-380 us per sample (profiled: edge.quat.mul's moveaxis/stack).
# The formulas and their order of operations are those of edge.quat (mul, rotate, normalize,
# canonical), so they round identically; see BodyOrientation for the two that do not.


def _qmul(a: Q4, b: Q4) -> Q4:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def _rotate(q: Q4, v: V3) -> V3:
    """``q v q*`` as edge.quat.rotate: ``t = 2 u x v``, ``v + w t + u x t``."""
    w, x, y, z = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))


def _normalize(q: Q4) -> Q4:
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n == 0.0:
        raise OrientationError("cannot normalise a zero quaternion")
    return (w / n, x / n, y / n, z / n)


def _canonical(q: Q4) -> Q4:
    return (-q[0], -q[1], -q[2], -q[3]) if q[0] < 0 else q


def _conj(q: Q4) -> Q4:
    return (q[0], -q[1], -q[2], -q[3])


def _floats4(q: ArrayLike) -> Q4:
    """A quaternion as four Python floats (our own float tuples pass through)."""
    if type(q) is tuple and len(q) == 4:
        return q  # type: ignore[return-value]
    w, x, y, z = np.asarray(q, dtype=np.float64).reshape(4).tolist()
    return (w, x, y, z)


def _axis_angle(n: V3, ang: float) -> Q4:
    h = 0.5 * ang
    sh = math.sin(h)
    return (math.cos(h), sh * n[0], sh * n[1], sh * n[2])


def _constrain(q_parent: Q4, q_child: Q4, joint: Joint, var_parent: float, var_child: float,
               gain: float) -> tuple[Q4, Q4]:
    """:func:`constrain_pair` on plain floats (what :class:`BodyOrientation` runs per sample)."""
    pa, ca = joint.parent_axis, joint.child_axis
    a = _rotate(q_parent, (float(pa[0]), float(pa[1]), float(pa[2])))
    b = _rotate(q_child, (float(ca[0]), float(ca[1]), float(ca[2])))
    tot = var_parent + var_child
    wp = 0.5 if tot <= 0.0 else var_parent / tot
    ab = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    if joint.kind == "elbow":
        d = min(1.0, max(-1.0, ab))
        nx, ny, nz = b[1] * a[2] - b[2] * a[1], b[2] * a[0] - b[0] * a[2], b[0] * a[1] - b[1] * a[0]
        nn = math.sqrt(nx * nx + ny * ny + nz * nz)
        if nn < 1e-9:
            return q_parent, q_child
        delta = (math.asin(d) - math.asin(max(-1.0, min(1.0, joint.dot)))) * gain
        # rotating b about n = b x a by +e raises a.b; rotating a by +e lowers it
        n = (nx / nn, ny / nn, nz / nn)
        qp = _qmul(_axis_angle(n, wp * delta), q_parent)
        qc = _qmul(_axis_angle(n, -(1.0 - wp) * delta), q_child)
    else:
        # rotating a about a x b moves it towards b
        nx, ny, nz = a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]
        nn = math.sqrt(nx * nx + ny * ny + nz * nz)
        if nn < 1e-12:
            return q_parent, q_child
        ang = math.atan2(nn, ab) * gain
        n = (nx / nn, ny / nn, nz / nn)
        qp = _qmul(_axis_angle(n, wp * ang), q_parent)
        qc = _qmul(_axis_angle(n, -(1.0 - wp) * ang), q_child)
    return _normalize(qp), _normalize(qc)


def constrain_pair(q_parent: F64, q_child: F64, joint: Joint, var_parent: float,
                   var_child: float, gain: float) -> tuple[F64, F64]:
    """Move two segment orientations (world, scalar first) towards satisfying ``joint``.

    ``gain`` in [0, 1] is the fraction of the violation removed now; the parent takes the share
    ``var_parent / (var_parent + var_child)`` of it. Returns the new (q_parent, q_child).
    """
    qp, qc = _constrain(_floats4(q_parent), _floats4(q_child), joint, float(var_parent),
                        float(var_child), float(gain))
    return np.array(qp), np.array(qc)


_GYRO_CLIPPED = int(SampleFlags.GYRO_CLIPPED)
_ACC_CLIPPED = int(SampleFlags.ACC_CLIPPED)
_MAG_SKIP = int(SampleFlags.MAG_OVERFLOW | SampleFlags.MAG_STALE)
_NAN3 = (float("nan"),) * 3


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
        return np.array(self._segment_q(name))

    def _segment_q(self, name: str) -> Q4:
        return _qmul(self.filters[name].state.q_out, _floats4(self.mounting[name]))

    def _set_segment_quat(self, name: str, q_seg: ArrayLike) -> None:
        f = self.filters[name]
        q_s = _canonical(_normalize(_qmul(_floats4(q_seg), _conj(_floats4(self.mounting[name])))))
        # The filter's output (``f.quat``) is its Kalman state turned by the output tilt
        # correction c (world frame, q_out = c q): the new state is the new output less c.
        st = f.state
        c = _qmul(st.q_out, _conj(st.q))
        q_k = _canonical(_normalize(_qmul(_conj(c), q_s)))
        f.state = st._replace(q=q_k, q_out=q_s)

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
        t = sample.t_sample_ns
        if last is not None and 0 < t - last < 1_000_000_000:
            dt = (t - last) * 1e-9
        self._last_t_ns[segment] = t
        fl = int(sample.flags)
        gyro: ArrayLike = _NAN3 if fl & _GYRO_CLIPPED else sample.gyro_rps
        acc: ArrayLike = _NAN3 if fl & _ACC_CLIPPED else sample.acc_mps2
        mag: ArrayLike | None = None if fl & _MAG_SKIP else sample.mag_ut
        f = self.filters.get(segment)
        if f is None:
            raise OrientationError(f"unknown segment {segment!r} "
                                   f"(segments: {', '.join(self.segments)})")
        f.advance(gyro, acc, mag, dt)
        if self.constrain:
            self._constrain_joints((segment,), dt)
        return np.array(self._segment_q(segment))

    def update(self, samples: Mapping[str, tuple[ArrayLike, ArrayLike, ArrayLike | None]],
               dt_s: float) -> F64:
        """Feed one sample per listed segment; returns (len(segments), 4) segment orientations."""
        for name, (g, a, m) in samples.items():
            f = self.filters.get(name)
            if f is None:
                raise OrientationError(f"unknown segment {name!r} "
                                       f"(segments: {', '.join(self.segments)})")
            f.advance(g, a, m, dt_s)
        if self.constrain:
            self._constrain_joints(samples, dt_s)
        return np.array([self._segment_q(s) for s in self.segments])

    def _constrain_joints(self, updated: Mapping[str, object] | tuple[str, ...],
                          dt_s: float) -> None:
        """The joint constraints touching the just-updated segments, in joint order."""
        for j in self.joints:
            if j.parent in updated or j.child in updated:
                gain = min(1.0, dt_s / j.tau_s)
                qp, qc = _constrain(self._segment_q(j.parent), self._segment_q(j.child), j,
                                    self._var(j.parent), self._var(j.child), gain)
                self._set_segment_quat(j.parent, qp)
                self._set_segment_quat(j.child, qc)
