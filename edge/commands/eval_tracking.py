"""``kinefuse eval tracking``: our IVT, LSST and OpenCV MIL on real video, beside published peers.

Every tracker runs on every sequence folder under ``--data`` (formats: edge/vision/sequences.py),
initialised from the first ground-truth box, with ONE parameter set for all sequences. Scores:
mean centre error (px) over the frames with ground truth and the success rate at IoU 0.5; the
published peers found in each folder (``peer_results/``) are scored with the same code. Particle
trackers run ``--seeds`` times (seeds 0..N-1) and report the mean over seeds (the spread is in
the JSON); fps is the median over runs of tracker time only (decoding excluded), one thread.

JSON: ``{"sequences": {SEQ: {TRACKER: {"center_error_px", "success_iou50", "fps", ...}}},
"trackers": {...parameters...}, "checks": {...}}``; peers carry ``"published": true`` and
``"fps": null`` unless their file states one (OTB files do); a peer whose name is one of ours
(Occlusion1's ``mil``, the authors' MILTrack run) is listed as ``NAME_published``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from edge.vision import MilTracker, Tracker, ivt, lsst, single_thread
from edge.vision.sequences import (
    Score,
    Sequence,
    SequenceError,
    find_sequences,
    load_sequence,
    score,
)

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "tracking"

#: name -> factory(seed). ``ivt600`` is IVT with the original paper's 600 particles.
TRACKERS: dict[str, Callable[[int], Tracker]] = {
    "ivt": lambda seed: ivt(n_particles=300, seed=seed),
    "ivt600": lambda seed: ivt(n_particles=600, seed=seed),
    "lsst": lambda seed: lsst(n_particles=300, seed=seed),
    "mil": lambda seed: MilTracker(seed=seed),
}

#: Published IVT centre error on Occlusion1 (the LSST authors' group's run, README of the data).
PUBLISHED_IVT_OCCLUSION1_PX = 9.2
OCCLUSION_SEQUENCES = ("Occlusion1", "Couple", "Crossing", "Occlusion2", "Caviar1", "Caviar2")


def run_tracker(tracker: Tracker, seq: Sequence, frames: list[np.ndarray]
                ) -> tuple[dict[int, tuple[float, float, float, float]], float]:
    """Run one tracker over the sequence from its first ground-truth frame; (boxes, fps)."""
    f0 = seq.first_frame
    tracker.init(frames[f0 - 1], seq.first_box)
    boxes = {f0: seq.first_box}
    t0 = time.perf_counter()
    for f in range(f0 + 1, len(frames) + 1):
        boxes[f] = tracker.update(frames[f - 1]).box
    dt = time.perf_counter() - t0
    return boxes, (len(frames) - f0) / dt if dt > 0 else float("nan")


def evaluate_sequence(seq: Sequence, names: list[str], seeds: int,
                      log: Callable[[str], None],
                      trackers: dict[str, Callable[[int], Tracker]] | None = None,
                      plot: dict[str, dict[str, dict[int, float]]] | None = None
                      ) -> dict[str, dict[str, object]]:
    """Run and score ``names`` (``seeds`` runs each) and score the published peers; with
    ``plot``, store the per-frame centre errors (first seed) there under the sequence name."""
    trackers = trackers if trackers is not None else TRACKERS
    frames = []
    for p in seq.images:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise SequenceError(f"{p}: cannot be decoded")
        frames.append(img)
    out: dict[str, dict[str, object]] = {}
    curves: dict[str, dict[int, float]] = {}
    for name in names:
        scores: list[Score] = []
        fps: list[float] = []
        for seed in range(seeds):
            boxes, rate = run_tracker(trackers[name](seed), seq, frames)
            scores.append(score(boxes, seq.gt))
            fps.append(rate)
        errs = [s.center_error_px for s in scores]
        curves[name] = scores[0].errors
        out[name] = {
            "center_error_px": float(np.mean(errs)),
            "success_iou50": float(np.mean([s.success_iou50 for s in scores])),
            "fps": float(statistics.median(fps)),
            "center_error_px_per_seed": errs,
            "frames_scored": scores[0].frames,
        }
        log(f"  {seq.name:<16} {name:<8} {np.mean(errs):7.1f} px  "
            f"(seeds {', '.join(f'{e:.1f}' for e in errs)})  {statistics.median(fps):6.0f} fps")
    for peer in seq.peers:
        try:
            s = score(peer.boxes, seq.gt)
        except SequenceError as exc:
            log(f"  {seq.name}: peer {peer.name} skipped: {exc}")
            continue
        # A published file may carry one of our names (Occlusion1's MILTrack is "mil").
        key = peer.name if peer.name not in names and peer.name not in out \
            else f"{peer.name}_published"
        out[key] = {"center_error_px": s.center_error_px,
                    "success_iou50": s.success_iou50, "fps": peer.fps,
                    "frames_scored": s.frames, "published": True}
        curves[key] = s.errors
    if plot is not None:
        plot[seq.name] = curves
    return out


COLOURS = [(40, 40, 230), (40, 170, 40), (230, 120, 30), (20, 20, 20), (180, 60, 180),
           (30, 170, 200), (120, 120, 120), (90, 60, 20), (200, 200, 40), (60, 120, 250),
           (150, 200, 120)]


def draw_plot(curves: dict[str, dict[str, dict[int, float]]], ours: list[str],
              cap_px: float = 100.0) -> np.ndarray:
    """One panel per sequence: centre error (px, clipped at ``cap_px``) against frame number,
    our trackers thick, published peers thin. Drawn with OpenCV (no plotting library)."""
    w, h, ml, mb, mt = 1000, 240, 60, 30, 24
    panels = []
    for seq, per in curves.items():
        img = np.full((h, w, 3), 255, np.uint8)
        last = max((max(c) for c in per.values() if c), default=1)
        cv2.putText(img, f"{seq}: centre error (px) vs frame (ours: seed 0)", (ml, 17),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        x0, x1, y0, y1 = ml, w - 170, h - mb, mt
        cv2.rectangle(img, (x0, y1), (x1, y0), (0, 0, 0), 1)
        for v in (0, 25, 50, 75, 100):
            y = int(y0 - (y0 - y1) * v / cap_px)
            cv2.line(img, (x0, y), (x1, y), (225, 225, 225), 1)
            cv2.putText(img, str(v), (x0 - 30, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, f"frame 1..{last}", (x0, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1, cv2.LINE_AA)
        for i, (name, c) in enumerate(per.items()):
            if not c:
                continue
            col = COLOURS[i % len(COLOURS)]
            fr = sorted(c)
            pts = np.array([[x0 + (x1 - x0) * (f - 1) / max(last - 1, 1),
                             y0 - (y0 - y1) * min(c[f], cap_px) / cap_px] for f in fr], np.int32)
            cv2.polylines(img, [pts], False, col, 2 if name in ours else 1, cv2.LINE_AA)
            mean = float(np.mean(list(c.values())))
            cv2.putText(img, f"{name} {mean:.1f}", (x1 + 10, y1 + 14 + 15 * i),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 2 if name in ours else 1,
                        cv2.LINE_AA)
        panels.append(img)
    return np.vstack(panels) if panels else np.full((10, w, 3), 255, np.uint8)


def _with_overrides(sets: list[str]) -> dict[str, Callable[[int], Tracker]]:
    """TRACKERS with ``name.param=value`` overrides applied (ValueError names a bad one)."""
    over: dict[str, dict[str, float]] = {}
    for item in sets:
        key, sep, val = item.partition("=")
        name, dot, param = key.partition(".")
        if not sep or not dot or name not in ("ivt", "ivt600", "lsst"):
            raise ValueError(f"{item!r} is not TRACKER.PARAM=VALUE with TRACKER ivt/ivt600/lsst")
        over.setdefault(name, {})[param] = float(val)
    out = dict(TRACKERS)
    for name, kw in over.items():
        out[name] = _factory(name, kw)
        try:
            out[name](0)
        except TypeError as exc:
            raise ValueError(f"{name}: {exc}") from exc
    return out


def _factory(name: str, kw: dict[str, float]) -> Callable[[int], Tracker]:
    ints = {"n_particles", "template", "max_basis", "batch_size"}
    args: dict[str, object] = {k: int(v) if k in ints else v for k, v in kw.items()}
    args.setdefault("n_particles", 600 if name == "ivt600" else 300)
    make = lsst if name == "lsst" else ivt

    def build(seed: int) -> Tracker:
        return make(seed=seed, **args)  # type: ignore[arg-type]

    return build


def _describe(tracker: Tracker) -> dict[str, object]:
    from dataclasses import asdict, is_dataclass

    d: dict[str, object] = {"class": type(tracker).__name__}
    for attr in ("params", "lsst"):
        v = getattr(tracker, attr, None)
        if v is not None and is_dataclass(v):
            d[attr] = asdict(v)  # type: ignore[arg-type]
    return d


def checks(results: dict[str, dict[str, dict[str, object]]]) -> dict[str, object]:
    """The issue's accuracy targets, where the sequences are present."""
    out: dict[str, object] = {}
    occ = results.get("Occlusion1", {})
    if "ivt" in occ:
        e = float(occ["ivt"]["center_error_px"])  # type: ignore[arg-type]
        out["ivt_occlusion1_px"] = e
        out["ivt_occlusion1_within_25pct_of_9.2"] = \
            abs(e - PUBLISHED_IVT_OCCLUSION1_PX) <= 0.25 * PUBLISHED_IVT_OCCLUSION1_PX
    if "ivt600" in occ:
        e = float(occ["ivt600"]["center_error_px"])  # type: ignore[arg-type]
        out["ivt600_occlusion1_within_25pct_of_9.2"] = \
            abs(e - PUBLISHED_IVT_OCCLUSION1_PX) <= 0.25 * PUBLISHED_IVT_OCCLUSION1_PX
    beats = {}
    for seq, res in results.items():
        if seq in OCCLUSION_SEQUENCES and all(k in res for k in ("lsst", "ivt", "mil")):
            errs = {k: float(res[k]["center_error_px"])  # type: ignore[arg-type]
                    for k in ("lsst", "ivt", "mil")}
            beats[seq] = errs["lsst"] < errs["ivt"] and errs["lsst"] < errs["mil"]
    if beats:
        out["lsst_beats_ivt_and_mil"] = beats
    return out


