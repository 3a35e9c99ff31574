"""``kinefuse run`` (record and fuse), ``kinefuse record`` (record only), ``kinefuse status``.

``run`` and ``record`` are the service: they open every device in the configuration, record
everything to MCAP segments in ``recorder.dir`` and (``run``) fuse live. Under systemd they talk
to the manager through ``$NOTIFY_SOCKET`` (READY once every device delivered data, WATCHDOG while
the service's own loops are healthy, STATUS with a one-line summary). SIGTERM or Ctrl-C finishes
the active log segment cleanly. ``status`` asks a running service over its status socket.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

from edge.config import ConfigError, load_config, parse_set

_HELP = (__doc__ or "").replace("``", "")  # argparse shows it as plain text

DEFAULT_CONFIG = Path("/etc/kinefuse/kinefuse.toml")


def _setup_logging(verbose: bool) -> None:
    # Under systemd stderr goes to the journal, which stamps time itself.
    journal = bool(os.environ.get("JOURNAL_STREAM"))
    fmt = "%(levelname)s %(name)s: %(message)s" if journal else \
        "%(asctime)s %(levelname)s %(name)s: %(message)s"
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format=fmt,
                        stream=sys.stderr)


def _service_main(words: list[str], argv: list[str]) -> int:
    fuse = words[0] == "run"
    p = argparse.ArgumentParser(prog=f"kinefuse {words[0]}", description=_HELP,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG,
                   help=f"TOML configuration (default {DEFAULT_CONFIG})")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a configuration key (repeatable), e.g. recorder.dir=/mnt/x")
    p.add_argument("--log-dir", type=Path, help="same as --set recorder.dir=DIR")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--verbose", "-v", action="store_true")
    args = p.parse_args(argv)
    _setup_logging(args.verbose)
    try:
        overrides: dict[str, Any] = parse_set(args.set)
        if args.log_dir is not None:
            overrides["recorder.dir"] = str(args.log_dir)
        if not fuse:
            overrides["fusion.enabled"] = "false"
        cfg = load_config(args.config, overrides=overrides)
    except ConfigError as exc:
        print(f"kinefuse {words[0]}: {exc}", file=sys.stderr)
        return 2
    if fuse and not cfg.fusion.enabled:
        print("kinefuse run: fusion.enabled is false in the configuration; recording only "
              "(this is what 'kinefuse record' does)", file=sys.stderr)

    from edge.recorder.errors import RecorderError
    from edge.service.assemble import build_service
    from edge.service.core import ServiceError
    from edge.service.memory import tune_malloc

    tune_malloc()  # frames stay on mmap: the resident size follows what is in use

    try:
        svc = build_service(cfg, fuse=cfg.fusion.enabled)
    except (ServiceError, RecorderError, ImportError) as exc:
        print(f"kinefuse {words[0]}: cannot start: {exc}", file=sys.stderr)
        return 1
    log = logging.getLogger("kinefuse")
    log.info("%s: %d devices, logs in %s, fusion %s", cfg.device.name, len(cfg.device_uris()),
             cfg.recorder.dir, "on" if svc.fuse else "off")
    try:
        svc.run(duration_s=args.duration)
    except RecorderError as exc:
        print(f"kinefuse {words[0]}: recorder failed: {exc}", file=sys.stderr)
        return 1
    c = svc.counters()
    total = sum(c.received.values())
    log.info("stopped: %d samples/frames received, %d recorded, %d fused frames, "
             "%d frames skipped by the fusion", total, sum(c.recorded.values()), c.fused_frames,
             c.skipped_frames)
    return 0


def _fmt_age(s: float) -> str:
    return "never" if s == float("inf") or s > 1e9 else f"{s:.1f}s"


def _status_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse status",
                                description="show the running service's state")
    p.add_argument("--config", type=Path, default=None,
                   help=f"find the status socket from this config (default {DEFAULT_CONFIG})")
    p.add_argument("--socket", type=Path, default=None, help="the status socket itself")
    p.add_argument("--json", action="store_true", help="print the raw JSON")
    args = p.parse_args(argv)
    sock = args.socket
    if sock is None:
        path = args.config or (DEFAULT_CONFIG if DEFAULT_CONFIG.exists() else None)
        try:
            cfg = load_config(path) if path is not None else None
        except ConfigError as exc:
            print(f"kinefuse status: {exc}", file=sys.stderr)
            return 2
        if cfg is not None:
            sock = cfg.service.status_socket
        else:
            from edge.config import ServiceConfig

            sock = ServiceConfig().status_socket
    from edge.service.core import status_from_socket

    try:
        st = status_from_socket(sock)
    except (OSError, ValueError) as exc:
        print(f"kinefuse status: no service answers on {sock} ({exc}); is it running? "
              "(systemctl status kinefuse)", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(st, indent=2))
        return 0
    print(f"{st.get('device', '?')}  pid {st.get('pid')}  {st.get('state')}  "
          f"up {st.get('uptime_s', 0):.0f} s  fusion {'on' if st.get('fusion') else 'off'}")
    print(st.get("summary", ""))
    rows = [("source", "rate Hz", "expected", "last", "count", "restarts", "last error")]
    readers = {r["name"]: r for r in st.get("readers", [])}
    for s in st.get("sources", []):
        r = readers.get(s["source"], {})
        rows.append((s["source"], f"{s['rate_hz']:.1f}", f"{s['expected_hz']:.0f}",
                     _fmt_age(s["last_age_s"]), str(s["count"]),
                     str(max(0, r.get("starts", 1) - 1)) if r else "-",
                     (r.get("last_error") or "")[:50] if r else ""))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    rec = st.get("recorder") or {}
    if rec:
        dropped = sum(sum(v.values()) for v in rec.get("dropped", {}).values())
        print(f"recorder: {rec.get('level')}  segment {rec.get('segment')}  "
              f"queue {rec.get('queue_depth')}  dropped {dropped}")
    lat = st.get("latency_ms") or {}
    if lat:
        print(f"fusion latency: p50 {lat['p50']:.1f} ms  p99 {lat['p99']:.1f} ms")
    for w in st.get("warnings", []):
        print(f"warning: {w}")
    return 0


def main(words: list[str], argv: list[str]) -> int:
    if words[0] == "status":
        return _status_main(argv)
    return _service_main(words, argv)
