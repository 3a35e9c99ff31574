"""The camera: projection matrix by normalised DLT, or known intrinsics plus PnP (paper Sec. II.B).

The paper finds the 3x4 projection matrix ``P`` by the direct linear transformation from 3D points
of the IMU pose and the matching 2D points, and projects with Eq. 1:
``[x, y, 1]' = P X / (P X)_3``. Here:

* :func:`dlt` is Hartley's normalised DLT (Hartley & Zisserman, *Multiple View Geometry*, 2nd ed.,
  Alg. 7.1): points are translated to their centroid and scaled (2D mean distance sqrt 2, 3D
  sqrt 3) before the SVD, which is what makes the algebraic solution usable with pixel-sized
  coordinates.
* :func:`dlt_free_root` solves the same problem when the 3D points are known only relative to a
  root that moves by an unknown amount between frames. That is the real situation: the IMUs give
  the body's orientations but not where the subject stands. With ``x ~ M X_rel + m_f`` (``M`` the
  left 3x3 of P, ``m_f = M r_f + p4`` per frame ``f``), the unknowns ``M`` and every ``m_f`` enter
  linearly, so one SVD solves them all; the world origin is put at the first frame's root and the
  roots follow as ``r_f = M^-1 (m_f - m_0)``. One frame's six joints are nearly coplanar (and with a
  free translation they fix nothing), so frames are accumulated while the subject moves its arms
  (:class:`DltAccumulator`), and the conditioning is checked before anything is returned.
* :func:`pinhole_free_root` (what :class:`DltAccumulator` uses once it knows the image size) fits
  a physical camera instead: zero skew, square pixels, centred principal point, bounded field of
  view; rotation from a robust scaled-orthographic fit (:func:`weak_perspective_rotation`,
  :func:`weak_perspective_headings`), then a robust refinement of focal length, pose, roots and
  arm heading offsets with cheirality (the subject in front) and :class:`CameraPrior` (a ward
  camera above the subject, looking down, at a typical height, level). The linear free-root DLT
  is too ill-conditioned with tracker noise to start it (its cameras landed inside the body).
* :func:`pnp` (and :func:`pnp_free_root`) use intrinsics from a checkerboard calibration
  (``kinefuse calibrate camera``) and solve only the pose.

Degenerate input raises :class:`CameraModelError` with a message that says what is wrong and what
to do. Everything is pure numpy (OpenCV only for solvePnP / undistortPoints).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]


class CameraModelError(ValueError):
    """The correspondences cannot determine a camera (too few, degenerate, or inconsistent)."""


# --- normalisation (Hartley) ---------------------------------------------------------------------
def _norm_2d(x: F64) -> F64:
    """3x3 similarity taking 2D points to centroid 0 and mean distance sqrt(2)."""
    c = x.mean(axis=0)
    d = np.mean(np.linalg.norm(x - c, axis=1))
    if not np.isfinite(d) or d < 1e-9:
        raise CameraModelError("all 2D points coincide: the image points carry no information")
    s = np.sqrt(2.0) / d
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def _norm_3d(xyz: F64) -> F64:
    """4x4 similarity taking 3D points to centroid 0 and mean distance sqrt(3)."""
    c = xyz.mean(axis=0)
    d = np.mean(np.linalg.norm(xyz - c, axis=1))
    if not np.isfinite(d) or d < 1e-9:
        raise CameraModelError("all 3D points coincide: the pose carries no information")
    s = np.sqrt(3.0) / d
    u = np.eye(4) * s
    u[3, 3] = 1.0
    u[:3, 3] = -s * c
    return u


def _h(x: F64) -> F64:
    return np.concatenate([x, np.ones(x.shape[:-1] + (1,))], axis=-1)


def spread_ratio(points: ArrayLike, groups: ArrayLike | None = None) -> float:
    """How far from planar a 3D point set is: smallest / largest singular value of the centred set.

    With ``groups`` (one integer per point), each group is centred on its own mean first (what a
    free per-frame translation can absorb does not count). 0 means coplanar (or collinear).
    """
    p = np.asarray(points, dtype=np.float64)
    if groups is None:
        c = p - p.mean(axis=0)
    else:
        g = np.asarray(groups)
        c = p.copy()
        for k in np.unique(g):
            sel = g == k
            c[sel] -= p[sel].mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False)
    return float(sv[-1] / sv[0]) if sv[0] > 0 else 0.0


# --- the camera ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera: ``P`` (3, 4) world metres -> pixels, plus what produced it.

    ``K``/``dist``/``R``/``t`` are set when intrinsics are known (PnP); then :meth:`project` applies
    the lens distortion too. ``rms_px`` is the reprojection RMS error on the calibration points.
    """

    P: F64
    rms_px: float = float("nan")
    n_points: int = 0
    method: str = "dlt"
    K: F64 | None = None
    dist: F64 | None = None
    R: F64 | None = None
    t: F64 | None = None

    def project(self, xyz: ArrayLike) -> F64:
        """Pixels (..., 2) of world points (..., 3): paper Eq. 1 (plus distortion when known)."""
        X = np.asarray(xyz, dtype=np.float64)
        dist, r, t, k = self.dist, self.R, self.t, self.K
        if dist is not None and r is not None and t is not None and k is not None \
                and np.any(dist != 0):
            xc = X @ r.T + t
            xn = xc[..., :2] / xc[..., 2:3]
            xd = distort_normalised(xn, dist)
            return np.asarray(xd @ k[:2, :2].T + k[:2, 2], dtype=np.float64)
        ph = X @ self.P[:, :3].T + self.P[:, 3]
        return ph[..., :2] / ph[..., 2:3]

    def depth(self, xyz: ArrayLike) -> F64:
        """Signed depth (..., ) of world points along the optical axis (positive in front), m."""
        X = np.asarray(xyz, dtype=np.float64)
        m = self.P[:, :3]
        w = X @ self.P[2, :3] + self.P[2, 3]
        # Hartley & Zisserman Eq. 6.15: depth = sign(det M) w / (T |m3|), T = 1 for inhomogeneous X
        return np.sign(np.linalg.det(m)) * w / np.linalg.norm(m[2])

    def reprojection_errors(self, xyz: ArrayLike, uv: ArrayLike) -> F64:
        """Pixel distance (...,) between projected ``xyz`` and observed ``uv``."""
        return np.asarray(np.linalg.norm(self.project(xyz) - np.asarray(uv, dtype=np.float64),
                                         axis=-1), dtype=np.float64)

    def decompose(self) -> tuple[F64, F64, F64]:
        """(K, R, C): intrinsics (K[2,2] = 1, positive focal lengths), rotation, camera centre."""
        return decompose(self.P)

    @functools.cached_property
    def focal_px(self) -> float:
        """Mean focal length in pixels (from the RQ decomposition)."""
        k, _, _ = self.decompose()
        return float(0.5 * (abs(k[0, 0]) + abs(k[1, 1])))

    @functools.cached_property
    def centre(self) -> F64:
        """Camera centre in the world (m): the right null vector of P."""
        return np.asarray(-np.linalg.solve(self.P[:, :3], self.P[:, 3]))

    def jacobian_scale(self, xyz: ArrayLike) -> F64:
        """Pixels per metre at world points (..., 3), for a displacement across the viewing ray
        (measured through the projection itself, so it holds for any 3x4 camera)."""
        X = np.asarray(xyz, dtype=np.float64)
        ray = X - self.centre
        u = np.cross(ray, [0.0, 0.0, 1.0])
        n = np.linalg.norm(u, axis=-1, keepdims=True)
        u = np.where(n > 1e-9, u / np.maximum(n, 1e-12), [1.0, 0.0, 0.0])
        step = 0.05
        d = self.project(X + step * u) - self.project(X)
        return np.asarray(np.linalg.norm(d, axis=-1) / step, dtype=np.float64)


def distort_normalised(xn: F64, dist: ArrayLike) -> F64:
    """OpenCV's radial-tangential model (k1, k2, p1, p2[, k3]) on normalised coordinates."""
    d = np.zeros(5)
    dd = np.asarray(dist, dtype=np.float64).ravel()
    d[: min(5, dd.size)] = dd[:5]
    k1, k2, p1, p2, k3 = d
    x, y = xn[..., 0], xn[..., 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def decompose(P: ArrayLike) -> tuple[F64, F64, F64]:
    """RQ-decompose ``P = K [R | -R C]`` into (K, R, C) with a positive-diagonal K, K[2,2] = 1."""
    p = np.asarray(P, dtype=np.float64)
    m = p[:, :3]
    if abs(np.linalg.det(m)) < 1e-12 * np.linalg.norm(m) ** 3:
        raise CameraModelError(
            "projection matrix has a singular left 3x3 block (camera at infinity)")
    c = -np.linalg.solve(m, p[:, 3])
    if np.linalg.det(m) < 0:
        m = -m
    k, r = scipy.linalg.rq(m)
    s = np.diag(np.sign(np.diag(k)))
    k = k @ s
    r = s @ r
    return (np.asarray(k / k[2, 2], dtype=np.float64), np.asarray(r, dtype=np.float64),
            np.asarray(c, dtype=np.float64))


def _check_inputs(xyz: ArrayLike, uv: ArrayLike) -> tuple[F64, F64]:
    X = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    x = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if X.shape[0] != x.shape[0]:
        raise CameraModelError(f"{X.shape[0]} 3D points but {x.shape[0]} 2D points")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(x))):
        raise CameraModelError("correspondences contain NaN or infinite values")
    return X, x


