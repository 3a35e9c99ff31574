"""Measure the automatic start on the simulated rig (``python -m edge.fusion.autostart_eval``).

Per scenario (the shipped ones and held-out variants: another seed and subject placement) and
per known camera:

* ``true``: the rig's true camera (standing in for a saved one; world = the room, the
  calibration root's height = the true root's height at frame 0);
* ``selfcal``: the camera the pipeline calibrated itself (DLT, ground-truth first-frame boxes)
  on ANOTHER run of the same room (another seed, the subject 0.6 m away and turned 40 deg),
  world origin at that run's first calibration root, as a saved camera file would hold it.

It reports the frames the automatic start needed, its boxes' error (px per joint, box centres
against the true joints at that frame), the root error (m; true camera only, the self-calibrated
world is another frame), and the fused error over the frames from the automatic start to ``N``:
started automatically (``auto``) against the paper's start (ground-truth boxes at frame 0 and
the self-calibrating DLT, ``gt``, counted from the same frames when calibrated by then), plus
the IMU-only baseline of the automatic run. JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from typing import Any

import numpy as np

from edge.types import JOINTS

SHIPPED = ("short_test", "wash_self", "punch_walking", "bend_scoop_lift")
#: held-out variants: (name, base scenario, seed, dx m, dy m, dheading deg)
VARIANTS = (("v_short", "short_test", 11, -0.7, 0.5, 30.0),
            ("v_wash", "wash_self", 23, 0.5, -0.6, -40.0))


def shifted(sc: Any, seed: int, dx: float, dy: float, dh: float) -> Any:
    """``sc`` with another seed and the subject (and its path) moved by (dx, dy), turned dh."""
    from drivers.sim.trajectory import Waypoint

    s = sc.subject
    path = tuple(Waypoint(w.t_s, w.x_m + dx, w.y_m + dy, w.heading_deg + dh) for w in s.path)
    sub = dataclasses.replace(s, x_m=s.x_m + dx, y_m=s.y_m + dy, heading_deg=s.heading_deg + dh,
                              path=path)
    return sc.replace(seed=seed, subject=sub, name=f"{sc.name}_s{seed}")


def load(name: str) -> Any:
    from drivers.sim import scenario as scn

    for v in VARIANTS:
        if v[0] == name:
            return shifted(scn.load(f"drivers/sim/scenarios/{v[1]}.toml"), *v[2:])
    return scn.load(f"drivers/sim/scenarios/{name}.toml")


def self_calibrated(sc: Any, max_frames: int = 400, mag_calibration: bool = False
                    ) -> tuple[Any, dict[str, Any]]:
    """The pipeline's own camera from another run of the room (ground-truth first boxes)."""
    from drivers.sim.rig import Rig
    from edge.fusion import evaluate as ev
    from edge.pipeline import FusionPipeline, boxes_from_points

    other = shifted(sc, sc.seed + 100, 0.6, -0.4, 40.0)
    rig = Rig.from_scenario(other)
    inp = ev.scenario_inputs(rig, max_frames, mag_calibration=mag_calibration)
    pipe = FusionPipeline(rig.subject, with_imu_only=False)
    for k, t, img, q in ev.rig_frames(rig, inp["q"], inp["n"]):
        if k == 0:
            pipe.start(img, t, q, boxes_from_points(inp["truth_px"][0], rig.subject))
        else:
            pipe.step(img, t, q)
        if pipe.calibrated:
            return pipe.camera, {"at_frame": k, **dict(pipe.calibration_info)}
    raise RuntimeError(f"{sc.name}: the other run never calibrated in {max_frames} frames")


