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


def _k(f: float, aspect: float, cx: float, cy: float) -> F64:
    return np.array([[f, 0.0, cx], [0.0, f * aspect, cy], [0.0, 0.0, 1.0]])


def pinhole_free_root(xyz_rel: ArrayLike, uv: ArrayLike, frame_ids: ArrayLike,
                      image_size: tuple[int, int], bones: ArrayLike | None = None,
                      bone_seg: ArrayLike | None = None, floor_sigma_m: float | None = 0.05,
                      min_spread: float = 0.05, outlier_px: float = 8.0,
                      K: ArrayLike | None = None, dist: ArrayLike | None = None
                      ) -> FreeRootSolution:
    """A physically plausible camera (zero skew, near-square pixels, principal point near the
    image centre) with per-frame free roots and, given ``bones``, the arm IMUs' heading offsets.

    A general 3x4 DLT fitted to a small, nearly static body explains the calibration frames
    perfectly and extrapolates badly (its K comes out with a large skew). Here the focal length is
    searched over a range of fields of view with :func:`pnp_free_root`, the best start is refined
    (:func:`refine_pinhole`, with headings searched first when bones are given), and the
    inliers at ``outlier_px`` are refitted. Raises CameraModelError when nothing fits.

    With known intrinsics ``K`` (and ``dist``; ``kinefuse calibrate camera``) the pixels are
    undistorted first, only the pose, the roots and the headings are estimated, and the returned
    camera carries ``K``/``dist`` (its :meth:`CameraModel.project` distorts).
    """
    import cv2

    X, x_obs = _check_inputs(xyz_rel, uv)
    fid = np.asarray(frame_ids).reshape(-1)
    B = None if bones is None else np.asarray(bones, dtype=np.float64).reshape(-1, 2, 3)
    S = None if bone_seg is None else np.asarray(bone_seg, dtype=np.int64).reshape(-1, 2)
    w, h = image_size
    kk = None if K is None else np.asarray(K, dtype=np.float64)
    dd = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    x = x_obs if kk is None else np.asarray(
        cv2.undistortPoints(x_obs.reshape(-1, 1, 2), kk, dd, P=kk).reshape(-1, 2),
        dtype=np.float64)
    best: FreeRootSolution | None = None
    last_err: CameraModelError | None = None
    starts = [kk] if kk is not None else [
        _k(0.5 * w / np.tan(0.5 * hf), 1.0, w / 2.0, h / 2.0)
        for hf in np.radians(np.arange(HFOV_RANGE_DEG[0], HFOV_RANGE_DEG[1] + 1.0, 7.5))]
    for k_start in starts:
        try:
            sol = pnp_free_root(k_start, None, X, x, fid, min_spread=min_spread)
        except CameraModelError as exc:
            last_err = exc
            continue
        if best is None or np.median(sol.per_point_error_px) < np.median(best.per_point_error_px):
            best = sol
    if best is None:
        raise last_err or CameraModelError("no camera fits the calibration points")
    sol = best
    sel = np.ones(X.shape[0], bool)
    for rnd, robust in enumerate((6.0, 3.0, 1.5)):
        if B is not None and S is not None and rnd < 2:
            h0 = sol.heading_rad if sol.heading_rad is not None else np.zeros(4)
            hh = search_headings(sol.camera.P, X, x, fid, B, S, start=h0)
            sol = FreeRootSolution(sol.camera, roots_for_camera(
                sol.camera.P, heading_corrected(X, B, S, hh), x, fid)[0],
                tuple(int(v) for v in np.unique(fid)), heading_rad=hh)
        sol = refine_pinhole(sol, X[sel], x[sel], fid[sel], image_size,
                             None if B is None else B[sel], None if S is None else S[sel],
                             floor_sigma_m=floor_sigma_m, robust_px=robust, fixed_k=kk)
        Xc = heading_corrected(X, B, S, sol.heading_rad) if sol.heading_rad is not None else X
        _, _, err = roots_for_camera(sol.camera.P, Xc, x, fid)
        sel = err < max(outlier_px, 2.0 * robust)
        if sel.sum() < X.shape[0] // 2:
            sel = err <= np.median(err)
    if kk is not None:
        # the same pose with the lens distortion put back, errors against the observed pixels
        c = sol.camera
        assert c.R is not None and c.t is not None
        fmap = {f: i for i, f in enumerate(sol.frames)}
        on = np.array([int(f) in fmap for f in fid])
        Xc = heading_corrected(X, B, S, sol.heading_rad) if sol.heading_rad is not None else X
        Xw = Xc[on] + sol.roots[[fmap[int(f)] for f in fid[on]]]
        cam = _pose_camera(kk, dd, c.R, c.t, Xw, x_obs[on], "pinhole_known_k")
        sol = FreeRootSolution(cam, sol.roots, sol.frames, cam.reprojection_errors(Xw, x_obs[on]),
                               sol.heading_rad)
    return sol