def _rms(cam: CameraModel, X: F64, x: F64) -> float:
    return float(np.sqrt(np.mean(cam.reprojection_errors(X, x) ** 2)))


def dlt(xyz: ArrayLike, uv: ArrayLike, min_spread: float = 0.05) -> CameraModel:
    """Normalised DLT from N >= 6 correspondences of world points (N, 3) m and pixels (N, 2).

    Raises CameraModelError when there are fewer than 6 points, when the 3D points are (nearly)
    coplanar (``spread_ratio < min_spread``) or when the solution is not unique.
    """
    X, x = _check_inputs(xyz, uv)
    if X.shape[0] < 6:
        raise CameraModelError(f"DLT needs at least 6 correspondences, got {X.shape[0]}")
    ratio = spread_ratio(X)
    if ratio < min_spread:
        raise CameraModelError(
            f"3D points are nearly coplanar (spread ratio {ratio:.3f} < {min_spread}): a plane "
            "does not determine a 3x4 camera; collect points from more varied poses")
    t2 = _norm_2d(x)
    u3 = _norm_3d(X)
    xn = _h(x) @ t2.T
    Xn = _h(X) @ u3.T
    n = X.shape[0]
    a = np.zeros((2 * n, 12))
    a[0::2, 0:4] = Xn
    a[0::2, 8:12] = -xn[:, 0:1] * Xn
    a[1::2, 4:8] = Xn
    a[1::2, 8:12] = -xn[:, 1:2] * Xn
    _, sv, vt = np.linalg.svd(a)
    _check_null_space(sv)
    pn = vt[-1].reshape(3, 4)
    p = np.linalg.solve(t2, pn @ u3)
    p = _orient(p, X)
    cam = CameraModel(P=p / np.linalg.norm(p[2, :3]), n_points=n, method="dlt")
    return CameraModel(P=cam.P, rms_px=_rms(cam, X, x), n_points=n, method="dlt")


def _check_null_space(sv: F64) -> None:
    # A unique solution has one singular value far below the rest; two small ones mean a whole
    # family of cameras fits (e.g. points on one plane or one line).
    if sv.size < 2 or sv[-2] < 1e-6 * sv[0]:
        raise CameraModelError(
            "the DLT system is rank deficient (more than one camera fits these points); the "
            "points are degenerate: collect more varied poses")


def _orient(p: F64, X: F64) -> F64:
    """Choose the sign of a homogeneous P so the points lie in front of the camera."""
    w = _h(X) @ p[2]
    if np.sign(np.linalg.det(p[:, :3])) * np.median(w) < 0:
        return -p
    return p


@dataclass(frozen=True)
class FreeRootSolution:
    """A camera found with per-frame unknown root translations.

    ``roots`` (F, 3) are the roots of the calibration frames in the camera's world frame, whose
    origin is the first frame's root (the IMUs cannot say where the subject stood, so the world
    is anchored to where the subject was when calibration began); ``frames`` their frame ids.
    """

    camera: CameraModel
    roots: F64
    frames: tuple[int, ...]
    per_point_error_px: F64 = field(default_factory=lambda: np.zeros(0))
    #: heading offsets (rad) of the four arm segments relative to the torso, when estimated
    heading_rad: F64 | None = None
    #: the refinement's final cost (half the sum of squared residuals, priors included)
    cost: float = float("nan")


def _free_root_system(Xr: F64, xn: F64, fidx: NDArray[np.int64], nf: int) -> F64:
    n = Xr.shape[0]
    a = np.zeros((2 * n, 9 + 3 * nf))
    rows = np.arange(n)
    # unknowns: M row 1 (0:3), row 2 (3:6), row 3 (6:9), then m_f (3 each)
    a[2 * rows, 0:3] = Xr
    a[2 * rows, 6:9] = -xn[:, 0:1] * Xr
    a[2 * rows + 1, 3:6] = Xr
    a[2 * rows + 1, 6:9] = -xn[:, 1:2] * Xr
    base = 9 + 3 * fidx
    a[2 * rows, base] = 1.0
    a[2 * rows, base + 2] = -xn[:, 0]
    a[2 * rows + 1, base + 1] = 1.0
    a[2 * rows + 1, base + 2] = -xn[:, 1]
    return a


def dlt_free_root(xyz_rel: ArrayLike, uv: ArrayLike, frame_ids: ArrayLike,
                  min_spread: float = 0.05, min_frames: int = 3) -> FreeRootSolution:
    """Normalised DLT when each frame's root translation is unknown.

    ``xyz_rel`` (N, 3) are joint positions relative to the root (world orientation, metres), ``uv``
    (N, 2) their pixels and ``frame_ids`` (N,) which frame each belongs to. Needs >= ``min_frames``
    frames with >= 3 points each, and points that are not coplanar once every frame is centred.
    """
    X, x = _check_inputs(xyz_rel, uv)
    fid = np.asarray(frame_ids).reshape(-1)
    if fid.shape[0] != X.shape[0]:
        raise CameraModelError(f"{fid.shape[0]} frame ids for {X.shape[0]} points")
    _, inv0, counts = np.unique(fid, return_inverse=True, return_counts=True)
    keep = counts[inv0] >= 3
    X, x = X[keep], x[keep]
    frames, inv = np.unique(fid[keep], return_inverse=True)
    nf = frames.size
    if nf < min_frames:
        raise CameraModelError(
            f"free-root DLT needs at least {min_frames} frames with 3+ joints each, got {nf}")
    if X.shape[0] < 6 + nf:
        raise CameraModelError(f"too few points ({X.shape[0]}) for {nf} frames")
    ratio = spread_ratio(X, inv)
    if ratio < min_spread:
        raise CameraModelError(
            f"the body poses seen so far are too alike (spread ratio {ratio:.3f} < {min_spread}): "
            "six joints of one pose are nearly coplanar and a moving root hides their offset; "
            "keep collecting while the subject moves the arms")
    t2 = _norm_2d(x)
    # 3D: scale only (a translation of relative points would be absorbed by the m_f anyway, but
    # keeping the origin at the root keeps r_f interpretable).
    s3 = np.sqrt(3.0) / np.mean(np.linalg.norm(X, axis=1))
    xn = _h(x) @ t2.T
    xn = xn[:, :2] / xn[:, 2:3]
    a = _free_root_system(s3 * X, xn, inv, nf)
    _, sv, vt = np.linalg.svd(a, full_matrices=False)
    _check_null_space(sv)
    v = vt[-1]
    m_n = v[:9].reshape(3, 3)
    mf_n = v[9:].reshape(nf, 3)
    # undo the normalisation: P_f = T^-1 [M s3 | m_f]
    t2i = np.linalg.inv(t2)
    m = t2i @ (m_n * s3)
    mf = mf_n @ t2i.T
    p0 = np.concatenate([m, mf[0:1].T], axis=1)
    if abs(np.linalg.det(m)) < 1e-12:
        raise CameraModelError("free-root DLT gave a singular camera; collect more varied poses")
    roots = np.linalg.solve(m, (mf - mf[0]).T).T
    Xw = X + roots[inv]
    p0 = _orient(p0, Xw)
    p0 = p0 / np.linalg.norm(p0[2, :3])
    cam0 = CameraModel(P=p0, n_points=X.shape[0], method="dlt_free_root")
    err = cam0.reprojection_errors(Xw, x)
    cam = CameraModel(P=p0, rms_px=float(np.sqrt(np.mean(err**2))), n_points=X.shape[0],
                      method="dlt_free_root")
    return FreeRootSolution(cam, roots, tuple(int(f) for f in frames), err)


def heading_corrected(X: F64, bones: F64 | None, bone_seg: NDArray[np.int64] | None,
                      delta: F64) -> F64:
    """Points (N, 3) with each arm bone turned about the world vertical by its segment's
    ``delta`` (rad, indexed by SEGMENTS; index 0, the torso, is the reference and not used)."""
    if bones is None or bone_seg is None:
        return X
    d = np.concatenate([[0.0], delta])[bone_seg]  # (N, 2)
    c, s = np.cos(d) - 1.0, np.sin(d)
    bx, by = bones[..., 0], bones[..., 1]
    corr = np.stack([c * bx - s * by, s * bx + c * by, np.zeros_like(bx)], axis=-1)
    return np.asarray(X + corr.sum(axis=1))


