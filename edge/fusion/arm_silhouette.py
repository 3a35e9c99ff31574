"""The elbow from the arm's silhouette: where a segment is seen against the room, its centre
line on the subject colour mask says on which line the elbow lies (session 15;
``PipelineParams.arm_lines``).

Why: the IMUs give each segment's orientation, but their heading drifts, and after the shoulders
and hands are measured the elbow is what is left: the elbow trackers are the weakest answers
(the gate-accepted right-elbow answers a median 16-47 px off on three of four rig scenarios),
and the hand's own axis is too noisy (fusion README, session 14). A forearm held away from the
body is a bar of shirt colour on the room's: its two edges are sharp on the colour mask, and the
elbow lies on the bar's centre line.

How (:func:`segment_line`): at a few places along the predicted segment (``fractions`` of its
image length, the ends left out: there it meets the hand or the torso), a profile across it reads
the mask; the run of subject pixels nearest the predicted centre line must end inside the
profile on both sides (the room on either side: a run reaching the profile's end is an arm over
the shirt, which shows no edge) and be about as wide as the segment (``width_range`` of its
projected diameter, ``width_m`` times the pixels per metre at its middle). A line through the
runs' middles (at least ``min_profiles``, residual sd at most ``max_resid_px``) is the segment's
centre line.

Into the filter (:func:`elbow_from_lines`): each line is a measurement of the elbow across the
line only. The elbow measurement is the predicted elbow moved onto the line(s), with a
covariance of ``sd_across_px`` across each line and ``sd_along_px`` along it (two lines: their
information added), so the update moves the elbow across the arm's line and hardly along it.

Measured in the pipeline (tracker seed 0, 400 frames, distance of the true elbow from the line;
the prediction's line at the same frames): forearms short_test 0.6-1.0 px against 3.2-4.0,
punch_walking 1.2-3.5 against 8.7-9.9, bend_scoop_lift 0.7-1.9 against 6.0-6.9, h_bend_b 1.8-7.9
against 12.2-13.3; found on 3-56 % of frames. Upper arms were worse than the prediction on two of
those four scenarios (they meet the torso), so only the forearms are measured by default
(``segments``; the eighty-run comparison is in edge/fusion/README.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]


class ArmSilhouetteError(ValueError):
    """Bad parameters or inputs for the arm silhouette cue."""


@dataclass(frozen=True)
class ArmLineParams:
    """See the module docstring. ``search_px``: how far either side of the predicted centre
    line a profile looks, beyond the segment's own width. ``segments``: which lines measure the
    elbow, of "forearm" and "upper_arm"."""

    width_m: float = 0.10
    width_range: tuple[float, float] = (0.4, 2.0)
    search_px: float = 25.0
    fractions: tuple[float, ...] = (0.3, 0.45, 0.6, 0.75)
    min_profiles: int = 3
    max_resid_px: float = 3.0
    min_length_px: float = 8.0
    sd_across_px: float = 3.0
    sd_along_px: float = 50.0
    segments: tuple[str, ...] = ("forearm",)

    def __post_init__(self) -> None:
        lo, hi = self.width_range
        if not (self.width_m > 0 and 0 < lo < hi):
            raise ArmSilhouetteError(f"need width_m > 0 and 0 < width_range[0] < [1], got "
                                     f"{self.width_m}, {self.width_range}")
        if not self.fractions or not all(0 < f < 1 for f in self.fractions):
            raise ArmSilhouetteError(f"fractions must lie in (0, 1), got {self.fractions}")
        if not (2 <= self.min_profiles <= len(self.fractions)):
            raise ArmSilhouetteError(f"min_profiles must be 2..{len(self.fractions)}, got "
                                     f"{self.min_profiles}")
        for name in ("search_px", "max_resid_px", "min_length_px", "sd_across_px",
                     "sd_along_px"):
            v = getattr(self, name)
            if not (v > 0 and np.isfinite(v)):
                raise ArmSilhouetteError(f"{name} must be positive, got {v}")
        bad = set(self.segments) - {"forearm", "upper_arm"}
        if bad or not self.segments:
            raise ArmSilhouetteError(f"segments must be of 'forearm', 'upper_arm', got "
                                     f"{self.segments}")


@dataclass(frozen=True)
class SegmentLine:
    """A segment's measured centre line: a ``point`` on it (2,), its unit ``direction`` (2,),
    the profiles' residual sd (px) and how many profiles made it."""

    point: F64
    direction: F64
    resid_px: float
    profiles: int

    def distance(self, uv: F64) -> float:
        """Distance of the pixel ``uv`` from the line."""
        r = np.asarray(uv, dtype=np.float64) - self.point
        return float(abs(self.direction[0] * r[1] - self.direction[1] * r[0]))