def table(results: dict[str, dict[str, dict[str, object]]], ours: list[str]) -> str:
    lines = []
    for seq, res in results.items():
        lines.append(f"{seq}")
        lines.append(f"  {'tracker':<14} {'centre err px':>13} {'success@0.5':>12} {'fps':>7}")
        def key(kv: tuple[str, dict[str, object]]) -> tuple[bool, float]:
            return (kv[0] not in ours, float(kv[1]["center_error_px"]))  # type: ignore[arg-type]

        for name, r in sorted(res.items(), key=key):
            fps = r.get("fps")
            tag = "" if name in ours else "  (published)"
            err = float(r["center_error_px"])  # type: ignore[arg-type]
            succ = float(r["success_iou50"])  # type: ignore[arg-type]
            fps_s = "-" if fps is None else f"{float(fps):.0f}"  # type: ignore[arg-type]
            lines.append(f"  {name:<14} {err:13.1f} {succ:12.2f} {fps_s:>7}{tag}")
    return "\n".join(lines)


def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse eval tracking", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=DEFAULT_DATA,
                   help="folder of sequence folders (default: ../shared/data/tracking)")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    p.add_argument("--trackers", default=",".join(TRACKERS),
                   help=f"comma-separated subset of {', '.join(TRACKERS)}")
    p.add_argument("--seeds", type=int, default=3, help="runs per tracker (seeds 0..N-1)")
    p.add_argument("--sequences", default=None, help="comma-separated subset of folder names")
    p.add_argument("--png", type=Path, default=None,
                   help="also draw centre error against frame, one panel per sequence")
    p.add_argument("--set", action="append", default=[], metavar="TRACKER.PARAM=VALUE",
                   help="override one parameter of ivt/ivt600/lsst for every sequence (a "
                        "parameter study; e.g. --set lsst.forget=0.99 --set lsst.lam=0.05)")
    args = p.parse_args(argv)
    try:
        trackers = _with_overrides(args.set)
    except ValueError as exc:
        print(f"--set: {exc}", file=sys.stderr)
        return 2
    names = [n.strip() for n in args.trackers.split(",") if n.strip()]
    unknown = [n for n in names if n not in trackers]
    if unknown:
        print(f"unknown tracker(s) {', '.join(unknown)}; known: {', '.join(TRACKERS)}",
              file=sys.stderr)
        return 2
    if args.seeds < 1:
        print("--seeds must be >= 1", file=sys.stderr)
        return 2
    if not args.data.is_dir():
        print(f"no such folder: {args.data}", file=sys.stderr)
        return 2
    folders = find_sequences(args.data)
    if args.sequences:
        want = {s.strip() for s in args.sequences.split(",")}
        folders = [f for f in folders if f.name in want]
    if not folders:
        print(f"{args.data}: no sequence folders (img/ + groundtruth.txt or "
              f"groundtruth_rect.txt)", file=sys.stderr)
        return 2
    single_thread()
    results: dict[str, dict[str, dict[str, object]]] = {}
    curves: dict[str, dict[str, dict[int, float]]] = {}
    for folder in folders:
        try:
            seq = load_sequence(folder)
        except SequenceError as exc:
            print(f"skipping {folder.name}: {exc}", file=sys.stderr)
            continue
        print(f"{seq.name}: {len(seq.images)} frames, ground truth on {len(seq.gt)}, "
              f"{len(seq.peers)} published peers", file=sys.stderr, flush=True)
        results[seq.name] = evaluate_sequence(
            seq, names, args.seeds, lambda s: print(s, file=sys.stderr, flush=True), trackers,
            curves)
    print(table(results, names))
    chk = checks(results)
    for k, v in chk.items():
        print(f"{k}: {v}")
    if args.png:
        args.png.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(args.png), draw_plot(curves, names))
    if args.json:
        params = {n: _describe(trackers[n](0)) for n in names}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"sequences": results, "trackers": params,
                                         "seeds": args.seeds, "checks": chk}, indent=2))
    return 0
