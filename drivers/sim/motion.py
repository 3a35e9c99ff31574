"""Motion capture -> the 7-link upper-body model of DESIGN.md, with exact ground truth.

Steps (all pure, on a parsed :class:`~drivers.sim.bvh.BvhClip`):

1. Find the body's joints by name (CMU: ``Hips``, ``LeftArm``, ``LeftForeArm``, ``LeftHand``...;
   Character Creator: ``CC_Base_Hip``, ``CC_Base_L_Upperarm``...; Mixamo-style names too).
2. Detect the file's length unit (the upper arm must come out about 0.29 m), its up axis (the
   mean hips-to-neck direction) and a pose the converter prepended in frame 0 (a jump far larger
   than any later frame-to-frame step); the prepended pose is dropped from the motion and used as
   the reference pose for the twist convention.
3. Low-pass the local joint rotations and the root translation (Butterworth, zero phase, default
   6 Hz) *before* forward kinematics, so the body stays rigid (bone lengths exactly constant)
   while raw marker jitter no longer differentiates into 8-16 g at the forearm.
4. Express everything in a canonical frame: z up, floor at z = 0, the subject's root at the
   horizontal origin and facing +x in the first frame.

Model points (``MODEL_JOINTS`` order: root, neck, shoulders, elbows, hands):
``root`` = the hips joint; ``neck`` = the midpoint of the two shoulder joints (where the model's
two girdle links meet); shoulders/elbows = the upper arm/forearm joints; ``hand`` = the wrist.
Segment orientations follow edge/types.py: the torso frame has z along root->neck and y along the
right->left shoulder line (made orthogonal to z); each arm segment's z axis is exactly minus its
bone direction and its twist is rigidly attached to the mocap bone, calibrated so that the
reference pose, turned into the N-pose by the minimal rotation of each bone onto "hanging down",
is the identity relative to the torso. Forward kinematics of the model with these orientations
reproduces the elbows from the true shoulders and the hands from the true elbows exactly (up to
the left/right length difference, as the model has one length per arm part); the shoulders
differ from the model's rigid girdle by the shoulder line's small tilt out of the torso's y axis
and by shoulder-width changes (shrugs); see :func:`model_fk_error`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.signal import butter, filtfilt
from scipy.spatial.transform import Rotation

from drivers.sim import bvh
from edge.types import MODEL_JOINTS, SEGMENTS, SubjectMeasurements

F64 = NDArray[np.float64]


class MotionError(ValueError):
    """A clip that cannot be mapped onto the upper-body model (names what is missing)."""


#: Candidate base names (after removing side and rig prefixes), most specific first.
_SIDED = {
    "upper_arm": ("upperarm", "arm", "humerus", "uparm"),
    "forearm": ("forearm", "lowerarm", "radius", "elbow"),
    "hand": ("hand", "wrist"),
    "thigh": ("upleg", "thigh", "femur", "upperleg"),
    "knee": ("leg", "calf", "shin", "tibia", "lowerleg", "knee"),
    "ankle": ("foot", "ankle"),
    "toe": ("toebase", "toe", "toes"),
    "thumb": ("thumb1", "thumb01", "thumb", "handthumb1"),
}
_UNSIDED = {
    "hips": ("hips", "hip", "pelvis", "root"),
    "neck": ("neck", "necktwist01", "neck01", "neck1"),
    "head": ("head",),
}
_PREFIXES = ("cc_base_", "mixamorig:", "mixamorig_", "bip01_", "bip01 ", "bip001 ", "def-")

#: The points tracked at native rate, in canonical/world coordinates. The first 8 are
#: MODEL_JOINTS; the rest are for the renderer.
POINTS: tuple[str, ...] = MODEL_JOINTS + (
    "head", "neck_joint", "left_hand_end", "right_hand_end",
    "left_hip", "right_hip", "left_knee", "right_knee",
    "left_ankle", "right_ankle", "left_toe", "right_toe",
)


def _split_name(name: str) -> tuple[str, str]:
    """(side, base) with side in {"left", "right", ""} and base lower-case alphanumerics."""
    n = name.strip().lower()
    for p in _PREFIXES:
        if n.startswith(p):
            n = n[len(p):]
    known = {b for v in _SIDED.values() for b in v}
    m = re.match(r"^(left|right|l|r)[_\s.\-]?(.*)$", n)
    if m:
        base = re.sub(r"[^a-z0-9]", "", m.group(2))
        if base in known:
            return ("left" if m.group(1).startswith("l") else "right"), base
    m = re.match(r"^(.*?)[_\s.\-]?(left|right|l|r)$", n)
    if m:
        base = re.sub(r"[^a-z0-9]", "", m.group(1))
        if base in known:
            return ("left" if m.group(2).startswith("l") else "right"), base
    return "", re.sub(r"[^a-z0-9]", "", n)


@dataclass(frozen=True)
class JointMap:
    """Indices into the clip's joints for each body part (None where the clip has none)."""

    index: dict[str, int | None]

    def __getitem__(self, key: str) -> int:
        i = self.index.get(key)
        if i is None:
            raise KeyError(key)
        return i

    def get(self, key: str) -> int | None:
        return self.index.get(key)


