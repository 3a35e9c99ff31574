"""The 7-link upper-body model: forward kinematics from segment orientations (paper Sec. II.A-B).

The convention is the one fixed in :mod:`edge.types`: at the reference N-pose every segment frame
is parallel to the torso frame (x forward, y left, z up) and

    neck      = root + q_torso * (0, 0, torso_m)
    shoulder  = neck + q_torso * (0, +-shoulder_width_m / 2, 0)      (+ left, - right)
    elbow     = shoulder + q_upper_arm * (0, 0, -upper_arm_m)
    hand      = elbow + q_forearm * (0, 0, -forearm_m)

The seven links are the spine, the two shoulder-girdle links (neck to shoulder), two upper arms and
two forearms; each link's body-segment vector ``V`` (paper Eq. 6) is ``length * BONE_DIRECTIONS``.
The girdle links have no IMU of their own: they ride on the torso.

Sensor-to-segment calibration: an IMU strapped to a segment measures the orientation of its own
sensor frame, ``q_sensor = q_segment * q_mount`` where ``q_mount`` maps sensor coordinates to
segment coordinates. :func:`calibrate_mounting` finds ``q_mount`` from a reference pose in which the
segment orientations are known (the N-pose: every segment equal to the torso's heading), and
:meth:`Mounting.segment_orientations` applies it.

Everything here is pure numpy and broadcasts over leading axes (frames).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edge import quat
from edge.types import BONE_DIRECTIONS, JOINTS, MODEL_JOINTS, SEGMENTS, SubjectMeasurements

F64 = NDArray[np.float64]

#: Index of each segment in the (..., 5, 4) orientation arrays used here (the SEGMENTS order).
SEG_INDEX: dict[str, int] = {s: i for i, s in enumerate(SEGMENTS)}
#: Index of each model joint in the (..., 8, 3) joint arrays returned here (MODEL_JOINTS order).
JOINT_INDEX: dict[str, int] = {j: i for i, j in enumerate(MODEL_JOINTS)}
#: Rows of the tracked joints (JOINTS order) inside a MODEL_JOINTS array.
TRACKED_ROWS: tuple[int, ...] = tuple(JOINT_INDEX[j] for j in JOINTS)

#: The links of the model: (name, parent joint, child joint, segment whose orientation moves it).
LINKS: tuple[tuple[str, str, str, str], ...] = (
    ("torso", "root", "neck", "torso"),
    ("left_girdle", "neck", "left_shoulder", "torso"),
    ("right_girdle", "neck", "right_shoulder", "torso"),
    ("left_upper_arm", "left_shoulder", "left_elbow", "left_upper_arm"),
    ("left_forearm", "left_elbow", "left_hand", "left_forearm"),
    ("right_upper_arm", "right_shoulder", "right_elbow", "right_upper_arm"),
    ("right_forearm", "right_elbow", "right_hand", "right_forearm"),
)


class SkeletonError(ValueError):
    """Bad input to the body model (a missing segment, a wrong shape, a non-positive length)."""


def bone_vectors(subject: SubjectMeasurements) -> dict[str, F64]:
    """Each link's body-segment vector V (paper Eq. 6) in its segment frame, in metres."""
    lengths = {
        "torso": subject.torso_m,
        "left_girdle": subject.shoulder_width_m / 2.0,
        "right_girdle": subject.shoulder_width_m / 2.0,
        "left_upper_arm": subject.upper_arm_m,
        "left_forearm": subject.forearm_m,
        "right_upper_arm": subject.upper_arm_m,
        "right_forearm": subject.forearm_m,
    }
    for name, length in lengths.items():
        if not np.isfinite(length) or length <= 0.0:
            raise SkeletonError(f"subject measurement for {name} must be positive, got {length}")
    return {n: lengths[n] * np.asarray(BONE_DIRECTIONS[n], dtype=np.float64) for n in lengths}


