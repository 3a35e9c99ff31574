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
   hip height) and by ``seated_offsets_m`` (-0.2 to -0.5 m: the hip drops by about that when
   one sits), the seated band chosen only when it scores ``seated_margin`` better. Standing is
   preferred because the silhouette hardly tells a lower, nearer body from a higher, farther
   one (same pixels, a few % of scale): the depth along the viewing ray rests on the height
   plane. With one band of both, the rig's standing subjects were placed up to 1.1 m too far
   along the ray (0.5 m with the standing band alone; true camera, first accepted frame); on
   the synthetic test, a body at exactly the calibration height is put 0.2 m too far and 7 cm
   low (4 % smaller), its joints within a few pixels. Every grid pixel near the
   foreground (the mask downscaled by ``coarse_scale``, dilated) is taken as the projection of
   the mid-torso; its viewing ray cut with that plane gives one candidate root per offset.
2. *Score.* The body the IMUs describe (torso, girdle, arm and forearm capsules, hands, head:
   radii of an adult, in metres, projected at each joint's depth) is drawn as a silhouette S and
   compared with the foreground blobs it touches (F_S: the whole connected components, so a
   body drawn too small, too far along the viewing ray, cannot leave out what it does not
   cover; with a window around the body instead, the synthetic test's answer sat 0.23 m too
   far): IoU = |S & F| / |S | (F_S - L)|, L the region the legs may take (no IMU on them: a
   vertical capsule under the root, neither explained nor counted against; with it counted,
   the root was pulled 0.34 m along the ray and 10 cm down, to cover the legs with the
   trunk). The arm configuration is known from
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

Measured on the simulated rig (``python -m edge.fusion.autostart_eval``, four shipped scenarios
and two held-out variants, the true camera and one self-calibrated on another run of the room,
raw and calibrated magnetometers; the table is in edge/fusion/README.md, "Automatic start"):
started in 45 of 48 runs, after 16-76 frames (two never started: a lamp switching keeps the
foreground over 30 %; one never confirmed), one false start (boxes 155 px off); boxes 6-38 px
off per joint otherwise (means 19-41 px per setting). The root is 0.15-0.8 m off, mostly along the
viewing ray. The fusion started this way was 1.5-3 times the ground-truth start's error over
the first 200 frames, but so was a start from the TRUE root with the true camera: a known
camera keeps the IMU world's heading error that the self-calibrated DLT absorbs. With the
heading search the boxes were better in three of the four settings (raw magnetometers, true
camera: 19.0 against 27.8 px), at 3x the CPU (300-600 ms a try here, 100-160 without).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from edge import quat
from edge.camera_model import CameraModel
from edge.skeleton import JOINT_INDEX, Skeleton

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]


class AutoStartError(ValueError):
    """Unusable input to the root search (a mask of the wrong shape or type, a bad parameter)."""


