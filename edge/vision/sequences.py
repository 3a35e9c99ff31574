"""Tracking benchmark sequences on disk, and the two metrics (pure parsers, thin file reading).

Formats (../shared/data/README.md, "tracking/"):

- ``groundtruth.txt``: ``frame cx cy x y w h x1 y1 .. x4 y4`` per line, 1-based MATLAB pixel
  coordinates, ground truth on a subset of frames; ``#`` lines are comments.
  ``peer_results/*.txt``: other trackers' per-frame results in the same columns.
- ``groundtruth_rect.txt`` (OTB): ``x,y,w,h`` per frame (comma, tab or space separated),
  1-based; ``peer_results/*.json``: OTB result files, a list of
  ``{"tracker", "startFrame", "res": [[x, y, w, h], ...], "fps"}``.

Every box here is returned 0-based (``x - 1, y - 1``), the convention of
:data:`~edge.vision.base.Box`; the centre of a box is ``(x + w/2, y + h/2)`` everywhere
(it matches the ``cx cy`` columns).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from edge.vision.base import Box, VisionError


class SequenceError(VisionError):
    """A sequence folder or result file that cannot be read (the message names the file)."""


@dataclass(frozen=True)
class PeerResult:
    """A published tracker's boxes: frame number (1-based) -> Box (0-based); fps if known."""

    name: str
    boxes: dict[int, Box]
    fps: float | None = None


@dataclass(frozen=True)
class Sequence:
    """A sequence: image paths in frame order (frame k is ``images[k - 1]``), ground truth
    frame (1-based) -> Box, and the published peers found beside it."""

    name: str
    images: tuple[Path, ...]
    gt: dict[int, Box]
    peers: tuple[PeerResult, ...] = field(default=())

    @property
    def first_box(self) -> Box:
        return self.gt[min(self.gt)]

    @property
    def first_frame(self) -> int:
        return min(self.gt)


def _numbers(line: str) -> list[float]:
    return [float(v) for v in re.split(r"[,\s]+", line.strip()) if v]


def parse_center_format(text: str, source: str = "groundtruth.txt") -> dict[int, Box]:
    """``frame cx cy x y w h ...`` lines -> {frame: 0-based Box}; frames whose box has a
    non-positive or NaN size (target absent) are left out.

    Raises:
        SequenceError: a line with fewer than 7 numbers or a bad number.
    """
    out: dict[int, Box] = {}
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            v = _numbers(line)
        except ValueError as exc:
            raise SequenceError(f"{source}:{i}: not numbers: {line[:60]!r}") from exc
        if len(v) < 7:
            raise SequenceError(f"{source}:{i}: expected 'frame cx cy x y w h ...', got "
                                f"{len(v)} numbers")
        if not (v[5] > 0 and v[6] > 0):  # also NaN: no target on this frame
            continue
        out[int(v[0])] = (v[3] - 1.0, v[4] - 1.0, v[5], v[6])
    return out


def parse_rect_format(text: str, source: str = "groundtruth_rect.txt",
                      start_frame: int = 1) -> dict[int, Box]:
    """OTB ``x,y,w,h`` lines (line k is frame ``start_frame + k - 1``) -> {frame: Box}.

    Boxes with a non-positive or NaN size (target absent) are left out.

    Raises:
        SequenceError: a line without 4 numbers.
    """
    out: dict[int, Box] = {}
    lines = [ln for ln in text.splitlines() if ln.strip()]
    for i, line in enumerate(lines):
        try:
            v = _numbers(line)
        except ValueError as exc:
            raise SequenceError(f"{source}:{i + 1}: not numbers: {line[:60]!r}") from exc
        if len(v) != 4:
            raise SequenceError(f"{source}:{i + 1}: expected x,y,w,h, got {len(v)} numbers")
        if not (v[2] > 0 and v[3] > 0):
            continue
        out[start_frame + i] = (v[0] - 1.0, v[1] - 1.0, v[2], v[3])
    return out


