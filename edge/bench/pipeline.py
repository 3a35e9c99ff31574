"""``kinefuse bench pipeline --json FILE [--quick]``: the full per-frame fusion loop's rate.

Frames: a shipped simulated scenario rendered once into memory (720x576), with the IMU segment
orientations from the orientation filters, so only the per-frame loop is timed: background
(MOG2 on a 2x downscaled frame, as the pipeline runs it), six LSST trackers searching around the
IMU prediction, the gate and the UKF. The camera is calibrated by the pipeline's own DLT during
the first frames; only frames after that count. The peer, in the same run and on the same
frames: six OpenCV ``TrackerMIL`` updates per frame (``fps_mil6``). One thread (BLAS and OpenCV).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_SCENARIO = Path(__file__).resolve().parents[2] / "drivers/sim/scenarios/short_test.toml"


def _frames(n: int) -> dict[str, Any]:
    from drivers.sim.rig import Rig
    from edge.fusion import evaluate as ev

    rig = Rig.from_scenario(DEFAULT_SCENARIO)
    inp = ev.scenario_inputs(rig, n)
    imgs, ts = [], []
    for frame, _ in rig.frames(0, inp["n"]):
        imgs.append(frame.image)
        ts.append(int(frame.t_sample_ns))
    return {"images": imgs, "t": ts, "q": inp["q"], "truth_px": inp["truth_px"],
            "subject": rig.subject}


def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse bench pipeline", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--quick", action="store_true", help="fewer frames (under ~30 s)")
    p.add_argument("--tracker", default="lsst", choices=("lsst", "ivt", "mil"))
    p.add_argument("--particles", type=int, default=None,
                   help="particles per tracker (default: the pipeline's default)")
    p.add_argument("--no-skin", action="store_true",
                   help="without the skin hand cue (PipelineParams.skin), to see its cost")
    p.add_argument("--no-arm-lines", action="store_true",
                   help="without the forearm line elbow cue (PipelineParams.arm_lines), to see "
                   "its cost")
    args = p.parse_args(argv)

    import cv2

    from edge.pipeline import FusionPipeline, PipelineParams, boxes_from_points
    from edge.vision import single_thread

    single_thread()
    cv2.setNumThreads(1)
    n = 60 if args.quick else 101
    print(f"rendering {n} frames of {DEFAULT_SCENARIO.name} ...", file=sys.stderr, flush=True)
    d = _frames(n)
    n = len(d["images"])
    params = PipelineParams(tracker=args.tracker)
    if args.particles is not None:
        if args.particles < 10:
            p.error("--particles must be >= 10")
        params = PipelineParams(tracker=args.tracker, n_particles=args.particles)
    if args.no_skin:
        params = replace(params, skin=None)
    if args.no_arm_lines:
        params = replace(params, arm_lines=None)
    pipe = FusionPipeline(d["subject"], params, with_imu_only=False)
    boxes = boxes_from_points(d["truth_px"][0], d["subject"], params.box_m)
    pipe.start(d["images"][0], d["t"][0], d["q"][0], boxes)
    times = []
    for k in range(1, n):
        t0 = time.perf_counter()
        r = pipe.step(d["images"][k], d["t"][k], d["q"][k])
        dt = time.perf_counter() - t0
        if r.calibrated and pipe.calibration_info.get("at_frame") != k:
            times.append(dt)
    # the peer: six OpenCV MIL trackers on the same frames
    mil = []
    for j in boxes.values():
        tr = cv2.TrackerMIL.create()
        tr.init(d["images"][0], tuple(int(round(v)) for v in j))
        mil.append(tr)
    mtimes = []
    for k in range(1, n):
        t0 = time.perf_counter()
        for tr in mil:
            tr.update(d["images"][k])
        mtimes.append(time.perf_counter() - t0)
    if not times:
        print("the camera never calibrated: no fused frames to time", file=sys.stderr)
        return 1
    med = float(np.median(times))
    mmed = float(np.median(mtimes))
    out = {
        "fps": 1.0 / med, "fps_mean": len(times) / float(np.sum(times)),
        "ms_per_frame_median": med * 1e3, "ms_per_frame_p95": float(np.percentile(times, 95)) * 1e3,
        "fps_mil6": 1.0 / mmed, "ms_per_frame_mil6_median": mmed * 1e3,
        "ratio_vs_mil6": mmed / med, "frames_timed": len(times), "tracker": args.tracker,
        "n_particles": params.n_particles, "mog_downscale": params.mog_downscale,
        "skin": params.skin is not None,
        "arm_lines": params.arm_lines is not None,
        "frame_size": list(d["images"][0].shape[1::-1]), "target_fps": 50.0,
        "calibration_frames": pipe.calibration_info.get("at_frame"),
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2))
    print(f"pipeline ({args.tracker} x6, {params.n_particles} particles, MOG2 at 1/"
          f"{params.mog_downscale}): {out['fps']:.1f} fps (median {med * 1e3:.1f} ms/frame, p95 "
          f"{out['ms_per_frame_p95']:.1f} ms) over {len(times)} frames; six OpenCV MIL: "
          f"{out['fps_mil6']:.1f} fps; target >= 50 fps: "
          f"{'met' if out['fps'] >= 50 else 'NOT met'}")
    return 0
