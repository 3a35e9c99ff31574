"""``kinefuse bench orientation``: CPU cost of our orientation filter per IMU sample, against VQF.

Measured in the same run on the same data (a BROAD trial if ../shared/data is present, else a
synthetic 9-axis recording): ours through the pure step function (what the service calls per
sample), ours through ``OrientationFilter.update`` (with its numpy in/out), the five-node
``BodyOrientation.update_imu`` per node sample (with and without the elbow constraint), VQF's
compiled batch update, and VQF called per sample from Python. It also times a numpy version of
just the prediction step batched over five IMUs, to show whether batching the five nodes in numpy
pays.
Medians of several repeats of process CPU time; the machine is shared, so ratios matter more
than absolute numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from edge.orientation import FilterParams, OrientationFilter, initial_state, step
from edge.orientation.body import BodyOrientation
from edge.types import SEGMENTS, ImuSample

TARGET_US = 30.0


def _data(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, str]:
    path = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "broad" / \
        "07_undisturbed_fast_rotation_B.hdf5"
    if path.exists():
        from edge.orientation.metrics import load_broad

        t = load_broad(path)
        k = min(n, t.gyr.shape[0])
        return t.gyr[:k], t.acc[:k], t.mag[:k], t.rate_hz, f"BROAD {path.name} [:{k}]"
    rng = np.random.default_rng(0)
    ts = np.arange(n) / 225.0
    gyr = np.stack([np.sin(ts), np.cos(0.7 * ts), 0.3 * np.sin(0.3 * ts)], 1)
    gyr = gyr + rng.normal(0.0, 0.01, gyr.shape)
    acc = np.tile([0.0, 0.0, 9.81], (n, 1)) + rng.normal(0.0, 0.2, (n, 3))
    mag = np.tile([0.0, 20.0, -40.0], (n, 1)) + rng.normal(0.0, 0.5, (n, 3))
    return gyr, acc, mag, 225.0, "synthetic"


def _body_samples(gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray,
                  dt: float) -> list[tuple[str, ImuSample]]:
    """The recording as five nodes' interleaved :class:`ImuSample` streams (the same motion on
    every node: only the cost is measured)."""
    out = []
    step_ns = int(round(dt * 1e9))
    for i in range(gyr.shape[0]):
        for k, seg in enumerate(SEGMENTS):
            t = i * step_ns + k * (step_ns // len(SEGMENTS))
            out.append((seg, ImuSample(seg, i, 0, t, t, (0, 0, 0), (0, 0, 0), (0, 0, 0),
                                       acc[i], gyr[i], mag[i])))
    return out


def _time(fn, repeats: int) -> float:  # type: ignore[no-untyped-def]
    """Median CPU time (process time: the shared machine's waiting time is not ours) in s."""
    vals = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        vals.append(time.process_time() - t0)
    return statistics.median(vals)


def _numpy_predict_batched(gyr5: np.ndarray, dt: float, n: int) -> None:
    """Just the prediction (quaternion + 6x6 covariance) for five filters at once in numpy."""
    q = np.tile([1.0, 0.0, 0.0, 0.0], (5, 1))
    P = np.tile(np.eye(6) * 1e-3, (5, 1, 1))
    Q = np.diag([1e-4, 1e-4, 1e-4, 1e-8, 1e-8, 1e-8]) * dt
    F = np.tile(np.eye(6), (5, 1, 1))
    for i in range(n):
        w = gyr5[i]
        th = np.linalg.norm(w, axis=1, keepdims=True) * dt
        half = 0.5 * th
        k = np.where(th > 1e-12, np.sin(half) / np.maximum(th, 1e-300) * dt, 0.5 * dt)
        dq = np.concatenate([np.cos(half), w * k], axis=1)
        w1, x1, y1, z1 = q.T
        w2, x2, y2, z2 = dq.T
        q = np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2],
                     axis=1)
        F[:, 0:3, 3:6] = -dt * np.eye(3)
        P = F @ P @ F.transpose(0, 2, 1) + Q


