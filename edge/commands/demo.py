"""``kinefuse demo [--out DIR]``: a shipped scenario end to end, the whole system at once.

1. Capture (real time): five virtual IMU nodes speak the wire protocol over pseudo-terminals,
   each fed the simulated rig's raw ICM-20948 samples of its segment; the host reads them with the
   real serial driver (handshake, configuration, decoding, clock sync). The virtual camera renders
   the scenario's frames at their capture times on the same host clock. The recorder writes every
   IMU sample and frame to an MCAP log as they arrive.
2. Fusion: the per-frame loop of :mod:`edge.pipeline` (the same code the service runs live) over
   the captured session in time order: orientation filters per sample, then per frame background,
   IMU prediction, LSST trackers around it, the gate and the UKF; the fused pose, 2D joints and
   every gate decision go into the same log. The trackers-alone baselines (LSST, IVT, MIL) and the
   IMU-only projection run beside it on the same frames for Table I.
3. Output in DIR: the MCAP log, ``table1.txt``, ``fusion.json``, the Fig. 3-style error plot, a
   contact sheet of fused joints over frames (``overlay.png``), ``nodes_summary.json``.

First-frame boxes come from the rig's ground truth (as the paper gives them); the camera is found
by the pipeline's own DLT. Sensor-to-segment mounting: the rig's (the scenario has no static
calibration pose).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[2]
SCENARIO_DIR = ROOT / "drivers" / "sim" / "scenarios"
DEFAULT_SCENARIO = "short_test"


def _capture(rig: Any, n_frames: int, recorder: Any, quiet: bool) -> dict[str, Any]:
    """Stream the nodes and the camera in real time; returns samples, frames and node rows."""
    from drivers.imu.serial_node import SerialNodeDriver
    from drivers.sim.virtual_node import VirtualNode, VirtualNodeParams
    from edge.service.core import write_driver_event
    from edge.types import SEGMENTS, Frame, ImuSample

    blocks = rig.imu_blocks()
    t_stamp = np.asarray(rig.truth["t_stamp_ns"], dtype=np.int64)[:n_frames]
    duration_ns = int(t_stamp[-1]) + 200_000_000
    link_dir = Path(tempfile.mkdtemp(prefix="kinefuse-demo-"))
    vnodes: dict[str, Any] = {}
    drivers: dict[str, Any] = {}
    samples: list[ImuSample] = []
    per_node: dict[str, list[ImuSample]] = {s: [] for s in SEGMENTS}
    frames: list[Frame] = []
    try:
        t_ref = time.monotonic_ns()  # sim time 0 on the host clock (the nodes start now)
        for i, seg in enumerate(SEGMENTS):
            p = VirtualNodeParams(name=seg, node_id=i + 1, serial=0x4B460201 + i, seed=i)
            vnodes[seg] = VirtualNode(p, blocks[seg], rig.imu_scales, link_dir=link_dir).start()
        for seg, node in vnodes.items():
            drv = SerialNodeDriver(node.uri)
            drv.open()
            drivers[seg] = drv
        t_start = time.monotonic()
        k = 0
        next_report = 1.0
        while time.monotonic_ns() - t_ref < duration_ns or k < n_frames:
            for seg, drv in drivers.items():
                got = drv.read(0.002)
                per_node[seg] += got
                for smp in got:
                    recorder.write_imu(smp)
                samples += got
                for ev in drv.poll_events():
                    # clock fits with their raw exchanges (/clock/sync, /clock/fit) and the
                    # drivers' events, as the service logs them
                    write_driver_event(recorder, ev)
            now = time.monotonic_ns()
            while k < n_frames and t_ref + int(t_stamp[k]) <= now:
                img, _ = rig.renderer.render(k)
                t = t_ref + int(t_stamp[k])
                f = Frame(camera="camera", seq=k, t_sample_ns=t, t_recv_ns=time.monotonic_ns(),
                          t_device_ns=int(t_stamp[k]), image=img)
                recorder.write_frame(f)
                frames.append(f)
                k += 1
            if not quiet and time.monotonic() - t_start >= next_report:
                next_report += 1.0
                print(f"  capture {time.monotonic() - t_start:4.1f} s: {len(samples)} IMU samples, "
                      f"{k} frames", file=sys.stderr, flush=True)
        elapsed = time.monotonic() - t_start
        rows = [_node_row(seg, drivers[seg], vnodes[seg], per_node[seg], elapsed)
                for seg in SEGMENTS]
    finally:
        for drv in drivers.values():
            drv.close()
        for node in vnodes.values():
            node.stop()
        try:
            link_dir.rmdir()
        except OSError:
            pass
    samples.sort(key=lambda s: s.t_sample_ns)
    return {"samples": samples, "frames": frames, "t_ref": t_ref,
            "nodes": {"seconds": round(elapsed, 3), "clean": True, "nodes": rows, "events": []}}


def _node_row(seg: str, drv: Any, node: Any, got: list[Any], elapsed: float) -> dict[str, Any]:
    """One line of the nodes summary: counts from the driver, clock fit, timestamp error."""
    st = drv.stats()
    fit = st.fit
    err = [s.t_sample_ns - node.true_host_ns(s.t_device_us) for s in got[len(got) // 4:]]
    e = np.asarray(err, dtype=np.float64) / 1e3
    return {"node": seg, "samples": st.samples,
            "rate_hz": round(st.samples / elapsed, 1) if elapsed > 0 else 0.0,
            "frames_lost": st.frames_lost, "samples_lost": st.samples_lost,
            "bad_frames": sum(st.decoder_errors.values()), "reboots": st.reboots,
            "reconnects": st.reconnects,
            "skew_ppm": round(fit.skew_ppm, 2) if fit else None,
            "residual_us": round(fit.residual_rms_ns / 1e3, 1) if fit else None,
            "sync_err_rms_us": round(float(np.sqrt(np.mean(e**2))), 1) if e.size else None}


def render_nodes(rows: list[dict[str, Any]]) -> str:
    cols = [("node", "<15"), ("samples", ">7"), ("rate_hz", ">7"), ("frames_lost", ">11"),
            ("samples_lost", ">12"), ("bad_frames", ">10"), ("reboots", ">7"),
            ("reconnects", ">10"), ("skew_ppm", ">8"), ("residual_us", ">11"),
            ("sync_err_rms_us", ">15")]
    lines = ["  ".join(format(c, a) for c, a in cols)]
    for r in rows:
        lines.append("  ".join(format("-" if r[c] is None else str(r[c]), a) for c, a in cols))
    return "\n".join(lines)


def _fusion_frames(cap: dict[str, Any], mounting: Any) -> Any:
    """(index, t_ns, image, q) in time order: every IMU sample up to a frame's time first."""
    from edge.fusion.imu_front import ImuFront

    front = ImuFront(mounting)
    samples = cap["samples"]
    i = 0
    for f in cap["frames"]:
        while i < len(samples) and samples[i].t_sample_ns <= f.t_sample_ns:
            front.push(samples[i])
            i += 1
        yield f.seq, f.t_sample_ns, f.image, front.orientations_at(f.t_sample_ns)


