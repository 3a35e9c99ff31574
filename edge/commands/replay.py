"""``kinefuse replay LOG --out FILE``: re-run the fusion offline on a recorded session.

LOG is one ``.mcap`` segment or a session directory. Its IMU samples and camera frames are read
back through the replay backends (``imu+replay://``, ``cam+replay://``), exactly the values the
live drivers yielded, merged into one stream in sample-time order, and fed to the same fusion
engine the service runs live, but without ever skipping a frame. The fused poses, 2D joints and
gate decisions are written to FILE (MCAP, opens in Foxglove beside the original).

Deterministic: the same log (and configuration) gives the same output file, byte for byte: one
thread, a total order on the inputs (sample time, then source, then arrival), the output's clock
anchored at the input's session anchor, and nothing dropped (the writer is waited for).

The fusion parameters come from ``--config`` when given, else from the configuration attached
to the log (``kinefuse.toml``), else from the defaults.
"""

from __future__ import annotations

import argparse
import heapq
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from edge.config import Config, ConfigError, load_config, parse_set, parse_toml, resolve
from edge.types import Frame, ImuSample


class ReplayError(Exception):
    """The log cannot be replayed (no IMU data, unreadable files)."""

_HELP = (__doc__ or "").replace("``", "")  # argparse shows it as plain text


def log_inventory(files: list[Path]) -> tuple[list[str], str | None, int, dict[str, str]]:
    """(IMU nodes, camera topic or None, number of frames, session metadata) of a log."""
    from mcap.reader import make_reader

    from edge.recorder.reading import session_metadata

    nodes: set[str] = set()
    cam_topic = None
    n_frames = 0
    for f in files:
        with f.open("rb") as fh:
            summary = make_reader(fh).get_summary()
        if summary is None:
            raise ReplayError(f"{f}: no summary (run `kinefuse log recover` on it first)")
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        for cid, ch in summary.channels.items():
            n = counts.get(cid, 0)
            if ch.topic.startswith("/imu/") and n:
                nodes.add(ch.topic[len("/imu/"):])
            if ch.topic in ("/camera/image", "/camera/image_raw") and n:
                cam_topic = ch.topic
                n_frames += n
    meta = session_metadata(files[0]).get("kinefuse.session", {})
    from edge.types import SEGMENTS

    ordered = [s for s in SEGMENTS if s in nodes] + sorted(nodes - set(SEGMENTS))
    return ordered, cam_topic, n_frames, meta


def attached_config(files: list[Path]) -> str | None:
    from mcap.reader import make_reader

    with files[0].open("rb") as fh:
        for att in make_reader(fh).iter_attachments():
            if att.name.endswith(".toml"):
                return bytes(att.data).decode("utf-8")
    return None


def _drain_imu(drv: Any) -> Iterator[ImuSample]:
    while True:
        got = drv.read(1.0)
        if got:
            yield from got
        elif drv.eof:
            return


def _drain_cam(drv: Any) -> Iterator[Frame]:
    while True:
        got = drv.read(1.0)
        if got is not None:
            yield got
        elif drv.eof:
            return


def merged(iters: list[Iterator[Any]]) -> Iterator[Any]:
    """k-way merge by (t_sample_ns, source index, position): a total, repeatable order."""
    heap: list[tuple[int, int, int, Any]] = []
    counters = [0] * len(iters)
    for i, it in enumerate(iters):
        first = next(it, None)
        if first is not None:
            heap.append((first.t_sample_ns, i, 0, first))
    heapq.heapify(heap)
    while heap:
        _, i, _, item = heapq.heappop(heap)
        yield item
        nxt = next(iters[i], None)
        if nxt is not None:
            counters[i] += 1
            heapq.heappush(heap, (nxt.t_sample_ns, i, counters[i], nxt))