def refine_pinhole(sol: FreeRootSolution, X: F64, x: F64, fid: NDArray[np.int64],
                   image_size: tuple[int, int], bones: F64 | None,
                   bone_seg: NDArray[np.int64] | None,
                   floor_sigma_m: float | None = 0.05, robust_px: float = 1.5,
                   pixel_sigma: float = 2.0, heading_sigma_rad: float = 1.0,
                   hfov_range_deg: tuple[float, float] = HFOV_RANGE_DEG,
                   fixed_k: F64 | None = None) -> FreeRootSolution:
    """Robust refinement of the focal length, R, t, the roots and the heading offsets.

    The intrinsics are held to what a real camera is (hard constraints, not soft priors: a
    robust loss would let a soft prior give way, and on a small, nearly static body it did, to
    an aspect of 1.47 and a focal length of 35000 px): zero skew, square pixels, principal point
    at the image centre, horizontal field of view within ``hfov_range_deg`` (bounds of the
    least-squares). With ``fixed_k`` (known intrinsics, ``x`` already undistorted) nothing of K is
    free. Roots are softly tied to the first frame's floor height."""
    import cv2
    from scipy.optimize import least_squares

    w, h = image_size
    k0, r0, c0 = decompose(sol.camera.P)
    t0 = -r0 @ c0
    rv0, _ = cv2.Rodrigues(r0)
    frames = sorted(set(int(v) for v in fid))
    fmap = {f: i for i, f in enumerate(frames)}
    idx = np.array([fmap[int(f)] for f in fid])
    nf = len(frames)
    roots_init = np.zeros((nf, 3))
    for f, i in fmap.items():
        if f in sol.frames:
            roots_init[i] = sol.roots[sol.frames.index(f)]
    roots_init -= roots_init[0]
    nh = 4 if bones is not None else 0
    h0 = sol.heading_rad if (nh and sol.heading_rad is not None) else np.zeros(nh)
    f_lo = 0.5 * w / np.tan(0.5 * np.radians(hfov_range_deg[1]))
    f_hi = 0.5 * w / np.tan(0.5 * np.radians(hfov_range_deg[0]))
    f0 = float(np.clip(np.sqrt(abs(k0[0, 0] * k0[1, 1])), f_lo * 1.0001, f_hi * 0.9999))
    z0 = np.concatenate([[np.log(f0)], rv0.ravel(), t0, roots_init[1:].ravel(), h0])
    nr = 3 * (nf - 1)
    lo = np.full(z0.size, -np.inf)
    hi = np.full(z0.size, np.inf)
    lo[0], hi[0] = np.log(f_lo), np.log(f_hi)
    if fixed_k is not None:
        lo[0], hi[0] = -np.inf, np.inf  # unused

    def unpack(z: F64) -> tuple[F64, F64, F64, F64, F64]:
        k = (np.asarray(fixed_k, dtype=np.float64) if fixed_k is not None
             else _k(float(np.exp(z[0])), 1.0, w / 2.0, h / 2.0))
        r = _rodrigues(z[1:4])
        roots = np.concatenate([np.zeros((1, 3)), z[7:7 + nr].reshape(-1, 3)])
        return k, r, z[4:7], roots, z[7 + nr:]

    def fun(z: F64) -> F64:
        k, r, t, roots, hd = unpack(z)
        Xc = heading_corrected(X, bones, bone_seg, hd) if nh else X
        xc = (Xc + roots[idx]) @ r.T + t
        uvp = xc[:, :2] / xc[:, 2:3] * [k[0, 0], k[1, 1]] + k[:2, 2]
        res = [((uvp - x) / pixel_sigma).ravel()]
        if floor_sigma_m is not None:
            res.append(roots[1:, 2] / floor_sigma_m)
        if nh:
            res.append(hd / heading_sigma_rad)
        return np.concatenate(res)

    out = least_squares(fun, z0, method="trf", x_scale="jac", max_nfev=100, loss="soft_l1",
                        f_scale=robust_px, bounds=(lo, hi))
    k, r, t, roots, hd = unpack(out.x)
    Xc = heading_corrected(X, bones, bone_seg, hd) if nh else X
    Xw = Xc + roots[idx]
    cam = _pose_camera(k, np.zeros(5), r, t, Xw, x, "pinhole_free_root")
    return FreeRootSolution(cam, roots, tuple(frames), cam.reprojection_errors(Xw, x),
                            hd if nh else None)


