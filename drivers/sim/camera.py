"""The virtual camera's geometry: OpenCV pinhole + distortion, pose from position and look-at.

Conventions (DESIGN.md): camera axes x right, y down, z forward; ``x_cam = R x_world + t``;
pixels (u, v) from the top-left; ``P = K [R | t]`` (distortion not included in P).
:meth:`CameraModel.project` implements OpenCV's distortion model (k1 k2 p1 p2 k3 [k4 k5 k6])
in numpy; the tests check it against ``cv2.projectPoints``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class CameraModel:
    K: F64  # (3, 3)
    dist: F64  # (5,) or (8,)
    R: F64  # (3, 3) world -> camera
    t: F64  # (3,)
    width: int
    height: int

    @classmethod
    def look_at(cls, position_m: tuple[float, float, float], target_m: tuple[float, float, float],
                width: int, height: int, hfov_deg: float, pixel_aspect: float = 1.0,
                dist: tuple[float, ...] = (0, 0, 0, 0, 0)) -> CameraModel:
        """A level camera (no roll) at ``position_m`` looking at ``target_m``; raises ValueError
        when the two coincide or the view is vertical."""
        c = np.asarray(position_m, dtype=np.float64)
        f = np.asarray(target_m, dtype=np.float64) - c
        if np.linalg.norm(f) < 1e-6:
            raise ValueError("camera position and look-at point coincide")
        z = f / np.linalg.norm(f)
        x = np.cross(z, [0.0, 0.0, 1.0])  # right = forward x up
        if np.linalg.norm(x) < 1e-6:
            raise ValueError("camera looks straight up or down; tilt it a little")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)  # down
        r = np.stack([x, y, z])
        fx = 0.5 * width / np.tan(0.5 * np.radians(hfov_deg))
        k = np.array([[fx, 0, (width - 1) / 2.0], [0, fx * pixel_aspect, (height - 1) / 2.0],
                      [0, 0, 1.0]])
        return cls(K=k, dist=np.asarray(dist, dtype=np.float64), R=r, t=-r @ c, width=width,
                   height=height)

    @property
    def P(self) -> F64:
        """3x4 projection matrix K [R | t] (undistorted pixels)."""
        return np.asarray(self.K @ np.hstack([self.R, self.t[:, None]]))

    @property
    def rvec(self) -> F64:
        return np.asarray(cv2.Rodrigues(self.R)[0].ravel())

    @property
    def tvec(self) -> F64:
        return self.t.copy()

    @property
    def center_m(self) -> F64:
        return np.asarray(-self.R.T @ self.t)

    def to_camera(self, p_world: F64) -> F64:
        return np.asarray(np.asarray(p_world) @ self.R.T + self.t)

    def distort(self, xn: F64, yn: F64) -> tuple[F64, F64]:
        """OpenCV distortion of normalised coordinates."""
        d = np.zeros(8)
        d[: len(self.dist)] = self.dist
        k1, k2, p1, p2, k3, k4, k5, k6 = d
        r2 = xn * xn + yn * yn
        radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
        xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        return xd, yd

    def project(self, p_world: F64) -> tuple[F64, F64]:
        """Pixels (N, 2) and depths (N,) (camera z, m) of world points (N, 3)."""
        pc = self.to_camera(np.atleast_2d(p_world))
        z = pc[:, 2]
        zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
        xd, yd = self.distort(pc[:, 0] / zs, pc[:, 1] / zs)
        u = self.K[0, 0] * xd + self.K[0, 1] * yd + self.K[0, 2]
        v = self.K[1, 1] * yd + self.K[1, 2]
        return np.stack([u, v], axis=-1), z

    def pixel_rays(self) -> F64:
        """Undistorted normalised ray (x, y) for every pixel centre, (H, W, 2) float32; NaN where
        no ray maps to the pixel (beyond the fold of a strong distortion polynomial)."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64),
                           np.arange(self.height, dtype=np.float64))
        pts = np.stack([u.ravel(), v.ravel()], axis=-1)[:, None, :]
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
        if np.any(self.dist != 0):
            und = np.asarray(cv2.undistortPoints(pts, self.K, self.dist, criteria=crit),
                             dtype=np.float64).reshape(-1, 2)
            # keep only rays that distort back onto their pixel, inside the monotonic part of the
            # radial polynomial (a real lens shows black there: the image circle ends)
            xd, yd = self.distort(und[:, 0], und[:, 1])
            back = np.stack([self.K[0, 0] * xd + self.K[0, 1] * yd + self.K[0, 2],
                             self.K[1, 1] * yd + self.K[1, 2]], axis=-1)
            r = np.hypot(und[:, 0], und[:, 1])
            rr = np.linspace(0.0, max(float(r.max()), 1e-6) * 1.01, 2048)
            xr, _ = self.distort(rr, np.zeros_like(rr))
            falling = np.flatnonzero(np.diff(xr) <= 0)
            r_max = rr[falling[0]] if falling.size else np.inf
            bad = (np.linalg.norm(back - pts[:, 0, :], axis=1) > 0.5) | (r >= r_max)
            und[bad] = np.nan
        else:
            und = np.asarray(cv2.undistortPoints(pts, self.K, None), dtype=np.float64)
        return np.asarray(und.reshape(self.height, self.width, 2), dtype=np.float32)
