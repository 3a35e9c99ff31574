"""How much a tracker's patch can say about where it is: measurement noise shaped by the patch.

The fusion's measurement noise per part was isotropic, set from the tracker's confidence (how
well its appearance model explains the patch) and raised by covariance matching. Neither says
whether the patch *localises* anything: a box on a uniform shirt is explained perfectly at any
position along the shirt, and a box on the shoulder's outline only across the outline. On the
rig such answers sit wherever the search put them, around the UKF's prediction: measured on the
fused part-frames of wash_self (400 frames, tracker seed 0), the parts whose patch held the
least structure (lowest third of the structure tensor's eigenvalues) answered with errors that
carry the prediction's whole (least-squares slope 1.08 of the answer's error on the
prediction's, RMS 24.1 px against the prediction's 19.4) while the top third's slope was 0.59
(10.7 against 9.6 px); on bend_scoop_lift 1.02 and 0.77 (28.8 / 26.3 and 12.6 / 11.8 px).
An answer that only echoes the prediction adds its own noise to the fused pose and nothing
else.

The structure tensor of the patch, ``N = sum over its pixels of g g^T`` (``g`` the intensity
gradient, per image pixel), is the information a shift of the patch has in each direction
(Foerstner's precision of least-squares matching: ``cov = sigma_n^2 N^-1``). Its absolute
value says nothing useful here (a patch matched to 0.1 px by that formula is 10-20 px off on
the rig, the error is the model's, not the pixels' noise), so it is used relative to the scene:
``ref`` is the median over the six parts of the first frame's mean eigenvalue (the boxes the
tracking starts from; the same contrast, size and lighting as what follows), and along each
eigen-direction of the current answer's patch the measurement variance is multiplied by
``clip(ref_factor * ref / lambda_k, 1, max_factor)``. It is only ever raised: a part with at
least the scene's typical structure keeps the confidence's sd, one on a flat shirt counts
little, and an edge counts across itself only.

``structure_tensor(gray, box)``; ``scene_reference(tensors)``; ``noise_shape(N, ref, params)``
-> (2, 2) multiplier of the part's variance (``PoseUKF.update(..., shapes=...)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

#: side of the patch the tensor is taken on (the trackers' template side)
PATCH = 32


@dataclass(frozen=True)
class StructureParams:
    """``ref_factor``: the information (relative to the scene's first-frame median) below which
    a direction's variance is raised; ``max_factor``: the most it is raised (16: the sd at most
    four times the confidence's)."""

    ref_factor: float = 1.0
    max_factor: float = 16.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.ref_factor) and self.ref_factor > 0):
            raise ValueError(f"ref_factor must be > 0, got {self.ref_factor}")
        if not (np.isfinite(self.max_factor) and self.max_factor >= 1):
            raise ValueError(f"max_factor must be >= 1, got {self.max_factor}")


def structure_tensor(gray: F32, box: tuple[float, float, float, float]) -> F64:
    """(2, 2) structure tensor of the patch ``box`` = (x, y, w, h) of a float grey image in
    [0, 1], in image pixels: the box is resampled to :data:`PATCH` x :data:`PATCH`, its central
    differences taken (border rows and columns left out) and scaled back by the box's size,
    summed over the image pixels the box covers. NaN (2, 2) for a box that is not finite or
    has no area."""
    x, y, w, h = (float(v) for v in box)
    if not (np.isfinite([x, y, w, h]).all() and w >= 1.0 and h >= 1.0):
        return np.full((2, 2), np.nan)
    g = np.asarray(gray, dtype=np.float32)
    patch = cv2.getRectSubPix(g, (max(2, round(w)), max(2, round(h))), (x + w / 2, y + h / 2))
    patch = cv2.resize(patch, (PATCH, PATCH), interpolation=cv2.INTER_AREA).astype(np.float64)
    gu = 0.5 * (patch[1:-1, 2:] - patch[1:-1, :-2])  # per template pixel
    gv = 0.5 * (patch[2:, 1:-1] - patch[:-2, 1:-1])
    sx, sy = w / PATCH, h / PATCH  # image pixels per template pixel
    gx, gy = gu / sx, gv / sy
    area = sx * sy  # image pixels per template pixel
    return area * np.array([[np.sum(gx * gx), np.sum(gx * gy)],
                            [np.sum(gx * gy), np.sum(gy * gy)]])


def scene_reference(tensors: list[F64] | F64) -> float:
    """The median over parts of each tensor's mean eigenvalue (its trace / 2), ignoring NaN;
    NaN when none is finite."""
    tr = [0.5 * float(np.trace(t)) for t in np.asarray(tensors, dtype=np.float64).reshape(-1, 2, 2)]
    tr = [v for v in tr if np.isfinite(v)]
    return float(np.median(tr)) if tr else float("nan")


def noise_shape(tensor: F64, ref: float, params: StructureParams) -> F64:
    """(2, 2) symmetric multiplier of a part's isotropic variance: along each eigenvector of
    ``tensor`` with eigenvalue ``lambda``, ``clip(ref_factor * ref / lambda, 1, max_factor)``.
    The identity when ``ref`` or the tensor is not finite (nothing is known: left as it was)."""
    t = np.asarray(tensor, dtype=np.float64)
    if not (np.isfinite(ref) and ref > 0 and np.all(np.isfinite(t))):
        return np.eye(2)
    lam, vec = np.linalg.eigh(0.5 * (t + t.T))
    with np.errstate(divide="ignore"):
        f = np.where(lam > 0, params.ref_factor * ref / np.maximum(lam, 1e-300), np.inf)
    f = np.clip(f, 1.0, params.max_factor)
    out: F64 = (vec * f) @ vec.T
    return out