def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse bench orientation", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--quick", action="store_true", help="short run (a few seconds)")
    args = p.parse_args(argv)
    n = 3000 if args.quick else 20000
    repeats = 3 if args.quick else 5
    gyr, acc, mag, rate, source = _data(n)
    n = gyr.shape[0]
    dt = 1.0 / rate
    params = FilterParams()
    gl, al, ml = gyr.tolist(), acc.tolist(), [tuple(m) for m in mag.tolist()]

    def ours_step() -> None:
        st = initial_state()
        for i in range(n):
            g = gl[i]
            a = al[i]
            st = step(params, st, g[0], g[1], g[2], a[0], a[1], a[2], ml[i], dt)

    nan = float("nan")

    def ours_predict_only() -> None:
        st = step(params, initial_state(), 0.0, 0.0, 0.0, 0.0, 0.0, 9.81, None, dt)
        for i in range(n):
            g = gl[i]
            st = step(params, st, g[0], g[1], g[2], nan, nan, nan, None, dt)

    def ours_update() -> None:
        f = OrientationFilter(params)
        for i in range(n):
            f.update(gyr[i], acc[i], mag[i], dt)

    body_samples = _body_samples(gyr, acc, mag, dt)

    def body(constrain: bool) -> None:
        b = BodyOrientation(params, constrain=constrain)
        for seg, smp in body_samples:
            b.update_imu(seg, smp)

    results: dict[str, float] = {}
    results["ours_step"] = _time(ours_step, repeats) / n * 1e6
    nb_body = len(body_samples)
    results["body_update_imu_constrained"] = (
        _time(lambda: body(True), max(1, repeats - 2)) / nb_body * 1e6)
    results["body_update_imu_unconstrained"] = (
        _time(lambda: body(False), max(1, repeats - 2)) / nb_body * 1e6)
    results["ours_update"] = _time(ours_update, max(1, repeats - 2)) / n * 1e6
    results["ours_predict_only"] = _time(ours_predict_only, max(1, repeats - 2)) / n * 1e6
    try:
        from vqf import VQF
    except ImportError:
        print("vqf is not installed (pip install -e '.[bench]'); timing ours only", file=sys.stderr)
        VQF = None  # noqa: N806
    if VQF is not None:
        g_c = np.ascontiguousarray(gyr)
        a_c = np.ascontiguousarray(acc)
        m_c = np.ascontiguousarray(mag)

        def vqf_batch() -> None:
            VQF(dt).updateBatch(g_c, a_c, m_c)

        def vqf_python() -> None:
            f = VQF(dt)
            for i in range(n):
                f.update(g_c[i], a_c[i], m_c[i])
                f.getQuat9D()

        results["vqf_batch"] = _time(vqf_batch, repeats) / n * 1e6
        results["vqf_python_loop"] = _time(vqf_python, max(1, repeats - 2)) / n * 1e6
    gyr5 = np.repeat(gyr[:, None, :], 5, axis=1)
    nb = min(n, 2000)
    results["numpy_batched5_predict_only_per_imu"] = (
        _time(lambda: _numpy_predict_batched(gyr5, dt, nb), max(1, repeats - 2)) / (nb * 5) * 1e6)

    out = {
        "source": source,
        "samples": n,
        "rate_hz": rate,
        "us_per_sample": {"ours": results["ours_step"],
                          "vqf": results.get("vqf_batch", math.nan)},
        "detail_us_per_sample": results,
        "ratio_ours_to_vqf_batch": results["ours_step"] / results.get("vqf_batch", math.nan),
        "ratio_ours_to_vqf_python_loop": results["ours_step"] / results.get("vqf_python_loop",
                                                                          math.nan),
        # BodyOrientation.update_imu per node sample (five nodes interleaved, elbow constraint
        # on as the service runs it): the filter step, the constraint and the segment output
        "body_us_per_sample": {"ours": results["body_update_imu_constrained"],
                               "ours_unconstrained": results["body_update_imu_unconstrained"],
                               "vqf": results.get("vqf_batch", math.nan),
                               "vqf_python_loop": results.get("vqf_python_loop", math.nan)},
        "body_five_nodes_225hz_core_fraction":
            results["body_update_imu_constrained"] * 5 * 225 * 1e-6,
        "target_us": TARGET_US,
        "target_met": results["ours_step"] <= TARGET_US,
        "five_nodes_225hz_core_fraction": results["ours_step"] * 5 * 225 * 1e-6,
        # batching the five nodes in numpy pays only if its prediction alone beats ours
        "numpy_batch_pays": results["numpy_batched5_predict_only_per_imu"]
        < results["ours_predict_only"],
    }
    print(f"orientation bench on {source}, {n} samples:")
    for k, v in results.items():
        print(f"  {k:<40} {v:8.2f} us/sample")
    print(f"  numpy batching of five nodes pays: {out['numpy_batch_pays']} (its prediction alone "
          f"vs our scalar prediction)")
    print(f"  ours vs target {TARGET_US:.0f} us: {'met' if out['target_met'] else 'NOT met'}; "
          f"five nodes at 225 Hz use {100 * out['five_nodes_225hz_core_fraction']:.1f} % of a core")
    print(f"  BodyOrientation.update_imu (elbow constraint): five nodes at 225 Hz use "
          f"{100 * out['body_five_nodes_225hz_core_fraction']:.1f} % of a core")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2))
    return 0
