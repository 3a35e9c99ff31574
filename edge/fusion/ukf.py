"""The unscented Kalman filter that corrects the IMU pose from tracked 2D joints (paper Eqs. 3-6).

State (filterpy ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints``)::

    x = [e_torso, e_left_upper_arm, e_left_forearm, e_right_upper_arm, e_right_forearm,  (5 x 3)
         root_position (3), root_velocity (3), (floor height (1), with the ground cue only)]

``e_s`` is the rotation vector of segment s's error rotation relative to the IMU orientation:
``q_s = exp(e_s) * q_imu_s`` (a world-frame error, the form heading drift takes). The paper's
process model (Eqs. 3, 5) is ``q_t = q_{t-1} x dq`` with ``dq = q_imu_{t-1}^-1 q_imu_t`` from the
orientation filter. Applied to ``q_{t-1} = exp(e) q_imu_{t-1}`` it gives ``exp(e) q_imu_t``: the
error is carried over unchanged, so the process on ``e`` is the identity plus a random walk
(:func:`apply_eq5` checks this equivalence literally) and the IMU's ``dq`` enters by moving the
nominal orientation the state is relative to. The mean and residual of the rotation part are
quaternion-aware (:func:`rotvec_mean`, :func:`rotvec_residual`): rotation vectors are not a vector
space, and errors reach tens of degrees when a magnetometer is disturbed.

The orientation error has two timescales. The fast part, ``e``, is a first-order Gauss-Markov
process (``UkfParams.rot_tau_s``): it reverts to its anchor, so a fused pose that slid along
with a wrong tracker returns to the IMU's. The slow part (``UkfParams.heading_learn_tau_s``; off
when None) is a per-segment heading offset ``b_s`` about the world vertical, a random walk with
no reversion, ``q_s = exp(e_s) exp(b_s z) q_imu_s``: a magnetometer's hard-iron or furniture
heading error is mostly constant over a run (10-50 deg per arm IMU on the rig), which the fast
part alone cannot hold. ``b`` is not a filter state (no extra sigma points): after each update
the heading (twist about z) of the posterior ``e`` is moved into ``b`` at rate ``dt / tau``
(bounded by ``heading_learn_max_rps``), and out of ``e`` so that the fused orientation is
unchanged; the anchor ``e`` reverts to is then the learnt one. Tilt is pinned by gravity in the
orientation filter and is not learnt. A segment learns only on frames where at least
``heading_learn_min_parts`` parts passed the gate and the innovation check, its own parts among
them (torso: both shoulders; an arm's segments: its elbow and hand), and not on a re-acquisition.

The root (base of the spine): IMUs measure no position and the subject walks freely, so the root
translation is estimated here from the image, with a constant-velocity model whose velocity
decays without evidence (``vel_tau_s``), from the same 2D measurements (mostly the shoulders,
whose position depends on the torso orientation and the root only). A soft pseudo-measurement
keeps the root at the height found at calibration (``floor_sigma_m``; the subject walks on a flat
floor), which removes the depth-along-the-ray ambiguity of a single camera but cannot follow a
squat (``UkfParams.root_drop_m``, off: its target lowered with the torso IMU's lean, as a
person bending forward drops the pelvis). Optional (``feet_z_m`` given; off by default in the
pipeline, see the fusion README): the ground cue of :mod:`edge.fusion.ground`, the image of
the floor point under the root ``(x, y, feet_z)``, as a 2D measurement through the same camera
(``update(..., feet=)``, innovation-checked like a part). It fixes the horizontal position and
depth and leaves the height free, so the height prior may give way while the feet are seen
(``floor_sigma_feet_m``); the floor's height ``feet_z`` is then one more state (prior: a standing
root's height below the calibration root, from anthropometry, sd ``feet_floor_sd_m``; a slow
walk), since the cue says nothing without it.

Measurement (Eqs. 4, 6): the accepted joints' pixels ``perspectiveProj(P (q V q^-1))`` through the
skeleton, ``R`` per part from the tracker confidence. Only gated parts update.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from numpy.typing import ArrayLike, NDArray

from edge import quat
from edge.camera_model import CameraModel
from edge.skeleton import TRACKED_ROWS, Skeleton, elbow_angles
from edge.types import SEGMENTS, SubjectMeasurements

F64 = NDArray[np.float64]
NSEG = len(SEGMENTS)
_PINNED_VAR = 1e-8  # rad^2: the variance a pinned torso error keeps (UkfParams.correct_torso)


@dataclass(frozen=True)
class UkfParams:
    """Noise model. Angles in rad, positions in m, pixels in px, times in s."""

    rot_walk_rps: float = 0.1  # error-rotation random walk, rad/sqrt(s) (chosen on training)
    # random walk of the error's tilt components (about the world's horizontal axes), rad/sqrt(s);
    # None: the same as rot_walk_rps. An orientation filter's tilt is pinned by gravity and its
    # heading is what drifts near iron, so a small value leaves vision to correct the heading.
    # 0.02 with arm_walk_correlation 0.5 and vel_tau_s 0.4 (chosen together on ten runs, four
    # shipped scenarios and six held-out variants, two tracker seeds: see the fusion README)
    rot_walk_tilt_rps: float | None = 0.02
    # random walk of the torso's heading error, rad/sqrt(s); None: rot_walk_rps. Only the two
    # shoulders see it, and they trade it against the root's position
    torso_heading_walk_rps: float | None = None
    # the error rotation reverts to the IMU's orientation with this time constant, s (None:
    # a pure random walk, no anchor): a first-order Gauss-Markov error keeps a persistent offset
    # correctable while a fused pose that slid along with a wrong tracker returns to the IMU's
    rot_tau_s: float | None = 5.0
    # the slow part of the two-timescale error model (None: off, the error is the fast
    # Gauss-Markov part alone): each segment's persistent heading offset about the world
    # vertical (hard iron, furniture) is learnt as a random-walk bias b_s with no reversion,
    # q_s = exp(e_s) exp(b_s z) q_imu_s. After each update the heading (twist about z) of the
    # posterior fast error moves into the bias at this time constant, s, and out of e, so the
    # fused pose is unchanged by the transfer and the anchor e reverts to is the learnt one.
    # Guards against learning from a wrong part: a segment learns only on frames where at least
    # heading_learn_min_parts parts passed the gate and the innovation check, its own parts among
    # them (torso: both shoulders; an arm's two segments: its elbow and hand), at most
    # heading_learn_max_rps. Defaults 20 s, 4 parts, 0.05 rad/s: chosen on ten runs, two
    # tracker seeds, confirmed on a third (ours mean px 40.5 / 29.7 / 29.9 -> 28.0 / 27.2 /
    # 26.6; faster learning, 2-5 s with 3 parts, was worse on one seed or the other: see the
    # fusion README)
    heading_learn_tau_s: float | None = 20.0
    heading_learn_min_parts: int = 4
    heading_learn_max_rps: float = 0.05  # rad/s (~3 deg/s): a 40 deg offset takes >= 14 s
    # whether the torso learns its offset too (None: False here; FusionPipeline makes it True
    # with a known camera only). A self-calibrated camera absorbs the torso IMU's heading offset
    # into its own rotation, so there the torso's apparent offset is the camera's and the root's
    # error (wash_self's torso learnt -42 deg where its IMU drifted -20 deg after calibration);
    # a known camera (the automatic start from a saved one) keeps the torso's offset
    heading_learn_torso: bool | None = None
    # correlation of the upper arm's and forearm's error-rotation walks (0: independent): a common
    # correction of the whole arm keeps the elbow angle the two IMUs measure between them (ours'
    # elbow-angle error was twice IMU-only's with independent walks). Each IMU's heading error is
    # its own (hard iron), which a high correlation corrects slowly: with 0.7-0.9 the synthetic
    # drift test's bone error is 5.4-8.0 deg instead of < 5; 0.5 keeps it
    arm_walk_correlation: float = 0.5
    rot_init_rad: float = 0.05  # initial error-rotation sd (camera and IMU share one world)
    accel_mps2: float = 1.5  # root acceleration sd (constant-velocity model), m/s^2
    # the velocity decays with this time constant without evidence, s: a locked-out gate (no
    # part used) let the root coast away at the last velocity for seconds with 1 s
    vel_tau_s: float = 0.4
    arm_heading_init_rad: float = 0.5  # initial sd of the arm IMUs' heading errors
    root_init_m: float = 0.10
    vel_init_mps: float = 0.3
    floor_sigma_m: float | None = 0.05  # root height pseudo-measurement sd (None: off)
    # the root's drop when the torso leans, m per unit of (1 - cos tilt) (None: the height of
    # calibration whatever the lean): a person bending forward drops the pelvis too (hips and
    # knees flex). The height pseudo-measurement's target is then floor_z - k (1 - cos tilt),
    # tilt the torso IMU's (root -> neck from the vertical; gravity pins it), less the drop
    # floor_z already holds (PoseUKF's floor_drop_m: 0 behind the pipeline's self-calibrated
    # camera, whose solve is for standing roots; else the starting lean's). On the rig's
    # real motion capture the relation holds on every scenario (correlation -0.79 to -1.00);
    # k fitted on the training scenario, short_test: 0.28 m (residual 0.04 m rms against 0.08
    # with none); the others' own fits 0.20-0.48 m. Off until session 13: eighty runs with
    # 0.28 gave ours 22.0 px against 22.4 (within the seed noise) with the session 11 code. On
    # since: with the skin hand cue, eighty runs (ten scenarios, seeds 0-7) ours 16.2 -> 14.7
    # px (paired -1.5 +- 0.5, better on 52), joints below IMU-only 382 -> 421 of 480, worst
    # run 41.5 -> 32.2, mm 342 -> 312 (-30 +- 24; fusion README)
    root_drop_m: float | None = 0.28
    # the root height pseudo-measurement's sd on frames whose feet measurement (the ground
    # cue, edge.fusion.ground) is used, m (None: floor_sigma_m): the feet pin the floor position
    # and depth, so the height may give way to the shoulders (squats, bending)
    floor_sigma_feet_m: float | None = None
    # the floor's height below the calibration root: its prior sd about the anthropometric
    # standing root height (edge.fusion.ground.standing_root_height_m), m, and the random walk
    # of that state, m/sqrt(s) (the floor does not move; a small walk keeps it adaptable)
    feet_floor_sd_m: float = 0.25
    feet_floor_walk_mps: float = 0.002
    # measurement sd of a fully confident part, px per axis. 17: what the tracker answers the
    # gate accepts are really worth on the training scenario (short_test, tracker seed 0,
    # session-6 code: median distance from the truth 20.0 px, i.e. sd 17 px per axis for a
    # circular Gaussian, whose median radius is 1.177 sd), where they were nearer the truth
    # than the filter's own prediction on only 20 % of the part-frames. It was 6 px: the filter
    # trusted them three times too much and bent the pose to fit them (fusion README, session 7)
    sigma_px_min: float = 17.0
    sigma_px_max: float = 30.0  # ... of a part with confidence 0
    max_innovation_sigma: float | None = 4.0  # drop a part whose innovation exceeds this many sd
    # covariance matching of R per part (None: off): the confidence-based sd is a floor, and an
    # exponentially weighted estimate of the tracker's real error variance, from the part's
    # innovations minus the predicted spread (E[y y^T] = H P H^T + R), raises it; weight per
    # accepted measurement (0.05: a memory of ~20 measurements, a second of video)
    adapt_r_rate: float | None = 0.05
    sigma_px_adapt_max: float = 80.0  # ceiling of the adapted measurement sd
    # divergence: after this many frames in a row with 2+ parts dropped by the innovation check,
    # the root and rotation covariances are re-inflated so the filter can re-acquire the body
    reacquire_frames: int = 8
    reacquire_root_m: float = 0.3
    reacquire_rot_rad: float = 0.3
    # fewest gated parts that update the filter: fewer are dropped (the floor pseudo-measurement
    # still applies). One part alone lets its tracker, re-acquired at the estimate and searching
    # around it, confirm the estimate's own drift, and leaves the root's depth to it
    min_parts: int = 1
    # whether vision corrects the torso's orientation (the paper's: True). False: the torso's
    # error state is pinned at zero (a fixed 1e-4 rad sd, no correlation, re-pinned after every
    # step that changes the covariance) and its orientation is the IMU's. Against a
    # self-calibrated camera, whose rotation absorbed the torso IMU's heading offset, and with
    # two shoulder trackers that slide towards each other on a uniform shirt (wash_self's
    # torso error sat at -53 to -88 deg for seconds while its IMU was right), leaving it to the
    # IMU made the fused segment directions better (forty runs: 28.0 -> 24.2 deg, IMU-only 20.6)
    # but the pixel error worse on every tracker seed (22.8 -> 25.0 px; both with sigma_px_min
    # 6); with 17: segment directions 22.8 -> 21.0 deg, px 22.2 -> 22.9 (one run 42 -> 75 px).
    # An option, off (fusion README)
    correct_torso: bool = True
    # pseudo-measurement sd of each elbow's flexion angle about the IMUs' own, rad (None: off):
    # the two arm IMUs measure the angle between them well (IMU-only elbow-angle error ~10 deg
    # on the rig, the fused one ~20 deg when the upper arm and forearm are corrected apart)
    elbow_sigma_rad: float | None = None
    # how much of a hand's correction its upper arm may take (1: the plain UKF gain). A hand
    # seen with a weak elbow cannot tell the upper arm's heading from the forearm's, and the
    # less certain upper arm takes most of it; below 1 its rows of the gain for the hand's
    # columns are scaled (a suboptimal gain, so the covariance update is the general form)
    hand_upper_arm_gain: float = 1.0
    # a hand's measured image axis (PoseUKF.update's ``axes``) further than this many sds
    # (its own and the prediction's spread) from the predicted axis is not used
    axis_max_sigma: float = 3.0
    alpha: float = 0.3
    beta: float = 2.0
    kappa: float = 0.0
    correct_orientation: bool = True  # False: root only (the IMU-only baseline's root)

    def sigma_px(self, confidence: float) -> float:
        c = float(np.clip(confidence if np.isfinite(confidence) else 0.0, 0.0, 1.0))
        return self.sigma_px_max + (self.sigma_px_min - self.sigma_px_max) * c


def rotvec_residual(a: F64, b: F64) -> F64:
    """``log(exp(a) exp(b)^-1)`` per 3-vector block; a, b (..., k*3)."""
    qa = quat.from_rotvec(a.reshape(a.shape[:-1] + (-1, 3)))
    qb = quat.from_rotvec(b.reshape(b.shape[:-1] + (-1, 3)))
    return quat.to_rotvec(quat.mul(qa, quat.conj(qb))).reshape(a.shape)


def rotvec_mean(rv: F64, w: F64) -> F64:
    """Weighted mean rotation of rotation vectors ``rv`` (S, k*3) with weights ``w`` (S,).

    Iterative intrinsic (Karcher) mean, started at the sigma point of largest weight; the Merwe
    weights may be negative, which the tangent-space average handles (a chordal eigen-mean does
    not).
    """
    s = rv.shape[0]
    blocks = rv.reshape(s, -1, 3)
    q = quat.from_rotvec(blocks)  # (S, k, 4)
    mean = q[int(np.argmax(w))]
    for _ in range(4):
        d = quat.to_rotvec(quat.mul(quat.conj(mean)[None], q))  # (S, k, 3) in the mean's frame
        step = np.tensordot(w, d, axes=1) / np.sum(w)
        mean = quat.normalize(quat.mul(mean, quat.from_rotvec(step)))
        if np.max(np.abs(step)) < 1e-10:
            break
    return np.asarray(quat.to_rotvec(mean).reshape(-1), dtype=np.float64)


def _wrap_axial(a: F64 | float) -> F64:
    """An axial angle difference (a line's direction, modulo pi) wrapped to [-pi/2, pi/2)."""
    return np.asarray((np.asarray(a) + 0.5 * np.pi) % np.pi - 0.5 * np.pi)


def lean_drop_m(skeleton: Skeleton, q: F64, k_m: float) -> float:
    """The root's expected drop below a standing root, m, at the torso lean of segment
    orientations ``q`` (5, 4): ``k (1 - cos tilt)``, tilt the root -> neck direction's from the
    vertical (``UkfParams.root_drop_m``)."""
    j = skeleton.forward(q, np.zeros(3))
    v = j[1] - j[0]  # root -> neck
    cos_tilt = float(v[2] / max(float(np.linalg.norm(v)), 1e-9))
    return float(k_m) * (1.0 - cos_tilt)


def apply_eq5(e: F64, q_imu_prev: F64, q_imu_now: F64) -> F64:
    """Paper Eq. 5 applied literally: ``q_t = q_{t-1} x dq``, returned as the new error state.

    ``dq = q_imu_prev^-1 q_imu_now`` (Eq. 5's rearrangement). Equal to ``e`` up to rounding; the
    filter uses the identity and this function exists to test that claim.
    """
    q_prev = quat.mul(quat.from_rotvec(e.reshape(NSEG, 3)), q_imu_prev)
    dq = quat.mul(quat.conj(q_imu_prev), q_imu_now)
    q_now = quat.mul(q_prev, dq)
    return np.asarray(quat.to_rotvec(quat.mul(q_now, quat.conj(q_imu_now))).reshape(-1))


class _BatchSigmaPoints(MerweScaledSigmaPoints):  # type: ignore[misc]
    """Merwe's scaled sigma points, built in one batched call of the state's ``add``."""

    def __init__(self, n: int, alpha: float, beta: float, kappa: float, add: object) -> None:
        super().__init__(n, alpha=alpha, beta=beta, kappa=kappa)
        self._add = add

    def sigma_points(self, x: F64, P: F64) -> F64:
        n = self.n
        lam = self.alpha**2 * (n + self.kappa) - n
        u = np.linalg.cholesky((lam + n) * P).T  # rows are the scaled square-root columns
        dx = np.concatenate([np.zeros((1, n)), u, -u])
        return np.asarray(self._add(np.broadcast_to(x, dx.shape), dx))  # type: ignore[operator]


class _VectorisedUKF(UnscentedKalmanFilter):  # type: ignore[misc]
    """filterpy's UKF with the per-sigma-point Python loops batched (same maths and weights).

    ``fx``/``hx`` and the state algebra receive all sigma points at once (S, dim). Only the loops
    are replaced; predict(), the weights, the unscented-transform structure and the update
    equations are filterpy's.
    """

    x: F64
    P: F64

    def __init__(self, *args: object, batch_residual_x: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self._batch_residual_x = batch_residual_x

    def batch_ut(self, sigmas: F64, wm: F64, wc: F64, noise: F64 | None,
                 mean_fn: object = None, residual_fn: object = None) -> tuple[F64, F64]:
        x = self.x_mean(sigmas, wm)
        y = self._batch_residual_x(sigmas, x)  # type: ignore[operator]
        cov = (y * wc[:, None]).T @ y
        if noise is not None:
            cov = cov + noise
        return x, cov

    def compute_process_sigmas(self, dt: float, fx: Any = None, **fx_args: Any) -> None:
        sigmas = self.points_fn.sigma_points(self.x, self.P)
        self.sigmas_f = (fx or self.fx)(sigmas, dt, **fx_args)

    def predict(self, dt: float | None = None, UT: object = None, fx: object = None,
                **fx_args: object) -> None:
        super().predict(dt=dt, UT=self.batch_ut, fx=fx, **fx_args)

    #: (dim_x, dim_z) factors applied to the gain, or None (the optimal gain); see
    #: UkfParams.hand_upper_arm_gain
    gain_mask: F64 | None = None

    def update(self, z: F64, R: F64 | None = None, UT: Any = None, hx: Any = None,
               **hx_args: Any) -> None:
        hx = hx or self.hx
        R = self.R if R is None else R
        self.sigmas_h = np.atleast_2d((hx)(self.sigmas_f, **hx_args))
        zp = self.Wm @ self.sigmas_h
        dz = self.sigmas_h - zp
        self.S = (dz * self.Wc[:, None]).T @ dz + R
        self.SI = self.inv(self.S)
        Pxz = self.cross_variance(self.x, zp, self.sigmas_f, self.sigmas_h)
        self.K = Pxz @ self.SI
        self.y = z - zp
        mask = self.gain_mask
        if mask is None:
            self.x = self.state_add(self.x, self.K @ self.y)
            self.P = self.P - self.K @ self.S @ self.K.T
        else:
            # any gain K: P - K Pxz^T - Pxz K^T + K S K^T (Joseph's form in the UKF's terms)
            self.K = self.K * mask
            self.x = self.state_add(self.x, self.K @ self.y)
            kpxz = self.K @ Pxz.T
            self.P = self.P - kpxz - kpxz.T + self.K @ self.S @ self.K.T
        self.z = np.array(z, copy=True)
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
        self._log_likelihood = None
        self._likelihood = None
        self._mahalanobis = None

    def cross_variance(self, x: F64, z: F64, sigmas_f: F64, sigmas_h: F64) -> F64:
        dx = self._batch_residual_x(sigmas_f, x)  # type: ignore[operator]
        dz = sigmas_h - z
        return np.asarray((dx * self.Wc[:, None]).T @ dz)


#: the joint each extensible part's bone starts at (``PoseUKF.update``'s ``extend_m``)
_BONE_PARENT = {"left_hand": "left_elbow", "right_hand": "right_elbow",
                "left_elbow": "left_shoulder", "right_elbow": "right_shoulder"}


@dataclass(frozen=True)
class UpdateResult:
    """What one update did: the parts used and dropped (and why), the innovations in px."""

    used: tuple[str, ...]
    rejected_innovation: tuple[str, ...]
    innovation_px: dict[str, float]
    feet_used: bool = False  # the ground cue's feet measurement was fused
    axes_used: tuple[str, ...] = ()  # the hands whose image axis was fused (update's ``axes``)


class PoseUKF:
    """The fused pose filter. ``predict(dt, q_imu)`` then ``update(observations)`` per frame.

    ``q_imu`` (5, 4) are the orientation filter's segment orientations at the frame's time;
    ``e0`` (5, 3) optional initial error rotations (the calibration's heading offsets).
    Observations are ``{joint: (u, v, confidence)}`` for the parts the gate accepted.
    """

    def __init__(self, subject: SubjectMeasurements, camera: CameraModel, root0: ArrayLike,
                 q_imu0: ArrayLike, params: UkfParams | None = None, floor_z_m: float | None = None,
                 vel0: ArrayLike | None = None, e0: ArrayLike | None = None,
                 heading0: ArrayLike | None = None, feet_z_m: float | None = None,
                 floor_drop_m: float | None = None) -> None:
        self.params = p = params or UkfParams()
        self.skeleton = Skeleton(subject)
        self.camera = camera
        self.nrot = 3 * NSEG if p.correct_orientation else 0
        # the floor's height is a state when the feet are measured (feet_z_m: its prior mean)
        self.nfeet = 0 if feet_z_m is None else 1
        self.dim = self.nrot + 6 + self.nfeet
        # sigma points are exp(U_k) * exp(x): the same left composition as state_add/residual_x
        points = _BatchSigmaPoints(self.dim, alpha=p.alpha, beta=p.beta, kappa=p.kappa,
                                   add=self._add_x)
        self.ukf = _VectorisedUKF(dim_x=self.dim, dim_z=2, dt=0.04, hx=self._hx, fx=self._fx,
                                  points=points, x_mean_fn=self._mean_x,
                                  residual_x=self._residual_x, state_add=self._add_x,
                                  batch_residual_x=self._batch_residual_x)
        x = np.zeros(self.dim)
        x[self.nrot:self.nrot + 3] = np.asarray(root0, dtype=np.float64)
        if vel0 is not None:
            x[self.nrot + 3:self.nrot + 6] = np.asarray(vel0, dtype=np.float64)
        if e0 is not None and self.nrot:
            x[: self.nrot] = np.asarray(e0, dtype=np.float64).reshape(-1)
        self.ukf.x = x
        rot = np.full(self.nrot, p.rot_init_rad**2)
        if self.nrot:
            # the arm IMUs' headings are weakly seen while calibrating (a hanging arm turns about
            # the vertical without moving a joint), so they start uncertain
            rot.reshape(NSEG, 3)[1:, 2] = p.arm_heading_init_rad**2
        if feet_z_m is not None:
            x[self.nrot + 6] = float(feet_z_m)
        diag = np.concatenate([rot, np.full(3, p.root_init_m**2), np.full(3, p.vel_init_mps**2),
                               np.full(self.nfeet, p.feet_floor_sd_m**2)])
        self.ukf.P = np.diag(diag)
        self._pin_torso()
        # the slow heading offsets b (5,), rad (UkfParams.heading_learn_tau_s): the nominal
        # orientation the fast error e is relative to is exp(b z) q_imu. heading0 seeds them (the
        # camera solve's arm heading offsets); kept at zero when orientation is not corrected
        self.heading_bias = np.zeros(NSEG)
        if heading0 is not None and self.nrot:
            self.heading_bias[:] = np.angle(np.exp(1j * np.asarray(heading0, dtype=np.float64)))
        self.q_imu_raw = quat.normalize(np.asarray(q_imu0, dtype=np.float64))
        self.q_imu = self._anchored(self.q_imu_raw)
        self.floor_z = floor_z_m if floor_z_m is not None else float(np.asarray(root0)[2])
        # the drop the height floor_z already holds (UkfParams.root_drop_m): given (the
        # pipeline's self-calibrated camera solves for standing roots: 0), else the starting
        # lean's (a root given at this frame's lean)
        self._drop0 = self.root_drop() if floor_drop_m is None else float(floor_drop_m)
        self._obs_rows: NDArray[np.int64] = np.zeros(0, dtype=np.int64)
        # per observed row: how far beyond the joint, along its bone from the parent row, the
        # measured point lies, m (0: the joint itself; see update's ``extend_m``)
        self._obs_ext: F64 = np.zeros(0)
        self._obs_parent: NDArray[np.int64] = np.zeros(0, dtype=np.int64)
        self._with_floor = False
        self._with_elbow = False
        self._with_feet = False
        # the hands' image axes measured this update: model rows (wrist, elbow), the length
        # along the forearm past the wrist the axis is taken over (m), and the reference angle
        # the measured and predicted angles are taken relative to (rad; see update's ``axes``)
        self._axis_rows: list[tuple[int, int, float, float]] = []
        self._diverging = 0
        self._dt = 0.04  # the last predict's step, s (the heading offsets learn per frame)
        self.reacquisitions = 0  # how often the covariance was re-inflated (see UkfParams)
        # per part (JOINTS order): the adapted measurement variance, px^2 (covariance matching)
        self.r_adapt_px2 = np.full(len(TRACKED_ROWS), p.sigma_px_min**2)

    # --- state algebra (quaternion-aware on the rotation block) ----------------------------------
    def _residual_x(self, a: F64, b: F64) -> F64:
        if self.nrot == 0:
            return np.asarray(a - b)
        out = np.asarray(a - b, dtype=np.float64).copy()
        bb = np.broadcast_to(b, np.shape(a))
        out[..., : self.nrot] = rotvec_residual(np.asarray(a)[..., : self.nrot],
                                                np.ascontiguousarray(bb[..., : self.nrot]))
        return out

    def _batch_residual_x(self, sig: F64, x: F64) -> F64:
        return self._residual_x(sig, np.broadcast_to(x, sig.shape))

    def _add_x(self, x: F64, dx: F64) -> F64:
        out = np.asarray(x + dx, dtype=np.float64)
        if self.nrot:
            lead = out.shape[:-1]
            qx = quat.from_rotvec(np.asarray(x)[..., : self.nrot].reshape(lead + (NSEG, 3)))
            qd = quat.from_rotvec(np.asarray(dx)[..., : self.nrot].reshape(lead + (NSEG, 3)))
            out[..., : self.nrot] = quat.to_rotvec(quat.mul(qd, qx)).reshape(lead + (-1,))
        return out

    def _mean_x(self, sigmas: F64, wm: F64) -> F64:
        out = np.asarray(wm @ sigmas, dtype=np.float64)
        if self.nrot:
            out[: self.nrot] = rotvec_mean(sigmas[:, : self.nrot], wm)
        return out

    # --- models ---------------------------------------------------------------------------------
    def _fx(self, x: F64, dt: float) -> F64:
        # Eq. 5 on the error state is the identity (module doc); the root moves at constant velocity
        out = np.array(x, dtype=np.float64, copy=True)
        if self.nrot and self.params.rot_tau_s is not None:
            # Gauss-Markov error: the rotation vector shrinks along its geodesic to the identity
            out[..., : self.nrot] *= np.exp(-dt / self.params.rot_tau_s)
        r = self.nrot
        out[..., r:r + 3] += dt * out[..., r + 3:r + 6]
        # a walking person does not coast for ever: without measurements the velocity decays
        # (first-order Gauss-Markov), so a frame run without accepted parts cannot fling the root
        out[..., r + 3:r + 6] *= np.exp(-dt / self.params.vel_tau_s)
        return out

    def orientations(self, x: F64 | None = None) -> F64:
        """Fused segment orientations (..., 5, 4) for state(s) ``x`` (default: the estimate)."""
        xx = np.asarray(self.ukf.x if x is None else x)
        if self.nrot == 0:
            return np.broadcast_to(self.q_imu, xx.shape[:-1] + self.q_imu.shape)
        e = xx[..., : self.nrot].reshape(xx.shape[:-1] + (NSEG, 3))
        return quat.mul(quat.from_rotvec(e), self.q_imu)

    def _hx(self, x: F64) -> F64:
        """Eq. 6 for the observed parts, batched over sigma points x (S, dim) -> (S, dim_z)."""
        joints = self.skeleton.forward(self.orientations(x), x[..., self.nrot:self.nrot + 3])
        pts = joints[..., self._obs_rows, :]
        if self._obs_ext.size and np.any(self._obs_ext):
            # a point measured beyond its joint (a hand's middle past the wrist): each sigma
            # point's own bone direction carries it, so the measurement speaks of that bone too
            d = pts - joints[..., self._obs_parent, :]
            n = np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
            pts = pts + self._obs_ext[:, None] * d / n
        uv = self.camera.project(pts)
        uv = uv.reshape(uv.shape[:-2] + (-1,))
        parts = [uv]
        if self._with_feet:
            # the floor point under the root (ground cue): horizontal position and depth, not height
            r = self.nrot
            fp = np.concatenate([x[..., r:r + 2], x[..., r + 6:r + 7]], axis=-1)
            parts.append(self.camera.project(fp))
        if self._with_floor:
            parts.append(x[..., self.nrot + 2:self.nrot + 3])
        if self._with_elbow:
            parts.append(elbow_angles(joints))
        if self._axis_rows:
            parts.append(self._axis_angles(joints))
        return np.concatenate(parts, axis=-1) if len(parts) > 1 else np.asarray(uv)

    def _axis_angles(self, joints: F64,
                     rows: list[tuple[int, int, float, float]] | None = None) -> F64:
        """Per axis row (default: this update's), the image angle of the forearm's
        continuation past the wrist (the hand's axis) less its reference angle, wrapped
        axially to [-pi/2, pi/2)."""
        out = []
        for w, e, length, ref in self._axis_rows if rows is None else rows:
            d = joints[..., w, :] - joints[..., e, :]
            n = np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
            a = self.camera.project(np.stack([joints[..., w, :],
                                              joints[..., w, :] + length * d / n], axis=-2))
            v = a[..., 1, :] - a[..., 0, :]
            out.append(_wrap_axial(np.arctan2(v[..., 1], v[..., 0]) - ref))
        return np.stack(out, axis=-1)

    # --- the slow heading offsets (two-timescale orientation error) ------------------------------
    def _anchored(self, q_imu: F64) -> F64:
        """``exp(b z) q_imu`` per segment: the IMU orientations re-anchored by the offsets."""
        if not np.any(self.heading_bias):
            return q_imu
        return quat.mul(quat.from_axis_angle([0.0, 0.0, 1.0], self.heading_bias), q_imu)

    def heading_offsets(self) -> F64:
        """The learnt slow heading offsets b (5,), rad, wrapped to +-pi (zeros when off)."""
        return np.asarray(self.heading_bias.copy())

    def _learn_headings(self, used: tuple[str, ...], dt: float) -> None:
        """Move the heading of the posterior fast error into the slow offsets (see UkfParams).

        ``e' = log(exp(e) exp(-d z))`` and ``b' = b + d``: ``exp(e') exp(b' z) = exp(e) exp(b z)``
        (rotations about one axis commute), so the fused orientation is unchanged."""
        p = self.params
        tau = p.heading_learn_tau_s
        if tau is None or self.nrot == 0 or len(used) < p.heading_learn_min_parts:
            return
        seen = set(used)
        need = ({"left_shoulder", "right_shoulder"}, {"left_elbow", "left_hand"},
                {"left_elbow", "left_hand"}, {"right_elbow", "right_hand"},
                {"right_elbow", "right_hand"})  # SEGMENTS order
        learn = np.array([n <= seen for n in need])
        learn[0] &= bool(p.heading_learn_torso)
        if not learn.any():
            return
        e = self.ukf.x[: self.nrot].reshape(NSEG, 3)
        qe = quat.from_rotvec(e)
        # heading of the error: its twist about the world vertical (swing-twist decomposition)
        twist = 2.0 * np.arctan2(qe[:, 3], qe[:, 0])
        twist = np.angle(np.exp(1j * twist))
        cap = p.heading_learn_max_rps * dt
        d = np.where(learn, np.clip(twist * min(1.0, dt / tau), -cap, cap), 0.0)
        if not np.any(d):
            return
        rz = quat.from_axis_angle([0.0, 0.0, 1.0], -d)
        self.ukf.x[: self.nrot] = quat.to_rotvec(quat.mul(qe, rz)).reshape(-1)
        self.heading_bias = np.angle(np.exp(1j * (self.heading_bias + d)))
        self.q_imu = self._anchored(self.q_imu_raw)

    # --- the two steps --------------------------------------------------------------------------
    def predict(self, dt: float, q_imu: ArrayLike) -> None:
        """Advance by ``dt`` s; ``q_imu`` (5, 4) the IMU's segment orientations at the new time."""
        p = self.params
        dt = max(float(dt), 1e-4)
        q = np.zeros((self.dim, self.dim))
        if self.nrot:
            walk = np.full((NSEG, 3), p.rot_walk_rps**2)
            if p.rot_walk_tilt_rps is not None:
                walk[:, :2] = p.rot_walk_tilt_rps**2
            if p.torso_heading_walk_rps is not None:
                walk[0, 2] = p.torso_heading_walk_rps**2
            qr = np.diag(walk.reshape(-1)) * dt
            rho = float(np.clip(p.arm_walk_correlation, 0.0, 0.999))
            if rho > 0.0:
                for ua, fa in ((1, 2), (3, 4)):  # SEGMENTS order: torso, L ua, L fa, R ua, R fa
                    c = rho * np.sqrt(walk[ua] * walk[fa]) * dt
                    qr[3 * ua:3 * ua + 3, 3 * fa:3 * fa + 3] = np.diag(c)
                    qr[3 * fa:3 * fa + 3, 3 * ua:3 * ua + 3] = np.diag(c)
            q[: self.nrot, : self.nrot] = qr
        # constant-velocity (white-acceleration) model for each axis
        g = np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]) * p.accel_mps2**2
        for k in range(3):
            i, j = self.nrot + k, self.nrot + 3 + k
            q[i, i], q[i, j], q[j, i], q[j, j] = g[0, 0], g[0, 1], g[1, 0], g[1, 1]
        if self.nfeet:
            q[self.nrot + 6, self.nrot + 6] = p.feet_floor_walk_mps**2 * dt
        self.ukf.Q = q
        self.ukf.predict(dt=dt)
        self._pin_torso()
        self.q_imu_raw = quat.normalize(np.asarray(q_imu, dtype=np.float64))
        self.q_imu = self._anchored(self.q_imu_raw)
        self._dt = dt

    def predicted_joints(self) -> F64:
        """Model joints (8, 3) of the current state estimate."""
        return self.skeleton.forward(self.orientations(), self.ukf.x[self.nrot:self.nrot + 3])

    def predicted_pixels(self) -> F64:
        """The six tracked joints' pixels (6, 2) of the current estimate (JOINTS order)."""
        return self.camera.project(self.predicted_joints()[list(TRACKED_ROWS)])

    def measurement_sd_px(self, joint_index: int, confidence: float) -> float:
        """The sd (px) the update gives a part: its confidence's sd, raised by the adapted one."""
        p = self.params
        sd = p.sigma_px(confidence)
        if p.adapt_r_rate is None:
            return sd
        return float(min(max(sd, np.sqrt(self.r_adapt_px2[joint_index])),
                         max(sd, p.sigma_px_adapt_max)))

    def _set_rows(self, names: list[str], extend_m: dict[str, float] | None) -> None:
        """The observed parts ``names`` (JOINTS names) as model rows, with their extensions."""
        from edge.types import JOINTS

        self._obs_rows = np.array([TRACKED_ROWS[JOINTS.index(j)] for j in names], dtype=np.int64)
        ext = extend_m or {}
        self._obs_ext = np.array([float(ext.get(j, 0.0)) for j in names])
        self._obs_parent = np.array([TRACKED_ROWS[JOINTS.index(_BONE_PARENT[j])]
                                     if ext.get(j) else 0 for j in names], dtype=np.int64)

    def _predicted_measurements(self, names: list[str], extend_m: dict[str, float] | None
                                ) -> tuple[F64, F64]:
        """Unscented mean (2m,) and covariance (2m, 2m) of the pixels of parts ``names``
        from the predicted sigma points (no measurement noise)."""
        self._set_rows(names, extend_m)
        self._with_floor = False
        self._with_elbow = False
        self._with_feet = False
        self._axis_rows = []
        sig = np.atleast_2d(self._hx(self.ukf.sigmas_f))
        zp = self.ukf.Wm @ sig
        dz = sig - zp
        return np.asarray(zp), np.asarray((dz * self.ukf.Wc[:, None]).T @ dz)

    def _feet_innovation_ok(self, feet: tuple[float, float, float]) -> bool:
        """Whether the feet pixel ``(u, v, sd_px)`` passes the innovation check (as a part)."""
        r = self.nrot
        sig = self.ukf.sigmas_f
        fp = np.concatenate([sig[:, r:r + 2], sig[:, r + 6:r + 7]], axis=-1)
        uv = self.camera.project(fp)
        zp = self.ukf.Wm @ uv
        dz = uv - zp
        s_mat = (dz * self.ukf.Wc[:, None]).T @ dz + np.eye(2) * float(feet[2]) ** 2
        y = np.array(feet[:2], dtype=np.float64) - zp
        d2 = float(y @ np.linalg.solve(s_mat, y))
        lim = self.params.max_innovation_sigma
        return bool(np.isfinite(d2) and (lim is None or d2 <= lim**2))

    def update(self, observations: dict[str, tuple[float, float, float]],
               feet: tuple[float, float, float] | None = None,
               shapes: dict[str, F64] | None = None,
               extend_m: dict[str, float] | None = None,
               axes: dict[str, tuple[float, float]] | None = None) -> UpdateResult:
        """Fuse the accepted parts ``{joint: (u_px, v_px, confidence)}``; others are skipped.

        Each part's innovation is tested against its predicted spread plus its measurement
        noise (Mahalanobis distance in the image, ``max_innovation_sigma``); parts that pass are
        fused, and their innovations update the adapted measurement noise (``adapt_r_rate``).
        ``feet`` ``(u_px, v_px, sd_px)``: the ground cue (:func:`edge.fusion.ground.find_feet`),
        the image of the floor point under the root; used only by a filter made with
        ``feet_z_m`` and only when it passes the same innovation check. ``shapes``: per part an
        optional (2, 2) symmetric multiplier of its variance (``sd^2 * shape`` instead of
        ``sd^2 * I``: :func:`edge.fusion.structure.noise_shape`, an answer whose patch localises
        little in some direction); the innovation check uses it and covariance matching is
        done in its metric, so the adapted sd stays the isotropic base. ``extend_m``: per part
        (hands and elbows only) the measured point's distance beyond the joint along its bone
        (parent -> joint), m: the skin cue's hand middle, half a hand past the wrist. Each sigma
        point projects its own such point: the measurement constrains that bone's direction too,
        and is not converted to a joint through one pose's bone (a second filter given that
        joint would take it with the first one's bone).
        ``axes``: per hand (used ones only, with orientation corrected) ``(theta_rad, sd_rad)``,
        the image angle of the hand's long axis (the skin blob's, taken as the forearm's
        continuation past the wrist; axial, modulo pi) and its sd. It tells the forearm's
        heading from the upper arm's, which the hand's position alone does not. An axis more
        than ``UkfParams.axis_max_sigma`` sds from its prediction is not used.
        """
        from edge.types import JOINTS

        eye2 = np.eye(2)

        def shape_of(j: str) -> F64:
            if shapes is None or j not in shapes:
                return eye2
            return np.asarray(shapes[j], dtype=np.float64)

        p = self.params
        names = [j for j in JOINTS if j in observations]
        innov: dict[str, float] = {}
        rejected: list[str] = []
        pzz_of: dict[str, F64] = {}
        zp_of: dict[str, F64] = {}
        if names:
            zp, pzz = self._predicted_measurements(names, extend_m)
            for k, j in enumerate(names):
                zp_of[j] = zp[2 * k:2 * k + 2]
                pzz_of[j] = pzz[2 * k:2 * k + 2, 2 * k:2 * k + 2]
        if p.max_innovation_sigma is not None and names:
            keep = []
            for j in names:
                u, v, c = observations[j]
                i = JOINTS.index(j)
                y = np.array([u, v]) - zp_of[j]
                innov[j] = float(np.hypot(*y))
                s_mat = pzz_of[j] + shape_of(j) * self.measurement_sd_px(i, c) ** 2
                d2 = float(y @ np.linalg.solve(s_mat, y))
                if not np.isfinite(d2) or d2 > p.max_innovation_sigma**2:
                    rejected.append(j)
                else:
                    keep.append(j)
            names = keep
        if len(names) < p.min_parts:
            names = []
        self._diverging = self._diverging + 1 if len(rejected) >= 2 else 0
        reacquired = self._diverging >= p.reacquire_frames
        if reacquired:
            # the prediction has been far from several gated parts for a while: the estimate, not
            # the trackers, is what is wrong (a root that slid off, a heading that jumped), and a
            # confident covariance would reject the evidence for ever
            self._diverging = 0
            self.reacquire()
        self._set_rows(names, extend_m)
        self._with_floor = p.floor_sigma_m is not None
        # the elbow pseudo-measurement only with some part seen (alone it would just hold)
        self._with_elbow = p.elbow_sigma_rad is not None and self.nrot > 0 and bool(names)
        self._with_feet = bool(self.nfeet and feet is not None
                               and np.all(np.isfinite(np.asarray(feet, dtype=np.float64)))
                               and self._feet_innovation_ok(feet))
        if not names and not self._with_floor and not self._with_feet:
            return UpdateResult((), tuple(rejected), innov)
        z = [observations[j][:2] for j in names]
        zvec = np.array(z, dtype=np.float64).reshape(-1)
        sds = [self.measurement_sd_px(JOINTS.index(j), observations[j][2]) for j in names]
        var = np.repeat(np.square(sds), 2)
        blocks = [(k, shape_of(j)) for k, j in enumerate(names) if shapes and j in shapes]
        if self._with_feet:
            assert feet is not None
            zvec = np.concatenate([zvec, np.asarray(feet[:2], dtype=np.float64)])
            var = np.concatenate([var, np.full(2, float(feet[2]) ** 2)])
        if self._with_floor:
            assert p.floor_sigma_m is not None
            sd_floor = p.floor_sigma_m
            if self._with_feet and p.floor_sigma_feet_m is not None:
                sd_floor = p.floor_sigma_feet_m
            zvec = np.concatenate([zvec, [self.floor_z + self._drop0 - self.root_drop()]])
            var = np.concatenate([var, [sd_floor**2]])
        if self._with_elbow:
            assert p.elbow_sigma_rad is not None
            zvec = np.concatenate([zvec, elbow_angles(self.skeleton.forward(
                self.q_imu_raw, np.zeros(3)))])
            var = np.concatenate([var, np.full(2, p.elbow_sigma_rad**2)])
        axes_used = self._set_axes(names, axes, extend_m) if axes else ()
        if axes_used:
            assert axes is not None
            refs = [ref for *_, ref in self._axis_rows]
            zvec = np.concatenate([zvec, [float(_wrap_axial(axes[j][0] - r))
                                          for j, r in zip(axes_used, refs, strict=True)]])
            var = np.concatenate([var, [axes[j][1] ** 2 for j in axes_used]])
        r_mat = np.diag(var)
        for k, shp in blocks:
            r_mat[2 * k:2 * k + 2, 2 * k:2 * k + 2] = sds[k] ** 2 * shp
        self.ukf.gain_mask = self._gain_mask(names, len(zvec))
        self.ukf.update(zvec, R=r_mat)
        # keep P symmetric (rounding in P - K S K^T accumulates over thousands of frames)
        self.ukf.P = 0.5 * (self.ukf.P + self.ukf.P.T)
        self._pin_torso()
        if p.adapt_r_rate is not None and not reacquired:
            # covariance matching (Mehra 1970; Sage-Husa): E[y y^T] = H P- H^T + R, so
            # (|y|^2 - tr(H P- H^T)) / 2 samples the part's per-axis noise variance. One sample
            # counts at most 4x the current estimate (the variance can at most double in ~5
            # measurements): a single innovation that says more about the state than the
            # tracker must not silence a part. Not on a re-acquisition frame (the state was wrong).
            a = float(p.adapt_r_rate)
            for j, sd in zip(names, sds, strict=True):
                i = JOINTS.index(j)
                y = np.asarray(observations[j][:2]) - zp_of[j]
                if shapes and j in shapes:
                    si = np.linalg.inv(shape_of(j))
                    yy, tr = float(y @ si @ y), float(np.trace(si @ pzz_of[j]))
                else:
                    yy, tr = float(y @ y), float(np.trace(pzz_of[j]))
                sample = max(0.0, (yy - tr) / 2.0)
                sample = min(sample, 4.0 * sd**2)
                self.r_adapt_px2[i] = max(p.sigma_px_min**2,
                                          (1.0 - a) * self.r_adapt_px2[i] + a * sample)
        if not reacquired:
            self._learn_headings(tuple(names), self._dt)
        return UpdateResult(tuple(names), tuple(rejected), innov, feet_used=self._with_feet,
                            axes_used=axes_used)

    def _set_axes(self, names: list[str], axes: dict[str, tuple[float, float]],
                  extend_m: dict[str, float] | None) -> tuple[str, ...]:
        """The axis rows of this update (``self._axis_rows``) for the used hands in ``axes``
        that pass their innovation check; returns those hands."""
        from edge.types import JOINTS

        self._axis_rows = []
        if not self.nrot:
            return ()
        mean_joints = self.predicted_joints()
        sig_joints = self.skeleton.forward(self.orientations(self.ukf.sigmas_f),
                                           self.ukf.sigmas_f[..., self.nrot:self.nrot + 3])
        used: list[str] = []
        rows: list[tuple[int, int, float, float]] = []
        for j in names:
            if j not in axes or not j.endswith("_hand"):
                continue
            theta, sd = axes[j]
            if not (np.isfinite(theta) and np.isfinite(sd) and sd > 0):
                continue
            w = TRACKED_ROWS[JOINTS.index(j)]
            e = TRACKED_ROWS[JOINTS.index(_BONE_PARENT[j])]
            length = float((extend_m or {}).get(j) or 0.05)
            ref = float(self._axis_angles(mean_joints, [(w, e, length, 0.0)])[0])
            a = self._axis_angles(sig_joints, [(w, e, length, ref)])[:, 0]
            mu = float(self.ukf.Wm @ a)
            spread = float(self.ukf.Wc @ (a - mu) ** 2)
            y = float(_wrap_axial(theta - ref)) - mu
            if y * y > self.params.axis_max_sigma ** 2 * (spread + sd * sd):
                continue
            used.append(j)
            rows.append((w, e, length, ref))
        self._axis_rows = rows
        return tuple(used)

    def _gain_mask(self, names: list[str], nz: int) -> F64 | None:
        """The gain's factors for this update (UkfParams.hand_upper_arm_gain), or None."""
        g = self.params.hand_upper_arm_gain
        if g == 1.0 or not self.nrot:
            return None
        mask = np.ones((self.dim, nz))
        for k, j in enumerate(names):
            if j.endswith("_hand"):
                seg = SEGMENTS.index(j.replace("_hand", "_upper_arm"))
                mask[3 * seg:3 * seg + 3, 2 * k:2 * k + 2] = g
        return mask

    def root_drop(self) -> float:
        """How far below a standing root the root is expected, m, from the torso IMU's lean
        (``UkfParams.root_drop_m``; 0 when off; :func:`lean_drop_m`)."""
        k = self.params.root_drop_m
        return 0.0 if k is None else lean_drop_m(self.skeleton, self.q_imu_raw, k)

    def reacquire(self) -> None:
        """Re-inflate the root and rotation covariances (``reacquire_root_m``/``_rot_rad``) after
        a predict, so the next update can move the estimate to measurements far from it."""
        p = self.params
        self.reacquisitions += 1
        r = self.nrot
        self.ukf.P[r:r + 3, r:r + 3] += np.eye(3) * p.reacquire_root_m**2
        self.ukf.P[r + 3:r + 6, r + 3:r + 6] += np.eye(3) * (0.5 * p.reacquire_root_m) ** 2
        if r:
            self.ukf.P[:r, :r] += np.eye(r) * p.reacquire_rot_rad**2
        self._pin_torso()
        # the update's gain comes from the sigma points: redraw them from the inflated P
        self.ukf.sigmas_f = self.ukf.points_fn.sigma_points(self.ukf.x, self.ukf.P)

    @property
    def corrects_torso(self) -> bool:
        """Whether vision corrects the torso's orientation (``UkfParams.correct_torso``)."""
        return self.nrot > 0 and self.params.correct_torso

    def _pin_torso(self) -> None:
        """With the torso left to its IMU: its error rotation zero, its covariance a fixed
        small diagonal with no correlation to the rest (after every step that changes P)."""
        if self.nrot == 0 or self.corrects_torso:
            return
        self.ukf.x[:3] = 0.0  # SEGMENTS order: the torso first
        self.ukf.P[:3, :] = 0.0
        self.ukf.P[:, :3] = 0.0
        self.ukf.P[:3, :3] = np.eye(3) * _PINNED_VAR

    def place_root(self, root: ArrayLike, sd_m: float) -> None:
        """Move the root to ``root`` (world m) with velocity zero and an isotropic root sd
        ``sd_m`` (and velocity sd ``vel_init_mps``), uncorrelated with the rest of the state: a
        re-acquisition from a measurement that does not rest on the trackers (the silhouette,
        :mod:`edge.fusion.silhouette`). The orientation block is left as it is.

        Raises:
            ValueError: ``root`` not 3 finite numbers or ``sd_m`` not positive.
        """
        r = np.asarray(root, dtype=np.float64).reshape(-1)
        if r.shape != (3,) or not np.all(np.isfinite(r)):
            raise ValueError(f"root must be 3 finite numbers, got {root!r}")
        if not (np.isfinite(sd_m) and sd_m > 0):
            raise ValueError(f"sd_m must be positive, got {sd_m}")
        k = self.nrot
        x = self.ukf.x.copy()
        x[k:k + 3] = r
        x[k + 3:k + 6] = 0.0
        self.ukf.x = x
        P = self.ukf.P.copy()
        P[k:k + 6, :] = 0.0
        P[:, k:k + 6] = 0.0
        P[k:k + 3, k:k + 3] = np.eye(3) * sd_m**2
        P[k + 3:k + 6, k + 3:k + 6] = np.eye(3) * self.params.vel_init_mps**2
        self.ukf.P = P
        self.ukf.sigmas_f = self.ukf.points_fn.sigma_points(self.ukf.x, self.ukf.P)

    def _prior_px_sd(self, joint_row: int, joints: F64) -> float:
        """Rough pixel sd of a joint under the current covariance (a few metres-to-px terms)."""
        pos_var = float(np.trace(self.ukf.P[self.nrot:self.nrot + 3, self.nrot:self.nrot + 3]))
        rot_var = float(np.trace(self.ukf.P[: self.nrot, : self.nrot])) / max(NSEG, 1)
        reach = 0.6  # m, a typical lever arm from the root/shoulder to an elbow or hand
        scale = float(self.camera.jacobian_scale(joints[TRACKED_ROWS[joint_row]]))
        return float(scale * np.sqrt(pos_var / 3.0 + rot_var * reach**2))

    @property
    def root(self) -> F64:
        return np.asarray(self.ukf.x[self.nrot:self.nrot + 3].copy())

    @property
    def velocity(self) -> F64:
        return np.asarray(self.ukf.x[self.nrot + 3:self.nrot + 6].copy())

    @property
    def feet_z(self) -> float | None:
        """The floor's estimated height in the camera's world (m), None without the feet state."""
        return float(self.ukf.x[self.nrot + 6]) if self.nfeet else None

    def root_sd_m(self) -> float:
        """The root's horizontal position sd (m, the larger axis)."""
        r = self.nrot
        return float(np.sqrt(max(np.linalg.eigvalsh(self.ukf.P[r:r + 2, r:r + 2]).max(), 0.0)))

    def error_rotations(self) -> F64:
        """Current error rotation vectors (5, 3), rad (zeros when orientation is not corrected)."""
        if self.nrot == 0:
            return np.zeros((NSEG, 3))
        return np.asarray(self.ukf.x[: self.nrot].reshape(NSEG, 3).copy())