def parse_otb_json(text: str, source: str) -> list[PeerResult]:
    """An OTB result JSON (a list of runs, or one run) -> one PeerResult per run.

    Raises:
        SequenceError: not the OTB layout.
    """
    try:
        data = json.loads(text)
        runs = data if isinstance(data, list) else [data]
        out = []
        for run in runs:
            start = int(run.get("startFrame", 1))
            boxes: dict[int, Box] = {}
            for k, r in enumerate(run["res"]):
                if len(r) == 4 and r[2] > 0 and r[3] > 0:
                    boxes[start + k] = (r[0] - 1.0, r[1] - 1.0, float(r[2]), float(r[3]))
            fps = run.get("fps")
            out.append(PeerResult(str(run["tracker"]), boxes,
                                  float(fps) if fps is not None else None))
        return out
    except (ValueError, KeyError, TypeError) as exc:
        raise SequenceError(f"{source}: not an OTB result file ({exc})") from exc


def load_sequence(folder: Path) -> Sequence:
    """Read one sequence folder (``img/`` plus one of the two ground-truth files).

    Raises:
        SequenceError: no images or no ground truth file.
    """
    img_dir = folder / "img"
    images = sorted(img_dir.glob("*.jpg")) + sorted(img_dir.glob("*.png"))
    if not images:
        raise SequenceError(f"{img_dir}: no .jpg/.png images")
    images.sort(key=lambda p: (int(re.sub(r"\D", "", p.stem) or 0), p.name))
    if (folder / "groundtruth.txt").exists():
        src = folder / "groundtruth.txt"
        gt = parse_center_format(src.read_text(), str(src))
    elif (folder / "groundtruth_rect.txt").exists():
        src = folder / "groundtruth_rect.txt"
        gt = parse_rect_format(src.read_text(), str(src))
    else:
        raise SequenceError(f"{folder}: neither groundtruth.txt nor groundtruth_rect.txt")
    gt = {k: v for k, v in gt.items() if 1 <= k <= len(images)}
    if not gt:
        raise SequenceError(f"{src}: no ground truth inside the {len(images)} frames")
    peers: list[PeerResult] = []
    pdir = folder / "peer_results"
    if pdir.is_dir():
        for f in sorted(pdir.iterdir()):
            if f.suffix == ".txt":
                peers.append(PeerResult(f.stem, parse_center_format(f.read_text(), str(f))))
            elif f.suffix == ".json":
                peers.extend(parse_otb_json(f.read_text(), str(f)))
    return Sequence(folder.name, tuple(images), gt, tuple(peers))


def find_sequences(root: Path) -> list[Path]:
    """Sub-folders of ``root`` that hold a sequence (img/ and a ground-truth file), sorted."""
    out = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        if (d / "img").is_dir() and ((d / "groundtruth.txt").exists() or
                                     (d / "groundtruth_rect.txt").exists()):
            out.append(d)
    return out


def center(box: Box) -> tuple[float, float]:
    return (box[0] + box[2] / 2.0, box[1] + box[3] / 2.0)


def iou(a: Box, b: Box) -> float:
    """Intersection over union of two (x, y, w, h) boxes."""
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


@dataclass(frozen=True)
class Score:
    """center_error_px: mean centre error over scored frames; success_iou50: share of scored
    frames with IoU > 0.5 (OTB's strict '>'); frames: how many were scored; errors: per frame."""

    center_error_px: float
    success_iou50: float
    frames: int
    errors: dict[int, float]


def score(boxes: dict[int, Box], gt: dict[int, Box], skip_first: bool = False) -> Score:
    """Score tracker boxes against ground truth over the frames that have ground truth.

    The initialisation frame (the first ground-truth frame, where trackers are given the box) is
    left out when ``skip_first``. A frame with ground truth but no tracker box counts as lost:
    its centre error is NaN-free only if the tracker reported every frame, so missing frames
    raise.

    Raises:
        SequenceError: the tracker has no box on a ground-truth frame.
    """
    frames = sorted(gt)
    if skip_first:
        frames = frames[1:]
    missing = [f for f in frames if f not in boxes]
    if missing:
        raise SequenceError(f"no result on {len(missing)} ground-truth frames (first {missing[0]})")
    errs: dict[int, float] = {}
    hits = 0
    for f in frames:
        (ax, ay), (bx, by) = center(boxes[f]), center(gt[f])
        errs[f] = float(np.hypot(ax - bx, ay - by))
        hits += iou(boxes[f], gt[f]) > 0.5
    n = len(frames)
    arr: NDArray[np.float64] = np.array(list(errs.values()))
    return Score(float(arr.mean()) if n else float("nan"), hits / n if n else float("nan"), n, errs)
