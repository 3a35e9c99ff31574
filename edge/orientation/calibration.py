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


@dataclass(frozen=True, slots=True)
class HardIronParams:
    """Settings of :class:`OnlineHardIron` (uT, s).

    - ``forget_s`` 120 s: the estimator's memory. Long enough to average over a few minutes of
      everyday arm motion (the offset is observable only as the sensor turns), short enough to
      follow a changed offset (a battery swapped, a strap buckle moved) within minutes.
    - ``noise_ut`` 0.5 uT: the spread of a calibrated field's norm over a session: the AK09916's
      noise (~0.3 uT rms at 0.15 uT/LSB, as in the simulated chip) plus indoor field
      inhomogeneity over a limb's reach. It scales the residual of ``|m|^2``: 2 |m| noise.
    - ``accept_sd_ut`` 1.0 uT: the estimate is handed out once its standard deviation is below
      this (1 uT of offset in a 49 uT field turns the heading by at most ~3 deg where the
      horizontal field is 20 uT; an estimate that is not yet that good is not used).
    - ``outlier_sigmas`` 5: a sample whose ``|m|^2`` residual is larger is a disturbance (a magnet
      passing, a steel table) and is skipped once the estimate is trusted; if the samples keep
      disagreeing for ``outlier_timeout_s`` 10 s (a new field, or a new offset) they are accepted
      again, so a changed situation cannot lock the estimator out.
    - ``field_min_ut``/``field_max_ut`` 20/70 uT: the fitted sphere's radius must be a
      geomagnetic field (22-67 uT at the Earth's surface, IGRF). Without this a still sensor's
      noise ball fits a tiny sphere centred on its reading, confidently and wrongly.
    """

    forget_s: float = 120.0
    noise_ut: float = 0.5
    accept_sd_ut: float = 1.0
    outlier_sigmas: float = 5.0
    outlier_timeout_s: float = 10.0
    field_min_ut: float = 20.0
    field_max_ut: float = 70.0

    def __post_init__(self) -> None:
        for name in ("forget_s", "noise_ut", "accept_sd_ut", "outlier_sigmas",
                     "outlier_timeout_s", "field_min_ut", "field_max_ut"):
            v = getattr(self, name)
            if not (v > 0.0 and np.isfinite(v)):
                raise CalibrationError(f"HardIronParams.{name} must be positive, got {v!r}")


#: the initial RLS covariance (offset axes, then k), in units of the residual's variance
_P0 = (1e6, 1e6, 1e6, 1e14)


class OnlineHardIron:
    """Hard-iron offset estimated while the sensor is used (recursive least squares).

    A magnetometer with offset ``b`` in a homogeneous field of norm ``R`` reads ``m`` with
    ``|m - b| = R``, i.e. ``|m|^2 = 2 m . b + k`` with ``k = R^2 - |b|^2``: linear in ``(b, k)``.
    Recursive least squares with exponential forgetting (memory ``forget_s``) estimates them from
    every new sample; the offset is observable only once the sensor has turned through several
    directions, which the estimate's own covariance tells (``offset_sd_ut``). ``offset`` is None
    until that is below ``accept_sd_ut``. Soft iron is not estimated (fit it once with
    :func:`fit_mag_calibration` and give its matrix to the filter: this then refines the offset
    on the calibrated stream). Repeated (held, stale) samples are skipped. Plain floats: a few
    microseconds per sample.
    """

    def __init__(self, params: HardIronParams | None = None) -> None:
        self.params = params if params is not None else HardIronParams()
        self.reset()

    def reset(self) -> None:
        self._theta = [0.0, 0.0, 0.0, 0.0]
        # An uninformative start, in units of the |m|^2 residual's variance: the prior must not
        # pin k (= R^2 - |b|^2, ~2500 uT^2), or a sensor that has not turned would get its offset
        # from the prior on k instead of staying unknown.
        self._P = [_P0[i] if i == j else 0.0 for i in range(4) for j in range(4)]
        self._last: tuple[float, float, float] | None = None
        self._age = 0.0
        self._reject_time = 0.0
        self._trusted = False
        self._norm = 50.0  # the samples' norm (uT), low-passed
        self.samples_used = 0

    @property
    def field_ut(self) -> float:
        """The fitted field norm R (uT), NaN before any sample."""
        r2 = self._theta[3] + sum(b * b for b in self._theta[:3])
        return float(np.sqrt(r2)) if r2 > 0.0 and self.samples_used else float("nan")

    @property
    def offset_sd_ut(self) -> float:
        """Standard deviation (uT) of the offset estimate's worst axis."""
        sig_y = 2.0 * self._norm * self.params.noise_ut  # of |m|^2, at the samples' norm
        return float(sig_y * np.sqrt(max(self._P[0], self._P[5], self._P[10])))

    @property
    def offset(self) -> F64 | None:
        """The offset (uT, sensor axes) to subtract, or None while it is not yet trusted."""
        return np.array(self._theta[:3]) if self._trusted else None

    def update(self, m: tuple[float, float, float], dt_s: float) -> None:
        """Feed one magnetometer sample (uT) taken ``dt_s`` after the previous call."""
        self._age += dt_s
        mx, my, mz = m
        if not (np.isfinite(mx) and np.isfinite(my) and np.isfinite(mz)) or m == self._last:
            return
        self._last = (mx, my, mz)
        p = self.params
        P = self._P
        # forgetting, unless the sensor has not turned for so long that the covariance is back at
        # its uninformative start (windup: it would grow without bound while the sensor is still)
        lam = (float(np.exp(-self._age / p.forget_s)) if max(P[0], P[5], P[10]) < _P0[0]
               else 1.0)
        phi = (2.0 * mx, 2.0 * my, 2.0 * mz, 1.0)
        y = mx * mx + my * my + mz * mz
        self._norm += 0.01 * (float(np.sqrt(y)) - self._norm)
        th = self._theta
        e = y - (phi[0] * th[0] + phi[1] * th[1] + phi[2] * th[2] + th[3])
        if self._trusted:
            sig_y = 2.0 * np.sqrt(y) * p.noise_ut
            if abs(e) > p.outlier_sigmas * sig_y:
                self._reject_time += dt_s
                if self._reject_time < p.outlier_timeout_s:
                    return
            else:
                self._reject_time = 0.0
        self._age = 0.0
        Pphi = [P[4 * i] * phi[0] + P[4 * i + 1] * phi[1] + P[4 * i + 2] * phi[2] + P[4 * i + 3]
                for i in range(4)]
        s = lam + phi[0] * Pphi[0] + phi[1] * Pphi[1] + phi[2] * Pphi[2] + Pphi[3]
        k = [v / s for v in Pphi]
        for i in range(4):
            th[i] += k[i] * e
        inv_lam = 1.0 / lam
        self._P = [(P[4 * i + j] - k[i] * Pphi[j]) * inv_lam for i in range(4) for j in range(4)]
        self.samples_used += 1
        if self.samples_used > 20:
            self._trusted = (self.offset_sd_ut < p.accept_sd_ut
                             and p.field_min_ut < self.field_ut < p.field_max_ut)