def refine_free_root(sol: FreeRootSolution, xyz_rel: ArrayLike, uv: ArrayLike,
                     frame_ids: ArrayLike, floor_sigma_m: float | None = 0.05,
                     pixel_sigma: float = 2.0, bones: ArrayLike | None = None,
                     bone_seg: ArrayLike | None = None, robust_px: float = 1.5,
                     heading_sigma_rad: float = 1.0) -> FreeRootSolution:
    """Minimise the geometric reprojection error over P and the roots (robust, soft-L1 loss).

    The algebraic DLT weights points unevenly and is sensitive to pixel noise; this refinement
    (Hartley & Zisserman Sec. 7.2, the "gold standard" after a DLT start) fixes that. With
    ``floor_sigma_m`` the roots' heights are softly tied to the first frame's (the subject walks on
    a flat floor), which settles the depth/scale ambiguity a distant camera leaves.

    With ``bones`` (N, 2, 3) and ``bone_seg`` (N, 2) (see :meth:`Skeleton.arm_bones`), four
    heading offsets of the arm segments relative to the torso are estimated too
    (``FreeRootSolution.heading_rad``): a magnetometer near furniture or with uncalibrated hard
    iron gives each IMU its own heading error of tens of degrees, which would otherwise bend the
    camera. ``heading_sigma_rad`` is their soft prior around 0.
    """
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    X, x = _check_inputs(xyz_rel, uv)
    fid = np.asarray(frame_ids).reshape(-1)
    fmap = {f: i for i, f in enumerate(sol.frames)}
    sel = np.array([f in fmap for f in fid])
    X, x = X[sel], x[sel]
    B = None if bones is None else np.asarray(bones, dtype=np.float64).reshape(-1, 2, 3)[sel]
    S = None if bone_seg is None else np.asarray(bone_seg, dtype=np.int64).reshape(-1, 2)[sel]
    nh = 4 if B is not None else 0
    idx = np.array([fmap[f] for f in fid[sel]])
    nf = len(sol.frames)
    p0 = sol.camera.P / np.linalg.norm(sol.camera.P)
    h0 = sol.heading_rad if (nh and sol.heading_rad is not None) else np.zeros(nh)
    z0 = np.concatenate([p0.ravel(), sol.roots[1:].ravel(), h0])
    n = X.shape[0]
    nr = 3 * (nf - 1)

    def fun(z: F64) -> F64:
        p = z[:12].reshape(3, 4)
        roots = np.concatenate([np.zeros((1, 3)), z[12:12 + nr].reshape(-1, 3)])
        Xc = heading_corrected(X, B, S, z[12 + nr:]) if nh else X
        Xw = Xc + roots[idx]
        ph = Xw @ p[:, :3].T + p[:, 3]
        r = ((ph[:, :2] / ph[:, 2:3]) - x).ravel() / pixel_sigma
        extra = [np.array([np.sum(p * p) - 1.0])]  # fixes the homogeneous scale
        if floor_sigma_m is not None:
            extra.append(roots[1:, 2] / floor_sigma_m)
        if nh:
            extra.append(z[12 + nr:] / heading_sigma_rad)
        return np.concatenate([r] + extra)

    m = 2 * n + 1 + (nf - 1 if floor_sigma_m is not None else 0) + nh
    sp = lil_matrix((m, 12 + nr + nh), dtype=int)
    rows = np.arange(n)
    sp[: 2 * n, :12] = 1
    for k in range(3):
        good = idx > 0
        cols = 12 + 3 * (idx[good] - 1) + k
        sp[2 * rows[good], cols] = 1
        sp[2 * rows[good] + 1, cols] = 1
    if nh:
        sp[: 2 * n, 12 + nr:] = 1
    sp[2 * n, :12] = 1
    row = 2 * n + 1
    if floor_sigma_m is not None:
        for f in range(1, nf):
            sp[row, 12 + 3 * (f - 1) + 2] = 1
            row += 1
    for k in range(nh):
        sp[row + k, 12 + nr + k] = 1
    # soft-L1 loss: a tracker that slipped during calibration pulls with a bounded force
    res = least_squares(fun, z0, jac_sparsity=sp, method="trf", x_scale="jac", max_nfev=300,
                        loss="soft_l1", f_scale=robust_px)
    p = res.x[:12].reshape(3, 4)
    roots = np.concatenate([np.zeros((1, 3)), res.x[12:12 + nr].reshape(-1, 3)])
    heading = res.x[12 + nr:] if nh else None
    Xw = (heading_corrected(X, B, S, heading) if heading is not None else X) + roots[idx]
    p = _orient(p, Xw)
    p = p / np.linalg.norm(p[2, :3])
    method = sol.camera.method if sol.camera.method.endswith("+refined") else \
        sol.camera.method + "+refined"
    cam0 = CameraModel(P=p, n_points=n, method=method)
    err = cam0.reprojection_errors(Xw, x)
    cam = CameraModel(P=p, rms_px=float(np.sqrt(np.mean(err**2))), n_points=n, method=method)
    return FreeRootSolution(cam, roots, sol.frames, err, heading)


def search_headings(P: ArrayLike, X: F64, x: F64, frame_ids: ArrayLike, bones: F64,
                    bone_seg: NDArray[np.int64], start: F64 | None = None,
                    step_deg: float = 10.0, robust_px: float = 20.0) -> F64:
    """Coarse 1-D searches of each arm segment's heading offset for a fixed camera.

    Upper arms first (they move the elbow and the hand), then forearms; each frame's root is
    re-solved for every candidate and the robust (capped) reprojection error is compared. This
    gives the joint refinement a start inside the right basin when the offsets are tens of
    degrees.
    """
    d = np.zeros(4) if start is None else np.array(start, dtype=np.float64)
    grid = np.radians(np.arange(-180.0, 180.0, step_deg))
    for k in (0, 2, 1, 3):  # segments 1 (lua), 3 (rua), 2 (lfa), 4 (rfa) in SEGMENTS order
        best, best_c = d[k], np.inf
        for g in grid:
            trial = d.copy()
            trial[k] = g
            _, _, err = roots_for_camera(P, heading_corrected(X, bones, bone_seg, trial), x,
                                         frame_ids)
            c = float(np.sum(np.minimum(err, robust_px) ** 2))
            if c < best_c:
                best, best_c = g, c
        d[k] = best
    return d


#: horizontal fields of view a room camera can have (deg): the focal-length bounds of the
#: self-calibration (a telephoto or a fisheye is not a ward camera)
HFOV_RANGE_DEG: tuple[float, float] = (30.0, 120.0)


def focal_bounds_px(width_px: int, hfov_range_deg: tuple[float, float] = HFOV_RANGE_DEG
                    ) -> tuple[float, float]:
    """(lowest, highest) focal length in pixels of the self-calibration for an image
    ``width_px`` wide: the widest and the narrowest horizontal field of view."""
    lo = 0.5 * width_px / np.tan(0.5 * np.radians(hfov_range_deg[1]))
    hi = 0.5 * width_px / np.tan(0.5 * np.radians(hfov_range_deg[0]))
    return float(lo), float(hi)


@dataclass(frozen=True)
class CameraPrior:
    """What is known of an installed room camera without a checkerboard: the soft priors and the
    cheirality margin of the self-calibration (:func:`pinhole_free_root`), in the IMUs' world
    (z up, metres, origin at the root of the first calibration frame).

    A few seconds of a nearly static body fix the camera's rotation and where the subject is in
    the image, but hardly the focal length: a wider lens nearer the subject and a narrower one
    farther away along the same viewing ray give nearly the same pixels (the dolly-zoom
    ambiguity; only the body's small depth extent, and walking along the floor, tell them
    apart), and a few pixels of tracker noise or IMU heading error decide between them. A room
    camera is mounted high, and its height above the subject's root says how far along that ray
    it is.

    ``height_above_root_m`` / ``height_sd_m``: the camera centre's height above the root (hip)
    at the first calibration frame. A ward camera hangs at 2.2-3.0 m (under a 2.5-3 m ceiling)
    and a standing adult's hip is 0.85-1.05 m high (0.53 x stature; Winter, *Biomechanics and
    Motor Control of Human Movement*, Fig. 4.1), hence 1.6 +- 0.4 m. An installer who measured
    the mounting height can narrow it (that height minus ~0.95 m, sd ~0.15 m). None: no prior.
    ``roll_sd_deg``: a camera is mounted level (its image rows horizontal); None: no prior.
    ``hfov_deg`` / ``focal_log_sd``: an optional weak prior on the focal length, log-normal
    about a horizontal field of view (e.g. 75 deg, sd 0.35 in log focal length: a factor 1.4,
    for a typical ward CCTV lens). Off by default (None: the 30-120 deg bounds only): measured,
    it moved none of the estimates that ran to a bound on the rig's data (the frames pull harder
    than such a prior) and it biased a well-determined synthetic 50 deg camera by 0.6 m. Not
    used with known intrinsics.
    ``above_subject``: a hard constraint that the camera centre is higher than every calibration
    joint and looks down. With the arm IMUs' heading offsets unknown (they are estimated with
    the camera, and were 30-90 deg on the simulated rig), the body's forward extent is unknown,
    and a camera looking down at it and one looking up from below fit the joints about equally
    well (seen on four of six scenarios: the better fit was the upward one); for a ward camera
    only the first is real.
    ``min_depth_m``: cheirality: every calibration point at least this far in front of the
    camera. The projection cannot tell a point from its mirror through the camera centre, and
    without this the fitted camera put the subject 9-12 m behind it on two shipped scenarios.
    """

    height_above_root_m: float | None = 1.6
    height_sd_m: float = 0.4
    roll_sd_deg: float | None = 5.0
    hfov_deg: float | None = None
    focal_log_sd: float = 0.35
    above_subject: bool = True
    min_depth_m: float = 0.5

    def residuals(self, r: F64, t: F64) -> list[float]:
        """The prior's residuals (in standard deviations) for a camera rotation ``r`` (world ->
        camera) and translation ``t``."""
        out: list[float] = []
        if self.height_above_root_m is not None:
            c = -r.T @ t
            out.append((float(c[2]) - self.height_above_root_m) / self.height_sd_m)
        if self.roll_sd_deg is not None:
            # the image x axis (row 0 of r, in world coordinates) is horizontal when level
            out.append(float(np.arcsin(np.clip(r[0, 2], -1.0, 1.0)))
                       / np.radians(self.roll_sd_deg))
        return out

    def focal_residual(self, f_px: float, width_px: int) -> list[float]:
        """The focal-length prior's residual (sd) for a focal length ``f_px`` (px)."""
        if self.hfov_deg is None:
            return []
        f0 = 0.5 * width_px / np.tan(0.5 * np.radians(self.hfov_deg))
        return [float(np.log(f_px / f0)) / self.focal_log_sd]


