"""Per-IMU orientation and the five-segment body orientation (the paper's section II.B).

Conventions: quaternions ``[w, x, y, z]`` (scalar first, Hamilton), sensor/segment -> world, world
ENU (x east, y north, z up). Inputs in SI and in the sensor frame: gyro rad/s, accelerometer m/s^2
(specific force, +9.81 on the up axis at rest), magnetometer uT (any unit works: only directions,
norm ratios and the dip are used).

One IMU
    ``OrientationFilter(params: FilterParams | None = None, mag_offset=None, mag_matrix=None)``
      ``.update(gyro_rps, acc_mps2, mag_ut | None, dt_s) -> (4,) quat``  one sample
      ``.run(gyr (N,3), acc (N,3), mag (N,3) | None, rate_hz) -> (N,4)``   a recording
      ``.quat``, ``.bias`` (rad/s), ``.state`` (a :class:`FilterState`), ``.reset()``
    What ``update``/``run``/``.quat`` return is ``state.q_out``: the Kalman state ``state.q``
    turned onto a shorter-lag low-passed gravity (``FilterParams.output_tilt_correction``, a
    second-order Butterworth of lag tau: ``FilterParams.output_lp_butterworth``).
    ``.advance(gyro_rps, acc_mps2, mag_ut | None, dt_s) -> None``: ``update`` without the output
    array (read ``.state.q_out``), for callers stepping many filters.
    ``step(params, state, gx, gy, gz, ax, ay, az, mag_tuple | None, dt) -> FilterState`` is the pure
    step function underneath (plain floats; ``initial_state()`` to begin). ``run(...)`` is a
    module-level shortcut. Parameters are a frozen :class:`FilterParams` whose docstring justifies
    every default; one parameter set serves every recording.

    The filter (``kalman.py``): an error-state quaternion Kalman filter, 6 states (world-frame
    attitude error, gyro bias); gyro propagation; accelerometer tilt update from the specific force
    low-passed in the world frame (time constant from bounded velocity vs gyro drift, shorter while
    the bias is unknown), de-weighted/rejected by vector selection (norm error, direction
    disagreement with the gyro prediction); magnetometer heading-only update (never tilts; its
    measurement model includes the tan(dip) coupling of the tilt error into the projected heading,
    ``FilterParams.mag_tilt_coupling``), gated by
    the field's norm and dip against a reference learned online, with a direction gate, a minimum
    clean time, adoption of a new steady field after 20 s, and recovery timeouts so that no gate can
    lock a reference out for good; bias measured directly at rest (rest found on the
    bias-corrected rate, so an uncalibrated +-5 dps offset does not hide it); initialisation from
    the first accelerometer + magnetometer sample (uncertain, and without a dip reference, when
    that sample was taken in motion).

Calibration (``calibration.py``)
    ``fit_mag_calibration(mag (N,3)) -> MagCalibration(offset, matrix, field_norm, residual_rms)``
    hard/soft iron from a recording (``m_cal = matrix @ (m_raw - offset)``; pass ``offset`` and
    ``matrix`` to the filter). ``OnlineHardIron(HardIronParams())`` ``.update(m, dt)``,
    ``.offset`` (None until trusted), ``.offset_sd_ut``, ``.field_ut``: the hard-iron offset
    estimated while the sensor turns (recursive least squares on the sphere); opt-in in the filter
    with ``OrientationFilter(..., online_hard_iron=True)``.
    ``mounting_from_pose(q_sensor, facing_rad) -> q_m`` sensor-to-segment rotation from the
    static N-pose (``q_segment = q_sensor * q_m``), ``facing_yaw`` the facing direction from the
    torso sensor, ``average_quaternion``.

Body (``body.py``)
    ``BodyOrientation(params=None, segments=SEGMENTS, joints=ARM_JOINTS, constrain=True,
    mag_calibration={segment: (offset, matrix)})``
      ``.update_imu(segment, ImuSample) -> (4,)`` one node's sample (dt from t_sample_ns, flags)
      ``.update({segment: (gyro, acc, mag | None)}, dt_s) -> (5,4)`` segment orientations in
      ``edge.types.SEGMENTS`` order (any subset of segments per call: nodes are asynchronous)
      ``.calibrate_n_pose(facing_rad=None, torso_forward_axis=(0,0,1))`` at the static N-pose
      ``.segment_quat(name)``, ``.mounting[name]``, ``.filters[name]``
    Per-sample cost ~23 us per node sample unconstrained, ~36 us with the elbow constraint (plain
    floats; ``kinefuse bench orientation`` reports ``body_us_per_sample``).
    The elbows are 2-DOF joints (flexion about the upper arm's y, pronation about the forearm's z,
    fixed carrying angle): ``Joint``, ``constrain_pair`` remove the third DOF softly, split by the
    two filters' attitude variances, and feed the result back into both filters.

Evaluation: ``kinefuse eval orientation`` (BROAD, against VQF, Madgwick, Mahony, imufusion, whose
runners are in ``peers.py``, bench extras only), ``kinefuse eval chain`` (the ring chain;
``--sim SCENARIO`` the simulated rig), ``kinefuse bench orientation`` (cost per sample against
VQF). ``metrics.py`` holds the BROAD metric.
"""

from edge.orientation.kalman import (
    FilterParams,
    FilterState,
    OrientationError,
    OrientationFilter,
    initial_state,
    run,
    step,
)

__all__ = ["FilterParams", "FilterState", "OrientationError", "OrientationFilter", "initial_state",
           "run", "step"]
