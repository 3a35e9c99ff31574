"""The appearance-update gate of paper Sec. II.C: three conditions, exactly as the paper has them.

For every tracked part, the tracker's new appearance template is kept (and its position used as a
measurement) only when all three hold:

1. ``appearanceChange < appearance_threshold``: the chi-squared distance (paper Eq. 2,
   ``sum (H1 - H2)^2 / H1`` with H1 the new template's histogram, H2 the existing one's) between
   the new template and the existing dictionary template (the pipeline keeps the histogram of the
   last template the gate accepted);
2. ``abs(positionChange - 3dPositionChange) < position_threshold``: ``positionChange`` is the
   Euclidean distance between the previous position estimate of the part and the tracker's new
   position, ``3dPositionChange`` the distance between the previous and the new projected position
   from the inertial pose (both scalars, as in the paper). The pipeline passes the tracker's own
   previous estimate (where its search stood), not the fused output: with the fused output a
   fused pose that is off makes every correct tracker look like it jumped, and the gate would then
   lock itself out for good;
3. ``mean(nonzeros(abs(distanceChange))) < distance_threshold``: ``distanceChange`` is the change,
   from the previous estimate to the new tracked positions, of the separation of each pair of
   connected parts (:data:`edge.types.JOINT_LINKS`). The paper writes one matrix; we evaluate it
   per part over the links that touch that part (a hand that jumps must not veto the opposite
   shoulder), which is the reading that lets "a part's update" be decided part by part.

Otherwise the old template is kept and the part falls back to the IMU-predicted position.

Pixel thresholds: a threshold tuned for one camera distance is wrong for another, so with
``relative_to_body`` (the default) ``position_threshold`` and ``distance_threshold`` are fractions
of the subject's current projected shoulder width in pixels (the paper's fixed-pixel thresholds
assume its one camera). The defaults were chosen on the training scenario only (see
``edge/commands/eval_fusion.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edge.types import JOINT_LINKS, JOINTS

F64 = NDArray[np.float64]

_J = {j: i for i, j in enumerate(JOINTS)}
#: JOINT_LINKS as index pairs into JOINTS order.
LINK_INDEX: tuple[tuple[int, int], ...] = tuple((_J[a], _J[b]) for a, b in JOINT_LINKS)


@dataclass(frozen=True)
class GateParams:
    """Gate thresholds (paper Sec. II.C). Chi-squared units for appearance; see module doc."""

    # chosen on the training scenario short_test (see eval_fusion.TRAINING_SCENARIO) from a few
    # candidates: chi-squared changes of correctly tracked 32x32 templates there reach 1-2
    appearance_threshold: float = 2.0
    position_threshold: float = 0.5
    distance_threshold: float = 0.5
    relative_to_body: bool = True

    def __post_init__(self) -> None:
        for name in ("appearance_threshold", "position_threshold", "distance_threshold"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"GateParams.{name} must be a positive number, got {v!r}")


@dataclass(frozen=True)
class GateDecision:
    """One part's gate evaluation (all distances in pixels)."""

    joint: str
    appearance_change: float
    position_change: float
    imu_position_change: float
    distance_change: float  # NaN when every incident link's change was exactly zero
    appearance_ok: bool
    position_ok: bool
    distance_ok: bool
    position_threshold_px: float
    distance_threshold_px: float

    @property
    def accepted(self) -> bool:
        return self.appearance_ok and self.position_ok and self.distance_ok

    def as_dict(self) -> dict[str, object]:
        return {
            "joint": self.joint, "accepted": self.accepted,
            "appearance_change": self.appearance_change, "appearance_ok": self.appearance_ok,
            "position_change_px": self.position_change,
            "imu_position_change_px": self.imu_position_change, "position_ok": self.position_ok,
            "distance_change_px": self.distance_change, "distance_ok": self.distance_ok,
        }


def chi_squared(h_new: ArrayLike, h_old: ArrayLike) -> float:
    """Paper Eq. 2: ``sum over bins with H1 != 0 of (H1 - H2)^2 / H1`` (H1 = ``h_new``).

    Identical to OpenCV's ``compareHist(H1, H2, HISTCMP_CHISQR)`` (which also skips H1 = 0 bins).
    """
    a = np.asarray(h_new, dtype=np.float64).ravel()
    b = np.asarray(h_old, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"histograms differ in size: {a.shape} vs {b.shape}")
    nz = a != 0
    return float(np.sum((a[nz] - b[nz]) ** 2 / a[nz]))


def evaluate(params: GateParams, new_px: ArrayLike, prev_px: ArrayLike, imu_prev_px: ArrayLike,
             imu_new_px: ArrayLike, appearance_change: ArrayLike,
             body_scale_px: float = 1.0) -> list[GateDecision]:
    """The three conditions for the six parts (JOINTS order).

    ``new_px`` (6, 2): the trackers' new positions; ``prev_px``: the previous position estimates;
    ``imu_prev_px``/``imu_new_px``: previous and new projected positions from the inertial pose;
    ``appearance_change`` (6,): Eq. 2 values; ``body_scale_px``: the projected shoulder width used
    when ``params.relative_to_body``. NaN tracker positions fail every condition.
    """
    new = np.asarray(new_px, dtype=np.float64).reshape(len(JOINTS), 2)
    prev = np.asarray(prev_px, dtype=np.float64).reshape(len(JOINTS), 2)
    ip = np.asarray(imu_prev_px, dtype=np.float64).reshape(len(JOINTS), 2)
    inew = np.asarray(imu_new_px, dtype=np.float64).reshape(len(JOINTS), 2)
    app = np.asarray(appearance_change, dtype=np.float64).reshape(len(JOINTS))
    scale = float(body_scale_px) if params.relative_to_body else 1.0
    pos_thr = params.position_threshold * scale
    dist_thr = params.distance_threshold * scale
    pos_change = np.linalg.norm(new - prev, axis=1)
    imu_change = np.linalg.norm(inew - ip, axis=1)
    # distanceChange per link, from previous estimates to new tracked positions
    dchange = np.array([np.linalg.norm(new[a] - new[b]) - np.linalg.norm(prev[a] - prev[b])
                        for a, b in LINK_INDEX])
    out = []
    for i, name in enumerate(JOINTS):
        inc = np.array([dchange[k] for k, (a, b) in enumerate(LINK_INDEX) if i in (a, b)])
        nzv = np.abs(inc[inc != 0])
        dmean = float(np.mean(nzv)) if nzv.size else float("nan")
        app_ok = bool(app[i] < params.appearance_threshold)
        pos_ok = bool(abs(pos_change[i] - imu_change[i]) < pos_thr)
        # mean(nonzeros([])) is empty in the paper's MATLAB: nothing changed, so nothing to veto
        dist_ok = bool(dmean < dist_thr) if nzv.size else bool(np.all(np.isfinite(inc)))
        out.append(GateDecision(name, float(app[i]), float(pos_change[i]), float(imu_change[i]),
                                dmean, app_ok, pos_ok, dist_ok, pos_thr, dist_thr))
    return out
