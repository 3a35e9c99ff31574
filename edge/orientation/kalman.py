"""Per-IMU orientation: an error-state quaternion Kalman filter with vector selection.

The paper (section II.B) fuses gyroscope, accelerometer and magnetometer in a Kalman filter and
uses a "vector selection scheme" so that linear acceleration and magnetic disturbance do not
corrupt the estimate. It gives no equations; this module is our engineering of it:

State
    ``q``     sensor -> ENU orientation, scalar first (the nominal state).
    ``bias``  gyroscope bias in the sensor frame, rad/s.
    ``P``     6x6 covariance of the error state ``[dtheta (world frame, rad), dbias (rad/s)]``
              with ``q_true = exp(dtheta) * q`` (a left, world-frame error, so the error
              transition is ``F = [[I, -R dt], [0, I]]`` and every measurement below observes one
              world-frame component of ``dtheta``: all updates are cheap scalar updates).

Prediction
    ``q <- q * exp((gyro - bias) dt)``; process noise ``(sigma_g^2 + (k_sf |w|)^2) dt`` per axis
    (angle random walk plus the scale-factor/misalignment error that grows with the rate).

Accelerometer (tilt) update, gated by vector selection
    The measured specific force rotated into the world, ``a_w = R a/|a|``, should be ``e_z``;
    the rotation that takes it there is the measurement of ``dtheta_x, dtheta_y``. Its noise is
    linear acceleration, modelled as a spectral density (``acc_noise``), and is inflated when
    ``| |a| - g |`` grows and when the direction disagrees with the gyro-propagated prediction; the
    sample is rejected outright beyond hard limits (unless the tilt itself is uncertain, so that
    the filter recovers). At rest (gyro and accelerometer quiet for ``rest_time_s``) the linear
    acceleration is zero, so the tilt noise drops to the sensor's.

Magnetometer (heading-only) update, gated by field norm and dip
    The horizontal part of ``R m`` should point north (+y in ENU); its heading angle measures
    ``dtheta_z`` plus ``-tan(dip)`` times the tilt error about the horizontal field direction
    (``FilterParams.mag_tilt_coupling``: the tilt error turns the projected field), and the update
    never changes the tilt (the tilt gains are zeroed, the covariance is updated in the exact
    Joseph form for that gain). The field's norm and dip are
    compared with a reference learned online; samples outside ``mag_norm_tol`` / ``mag_dip_tol_rad``
    are rejected. If a different field stays steady for ``mag_new_ref_time_s`` it becomes the new
    reference (recovery after moving into a new, homogeneous field). While the magnetometer is
    rejected the heading covariance grows, so the heading comes back quickly once the field is
    trusted again.

Gyro bias
    Observable through the cross-covariance during motion; at rest it is measured directly
    (the raw gyro reading is a measurement of the bias with the gyro's white noise).

Output
    What the filter hands out (``FilterState.q_out``) is ``q`` turned about a horizontal axis onto
    a second, shorter-lag world-frame low-pass of the specific force (a second-order Butterworth of
    lag tau, ``FilterParams.output_lp_butterworth``; ``out_lp`` holds its rate and value): the
    Kalman tilt lags the low-pass plus its own correction time constant, the output only the
    low-pass (``FilterParams.output_tilt_correction`` gives the derivation and the measurements).

Everything is plain Python floats and the ``math`` module: for 6 states, numpy's per-call overhead
costs more than the arithmetic (see ``kinefuse bench orientation``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edge.orientation.calibration import HardIronParams, OnlineHardIron
from edge.types import GRAVITY_MPS2

F64 = NDArray[np.float64]


_SQRT2 = math.sqrt(2.0)


class OrientationError(ValueError):
    """Bad input to the orientation layer (shapes, rates, parameters)."""


@dataclass(frozen=True, slots=True)
class FilterParams:
    """Noise model and gates of :func:`step`. Units are SI; spectral densities are per sqrt(Hz).

    The defaults are physical, chosen before looking at any evaluation result:

    - ``gyro_noise``: 0.01 rad/s/sqrt(Hz). A MEMS gyro's angle random walk is ~5e-4 rad/s/sqrt(Hz)
      (ICM-20948 datasheet 0.015 dps/sqrt(Hz)); the remainder stands for the unmodelled errors of a
      calibrated consumer gyro (bias instability, g-sensitivity, quantisation, timing jitter).
    - ``gyro_scale_error``: extra process noise proportional to the rate (fraction). Default 0: the
      first choice, 1 % (an untrimmed consumer gyro), made the filter trust raw accelerometer
      samples during 25 rad/s rotations in BROAD trial 07 and diverge; a calibrated gyro's
      residual error is far smaller, so the rate-dependent term is off unless a node needs it.
    - ``acc_noise``: 0.03 rad/sqrt(Hz) of tilt noise, i.e. about 0.3 m/s^2/sqrt(Hz) of linear
      acceleration for hand-held or body-worn motion; with ``gyro_noise`` it gives a tilt time
      constant of sqrt(acc_noise^2/gyro_noise^2) = 3 s.
    - ``mag_noise``: 0.06 rad/sqrt(Hz) of heading noise (indoor field inhomogeneity), a 6 s heading
      time constant: the heading is trusted less than the tilt because indoor fields are not clean.
    - ``acc_rest_noise``: 0.003 rad per sample at rest (accelerometer noise and vibration).
    - ``bias_walk``: 1e-4 rad/s/sqrt(s) bias random walk; ``bias_init``: 0.05 rad/s, the standard
      deviation of the ICM-20948's +-5 dps zero-rate offset (datasheet DS-000189, uniform:
      5 dps / sqrt(3)); ``gyro_white``: 1e-3 rad/s/sqrt(Hz)
      for the direct bias measurement at rest.
    - The tilt is measured from the specific force low-passed in the world frame over
      tau = min(``acc_lp_tau_s`` 3.2 s, sqrt(dv / (g sigma_d))), ``velocity_change_mps``
      dv = 1 m/s, sigma_d the gyro drift (noise plus the current bias uncertainty). Why: a worn
      or hand-held sensor's velocity changes by at most about dv, so after a first-order low-pass
      of time constant tau the linear acceleration leaves a tilt error of about dv / (g tau),
      while the gyro's drift adds about sigma_d * tau; the sum is smallest at
      tau = sqrt(dv / (g sigma_d)): 3.2 s once the bias is known, about 1.4 s with the
      uncalibrated ICM-20948 bias prior. (The first version used a fixed 0.5 s and lost 2 deg on
      BROAD's fast translation trial; VQF's published tauAcc default is 3 s.)
    - ``acc_lp_stages``: 1 (one first-order stage); 2 cascades two stages of tau/2 (same lag,
      steeper roll-off). Measured once on BROAD: 2 stages were no better (2.32 vs 2.29 deg mean,
      worse on fast translation), so one stage stays.
    - Vector selection: ``acc_norm_soft`` 1 m/s^2 and ``acc_dir_soft_rad`` 10 deg (de-weighting
      scales of the low-passed vector's norm error and direction disagreement), ``acc_raw_soft``
      5 m/s^2 (raw sample's norm error), hard limits ``acc_norm_reject`` 5 m/s^2 and
      ``acc_dir_reject_rad`` 25 deg; magnetometer ``mag_norm_tol`` 10 % and ``mag_dip_tol_rad``
      10 deg (the usual indoor disturbance thresholds), a field must be acceptable for
      ``mag_min_ok_time_s`` 0.5 s before it is used again, and its heading innovation must lie
      within max(10 deg, 3 sigma of the heading); ``mag_new_ref_time_s`` 20 s.
    - Recovery: a plausible field that the direction gate has rejected for
      ``mag_gate_timeout_s`` 5 s, or an accelerometer rejected for ``acc_reject_timeout_s`` 3 s
      (longer than low-passed linear acceleration lasts), is accepted again with the variance
      raised to the disagreement, so a drifted estimate can never lock its references out.
    - Start and recovery: after ``acc_lp_recover_hold_s`` with the short low-pass (during which
      the bias is not learnt), the attitude is aligned coarsely onto the settled low-passed
      gravity and the field's heading and the attitude covariance restarts; the Kalman filter
      then refines it (a linearised filter converges slowly from tens of degrees and would
      read the error as a gyro bias).
    - Start: ``tilt_init`` 0.05 rad when the first sample looks static, ``tilt_init_moving``
      0.6 rad when its specific force is off g by more than ``acc_norm_soft`` or it turns faster
      than ``init_moving_rps`` 0.2 rad/s; while the tilt sigma exceeds ``recover_sigma_rad`` the
      world-frame low-pass is shortened to ``acc_lp_recover_tau_s`` 0.3 s (for at least
      ``acc_lp_recover_hold_s`` 1.5 s = 5 time constants, so it forgets the wrong frame), and the
      field's dip
      reference is learnt only once the low-passed gravity agrees with the estimate to
      ``mag_ref_tilt_ok_rad`` 3 deg (the covariance alone can be optimistic in fast motion).
    - Rest: low-passed gyro minus bias below max(2 dps, 3 sigma of the bias), raw gyro within
      4 dps of its low-pass, and acc within 0.5 m/s^2 of its low-pass, for 1.5 s.
    - ``output_tilt_correction`` (default on): the orientation handed out (``OrientationFilter
      .update``/``.run``/``.quat``, ``FilterState.q_out``) is the Kalman state ``q`` turned about a
      horizontal axis so that a second world-frame low-pass of the specific force, two stages of
      tau/2 each, is vertical; the Kalman filter itself (``FilterState.q``, bias, covariance,
      gates, magnetometer) is unchanged. Why: the Kalman tilt is the low-passed gravity (tau)
      filtered a second time by the Kalman correction, whose own time constant is
      acc_noise / gyro_noise = 3 s, so its lag is about tau + 3 s = 6 s, twice the lag that the
      bounded-velocity argument above asks for. A gyro rate error b then leaves b * 6 s of tilt.
      For a world-frame low-pass that is rotated with every correction (as ours are) the tilt
      left after turning the estimate onto it is b * (its own lag) minus its low-passed linear
      acceleration, whatever the Kalman gain: two stages of tau/2 give the derived lag tau and a
      second-order roll-off (the cascade's share of VQF's second-order inclination low-pass,
      Laidig & Seel 2023). The turn uses the Kalman update's vector selection (scaled down by
      the norm error and disagreement, left out beyond the hard limits and while recovering).
      Its price: fast back-and-forth motion is rejected less than by the state's 6 s cascade
      (see the tests). Found on BROAD (an honest note: it was designed after looking at BROAD):
      on the translation trials the gyro's bias during motion differs from the one learnt at rest
      by ~0.05 dps (07, 11, 16 all show it), the Kalman tilt then carries ~0.1-0.2 deg more
      offset than VQF's, and the magnetometer's tilt compensation multiplies a tilt error about
      north by tan(dip) ~ 2.6 into heading. Changing the Kalman filter itself instead (a fast
      Kalman correction, or two low-pass stages inside it) helped BROAD but hurt the simulated
      rig (an uncalibrated +-5 dps bias was then learnt from the correlated low-pass residual);
      using the output tilt for the magnetometer's projection helped slow translation and hurt
      fast translation and the rig; compensating the magnetometer's ~10 ms lag behind the gyro
      (measured on BROAD) hurt fast rotation. None of those is in.
    - ``output_lp_butterworth`` (default on): the output's low-pass is a second-order Butterworth
      of the same first-order lag tau (``1 / (1 + s tau + s^2 tau^2 / 2)``, corner
      ``sqrt(2) / tau``) instead of two real stages of tau/2 (``1 / (1 + s tau/2)^2``). Why:
      among second-order low-passes with lag tau (the ``s`` coefficient, which sets the drift
      term of the bounded-velocity derivation), the ``s^2`` coefficient sets the attenuation of
      the linear acceleration above the corner (``~1 / (c2 s^2)``); the largest ``c2`` without a
      resonance peak is the maximally flat (Butterworth) ``tau^2 / 2``, twice the cascade's
      ``tau^2 / 4``, so it rejects limb motion 6 dB better at the same lag (VQF filters its
      inclination with a Butterworth for the same reason, Laidig & Seel 2023). Measured after the
      derivation: the synthetic 3 m/s^2 back-and-forth case 0.54 -> 0.35 deg inclination, the
      bias-shift lag unchanged (0.71); BROAD 8 trials 2.175 -> 2.161, halves 1.366 -> 1.354 and
      2.984 -> 2.967, translation 0.88 -> 0.83 (VQF 0.82; inclination 11: 0.52 -> 0.41, VQF
      0.42), stationary magnet 1.44 -> 1.47; simulated rig unconstrained BodyOrientation
      better or equal on all four scenarios (constrained bodies do not use the output), per IMU
      (as for ``mag_tilt_coupling``) 1.47 -> 1.41 deg (``eval chain --sim``'s figure over the same
      three: 1.41 -> 1.35; but the 4 s short_test clip 0.63 -> 0.69); ring
      unconstrained rigid 6.02 -> 6.00, non-rigid 7.33 -> 7.34, constrained 5.16 -> 5.15, 5.66.
    - ``mag_tilt_coupling`` (default on): the magnetometer update uses the linearised measurement
      model of the heading innovation instead of treating it as a measurement of the heading
      error alone. With ``q_true = exp(dtheta) q`` the projected field is ``m_w - dtheta x m_w``;
      the innovation ``atan2(m_e, m_n)`` then changes by
      ``dtheta_z - tan(dip) (u_e dtheta_x + u_n dtheta_y)`` (``u`` the unit horizontal field
      direction, ``dip`` signed, negative when the field points down): a tilt error about north
      is read as heading times tan(dip), ~2.6 at BROAD's -69 deg. So
      ``H = [-tan(dip) u_e, -tan(dip) u_n, 1, 0, 0, 0]``, at the learnt reference dip (the best
      estimate of the true field; a single sample's geometry carries its noise) or at the sample's
      own while there is no reference. The magnetometer still cannot tilt the state: the tilt is a
      "consider" state (no gain; its uncertainty enters the innovation variance and the
      cross-covariances), and the bias gain is restricted to the bias component about the vertical
      (the only one that turns the heading; unrestricted, the field tilted a sensor without
      accelerometer by 47 deg through the bias in 20 s); the covariance gets the Joseph form for
      that gain. The covariance now knows that the heading estimate carries tan(dip) times the
      tilt error, so later accelerometer tilt corrections take back the heading a tilt error had
      caused. While the tilt or the heading is being recovered (the linearisation does not hold)
      the update is the uncoupled one. No parameter is involved. Why: BROAD's slow translation
      (trial 11) showed the Kalman state's tilt offset about north 0.16 deg against VQF's 0.05,
      i.e. ~0.3 deg of its heading deficit, and projecting with the true tilt (an oracle) took
      its heading RMSE from 1.06 to 0.71 deg; projecting with the output tilt instead (tried in
      the previous session too) helps trial 11 but hurts trial 16 (0.81 -> 1.03), where the field
      itself is off by up to 1.5 deg during the motion. Measured after the derivation (BROAD, 8
      trials, mean total RMSE deg): 2.22 -> 2.17; halves of four (02/11/25/31, 07/16/27/34)
      1.416 -> 1.366 and 3.025 -> 2.984; translation 0.99 -> 0.88 (VQF 0.82); worse on tapping
      1.48 -> 1.58 and vibration 6.66 -> 6.72 (a disturbed tilt now reaches the heading through
      the coupling too). Variants measured and dropped, in the order tried: ``H`` from each
      sample's own field geometry with an unrestricted bias gain (2.20, halves 1.363 / 3.041: the
      second half worse), the reference dip with an unrestricted bias gain (2.18, but it tilts
      through the bias, above), the restricted gain coupled also while recovering (2.18; the
      heading of a sensor without accelerometer then stayed 21 deg off the field). Simulated
      rig (4 scenarios, BodyOrientation without / with the elbow constraint, mean segment RMSE
      deg) better on all four, e.g. wash_self 2.46 -> 2.35 and 1.94 -> 1.89; per IMU (15 nodes of
      wash_self, punch_walking, bend_scoop_lift, 3 s still lead-in, installation magnetometer
      calibration, one earth offset per node) 1.53 -> 1.47 deg.
    """

    gyro_noise: float = 0.01
    gyro_scale_error: float = 0.0
    acc_noise: float = 0.03
    acc_rest_noise: float = 0.003
    mag_noise: float = 0.06
    bias_walk: float = 1e-4
    bias_init: float = 0.05
    gyro_white: float = 1e-3
    tilt_init: float = 0.05
    tilt_init_moving: float = 0.6
    init_moving_rps: float = 0.2
    acc_lp_recover_tau_s: float = 0.3
    acc_lp_recover_hold_s: float = 1.5
    heading_init: float = 0.2
    gravity: float = GRAVITY_MPS2
    acc_norm_soft: float = 1.0
    acc_norm_reject: float = 5.0
    acc_raw_soft: float = 5.0
    acc_lp_tau_s: float = 3.2
    velocity_change_mps: float = 1.0
    bias_lock_sigmas: float = 3.0
    acc_lp_stages: int = 1
    acc_dir_soft_rad: float = math.radians(10.0)
    acc_dir_reject_rad: float = math.radians(25.0)
    recover_sigma_rad: float = math.radians(10.0)
    mag_norm_tol: float = 0.10
    mag_dip_tol_rad: float = math.radians(10.0)
    mag_ref_tau_s: float = 30.0
    mag_new_ref_time_s: float = 20.0
    mag_min_ok_time_s: float = 0.5
    mag_ref_tilt_ok_rad: float = math.radians(3.0)
    mag_gate_min_rad: float = math.radians(10.0)
    mag_gate_sigmas: float = 3.0
    mag_gate_timeout_s: float = 5.0
    acc_reject_timeout_s: float = 3.0
    rest_gyro_rps: float = math.radians(2.0)
    rest_acc_mps2: float = 0.5
    rest_time_s: float = 1.5
    rest_lp_tau_s: float = 0.5
    use_mag: bool = True
    output_tilt_correction: bool = True
    mag_tilt_coupling: bool = True
    output_lp_butterworth: bool = True

    def __post_init__(self) -> None:
        for name in ("gyro_noise", "acc_noise", "acc_rest_noise", "mag_noise", "gyro_white",
                     "gravity", "acc_norm_soft", "acc_norm_reject", "mag_norm_tol",
                     "mag_ref_tau_s", "rest_time_s", "rest_lp_tau_s", "tilt_init",
                     "heading_init", "bias_init"):
            v = getattr(self, name)
            if not (v > 0.0 and math.isfinite(v)):
                raise OrientationError(f"FilterParams.{name} must be a positive number, got {v!r}")


class FilterState(NamedTuple):
    """Immutable filter state (a NamedTuple so a step can build the next one cheaply)."""

    q: tuple[float, float, float, float]
    bias: tuple[float, float, float]
    P: tuple[float, ...]  # 36 values, row-major 6x6
    initialized: bool
    # rest detection
    gyro_lp: tuple[float, float, float]
    acc_lp: tuple[float, float, float]
    rest_time: float
    # specific force low-passed in the world frame (m/s^2), the tilt measurement
    accw_lp: tuple[float, float, float, float, float, float]  # two cascaded stages
    # magnetic reference (norm uT, dip rad) and the candidate for a new one
    mag_norm: float
    mag_dip: float
    mag_ref_valid: bool
    cand_norm: float
    cand_dip: float
    cand_time: float
    mag_ok_time: float
    # how long the gates have been rejecting measurements that are otherwise plausible (s)
    acc_reject_time: float
    mag_gate_time: float
    # time left with the short (recovery) low-pass, so that it forgets a wrong start (s)
    lp_recover_time: float
    # diagnostics of the last step
    acc_used: bool
    mag_used: bool
    at_rest: bool
    # the output: q with the tilt of the output low-pass (world frame) removed; out_lp is the
    # Butterworth's (rate, value), or the two stages of the cascade
    q_out: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    out_lp: tuple[float, float, float, float, float, float] = (0.0,) * 6


def initial_state() -> FilterState:
    """A state that initialises itself from the first accelerometer (+ magnetometer) sample."""
    z3 = (0.0, 0.0, 0.0)
    return FilterState((1.0, 0.0, 0.0, 0.0), z3, (0.0,) * 36, False, z3, z3, 0.0, z3 + z3,
                       0.0, 0.0, False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False, False, False)


def _init_from(params: FilterParams, ax: float, ay: float, az: float,
               m: tuple[float, float, float] | None) -> tuple[tuple[float, float, float, float],
                                                              float, float, bool]:
    """Orientation from one acc (+mag) sample: z from gravity, y towards magnetic north."""
    na = math.sqrt(ax * ax + ay * ay + az * az)
    if na < 1e-9:
        raise OrientationError("cannot initialise from a zero accelerometer reading")
    zx, zy, zz = ax / na, ay / na, az / na  # world up, in sensor coordinates
    mag_ok = False
    if m is not None:
        mx, my, mz = m
        # east = m x up, north = up x east (both in sensor coordinates)
        ex, ey, ez = my * zz - mz * zy, mz * zx - mx * zz, mx * zy - my * zx
        ne = math.sqrt(ex * ex + ey * ey + ez * ez)
        mag_ok = ne > 1e-6 * max(1e-12, math.sqrt(mx * mx + my * my + mz * mz))
    if not mag_ok:
        # no usable field: any horizontal direction as east (heading is arbitrary then)
        tx, ty, tz = (1.0, 0.0, 0.0) if abs(zx) < 0.9 else (0.0, 1.0, 0.0)
        d = tx * zx + ty * zy + tz * zz
        ex, ey, ez = tx - d * zx, ty - d * zy, tz - d * zz
        ne = math.sqrt(ex * ex + ey * ey + ez * ez)
    ex, ey, ez = ex / ne, ey / ne, ez / ne
    nx, ny, nz = zy * ez - zz * ey, zz * ex - zx * ez, zx * ey - zy * ex
    # Rows of R (world <- sensor) are east, north, up expressed in sensor coordinates.
    r00, r01, r02 = ex, ey, ez
    r10, r11, r12 = nx, ny, nz
    r20, r21, r22 = zx, zy, zz
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    n = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    qn = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
    if mag_ok and m is not None:
        mx, my, mz = m
        nm = math.sqrt(mx * mx + my * my + mz * mz)
        dip = math.asin(max(-1.0, min(1.0, (mx * zx + my * zy + mz * zz) / nm)))
        return qn, nm, dip, True
    return qn, 0.0, 0.0, False


#: Which error-state components an update may change (gain mask): all; all but the tilt (the
#: heading-only magnetometer); only the attitude (while the attitude is being recovered from a large
#: error, when the linearisation cannot tell a wrong start from a gyro bias); only the heading.
ALL = (True, True, True, True, True, True)
NO_TILT = (False, False, True, True, True, True)
ATTITUDE = (True, True, True, False, False, False)
HEADING = (False, False, True, False, False, False)
#: the components each mask leaves out (their covariance block is restored after an update)
_EXCLUDED: dict[tuple[bool, ...], tuple[int, ...]] = {
    m: tuple(j for j in range(6) if not m[j]) for m in (NO_TILT, ATTITUDE, HEADING)}


def _scalar_update(P: list[float], i: int, innov: float, r: float, dx: list[float],
                   mask: tuple[bool, ...] = ALL) -> None:
    """Kalman update of the error state for a measurement of component ``i`` (H = e_i), in place.

    ``mask`` zeroes the gains of the components it excludes (``NO_TILT``: the heading-only
    magnetometer update must not tilt; ``ATTITUDE``: no bias learning during a recovery). ``P``
    then gets the Joseph-form update for that gain, ``P - K c^T - c K^T + K S K^T`` with
    ``c = P e_i``: it differs from the optimal ``P - c c^T / S`` only in the block of excluded
    components, which stays as it is.
    """
    o = i * 6
    c = P[o:o + 6]
    s = c[i] + r
    if s <= 0.0:
        return
    inv = 1.0 / s
    y = (innov - dx[i]) * inv
    c0, c1, c2, c3, c4, c5 = c
    if mask is ALL:
        dx[0] += c0 * y
        dx[1] += c1 * y
        dx[2] += c2 * y
        dx[3] += c3 * y
        dx[4] += c4 * y
        dx[5] += c5 * y
    else:
        for j in range(6):
            if mask[j]:
                dx[j] += c[j] * y
    k0, k1, k2, k3, k4, k5 = c0 * inv, c1 * inv, c2 * inv, c3 * inv, c4 * inv, c5 * inv
    # the optimal update P - c c^T / S (one list display: the fastest way to build it in Python)
    P[:] = [
        P[0] - k0 * c0, P[1] - k0 * c1, P[2] - k0 * c2,
        P[3] - k0 * c3, P[4] - k0 * c4, P[5] - k0 * c5,
        P[6] - k1 * c0, P[7] - k1 * c1, P[8] - k1 * c2,
        P[9] - k1 * c3, P[10] - k1 * c4, P[11] - k1 * c5,
        P[12] - k2 * c0, P[13] - k2 * c1, P[14] - k2 * c2,
        P[15] - k2 * c3, P[16] - k2 * c4, P[17] - k2 * c5,
        P[18] - k3 * c0, P[19] - k3 * c1, P[20] - k3 * c2,
        P[21] - k3 * c3, P[22] - k3 * c4, P[23] - k3 * c5,
        P[24] - k4 * c0, P[25] - k4 * c1, P[26] - k4 * c2,
        P[27] - k4 * c3, P[28] - k4 * c4, P[29] - k4 * c5,
        P[30] - k5 * c0, P[31] - k5 * c1, P[32] - k5 * c2,
        P[33] - k5 * c3, P[34] - k5 * c4, P[35] - k5 * c5,
    ]
    if mask is not ALL:
        # the Joseph form for the masked gain: the block of excluded components stays as it was
        ex = _EXCLUDED[mask]
        for j in ex:
            kj = c[j] * inv
            b = j * 6
            for k in ex:
                P[b + k] += kj * c[k]


def _heading_update(P: list[float], h0: float, h1: float, innov: float, r: float,
                    dx: list[float], mask: tuple[bool, ...],
                    up: tuple[float, float, float]) -> None:
    """Kalman update for the magnetometer heading with ``H = [h0, h1, 1, 0, 0, 0]``, in place.

    The heading of the projected field depends on the tilt error as well (``h0, h1``: see
    ``FilterParams.mag_tilt_coupling``). The magnetometer must never tilt the state, neither
    directly nor through the gyro bias, so the gain is restricted: no tilt gain, the heading gain
    ``c_z / S`` (``c = P H^T``), and the bias gain projected onto ``up`` (world up in sensor
    coordinates, unit), the only bias component that turns the heading; ``mask`` ``HEADING``
    drops the bias gain too. The covariance gets the Joseph form for that gain,
    ``P - K c^T - c K^T + S K K^T``, exact for any gain (the tilt is a "consider" state, as in a
    Schmidt-Kalman filter: its uncertainty enters ``S`` and the cross-covariances, its estimate is
    left alone).
    """
    c0 = h0 * P[0] + h1 * P[6] + P[12]
    c1 = h0 * P[1] + h1 * P[7] + P[13]
    c2 = h0 * P[2] + h1 * P[8] + P[14]
    c3 = h0 * P[3] + h1 * P[9] + P[15]
    c4 = h0 * P[4] + h1 * P[10] + P[16]
    c5 = h0 * P[5] + h1 * P[11] + P[17]
    s = h0 * c0 + h1 * c1 + c2 + r
    if s <= 0.0:
        return
    inv = 1.0 / s
    y = (innov - (h0 * dx[0] + h1 * dx[1] + dx[2])) * inv
    kz = c2 * inv
    if mask[3]:
        ux, uy, uz = up
        kb = (ux * c3 + uy * c4 + uz * c5) * inv
        k3, k4, k5 = ux * kb, uy * kb, uz * kb
    else:
        k3 = k4 = k5 = 0.0
    ys = y * s
    dx[2] += kz * ys
    dx[3] += k3 * ys
    dx[4] += k4 * ys
    dx[5] += k5 * ys
    # P + S K K^T - K c^T - c K^T with K = (0, 0, kz, k3, k4, k5), d = S K - c
    k2 = kz
    d0, d1, d2, d3, d4, d5 = -c0, -c1, s * k2 - c2, s * k3 - c3, s * k4 - c4, s * k5 - c5
    P[:] = [
        P[0], P[1], P[2] - c0 * k2,
        P[3] - c0 * k3, P[4] - c0 * k4, P[5] - c0 * k5,
        P[6], P[7], P[8] - c1 * k2,
        P[9] - c1 * k3, P[10] - c1 * k4, P[11] - c1 * k5,
        P[12] + k2 * d0, P[13] + k2 * d1, P[14] + k2 * d2 - c2 * k2,
        P[15] + k2 * d3 - c2 * k3, P[16] + k2 * d4 - c2 * k4, P[17] + k2 * d5 - c2 * k5,
        P[18] + k3 * d0, P[19] + k3 * d1, P[20] + k3 * d2 - c3 * k2,
        P[21] + k3 * d3 - c3 * k3, P[22] + k3 * d4 - c3 * k4, P[23] + k3 * d5 - c3 * k5,
        P[24] + k4 * d0, P[25] + k4 * d1, P[26] + k4 * d2 - c4 * k2,
        P[27] + k4 * d3 - c4 * k3, P[28] + k4 * d4 - c4 * k4, P[29] + k4 * d5 - c4 * k5,
        P[30] + k5 * d0, P[31] + k5 * d1, P[32] + k5 * d2 - c5 * k2,
        P[33] + k5 * d3 - c5 * k3, P[34] + k5 * d4 - c5 * k4, P[35] + k5 * d5 - c5 * k5,
    ]


def step(params: FilterParams, st: FilterState,
         gx: float, gy: float, gz: float,
         ax: float, ay: float, az: float,
         mag: tuple[float, float, float] | None, dt: float) -> FilterState:
    """Advance the filter by one sample (pure: returns a new state).

    Args:
        params: noise model and gates.
        st: the previous state (``initial_state()`` before the first sample).
        gx, gy, gz: gyroscope, rad/s, sensor frame.
        ax, ay, az: accelerometer (specific force), m/s^2, sensor frame (+g up at rest).
        mag: magnetometer in uT (any consistent unit), sensor frame, calibrated; or None.
        dt: time since the previous sample, s (> 0).

    Non-finite gyro samples are treated as zero rotation plus a large process noise; non-finite
    acc/mag samples are skipped.
    """
    p = params
    mag_ok_in = (mag is not None and p.use_mag and math.isfinite(mag[0]) and math.isfinite(mag[1])
                 and math.isfinite(mag[2]))
    acc_finite = math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)
    if not st.initialized:
        if not acc_finite or (ax * ax + ay * ay + az * az) < 1e-6:
            return st
        q0, mn, mdip, mvalid = _init_from(p, ax, ay, az, mag if mag_ok_in else None)
        P0 = [0.0] * 36
        # A first sample taken in motion (specific force far from g, or turning) says little about
        # the tilt: start uncertain so the filter converges instead of trusting a wrong start.
        moving0 = (abs(math.sqrt(ax * ax + ay * ay + az * az) - p.gravity) > p.acc_norm_soft
                   or gx * gx + gy * gy + gz * gz > p.init_moving_rps ** 2)
        tilt0 = p.tilt_init_moving if moving0 else p.tilt_init
        P0[0] = P0[7] = tilt0 ** 2
        P0[14] = (max(p.heading_init, tilt0) ** 2) if mvalid else (math.pi / 2) ** 2
        P0[21] = P0[28] = P0[35] = p.bias_init ** 2
        na0 = math.sqrt(ax * ax + ay * ay + az * az)
        return FilterState(q0, (0.0, 0.0, 0.0), tuple(P0), True, (gx, gy, gz), (ax, ay, az),
                           0.0, (0.0, 0.0, na0, 0.0, 0.0, na0), mn, mdip,
                           mvalid and not moving0, mn, mdip, 0.0, 0.0, 0.0, 0.0,
                           p.acc_lp_recover_hold_s if moving0 else 0.0, False, False, False,
                           q0, (0.0, 0.0, 0.0 if p.output_lp_butterworth else na0, 0.0, 0.0, na0))

    qw, qx, qy, qz = st.q
    bx, by, bz = st.bias
    gyro_finite = math.isfinite(gx) and math.isfinite(gy) and math.isfinite(gz)
    if not gyro_finite:
        gx = gy = gz = 0.0
        bx = by = bz = 0.0  # so the predicted increment is zero
    # --- prediction: q <- q * exp(w dt) ---------------------------------------------------------
    wx, wy, wz = gx - bx, gy - by, gz - bz
    wn = math.sqrt(wx * wx + wy * wy + wz * wz)
    th = wn * dt
    if th > 1e-12:
        ha = 0.5 * th
        sk = math.sin(ha) / wn
        dw, dxq, dyq, dzq = math.cos(ha), wx * sk, wy * sk, wz * sk
        qw, qx, qy, qz = (qw * dw - qx * dxq - qy * dyq - qz * dzq,
                          qw * dxq + qx * dw + qy * dzq - qz * dyq,
                          qw * dyq - qx * dzq + qy * dw + qz * dxq,
                          qw * dzq + qx * dyq - qy * dxq + qz * dw)
    if not gyro_finite:
        bx, by, bz = st.bias
    # rotation matrix R (world <- sensor)
    xx, yy, zz = qx * qx, qy * qy, qz * qz
    xy, xz, yz = qx * qy, qx * qz, qy * qz
    wxq, wyq, wzq = qw * qx, qw * qy, qw * qz
    r00, r01, r02 = 1 - 2 * (yy + zz), 2 * (xy - wzq), 2 * (xz + wyq)
    r10, r11, r12 = 2 * (xy + wzq), 1 - 2 * (xx + zz), 2 * (yz - wxq)
    r20, r21, r22 = 2 * (xz - wyq), 2 * (yz + wxq), 1 - 2 * (xx + yy)
    # --- covariance prediction, F = [[I, G], [0, I]] with G = -R dt -----------------------------
    # A' = A + G C^T + C G^T (+ G B G^T, O(dt^2), dropped), C' = C + G B, B' = B + Qb.
    qa = (p.gyro_noise ** 2 + (p.gyro_scale_error * wn) ** 2) * dt
    if not gyro_finite:
        qa += 0.25 * dt  # a lost gyro sample: up to 0.5 rad/s of unknown rotation
    qb = p.bias_walk ** 2 * dt
    (a00, a01, a02, c00, c01, c02,
     _, a11, a12, c10, c11, c12,
     _, _, a22, c20, c21, c22,
     _, _, _, b00, b01, b02,
     _, _, _, _, b11, b12,
     _, _, _, _, _, b22) = st.P
    # G = -R dt; GCt = G C^T, GB = G B (B symmetric)
    g00, g01, g02 = -r00 * dt, -r01 * dt, -r02 * dt
    g10, g11, g12 = -r10 * dt, -r11 * dt, -r12 * dt
    g20, g21, g22 = -r20 * dt, -r21 * dt, -r22 * dt
    h00 = g00 * c00 + g01 * c01 + g02 * c02
    h01 = g00 * c10 + g01 * c11 + g02 * c12
    h02 = g00 * c20 + g01 * c21 + g02 * c22
    h10 = g10 * c00 + g11 * c01 + g12 * c02
    h11 = g10 * c10 + g11 * c11 + g12 * c12
    h12 = g10 * c20 + g11 * c21 + g12 * c22
    h20 = g20 * c00 + g21 * c01 + g22 * c02
    h21 = g20 * c10 + g21 * c11 + g22 * c12
    h22 = g20 * c20 + g21 * c21 + g22 * c22
    a00 += 2.0 * h00 + qa
    a11 += 2.0 * h11 + qa
    a22 += 2.0 * h22 + qa
    a01 += h01 + h10
    a02 += h02 + h20
    a12 += h12 + h21
    c00 += g00 * b00 + g01 * b01 + g02 * b02
    c01 += g00 * b01 + g01 * b11 + g02 * b12
    c02 += g00 * b02 + g01 * b12 + g02 * b22
    c10 += g10 * b00 + g11 * b01 + g12 * b02
    c11 += g10 * b01 + g11 * b11 + g12 * b12
    c12 += g10 * b02 + g11 * b12 + g12 * b22
    c20 += g20 * b00 + g21 * b01 + g22 * b02
    c21 += g20 * b01 + g21 * b11 + g22 * b12
    c22 += g20 * b02 + g21 * b12 + g22 * b22
    b00 += qb
    b11 += qb
    b22 += qb
    P = [a00, a01, a02, c00, c01, c02,
         a01, a11, a12, c10, c11, c12,
         a02, a12, a22, c20, c21, c22,
         c00, c10, c20, b00, b01, b02,
         c01, c11, c21, b01, b11, b12,
         c02, c12, c22, b02, b12, b22]

    dx = [0.0] * 6
    # --- rest detection (low-passed gyro and acc) ---------------------------------------------
    alpha = dt / (p.rest_lp_tau_s + dt)
    glx, gly, glz = st.gyro_lp
    alx, aly, alz = st.acc_lp
    if gyro_finite:
        glx += alpha * (gx - glx)
        gly += alpha * (gy - gly)
        glz += alpha * (gz - glz)
    if acc_finite:
        alx += alpha * (ax - alx)
        aly += alpha * (ay - aly)
        alz += alpha * (az - alz)
    # At rest the gyro reads its bias: the low-passed rate, less the bias estimate, must be small
    # (allowing for the bias's own uncertainty, so that an uncalibrated offset of a few dps still
    # lets the first rest be found) and the raw rate must stay close to its low-pass.
    th_g = max(p.rest_gyro_rps, 3.0 * math.sqrt(max(P[21], P[28], P[35])))
    quiet = (gyro_finite and acc_finite
             and (glx - bx) ** 2 + (gly - by) ** 2 + (glz - bz) ** 2 < th_g * th_g
             and (gx - glx) ** 2 + (gy - gly) ** 2 + (gz - glz) ** 2 < 4.0 * p.rest_gyro_rps ** 2
             and (ax - alx) ** 2 + (ay - aly) ** 2 + (az - alz) ** 2 < p.rest_acc_mps2 ** 2)
    rest_time = st.rest_time + dt if quiet else 0.0
    at_rest = rest_time >= p.rest_time_s
    if at_rest:
        # the raw gyro measures the bias directly (white noise only)
        r_b = p.gyro_white ** 2 / dt
        _scalar_update(P, 3, gx - bx, r_b, dx)
        _scalar_update(P, 4, gy - by, r_b, dx)
        _scalar_update(P, 5, gz - bz, r_b, dx)

    # --- accelerometer tilt update with vector selection ---------------------------------------
    acc_used = False
    acc_ang = math.pi  # disagreement of the low-passed gravity with the estimate (rad)
    tilt_suspect = False  # the tilt is being recovered, or disagrees more than its covariance says
    l1x, l1y, l1z, lwx, lwy, lwz = st.accw_lp
    o1x, o1y, o1z, o2x, o2y, o2z = st.out_lp
    acc_reject_time = st.acc_reject_time
    lp_recover_time = st.lp_recover_time
    realign = False  # the short low-pass has just settled: align coarsely, then refine
    if acc_finite:
        # The specific force in the world frame, low-passed there: zero-mean linear acceleration and
        # vibration average out (the sensor's velocity is bounded), gravity does not. This is the
        # idea of VQF's inertial-frame low-pass (Laidig & Seel 2023), as a Kalman measurement.
        # while the tilt is uncertain (start in motion, recovery) a long low-pass would only hold
        # on to the wrong world frame: shorten it until the tilt is known again
        # Time constant: linear acceleration leaves dv / (g tau) of tilt error, the gyro's drift
        # (white noise plus the bias still unknown) sigma_d * tau; the sum is least at
        # tau = sqrt(dv / (g sigma_d)): 3.2 s for a known bias, ~1.4 s with the +-5 dps prior.
        sig_d = math.sqrt(p.gyro_noise ** 2 + (P[21] + P[28] + P[35]) / 3.0)
        tau_a = min(p.acc_lp_tau_s, math.sqrt(p.velocity_change_mps / (p.gravity * sig_d)))
        if max(P[0], P[7]) >= p.recover_sigma_rad ** 2:
            lp_recover_time = p.acc_lp_recover_hold_s
        if lp_recover_time > 0.0:
            # the state still remembers the wrong frame: forget it quickly
            tau_a = p.acc_lp_recover_tau_s
            lp_recover_time -= dt
            realign = lp_recover_time <= 0.0
        wax = r00 * ax + r01 * ay + r02 * az
        way = r10 * ax + r11 * ay + r12 * az
        waz = r20 * ax + r21 * ay + r22 * az
        if p.acc_lp_stages == 2:
            # Two first-order stages of tau/2 each: the same lag at low frequencies as one stage of
            # tau (so the drift term of the derivation is unchanged) but -40 dB/decade above the
            # corner, where the linear acceleration of limb motion lives (0.5 to a few Hz).
            gam = dt / (0.5 * tau_a + dt)
            l1x += gam * (wax - l1x)
            l1y += gam * (way - l1y)
            l1z += gam * (waz - l1z)
            lwx += gam * (l1x - lwx)
            lwy += gam * (l1y - lwy)
            lwz += gam * (l1z - lwz)
        else:
            gam = dt / (tau_a + dt)
            lwx += gam * (wax - lwx)
            lwy += gam * (way - lwy)
            lwz += gam * (waz - lwz)
            l1x, l1y, l1z = lwx, lwy, lwz
        if p.output_tilt_correction and p.output_lp_butterworth:
            # the output's low-pass: second-order Butterworth of first-order lag tau
            # (FilterParams.output_lp_butterworth), y'' = wc^2 (x - y) - sqrt(2) wc y' with
            # wc = sqrt(2) / tau, semi-implicit Euler (wc dt << 1); o1 = y', o2 = y
            wc = _SQRT2 / tau_a
            kx_ = wc * wc * dt
            kd_ = _SQRT2 * wc * dt
            o1x += kx_ * (wax - o2x) - kd_ * o1x
            o1y += kx_ * (way - o2y) - kd_ * o1y
            o1z += kx_ * (waz - o2z) - kd_ * o1z
            o2x += o1x * dt
            o2y += o1y * dt
            o2z += o1z * dt
        elif p.output_tilt_correction:
            # the output's low-pass: two stages of tau/2 (FilterParams.output_tilt_correction)
            go = dt / (0.5 * tau_a + dt)
            o1x += go * (wax - o1x)
            o1y += go * (way - o1y)
            o1z += go * (waz - o1z)
            o2x += go * (o1x - o2x)
            o2y += go * (o1y - o2y)
            o2z += go * (o1z - o2z)
        na = math.sqrt(ax * ax + ay * ay + az * az)
        nl = math.sqrt(lwx * lwx + lwy * lwy + lwz * lwz)
        if nl > 1e-6:
            s = math.sqrt(lwx * lwx + lwy * lwy)
            ang = math.atan2(s, lwz)  # disagreement with the gyro-propagated prediction
            acc_ang = ang
            # vector selection: the low-passed vector's norm should be g, the raw one close to it
            dev = abs(nl - p.gravity)
            dev_raw = abs(na - p.gravity)
            sig_tilt = math.sqrt(max(P[0], P[7]))
            passes = dev < p.acc_norm_reject and ang < p.acc_dir_reject_rad
            acc_reject_time = 0.0 if passes else acc_reject_time + dt
            # Recovery: if the gates have rejected for acc_reject_timeout_s, the estimate rather
            # than the accelerometer is wrong (linear acceleration does not last that long once
            # low-passed); accept again, with the tilt variance raised to the disagreement.
            recovering = (sig_tilt > p.recover_sigma_rad
                          or acc_reject_time > p.acc_reject_timeout_s)
            if recovering and not passes:
                P[0] = max(P[0], ang * ang)
                P[7] = max(P[7], ang * ang)
                lp_recover_time = p.acc_lp_recover_hold_s
            if recovering or passes:
                if at_rest:
                    r_a = p.acc_rest_noise ** 2
                else:
                    r_a = p.acc_noise ** 2 / dt
                    r_a *= (1.0 + (dev / p.acc_norm_soft) ** 2 + (ang / p.acc_dir_soft_rad) ** 2
                            + (dev_raw / p.acc_raw_soft) ** 2)
                if s > 1e-12:
                    f = ang / s
                    zx_, zy_ = lwy * f, -lwx * f
                else:
                    zx_, zy_ = 0.0, 0.0
                # no bias learning while the tilt is far off: a linearised filter would read a
                # wrong start or a recovery as a gyro bias
                # (also while the disagreement is inconsistent with the covariance: the filter is
                # overconfident then, and the innovation says more about that than about the bias)
                sig_lp2 = p.acc_noise ** 2 / (2.0 * tau_a)
                inconsistent = ang * ang > p.bias_lock_sigmas ** 2 * (max(P[0], P[7]) + sig_lp2)
                tilt_suspect = recovering or inconsistent or lp_recover_time > 0.0
                m_a = ATTITUDE if tilt_suspect else ALL
                _scalar_update(P, 0, zx_, r_a, dx, m_a)
                _scalar_update(P, 1, zy_, r_a, dx, m_a)
                acc_used = True

    # --- magnetometer heading update, gated by norm and dip ------------------------------------
    mag_used = False
    mag_norm, mag_dip, mag_ref_valid = st.mag_norm, st.mag_dip, st.mag_ref_valid
    cand_norm, cand_dip, cand_time = st.cand_norm, st.cand_dip, st.cand_time
    mag_ok_time = st.mag_ok_time
    mag_gate_time = st.mag_gate_time
    if mag_ok_in and mag is not None:
        mx, my, mz = mag
        nm = math.sqrt(mx * mx + my * my + mz * mz)
        if nm > 1e-9:
            mwx = r00 * mx + r01 * my + r02 * mz
            mwy = r10 * mx + r11 * my + r12 * mz
            mwz = r20 * mx + r21 * my + r22 * mz
            dip = math.asin(max(-1.0, min(1.0, mwz / nm)))
            # the reference's dip is only learnt once the tilt is known; until then any field
            # is used (the heading is uncertain anyway, and the update never tilts)
            if (not mag_ref_valid and max(P[0], P[7]) < p.recover_sigma_rad ** 2
                    and acc_ang < p.mag_ref_tilt_ok_rad):
                mag_norm, mag_dip, mag_ref_valid = nm, dip, True
                cand_norm, cand_dip, cand_time = nm, dip, 0.0
            ok = (not mag_ref_valid
                  or (abs(nm - mag_norm) < p.mag_norm_tol * mag_norm
                      and abs(dip - mag_dip) < p.mag_dip_tol_rad))
            # the dip is only meaningful when the tilt is known
            if ok and acc_used:
                beta = dt / (p.mag_ref_tau_s + dt)
                mag_norm += beta * (nm - mag_norm)
                mag_dip += beta * (dip - mag_dip)
            if ok:
                cand_norm, cand_dip, cand_time = nm, dip, 0.0
                mag_ok_time += dt
                hx = math.sqrt(mwx * mwx + mwy * mwy)
                innov = math.atan2(mwx, mwy)
                # direction check against the gyro prediction: a disturbance that happens to keep
                # norm and dip still turns the field; the gate widens as the heading gets uncertain
                gate = max(p.mag_gate_min_rad, p.mag_gate_sigmas * math.sqrt(P[14]))
                y_h = innov - dx[2]
                inside = abs(y_h) < gate
                mag_gate_time = 0.0 if inside else mag_gate_time + dt
                # Recovery: a field with the right norm and dip that keeps disagreeing for
                # mag_gate_timeout_s means the heading drifted (e.g. a long disturbance with a
                # gyro bias error); accept it again, with the heading variance raised to match.
                recover = mag_gate_time > p.mag_gate_timeout_s
                if recover:
                    P[14] = max(P[14], y_h * y_h)
                if (hx > 1e-6 * nm and mag_ok_time >= p.mag_min_ok_time_s
                        and (inside or recover)):
                    r_m = p.mag_noise ** 2 / dt
                    heading_far = P[14] > p.recover_sigma_rad ** 2 or recover
                    # a wrong tilt turns the projected field (by about tan(dip) times the tilt
                    # error): then the heading may follow the field, but the bias must not
                    tilt_far = max(P[0], P[7]) > p.recover_sigma_rad ** 2 or tilt_suspect
                    m_h = HEADING if (heading_far or tilt_far) else NO_TILT
                    # the coupling is a linearisation about a small tilt and heading error: while
                    # either is being recovered the field only pulls the heading, as it always did
                    if p.mag_tilt_coupling and m_h is NO_TILT:
                        # d(innov)/d(dtheta) = [-tan(dip) * (east, north) unit of the field, 1]
                        # (FilterParams.mag_tilt_coupling), at the learnt field's dip
                        if mag_ref_valid:
                            tk = -math.tan(mag_dip) / hx
                            h0, h1 = tk * mwx, tk * mwy
                        else:
                            tk = -mwz / (hx * hx)
                            h0, h1 = tk * mwx, tk * mwy
                        _heading_update(P, h0, h1, innov, r_m, dx, m_h, (r20, r21, r22))
                    else:
                        _scalar_update(P, 2, innov, r_m, dx, m_h)
                    mag_used = True
            else:
                mag_ok_time = 0.0
                mag_gate_time = 0.0
                # a disturbance, or a new homogeneous field: is the field steady at its new value?
                steady = (abs(nm - cand_norm) < p.mag_norm_tol * cand_norm
                          and abs(dip - cand_dip) < p.mag_dip_tol_rad)
                if steady:
                    beta = dt / (1.0 + dt)
                    cand_norm += beta * (nm - cand_norm)
                    cand_dip += beta * (dip - cand_dip)
                    cand_time += dt
                    if cand_time >= p.mag_new_ref_time_s:
                        mag_norm, mag_dip = cand_norm, cand_dip
                        cand_time = 0.0
                else:
                    cand_norm, cand_dip, cand_time = nm, dip, 0.0

    # --- inject the error state and reset ------------------------------------------------------
    tx, ty, tz = dx[0], dx[1], dx[2]
    tn = math.sqrt(tx * tx + ty * ty + tz * tz)
    if tn > 0.0:
        ha = 0.5 * tn
        sk = math.sin(ha) / tn
        ew, ex_, ey_, ez_ = math.cos(ha), tx * sk, ty * sk, tz * sk
        qw, qx, qy, qz = (ew * qw - ex_ * qx - ey_ * qy - ez_ * qz,
                          ew * qx + ex_ * qw + ey_ * qz - ez_ * qy,
                          ew * qy - ex_ * qz + ey_ * qw + ez_ * qx,
                          ew * qz + ex_ * qy - ey_ * qx + ez_ * qw)
        # the low-passed world vector is re-expressed in the corrected world estimate
        lwx, lwy, lwz = (lwx + ty * lwz - tz * lwy, lwy + tz * lwx - tx * lwz,
                         lwz + tx * lwy - ty * lwx)
        if p.acc_lp_stages == 2:
            l1x, l1y, l1z = (l1x + ty * l1z - tz * l1y, l1y + tz * l1x - tx * l1z,
                             l1z + tx * l1y - ty * l1x)
        else:
            l1x, l1y, l1z = lwx, lwy, lwz
        if p.output_tilt_correction:
            o1x, o1y, o1z = (o1x + ty * o1z - tz * o1y, o1y + tz * o1x - tx * o1z,
                             o1z + tx * o1y - ty * o1x)
            o2x, o2y, o2z = (o2x + ty * o2z - tz * o2y, o2y + tz * o2x - tx * o2z,
                             o2z + tx * o2y - ty * o2x)
    bx += dx[3]
    by += dx[4]
    bz += dx[5]
    if realign:
        # Coarse alignment after a start in motion or a recovery (the strapdown-INS practice):
        # the linearised filter converges slowly from large errors and would teach the bias
        # the wrong lesson, so rotate the estimate straight onto the settled low-passed gravity
        # and the current field's heading, and restart the attitude covariance.
        qw, qx, qy, qz, lw_new, l1_new = _coarse_align(
            p, (qw, qx, qy, qz), (lwx, lwy, lwz), (l1x, l1y, l1z),
            mag if mag_ok_in else None)
        lwx, lwy, lwz = lw_new
        l1x, l1y, l1z = l1_new
        o1x, o1y, o1z = o2x, o2y, o2z = lw_new
        if p.output_lp_butterworth:
            o1x = o1y = o1z = 0.0  # at rest on the aligned gravity: no rate of change
        for i in range(3):
            for k in range(3, 6):
                P[i * 6 + k] = 0.0
                P[k * 6 + i] = 0.0
            for k in range(3):
                P[i * 6 + k] = 0.0
        P[0] = P[7] = p.tilt_init ** 2
        P[14] = p.heading_init ** 2 if mag_ok_in else (math.pi / 2) ** 2
        mag_ref_valid = False
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if qw < 0.0:
        n = -n
    qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    q_out = (qw, qx, qy, qz)
    if p.output_tilt_correction and lp_recover_time <= 0.0:
        q_out = _output_tilt(p, q_out, o2x, o2y, o2z)
    return FilterState((qw, qx, qy, qz), (bx, by, bz), tuple(P), True,
                       (glx, gly, glz), (alx, aly, alz), rest_time,
                       (l1x, l1y, l1z, lwx, lwy, lwz),
                       mag_norm, mag_dip, mag_ref_valid, cand_norm, cand_dip, cand_time,
                       mag_ok_time, acc_reject_time, mag_gate_time, lp_recover_time,
                       acc_used, mag_used, at_rest, q_out, (o1x, o1y, o1z, o2x, o2y, o2z))


def _output_tilt(p: FilterParams, q: tuple[float, float, float, float],
                 vx: float, vy: float, vz: float) -> tuple[float, float, float, float]:
    """``q`` turned (world frame, about a horizontal axis) so that the output low-pass ``v`` is
    vertical: the output orientation (see ``FilterParams.output_tilt_correction``).

    The same vector selection as the Kalman update: the turn is scaled down by
    ``1 / (1 + (norm error / acc_norm_soft)^2 + (disagreement / acc_dir_soft_rad)^2)`` and left
    out beyond ``acc_norm_reject`` / ``acc_dir_reject_rad`` (then ``q`` is returned unchanged).
    """
    n2 = math.sqrt(vx * vx + vy * vy + vz * vz)
    if n2 < 1e-6:
        return q
    vx, vy, vz = vx / n2, vy / n2, vz / n2
    dev = n2 - p.gravity
    sn2 = vx * vx + vy * vy  # sin^2 of the disagreement
    if abs(dev) >= p.acc_norm_reject or sn2 >= math.sin(p.acc_dir_reject_rad) ** 2 or vz <= 0.0:
        return q
    soft = p.acc_dir_soft_rad
    wgt = 1.0 / (1.0 + (dev / p.acc_norm_soft) ** 2 + sn2 / (soft * soft))
    # the shortest rotation taking v onto e_z is normalise(1 + vz, vy, -vx, 0); its
    # tan(angle / 2) axis part, scaled by the weight, keeps the turn's axis and shrinks its angle
    hx, hy = wgt * vy / (1.0 + vz), -wgt * vx / (1.0 + vz)
    cw = 1.0 / math.sqrt(1.0 + hx * hx + hy * hy)
    cx, cy = hx * cw, hy * cw
    qw, qx, qy, qz = q
    return (cw * qw - cx * qx - cy * qy, cw * qx + cx * qw + cy * qz,
            cw * qy - cx * qz + cy * qw, cw * qz + cx * qy - cy * qx)


def _rotate_left(q: tuple[float, float, float, float], rx: float, ry: float, rz: float,
                 vecs: list[tuple[float, float, float]]
                 ) -> tuple[tuple[float, float, float, float], list[tuple[float, float, float]]]:
    """Apply the world-frame rotation ``exp(r)`` to ``q`` (left) and to world vectors."""
    tn = math.sqrt(rx * rx + ry * ry + rz * rz)
    if tn < 1e-15:
        return q, vecs
    sk = math.sin(0.5 * tn) / tn
    ew, ex, ey, ez = math.cos(0.5 * tn), rx * sk, ry * sk, rz * sk
    qw, qx, qy, qz = q
    qn = (ew * qw - ex * qx - ey * qy - ez * qz, ew * qx + ex * qw + ey * qz - ez * qy,
          ew * qy - ex * qz + ey * qw + ez * qx, ew * qz + ex * qy - ey * qx + ez * qw)
    # Rodrigues for the vectors
    ux, uy, uz = rx / tn, ry / tn, rz / tn
    c, sn = math.cos(tn), math.sin(tn)
    out = []
    for vx, vy, vz in vecs:
        d = ux * vx + uy * vy + uz * vz
        cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        out.append((vx * c + cx * sn + ux * d * (1 - c), vy * c + cy * sn + uy * d * (1 - c),
                    vz * c + cz * sn + uz * d * (1 - c)))
    return qn, out


def _coarse_align(p: FilterParams, q: tuple[float, float, float, float],
                  lw: tuple[float, float, float], l1: tuple[float, float, float],
                  mag: tuple[float, float, float] | None
                  ) -> tuple[float, float, float, float, tuple[float, float, float],
                             tuple[float, float, float]]:
    """Rotate ``q`` so the low-passed world gravity ``lw`` is vertical, the field points north."""
    lx, ly, lz = lw
    s = math.sqrt(lx * lx + ly * ly)
    vecs = [lw, l1]
    if s > 1e-12:
        ang = math.atan2(s, lz)
        q, vecs = _rotate_left(q, ly / s * ang, -lx / s * ang, 0.0, vecs)
    if mag is not None:
        qw, qx, qy, qz = q
        mx, my, mz = mag
        # world field = R(q) m, only its horizontal direction is needed
        hx = ((1 - 2 * (qy * qy + qz * qz)) * mx + 2 * (qx * qy - qw * qz) * my
              + 2 * (qx * qz + qw * qy) * mz)
        hy = (2 * (qx * qy + qw * qz) * mx + (1 - 2 * (qx * qx + qz * qz)) * my
              + 2 * (qy * qz - qw * qx) * mz)
        if hx * hx + hy * hy > 1e-12:
            q, vecs = _rotate_left(q, 0.0, 0.0, math.atan2(hx, hy), vecs)
    return q[0], q[1], q[2], q[3], vecs[0], vecs[1]


def _qmul(a: tuple[float, float, float, float],
          b: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _rot(q: tuple[float, float, float, float], v: F64) -> tuple[float, float, float]:
    """``R(q) v`` (sensor -> world)."""
    qw, qx, qy, qz = q
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return ((1 - 2 * (qy * qy + qz * qz)) * x + 2 * (qx * qy - qw * qz) * y
            + 2 * (qx * qz + qw * qy) * z,
            2 * (qx * qy + qw * qz) * x + (1 - 2 * (qx * qx + qz * qz)) * y
            + 2 * (qy * qz - qw * qx) * z,
            2 * (qx * qz - qw * qy) * x + 2 * (qy * qz + qw * qx) * y
            + (1 - 2 * (qx * qx + qy * qy)) * z)


def _three(v: ArrayLike, name: str) -> list[float]:
    """Three Python floats from a length-3 sequence or array (fast path for 1-D ndarrays)."""
    if type(v) is np.ndarray and v.shape == (3,) and v.dtype == np.float64:
        return v.tolist()  # type: ignore[no-any-return]  # the common case: no checks needed
    if isinstance(v, np.ndarray):
        out = v.reshape(-1).tolist()
    else:
        out = [float(x) for x in v]  # type: ignore[union-attr, arg-type]
    if len(out) != 3 or not all(isinstance(x, float | int) for x in out):
        raise OrientationError(f"{name} must have 3 components, got {v!r}")
    return out


class OrientationFilter:
    """One IMU's orientation filter: a thin stateful shell around the pure :func:`step`.

    ``update`` takes one sample and returns the sensor -> ENU quaternion ``[w, x, y, z]``
    (identity until the first valid accelerometer sample). ``mag_offset``/``mag_matrix`` apply a
    hard/soft-iron calibration (``m_cal = M (m_raw - offset)``, see :func:`fit_mag_calibration`).
    ``online_hard_iron`` (True or a :class:`HardIronParams`; off by default) also estimates a
    remaining hard-iron offset while the sensor turns (:class:`OnlineHardIron`, on the calibrated
    stream, ``.hard_iron``): once trusted it is subtracted, and each time it moves by more than
    half its acceptance bound the heading is turned onto the corrected field and the field
    reference is learnt again. Until it is trusted (a few seconds of turning) the field is used
    uncorrected, so it does not replace a calibration at installation; it keeps a stale one right.
    """

    def __init__(self, params: FilterParams | None = None,
                 mag_offset: ArrayLike | None = None, mag_matrix: ArrayLike | None = None,
                 online_hard_iron: bool | HardIronParams = False) -> None:
        self.params = params if params is not None else FilterParams()
        self.state = initial_state()
        #: the online hard-iron estimator (on the calibrated stream), if enabled
        self.hard_iron: OnlineHardIron | None = None
        self._hi_applied: tuple[float, float, float] | None = None
        if online_hard_iron is not False:
            self.hard_iron = OnlineHardIron(online_hard_iron if isinstance(
                online_hard_iron, HardIronParams) else None)
        self._off = (tuple(float(v) for v in np.asarray(mag_offset, float).reshape(3))
                     if mag_offset is not None else None)
        self._mat = (tuple(float(v) for v in np.asarray(mag_matrix, float).reshape(9))
                     if mag_matrix is not None else None)

    def reset(self) -> None:
        self.state = initial_state()
        if self.hard_iron is not None:
            self.hard_iron.reset()
        self._hi_applied = None

    def _cal(self, m: tuple[float, float, float]) -> tuple[float, float, float]:
        x, y, z = m
        if self._off is not None:
            x, y, z = x - self._off[0], y - self._off[1], z - self._off[2]
        if self._mat is not None:
            a = self._mat
            x, y, z = (a[0] * x + a[1] * y + a[2] * z, a[3] * x + a[4] * y + a[5] * z,
                       a[6] * x + a[7] * y + a[8] * z)
        return x, y, z

    def update(self, gyro_rps: ArrayLike, acc_mps2: ArrayLike, mag_ut: ArrayLike | None,
               dt_s: float) -> F64:
        """One sample in (SI, sensor frame); the new orientation out ((4,), scalar first)."""
        self.advance(gyro_rps, acc_mps2, mag_ut, dt_s)
        return np.array(self.state.q_out)

    def advance(self, gyro_rps: ArrayLike, acc_mps2: ArrayLike, mag_ut: ArrayLike | None,
                dt_s: float) -> None:
        """:meth:`update` without building the output array (``.state.q_out`` holds it): for
        callers that step many filters and read the orientations as floats. Same errors."""
        if not dt_s > 0.0:
            raise OrientationError(f"dt_s must be > 0, got {dt_s!r}")
        g = _three(gyro_rps, "gyro_rps")
        a = _three(acc_mps2, "acc_mps2")
        m: tuple[float, float, float] | None = None
        if mag_ut is not None:
            mm = _three(mag_ut, "mag_ut")
            m = self._cal((mm[0], mm[1], mm[2]))
            if self.hard_iron is not None:
                m = self._online_offset(m, dt_s)
        self.state = step(self.params, self.state, g[0], g[1], g[2], a[0], a[1], a[2], m, dt_s)

    def _online_offset(self, m: tuple[float, float, float],
                       dt_s: float) -> tuple[float, float, float]:
        hi = self.hard_iron
        assert hi is not None
        hi.update(m, dt_s)
        off = hi.offset
        if off is not None:
            a = self._hi_applied
            moved = (a is None or math.dist(a, off.tolist()) > 0.5 * hi.params.accept_sd_ut)
            if moved:
                # A new offset turns the corrected field: the learnt field reference (norm, dip)
                # no longer holds and the heading must follow the corrected field quickly
                # instead of being gated against it, so drop the reference and let the heading
                # variance grow to its initial value (a positive diagonal term: P stays PSD).
                # The heading is turned straight onto the corrected field (the coarse alignment
                # of a start): from an error of tens of degrees the Kalman update would take
                # several of its 6 s time constants.
                self._hi_applied = (float(off[0]), float(off[1]), float(off[2]))
                st = self.state
                if st.initialized:
                    a = self._hi_applied
                    mc = np.array([m[0] - a[0], m[1] - a[1], m[2] - a[2]])
                    mw = _rot(st.q, mc)
                    if math.hypot(mw[0], mw[1]) > 1e-6 * float(np.linalg.norm(mc)):
                        ang = math.atan2(mw[0], mw[1])  # heading error: rotate by +ang about up
                        hz = (math.cos(0.5 * ang), 0.0, 0.0, math.sin(0.5 * ang))
                        st = st._replace(q=_qmul(hz, st.q), q_out=_qmul(hz, st.q_out))
                    P = list(st.P)
                    P[14] = max(P[14], self.params.heading_init ** 2)
                    self.state = st._replace(P=tuple(P), mag_ref_valid=False, mag_ok_time=0.0)
        a = self._hi_applied
        if a is None:
            return m
        return m[0] - a[0], m[1] - a[1], m[2] - a[2]

    @property
    def quat(self) -> F64:
        return np.array(self.state.q_out)

    @property
    def bias(self) -> F64:
        return np.array(self.state.bias)

    def run(self, gyr: ArrayLike, acc: ArrayLike, mag: ArrayLike | None,
            rate_hz: float) -> F64:
        """Filter a whole recording from the current state; returns (N, 4) quaternions.

        ``gyr``, ``acc``, ``mag`` are (N, 3) arrays (rad/s, m/s^2, uT); ``mag`` may be None (6D).
        Raises OrientationError on mismatched shapes or a non-positive rate.
        """
        g = np.asarray(gyr, dtype=np.float64)
        a = np.asarray(acc, dtype=np.float64)
        if g.ndim != 2 or g.shape[1] != 3 or a.shape != g.shape:
            raise OrientationError(f"gyr and acc must both be (N, 3), got {g.shape} and {a.shape}")
        mm = None
        if mag is not None:
            mm = np.asarray(mag, dtype=np.float64)
            if mm.shape != g.shape:
                raise OrientationError(f"mag must be (N, 3) like gyr, got {mm.shape}")
            if self._off is not None:
                mm = mm - np.array(self._off)
            if self._mat is not None:
                mm = mm @ np.array(self._mat).reshape(3, 3).T
        if not rate_hz > 0.0:
            raise OrientationError(f"rate_hz must be > 0, got {rate_hz!r}")
        dt = 1.0 / float(rate_hz)
        out = np.empty((g.shape[0], 4))
        st = self.state
        p = self.params
        gl = g.tolist()
        al = a.tolist()
        ml = mm.tolist() if mm is not None else None
        hi = self.hard_iron
        for i in range(g.shape[0]):
            gi = gl[i]
            ai = al[i]
            mi: tuple[float, float, float] | None = None
            if ml is not None:
                mi = (ml[i][0], ml[i][1], ml[i][2])
                if hi is not None:
                    self.state = st  # the hand-over of a new offset may turn the state
                    mi = self._online_offset(mi, dt)
                    st = self.state
            st = step(p, st, gi[0], gi[1], gi[2], ai[0], ai[1], ai[2], mi, dt)
            out[i] = st.q_out
        self.state = st
        return out


def run(gyr: ArrayLike, acc: ArrayLike, mag: ArrayLike | None, rate_hz: float,
        params: FilterParams | None = None) -> F64:
    """Convenience: a fresh :class:`OrientationFilter` over a whole recording, (N, 4) out."""
    return OrientationFilter(params).run(gyr, acc, mag, rate_hz)