def _rodrigues(rv: F64) -> F64:
    th = float(np.linalg.norm(rv))
    if th < 1e-12:
        return np.eye(3)
    k = rv / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.asarray(np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx)


def roots_for_camera(P: ArrayLike, xyz_rel: F64, uv: F64, frame_ids: ArrayLike
                     ) -> tuple[F64, NDArray[np.int64], F64]:
    """Given a camera, each frame's root by linear least squares; returns (roots, index, errors).

    ``index`` maps every point to its frame's row in ``roots``; ``errors`` are per-point pixels.
    """
    p = np.asarray(P, dtype=np.float64)
    fid = np.asarray(frame_ids).reshape(-1)
    frames, inv = np.unique(fid, return_inverse=True)
    roots = np.zeros((frames.size, 3))
    for k in range(frames.size):
        sel = inv == k
        Xh = _h(xyz_rel[sel])
        u, v = uv[sel, 0], uv[sel, 1]
        a = np.concatenate([u[:, None] * p[2, :3] - p[0, :3], v[:, None] * p[2, :3] - p[1, :3]])
        b = np.concatenate([Xh @ p[0] - u * (Xh @ p[2]), Xh @ p[1] - v * (Xh @ p[2])])
        roots[k] = np.linalg.lstsq(a, b, rcond=None)[0]
    cam = CameraModel(P=p)
    err = cam.reprojection_errors(xyz_rel + roots[inv], uv)
    return roots, inv, err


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
    (a solve costs 1-8 s of CPU on this machine; trying on every frame starved the live fusion).
    """

    min_frames: int = 30
    retry_frames: int = 10
    max_frames: int = 100
    min_spread: float = 0.12
    max_rms_px: float = 12.0
    outlier_px: float = 8.0
    refine: bool = True
    floor_sigma_m: float | None = 0.05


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
        X = np.concatenate(self._X)
        x = np.concatenate(self._x)
        f = np.concatenate(self._f)
        B = np.concatenate(self._b) if len(self._b) == len(self._X) and self._b else None
        S = np.concatenate(self._bs) if B is not None else None
        if self.image_size is not None:
            sol = pinhole_free_root(X, x, f, self.image_size, B, S, floor_sigma_m=p.floor_sigma_m,
                                    min_spread=p.min_spread, outlier_px=p.outlier_px,
                                    K=self.K, dist=self.dist)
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
        if not sol.camera.rms_px <= p.max_rms_px:
            raise CameraModelError(
                f"calibration reprojection RMS {sol.camera.rms_px:.1f} px exceeds "
                f"{p.max_rms_px} px: the 2D joints and the IMU pose disagree (a tracker lost its "
                "part, or the sensor-to-segment calibration is wrong)")
        return sol