def _on_mask(mask: U8, pts: F64) -> NDArray[np.bool_]:
    h, w = mask.shape[:2]
    x = np.round(pts[..., 0])
    y = np.round(pts[..., 1])
    inside = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x < w) & (y >= 0) & (y < h)
    xi = np.where(inside, x, 0).astype(np.intp)
    yi = np.where(inside, y, 0).astype(np.intp)
    return np.asarray(inside & (mask[yi, xi] > 0))


def segment_line(mask: U8, a_uv: F64, b_uv: F64, width_px: float,
                 params: ArmLineParams) -> tuple[SegmentLine | None, str]:
    """The centre line of the segment predicted from ``a_uv`` to ``b_uv`` (pixels) on ``mask``
    (H, W; non-zero = subject), or None with why: "short" (the segment is under
    ``min_length_px`` in the image), "no edges" (too few profiles crossed it against the room),
    "bent" (their middles are not on one line)."""
    p = params
    a = np.asarray(a_uv, dtype=np.float64)
    b = np.asarray(b_uv, dtype=np.float64)
    d = b - a
    length = float(np.linalg.norm(d))
    if not (np.isfinite(length) and np.isfinite(width_px)) or length < p.min_length_px:
        return None, "short"
    d = d / length
    n = np.array([-d[1], d[0]])
    half = int(np.ceil(p.search_px + width_px))
    ts = np.arange(-half, half + 1, dtype=np.float64)
    fr = np.asarray(p.fractions, dtype=np.float64)
    centres = a[None, :] + (fr * length)[:, None] * d[None, :]
    on = _on_mask(mask, centres[:, None, :] + ts[None, :, None] * n[None, None, :])
    along, off = [], []
    for f, row in zip(fr, on, strict=True):
        idx = np.flatnonzero(row)
        if not len(idx):
            continue
        k = int(idx[np.argmin(np.abs(idx - half))])
        # the run of subject pixels through k
        gaps_lo = np.flatnonzero(~row[:k])
        gaps_hi = np.flatnonzero(~row[k:])
        if not len(gaps_lo) or not len(gaps_hi):
            continue  # the run reaches the profile's end: no edge on that side (over the shirt)
        lo, hi = int(gaps_lo[-1]) + 1, k + int(gaps_hi[0]) - 1
        w = hi - lo + 1
        if not (p.width_range[0] * width_px <= w <= p.width_range[1] * width_px):
            continue
        along.append(f * length)
        off.append(0.5 * (ts[lo] + ts[hi]))
    if len(along) < p.min_profiles:
        return None, "no edges"
    A = np.stack([np.ones(len(along)), np.asarray(along)], axis=1)
    y = np.asarray(off)
    coef = np.linalg.lstsq(A, y, rcond=None)[0]
    res = y - A @ coef
    sd = float(np.sqrt(np.sum(res ** 2) / max(len(y) - 2, 1)))
    if sd > p.max_resid_px:
        return None, "bent"
    direction = d + coef[1] * n
    return SegmentLine(a + coef[0] * n, direction / np.linalg.norm(direction), sd,
                       len(along)), "ok"


def elbow_from_lines(pred_uv: F64, lines: list[SegmentLine],
                     params: ArmLineParams) -> tuple[F64, F64]:
    """The elbow measurement (2,) and its covariance (2, 2) from the lines it lies on: the
    predicted elbow moved onto them (their information added: sd_across_px across each line,
    sd_along_px along it)."""
    if not lines:
        raise ArmSilhouetteError("elbow_from_lines needs at least one line")
    pred = np.asarray(pred_uv, dtype=np.float64)
    info = np.zeros((2, 2))
    rhs = np.zeros(2)
    for ln in lines:
        n = np.array([-ln.direction[1], ln.direction[0]])
        foot = pred - float(np.dot(pred - ln.point, n)) * n
        w = (np.outer(n, n) / params.sd_across_px ** 2
             + np.outer(ln.direction, ln.direction) / params.sd_along_px ** 2)
        info += w
        rhs += w @ foot
    cov = np.linalg.inv(info)
    return cov @ rhs, 0.5 * (cov + cov.T)
