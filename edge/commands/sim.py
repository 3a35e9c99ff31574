"""``kinefuse sim render SCENARIO --out DIR`` and ``kinefuse sim stream SCENARIO``.

render: the whole scenario to ``video.mp4`` (or ``video.avi``, MJPEG, where no mp4 encoder is
available), ``truth.npz`` (keys in drivers/sim/README.md), ``imu.npz`` (every node's raw block),
``summary.json`` and ``contact_sheet.png`` (frames with the ground-truth joints: green visible,
red occluded). Progress on stderr.

stream: five virtual serial nodes on pseudo-terminals (the wire protocol, drivers/sim/virtual_node)
fed by the rig's samples, and the camera rendered in real time (optionally written as JPEGs to
``--frames-dir``); prints where everything is, then a status line per second until the scenario
ends or Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge.types import JOINT_LINKS, JOINTS, SEGMENTS


def _progress(i: int, n: int, t0: float, what: str) -> None:
    el = time.monotonic() - t0
    rate = i / el if el > 0 else 0.0
    eta = (n - i) / rate if rate > 0 else 0.0
    bar = "#" * int(30 * i / max(n, 1))
    sys.stderr.write(f"\r{what} [{bar:<30}] {i}/{n} {rate:5.1f} fps  eta {eta:5.1f} s ")
    sys.stderr.flush()


def draw_truth(img: np.ndarray, j2d: np.ndarray, vis: np.ndarray) -> np.ndarray:
    """Ground-truth joints and links drawn on a copy of ``img`` (green visible, red hidden)."""
    out = img.copy()
    ix = {n: i for i, n in enumerate(JOINTS)}
    for a, b in JOINT_LINKS:
        pa, pb = j2d[ix[a]], j2d[ix[b]]
        cv2.line(out, (int(round(pa[0])), int(round(pa[1]))), (int(round(pb[0])),
                 int(round(pb[1]))), (0, 220, 255), 1, cv2.LINE_AA)
    for (u, v), ok in zip(j2d, vis, strict=True):
        cv2.circle(out, (int(round(u)), int(round(v))), 4, (0, 230, 0) if ok else (0, 0, 255), 1,
                   cv2.LINE_AA)
    return out


def contact_sheet(tiles: list[tuple[np.ndarray, str]], cols: int = 4,
                  tile_w: int = 360) -> np.ndarray:
    """A grid of labelled tiles (BGR)."""
    rows = []
    for r in range(0, len(tiles), cols):
        row = []
        for img, label in tiles[r:r + cols]:
            h = int(img.shape[0] * tile_w / img.shape[1])
            t = cv2.resize(img, (tile_w, h), interpolation=cv2.INTER_AREA)
            cv2.rectangle(t, (0, 0), (tile_w, 18), (0, 0, 0), -1)
            cv2.putText(t, label, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1,
                        cv2.LINE_AA)
            row.append(t)
        while len(row) < cols:
            row.append(np.zeros_like(row[0]))
        rows.append(np.hstack(row))
    return np.vstack(rows)


def _open_writer(out: Path, fps: float, size: tuple[int, int]) -> tuple[Any, Path]:
    for name, fourcc in (("video.mp4", "mp4v"), ("video.avi", "MJPG")):
        code = cv2.VideoWriter_fourcc(*fourcc)  # type: ignore[attr-defined]
        w = cv2.VideoWriter(str(out / name), code, fps, size)
        if w.isOpened():
            return w, out / name
        w.release()
    raise RuntimeError("no video encoder available (tried mp4v and MJPG)")


def _summary(rig: Any, render_s: float, n: int, files: dict[str, str]) -> dict[str, Any]:
    tru = rig.truth
    vis = tru["visible"][:n]
    sc = rig.scenario
    return {
        "scenario": sc.name, "source": sc.source, "seed": rig.seed,
        "duration_s": rig.duration_s, "frames": n, "fps": sc.camera.fps,
        "image_size": [rig.camera.width, rig.camera.height],
        "render_s": render_s, "render_fps": n / render_s if render_s > 0 else None,
        "subject": {k: getattr(rig.subject, k) for k in ("shoulder_width_m", "upper_arm_m",
                                                          "forearm_m", "torso_m")},
        "imu_scales": {k: getattr(rig.imu_scales, k) for k in (
            "chip", "acc_fs_g", "gyro_fs_dps", "acc_mps2_per_lsb", "gyro_rps_per_lsb",
            "mag_ut_per_lsb", "odr_hz")},
        "imu_samples": {s: int(b.t_true_ns.shape[0]) for s, b in rig.imu_blocks().items()},
        "visible_fraction": {j: float(vis[:, k].mean()) for k, j in enumerate(JOINTS)},
        "camera": {"K": rig.camera.K.tolist(), "dist": rig.camera.dist.tolist(),
                   "rvec": rig.camera.rvec.tolist(), "tvec": rig.camera.tvec.tolist(),
                   "latency_ms": sc.camera.latency_ms, "interlaced": sc.camera.interlaced},
        "nodes": {s: {"mount_quat": list(rig.nodes[s].mount_quat),
                      "offset_m": list(rig.nodes[s].offset_m),
                      "clock_ppm": rig.nodes[s].clock_ppm} for s in SEGMENTS},
        "motion": {k: v for k, v in rig.body.info.items() if k != "joints"},
        "files": files,
    }


def resolve_scenario(p: Path) -> Path:
    """A scenario path, or the name of a shipped one (drivers/sim/scenarios/NAME.toml)."""
    if p.exists():
        return p
    from drivers.sim.uri import SCENARIO_DIR

    for cand in (SCENARIO_DIR / p, SCENARIO_DIR / f"{p}.toml"):
        if cand.exists():
            return cand
    known = ", ".join(sorted(x.stem for x in SCENARIO_DIR.glob("*.toml")))
    raise FileNotFoundError(f"no scenario file {str(p)!r} (shipped scenarios: {known})")


def render_main(argv: list[str]) -> int:
    from drivers.sim.rig import Rig
    from drivers.sim.scenario import ScenarioError

    p = argparse.ArgumentParser(prog="kinefuse sim render", description=render_main.__doc__ or
                                "render a simulated scenario to video + ground truth")
    p.add_argument("scenario", type=Path,
                   help="scenario TOML, or the name of a shipped one (drivers/sim/scenarios/)")
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--frames", type=int, default=None, help="render only the first N frames")
    p.add_argument("--sheet", type=int, default=12, help="frames on the contact sheet")
    p.add_argument("--no-video", action="store_true", help="ground truth and sheet only")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    try:
        rig = Rig.from_scenario(resolve_scenario(args.scenario), seed=args.seed)
    except (ScenarioError, OSError) as exc:
        print(f"kinefuse sim render: {exc}", file=sys.stderr)
        return 2
    n = rig.n_frames if args.frames is None else max(1, min(args.frames, rig.n_frames))
    args.out.mkdir(parents=True, exist_ok=True)
    sheet_idx = set(np.linspace(0, n - 1, min(args.sheet, n)).round().astype(int).tolist())
    tiles: list[tuple[np.ndarray, str]] = []
    writer = None
    files: dict[str, str] = {}
    if not args.no_video:
        writer, vpath = _open_writer(args.out, rig.scenario.camera.fps,
                                     (rig.camera.width, rig.camera.height))
        files["video"] = vpath.name
    rig.renderer  # noqa: B018 - build the room first, so the progress rate is the frame rate
    t0 = time.monotonic()
    t_render = 0.0
    for frame, tr in rig.frames(0, n):
        t_render = time.monotonic() - t0
        if writer is not None:
            writer.write(frame.image)
        if frame.seq in sheet_idx:
            why = ",".join(f"{j.split('_')[0][0]}{j.split('_')[1][0]}:{w}"
                           for j, w in zip(JOINTS, tr.occluded_by, strict=True) if w)
            tiles.append((draw_truth(frame.image, tr.joints_2d, tr.visible),
                          f"#{frame.seq} t={tr.t_capture_ns / 1e9:.2f}s {why}"))
        if not args.quiet and (frame.seq % 10 == 0 or frame.seq == n - 1):
            _progress(frame.seq + 1, n, t0, "render")
    if not args.quiet:
        sys.stderr.write("\n")
    if writer is not None:
        writer.release()
    tru = {k: (v[:n] if k in ("t_ns", "t_stamp_ns", "joints_2d", "visible", "joints_3d",
                              "seg_quat", "lamp_level", "joints_2d_bottom", "visible_bottom")
               else v) for k, v in rig.truth.items()}
    np.savez_compressed(args.out / "truth.npz", **tru)  # type: ignore[arg-type]
    files["truth"] = "truth.npz"
    blocks = rig.imu_blocks()
    np.savez_compressed(args.out / "imu.npz", **{f"{s}_{f}": getattr(b, f) for s, b in
                                                 blocks.items() for f in ("t_true_ns", "acc",
                                                                          "gyro", "mag",
                                                                          "temp_c", "flags")})
    files["imu"] = "imu.npz"
    cv2.imwrite(str(args.out / "contact_sheet.png"), contact_sheet(tiles))
    files["contact_sheet"] = "contact_sheet.png"
    summ = _summary(rig, t_render, n, files)
    (args.out / "summary.json").write_text(json.dumps(summ, indent=2))
    print(f"{rig.scenario.name}: {n} frames ({n / rig.scenario.camera.fps:.1f} s) at "
          f"{summ['render_fps']:.0f} fps -> {args.out}/ "
          f"({', '.join(files.values())}, summary.json)")
    vf = summ["visible_fraction"]
    print("visible: " + "  ".join(f"{j} {100 * v:.0f}%" for j, v in vf.items()))
    return 0


def stream_main(argv: list[str]) -> int:
    from drivers.sim.rig import Rig
    from drivers.sim.scenario import ScenarioError

    p = argparse.ArgumentParser(prog="kinefuse sim stream",
                                description="virtual nodes over ptys + the camera, in real time")
    p.add_argument("scenario", type=Path)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    p.add_argument("--frames-dir", type=Path, default=None,
                   help="also write each camera frame as NNNNNN.jpg here, as it is rendered")
    p.add_argument("--no-camera", action="store_true", help="IMU nodes only")
    args = p.parse_args(argv)
    try:
        args.scenario = resolve_scenario(args.scenario)
        rig = Rig.from_scenario(args.scenario, seed=args.seed)
    except (ScenarioError, OSError) as exc:
        print(f"kinefuse sim stream: {exc}", file=sys.stderr)
        return 2
    try:
        from drivers.sim.virtual_node import VirtualNode, VirtualNodeParams
    except ImportError as exc:
        print(f"kinefuse sim stream: virtual serial nodes unavailable ({exc})", file=sys.stderr)
        return 2
    import shutil
    import tempfile

    blocks = rig.imu_blocks()
    nodes = []
    link_dir = Path(tempfile.mkdtemp(prefix="kinefuse-sim-"))
    try:
        for i, seg in enumerate(SEGMENTS):
            params = VirtualNodeParams(name=seg, node_id=i + 1, serial=0x4B460100 + i,
                                       seed=rig.seed * 10 + i)
            nodes.append(VirtualNode(params, blocks[seg], rig.imu_scales,
                                     link_dir=link_dir).start())
        print(f"scenario {rig.scenario.name} ({rig.duration_s:.1f} s, seed {rig.seed}); "
              "the nodes stream once a host configures them:")
        for seg, nd in zip(SEGMENTS, nodes, strict=True):
            print(f"  {seg:<16} {nd.port}   {nd.uri}")
        cam_uri = f"cam+sim://{Path(args.scenario).resolve()}"
        if not args.no_camera:
            where = f", frames -> {args.frames_dir}/" if args.frames_dir else ""
            print(f"  camera           {cam_uri}  (rendered in this process{where})")
            if args.frames_dir:
                args.frames_dir.mkdir(parents=True, exist_ok=True)
            rig.renderer  # noqa: B018 - precompute the room before the clock starts
        sys.stdout.flush()
        t0 = time.monotonic()
        stop_at = rig.duration_s if args.duration is None else min(args.duration, rig.duration_s)
        i = 0
        last = t0
        late = 0
        fps = rig.scenario.camera.fps
        while True:
            el = time.monotonic() - t0
            if el >= stop_at:
                break
            if not args.no_camera and i < rig.n_frames and el >= i / fps:
                frame, _ = rig.frame(i)
                if args.frames_dir:
                    cv2.imwrite(str(args.frames_dir / f"{i:06d}.jpg"), frame.image)
                if time.monotonic() - t0 > (i + 1) / fps:
                    late += 1
                i += 1
                continue
            if time.monotonic() - last >= 1.0:
                last = time.monotonic()
                sent = sum(nd.counters.samples_sent for nd in nodes)
                print(f"t={el:6.1f} s  samples sent to hosts {sent}  frames {i} (late {late})",
                      flush=True)
            nxt = min((i / fps) if not args.no_camera else stop_at, stop_at)
            time.sleep(max(0.0, min(0.05, nxt - (time.monotonic() - t0))))
        print(f"done: {sum(nd.counters.samples_sent for nd in nodes)} samples, {i} frames")
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
    finally:
        for nd in nodes:
            nd.stop()
        shutil.rmtree(link_dir, ignore_errors=True)
    return 0


def main(words: list[str], argv: list[str]) -> int:
    if words[-1] == "render":
        return render_main(argv)
    if words[-1] == "stream":
        return stream_main(argv)
    print(f"kinefuse sim: unknown subcommand {' '.join(words)!r}", file=sys.stderr)
    return 2
