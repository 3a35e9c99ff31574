"""The incremental PCA (sequential Karhunen-Loeve with mean update and forgetting) against a
batch SVD of the same forgetting-weighted data."""

from __future__ import annotations

import numpy as np
import pytest

from edge.vision.subspace import Subspace, sklm_update


def _weighted_batch(x0: np.ndarray, batches: list[np.ndarray], f: float):
    """Weights as the model defines them: each update multiplies old weights by f**2."""
    rows, w = [x0], [1.0]
    for b in batches:
        w = [wi * f * f for wi in w]
        rows.extend(b)
        w.extend([1.0] * len(b))
    x = np.array(rows)
    wt = np.array(w)
    mu = (wt[:, None] * x).sum(0) / wt.sum()
    a = (np.sqrt(wt)[:, None] * (x - mu)).T
    u, s, _ = np.linalg.svd(a, full_matrices=False)
    return mu, u, s, wt.sum()


@pytest.mark.parametrize("forget", [1.0, 0.95, 0.8])
def test_incremental_equals_batch_svd(forget: float) -> None:
    rng = np.random.default_rng(3)
    d = 40
    basis = rng.standard_normal((d, 6))
    x0 = rng.standard_normal(d)
    batches = [rng.standard_normal((5, 6)) @ basis.T + 0.05 * rng.standard_normal((5, d)) + 2.0
               for _ in range(4)]
    model = Subspace.start(x0)
    for b in batches:
        model = sklm_update(model, b, forget=forget, max_basis=d)
    mu, u, s, wsum = _weighted_batch(x0, batches, forget)
    k = model.rank
    assert k == 20  # 21 samples about their (weighted) mean span 20 directions
    np.testing.assert_allclose(model.mean, mu, rtol=0, atol=1e-10)
    np.testing.assert_allclose(model.weight, wsum, rtol=1e-12)
    np.testing.assert_allclose(model.singular, s[:20], rtol=1e-9, atol=1e-9)
    assert s[20] < 1e-9 * s[0]
    proj_inc = model.basis @ model.basis.T
    proj_batch = u[:, :20] @ u[:, :20].T
    np.testing.assert_allclose(proj_inc, proj_batch, atol=1e-8)
    np.testing.assert_allclose(model.basis.T @ model.basis, np.eye(k), atol=1e-10)


def test_truncation_keeps_the_leading_directions() -> None:
    rng = np.random.default_rng(4)
    d = 64
    basis = np.linalg.qr(rng.standard_normal((d, 3)))[0]
    scales = np.array([10.0, 5.0, 2.0])
    model = Subspace.start(np.zeros(d))
    for _ in range(8):
        b = (rng.standard_normal((5, 3)) * scales) @ basis.T + 0.01 * rng.standard_normal((5, d))
        model = sklm_update(model, b, forget=1.0, max_basis=3)
    assert model.rank == 3
    # The learnt 3-D subspace is the true one: principal angles ~0.
    cosines = np.linalg.svd(model.basis.T @ basis, compute_uv=False)
    assert cosines.min() > 0.999


def test_bad_inputs_raise() -> None:
    model = Subspace.start(np.zeros(8))
    with pytest.raises(ValueError, match="batch"):
        sklm_update(model, np.zeros((3, 7)))
    with pytest.raises(ValueError, match="forget"):
        sklm_update(model, np.zeros((3, 8)), forget=0.0)
    with pytest.raises(ValueError, match="max_basis"):
        sklm_update(model, np.zeros((3, 8)), max_basis=0)
