"""``kinefuse nodes demo``: five virtual IMU nodes over pseudo-terminals into the host.

Each node (torso, both upper arms, both forearms) runs the wire protocol on its own pty with its
own imperfect clock (offset, skew within +-100 ppm, timestamp jitter); the host opens each with
the real serial driver (``imu+serial://``), which handshakes, configures, streams, decodes and
clock-syncs. Unless ``--clean``, faults are injected as in a real session: frame loss on one node,
bit errors on another, a reboot and an unplug halfway through. The summary table shows per node
the sample rate, drops, decoder errors, reboots and reconnects, the fitted clock offset and skew
(and the true skew), the fit residual and the error of the sample timestamps against the
simulation's ground truth. ``--out DIR`` also writes ``nodes_summary.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from drivers.errors import DriverError
from drivers.imu.serial_node import SerialNodeDriver
from drivers.sim.node_clock import NodeClockParams
from drivers.sim.virtual_node import NodeFaults, VirtualNode, VirtualNodeParams
from edge.types import SEGMENTS, EventKind, ImuSample

#: (skew ppm, clock offset us, faults) per segment: a mix a clinic would see.
_CLOCKS = {
    "torso": (38.0, 1_200_000_000),
    "left_upper_arm": (-72.0, 35_000_000),
    "left_forearm": (95.0, (1 << 32) - 4_000_000),  # wraps 4 s into the run
    "right_upper_arm": (-15.0, 2_900_000_000),
    "right_forearm": (61.0, 700_000),
}


def _faults(seg: str, clean: bool) -> NodeFaults:
    if clean:
        return NodeFaults()
    return {"left_upper_arm": NodeFaults(loss_prob=0.01),
            "right_upper_arm": NodeFaults(corrupt_prob=0.01)}.get(seg, NodeFaults())


def run(seconds: float, clean: bool = False, seed: int = 1,
        progress: Any = None) -> dict[str, Any]:
    """Run the demo; returns the summary (see :func:`main`). Raises DriverError."""
    link_dir = Path(tempfile.mkdtemp(prefix="kinefuse-nodes-"))
    nodes: dict[str, VirtualNode] = {}
    drivers: dict[str, SerialNodeDriver] = {}
    samples: dict[str, list[ImuSample]] = {s: [] for s in SEGMENTS}
    events: list[dict[str, Any]] = []
    try:
        for i, seg in enumerate(SEGMENTS):
            skew, offset = _CLOCKS[seg]
            params = VirtualNodeParams(
                name=seg, node_id=i + 1, serial=0x4B460100 + i, seed=seed * 100 + i,
                clock=NodeClockParams(offset_us=offset, skew_ppm=skew, jitter_us=2.0),
                faults=_faults(seg, clean))
            nodes[seg] = VirtualNode(params, link_dir=link_dir).start()
        t0 = time.monotonic_ns()
        for seg, node in nodes.items():
            drv = SerialNodeDriver(node.uri)
            drv.open()
            drivers[seg] = drv
        t_start = time.monotonic()
        faults_done: set[str] = set()
        next_progress = t_start + 1.0
        while (now := time.monotonic()) - t_start < seconds:
            frac = (now - t_start) / seconds
            if not clean and frac > 0.4 and "reboot" not in faults_done:
                nodes["left_forearm"].reboot()
                faults_done.add("reboot")
            if not clean and frac > 0.6 and "unplug" not in faults_done:
                nodes["right_forearm"].unplug(min(1.0, 0.1 * seconds))
                faults_done.add("unplug")
            for seg, drv in drivers.items():
                samples[seg] += drv.read(0.005)
                for e in drv.poll_events():
                    if e.kind not in (EventKind.CLOCK_FIT, EventKind.STATUS, EventKind.DROPS):
                        events.append({"t_s": round((e.t_ns - t0) / 1e9, 3), "node": e.source,
                                       "kind": e.kind.value, "message": e.message})
            if progress is not None and now >= next_progress:
                next_progress += 1.0
                progress(now - t_start, sum(len(v) for v in samples.values()))
        elapsed = time.monotonic() - t_start
        rows = [_row(seg, drivers[seg], nodes[seg], samples[seg]) for seg in SEGMENTS]
    finally:
        for drv in drivers.values():
            drv.close()
        for node in nodes.values():
            node.stop()
        try:
            link_dir.rmdir()
        except OSError:
            pass
    crashed = [f"{s}: {n.error!r}" for s, n in nodes.items() if n.error is not None]
    if crashed:
        raise DriverError("virtual node(s) crashed: " + "; ".join(crashed))
    return {"seconds": round(elapsed, 3), "clean": clean, "nodes": rows, "events": events}


def _row(seg: str, drv: SerialNodeDriver, node: VirtualNode,
         got: list[ImuSample]) -> dict[str, Any]:
    st = drv.stats()
    fit = st.fit
    # Timestamp error against the ground truth of the boot that produced each sample (the
    # boots' clocks differ by far more than any error), skipping the first second of each boot.
    err = []
    first_recv: dict[int, int] = {}
    for smp in got:
        errs = {b: smp.t_sample_ns - node.true_host_ns(smp.t_device_us, b)
                for b in range(node.params.boot_count, node.boot_count + 1)}
        boot = min(errs, key=lambda b: abs(errs[b]))
        first = first_recv.setdefault(boot, smp.t_recv_ns)
        if smp.t_recv_ns >= first + 1_000_000_000:
            err.append(errs[boot])
    err_us = np.array(err, dtype=np.float64) / 1e3
    c = node.counters
    return {
        "node": seg,
        "samples": st.samples,
        "rate_hz": _rate(got),
        "frames_lost": st.frames_lost,
        "samples_lost": st.samples_lost,
        "bad_frames": sum(st.decoder_errors.values()),
        "decoder_errors": {k: v for k, v in st.decoder_errors.items() if v},
        "reboots": st.reboots,
        "reconnects": st.reconnects,
        "sync_exchanges": st.sync_exchanges,
        "offset_s": fit.offset_ns / 1e9 if fit else None,
        "skew_ppm": round(fit.skew_ppm, 2) if fit else None,
        "true_skew_ppm": node.params.clock.skew_ppm,
        "skew_fitted": bool(fit.skew_fitted) if fit else False,
        "residual_us": round(fit.residual_rms_ns / 1e3, 1) if fit else None,
        "sync_err_rms_us": round(float(np.sqrt(np.mean(err_us**2))), 1) if len(err_us) else None,
        "sync_err_max_us": round(float(np.max(np.abs(err_us))), 1) if len(err_us) else None,
        "truth": {"frames_sent": c.frames_sent, "frames_lost_injected": c.frames_lost_injected,
                  "frames_lost_tx_full": c.frames_lost_tx_full,
                  "frames_corrupted": c.frames_corrupted,
                  "samples_lost_unplugged": c.samples_lost_unplugged, "reboots": c.reboots,
                  "unplugs": c.unplugs},
    }


def _rate(got: list[ImuSample]) -> float:
    """Samples per second of host time over the samples received (gaps included)."""
    if len(got) < 2:
        return 0.0
    span = (got[-1].t_sample_ns - got[0].t_sample_ns) / 1e9
    return round((len(got) - 1) / span, 1) if span > 0 else 0.0


def _fmt(v: Any, spec: str = "") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return format(v, spec)


def render_table(summary: dict[str, Any]) -> str:
    cols = [("node", "node", "<15", ""), ("samples", "samples", ">7", "d"),
            ("rate_hz", "rate Hz", ">7", ".1f"), ("frames_lost", "lost fr", ">7", "d"),
            ("samples_lost", "lost smp", ">8", "d"), ("bad_frames", "bad fr", ">6", "d"),
            ("reboots", "reboot", ">6", "d"), ("reconnects", "replug", ">6", "d"),
            ("offset_s", "clock offset s", ">15", "+.6f"), ("skew_ppm", "skew ppm", ">8", "+.1f"),
            ("true_skew_ppm", "(true)", ">7", "+.1f"), ("residual_us", "resid us", ">8", ".1f"),
            ("sync_err_rms_us", "err rms us", ">10", ".1f")]
    head = "  ".join(format(title, align) for _, title, align, _ in cols)
    lines = [head, "-" * len(head)]
    for r in summary["nodes"]:
        lines.append("  ".join(format(_fmt(r[key], spec), align) for key, _, align, spec in cols))
    return "\n".join(lines)


def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse " + " ".join(words),
                                description=(__doc__ or "").replace("``", ""),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=8.0, help="how long to stream (default 8)")
    p.add_argument("--out", type=Path, default=None, help="folder for nodes_summary.json")
    p.add_argument("--clean", action="store_true", help="no injected faults")
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    if not 2.0 <= args.seconds <= 3600:
        p.error(f"--seconds must be within 2..3600, got {args.seconds:g}")
    print(f"five virtual IMU nodes over ptys, {args.seconds:g} s"
          f"{' (no faults)' if args.clean else ' (with loss, bit errors, a reboot and an unplug)'}",
          flush=True)
    lock = threading.Lock()

    def progress(t: float, n: int) -> None:
        with lock:
            print(f"  {t:4.0f} s  {n:6d} samples", flush=True)

    try:
        summary = run(args.seconds, clean=args.clean, seed=args.seed, progress=progress)
    except DriverError as exc:
        print(f"kinefuse nodes demo: {exc}", file=sys.stderr)
        return 1
    print()
    print(render_table(summary))
    if summary["events"]:
        print("\nevents:")
        for e in summary["events"]:
            print(f"  {e['t_s']:7.3f} s  {e['node']:<15} {e['kind']:<12} {e['message']}")
    print("\nclock offset = host monotonic time minus node time at the fit's reference; err rms ="
          " sample time stamps vs the simulation's truth, after the first second.")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / "nodes_summary.json"
        path.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"summary: {path}")
    return 0
