"""BVH motion capture files: a parser and vectorised forward kinematics.

Pure functions on text and arrays. Handles both CMU conventions found in ../shared/data/mocap/cmu
(the original CMU skeleton, Y up, units of 1/0.056444 m; and the Character-Creator conversions,
cm, with or without an extra ``RL_BoneRoot`` that turns a Z-up body into Y up) and any other BVH
whose joints carry the usual ``Xposition``/``Zrotation``-style channels in any order.

BVH semantics used here (the de-facto standard, as in the CMU and Biovision files): a joint's
global rotation is ``R_parent @ R_local`` where ``R_local`` is the product of the per-channel
rotations in the order the channels are listed (intrinsic); a joint's global position is
``p_parent + R_parent @ (OFFSET + position channels)``. Whether a root's position channels add to
its OFFSET or replace it is detected per file (:func:`root_position_mode`); either way it only
shifts the whole body, so bone lengths stay constant over time (the test for a correct reading).
"""

from __future__ import annotations

import gzip
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

F64 = NDArray[np.float64]


class BvhError(ValueError):
    """A BVH file that cannot be parsed (names the file and the line)."""


@dataclass(frozen=True)
class BvhJoint:
    name: str
    parent: int  # -1 for a root
    offset: tuple[float, float, float]  # file units
    channels: tuple[str, ...]  # e.g. ("Xposition", "Zrotation", ...)
    channel_start: int  # column of the first channel in a MOTION row
    end_site: tuple[float, float, float] | None  # End Site offset, if any


@dataclass(frozen=True)
class BvhClip:
    """A parsed BVH file: the hierarchy and the raw MOTION table (F, C) in file units/degrees."""

    source: str
    joints: tuple[BvhJoint, ...]
    frame_time_s: float
    motion: F64

    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    def index(self, name: str) -> int:
        for i, j in enumerate(self.joints):
            if j.name == name:
                return i
        raise KeyError(f"joint {name!r} not in {self.source}")

    def children(self, i: int) -> list[int]:
        return [k for k, j in enumerate(self.joints) if j.parent == i]


def read_text(path: str | Path) -> str:
    """Text of a ``.bvh`` or gzip-compressed ``.bvh.gz`` file; raises OSError, BvhError."""
    p = Path(path)
    raw = p.read_bytes()
    if raw[:2] == b"\x1f\x8b":
        raw = gzip.decompress(raw)
    try:
        return raw.decode("utf-8", errors="replace")
    except Exception as exc:  # pragma: no cover - decode with replace does not raise
        raise BvhError(f"{p}: not text") from exc