#: no priors at all (the cheirality margin only)
NO_PRIOR = CameraPrior(height_above_root_m=None, roll_sd_deg=None, hfov_deg=None,
                       above_subject=False)


def _k(f: float, aspect: float, cx: float, cy: float) -> F64:
    return np.array([[f, 0.0, cx], [0.0, f * aspect, cy], [0.0, 0.0, 1.0]])


def _soft_l1(e: F64, c: float) -> F64:
    """Residuals whose squares are the soft-L1 loss ``2 c^2 (sqrt(1 + (e/c)^2) - 1)`` of ``e``
    (equal to ``e`` near 0, growing like ``sqrt(|e|)`` far out): the robust loss applied to the
    pixel residuals only, so that the priors stay Gaussian (scipy's ``loss=`` would bound the
    pull of a prior as much as that of a slipped tracker)."""
    return np.asarray(np.sign(e) * np.sqrt(2.0) * c * np.sqrt(np.sqrt(1.0 + (e / c) ** 2) - 1.0))


def _free_root_frames(X: F64, fid: NDArray[np.int64], min_spread: float,
                      min_frames: int = 3) -> NDArray[np.bool_]:
    """Which points to keep (frames with 3+ points); refuses (CameraModelError) input that
    cannot determine a camera with free per-frame roots."""
    if fid.shape[0] != X.shape[0]:
        raise CameraModelError(f"{fid.shape[0]} frame ids for {X.shape[0]} points")
    _, inv0, counts = np.unique(fid, return_inverse=True, return_counts=True)
    keep = counts[inv0] >= 3
    frames, inv = np.unique(fid[keep], return_inverse=True)
    if frames.size < min_frames:
        raise CameraModelError(
            f"the free-root camera needs at least {min_frames} frames with 3+ joints each, got "
            f"{frames.size}")
    if int(keep.sum()) < 6 + frames.size:
        raise CameraModelError(f"too few points ({int(keep.sum())}) for {frames.size} frames")
    ratio = spread_ratio(X[keep], inv)
    if ratio < min_spread:
        raise CameraModelError(
            f"the body poses seen so far are too alike (spread ratio {ratio:.3f} < {min_spread}): "
            "six joints of one pose are nearly coplanar and a moving root hides their offset; "
            "keep collecting while the subject moves the arms")
    return np.asarray(keep)


def weak_perspective_rotation(xyz_rel: F64, uv: F64, frame_ids: ArrayLike
                              ) -> tuple[F64, float, F64, tuple[int, ...]]:
    """The camera rotation from a scaled-orthographic fit shared by all frames.

    Each frame centred on its own mean, ``uv - mean ~ A (X - mean)`` with one 2x3 ``A`` for all
    frames: linear, and insensitive to the root moving (its image is each frame's mean) and to
    the focal length (which only scales ``A``). ``uv`` must be in isotropic pixels centred on
    the principal point. Iteratively reweighted (Huber) so that a slipped tracker does not tilt
    it. Returns (R world->camera, scale px/m, the image of each frame's root (F, 2), frames); the
    camera looks along R's third row, so depth is positive by construction (no mirror).
    Raises CameraModelError when the fit has rank < 2.
    """
    fid = np.asarray(frame_ids).reshape(-1)
    frames, inv = np.unique(fid, return_inverse=True)
    nf = frames.size
    Xm = _frame_means(xyz_rel, inv, nf)
    xm = _frame_means(uv, inv, nf)
    Xc, xc = xyz_rel - Xm[inv], uv - xm[inv]
    w = np.ones(Xc.shape[0])
    a: F64 = np.zeros((2, 3))
    for _ in range(6):
        sw = np.sqrt(w)[:, None]
        a = np.asarray(np.linalg.lstsq(Xc * sw, xc * sw, rcond=None)[0].T, dtype=np.float64)
        r = np.linalg.norm(xc - Xc @ a.T, axis=1)
        c = 1.345 * 1.4826 * float(np.median(r)) + 1e-9
        w = np.minimum(1.0, c / np.maximum(r, 1e-12))
    u, sv, vt = np.linalg.svd(a, full_matrices=False)
    if sv[1] < 1e-3 * sv[0]:
        raise CameraModelError(
            "the image motion of the joints is nearly one-dimensional: it does not determine the "
            "camera's rotation; keep collecting while the subject moves the arms")
    r12 = u @ vt
    rot = np.vstack([r12, np.cross(r12[0], r12[1])])
    s = float(sv.mean())
    b = xm - Xm @ (s * r12).T
    return np.asarray(rot), s, np.asarray(b), tuple(int(f) for f in frames)


def _frame_means(values: F64, inv: NDArray[np.int64], nf: int) -> F64:
    """The mean of the rows of ``values`` (N, D) per frame, ``inv`` (N,) giving each row's frame
    index in 0..nf-1 (every frame has at least one row)."""
    out = np.zeros((nf, values.shape[1]))
    np.add.at(out, inv, values)
    return out / np.bincount(inv, minlength=nf).astype(np.float64)[:, None]


def _flip_pitch(rot: F64) -> F64:
    """The rotation with the same image x axis whose optical axis is reflected in the horizontal
    plane (a camera looking down by the same angle instead of up, or the reverse): the one
    weak-perspective ambiguity left when the body's forward extent is unsure."""
    u = rot[2].copy()
    u[2] = 0.0
    n = np.linalg.norm(u)
    if n < 1e-9:
        return rot
    u /= n
    r2 = rot[1] - 2.0 * np.dot(rot[1], u) * u
    return np.vstack([rot[0], r2, np.cross(rot[0], r2)])


def _weak_scale_offsets(X: F64, q: F64, inv: NDArray[np.int64], nf: int, rot: F64
                        ) -> tuple[float, F64, F64]:
    """For a fixed rotation: the shared image scale, each frame's root image and the residuals
    (px) of the weak-perspective model."""
    p2 = X @ rot[:2].T
    pm = _frame_means(p2, inv, nf)
    qm = _frame_means(q, inv, nf)
    dp = p2 - pm[inv]
    s = float(np.sum(dp * (q - qm[inv])) / max(float(np.sum(dp * dp)), 1e-12))
    b = qm - s * pm
    return s, b, np.linalg.norm(q - s * p2 - b[inv], axis=1)


def weak_perspective_headings(X: F64, q: F64, frame_ids: ArrayLike, bones: F64 | None,
                              bone_seg: NDArray[np.int64] | None, look_down: bool | None,
                              rounds: int = 3, step_deg: float = 10.0, cap_px: float = 20.0
                              ) -> tuple[F64, float, F64, tuple[int, ...], F64 | None]:
    """:func:`weak_perspective_rotation` alternated with 1-D searches of the four arm heading
    offsets (as :func:`search_headings`, but on the linear weak-perspective model: cheap).

    ``look_down``: True keeps the optical axis pointing down (flipping the pitch with
    :func:`_flip_pitch` when a refit points it up), False up, None free. ``q`` are isotropic
    pixels about the principal point. Returns (R, scale px/m, root images (F, 2), frames,
    headings or None).
    """
    fid = np.asarray(frame_ids).reshape(-1)
    frames, inv = np.unique(fid, return_inverse=True)
    nf = frames.size

    def orient(r: F64) -> F64:
        if look_down is None or (r[2, 2] < 0) == look_down:
            return r
        return _flip_pitch(r)

    rot = orient(weak_perspective_rotation(X, q, fid)[0])
    h = np.zeros(4)
    if bones is None or bone_seg is None:
        s, b, _ = _weak_scale_offsets(X, q, inv, nf, rot)
        return rot, s, b, tuple(int(f) for f in frames), None
    grid = np.radians(np.arange(-180.0, 180.0, step_deg))
    for rnd in range(rounds):
        s, b, _ = _weak_scale_offsets(heading_corrected(X, bones, bone_seg, h), q, inv, nf, rot)
        p2s = s * rot[:2]
        for k in (0, 2, 1, 3):  # upper arms first (they move the elbow and the hand)
            costs = []
            for g in grid:
                trial = h.copy()
                trial[k] = g
                e = np.linalg.norm(q - heading_corrected(X, bones, bone_seg, trial) @ p2s.T
                                   - b[inv], axis=1)
                costs.append(float(np.sum(np.minimum(e, cap_px) ** 2)))
            h[k] = grid[int(np.argmin(costs))]
        Xh = heading_corrected(X, bones, bone_seg, h)
        if rnd < rounds - 1:
            rot = orient(weak_perspective_rotation(Xh, q, fid)[0])
    s, b, _ = _weak_scale_offsets(heading_corrected(X, bones, bone_seg, h), q, inv, nf, rot)
    return rot, s, b, tuple(int(f) for f in frames), h


