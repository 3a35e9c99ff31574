"""Quaternion maths shared by every layer.

Conventions (../DESIGN.md): scalar first ``[w, x, y, z]``, Hamilton product, unit norm, float64,
shape ``(..., 4)``. A frame's orientation ``q`` maps local vectors to the world:
``v_world = q v_local q*``. All functions broadcast over leading axes and never modify inputs.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

IDENTITY: F64 = np.array([1.0, 0.0, 0.0, 0.0])


def as_quat(q: ArrayLike) -> F64:
    """Return ``q`` as a float64 array of shape (..., 4); raises ValueError on a wrong shape."""
    a = np.asarray(q, dtype=np.float64)
    if a.shape[-1:] != (4,):
        raise ValueError(f"quaternion must have a last axis of 4, got shape {a.shape}")
    return a


def normalize(q: ArrayLike) -> F64:
    """Unit quaternion(s); a zero quaternion raises ValueError."""
    a = as_quat(q)
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    if np.any(n == 0.0):
        raise ValueError("cannot normalise a zero quaternion")
    return a / n


def conj(q: ArrayLike) -> F64:
    """Conjugate (the inverse of a unit quaternion)."""
    a = as_quat(q)
    return a * np.array([1.0, -1.0, -1.0, -1.0])


def mul(p: ArrayLike, q: ArrayLike) -> F64:
    """Hamilton product ``p * q`` (apply q first, then p, when used as rotations)."""
    a = as_quat(p)
    b = as_quat(q)
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def rotate(q: ArrayLike, v: ArrayLike) -> F64:
    """Rotate vector(s) ``v`` (..., 3) from the local frame to the world: ``q v q*``."""
    a = as_quat(q)
    vec = np.asarray(v, dtype=np.float64)
    w = a[..., :1]
    u = a[..., 1:]
    t = 2.0 * np.cross(u, vec)
    return vec + w * t + np.cross(u, t)


def rotate_inv(q: ArrayLike, v: ArrayLike) -> F64:
    """Rotate world vector(s) into the local frame: ``q* v q``."""
    return rotate(conj(q), v)


def to_matrix(q: ArrayLike) -> F64:
    """Rotation matrix (..., 3, 3) with ``R @ v_local = v_world``."""
    a = normalize(q)
    w, x, y, z = np.moveaxis(a, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def from_matrix(m: ArrayLike) -> F64:
    """Unit quaternion (w >= 0) from rotation matrix/matrices (..., 3, 3)."""
    r = np.asarray(m, dtype=np.float64)
    shape = r.shape[:-2]
    r = r.reshape(-1, 3, 3)
    out = np.empty((r.shape[0], 4))
    tr = np.trace(r, axis1=1, axis2=2)
    for i in range(r.shape[0]):
        mm = r[i]
        if tr[i] > 0:
            s = 2.0 * np.sqrt(tr[i] + 1.0)
            out[i] = [0.25 * s, (mm[2, 1] - mm[1, 2]) / s, (mm[0, 2] - mm[2, 0]) / s,
                      (mm[1, 0] - mm[0, 1]) / s]
        elif mm[0, 0] > mm[1, 1] and mm[0, 0] > mm[2, 2]:
            s = 2.0 * np.sqrt(1.0 + mm[0, 0] - mm[1, 1] - mm[2, 2])
            out[i] = [(mm[2, 1] - mm[1, 2]) / s, 0.25 * s, (mm[0, 1] + mm[1, 0]) / s,
                      (mm[0, 2] + mm[2, 0]) / s]
        elif mm[1, 1] > mm[2, 2]:
            s = 2.0 * np.sqrt(1.0 + mm[1, 1] - mm[0, 0] - mm[2, 2])
            out[i] = [(mm[0, 2] - mm[2, 0]) / s, (mm[0, 1] + mm[1, 0]) / s, 0.25 * s,
                      (mm[1, 2] + mm[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + mm[2, 2] - mm[0, 0] - mm[1, 1])
            out[i] = [(mm[1, 0] - mm[0, 1]) / s, (mm[0, 2] + mm[2, 0]) / s,
                      (mm[1, 2] + mm[2, 1]) / s, 0.25 * s]
    out = canonical(normalize(out))
    return out.reshape(shape + (4,))


def canonical(q: ArrayLike) -> F64:
    """The same rotation with a non-negative scalar part (q and -q are one rotation)."""
    a = as_quat(q)
    return np.where(a[..., :1] < 0, -a, a)


def from_axis_angle(axis: ArrayLike, angle_rad: ArrayLike) -> F64:
    """Quaternion for a rotation of ``angle_rad`` about ``axis`` (normalised here)."""
    ax = np.asarray(axis, dtype=np.float64)
    ax = ax / np.linalg.norm(ax, axis=-1, keepdims=True)
    half = 0.5 * np.asarray(angle_rad, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * ax], axis=-1)


def from_rotvec(rv: ArrayLike) -> F64:
    """Quaternion from rotation vector(s) (..., 3) in rad (exponential map)."""
    v = np.asarray(rv, dtype=np.float64)
    theta = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * theta
    # sin(x/2)/x with its Taylor series near zero so tiny rotations stay exact.
    small = theta < 1e-8
    k = np.where(small, 0.5 - theta**2 / 48.0, np.sin(half) / np.where(small, 1.0, theta))
    return np.concatenate([np.cos(half), k * v], axis=-1)


def to_rotvec(q: ArrayLike) -> F64:
    """Rotation vector(s) (..., 3) in rad, angle in [0, pi] (logarithmic map)."""
    a = canonical(normalize(q))
    w = np.clip(a[..., :1], -1.0, 1.0)
    u = a[..., 1:]
    s = np.linalg.norm(u, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-12
    # Near identity w ~ 1 and angle/s -> 2/w ~ 2.
    k = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return k * u


def angle(q: ArrayLike) -> F64:
    """Rotation angle in rad of (unit) quaternion(s), in [0, pi]."""
    a = as_quat(q)
    # atan2 keeps full precision for tiny angles, where arccos(w) does not.
    return 2.0 * np.arctan2(np.linalg.norm(a[..., 1:], axis=-1), np.abs(a[..., 0]))


def angle_between(p: ArrayLike, q: ArrayLike) -> F64:
    """Angle in rad of the rotation taking ``q`` to ``p`` (0 when they are one rotation)."""
    return angle(mul(p, conj(q)))


def from_two_vectors(a: ArrayLike, b: ArrayLike) -> F64:
    """Shortest-arc unit quaternion rotating direction ``a`` onto direction ``b``."""
    u = np.asarray(a, dtype=np.float64)
    v = np.asarray(b, dtype=np.float64)
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    d = np.sum(u * v, axis=-1, keepdims=True)
    c = np.cross(u, v)
    q = np.concatenate([1.0 + d, c], axis=-1)
    # Antiparallel: any axis orthogonal to u.
    anti = (1.0 + d[..., 0]) < 1e-12
    if np.any(anti):
        ortho = np.cross(u, np.array([1.0, 0.0, 0.0]))
        bad = np.linalg.norm(ortho, axis=-1) < 1e-6
        ortho = np.where(bad[..., None], np.cross(u, np.array([0.0, 1.0, 0.0])), ortho)
        q = np.where(anti[..., None], np.concatenate([np.zeros_like(d), ortho], -1), q)
    return normalize(q)


def slerp(p: ArrayLike, q: ArrayLike, t: ArrayLike) -> F64:
    """Spherical interpolation from ``p`` (t=0) to ``q`` (t=1) along the short arc."""
    a = normalize(p)
    b = normalize(q)
    tt = np.asarray(t, dtype=np.float64)[..., None]
    d = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(d < 0, -b, b)
    rel = mul(conj(a), b)
    return normalize(mul(a, from_rotvec(to_rotvec(rel) * tt)))


def yaw(q: ArrayLike) -> F64:
    """Heading angle in rad about the world z axis (ENU: 0 = x east, positive counter-clockwise)."""
    a = as_quat(q)
    w, x, y, z = np.moveaxis(a, -1, 0)
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
