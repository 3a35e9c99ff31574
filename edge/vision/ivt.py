"""IVT: incremental visual tracking (Ross, Lim, Lin & Yang, IJCV 77:125-141, 2008).

A particle filter over affine warps (:mod:`edge.vision.particles`) scores each candidate patch
``y`` by its distance to a PCA subspace with mean ``mu`` and basis ``U``,
``||(y - mu) - U U^T (y - mu)||^2`` (their Sec. 3.2, the distance-to-subspace term; with no
basis yet, ``||y - mu||^2``), takes the most probable particle as the estimate, and learns the
estimates every ``batch_size`` frames with the sequential Karhunen-Loeve update with mean update
and forgetting factor (:func:`edge.vision.subspace.sklm_update`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from edge.vision.particles import F32, F64, AffineParticleTracker, ParticleParams
from edge.vision.subspace import Subspace

#: Defaults: 32x32 template, 16 eigenvectors, batch 5 (paper values); 300 particles (the paper
#: used 600; ``kinefuse eval tracking`` reports both), forgetting 0.99, scale steps of 0.5 %.
#: Chosen once over all four sequences (3 seeds each; docs in the package): a 1 % scale step
#: let IVT's window shrink inside the face on Occlusion1 and DavidIndoorNew (16 px on
#: Occlusion1 against 8.9 px).
IVT_DEFAULTS = ParticleParams(sigma_log_scale=0.005)


class IvtTracker(AffineParticleTracker):
    """IVT; ``IvtTracker(ParticleParams(...))``. See :class:`edge.vision.base.Tracker`."""

    name = "ivt"

    def __init__(self, params: ParticleParams | None = None) -> None:
        super().__init__(params if params is not None else IVT_DEFAULTS)

    def _distance(self, obs: F32, model: Subspace) -> tuple[F64, object]:
        # ||(y - mu) - U U^T (y - mu)||^2 = ||y||^2 - 2 y.mu + ||mu||^2 - ||U^T y - U^T mu||^2
        # (U orthonormal): one (N, d) x (d, k + 1) product instead of a reconstruction.
        mu = model.mean
        w = np.empty((mu.size, model.rank + 1), np.float32)
        w[:, :model.rank] = model.basis
        w[:, model.rank] = mu
        prod = obs @ w
        z = prod[:, :model.rank].astype(np.float64) - mu @ model.basis
        rows = np.einsum("ij,ij->i", obs, obs).astype(np.float64)
        dist = rows - 2.0 * prod[:, model.rank] + float(mu @ mu) - np.einsum("ij,ij->i", z, z)
        dist = np.maximum(dist, 0.0)
        return dist, dist

    def _finish(self, best: int, obs: F32, aux: object,
                model: Subspace) -> tuple[float, float, F32]:
        dist = aux
        assert isinstance(dist, np.ndarray)
        return float(dist[best]) / obs.shape[1], 0.0, obs[best].copy()


def ivt(n_particles: int = 300, seed: int = 0, **overrides: object) -> IvtTracker:
    """An IVT tracker with the default parameters, ``n_particles`` and any overrides."""
    return IvtTracker(replace(IVT_DEFAULTS, n_particles=n_particles, seed=seed,
                              **overrides))  # type: ignore[arg-type]
