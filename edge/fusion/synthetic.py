"""Synthetic upper-body motion and a known ceiling camera, for tests and self-checks.

This is not the simulated rig (drivers/sim renders real motion capture); it is a small, smooth,
fully known motion used to test the skeleton, the DLT and the UKF in isolation: arms swinging and
reaching, the torso turning and leaning, the root walking slowly on the floor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from edge import quat
from edge.camera_model import CameraModel
from edge.types import SubjectMeasurements

F64 = NDArray[np.float64]

SUBJECT = SubjectMeasurements(shoulder_width_m=0.38, upper_arm_m=0.30, forearm_m=0.27,
                              torso_m=0.50)


@dataclass(frozen=True)
class SyntheticMotion:
    t_s: F64  # (F,)
    q: F64  # (F, 5, 4) segment orientations
    root: F64  # (F, 3)


def motion(n: int, rate_hz: float, seed: int = 0, walk_mps: float = 0.3,
           amplitude: float = 1.0) -> SyntheticMotion:
    """``n`` samples at ``rate_hz`` of smooth random arm motion, with the root walking."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate_hz

    def wave(k: int, base: float, amp: float) -> F64:
        f = rng.uniform(0.15, 0.6, size=k)
        ph = rng.uniform(0, 2 * np.pi, size=k)
        a = rng.uniform(0.5, 1.0, size=k)
        return np.asarray(base + amp * amplitude * np.sum(
            a[:, None] * np.sin(2 * np.pi * f[:, None] * t + ph[:, None]), axis=0) / k)

    yaw = wave(2, rng.uniform(-np.pi, np.pi), 0.8)
    lean = wave(2, 0.05, 0.15)
    q_t = quat.mul(quat.from_axis_angle([0, 0, 1], yaw), quat.from_axis_angle([0, 1, 0], lean))
    segs = [q_t]
    for side in (1.0, -1.0):
        flex = wave(3, 0.3, 1.2)  # shoulder flexion about the torso's y axis (forward reach)
        abd = wave(3, 0.25, 0.5) * side  # abduction about the torso's x axis
        rot = wave(2, 0.0, 0.4)
        q_ua_local = quat.mul(quat.mul(quat.from_axis_angle([1, 0, 0], -abd),
                                       quat.from_axis_angle([0, 1, 0], -flex)),
                              quat.from_axis_angle([0, 0, 1], rot))
        q_ua = quat.mul(q_t, q_ua_local)
        elbow = np.clip(wave(3, 0.9, 1.0), 0.05, 2.4)
        q_fa = quat.mul(q_ua, quat.from_axis_angle([0, 1, 0], -elbow))
        segs += [q_ua, q_fa]
    q = np.stack(segs, axis=1)
    heading = wave(1, rng.uniform(-np.pi, np.pi), 1.5)
    speed = walk_mps * (0.5 + 0.5 * np.sin(2 * np.pi * 0.1 * t + rng.uniform(0, 6)))
    vx = speed * np.cos(heading)
    vy = speed * np.sin(heading)
    root = np.stack([np.cumsum(vx) / rate_hz, np.cumsum(vy) / rate_hz,
                     np.full(n, 1.0) + 0.01 * np.sin(2 * np.pi * 1.8 * t)], axis=1)
    return SyntheticMotion(t, quat.normalize(q), root)


def look_at(eye: F64, target: F64, focal_px: float = 800.0,
            size: tuple[int, int] = (720, 576)) -> CameraModel:
    """A pinhole camera at ``eye`` looking at ``target`` (world z up), OpenCV axes."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])
    t = -r @ eye
    k = np.array([[focal_px, 0, size[0] / 2], [0, focal_px, size[1] / 2], [0, 0, 1.0]])
    p = k @ np.concatenate([r, t[:, None]], axis=1)
    return CameraModel(P=p / np.linalg.norm(p[2, :3]), method="synthetic", K=k,
                       dist=np.zeros(5), R=r, t=t)


def ceiling_camera(seed: int = 0) -> CameraModel:
    """A CCTV-like camera 2.6-3.0 m up, 3.5-5 m away, looking down at the origin."""
    rng = np.random.default_rng(seed + 1000)
    az = rng.uniform(-np.pi, np.pi)
    d = rng.uniform(3.5, 5.0)
    h = rng.uniform(2.6, 3.0)
    return look_at(np.array([d * np.cos(az), d * np.sin(az), h]), np.array([0.0, 0.0, 1.1]),
                   focal_px=rng.uniform(650, 900))


_LIMBS = ((0, 1), (1, 2), (1, 5), (2, 3), (3, 4), (5, 6), (6, 7))
_COLOURS = ((60, 60, 200), (200, 80, 40), (40, 160, 60), (60, 60, 200), (200, 80, 40),
            (40, 160, 60))


def background(size: tuple[int, int] = (720, 576), seed: int = 0) -> NDArray[np.uint8]:
    """A textured static room-like background (BGR)."""
    rng = np.random.default_rng(seed)
    w, h = size
    img = np.full((h, w, 3), 110, np.uint8)
    import cv2

    for _ in range(40):
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        c = tuple(int(v) for v in rng.integers(60, 200, 3))
        cv2.rectangle(img, (x, y), (x + int(rng.integers(10, 120)), y + int(rng.integers(10, 80))),
                      c, -1)
    return img


def render(camera: CameraModel, joints: F64, bg: NDArray[np.uint8], rng: np.random.Generator,
           noise: float = 4.0) -> NDArray[np.uint8]:
    """Draw the body of model joints (8, 3) as thick limbs with distinct joint blobs over ``bg``."""
    import cv2

    img = bg.copy()
    uv = camera.project(joints)
    scale = float(camera.jacobian_scale(joints[1]))
    for a, b in _LIMBS:
        cv2.line(img, tuple(int(v) for v in uv[a]), tuple(int(v) for v in uv[b]),
                 (150, 130, 120), max(2, int(0.08 * scale)), cv2.LINE_AA)
    for i, c in enumerate(_COLOURS):
        p = tuple(int(v) for v in uv[2 + i])
        r = max(3, int(0.06 * scale))
        cv2.circle(img, p, r, c, -1, cv2.LINE_AA)
        cv2.circle(img, p, max(1, r // 2), (240, 240, 240), -1, cv2.LINE_AA)
    noisy = img.astype(np.int16) + rng.normal(0, noise, img.shape).astype(np.int16)
    return np.clip(noisy, 0, 255).astype(np.uint8)


def drifting_scene(n: int = 90, seed: int = 3, walk_mps: float = 0.2,
                   drift_dps: tuple[float, ...] = (0.5, 10.0, -10.0, 10.0, -10.0)
                   ) -> tuple[SyntheticMotion, CameraModel, F64, F64, F64]:
    """A test scene: ``n`` frames at 25 Hz of :func:`motion`, the :func:`ceiling_camera`, and IMU
    orientations whose headings drift at ``drift_dps`` deg/s per segment (SEGMENTS order).

    Returns (motion, camera, q_imu (n, 5, 4), joints (n, 8, 3), the tracked joints' pixels
    (n, 6, 2)).
    """
    from edge.skeleton import Skeleton

    m = motion(n, 25.0, seed=seed, walk_mps=walk_mps)
    cam = ceiling_camera(seed)
    drift = np.radians(np.asarray(drift_dps, dtype=np.float64))
    q_imu = quat.mul(quat.from_axis_angle([0, 0, 1], drift[None] * m.t_s[:, None]), m.q)
    J = Skeleton(SUBJECT).forward(m.q, m.root)
    return m, cam, q_imu, J, cam.project(J[:, 2:])