def _weak_start(rot: F64, s: float, b: F64, frames: tuple[int, ...], k: F64, X: F64, x: F64,
                fid: NDArray[np.int64]) -> FreeRootSolution:
    """A perspective camera with intrinsics ``k`` and rotation ``rot`` placed so that the body
    has the fitted image scale ``s`` (depth f/s) and each frame's root its fitted image ``b``
    (isotropic pixels about the principal point)."""
    f = float(k[0, 0])
    z = f / s
    c = np.column_stack([b / s, np.full(len(frames), z)])  # each root in camera coordinates
    t = c[0]
    roots = (c - c[0]) @ rot  # R^T (c_f - c_0), row-wise
    fmap = {fr: i for i, fr in enumerate(frames)}
    Xw = X + roots[[fmap[int(v)] for v in fid]]
    cam = _pose_camera(k, np.zeros(5), rot, t, Xw, x, "pinhole_free_root")
    return FreeRootSolution(cam, roots, frames, cam.reprojection_errors(Xw, x))


def _in_front(sol: FreeRootSolution, X: F64, fid: NDArray[np.int64],
              min_depth_m: float) -> bool:
    """Cheirality: whether every calibration frame's body (its root-relative points, heading
    corrected by the caller, plus the frame's root) lies ``min_depth_m`` or more in front."""
    fmap = {int(f): i for i, f in enumerate(sol.frames)}
    on = np.array([int(f) in fmap for f in fid])
    if not on.any():
        return False
    Xw = X[on] + sol.roots[[fmap[int(f)] for f in fid[on]]]
    return bool(np.all(sol.camera.depth(Xw) >= min_depth_m * (1.0 - 1e-6)))


def _above(sol: FreeRootSolution, X: F64, fid: NDArray[np.int64], tol_m: float = 0.05) -> bool:
    """Whether the camera centre is higher than every calibration joint (``X`` heading
    corrected by the caller, plus each frame's root)."""
    fmap = {int(f): i for i, f in enumerate(sol.frames)}
    on = np.array([int(f) in fmap for f in fid])
    if not on.any():
        return False
    z = X[on, 2] + sol.roots[[fmap[int(f)] for f in fid[on]], 2]
    return bool(float(sol.camera.centre[2]) >= float(z.max()) - tol_m)


def pinhole_free_root(xyz_rel: ArrayLike, uv: ArrayLike, frame_ids: ArrayLike,
                      image_size: tuple[int, int], bones: ArrayLike | None = None,
                      bone_seg: ArrayLike | None = None, floor_sigma_m: float | None = 0.05,
                      min_spread: float = 0.05, outlier_px: float = 8.0,
                      K: ArrayLike | None = None, dist: ArrayLike | None = None,
                      prior: CameraPrior | None = None,
                      start_hfov_deg: Sequence[float] = (45.0, 65.0, 95.0)
                      ) -> FreeRootSolution:
    """A physically plausible camera (zero skew, square pixels, principal point at the image
    centre, subject in front) with per-frame free roots and, given ``bones``, the arm IMUs'
    heading offsets.

    A general 3x4 DLT fitted to a small, nearly static body explains the calibration frames
    perfectly and extrapolates badly (its K comes out with a large skew), and the linear
    free-root DLT is so ill-conditioned with tracker noise that its cameras land inside the body.
    Here the rotation comes from a robust scaled-orthographic fit
    (:func:`weak_perspective_rotation`), which puts the subject in front by construction; from
    it one start per focal length in ``start_hfov_deg`` (horizontal fields of view) is refined
    (:func:`refine_pinhole`, with the headings searched first when bones are given, then twice
    more on the inliers at ``outlier_px``), and the start with the lowest robust cost plus
    ``prior`` penalty (default :class:`CameraPrior`) whose subject is in front of it wins.
    Raises CameraModelError when the input is degenerate or no start keeps the subject in front.

    With known intrinsics ``K`` (and ``dist``; ``kinefuse calibrate camera``) the pixels are
    undistorted first, only the pose, the roots and the headings are estimated (one start, the
    height and roll priors still apply), and the returned camera carries ``K``/``dist`` (its
    :meth:`CameraModel.project` distorts).
    """
    import cv2

    X, x_obs = _check_inputs(xyz_rel, uv)
    fid = np.asarray(frame_ids).reshape(-1)
    pr = prior if prior is not None else CameraPrior()
    B = None if bones is None else np.asarray(bones, dtype=np.float64).reshape(-1, 2, 3)
    S = None if bone_seg is None else np.asarray(bone_seg, dtype=np.int64).reshape(-1, 2)
    keep = _free_root_frames(X, fid, min_spread)
    X, x_obs, fid = X[keep], x_obs[keep], fid[keep]
    if B is not None and S is not None:
        B, S = B[keep], S[keep]
    w, h = image_size
    kk = None if K is None else np.asarray(K, dtype=np.float64)
    dd = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    x = x_obs if kk is None else np.asarray(
        cv2.undistortPoints(x_obs.reshape(-1, 1, 2), kk, dd, P=kk).reshape(-1, 2),
        dtype=np.float64)
    if kk is not None:
        ks = [kk]
    else:
        ks = [_k(0.5 * w / np.tan(0.5 * np.radians(hf)), 1.0, w / 2.0, h / 2.0)
              for hf in start_hfov_deg]
    k_ref = ks[0]
    # isotropic pixels about the principal point (the weak fit needs no focal length)
    q = (x - k_ref[:2, 2]) * [1.0, k_ref[0, 0] / k_ref[1, 1]]
    weak = [weak_perspective_headings(X, q, fid, B, S, look_down=d)
            for d in ((True,) if pr.above_subject else (True, False))]
    best: tuple[float, FreeRootSolution, NDArray[np.bool_]] | None = None
    behind = 0
    for (rot, s, b, frames, h_weak), k_start in ((w_, k_) for w_ in weak for k_ in ks):
        sol = _weak_start(rot, s, b, frames, k_start, X, x, fid)
        if h_weak is not None:
            sol = FreeRootSolution(sol.camera, sol.roots, sol.frames, heading_rad=h_weak)
        sel = np.ones(X.shape[0], bool)
        for rnd, robust in enumerate((6.0, 3.0, 1.5)):
            if B is not None and S is not None and rnd == (0 if h_weak is None else 1):
                h0 = sol.heading_rad if sol.heading_rad is not None else np.zeros(4)
                hh = search_headings(sol.camera.P, X, x, fid, B, S, start=h0)
                sol = FreeRootSolution(sol.camera, roots_for_camera(
                    sol.camera.P, heading_corrected(X, B, S, hh), x, fid)[0],
                    tuple(int(v) for v in np.unique(fid)), heading_rad=hh)
            sol = refine_pinhole(sol, X[sel], x[sel], fid[sel], image_size,
                                 None if B is None else B[sel], None if S is None else S[sel],
                                 floor_sigma_m=floor_sigma_m, robust_px=robust, fixed_k=kk,
                                 prior=pr)
            Xc = heading_corrected(X, B, S, sol.heading_rad) if sol.heading_rad is not None else X
            err = roots_for_camera(sol.camera.P, Xc, x, fid, robust_px=outlier_px / 2.0)[2]
            last_sel = sel
            sel = err < max(outlier_px, 2.0 * robust)
            if sel.sum() < X.shape[0] // 2:
                sel = err <= np.median(err)
        Xc = heading_corrected(X, B, S, sol.heading_rad) if sol.heading_rad is not None else X
        c = sol.camera
        assert c.R is not None and c.t is not None
        # checked on every point of the solution's frames (the IMU pose of a point whose pixel
        # is an outlier is still the body), with 5 cm of slack for the barriers that acted on
        # the inliers only
        if not _in_front(sol, Xc, fid, pr.min_depth_m - 0.05) or (
                pr.above_subject and not _above(sol, Xc, fid, tol_m=0.05)):
            behind += 1
            continue
        score = float(np.sum(_soft_l1(err / 2.0, 1.5) ** 2)) + float(
            np.sum(np.square(pr.residuals(c.R, c.t))))
        if kk is None:
            score += float(np.sum(np.square(pr.focal_residual(c.focal_px, w))))
        if best is None or score < best[0]:
            best = (score, sol, last_sel)
    if best is None:
        raise CameraModelError(
            f"every camera that fits puts part of the subject behind it or nearer than "
            f"{pr.min_depth_m} m" + (" or below the camera" if pr.above_subject else "")
            + f" ({behind} starts); keep collecting while the subject moves")
    sol, inl = best[1], best[2]
    if kk is not None:
        # the same pose with the lens distortion put back, errors against the observed pixels
        c = sol.camera
        assert c.R is not None and c.t is not None
        fmap = {f: i for i, f in enumerate(sol.frames)}
        on = np.array([int(f) in fmap for f in fid])
        Xc = heading_corrected(X, B, S, sol.heading_rad) if sol.heading_rad is not None else X
        Xw = Xc[on] + sol.roots[[fmap[int(f)] for f in fid[on]]]
        # RMS on the last refinement's inliers, as for the self-calibrated camera
        fin = inl[on]
        cam = _pose_camera(kk, dd, c.R, c.t, Xw[fin], x_obs[on][fin], "pinhole_known_k")
        sol = FreeRootSolution(cam, sol.roots, sol.frames, cam.reprojection_errors(Xw, x_obs[on]),
                               sol.heading_rad, sol.cost)
    return sol


