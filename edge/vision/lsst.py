"""LSST: least soft-threshold squares tracking (Wang, Lu & Yang, CVPR 2013).

The observation model is a PCA subspace plus i.i.d. Gaussian-Laplacian noise,
``y - mu = U z + e + n`` with ``e`` sparse (Laplacian, occlusion) and ``n`` Gaussian. A candidate
``y`` is scored by the least soft-threshold squares distance
``d(y) = min_{z,e} 1/2 ||y - mu - U z - e||^2 + lambda ||e||_1``, solved by alternating
``z = U^T (y - mu - e)`` (U orthonormal) and ``e = S_lambda(y - mu - U z)`` (soft threshold)
for all particles at once; for the final ``z`` the minimum over ``e`` is the Huber function of the
residual, which is what we sum. The particle weight is ``exp(-d / likelihood_sigma)``.

Occlusion-aware update: in the chosen patch, pixels with ``e != 0`` are replaced by the
reconstruction ``mu + U z`` before the sample goes to the incremental PCA (the same sequential
Karhunen-Loeve update as IVT). A patch more than ``max_occlusion`` occluded is not learned at all.

Ours, not the paper's: lambda = 0.1 (grey levels in [0, 1]; 0.05 and 0.2 were worse over the
four sequences), the ``max_occlusion`` = 0.5 skip, and for speed only the best 20 % of particles
by the first (least-squares) pass get the remaining alternations; the rest keep the first pass's
Huber value, an upper bound of their LSS distance (``refine_fraction=1`` is the exact algorithm;
on Crossing and Occlusion1 both gave the same errors within the seed spread).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import cast

import numpy as np
from numpy.typing import NDArray

from edge.vision.base import TrackResult, VisionInputError
from edge.vision.particles import F32, F64, AffineParticleTracker, ParticleParams
from edge.vision.subspace import Subspace

#: The likelihood's distance carries the 1/2 of the LSS objective, so the weight sharpness
#: matching IVT's ``exp(-||r||^2 / 0.25)`` is ``exp(-d / 0.125)``. Scale steps of 1 %: LSST does
#: not shrink like IVT, and on Crossing (a pedestrian growing 31 -> 53 px) 0.5 % lost it.
LSST_DEFAULTS = ParticleParams(likelihood_sigma=0.125)


@dataclass(frozen=True)
class LsstParams:
    """lam: the soft threshold lambda, in intensity units ([0, 1] grey). iterations: alternations
    of z and e (the first is plain least squares). refine_fraction, min_refined: the share
    (at least ``min_refined``) of particles, best by the first pass, that get the remaining
    iterations; the others keep the first pass's value, an upper bound of their LSS distance
    (1.0: refine all, the exact algorithm; a speed trade, ours). max_occlusion: share of
    occluded pixels above which a patch is not learned."""

    lam: float = 0.1
    iterations: int = 5
    refine_fraction: float = 0.2
    min_refined: int = 16
    max_occlusion: float = 0.5

    def __post_init__(self) -> None:
        if not (self.lam > 0 and self.iterations >= 1 and 0 < self.max_occlusion <= 1
                and 0 < self.refine_fraction <= 1 and self.min_refined >= 1):
            raise VisionInputError(f"bad LSST parameters {self}")


class LsstTracker(AffineParticleTracker):
    """LSST; ``LsstTracker(ParticleParams(...), LsstParams(...))``."""

    name = "lsst"

    def __init__(self, params: ParticleParams | None = None,
                 lsst: LsstParams | None = None) -> None:
        super().__init__(params if params is not None else LSST_DEFAULTS)
        self.lsst = lsst if lsst is not None else LsstParams()

    def _distance(self, obs: F32, model: Subspace) -> tuple[F64, object]:
        lam = np.float32(self.lsst.lam)
        yc = obs - model.mean.astype(np.float32)
        n = yc.shape[0]
        if model.rank == 0:
            d0 = self._huber(yc, lam)
            return d0, (yc, d0)
        u = model.basis.astype(np.float32)
        ut = np.ascontiguousarray(u.T)
        # First pass for every particle: z0 = U^T (y - mu) (e = 0), whose Huber residual is an
        # upper bound of the LSS distance.
        z = yc @ u
        r = np.matmul(z, ut)
        np.subtract(yc, r, out=r)
        dist = self._huber(r, lam)
        if self.lsst.iterations > 1:
            # Refine the most promising share exactly; the rest keep their (larger) bound.
            m = min(n, max(self.lsst.min_refined, int(np.ceil(self.lsst.refine_fraction * n))))
            idx = np.argpartition(dist, m - 1)[:m] if m < n else np.arange(n)
            ycs, zs = yc[idx], z[idx]
            rs = r[idx]
            c = np.empty_like(rs)
            for _ in range(self.lsst.iterations - 1):
                # e = S_lambda(r) = r - clip(r); z <- U^T (y - mu - e) = z + U^T clip(r)
                # (U^T r = 0 at the least-squares z, and U^T U = I).
                np.clip(rs, -lam, lam, out=c)
                zs = zs + c @ u
                np.matmul(zs, ut, out=rs)
                np.subtract(ycs, rs, out=rs)
            dist[idx] = self._huber(rs, lam)
            r[idx] = rs
        return dist, (r, dist)

    @staticmethod
    def _huber(r: NDArray[np.floating], lam: np.float32) -> F64:
        # min over e of 1/2 (r - e)^2 + lambda |e| is Huber's function of r, which with
        # c = clip(r, -lambda, lambda) is c (r - c/2).
        c = np.clip(r, -lam, lam)
        out: F64 = (np.einsum("ij,ij->i", c, r).astype(np.float64)
                    - 0.5 * np.einsum("ij,ij->i", c, c).astype(np.float64))
        return out

    def _finish(self, best: int, obs: F32, aux: object,
                model: Subspace) -> tuple[float, float, F32]:
        r, dist = cast(tuple[F32, F64], aux)
        rb = r[best]
        occluded = np.abs(rb) > self.lsst.lam
        # Occluded pixels take the reconstruction mu + U z = y - r.
        sample = np.where(occluded, obs[best] - rb, obs[best]).astype(np.float32)
        return 2.0 * float(dist[best]) / obs.shape[1], float(occluded.mean()), sample

    def _accept(self, result: TrackResult) -> bool:
        return result.occlusion <= self.lsst.max_occlusion


def lsst(n_particles: int = 300, seed: int = 0, lam: float = 0.1, refine_fraction: float = 0.2,
         **overrides: object) -> LsstTracker:
    """An LSST tracker with the default parameters, ``n_particles``, ``lam``,
    ``refine_fraction`` and :class:`ParticleParams` overrides."""
    return LsstTracker(replace(LSST_DEFAULTS, n_particles=n_particles, seed=seed,
                               **overrides),  # type: ignore[arg-type]
                       LsstParams(lam=lam, refine_fraction=refine_fraction))
