"""``kinefuse bench service``: the service's CPU, latency and memory at the full rig rate.

The rig: five virtual IMU nodes (225 Hz each, the wire protocol over pseudo-terminals) in a
CHILD process, so their own cost is not counted, read by the real serial driver in this process;
the camera: the simulated scenario's rendered 720x576 frames at 25 fps
(:class:`edge.service.rigrun.RigCamera`), in step with the nodes, in two forms: an MJPEG
camera (``fourcc=MJPG``: its own JPEG bytes recorded as they are, decoded only when the fusion
reads a frame's image) and a raw YUYV capture (an analog USB dongle without MJPEG, ``cam+v4l2``
with the default ``fourcc=YUYV``, as the shipped ``systemd/kinefuse.example.toml`` configures:
converted to BGR on read, JPEG-encoded by the recorder). Measured in this process (all
threads: drivers, bus, recorder, fusion):

* ``cpu_record_pct``: ``kinefuse record`` (no fusion), share of one core, with the MJPEG
  camera (the headline, also as ``cpu_record_mjpeg_pct``: what a V4L2 MJPEG camera or dongle
  delivers, its JPEG bytes recorded as they are and never decoded for recording,
  :class:`drivers.camera.common.JpegFrame`); ``cpu_record_raw_pct`` the same with the raw
  YUYV capture of the shipped example config (each frame converted and JPEG-encoded by the
  host: about 8 points more);
* ``sim_nodes_cpu_pct``: the child process running the five virtual nodes, during the MJPEG
  record-only run (the simulator's own cost, not the service's: for reference);
* ``cpu_record_fuse_pct``: ``kinefuse run`` (record and fuse);
* ``latency_p50_ms`` / ``latency_p99_ms``: camera frame reaching the host -> its fused pose
  handed to the recorder, over the frames the fusion took (it skips frames it has no time for;
  ``fused_fps`` says how many it took);
* ``latency_parts_p50_ms`` / ``latency_parts_p99_ms``: the latency split by stage (the bus
  until the IMUs are near the frame time, the queue to the fusion thread, the step with its
  JPEG decode), and ``extrapolated_fraction``: the share of fused frames whose IMU
  orientations were carried forward over samples that had not yet arrived;
* ``rss_mb``: resident memory at the end of the record-and-fuse run.

Start-up is excluded: the record-only runs (and the pump peer) measure after the serial
driver's SYNC warm-up (5.5 s: an exchange every 0.1 s for 5 s after a connect, then every 0.5 s);
the fused run (the N-pose / mounting, the first frames and the camera's DLT calibration) once
the pipeline is calibrated (or after a timeout, then it is included and
``calibrated_before_measure`` says false).

Peers in the same run: ``cpu_pump_pct``, the recorder's own one-thread-per-device pump
(:func:`edge.recorder.pump.pump`) recording the same devices (MJPEG camera) with no bus,
health or supervision, and ``fusion_step_*_ms``, the pipeline's own time per frame (so the
latency's queueing share shows). ``cpu_*_by_thread_pct`` split the CPU by thread role (the
serial driver's threads, the service's readers, bus, fusion, recorder writer), so the owner of
each share is visible. ``machine_load`` is the 1-minute load average at the end (the machine is
shared). The fusion runs under its CPU budget (``fusion.cpu_budget_pct``, reported), so
``cpu_record_fuse_pct`` is bounded by design; ``fused_fps`` says what that budget buys here.

``--soak S`` runs the fault integration test's cycle (disk nearly full, node unplugged, node
rebooted, corrupt link, camera pulled, fusion stalled) over and over for S seconds instead, and
writes its checks (valid logs, every received sample logged or in a dropout record, RSS growth
after warm-up, watchdog pings); exit status 1 when one fails.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

TARGETS = {"cpu_record_pct": 5.0, "cpu_record_fuse_pct": 60.0, "latency_p99_ms": 40.0,
           "rss_mb": 300.0}

_HELP = (__doc__ or "").replace("``", "")  # argparse shows it as plain text


def _node_process(work: str, ready: Any, stop: Any) -> None:
    """Child: render nothing, just run the five virtual nodes until told to stop."""
    from edge.service import rigrun as R

    assets = R.prepare_assets(Path(work), frames=False)
    nodes, epoch = R.start_nodes(assets, Path(work))
    ready.put(({s: n.uri for s, n in nodes.items()}, epoch))
    stop.wait()
    for n in nodes.values():
        n.stop()


def _proc_cpu_s(pid: int | None) -> float:
    """CPU seconds (user + system, all threads) of process ``pid`` so far (Linux /proc)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, TypeError):
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_cpu_s() -> dict[str, float]:
    """CPU seconds (user + system) of this process's live threads, summed by role: the serial
    driver's own threads, the service's IMU reader threads, the camera reader (which decodes the
    JPEG frames, as an MJPEG dongle's driver must), bus, fusion, recorder writer, main."""
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for t in threading.enumerate():
        try:
            with open(f"/proc/self/task/{t.native_id}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except (OSError, TypeError):
            continue
        name = t.name
        role = ("serial driver" if name.startswith("serial-node") else
                "camera reader (decode / colour conversion)"
                if name == "reader-camera" else
                "IMU readers" if name.startswith("reader-") else
                "recorder writer" if name == "kinefuse-recorder" else
                "monitor (main)" if name == "MainThread" else name)
        out[role] = out.get(role, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


_LAST_BREAKDOWN: dict[str, float] = {}


def _cpu_window(fn_ready: Any, seconds: float, tick: Any = None) -> tuple[float, float]:
    """(wall s, process CPU s) over ``seconds``; the per-thread split lands in
    ``_LAST_BREAKDOWN`` (percent of one core per role; threads alive at both ends)."""
    t0, c0, th0 = time.monotonic(), time.process_time(), thread_cpu_s()
    while time.monotonic() - t0 < seconds:
        if tick is not None:
            tick()
        time.sleep(0.1)  # as Service.run polls
    wall, cpu, th1 = time.monotonic() - t0, time.process_time() - c0, thread_cpu_s()
    _LAST_BREAKDOWN.clear()
    _LAST_BREAKDOWN.update({k: round(100 * (v - th0.get(k, 0.0)) / wall, 2)
                            for k, v in th1.items() if k in th0})
    return wall, cpu


def _service(cfg: Any, assets: Any, epoch: int, fuse: bool, camera_mode: str = "mjpeg"
             ) -> tuple[Any, Any]:
    from edge.service import rigrun as R
    from edge.service.assemble import make_recorder, write_dropout
    from edge.service.core import Service, ServiceParts
    from edge.service.fusion import LiveFusion, publish_result
    from edge.service.sdnotify import Notifier

    engine = R.StallableEngine(LiveFusion.from_config(cfg)) if fuse else None
    parts = ServiceParts(recorder=make_recorder(cfg),
                         open_driver=R.rig_open_driver(assets, epoch, camera_mode=camera_mode),
                         engine=engine, publish=publish_result if fuse else None,
                         dropout=write_dropout, notifier=Notifier(env={}))
    return Service(cfg, parts, fuse=fuse), engine


def run_record(cfg: Any, assets: Any, epoch: int, warm_s: float, measure_s: float,
               camera_mode: str = "raw") -> dict[str, Any]:
    svc, _ = _service(cfg, assets, epoch, fuse=False, camera_mode=camera_mode)
    t_start = time.monotonic()
    svc.start()
    try:
        _cpu_window(None, warm_s, svc.poll)
        wall, cpu = _cpu_window(None, measure_s, svc.poll)
    finally:
        svc.shutdown()
    elapsed = time.monotonic() - t_start
    c = svc.counters()
    return {"cpu_pct": 100 * cpu / wall, "elapsed_s": elapsed,
            "received": sum(c.received.values()),
            "inbox_dropped": sum(c.inbox_dropped.values()), "threads": dict(_LAST_BREAKDOWN)}


def run_pump(cfg: Any, assets: Any, epoch: int, warm_s: float, measure_s: float,
             camera_mode: str = "raw") -> dict[str, Any]:
    from edge.recorder.pump import pump
    from edge.service import rigrun as R
    from edge.service.assemble import make_recorder

    rec = make_recorder(cfg)
    rec.start()
    open_driver = R.rig_open_driver(assets, epoch, camera_mode=camera_mode)
    drivers = [open_driver(n, u) for n, u in cfg.device_uris().items()]
    stop = threading.Event()
    threads = [threading.Thread(target=pump, args=(d, rec, stop), daemon=True) for d in drivers]
    for t in threads:
        t.start()
    try:
        _cpu_window(None, warm_s)
        wall, cpu = _cpu_window(None, measure_s)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
        for d in drivers:
            d.close()
        rec.stop()
    return {"cpu_pct": 100 * cpu / wall}


def run_fuse(cfg: Any, assets: Any, epoch: int, warm_max_s: float, measure_s: float
             ) -> dict[str, Any]:
    from edge.service.rigrun import rss_bytes

    svc, engine = _service(cfg, assets, epoch, fuse=True)
    svc.start()
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < warm_max_s:
            svc.poll()
            if engine.inner.pipeline.calibrated and time.monotonic() - t0 > 3.0:
                break
            time.sleep(0.05)
        calibrated = bool(engine.inner.pipeline.calibrated)
        n_lat0 = len(svc.latencies_ns)
        n_parts0 = len(svc.latency_parts_ns)
        n_step0 = len(engine.step_ns)
        fused0 = svc.counters().fused_frames
        ext0 = svc.extrapolated_frames
        wall, cpu = _cpu_window(None, measure_s, svc.poll)
        threads = dict(_LAST_BREAKDOWN)
        rss = rss_bytes()
        lat = np.asarray(list(svc.latencies_ns)[n_lat0:], dtype=np.float64) / 1e6
        steps = np.asarray(engine.step_ns[n_step0:], dtype=np.float64) / 1e6
        steps_cpu = np.asarray(engine.step_cpu_ns[n_step0:], dtype=np.float64) / 1e6
        parts = np.asarray(list(svc.latency_parts_ns)[n_parts0:], dtype=np.float64) / 1e6
        fused = svc.counters().fused_frames - fused0
        extrapolated = svc.extrapolated_frames - ext0  # as logged, once a second
    finally:
        svc.shutdown()
    with open("/proc/self/status") as f:
        hwm = next((int(ln.split()[1]) * 1024 for ln in f if ln.startswith("VmHWM")), 0)
    c = svc.counters()

    def pct(a: Any, q: float) -> float:
        return float(np.percentile(a, q)) if len(a) else float("nan")

    return {"cpu_pct": 100 * cpu / wall, "latency_p50_ms": pct(lat, 50),
            "latency_p99_ms": pct(lat, 99), "fusion_step_p50_ms": pct(steps, 50),
            "fusion_step_p99_ms": pct(steps, 99), "fused_fps": fused / wall,
            # the same steps in the fusion thread's CPU time: wall minus this is waiting
            # (for the GIL, for a core: the machine is shared, for a JPEG decode in progress)
            "fusion_step_cpu_p50_ms": pct(steps_cpu, 50),
            "fusion_step_cpu_p99_ms": pct(steps_cpu, 99),
            # where the latency goes (medians, ms after the frame reached the host)
            "latency_parts_p50_ms": {
                "bus (until every IMU is within the lead of the frame time)":
                    pct(parts[:, 0], 50) if len(parts) else float("nan"),
                "queued for the fusion thread":
                    pct(parts[:, 1] - parts[:, 0], 50) if len(parts) else float("nan"),
                "fusion step incl. JPEG decode, publish":
                    pct(parts[:, 2] - parts[:, 1], 50) if len(parts) else float("nan")},
            # the same split at the 99th percentile of each stage (what the tail is made of)
            "latency_parts_p99_ms": {
                "bus": pct(parts[:, 0], 99) if len(parts) else float("nan"),
                "queue": pct(parts[:, 1] - parts[:, 0], 99) if len(parts) else float("nan"),
                "step": pct(parts[:, 2] - parts[:, 1], 99) if len(parts) else float("nan")},
            # fused frames whose IMU orientations were carried forward over samples that had
            # not arrived yet (LiveFusion.orientations_at), share of the fused frames
            "extrapolated_fraction": extrapolated / fused if fused else float("nan"),
            "skipped_frames": c.skipped_frames, "rss_mb": rss / 1e6, "peak_rss_mb": hwm / 1e6,
            "calibrated_before_measure": calibrated, "warm_s": time.monotonic() - t0 - wall,
            "threads": threads}


def soak(path: Path, seconds: float) -> int:
    """The fault cycle (edge.service.rigrun.fault_cycle) again and again for ``seconds``:
    no crash, valid logs, every received sample accounted for, memory level, watchdog."""
    import logging

    logging.basicConfig(level=logging.ERROR, stream=sys.stderr)
    from edge.service import rigrun as R
    from edge.service.memory import tune_malloc

    tune_malloc()
    work = Path(tempfile.mkdtemp(prefix="kinefuse-soak-"))
    print(f"fault soak, {seconds:.0f} s ...", file=sys.stderr, flush=True)
    fr = R.fault_run(work, seconds, frames_s=2.0)
    acc = R.accounting(fr)
    ref, end, growth = R.rss_growth(fr.report, 8.0)
    msgs = b"\n".join(fr.report.notify).decode()
    c = fr.service.counters()
    out = {
        "duration_s": seconds,
        "faults_applied": len(fr.report.faults_done),
        "cycles": sum(1 for _, n in fr.report.faults_done if n.startswith("fusion stalled")),
        "logs_valid": fr.audit.valid,
        "segments": len(fr.audit.files),
        "accounted": all(n["logged"] + n["dropped"] == n["received"] for n in acc.values()),
        "accounting": acc,
        "rss_mb_after_warmup": ref / 1e6,
        "rss_mb_end": end / 1e6,
        "rss_growth_pct": 100 * growth,
        "ready_after_s": fr.report.ready_after_s,
        "watchdog_pings": msgs.count("WATCHDOG=1"),
        "critical_statuses": sum(1 for st in fr.report.statuses if st.get("ok") is False),
        "reader_restarts": {r.name: r.stats().starts - 1 for r in fr.service.readers.values()},
        "fused_frames": c.fused_frames,
        "skipped_frames": c.skipped_frames,
        "machine_load": os.getloadavg()[0],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2, sort_keys=True))
    for k in ("faults_applied", "cycles", "logs_valid", "accounted", "rss_growth_pct",
              "watchdog_pings", "critical_statuses", "fused_frames", "skipped_frames"):
        print(f"{k:20s} {out[k]}")
    ok = out["logs_valid"] and out["accounted"] and growth < 0.05
    return 0 if ok else 1


def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse bench service", description=_HELP,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", type=Path, required=True, help="write the results here")
    p.add_argument("--quick", action="store_true", help="short runs (under 60 s in all)")
    p.add_argument("--soak", type=float, default=0.0, metavar="S",
                   help="instead: run the fault cycle of the integration test repeatedly for S "
                        "seconds (the longer fault run) and write its checks")
    args = p.parse_args(argv)
    if args.soak:
        return soak(args.json, args.soak)
    import logging

    logging.basicConfig(level=logging.ERROR, stream=sys.stderr)
    from edge.service import rigrun as R
    from edge.service.memory import tune_malloc

    tune_malloc()  # as kinefuse run/record do
    q = args.quick
    t_all = time.monotonic()
    work = Path(tempfile.mkdtemp(prefix="kinefuse-bench-service-"))
    print("rendering the scenario's frames ...", file=sys.stderr, flush=True)
    assets = R.prepare_assets(work)
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Queue(), ctx.Event()
    child = ctx.Process(target=_node_process, args=(str(work), ready, stop), daemon=True)
    child.start()
    out: dict[str, Any] = {"quick": q}
    try:
        uris, epoch = ready.get(timeout=60)
        cfg_rec = R.rig_config(work / "rec", uris, assets.camera_uri, fuse=False, init_file=None)
        cfg_fuse = R.rig_config(work / "fuse", uris, assets.camera_uri, fuse=True,
                                init_file=assets.init_file)
        m = 8.0 if q else 30.0
        # steady state: past the serial driver's SYNC warm-up (an exchange every 0.1 s for
        # the first 5 s after a connect, then every 0.5 s), as the fused run starts measuring
        # after its start-up
        from drivers.imu.serial_node import SerialNodeParams

        warm = SerialNodeParams(port="", name="").sync_warmup_s + 0.5
        m2 = 3.0 if q else 30.0
        print(f"record only, MJPEG camera, {m:.0f} s ...", file=sys.stderr, flush=True)
        sim0 = _proc_cpu_s(child.pid)
        rec_mj = run_record(cfg_rec, assets, epoch, warm, m, "mjpeg")
        sim_pct = 100 * (_proc_cpu_s(child.pid) - sim0) / rec_mj["elapsed_s"]
        print(f"record only, raw YUYV camera, {m2:.0f} s ...", file=sys.stderr, flush=True)
        rec = run_record(cfg_rec, assets, epoch, warm, m2, "raw")
        print(f"peer: recorder pump, MJPEG camera, {m2:.0f} s ...", file=sys.stderr,
              flush=True)
        pump_r = run_pump(cfg_rec, assets, epoch, warm, m2, "mjpeg")
        mf = 12.0 if q else 60.0
        print(f"record and fuse, {mf:.0f} s after start-up ...", file=sys.stderr, flush=True)
        fuse = run_fuse(cfg_fuse, assets, epoch, 12.0 if q else 60.0, mf)
    finally:
        stop.set()
        child.join(10)
    out.update({
        "cpu_record_pct": rec_mj["cpu_pct"],
        "cpu_record_raw_pct": rec["cpu_pct"],
        "cpu_record_mjpeg_pct": rec_mj["cpu_pct"],
        "headline_camera": "MJPEG (cam+v4l2 fourcc=MJPG deinterlace=none: JPEG pass-through, "
                           "decoded only for the frames the fusion takes)",
        "sim_nodes_cpu_pct": sim_pct,
        "cpu_record_fuse_pct": fuse["cpu_pct"],
        "latency_p50_ms": fuse["latency_p50_ms"],
        "latency_p99_ms": fuse["latency_p99_ms"],
        "rss_mb": fuse["rss_mb"],
        "peak_rss_mb": fuse["peak_rss_mb"],
        "fused_fps": fuse["fused_fps"],
        "fusion_step_p50_ms": fuse["fusion_step_p50_ms"],
        "fusion_step_p99_ms": fuse["fusion_step_p99_ms"],
        "fusion_step_cpu_p50_ms": fuse["fusion_step_cpu_p50_ms"],
        "fusion_step_cpu_p99_ms": fuse["fusion_step_cpu_p99_ms"],
        "latency_parts_p50_ms": fuse["latency_parts_p50_ms"],
        "latency_parts_p99_ms": fuse["latency_parts_p99_ms"],
        "extrapolated_fraction": fuse["extrapolated_fraction"],
        "calibrated_before_measure": fuse["calibrated_before_measure"],
        "cpu_pump_pct": pump_r["cpu_pct"],
        "ratio_record_vs_pump": (rec_mj["cpu_pct"] / pump_r["cpu_pct"] if pump_r["cpu_pct"]
                                 else None),
        "inbox_dropped": rec["inbox_dropped"],
        "cpu_record_by_thread_pct": rec["threads"],
        "cpu_record_mjpeg_by_thread_pct": rec_mj["threads"],
        "cpu_record_fuse_by_thread_pct": fuse["threads"],
        "fusion_cpu_budget_pct": cfg_fuse.fusion.cpu_budget_pct,
        "machine_load": os.getloadavg()[0],
        "cpu_count": os.cpu_count(),
        "rig": "5 x 225 Hz IMU nodes over ptys + 720x576 25 fps camera (record: raw YUYV "
               "and MJPEG; record and fuse: MJPEG)",
        "targets": TARGETS,
        "wall_s": time.monotonic() - t_all,
    })
    out["targets_met"] = {k: bool(out[k] < v) for k, v in TARGETS.items()}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2, sort_keys=True))
    for k in ("cpu_record_pct", "cpu_record_raw_pct", "cpu_pump_pct", "sim_nodes_cpu_pct",
              "cpu_record_fuse_pct",
              "latency_p50_ms", "latency_p99_ms", "fusion_step_p50_ms", "fusion_step_p99_ms",
              "fusion_step_cpu_p50_ms", "fusion_step_cpu_p99_ms", "fused_fps",
              "extrapolated_fraction", "rss_mb",
              "machine_load"):
        v = out[k]
        tgt = f"  (target < {TARGETS[k]:g}: {'met' if out['targets_met'][k] else 'NOT met'})" \
            if k in TARGETS else ""
        print(f"{k:24s} {v:8.2f}{tgt}")
    print("latency p50 by stage (ms): " + ", ".join(
        f"{k} {v:.1f}" for k, v in out["latency_parts_p50_ms"].items()))
    print("latency p99 by stage (ms): " + ", ".join(
        f"{k} {v:.1f}" for k, v in out["latency_parts_p99_ms"].items()))
    split = ", ".join(f"{k} {v:.1f}" for k, v in sorted(
        out["cpu_record_mjpeg_by_thread_pct"].items(), key=lambda kv: -kv[1]))
    print(f"record-only CPU by thread, MJPEG camera (% of a core): {split}")
    split = ", ".join(f"{k} {v:.1f}" for k, v in sorted(out["cpu_record_by_thread_pct"].items(),
                                                         key=lambda kv: -kv[1]))
    print(f"record-only CPU by thread, raw camera (% of a core): {split}")
    return 0
