"""``kinefuse calibrate camera IMAGES... --pattern 9x6 --square-mm 25 --out FILE``.

Camera intrinsics from views of a printed checkerboard (OpenCV ``findChessboardCorners`` with
sub-pixel refinement, then ``calibrateCamera``). The result (K, distortion, image size, RMS
reprojection error, views used) is written as JSON; give it to the fusion (``--camera FILE``
where a command takes one) so that the DLT becomes a PnP on the first frames (see
:mod:`edge.camera_model`). IMAGES are files or folders (every .png/.jpg inside).

``--pattern`` counts inner corners (columns x rows), not squares.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from edge.camera_model import CameraModelError

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Intrinsics:
    """``K`` (3, 3), ``dist`` (5,) OpenCV (k1, k2, p1, p2, k3), image size (w, h), RMS px."""

    K: F64
    dist: F64
    image_size: tuple[int, int]
    rms_px: float
    views: int

    def to_json(self) -> str:
        return json.dumps({"K": self.K.tolist(), "dist": self.dist.tolist(),
                           "image_size": list(self.image_size), "rms_px": self.rms_px,
                           "views": self.views}, indent=2)

    @staticmethod
    def from_json(text: str) -> Intrinsics:
        d = json.loads(text)
        return Intrinsics(np.asarray(d["K"], float), np.asarray(d["dist"], float),
                          (int(d["image_size"][0]), int(d["image_size"][1])),
                          float(d["rms_px"]), int(d["views"]))


def find_corners(image: NDArray[np.uint8], pattern: tuple[int, int]) -> F64 | None:
    """Sub-pixel inner corners (N, 2) of a checkerboard, or None when not found."""
    import cv2

    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    ok, corners = cv2.findChessboardCorners(
        gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), crit)
    return np.asarray(corners.reshape(-1, 2), dtype=np.float64)


def calibrate(images: list[NDArray[np.uint8]], pattern: tuple[int, int],
              square_m: float) -> Intrinsics:
    """Intrinsics from checkerboard views; raises CameraModelError with fewer than 3 usable
    views or images of different sizes."""
    import cv2

    if not images:
        raise CameraModelError("no images given")
    sizes = {im.shape[:2] for im in images}
    if len(sizes) != 1:
        raise CameraModelError(f"images differ in size: {sorted(sizes)}")
    h, w = images[0].shape[:2]
    board = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    board[:, :2] = np.mgrid[0:pattern[0], 0:pattern[1]].T.reshape(-1, 2) * square_m
    obj, img = [], []
    for im in images:
        c = find_corners(im, pattern)
        if c is not None:
            obj.append(board)
            img.append(c.astype(np.float32))
    if len(obj) < 3:
        raise CameraModelError(
            f"the {pattern[0]}x{pattern[1]} checkerboard was found in {len(obj)} of "
            f"{len(images)} images; need at least 3 views (check --pattern: inner corners)")
    rms, k, d, _, _ = cv2.calibrateCamera(obj, img, (w, h), None, None)
    return Intrinsics(np.asarray(k, float), np.asarray(d, float).ravel()[:5], (w, h),
                      float(rms), len(obj))


def render_checkerboard(K: F64, dist: F64 | None, rvec: F64, tvec: F64, pattern: tuple[int, int],
                        square_m: float, size: tuple[int, int]) -> NDArray[np.uint8]:
    """A synthetic view of a checkerboard (for tests): squares projected through K, distortion."""
    import cv2

    w, h = size
    img = np.full((h, w), 200, np.uint8)
    cols, rows = pattern[0] + 1, pattern[1] + 1
    margin = square_m
    # white border around the board, then the squares
    border = np.array([[-margin, -margin, 0], [cols * square_m - square_m + margin, -margin, 0],
                       [cols * square_m - square_m + margin,
                        rows * square_m - square_m + margin, 0],
                       [-margin, rows * square_m - square_m + margin, 0]], np.float64)
    border -= [square_m, square_m, 0]
    d = np.zeros(5) if dist is None else dist
    pts, _ = cv2.projectPoints(border, rvec, tvec, K, d)
    cv2.fillConvexPoly(img, np.round(pts.reshape(-1, 2) * 16).astype(np.int32), 255,
                       cv2.LINE_AA, 4)
    for i in range(-1, cols - 1):
        for j in range(-1, rows - 1):
            if (i + j) % 2:
                continue
            sq = np.array([[i, j, 0], [i + 1, j, 0], [i + 1, j + 1, 0], [i, j + 1, 0]],
                          np.float64) * square_m
            # subdivide edges so distortion bends them
            t = np.linspace(0, 1, 8)[:, None]
            poly = np.concatenate([sq[k] + t * (sq[(k + 1) % 4] - sq[k]) for k in range(4)])
            p, _ = cv2.projectPoints(poly, rvec, tvec, K, d)
            cv2.fillPoly(img, [np.round(p.reshape(-1, 2) * 16).astype(np.int32)], 20,
                         cv2.LINE_AA, 4)
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), dtype=np.uint8)


def _load(paths: list[str]) -> list[NDArray[np.uint8]]:
    import cv2

    files: list[Path] = []
    for p in paths:
        q = Path(p)
        if q.is_dir():
            files += sorted(x for x in q.iterdir() if x.suffix.lower() in (".png", ".jpg", ".jpeg"))
        elif q.is_file():
            files.append(q)
        else:
            raise CameraModelError(f"no such image or folder: {p}")
    out = []
    for f in files:
        im = cv2.imread(str(f))
        if im is None:
            raise CameraModelError(f"cannot read image {f}")
        out.append(np.asarray(im, dtype=np.uint8))
    return out


def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse calibrate camera", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", nargs="+", help="checkerboard images or folders of them")
    p.add_argument("--pattern", default="9x6", help="inner corners, COLSxROWS (default 9x6)")
    p.add_argument("--square-mm", type=float, default=25.0, help="square side, mm")
    p.add_argument("--out", type=Path, default=Path("camera_intrinsics.json"))
    args = p.parse_args(argv)
    try:
        cols, rows = (int(v) for v in args.pattern.lower().split("x"))
    except ValueError:
        p.error(f"--pattern must look like 9x6, got {args.pattern!r}")
    if args.square_mm <= 0:
        p.error("--square-mm must be positive")
    try:
        intr = calibrate(_load(args.images), (cols, rows), args.square_mm / 1000.0)
    except CameraModelError as exc:
        print(f"kinefuse calibrate camera: {exc}", file=sys.stderr)
        return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(intr.to_json() + "\n")
    k = intr.K
    print(f"{intr.views} views, RMS reprojection {intr.rms_px:.3f} px; fx {k[0, 0]:.1f} fy "
          f"{k[1, 1]:.1f} cx {k[0, 2]:.1f} cy {k[1, 2]:.1f} px; dist "
          f"{np.array2string(intr.dist, precision=4)}; written to {args.out}")
    return 0