@dataclass(frozen=True)
class AutoStartParams:
    """Parameters of the root search (metres, pixels of the full frame unless named).

    ``height_offsets_m``: root heights of the coarse search relative to ``root_z_m`` (standing;
    the refinement moves within them +- 5 cm); ``seated_offsets_m``: searched too, chosen only
    when their best IoU beats the standing band's by ``seated_margin``.
    ``height_prior_per_m``: IoU given up per metre of root height away from the band's middle
    (the depth along the viewing ray rests on the height). ``coarse_scale``/``fine_scale``:
    mask downscale of the coarse search and of the refinement; ``stride_px``: candidate grid
    step on the coarse mask; ``max_candidates``: per band (subsampled evenly beyond).
    ``search_heading``: also search a body heading offset (coarse: 0, +-``yaw_step_deg`` ...
    +-``yaw_range_deg``) and, in the refinement, one per arm (within +-``arm_yaw_max_deg``);
    ``refine_starts``: distinct coarse placements refined; ``body_yaw_prior_per_rad`` /
    ``arm_yaw_prior_per_rad``: IoU given up per radian of heading offset (an arm's heading is
    weakly seen when the arm points along the viewing ray: without a prior it wandered to the
    bound on the synthetic test). ``min_foreground`` /
    ``max_foreground``: fraction of the image that must / may be foreground; ``min_score``:
    least IoU accepted; ``max_distance_m``: farthest root from the camera (horizontally; a
    tiny far body fits any speck of noise); ``ambiguity_ratio``, ``distinct_widths``: see the
    module docstring. Body radii ``*_radius_m`` (an adult's). ``leg_length_m`` /
    ``leg_radius_m``: the legs have no IMU, so a vertical capsule from the root down by
    ``leg_length_m`` is left out of the score (neither explained nor counted against).
    """

    height_offsets_m: tuple[float, ...] = (0.1, 0.0, -0.1)
    seated_offsets_m: tuple[float, ...] = (-0.25, -0.4)
    seated_margin: float = 0.05
    height_prior_per_m: float = 0.5
    yaw_step_deg: float = 22.5
    yaw_range_deg: float = 45.0
    search_heading: bool = True
    arm_yaw_max_deg: float = 45.0
    refine_starts: int = 3
    body_yaw_prior_per_rad: float = 0.03
    arm_yaw_prior_per_rad: float = 0.06
    coarse_scale: int = 8
    fine_scale: int = 4
    stride_px: int = 2
    min_foreground: float = 0.002
    max_foreground: float = 0.3
    min_score: float = 0.35
    max_distance_m: float = 10.0
    ambiguity_ratio: float = 0.9
    distinct_widths: float = 1.5
    max_candidates: int = 1500
    torso_radius_m: float = 0.15
    girdle_radius_m: float = 0.07
    upper_arm_radius_m: float = 0.055
    forearm_radius_m: float = 0.045
    hand_radius_m: float = 0.045
    hand_length_m: float = 0.09
    head_radius_m: float = 0.11
    head_above_neck_m: float = 0.2
    leg_length_m: float = 0.9
    leg_radius_m: float = 0.25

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
    heading_rad: F64 | None = None

    @property
    def e0(self) -> F64 | None:
        """(5, 3) world-frame error rotations (0, 0, yaw) per segment for the UKF's start
        (:meth:`edge.pipeline.FusionPipeline.start`'s ``e0``), None without headings."""
        if self.heading_rad is None:
            return None
        e = np.zeros((len(self.heading_rad), 3))
        e[:, 2] = self.heading_rad
        return e

    @property
    def found(self) -> bool:
        return self.root is not None

    def as_dict(self) -> dict[str, object]:
        return {"root_m": None if self.root is None else [round(float(v), 3) for v in self.root],
                "score": round(self.score, 3), "runner_up": round(self.runner_up, 3),
                "foreground": round(self.foreground, 4), "candidates": self.candidates,
                "heading_deg": None if self.heading_rad is None else
                [round(float(np.degrees(h)), 1) for h in self.heading_rad],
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
    pts.append(rel[j["root"]] - np.array([0.0, 0.0, params.leg_length_m]))  # the feet
    pts.append(mid)  # the last point: the mid-torso, the candidates' anchor
    return np.asarray(pts), caps, discs


class _Scorer:
    """IoU of the projected body with one (downscaled) mask, for many root placements."""

    def __init__(self, camera: CameraModel, pts_rel: F64, caps: list[tuple[int, int, float]],
                 discs: list[tuple[int, float]], mask: U8, scale: int,
                 leg_radius_m: float = 0.25) -> None:
        self.camera = camera
        self.pts_rel = pts_rel
        self.caps = caps
        self.discs = discs
        self.scale = scale
        self.leg_radius_m = leg_radius_m
        self.root_i = int(JOINT_INDEX["root"])
        self.feet_i = pts_rel.shape[0] - 2
        h, w = mask.shape
        self.fg = np.asarray(cv2.resize(mask, (max(1, w // scale), max(1, h // scale)),
                                        interpolation=cv2.INTER_AREA) > 96, dtype=np.uint8)
        self.h, self.w = self.fg.shape
        _, self.labels, stats, _ = cv2.connectedComponentsWithStats(self.fg, connectivity=8)
        self.areas = np.asarray(stats[:, cv2.CC_STAT_AREA], dtype=np.int64)
        self.areas[0] = 0  # label 0 is the background
        self._sel = np.zeros(self.areas.shape[0], dtype=bool)
        self._rad = np.array([c[2] for c in caps] + [d[1] for d in discs])
        self._rad_idx = np.array([c[0] for c in caps] + [d[0] for d in discs])
        self._cap_ab = [(c[0], c[1]) for c in caps]
        self._cap_a = np.array([c[0] for c in caps])
        self._cap_b = np.array([c[1] for c in caps])
        self._cap_r = np.array([c[2] for c in caps])  # thickness = 2 r x mean pixels per metre
        self.f_px = float(camera.focal_px)

    def project(self, roots: F64, pts_rel: F64 | None = None) -> tuple[F64, F64]:
        """(N, K, 2) pixels at this scale and (N, K) depths of the body at ``roots`` (N, 3)."""
        X = roots[:, None, :] + (self.pts_rel if pts_rel is None else pts_rel)[None]
        uv = self.camera.project(X) / self.scale
        return uv, self.camera.depth(X)

    def scores(self, roots: F64, pts_rel: F64 | None = None) -> tuple[F64, F64]:
        """IoU per root (N,) (0 for a body partly behind the camera) and its anchor pixels;
        ``pts_rel``: another pose's body points (the same structure) instead of the scorer's."""
        uv, depth = self.project(roots, pts_rel)
        out = np.zeros(roots.shape[0])
        canvas = np.zeros((self.h, self.w), np.uint8)
        legs = np.zeros((self.h, self.w), np.uint8)
        for n in range(roots.shape[0]):
            if np.any(depth[n] < 0.3) or not np.all(np.isfinite(uv[n])):
                continue
            out[n] = self._iou(uv[n], self.f_px / depth[n] / self.scale, canvas, legs)
        return out, uv[:, -1, :]

    def _iou(self, uv: F64, ppm: F64, canvas: U8, legs: U8) -> float:
        rad_px = self._rad * ppm[self._rad_idx]
        r_max = float(rad_px.max())
        lo = np.floor(uv.min(axis=0) - r_max).astype(int)
        hi = np.ceil(uv.max(axis=0) + r_max).astype(int)
        if hi[0] < 0 or hi[1] < 0 or lo[0] >= self.w or lo[1] >= self.h:
            return 0.0
        x0, y0 = max(0, int(lo[0])), max(0, int(lo[1]))
        x1, y1 = min(self.w, int(hi[0]) + 1), min(self.h, int(hi[1]) + 1)
        roi = canvas[y0:y1, x0:x1]
        roi[:] = 0
        lroi = legs[y0:y1, x0:x1]
        lroi[:] = 0
        p = np.round((uv - [x0, y0]) * 8).astype(np.int32).tolist()  # 3 bits of sub-pixel
        thick = np.maximum(1, np.round(self._cap_r * (ppm[self._cap_a] + ppm[self._cap_b])))
        for (a, b), t in zip(self._cap_ab, thick.astype(int).tolist(), strict=True):
            cv2.line(roi, p[a], p[b], 1, t, cv2.LINE_8, 3)
        for i, rad in self.discs:
            cv2.circle(roi, p[i], max(1, int(rad * ppm[i] * 8 + 0.5)), 1, -1, cv2.LINE_8, 3)
        a, b = self.root_i, self.feet_i
        t = max(1, int(self.leg_radius_m * (ppm[a] + ppm[b]) + 0.5))
        cv2.line(lroi, p[a], p[b], 1, t, cv2.LINE_8, 3)
        f = self.fg[y0:y1, x0:x1]
        lab = np.asarray(self.labels[y0:y1, x0:x1], dtype=np.intp)
        s = roi.astype(bool)
        touched = np.unique(lab[s & (lab > 0)])
        if touched.size == 0:
            return 0.0
        # the whole of every foreground blob the body touches counts, inside the box or not: a
        # body drawn too small (too far along the ray) cannot ignore the part it leaves out
        sel = self._sel
        sel[:] = False
        sel[touched] = True
        inter = int(np.count_nonzero(s & (f > 0)))
        ignored = int(np.count_nonzero((lroi > 0) & ~s & sel[lab]))
        union = int(np.count_nonzero(s)) + int(self.areas[touched].sum()) - ignored - inter
        return inter / union if union > 0 else 0.0


def _ray_plane(camera: CameraModel, uv_full: F64, z: float) -> tuple[F64, NDArray[np.bool_]]:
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
    if p.seated_offsets_m:
        seated = _search(camera, skeleton, q, mask, root_z_m, p, p.seated_offsets_m, fg_frac)
        if seated.score > res.score + p.seated_margin and (seated.root is not None
                                                          or res.root is None):
            return seated
    return res


def segment_yaws(psi: F64) -> F64:
    """Per-segment world yaw offsets (5,) from (body, left arm, right arm) offsets (rad): the
    torso turns by the body's, each arm's two segments by the body's plus their arm's."""
    b, lft, rgt = (float(v) for v in psi)
    return np.array([b, b + lft, b + lft, b + rgt, b + rgt])


def yawed(q: F64, yaws: F64) -> F64:
    """``exp(e) q`` with e = (0, 0, yaw) per segment (the UKF's world-frame error form)."""
    e = np.zeros((len(yaws), 3))
    e[:, 2] = yaws
    return np.asarray(quat.mul(quat.from_rotvec(e), q))


def _search(camera: CameraModel, skeleton: Skeleton, q: F64, mask: U8, root_z_m: float,
            p: AutoStartParams, offsets: tuple[float, ...], fg_frac: float) -> RootSearch:
    """Coarse search (root on the height planes x body yaw), refinement (root, body and arm
    yaws) and refusal over one band of root heights."""
    pts0, caps, discs = _body_points(skeleton, q, p)
    coarse = _Scorer(camera, pts0, caps, discs, mask, p.coarse_scale,
                     p.leg_radius_m)
    # grid pixels near the foreground: the mid-torso may itself be background (the background
    # model learnt the still trunk), so the foreground is widened by about a torso width
    k = 2 * max(1, int(round(12 / p.coarse_scale * 4))) + 1
    near = cv2.dilate(coarse.fg, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    ys, xs = np.nonzero(near[::p.stride_px, ::p.stride_px])
    pix = np.asarray((np.column_stack([xs, ys]) * p.stride_px + 0.5) * p.coarse_scale,
                     dtype=np.float64)
    yaws = np.zeros(1)
    if p.search_heading and p.yaw_step_deg > 0 and p.yaw_range_deg > 0:
        half = np.arange(p.yaw_step_deg, p.yaw_range_deg + 1e-9, p.yaw_step_deg)
        yaws = np.radians(np.concatenate([[0.0], half, -half]))
    all_r, all_s, all_a, all_y = [], [], [], []
    per_yaw = max(1, p.max_candidates // len(yaws))
    for yw in yaws:
        pts = _body_points(skeleton, yawed(q, np.full(5, yw)), p)[0]
        mid = pts[-1]
        rl = []
        for off in offsets:
            X, ok = _ray_plane(camera, pix, root_z_m + off + float(mid[2]))
            ok &= np.linalg.norm(X[:, :2] - camera.centre[:2], axis=1) <= p.max_distance_m
            rl.append(X[ok] - mid)
        roots = np.concatenate(rl) if rl else np.zeros((0, 3))
        if roots.shape[0] > per_yaw:
            roots = roots[np.linspace(0, roots.shape[0] - 1, per_yaw).astype(int)]
        if roots.shape[0] == 0:
            continue
        sc, anchor = coarse.scores(roots, pts)
        all_r.append(roots)
        all_s.append(sc)
        all_a.append(anchor)
        all_y.append(np.full(roots.shape[0], yw))
    if not all_r:
        return RootSearch(None, 0.0, 0.0, fg_frac, 0,
                          "no foreground pixel's viewing ray meets the root's height plane in "
                          "front of the camera")
    roots, s = np.concatenate(all_r), np.concatenate(all_s)
    anchor, cand_yaw = np.concatenate(all_a), np.concatenate(all_y)
    n_cand = int(roots.shape[0])
    # the height prior: the depth along the viewing ray rests on the plane (module docstring)
    z_ref = root_z_m + float(np.mean(offsets))
    w = p.height_prior_per_m
    order = np.argsort(-(s - w * np.abs(roots[:, 2] - z_ref)
                         - p.body_yaw_prior_per_rad * np.abs(cand_yaw)))
    best = int(order[0])
    # projected shoulder width at the best placement (coarse pixels): what "distinct" means
    uvb, _ = coarse.project(roots[best:best + 1])
    jl, jr = JOINT_INDEX["left_shoulder"], JOINT_INDEX["right_shoulder"]
    width = max(float(np.linalg.norm(uvb[0, jl] - uvb[0, jr])), 2.0)
    # a placement with the body elsewhere in the image (any heading)
    far = np.linalg.norm(anchor - anchor[best], axis=1) > p.distinct_widths * width
    runner = float(s[far].max()) if np.any(far) else 0.0
    fine = _Scorer(camera, pts0, caps, discs, mask, p.fine_scale,
                   p.leg_radius_m)
    tops = [best]
    for i in order[1:40]:
        i = int(i)
        if len(tops) >= p.refine_starts:
            break
        if all(np.linalg.norm(roots[i] - roots[t]) > 0.15 or abs(cand_yaw[i] - cand_yaw[t]) > 0.1
               for t in tops):
            tops.append(i)
    z_lo = root_z_m + min(offsets) - 0.05
    z_hi = root_z_m + max(offsets) + 0.05
    best_x = np.concatenate([roots[best], [cand_yaw[best], 0.0, 0.0]])
    best_s, best_obj = -1.0, float("-inf")
    for i in tops:
        x0 = np.concatenate([roots[i], [cand_yaw[i], 0.0, 0.0]])
        x, iou_i = _refine(fine, skeleton, q, p, x0, z_lo, z_hi, z_ref)
        obj = iou_i - _penalty(p, x, z_ref)
        if obj > best_obj:
            best_x, best_s, best_obj = x, iou_i, obj
    coarse_best = float(s[best])
    heading = segment_yaws(best_x[3:])
    heading = np.angle(np.exp(1j * heading))
    if best_s < p.min_score:
        return RootSearch(None, best_s, runner, fg_frac, n_cand,
                          f"no person-shaped foreground: the best placement of the IMU pose "
                          f"explains IoU {best_s:.2f} of it (need {p.min_score:.2f})")
    if coarse_best > 0 and runner >= p.ambiguity_ratio * coarse_best:
        return RootSearch(None, best_s, runner, fg_frac, n_cand,
                          f"ambiguous: a distinct placement scores {runner:.2f} against the "
                          f"best {coarse_best:.2f} (ratio {runner / coarse_best:.2f} >= "
                          f"{p.ambiguity_ratio:.2f})")
    return RootSearch(np.asarray(best_x[:3], dtype=np.float64), best_s, runner, fg_frac, n_cand,
                      heading_rad=heading)


def _penalty(p: AutoStartParams, x: F64, z_ref: float) -> float:
    """The priors on x = (root x, y, z, body, left arm, right arm yaw), in IoU units."""
    return float(p.height_prior_per_m * abs(float(x[2]) - z_ref)
                 + p.body_yaw_prior_per_rad * abs(float(x[3]))
                 + p.arm_yaw_prior_per_rad * (abs(float(x[4])) + abs(float(x[5]))))


def _refine(scorer: _Scorer, skeleton: Skeleton, q: F64, p: AutoStartParams, x0: F64,
            z_lo: float, z_hi: float, z_ref: float) -> tuple[F64, float]:
    """Pattern search on x = (root x, y, z m, body, left arm, right arm yaw rad) maximising
    IoU - w |z - z_ref|: position steps 8 cm to 1 cm, yaw steps 16 to 2 deg (the IoU is
    piecewise constant, so no gradient). Arm yaws are kept within ``arm_yaw_max_deg``.
    Returns x and its IoU."""
    arm_max = np.radians(p.arm_yaw_max_deg)
    n_yaw = 3 if p.search_heading else 0
    unit = np.array([1.0, 1.0, 1.0, *([np.radians(16.0) / 0.08] * 3)])
    dirs = [np.eye(6)[i] * sgn for i in range(3 + n_yaw) for sgn in (1.0, -1.0)]
    dirs += [np.array([a, b, 0, 0, 0, 0], dtype=np.float64) for a in (1, -1) for b in (1, -1)]
    body_max = np.radians(p.yaw_range_deg + p.yaw_step_deg)
    cache: dict[tuple[float, float, float], F64] = {}

    def pts_for(x: F64) -> F64:
        key = (round(float(x[3]), 6), round(float(x[4]), 6), round(float(x[5]), 6))
        if key not in cache:
            cache[key] = _body_points(skeleton, yawed(q, segment_yaws(x[3:])), p)[0]
        return cache[key]

    def evaluate(x: F64) -> tuple[float, float]:
        iou = float(scorer.scores(x[None, :3], pts_for(x))[0][0])
        return iou - _penalty(p, x, z_ref), iou

    cur = np.asarray(x0, dtype=np.float64).copy()
    cur_s, cur_iou = evaluate(cur)
    for step in (0.08, 0.04, 0.02, 0.01):
        for _ in range(12):
            improved = False
            best_c, best_cs, best_ci = cur, cur_s, cur_iou
            for d in dirs:
                c = cur + step * unit * d
                c[2] = min(max(c[2], z_lo), z_hi)
                c[3] = min(max(c[3], -body_max), body_max)
                c[4:] = np.clip(c[4:], -arm_max, arm_max)
                cs, ci = evaluate(c)
                if cs > best_cs:
                    best_c, best_cs, best_ci, improved = c, cs, ci, True
            if not improved:
                break
            cur, cur_s, cur_iou = best_c, best_cs, best_ci
    return cur, cur_iou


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
    every_frames: int = 5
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