def run_auto(rig: Any, inp: dict[str, Any], camera: Any, root_z: float, n: int,
             max_wait: int, at: tuple[int, Any] | None = None,
             params: Any = None, self_calibrate: bool = False) -> dict[str, Any]:
    """Automatic start then fusion up to frame ``n``; per-frame fused and IMU-only pixels.
    ``at`` (frame, root): start there from that root instead (the control: the true root).
    ``self_calibrate``: the known camera only finds the start; the pipeline then calibrates its
    own camera from the automatic boxes (DLT), as from ground-truth boxes."""
    from edge.fusion import evaluate as ev
    from edge.fusion.autostart import AutoStarter, RootSearch, yawed
    from edge.pipeline import FusionPipeline, boxes_from_pose
    from edge.skeleton import Skeleton

    sk = Skeleton(rig.subject)
    pipe = FusionPipeline(rig.subject, camera=None if self_calibrate else camera)
    st = AutoStarter(camera, sk, root_z) if params is None else AutoStarter(camera, sk, root_z,
                                                                            params)
    fused = np.full((n, len(JOINTS), 2), np.nan)
    imu = np.full_like(fused, np.nan)
    out: dict[str, Any] = {"started_at": None}
    t_search = 0.0
    for k, t, img, q in ev.rig_frames(rig, inp["q"], n):
        if out["started_at"] is None:
            if k >= max_wait:
                break
            t0 = time.perf_counter()
            mask = pipe.learn_background(img)
            if at is None:
                res = st.offer(mask, q)
            else:
                res = None if k < at[0] else RootSearch(np.asarray(at[1]), 1.0, 0.0, 0.0, 0)
            t_search += time.perf_counter() - t0
            if res is None:
                continue
            assert res.root is not None
            qb = q if res.heading_rad is None else yawed(q, res.heading_rad)
            boxes = boxes_from_pose(camera, sk, qb, res.root)
            c = np.array([[b[0] + b[2] / 2, b[1] + b[3] / 2] for b in (boxes[j] for j in JOINTS)])
            err = np.linalg.norm(c - inp["truth_px"][k], axis=1)
            out.update(started_at=k, tries=st.tries, score=res.score, runner_up=res.runner_up,
                       box_err_px={j: float(err[i]) for i, j in enumerate(JOINTS)},
                       box_err_mean_px=float(err.mean()), root=res.root.tolist(),
                       # (meaningful for the true camera only: a self-calibrated world is
                       # anchored at another run's root)
                       root_err_m=float(np.linalg.norm(res.root - inp["truth_3d"][k, 0])),
                       search_ms_per_try=1000 * t_search / max(1, st.tries))
            out["heading_deg"] = (None if res.heading_rad is None
                                  else np.degrees(res.heading_rad).round(1).tolist())
            if self_calibrate:
                r = pipe.start(img, t, q, boxes=boxes)
            else:
                r = pipe.start(img, t, q, root=res.root, e0=res.e0)
        else:
            r = pipe.step(img, t, q)
        fused[k] = r.fused_px
        if r.imu_only_px is not None:
            imu[k] = r.imu_only_px
    if out["started_at"] is None:
        out["reason"] = ("no try" if st.last is None else st.last.reason
                         or "the last try found the subject but was not confirmed")
    out["fused_px"] = fused
    out["imu_px"] = imu
    return out


def run_gt(rig: Any, inp: dict[str, Any], n: int) -> tuple[Any, int]:
    """The paper's start: ground-truth boxes at frame 0, self-calibrating DLT."""
    from edge.fusion import evaluate as ev

    r = ev.run("gt", ev.rig_frames(rig, inp["q"], n), rig.subject, inp["truth_px"],
               inp["truth_3d"], inp["visible"], baselines=())
    return r.px["ours"], r.calibrated_from


def err_stats(px: Any, truth: Any, k0: int) -> dict[str, Any]:
    e = np.linalg.norm(px[k0:] - truth[k0:], axis=-1)
    ok = np.isfinite(e)
    per = {j: float(np.mean(e[:, i][ok[:, i]])) if ok[:, i].any() else float("nan")
           for i, j in enumerate(JOINTS)}
    return {"mean_px": float(np.mean(e[ok])) if ok.any() else float("nan"), "per_joint": per,
            "frames": int(e.shape[0])}


