"""``kinefuse eval orientation``: our orientation filter against VQF, Madgwick, Mahony and imufusion
on BROAD-format trials (Laidig et al., "BROAD - A Benchmark for Robust Inertial Orientation
Estimation", Data 6(7):72, 2021, CC BY 4.0), with the benchmark's official metric.

One parameter set for every trial (the defaults of ``edge.orientation.FilterParams``); nothing is
tuned per trial. The peers run with their published parameters in the same process.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

FILTERS: tuple[str, ...] = ("ours", "vqf", "madgwick", "mahony", "imufusion")
#: Printed groups; "magnet" is stationary plus attached magnet.
GROUPS: tuple[str, ...] = ("all_trials", "undisturbed", "disturbed", "rotation", "translation",
                           "combined", "tapping", "vibration", "magnet")
_KEYWORDS = {
    "undisturbed": "undisturbed", "rotation": "rotation", "translation": "translation",
    "combined": "combined", "tapping": "tapping", "vibration": "vibration",
    "stationary_magnet": "stationary_magnet", "attached_magnet": "attached_magnet",
    "office": "office_environment", "mixed": "mixed",
}


def trial_groups(name: str, table: dict[str, Any]) -> list[str]:
    """The BROAD groups of a trial: from trials.json, else guessed from the name's keywords."""
    if name in table:
        groups = list(table[name].get("groups", []))
    else:
        groups = ["all_trials"] + [g for k, g in _KEYWORDS.items() if k in name]
        if "undisturbed" not in groups and "disturbed" in name:
            groups.append("disturbed")
    if "stationary_magnet" in groups or "attached_magnet" in groups:
        groups.append("magnet")
    return groups


def _error_series(q: np.ndarray, t: Any, step: int) -> np.ndarray:
    from edge.orientation.metrics import error_angles

    total, _, _ = error_angles(q[::step], t.opt_quat[::step])
    return np.degrees(total)


def _evaluate_trial(path: str) -> tuple[str, dict[str, dict[str, float]], dict[str, float]]:
    name, res, secs, _ = _evaluate_trial_series(path)
    return name, res, secs


def _evaluate_trial_series(path: str) -> tuple[str, dict[str, dict[str, float]], dict[str, float],
                                                dict[str, np.ndarray]]:
    from edge.orientation import FilterParams, OrientationFilter
    from edge.orientation.metrics import broad_rmse, load_broad
    from edge.orientation.peers import PEERS

    t = load_broad(Path(path))
    res: dict[str, dict[str, float]] = {}
    secs: dict[str, float] = {}
    t0 = time.perf_counter()
    q = OrientationFilter(FilterParams()).run(t.gyr, t.acc, t.mag, t.rate_hz)
    secs["ours"] = time.perf_counter() - t0
    res["ours"] = broad_rmse(q, t.opt_quat, t.movement).as_dict()
    step = max(1, int(round(t.rate_hz / 10.0)))  # 10 Hz error series for the plots
    series = {"ours": _error_series(q, t, step),
              "movement": t.movement[::step].astype(float), "rate": np.array([t.rate_hz / step])}
    for name, fn in PEERS.items():
        t0 = time.perf_counter()
        q = fn(t.gyr, t.acc, t.mag, t.rate_hz)
        secs[name] = time.perf_counter() - t0
        res[name] = broad_rmse(q, t.opt_quat, t.movement).as_dict()
        series[name] = _error_series(q, t, step)
    return t.name, res, secs, series


_COLOURS = {"ours": (40, 40, 220), "vqf": (200, 120, 0), "madgwick": (0, 160, 0),
            "mahony": (160, 0, 160), "imufusion": (0, 150, 200)}


