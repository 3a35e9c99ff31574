"""``kinefuse bench proto --json FILE [--quick]``: wire-protocol decode speed, pty throughput and
clock-sync accuracy, with peers measured in the same run.

- ``decode_frames_per_s``: :class:`firmware_proto.codec.Decoder` on one core, SAMPLE frames of one
  sample each (the rig's worst case: 5 nodes x 225 Hz = 1,125 frames/s), fed in 4 KiB chunks;
  median of repeats. Peer: the same work with a compiled COBS decoder (``corncobs``, Rust, or
  ``cobs``, C: split on 0x00, ``decode``, ``crc_hqx``, ``struct``),
  ``peer_compiled_cobs_frames_per_s``.
- ``pty_frames_per_s``: frames written into a pty master by a thread as fast as the pty takes them,
  read through pyserial on the slave and decoded.
- ``sync_rms_us`` / ``sync_p99_us``: timestamp error of the clock fit (:mod:`edge.clock`) on the
  simulated link of :func:`drivers.sim.node_clock.simulate_sync` with 1 ms mean exponential
  jitter per direction and 50 ppm skew, SYNC at the serial driver's default period, over
  every sample after the initial sync burst (the first 5 s included); ``*_steady_*`` after
  15 s. Peer: the NTP-style midpoint regression over the lowest-round-trip quarter
  (``method="midpoint"``) on the same exchanges.
- ``pty_sync_rms_us``: the same error for real, one virtual node over a pty with 1 ms sync jitter
  and the serial driver, against the node's ground truth.

Targets (issue #2): decode >= 100,000 frames/s, sync RMS <= 100 us.
"""

from __future__ import annotations

import argparse
import binascii
import json
import os
import platform
import statistics
import struct
import sys
import threading
import time
import tty
from pathlib import Path
from typing import Any

import numpy as np

from drivers.sim.node_clock import simulate_sync
from drivers.sim.virtual_node import SyntheticMotion
from edge.clock import ClockFitParams
from firmware_proto.codec import Decoder, encode, make
from firmware_proto.messages import HEADER_FMT, HEADER_SIZE, PROTOCOL_VERSION

TARGET_DECODE = 100_000.0
TARGET_SYNC_RMS_US = 100.0