def stack_orientations(orientations: Mapping[str, ArrayLike]) -> F64:
    """Dict ``segment -> quaternion(s) (..., 4)`` to one array (..., 5, 4) in SEGMENTS order.

    Raises SkeletonError naming any missing segment.
    """
    missing = [s for s in SEGMENTS if s not in orientations]
    if missing:
        raise SkeletonError(f"orientations missing for segments {missing}; need {list(SEGMENTS)}")
    return np.stack([quat.as_quat(orientations[s]) for s in SEGMENTS], axis=-2)


@dataclass(frozen=True)
class Skeleton:
    """Forward kinematics of the 7-link model for one subject.

    ``forward(q, root)`` takes segment orientations ``q`` (..., 5, 4) in SEGMENTS order (segment
    frame -> world, scalar first) and the root position (..., 3) in metres, and returns the model
    joints (..., 8, 3) in MODEL_JOINTS order.
    """

    subject: SubjectMeasurements

    def __post_init__(self) -> None:
        bone_vectors(self.subject)  # validates the measurements

    def forward(self, q: ArrayLike, root: ArrayLike) -> F64:
        """Model joints (..., 8, 3) in metres from orientations (..., 5, 4) and root (..., 3)."""
        qa = quat.as_quat(q)
        if qa.shape[-2:] != (len(SEGMENTS), 4):
            raise SkeletonError(f"orientations must have shape (..., 5, 4), got {qa.shape}")
        r = np.asarray(root, dtype=np.float64)
        if r.shape[-1:] != (3,):
            raise SkeletonError(f"root must have a last axis of 3, got shape {r.shape}")
        s = self.subject
        half = s.shoulder_width_m / 2.0
        # Columns of each segment's rotation matrix, straight from the quaternion (this is the
        # UKF's inner loop, so no generic rotate()): z axis (spine up, minus the arm bones'
        # direction) and, for the torso, the y axis (to the left shoulder).
        n = np.linalg.norm(qa, axis=-1, keepdims=True)
        w, x, y, z = np.moveaxis(qa / n, -1, 0)
        zcol = np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], -1)
        up = zcol[..., 0, :]
        wt, xt, yt, zt = w[..., 0], x[..., 0], y[..., 0], z[..., 0]
        left = np.stack([2 * (xt * yt - wt * zt), 1 - 2 * (xt * xt + zt * zt),
                         2 * (yt * zt + wt * xt)], -1)
        down = -zcol[..., 1:, :]  # (..., 4, 3)
        root_b = np.broadcast_to(r, up.shape)
        neck = root_b + s.torso_m * up
        ls = neck + half * left
        rs = neck - half * left
        le = ls + s.upper_arm_m * down[..., 0, :]
        lh = le + s.forearm_m * down[..., 1, :]
        re = rs + s.upper_arm_m * down[..., 2, :]
        rh = re + s.forearm_m * down[..., 3, :]
        return np.stack([root_b, neck, ls, le, lh, rs, re, rh], axis=-2)

    def tracked(self, q: ArrayLike, root: ArrayLike) -> F64:
        """The six tracked joints (..., 6, 3) in JOINTS order."""
        return self.forward(q, root)[..., TRACKED_ROWS, :]

    def arm_bones(self, q: ArrayLike) -> tuple[F64, NDArray[np.int64]]:
        """Which arm bones each tracked joint hangs from, for heading corrections.

        Returns ``bones`` (..., 6, 2, 3): the world bone vectors (m) of up to two arm segments
        between the shoulder and the joint, and ``seg`` (6, 2): their SEGMENTS indices (0 where
        none: the shoulders hang from the torso only, which is the reference).
        """
        qa = quat.as_quat(q)
        down = quat.rotate(qa[..., 1:, :], np.array([0.0, 0.0, -1.0]))
        lengths = np.array([self.subject.upper_arm_m, self.subject.forearm_m] * 2)
        b = down * lengths[:, None]  # (..., 4, 3) lua, lfa, rua, rfa
        z = np.zeros_like(b[..., 0, :])
        rows = [(z, z), (b[..., 0, :], z), (b[..., 0, :], b[..., 1, :]),
                (z, z), (b[..., 2, :], z), (b[..., 2, :], b[..., 3, :])]
        bones = np.stack([np.stack(r, axis=-2) for r in rows], axis=-3)
        seg = np.array([[0, 0], [1, 0], [1, 2], [0, 0], [3, 0], [3, 4]], dtype=np.int64)
        return bones, seg

    def relative(self, q: ArrayLike) -> F64:
        """Model joints relative to the root (root at the origin), (..., 8, 3)."""
        qa = quat.as_quat(q)
        return self.forward(qa, np.zeros(qa.shape[:-2] + (3,)))