def refine_pinhole(sol: FreeRootSolution, X: F64, x: F64, fid: NDArray[np.int64],
                   image_size: tuple[int, int], bones: F64 | None,
                   bone_seg: NDArray[np.int64] | None,
                   floor_sigma_m: float | None = 0.05, robust_px: float = 1.5,
                   pixel_sigma: float = 2.0, heading_sigma_rad: float = 1.0,
                   hfov_range_deg: tuple[float, float] = HFOV_RANGE_DEG,
                   fixed_k: F64 | None = None, prior: CameraPrior | None = None
                   ) -> FreeRootSolution:
    """Robust refinement of the focal length, R, t, the roots and the heading offsets.

    The intrinsics are held to what a real camera is (hard constraints, not soft priors: a
    robust loss would let a soft prior give way, and on a small, nearly static body it did, to
    an aspect of 1.47 and a focal length of 35000 px): zero skew, square pixels, principal point
    at the image centre, horizontal field of view within ``hfov_range_deg`` (bounds of the
    least-squares). With ``fixed_k`` (known intrinsics, ``x`` already undistorted) nothing of K is
    free. Pixel residuals (sd ``pixel_sigma``) have a soft-L1 loss at ``robust_px`` sd; the
    roots are softly tied to the first frame's floor height (``floor_sigma_m``); ``prior``
    (default :class:`NO_PRIOR`) adds its height and roll terms and a cheirality barrier at its
    ``min_depth_m``. The returned solution's ``cost`` is half the sum of squared residuals."""
    import cv2
    from scipy.optimize import least_squares

    pr = prior if prior is not None else NO_PRIOR
    w, h = image_size
    k0, r0, c0 = decompose(sol.camera.P)
    t0 = -r0 @ c0
    frames = sorted(set(int(v) for v in fid))
    fmap = {f: i for i, f in enumerate(frames)}
    idx = np.array([fmap[int(f)] for f in fid])
    nf = len(frames)
    roots_init = np.zeros((nf, 3))
    for f, i in fmap.items():
        if f in sol.frames:
            roots_init[i] = sol.roots[sol.frames.index(f)]
    # the world origin is the first kept frame's root: move the camera with it
    t0 = t0 + r0 @ roots_init[0]
    roots_init -= roots_init[0]
    rv0, _ = cv2.Rodrigues(r0)
    nh = 4 if bones is not None else 0
    h0 = sol.heading_rad if (nh and sol.heading_rad is not None) else np.zeros(nh)
    f_lo, f_hi = focal_bounds_px(w, hfov_range_deg)
    f0 = float(np.clip(np.sqrt(abs(k0[0, 0] * k0[1, 1])), f_lo * 1.0001, f_hi * 0.9999))
    z0 = np.concatenate([[np.log(f0)], rv0.ravel(), t0, roots_init[1:].ravel(), h0])
    nr = 3 * (nf - 1)
    lo = np.full(z0.size, -np.inf)
    hi = np.full(z0.size, np.inf)
    if fixed_k is None:
        lo[0], hi[0] = np.log(f_lo), np.log(f_hi)
    n = X.shape[0]
    npr = len(pr.residuals(np.eye(3), np.zeros(3)))

    def unpack(z: F64) -> tuple[F64, F64, F64, F64, F64]:
        k = (np.asarray(fixed_k, dtype=np.float64) if fixed_k is not None
             else _k(float(np.exp(z[0])), 1.0, w / 2.0, h / 2.0))
        r = _rodrigues(z[1:4])
        roots = np.concatenate([np.zeros((1, 3)), z[7:7 + nr].reshape(-1, 3)])
        return k, r, z[4:7], roots, z[7 + nr:]

    def fun(z: F64) -> F64:
        k, r, t, roots, hd = unpack(z)
        Xc = heading_corrected(X, bones, bone_seg, hd) if nh else X
        Xw = Xc + roots[idx]
        xc = Xw @ r.T + t
        depth = xc[:, 2]
        # behind the camera the projection is meaningless; the barrier below pushes it out
        zs = np.maximum(depth, 1e-3)[:, None]
        uvp = xc[:, :2] / zs * [k[0, 0], k[1, 1]] + k[:2, 2]
        # barriers (2 cm scale): cheirality, and the camera above every joint when required
        bar = np.maximum(0.0, pr.min_depth_m - depth)
        if pr.above_subject:
            bar = bar + np.maximum(0.0, Xw[:, 2] - float((-r.T @ t)[2]))
        res = [_soft_l1((uvp - x) / pixel_sigma, robust_px).ravel(), bar / 0.02]
        if floor_sigma_m is not None:
            res.append(roots[1:, 2] / floor_sigma_m)
        if nh:
            res.append(hd / heading_sigma_rad)
        if npr:
            res.append(np.asarray(pr.residuals(r, t)))
        if fixed_k is None:
            res.append(np.asarray(pr.focal_residual(float(k[0, 0]), w)))
        return np.concatenate(res)

    # forward differences grouped by the structure: a frame's root moves only that frame's
    # rows (and its floor row), so every frame's root x (then y, then z) is stepped at once;
    # 7 + 3 + 4 evaluations per Jacobian instead of one per unknown
    groups: list[NDArray[np.int64]] = [np.array([c]) for c in range(7)]
    groups += [7 + 3 * np.arange(nf - 1) + c for c in range(3) if nf > 1]
    groups += [np.array([7 + nr + c]) for c in range(nh)]

    def jac(z: F64) -> F64:
        f0 = fun(z)
        jm = np.zeros((f0.size, z.size))
        for g in groups:
            step = 1e-6 * np.maximum(1.0, np.abs(z[g]))
            # stay inside the focal-length bounds
            if g[0] == 0 and z[0] + step[0] > hi[0]:
                step = -step
            zp = z.copy()
            zp[g] += step
            df = fun(zp) - f0
            if g.size == 1:
                jm[:, g[0]] = df / step[0]
                continue
            # split the change among the group's columns: column c owns the rows of its frame
            for j, c in enumerate(g):
                jm[own[j], c] = df[own[j]] / step[j]
        return jm

    # the rows each frame's root owns: its points' pixel and barrier rows, and its floor row
    own: list[NDArray[np.int64]] = []
    for fr in range(1, nf):
        pts_f = np.flatnonzero(idx == fr)
        r_f = [2 * pts_f, 2 * pts_f + 1, 2 * n + pts_f]
        if floor_sigma_m is not None:
            r_f.append(np.array([3 * n + fr - 1]))
        own.append(np.concatenate(r_f))
    out = least_squares(fun, z0, jac=jac, method="trf", x_scale="jac", max_nfev=100,
                        bounds=(lo, hi), tr_solver="exact")
    k, r, t, roots, hd = unpack(out.x)
    Xc = heading_corrected(X, bones, bone_seg, hd) if nh else X
    Xw = Xc + roots[idx]
    cam = _pose_camera(k, np.zeros(5), r, t, Xw, x, "pinhole_free_root")
    return FreeRootSolution(cam, roots, tuple(frames), cam.reprojection_errors(Xw, x),
                            hd if nh else None, float(out.cost))


def _rodrigues(rv: F64) -> F64:
    th = float(np.linalg.norm(rv))
    if th < 1e-12:
        return np.eye(3)
    k = rv / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.asarray(np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx)


