"""What the IMU pose allows: its projection error with the TRUE camera and the TRUE root.

``python -m edge.fusion.error_floor [--frames N] SCENARIO.toml ...`` prints, per scenario of the
simulated rig, the mean pixel error of the six tracked joints (first N frames, visible joints) of:

* ``model``: the rig's true segment orientations through our skeleton (the subject measurements
  and the joint model: what is left is the model's own error);
* ``imu``: the orientation filter's segment orientations (raw magnetometers, as `kinefuse eval
  fusion` takes them);
* ``imu_torso_offset``: the same with the torso's constant heading offset removed from every
  segment (a self-calibrated camera absorbs that one into its rotation);
* ``imu_segment_offsets``: each segment's own constant heading offset removed (what a perfect
  estimate of persistent per-IMU heading errors would give).

Everything above those floors in the fused and IMU-only errors of `kinefuse eval fusion` comes
from the camera, the root and the trackers (edge/fusion/README.md, session 4). Offsets are the
run's mean heading (yaw) error of each segment against the truth.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edge import quat
from edge.skeleton import TRACKED_ROWS, Skeleton

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Floor:
    """Mean px error over the six joints for each pose source, and each segment's mean heading
    error (deg) of the IMU orientations against the truth (SEGMENTS order)."""

    model_px: float
    imu_px: float
    imu_torso_offset_px: float
    imu_segment_offsets_px: float
    heading_offset_deg: tuple[float, ...]


def _project(P: F64, X: F64) -> F64:
    Xh = np.concatenate([X, np.ones(X.shape[:-1] + (1,))], axis=-1)
    y = Xh @ P.T
    return y[..., :2] / y[..., 2:3]


def _without_heading(q: F64, yaw_rad: F64) -> F64:
    """``q`` (F, 5, 4) with a world-vertical rotation of ``-yaw_rad[s]`` applied to segment s."""
    rz = np.stack([quat.from_rotvec(np.array([0.0, 0.0, -float(y)])) for y in yaw_rad])
    return np.asarray(quat.mul(rz[None, :, :], q))


def error_floor(skeleton: Skeleton, P: F64, q_true: F64, q_imu: F64, root: F64, truth_px: F64,
                visible: NDArray[np.bool_]) -> Floor:
    """The floors of the module doc from aligned arrays: ``q_true``/``q_imu`` (F, 5, 4) segment
    orientations, ``root`` (F, 3) the true root, ``truth_px`` (F, 6, 2), ``visible`` (F, 6); ``P``
    the true 3x4 camera (pinhole; the rig's lens distortion is left out, it is the same for
    every source)."""
    def err(q: F64) -> float:
        uv = _project(P, skeleton.forward(q, root)[:, list(TRACKED_ROWS)])
        e = np.linalg.norm(uv - truth_px, axis=-1)
        return float(np.mean(e[visible]))

    d = quat.mul(q_imu, quat.conj(q_true))
    yaw = np.array([[quat.yaw(d[k, s]) for s in range(d.shape[1])] for k in range(d.shape[0])])
    # the circular mean of each segment's heading error over the run
    off = np.angle(np.mean(np.exp(1j * yaw), axis=0))
    return Floor(err(q_true), err(q_imu), err(_without_heading(q_imu, np.full(len(off), off[0]))),
                 err(_without_heading(q_imu, off)),
                 tuple(round(float(np.degrees(v)), 1) for v in off))


def scenario_floor(path: str, frames: int | None = None) -> Floor:
    """:func:`error_floor` for a rig scenario file (first ``frames`` frames)."""
    from drivers.sim.rig import Rig
    from edge.fusion.evaluate import scenario_inputs

    rig: Any = Rig.from_scenario(path)
    inp = scenario_inputs(rig, frames)
    n = inp["n"]
    tru = rig.truth
    return error_floor(Skeleton(rig.subject), np.asarray(tru["P"], dtype=np.float64),
                       np.asarray(tru["seg_quat"], dtype=np.float64)[:n], inp["q"],
                       np.asarray(tru["joints_3d"], dtype=np.float64)[:n, 0],
                       np.asarray(inp["truth_px"], dtype=np.float64),
                       np.asarray(inp["visible"], dtype=bool))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m edge.fusion.error_floor", description=(
        "Projection error of the IMU pose with the rig's true camera and root (the floor the "
        "fusion's camera, root and trackers add to)."))
    ap.add_argument("scenarios", nargs="+", help="rig scenario files (.toml)")
    ap.add_argument("--frames", type=int, default=400, help="first N frames (default 400)")
    a = ap.parse_args(argv)
    print("mean px over the six joints, true camera and true root:")
    print(f"{'scenario':<22}{'model':>7}{'imu':>7}{'-torso':>8}{'-each':>7}  heading offsets deg")
    for path in a.scenarios:
        try:
            f = scenario_floor(path, a.frames)
        except (OSError, ValueError, KeyError) as exc:
            print(f"{path}: cannot evaluate: {exc}", file=sys.stderr)
            return 2
        name = path.rsplit("/", 1)[-1].removesuffix(".toml")
        offsets = " ".join(f"{v:+.0f}" for v in f.heading_offset_deg)
        print(f"{name:<22}{f.model_px:7.1f}{f.imu_px:7.1f}{f.imu_torso_offset_px:8.1f}"
              f"{f.imu_segment_offsets_px:7.1f}  {offsets}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