def sample_frames(n_frames: int, spf: int, seed: int = 0) -> bytes:
    """``n_frames`` SAMPLE frames of realistic counts (synthetic motion), concatenated."""
    motion = SyntheticMotion(seed=seed)
    blk = motion(0, int(n_frames * spf * 1e9 / motion.odr_hz) + 1)
    recs = [(int(blk.t_true_ns[i] // 1000) & 0xFFFFFFFF, *blk.acc[i].tolist(),
             *blk.gyro[i].tolist(), *blk.mag[i].tolist(), 1500, int(blk.flags[i]))
            for i in range(n_frames * spf)]
    return b"".join(
        encode(make("SAMPLE", node=3, seq=k & 0xFFFF, items=recs[k * spf:(k + 1) * spf]))
        for k in range(n_frames))


def _time_decode(stream: bytes, chunk: int = 4096) -> tuple[float, int]:
    d = Decoder()
    n = 0
    t = time.perf_counter()
    for i in range(0, len(stream), chunk):
        n += len(d.feed(stream[i:i + chunk]))
    return time.perf_counter() - t, n


def _peer_cobs() -> tuple[str, Any] | None:
    """The compiled COBS peer the bench extra installed: Rust ``corncobs`` or C ``cobs``."""
    try:
        import corncobs

        return "corncobs (Rust)", corncobs
    except ImportError:
        pass
    try:
        from cobs import cobs

        return "cobs (C)", cobs
    except ImportError:
        return None


def _time_peer(stream: bytes, cobs: Any, chunk: int = 4096) -> tuple[float, int]:
    """The same decode with a compiled COBS (no error counting, no resync beyond split)."""
    header = struct.Struct(HEADER_FMT)
    rec = struct.Struct("<I10hB")
    n = 0
    buf = b""
    t = time.perf_counter()
    for i in range(0, len(stream), chunk):
        parts = (buf + stream[i:i + chunk]).split(b"\x00")
        buf = parts.pop()
        for p in parts:
            if not p:
                continue
            try:
                raw = cobs.decode(p)
            except cobs.DecodeError:
                continue
            if binascii.crc_hqx(raw[:-2], 0xFFFF) != raw[-2] | (raw[-1] << 8):
                continue
            ver, typ, node, seq = header.unpack_from(raw)
            if ver != PROTOCOL_VERSION:
                continue
            count = raw[HEADER_SIZE]
            start = HEADER_SIZE + 1
            _ = (typ, node, seq, list(rec.iter_unpack(raw[start:start + count * rec.size])))
            n += 1
    return time.perf_counter() - t, n


def bench_decode(n_frames: int, repeats: int) -> dict[str, Any]:
    out: dict[str, Any] = {"decode_frames": n_frames, "decode_repeats": repeats}
    s1 = sample_frames(n_frames, 1)
    s3 = sample_frames(n_frames // 3, 3, seed=1)
    ours, peer, ours3 = [], [], []
    found = _peer_cobs()
    for _ in range(repeats):  # interleaved, so machine load hits both alike
        dt, n = _time_decode(s1)
        assert n == n_frames
        ours.append(n / dt)
        if found is not None:
            dt, n = _time_peer(s1, found[1])
            assert n == n_frames
            peer.append(n / dt)
        dt, n = _time_decode(s3)
        ours3.append(3 * n / dt)
    msg = make("SAMPLE", node=1, seq=1, items=[(1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 0)])
    t = time.perf_counter()
    for _ in range(n_frames // 4):
        encode(msg)
    enc = (n_frames // 4) / (time.perf_counter() - t)
    out.update(
        decode_frames_per_s=round(statistics.median(ours)),
        decode_frames_per_s_runs=[round(x) for x in ours],
        decode_samples_per_s_spf3=round(statistics.median(ours3)),
        encode_frames_per_s=round(enc),
        peer=found[0] if found else "none installed (bench extra: corncobs or cobs)",
        peer_compiled_cobs_frames_per_s=round(statistics.median(peer)) if peer else None,
        decode_ratio_vs_peer=(round(statistics.median(ours) / statistics.median(peer), 3)
                              if peer else None),
        wire_bytes_per_frame_spf1=round(len(s1) / n_frames, 1),
        wire_bytes_per_sample_spf3=round(len(s3) / (3 * (n_frames // 3)), 1),
    )
    return out


def bench_pty(seconds: float) -> dict[str, Any]:
    import serial

    frames = sample_frames(3000, 1)
    n_per = 3000
    master, slave = os.openpty()
    tty.setraw(slave)
    port = serial.serial_for_url(os.ttyname(slave), baudrate=921600, timeout=0.05)
    stop = threading.Event()
    written = [0]

    def writer() -> None:
        view = memoryview(frames)
        while not stop.is_set():
            off = 0
            while off < len(view) and not stop.is_set():
                off += os.write(master, view[off:off + 4096])
            written[0] += n_per

    th = threading.Thread(target=writer, daemon=True)
    d = Decoder()
    n = 0
    th.start()
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        data = port.read(max(1, port.in_waiting))
        n += len(d.feed(data))
    dt = time.perf_counter() - t0
    stop.set()
    # unblock the writer and clean up
    try:
        while port.in_waiting:
            port.read(port.in_waiting)
    except Exception:  # the benchmark is over; cleanup errors do not matter
        pass
    th.join(timeout=2)
    port.close()
    os.close(master)
    os.close(slave)
    return {"pty_frames_per_s": round(n / dt), "pty_decoder_errors": sum(d.errors.values()),
            "pty_seconds": round(dt, 2)}


def bench_sync(duration_s: float, seeds: int) -> dict[str, Any]:
    from drivers.imu.serial_node import SerialNodeParams

    period = SerialNodeParams(port="", name="").sync_period_s  # the serial driver's default
    res: dict[str, Any] = {"sync_duration_s": duration_s, "sync_seeds": seeds,
                           "sync_period_s": period,
                           "sync_link": "per-direction delay 0.1 ms + exponential(mean 1 ms); "
                                        f"SYNC every 0.1 s for 5 s then {period:g} s (the "
                                        "serial driver's default); skew +50 ppm"}
    for label, params in (("", ClockFitParams()),
                          ("_midpoint_peer", ClockFitParams(method="midpoint"))):
        errs, steady, skews, t_cpu, n_ex = [], [], [], 0.0, 0
        for seed in range(seeds):
            t = time.process_time()
            r = simulate_sync(duration_s, skew_ppm=50.0, seed=seed, params=params,
                              period_s=period)
            t_cpu += time.process_time() - t
            n_ex += len(r.exchanges)
            e = r.errors_ns / 1e3
            errs.append(e)
            steady.append(e[r.probe_t_s > 15.0])
            fit = r.fits[-1]
            skews.append(fit.skew_ppm if fit else float("nan"))
        e = np.concatenate(errs)
        s = np.concatenate(steady)
        res[f"sync_rms_us{label}"] = round(float(np.sqrt(np.mean(e**2))), 1)
        res[f"sync_p99_us{label}"] = round(float(np.percentile(np.abs(e), 99)), 1)
        res[f"sync_steady_rms_us{label}"] = round(float(np.sqrt(np.mean(s**2))), 1)
        res[f"sync_steady_p99_us{label}"] = round(float(np.percentile(np.abs(s), 99)), 1)
        res[f"sync_skew_err_ppm_median{label}"] = round(float(np.median(np.abs(
            np.array(skews) - 50.0))), 2)
        # simulation included, so an upper bound of the fit's cost
        res[f"sync_cpu_ms_per_exchange{label}"] = round(1e3 * t_cpu / n_ex, 3)
    return res


def bench_pty_sync(seconds: float) -> dict[str, Any]:
    from drivers.imu.serial_node import SerialNodeDriver
    from drivers.sim.node_clock import NodeClockParams
    from drivers.sim.virtual_node import NodeFaults, VirtualNode, VirtualNodeParams

    vp = VirtualNodeParams(name="bench", node_id=1,
                           clock=NodeClockParams(offset_us=123_456_789, skew_ppm=50.0,
                                                 jitter_us=2.0),
                           faults=NodeFaults(sync_jitter_us=1000.0))
    with VirtualNode(vp) as node:
        drv = SerialNodeDriver(node.uri)
        with drv:
            got = []
            t0 = time.monotonic()
            while time.monotonic() - t0 < seconds:
                got += drv.read(0.1)
            st = drv.stats()
        err = np.array([s.t_sample_ns - node.true_host_ns(s.t_device_us) for s in got[225:]]) / 1e3
    return {"pty_sync_rms_us": round(float(np.sqrt(np.mean(err**2))), 1),
            "pty_sync_p99_us": round(float(np.percentile(np.abs(err), 99)), 1),
            "pty_sync_seconds": seconds, "pty_sync_samples": len(got),
            "pty_sync_skew_ppm": round(st.fit.skew_ppm, 2) if st.fit else None}


def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse bench proto",
                                description=(__doc__ or "").replace("``", ""),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", type=Path, required=True, help="where to write the results")
    p.add_argument("--quick", action="store_true", help="a run under 30 s")
    args = p.parse_args(argv)
    q = args.quick
    t0 = time.monotonic()
    res: dict[str, Any] = {"benchmark": "proto", "quick": q, "python": sys.version.split()[0],
                           "machine": platform.machine(), "cpus": os.cpu_count(),
                           "protocol_version": f"{PROTOCOL_VERSION:#06x}"}
    print("decode ...", flush=True)
    res.update(bench_decode(60_000 if q else 300_000, 3 if q else 7))
    print("pty ...", flush=True)
    res.update(bench_pty(1.5 if q else 5.0))
    print("clock sync (simulated link) ...", flush=True)
    res.update(bench_sync(90.0 if q else 300.0, 2 if q else 5))
    print("clock sync (virtual node over a pty) ...", flush=True)
    res.update(bench_pty_sync(6.0 if q else 20.0))
    res["targets"] = {"decode_frames_per_s": TARGET_DECODE, "sync_rms_us": TARGET_SYNC_RMS_US}
    res["met"] = {"decode_frames_per_s": res["decode_frames_per_s"] >= TARGET_DECODE,
                  "sync_rms_us": res["sync_rms_us"] <= TARGET_SYNC_RMS_US}
    res["wall_s"] = round(time.monotonic() - t0, 1)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(res, indent=2) + "\n")
    for k in ("decode_frames_per_s", "peer", "peer_compiled_cobs_frames_per_s",
              "decode_ratio_vs_peer",
              "pty_frames_per_s", "sync_rms_us", "sync_p99_us", "sync_rms_us_midpoint_peer",
              "sync_p99_us_midpoint_peer", "pty_sync_rms_us"):
        print(f"  {k:28s} {res[k]}")
    print(f"targets met: {res['met']}  ({res['wall_s']} s) -> {args.json}")
    return 0