def parse(text: str, source: str = "<bvh>") -> BvhClip:
    """Parse BVH text; raises :class:`BvhError` with the file and line of the problem."""
    lines = text.splitlines()
    joints: list[dict[str, object]] = []
    stack: list[int] = []
    n_ch = 0
    i = 0
    pending_end: int | None = None  # index of the joint whose End Site we are inside
    in_end = False

    def err(msg: str) -> BvhError:
        return BvhError(f"{source}:{i + 1}: {msg}")

    while i < len(lines):
        tok = lines[i].split()
        if not tok:
            i += 1
            continue
        key = tok[0].upper()
        if key == "HIERARCHY":
            pass
        elif key in ("ROOT", "JOINT"):
            if len(tok) < 2:
                raise err(f"{key} without a name")
            parent = stack[-1] if stack else -1
            if key == "JOINT" and parent < 0:
                raise err("JOINT outside any ROOT")
            joints.append({"name": " ".join(tok[1:]), "parent": parent, "offset": None,
                           "channels": (), "start": n_ch, "end": None})
            stack.append(len(joints) - 1)
            i += 1
            while i < len(lines) and not lines[i].strip():
                i += 1
            if i >= len(lines) or lines[i].strip() != "{":
                raise err("expected '{' after the joint name")
        elif key == "END":
            if not stack:
                raise err("End Site outside a joint")
            pending_end = stack[-1]
            in_end = True
            i += 1
            while i < len(lines) and not lines[i].strip():
                i += 1
            if i >= len(lines) or lines[i].strip() != "{":
                raise err("expected '{' after End Site")
        elif key == "OFFSET":
            try:
                off = (float(tok[1]), float(tok[2]), float(tok[3]))
            except (IndexError, ValueError) as exc:
                raise err("OFFSET needs three numbers") from exc
            if in_end:
                assert pending_end is not None
                joints[pending_end]["end"] = off
            else:
                if not stack:
                    raise err("OFFSET outside a joint")
                joints[stack[-1]]["offset"] = off
        elif key == "CHANNELS":
            if not stack or in_end:
                raise err("CHANNELS outside a joint")
            try:
                k = int(tok[1])
            except (IndexError, ValueError) as exc:
                raise err("CHANNELS needs a count") from exc
            names = tuple(tok[2:2 + k])
            if len(names) != k:
                raise err(f"CHANNELS announces {k} channels but lists {len(names)}")
            for c in names:
                if c.lower() not in _CHANNEL_AXES:
                    raise err(f"unknown channel {c!r}")
            j = joints[stack[-1]]
            j["channels"] = names
            j["start"] = n_ch
            n_ch += k
        elif key == "}":
            if in_end:
                in_end = False
            elif stack:
                stack.pop()
            else:
                raise err("unbalanced '}'")
        elif key == "MOTION":
            i += 1
            break
        else:
            raise err(f"unexpected token {tok[0]!r}")
        i += 1
    else:
        raise BvhError(f"{source}: no MOTION section")
    if not joints:
        raise BvhError(f"{source}: no joints in HIERARCHY")
    if stack:
        raise BvhError(f"{source}: HIERARCHY ends with unclosed joints")
    # MOTION header
    n_frames = -1
    frame_time = -1.0
    while i < len(lines) and (n_frames < 0 or frame_time < 0):
        s = lines[i].strip()
        if s.lower().startswith("frames:"):
            n_frames = int(s.split(":", 1)[1])
        elif s.lower().startswith("frame time:"):
            frame_time = float(s.split(":", 1)[1])
        elif s:
            raise err("expected 'Frames:' and 'Frame Time:'")
        i += 1
    if n_frames <= 0 or not frame_time > 0:
        raise BvhError(f"{source}: bad MOTION header (frames={n_frames}, time={frame_time})")
    body = "\n".join(lines[i:i + n_frames])
    data = np.array(body.split(), dtype=np.float64)
    if data.size < n_frames * n_ch:
        got = data.size // max(n_ch, 1)
        raise BvhError(f"{source}: MOTION has {got} complete frames, header says {n_frames}")
    motion = data[: n_frames * n_ch].reshape(n_frames, n_ch)
    out = []
    for j in joints:
        if j["offset"] is None:
            raise BvhError(f"{source}: joint {j['name']!r} has no OFFSET")
        out.append(BvhJoint(name=str(j["name"]), parent=int(j["parent"]),  # type: ignore[call-overload]
                            offset=j["offset"], channels=j["channels"],  # type: ignore[arg-type]
                            channel_start=int(j["start"]), end_site=j["end"]))  # type: ignore[call-overload,arg-type]
    return BvhClip(source=source, joints=tuple(out), frame_time_s=frame_time, motion=motion)


def load(path: str | Path) -> BvhClip:
    """Read and parse a ``.bvh`` or ``.bvh.gz`` file; raises OSError or BvhError."""
    return parse(read_text(path), source=str(path))


_CHANNEL_AXES = {"xposition": "x", "yposition": "y", "zposition": "z",
                 "xrotation": "X", "yrotation": "Y", "zrotation": "Z"}


def root_position_mode(clip: BvhClip, root: int = 0) -> str:
    """``"add"`` (position channels are added to the root OFFSET) or ``"replace"``.

    Files that replace it repeat the OFFSET in the first frame's position channels (within 10 % of
    its length); a zero OFFSET makes both readings identical ("add")."""
    j = clip.joints[root]
    off = np.asarray(j.offset)
    if np.linalg.norm(off) < 1e-9:
        return "add"
    pos = np.zeros(3)
    for k, c in enumerate(j.channels):
        a = _CHANNEL_AXES[c.lower()]
        if a in "xyz":
            pos["xyz".index(a)] = clip.motion[0, j.channel_start + k]
    if np.linalg.norm(pos - off) < 0.1 * np.linalg.norm(off):
        return "replace"
    return "add"


