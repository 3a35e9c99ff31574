"""``kinefuse eval fusion SCENARIO... --json FILE --plots DIR``: the paper's Table I and Fig. 3.

On each scenario (a drivers/sim TOML file) it runs, in one pass over the rendered frames: ours
(the fused pipeline), LSST alone, IVT alone, MIL alone and the IMU-only projection (see
:mod:`edge.fusion.evaluate` for what each means and which frames count). It prints Table I (mean
+- sd pixel error per joint), the 3D joint error (mm) and elbow-angle error (deg) of ours and
IMU-only, and writes per-frame error plots like the paper's Fig. 3 (PNG, drawn with OpenCV).

Gate thresholds: the defaults of :class:`edge.fusion.gating.GateParams` (fractions of the
subject's projected shoulder width). They were chosen on the training scenario named in
:data:`TRAINING_SCENARIO` only; evaluate on the others.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.fusion.evaluate import BONES, METHODS, RunResult, nan_mean
from edge.types import JOINTS

#: The scenario the gate thresholds were chosen on (not to be used to judge them).
TRAINING_SCENARIO = "short_test"

#: Table I's column order in the paper.
PAPER_ORDER = ("right_hand", "right_elbow", "right_shoulder", "left_hand", "left_elbow",
               "left_shoulder")
LABELS = {"ours": "Ours", "lsst": "LSST", "ivt": "IVT", "mil": "MilTrack", "imu_only": "IMU-only"}
COLOURS = {"ours": (40, 40, 220), "lsst": (200, 120, 20), "ivt": (30, 160, 30),
           "mil": (160, 40, 160), "imu_only": (0, 150, 220)}


def _cell(entry: dict[str, float]) -> str:
    if not np.isfinite(entry["mean_px"]):
        return "n/a"
    return f"{entry['mean_px']:.1f} +- {entry['sd_px']:.1f}"


def format_table(name: str, table: dict[str, dict[str, dict[str, float]]]) -> str:
    """Table I as text (mean +- sd px)."""
    head = ["method"] + [j.replace("_", " ").title() for j in PAPER_ORDER]
    rows = [head]
    for m in METHODS:
        if m not in table:
            continue
        rows.append([LABELS[m]] + [_cell(table[m][j]) for j in PAPER_ORDER])
    w = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = [f"Table I ({name}): mean +- sd error (px) of tracked body parts"]
    for k, r in enumerate(rows):
        lines.append("  ".join(c.ljust(w[i]) for i, c in enumerate(r)))
        if k == 0:
            lines.append("  ".join("-" * x for x in w))
    return "\n".join(lines)


def format_3d(run: RunResult) -> str:
    lines = [f"3D joint error (mm) and elbow-angle error (deg), {run.name}:"]
    if not run.evaluated:
        return "\n".join(lines + [f"  n/a: {run.status()}"])
    for m in ("ours", "imu_only"):
        mm = run.errors_mm(m)
        el = run.elbow_errors_deg(m)
        per = "  ".join(f"{j}: {nan_mean(mm[:, i]):.0f}" for i, j in enumerate(JOINTS))
        lines.append(f"  {LABELS[m]:<9} mean {nan_mean(mm):.0f} mm ({per}); elbow "
                     f"L {nan_mean(el[:, 0]):.1f} R {nan_mean(el[:, 1]):.1f} deg")
    lines.append("segment direction error (deg; the limbs' orientation, without the root's and "
                 "the camera's error):")
    for m in ("ours", "imu_only"):
        bo = run.bone_errors_deg(m)
        per = "  ".join(f"{b}: {nan_mean(bo[:, i]):.1f}" for i, b in enumerate(BONES))
        lines.append(f"  {LABELS[m]:<9} {per}")
    echo = run.measurement_echo()
    if echo["all"]["n"] >= 2:
        a = echo["all"]
        lines.append(
            f"fused tracker answers (ours, {a['n']:.0f} part-frames): their error follows the "
            f"prediction's with slope {a['slope']:.2f} (1 = an echo of it, 0 = independent), "
            f"correlation {a['corr']:.2f}; median {a['tracker_px']:.1f} px from the truth "
            f"against the prediction's {a['prediction_px']:.1f}, nearer on "
            f"{100 * a['nearer']:.0f} %")
    return "\n".join(lines)


def plot_errors(run: RunResult, path: Path, joints: tuple[str, ...] = PAPER_ORDER) -> None:
    """Per-frame error (px) of every method, one panel per joint (paper Fig. 3 style)."""
    pw, ph, margin = 560, 230, 48
    cols = 2
    rows = (len(joints) + cols - 1) // cols
    img = np.full((rows * ph + 40 + 28, cols * pw, 3), 255, np.uint8)
    s = run.calibrated_from
    frames = np.arange(s, run.n_frames)
    title = (f"{run.name}: per-frame error (px) after camera calibration (frame {s})"
             if run.evaluated else f"{run.name}: camera never calibrated, no evaluated frames")
    cv2.putText(img, title,
                (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    err = {m: run.errors_px(m) for m in METHODS if m in run.px}
    for k, j in enumerate(joints):
        ox = (k % cols) * pw
        oy = 40 + (k // cols) * ph
        x0, x1 = ox + margin, ox + pw - 12
        y0, y1 = oy + 20, oy + ph - 28
        ji = JOINTS.index(j)
        allv = np.concatenate([e[:, ji][np.isfinite(e[:, ji])] for e in err.values()] + [[1.0]])
        ymax = float(np.percentile(allv, 98)) * 1.1 + 1.0
        cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
        cv2.putText(img, j.replace("_", " "), (x0 + 4, y0 - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (0, 0, 0), 1, cv2.LINE_AA)
        for frac in (0.0, 0.5, 1.0):
            y = int(y1 - frac * (y1 - y0))
            cv2.putText(img, f"{frac * ymax:.0f}", (ox + 4, y + 4), cv2.FONT_HERSHEY_SIMPLEX,
                        0.38, (80, 80, 80), 1, cv2.LINE_AA)
            if 0 < frac < 1:
                cv2.line(img, (x0, y), (x1, y), (225, 225, 225), 1)
        if frames.size > 1:
            cv2.putText(img, f"frame {frames[0]}", (x0, y1 + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.38,
                        (80, 80, 80), 1, cv2.LINE_AA)
            cv2.putText(img, f"{frames[-1]}", (x1 - 30, y1 + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.38,
                        (80, 80, 80), 1, cv2.LINE_AA)
        for m, e in err.items():
            v = e[:, ji]
            if frames.size < 2:
                continue
            xs = x0 + (frames - frames[0]) / max(frames[-1] - frames[0], 1) * (x1 - x0)
            ys = y1 - np.clip(v / ymax, 0, 1) * (y1 - y0)
            ok = np.isfinite(ys)
            pts = np.stack([xs[ok], ys[ok]], 1).astype(np.int32)
            if len(pts) > 1:
                cv2.polylines(img, [pts], False, COLOURS[m], 1, cv2.LINE_AA)
    # legend
    lx = 10
    ly = img.shape[0] - 8
    for m in err:
        cv2.line(img, (lx, ly - 4), (lx + 20, ly - 4), COLOURS[m], 2)
        cv2.putText(img, LABELS[m], (lx + 24, ly), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
        lx += 110
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def summarise(runs: list[RunResult]) -> dict[str, Any]:
    """The JSON document: per-scenario tables, summary means, and the extra 3D / gate figures."""
    scen: dict[str, Any] = {}
    extra: dict[str, Any] = {}
    sums: dict[str, list[float]] = {m: [] for m in METHODS}
    mms: dict[str, list[float]] = {"ours": [], "imu_only": []}
    for r in runs:
        t = r.table()
        scen[r.name] = t
        ex: dict[str, Any] = {"calibrated_from_frame": r.calibrated_from,
                              "frames": r.n_frames, "calibration": r.calibration,
                              "evaluated": r.evaluated, "status": r.status(),
                              "gate_accept_rate": {j: nan_mean(r.gate_accept[:, i])
                                                   for i, j in enumerate(JOINTS)},
                              "recovery": r.recovery}
        extra[r.name] = ex
        if not r.evaluated:
            continue  # a scenario without evaluated frames does not enter the summary
        for m in t:
            sums[m].append(nan_mean(np.array([t[m][j]["mean_px"] for j in JOINTS])))
        for m in ("ours", "imu_only"):
            mm = r.errors_mm(m)
            el = r.elbow_errors_deg(m)
            bo = r.bone_errors_deg(m)
            mms[m].append(nan_mean(mm))
            ex[m] = {"mean_mm": nan_mean(mm),
                     "joints_mm": {j: nan_mean(mm[:, i]) for i, j in enumerate(JOINTS)},
                     "elbow_deg": {"left": nan_mean(el[:, 0]), "right": nan_mean(el[:, 1])},
                     "segment_direction_deg": {b: nan_mean(bo[:, i])
                                               for i, b in enumerate(BONES)}}
        ex["ours"]["measurement_echo"] = r.measurement_echo()
    summary: dict[str, Any] = {}
    for m in METHODS:
        if sums[m]:
            summary[m] = {"mean_px": nan_mean(np.array(sums[m]))}
            if m in mms and mms[m]:
                summary[m]["mean_mm"] = nan_mean(np.array(mms[m]))
    doc = {"scenarios": scen, "summary": summary, "details": extra,
           "training_scenario": TRAINING_SCENARIO,
           "scenarios_in_summary": [r.name for r in runs if r.evaluated]}
    return dict(_finite_or_null(doc))


def _finite_or_null(o: Any) -> Any:
    """NaN/inf floats as None (JSON null): strict JSON has no NaN, and null says 'no value'."""
    if isinstance(o, dict):
        return {k: _finite_or_null(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite_or_null(v) for v in o]
    if isinstance(o, (float, np.floating)) and not np.isfinite(o):
        return None
    return o


def check_targets(runs: list[RunResult]) -> list[str]:
    """Where ours is not below every other method (per joint per scenario)."""
    out = []
    for r in runs:
        if not r.evaluated:
            out.append(f"{r.name}: {r.status()}")
            continue
        t = r.table()
        for j in JOINTS:
            for m in ("lsst", "ivt", "mil", "imu_only"):
                if m in t and not t["ours"][j]["mean_px"] < t[m][j]["mean_px"]:
                    out.append(f"{r.name}: {j}: ours {t['ours'][j]['mean_px']:.1f} px >= "
                               f"{m} {t[m][j]['mean_px']:.1f} px")
    return out


def run_rig_scenario(path: str, seed: int | None, stop: int | None, quiet: bool,
                     on_result: Any = None, intrinsics: tuple[Any, Any] | str | None = None,
                     body: bool = False, mag_calibration: bool = False,
                     imu_only_trackers: str = "own",
                     hfov_deg: float | str | None = None) -> RunResult:
    """One scenario, every method. ``intrinsics``: (K, dist) known intrinsics for ours' camera,
    or "rig" for the simulated camera's own K and distortion (standing in for an installer's
    checkerboard calibration; the extrinsics are still self-calibrated). ``body``: the IMU stage
    is BodyOrientation (elbow constraint) instead of five independent filters (ours and
    IMU-only both). ``mag_calibration``: the nodes' magnetometers corrected by the rig's hard and
    soft iron (standing in for an installation calibration). ``imu_only_trackers``: "own" (the
    IMU-only baseline runs as a second pipeline with its own trackers) or "shared" (it takes
    ours' gated parts), see :func:`edge.fusion.evaluate.run`. ``hfov_deg``: the lens's
    horizontal field of view (deg) as the self-calibration's focal prior (the service's
    ``camera.hfov_deg``), or "rig" for the simulated lens's own (a datasheet standing in)."""
    from dataclasses import replace

    from drivers.sim.rig import Rig
    from edge.fusion import evaluate as ev
    from edge.vision import single_thread

    single_thread()
    rig = Rig.from_scenario(path, seed=seed)
    name = rig.scenario.name if hasattr(rig.scenario, "name") else Path(path).stem
    inp = ev.scenario_inputs(rig, stop, body=body, mag_calibration=mag_calibration)

    def progress(k: int, n: int) -> None:
        if not quiet and (k % 25 == 0 or k == n - 1):
            print(f"\r{name}: frame {k + 1}/{n}", end="", file=sys.stderr, flush=True)

    k = d = None
    if intrinsics == "rig":
        k, d = np.asarray(rig.camera.K, dtype=np.float64), np.asarray(rig.camera.dist, np.float64)
    elif isinstance(intrinsics, tuple):
        k, d = (np.asarray(v, dtype=np.float64) for v in intrinsics)
    params = None
    if hfov_deg is not None:
        from edge.pipeline import PipelineParams

        hf = float(np.degrees(2.0 * np.arctan(0.5 * rig.camera.width / rig.camera.K[0, 0]))
                   ) if hfov_deg == "rig" else float(hfov_deg)
        base = PipelineParams()
        params = replace(base, dlt=replace(base.dlt, prior=replace(base.dlt.prior, hfov_deg=hf)))
    res = ev.run(name, ev.rig_frames(rig, inp["q"], inp["n"]), rig.subject, inp["truth_px"],
                 inp["truth_3d"], inp["visible"], params=params, progress=progress,
                 on_result=on_result, K=k, dist=d, imu_only_trackers=imu_only_trackers)
    if not quiet:
        print(file=sys.stderr)
    return res


