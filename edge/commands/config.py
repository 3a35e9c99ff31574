"""``kinefuse config check FILE``: validate a configuration file and print the resolved result.

The environment (``KINEFUSE_<SECTION>__<KEY>``) and ``--set KEY=VALUE`` apply on top of the file,
exactly as for ``kinefuse run``, so this shows what the service would use. Exit status 0 when
valid, 1 with one line per problem on stderr otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

from edge.config import ConfigError, load_config, parse_set, to_toml

_HELP = (__doc__ or "").replace("``", "")  # argparse shows it as plain text

def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse config check", description=_HELP,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", type=Path, help="the TOML configuration file")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one key, e.g. --set recorder.dir=/mnt/logs (repeatable)")
    p.add_argument("--json", action="store_true", help="print the resolved config as JSON")
    p.add_argument("--quiet", "-q", action="store_true", help="print nothing when valid")
    args = p.parse_args(argv)
    try:
        cfg = load_config(args.file, overrides=parse_set(args.set))
    except ConfigError as exc:
        print(f"{args.file}: {len(exc.errors)} problem(s):", file=sys.stderr)
        for line in exc.errors:
            print(f"  {line}", file=sys.stderr)
        return 1
    if args.quiet:
        return 0
    if args.json:
        def plain(o: Any) -> Any:
            return str(o) if isinstance(o, Path) else o
        data = {
            "device": asdict(cfg.device),
            "imu": {seg: asdict(c) for seg, c in cfg.imu.items()},
            "camera": asdict(cfg.camera) if cfg.camera else None,
            "recorder": asdict(cfg.recorder), "fusion": asdict(cfg.fusion),
            "subject": asdict(cfg.subject), "service": asdict(cfg.service),
            "origins": dict(cfg.origins),
        }
        print(json.dumps(data, indent=2, default=plain))
        return 0
    print(f"# {args.file}: valid. Resolved configuration (comments: values not from defaults)")
    print(to_toml(cfg, with_origins=True))
    return 0