def needed_joints(clip: BvhClip, targets: list[int]) -> list[int]:
    """The targets and all their ancestors, in hierarchy (parent-first) order."""
    keep: set[int] = set()
    for t in targets:
        k = t
        while k >= 0 and k not in keep:
            keep.add(k)
            k = clip.joints[k].parent
    return sorted(keep)


def forward_kinematics(
    clip: BvhClip, joints: list[int] | None = None, frames: slice | None = None
) -> tuple[F64, F64]:
    """Global positions (F, J, 3) in file units and rotations (F, J, 3, 3) of ``joints``.

    Only ``joints`` and their ancestors are computed (all joints by default); the returned arrays
    are indexed like ``joints``. Raises ValueError for an unknown joint index.
    """
    sel = list(range(len(clip.joints))) if joints is None else list(joints)
    for s in sel:
        if not 0 <= s < len(clip.joints):
            raise ValueError(f"joint index {s} out of range")
    order = needed_joints(clip, sel)
    m = clip.motion if frames is None else clip.motion[frames]
    n = m.shape[0]
    pos: dict[int, F64] = {}
    rot: dict[int, F64] = {}
    replace = root_position_mode(clip) == "replace"
    for k in order:
        j = clip.joints[k]
        local_t = np.broadcast_to(np.asarray(j.offset, dtype=np.float64), (n, 3)).copy()
        seq = ""
        cols = []
        for c_i, c in enumerate(j.channels):
            a = _CHANNEL_AXES[c.lower()]
            col = m[:, j.channel_start + c_i]
            if a in "xyz":
                ax = "xyz".index(a)
                if j.parent < 0 and replace:
                    local_t[:, ax] = col
                else:
                    local_t[:, ax] += col
            else:
                seq += a
                cols.append(col)
        if seq:
            # Uppercase axes = intrinsic rotations in the listed order (BVH convention).
            local_r = Rotation.from_euler(seq, np.stack(cols, axis=1), degrees=True).as_matrix()
        else:
            local_r = np.broadcast_to(np.eye(3), (n, 3, 3))
        if j.parent < 0:
            pos[k] = local_t
            rot[k] = np.array(local_r)
        else:
            pr = rot[j.parent]
            pos[k] = pos[j.parent] + np.einsum("nij,nj->ni", pr, local_t)
            rot[k] = pr @ local_r
    return np.stack([pos[s] for s in sel], axis=1), np.stack([rot[s] for s in sel], axis=1)


def subset(clip: BvhClip, keep: list[int], decimals: int = 3) -> str:
    """BVH text with only ``keep`` (and their ancestors); channels of the others are dropped.

    Removed subtrees become End Sites where a kept joint lost all its children, so the result is
    a valid, smaller BVH of the same motion (used to ship compact clips)."""
    kept = set(needed_joints(clip, keep))
    out: list[str] = ["HIERARCHY"]
    cols: list[int] = []

    def fmt(v: tuple[float, float, float]) -> str:
        return " ".join(f"{x:.6f}" for x in v)

    def emit(k: int, depth: int) -> None:
        j = clip.joints[k]
        pad = "\t" * depth
        out.append(f"{pad}{'ROOT' if j.parent < 0 else 'JOINT'} {j.name}")
        out.append(f"{pad}{{")
        out.append(f"{pad}\tOFFSET {fmt(j.offset)}")
        if j.channels:
            out.append(f"{pad}\tCHANNELS {len(j.channels)} {' '.join(j.channels)}")
            cols.extend(range(j.channel_start, j.channel_start + len(j.channels)))
        kids = [c for c in clip.children(k) if c in kept]
        for c in kids:
            emit(c, depth + 1)
        if not kids:
            end = j.end_site or (0.0, 0.0, 0.0)
            out.append(f"{pad}\tEnd Site\n{pad}\t{{\n{pad}\t\tOFFSET {fmt(end)}\n{pad}\t}}")
        out.append(f"{pad}}}")

    for r in [k for k in sorted(kept) if clip.joints[k].parent < 0]:
        emit(r, 0)
    out.append("MOTION")
    out.append(f"Frames: {clip.n_frames}")
    out.append(f"Frame Time: {clip.frame_time_s:.7f}")
    m = clip.motion[:, cols]
    f = f"%.{decimals}f"
    out.extend(" ".join(f % v for v in row) for row in m)
    return "\n".join(out) + "\n"