def evaluate(name: str, n: int, max_wait: int, mag_calibration: bool = False,
             params: Any = None, selfcal_too: bool = False) -> dict[str, Any]:
    from drivers.sim.rig import Rig
    from edge.camera_model import CameraModel
    from edge.fusion import evaluate as ev

    sc = load(name)
    rig = Rig.from_scenario(sc)
    inp = ev.scenario_inputs(rig, n, mag_calibration=mag_calibration)
    n = int(inp["n"])  # a short scenario has fewer frames
    truth = inp["truth_px"]
    rc = rig.camera
    true_cam = CameraModel(P=np.asarray(rc.P, dtype=np.float64), method="true",
                           K=np.asarray(rc.K), dist=np.asarray(rc.dist), R=_rot(rc.rvec),
                           t=np.asarray(rc.tvec, dtype=np.float64))
    cams: dict[str, tuple[Any, float, dict[str, Any]]] = {
        "true": (true_cam, float(inp["truth_3d"][0, 0, 2]), {})}
    t0 = time.perf_counter()
    cam_s, info = self_calibrated(sc, mag_calibration=mag_calibration)
    cams["selfcal"] = (cam_s, 0.0, {"rms_px": info.get("rms_px"),
                                    "at_frame": info.get("at_frame")})
    gt_px, gt_from = run_gt(rig, inp, n)
    out: dict[str, Any] = {"n_frames": n, "gt_calibrated_from": gt_from}
    for cname, (cam, rz, cinfo) in cams.items():
        a = run_auto(rig, inp, cam, rz, n, max_wait, params=params)
        k0 = a["started_at"]
        d = {k: v for k, v in a.items() if k not in ("fused_px", "imu_px")}
        d["camera"] = cinfo
        if k0 is not None:
            k_cmp = max(k0, gt_from)
            d["auto"] = err_stats(a["fused_px"], truth, k0)
            d["imu_only"] = err_stats(a["imu_px"], truth, k0)
            d["compare_from"] = k_cmp
            d["auto_same_frames"] = err_stats(a["fused_px"], truth, k_cmp)
            d["gt_same_frames"] = err_stats(gt_px, truth, k_cmp)
        out[cname] = d
        if k0 is not None and selfcal_too:
            s2 = run_auto(rig, inp, cam, rz, n, max_wait, params=params, self_calibrate=True)
            if s2["started_at"] is not None:
                d["auto_then_dlt"] = err_stats(s2["fused_px"], truth, max(k0, gt_from))
        if cname == "true" and k0 is not None:
            # control: the same start frame and camera, from the true root
            c = run_auto(rig, inp, cam, rz, n, max_wait, at=(k0, inp["truth_3d"][k0, 0]))
            out["true_root"] = {"started_at": k0, "box_err_mean_px": c["box_err_mean_px"],
                                "auto": err_stats(c["fused_px"], truth, k0)}
    out["wall_s"] = time.perf_counter() - t0
    return out


def _rot(rvec: Any) -> Any:
    import cv2

    r, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3))
    return np.asarray(r, dtype=np.float64)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m edge.fusion.autostart_eval",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("scenarios", nargs="*", default=[*SHIPPED, *(v[0] for v in VARIANTS)])
    ap.add_argument("--frames", type=int, default=250, help="frames per run (N)")
    ap.add_argument("--max-wait", type=int, default=150,
                    help="give the automatic start up to this many frames")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--mag-calibration", action="store_true",
                    help="the nodes' magnetometers calibrated (an installation figure-of-eight)")
    ap.add_argument("--then-dlt", action="store_true",
                    help="also: the automatic boxes start a self-calibrating pipeline")
    ap.add_argument("--no-heading", action="store_true",
                    help="search the root only (no body/arm heading offsets)")
    a = ap.parse_args(argv)
    from edge.vision import single_thread

    single_thread()
    res = {}
    for name in a.scenarios:
        from edge.fusion.autostart import AutoStartParams

        params = AutoStartParams(search_heading=not a.no_heading)
        r = evaluate(name, a.frames, a.max_wait, a.mag_calibration, params, a.then_dlt)
        res[name] = r
        for c in ("true", "selfcal"):
            d = r[c]
            if d["started_at"] is None:
                print(f"{name:16s} {c:8s} no start in {a.max_wait} frames: {d.get('reason')}")
                continue
            print(f"{name:16s} {c:8s} start@{d['started_at']:3d} boxes "
                  f"{d['box_err_mean_px']:5.1f} px root "
                  + (f"{d['root_err_m']:.2f} m" if c == "true" else "  n/a ")  # another world
                  + " | fused "
                  f"auto {d['auto']['mean_px']:5.1f} imu-only {d['imu_only']['mean_px']:5.1f} | "
                  f"from {d['compare_from']}: auto {d['auto_same_frames']['mean_px']:5.1f} "
                  f"gt {d['gt_same_frames']['mean_px']:5.1f} px"
                  + (f" | auto boxes + DLT {d['auto_then_dlt']['mean_px']:5.1f} px"
                     if "auto_then_dlt" in d else ""), flush=True)
        if "true_root" in r:
            d = r["true_root"]
            print(f"{name:16s} control  start@{d['started_at']:3d} boxes "
                  f"{d['box_err_mean_px']:5.1f} px from the true root | fused "
                  f"{d['auto']['mean_px']:5.1f} px", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