class Progress:
    """A one-line progress bar on stderr (only when stderr is a terminal, or forced)."""

    def __init__(self, total: int, enabled: bool, label: str = "replay") -> None:
        self.total = max(1, total)
        self.enabled = enabled
        self.label = label
        self.t0 = time.monotonic()
        self._last = 0.0

    def update(self, done: int, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < 0.2:
            return
        self._last = now
        frac = min(1.0, done / self.total)
        width = 30
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        el = now - self.t0
        eta = el / frac - el if frac > 0 else float("nan")
        sys.stderr.write(f"\r{self.label} [{bar}] {done}/{self.total} frames "
                         f"{100 * frac:5.1f}%  {el:5.1f}s elapsed  eta {eta:5.1f}s ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


def replay(log: Path, out: Path, cfg: Config, *, progress: bool = False,
           engine: Any = None, publish: Any = None) -> dict[str, Any]:
    """Re-run the fusion on ``log`` into ``out``; returns counts. Raises ReplayError,
    LogFormatError (unreadable log) or RecorderError (cannot write ``out``)."""
    from drivers.registry import open_camera, open_imu
    from edge.recorder.reading import log_files
    from edge.recorder.recorder import Recorder
    from edge.service.assemble import make_engine, recorder_config, session_metadata

    files = log_files(log)
    nodes, cam_topic, n_frames, meta = log_inventory(files)
    if not nodes:
        raise ReplayError(f"{log}: no IMU samples to replay")
    if engine is None:
        from edge.service.fusion import publish_result

        engine = make_engine(cfg)
        publish = publish_result
    src = log.resolve()
    drivers: list[Any] = [open_imu(f"imu+replay://{src}?batch=512#{n}") for n in nodes]
    if cam_topic is not None:
        drivers.append(open_camera(f"cam+replay://{src}"))
    try:
        mono = int(meta.get("mono_anchor_ns", "0"))
        utc = int(meta.get("utc_anchor_ns", "0"))
    except ValueError as exc:
        raise ReplayError(f"{log}: bad session anchor in metadata: {exc}") from exc
    tmp = Path(tempfile.mkdtemp(prefix=".replay-", dir=out.parent))
    base = recorder_config(cfg)
    from dataclasses import replace

    rcfg = replace(base, directory=tmp, name="replay", salvage_on_start=False,
                   segment_max_bytes=1 << 62, segment_max_s=1e12, free_space_floor_bytes=0,
                   total_size_cap_bytes=0, queue_max_items=1 << 30, queue_max_bytes=1 << 40)
    md = replace(session_metadata(cfg), software={"replay_of": meta.get("session_id", str(log))})
    # A constant clock at the input's anchor: the output's names, metadata and record times
    # depend only on the input, not on when or how fast the replay ran.
    rec = Recorder(rcfg, md, clock_ns=lambda: mono, utc_ns=lambda: utc)
    bar = Progress(n_frames, progress)
    counts = {"imu": 0, "frames": 0, "fused": 0}
    try:
        for d in drivers:
            d.open()
        iters: list[Iterator[Any]] = [_drain_imu(d) for d in drivers[:len(nodes)]]
        if cam_topic is not None:
            iters.append(_drain_cam(drivers[-1]))
        rec.start()
        for item in merged(iters):
            if isinstance(item, Frame):
                counts["frames"] += 1
                result = engine.on_frame(item)
                if result is not None:
                    publish(rec, item, result)
                    counts["fused"] += 1
                bar.update(counts["frames"])
            else:
                engine.on_imu(item)
                counts["imu"] += 1
        status = rec.stop()
        bar.update(counts["frames"], force=True)
        bar.close()
        if status.dropped_total:
            raise ReplayError(f"the output recorder dropped {status.dropped_total} records: "
                              f"{status.dropped}")
        segs = sorted(tmp.glob("*.mcap"))
        if len(segs) != 1:
            raise ReplayError(f"expected one output segment, got {[s.name for s in segs]}")
        shutil.move(str(segs[0]), out)
    finally:
        for d in drivers:
            d.close()
        rec.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    return counts


def _config_for(log: Path, path: Path | None, overrides: dict[str, str]) -> Config:
    from edge.recorder.reading import log_files

    over = {"fusion.enabled": "true", **overrides}
    if path is not None:
        return load_config(path, overrides=over)
    text = attached_config(log_files(log))
    data = parse_toml(text, f"{log} (attached kinefuse.toml)") if text else {}
    data.pop("service", None)  # the live service's socket paths do not matter offline
    return resolve(data, {}, over)


def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse replay", description=_HELP,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", type=Path, help="an .mcap segment or a session directory")
    p.add_argument("--out", type=Path, required=True, help="the output .mcap file")
    p.add_argument("--config", type=Path, help="fusion parameters (default: the log's own)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a configuration key, e.g. fusion.tracker=ivt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    args = p.parse_args(argv)
    from edge.recorder.errors import LogFormatError, RecorderError

    if args.out.exists() and not args.force:
        print(f"kinefuse replay: {args.out} exists (use --force to overwrite)", file=sys.stderr)
        return 2
    try:
        cfg = _config_for(args.log, args.config, parse_set(args.set))
    except (ConfigError, LogFormatError) as exc:
        print(f"kinefuse replay: {exc}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    try:
        counts = replay(args.log, args.out, cfg, progress=not args.no_progress)
    except (ReplayError, LogFormatError, RecorderError) as exc:
        print(f"kinefuse replay: {exc}", file=sys.stderr)
        return 1
    dt = time.monotonic() - t0
    print(f"{args.out}: {counts['fused']} fused poses from {counts['frames']} frames and "
          f"{counts['imu']} IMU samples in {dt:.1f} s")
    return 0
