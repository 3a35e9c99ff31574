"""``kinefuse bench vision``: tracker updates per second (IVT, LSST) beside OpenCV MIL, same run.

One thread (``edge.vision.single_thread``), 32x32 templates, 300 particles for IVT and LSST (and
IVT with the paper's 600 as an extra row). Frames are the real Occlusion1 video when
../shared/data is beside the checkout, else a synthetic 352x288 textured scene. Trackers are
interleaved round by round so the shared machine's load hits them alike; the JSON gives the
median of the rounds and the ratios to MIL, both per wall-clock second and per second of the
tracking thread's CPU time (on a shared, overloaded machine the second is the fairer "one
core" figure; both are reported). Also times the MOG2 background model on 720x576
(the camera's PAL frame).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from edge.vision import BackgroundModel, MilTracker, Tracker, ivt, lsst, single_thread

ROOT = Path(__file__).resolve().parents[2]
OCCLUSION1 = ROOT.parent / "shared" / "data" / "tracking" / "Occlusion1"
TARGET_UPDATES_PER_S = 150.0


def _synthetic(n: int) -> tuple[list[np.ndarray], tuple[float, float, float, float]]:
    rng = np.random.default_rng(0)

    def tex(h: int, w: int, blur: float) -> np.ndarray:
        t = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), blur)
        return (t - t.min()) / (t.max() - t.min())

    bg = tex(288, 352, 3.0) * 120 + 10
    tgt = tex(60, 50, 3.0) * 110 + 140
    frames = []
    for k in range(n):
        img = bg.copy()
        x, y = 100 + int(40 * np.sin(k / 20)), 80 + int(20 * np.cos(k / 25))
        img[y:y + 60, x:x + 50] = tgt
        frames.append(cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_GRAY2BGR))
    return frames, (100.0, 100.0, 50.0, 60.0)


def _frames(n: int) -> tuple[list[np.ndarray], tuple[float, float, float, float], str]:
    if (OCCLUSION1 / "img" / "0001.jpg").exists():
        frames = []
        for k in range(1, n + 1):
            img = cv2.imread(str(OCCLUSION1 / "img" / f"{k:04d}.jpg"))
            if img is None:
                break
            frames.append(img)
        if len(frames) == n:
            return frames, (119.0, 74.0, 115.0, 145.0), "Occlusion1 (real, 352x288)"
    frames, box = _synthetic(n)
    return frames, box, "synthetic 352x288"


def _rate(tracker: Tracker, frames: list[np.ndarray], box: tuple[float, float, float, float]
          ) -> tuple[float, float]:
    """(updates per wall-clock second, updates per second of this thread's CPU time)."""
    tracker.init(frames[0], box)
    t0, c0 = time.perf_counter(), time.thread_time()
    for f in frames[1:]:
        tracker.update(f)
    n = len(frames) - 1
    return n / (time.perf_counter() - t0), n / max(time.thread_time() - c0, 1e-9)


def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse bench vision", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--quick", action="store_true", help="fewer frames and rounds (~15 s)")
    args = p.parse_args(argv)
    single_thread()
    n_frames, rounds = (61, 3) if args.quick else (201, 7)
    frames, box, source = _frames(n_frames)
    makers: dict[str, Callable[[], Tracker]] = {
        "ivt": lambda: ivt(n_particles=300),
        "lsst": lambda: lsst(n_particles=300),
        "mil": lambda: MilTracker(),
        "ivt600": lambda: ivt(n_particles=600),
    }
    rates: dict[str, list[float]] = {k: [] for k in makers}
    cpu_rates: dict[str, list[float]] = {k: [] for k in makers}
    for r in range(rounds):
        order = list(makers) if r % 2 == 0 else list(reversed(makers))
        for name in order:
            wall, cpu = _rate(makers[name](), frames, box)
            rates[name].append(wall)
            cpu_rates[name].append(cpu)
        print(f"round {r + 1}/{rounds}: " + ", ".join(f"{k} {v[-1]:.0f}/s"
                                                      for k, v in rates.items()), file=sys.stderr)
    med = {k: statistics.median(v) for k, v in rates.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu_rates.items()}
    bg = BackgroundModel()
    pal = [np.asarray(cv2.resize(f, (720, 576)), np.uint8) for f in frames[:30]]
    bg.apply(pal[0])
    t0 = time.perf_counter()
    for f in pal[1:]:
        bg.apply(f)
    bg_fps = (len(pal) - 1) / (time.perf_counter() - t0)
    out = {
        "updates_per_s": med,
        "ratio_to_mil": {k: med[k] / med["mil"] for k in med if k != "mil"},
        "updates_per_cpu_s": med_cpu,
        "ratio_to_mil_cpu": {k: med_cpu[k] / med_cpu["mil"] for k in med_cpu if k != "mil"},
        "rounds": rates,
        "rounds_cpu": cpu_rates,
        "load_average_1min": os.getloadavg()[0],
        "frames": source,
        "updates_per_round": n_frames - 1,
        "template_px": 32,
        "particles": {"ivt": 300, "lsst": 300, "ivt600": 600},
        "threads": 1,
        "target_updates_per_s": TARGET_UPDATES_PER_S,
        "meets_target": {k: med[k] >= TARGET_UPDATES_PER_S for k in ("ivt", "lsst")},
        "meets_target_cpu": {k: med_cpu[k] >= TARGET_UPDATES_PER_S for k in ("ivt", "lsst")},
        "background_fps_720x576": bg_fps,
        "quick": args.quick,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2))
    print(f"updates per second, median of {rounds} rounds (wall clock | per CPU second of the "
          f"one thread; load average {out['load_average_1min']:.1f} on {os.cpu_count()} cores)")
    for k in makers:
        ratio = f"  ({med[k] / med['mil']:.1f}x MIL)" if k != "mil" else ""
        print(f"{k:<7} {med[k]:7.0f} | {med_cpu[k]:7.0f}{ratio}")
    print(f"MOG2 background 720x576: {bg_fps:.0f} fps")
    for label, key in (("wall clock", "meets_target"), ("CPU time", "meets_target_cpu")):
        flags = out[key]
        assert isinstance(flags, dict)
        print(f"target >= {TARGET_UPDATES_PER_S:.0f}/s ({label}): " +
              ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in flags.items()))
    return 0
