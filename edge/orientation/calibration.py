"""Magnetometer hard/soft-iron calibration and sensor-to-segment calibration.

Magnetometer: a rigidly mounted magnetometer rotated through many orientations in a homogeneous
field measures ``m_raw = A^-1 m_true + offset`` (hard iron: ``offset``; soft iron and scale: ``A``),
so its samples lie on an ellipsoid. :func:`fit_mag_calibration` fits that ellipsoid by linear least
squares and returns ``offset`` and the symmetric ``matrix`` with ``m_cal = matrix (m_raw - offset)``
on a sphere of the mean field norm.

Sensor to segment: at the reference pose (N-pose, see ``edge.types``) every segment frame equals
``Rz(facing)``; with the sensor's orientation ``q_s`` measured there, the mounting rotation
``q_m`` (segment -> sensor frame) satisfies ``q_seg = q_s * q_m``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edge import quat

F64 = NDArray[np.float64]


class CalibrationError(ValueError):
    """The recording cannot support the requested calibration (too few or degenerate samples)."""


@dataclass(frozen=True)
class MagCalibration:
    """``m_cal = matrix @ (m_raw - offset)``; ``field_norm``: the sphere radius (input units)."""

    offset: F64
    matrix: F64
    field_norm: float
    residual_rms: float

    def apply(self, mag: ArrayLike) -> F64:
        m = np.asarray(mag, dtype=np.float64)
        return (m - self.offset) @ self.matrix.T


def fit_mag_calibration(mag: ArrayLike, min_samples: int = 50) -> MagCalibration:
    """Fit an ellipsoid ``(m - o)^T W (m - o) = 1`` to raw magnetometer samples (N, 3).

    Raises CalibrationError when there are fewer than ``min_samples`` finite samples or the
    orientations do not span the ellipsoid (the fitted quadric is not positive definite).
    """
    m = np.asarray(mag, dtype=np.float64)
    if m.ndim != 2 or m.shape[1] != 3:
        raise CalibrationError(f"mag must be (N, 3), got {m.shape}")
    m = m[np.all(np.isfinite(m), axis=1)]
    if m.shape[0] < min_samples:
        raise CalibrationError(f"need at least {min_samples} finite samples, got {m.shape[0]}")
    x, y, z = m.T
    # a x^2 + b y^2 + c z^2 + 2d xy + 2e xz + 2f yz + 2g x + 2h y + 2i z = 1
    D = np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z], 1)
    sol, *_ = np.linalg.lstsq(D, np.ones(m.shape[0]), rcond=None)
    a, b, c, d, e, f, g, h, i = sol
    Q = np.array([[a, d, e], [d, b, f], [e, f, c]])
    try:
        offset = -np.linalg.solve(Q, np.array([g, h, i]))
    except np.linalg.LinAlgError as exc:
        raise CalibrationError("degenerate magnetometer data (rotate the sensor more)") from exc
    k = 1.0 + offset @ Q @ offset
    W = Q / k
    evals, evecs = np.linalg.eigh(W)
    if np.any(evals <= 0.0):
        raise CalibrationError("magnetometer samples do not span an ellipsoid "
                               "(rotate the sensor through more orientations)")
    sqrt_w = evecs @ np.diag(np.sqrt(evals)) @ evecs.T  # maps the ellipsoid onto the unit sphere
    # keep the field's scale: the geometric mean of the semi-axes
    radius = float(np.exp(np.mean(np.log(1.0 / np.sqrt(evals)))))
    matrix = sqrt_w * radius
    cal = (m - offset) @ matrix.T
    res = float(np.sqrt(np.mean((np.linalg.norm(cal, axis=1) - radius) ** 2)))
    return MagCalibration(offset=offset, matrix=matrix, field_norm=radius, residual_rms=res)


def facing_yaw(q_torso_sensor: ArrayLike,
               forward_axis_sensor: ArrayLike = (0.0, 0.0, 1.0)) -> float:
    """Heading (rad, ENU, from east counter-clockwise) the subject faces, from the torso sensor.

    ``forward_axis_sensor`` is the sensor axis that points out of the chest (a node strapped flat
    on the sternum: its +z). Raises CalibrationError if that axis is close to vertical.
    """
    f = quat.rotate(quat.as_quat(q_torso_sensor), np.asarray(forward_axis_sensor, dtype=float))
    h = float(np.hypot(f[0], f[1]))
    if h < 0.3 * float(np.linalg.norm(f)):
        raise CalibrationError("the torso sensor's forward axis is nearly vertical at the "
                               "reference pose; give the facing direction explicitly")
    return float(np.arctan2(f[1], f[0]))


def mounting_from_pose(q_sensor: ArrayLike, facing_rad: float) -> F64:
    """Mounting rotation ``q_m`` (segment -> sensor) from the sensor orientation at the N-pose.

    At the N-pose the segment's orientation is ``Rz(facing)``, so ``q_m = q_s^-1 * Rz(facing)``
    and afterwards ``q_segment = q_sensor * q_m``.
    """
    qz = quat.from_axis_angle([0.0, 0.0, 1.0], facing_rad)
    return quat.canonical(quat.mul(quat.conj(quat.as_quat(q_sensor)), qz))


def average_quaternion(qs: ArrayLike, weights: ArrayLike | None = None) -> F64:
    """Chordal mean of unit quaternions (N, 4): the principal eigenvector of sum w q q^T."""
    q = np.asarray(qs, dtype=np.float64)
    q = q[np.all(np.isfinite(q), axis=1)]
    if q.shape[0] == 0:
        raise CalibrationError("no finite quaternions to average")
    w = np.ones(q.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    M = (q * w[:, None]).T @ q
    _, v = np.linalg.eigh(M)
    return quat.canonical(v[:, -1])