def map_joints(clip: bvh.BvhClip) -> JointMap:
    """Find the body parts by name; raises :class:`MotionError` naming what is missing."""
    parts = [_split_name(j.name) for j in clip.joints]
    idx: dict[str, int | None] = {}
    for part, bases in _UNSIDED.items():
        idx[part] = None
        for b in bases:
            hit = [i for i, (s, n) in enumerate(parts) if s == "" and n == b]
            if hit:
                idx[part] = hit[0]  # the first in hierarchy order (CC: Hip before Pelvis)
                break
    for side in ("left", "right"):
        for part, bases in _SIDED.items():
            key = f"{side}_{part}"
            idx[key] = None
            for b in bases:
                hit = [i for i, (s, n) in enumerate(parts) if s == side and n == b]
                if hit:
                    idx[key] = hit[0]
                    break
    if idx["hips"] is None:
        idx["hips"] = 0
    missing = [k for k in ("left_upper_arm", "left_forearm", "left_hand", "right_upper_arm",
                           "right_forearm", "right_hand") if idx[k] is None]
    if missing:
        names = ", ".join(j.name for j in clip.joints[:40])
        raise MotionError(f"{clip.source}: no joint found for {', '.join(missing)} "
                          f"(joints: {names} ...)")
    # the forearm must descend from the upper arm, the hand from the forearm
    for side in ("left", "right"):
        for child, parent in (("forearm", "upper_arm"), ("hand", "forearm")):
            c, p = idx[f"{side}_{child}"], idx[f"{side}_{parent}"]
            k = c
            while k is not None and k >= 0 and k != p:
                k = clip.joints[k].parent
            if k != p:
                raise MotionError(f"{clip.source}: {clip.joints[c].name} is not below "  # type: ignore[index]
                                  f"{clip.joints[p].name}")  # type: ignore[index]
    return JointMap(idx)


#: Candidate units: metres per file unit (m, cm, mm, inch, CMU's 1/0.45 * 1/0.0254 ... = 0.056444).
UNIT_CANDIDATES: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254,
                                     "cmu": 0.056444}


def detect_unit(upper_arm_file_units: float) -> tuple[str, float]:
    """The candidate unit making a mean upper arm closest to 0.29 m (log distance)."""
    best = min(UNIT_CANDIDATES.items(),
               key=lambda kv: abs(np.log(max(upper_arm_file_units * kv[1], 1e-9) / 0.29)))
    return best


_UP_ROT = {  # rotation taking the file's up axis onto +z (proper rotations, handedness kept)
    (1, 1): Rotation.from_euler("x", 90, degrees=True),
    (1, -1): Rotation.from_euler("x", -90, degrees=True),
    (2, 1): Rotation.identity(),
    (2, -1): Rotation.from_euler("x", 180, degrees=True),
    (0, 1): Rotation.from_euler("y", -90, degrees=True),
    (0, -1): Rotation.from_euler("y", 90, degrees=True),
}


def lowpass(x: F64, fs_hz: float, fc_hz: float, axis: int = 0) -> F64:
    """Zero-phase 2nd-order Butterworth low-pass (4th order overall by filtfilt)."""
    if fc_hz <= 0 or fc_hz >= 0.5 * fs_hz or x.shape[axis] < 16:
        return x
    b, a = butter(2, fc_hz / (0.5 * fs_hz))
    padlen = min(3 * max(len(a), len(b)) * 10, x.shape[axis] - 1)
    return np.asarray(filtfilt(b, a, x, axis=axis, padlen=padlen, padtype="even"))