def plot_trial(name: str, series: dict[str, np.ndarray], path: Path) -> None:
    """Total error (deg) over time of every filter, movement phase shaded, as a PNG (OpenCV)."""
    import cv2

    w, h, m = 1200, 420, 50
    img = np.full((h, w, 3), 255, np.uint8)
    n = len(series["ours"])
    rate = float(series["rate"][0])
    ymax = float(np.nanpercentile(np.concatenate([series[f] for f in FILTERS]), 99.5))
    ymax = max(2.0, min(60.0, ymax * 1.1))

    def xy(i: np.ndarray, v: np.ndarray) -> np.ndarray:
        x = m + i * (w - 2 * m) / max(1, n - 1)
        y = h - m - np.clip(v, 0, ymax) / ymax * (h - 2 * m)
        return np.stack([x, y], 1)

    mv = series["movement"] > 0.5
    for i in np.nonzero(mv)[0]:
        x = int(m + i * (w - 2 * m) / max(1, n - 1))
        cv2.line(img, (x, m), (x, h - m), (235, 235, 235), 2)
    cv2.rectangle(img, (m, m), (w - m, h - m), (0, 0, 0), 1)
    for k in range(0, int(ymax) + 1, max(1, int(ymax // 5))):
        y = int(h - m - k / ymax * (h - 2 * m))
        cv2.putText(img, f"{k}", (10, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for f in FILTERS:
        v = series[f]
        idx = np.arange(n)
        ok = np.isfinite(v)
        pts = xy(idx[ok], v[ok]).astype(np.int32)
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, _COLOURS[f], 1, cv2.LINE_AA)
    for j, f in enumerate(FILTERS):
        cv2.putText(img, f, (m + 10 + 110 * j, m - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    _COLOURS[f], 1, cv2.LINE_AA)
    cv2.putText(img, f"{name}: total error (deg) vs time ({n / rate:.0f} s; grey = movement)",
                (m, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)


def _mean(rows: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    return {f: {k: float(np.mean([r[f][k] for r in rows])) for k in ("total", "heading",
                                                                         "inclination")}
            for f in FILTERS}


def _fmt_row(label: str, res: dict[str, dict[str, float]], width: int) -> str:
    cells = "  ".join(
        f"{res[f]['total']:6.2f} {res[f]['heading']:5.2f} {res[f]['inclination']:5.2f}"
        for f in FILTERS)
    return f"{label:<{width}}  {cells}"


def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse eval orientation", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path("../shared/data/broad"),
                   help="folder with BROAD *.hdf5 trials (and trials.json)")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    p.add_argument("--jobs", type=int, default=1, help="trials evaluated in parallel")
    p.add_argument("--limit", type=int, default=0, help="only the first N trials (0: all)")
    p.add_argument("--plot-dir", type=Path, default=None,
                   help="write one PNG per trial (error over time of every filter)")
    args = p.parse_args(argv)
    try:
        import h5py  # noqa: F401
        import imufusion  # noqa: F401
        import vqf  # noqa: F401
        from ahrs.filters import Madgwick  # noqa: F401
    except ImportError as exc:
        print(f"kinefuse eval orientation needs the bench extras ({exc.name} is missing): "
              "pip install -e '.[bench]'", file=sys.stderr)
        return 2
    if not args.data.is_dir():
        print(f"--data {args.data}: not a folder", file=sys.stderr)
        return 2
    files = sorted(args.data.glob("*.hdf5"))
    if args.limit > 0:
        files = files[: args.limit]
    if not files:
        print(f"--data {args.data}: no *.hdf5 trials found", file=sys.stderr)
        return 2
    table: dict[str, Any] = {}
    tj = args.data / "trials.json"
    if tj.exists():
        table = json.loads(tj.read_text()).get("trials", {})
    authors: dict[str, dict[str, Any]] = {}
    for peer in ("madgwick", "mahony"):
        fp = args.data / f"results_{peer}_average_rmse.json"
        if fp.exists():
            authors[peer] = json.loads(fp.read_text()).get("trials", {})

    trials: dict[str, dict[str, dict[str, float]]] = {}
    print(f"evaluating {len(files)} trials: {', '.join(FILTERS)} (columns: total heading "
          "inclination RMSE, deg)", flush=True)
    jobs = max(1, args.jobs)
    try:
        if jobs == 1:
            results = map(_evaluate_trial_series, [str(f) for f in files])
            for i, (name, res, secs, series) in enumerate(results, 1):
                trials[name] = res
                if args.plot_dir is not None:
                    args.plot_dir.mkdir(parents=True, exist_ok=True)
                    plot_trial(name, series, args.plot_dir / f"{name}.png")
                print(f"[{i}/{len(files)}] {name}: ours {res['ours']['total']:.2f} deg, "
                      f"vqf {res['vqf']['total']:.2f} deg ({secs['ours']:.1f} s)", flush=True)
        else:
            with ProcessPoolExecutor(jobs) as ex:
                for i, (name, res, _secs, series) in enumerate(
                        ex.map(_evaluate_trial_series, [str(f) for f in files]), 1):
                    trials[name] = res
                    if args.plot_dir is not None:
                        args.plot_dir.mkdir(parents=True, exist_ok=True)
                        plot_trial(name, series, args.plot_dir / f"{name}.png")
                    print(f"[{i}/{len(files)}] {name}: ours {res['ours']['total']:.2f} deg, "
                          f"vqf {res['vqf']['total']:.2f} deg", flush=True)
    except (OSError, ValueError) as exc:
        print(f"kinefuse eval orientation: {exc}", file=sys.stderr)
        return 1

    width = max(max(len(n) for n in trials), 20)
    head = f"{'':<{width}}  " + "  ".join(f"{f:^18}" for f in FILTERS)
    sub = f"{'trial / group':<{width}}  " + "  ".join(f"{'total  head  incl':>18}" for _ in FILTERS)
    print("\n" + head + "\n" + sub)
    for name, res in trials.items():
        print(_fmt_row(name, res, width))
    groups: dict[str, dict[str, dict[str, float]]] = {}
    sizes: dict[str, int] = {}
    for g in GROUPS:
        members = [n for n in trials if g in trial_groups(n, table)]
        if members:
            groups[g] = _mean([trials[n] for n in members])
            sizes[g] = len(members)
    print()
    for g, res in groups.items():
        print(_fmt_row(f"{g} ({sizes[g]})", res, width))
    if authors:
        print("\nsanity check against the BROAD authors' own results (total RMSE, deg):")
        for name in trials:
            cells = []
            for peer, tab in authors.items():
                if name in tab:
                    ref = tab[name]["tagp_parameters"]["total_rmse_deg"]
                    cells.append(f"{peer} ours-run {trials[name][peer]['total']:5.2f} "
                                 f"authors {ref:5.2f}")
            if cells:
                print(f"  {name:<{width}}  " + "   ".join(cells))
    out = {"trials": trials, "mean": _mean(list(trials.values())), "groups": groups,
           "group_sizes": sizes}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
        print(f"\nwrote {args.json}")
    return 0
