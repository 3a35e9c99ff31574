"""``kinefuse bench sim --json FILE [--quick]``: simulated-rig speed.

Measures, pinned to one CPU core (``os.sched_setaffinity``, OpenCV single-threaded):

* ``render_fps``: 720x576 frames of ``wash_self`` (one person, noise, motion blur, lens
  distortion, JPEG), from the median per-frame CPU time of this process after a warm-up; the
  same from wall-clock time (``render_fps_wall``, which the other engineers' jobs on this shared
  2-core machine push down), and in the same run:
  * ``hard_render_fps``: ``punch_walking`` (576i: two fields per frame, a second person);
  * ``render_fps_without_jpeg_noise``: the renderer's own cost;
  * ``floor_fps``: the unavoidable part (background copy + gain LUT + noise + JPEG, no person),
    so ``person_cost_ratio`` says what drawing the person costs relative to that;
* ``imu_samples_per_s``: raw samples of all five nodes synthesised per CPU second (physics,
  errors, quantisation), median over repeats.

Target: render_fps >= 100. The load average at the start is recorded.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

SCEN_DIR = Path(__file__).resolve().parents[2] / "drivers" / "sim" / "scenarios"
TARGET_FPS = 100.0


def _pin_one_core() -> str:
    cv2.setNumThreads(1)
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})
        return f"cpu {cpus[-1]}"
    except (AttributeError, OSError):
        return "not pinned"


def _time(fn: Any, idx: list[int]) -> tuple[float, float]:
    """Median CPU and wall seconds per call of fn(i)."""
    cpu, wall = [], []
    for i in idx:
        c, w = time.process_time(), time.perf_counter()
        fn(i)
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    # process_time has a coarse tick on some kernels: use the mean when the median is 0
    c_med = float(np.median(cpu)) or float(np.mean(cpu))
    return c_med, float(np.median(wall))


def _render_rig(path: Path, n: int, plain: bool = False) -> tuple[Any, list[int]]:
    from drivers.sim import scenario as scn
    from drivers.sim.rig import Rig

    sc = scn.load(path)
    if plain:
        sc = sc.replace(camera=dataclasses.replace(sc.camera, jpeg_quality=0, noise_sigma=0.0))
    rig = Rig.from_scenario(sc)
    rig.renderer  # noqa: B018 - the room is ray-cast once per scene
    start = min(50, rig.n_frames // 4)
    idx = list(range(start, min(start + n, rig.n_frames)))
    for i in idx[:8]:  # warm-up: chunk of primitives, caches
        rig.renderer.render(i)
    return rig, idx


def main(words: list[str], argv: list[str]) -> int:
    from drivers.sim.imu import measure, sample_times_ns, true_motion

    p = argparse.ArgumentParser(prog="kinefuse bench sim", description=__doc__.split("\n")[0])
    p.add_argument("--json", type=Path, required=True, help="output JSON file")
    p.add_argument("--quick", action="store_true", help="short run (under ~30 s)")
    args = p.parse_args(argv)
    load0 = os.getloadavg()
    pinned = _pin_one_core()
    n = 40 if args.quick else 250
    t = time.perf_counter()
    rig, idx = _render_rig(SCEN_DIR / "wash_self.toml", n)
    setup_s = time.perf_counter() - t
    cpu, wall = _time(rig.renderer.render, idx)
    hard, hidx = _render_rig(SCEN_DIR / "punch_walking.toml", n)
    hcpu, hwall = _time(hard.renderer.render, hidx)
    plain, pidx = _render_rig(SCEN_DIR / "wash_self.toml", n, plain=True)
    pcpu, _ = _time(plain.renderer.render, pidx)
    rd = rig.renderer
    q = int(rig.scenario.camera.jpeg_quality) or 75

    def floor(i: int) -> None:
        img = rd.bg_on.copy()
        img = cv2.LUT(img, np.clip(np.arange(256) * rd.gains[i], 0, 255).astype(np.uint8))
        img = cv2.add(img, rd.noise_pos[:rd.H, :rd.W])
        img = cv2.subtract(img, rd.noise_neg[3:rd.H + 3, 3:rd.W + 3])
        _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])
        cv2.imdecode(buf, cv2.IMREAD_COLOR)

    fcpu, _ = _time(floor, idx)
    reps = 3 if args.quick else 7
    rates = []
    for r in range(reps):
        c = time.process_time()
        total = 0
        for k, seg in enumerate(rig.nodes):
            node = rig.nodes[seg]
            tt = sample_times_ns(node, rig.imu_params, rig.duration_s)
            tr = true_motion(rig.trajectory, rig.room, node, rig.imu_params, tt)
            measure(tr, node, rig.imu_params, np.random.default_rng([r, k]))
            total += tt.shape[0]
        rates.append(total / max(time.process_time() - c, 1e-6))
    res = {
        "benchmark": "sim", "quick": args.quick, "pinned": pinned,
        "loadavg_at_start": list(load0), "image_size": [rd.W, rd.H],
        "scenario": rig.scenario.name, "frames_timed": len(idx),
        "render_fps": 1.0 / cpu, "render_ms_median_cpu": 1e3 * cpu,
        "render_fps_wall": 1.0 / wall,
        "hard_scenario": hard.scenario.name, "hard_render_fps": 1.0 / hcpu,
        "hard_render_fps_wall": 1.0 / hwall,
        "render_fps_without_jpeg_noise": 1.0 / pcpu,
        "floor_fps": 1.0 / fcpu, "person_cost_ratio": cpu / fcpu,
        "scene_setup_s": setup_s,
        "render_fps_target": TARGET_FPS, "render_target_met": bool(1.0 / cpu >= TARGET_FPS),
        "imu_samples_per_s": float(np.median(rates)),
        "imu_realtime_factor": float(np.median(rates)) / (5 * rig.imu_params.odr_hz),
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(res, indent=2))
    print(f"render {res['render_fps']:.0f} fps on one core (CPU time; wall "
          f"{res['render_fps_wall']:.0f} fps at load {load0[0]:.1f}; target {TARGET_FPS:.0f}: "
          f"{'met' if res['render_target_met'] else 'NOT met'}); 576i + passer-by "
          f"{res['hard_render_fps']:.0f} fps; no JPEG/noise "
          f"{res['render_fps_without_jpeg_noise']:.0f} fps; floor without a person "
          f"{res['floor_fps']:.0f} fps; IMU "
          f"{res['imu_samples_per_s'] / 1e3:.0f} k samples/s ({res['imu_realtime_factor']:.0f}x "
          "real time)", file=sys.stderr)
    return 0
