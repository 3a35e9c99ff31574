"""The virtual CCTV camera: a ray-cast clinic room and a shaded person, fast enough for 100+ fps.

How it stays fast on one core:

* the room (floor, walls, door, window, whiteboard, furniture) is ray-cast once per rig into two
  radiance images (lamp off / lamp on) and a depth map; per frame it is one copy (or one blend
  while the lamp flickers on);
* the people are ~22 ellipsoids each, built for a chunk of frames at once (vectorised over time),
  and ray-cast analytically in ONE batched pass over the pixels of their projected bounding
  boxes (rays come from a per-pixel table, so lens distortion costs nothing); a z-buffer that
  starts from the room's depth resolves self-occlusion and furniture in front of the legs;
* noise is a window at a random offset into a precomputed noise bank; gain is a 256-entry LUT;
  JPEG is OpenCV's codec.

Camera effects: automatic gain control that re-adapts after the lamp switches (with a short
flicker when it comes on), slow gain drift, vignetting, sensor noise (amplified with the gain),
motion blur of fast hands (the hand layer is smeared along its image motion during the exposure
and composited with its smeared coverage), optional 576i interlacing (the bottom field is
rendered half a frame later), JPEG artefacts, a soft contact shadow, an optional burnt-in
date/time overlay (``camera.osd``).

Ground truth (:class:`Geometry`) uses the same primitives: a joint is visible when the first
surface its pixel ray meets belongs to a body part around that joint or lies within
``VIS_TOL_M`` in front of it; otherwise it is occluded by "self" (another body part), an
"occluder" (the second person, a box, a panel) or "furniture".

Not simulated: cast shadows other than the contact shadow, specular highlights, rolling shutter,
colour cross-talk of PAL decoding, clothes folds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.sim.motion import POINTS
from edge.types import JOINTS, MODEL_JOINTS

if TYPE_CHECKING:
    from drivers.sim.rig import FrameTruth, Rig

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
VIS_TOL_M = 0.07
P = {n: i for i, n in enumerate(POINTS)}
CHUNK = 256  # field times per precomputed chunk of primitives
JI = [MODEL_JOINTS.index(j) for j in JOINTS]

# primitive kinds (texture)
SKIN, SHIRT, TROUSERS, SHOES, HAIR_HEAD, OCCL = range(6)

#: which subject primitives count as "the joint itself" for visibility
ASSOC: dict[str, tuple[str, ...]] = {}
for _s in ("left", "right"):
    ASSOC[f"{_s}_shoulder"] = (f"{_s}_shoulder", f"{_s}_upper_arm", "chest")
    ASSOC[f"{_s}_elbow"] = (f"{_s}_elbow", f"{_s}_upper_arm", f"{_s}_forearm")
    ASSOC[f"{_s}_hand"] = (f"{_s}_hand", f"{_s}_forearm")


def _norm(v: F64) -> F64:
    return np.asarray(np.sqrt(np.sum(v * v, axis=-1, keepdims=True)))


def _cross(a: F64, b: F64) -> F64:
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def frames_from(z: F64, x_hint: F64) -> F64:
    """Right-handed axes (n,3,3), columns (x, y, z): z along ``z``, x as near ``x_hint`` as
    possible (any perpendicular where they are parallel)."""
    z = z / np.maximum(_norm(z), 1e-12)
    x_hint = np.broadcast_to(x_hint, z.shape)
    x = x_hint - np.sum(x_hint * z, -1, keepdims=True) * z
    bad = _norm(x)[..., 0] < 1e-6
    if np.any(bad):
        alt = np.where(np.abs(z[bad][:, 1:2]) < 0.9, _cross(z[bad], np.array([0.0, 1.0, 0.0])),
                       _cross(z[bad], np.array([1.0, 0.0, 0.0])))
        x = x.copy()
        x[bad] = alt
    x = x / _norm(x)
    return np.stack([x, _cross(z, x), z], axis=-1)


Row = tuple[str, F64, F64, F64, int, tuple[int, int, int], int]


def person_ellipsoids(pts: dict[str, F64], torso: F64, forearm: dict[str, F64],
                      colors: dict[int, tuple[int, int, int]], owner: int = 0,
                      name_prefix: str = "") -> list[Row]:
    """Body volumes for n time steps from points (n,3) and frames (n,3,3) (columns fwd, left,
    up); rows of (name, centres (n,3), axes (n,3,3), semi-axes (n,3), kind, colour, owner)."""
    out: list[Row] = []
    n = torso.shape[0]

    def add(name: str, c: F64, ax: F64, s: Any, kind: int) -> None:
        s_arr = np.broadcast_to(np.asarray(s, dtype=np.float64), (n, 3)).copy() \
            if not isinstance(s, np.ndarray) or s.ndim == 1 else s
        out.append((name_prefix + name, c, ax, s_arr, kind, colors[kind], owner))

    def limb(name: str, a: F64, b: F64, r: float, kind: int, extra: float = 0.0,
             hint: F64 | None = None, r2: float | None = None) -> None:
        d = b - a
        length = _norm(d)[:, 0]
        ax = frames_from(d, torso[:, :, 0] if hint is None else hint)
        s = np.stack([np.full(n, r), np.full(n, r if r2 is None else r2),
                      0.5 * length + extra], axis=1)
        add(name, 0.5 * (a + b), ax, s, kind)

    root, neck = pts["root"], pts["neck"]
    up = torso[:, :, 2]
    spine = neck - root
    add("pelvis", root - 0.03 * up, torso, (0.11, 0.17, 0.13), TROUSERS)
    add("abdomen", root + 0.30 * spine, torso, (0.115, 0.155, 0.20), SHIRT)
    add("chest", root + 0.70 * spine - 0.01 * torso[:, :, 0], torso, (0.12, 0.175, 0.22), SHIRT)
    nj, head = pts["neck_joint"], pts["head"]
    limb("neck", neck, 0.5 * (nj + head), 0.055, SKIN)
    add("head", head, frames_from(head - nj, torso[:, :, 0]), (0.095, 0.08, 0.115), HAIR_HEAD)
    for side in ("left", "right"):
        sh, el, wr = pts[f"{side}_shoulder"], pts[f"{side}_elbow"], pts[f"{side}_hand"]
        fa = forearm[side]
        add(f"{side}_shoulder", sh, torso, (0.065, 0.065, 0.065), SHIRT)
        limb(f"{side}_upper_arm", sh, el, 0.052, SHIRT)
        add(f"{side}_elbow", el, torso, (0.045, 0.045, 0.045), SHIRT)
        limb(f"{side}_forearm", el, wr, 0.042, SHIRT, extra=-0.01, hint=fa[:, :, 0], r2=0.036)
        hd = pts[f"{side}_hand_end"] - wr
        hs = np.stack([np.full(n, 0.045), np.full(n, 0.024), 0.5 * _norm(hd)[:, 0]], axis=1)
        add(f"{side}_hand", wr + 0.5 * hd, frames_from(hd, fa[:, :, 0]), hs, SKIN)
        hip, kn, an, toe = (pts[f"{side}_hip"], pts[f"{side}_knee"], pts[f"{side}_ankle"],
                            pts[f"{side}_toe"])
        limb(f"{side}_thigh", hip, kn, 0.075, TROUSERS, extra=0.03)
        limb(f"{side}_shin", kn, an, 0.055, TROUSERS, extra=0.02)
        fwd = (toe - an) * np.array([1.0, 1.0, 0.0]) + np.array([1e-9, 0.0, 0.0])
        foot_c = an + 0.55 * fwd
        foot_c[:, 2] = np.maximum(0.04, 0.5 * an[:, 2])
        add(f"{side}_foot", foot_c, frames_from(fwd, np.array([0.0, 0.0, 1.0])),
            (0.045, 0.05, 0.13), SHOES)
    return out


def walker_points(x: F64, y: F64, heading: F64, phase: F64, height: float = 1.0
                  ) -> tuple[dict[str, F64], F64, dict[str, F64]]:
    """A procedural walking person (arms and legs swinging with ``phase``), vectorised."""
    n = x.shape[0]
    f = np.stack([np.cos(heading), np.sin(heading), np.zeros(n)], axis=1)
    left = np.stack([-np.sin(heading), np.cos(heading), np.zeros(n)], axis=1)
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (n, 3))
    torso = np.stack([f, left, up], axis=-1)
    root = np.stack([x, y, 0.95 * height + 0.015 * np.cos(2 * phase)], axis=1)
    neck = root + 0.48 * height * up
    pts: dict[str, F64] = {"root": root, "neck": neck, "neck_joint": neck + 0.08 * up,
                           "head": neck + 0.2 * up}
    sw = np.sin(phase)[:, None]
    forearm = {}
    for side, sg in (("left", 1.0), ("right", -1.0)):
        sh = neck + sg * 0.19 * left
        a1 = 0.45 * sw * sg
        el = sh + 0.28 * (-up * np.cos(a1) + f * np.sin(a1))
        fdir = -up * np.cos(a1 + 0.35) + f * np.sin(a1 + 0.35)
        wr = el + 0.25 * fdir
        pts[f"{side}_shoulder"], pts[f"{side}_elbow"], pts[f"{side}_hand"] = sh, el, wr
        pts[f"{side}_hand_end"] = wr + 0.17 * fdir
        forearm[side] = frames_from(-fdir, f)
        hip = root + sg * 0.09 * left - 0.08 * up
        a2 = 0.4 * sw * sg
        kn = hip + 0.45 * (-up * np.cos(a2) - f * np.sin(a2))
        an = kn + 0.43 * (-up * np.cos(a2 + 0.1 * (1 + sw * sg)) - f * np.sin(a2))
        an[:, 2] = np.maximum(an[:, 2], 0.08)
        pts[f"{side}_hip"], pts[f"{side}_knee"], pts[f"{side}_ankle"] = hip, kn, an
        toe = an + 0.15 * f
        toe[:, 2] = 0.03
        pts[f"{side}_toe"] = toe
    return pts, torso, forearm


def _ray_boxes(o: F64, d: F64, boxes: list[tuple[F64, F64]]) -> tuple[F64, NDArray[np.int64],
                                                                       F64]:
    """Nearest hit of rays (N,3) from o against boxes: t (N,), box index (-1), normal (N,3)."""
    n = d.shape[0]
    best = np.full(n, np.inf)
    idx = np.full(n, -1, dtype=np.int64)
    nrm = np.zeros((n, 3))
    ok = np.asarray(np.isfinite(d).all(axis=1))  # no ray (outside the image circle): no hit
    d = np.where(ok[:, None], d, np.array([0.0, 0.0, 1.0]))
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        for k, (lo, hi) in enumerate(boxes):
            t1 = (lo - o) * inv
            t2 = (hi - o) * inv
            tmin = np.minimum(t1, t2)
            tmax = np.maximum(t1, t2)
            tn = np.nanmax(tmin, axis=1)
            tf = np.nanmin(tmax, axis=1)
            hit = (tn <= tf) & (tn > 1e-6) & (tn < best) & ok
            if np.any(hit):
                best[hit] = tn[hit]
                idx[hit] = k
                ax = np.argmax(tmin[hit], axis=1)
                nn = np.zeros((int(hit.sum()), 3))
                r = np.arange(nn.shape[0])
                nn[r, ax] = -np.sign(d[hit][r, ax])
                nrm[hit] = nn
    return best, idx, nrm


def _ray_boxes_t(o: F64, d: F64, lo: F64, hi: F64) -> F64:
    """Nearest hit distance (R,) of a few rays d (R,3) from o against boxes lo/hi (B,3) (inf)."""
    if lo.shape[0] == 0:
        return np.full(d.shape[0], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (lo[None] - o) * inv[:, None]
        t2 = (hi[None] - o) * inv[:, None]
        tn = np.nanmax(np.minimum(t1, t2), axis=2)
        tf = np.nanmin(np.maximum(t1, t2), axis=2)
    t = np.where((tn <= tf) & (tn > 1e-6), tn, np.inf)
    return np.asarray(t.min(axis=1))


def _ray_ellipsoids(o: F64, d: F64, c: F64, a: F64, s: F64) -> F64:
    """Distance along unit rays d (R,3) from o to each ellipsoid's front surface: (R, K)."""
    w = np.transpose(a, (0, 2, 1)) / s[:, :, None]  # (K,3,3): S^-1 A^T
    dp = np.einsum("kij,rj->rki", w, d)
    op = np.einsum("kij,kj->ki", w, o - c)[None]
    aa = np.sum(dp * dp, axis=-1)
    b = np.sum(dp * op, axis=-1)
    cc = np.sum(op * op, axis=-1) - 1.0
    disc = b * b - aa * cc
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / aa
    return np.asarray(np.where((disc > 0) & (t > 0), t, np.inf))