def roots_for_camera(P: ArrayLike, xyz_rel: F64, uv: F64, frame_ids: ArrayLike,
                     robust_px: float | None = None) -> tuple[F64, NDArray[np.int64], F64]:
    """Given a camera, each frame's root by linear least squares; returns (roots, index, errors).

    ``index`` maps every point to its frame's row in ``roots``; ``errors`` are per-point pixels.
    With ``robust_px``, a few reweighting rounds (Huber weights at that many pixels) keep one
    slipped tracker from dragging its frame's root, and with it every other point of the frame
    out of the inliers. (The frames' 3x3 normal equations are accumulated and solved together:
    the heading search calls this hundreds of times.)
    """
    p = np.asarray(P, dtype=np.float64)
    fid = np.asarray(frame_ids).reshape(-1)
    frames, inv = np.unique(fid, return_inverse=True)
    Xh = _h(xyz_rel)
    u, v = uv[:, 0], uv[:, 1]
    au = u[:, None] * p[2, :3] - p[0, :3]
    av = v[:, None] * p[2, :3] - p[1, :3]
    bu = Xh @ p[0] - u * (Xh @ p[2])
    bv = Xh @ p[1] - v * (Xh @ p[2])
    aa = au[:, :, None] * au[:, None, :] + av[:, :, None] * av[:, None, :]
    ab = au * bu[:, None] + av * bv[:, None]
    cam = CameraModel(P=p)
    wts = np.ones(fid.shape[0])
    for _ in range(1 if robust_px is None else 4):
        ata = np.zeros((frames.size, 3, 3))
        atb = np.zeros((frames.size, 3))
        np.add.at(ata, inv, wts[:, None, None] * aa)
        np.add.at(atb, inv, wts[:, None] * ab)
        # a tiny ridge keeps a frame whose rays are parallel (one point) solvable
        ata += 1e-12 * np.trace(ata, axis1=1, axis2=2)[:, None, None] * np.eye(3)
        roots = np.asarray(np.linalg.solve(ata, atb[..., None])[..., 0], dtype=np.float64)
        err = cam.reprojection_errors(xyz_rel + roots[inv], uv)
        if robust_px is not None:
            wts = np.minimum(1.0, robust_px / np.maximum(err, 1e-9))
    return roots, np.asarray(inv, dtype=np.int64), err


def robust_free_root(xyz_rel: ArrayLike, uv: ArrayLike, frame_ids: ArrayLike,
                     min_spread: float = 0.05, inlier_px: float = 8.0, iterations: int = 40,
                     sample_frames: int = 8, seed: int = 0
                     ) -> tuple[FreeRootSolution, NDArray[np.bool_]]:
    """RANSAC over calibration frames around :func:`dlt_free_root`: returns the solution refitted
    on the inliers of the best hypothesis and the inlier mask (per point).

    A tracker that slipped during calibration gives a few wrong points; an algebraic least-squares
    fit spreads their error over every other point, so hypotheses from a few frames at a time are
    scored by how many points they explain within ``inlier_px`` (each frame's root re-solved for
    the hypothesis camera). The generator is seeded: the same input gives the same camera.
    """
    X, x = _check_inputs(xyz_rel, uv)
    fid = np.asarray(frame_ids).reshape(-1)
    frames = np.unique(fid)
    rng = np.random.default_rng(seed)
    best_in: NDArray[np.bool_] | None = None
    best_score = (-1, 0.0)
    k = min(sample_frames, frames.size)
    for _ in range(iterations if frames.size > k else 1):
        pick = frames if frames.size <= k else rng.choice(frames, size=k, replace=False)
        sel = np.isin(fid, pick)
        try:
            hyp = dlt_free_root(X[sel], x[sel], fid[sel], min_spread=min_spread)
        except CameraModelError:
            continue
        _, _, err = roots_for_camera(hyp.camera.P, X, x, fid)
        inl = err < inlier_px
        score = (int(inl.sum()), -float(np.median(err)))
        if score > best_score:
            best_score, best_in = score, inl
    if best_in is None:
        # every sample was degenerate: let the full set say why
        return dlt_free_root(X, x, fid, min_spread=min_spread), np.ones(X.shape[0], bool)
    sol = dlt_free_root(X[best_in], x[best_in], fid[best_in], min_spread=min_spread)
    return sol, best_in


def pnp(K: ArrayLike, dist: ArrayLike | None, xyz: ArrayLike, uv: ArrayLike) -> CameraModel:
    """Camera pose from known intrinsics ``K`` (3, 3) and distortion by OpenCV's solvePnP.

    Needs >= 6 correspondences (the iterative solver with a DLT start); raises CameraModelError.
    """
    import cv2

    X, x = _check_inputs(xyz, uv)
    if X.shape[0] < 6:
        raise CameraModelError(f"PnP needs at least 6 correspondences here, got {X.shape[0]}")
    k = np.asarray(K, dtype=np.float64)
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    ok, rvec, tvec = cv2.solvePnP(X, x, k, d, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CameraModelError("solvePnP failed on these correspondences")
    r, _ = cv2.Rodrigues(rvec)
    return _pose_camera(k, d, np.asarray(r, dtype=np.float64),
                        np.asarray(tvec, dtype=np.float64).ravel(), X, x, "pnp")


def _pose_camera(k: F64, d: F64, r: F64, t: F64, X: F64, x: F64, method: str) -> CameraModel:
    p = k @ np.concatenate([r, t[:, None]], axis=1)
    p = p / np.linalg.norm(p[2, :3])
    cam = CameraModel(P=p, n_points=X.shape[0], method=method, K=k, dist=d, R=r, t=t)
    return CameraModel(P=p, rms_px=_rms(cam, X, x), n_points=X.shape[0], method=method, K=k,
                       dist=d, R=r, t=t)


def pnp_free_root(K: ArrayLike, dist: ArrayLike | None, xyz_rel: ArrayLike, uv: ArrayLike,
                  frame_ids: ArrayLike, min_spread: float = 0.05) -> FreeRootSolution:
    """Known intrinsics, unknown per-frame root: the free-root DLT on undistorted normalised
    coordinates, its 3x3 block projected onto the nearest rotation, then the per-frame
    translations re-solved linearly with that rotation fixed."""
    import cv2

    X, x = _check_inputs(xyz_rel, uv)
    k = np.asarray(K, dtype=np.float64)
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    xn = cv2.undistortPoints(x.reshape(-1, 1, 2), k, d).reshape(-1, 2)
    sol = dlt_free_root(X, xn, frame_ids, min_spread=min_spread)
    m = sol.camera.P[:, :3]
    u, _, vt = np.linalg.svd(m)
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = -r
    fid = np.asarray(frame_ids).reshape(-1)
    frames = sol.frames
    ts = []
    for f in frames:
        sel = fid == f
        rx = X[sel] @ r.T
        a = np.zeros((2 * sel.sum(), 3))
        b = np.zeros(2 * sel.sum())
        a[0::2, 0] = 1.0
        a[0::2, 2] = -xn[sel, 0]
        a[1::2, 1] = 1.0
        a[1::2, 2] = -xn[sel, 1]
        b[0::2] = xn[sel, 0] * rx[:, 2] - rx[:, 0]
        b[1::2] = xn[sel, 1] * rx[:, 2] - rx[:, 1]
        ts.append(np.linalg.lstsq(a, b, rcond=None)[0])
    tt = np.array(ts)
    roots = (tt - tt[0]) @ r  # r^T (c_f - c_0)
    fmap = {f: i for i, f in enumerate(frames)}
    sel_all = np.array([f in fmap for f in fid])
    Xw = X[sel_all] + roots[[fmap[f] for f in fid[sel_all]]]
    cam = _pose_camera(k, d, r, tt[0], Xw, x[sel_all], "pnp_free_root")
    return FreeRootSolution(cam, roots, frames, cam.reprojection_errors(Xw, x[sel_all]))


# --- accumulating correspondences over the first frames -----------------------------------------
@dataclass(frozen=True)
class DltParams:
    """When the accumulated calibration frames are good enough.

    ``min_frames``: frames before a solve is tried; ``max_frames``: give up after this many (the
    caller decides what to do: keep the error and retry with a sliding window);
    ``min_spread``: see :func:`spread_ratio`; ``max_rms_px``: a solve whose reprojection RMS is
    above this is refused; ``outlier_px``: the inlier threshold of the RANSAC over frames (a
    tracker that slipped during calibration must not bend the camera); ``refine``: follow the
    linear solve by
    :func:`refine_free_root` with the floor prior ``floor_sigma_m`` (None: no prior);
    ``retry_frames``: after a refused solve, how many more frames to collect before the next try
    (a solve costs 1-8 s of CPU on this machine; trying on every frame starved the live fusion);
    ``prior``: the :class:`CameraPrior` of the self-calibration (and of the known-K pose: the
    height, roll and above-subject terms).
    ``solve_frames``: at most this many of the accumulated frames go into a solve (None: all),
    chosen by ``select``: "spread" (evenly over the window) or "variety" (farthest-point
    sampling of the root-relative poses, :func:`select_frames`); the first frame is always
    kept (it anchors the world). A solve costs about linearly in its frames, so a longer
    window (``min_frames`` > ``solve_frames``) sees more pose variety at the same cost.
    ``refuse_at_bound``: a self-calibrated focal length that ends on a field-of-view bound
    (:data:`HFOV_RANGE_DEG`, within 1%) is refused like a degenerate solve (the frames did not
    determine it: on the rig such cameras were 1.9-8.3 m off) and accumulation goes on.
    """

    min_frames: int = 30
    retry_frames: int = 10
    max_frames: int = 100
    min_spread: float = 0.12
    max_rms_px: float = 12.0
    outlier_px: float = 8.0
    refine: bool = True
    floor_sigma_m: float | None = 0.05
    prior: CameraPrior = field(default_factory=CameraPrior)
    solve_frames: int | None = None
    select: str = "spread"
    refuse_at_bound: bool = False

    def __post_init__(self) -> None:
        if self.select not in ("spread", "variety"):
            raise ValueError(f"select must be 'spread' or 'variety', got {self.select!r}")
        if self.solve_frames is not None and self.solve_frames < 3:
            raise ValueError(f"solve_frames must be >= 3 or None, got {self.solve_frames}")


def select_frames(poses: Sequence[F64], n: int, how: str = "spread") -> NDArray[np.int64]:
    """Indices (sorted) of ``n`` of the frames whose root-relative joint sets are ``poses``
    (each (J_f, 3) m; J_f may differ), always with index 0 (the world's anchor).

    "spread": evenly spaced in the sequence. "variety": greedy farthest-point sampling on the
    poses centred on their own means (what a free per-frame root leaves of them; frames with
    other joint counts are compared on a per-joint RMS after zero-padding to 6 joints), so
    that the chosen frames are as unlike each other as possible (arm poses far apart).
    Raises ValueError for n < 1.
    """
    m = len(poses)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if n >= m:
        return np.arange(m, dtype=np.int64)
    if how == "spread":
        return np.unique(np.round(np.linspace(0, m - 1, n)).astype(np.int64))
    width = max(p.shape[0] for p in poses)
    v = np.zeros((m, width * 3))
    for i, p in enumerate(poses):
        c = np.asarray(p, dtype=np.float64) - np.mean(p, axis=0)
        v[i, : c.size] = c.ravel()
    chosen = [0]
    d = np.linalg.norm(v - v[0], axis=1)
    for _ in range(n - 1):
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(v - v[k], axis=1))
    return np.asarray(sorted(set(chosen)), dtype=np.int64)