def contact_sheet(images: list[NDArray[np.uint8]], results: list[Any], truth: NDArray[np.float64],
                  path: Path, cols: int = 4, crop: int = 220) -> None:
    """Crops around the subject with the fused joints (red), IMU prediction (yellow), tracker
    answers (blue dots) and truth (green rings)."""
    from edge.skeleton import TRACKED_ROWS  # noqa: F401  (documented order: JOINTS)

    tiles = []
    links = ((0, 3), (0, 1), (1, 2), (3, 4), (4, 5))
    for img, (k, r) in zip(images, results, strict=True):
        im = img.copy()
        for a, b in links:
            cv2.line(im, tuple(int(v) for v in r.fused_px[a]), tuple(int(v) for v in r.fused_px[b]),
                     (0, 0, 255), 2, cv2.LINE_AA)
        for i in range(6):
            cv2.circle(im, tuple(int(v) for v in truth[k, i]), 5, (0, 200, 0), 1, cv2.LINE_AA)
            if np.all(np.isfinite(r.tracked_px[i])):
                cv2.circle(im, tuple(int(v) for v in r.tracked_px[i]), 2, (255, 120, 0), -1)
            if r.predicted_px is not None:
                cv2.drawMarker(im, tuple(int(v) for v in r.predicted_px[i]), (0, 220, 255),
                               cv2.MARKER_CROSS, 6, 1)
        c = np.nanmean(truth[k], axis=0)
        h, w = im.shape[:2]
        x0 = int(np.clip(c[0] - crop / 2, 0, w - crop))
        y0 = int(np.clip(c[1] - crop / 2, 0, h - crop))
        tile = cv2.resize(im[y0:y0 + crop, x0:x0 + crop], (crop * 3 // 2, crop * 3 // 2),
                          interpolation=cv2.INTER_LINEAR)
        cv2.putText(tile, f"frame {k}" + ("" if r.calibrated else " (calibrating)"), (6, 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + cols]) for i in range(0, len(tiles), cols)]
    sheet = np.vstack(rows)
    legend = np.full((28, sheet.shape[1], 3), 255, np.uint8)
    cv2.putText(legend, "red: fused joints   green rings: truth   blue: tracker   yellow +: "
                "IMU prediction", (8, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.imwrite(str(path), np.vstack([sheet, legend]))


def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument("--scenario", default=DEFAULT_SCENARIO,
                   help="a shipped scenario name or a TOML path (default short_test)")
    p.add_argument("--seconds", type=float, default=8.0, help="at most this much of it")
    p.add_argument("--baselines", default="lsst,ivt,mil",
                   help="trackers-alone baselines for Table I (comma list; default all three)")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    baselines = [b for b in args.baselines.split(",") if b]
    bad = [b for b in baselines if b not in ("lsst", "ivt", "mil")]
    if bad:
        p.error(f"unknown baseline(s) {bad}; choose from lsst, ivt, mil")
    if not 1.5 <= args.seconds <= 600:
        p.error(f"--seconds must be within 1.5..600, got {args.seconds:g}")
    t0 = time.monotonic()
    from drivers.sim.rig import Rig
    from edge.commands import eval_fusion as ef
    from edge.fusion import evaluate as ev
    from edge.recorder.recorder import Recorder, RecorderConfig, SessionMetadata
    from edge.service.fusion import publish_result
    from edge.skeleton import Mounting
    from edge.vision import single_thread

    single_thread()
    cv2.setNumThreads(1)
    sc = Path(args.scenario)
    if not sc.is_file():
        sc = SCENARIO_DIR / f"{args.scenario}.toml"
    if not sc.is_file():
        known = ", ".join(sorted(x.stem for x in SCENARIO_DIR.glob("*.toml")))
        print(f"kinefuse demo: no scenario {args.scenario!r} (shipped: {known})", file=sys.stderr)
        return 2
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    rig = Rig.from_scenario(sc)
    fps = float(rig.scenario.camera.fps)
    n = min(rig.n_frames, int(round(args.seconds * fps)) + 1)
    tru = rig.truth
    print(f"kinefuse demo: {sc.stem}, {n} frames ({n / fps:.1f} s) of a simulated clinic: five "
          "virtual IMU nodes over ptys + the virtual CCTV camera -> recorder + fusion", flush=True)
    logs = out / "logs"
    old_logs = set(logs.glob("*.mcap")) if logs.is_dir() else set()  # from earlier runs
    rec = Recorder(RecorderConfig(directory=logs, name="demo"),
                   SessionMetadata(device_name="demo", subject=rig.subject,
                                   rig={"scenario": sc.stem, "frames": n}))
    rec.start()
    try:
        cap = _capture(rig, n, rec, args.quiet)
        # the nodes and the camera are closed now and the log stays open for the fusion's
        # results: their silence is the plan, not a fault (no topic_silent warnings)
        from edge import topics as T
        from edge.types import SEGMENTS

        rec.sources_ended([T.imu_topic(s) for s in SEGMENTS]
                          + ["/camera/image", "/camera/image_raw", "/camera/frame_info"],
                          "capture finished; the fusion runs over the captured session")
        # ...which it does at its own pace (a frame's results once the frame is fused with the
        # three baselines, ~0.3 s; the camera solve's frame ~2 s here): their gaps are not the
        # live silence the recorder watches for (the service solves beside the fusion)
        rec.offline_topics(T.FUSION_TOPICS, "the demo's fusion over the captured session")
        mounting = Mounting(np.asarray(tru["mount_quat"], dtype=np.float64))
        results: list[tuple[int, Any]] = []
        keep = set(np.linspace(0, n - 1, 12).round().astype(int).tolist())
        kept_images: list[NDArray[np.uint8]] = []

        def on_result(k: int, image: NDArray[np.uint8], r: Any) -> None:
            publish_result(rec, cap["frames"][k], r)
            if k in keep:
                kept_images.append(image)
                results.append((k, r))

        def progress(k: int, total: int) -> None:
            if not args.quiet and (k % 25 == 0 or k == total - 1):
                print(f"  fusion + baselines: frame {k + 1}/{total}", file=sys.stderr, flush=True)

        run = ev.run(sc.stem, _fusion_frames(cap, mounting), rig.subject,
                     np.asarray(tru["joints_2d"])[:n], np.asarray(tru["joints_3d"])[:n],
                     np.asarray(tru["visible"])[:n], baselines=baselines, progress=progress,
                     on_result=on_result)
    finally:
        status = rec.stop()
    table = ef.format_table(run.name, run.table()) + "\n\n" + ef.format_3d(run)
    cal = run.calibration
    table += (f"\n\ncamera: {cal.get('method', 'not calibrated')}, reprojection RMS "
              f"{cal.get('rms_px', float('nan')):.2f} px; {run.status()}")
    (out / "table1.txt").write_text(table + "\n")
    doc = ef.summarise([run])
    doc["target_misses"] = ef.check_targets([run])
    (out / "fusion.json").write_text(json.dumps(doc, indent=2, default=ef._jsonable))
    ef.plot_errors(run, out / f"{run.name}_errors.png")
    contact_sheet(kept_images, results, np.asarray(tru["joints_2d"]), out / "overlay.png")
    (out / "nodes_summary.json").write_text(json.dumps(cap["nodes"], indent=2))
    print()
    print("IMU nodes (virtual, over ptys, read by the serial driver):")
    print(render_nodes(cap["nodes"]["nodes"]))
    print()
    print(table)
    # this run's segments only (an earlier demo's logs in the same folder are not this run's)
    written = list(status.finished_segments) or sorted(logs.glob("*.mcap"))
    logs_written = [p for p in written if Path(p) not in old_logs]
    wall = time.monotonic() - t0
    print(f"\nwrote to {out}/:")
    for path in logs_written:
        print(f"  MCAP log        {path}")
    print(f"  Table I         {out / 'table1.txt'}  (JSON: {out / 'fusion.json'})")
    print(f"  Fig. 3 plot     {out / (run.name + '_errors.png')}")
    print(f"  overlay sheet   {out / 'overlay.png'}")
    print(f"  nodes summary   {out / 'nodes_summary.json'}")
    print(f"IMU samples {len(cap['samples'])}, frames {len(cap['frames'])}, recorder dropped "
          f"{status.dropped_total}; wall time {wall:.0f} s")
    return 0