def reference_pose(heading_rad: float = 0.0) -> F64:
    """Segment orientations (5, 4) of the N-pose for a subject facing ``heading_rad`` (ENU yaw)."""
    q = quat.from_axis_angle([0.0, 0.0, 1.0], heading_rad)
    return np.tile(q, (len(SEGMENTS), 1))


@dataclass(frozen=True)
class Mounting:
    """Sensor-to-segment rotations ``q_mount`` (5, 4): ``q_sensor = q_segment * q_mount``."""

    q_mount: F64

    @staticmethod
    def identity() -> Mounting:
        return Mounting(np.tile(quat.IDENTITY, (len(SEGMENTS), 1)))

    def segment_orientations(self, q_sensor: ArrayLike) -> F64:
        """Segment orientations (..., 5, 4) from the sensors' orientations (..., 5, 4)."""
        qs = quat.as_quat(q_sensor)
        if qs.shape[-2:] != (len(SEGMENTS), 4):
            raise SkeletonError(f"sensor orientations must be (..., 5, 4), got {qs.shape}")
        return quat.normalize(quat.mul(qs, quat.conj(self.q_mount)))


def calibrate_mounting(q_sensor_ref: ArrayLike, q_segment_ref: ArrayLike | None = None) -> Mounting:
    """Mounting rotations from sensor orientations (5, 4) measured in a known reference pose.

    ``q_segment_ref`` are the true segment orientations in that pose; by default the N-pose with
    the torso sensor's heading (the subject faces wherever the torso sensor says, which is all an
    IMU-only system can know). Several samples of a static pose may be passed as (N, 5, 4): they are
    averaged (chordal mean) first.
    """
    qs = quat.as_quat(q_sensor_ref)
    if qs.ndim == 3:
        qs = np.stack([quat_mean(qs[:, i]) for i in range(qs.shape[1])])
    if qs.shape != (len(SEGMENTS), 4):
        raise SkeletonError(f"reference sensor orientations must be (5, 4), got {qs.shape}")
    if q_segment_ref is None:
        # heading of the torso segment: the sensor's heading corrected by nothing we know yet;
        # use the yaw of the torso sensor's x axis projected on the floor.
        fwd = quat.rotate(qs[0], np.array([1.0, 0.0, 0.0]))
        q_segment_ref = reference_pose(float(np.arctan2(fwd[1], fwd[0])))
    qg = quat.as_quat(q_segment_ref)
    return Mounting(quat.normalize(quat.mul(quat.conj(qg), qs)))


def quat_mean(q: ArrayLike, weights: ArrayLike | None = None) -> F64:
    """Weighted mean rotation of quaternions (N, 4): Markley's eigenvector (chordal L2) mean."""
    qa = quat.as_quat(q)
    w = np.ones(qa.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    m = (qa * w[:, None]).T @ qa
    vals, vecs = np.linalg.eigh(m)
    return quat.canonical(vecs[:, -1])


def elbow_angles(joints: ArrayLike) -> F64:
    """Elbow flexion angles (..., 2) in rad (left, right) from model joints (..., 8, 3).

    0 is a straight arm. The angle is between the upper-arm and forearm directions.
    """
    j = np.asarray(joints, dtype=np.float64)
    out = []
    for side in ("left", "right"):
        s = j[..., JOINT_INDEX[f"{side}_shoulder"], :]
        e = j[..., JOINT_INDEX[f"{side}_elbow"], :]
        h = j[..., JOINT_INDEX[f"{side}_hand"], :]
        a = e - s
        b = h - e
        c = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
        out.append(np.arccos(np.clip(c, -1.0, 1.0)))
    return np.stack(out, axis=-1)