def _smooth_quats(q_xyzw: F64, fs: float, fc: float) -> F64:
    """Low-pass unit quaternions (F, ..., 4) componentwise after making the sign continuous."""
    q = q_xyzw.copy()
    for k in range(1, q.shape[0]):
        flip = np.sum(q[k] * q[k - 1], axis=-1) < 0
        q[k][flip] *= -1
    q = lowpass(q, fs, fc, axis=0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _fk_smoothed(clip: bvh.BvhClip, sel: list[int], motion: F64, fs: float,
                 fc: float) -> tuple[F64, F64]:
    """Forward kinematics like :func:`bvh.forward_kinematics` with low-passed channels."""
    order = bvh.needed_joints(clip, sel)
    n = motion.shape[0]
    replace = bvh.root_position_mode(clip) == "replace"
    pos: dict[int, F64] = {}
    rot: dict[int, F64] = {}
    for k in order:
        j = clip.joints[k]
        t = np.broadcast_to(np.asarray(j.offset, dtype=np.float64), (n, 3)).copy()
        seq, cols = "", []
        for c_i, c in enumerate(j.channels):
            a = bvh._CHANNEL_AXES[c.lower()]
            col = motion[:, j.channel_start + c_i]
            if a in "xyz":
                ax = "xyz".index(a)
                if j.parent < 0 and replace:
                    t[:, ax] = col
                else:
                    t[:, ax] += col
            else:
                seq += a
                cols.append(col)
        if any(bvh._CHANNEL_AXES[c.lower()] in "xyz" for c in j.channels):
            t = lowpass(t, fs, fc)
        if seq:
            r = Rotation.from_euler(seq, np.stack(cols, axis=1), degrees=True)
            if fc > 0:
                r = Rotation.from_quat(_smooth_quats(r.as_quat(), fs, fc))
            local_r = r.as_matrix()
        else:
            local_r = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        if j.parent < 0:
            pos[k], rot[k] = t, local_r
        else:
            pr = rot[j.parent]
            pos[k] = pos[j.parent] + np.einsum("nij,nj->ni", pr, t)
            rot[k] = pr @ local_r
    return np.stack([pos[s] for s in sel], 1), np.stack([rot[s] for s in sel], 1)


@dataclass(frozen=True)
class MocapBody:
    """A clip mapped onto the model, in the canonical frame (z up, facing +x at t=0, metres).

    ``points`` (F, P, 3) in :data:`POINTS` order; ``seg_rot`` (F, 5, 3, 3) world-from-segment
    matrices in SEGMENTS order (types.py convention); ``t_s`` (F,) from 0 at the clip's native rate.
    """

    source: str
    t_s: F64
    points: F64
    seg_rot: F64
    subject: SubjectMeasurements
    info: dict[str, object] = field(default_factory=dict)

    @property
    def fps(self) -> float:
        return float(1.0 / (self.t_s[1] - self.t_s[0]))


def _torso_frames(root: F64, lsh: F64, rsh: F64) -> F64:
    neck = 0.5 * (lsh + rsh)
    z = neck - root
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    y = lsh - rsh
    y = y - np.sum(y * z, -1, keepdims=True) * z
    y /= np.linalg.norm(y, axis=-1, keepdims=True)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)  # columns = segment axes in world


