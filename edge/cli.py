"""The ``kinefuse`` command: dispatches ``kinefuse WORD [WORD] ...`` to a command module.

Commands are looked up in :data:`COMMANDS` (longest match first) and imported lazily, so a broken
or heavy module never slows down or breaks the others. Each module's ``main(argv)`` parses the rest.
"""

from __future__ import annotations

import importlib
import sys

#: (words) -> (module, one-line help). Modules live in edge/commands/ unless named otherwise.
COMMANDS: dict[tuple[str, ...], tuple[str, str]] = {
    ("demo",): ("edge.commands.demo", "run a shipped scenario end to end and write the results"),
    ("run",): ("edge.commands.service", "record and fuse live (the service)"),
    ("record",): ("edge.commands.service", "record only, no fusion"),
    ("replay",): ("edge.commands.replay", "re-run the fusion offline on a log"),
    ("status",): ("edge.commands.service", "show the running service's state"),
    ("config", "check"): ("edge.commands.config", "validate a configuration file"),
    ("doctor",): ("edge.commands.doctor", "probe every configured device and explain problems"),
    ("calibrate", "camera"): ("edge.commands.calibrate", "camera intrinsics from a checkerboard"),
    ("sim", "render"): ("edge.commands.sim", "render a simulated scenario to video + ground truth"),
    ("sim", "stream"): ("edge.commands.sim", "run the virtual nodes and camera in real time"),
    ("nodes", "demo"): ("edge.commands.nodes", "virtual IMU nodes over ptys, decoded and synced"),
    ("log", "info"): ("edge.commands.log", "summarise an MCAP log"),
    ("log", "recover"): ("edge.commands.log", "salvage an interrupted (.active) log"),
    ("log", "export"): ("edge.commands.log", "export IMU samples and joints as CSV"),
    ("eval", "orientation"): ("edge.commands.eval_orientation", "orientation vs peers on BROAD"),
    ("eval", "chain"): ("edge.commands.eval_chain", "arm-chain orientation on the ring data"),
    ("eval", "tracking"): ("edge.commands.eval_tracking", "trackers on real video vs peers"),
    ("eval", "fusion"): ("edge.commands.eval_fusion", "the paper's Table I and Fig. 3 on the rig"),
    ("bench", "all"): ("edge.commands.bench", "run every benchmark, JSON into a folder"),
    ("bench", "proto"): ("edge.bench.proto", "wire protocol decode / pty / clock sync"),
    ("bench", "sim"): ("edge.bench.sim", "simulated rig render and IMU synthesis speed"),
    ("bench", "orientation"): ("edge.bench.orientation", "orientation filter cost vs VQF"),
    ("bench", "recorder"): ("edge.bench.recorder", "MCAP recorder CPU, size and drops"),
    ("bench", "vision"): ("edge.bench.vision", "tracker update rate vs OpenCV MIL"),
    ("bench", "pipeline"): ("edge.bench.pipeline", "full per-frame pipeline fps vs 6x MIL"),
    ("bench", "service"): ("edge.bench.service", "service CPU, latency and memory"),
}

#: Benchmarks run by ``kinefuse bench all`` (and ``make bench``), in this order.
BENCHMARKS: tuple[str, ...] = (
    "proto", "sim", "orientation", "recorder", "vision", "pipeline", "service",
)


def _usage() -> str:
    lines = ["usage: kinefuse COMMAND [ARGS...]   (kinefuse COMMAND --help for details)", ""]
    width = max(len(" ".join(k)) for k in COMMANDS)
    for words, (_, text) in COMMANDS.items():
        lines.append(f"  {' '.join(words):<{width}}  {text}")
    return "\n".join(lines)


def resolve(argv: list[str]) -> tuple[tuple[str, ...], list[str]] | None:
    """Split argv into the longest known command and its arguments."""
    for n in (2, 1):
        key = tuple(argv[:n])
        if len(key) == n and key in COMMANDS:
            return key, argv[n:]
    return None


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if args[0] == "--version":
        from edge import __version__

        print(f"kinefuse {__version__}")
        return 0
    found = resolve(args)
    if found is None:
        print(f"kinefuse: unknown command {' '.join(args[:2])!r}\n", file=sys.stderr)
        print(_usage(), file=sys.stderr)
        return 2
    words, rest = found
    module_name, _ = COMMANDS[words]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            print(f"kinefuse: '{' '.join(words)}' is not available in this build "
                  f"({module_name} is missing)", file=sys.stderr)
            return 2
        raise
    try:
        rc: int = module.main(list(words), rest)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return rc
