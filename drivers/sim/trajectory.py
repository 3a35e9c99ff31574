"""The subject's motion in the room as continuous functions of time.

A :class:`~drivers.sim.motion.MocapBody` (canonical frame, native rate) is placed in the world
(ENU, z up, metres) at a position and heading, optionally carried along a walking path, and turned
into splines: scipy ``CubicSpline`` for every point (C2, so accelerations are continuous) and
``RotationSpline`` for every segment (its first derivative is the angular rate in the *body*
frame, exactly what a gyroscope measures, and its second the angular acceleration).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from drivers.sim.motion import POINTS, MocapBody
from edge.types import SubjectMeasurements

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Waypoint:
    """Where the subject's root is (x, y in m, world) and which way it faces at time t_s."""

    t_s: float
    x_m: float
    y_m: float
    heading_deg: float


@dataclass(frozen=True)
class Placement:
    """Subject placement. The clip is turned so that its first frame faces ``heading_deg``
    (0 = east/+x, counter-clockwise) and shifted according to ``root_motion``:

    * ``"centered"`` (default): the middle of the clip's own horizontal root path is at (x, y),
      so clips that walk or dance across the floor stay in the room and in view;
    * ``"clip"``: the first frame's root is at (x, y) and the clip travels from there;
    * ``"in_place"``: the clip's horizontal root travel is removed (the root stays over (x, y);
      turning, bending and bouncing are kept; the feet slide where the subject walked).

    ``path`` (optional, times from the scenario start) then moves and turns the whole clip
    smoothly between waypoints (zero velocity at the ends), with a vertical gait bounce
    proportional to the walking speed (``bounce_m`` at 1 m/s)."""

    x_m: float = 0.0
    y_m: float = 0.0
    heading_deg: float = 0.0
    path: tuple[Waypoint, ...] = ()
    step_hz: float = 1.8
    bounce_m: float = 0.02
    root_motion: str = "centered"


def _path_offsets(pl: Placement, t: F64) -> tuple[F64, F64, F64]:
    """(dx, dy, dheading_rad) added to the placement at times t (zero without a path)."""
    if len(pl.path) < 2:
        z = np.zeros_like(t)
        return z, z, z
    wt = np.array([w.t_s for w in pl.path])
    if np.any(np.diff(wt) <= 0):
        raise ValueError("walking path waypoint times must increase")
    xy = np.array([[w.x_m - pl.path[0].x_m, w.y_m - pl.path[0].y_m] for w in pl.path])
    hd = np.unwrap(np.radians([w.heading_deg - pl.path[0].heading_deg for w in pl.path]))
    tc = np.clip(t, wt[0], wt[-1])
    sx = CubicSpline(wt, xy, axis=0, bc_type="clamped")
    sh = CubicSpline(wt, hd, bc_type="clamped")
    return sx(tc)[:, 0], sx(tc)[:, 1], sh(tc)


class BodyTrajectory:
    """The placed subject: points, segment orientations and rates at any time in [0, duration].

    Times are seconds from the scenario start (the clip's first used frame). Evaluations outside
    the clip are clamped to its ends.
    """

    def __init__(self, body: MocapBody, placement: Placement) -> None:
        self.body = body
        self.placement = placement
        t = body.t_s
        if placement.root_motion not in ("centered", "clip", "in_place"):
            raise ValueError(f"subject.root_motion {placement.root_motion!r}; accepted: "
                             "centered, clip, in_place")
        pts0 = body.points.copy()
        root_xy = pts0[:, 0, :2]
        if placement.root_motion == "centered":
            lo, hi = root_xy.min(axis=0), root_xy.max(axis=0)
            pts0[..., :2] -= 0.5 * (lo + hi)
        elif placement.root_motion == "in_place":
            pts0[..., :2] -= root_xy[:, None, :]
        dx, dy, dh = _path_offsets(placement, t)
        yaw = np.radians(placement.heading_deg) + dh
        rz = Rotation.from_euler("z", yaw[:, None]).as_matrix()  # (F,3,3)
        pts = np.einsum("fij,fkj->fki", rz, pts0)
        pts[..., 0] += (placement.x_m + dx)[:, None]
        pts[..., 1] += (placement.y_m + dy)[:, None]
        if len(placement.path) >= 2 and placement.bounce_m > 0:
            speed = np.hypot(np.gradient(dx, t), np.gradient(dy, t))
            phase = 2.0 * np.pi * placement.step_hz * t
            bounce = placement.bounce_m * np.minimum(speed, 1.5) * 0.5 * (1.0 - np.cos(phase))
            pts[..., 2] += bounce[:, None]
        self.points_native = pts
        rots = np.einsum("fij,fsjk->fsik", rz, body.seg_rot)
        self.seg_rot_native = rots
        self.t_native = t
        self.duration_s = float(t[-1])
        self._pos = CubicSpline(t, pts, axis=0)
        self._rot = [RotationSpline(t, Rotation.from_matrix(rots[:, s])) for s in range(5)]

    @property
    def subject(self) -> SubjectMeasurements:
        return self.body.subject

    def _clamp(self, t_s: F64) -> F64:
        return np.clip(np.asarray(t_s, dtype=np.float64), 0.0, self.duration_s)

    def points(self, t_s: F64, order: int = 0) -> F64:
        """All :data:`~drivers.sim.motion.POINTS` (N, P, 3) in m (order 1: m/s, 2: m/s^2)."""
        return np.asarray(self._pos(self._clamp(t_s), order))

    def point(self, name: str, t_s: F64, order: int = 0) -> F64:
        return self.points(t_s, order)[:, POINTS.index(name)]

    def joints(self, t_s: F64) -> F64:
        """MODEL_JOINTS positions (N, 8, 3) in m."""
        return self.points(t_s)[:, :8]

    def seg_rotation(self, seg: int, t_s: F64) -> Rotation:
        return self._rot[seg](self._clamp(t_s))

    def seg_quat(self, t_s: F64) -> F64:
        """Segment orientations (N, 5, 4) scalar-first, SEGMENTS order, canonical sign w >= 0."""
        out = []
        for s in range(5):
            q = self._rot[s](self._clamp(t_s)).as_quat()  # x, y, z, w
            q = q[:, [3, 0, 1, 2]]
            out.append(np.where(q[:, :1] < 0, -q, q))
        return np.stack(out, axis=1)

    def seg_rate(self, seg: int, t_s: F64, order: int = 1) -> F64:
        """Angular rate (order 1, rad/s) or acceleration (order 2, rad/s^2), body frame (N, 3)."""
        return np.asarray(self._rot[seg](self._clamp(t_s), order))
