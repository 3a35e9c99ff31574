"""``kinefuse bench all``: run every benchmark and write one JSON file per benchmark."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path


def main(words: list[str], argv: list[str]) -> int:
    from edge.cli import BENCHMARKS, COMMANDS

    p = argparse.ArgumentParser(prog="kinefuse bench all", description=__doc__)
    p.add_argument("--json-dir", type=Path, default=Path("bench-results"))
    p.add_argument("--quick", action="store_true", help="short runs (each under about 30-60 s)")
    p.add_argument("--only", nargs="*", default=None, help="names of benchmarks to run")
    args = p.parse_args(argv)
    args.json_dir.mkdir(parents=True, exist_ok=True)
    failed = []
    summary = {}
    for name in args.only or BENCHMARKS:
        module_name, _ = COMMANDS[("bench", name)]
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError:
            print(f"bench {name}: not available in this build", file=sys.stderr)
            failed.append(name)
            continue
        out = args.json_dir / f"{name}.json"
        sub = ["--json", str(out)] + (["--quick"] if args.quick else [])
        print(f"== bench {name} -> {out}", flush=True)
        rc = module.main(["bench", name], sub)
        if rc != 0 or not out.exists():
            failed.append(name)
        else:
            summary[name] = json.loads(out.read_text())
    (args.json_dir / "all.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    if failed:
        print(f"benchmarks that failed or are missing: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0