def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse eval fusion", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenarios", nargs="+", help="scenario TOML files (drivers/sim/scenarios)")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    p.add_argument("--plots", type=Path, default=None, help="write Fig. 3-style PNGs here")
    p.add_argument("--seed", type=int, default=None, help="override the scenarios' seeds")
    p.add_argument("--frames", type=int, default=None, help="only the first N frames")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--body-orientation", action="store_true",
                   help="IMU stage: BodyOrientation (the elbow as a 2-DOF joint) instead of five "
                        "independent orientation filters, for ours and IMU-only")
    p.add_argument("--rig-mag-calibration", action="store_true",
                   help="correct each node's magnetometer by the rig's hidden hard and soft iron, "
                        "standing in for an installation figure-of-eight calibration (ours and "
                        "IMU-only)")
    p.add_argument("--imu-only-trackers", choices=("own", "shared"), default="own",
                   help="own (default): the IMU-only baseline is the same pipeline with the "
                        "orientation correction off, with its own six trackers searching around "
                        "its own prediction; shared: its root filter takes ours' gated parts "
                        "(tracked around ours' corrected prediction, as until session 5)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--intrinsics", type=Path, default=None,
                   help="known camera intrinsics (JSON written by `kinefuse calibrate camera`): "
                        "ours solves only the camera pose (PnP with a free root)")
    g.add_argument("--rig-intrinsics", action="store_true",
                   help="give ours the simulated camera's true K and distortion, standing in for "
                        "an installer's checkerboard calibration (the pose is still found from "
                        "the tracked joints; no true extrinsics, no truth 2D after frame 0)")
    h = p.add_mutually_exclusive_group()
    h.add_argument("--hfov", type=float, default=None, metavar="DEG",
                   help="the lens's horizontal field of view (its datasheet's, 30-120 deg) as a "
                        "soft prior on the self-calibrated focal length, as the service's "
                        "camera.hfov_deg (ours and IMU-only)")
    h.add_argument("--rig-hfov", action="store_true",
                   help="the same with the simulated lens's own field of view (a datasheet "
                        "standing in)")
    args = p.parse_args(argv)
    if args.hfov is not None and not 30.0 <= args.hfov <= 120.0:
        print(f"kinefuse eval fusion: --hfov {args.hfov:g}: the lens's horizontal field of view "
              "must be 30-120 deg (the self-calibration's bounds)", file=sys.stderr)
        return 2
    hfov: float | str | None = "rig" if args.rig_hfov else args.hfov
    intr: tuple[Any, Any] | str | None = None
    if args.rig_intrinsics:
        intr = "rig"
    elif args.intrinsics is not None:
        from edge.commands.calibrate import Intrinsics

        try:
            ci = Intrinsics.from_json(args.intrinsics.read_text())
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"kinefuse eval fusion: cannot read intrinsics {args.intrinsics}: {exc}",
                  file=sys.stderr)
            return 2
        intr = (ci.K, ci.dist)
    runs = []
    for sc in args.scenarios:
        if not Path(sc).is_file():
            print(f"kinefuse eval fusion: no such scenario file: {sc}", file=sys.stderr)
            return 2
        try:
            r = run_rig_scenario(sc, args.seed, args.frames, args.quiet, intrinsics=intr,
                                 body=args.body_orientation,
                                 mag_calibration=args.rig_mag_calibration,
                                 imu_only_trackers=args.imu_only_trackers, hfov_deg=hfov)
        except Exception as exc:  # the scenario layer's own errors carry the reason
            if type(exc).__name__ in ("ScenarioError", "CameraModelError", "PipelineError"):
                print(f"kinefuse eval fusion: {sc}: {exc}", file=sys.stderr)
                return 1
            raise
        runs.append(r)
        print(format_table(r.name, r.table()))
        print(format_3d(r))
        cal = r.calibration
        print(f"camera: {cal.get('method', 'not calibrated')} from {cal.get('frames', '?')} "
              f"frames, reprojection RMS {cal.get('rms_px', float('nan')):.2f} px; {r.status()}; "
              f"fusion {r.fusion_s / max(1, r.n_frames) * 1e3:.1f} ms/frame")
        if r.recovery:
            print("recovery: " + "; ".join(
                f"{'IMU-only' if m == 'imu_only' else 'ours'} {v['checks']} silhouette "
                f"checks in lock-outs ({v['reacquired']} moved the root), "
                f"{v['off_body_refused']} gate-accepted parts refused off the subject's colours"
                for m, v in r.recovery.items()))
        if intr == "rig":
            print("note: ours used the rig camera's true intrinsics (K, distortion), standing in "
                  "for a checkerboard calibration; its pose was self-calibrated")
        elif intr is not None:
            print(f"note: ours used the intrinsics from {args.intrinsics}")
        if r.name == TRAINING_SCENARIO:
            print(f"note: {r.name} is the training scenario the gate thresholds were chosen on")
        print()
        if args.plots is not None:
            out = args.plots / f"{r.name}_errors.png"
            plot_errors(r, out)
            print(f"plot: {out}")
    doc = summarise(runs)
    misses = check_targets(runs)
    doc["target_misses"] = misses
    doc["imu_only_trackers"] = args.imu_only_trackers
    if args.imu_only_trackers == "own":
        print("IMU-only: the same pipeline without the orientation correction, with its own "
              "trackers (--imu-only-trackers own)")
    else:
        print("IMU-only: a root-only filter fed ours' gated parts (--imu-only-trackers shared)")
    print("summary (mean px over joints and scenarios; mm for ours/imu-only):")
    if not doc["summary"]:
        print("  n/a: no scenario had evaluated frames")
    for m, v in doc["summary"].items():
        mm = f", {_num(v['mean_mm'], 0)} mm" if "mean_mm" in v else ""
        print(f"  {LABELS[m]:<9} {_num(v['mean_px'], 1)} px{mm}")
    if misses:
        print(f"ours is not the lowest in {len(misses)} joint/method pairs:")
        for s in misses:
            print(f"  {s}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=2, default=_jsonable))
        print(f"json: {args.json}")
    return 0


def _num(v: float | None, digits: int) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


__all__ = ["main", "format_table", "plot_errors", "summarise"]