def _min_rot(a: F64, b: F64) -> F64:
    """Rotation matrix of the minimal rotation taking unit vector a onto b."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -0.999999:
        axis = np.cross(a, [1.0, 0, 0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0, 1.0, 0])
        return np.asarray(Rotation.from_rotvec(np.pi * axis / np.linalg.norm(axis)).as_matrix())
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.asarray(np.eye(3) + vx + vx @ vx / (1.0 + c))


def _segment_calibration(pos: F64, rot: F64, ref_pos: F64, ref_rot: F64, col: dict[str, int],
                         side: str, part: str, j: int, child: int, clip: bvh.BvhClip,
                         want: dict[str, int], scale: float) -> tuple[F64, str]:
    """Constant rotation C (bone-local -> segment axes) for one arm segment, and how it was found.

    z_seg = -(bone direction), exact at every frame. The twist (x_seg) is anatomical where the data
    allow it: for the upper arm, x is the direction the forearm swings to when the elbow flexes
    (the flexion plane is sagittal in the N-pose); for the forearm, x points to the thumb (in the
    N-pose the palms face the thighs, so the thumb points forward). Both are averaged over the clip
    in the bone's own frame. Without enough elbow flexion or a thumb joint, the reference pose is
    turned into the N-pose by the minimal rotation of the bone onto "hanging down".
    """
    u = np.einsum("fji,fj->fi", rot[:, j], pos[:, child] - pos[:, j])  # bone dir, local
    u_local = u.mean(axis=0)
    u_local /= np.linalg.norm(u_local)
    x_local: F64 | None = None
    how = "reference pose"
    if part == "upper_arm":
        w = pos[:, col[f"{side}_hand"]] - pos[:, child]
        w /= np.linalg.norm(w, axis=-1, keepdims=True)
        b = pos[:, child] - pos[:, j]
        b /= np.linalg.norm(b, axis=-1, keepdims=True)
        flexed = np.sum(w * b, axis=-1) < np.cos(np.radians(25.0))
        if np.count_nonzero(flexed) >= 5:
            v = np.einsum("fji,fj->fi", rot[flexed, j], w[flexed])
            v = v - np.outer(v @ u_local, u_local)
            v /= np.linalg.norm(v, axis=-1, keepdims=True)
            m = v.mean(axis=0)
            if np.linalg.norm(m) > 0.5:  # a consistent hinge plane
                x_local = m
                how = "elbow flexion plane"
    else:
        key = f"{side}_thumb"
        if key in col:
            tj = clip.joints[want[key]]
            tp = pos[:, col[key]]
            if np.linalg.norm(tp - pos[:, child], axis=-1).mean() < 0.01 and tj.end_site:
                tp = tp + scale * np.einsum("fij,j->fi", rot[:, col[key]],
                                            np.asarray(tj.end_site))
            v = np.einsum("fji,fj->fi", rot[:, j], tp - pos[:, child])
            v = v - np.outer(v @ u_local, u_local)
            nv = np.linalg.norm(v, axis=-1, keepdims=True)
            if np.all(nv > 1e-4):
                m = (v / nv).mean(axis=0)
                if np.linalg.norm(m) > 0.5:
                    x_local = m
                    how = "thumb direction"
    if x_local is None:
        ref_torso = _torso_frames(ref_pos[col["hips"]][None], ref_pos[col["left_upper_arm"]][None],
                                  ref_pos[col["right_upper_arm"]][None])[0]
        d_ref = ref_pos[child] - ref_pos[j]
        d_ref /= np.linalg.norm(d_ref)
        q_ref = _min_rot(-ref_torso[:, 2], d_ref) @ ref_torso
        c = ref_rot[j].T @ q_ref
        # keep z exactly on the bone
        x_local = c[:, 0]
    z_local = -u_local
    x_local = x_local - np.dot(x_local, z_local) * z_local
    x_local /= np.linalg.norm(x_local)
    y_local = np.cross(z_local, x_local)
    return np.stack([x_local, y_local, z_local], axis=1), how


def detect_prepended(points: F64) -> bool:
    """True when frame 0 jumps to frame 1 far more than any later frame-to-frame step."""
    if points.shape[0] < 12:
        return False
    steps = np.linalg.norm(np.diff(points, axis=0), axis=-1).max(axis=1)  # (F-1,)
    later = float(np.percentile(steps[1:], 99.5))
    return bool(steps[0] > 4.0 * later and steps[0] > 0.02)


def from_clip(
    clip: bvh.BvhClip,
    *,
    lowpass_hz: float = 6.0,
    unit: str | float = "auto",
    drop_first: bool | None = None,
    start_s: float = 0.0,
    duration_s: float | None = None,
    repeat: str = "none",
) -> MocapBody:
    """Map ``clip`` onto the model; see the module docstring. Raises MotionError.

    ``unit``: "auto", a key of :data:`UNIT_CANDIDATES`, or metres per file unit.
    ``drop_first``: None = detect a prepended pose in frame 0; True/False forces it.
    ``start_s``/``duration_s`` select a slice of the clip (after the dropped frame).
    ``repeat="pingpong"``: when ``duration_s`` asks for more than the clip has, the clip is
    played forwards, backwards, forwards... (joined before the low-pass, so the turns are smooth
    and physically plausible decelerations); "none" shortens the duration to the clip.
    """
    jm = map_joints(clip)
    fps = 1.0 / clip.frame_time_s
    sided = ["upper_arm", "forearm", "hand"]
    want = {"hips": jm["hips"]}
    for s in ("left", "right"):
        for p in sided + ["thigh", "knee", "ankle", "toe", "thumb"]:
            i = jm.get(f"{s}_{p}")
            if i is not None:
                want[f"{s}_{p}"] = i
    for p in ("neck", "head"):
        i = jm.get(p)
        if i is not None:
            want[p] = i
    # hand end: the mean of the hand's direct children with a non-zero offset
    for s in ("left", "right"):
        h = jm[f"{s}_hand"]
        kids = [k for k in clip.children(h) if np.linalg.norm(clip.joints[k].offset) > 1e-6]
        mids = [k for k in kids if re.search(r"mid|middle|finger", clip.joints[k].name.lower())]
        kids = mids or kids
        if kids:
            for n_k, k in enumerate(kids):
                want[f"{s}_handkid{n_k}"] = k
    names = list(want)
    sel = [want[n] for n in names]
    col = {n: i for i, n in enumerate(names)}

    # --- raw FK (file units) for detection ---
    raw_pos, _ = bvh.forward_kinematics(clip, sel)
    ua = np.linalg.norm(raw_pos[:, col["left_forearm"]] - raw_pos[:, col["left_upper_arm"]],
                        axis=-1)
    if isinstance(unit, str):
        if unit == "auto":
            unit_name, scale = detect_unit(float(np.median(ua)))
        elif unit in UNIT_CANDIDATES:
            unit_name, scale = unit, UNIT_CANDIDATES[unit]
        else:
            raise MotionError(f"unknown unit {unit!r}; use auto, {', '.join(UNIT_CANDIDATES)} "
                              "or metres per unit")
    else:
        unit_name, scale = f"{unit} m", float(unit)
    arm_cols = [col[f"{s}_{p}"] for s in ("left", "right") for p in sided]
    prepended = detect_prepended(raw_pos[:, arm_cols] * scale) if drop_first is None else drop_first
    first = 1 if prepended else 0

    # --- up axis from the mean hips -> shoulders-midpoint direction ---
    mid = 0.5 * (raw_pos[first:, col["left_upper_arm"]] + raw_pos[first:, col["right_upper_arm"]])
    up = np.mean(mid - raw_pos[first:, col["hips"]], axis=0)
    ax = int(np.argmax(np.abs(up)))
    to_c = _UP_ROT[(ax, int(np.sign(up[ax])))].as_matrix()

    # --- reference pose for the twist convention ---
    if prepended:
        ref_motion = clip.motion[:1]
    else:
        ref_motion = np.zeros((1, clip.motion.shape[1]))
    ref_pos, ref_rot = bvh.forward_kinematics(
        bvh.BvhClip(clip.source, clip.joints, clip.frame_time_s, ref_motion), sel)
    ref_pos = np.einsum("ij,fkj->fki", to_c, ref_pos)[0] * scale
    ref_rot = np.einsum("ij,fkjl->fkil", to_c, ref_rot)[0]

    # --- the motion slice, smoothed, through FK ---
    m = clip.motion[first:]
    i0 = int(round(start_s * fps))
    if repeat not in ("none", "pingpong"):
        raise MotionError(f"repeat {repeat!r}; accepted: none, pingpong")
    if repeat == "pingpong" and duration_s is not None and 0 <= i0 < m.shape[0] - 8:
        need = int(round(duration_s * fps)) + 1
        seq = m[i0:]
        parts = [seq]
        total = seq.shape[0]
        while total < need:
            nxt = seq[-2::-1] if len(parts) % 2 == 1 else seq[1:]
            parts.append(nxt)
            total += nxt.shape[0]
        m = np.concatenate(parts)
        i0 = 0
    i1 = m.shape[0]
    if duration_s is not None:
        i1 = min(i1, i0 + int(round(duration_s * fps)) + 1)
    if i1 - i0 < 8:
        raise MotionError(f"{clip.source}: slice start={start_s}s duration={duration_s}s "
                          f"leaves {max(i1 - i0, 0)} frames (clip has {m.shape[0]})")
    # filter the whole clip, then slice, so the slice has no filter start-up transients
    pos, rot = _fk_smoothed(clip, sel, m, fps, lowpass_hz)
    pos, rot = pos[i0:i1], rot[i0:i1]
    pos = np.einsum("ij,fkj->fki", to_c, pos) * scale
    rot = np.einsum("ij,fkjl->fkil", to_c, rot)
    n = pos.shape[0]

    def P(name: str) -> F64:
        return pos[:, col[name]]

    root = P("hips")
    lsh, rsh = P("left_upper_arm"), P("right_upper_arm")
    torso = _torso_frames(root, lsh, rsh)  # (F,3,3)

    # --- canonical placement: face +x at t=0, root at the origin, floor at z=0 ---
    fwd = torso[0, :, 0]
    yaw0 = float(np.arctan2(fwd[1], fwd[0]))
    rz = Rotation.from_euler("z", -yaw0).as_matrix()
    pos = np.einsum("ij,fkj->fki", rz, pos)
    rot = np.einsum("ij,fkjl->fkil", rz, rot)
    ref_pos = ref_pos @ rz.T
    ref_rot = np.einsum("ij,kjl->kil", rz, ref_rot)
    torso = np.einsum("ij,fjl->fil", rz, torso)
    feet = [col[k] for k in ("left_toe", "right_toe") if k in col]
    if feet:
        floor = float(np.percentile(pos[:, feet, 2].min(axis=1), 2.0)) - 0.03
    else:
        ank = [col[k] for k in ("left_ankle", "right_ankle") if k in col]
        if ank:
            floor = float(np.percentile(pos[:, ank, 2].min(axis=1), 2.0)) - 0.08
        else:
            floor = float(pos[0, col["hips"], 2]) - 0.95
    shift = np.array([pos[0, col["hips"], 0], pos[0, col["hips"], 1], floor])
    pos = pos - shift
    root = P("hips")
    lsh, rsh = P("left_upper_arm"), P("right_upper_arm")

    # --- segment orientations (types.py convention) ---
    seg_rot = np.empty((n, 5, 3, 3))
    seg_rot[:, 0] = torso
    twist_source: dict[str, str] = {}
    for si, seg in enumerate(SEGMENTS[1:], start=1):
        side, part = seg.split("_", 1)
        j = col[f"{side}_{part}"]
        child = col[f"{side}_forearm"] if part == "upper_arm" else col[f"{side}_hand"]
        c_s, how = _segment_calibration(pos, rot, ref_pos, ref_rot, col, side, part, j, child,
                                        clip, want, scale)
        twist_source[seg] = how
        seg_rot[:, si] = rot[:, j] @ c_s

    # --- points ---
    out = np.empty((n, len(POINTS), 3))
    lookup = {
        "root": "hips", "left_shoulder": "left_upper_arm", "left_elbow": "left_forearm",
        "left_hand": "left_hand", "right_shoulder": "right_upper_arm",
        "right_elbow": "right_forearm", "right_hand": "right_hand",
        "left_hip": "left_thigh", "right_hip": "right_thigh", "left_knee": "left_knee",
        "right_knee": "right_knee", "left_ankle": "left_ankle", "right_ankle": "right_ankle",
        "left_toe": "left_toe", "right_toe": "right_toe",
    }
    neck = 0.5 * (P("left_upper_arm") + P("right_upper_arm"))
    up_t = seg_rot[:, 0, :, 2]
    fwd_t = seg_rot[:, 0, :, 0]
    left_t = seg_rot[:, 0, :, 1]
    for k, name in enumerate(POINTS):
        if name == "neck":
            out[:, k] = neck
        elif name in lookup and lookup[name] in col:
            out[:, k] = P(lookup[name])
        elif name == "neck_joint":
            out[:, k] = P("neck") if "neck" in col else neck + 0.05 * up_t
        elif name == "head":
            if "head" in col:
                hj = P("head")
                base = P("neck") if "neck" in col else neck
                u = hj - base
                u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-9)
                out[:, k] = hj + 0.07 * u
            else:
                out[:, k] = neck + 0.22 * up_t
        elif name.endswith("_hand_end"):
            side = name.split("_")[0]
            kids = [c for nm, c in col.items() if nm.startswith(f"{side}_handkid")]
            w = P(f"{side}_hand")
            if kids:
                d = np.mean([pos[:, c] for c in kids], axis=0) - w
            else:
                d = w - P(f"{side}_forearm")
            d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
            out[:, k] = w + 0.17 * d
        else:  # legs absent: hang them straight under the hips
            side = "left" if name.startswith("left") else "right"
            hip = root + (0.09 if side == "left" else -0.09) * left_t - 0.08 * up_t
            hip[:, 2] = np.maximum(hip[:, 2], 0.5)
            frac = {"hip": 1.0, "knee": 0.52, "ankle": 0.08, "toe": 0.03}[name.split("_")[1]]
            pt = hip.copy()
            pt[:, 2] = hip[:, 2] * frac
            if name.endswith("toe"):
                pt[:, :2] += 0.14 * fwd_t[:, :2]
            out[:, k] = pt

    ua_l = np.linalg.norm(P("left_forearm") - P("left_upper_arm"), axis=-1)
    ua_r = np.linalg.norm(P("right_forearm") - P("right_upper_arm"), axis=-1)
    fa_l = np.linalg.norm(P("left_hand") - P("left_forearm"), axis=-1)
    fa_r = np.linalg.norm(P("right_hand") - P("right_forearm"), axis=-1)
    subject = SubjectMeasurements(
        shoulder_width_m=float(np.mean(np.linalg.norm(lsh - rsh, axis=-1))),
        upper_arm_m=float(0.5 * (ua_l.mean() + ua_r.mean())),
        forearm_m=float(0.5 * (fa_l.mean() + fa_r.mean())),
        torso_m=float(np.mean(np.linalg.norm(neck - root, axis=-1))),
    )
    # facing check: the feet point forward in a correctly handed file
    facing = float("nan")
    if "left_toe" in col and "left_ankle" in col:
        f = out[:, POINTS.index("left_toe")] - out[:, POINTS.index("left_ankle")]
        facing = float(np.mean(np.sum(f[:, :2] * fwd_t[:, :2], axis=-1)))
    info: dict[str, object] = {
        "unit": unit_name, "metres_per_unit": scale, "up_axis": "XYZ"[ax] if up[ax] > 0 else
        "-" + "XYZ"[ax], "root_position": bvh.root_position_mode(clip),
        "dropped_first_frame": bool(prepended), "native_fps": fps, "lowpass_hz": lowpass_hz,
        "joints": {k: clip.joints[v].name for k, v in want.items() if "handkid" not in k},
        "arm_lengths_m": {"left_upper_arm": float(ua_l.mean()), "right_upper_arm":
                          float(ua_r.mean()), "left_forearm": float(fa_l.mean()),
                          "right_forearm": float(fa_r.mean())},
        "feet_forward_m": facing,
        "twist_from": twist_source,
    }
    return MocapBody(source=clip.source, t_s=np.arange(n) / fps, points=out, seg_rot=seg_rot,
                     subject=subject, info=info)


def model_fk(root: F64, seg_quat: F64, subject: SubjectMeasurements) -> F64:
    """The model's points (..., 8, 3) in MODEL_JOINTS order from root (..., 3) and the five
    segment quaternions (..., 5, 4) (types.py's bone vectors)."""
    from edge import quat

    qt, qlu, qlf, qru, qrf = (seg_quat[..., i, :] for i in range(5))
    neck = root + quat.rotate(qt, [0, 0, subject.torso_m])
    lsh = neck + quat.rotate(qt, [0, subject.shoulder_width_m / 2, 0])
    rsh = neck + quat.rotate(qt, [0, -subject.shoulder_width_m / 2, 0])
    lel = lsh + quat.rotate(qlu, [0, 0, -subject.upper_arm_m])
    rel = rsh + quat.rotate(qru, [0, 0, -subject.upper_arm_m])
    lha = lel + quat.rotate(qlf, [0, 0, -subject.forearm_m])
    rha = rel + quat.rotate(qrf, [0, 0, -subject.forearm_m])
    return np.stack([root, neck, lsh, lel, lha, rsh, rel, rha], axis=-2)


def model_fk_error(joints: F64, seg_quat: F64, subject: SubjectMeasurements) -> dict[str, float]:
    """Max and RMS distance (m) between true joints (..., 8, 3) and the model's FK of them."""
    fk = model_fk(joints[..., 0, :], seg_quat, subject)
    d = np.linalg.norm(fk - joints, axis=-1)
    return {"max_m": float(d.max()), "rms_m": float(np.sqrt(np.mean(d**2)))}
