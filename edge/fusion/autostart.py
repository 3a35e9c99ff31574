"""Automatic start of the trackers from a known camera: where is the subject standing?

The paper starts its trackers from given first-frame boxes. With a camera calibrated in an
earlier session (the ceiling camera does not move; :mod:`edge.service.camera_store` keeps it),
the IMU pose gives every body part's position relative to the root, so only the root is missing:
the IMUs measure no position. This module finds it from the background subtractor's foreground
mask, then the trackers start from :func:`edge.pipeline.boxes_from_pose` at that root.

Method (pure maths: arrays in, a :class:`RootSearch` out):

1. *Candidates.* The root is assumed on the horizontal plane of the calibration root's height
   (``root_z_m``: 0 for a self-calibrated camera, whose world origin is the root of its first
   calibration frame) shifted by ``height_offsets_m`` (+-10 cm: standing; another subject's
   hip height) and, only when no standing placement is accepted, by ``seated_offsets_m`` (-0.2
   to -0.5 m: the hip drops by about that when one sits). Standing first because one camera
   cannot tell a lower, nearer body from a higher, farther one well: with the seated heights
   searched too, the rig's standing subjects were placed up to 1.1 m too far along the ray
   (0.5 m with the standing band alone; true camera, first accepted frame). Every grid pixel near the
   foreground (the mask downscaled by ``coarse_scale``, dilated) is taken as the projection of
   the mid-torso; its viewing ray cut with that plane gives one candidate root per offset.
2. *Score.* The body the IMUs describe (torso, girdle, arm and forearm capsules, hands, head:
   radii of an adult, in metres, projected at each joint's depth) is drawn as a silhouette S and
   compared with the foreground F inside a window around it (S's box, widened by
   ``window_margin``): IoU = |S & F| / |S | (F & window)|. The arm configuration is known from
   the IMUs, so a candidate that puts the arms where the foreground is scores high; foreground
   elsewhere (a window, a lamp) does not look like this body in this pose.
3. *Refinement.* A pattern search in (x, y, height) from the best coarse candidates on a finer
   mask (``fine_scale``), steps 8 cm to 1 cm.
4. *Refusal* (``root`` None and ``reason``): too little foreground (nobody moved yet), too much
   (a lamp switched, the background model's first frame), a best IoU under ``min_score``, or a
   second, distinct body placement (its mid-torso more than ``distinct_widths`` projected
   shoulder widths away) scoring at least ``ambiguity_ratio`` of the best.

The background model learns the subject into the background at the first frame (a person in
the room when the session starts), so the early masks show only what moved: mostly the arms.
:class:`AutoStarter` therefore accumulates the masks of the last ``accumulate_frames`` frames
(pixel-wise maximum), tries every ``every_frames`` frames once ``min_frames`` have been seen, and
accepts only when ``confirm`` successive tries agree within ``agree_m``.

Measured on the simulated rig: see edge/fusion/README.md, "Automatic start".
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.camera_model import CameraModel
from edge.skeleton import JOINT_INDEX, Skeleton

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]


class AutoStartError(ValueError):
    """Unusable input to the root search (a mask of the wrong shape or type, a bad parameter)."""


@dataclass(frozen=True)
class AutoStartParams:
    """Parameters of the root search (metres, pixels of the full frame unless named).

    ``height_offsets_m``: root heights tried, relative to ``root_z_m`` (standing);
    ``seated_offsets_m``: tried only when no standing placement reaches ``min_score``. ``coarse_scale`` /
    ``fine_scale``: mask downscale of the coarse search and of the refinement. ``stride_px``:
    candidate grid step on the coarse mask. ``min_foreground`` / ``max_foreground``: fraction
    of the image that must / may be foreground. ``min_score``: least IoU accepted.
    ``ambiguity_ratio``, ``distinct_widths``: see the module docstring. ``window_margin``:
    window around the silhouette, as a fraction of its box. Body radii ``*_radius_m``.
    """

    height_offsets_m: tuple[float, ...] = (0.1, 0.05, 0.0, -0.05, -0.1)
    seated_offsets_m: tuple[float, ...] = (-0.2, -0.3, -0.4, -0.5)
    coarse_scale: int = 8
    fine_scale: int = 4
    stride_px: int = 2
    min_foreground: float = 0.002
    max_foreground: float = 0.3
    min_score: float = 0.25
    ambiguity_ratio: float = 0.9
    distinct_widths: float = 1.5
    window_margin: float = 0.25
    max_candidates: int = 4000
    torso_radius_m: float = 0.15
    girdle_radius_m: float = 0.07
    upper_arm_radius_m: float = 0.055
    forearm_radius_m: float = 0.045
    hand_radius_m: float = 0.045
    hand_length_m: float = 0.09
    head_radius_m: float = 0.11
    head_above_neck_m: float = 0.2

    def __post_init__(self) -> None:
        if not self.height_offsets_m:
            raise AutoStartError("height_offsets_m must not be empty")
        if self.coarse_scale < 1 or self.fine_scale < 1 or self.stride_px < 1:
            raise AutoStartError("coarse_scale, fine_scale and stride_px must be >= 1")
        if not 0.0 <= self.min_foreground < self.max_foreground <= 1.0:
            raise AutoStartError("need 0 <= min_foreground < max_foreground <= 1")
        if not 0.0 < self.ambiguity_ratio <= 1.0:
            raise AutoStartError("ambiguity_ratio must be in (0, 1]")


@dataclass(frozen=True)
class RootSearch:
    """One search's answer. ``root`` (3,) world m, or None with ``reason`` saying why.

    ``score``: IoU of the best placement (0..1); ``runner_up``: best IoU of a distinct
    placement (0 when none); ``foreground``: foreground fraction of the mask searched;
    ``candidates``: placements scored in the coarse search."""

    root: F64 | None
    score: float
    runner_up: float
    foreground: float
    candidates: int
    reason: str = ""

    @property
    def found(self) -> bool:
        return self.root is not None

    def as_dict(self) -> dict[str, object]:
        return {"root_m": None if self.root is None else [round(float(v), 3) for v in self.root],
                "score": round(self.score, 3), "runner_up": round(self.runner_up, 3),
                "foreground": round(self.foreground, 4), "candidates": self.candidates,
                "reason": self.reason}


# --- the body silhouette ----------------------------------------------------------------------
def _body_points(skeleton: Skeleton, q: F64, params: AutoStartParams) -> tuple[F64, list[
        tuple[int, int, float]], list[tuple[int, float]]]:
    """Body points relative to the root (K, 3), capsules (a, b, radius) and discs (i, radius)."""
    rel = skeleton.relative(q)  # (8, 3) MODEL_JOINTS
    up = rel[JOINT_INDEX["neck"]] - rel[JOINT_INDEX["root"]]
    up = up / max(float(np.linalg.norm(up)), 1e-9)
    pts = [rel[i] for i in range(rel.shape[0])]
    caps: list[tuple[int, int, float]] = []
    discs: list[tuple[int, float]] = []
    j = JOINT_INDEX
    caps.append((j["root"], j["neck"], params.torso_radius_m))
    for side in ("left", "right"):
        sh, el, ha = j[f"{side}_shoulder"], j[f"{side}_elbow"], j[f"{side}_hand"]
        caps.append((j["neck"], sh, params.girdle_radius_m))
        caps.append((sh, el, params.upper_arm_radius_m))
        caps.append((el, ha, params.forearm_radius_m))
        d = rel[ha] - rel[el]
        d = d / max(float(np.linalg.norm(d)), 1e-9)
        pts.append(rel[ha] + params.hand_length_m * d)
        caps.append((ha, len(pts) - 1, params.hand_radius_m))
    pts.append(rel[j["neck"]] + params.head_above_neck_m * up)
    discs.append((len(pts) - 1, params.head_radius_m))
    mid = 0.5 * (rel[j["root"]] + rel[j["neck"]])
    pts.append(mid)  # the last point: the mid-torso, the candidates' anchor
    return np.asarray(pts), caps, discs


class _Scorer:
    """IoU of the projected body with one (downscaled) mask, for many root placements."""

    def __init__(self, camera: CameraModel, pts_rel: F64, caps: list[tuple[int, int, float]],
                 discs: list[tuple[int, float]], mask: U8, scale: int, margin: float) -> None:
        self.camera = camera
        self.pts_rel = pts_rel
        self.caps = caps
        self.discs = discs
        self.scale = scale
        self.margin = margin
        h, w = mask.shape
        self.fg = np.asarray(cv2.resize(mask, (max(1, w // scale), max(1, h // scale)),
                                        interpolation=cv2.INTER_AREA) > 96, dtype=np.uint8)
        self.h, self.w = self.fg.shape
        self.f_px = float(camera.focal_px)

    def project(self, roots: F64) -> tuple[F64, F64]:
        """(N, K, 2) pixels at this scale and (N, K) depths of the body at ``roots`` (N, 3)."""
        X = roots[:, None, :] + self.pts_rel[None]
        uv = self.camera.project(X) / self.scale
        return uv, self.camera.depth(X)

    def scores(self, roots: F64) -> tuple[F64, F64]:
        """IoU per root (N,) (0 for a body partly behind the camera) and its anchor pixels."""
        uv, depth = self.project(roots)
        out = np.zeros(roots.shape[0])
        canvas = np.zeros((self.h, self.w), np.uint8)
        for n in range(roots.shape[0]):
            if np.any(depth[n] < 0.3) or not np.all(np.isfinite(uv[n])):
                continue
            out[n] = self._iou(uv[n], self.f_px / depth[n] / self.scale, canvas)
        return out, uv[:, -1, :]

    def _iou(self, uv: F64, ppm: F64, canvas: U8) -> float:
        r = np.array([c[2] for c in self.caps] + [d[1] for d in self.discs])
        idx = np.array([c[0] for c in self.caps] + [d[0] for d in self.discs])
        rad_px = r * ppm[idx]
        lo = np.floor(uv.min(axis=0) - rad_px.max()).astype(int)
        hi = np.ceil(uv.max(axis=0) + rad_px.max()).astype(int)
        size = hi - lo
        if size[0] <= 0 or size[1] <= 0 or hi[0] < 0 or hi[1] < 0 or lo[0] >= self.w \
                or lo[1] >= self.h:
            return 0.0
        m = (self.margin * size).astype(int)
        x0, y0 = max(0, lo[0] - m[0]), max(0, lo[1] - m[1])
        x1, y1 = min(self.w, hi[0] + m[0] + 1), min(self.h, hi[1] + m[1] + 1)
        roi = canvas[y0:y1, x0:x1]
        roi[:] = 0
        p = np.round((uv - [x0, y0]) * 8).astype(np.int32)  # 3 bits of sub-pixel precision
        for a, b, rad in self.caps:
            t = max(1, int(round(2 * rad * 0.5 * (ppm[a] + ppm[b]))))
            cv2.line(roi, (int(p[a, 0]), int(p[a, 1])), (int(p[b, 0]), int(p[b, 1])), 1, t,
                     cv2.LINE_8, 3)
        for i, rad in self.discs:
            cv2.circle(roi, (int(p[i, 0]), int(p[i, 1])), max(1, int(round(rad * ppm[i] * 8))),
                       1, -1, cv2.LINE_8, 3)
        f = self.fg[y0:y1, x0:x1]
        inter = int(np.count_nonzero(roi & f))
        union = int(np.count_nonzero(roi | f))
        return inter / union if union else 0.0


def _ray_plane(camera: CameraModel, uv_full: F64, z: float) -> tuple[F64, F64]:
    """World points (N, 3) where the viewing rays of pixels ``uv_full`` (N, 2) meet the plane at
    height ``z``, and a mask (N,) of the valid ones (in front of the camera). Lens distortion is
    ignored here: the refinement uses the full projection."""
    m = camera.P[:, :3]
    c = camera.centre
    d = np.linalg.solve(m, np.column_stack([uv_full, np.ones(len(uv_full))]).T).T  # (N, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (z - c[2]) / d[:, 2]
    X = c + lam[:, None] * d
    ok = np.isfinite(lam) & (np.abs(d[:, 2]) > 1e-9)
    X = np.where(ok[:, None], X, 0.0)
    ok &= camera.depth(X) > 0.3
    return X, ok


def find_root(camera: CameraModel, skeleton: Skeleton, q: F64, mask: U8, root_z_m: float,
              params: AutoStartParams | None = None) -> RootSearch:
    """The root (world m) that best explains the foreground ``mask`` with the IMU pose ``q``.

    ``camera``: the known camera; ``q`` (5, 4) segment orientations at the mask's frame;
    ``mask`` (H, W) uint8, nonzero = foreground (the full frame); ``root_z_m``: the height of
    the calibration root in the camera's world frame. Never raises for a mask without a
    person: the answer then has ``root`` None and a ``reason``.

    Raises:
        AutoStartError: ``mask`` not a 2-D uint8 array, or ``q`` not (5, 4).
    """
    p = params or AutoStartParams()
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.dtype != np.uint8:
        raise AutoStartError(f"mask must be a 2-D uint8 image, got {mask.dtype} {mask.shape}")
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (5, 4):
        raise AutoStartError(f"segment orientations must be (5, 4), got {q.shape}")
    fg_frac = float(np.count_nonzero(mask)) / mask.size
    if fg_frac < p.min_foreground:
        return RootSearch(None, 0.0, 0.0, fg_frac, 0,
                          f"too little foreground ({100 * fg_frac:.2f}% of the image, need "
                          f"{100 * p.min_foreground:.2f}%): nobody has moved yet")
    if fg_frac > p.max_foreground:
        return RootSearch(None, 0.0, 0.0, fg_frac, 0,
                          f"too much foreground ({100 * fg_frac:.0f}% of the image, at most "
                          f"{100 * p.max_foreground:.0f}%): the scene changed (lamp, camera "
                          "gain) or the background model is still learning")
    res = _search(camera, skeleton, q, mask, root_z_m, p, p.height_offsets_m, fg_frac)
    if res.root is None and res.score < p.min_score and p.seated_offsets_m:
        seated = _search(camera, skeleton, q, mask, root_z_m, p, p.seated_offsets_m, fg_frac)
        if seated.root is not None or seated.score > res.score:
            return seated
    return res


def _search(camera: CameraModel, skeleton: Skeleton, q: F64, mask: U8, root_z_m: float,
            p: AutoStartParams, offsets: tuple[float, ...], fg_frac: float) -> RootSearch:
    """Coarse search, refinement and refusal over one band of root heights."""
    pts, caps, discs = _body_points(skeleton, q, p)
    coarse = _Scorer(camera, pts, caps, discs, mask, p.coarse_scale, p.window_margin)
    # grid pixels near the foreground: the mid-torso may itself be background (the background
    # model learnt the still trunk), so the foreground is widened by about a torso width
    k = 2 * max(1, int(round(12 / p.coarse_scale * 4))) + 1
    near = cv2.dilate(coarse.fg, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    ys, xs = np.nonzero(near[::p.stride_px, ::p.stride_px])
    pix = (np.column_stack([xs, ys]) * p.stride_px + 0.5) * p.coarse_scale
    roots_l = []
    mid = pts[-1]
    for off in offsets:
        X, ok = _ray_plane(camera, pix, root_z_m + off + float(mid[2]))
        roots_l.append(X[ok] - mid)
    roots = np.concatenate(roots_l) if roots_l else np.zeros((0, 3))
    if roots.shape[0] > p.max_candidates:
        roots = roots[np.linspace(0, roots.shape[0] - 1, p.max_candidates).astype(int)]
    n_cand = int(roots.shape[0])
    if n_cand == 0:
        return RootSearch(None, 0.0, 0.0, fg_frac, 0,
                          "no foreground pixel's viewing ray meets the root's height plane in "
                          "front of the camera")
    s, anchor = coarse.scores(roots)
    order = np.argsort(-s)
    best = int(order[0])
    # projected shoulder width at the best placement (coarse pixels): what "distinct" means
    uvb, _ = coarse.project(roots[best:best + 1])
    jl, jr = JOINT_INDEX["left_shoulder"], JOINT_INDEX["right_shoulder"]
    width = max(float(np.linalg.norm(uvb[0, jl] - uvb[0, jr])), 2.0)
    # a placement with the body elsewhere; seen from this camera, the torso's 3D size also
    # separates a near from a far placement along the same ray
    far = np.linalg.norm(anchor - anchor[best], axis=1) > p.distinct_widths * width
    runner = float(s[far].max()) if np.any(far) else 0.0
    fine = _Scorer(camera, pts, caps, discs, mask, p.fine_scale, p.window_margin)
    tops = [best] + [int(i) for i in order[1:8]
                     if np.linalg.norm(roots[i] - roots[best]) > 0.15][:2]
    z_lo = root_z_m + min(offsets) - 0.05
    z_hi = root_z_m + max(offsets) + 0.05
    best_root, best_s = roots[best], -1.0
    for i in tops:
        r, sc = _refine(fine, roots[i], z_lo, z_hi)
        if sc > best_s:
            best_root, best_s = r, sc
    coarse_best = float(s[best])
    if best_s < p.min_score:
        return RootSearch(None, best_s, runner, fg_frac, n_cand,
                          f"no person-shaped foreground: the best placement of the IMU pose "
                          f"explains IoU {best_s:.2f} of it (need {p.min_score:.2f})")
    if coarse_best > 0 and runner >= p.ambiguity_ratio * coarse_best:
        return RootSearch(None, best_s, runner, fg_frac, n_cand,
                          f"ambiguous: a distinct placement scores {runner:.2f} against the "
                          f"best {coarse_best:.2f} (ratio {runner / coarse_best:.2f} >= "
                          f"{p.ambiguity_ratio:.2f})")
    return RootSearch(np.asarray(best_root, dtype=np.float64), best_s, runner, fg_frac, n_cand)


def _refine(scorer: _Scorer, root: F64, z_lo: float, z_hi: float) -> tuple[F64, float]:
    """Pattern search on (x, y, z) of the root, steps 8 cm to 1 cm (the IoU is piecewise
    constant, so no gradient)."""
    cur = np.asarray(root, dtype=np.float64).copy()
    cur_s = float(scorer.scores(cur[None])[0][0])
    dirs = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1],
                     [1, 1, 0], [1, -1, 0], [-1, 1, 0], [-1, -1, 0]], dtype=np.float64)
    for step in (0.08, 0.04, 0.02, 0.01):
        for _ in range(12):
            cand = cur + step * dirs
            cand[:, 2] = np.clip(cand[:, 2], z_lo, z_hi)
            sc, _ = scorer.scores(cand)
            k = int(np.argmax(sc))
            if sc[k] <= cur_s:
                break
            cur, cur_s = cand[k], float(sc[k])
    return cur, cur_s


@dataclass
class AutoStarter:
    """Frames in, a root out once the search has confirmed it (the stateful part; no I/O).

    ``offer(mask, q)`` per frame (the pipeline's :meth:`~edge.pipeline.FusionPipeline.
    learn_background` mask and the IMU pose at that frame) returns the accepted
    :class:`RootSearch` (``found``) or None; ``last`` is the latest try (its ``reason`` says why
    not yet), ``tries`` how many searches ran, ``frames`` how many masks were offered.
    """

    camera: CameraModel
    skeleton: Skeleton
    root_z_m: float = 0.0
    params: AutoStartParams = field(default_factory=AutoStartParams)
    min_frames: int = 12
    every_frames: int = 3
    accumulate_frames: int = 8
    confirm: int = 2
    agree_m: float = 0.2
    last: RootSearch | None = None
    tries: int = 0
    frames: int = 0
    _masks: deque[U8] = field(default_factory=deque, repr=False)
    _agreed: list[F64] = field(default_factory=list, repr=False)

    def offer(self, mask: U8, q: F64) -> RootSearch | None:
        """One frame's foreground mask and IMU pose; the confirmed search or None."""
        self.frames += 1
        self._masks.append(np.asarray(mask, dtype=np.uint8))
        while len(self._masks) > self.accumulate_frames:
            self._masks.popleft()
        if self.frames < self.min_frames or (self.frames - self.min_frames) % self.every_frames:
            return None
        acc = self._masks[0].copy()
        for m in list(self._masks)[1:]:
            np.maximum(acc, m, out=acc)
        self.tries += 1
        res = find_root(self.camera, self.skeleton, q, acc, self.root_z_m, self.params)
        self.last = res
        if res.root is None:
            self._agreed = []
            return None
        if self._agreed and np.linalg.norm(res.root - self._agreed[-1]) > self.agree_m:
            self._agreed = []
        self._agreed.append(res.root)
        if len(self._agreed) >= self.confirm:
            return res
        return None
