"""Incremental PCA with a forgetting factor: the sequential Karhunen-Loeve update with the mean
update of Ross, Lim, Lin & Yang, "Incremental Learning for Robust Visual Tracking", IJCV 2008
(their Sec. 3.1 and Fig. 1: "R = [f Sigma, U^T B_hat; 0, B_tilde^T (B_hat - U U^T B_hat)]").

Weighting, exactly: every update multiplies the weight of every sample already in the model by
``f**2`` and adds the new samples with weight 1. The model then is, at every step, the thin SVD of
the weighted, weighted-mean-centred data ``[sqrt(w_i) (x_i - mu_w)]`` (truncated to
``max_basis``). Ross et al. scale the singular values by ``f`` (so the scatter by ``f**2``), as
here, but weight the old mean by ``f n`` rather than ``f**2 n``; we use ``f**2`` for the mean too,
so the update is exactly a weighted batch SVD (tests/unit/test_vision_subspace.py checks it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Subspace:
    """A PCA appearance model: ``mean`` (d,), ``basis`` (d, k) orthonormal columns,
    ``singular`` (k,) descending, ``weight`` the total (forgotten) sample weight."""

    mean: F64
    basis: F64
    singular: F64
    weight: float

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    @property
    def rank(self) -> int:
        return int(self.basis.shape[1])

    @staticmethod
    def start(x0: NDArray[np.floating]) -> Subspace:
        """A model holding one sample: mean = x0, no basis yet, weight 1."""
        x = np.asarray(x0, np.float64).ravel().copy()
        return Subspace(x, np.zeros((x.size, 0)), np.zeros(0), 1.0)


def sklm_update(model: Subspace, batch: NDArray[np.floating], forget: float = 1.0,
                max_basis: int = 16, rel_tol: float = 1e-9) -> Subspace:
    """Add ``batch`` (m, d) rows to ``model``; return the new model.

    ``forget`` in (0, 1] (1 remembers everything). Directions whose singular value falls below
    ``rel_tol`` times the largest are dropped, then at most ``max_basis`` are kept.

    Raises:
        ValueError: wrong shapes, forget outside (0, 1], or max_basis < 1.
    """
    b = np.asarray(batch, np.float64)
    if b.ndim != 2 or b.shape[1] != model.dim or b.shape[0] < 1:
        raise ValueError(f"batch must be (m, {model.dim}) with m >= 1, got {b.shape}")
    if not 0.0 < forget <= 1.0:
        raise ValueError(f"forget must be in (0, 1], got {forget}")
    if max_basis < 1:
        raise ValueError(f"max_basis must be >= 1, got {max_basis}")
    m = b.shape[0]
    w_old = forget * forget * model.weight
    mu_b = b.mean(axis=0)
    mu = (w_old * model.mean + m * mu_b) / (w_old + m)
    # Columns: the new samples about their own mean plus one column carrying the shift of means
    # (Ross et al. Sec. 3.1, with the forgotten old weight).
    cols = np.empty((model.dim, m + 1))
    cols[:, :m] = (b - mu_b).T
    cols[:, m] = np.sqrt(w_old * m / (w_old + m)) * (model.mean - mu_b)
    u0, s0 = model.basis, model.singular
    if u0.shape[1] == 0:
        u, s, _ = np.linalg.svd(cols, full_matrices=False)
    else:
        proj = u0.T @ cols
        resid = cols - u0 @ proj
        q, _ = np.linalg.qr(resid)
        k, n = u0.shape[1], cols.shape[1]
        r = np.zeros((k + n, k + n))
        r[:k, :k] = np.diag(forget * s0)
        r[:k, k:] = proj
        r[k:, k:] = q.T @ resid
        ur, s, _ = np.linalg.svd(r, full_matrices=False)
        u = np.hstack([u0, q]) @ ur
    keep = s > rel_tol * (s[0] if s.size and s[0] > 0 else 1.0)
    keep[max_basis:] = False
    return Subspace(mu, np.ascontiguousarray(u[:, keep]), s[keep], w_old + m)
