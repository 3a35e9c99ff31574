"""Re-acquiring a lost body from its silhouette (the gate lock-out).

The fused loop's trackers search around the fused prediction and a rejected tracker is moved
back onto it, so once the root estimate is a body width or more off, every tracker searches the
wrong place, the gate rejects what they find (their jumps and stretched links), and nothing
brings the estimate back: a *lock-out*. On the rig it is the largest single error (the ten
400-frame runs of session 5: up to 94 frames in a row with fewer than two parts used; on
``bend_scoop_lift`` the fused joints went from 10-20 px to 60-120 px off for the last 180 frames).

What does not rest on the trackers is the body's silhouette: the IMU pose says what the body
looks like, and :func:`edge.fusion.autostart.find_root` (the automatic start's search: the
projected capsule body scored by its IoU with the foreground blobs, on the plane of the
calibration root's height, standing or seated) says where such a body stands. During a lock-out
(``after_frames`` frames in a row with fewer than two parts used; with ``lockout_only`` False,
always) the pipeline asks it every ``every_frames`` frames; when its answer projects the six
tracked joints more than ``min_shift_widths`` projected shoulder widths (mean over the joints)
from the current estimate, the root is moved there (:meth:`edge.fusion.ukf.PoseUKF.place_root`,
sd ``root_sd_m``) and every tracker is moved onto the new projection. A smaller disagreement is
left alone: the silhouette places the root 0.15-0.8 m off along the viewing ray (the automatic
start's measurement), so it can re-find a lost body but is no finer than an estimate that is
roughly right. A refused search (too little or too much foreground, no person-shaped blob, two
placements alike: someone else in the room) changes nothing.

*Which silhouette.* The MOG2 mask does not show the subject mid-session (session 5, looked at on
``bend_scoop_lift``: a lifted box, the legs, flooded walls; the subject standing still is learnt
into the background), and re-acquiring on it made that run worse (51.8 -> 128 px). The
subject's own colours do (:mod:`edge.vision.colour`, ``PipelineParams.colour``: a hue-saturation
model learnt on the first frame's body against the room): on the rig's frames they show the
shirt and sleeves on every frame looked at, the passing nurse (another shirt) and the lamp's
changes not. The pipeline hands the search that mask when the colour model is on (made only on
a check's frame, ~1 ms), the MOG2 mask otherwise.

The IMU-only baseline gets the same treatment from its own pose, so the comparison still
isolates the vision correction of the orientations.

Pure decision logic here; the pipeline does the moving (``edge.pipeline``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from edge.camera_model import CameraModel
from edge.fusion.autostart import AutoStartParams, find_root
from edge.skeleton import TRACKED_ROWS, Skeleton

F64 = NDArray[np.float64]


class SilhouetteError(ValueError):
    """A bad silhouette re-acquisition parameter."""


def _search_params() -> AutoStartParams:
    # root only (no heading search): 100-250 ms a try here instead of 300-600 ms. The IoU
    # refusal is lower than the automatic start's 0.35: the colour mask has no skin (hands,
    # head) that the drawn body has, and on it answers scoring 0.25-0.35 were 26-29 px off
    # (median over the six joints) where the locked-out estimate was 28-57 px off
    # (bend_scoop_lift and the held-out alt_wash_self, checks every 5 frames, session 6)
    return AutoStartParams(search_heading=False, min_score=0.25)


@dataclass(frozen=True)
class SilhouetteParams:
    """When to ask the silhouette and when to believe it (frames, projected shoulder widths,
    metres). ``search``: the root search's own parameters."""

    after_frames: int = 8
    every_frames: int = 5
    min_shift_widths: float = 1.0
    root_sd_m: float = 0.2
    lockout_only: bool = True
    search: AutoStartParams = field(default_factory=_search_params)

    def __post_init__(self) -> None:
        if self.after_frames < 1 or self.every_frames < 1:
            raise SilhouetteError("after_frames and every_frames must be >= 1")
        if not (self.min_shift_widths >= 0 and np.isfinite(self.min_shift_widths)):
            raise SilhouetteError("min_shift_widths must be a non-negative number")
        if not (self.root_sd_m > 0 and np.isfinite(self.root_sd_m)):
            raise SilhouetteError("root_sd_m must be positive")


@dataclass(frozen=True)
class SilhouetteDecision:
    """One check: ``root`` the silhouette's root (None when refused), ``shift_widths`` its mean
    joint displacement from the current estimate in projected shoulder widths, ``place`` whether
    the root is moved there, ``reason`` why not (or "")."""

    frame: int
    root: F64 | None
    score: float
    shift_widths: float
    place: bool
    reason: str

    def as_dict(self) -> dict[str, object]:
        return {"frame": self.frame, "root": None if self.root is None else
                [float(v) for v in self.root], "score": float(self.score),
                "shift_widths": float(self.shift_widths), "place": self.place,
                "reason": self.reason}


def check_root(frame: int, camera: CameraModel, skeleton: Skeleton, q: F64, root_now: F64,
               mask: NDArray[np.uint8], root_z_m: float, params: SilhouetteParams
               ) -> SilhouetteDecision:
    """Where the silhouette puts the body with orientations ``q`` (5, 4), against ``root_now``.

    ``mask``: the full-frame foreground (uint8, nonzero = foreground); ``root_z_m``: the
    calibration root's height in the camera's world.
    """
    found = find_root(camera, skeleton, q, mask, root_z_m, params.search)
    if found.root is None:
        return SilhouetteDecision(frame, None, found.score, 0.0, False, found.reason)
    rows = list(TRACKED_ROWS)
    rel = skeleton.forward(q, np.zeros(3))
    now = camera.project(rel[rows] + root_now)
    new = camera.project(rel[rows] + found.root)
    neck = rel[1] + root_now
    width = float(camera.jacobian_scale(neck)) * skeleton.subject.shoulder_width_m
    shift = float(np.mean(np.linalg.norm(new - now, axis=1))) / max(width, 1.0)
    if not np.isfinite(shift):
        return SilhouetteDecision(frame, found.root, found.score, shift, False,
                                  "the current estimate does not project")
    if shift <= params.min_shift_widths:
        return SilhouetteDecision(frame, found.root, found.score, shift, False,
                                  f"agrees with the estimate ({shift:.2f} shoulder widths)")
    return SilhouetteDecision(frame, found.root, found.score, shift, True, "")