def _lamp_on(lt: Any, t_s: float) -> bool:
    n = int(np.sum(np.asarray(lt.switch_s) <= t_s))
    return bool(lt.lamp_on) ^ (n % 2 == 1)


def _lamp_level(lt: Any, t_s: float) -> float:
    """0..1 lamp output: on/off, with a fluorescent start-up flicker after switching on."""
    if not _lamp_on(lt, t_s):
        return 0.0
    past = [s for s in lt.switch_s if s <= t_s]
    if past:
        dt = t_s - past[-1]
        if dt < 0.5:
            for a, b in ((0.0, 0.06), (0.14, 0.2), (0.3, 0.33)):
                if a <= dt < b:
                    return 0.15
            return float(min(1.0, 0.75 + dt))
    return 1.0


@dataclass(frozen=True)
class Prims:
    """The ellipsoids at one time: centres (K,3), axes (K,3,3), semi-axes (K,3), present (K,)."""

    c: F64
    a: F64
    s: F64
    present: NDArray[np.bool_]


class Geometry:
    """Primitives over time, projections and visibility (no pixels): the ground-truth half."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        sc = rig.scenario
        self.cam = rig.camera
        self.fps = sc.camera.fps
        self.colors = {SKIN: sc.skin_bgr, SHIRT: sc.shirt_bgr, TROUSERS: sc.trousers_bgr,
                       SHOES: (35, 35, 40), HAIR_HEAD: (40, 55, 75), OCCL: (90, 90, 90)}
        self.boxes = [b for f in rig.room.furniture for b in f.boxes()]
        self._box_lo = np.array([b[0] for b in self.boxes]).reshape(-1, 3)
        self._box_hi = np.array([b[1] for b in self.boxes]).reshape(-1, 3)
        self.times_ns = rig.frame_times_ns()
        self._chunks: dict[int, tuple[Any, ...]] = {}
        rows = self._rows(np.array([0.0]))
        self.names = [r[0] for r in rows]
        self.kind = np.array([r[4] for r in rows])
        self.color = np.array([r[5] for r in rows], dtype=np.float64)
        self.owner = np.array([r[6] for r in rows])
        self.index = {n: i for i, n in enumerate(self.names)}
        self.n_prims = len(self.names)
        self.subject_hands = [self.index["left_hand"], self.index["right_hand"]]
        self._truth: dict[int, FrameTruth] = {}

    def field_time(self, f: int) -> float:
        """Sim time (s) of field index f: frame f // 2, plus half a frame for odd f."""
        return (f // 2) / self.fps + (f % 2) * 0.5 / self.fps

    def _rows(self, t: F64) -> list[Row]:
        tr = self.rig.trajectory
        pts_all = tr.points(t)
        pts = {n: pts_all[:, i] for n, i in P.items()}
        rots = [tr.seg_rotation(s, t).as_matrix() for s in range(5)]
        self._last_points = pts_all
        rows = person_ellipsoids(pts, rots[0], {"left": rots[2], "right": rots[4]}, self.colors)
        n = t.shape[0]
        for k, o in enumerate(self.rig.scenario.occluders, start=1):
            if o.kind != "person":
                continue
            x, y, hd, ph, pres = occluder_state(o, t)
            wp, wt, wf = walker_points(x, y, hd, ph, height=o.size_m[2] / 1.7)
            cols = {SKIN: (110, 140, 185), SHIRT: o.color_bgr, TROUSERS: (40, 40, 45),
                    SHOES: (30, 30, 30), HAIR_HEAD: (30, 30, 35), OCCL: o.color_bgr}
            for r in person_ellipsoids(wp, wt, wf, cols, owner=k, name_prefix=f"occ{k}_"):
                s = r[3].copy()
                s[~pres] = 0.0  # absent: zero size, never drawn or hit
                rows.append((r[0], r[1], r[2], s, r[4], r[5], r[6]))
        assert all(r[1].shape[0] == n for r in rows)
        return rows

    def prims(self, f: int) -> Prims:
        """Ellipsoids at field index f (see :meth:`field_time`)."""
        ci = f // CHUNK
        ch = self._chunks.get(ci)
        if ch is None:
            fs = np.arange(ci * CHUNK, (ci + 1) * CHUNK)
            t = np.array([self.field_time(int(x)) for x in fs])
            rows = self._rows(t)
            c = np.stack([r[1] for r in rows], 1)
            a = np.stack([r[2] for r in rows], 1)
            s = np.stack([r[3] for r in rows], 1)
            ch = (c, a, s, np.all(s > 0, axis=-1), self._last_points,
                  self.rig.trajectory.seg_quat(t))
            if len(self._chunks) > 8:
                self._chunks.clear()
            self._chunks[ci] = ch
        j = f - ci * CHUNK
        return Prims(ch[0][j], ch[1][j], ch[2][j], ch[3][j])

    def body_at(self, f: int) -> tuple[F64, F64]:
        """(points (P,3), segment quaternions (5,4)) of the subject at field f."""
        self.prims(f)
        ch = self._chunks[f // CHUNK]
        j = f - (f // CHUNK) * CHUNK
        return ch[4][j], ch[5][j]

    def occluder_boxes(self, t_s: float) -> list[tuple[F64, F64, int]]:
        """(lo, hi, occluder index) of the box/panel occluders present at t_s."""
        out = []
        for k, o in enumerate(self.rig.scenario.occluders, start=1):
            if o.kind == "person":
                continue
            x, y, _, _, pres = occluder_state(o, np.array([t_s]))
            if not pres[0]:
                continue
            sx, sy, sz = o.size_m
            out.append((np.array([x[0] - sx / 2, y[0] - sy / 2, o.z0_m]),
                        np.array([x[0] + sx / 2, y[0] + sy / 2, o.z0_m + sz]), k))
        return out

    def truth(self, i: int) -> FrameTruth:
        from drivers.sim.rig import FrameTruth

        ft = self._truth.get(i)
        if ft is not None:
            return ft
        rig = self.rig
        t_ns = int(self.times_ns[i])
        t_s = t_ns * 1e-9
        pts, q = self.body_at(2 * i)
        uv, z = self.cam.project(pts[JI])
        vis, why = self.visibility(2 * i, pts, uv, z)
        uv_b = vis_b = None
        if rig.scenario.camera.interlaced:
            pts_b, _ = self.body_at(2 * i + 1)
            uv_b, z_b = self.cam.project(pts_b[JI])
            vis_b, _ = self.visibility(2 * i + 1, pts_b, uv_b, z_b)
        ft = FrameTruth(index=i, t_capture_ns=t_ns,
                        t_stamp_ns=t_ns + int(round(rig.scenario.camera.latency_ms * 1e6)),
                        joints_2d=uv, visible=vis, occluded_by=tuple(why),
                        joints_3d=pts[:8].copy(),
                        seg_quat=q.copy(),
                        lamp_level=_lamp_level(rig.scenario.lighting, t_s),
                        joints_2d_bottom=uv_b, visible_bottom=vis_b)
        if len(self._truth) > 100_000:
            self._truth.clear()
        self._truth[i] = ft
        return ft

    def visibility(self, f: int, pts: F64, uv: F64, z: F64) -> tuple[NDArray[np.bool_],
                                                                     list[str]]:
        """Visibility of the six JOINTS at field f (see the module docstring for the rule)."""
        cam = self.cam
        pr = self.prims(f)
        o = cam.center_m
        jp = pts[JI]
        d = jp - o
        dist = np.linalg.norm(d, axis=1)
        d = d / dist[:, None]
        s = np.where(pr.present[:, None], pr.s, 1e-9)
        te = _ray_ellipsoids(o, d, pr.c, pr.a, s)  # (6, K)
        te[:, ~pr.present] = np.inf
        first = np.argmin(te, axis=1)
        t_first = te[np.arange(6), first]
        tb = _ray_boxes_t(o, d, self._box_lo, self._box_hi)
        ob = self.occluder_boxes(self.field_time(f))
        tob = _ray_boxes_t(o, d, np.array([b[0] for b in ob]).reshape(-1, 3),
                           np.array([b[1] for b in ob]).reshape(-1, 3))
        vis = np.zeros(6, dtype=bool)
        why: list[str] = []
        for k, jn in enumerate(JOINTS):
            u, v = uv[k]
            limit = dist[k] - VIS_TOL_M
            if not (0 <= u <= cam.width - 1 and 0 <= v <= cam.height - 1) or z[k] <= 0:
                why.append("outside")
            elif tob[k] < limit and tob[k] <= min(t_first[k], tb[k]):
                why.append("occluder")
            elif tb[k] < limit and tb[k] <= t_first[k]:
                why.append("furniture")
            elif t_first[k] < limit and self.owner[first[k]] != 0:
                why.append("occluder")
            elif t_first[k] < limit and self.names[first[k]] not in ASSOC[jn]:
                why.append("self")
            else:
                vis[k] = True
                why.append("")
        return vis, why


def occluder_state(o: Any, t: F64) -> tuple[F64, F64, F64, F64, NDArray[np.bool_]]:
    """Position, heading (rad), gait phase (rad) and presence of an occluder at times t."""
    path = np.asarray(o.path, dtype=np.float64)
    if path.shape[0] == 1:
        z = np.zeros_like(t)
        return z + path[0, 1], z + path[0, 2], z, z, np.ones(t.shape, dtype=bool)
    pres = (t >= path[0, 0]) & (t <= path[-1, 0])
    x = np.interp(t, path[:, 0], path[:, 1])
    y = np.interp(t, path[:, 0], path[:, 2])
    k = np.clip(np.searchsorted(path[:, 0], t) - 1, 0, path.shape[0] - 2)
    d = path[k + 1, 1:] - path[k, 1:]
    heading = np.arctan2(d[:, 1], d[:, 0])
    seg_len = np.linalg.norm(np.diff(path[:, 1:], axis=0), axis=1)
    frac = np.clip((t[:, None] - path[None, :-1, 0]) / np.diff(path[:, 0])[None], 0, 1)
    dist = frac @ seg_len
    return x, y, heading, dist / 0.7 * np.pi, pres  # one step per 0.7 m


#: The room is ray-cast once per (room, camera, lighting, seed); rigs of the same scene share it.
_ROOM_CACHE: dict[str, dict[str, Any]] = {}
_ROOM_ATTRS = ("rx", "ry", "bg_off", "bg_on", "bg_depth", "mean_off", "mean_on", "vig",
               "window_mask", "self_lit", "_ring")


class Renderer:
    """Pixels. Construct through :attr:`Rig.renderer` (it precomputes the room once)."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.sc = rig.scenario
        self.cam = rig.camera
        self.geometry: Geometry = rig.geometry
        self.W, self.H = self.cam.width, self.cam.height
        cam = self.cam
        key = repr((rig.room, cam.K.tolist(), cam.dist.tolist(), cam.R.tolist(), cam.t.tolist(),
                    self.W, self.H, self.sc.lighting, self.sc.camera.vignetting, rig.seed))
        cached = _ROOM_CACHE.get(key)
        if cached is None:
            rays = self.cam.pixel_rays()
            self.rx = np.ascontiguousarray(rays[..., 0])
            self.ry = np.ascontiguousarray(rays[..., 1])
            self._room()
            if len(_ROOM_CACHE) >= 4:
                _ROOM_CACHE.pop(next(iter(_ROOM_CACHE)))
            _ROOM_CACHE[key] = {k: getattr(self, k) for k in _ROOM_ATTRS}
        else:
            for k, v in cached.items():
                setattr(self, k, v)  # read-only use: shared between rigs of one scene
        self._lighting_schedule()
        rng = np.random.default_rng([rig.seed, 4])
        sig = max(self.sc.camera.noise_sigma, 0.0)
        pad = 32
        noise = rng.normal(0.0, sig, (self.H + pad, self.W + pad, 3)).astype(np.float32)
        # a luminance-correlated part, so the noise is not pure chroma
        noise += rng.normal(0.0, 0.6 * sig, (self.H + pad, self.W + pad, 1)).astype(np.float32)
        # the sensor's noise is amplified with the gain: banks for three gain levels
        self.noise_levels = (1.0, 1.6, 2.5)
        self.noise_banks = [(np.clip(g * noise, 0, 255).astype(np.uint8),
                             np.clip(-g * noise, 0, 255).astype(np.uint8))
                            for g in self.noise_levels]
        self.noise_pos, self.noise_neg = self.noise_banks[0]
        self.pad = pad
        self.vig_flat = self.vig.ravel()
        self.rx_flat = self.rx.ravel()
        self.ry_flat = self.ry.ravel()
        self.zflat = self.bg_depth.ravel()

    def _room(self) -> None:
        cam, room = self.cam, self.rig.room
        sx, sy, sz = room.size_m
        o = cam.center_m
        d_cam = np.stack([self.rx, self.ry, np.ones_like(self.rx)], axis=-1).reshape(-1, 3)
        d = d_cam.astype(np.float64) @ cam.R  # world directions with camera z = 1
        n = d.shape[0]
        best = np.full(n, np.inf)
        mat = np.full(n, -1, dtype=np.int64)
        nrm = np.zeros((n, 3))
        planes = [(2, 0.0, 0), (0, 0.0, 1), (0, sx, 2), (1, 0.0, 3), (1, sy, 4), (2, sz, 5)]
        with np.errstate(divide="ignore", invalid="ignore"):
            for ax, val, m in planes:
                if m in (1, 2, 3, 4) and not (0.0 < o[ax] < (sx if ax == 0 else sy)):
                    continue  # a camera outside the room sees through that wall
                t = (val - o[ax]) / d[:, ax]
                hit = (t > 0) & (t < best)
                best[hit] = t[hit]
                mat[hit] = m
                nn = np.zeros(3)
                nn[ax] = 1.0 if o[ax] > val else -1.0
                nrm[hit] = nn
        boxes = []
        bcol = []
        for f in room.furniture:
            for k, bx in enumerate(f.boxes()):
                boxes.append(bx)
                c = np.asarray(f.color_bgr, dtype=np.float64)
                bcol.append(c if k == 0 else c * 0.45)
        if boxes:
            tb, ib, nb = _ray_boxes(o, d, boxes)
            hit = tb < best
            best[hit] = tb[hit]
            mat[hit] = 10 + ib[hit]
            nrm[hit] = nb[hit]
        best[~np.isfinite(best)] = 1e3
        p = o + d * best[:, None]
        alb = np.zeros((n, 3))
        # floor: vinyl tiles with grout
        fl = mat == 0
        tx, ty = p[fl, 0] / 0.6, p[fl, 1] / 0.6
        grout = (np.abs(tx - np.round(tx)) < 0.012 * 1 / 0.6) | (np.abs(ty - np.round(ty)) < 0.02)
        checker = ((np.floor(tx) + np.floor(ty)) % 2) * 10.0
        alb[fl] = np.array([150.0, 160.0, 165.0]) + checker[:, None]
        alb[fl][grout] = (110, 115, 118)
        a_fl = alb[fl]
        a_fl[grout] = (110.0, 115.0, 118.0)
        alb[fl] = a_fl
        # walls: paint, skirting board, a door, a window, a whiteboard
        wall = (mat >= 1) & (mat <= 4)
        alb[wall] = (170.0, 195.0, 200.0)
        skirt = wall & (p[:, 2] < 0.1)
        alb[skirt] = (80.0, 85.0, 90.0)
        self.window_mask = np.zeros(n, dtype=bool)
        door = (mat == 4) & (np.abs(p[:, 0] - 0.3 * sx) < 0.45) & (p[:, 2] < 2.05)
        alb[door] = (60.0, 95.0, 140.0)
        handle = door & (np.abs(p[:, 0] - (0.3 * sx + 0.35)) < 0.04) & (
            np.abs(p[:, 2] - 1.0) < 0.02)
        alb[handle] = (200.0, 200.0, 200.0)
        win = (mat == 2) & (np.abs(p[:, 1] - 0.5 * sy) < 0.8) & (p[:, 2] > 0.9) & (p[:, 2] < 2.2)
        frame_w = win & ((np.abs(np.abs(p[:, 1] - 0.5 * sy) - 0.8) < 0.05)
                         | (np.abs(p[:, 2] - 0.95) < 0.05) | (np.abs(p[:, 2] - 2.15) < 0.05)
                         | (np.abs(p[:, 1] - 0.5 * sy) < 0.025))
        alb[win] = (250.0, 235.0, 215.0)
        alb[frame_w] = (225.0, 225.0, 225.0)
        self.window_mask = win & ~frame_w
        board = (mat == 3) & (np.abs(p[:, 0] - 0.6 * sx) < 0.6) & (np.abs(p[:, 2] - 1.45) < 0.4)
        alb[board] = (235.0, 235.0, 235.0)
        alb[board & ((np.abs(np.abs(p[:, 0] - 0.6 * sx) - 0.6) < 0.02)
                     | (np.abs(np.abs(p[:, 2] - 1.45) - 0.4) < 0.02))] = (90.0, 90.0, 90.0)
        ceil = mat == 5
        alb[ceil] = (215.0, 215.0, 215.0)
        for k in range(len(boxes)):
            alb[mat == 10 + k] = bcol[k]
        # shading: daylight (window side, soft) and the ceiling lamp (point light)
        lamp = np.array([0.5 * sx, 0.5 * sy, sz - 0.05])
        day_dir = np.array([-1.0, 0.0, -0.4])
        day_dir /= np.linalg.norm(day_dir)
        day = 0.55 + 0.35 * np.clip(-(nrm @ day_dir), 0, 1)
        lv = lamp - p
        dist = np.linalg.norm(lv, axis=1)
        lam = np.clip(np.sum(nrm * lv, axis=1) / np.maximum(dist, 1e-6), 0, 1)
        lamp_term = (0.35 + 0.9 * lam) / (1.0 + 0.08 * dist**2)
        lamp_term[ceil] = 0.6
        rng = np.random.default_rng([self.rig.seed, 6])
        grain = 1.0 + rng.normal(0, 0.025, n)
        self.self_lit = self.window_mask.reshape(self.H, self.W)
        lt = self.sc.lighting
        vig = self._vignette().reshape(-1)
        self.vig = vig.reshape(self.H, self.W).astype(np.float32)
        rad_off = alb * (lt.ambient * day * grain)[:, None] * vig[:, None]
        rad_on = alb * ((lt.ambient * day + lt.lamp * lamp_term) * grain)[:, None] * vig[:, None]
        rad_off[self.window_mask] = alb[self.window_mask] * vig[self.window_mask, None]
        rad_on[self.window_mask] = alb[self.window_mask] * vig[self.window_mask, None]
        shape = (self.H, self.W, 3)
        dark = ~np.isfinite(d).all(axis=1)  # outside the lens's image circle: black
        rad_off[dark] = 0.0
        rad_on[dark] = 0.0
        self.bg_off = np.clip(rad_off, 0, 255).astype(np.uint8).reshape(shape)
        self.bg_on = np.clip(rad_on, 0, 255).astype(np.uint8).reshape(shape)
        self.bg_depth = best.reshape(self.H, self.W).astype(np.float32)
        self.mean_off = float(self.bg_off.mean())
        self.mean_on = float(self.bg_on.mean())
        self._ring = np.array([[np.cos(a) * 0.35, np.sin(a) * 0.28, 0.0]
                               for a in np.linspace(0, 2 * np.pi, 16, endpoint=False)])

    def _vignette(self) -> F64:
        k = self.sc.camera.vignetting
        u, v = np.meshgrid(np.linspace(-1, 1, self.W), np.linspace(-1, 1, self.H))
        r2 = (u**2 + v**2) / 2.0
        return np.asarray(1.0 - k * r2)

    def _lighting_schedule(self) -> None:
        """Lamp level and AGC gain of every frame (deterministic; frames may be asked in any
        order)."""
        lt = self.sc.lighting
        n = self.rig.n_frames
        times = self.rig.frame_times_ns() * 1e-9
        self.levels = np.array([_lamp_level(lt, t) for t in times])
        rng = np.random.default_rng([self.rig.seed, 7])
        target = 0.5 * (self.mean_on + self.mean_off) if lt.lamp_on else self.mean_on
        target = max(target, 1.0)
        dt = 1.0 / self.sc.camera.fps
        alpha = 1.0 - np.exp(-dt / max(lt.agc_time_s, 1e-3))
        g = np.empty(n)
        scene = self.mean_off + self.levels * (self.mean_on - self.mean_off)
        cur = target / scene[0]
        drift = np.cumsum(rng.normal(0, 1, n)) * np.sqrt(dt)
        drift = np.convolve(drift, np.ones(25) / 25, mode="same")
        for i in range(n):
            cur += alpha * (target / scene[i] - cur)
            g[i] = cur
        g = g * np.exp(lt.gain_drift * drift / max(1.0, np.sqrt(n * dt) / 3))
        self.gains = np.clip(g, 0.25, 4.0)

    def lighting_at(self, i: int) -> tuple[bool, float]:
        return bool(self.levels[i] > 0.5), float(self.gains[i])

    # --- the body, per frame ---

    # --- the people, per field ---
    def _bboxes(self, cc: F64, ac: F64, s: F64) -> tuple[NDArray[np.int64], ...]:
        """Pixel bounding boxes (u0, u1, v0, v1, ok) of ellipsoids given in camera coordinates:
        the outline's extremes are the tangent planes through the camera centre (dual quadric:
        n^T M n = (n.c)^2 with M = A S^2 A^T), then lens distortion of the box's corners and
        edge midpoints, plus a 2-pixel margin."""
        m = np.einsum("kij,kj,klj->kil", ac, s * s, ac)
        ext = []
        for i in (0, 1):
            qa = m[:, 2, 2] - cc[:, 2] ** 2
            qb = m[:, i, 2] - cc[:, i] * cc[:, 2]
            qc = m[:, i, i] - cc[:, i] ** 2
            disc = qb * qb - qa * qc
            with np.errstate(invalid="ignore", divide="ignore"):
                r1 = (qb - np.sqrt(disc)) / qa
                r2 = (qb + np.sqrt(disc)) / qa
            ext.append((np.minimum(r1, r2), np.maximum(r1, r2), (disc > 0) & (qa < 0)))
        (x0, x1, okx), (y0, y1, oky) = ext
        ok = okx & oky & (cc[:, 2] > 0.05)
        x0, x1 = np.where(ok, x0, 0.0), np.where(ok, x1, 0.0)
        y0, y1 = np.where(ok, y0, 0.0), np.where(ok, y1, 0.0)
        xm, ym = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        px = np.stack([x0, x1, x0, x1, xm, xm, x0, x1], axis=1)
        py = np.stack([y0, y0, y1, y1, y0, y1, ym, ym], axis=1)
        cam = self.cam
        if np.any(cam.dist != 0):
            px, py = cam.distort(px, py)
        k = cam.K
        pu = k[0, 0] * px + k[0, 1] * py + k[0, 2]
        pv = k[1, 1] * py + k[1, 2]
        u0 = np.clip(np.floor(pu.min(1)) - 2, 0, self.W).astype(np.int64)
        u1 = np.clip(np.ceil(pu.max(1)) + 3, 0, self.W).astype(np.int64)
        v0 = np.clip(np.floor(pv.min(1)) - 2, 0, self.H).astype(np.int64)
        v1 = np.clip(np.ceil(pv.max(1)) + 3, 0, self.H).astype(np.int64)
        return u0, u1, v0, v1, ok

    def _raster(self, pr: Prims, sel: NDArray[np.int64], zbuf: F32, parity: NDArray[np.int64],
                update: bool, z_other: F32 | None = None, own_parity: int = -1
                ) -> tuple[NDArray[np.int64], NDArray[np.int64], F32, F32, F32, F32]:
        """Batched ray casting of ellipsoids ``sel`` against ``zbuf`` (flat, modified when
        ``update``); ``parity[k]`` is 0/1 to cast only the even/odd rows of ellipsoid k (a field),
        -1 for all rows. With ``z_other``, rows whose parity is not ``own_parity`` are tested
        against it instead, and overlaps among ``sel`` are resolved without writing ``zbuf``.
        Returns the winning pixels: flat index, primitive, depth and the hit point in each
        ellipsoid's unit-sphere coordinates (qx, qy, qz)."""
        cam = self.cam
        W = self.W
        R, tv = cam.R, cam.t
        c = pr.c[sel]
        a = pr.a[sel]
        s = pr.s[sel]
        cc = c @ R.T + tv
        ac = np.einsum("ij,kjl->kil", R, a)
        u0, u1, v0, v1, ok = self._bboxes(cc, ac, s)
        w = np.where(ok, np.maximum(u1 - u0, 0), 0)
        par = parity[sel]
        field = par >= 0  # only this field's rows: start on the right parity, every other row
        v0 = np.where(field, v0 + ((v0 - par) % 2), v0)
        step = np.where(field, 2, 1)
        h = np.where(ok, np.maximum((v1 - v0 + step - 1) // step, 0), 0)
        nk = w * h
        total = int(nk.sum())
        empty = (np.zeros(0, np.int64), np.zeros(0, np.int64)) + (np.zeros(0, np.float32),) * 4
        if total == 0:
            return empty  # type: ignore[return-value]
        ids = np.repeat(np.arange(sel.shape[0]), nk)
        start = np.cumsum(nk) - nk
        local = np.arange(total) - start[ids]
        wk = w[ids]
        u = u0[ids] + local % wk
        v = v0[ids] + step[ids] * (local // wk)
        pix = v * W + u
        x = self.rx_flat[pix]
        y = self.ry_flat[pix]
        wm = (np.transpose(ac, (0, 2, 1)) / s[:, :, None])  # S^-1 A_c^T (K,3,3)
        op = np.einsum("kij,kj->ki", wm, cc)
        cst = np.sum(op * op, axis=1) - 1.0
        # hit test first, with the outline's conic: the discriminant of the ray/ellipsoid
        # quadratic, b^2 - a c, is the quadratic form d^T Q d of the ray d = (x, y, 1) with
        # Q = (W^T o')(W^T o')^T - (|o'|^2 - 1) W^T W: six numbers per ellipsoid
        wo = np.einsum("kji,kj->ki", wm, op)
        qm = wo[:, :, None] * wo[:, None, :] - cst[:, None, None] * np.einsum("kji,kjl->kil",
                                                                               wm, wm)
        conic = np.stack([qm[:, 0, 0], 2 * qm[:, 0, 1], qm[:, 1, 1], 2 * qm[:, 0, 2],
                          2 * qm[:, 1, 2], qm[:, 2, 2]], axis=1).astype(np.float32)
        q6 = conic[ids]
        disc = (q6[:, 0] * x + q6[:, 1] * y + q6[:, 3]) * x + (q6[:, 2] * y + q6[:, 4]) * y \
            + q6[:, 5]
        hit = disc > 0
        if not np.any(hit):
            return empty  # type: ignore[return-value]
        ids, pix, x, y, disc = ids[hit], pix[hit], x[hit], y[hit], disc[hit]
        tab = np.concatenate([wm.reshape(-1, 9), op], axis=1).astype(np.float32)
        g = tab[ids]
        dx = g[:, 0] * x + g[:, 1] * y + g[:, 2]
        dy = g[:, 3] * x + g[:, 4] * y + g[:, 5]
        dz = g[:, 6] * x + g[:, 7] * y + g[:, 8]
        aa = dx * dx + dy * dy + dz * dz
        b = dx * g[:, 9] + dy * g[:, 10] + dz * g[:, 11]
        lam = (b - np.sqrt(disc)) / aa
        zc = zbuf[pix]
        if z_other is not None:
            zc = np.where((pix // W) % 2 != own_parity, z_other[pix], zc)
        front = lam < zc
        ids, pix, lam = ids[front], pix[front], lam[front]
        dx, dy, dz, g = dx[front], dy[front], dz[front], g[front]
        if z_other is not None:  # nearest of the cast ellipsoids per pixel, zbuf untouched
            order = np.lexsort((lam, pix))
            first = np.ones(order.shape[0], dtype=bool)
            first[1:] = pix[order[1:]] != pix[order[:-1]]
            win = order[first]
            ids, pix, lam = ids[win], pix[win], lam[win]
            dx, dy, dz, g = dx[win], dy[win], dz[win], g[win]
        elif update:
            np.minimum.at(zbuf, pix, lam)
            win = lam <= zbuf[pix]
            ids, pix, lam = ids[win], pix[win], lam[win]
            dx, dy, dz, g = dx[win], dy[win], dz[win], g[win]
        qx = lam * dx - g[:, 9]
        qy = lam * dy - g[:, 10]
        qz = lam * dz - g[:, 11]
        # surface normal (camera frame, unnormalised) = grad |W (p - c)|^2 / 2 = W^T q
        nx = g[:, 0] * qx + g[:, 3] * qy + g[:, 6] * qz
        ny = g[:, 1] * qx + g[:, 4] * qy + g[:, 7] * qz
        nz = g[:, 2] * qx + g[:, 5] * qy + g[:, 8] * qz
        self._normals = (nx, ny, nz)
        return pix, sel[ids], lam, qx, qy, qz

    def _shade(self, pr: Prims, pix: NDArray[np.int64], k: NDArray[np.int64], qx: F32, qy: F32,
               qz: F32, level: float) -> NDArray[np.uint8]:
        """Colours (M,3) of the given hits: Lambert from the lamp and the window, cloth/hair."""
        geo = self.geometry
        nx, ny, nz = self._normals  # from the _raster call that produced these hits
        inv = 1.0 / (np.sqrt(nx * nx + ny * ny + nz * nz) + 1e-12)
        nx, ny, nz = nx * inv, ny * inv, nz * inv
        lc, dc = self.light_c, self.day_c
        lt = self.sc.lighting
        amb = lt.ambient * 0.8 + lt.lamp * 0.35 * level
        dif = 0.25 * lt.ambient + lt.lamp * 0.75 * level
        shade = amb + dif * np.clip(nx * lc[0] + ny * lc[1] + nz * lc[2], 0, 1) + 0.12 * np.clip(
            nx * dc[0] + ny * dc[1] + nz * dc[2], 0, 1)
        shade *= 0.75 + 0.25 * np.clip(-nz, 0, 1)  # darker at grazing edges
        kb = k % geo.n_prims
        col = geo.color[kb].astype(np.float32)
        kind = geo.kind[kb]
        m = kind == SHIRT
        if np.any(m):  # woven check: bands along the part and around it
            band = (np.floor(qz[m] * pr.s[k[m], 2] / 0.035) % 2) * 0.14
            band2 = (np.floor((np.arctan2(qy[m], qx[m]) + np.pi) / (np.pi / 6)) % 2) * 0.07
            col[m] *= (0.9 + band + band2)[:, None]
        m = kind == HAIR_HEAD
        if np.any(m):
            face = ~((qz[m] > 0.25) | ((qx[m] < -0.15) & (qz[m] > -0.45)))
            own = np.asarray(geo.colors[SKIN], np.float32)
            sk = np.where((geo.owner[kb[m]] == 0)[:, None], own,
                          np.array([110, 140, 185], np.float32))
            cm = col[m]
            cm[face] = sk[face]
            col[m] = cm
        m = kind == TROUSERS
        if np.any(m):
            col[m] *= (0.95 + 0.05 * np.sign(np.sin(qz[m] * pr.s[k[m], 2] * 300.0)))[:, None]
        val = col * (shade * self.vig_flat[pix])[:, None]
        return np.clip(val, 0, 255).astype(np.uint8)

    def _draw(self, img: NDArray[np.uint8], f: int, level: float,
              row_parity: int | None = None) -> None:
        """Ray-cast the people (and box occluders) at field f into ``img`` (in place)."""
        self._draw_fields(img, [(f, -1 if row_parity is None else row_parity)], level)

    def _draw_fields(self, img: NDArray[np.uint8], fields: list[tuple[int, int]],
                     level: float) -> None:
        """Ray-cast the people of several (field index, row parity) pairs in one batch (the two
        fields of an interlaced frame write disjoint rows, so they share one z-buffer)."""
        geo = self.geometry
        K = geo.n_prims
        prs = [geo.prims(f) for f, _ in fields]
        pr = Prims(np.concatenate([p.c for p in prs]), np.concatenate([p.a for p in prs]),
                   np.concatenate([p.s for p in prs]), np.concatenate([p.present for p in prs]))
        parity = np.repeat(np.array([par for _, par in fields], dtype=np.int64), K)
        zbuf = self.zflat.copy()
        lamp_pos = np.array([0.5 * self.rig.room.size_m[0], 0.5 * self.rig.room.size_m[1],
                             self.rig.room.size_m[2]])
        pl = self.sc.subject
        lc = self.cam.R @ (lamp_pos - np.array([pl.x_m, pl.y_m, 1.0]))  # one light per scene
        self.light_c = (lc / np.linalg.norm(lc)).astype(np.float32)
        dc = self.cam.R @ np.array([-0.85, 0.0, 0.5])
        self.day_c = (dc / np.linalg.norm(dc)).astype(np.float32)
        # motion of the subject's hands during the exposure: blur them when it shows
        exp_s = self.sc.camera.exposure_ms * 1e-3
        blur: dict[int, tuple[F64, int]] = {}
        if exp_s > 0:
            tr = self.rig.trajectory
            for j, (f, par) in enumerate(fields):
                t_s = geo.field_time(f)
                tt = np.array([t_s - exp_s / 2, t_s + exp_s / 2])
                for side, kh in zip(("left", "right"), geo.subject_hands, strict=True):
                    uvh, _ = self.cam.project(tr.point(f"{side}_hand_end", tt))
                    mv = uvh[1] - uvh[0]
                    if np.hypot(*mv) >= 1.5:
                        blur[j * K + kh] = (mv, par)
        present = np.flatnonzero(pr.present)
        main = present[~np.isin(present, list(blur))] if blur else present
        flat = img.reshape(-1, 3)
        for f, par in fields:
            for lo, hi, _k in geo.occluder_boxes(geo.field_time(f)):
                self._draw_box(img, zbuf, lo, hi, level, None if par < 0 else par)
        pix, k, _, qx, qy, qz = self._raster(pr, main, zbuf, parity, update=True)
        if pix.shape[0]:
            flat[pix] = self._shade(pr, pix, k, qx, qy, qz, level)
        if not blur:
            return
        all_rows = np.full_like(parity, -1)  # the smear crosses rows: cast them all ...
        for j in range(len(fields)):
            hands = np.array([kk for kk in blur if kk // K == j], dtype=np.int64)
            if hands.shape[0] == 0:
                continue
            par_j = fields[j][1]
            if par_j >= 0:  # the other field's rows: as if only this field had been drawn
                pix, k, _, qx, qy, qz = self._raster(pr, hands, zbuf, all_rows, update=False,
                                                     z_other=self.zflat, own_parity=par_j)
            else:
                pix, k, _, qx, qy, qz = self._raster(pr, hands, zbuf, all_rows, update=True)
            if not pix.shape[0]:
                continue
            val = self._shade(pr, pix, k, qx, qy, qz, level)
            for kh in hands:  # ... and write back only this field's rows
                m = k == kh
                if np.any(m):
                    mv, par = blur[int(kh)]
                    self._composite_blurred(img, pix[m], val[m], mv, None if par < 0 else par)

    def _draw_box(self, img: NDArray[np.uint8], zbuf: F32, lo: F64, hi: F64, level: float,
                  row_parity: int | None) -> None:
        cam = self.cam
        cs = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                       for z in (lo[2], hi[2])])
        buv, bz = cam.project(cs)
        if np.any(bz <= 0.05):
            return
        a0 = int(np.clip(np.floor(buv[:, 0].min()), 0, self.W))
        a1 = int(np.clip(np.ceil(buv[:, 0].max()) + 1, 0, self.W))
        b0 = int(np.clip(np.floor(buv[:, 1].min()), 0, self.H))
        b1 = int(np.clip(np.ceil(buv[:, 1].max()) + 1, 0, self.H))
        if a1 <= a0 or b1 <= b0:
            return
        x = self.rx[b0:b1, a0:a1].reshape(-1)
        y = self.ry[b0:b1, a0:a1].reshape(-1)
        d = np.stack([x, y, np.ones_like(x)], axis=1).astype(np.float64) @ cam.R
        t, _, nrm = _ray_boxes(cam.center_m, d, [(lo, hi)])
        vv, uu = np.mgrid[b0:b1, a0:a1]
        pix = (vv * self.W + uu).reshape(-1)
        win = t < zbuf[pix]
        if row_parity is not None:
            win &= (vv.reshape(-1) % 2) == row_parity
        if not np.any(win):
            return
        n = nrm[win]
        lt = self.sc.lighting
        shade = lt.ambient * 0.8 + lt.lamp * 0.35 * level + (0.3 + 0.5 * level) * np.clip(
            n[:, 2], 0, 1) + 0.15 * np.clip(-n[:, 0], 0, 1)
        col = np.array([70.0, 110.0, 150.0]) * shade[:, None] * self.vig_flat[pix[win], None]
        zbuf[pix[win]] = t[win]
        img.reshape(-1, 3)[pix[win]] = np.clip(col, 0, 255).astype(np.uint8)

    def _composite_blurred(self, img: NDArray[np.uint8], pix: NDArray[np.int64],
                           val: NDArray[np.uint8], mv: F64,
                           row_parity: int | None = None) -> None:
        """Composite a hand layer smeared along its image motion ``mv`` (px per exposure)."""
        length = float(np.hypot(*mv))
        v = pix // self.W
        u = pix % self.W
        pad = int(np.ceil(length / 2)) + 2
        A0, A1 = max(int(u.min()) - pad, 0), min(int(u.max()) + pad + 1, self.W)
        B0, B1 = max(int(v.min()) - pad, 0), min(int(v.max()) + pad + 1, self.H)
        alpha = np.zeros((B1 - B0, A1 - A0), np.float32)
        layer = np.zeros((B1 - B0, A1 - A0, 3), np.float32)
        alpha[v - B0, u - A0] = 1.0
        layer[v - B0, u - A0] = val
        ks = int(np.ceil(length)) | 1
        ker = np.zeros((ks, ks), np.float32)
        cxy = ks // 2
        dxy = mv / length
        for st in np.linspace(-length / 2, length / 2, max(int(length * 2), 2)):
            ker[int(np.clip(round(cxy + st * dxy[1]), 0, ks - 1)),
                int(np.clip(round(cxy + st * dxy[0]), 0, ks - 1))] = 1.0
        ker /= ker.sum()
        ab = cv2.filter2D(alpha, -1, ker, borderType=cv2.BORDER_CONSTANT)
        lb = cv2.filter2D(layer, -1, ker, borderType=cv2.BORDER_CONSTANT)
        roi = img[B0:B1, A0:A1]
        out = np.clip(roi.astype(np.float32) * (1.0 - ab[..., None]) + lb, 0, 255).astype(np.uint8)
        if row_parity is None:
            roi[:] = out
        else:
            first = (row_parity - B0) % 2
            roi[first::2] = out[first::2]

    def _shadow(self, img: NDArray[np.uint8], t_s: float, level: float) -> None:
        """A soft contact shadow under the subject (the lamp is overhead)."""
        tr = self.rig.trajectory
        pts = tr.points(np.array([t_s]))[0]
        c = 0.5 * (pts[P["left_ankle"]] + pts[P["right_ankle"]])
        c = np.array([c[0], c[1], 0.0])
        uv, z = self.cam.project(c + self._ring)
        if np.any(z <= 0):
            return
        sigma = max(2.0, 0.08 * float(np.ptp(uv[:, 0])))
        m = int(np.ceil(3 * sigma)) + 2
        x0, y0 = (np.floor(uv.min(0)).astype(int) - m).tolist()
        x1, y1 = (np.ceil(uv.max(0)).astype(int) + m + 1).tolist()
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, self.W), min(y1, self.H)
        if x1 <= x0 or y1 <= y0:
            return
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillConvexPoly(mask, np.round(uv - [x0, y0]).astype(np.int32), 255)
        mask = cv2.GaussianBlur(mask, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
        k = (0.3 + 0.25 * level) * mask.astype(np.float32) / 255.0
        roi = img[y0:y1, x0:x1]
        roi[:] = (roi * (1.0 - k[..., None])).astype(np.uint8)

    def render(self, i: int) -> tuple[NDArray[np.uint8], FrameTruth]:
        """Frame ``i`` (BGR uint8, H x W x 3) and its truth."""
        cs = self.sc.camera
        t_s = float(self.rig.frame_times_ns()[i]) * 1e-9
        level = float(self.levels[i])
        if level <= 0.0:
            img = self.bg_off.copy()
        elif level >= 1.0:
            img = self.bg_on.copy()
        else:
            img = cv2.addWeighted(self.bg_off, 1.0 - level, self.bg_on, level, 0.0)
        self._shadow(img, t_s, level)
        if cs.interlaced:
            self._draw_fields(img, [(2 * i, 0), (2 * i + 1, 1)], level)
        else:
            self._draw_fields(img, [(2 * i, -1)], level)
        g = float(self.gains[i])
        lut = np.clip(np.arange(256) * g, 0, 255).astype(np.uint8)
        img = cv2.LUT(img, lut)
        if cs.osd:  # the recorder's clock overlay, burnt in after the gain like a real DVR's
            sec = int(t_s)
            text = (f"14-12-2026 {9 + sec // 3600:02d}:{(sec // 60) % 60:02d}:{sec % 60:02d}"
                    f"  {cs.osd}")
            for col, th in (((0, 0, 0), 3), ((235, 235, 235), 1)):
                cv2.putText(img, text, (12, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.55, col, th,
                            cv2.LINE_AA)
        if cs.noise_sigma > 0:
            rng = np.random.default_rng([self.rig.seed, 8, i])
            oy, ox, oy2, ox2 = (int(v) for v in rng.integers(0, self.pad, 4))
            b = int(np.argmin([abs(np.log(g / lv)) for lv in self.noise_levels]))
            npos, nneg = self.noise_banks[b]
            img = cv2.add(img, npos[oy:oy + self.H, ox:ox + self.W])
            img = cv2.subtract(img, nneg[oy2:oy2 + self.H, ox2:ox2 + self.W])
        if cs.jpeg_quality > 0:
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(cs.jpeg_quality)])
            if ok:
                img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return img, self.geometry.truth(i)