class DltAccumulator:
    """Collects (root-relative 3D joints, 2D joints) per frame and solves the free-root DLT."""

    def __init__(self, params: DltParams | None = None,
                 K: ArrayLike | None = None, dist: ArrayLike | None = None,
                 image_size: tuple[int, int] | None = None) -> None:
        self.params = params or DltParams()
        self.image_size = image_size
        self.K = None if K is None else np.asarray(K, dtype=np.float64)
        self.dist = None if dist is None else np.asarray(dist, dtype=np.float64)
        self._X: list[F64] = []
        self._x: list[F64] = []
        self._f: list[NDArray[np.int64]] = []
        self._b: list[F64] = []
        self._bs: list[NDArray[np.int64]] = []
        self._frames: list[int] = []

    @property
    def n_frames(self) -> int:
        return len(self._frames)

    @property
    def frames(self) -> tuple[int, ...]:
        return tuple(self._frames)

    def add(self, frame_id: int, xyz_rel: ArrayLike, uv: ArrayLike,
            valid: Sequence[bool] | NDArray[np.bool_] | None = None,
            bones: ArrayLike | None = None, bone_seg: ArrayLike | None = None) -> None:
        """Add one frame's joints: root-relative 3D (J, 3) m, pixels (J, 2), optional mask (J,),
        optional arm bones (J, 2, 3) and their segment ids (J, 2) for the heading estimate
        (give them for every frame or for none)."""
        X = np.asarray(xyz_rel, dtype=np.float64).reshape(-1, 3)
        x = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        ok = np.ones(X.shape[0], bool) if valid is None else np.asarray(valid, bool).copy()
        ok &= np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(x), axis=1)
        if ok.sum() < 3:
            return
        self._X.append(X[ok])
        self._x.append(x[ok])
        self._f.append(np.full(int(ok.sum()), frame_id, dtype=np.int64))
        if bones is not None and bone_seg is not None:
            self._b.append(np.asarray(bones, dtype=np.float64).reshape(-1, 2, 3)[ok])
            self._bs.append(np.asarray(bone_seg, dtype=np.int64).reshape(-1, 2)[ok])
        self._frames.append(frame_id)

    def points(self) -> tuple[F64, F64, NDArray[np.int64], F64 | None, NDArray[np.int64] | None]:
        """The accumulated points: root-relative 3D (N, 3), pixels (N, 2), frame ids (N,), arm
        bones (N, 2, 3) and their segment ids (N, 2) (None when not given). Raises
        CameraModelError when there are none."""
        if not self._X:
            raise CameraModelError("no calibration points accumulated yet")
        with_bones = bool(self._b) and len(self._b) == len(self._X)
        return (np.concatenate(self._X), np.concatenate(self._x), np.concatenate(self._f),
                np.concatenate(self._b) if with_bones else None,
                np.concatenate(self._bs) if with_bones else None)

    def spread(self) -> float:
        if not self._X:
            return 0.0
        return spread_ratio(np.concatenate(self._X), np.concatenate(self._f))

    def ready(self) -> bool:
        return self.n_frames >= self.params.min_frames and self.spread() >= self.params.min_spread

    def solve(self) -> FreeRootSolution:
        """Solve robustly (RANSAC over frames, then refinement on the inliers).

        Raises CameraModelError if not (yet) well conditioned or if the fit is poor.
        """
        p = self.params
        if self.n_frames < p.min_frames:
            raise CameraModelError(
                f"only {self.n_frames} calibration frames, need {p.min_frames}")
        use = (np.arange(self.n_frames) if p.solve_frames is None
               else select_frames(self._X, p.solve_frames, p.select))
        X = np.concatenate([self._X[i] for i in use])
        x = np.concatenate([self._x[i] for i in use])
        f = np.concatenate([self._f[i] for i in use])
        with_b = len(self._b) == len(self._X) and bool(self._b)
        B = np.concatenate([self._b[i] for i in use]) if with_b else None
        S = np.concatenate([self._bs[i] for i in use]) if with_b else None
        if self.image_size is not None:
            sol = pinhole_free_root(X, x, f, self.image_size, B, S, floor_sigma_m=p.floor_sigma_m,
                                    min_spread=p.min_spread, outlier_px=p.outlier_px,
                                    K=self.K, dist=self.dist, prior=p.prior)
        elif self.K is not None:
            sol = pnp_free_root(self.K, self.dist, X, x, f, min_spread=p.min_spread)
        else:
            # a rough camera from a tolerant RANSAC (headings may still be off), then the joint
            # refinement (with headings when bones are known), then inliers at outlier_px
            sol, inl = robust_free_root(X, x, f, min_spread=p.min_spread,
                                        inlier_px=(3.0 if B is not None else 1.0) * p.outlier_px)
            if p.refine and B is None:
                sol = refine_free_root(sol, X[inl], x[inl], f[inl], floor_sigma_m=p.floor_sigma_m)
            elif p.refine and B is not None and S is not None:
                # alternate: headings by 1-D searches for the current camera, then everything
                # jointly; twice from the tolerant start, then once more on the inliers
                h = np.zeros(4)
                sel = np.ones(X.shape[0], bool)
                for rnd, robust in enumerate((6.0, 3.0, 1.5)):
                    if rnd < 2:
                        h = search_headings(sol.camera.P, X, x, f, B, S, start=h)
                        sol = FreeRootSolution(sol.camera, roots_for_camera(
                            sol.camera.P, heading_corrected(X, B, S, h), x, f)[0],
                            tuple(int(v) for v in np.unique(f)), heading_rad=h)
                    sol = refine_free_root(sol, X[sel], x[sel], f[sel],
                                           floor_sigma_m=p.floor_sigma_m, bones=B[sel],
                                           bone_seg=S[sel], robust_px=robust)
                    h = sol.heading_rad if sol.heading_rad is not None else h
                    _, _, err = roots_for_camera(sol.camera.P, heading_corrected(X, B, S, h), x, f)
                    sel = err < max(p.outlier_px, 2.0 * robust)
                    if sel.sum() < X.shape[0] // 2:
                        sel = err <= np.median(err)
        if p.refuse_at_bound and self.image_size is not None and self.K is None:
            lo, hi = focal_bounds_px(self.image_size[0])
            f_est = sol.camera.focal_px
            if f_est <= lo * 1.01 or f_est >= hi / 1.01:
                raise CameraModelError(
                    f"the focal length came out at a field-of-view bound ({f_est:.0f} px, "
                    f"bounds {lo:.0f}-{hi:.0f} px for {HFOV_RANGE_DEG[1]:.0f}-"
                    f"{HFOV_RANGE_DEG[0]:.0f} deg): these frames do not determine it; keep "
                    "collecting while the subject moves")
        if not sol.camera.rms_px <= p.max_rms_px:
            raise CameraModelError(
                f"calibration reprojection RMS {sol.camera.rms_px:.1f} px exceeds "
                f"{p.max_rms_px} px: the 2D joints and the IMU pose disagree (a tracker lost its "
                "part, or the sensor-to-segment calibration is wrong)")
        return sol
